# Custom categories from folders of meshes (tutorial: docs/custom-categories.md).
# Only the data section for now; the pipeline sections (prior, segment, completion, deformation,
# registration, evaluate) go beside it, see docs/pipeline.md.
# Relative folders are relative to this file.
data:
  seed: 0
  frames: {train: 2000, val: 200, test: 200}
  frames_per_shard: 50
  categories:
    # A power drill: no rotational symmetry. The files have +z up and the chuck toward -y;
    # up/front rotate them onto our +y up / +x front.
    - name: power_drill
      source: folder
      folder: ../meshes/power_drill      # *.obj/.ply/.stl/.glb/.gltf/.off, searched recursively
      symmetry: none
      scale: [0.18, 0.30]                # metric bbox diagonal range, metres
      up: "+z"
      front: "-y"
      models: 40                         # use at most 40 files (sorted by path)
    # A spray bottle: the trigger breaks the symmetry about the vertical axis.
    - name: spray_bottle
      source: folder
      folder: ../meshes/spray_bottle
      symmetry: none
      scale: [0.20, 0.32]
      models: 40
    # A thermos flask: rotationally symmetric about its up axis (+y), like bottle/can.
    - name: thermos
      source: folder
      folder: ../meshes/thermos
      symmetry: y
      scale: [0.18, 0.34]
      models: 40
  meshes:
    val_fraction: 0.2                    # held-out shapes for val/test
    max_faces: 20000
  scene:
    objects: [1, 4]
    distractors: [0, 2]
  noise:
    enabled: true                        # Kinect-like depth noise, edge dropout and holes
