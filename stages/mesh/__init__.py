"""The mesh half of the DAG (one unit per object): ``objects`` prepares a scan, ``grasps``
samples antipodal contact pairs, ``robustness`` labels their force-closure probability,
``patches`` and ``patch_pairs`` extract the local surface patches, ``poses`` finds the stable
resting poses that rendered scenes place the object in.
"""
