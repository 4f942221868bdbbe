# Small scale: trains every stage for real on 2 CPU cores in under two hours
# (`drpose-pipeline all --config configs/small.yaml -j 2`; a GPU takes minutes).
# Networks: the `small` presets (docs/networks.md). Schedules: the reference recipes of each
# stage (docs/pipeline.md), shortened; the fractions (decay points) are of these step counts.
# Measured on a 2-core CPU (README, bench:pipeline), every stage from scratch, 2 torch threads,
# nothing else running: data 57 s (-j 2), prior 443 s (1200 steps), completion 728 s (2000),
# deformation 233 s (300), registration 4061 s (6800 steps, 1.67 steps/s with its target cache),
# evaluate 39 s: 92.7 min in all (Intel Xeon). The segment stage adds 23.8 min (2500 steps, measured on
# an AMD EPYC 2-core machine), 116.5 min in all; evaluate with detected masks also evaluates GT masks.
# Deviation from the reference for CPU time: registration sources are capped at 2000
# observed points (reference 6000; registration.model.overrides.max_source_points).
seed: 0
device: auto
data:
  seed: 0
  frames: {train: 400, val: 60}
  frames_per_shard: 50
  categories:   # procedural meshes; val renders the held-out instances (a quarter of each category)
    - {name: bottle, symmetry: y, models: 12}
    - {name: bowl, symmetry: y, models: 12}
    - {name: camera, models: 12}
    - {name: can, symmetry: y, models: 12}
    - {name: laptop, models: 12}
    - {name: mug, models: 12}
  scene:
    objects: [2, 5]
    distractors: [0, 2]
  noise: {enabled: true}

prior:
  points: 1024
  model: {preset: small}
  # lr 1e-3, not SPD's 1e-4: at 1e-4 a short run leaves the AE at one mean blob for every category
  # (docs/status.md); the SPD decay steps (fractions of `steps`) are kept.
  train: {steps: 1200, batch_size: 32, lr: 1.0e-3, checkpoint_every: 250, val_every: 600, log_every: 50,
          num_workers: 0}

segment:
  # the `small` segmentation preset (docs/networks.md, Segmentation), from scratch on 2 CPU cores:
  # whole frames at 160x120 (scale 0.25; at 0.5 a step costs 2.5x and 400 steps learned nothing), flips,
  # colour and scale jitter, extra depth noise. Plain cross-entropy over every pixel and lr 3e-3: in
  # 600-step probes, hard-pixel mining (0.2) and lr 1e-3 kept the semantic head at the background
  # prior (docs/status.md). 2500 steps of 8 fit the stage's 25 min.
  model: {preset: small}
  scale: 0.25
  crop: [120, 160]
  hard_pixel_fraction: 1.0
  train: {steps: 2500, batch_size: 8, lr: 3.0e-3, checkpoint_every: 250, val_every: 500, log_every: 50,
          num_workers: 0}
  val_max: 60

completion:
  points: 1024
  model: {preset: small}
  train: {steps: 2000, batch_size: 8, checkpoint_every: 250, val_every: 500, log_every: 50, num_workers: 0}
  val_max: 128

deformation:
  points: 1024
  model: {preset: small}
  # lr 1e-3 (SGPA: 1e-4, with the same 1 / 0.6 / 0.3 thirds): val CD after 500 steps 4.13e-3 vs 4.28e-3
  # (blob priors). With the lr-1e-3 priors the val CD is flat after 100 steps (1.461e-3 at step 100,
  # 1.465e-3 at 300 and at 1500), so 300 steps; the time goes to the registration.
  train: {steps: 300, batch_size: 8, lr: 1.0e-3, checkpoint_every: 100, val_every: 100, log_every: 50,
          num_workers: 0}
  val_max: 128

registration:
  # max_source_points: registration sources capped at 2000 observed points (reference 6000) for CPU time
  model: {preset: small, overrides: {max_source_points: 2000}}
  # Adam 1e-3 instead of the Lepard SGD recipe (0.015, momentum 0.93): in a 600-step probe on CI-width
  # nets it reached val NOCS error 0.22 vs 0.24 and 10deg5cm 16 % vs 0 % (docs/status.md). The small
  # preset also learns a logit scale for A (learn_temperature; docs/networks.md). The last 30 % of
  # the steps run at lr 1e-4: 400 such steps after 4000 at 1e-3 lowered the val NOCS error from 0.100
  # to 0.079 and raised 10deg5cm from 50 % to 58 % (docs/status.md).
  # Steps: 6800 fit the 2-hour budget with about 27 min spare (measured). The model underfits
  # rather than overfits (the 3600-step model scored 65 % 10deg5cm on its own training split,
  # 59.5 % on val), so the time goes to steps; cache_targets drops the frozen first stage's
  # per-step forward (~20 % of a step).
  cache_targets: true
  train: {steps: 6800, batch_size: 4, optimizer: adam, lr: 1.0e-3,
          schedule: {kind: step, milestones: [0.0, 0.7], factors: [1.0, 0.1]},
          checkpoint_every: 250, val_every: 600, log_every: 50, num_workers: 0}
  val_max: 64

evaluate:
  split: val
  # size_quantile stays 1 (the reference's 2 max |S|): with these priors the deformed prior has no
  # stray points, and the 0.99 quantile scored lower in correct-IoU 3D50 (73.3 % vs 80.7 %; legacy
  # 87.0 % both). It helped the blob priors of the lr-1e-4 prior stage (docs/status.md).

ablate:
  variants: [no_completion, completion_all, no_scaling, joint]
  # Every row (the base too) trains completion/deformation/registration for a tenth of the steps
  # above (680 registration steps); the five rows took 67 min on 2 cores (README).
  train_scale: 0.1
  # The joint baseline trains deformation + registration with one optimiser on the registration's
  # recipe (steps, batch, lr 1e-3 and its decay), not the 300-step deformation one it would inherit.
  joint_train: {steps: 6800, batch_size: 4, schedule: {kind: step, milestones: [0.0, 0.7], factors: [1.0, 0.1]},
                val_every: 600, checkpoint_every: 250}
