"""Support surface, workspace, depth segments and frame diagnostics on closed-form frames.

The hard case of real frames, built exactly: a plate taller than the table (a robot's turntable)
that covers MORE of the image than the table itself, so "the largest plane" is the wrong answer.
"""
from __future__ import annotations

import numpy as np
import pytest

from graspforge.stages.scene.candidates import CandidateParams, generate_candidates, prepare
from graspforge.stages.scene.captures import fit_plane
from graspforge.stages.scene.frame_diagnostics import DiagnosticsParams, diagnose_frame
from graspforge.stages.scene.render import backproject
from graspforge.stages.scene.support import (
    SupportParams,
    base_from_plane,
    find_support,
    frame_with_support,
    heights,
    support_region,
)

from ._synthetic import scene_frame, top_down

SHAPE = (240, 320)
SPHERES = [((0.30, 0.08, 0.035), 0.035), ((0.33, -0.10, 0.03), 0.03), ((0.22, -0.02, 0.03), 0.03)]
PLATE = (0.42, 1.2, -1.0, 1.0, 0.08)  # x0, x1, y0, y1, height: a turntable running off the image


def _frames(**kw):
    """The same geometry with and without masks (the masked one is the ground truth)."""
    truth = scene_frame(SHAPE, spheres=SPHERES, boxes=[PLATE], masks=True, layout=False, **kw)
    real = scene_frame(SHAPE, spheres=SPHERES, boxes=[PLATE], masks=False, layout=False, **kw)
    return truth, real


def _table_plane_cam(T):
    """The table z = 0 in camera coordinates, normal toward the camera: (n, d)."""
    n = T[:3, :3].T @ np.array([0.0, 0.0, 1.0])
    d = -n @ (T[:3, :3].T @ (-T[:3, 3]))  # plane through the base origin... shifted below
    # the base point (x, y, 0) below the camera: p_cam = R^T (p_base - t)
    p0 = T[:3, :3].T @ (np.array([T[0, 3], T[1, 3], 0.0]) - T[:3, 3])
    d = -float(n @ p0)
    return (n, d) if d > 0 else (-n, -d)


@pytest.mark.parametrize("tilt", [0.0, 0.3])
def test_the_plate_is_the_largest_plane_but_the_table_is_the_support(tilt):
    truth, fr = _frames(T=top_down(tilt_rad=tilt))
    pts = backproject(fr.depth, fr.K).reshape(-1, 3)
    pts = pts[np.isfinite(pts).all(1)]
    # the old rule (dominant plane) lands on the plate: this case does discriminate
    n0, d0, _ = fit_plane(pts, np.random.default_rng(0))
    n_true, d_true = _table_plane_cam(fr.cam_to_base)
    assert abs(d0 - d_true) > 0.05
    s = find_support(fr.depth, fr.K, np.random.default_rng(0))
    assert s is not None
    n, d = s.plane[:3], s.plane[3]
    assert np.degrees(np.arccos(min(1.0, n @ n_true))) < 0.5
    assert abs(d - d_true) < 1e-3
    chosen = [h for h in s.hypotheses if h["chosen"]]
    assert len(chosen) == 1 and max(h["inlier_share"] for h in s.hypotheses) > chosen[0]["inlier_share"]
    # inliers: exactly the visible table pixels (ground truth: mask 0 and base z = 0)
    P = backproject(fr.depth, fr.K) @ fr.cam_to_base[:3, :3].T + fr.cam_to_base[:3, 3]
    table = (truth.masks == 0) & (np.abs(P[..., 2]) < 1e-6)
    assert (s.inliers & ~table).sum() <= 0.01 * table.sum()
    assert (table & ~s.inliers).sum() == 0


