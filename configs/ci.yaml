# CI scale: tiny procedural data, tiny networks, a few steps. README's main job runs this
# (`drpose-pipeline all --config configs/ci.yaml`, about a minute on 2 CPU cores). The numbers
# it produces only show that every stage runs; configs/small.yaml trains for real.
seed: 0
device: auto
data:
  seed: 0
  frames: {train: 24, val: 8}
  frames_per_shard: 8
  categories:
    - {name: bottle, symmetry: y, models: 4}
    - {name: bowl, symmetry: y, models: 4}
    - {name: camera, models: 4}
    - {name: can, symmetry: y, models: 4}
    - {name: laptop, models: 4}
    - {name: mug, models: 4}
  scene:
    objects: [2, 4]
    distractors: [0, 1]

prior:
  points: 256
  model:
    preset: small
    overrides: {latent_dim: 32, local_dims: [16, 32], global_dims: [32, 64], decoder_dims: [64, 128]}
  train: {steps: 80, batch_size: 16, lr: 1.0e-3, checkpoint_every: 40, log_every: 10, num_workers: 0}

segment:
  scale: 0.25            # 640x480 frames -> 160x120 network input
  crop: [96, 128]
  model:
    preset: small
    overrides: {stem_width: 8, encoder_widths: [8, 16, 16], aspp_width: 16, decoder_width: 16, skip_widths: [8, 8],
                dual_decoder: false,
                head_width: 16, instance_head_width: 8, center_sigma: 2.0, min_area: 8}
  train: {steps: 40, batch_size: 4, checkpoint_every: 20, log_every: 10, num_workers: 0}
  val_max: 8
  distractors: other   # as small.yaml: distractors are proposed, the classifier's background class rejects them
  cache_mb: 256        # decoded frames shared by the net's and the classifier's training (24 frames: 44 MiB)
  classifier:   # the instance classifier, tiny: 32x32 crops, two 8/16-wide stages
    model: {preset: small, overrides: {stem_width: 8, widths: [8, 16], depths: [1, 1], dropout: 0.0}}
    crop_size: 32
    train: {steps: 20, batch_size: 16, checkpoint_every: 10, log_every: 10, num_workers: 0}
    val_max: 32
    cache_mb: 64
    background: true     # as small.yaml: the background class
    refine_masks: true   # as small.yaml: the mask head
    frame_channel: true  # as small.yaml: the in-frame channel
    truncate: 0.3        # as small.yaml: made-up border cuts
    flip_test: true        # as small.yaml: mirrored crops averaged in
    drop_background: false # as small.yaml: background-likeliest instances kept, low-scored

completion:
  points: 256
  model:
    preset: small
    overrides:
      dim: 24
      heads: 2
      encoder_depth: 1
      decoder_depth: 1
      grouper_dims: [8, 8, 16, 16, 16]
      grouper_points: [64, 16]
      num_query: 8
      fold_step: 3
      fold_hidden: [16, 16]
      global_dim: 32
      hidden_dim: 32
  train: {steps: 40, batch_size: 8, lr: 1.0e-3, checkpoint_every: 20, log_every: 10, num_workers: 0}

deformation:
  points: 256
  model:
    preset: small
    overrides:
      instance_encoder: &tiny_pointnet
        sa_npoints: [64, 32, 16, 8]
        sa_radii: [[0.02], [0.04], [0.08], [0.16]]
        sa_nsamples: [[8], [8], [8], [8]]
        sa_mlps: [[[8, 16]], [[16, 16]], [[16, 32]], [[32, 32]]]
        fp_mlps: [[16, 16], [16, 16], [32, 32], [32, 32]]
      prior_encoder: *tiny_pointnet
      global_dims: [32, 64]
      head_dims: [64, 32]
      basis_rank: 4   # as small.yaml, so CI runs the deformation basis end to end
  train: {steps: 40, batch_size: 8, lr: 1.0e-3, checkpoint_every: 20, log_every: 10, num_workers: 0}

registration:
  model:
    preset: small
    overrides: {first_feats_dim: 16, d_model: 24, num_heads: 2, global_dim: 32, scale_hidden: [16], max_neighbors: 12,
                max_source_points: 512}
  train: {steps: 40, batch_size: 4, checkpoint_every: 20, log_every: 10, num_workers: 0}

evaluate:
  split: val
  detected_mask_min_height: 0.004   # as small.yaml
  detected_mask_erosion: 1
