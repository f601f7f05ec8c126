# The transparent-object study (METHODS H, papers/001; README "Transparent objects"): bin scenes
# of shared YCB scans where the bottles, the mug and the cups are rendered as clear parts (the
# sensor loses, sees through or blurs their depth: METHODS H1), on matte, patterned and
# reflective tables; depth completed with a confidence on every frame (H2), descriptors
# recomputed with the confidence as weights plus a cue group (H3), the gated fusion against
# its baselines (H4) under an instance-wise split with held-out shapes and a held-out
# background, and the missing-depth sweep r = 0.1 ... 0.7 at test time (H5).
# The scans live beside the repository (../shared/data, CC BY 4.0, see its README).
description: >
  Bin scenes with transparent bottles, cups and a mug among opaque YCB scans, on three
  backgrounds, for the depth-confidence study (gated fusion, missing-depth sweep).
allow_outside_root: true             # the scans are in ../shared/data, beside the repository
sources:
  ycb:
    kind: meshes
    glob: "../../shared/data/meshes/ycb/*/textured.obj"
    units: m
    id: "{parent}"
    masses: ../../shared/data/meshes/ycb/masses.csv
    categories: categories/ycb.csv
  clutter:
    kind: rendered_scenes
    meshes: ycb
    scenes: 150
    # objects a Franka hand can hold in some resting pose (about 8 cm across at most)
    objects: [005_tomato_soup_can, 006_mustard_bottle, 011_banana, 014_lemon, 017_orange,
              021_bleach_cleanser, 022_windex_bottle, 025_mug, 040_large_marker,
              044_flat_screwdriver, 055_baseball, 058_golf_ball, 061_foam_brick,
              065-a_cups, 065-c_cups, 065-d_cups, 065-f_cups, 065-g_cups, 065-i_cups]
    render:
      objects_per_scene: [3, 4]
      width: 640
      height: 480
      bin_height: 0.05
      pack: false
      # the clear parts: the bottles, the mug and the cups (a catalog rule: ids listed here)
      transparent_objects: [006_mustard_bottle, 021_bleach_cleanser, 022_windex_bottle, 025_mug,
                            065-a_cups, 065-c_cups, 065-d_cups, 065-f_cups, 065-g_cups,
                            065-i_cups]
      reflective_fraction: 0.0        # reflective objects would confound the clear ones
      backgrounds: [matte, patterned, reflective]   # one per scene, hashed from its id
gripper: grippers/franka_panda.yaml
params:
  grasps:
    n_grasps: 100
  candidates:
    n_candidates: 60
  replicas:
    n_replicas: 2
  depth_sweep:
    enabled: true
