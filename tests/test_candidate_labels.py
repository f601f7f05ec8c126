"""Feasibility labels of scene candidates (METHODS B5) on hand-built scenes."""
import math

import numpy as np
import pyarrow as pa
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from graspforge.schemas import CANDIDATE_LABELS, CANDIDATES
from graspforge.stages.scene.candidate_labels import LabelParams, label_candidates
from graspforge.stages.common.errors import BadInput
from graspforge.stages.scene.rgbd import Frame, Layout, SceneObject
from graspforge.stages.scene.render import RenderParams, render_scene
from graspforge.stages.mesh.robustness import RobustnessParams, label_robustness

LAYOUT = Layout(table_z=0.0, bin_center=np.array([0.5, 0.0]), bin_inner=np.array([0.3, 0.4]),
                bin_height=0.12, bin_wall=0.01)
BOX = trimesh.creation.box(extents=(0.05, 0.05, 0.05))
MESHES = {"box": BOX, "flat": trimesh.creation.box(extents=(0.05, 0.05, 0.02))}
DOWN = (0.0, 0.0, -1.0)


def pose(xyz, yaw=0.0, rotvec=None):
    p = np.eye(4)
    p[:3, :3] = Rotation.from_rotvec(rotvec if rotvec is not None else [0, 0, yaw]).as_matrix()
    p[:3, 3] = xyz
    return p


def frame(objects, layout=LAYOUT, fid="f0"):
    return Frame(fid, np.zeros((4, 4, 3), np.uint8), np.zeros((4, 4), np.float32), np.eye(3),
                 np.eye(4), np.zeros((4, 4), np.int16) if objects else None,
                 [SceneObject(o, p) for o, p in objects], layout)


def cands(rows, fid="f0"):
    """CANDIDATES rows from (center, axis, approach, opening, object_index[, candidate_id])."""
    n = len(rows)
    c = np.array([r[0] for r in rows], float).reshape(n, 3)
    v = np.array([r[1] for r in rows], float).reshape(n, 3)
    a = np.array([r[2] for r in rows], float).reshape(n, 3)
    ids = [r[5] if len(r) > 5 else 1000 + i for i, r in enumerate(rows)]
    v3 = lambda x: pa.FixedSizeListArray.from_arrays(pa.array(x.reshape(-1)), 3)  # noqa: E731
    cols = {"candidate_id": pa.array(ids, pa.int64()), "frame_id": pa.array([fid] * n),
            "index": pa.array(range(n), pa.int32()), "u": pa.array(np.zeros(n)),
            "v": pa.array(np.zeros(n)), "angle": pa.array(np.zeros(n)),
            "opening": pa.array([r[3] for r in rows], pa.float64()),
            "center": v3(c), "axis": v3(v), "approach": v3(a),
            "center_base": v3(c), "axis_base": v3(v), "approach_base": v3(a),
            "object_index": pa.array([r[4] for r in rows], pa.int32()),
            "score": pa.array(np.ones(n)),
            "instance": pa.array([max(r[4], 0) for r in rows], pa.int32()),
            "valid_depth_fraction": pa.array(np.ones(n))}
    return pa.Table.from_pydict(cols, schema=CANDIDATES.schema)


def run(fr, tbl, seed=0, **kw):
    out = label_candidates(fr, tbl, MESHES, params=LabelParams(**kw),
                           rng=np.random.default_rng(seed))
    assert out.schema == CANDIDATE_LABELS.schema
    assert out.column("candidate_id").to_pylist() == tbl.column("candidate_id").to_pylist()
    return out.to_pylist()


TOP = ((0.5, 0.0, 0.025), (1, 0, 0), DOWN, 0.07, 1)  # top-down, across the x faces


def test_unobstructed_box_is_feasible():
    [r] = run(frame([("box", pose((0.5, 0, 0.025)))]), cands([TOP]))
    assert r["object_id"] == "box" and r["n_samples"] == 100
    assert r["pfc"] > 0.9
    assert r["collision_free"] and r["reachable"] and r["feasible"]


