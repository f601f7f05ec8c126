"""Stage params from catalog mappings, run configs and --set: nested groups, one validator,
gripper defaults, and the dotted --set syntax (pipeline/params.py, pipeline/cli.py)."""
from __future__ import annotations

import pytest

from graspforge.hashing import canonical_json
from graspforge.pipeline.cli import _parse_set
from graspforge.pipeline.params import build_params, dotted, merge
from graspforge.stages.mesh.grasps import GraspParams
from graspforge.stages.mesh.robustness import RobustnessParams
from graspforge.stages.models.balanced_forest import ForestParams
from graspforge.stages.models.forest import SceneForestParams
from graspforge.stages.models.screening import ScreeningParams


def test_nested_group_starts_from_its_default_and_validates():
    p = build_params(ScreeningParams, {"model": {"n_trees": 7}}, "screening")
    assert p.model.n_trees == 7
    assert p.model.max_depth == ScreeningParams().model.max_depth == 12  # the group's own default
    assert build_params(SceneForestParams, {}, "forest").model == ForestParams()
    with pytest.raises(ValueError, match=r"params\.forest\.model: unknown parameter\(s\) n_treez"):
        build_params(SceneForestParams, {"model": {"n_treez": 3}}, "forest")
    with pytest.raises(ValueError, match=r"params\.forest\.model: .*tau_p"):
        build_params(SceneForestParams, {"model": {"tau_p": 2.0}}, "forest")
    with pytest.raises(ValueError, match=r"params\.forest: unknown parameter\(s\) n_trees.*nested: n_trees is model\.n_trees"):
        build_params(SceneForestParams, {"n_trees": 3}, "forest")  # the old flat name says where it went


def test_params_round_trip_through_canonical_json():
    import json

    for cls, over in ((SceneForestParams, {"model": {"n_trees": 9, "class_weight": [1.0, 2.0]}, "ablations": ["no_balancing"]}),
                      (ScreeningParams, {"model": {"max_depth": 5}, "k_grid": [2, 4]})):
        p = build_params(cls, over, "x")
        again = build_params(cls, json.loads(canonical_json(p)), "x")
        assert again == p and canonical_json(again) == canonical_json(p)


def test_gripper_fills_gripper_fields_and_defaults():
    import dataclasses

    from graspforge.stages.common.gripper import FRANKA_PANDA

    wide = {**dataclasses.asdict(FRANKA_PANDA), "name": "wide", "max_opening_m": 0.12}
    r = build_params(RobustnessParams, {}, "robustness", gripper=wide)
    assert r.max_opening_m == pytest.approx(0.12)
    assert build_params(RobustnessParams, {"max_opening_m": 0.05}, "robustness", gripper=wide).max_opening_m == 0.05
    assert build_params(RobustnessParams, {}, "robustness").max_opening_m == RobustnessParams().max_opening_m
    g = build_params(GraspParams, {}, "grasps", gripper=wide)
    assert g.gripper.max_opening_m == pytest.approx(0.12) and g.gripper.name == "wide"


def test_dotted_set_and_deep_merge():
    assert dotted("forest.model.n_trees", 5) == {"forest": {"model": {"n_trees": 5}}}
    with pytest.raises(ValueError):
        dotted("forest", 5)
    catalog = {"forest": {"ablations": ["no_balancing"], "model": {"n_trees": 300, "max_depth": 9}}}
    got = merge(catalog, _parse_set(["forest.model.n_trees=5", "grasps.n_grasps=20", "forest.model.tau_p=0.5"]))
    assert got == {"forest": {"ablations": ["no_balancing"], "model": {"n_trees": 5, "max_depth": 9, "tau_p": 0.5}},
                   "grasps": {"n_grasps": 20}}
    assert catalog["forest"]["model"]["n_trees"] == 300  # inputs untouched
    with pytest.raises(SystemExit, match="STAGE.PARAM=VALUE"):
        _parse_set(["forest=3"])
