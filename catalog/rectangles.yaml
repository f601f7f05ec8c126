# The grasp-rectangle study (METHODS G, papers/004; README "Grasp rectangles"): Cornell-style
# single-object frames of the 52 shared YCB scans (one object per frame, each object in 6
# frames with its own stable pose and yaw, a camera 0.55 m above a plain table) plus bin scenes
# of several objects, then the cascaded surfel + object forests out of fold.
# The scans live beside the repository (../shared/data, CC BY 4.0, see its README).
description: >
  Cornell-style single-object frames and bin scenes rendered from the 52 shared YCB scans, with
  ground-truth rectangles from the candidates' feasibility, for the cascaded rectangle forests.
allow_outside_root: true             # the scans are in ../shared/data, beside the repository
sources:
  ycb52:
    kind: meshes
    glob: "../../shared/data/meshes/ycb/*/textured.obj"
    units: m
    id: "{parent}"
    masses: ../../shared/data/meshes/ycb/masses.csv
    categories: categories/ycb.csv   # 14 categories, >= 2 instances each
  single:
    kind: rendered_scenes
    meshes: ycb52
    scenes: 312                       # 52 objects x 6 frames
    draw: cycle                       # scene i shows object i mod 52
    render:
      objects_per_scene: [1, 1]
      width: 640
      height: 480
      camera_height_m: 0.55
      bin_height: 0.0                 # a plain table, no bin
      bin_inner: [0.30, 0.22]         # every scan fits at some yaw; its centre stays near the image centre
      pack: false
  bins:
    kind: rendered_scenes
    meshes: ycb52
    scenes: 24
    render:
      objects_per_scene: [3, 4]
      width: 640
      height: 480
      bin_height: 0.05
      pack: false
gripper: grippers/franka_panda.yaml
params:
  grasps:
    n_grasps: 50                      # the mesh half is not what this study is about
  candidates:
    n_candidates: 60                  # a denser ground truth: ~5 positives per frame
  replicas:
    n_replicas: 2
