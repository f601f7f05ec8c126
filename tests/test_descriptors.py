"""Descriptors (METHODS B3) against closed-form frames: planes, spheres, box steps."""
from __future__ import annotations

import re
import time

import numpy as np
import pytest

from graspforge import schemas
from graspforge.schemas.descriptors import GROUPS, RADII_PX, REGISTRY, by_group, names
from graspforge.stages.scene.candidates import make_candidates
from graspforge.stages.scene.descriptors import (GROUP_PREPS, DescriptorParams, compute_descriptors,
                                           descriptor_table)
from graspforge.stages.scene.rgbd import Frame
from graspforge.stages.common.gripper import FRANKA_PANDA

from ._synthetic import intrinsics, plane_depth, scene_frame, sphere_depth, top_down

SHAPE = (240, 320)
N = names()
P = DescriptorParams()


def col(res, name):
    return res.values[:, N.index(name)].astype(np.float64)


def flat_frame(depth, color=(100, 150, 200), T=None):
    K = intrinsics(SHAPE)
    return Frame("f", np.broadcast_to(np.array(color, np.uint8), SHAPE + (3,)).copy(),
                 depth.astype(np.float32), K, top_down() if T is None else T)


# -- registry ----------------------------------------------------------------------------------
def test_registry():
    assert 120 <= len(REGISTRY) <= 132
    assert len(set(N)) == len(N)
    assert set(d.group for d in REGISTRY) == set(GROUPS) == set("adgqr")
    origin_group = {}
    for d in REGISTRY:
        assert origin_group.setdefault(d.origin, d.group) == d.group
        assert re.fullmatch(rf"{d.group}_{re.escape(d.origin)}(_r\d+)?", d.name), d.name
        assert d.cost in ("cheap", "medium", "expensive") and d.unit and d.description
    assert all(by_group()[g] for g in GROUPS)
    # multi-radius families exist in every windowed group
    for g in "adg":
        assert any(d.name.endswith(f"_r{max(RADII_PX)}") for d in by_group()[g])


# -- geometry ----------------------------------------------------------------------------------
def test_plane_normals_residual_appearance():
    K = intrinsics(SHAPE)
    n = np.array([0.2, -0.1, -1.0])
    n /= np.linalg.norm(n)
    depth = plane_depth(K, SHAPE, n, n @ np.array([0.0, 0.0, 0.7]))
    fr = flat_frame(depth)
    us, vs = np.array([160, 120, 200, 150]), np.array([120, 100, 140, 90])
    cand = make_candidates(fr, us, vs, [0.0, 0.5, 1.0, 2.0], 0.04)
    res = compute_descriptors(fr, cand, params=P, gripper=FRANKA_PANDA)
    assert res.values.dtype == np.float32 and res.values.shape == (4, len(REGISTRY))
    assert np.all(np.isfinite(res.values))
    tilt = np.arccos(n @ np.array([0.0, 0.0, -1.0]))  # approach is +z_cam for a top-down camera
    for r in RADII_PX:
        got = np.stack([col(res, f"g_normal_{a}_r{r}") for a in "xyz"], 1)
        np.testing.assert_allclose(got, np.broadcast_to(n, got.shape), atol=2e-4)
        assert np.all(col(res, f"g_residual_r{r}") < 2e-5)
        assert np.all(col(res, f"g_curvature_r{r}") < 1e-8)
        np.testing.assert_allclose(col(res, f"g_tilt_r{r}"), tilt, atol=2e-4)
        np.testing.assert_allclose(col(res, f"g_plane_offset_r{r}"), 0.0, atol=2e-5)
        # constant colour: means equal the colour, no texture
        np.testing.assert_allclose(col(res, f"a_red_r{r}"), 100 / 255, rtol=1e-6)
        np.testing.assert_allclose(col(res, f"a_green_r{r}"), 150 / 255, rtol=1e-6)
        np.testing.assert_allclose(col(res, f"a_blue_r{r}"), 200 / 255, rtol=1e-6)
        np.testing.assert_allclose(col(res, f"a_saturation_r{r}"), (200 - 100) / 200, rtol=1e-6)
        for name in ("a_intensity_std", "a_gradient", "a_contrast", "d_hole_ratio",
                     "d_edge_density"):
            np.testing.assert_allclose(col(res, f"{name}_r{r}"), 0.0, atol=1e-6)
    np.testing.assert_allclose(col(res, "g_normal_spread"), 0.0, atol=1e-3)
    np.testing.assert_allclose(col(res, "d_center_depth"), depth[vs, us], rtol=1e-6)