def test_heights_match_base_z_and_base_from_plane_puts_the_table_at_zero():
    _, fr = _frames(T=top_down(tilt_rad=0.25))
    n, d = _table_plane_cam(fr.cam_to_base)
    h = heights(fr.depth, fr.K, np.array([*n, d]))
    P = backproject(fr.depth, fr.K) @ fr.cam_to_base[:3, :3].T + fr.cam_to_base[:3, 3]
    np.testing.assert_allclose(h, P[..., 2], atol=1e-9)
    T = base_from_plane(np.array([*n, d]))
    Pb = backproject(fr.depth, fr.K) @ T[:3, :3].T + T[:3, 3]
    np.testing.assert_allclose(Pb[..., 2], P[..., 2], atol=1e-9)
    np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-12)
    assert np.linalg.det(T[:3, :3]) == pytest.approx(1.0)
    np.testing.assert_allclose(T[:3, 3], [0.0, 0.0, d], atol=1e-12)  # the camera above the origin


def test_workspace_is_the_table_region_not_the_plate():
    truth, fr = _frames()
    s = find_support(fr.depth, fr.K, np.random.default_rng(0))
    p = SupportParams()
    ws = support_region(s, fr.depth, fr.K, p)
    P = backproject(fr.depth, fr.K) @ fr.cam_to_base[:3, :3].T + fr.cam_to_base[:3, 3]
    plate = P[..., 2] > 0.079
    assert not (ws & plate).any()
    # every sphere (resting on the table, away from its edge) lies inside
    for k in (1, 2, 3):
        assert ws[truth.masks == k].mean() == 1.0
    # eroded by the margin: no workspace pixel within margin_px of the plate
    from scipy import ndimage

    r = p.workspace_margin_m * fr.K[0, 0] / np.median(fr.depth[s.inliers])
    dist = ndimage.distance_transform_edt(~plate)
    assert dist[ws].min() > r - 1.5


def test_candidates_land_on_the_objects_not_on_the_plate():
    truth, fr = _frames(T=top_down(tilt_rad=0.2))
    fr.info["pose_source"] = "support"
    frame_with_support(fr, SupportParams(), np.random.default_rng(0), kind="real")
    assert fr.info["workspace_source"] == "auto"
    p = CandidateParams(n_candidates=30)
    tab = generate_candidates(fr, params=p, rng=np.random.default_rng(0))
    u, v = (tab.column(c).to_numpy().astype(int) for c in ("u", "v"))
    assert tab.num_rows >= 20
    assert np.all(truth.masks[v, u] > 0)  # on a sphere: never the plate, never the table
    # candidates spread: every sphere gets some, and the segments are the spheres
    assert set(truth.masks[v, u]) == {1, 2, 3}
    inst = tab.column("instance").to_numpy()
    for k in set(inst):
        assert len(set(truth.masks[v[inst == k], u[inst == k]])) == 1
    np.testing.assert_array_equal(tab.column("valid_depth_fraction").to_numpy(), 1.0)


def test_segments_split_objects_by_depth_and_drop_structure():
    truth, fr = _frames()
    fr.info["pose_source"] = "support"
    frame_with_support(fr, SupportParams(), np.random.default_rng(0), kind="real")
    prep = prepare(fr, CandidateParams())
    assert prep.source == "depth" and prep.n_instances == 3
    for k in range(1, 4):  # each segment is one sphere's visible pixels (eroded rims aside)
        ids = set(truth.masks[prep.labels == k])
        assert ids in ({1}, {2}, {3})
    # without a workspace the plate becomes foreground and is dropped as structure at the border
    fr.workspace = np.ones(fr.depth.shape, bool)
    fr.info["workspace_source"] = "polygon"
    prep = prepare(fr, CandidateParams())
    assert prep.n_instances == 3 and prep.dropped["border"] + prep.dropped["long"] >= 1


