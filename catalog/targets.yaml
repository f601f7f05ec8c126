# The first-target study (METHODS I, papers/002; README "First targets in stacked clutter"):
# 40 stacked layouts of shared YCB scans and procedural deformable sheets (cloth, glove, mask),
# ten of each interaction type (rigid on deformable, deformable on rigid, adjacent, multi-layer),
# each rendered in 3 trials with independent sensor noise; objects rendered by material (metal
# with specular holes, paper, plastic, wood, foam, fabric). A simulated detector, the
# material-aware target selection with its baselines, ablations and sensitivity variants, and
# outcomes decided from the support graph and the candidates' ground truth (simulation proxies).
# The scans live beside the repository (../shared/data, CC BY 4.0, see its README).
description: >
  Stacked rigid / deformable layouts of YCB tools, boxes and bottles with procedural cloth,
  gloves and masks, for material-aware first-target preselection (40 layouts x 3 trials).
allow_outside_root: true             # the scans are in ../shared/data, beside the repository
sources:
  ycb:
    kind: meshes
    glob: "../../shared/data/meshes/ycb/*/textured.obj"
    units: m
    id: "{parent}"
    masses: ../../shared/data/meshes/ycb/masses.csv
    categories: categories/ycb.csv   # class and material per scan
  stacks:
    kind: rendered_scenes
    meshes: ycb
    scenes: 40
    trials: 3                         # same layout, independent sensor noise (METHODS I5)
    # tools first: scene i stacks its first object; the rest stand beside
    objects: [048_hammer, 044_flat_screwdriver, 051_large_clamp, 052_extra_large_clamp,
              061_foam_brick, 005_tomato_soup_can, 011_banana, 025_mug, 065-g_cups,
              058_golf_ball, 014_lemon, 009_gelatin_box]
    render:
      objects_per_scene: [2, 3]
      layouts: [rigid_on_deformable, deformable_on_rigid, adjacent, multi_layer]
      material_looks: true
      reflective_fraction: 0.0        # metal parts get their specular holes from the material
      width: 480
      height: 360
      fx: 450
      fy: 450
      bin_height: 0.05
      pack: false
gripper: grippers/franka_panda.yaml
params:
  grasps:
    n_grasps: 50
  candidates:
    n_candidates: 60