def test_sphere_normals_and_curvature():
    K = intrinsics(SHAPE)
    c, rad = np.array([0.03, -0.02, 0.9]), 0.25
    depth = sphere_depth(K, SHAPE, c, rad)
    depth = np.where(np.isfinite(depth), depth, 1.2)
    fr = flat_frame(depth)
    cu, cv = K[0, 0] * c[0] / c[2] + K[0, 2], K[1, 1] * c[1] / c[2] + K[1, 2]
    us = np.rint(cu + np.array([0, 20, -30, 35, 0, -15])).astype(int)
    vs = np.rint(cv + np.array([0, -20, 15, 10, -35, 30])).astype(int)
    cand = make_candidates(fr, us, vs, 0.0, 0.04)
    res = compute_descriptors(fr, cand, params=P)
    z = fr.depth[vs, us].astype(np.float64)
    p = np.stack([(us - K[0, 2]) / K[0, 0] * z, (vs - K[1, 2]) / K[1, 1] * z, z], 1)
    n_true = (p - c) / rad
    # tolerance: the PCA normal is the normal near the window's centroid, which the perspective
    # and slant move from the centre pixel's point (well under a degree at these radii)
    for r, tol_deg in ((4, 0.25), (8, 0.25), (16, 1.0)):
        got = np.stack([col(res, f"g_normal_{a}_r{r}") for a in "xyz"], 1)
        ang = np.degrees(np.arccos(np.clip(np.sum(got * n_true, 1), -1, 1)))
        assert np.all(ang < tol_deg), (r, ang)
    # curvature and residual: positive on the sphere, zero on a plane
    plane = flat_frame(plane_depth(K, SHAPE, np.array([0.0, 0.0, -1.0]), -0.7))
    rp = compute_descriptors(plane, make_candidates(plane, us, vs, 0.0, 0.04), params=P)
    for r in RADII_PX:
        assert np.all(col(res, f"g_curvature_r{r}") > 10 * col(rp, f"g_curvature_r{r}") + 1e-5)
        assert np.all(col(res, f"g_residual_r{r}") > col(rp, f"g_residual_r{r}"))
    # a convex bump: the centre lies nearer the camera than the window mean and the plane
    assert np.all(col(res, "d_prominence_r16") > 0)
    assert np.all(col(res, "g_plane_offset_r16") > 0)


def test_hole_ratio_counts_the_nans_in_a_window():
    K = intrinsics(SHAPE)
    depth = plane_depth(K, SHAPE, np.array([0.0, 0.0, -1.0]), -0.7).astype(np.float32)
    depth[112:117, 152:162] = np.nan  # 50 pixels; 6 of them (row 116, cols 156..161) in r = 4
    fr = flat_frame(depth)
    res = compute_descriptors(fr, make_candidates(fr, [160], [120], 0.0, 0.04), params=P)
    expect = {4: 6 / 81, 8: 50 / 289, 16: 50 / 33 ** 2, 32: 50 / 65 ** 2}
    for r, e in expect.items():
        np.testing.assert_allclose(col(res, f"d_hole_ratio_r{r}"), e, rtol=1e-6)
        got = np.stack([col(res, f"g_normal_{a}_r{r}") for a in "xyz"], 1)
        np.testing.assert_allclose(got, [[0.0, 0.0, -1.0]], atol=1e-6)  # valid points only
    assert np.all(np.isfinite(res.values))