def test_neighbour_under_a_finger_collides_but_pfc_stays_high():
    alone = run(frame([("box", pose((0.5, 0, 0.025)))]), cands([TOP]))[0]
    # neighbour 1.5 cm to the +x side (x 0.540..0.590): the +x finger (x 0.535..0.545) hits it
    [r] = run(frame([("box", pose((0.5, 0, 0.025))), ("box", pose((0.565, 0, 0.025)))]),
              cands([TOP]))
    assert not r["collision_free"] and not r["feasible"]
    assert r["pfc"] == alone["pfc"] > 0.9  # robustness only sees the target
    # a narrower opening clears it (fingers at the candidate's opening) ...
    narrow = ((0.5, 0.0, 0.025), (1, 0, 0), DOWN, 0.054, 1)
    r2 = run(frame([("box", pose((0.5, 0, 0.025))), ("box", pose((0.565, 0, 0.025)))]),
             cands([narrow]))[0]
    assert r2["collision_free"] and r2["feasible"]
    # ... but not with finger_opening="max", and not narrower than the box itself
    r3 = run(frame([("box", pose((0.5, 0, 0.025))), ("box", pose((0.565, 0, 0.025)))]),
             cands([narrow]), finger_opening="max")[0]
    assert not r3["collision_free"]
    tight = ((0.5, 0.0, 0.025), (1, 0, 0), DOWN, 0.04, 1)
    assert not run(frame([("box", pose((0.5, 0, 0.025)))]), cands([tight]))[0]["collision_free"]


def test_candidate_off_every_object_has_no_target():
    [r] = run(frame([("box", pose((0.5, 0, 0.025)))]),
              cands([((0.5, 0.12, 0.025), (1, 0, 0), DOWN, 0.07, 0)]))
    assert r["object_id"] is None and r["pfc"] is None and r["n_samples"] is None
    assert r["collision_free"] and r["reachable"] and not r["feasible"]


def test_bin_wall_and_table_collide():
    # box 5 mm from the -x wall (inner face at x = 0.35): the -x finger and the palm hit it
    [w] = run(frame([("box", pose((0.38, 0, 0.025)))]),
              cands([((0.38, 0.0, 0.025), (1, 0, 0), DOWN, 0.07, 1)]))
    assert w["pfc"] > 0.9 and not w["collision_free"] and not w["feasible"]
    # grasping along y keeps the fingers off the wall (the palm is only 6 cm deep along x)
    [ok] = run(frame([("box", pose((0.385, 0, 0.025)))]),
               cands([((0.385, 0.0, 0.025), (0, 1, 0), DOWN, 0.07, 1)]))
    assert ok["collision_free"]
    # a 2 cm high box grasped at its centre: fingertips 1.5 cm below the centre go into the table
    [t] = run(frame([("flat", pose((0.5, 0, 0.01)))]),
              cands([((0.5, 0.0, 0.01), (1, 0, 0), DOWN, 0.07, 1)]))
    assert not t["collision_free"]
    # fingertips resting exactly on the table top are touching, not colliding
    [touch] = run(frame([("flat", pose((0.5, 0, 0.01)))]),
                  cands([((0.5, 0.0, 0.015), (1, 0, 0), DOWN, 0.07, 1)]))
    assert touch["collision_free"]


def test_reach_distance_and_tilt():
    far = Layout(0.0, np.array([1.0, 0.0]), np.array([0.3, 0.4]), 0.12, 0.01)
    [r] = run(frame([("box", pose((1.0, 0, 0.025)))], layout=far),
              cands([((1.0, 0.0, 0.025), (1, 0, 0), DOWN, 0.07, 1)]))
    assert r["pfc"] > 0.9 and r["collision_free"] and not r["reachable"] and not r["feasible"]
    fr = frame([("box", pose((0.5, 0, 0.025)))])
    out = run(fr, cands([((0.5, 0.0, 0.025), (1, 0, 0),
                          (0, math.sin(th), -math.cos(th)), 0.07, 1) for th in (0.5, 1.0)]))
    assert out[0]["reachable"] and not out[1]["reachable"] and not out[1]["feasible"]
    tilted = cands([((0.5, 0.0, 0.025), (1, 0, 0), (0, math.sin(0.5), -math.cos(0.5)), 0.07, 1)])
    assert not run(fr, tilted, max_tilt_rad=0.4)[0]["reachable"]
    assert run(fr, cands([TOP]), reach_max_m=0.45)[0]["reachable"] is False


