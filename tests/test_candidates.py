"""Grasp candidates (METHODS B2) on closed-form frames."""
from __future__ import annotations

import numpy as np
import pytest

from graspforge.schemas import CANDIDATES
from graspforge.stages.common.randomness import hash_ids
from graspforge.stages.common.tables import column_vec3
from graspforge.stages.scene.candidates import CandidateParams, generate_candidates, make_candidates

from ._synthetic import scene_frame, top_down

SHAPE = (240, 320)
SPHERES = [((0.45, 0.05, 0.04), 0.04), ((0.58, -0.05, 0.03), 0.03)]
BOXES = [(0.40, 0.46, -0.10, -0.04, 0.05)]


def run(frame, params=CandidateParams(), seed=0):
    return generate_candidates(frame, params=params, rng=np.random.default_rng(seed))


def arr(tab, name):
    return np.asarray(tab.column(name).to_numpy())


@pytest.mark.parametrize("masks", [True, False])
@pytest.mark.parametrize("tilt", [0.0, 0.25])
def test_candidates_on_foreground_in_workspace_ranked(masks, tilt):
    fr = scene_frame(SHAPE, spheres=SPHERES, boxes=BOXES, masks=masks, T=top_down(tilt_rad=tilt))
    p = CandidateParams(n_candidates=40)
    tab = run(fr, p)
    assert tab.schema.equals(CANDIDATES.schema)
    n = tab.num_rows
    assert 10 <= n <= 40
    u, v = arr(tab, "u").astype(int), arr(tab, "v").astype(int)
    # foreground
    if masks:
        assert np.all(fr.masks[v, u] > 0)
        np.testing.assert_array_equal(arr(tab, "object_index"), fr.masks[v, u])
    else:
        np.testing.assert_array_equal(arr(tab, "object_index"), -1)
    K, T = fr.K, fr.cam_to_base
    z = fr.depth[v, u].astype(np.float64)
    surf = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], 1)
    surf_b = surf @ T[:3, :3].T + T[:3, 3]
    assert np.all(surf_b[:, 2] > p.min_height_m)  # above the table (z = 0)
    # geometry: top-down approach, unit axis perpendicular to it, centre grasp_depth_m below the
    # surface but no lower than min_center_height_m (= fingertips 0.015 m + 5 mm) above the table
    a, x, c = (column_vec3(tab, k) for k in ("approach", "axis", "center"))
    ab, xb, cb = (column_vec3(tab, k) for k in ("approach_base", "axis_base", "center_base"))
    np.testing.assert_allclose(ab, np.broadcast_to([0.0, 0.0, -1.0], ab.shape), atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(x, axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(np.sum(a * x, 1), 0.0, atol=1e-12)
    assert p.grasp_depth_m == 0.02 and p.min_center_height_m == pytest.approx(0.02)
    d = np.clip(surf_b[:, 2] - p.min_center_height_m, 0.0, p.grasp_depth_m)
    assert np.any(d < p.grasp_depth_m) and np.any(d == p.grasp_depth_m)  # both cases occur
    np.testing.assert_allclose(c, surf + d[:, None] * a, atol=1e-9)
    np.testing.assert_allclose(cb, c @ T[:3, :3].T + T[:3, 3], atol=1e-12)
    np.testing.assert_allclose(xb, x @ T[:3, :3].T, atol=1e-12)
    np.testing.assert_allclose(cb[:, 2], np.maximum(surf_b[:, 2] - p.grasp_depth_m,
                                                    np.minimum(surf_b[:, 2], 0.02)), atol=1e-9)
    # workspace
    assert np.all((cb[:, 0] >= 0.2) & (cb[:, 0] <= 0.8) & (cb[:, 1] >= -0.4) & (cb[:, 1] <= 0.4))
    assert np.all((cb[:, 2] >= -0.02) & (cb[:, 2] <= 0.4))
    # discrete angles and openings
    ang = arr(tab, "angle")
    k = ang / (np.pi / p.n_angles)
    np.testing.assert_allclose(k, np.rint(k), atol=1e-9)
    assert set(np.round(arr(tab, "opening"), 9)) <= set(p.openings)
    # rank order, NMS, ids
    s = arr(tab, "score")
    assert np.all(np.diff(s) <= 0)
    np.testing.assert_array_equal(arr(tab, "index"), np.arange(n))
    ids = arr(tab, "candidate_id")
    assert len(set(ids)) == n
    np.testing.assert_array_equal(ids, hash_ids(fr.frame_id, "candidate", np.arange(n)))
    uf, vf = arr(tab, "u"), arr(tab, "v")
    d = np.hypot(uf[:, None] - uf[None], vf[:, None] - vf[None])
    da = np.abs(ang[:, None] - ang[None]) % np.pi
    da = np.minimum(da, np.pi - da)
    close = (d <= p.nms_radius_px) & (da < p.nms_angle_tol_rad)
    np.fill_diagonal(close, False)
    assert not close.any()


def test_deterministic_and_stable_ids():
    fr = scene_frame(SHAPE, spheres=SPHERES, boxes=BOXES)
    a, b = run(fr, seed=3), run(fr, seed=3)
    assert a.equals(b)
    # ids depend on (frame id, rank) only
    other = run(scene_frame(SHAPE, spheres=SPHERES, frame_id="other"))
    assert not set(arr(a, "candidate_id")) & set(arr(other, "candidate_id"))


def passing(tab, p=CandidateParams()):
    """Rows that pass every test (the failure penalty dominates the other score terms)."""
    return arr(tab, "score") > -0.5 * p.failure_penalty


def test_face_to_face_candidates_rank_first():
    # one 3 cm box: the best candidates close across it with both jaws beyond its edges
    fr = scene_frame(SHAPE, boxes=[(0.485, 0.515, -0.05, 0.05, 0.05)])
    tab = run(fr, CandidateParams(n_candidates=20))
    xb = column_vec3(tab, "axis_base")
    ok = passing(tab)
    assert ok[:3].all() and ok.sum() >= 3
    assert np.all(np.abs(xb[ok, 0]) > 0.9)  # closing along the narrow x side
    # 3 cm + 2 x 5 mm clearance (+ centring, run-end resolution): the 6 cm opening
    np.testing.assert_array_equal(arr(tab, "opening")[ok], 0.06)
    assert np.all(arr(tab, "score")[~ok] < arr(tab, "score")[ok].min() - 2.0)


def test_corner_cuts_lose_to_faces():
    # a 6 x 16 cm box: only lines across its 6 cm faces are antipodal and fit the opening;
    # lines across a corner (both jaws off the box, normals 90 degrees apart) must fail
    fr = scene_frame(SHAPE, boxes=[(0.47, 0.53, -0.08, 0.08, 0.05)])
    p = CandidateParams(n_candidates=60)
    tab = run(fr, p)
    xb = column_vec3(tab, "axis_base")
    ok = passing(tab, p)
    assert ok.sum() >= 5 and ok[:5].all()
    assert np.all(np.abs(xb[ok, 0]) > 0.9)
    np.testing.assert_array_equal(arr(tab, "opening")[ok], 0.08)
    diag = np.abs(np.abs(xb[:, 0]) - np.sqrt(0.5)) < 1e-6
    assert diag.any() and not ok[diag].any()
    # wider than the largest opening in every direction: nothing passes
    big = run(scene_frame(SHAPE, boxes=[(0.44, 0.56, -0.06, 0.06, 0.05)]), p)
    assert big.num_rows > 0 and not passing(big, p).any()


def test_opening_is_smallest_that_clears_the_run():
    p = CandidateParams(n_candidates=5)
    for width, want in ((0.02, 0.04), (0.04, 0.06), (0.06, 0.08)):
        fr = scene_frame(SHAPE, boxes=[(0.5 - width / 2, 0.5 + width / 2, -0.05, 0.05, 0.05)])
        tab = run(fr, p)
        ok = passing(tab, p)
        assert ok[0], width
        assert arr(tab, "opening")[0] == want, width


def test_grasp_depth_clamped_above_the_table():
    p = CandidateParams(n_candidates=5)
    for height, want in ((0.05, 0.03), (0.03, 0.02), (0.015, 0.015)):
        fr = scene_frame(SHAPE, boxes=[(0.485, 0.515, -0.05, 0.05, height)])
        cb = column_vec3(run(fr, p), "center_base")
        np.testing.assert_allclose(cb[:, 2], want, atol=1e-6)


def test_neighbours_block_the_jaws():
    # a 3 cm box with a taller box 1 cm beside it along x: closing along x puts a finger on the
    # neighbour; closing along y (across the 4 cm side) is clear of it
    target = (0.485, 0.515, -0.02, 0.02, 0.04)
    fr = scene_frame(SHAPE, boxes=[target, (0.525, 0.56, -0.05, 0.05, 0.06)])
    tab = run(fr, CandidateParams(n_candidates=40))
    on_target = arr(tab, "object_index") == 1
    ok = passing(tab) & on_target
    xb = column_vec3(tab, "axis_base")
    assert ok.any() and np.all(np.abs(xb[ok, 1]) > 0.9)
    along_x = on_target & (np.abs(xb[:, 0]) > 0.9)
    assert along_x.any() and not passing(tab)[along_x].any()


def test_workspace_and_empty_frames():
    fr = scene_frame(SHAPE, spheres=SPHERES)
    # a workspace that holds only the first sphere (x < 0.5)
    tab = run(fr, CandidateParams(workspace_x=(0.2, 0.5)))
    assert tab.num_rows > 0 and np.all(column_vec3(tab, "center_base")[:, 0] <= 0.5)
    assert set(arr(tab, "object_index")) == {1}
    empty = run(scene_frame(SHAPE))  # just the table
    assert empty.num_rows == 0 and empty.schema.equals(CANDIDATES.schema)
    assert run(fr, CandidateParams(n_candidates=3)).num_rows == 3


def test_make_candidates_matches_generated():
    fr = scene_frame(SHAPE, spheres=SPHERES)
    p = CandidateParams(n_candidates=5)
    tab = run(fr, p)
    again = make_candidates(fr, arr(tab, "u"), arr(tab, "v"), arr(tab, "angle"),
                            arr(tab, "opening"), grasp_depth_m=p.grasp_depth_m,
                            min_center_height_m=p.min_center_height_m, score=arr(tab, "score"))
    # the segmentation columns are generate_candidates' own (make_candidates does not segment)
    own = ["instance", "valid_depth_fraction"]
    assert again.drop_columns(own).equals(tab.drop_columns(own))
    # the defaults: a plain 1 cm offset below the surface, no clamp
    plain = make_candidates(fr, arr(tab, "u"), arr(tab, "v"), arr(tab, "angle"), 0.04)
    drop = column_vec3(tab, "center_base")[:, 2] - column_vec3(plain, "center_base")[:, 2]
    d = np.clip(column_vec3(plain, "center_base")[:, 2] + 0.01 - p.min_center_height_m, 0.0,
                p.grasp_depth_m)
    np.testing.assert_allclose(drop, 0.01 - d, atol=1e-12)


def test_params_validated():
    with pytest.raises(ValueError):
        CandidateParams(openings=())
    with pytest.raises(ValueError):
        CandidateParams(workspace_x=(0.5, 0.2))
    with pytest.raises(ValueError):
        CandidateParams(n_candidates=0)
    with pytest.raises(ValueError):
        CandidateParams(line_step_m=0.0)
    with pytest.raises(ValueError):
        CandidateParams(gripper={"max_opening_m": 0.08})
    assert CandidateParams().fingertip_beyond_center_m == 0.015  # the Franka hand's
