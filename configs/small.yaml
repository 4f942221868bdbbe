# Small scale: every stage trained for real on 2 CPU cores; run it with `all --parallel 2` (docs/pipeline.md).
# Networks: the `small` presets (docs/networks.md); schedules: each stage's reference recipe, shortened.
# Stage times and accuracy per machine: README (bench:pipeline, bench:segment) and docs/status.md.
seed: 0
device: auto
data:
  seed: 0
  frames: {train: 400, val: 300}   # val: >= 300 frames, so a 2-point difference is not noise
  frames_per_shard: 50
  # 200 procedural meshes a category; val renders the held-out quarter (docs/status.md)
  categories:
    - {name: bottle, symmetry: y, models: 200}
    - {name: bowl, symmetry: y, models: 200}
    - {name: camera, models: 200}
    - {name: can, symmetry: y, models: 200}
    - {name: laptop, models: 200}
    - {name: mug, models: 200}
  scene:
    objects: [2, 5]
    distractors: [0, 2]
  noise: {enabled: true}

prior:
  points: 1024
  model: {preset: small}
  # lr 1e-3, not SPD's 1e-4 (a short run leaves a blob prior; docs/status.md)
  train: {steps: 1200, batch_size: 32, lr: 1.0e-3, checkpoint_every: 250, val_every: 600, log_every: 50,
          num_workers: 0}

segment:
  # 160x120 network input, plain cross-entropy, lr 3e-3: the probes behind them in docs/status.md
  model: {preset: small}
  scale: 0.25
  crop: [120, 160]
  hard_pixel_fraction: 1.0
  train: {steps: 2500, batch_size: 8, lr: 3.0e-3, checkpoint_every: 250, val_every: 500, log_every: 50,
          num_workers: 0}
  val_max: 60
  # objects of no run category are a class of their own that the classifier rejects (docs/status.md)
  distractors: other
  # decoded frames kept in memory for the net and the classifier (400 frames: 703 MiB)
  cache_mb: 1024
  # the instance classifier on 64x64 full-resolution crops (docs/networks.md, "Instance classifier")
  classifier:
    model: {preset: small}
    crop_size: 64
    # 1200 steps of 64 crops, about 63 epochs of the training instances (docs/status.md)
    train: {steps: 1200, batch_size: 64, lr: 1.0e-3, checkpoint_every: 100, val_every: 200, log_every: 50,
            num_workers: 0}
    cache_mb: 1024
    # a background class for distractors and table blobs (docs/networks.md)
    background: true
    # a mask head that redraws each proposal's mask on its crop (docs/networks.md)
    refine_masks: true
    # an in-frame crop channel, and 0.3 of the training crops cut by a made-up border (docs/networks.md)
    frame_channel: true
    truncate: 0.3
    # inference: mirrored crops averaged in; background-likeliest instances kept at a lowered score
    flip_test: true
    drop_background: false

completion:
  points: 1024
  model: {preset: small}
  train: {steps: 2000, batch_size: 8, checkpoint_every: 250, val_every: 500, log_every: 50, num_workers: 0}
  val_max: 128

deformation:
  points: 1024
  # + 32 learned deformation fields a category (docs/networks.md): the paper head alone learns nothing here
  model: {preset: small, overrides: {basis_rank: 32}}
  # lr 1e-3 (SGPA 1e-4) and 300 steps (docs/status.md)
  train: {steps: 300, batch_size: 8, lr: 1.0e-3, checkpoint_every: 100, val_every: 100, log_every: 50,
          num_workers: 0}
  val_max: 128

registration:
  # sources capped at 2000 observed points (reference 6000) for CPU time
  model: {preset: small, overrides: {max_source_points: 2000}}
  # Adam 1e-3 (not Lepard's SGD), x0.1 for the last 30 %, 6800 steps, cached targets: docs/status.md
  cache_targets: true
  train: {steps: 6800, batch_size: 4, optimizer: adam, lr: 1.0e-3,
          schedule: {kind: step, milestones: [0.0, 0.7], factors: [1.0, 0.1]},
          checkpoint_every: 250, val_every: 600, log_every: 50, num_workers: 0}
  val_max: 64

evaluate:
  split: val
  # the segmenter's masks lose their table pixels, then 1 px of edge, before the pose networks (docs/status.md)
  detected_mask_min_height: 0.004
  detected_mask_erosion: 1

ablate:
  variants: [no_completion, completion_all, no_scaling, joint]
  # every row, the base too, trains a tenth of the steps above (README, docs/status.md)
  train_scale: 0.1
  # two training seeds give each row a spread; every row's pose scored with GT masks (docs/pipeline.md)
  seeds: [0, 1]
  masks: gt
  # the joint baseline trains on the registration's recipe, not the 300-step deformation one
  joint_train: {steps: 6800, batch_size: 4, schedule: {kind: step, milestones: [0.0, 0.7], factors: [1.0, 0.1]},
                val_every: 600, checkpoint_every: 250}