def test_pfc_is_invariant_to_object_placement():
    # an off-centre, tilted line: about the friction cone edge, so pfc is neither 0 nor 1
    th = math.atan(0.45)
    c_o = np.array([0.004, -0.006, 0.003])
    v_o = np.array([math.cos(th), 0.0, math.sin(th)])
    a_o = np.cross(v_o, [0, 1, 0])
    a_o *= -np.sign(a_o[2])
    res = []
    for p in (pose((0.5, 0, 0.025)), pose((0.45, 0.06, 0.04), rotvec=[0.3, -0.2, 1.9])):
        r, t = p[:3, :3], p[:3, 3]
        row = (r @ c_o + t, r @ v_o, r @ a_o, 0.07, 1, 77)
        res.append(run(frame([("box", p)]), cands([row]), seed=3)[0]["pfc"])
    assert res[0] == res[1]
    assert 0.1 < res[0] < 0.95
    # and it equals the mesh-half label of the same object-frame line with the same stream
    g = pa.table({"grasp_id": pa.array([77], pa.int64()), "object_id": ["box"],
                  "center": [c_o.tolist()], "axis": [v_o.tolist()]})
    seed = int(np.random.default_rng(3).integers(0, 2**63))
    ref = label_robustness(BOX, g, params=RobustnessParams(), rng=np.random.default_rng(seed))
    assert ref.column("pfc")[0].as_py() == res[0]


def test_deterministic_and_order_independent():
    fr = frame([("box", pose((0.5, 0, 0.025))), ("box", pose((0.58, 0.1, 0.025), yaw=0.4))])
    th = math.atan(0.5)
    rows = [((0.5, 0.0, 0.025), (math.cos(th), math.sin(th), 0), DOWN, 0.07, 1, 5),
            ((0.58, 0.1, 0.025), (1, 0, 0), DOWN, 0.075, 2, 6),
            ((0.5, 0.003, 0.02), (0, 1, 0), DOWN, 0.07, 1, 7),
            ((0.3, 0.1, 0.02), (1, 0, 0), DOWN, 0.07, 0, 8)]
    a = run(fr, cands(rows), seed=9)
    assert a == run(fr, cands(rows), seed=9)
    b = run(fr, cands(rows[::-1]), seed=9)
    assert a == b[::-1]
    # labels of the target-1 candidates do not depend on what else is labelled with them
    assert run(fr, cands(rows[:1]), seed=9)[0] == a[0]


def test_real_frame_and_bad_input():
    tbl = cands([((0.5, 0.0, 0.025), (1, 0, 0), DOWN, 0.07, -1)])
    [r] = run(frame([], layout=None), tbl)
    assert r["pfc"] is None and r["collision_free"] is None and r["reachable"]
    assert not r["feasible"]
    [r] = run(frame([], layout=LAYOUT), tbl)
    assert r["collision_free"] and not r["feasible"]
    with pytest.raises(BadInput):
        run(frame([("box", pose((0.5, 0, 0.025)))]),
            cands([((0.5, 0.0, 0.025), (1, 0, 0), DOWN, 0.07, 2)]))
    with pytest.raises(BadInput):
        run(frame([("box", pose((0.5, 0, 0.025)))], fid="other"), cands([TOP]))
    with pytest.raises(BadInput):
        label_candidates(frame([("nomesh", pose((0.5, 0, 0.025)))]), cands([TOP]), MESHES,
                         rng=np.random.default_rng(0))
    with pytest.raises(ValueError):
        LabelParams(robustness=RobustnessParams(max_opening_m=0.1))
    assert run(frame([("box", pose((0.5, 0, 0.025)))]), cands([]), ) == []


def _with_distractor(code, x, y, sx, sy, h, layout=LAYOUT):
    return Layout(layout.table_z, layout.bin_center, layout.bin_inner, layout.bin_height,
                  layout.bin_wall, distractor=(code, x, y, sx, sy, h))


