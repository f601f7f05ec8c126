"""The physics check (METHODS A6): analytic friction cases, failure modes, determinism, a real
run on one and two workers."""
from __future__ import annotations

import math

import numpy as np
import pyarrow as pa
import pytest

from graspforge.stages.common.gripper import FRANKA_PANDA
from graspforge.stages.common.physics import GraspSimulator, SimParams
from graspforge.stages.mesh.grasp_sim import GraspSimParams, select_grasps

from tests.helpers import dataset_files, write_catalog, ycb

G = 9.81
#: a 5 cm cube of 0.5 kg, grasped across its x faces from above (approach −z)
CUBE = [np.array([[x, y, z] for x in (-0.025, 0.025) for y in (-0.025, 0.025) for z in (-0.025, 0.025)])]
MASS, MU = 0.5, 0.5
#: the pad force at which friction just holds the weight: 2 μ F = m g
F_STAR = MASS * G / (2 * MU)
#: measured (python bench/bench_grasp_sim.py --threshold, bisection to 0.4 %): held still for
#: 1 s the cube slips at 0.997 F* and holds from 1.001 F* (analytic: 1); through the lift
#: (peak acceleration 0.2 g) it slips at 1.195 F* and holds from 1.198 F* (analytic:
#: 1 + a/g = 1.201). So MuJoCo's soft
#: contacts (solref 4 ms, elliptic cones, impratio 10, Newton to 1e-10) put the threshold within
#: 0.5 % of the analytic one; the test asserts at ×0.5 and ×2, far from it.
NO_SHAKE = dict(shake_translation_m=0.0, shake_rotation_rad=0.0, friction=MU)


def _sim(force: float, **kw) -> GraspSimulator:
    return GraspSimulator(CUBE, MASS, FRANKA_PANDA, SimParams(close_force_n=force, **{**NO_SHAKE, **kw}))


def test_box_holds_iff_friction_carries_its_weight():
    """2 μ F ≥ m g: at half the threshold force the cube slips out on the lift, at twice it
    holds (lift and hold, no shake) and barely moves in the hand."""
    low = _sim(0.5 * F_STAR).simulate([0, 0, 0], [1, 0, 0], [0, 0, -1])
    assert (low.success, low.failure_mode) == (False, "slipped")
    assert low.displacement_m > 0.05  # it fell out of the hand
    high = _sim(2.0 * F_STAR).simulate([0, 0, 0], [1, 0, 0], [0, 0, -1])
    assert (high.success, high.failure_mode) == (True, "none")
    assert high.displacement_m < 1e-3 and high.rotation_rad < 1e-2


def test_friction_scales_the_threshold():
    """The same force with μ halved is half the threshold again: it slips."""
    r = _sim(2.0 * F_STAR, friction=0.25 * MU).simulate([0, 0, 0], [1, 0, 0], [0, 0, -1])
    assert r.failure_mode == "slipped"


def test_missed_and_collision():
    sim = GraspSimulator(CUBE, MASS, FRANKA_PANDA, SimParams())
    miss = sim.simulate([0.0, 0.2, 0.0], [1, 0, 0], [0, 0, -1])  # pads close on air
    assert (miss.success, miss.failure_mode) == (False, "missed") and math.isnan(miss.displacement_m)
    # the pad at −x starts inside the cube
    hit = sim.simulate([0.03, 0.0, 0.0], [1, 0, 0], [0, 0, -1])
    assert (hit.success, hit.failure_mode) == (False, "collision")
    # approach +z from below with the centre 2 cm up: the palm (3–5 cm behind the centre)
    # starts 1.5 cm inside the cube, the pads outside it
    palm = sim.simulate([0.0, 0.0, 0.02], [1, 0, 0], [0, 0, 1])
    assert palm.failure_mode == "collision"
    ok = sim.simulate([0.0, 0.0, 0.0], [1, 0, 0], [0, 0, -1])  # full protocol, shake included
    assert ok.success and ok.failure_mode == "none"


def test_results_do_not_depend_on_order_or_repetition():
    sim = GraspSimulator(CUBE, MASS, FRANKA_PANDA, SimParams())
    poses = [([0, 0, 0], [1, 0, 0], [0, 0, -1]), ([0, 0.2, 0], [1, 0, 0], [0, 0, -1]),
             ([0.0, 0.012, 0.0], [1, 0, 0], [0, 0, -1])]
    first = [sim.simulate(*p) for p in poses]
    again = [GraspSimulator(CUBE, MASS, FRANKA_PANDA, SimParams()).simulate(*p) for p in reversed(poses)][::-1]
    assert [repr(r) for r in first] == [repr(r) for r in again]