def test_box_step_jumps_extent_clearance_and_reach():
    # a 3 cm wide box (x), 5 cm high, under a camera 0.7 m above the table; a second box 10 cm
    # away in x; frames with masks and without (depth segmentation)
    boxes = [(0.485, 0.515, -0.05, 0.05, 0.05), (0.6, 0.64, -0.05, 0.05, 0.03)]
    for masks in (True, False):
        fr = scene_frame(SHAPE, boxes=boxes, masks=masks)
        K = fr.K  # base (0.5, 0) projects to the principal point
        cand = make_candidates(fr, [round(K[0, 2])], [round(K[1, 2])], 0.0, 0.06)
        res = compute_descriptors(fr, cand, params=P)
        assert np.all(np.isfinite(res.values))
        np.testing.assert_allclose(col(res, "d_jaw_jump_min"), 0.05, atol=1e-5)
        np.testing.assert_allclose(col(res, "d_jaw_jump_max"), 0.05, atol=1e-5)
        np.testing.assert_allclose(col(res, "d_jaw_asymmetry"), 0.0, atol=1e-5)
        np.testing.assert_allclose(col(res, "d_center_depth"), 0.65, atol=1e-6)
        step = 2 * P.extent_half_m / (P.extent_samples - 1)
        assert abs(col(res, "q_extent")[0] - 0.03) <= 1.5 * step
        np.testing.assert_allclose(col(res, "q_contacts_found"), 2.0)
        assert abs(col(res, "q_contact_width")[0] - 0.03) <= 2 * 0.06 / (P.line_samples - 1)
        # gripper: centre 1 cm below the top (0.04 m), tips 1.5 cm lower, fingers over the table
        tip = 0.05 - 0.01 - FRANKA_PANDA.center_depth_m
        for name in ("r_clearance_min", "r_clearance_max", "r_clearance_mean"):
            np.testing.assert_allclose(col(res, name), tip, atol=1e-5)
        palm = 0.04 + FRANKA_PANDA.finger_length_m - FRANKA_PANDA.center_depth_m
        np.testing.assert_allclose(col(res, "r_palm_clearance"), palm - 0.05, atol=1e-5)
        np.testing.assert_allclose(col(res, "r_center_height"), 0.04, atol=1e-6)
        np.testing.assert_allclose(col(res, "r_surface_height"), 0.05, atol=1e-6)
        np.testing.assert_allclose(col(res, "r_tip_height"), tip, atol=1e-6)
        np.testing.assert_allclose(col(res, "r_approach_tilt"), 0.0, atol=1e-6)
        cb = cand.column("center_base").to_pylist()[0]
        np.testing.assert_allclose(col(res, "r_reach"), np.linalg.norm(cb), rtol=1e-6)
        np.testing.assert_allclose(col(res, "r_reach_xy"), np.linalg.norm(cb[:2]), rtol=1e-6)
        np.testing.assert_allclose(col(res, "r_workspace_margin_xy"), 0.3 - abs(cb[0] - 0.5),
                                   atol=1e-6)
        np.testing.assert_allclose(col(res, "r_workspace_margin_z"), cb[2] + 0.02, atol=1e-6)
        # bin 0.4 x 0.3 centred under the camera: the centre is 0.15 from the y walls
        np.testing.assert_allclose(col(res, "r_bin_wall_margin_center"), 0.15 - abs(cb[1]),
                                   atol=1e-6)
        # the other box starts 0.1 m away (sampled on a 2-px grid, ~4 mm at this depth)
        assert abs(col(res, "r_neighbor_distance")[0] - (0.6 - cb[0])) < 0.006


def test_finite_with_holes_and_border_candidates():
    fr = scene_frame(SHAPE, spheres=[((0.5, 0.0, 0.04), 0.04)], masks=False, layout=False)
    rng = np.random.default_rng(1)
    depth = fr.depth.copy()
    depth[rng.random(SHAPE) < 0.3] = np.nan
    depth[0:40, 0:40] = np.nan
    us, vs = np.array([0, 319, 5, 160, 60]), np.array([0, 239, 200, 120, 50])
    keep = depth.copy()
    keep[vs, us] = fr.depth[vs, us]
    fr2 = Frame("h", fr.color, keep, fr.K, fr.cam_to_base)
    cand = make_candidates(fr2, us, vs, [0.0, 1.0, 2.0, 0.3, 2.5], 0.08)
    res = compute_descriptors(fr2, cand, params=P)
    assert np.all(np.isfinite(res.values))
    assert np.all(col(res, "d_hole_ratio_r32") > 0)


