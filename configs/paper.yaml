# Reference scale for a GPU: the `paper` network presets and the reference training recipes
# (spec §7: SPD for the prior, stock PoinTr for completion, SGPA for deformation, Lepard for
# registration; docs/pipeline.md lists them): the stage defaults, written out. Checkpoint and
# validation intervals and loader workers are ours. Data: CAMERA-like procedural scenes at
# 640x480; for ShapeNetCore meshes set `source: shapenet` per category and
# data.meshes.shapenet_root.
#   drpose-pipeline data --config configs/paper.yaml -j 8    # render first (resumable), then
#   torchrun --standalone --nproc-per-node=4 --no-python drpose-pipeline all --config configs/paper.yaml
seed: 0
device: cuda
data:
  seed: 0
  frames: {train: 100000, val: 2000}
  frames_per_shard: 500
  categories:
    - {name: bottle, symmetry: y, models: 256}
    - {name: bowl, symmetry: y, models: 256}
    - {name: camera, models: 256}
    - {name: can, symmetry: y, models: 256}
    - {name: laptop, models: 256}
    - {name: mug, models: 256}
  scene:
    objects: [1, 5]
    distractors: [0, 2]
  noise: {enabled: true}

prior:
  points: 1024
  model: {preset: paper}
  train:
    steps: 50000
    batch_size: 32
    lr: 1.0e-4
    optimizer: adam
    schedule: {kind: step, milestones: [0.0, 0.2, 0.4, 0.6, 0.8], factors: [1.0, 0.6, 0.3, 0.1, 0.01]}
    checkpoint_every: 2000
    val_every: 5000
    num_workers: 4

segment:
  # the `paper` segmentation preset (ResNet-34-like encoder, Panoptic-DeepLab's dual decoder) on
  # whole full-resolution 640x480 frames; Adam 1e-3 with the poly decay, as Panoptic-DeepLab
  model: {preset: paper}
  scale: 1.0
  crop: [480, 640]
  train: {steps: 30000, batch_size: 16, checkpoint_every: 2000, val_every: 5000, num_workers: 6}
  val_max: 200
  distractors: other   # as small.yaml: distractors are proposed, the classifier's background class rejects them
  # the instance classifier: the `paper` preset (ResNet-18 layout) on 96x96 crops
  classifier:
    model: {preset: paper}
    crop_size: 96
    train: {steps: 20000, batch_size: 128, lr: 1.0e-3, checkpoint_every: 2000, val_every: 5000, num_workers: 6}
    val_max: 2048
    background: true     # the background class, as small.yaml (docs/networks.md, "Instance classifier")
    refine_masks: true   # the mask head, as small.yaml (docs/networks.md, "Instance classifier")
    frame_channel: true  # as small.yaml: the in-frame channel (docs/networks.md, "Instance classifier")
    truncate: 0.3        # as small.yaml: made-up border cuts
    flip_test: true        # as small.yaml: mirrored crops averaged in
    drop_background: false # as small.yaml: background-likeliest instances kept, low-scored

completion:
  points: 1024
  model: {preset: paper}
  enabled_categories: [bottle, bowl, camera, can]
  train:
    steps: 100000
    batch_size: 48
    lr: 5.0e-4
    weight_decay: 5.0e-4
    optimizer: adamw
    schedule: {kind: lambda, gamma: 0.9, every: 0.07, min_factor: 0.02}
    checkpoint_every: 2000
    val_every: 5000
    num_workers: 6

deformation:
  points: 1024
  model: {preset: paper}
  completion_categories: [bottle, bowl, camera, can]
  train:
    steps: 120000
    batch_size: 24
    lr: 1.0e-4
    optimizer: adam
    schedule: {kind: step, milestones: [0.0, 0.3333333, 0.6666667], factors: [1.0, 0.6, 0.3]}
    checkpoint_every: 2000
    val_every: 8000
    num_workers: 6

registration:
  scaling_factors: true
  model: {preset: paper}
  train:
    steps: 60000
    batch_size: 8
    lr: 0.015
    momentum: 0.93
    weight_decay: 1.0e-6
    optimizer: sgd
    schedule: {kind: lambda, gamma: 0.95, every: 0.0333333}
    checkpoint_every: 2000
    val_every: 4000
    num_workers: 6

evaluate:
  split: val
