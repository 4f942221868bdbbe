# CI scale: tiny procedural data, tiny networks, a few steps. README's main job runs this.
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