def test_table_schema_and_timings():
    fr = scene_frame(SHAPE, spheres=[((0.5, 0.0, 0.04), 0.04)])
    cand = make_candidates(fr, [160, 150], [120, 110], [0.0, 1.0], 0.06)
    t0 = time.perf_counter()
    res = compute_descriptors(fr, cand, params=P)
    wall = time.perf_counter() - t0
    tab = descriptor_table(cand, res.values)
    assert tab.schema.equals(schemas.descriptors_schema())
    assert tab.column("candidate_id").to_pylist() == cand.column("candidate_id").to_pylist()
    assert set(res.seconds) == set(GROUPS) and all(s > 0 for s in res.seconds.values())
    assert res.subset_seconds(GROUPS) <= sum(res.seconds.values()) + 1e-12
    # every preparation is timed once, in its own interval: the cost of all groups is at most the
    # call's wall time and no subset costs more than all groups (a preparation counted twice did)
    assert set(res.prep_seconds) == {p for g in GROUPS for p in GROUP_PREPS[g]}
    assert res.subset_seconds(GROUPS) <= wall
    for g in GROUPS:
        assert res.subset_seconds([g]) <= res.subset_seconds(GROUPS)
        assert res.subset_seconds([g]) == pytest.approx(res.seconds[g], rel=1e-12)
    empty = compute_descriptors(fr, cand.slice(0, 0), params=P)
    assert empty.values.shape == (0, len(REGISTRY))
    assert descriptor_table(cand.slice(0, 0), empty.values).schema.equals(
        schemas.descriptors_schema())
    # deterministic
    np.testing.assert_array_equal(compute_descriptors(fr, cand, params=P).values, res.values)


def test_params_validated():
    with pytest.raises(ValueError):
        DescriptorParams(line_samples=40)
    with pytest.raises(ValueError):
        DescriptorParams(neighbor_far_m=0)


# -- exact integral images (issue 17) ----------------------------------------------------------
def _reference_integral(stack):
    """The previous implementation's integral images: zero-padded, cumsum down then along."""
    S = np.zeros((stack.shape[0], stack.shape[1] + 1, stack.shape[2] + 1), dtype=np.float64)
    np.cumsum(stack, axis=1, out=S[:, 1:, 1:])
    np.cumsum(S[:, 1:, 1:], axis=2, out=S[:, 1:, 1:])
    return S


def _random_integral(rng, n, h, w, roi, dtype=np.float64):
    from graspforge.stages.scene.descriptors import _Integral

    v0, v1, u0, u1 = roi
    if dtype == np.float64:
        stack = rng.normal(size=(n, v1 - v0, u1 - u0)) * 10.0 ** rng.integers(-3, 3, size=(n, 1, 1))
    else:
        stack = rng.integers(0, 2, size=(n, v1 - v0, u1 - u0)).astype(dtype)
    I = _Integral(n, roi, (h, w), dtype=dtype)
    I.planes[...] = np.moveaxis(stack, 0, 1)
    I.accumulate()
    return I, stack


def _windows(rng, h, w, roi, m):
    """Random pixels whose windows of every radius (clipped to the image) lie in ``roi``,
    including the image borders."""
    v0, v1, u0, u1 = roi
    iu = rng.integers(u0, u1, size=m)
    iv = rng.integers(v0, v1, size=m)
    iu[:4] = [u0, u1 - 1, u0, u1 - 1]
    iv[:4] = [v0, v1 - 1, v1 - 1, v0]
    return iu, iv


