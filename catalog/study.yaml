# The screening study: the sample catalog with 96 rendered scenes (4x the default) and every
# ablation and ranked baseline switched on (see README, "Evaluation study"; ~10 min on 2 cores).
description: >
  Seven YCB scans (CC BY 4.0) for the mesh half, and bin scenes rendered from them for the scene
  half: enough to see every stage, small enough for a laptop.
sources:
  ycb:
    kind: meshes
    glob: "meshes/ycb/*/model.obj"    # relative to this file
    units: m
    id: "{parent}"                    # object_id = the folder name
    masses: meshes/ycb/masses.csv
  bin_scenes:
    kind: rendered_scenes
    meshes: ycb                       # objects in stable poses in a bin, rendered RGB-D
    # the cracker box and the mug are wider than the Franka's 8 cm opening in almost every
    # resting pose: in scenes they only block, so the scenes draw from the other five
    objects: [005_tomato_soup_can, 006_mustard_bottle, 011_banana, 055_baseball, 061_foam_brick]
    scenes: 96
    render:
      objects_per_scene: [3, 5]
      width: 640
      height: 480
      bin_height: 0.05                # a tray: the Franka hand's 0.2 m palm clears its walls
      pack: false                     # spread out, not pushed into a corner
gripper: grippers/franka_panda.yaml
params:
  grasps:
    n_grasps: 200
  robustness:
    profile: dexnet2016
  convex_parts:
    enabled: true                     # the physics check (METHODS A6): CoACD parts, then grasp_sim
  grasp_sim:
    n_per_object: 32                  # ~1 min more on 2 cores (CoACD of the mug is the slow part)
  candidates:
    n_candidates: 30
  replicas:
    n_replicas: 8
  forest:
    ablations: [no_balancing]
  screening:
    variants: [no_stability, marginal, no_latency, impurity_ranked, permutation_ranked]
    # the measured latency profile of J(k) (python bench/bench_latency_profile.py --store store,
    # 24 default scenes of 30 candidates, one core): fixed numbers keep the selection
    # deterministic whatever the machine's load during a run. Measured again on 2026-12-18
    # after the integral images sum only what the windows read (issue 17: 93.8 -> 31.6 ms per
    # scene); the candidate geometry is its own preparation
    group_seconds: {a: 0.00079, d: 0.00109, g: 0.00072, q: 0.00336, r: 0.00371}
    prep_seconds: {geometry: 0.00122, color: 0.01010, depth: 0.01051}
    forest_seconds: 0.000114