def test_distractor_is_an_obstacle():
    # a turntable (r = 0.12 m, top 0.08 m) beside the bin (outer +x wall face at x = 0.66)
    tt = _with_distractor(1, 0.80, 0.0, 0.24, 0.24, 0.08)
    on_top = ((0.80, 0.0, 0.07), (1, 0, 0), DOWN, 0.07, 0)  # 1 cm below its top surface
    assert not run(frame([], layout=tt), cands([on_top]))[0]["collision_free"]
    assert run(frame([], layout=LAYOUT), cands([on_top]))[0]["collision_free"]
    # above its top: free; it is a cylinder, not its bounding box: fingers dipping beside it at
    # 45 degrees (0.145 m from its axis, inside the square) are free, at 0.10 m they hit it
    above = ((0.80, 0.0, 0.096), (1, 0, 0), DOWN, 0.07, 0)
    diag = np.array([-1.0, 1.0, 0.0]) / math.sqrt(2)
    out = run(frame([], layout=tt), cands([
        above,
        ((0.80 + 0.145 / math.sqrt(2), 0.145 / math.sqrt(2), 0.06), diag, DOWN, 0.01, 0),
        ((0.80 + 0.10 / math.sqrt(2), 0.10 / math.sqrt(2), 0.06), diag, DOWN, 0.01, 0)]))
    assert [r["collision_free"] for r in out] == [True, True, False]
    # a robot base column (x 0.785..0.935, 0.35 m tall) beside a box on a table without bin
    # (the palm would reach the bin wall otherwise): grasping the box across x puts the +x
    # finger into the column, across y the gripper stays clear of it
    table_only = Layout(0.0, LAYOUT.bin_center, LAYOUT.bin_inner, 0.0, LAYOUT.bin_wall)
    rb = _with_distractor(2, 0.86, 0.0, 0.15, 0.15, 0.35, layout=table_only)
    box = [("box", pose((0.745, 0, 0.025)))]
    across_x = ((0.745, 0.0, 0.025), (1, 0, 0), DOWN, 0.07, 1)
    across_y = ((0.745, 0.0, 0.025), (0, 1, 0), DOWN, 0.07, 1)
    hit, clear = run(frame(box, layout=rb), cands([across_x, across_y]))
    assert not hit["collision_free"] and not hit["feasible"] and hit["pfc"] > 0.9
    assert clear["collision_free"]
    assert run(frame(box, layout=table_only), cands([across_x]))[0]["collision_free"]


def test_tabletop_layout_has_no_walls():
    # the box 5 mm from where the -x wall would be (see test_bin_wall_and_table_collide)
    near_wall = cands([((0.38, 0.0, 0.025), (1, 0, 0), DOWN, 0.07, 1)])
    tabletop = Layout(0.0, LAYOUT.bin_center, LAYOUT.bin_inner, 0.0, LAYOUT.bin_wall)
    assert not run(frame([("box", pose((0.38, 0, 0.025)))]), near_wall)[0]["collision_free"]
    assert run(frame([("box", pose((0.38, 0, 0.025)))], layout=tabletop),
               near_wall)[0]["collision_free"]


def test_candidate_on_a_rendered_turntable_top_collides():
    meshes = {"box": BOX}
    p = RenderParams(width=320, height=240, fx=300.0, fy=300.0, distractor="turntable",
                     noise_a=0.0, noise_b=0.0, edge_hole_prob=0.0, reflective_hole_prob=0.0,
                     color_noise=0.0)
    f = render_scene(meshes, scene_id="tt", params=p, rng=np.random.default_rng(0))
    code, x, y, _, _, hgt = f.layout.distractor
    assert code == 1 and len(f.objects) == 1
    # a pixel of the turntable top: back-project every pixel with K and cam_to_base
    h, w = f.depth.shape
    uu, vv = np.meshgrid(np.arange(w, dtype=float), np.arange(h, dtype=float))
    pc = np.stack([(uu - f.K[0, 2]) / f.K[0, 0], (vv - f.K[1, 2]) / f.K[1, 1],
                   np.ones_like(uu)], axis=-1) * f.depth[..., None]
    P = pc @ f.cam_to_base[:3, :3].T + f.cam_to_base[:3, 3]
    top = (np.abs(P[..., 2] - hgt) < 1e-6) & (np.hypot(P[..., 0] - x, P[..., 1] - y) < 0.08)
    assert top.sum() > 50 and (f.masks[top] == 0).all()
    hits = np.argwhere(top)
    iv, iu = hits[len(hits) // 2]
    centre = P[iv, iu] - np.array([0.0, 0.0, 0.01])  # 1 cm below the surface, top-down
    tbl = cands([(tuple(centre), (1, 0, 0), DOWN, 0.05, int(f.masks[iv, iu]))], fid="tt")
    [r] = label_candidates(f, tbl, meshes, rng=np.random.default_rng(0)).to_pylist()
    assert r["object_id"] is None and r["collision_free"] is False and not r["feasible"]
    # the same candidate without the distractor in the layout is free
    f.layout = Layout(f.layout.table_z, f.layout.bin_center, f.layout.bin_inner,
                      f.layout.bin_height, f.layout.bin_wall)
    [r] = label_candidates(f, tbl, meshes, rng=np.random.default_rng(0)).to_pylist()
    assert r["collision_free"] is True
