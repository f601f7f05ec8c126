"""The scene half of the DAG (one unit per frame, real or rendered): ``frames`` loads or renders
an RGB-D frame and finds its support surface, ``candidates`` proposes grasps on the objects,
``descriptors`` and ``replicas`` compute their features (nominal and perturbed),
``candidate_labels`` labels rendered candidates, ``frame_diagnostics`` explains thin frames.
"""