@pytest.mark.parametrize("seed", range(4))
def test_integral_box_is_the_previous_integral_bitwise_and_the_window_sum(seed):
    rng = np.random.default_rng(seed)
    h, w = 57, 83
    roi = (0, h, 0, w) if seed == 0 else (int(rng.integers(0, 10)), h - int(rng.integers(0, 10)),
                                          int(rng.integers(0, 12)), w - int(rng.integers(0, 12)))
    v0, v1, u0, u1 = roi
    I, stack = _random_integral(rng, 4, h, w, roi)
    S = _reference_integral(stack)
    for _ in range(6):  # windows read in random orders and extents: rows summed lazily
        r = int(rng.choice([0, 1, 2, 4, 8, 16, 32, 64]))
        # pixels whose clipped windows stay inside the region (the region holds every window)
        lo_u, hi_u = (u0 + r if u0 > 0 else 0), (u1 - r - 1 if u1 < w else w - 1)
        lo_v, hi_v = (v0 + r if v0 > 0 else 0), (v1 - r - 1 if v1 < h else h - 1)
        if hi_u < lo_u or hi_v < lo_v:
            continue
        iu = rng.integers(lo_u, hi_u + 1, size=(5, 3))
        iv = rng.integers(lo_v, hi_v + 1, size=(5, 3))
        got, cnt = I.box(iu, iv, r)
        assert got.shape == (4, 5, 3) and got.flags.c_contiguous
        a0, a1 = np.clip(iv - r, 0, h) - v0, np.clip(iv + r + 1, 0, h) - v0
        b0, b1 = np.clip(iu - r, 0, w) - u0, np.clip(iu + r + 1, 0, w) - u0
        ref = S[:, a1, b1] - S[:, a0, b1] - S[:, a1, b0] + S[:, a0, b0]
        np.testing.assert_array_equal(got, ref)  # bit for bit
        np.testing.assert_array_equal(cnt, (a1 - a0) * (b1 - b0))
        brute = np.array([[[stack[k, a0[i, j]:a1[i, j], b0[i, j]:b1[i, j]].sum()
                            for j in range(3)] for i in range(5)] for k in range(4)])
        np.testing.assert_allclose(got, brute, rtol=1e-9, atol=1e-9 * np.abs(stack).max() * stack[0].size)
        one, _ = I.box(iu, iv, r, 2)
        np.testing.assert_array_equal(one, ref[2])


def test_integral_int_channels_count_exactly():
    rng = np.random.default_rng(7)
    h, w = 40, 50
    I, stack = _random_integral(rng, 2, h, w, (0, h, 0, w), dtype=np.int32)
    iu, iv = _windows(rng, h, w, (0, h, 0, w), 30)
    for r in (0, 3, 9, 30):
        got, cnt = I.box(iu, iv, r)
        for i in range(len(iu)):
            a0, a1 = max(iv[i] - r, 0), min(iv[i] + r + 1, h)
            b0, b1 = max(iu[i] - r, 0), min(iu[i] + r + 1, w)
            assert got[0, i] == stack[0, a0:a1, b0:b1].sum()
            assert got[1, i] == stack[1, a0:a1, b0:b1].sum()
            assert cnt[i] == (a1 - a0) * (b1 - b0)


def test_depth_preparation_equals_brute_force_window_sums_with_nan_depth():
    from graspforge.stages.scene.descriptors import _Depth, _edges

    rng = np.random.default_rng(3)
    h, w = 60, 80
    K = intrinsics((h, w))
    depth = (0.6 + 0.002 * rng.random((h, w))).astype(np.float32)
    depth[30:, 40:] += 0.05  # depth edges
    depth[10:50, 4:] += 0.03  # an edge between the region's first column and the one left of it
    depth[rng.random((h, w)) < 0.2] = np.nan
    depth[:8, :10] = np.nan  # a window without valid pixels at the corner
    fr = Frame("n", np.zeros((h, w, 3), np.uint8), depth, K, top_down())
    roi = (0, h, 4, w)  # an offset region; windows clipped at the image borders
    dep = _Depth(fr, P, roi)
    d = depth.astype(np.float64)
    valid = np.isfinite(d)
    vv, uu = np.mgrid[0:h, 0:w]
    z = np.where(valid, d, 0.0)
    pts = np.stack([(uu - K[0, 2]) * z / K[0, 0], (vv - K[1, 2]) * z / K[1, 1], z], -1)
    X = np.where(valid[..., None], pts - dep.p0, 0.0)
    inroi = np.zeros((h, w), bool)
    inroi[roi[0]:roi[1], roi[2]:roi[3]] = True
    np.testing.assert_allclose(dep.p0, pts[valid & inroi].mean(axis=0), rtol=1e-12)  # the region's
    X[~inroi] = np.nan  # a window reading outside the region would fail
    edges = _edges(d, P.edge_threshold_m)
    iu = np.array([20, 79, 40, 22, 60, 79, 30])
    iv = np.array([0, 59, 30, 5, 45, 0, 59])
    for r in (0, 1, 4, 8, 16):
        sums, cnt = dep.box(iu, iv, r)
        n, _ = dep.N.box(iu, iv, r, 0)
        es, _ = dep.E.box(iu, iv, r, 0)
        for i in range(len(iu)):
            win = (slice(max(iv[i] - r, 0), min(iv[i] + r + 1, h)),
                   slice(max(iu[i] - r, 0), min(iu[i] + r + 1, w)))
            Xw = X[win].reshape(-1, 3)
            brute = [valid[win].sum(), *Xw.sum(0),
                     *(Xw[:, a] @ Xw[:, b] for a in range(3) for b in range(a, 3))]
            np.testing.assert_allclose(sums[:, i], brute, rtol=1e-9, atol=1e-12)
            assert n[i] == valid[win].sum() and es[i] == edges[win].sum()
            assert cnt[i] == valid[win].size
    # hole-filled samples: valid pixels read the depth, holes the nearest window's mean
    s = dep.sample(iu, iv)
    assert np.all(np.isfinite(s))
    ok = valid[iv, iu]
    np.testing.assert_array_equal(s[ok], d[iv, iu][ok])