def test_holes_are_filled_for_geometry_and_counted_per_candidate():
    truth, fr = _frames()
    rng = np.random.default_rng(3)
    holes = rng.random(fr.depth.shape) < 0.3
    fr.depth = np.where(holes, np.nan, fr.depth).astype(np.float32)
    fr.info["pose_source"] = "support"
    frame_with_support(fr, SupportParams(), np.random.default_rng(0), kind="real")
    tab = generate_candidates(fr, params=CandidateParams(n_candidates=30), rng=np.random.default_rng(0))
    u, v = (tab.column(c).to_numpy().astype(int) for c in ("u", "v"))
    assert tab.num_rows >= 20 and np.all(truth.masks[v, u] > 0)
    assert np.all(np.isfinite(fr.depth[v, u]))  # centres on measured depth only
    vf = tab.column("valid_depth_fraction").to_numpy()
    assert 0.55 < vf.mean() < 0.85  # about 70 % of the line samples were measured


def _diag(fr, n=None, **kw):
    p = CandidateParams(n_candidates=30)
    tab = generate_candidates(fr, params=p, rng=np.random.default_rng(0))
    if n is not None:
        tab = tab.slice(0, n)
    return diagnose_frame(fr, tab, params=DiagnosticsParams(**kw), candidate_params=p,
                          source="s", kind="real").to_pylist()[0]


def _prepared(spheres=(), boxes=(), depth_mask=None):
    fr = scene_frame(SHAPE, spheres=spheres, boxes=boxes, masks=False, layout=False)
    if depth_mask is not None:
        fr.depth = np.where(depth_mask, fr.depth, np.nan).astype(np.float32)
    fr.info["pose_source"] = "support"
    return frame_with_support(fr, SupportParams(), np.random.default_rng(0), kind="real")


def test_diagnostics_reasons():
    ok = _diag(_prepared(spheres=SPHERES))
    assert not ok["flagged"] and ok["reason"] is None and ok["candidates"] >= 10
    assert ok["instances"] == 3 and ok["passing_lines"] > 0
    # an empty table: nothing above the support
    r = _diag(_prepared())
    assert r["flagged"] and r["reason"].startswith("no foreground inside the workspace")
    assert r["support_inlier_share"] > 0.95
    # almost no depth
    m = np.zeros(SHAPE, bool)
    m[:20, :20] = True
    r = _diag(_prepared(spheres=SPHERES, depth_mask=m))
    assert r["flagged"] and r["reason"].startswith("too little valid depth")
    # a box wider than every opening: lines run off its edges, no antipodal pair
    r = _diag(_prepared(boxes=[(0.38, 0.62, -0.12, 0.12, 0.05)]), n=3, min_candidates=5)
    assert r["flagged"] and r["reason"].startswith("every line failed the antipodal test")
    # no plane at all: depth scattered over 1.6 m (clutter filling the view)
    fr = scene_frame(SHAPE, masks=False, layout=False)
    fr.depth = np.random.default_rng(1).uniform(0.4, 2.0, SHAPE).astype(np.float32)
    fr.info["pose_source"] = "support"
    frame_with_support(fr, SupportParams(), np.random.default_rng(0), kind="real")
    assert fr.support_plane is None and not fr.workspace.any()
    r = _diag(fr)
    assert r["flagged"] and r["reason"].startswith("no support surface")
    # a threshold above what the frame gives flags it with the generic reason
    r = _diag(_prepared(spheres=SPHERES), n=3, min_candidates=5)
    assert r["flagged"] and r["candidates"] == 3 and r["reason"].startswith("too few grasp positions")


def test_support_is_deterministic_and_params_are_validated():
    _, fr = _frames()
    a = find_support(fr.depth, fr.K, np.random.default_rng(5))
    b = find_support(fr.depth, fr.K, np.random.default_rng(5))
    np.testing.assert_array_equal(a.plane, b.plane)
    np.testing.assert_array_equal(a.inliers, b.inliers)
    for bad in ({"max_planes": 0}, {"threshold_m": 0.0}, {"max_view_angle_deg": 120},
                {"min_share": -1}, {"grid_px": 1.5}):
        with pytest.raises(ValueError):
            SupportParams(**bad)
