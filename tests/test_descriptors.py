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