def test_color_preparation_equals_brute_force_window_means():
    from graspforge.stages.scene.descriptors import _Color

    rng = np.random.default_rng(4)
    h, w = 50, 70
    color = rng.integers(0, 256, size=(h, w, 3)).astype(np.uint8)
    color[:10, :10] = 0  # black: saturation 0
    roi = (0, h, 2, w)  # an offset region (its gradient needs the column left of it)
    col = _Color(color, roi)
    rgb = color.astype(np.float64) / 255.0
    luma = rgb @ np.array([0.299, 0.587, 0.114])
    gy, gx = np.gradient(luma)
    mx, mn = color.max(axis=2).astype(float), color.min(axis=2).astype(float)
    sat = np.where(mx > 0, (mx - mn) / np.where(mx > 0, mx, 1.0), 0.0)
    chans = [rgb[..., 0], rgb[..., 1], rgb[..., 2], luma, luma ** 2, np.hypot(gx, gy), sat]
    iu = np.array([22, 69, 30, 25, 69])
    iv = np.array([0, 49, 25, 3, 0])
    for r in (0, 2, 5, 20):
        m = col.means(iu, iv, r)
        for i in range(len(iu)):
            win = (slice(max(iv[i] - r, 0), min(iv[i] + r + 1, h)),
                   slice(max(iu[i] - r, 0), min(iu[i] + r + 1, w)))
            np.testing.assert_allclose(m[:, i], [c[win].mean() for c in chans], rtol=1e-9,
                                       atol=1e-12)


def test_values_do_not_depend_on_the_order_windows_are_read():
    # the lazily summed rows: a group computed first or last gives the same bits
    from graspforge.stages.scene.descriptors import _Evaluator

    fr = scene_frame(SHAPE, spheres=[((0.5, 0.0, 0.04), 0.04), ((0.45, 0.06, 0.03), 0.03)],
                     masks=False)
    depth = fr.depth.copy()
    rng = np.random.default_rng(5)
    us, vs = rng.integers(0, SHAPE[1], 12), rng.integers(0, SHAPE[0], 12)
    holes = np.random.default_rng(0).random(SHAPE) < 0.1
    holes[vs, us] = False  # candidate centres keep their depth
    depth[holes] = np.nan
    fr2 = Frame("o", fr.color, depth, fr.K, fr.cam_to_base)
    cand = make_candidates(fr2, us, vs, rng.uniform(0, np.pi, 12), 0.06)
    ref = compute_descriptors(fr2, cand, params=P).values
    ev = _Evaluator(fr2, cand, P, FRANKA_PANDA)
    dep, col = ev.depth(fr2), ev.color(fr2)
    out = np.zeros_like(ref)
    for g in "rqgda":
        ev.evaluate(fr2, g, col=col, dep=dep, out=out)
    np.testing.assert_array_equal(out.view(np.uint32), ref.view(np.uint32))