def test_sample_keeps_user_grasps_and_grows_by_prefix():
    ids = np.arange(1, 41, dtype=np.int64) * 7919
    origin = ["antipodal"] * 38 + ["planner", "planner"]
    t = pa.table({"grasp_id": ids, "origin": origin})
    five, ten = select_grasps(t, 5), select_grasps(t, 10)
    assert {38, 39} <= set(five) and len(five) == 7 and set(five) <= set(ten) and len(ten) == 12
    assert list(five) == sorted(five)
    assert len(select_grasps(t, 100)) == 40
    with pytest.raises(ValueError, match="n_per_object"):
        GraspSimParams(n_per_object=-1)


def _catalog(folder):
    import pyarrow.parquet as pq
    import yaml

    path = write_catalog(folder, {"061_foam_brick": ycb("061_foam_brick"), "055_baseball": ycb("055_baseball")},
                         params={"grasps": {"n_grasps": 12},
                                 # coarser (faster) CoACD than the defaults: this test is about identity
                                 "convex_parts": {"enabled": True, "preprocess_resolution": 30},
                                 "grasp_sim": {"n_per_object": 4}},
                         masses={"061_foam_brick": 0.028})
    pq.write_table(pa.table({"object_id": ["061_foam_brick"], "center": [[-0.0183, 0.0172, 0.0253]],
                             "axis": [[1.0, 0.0, 0.0]], "width": [0.053]}), folder / "user.parquet")
    cat = yaml.safe_load(path.read_text())
    cat["sources"]["planner"] = {"kind": "grasps", "path": "user.parquet"}
    path.write_text(yaml.safe_dump(cat, sort_keys=False))
    return path


def test_pipeline_one_and_two_workers_identical(tmp_path, cluster1, cluster2):
    """A real run (CoACD parts, then the sim of 4 sampled grasps per object plus the user grasp)
    on one and on two workers writes identical convex_parts and grasp_sim bytes."""
    from graspforge.pipeline.catalog import Catalog
    from graspforge.pipeline.runner import RunOptions, run_pipeline

    path = _catalog(tmp_path / "c")
    out = {}
    for n, sched in (("one", cluster1), ("two", cluster2)):
        run_pipeline(path, tmp_path / n, RunOptions(scheduler=sched, progress=False, batch_size=1,
                                                    only=["grasp_sim", "robustness"]))
        out[n] = {k: v for k, v in dataset_files(tmp_path / n).items()
                  if k.startswith(("grasp_sim/", "convex_parts/"))}
    assert out["one"] and out["one"] == out["two"]
    sim = Catalog(path, store=tmp_path / "one").load("grasp_sim", as_pandas=True)
    assert len(sim) == 9 and (sim.origin == "planner").sum() == 1
    assert set(sim.failure_mode) <= {"none", "collision", "missed", "slipped", "dropped"}
    assert sim.success.equals(sim.failure_mode == "none")
    assert np.allclose(sim.mass_kg[sim.object_id == "061_foam_brick"], 0.028)
    closed = sim.failure_mode.isin(["none", "slipped", "dropped"])
    assert sim.displacement_m[closed].notna().all() and sim.displacement_m[~closed].isna().all()
    page = (tmp_path / "one" / "report.html")
    from graspforge.report.html import build_report

    html = build_report(tmp_path / "one", out=page).read_text()
    assert 'id="physics"' in html and "ROC-AUC of PFC for sim success" in html


def test_switch_off_runs_nothing():
    """Disabled (the default), convex_parts runs no CoACD and grasp_sim writes no rows."""
    import trimesh

    from graspforge.stages.mesh.convex_parts import ConvexPartsParams
    from graspforge.stages.mesh.convex_parts import run as parts_run
    from graspforge.stages.mesh.grasp_sim import run as sim_run

    class E:
        entry_id = "cube"

    out = parts_run(E(), trimesh.creation.box(extents=(0.05, 0.05, 0.05)), params=ConvexPartsParams())
    assert out.table.num_rows == 0 and len(out.arrays["offsets"]) == 1
    grasps = pa.table({"grasp_id": [1], "origin": ["antipodal"]})
    assert sim_run(None, [], grasps, FRANKA_PANDA, params=GraspSimParams()).num_rows == 0
