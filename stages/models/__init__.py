"""Dataset stages (one unit per run's datasets): ``pfc_forest`` predicts robustness from patches,
``screening`` selects stable descriptors in nested folds, ``forest`` fits the balanced,
calibrated scene forest, ``evaluation`` scores every model with bootstrap intervals.
The other modules are their numerical parts (trees, splits, statistics).
"""
