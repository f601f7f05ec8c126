"""Grasp coverage (stage ``grasp_coverage``): every usable object gets a row, the sampler's
counts add up, and an object without grasps gets the reason its geometry implies — checked
on analytic shapes whose outcome is known before sampling: a small box (graspable), a cube
wider than the Franka's 8 cm opening, and a thin-walled cup (graspable under A2 as revised:
its walls are pinched; under the rule as first written, first exit only with a 1 cm minimum,
it gets nothing and the reason says so)."""
from __future__ import annotations

import pytest
import trimesh

from graspforge.pipeline.catalog import Catalog
from graspforge.pipeline.runner import RunOptions, run_pipeline
from graspforge.stages.mesh.grasp_coverage import coverage_reason
from tests.helpers import write_catalog


def _cup(radius=0.03, height=0.08, wall=0.003) -> trimesh.Trimesh:
    """A tube with a bottom: walls 3 mm thick (a closed annulus), a 3 mm disc fitted inside
    its lower end, open at the top."""
    tube = trimesh.creation.annulus(r_min=radius - wall, r_max=radius, height=height, sections=48)
    bottom = trimesh.creation.cylinder(radius=radius - wall, height=wall, sections=48)
    bottom.apply_translation([0, 0, -0.5 * height + 0.5 * wall])
    return trimesh.util.concatenate([tube, bottom])


@pytest.fixture(scope="module")
def coverage(tmp_path_factory, cluster1):
    folder = tmp_path_factory.mktemp("coverage")
    shapes = {"box_small": trimesh.creation.box(extents=(0.04, 0.05, 0.06)),
              "box_wide": trimesh.creation.box(extents=(0.2, 0.2, 0.2)),
              "cup": _cup()}
    src = folder / "src"
    src.mkdir()
    files = {}
    for name, mesh in shapes.items():
        files[name] = src / f"{name}.obj"
        mesh.export(files[name])
    out = {}
    for rule, extra in (("revised", {}),
                        ("first", {"contact_rules": ["first_exit"], "min_contact_dist": 0.01})):
        path = write_catalog(folder / f"cat_{rule}", files,
                             params={"grasps": {"n_grasps": 30, "max_rounds": 2, **extra}})
        res = run_pipeline(path, folder / f"store_{rule}",
                           RunOptions(scheduler=cluster1, progress=False, only=["grasp_coverage"]))
        rows = Catalog(path, store=folder / f"store_{rule}").load("grasp_coverage").to_pylist()
        out[rule] = ({r["object_id"]: r for r in rows}, res)
    return out


def test_every_object_has_a_row_whose_counts_add_up(coverage):
    for rows, res in coverage.values():
        assert set(rows) == {"box_small", "box_wide", "cup"}
        for r in rows.values():
            assert r["drawn"] == (r["no_exit"] + r["too_wide"] + r["blocked"] + r["too_thin"]
                                  + r["outside_cone"] + r["antipodal"])
            assert r["n_sampled"] <= r["checked"] <= r["unique"] <= r["antipodal"]
            assert r["n_grasps"] == r["n_sampled"]  # no user grasps here
        assert res.manifest["dataset_stages"]["grasp_coverage"]["status"] == "ok"
    # two contact rules: two candidate pairs per draw
    assert coverage["revised"][0]["box_small"]["drawn"] == 2 * coverage["first"][0]["box_small"]["drawn"]


def test_the_reason_follows_the_geometry(coverage):
    rows, res = coverage["revised"]
    small, wide, cup = rows["box_small"], rows["box_wide"], rows["cup"]
    assert small["status"] == "few" and small["n_sampled"] == 30 and small["reason"].startswith("30 kept of")
    # every pair across a 20 cm cube is wider than the 8 cm opening
    assert wide["status"] == "none" and wide["n_sampled"] == 0
    assert wide["antipodal"] == 0 and wide["too_wide"] > 0.75 * wide["drawn"]  # a few pairs cut a corner
    assert wide["reason"].startswith("wider than the gripper's opening")
    # the cup's walls are pinched and the whole cup enclosed
    assert cup["n_sampled"] == 30
    assert sorted(res.manifest["objects_without_grasps"]) == ["box_wide"]
    # A2 as first written: every first-exit pair is the wall's thickness, < 1 cm
    rows, res = coverage["first"]
    cup = rows["cup"]
    assert cup["status"] == "none" and cup["too_thin"] > 0.5 * cup["drawn"]
    assert cup["reason"].startswith("only pairs closer than min_contact_dist")
    assert sorted(res.manifest["objects_without_grasps"]) == ["box_wide", "cup"]


def test_reasons_of_hand_made_counts():
    base = {"drawn": 100, "no_exit": 0, "too_thin": 0, "too_wide": 0, "blocked": 0, "outside_cone": 0,
            "antipodal": 0, "unique": 0, "checked": 0, "kept": 0}
    assert coverage_reason({**base, "no_exit": 100}).startswith("no ray through the surface")
    assert coverage_reason({**base, "blocked": 70, "too_thin": 30}).endswith("would start inside the body: 70 of 100 candidate pairs")
    assert coverage_reason({**base, "outside_cone": 60, "too_wide": 40}).startswith("no pair inside both friction cones: 60 of 100")
    collide = {**base, "antipodal": 40, "unique": 30, "checked": 30, "outside_cone": 60}
    assert coverage_reason(collide).startswith("every approach collides: 30 of 30")
    assert coverage_reason({**base, "drawn": 0}) == "no candidate was drawn"
    few = coverage_reason({**collide, "kept": 5})
    assert few.startswith("5 kept of 100 candidate pairs; lost: outside the friction cones 60, every approach collides 25")
