"""The small transparent-object pipeline shared by tests/test_transparent_pipeline.py and
tests/test_report_transparent.py (one store per test session: the conftest fixture).

Six YCB scans, two of them rendered transparent, 16 bin scenes at 320x240 on three
backgrounds, the sweep at r = 0.3 and 0.5, six trees: a first run stops at the candidate labels
(no transparent datasets), a second runs ``transparent_study``."""
from __future__ import annotations

import copy
from pathlib import Path

import yaml

OBJECTS = ("005_tomato_soup_can", "006_mustard_bottle", "011_banana", "025_mug", "055_baseball",
           "061_foam_brick")
TRANSPARENT = ("006_mustard_bottle", "025_mug")
RATIOS = [0.3, 0.5]
PARAMS = {
    "grasps": {"n_grasps": 60}, "candidates": {"n_candidates": 40}, "replicas": {"n_replicas": 2},
    "depth_sweep": {"enabled": True, "ratios": RATIOS},
    # target any: with six scans, feasible candidates on the two clear ones are too rare to count
    "transparent_study": {"forest": {"n_trees": 6}, "n_inner_folds": 2, "n_resamples": 200,
                          "unseen_fraction": 0.2, "test_fraction": 0.3, "target": "any"},
}
SOURCE = {"kind": "rendered_scenes", "meshes": "test", "scenes": 16,
          "render": {"objects_per_scene": [3, 4], "bin_height": 0.05, "pack": False,
                     "width": 320, "height": 240, "fx": 300.0, "fy": 300.0,
                     "transparent_objects": list(TRANSPARENT), "reflective_fraction": 0.0,
                     "backgrounds": ["matte", "patterned", "reflective"]}}
BEFORE = ["candidate_labels"]


def build(folder: Path, scheduler):
    """(store root, first run result, second run result)."""
    from graspforge.pipeline.runner import RunOptions, run_pipeline
    from tests.helpers import write_catalog, ycb

    path = write_catalog(folder, {n: ycb(n) for n in OBJECTS}, params=copy.deepcopy(PARAMS))
    cat = yaml.safe_load(path.read_text())
    cat["sources"]["bins"] = copy.deepcopy(SOURCE)
    path.write_text(yaml.safe_dump(cat))
    opts = dict(scheduler=scheduler, progress=False)
    first = run_pipeline(path, folder / "store", RunOptions(only=BEFORE, **opts))
    second = run_pipeline(path, folder / "store", RunOptions(only=["transparent_study"], **opts))
    assert second.manifest["dataset_stages"]["transparent_study"]["status"] == "ok"
    return folder / "store", first, second
