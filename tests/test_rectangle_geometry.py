"""Grasp-rectangle geometry, the rectangle metric (METHODS G1) and selective-grasp free space
(G5): the Jaccard index against closed forms (a square and its rotation: a tangential octagon;
axis-aligned overlaps), an independent exact construction and a fine pixel grid; the 30° and
0.25 boundaries; parameter and target round trips; the free-space box and score on point walls
at known distances."""
from __future__ import annotations

import math

import numpy as np
import pytest

import graspforge.stages.common.rectangle_geometry as rg
from graspforge.stages.common.rectangle_geometry import (
    angle_difference, contact_free_space, corners_to_params, decode_targets, encode_targets, free_space,
    has_truth, params_to_corners, polygon_iou, rectangle_contacts, rectangle_matches, region_frame,
    selective_score, top1_accuracy)
from graspforge.stages.scene.rectangles import rectangle_corners


def box(x0, y0, x1, y1):
    """Axis-aligned rectangle corners (1, 4, 2), closing direction along +x."""
    return np.array([[[x0, y0], [x1, y0], [x1, y1], [x0, y1]]], dtype=float)


def square(side, deg, cx=0.0, cy=0.0):
    return params_to_corners([[cx, cy, math.radians(deg), side, side]])


def octagon_iou(theta_deg):
    """IoU of a square and itself turned by θ about its centre (0 ≤ θ ≤ 90°).

    The intersection is a polygon circumscribed about the inscribed circle (radius s/2) whose
    edge normals alternate gaps θ and 90° − θ; such a polygon's area is r² Σ tan(gap/2), so
    |∩| = s² (tan(θ/2) + tan(45° − θ/2)) and IoU = |∩| / (2 s² − |∩|).
    """
    t = math.radians(theta_deg)
    inter = math.tan(t / 2) + math.tan(math.pi / 4 - t / 2)
    return inter / (2.0 - inter)


# ---------------------------------------------------------------- Jaccard index


@pytest.mark.parametrize("theta", [0.0, 7.5, 22.5, 30.0, 45.0, 60.0, 83.0, 90.0, 135.0])
def test_iou_of_a_square_and_its_rotation_is_the_octagon_closed_form(theta):
    want = octagon_iou(theta % 90.0)
    got = polygon_iou(square(10.0, 0.0, 3.0, -2.0), square(10.0, theta, 3.0, -2.0))[0, 0]
    assert got == pytest.approx(want, abs=1e-12)


def test_the_octagon_closed_form_at_its_known_points():
    assert octagon_iou(0.0) == pytest.approx(1.0)
    assert octagon_iou(45.0) == pytest.approx(math.sqrt(2) / 2)  # regular octagon: 2(√2−1)s², IoU √2/2


def test_iou_of_axis_aligned_rectangles_disjoint_identical_containment_and_orientation():
    a = box(0, 0, 10, 4)
    cases = [(box(6, 1, 16, 3), 4 * 2 / (40 + 20 - 8)),     # partial overlap 4 × 2
             (box(10, 0, 20, 4), 0.0),                        # touching edge
             (box(11, 5, 12, 9), 0.0),                        # disjoint
             (box(0, 0, 10, 4), 1.0),                         # identical
             (box(2, 1, 5, 3), 6 / 40),                       # containment: area ratio
             (box(-5, -5, 15, 9), 40 / 280)]                  # containing
    for b, want in cases:
        assert polygon_iou(a, b)[0, 0] == pytest.approx(want, abs=1e-12)
        assert polygon_iou(b, a)[0, 0] == pytest.approx(want, abs=1e-12)
        # clockwise and counter-clockwise corner orders, any starting corner
        assert polygon_iou(a[:, ::-1], np.roll(b, 1, axis=1))[0, 0] == pytest.approx(want, abs=1e-12)
    got = polygon_iou(np.concatenate([a, a[:, ::-1]]), np.concatenate([c for c, _ in cases]))
    np.testing.assert_allclose(got, np.array([[w for _, w in cases]] * 2), atol=1e-12)
    assert polygon_iou(np.zeros((0, 4, 2)), a).shape == (0, 1)


def hull_intersection_area(p, q):
    """Independent exact |p ∩ q| of two convex polygons: the vertices of each inside the other
    and the edge–edge crossings are the intersection's vertices; order them by angle."""
    def orient(poly):
        x, y = poly[:, 0], poly[:, 1]
        return poly if (x * np.roll(y, -1) - np.roll(x, -1) * y).sum() > 0 else poly[::-1]

    def inside(pt, poly):
        return all((b[0] - a[0]) * (pt[1] - a[1]) - (b[1] - a[1]) * (pt[0] - a[0]) >= -1e-9
                   for a, b in zip(poly, np.roll(poly, -1, axis=0)))

    p, q = orient(p), orient(q)
    pts = [v for v in p if inside(v, q)] + [v for v in q if inside(v, p)]
    for a, b in zip(p, np.roll(p, -1, axis=0)):
        for c, d in zip(q, np.roll(q, -1, axis=0)):
            m = np.array([b - a, c - d]).T
            if abs(np.linalg.det(m)) < 1e-12:
                continue
            t, u = np.linalg.solve(m, c - a)
            if 0 <= t <= 1 and 0 <= u <= 1:
                pts.append(a + t * (b - a))
    if len(pts) < 3:
        return 0.0
    pts = np.array(pts)
    ang = np.arctan2(*(pts - pts.mean(axis=0)).T[::-1])
    h = pts[np.argsort(ang)]
    return 0.5 * abs((h[:, 0] * np.roll(h[:, 1], -1) - np.roll(h[:, 0], -1) * h[:, 1]).sum())


def shoelace(poly):
    return 0.5 * abs((poly[:, 0] * np.roll(poly[:, 1], -1) - np.roll(poly[:, 0], -1) * poly[:, 1]).sum())


def test_iou_of_random_convex_quads_matches_an_independent_construction(monkeypatch):
    rng = np.random.default_rng(3)
    rects = params_to_corners(np.column_stack([rng.uniform(0, 30, 30), rng.uniform(0, 30, 30),
                                               rng.uniform(0, np.pi, 30), rng.uniform(2, 15, 30),
                                               rng.uniform(5, 40, 30)]))
    # general convex quads: points on an ellipse at sorted angles, some clockwise
    ang = np.sort(rng.uniform(0, 2 * np.pi, (12, 4)), axis=1)
    quads = np.stack([10 + 12 * np.cos(ang), 12 + 6 * np.sin(ang)], axis=-1)
    quads[::2] = quads[::2, ::-1]
    a, b = rects[:18], np.concatenate([rects[18:], quads])
    got = polygon_iou(a, b)
    want = np.empty_like(got)
    for i in range(len(a)):
        for j in range(len(b)):
            inter = hull_intersection_area(a[i], b[j])
            want[i, j] = inter / (shoelace(a[i]) + shoelace(b[j]) - inter)
    assert (want > 0).sum() > 150 and (want == 0).any()  # the sample covers overlaps and misses
    np.testing.assert_allclose(got, want, atol=1e-9)
    monkeypatch.setattr(rg, "_PAIR_CHUNK", 7)  # pairs clipped in many small batches
    np.testing.assert_allclose(polygon_iou(a, b), want, atol=1e-9)


def test_iou_matches_a_fine_pixel_grid_estimate():
    a = params_to_corners([[20.0, 20.0, 0.4, 8.0, 30.0], [20.0, 20.0, 2.0, 12.0, 20.0]])
    b = params_to_corners([[24.0, 18.0, 1.1, 10.0, 25.0], [18.0, 23.0, 2.9, 6.0, 28.0]])

    def covered(poly, pts):  # ccw half-plane test, independent of the clipper
        x, y = poly[:, 0], poly[:, 1]
        if (x * np.roll(y, -1) - np.roll(x, -1) * y).sum() < 0:
            poly = poly[::-1]
        ok = np.ones(len(pts), dtype=bool)
        for s, e in zip(poly, np.roll(poly, -1, axis=0)):
            ok &= (e[0] - s[0]) * (pts[:, 1] - s[1]) - (e[1] - s[1]) * (pts[:, 0] - s[0]) >= 0
        return ok

    got = polygon_iou(a, b)
    for i in range(2):
        for j in range(2):
            both = np.concatenate([a[i], b[j]])
            gx = np.arange(both[:, 0].min(), both[:, 0].max(), 0.025) + 0.0125  # cell centres
            gy = np.arange(both[:, 1].min(), both[:, 1].max(), 0.025) + 0.0125
            X, Y = np.meshgrid(gx, gy)
            pts = np.column_stack([X.ravel(), Y.ravel()])
            ia, ib = covered(a[i], pts), covered(b[j], pts)
            assert got[i, j] == pytest.approx((ia & ib).sum() / (ia | ib).sum(), abs=3e-3)
    assert (got > 0.05).all()


# ---------------------------------------------------------------- the rectangle metric


def test_angle_rule_is_inclusive_at_30_degrees_and_works_mod_pi():
    truth = square(20.0, 0.0)
    # equal squares about one centre: IoU is the octagon closed form (0.73 at 30°) > 0.25,
    # so only the angle decides
    assert octagon_iou(30.1) > 0.7
    for deg, want in [(29.9, True), (30.0, True), (30.1, False), (-29.9, True), (-30.1, False),
                      (180.0 + 29.9, True), (150.1, True), (149.9, False)]:
        assert rectangle_matches(square(20.0, deg), truth)[0, 0] == want, deg
    assert float(angle_difference(math.radians(179.0), math.radians(1.0))) == pytest.approx(math.radians(2.0))
    assert float(angle_difference(math.radians(1.0), math.radians(179.0))) == pytest.approx(math.radians(2.0))
    assert float(angle_difference(0.0, math.pi / 2)) == pytest.approx(math.pi / 2)
    np.testing.assert_allclose(angle_difference(np.array([0.1, 3.0]), np.array([[0.1], [0.1 + np.pi]])),
                               [[0.0, math.pi - 2.9], [0.0, math.pi - 2.9]], atol=1e-12)
    # a long rectangle at 179° against one at 1°: 2° apart, nearly identical footprints
    long = params_to_corners([[50.0, 50.0, math.radians(179.0), 10.0, 40.0]])
    assert rectangle_matches(long, params_to_corners([[50.0, 50.0, math.radians(1.0), 10.0, 40.0]]))[0, 0]
    assert not rectangle_matches(long, params_to_corners([[50.0, 50.0, math.radians(140.0), 10.0, 40.0]]))[0, 0]
    # exactly 30° from several bases: the recovered difference rounds to either side of
    # radians(30) by ~1e-16, and every one of them counts (inclusive rule)
    for base in (0.0, 5.0, 10.0, 77.0, 123.0, 150.0, 170.0):
        assert rectangle_matches(square(20.0, base + 30.0), square(20.0, base))[0, 0], base
        assert not rectangle_matches(square(20.0, base + 30.01), square(20.0, base))[0, 0], base
    # with a looser limit the 30.1° square matches
    assert rectangle_matches(square(20.0, 30.1), truth, max_angle_deg=31.0)[0, 0]


def test_jaccard_rule_is_strict_at_a_quarter():
    big = box(0, 0, 4, 4)
    assert polygon_iou(box(0, 0, 2, 2), big)[0, 0] == 0.25            # 4/16 exactly (dyadic)
    assert not rectangle_matches(box(0, 0, 2, 2), big)[0, 0]
    assert rectangle_matches(box(0, 0, 2.0625, 2), big)[0, 0]          # 4.125/16
    assert not rectangle_matches(box(0, 0, 2.0625, 2), big, min_jaccard=0.3)[0, 0]
    # far apart: angle passes, Jaccard 0
    assert not rectangle_matches(box(10, 10, 14, 14), big)[0, 0]
    m = rectangle_matches(np.concatenate([box(0, 0, 4, 4), box(0, 0, 2, 2), box(0, 0, 3, 4)]),
                          np.concatenate([big, box(0, 0, 4, 4)[:, [1, 2, 3, 0]]]))  # closing along y: 90°
    np.testing.assert_array_equal(m, [[True, False], [False, False], [True, False]])


def test_top1_accuracy_on_hand_built_images():
    t_a, t_b = box(0, 0, 10, 4), box(50, 50, 60, 54)
    miss = box(100, 100, 110, 104)
    preds = [np.concatenate([t_b, miss]),           # top-1 matches the second truth rectangle
             np.concatenate([miss, t_a]),           # only the second prediction matches
             t_a,                                   # no truth: left out
             np.zeros((0, 4, 2)),                   # no prediction: wrong
             t_a[0]]                                # a single (4, 2) prediction that matches
    truths = [np.concatenate([t_a, t_b]), t_a, np.zeros((0, 4, 2)), t_a, t_a]
    correct, acc = top1_accuracy(preds, truths)
    np.testing.assert_array_equal(correct, [True, False, False, False, True])
    np.testing.assert_array_equal(has_truth(truths), [True, True, False, True, True])
    assert acc == pytest.approx(2 / 4)
    _, acc = top1_accuracy(preds, truths, max_angle_deg=10.0, min_jaccard=0.99)
    assert acc == pytest.approx(2 / 4)  # exact copies still match
    _, acc = top1_accuracy([box(0, 0, 9, 4)] * 2, [t_a, t_a], min_jaccard=0.95)  # IoU 0.9
    assert acc == 0.0
    assert math.isnan(top1_accuracy([t_a], [np.zeros((0, 4, 2))])[1])
    with pytest.raises(ValueError):
        top1_accuracy([t_a], [t_a, t_a])


# ---------------------------------------------------------------- parameters and targets


def test_corners_params_round_trip_and_the_rectangles_stage_convention():
    rng = np.random.default_rng(5)
    n = 50
    x, y = rng.uniform(0, 640, n), rng.uniform(0, 480, n)
    phi, h, w = rng.uniform(0, np.pi, n), rng.uniform(1, 30, n), rng.uniform(5, 100, n)
    rects = np.column_stack([x, y, phi, h, w])
    corners = params_to_corners(rects)
    np.testing.assert_allclose(corners, rectangle_corners(x, y, phi, w, h), atol=1e-9)
    np.testing.assert_allclose(corners_to_params(corners), rects, atol=1e-9)
    # a direction outside [0, π) comes back mod π: the same rectangle, corners relabelled
    back = corners_to_params(params_to_corners(rects + [0, 0, np.pi, 0, 0]))
    np.testing.assert_allclose(back, rects, atol=1e-9)
    p = corners_to_params(rectangle_corners([3.0], [4.0], [-2.0], [8.0], [2.0]))[0]
    np.testing.assert_allclose(p, [3.0, 4.0, math.pi - 2.0, 2.0, 8.0], atol=1e-12)
    assert ((corners_to_params(corners)[:, 2] >= 0) & (corners_to_params(corners)[:, 2] < np.pi)).all()


def _random_regions(rng, n):
    rects = np.column_stack([rng.uniform(0, 640, n), rng.uniform(0, 480, n), rng.uniform(0, np.pi, n),
                             rng.uniform(2, 20, n), rng.uniform(10, 80, n)])
    centroid = rects[:, :2] + rng.normal(0, 15, (n, 2))
    axis = rng.uniform(-np.pi, np.pi, n)
    extent = rng.uniform(3, 40, (n, 2))
    return rects, centroid, axis, extent


def test_encode_decode_round_trip():
    rects, centroid, axis, extent = _random_regions(np.random.default_rng(8), 200)
    t = encode_targets(rects, centroid, axis, extent)
    assert t.shape == (200, 6)
    np.testing.assert_allclose(t[:, 2] ** 2 + t[:, 3] ** 2, 1.0)
    np.testing.assert_allclose(decode_targets(t, centroid, axis, extent), rects, atol=1e-9)
    # a rectangle at the centroid along the major axis: zero offset, φ' = 0
    t0 = encode_targets([[5.0, 6.0, 0.3 + np.pi, 4.0, 9.0]], [[5.0, 6.0]], [0.3], [[2.0, 1.0]])
    np.testing.assert_allclose(t0, [[0, 0, 1, 0, 4, 9]], atol=1e-12)
    # offset one extent along the minor axis (major turned +90°) -> y' = 1
    a = 0.3
    c = np.array([5.0, 6.0]) + 3.0 * np.array([-math.sin(a), math.cos(a)])
    np.testing.assert_allclose(encode_targets([[*c, a + np.pi / 2, 4.0, 9.0]], [[5.0, 6.0]], [a], [[2.0, 3.0]]),
                               [[0, 1, -1, 0, 4, 9]], atol=1e-12)
    with pytest.raises(ValueError, match="extent"):
        encode_targets(rects[:1], centroid[:1], axis[:1], [[0.0, 1.0]])


def test_decode_takes_the_direction_of_a_mean_of_unit_vectors():
    # leaves at φ' = 10° and 30° (one of them written as 30° + 180°): the mean pair points at 20°
    a, b = math.radians(10.0), math.radians(210.0)
    mean = 0.5 * (np.array([math.cos(2 * a), math.sin(2 * a)]) + [math.cos(2 * b), math.sin(2 * b)])
    assert np.linalg.norm(mean) < 1
    out = decode_targets([[0, 0, *mean, 3.0, 7.0]], [[0.0, 0.0]], [0.5], [[1.0, 1.0]])
    assert out[0, 2] == pytest.approx(math.radians(20.0) + 0.5)


def rotate(p, theta, pivot):
    r = np.array([[math.cos(theta), -math.sin(theta)], [math.sin(theta), math.cos(theta)]])
    return (np.asarray(p) - pivot) @ r.T + pivot


def test_targets_do_not_change_when_the_rectangle_and_its_region_turn_together():
    rng = np.random.default_rng(13)
    rects, centroid, axis, extent = _random_regions(rng, 100)
    t = encode_targets(rects, centroid, axis, extent)
    for theta in (0.4, -2.5, math.pi):
        pivot = np.array([300.0, 200.0])
        turned = rects.copy()
        turned[:, :2] = rotate(rects[:, :2], theta, pivot)
        turned[:, 2] += theta
        got = encode_targets(turned, rotate(centroid, theta, pivot), axis + theta, extent)
        np.testing.assert_allclose(got, t, atol=1e-9)
    # and through region_frame on an asymmetric region (a right triangle of pixels)
    g = np.stack(np.meshgrid(np.arange(40.0), np.arange(12.0)), -1).reshape(-1, 2)
    tri = g[g[:, 1] <= 12.0 * (1 - g[:, 0] / 40.0)] + [100.0, 50.0]
    rect = np.array([[115.0, 53.0, 0.7, 5.0, 20.0]])
    c0, a0, e0 = region_frame(tri)
    t0 = encode_targets(rect, c0[None], [a0], e0[None])
    theta, pivot = 1.9, np.array([80.0, 90.0])
    c1, a1, e1 = region_frame(rotate(tri, theta, pivot))
    assert angle_difference(a1, a0 + theta) < 1e-9 and math.cos(a1 - a0 - theta) > 0  # sign rotates too
    np.testing.assert_allclose(e1, e0, rtol=1e-9)
    r1 = rect.copy()
    r1[:, :2], r1[:, 2] = rotate(rect[:, :2], theta, pivot), rect[:, 2] + theta
    np.testing.assert_allclose(encode_targets(r1, c1[None], [a1], e1[None]), t0, atol=1e-9)


def test_region_frame_of_a_pixel_rectangle():
    # a 31 × 7 block of pixels turned by 0.6 rad: std along the axes is sqrt((n² − 1) / 12)
    g = np.stack(np.meshgrid(np.arange(31.0) - 15, np.arange(7.0) - 3), -1).reshape(-1, 2)
    pts = rotate(g, 0.6, np.zeros(2)) + [40.0, 30.0]
    c, a, e = region_frame(pts)
    np.testing.assert_allclose(c, [40.0, 30.0], atol=1e-9)
    assert a == pytest.approx(0.6)  # symmetric region: taken in [0, π)
    np.testing.assert_allclose(e, [math.sqrt((31 ** 2 - 1) / 12), math.sqrt((7 ** 2 - 1) / 12)])
    _, _, e = region_frame([[3.0, 4.0]])
    np.testing.assert_allclose(e, [0.5, 0.5])  # floored


# ---------------------------------------------------------------- free space (G5)

FW, FL = 0.02, 0.045


def frame(rng):
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    return q[:, 0], q[:, 1], np.cross(q[:, 0], q[:, 1])  # outward, up, side = outward × up


def wall(c, o, u, s, d, side=(-0.009, 0.009), upr=(-0.02, 0.02), n=15):
    a, b = np.meshgrid(np.linspace(*side, n), np.linspace(*upr, n))
    return c + d * o + a.reshape(-1, 1) * s + b.reshape(-1, 1) * u


def test_free_space_is_the_distance_of_a_wall_outside_the_contact():
    rng = np.random.default_rng(21)
    o, u, s = frame(rng)
    c = rng.normal(size=3)
    near = wall(c, o, u, s, 0.031)
    far = wall(c, o, u, s, 0.051, n=8)                        # fewer points: not the mode
    m = free_space(np.concatenate([near, far]), c[None], o[None], u[None], finger_width_m=FW, finger_length_m=FL)
    assert abs(m[0] - 0.031) <= 0.002 and m[0] == pytest.approx(0.031)  # bin [30, 32) mm, centre 31 mm
    # non-unit and non-orthogonal inputs: normalised, `up` made orthogonal to `outward`
    m2 = free_space(near, c[None], 3 * o[None], (2 * u + 0.5 * o)[None], finger_width_m=FW, finger_length_m=FL)
    assert m2[0] == pytest.approx(0.031)
    # points near the top of the box (18–22 mm of 22.5 mm along `up`): inside only once `up`
    # is made orthogonal to `outward`
    top = wall(c, o, u, s, 0.031, upr=(0.018, 0.022))
    m3 = free_space(top, c[None], o[None], (2 * u + 0.5 * o)[None], finger_width_m=FW, finger_length_m=FL)
    assert m3[0] == pytest.approx(0.031)
    # equal counts at 21 and 41 mm: the lowest maximal bin
    tie = np.concatenate([wall(c, o, u, s, 0.041), wall(c, o, u, s, 0.021)])
    m4 = free_space(tie, c[None], o[None], u[None], finger_width_m=FW, finger_length_m=FL)
    assert m4[0] == pytest.approx(0.021)
    # a coarser bin: [30, 40) mm, centre 35 mm
    assert free_space(near, c[None], o[None], u[None], finger_width_m=FW, finger_length_m=FL,
                      bin_m=0.01)[0] == pytest.approx(0.035)


def test_free_space_of_an_empty_box_and_points_outside_it():
    rng = np.random.default_rng(22)
    o, u, s = frame(rng)
    c = rng.normal(size=3)
    kw = dict(finger_width_m=FW, finger_length_m=FL)
    assert free_space(np.zeros((0, 3)), c[None], o[None], u[None], **kw)[0] == 0.07
    assert free_space(np.zeros((0, 3)), c[None], o[None], u[None], box_m=0.05, **kw)[0] == 0.05
    outside = np.concatenate([
        wall(c, o, u, s, 0.01, side=(0.0105, 0.02)),          # beside the finger (|side| > 10 mm)
        wall(c, o, u, s, 0.01, side=(-0.02, -0.0105)),
        wall(c, o, u, s, 0.01, upr=(0.0230, 0.05)),           # above the finger (> 22.5 mm)
        wall(c, o, u, s, 0.01, upr=(-0.05, -0.0230)),         # beyond the fingertips
        wall(c, o, u, s, -0.005),                             # behind the contact: the grasped side
        wall(c, o, u, s, 0.0705),                             # past the box
    ])
    assert free_space(outside, c[None], o[None], u[None], **kw)[0] == 0.07
    inside = wall(c, o, u, s, 0.013, n=5)
    both = np.concatenate([outside, inside])
    assert free_space(both, c[None], o[None], u[None], **kw)[0] == pytest.approx(0.013)
    # the box along `up`: [−tip, L − tip]; with tip 0 the fingertips end at the contact
    low = wall(c, o, u, s, 0.013, upr=(-0.02, -0.005))
    assert free_space(low, c[None], o[None], u[None], **kw)[0] == pytest.approx(0.013)
    assert free_space(low, c[None], o[None], u[None], tip_depth_m=0.0, **kw)[0] == 0.07
    assert free_space(wall(c, o, u, s, 0.013, upr=(0.03, 0.04)), c[None], o[None], u[None],
                      tip_depth_m=0.0, **kw)[0] == pytest.approx(0.013)


def test_free_space_many_contacts_at_once(monkeypatch):
    rng = np.random.default_rng(23)
    frames = [frame(rng) for _ in range(30)]
    cs = rng.normal(size=(30, 3)) * 2
    d = rng.uniform(0.005, 0.065, 30)
    d = np.floor(d / 0.002) * 0.002 + 0.001                    # bin centres
    pts = np.concatenate([wall(c, o, u, s, dk) for c, (o, u, s), dk in zip(cs, frames, d)])
    o = np.array([f[0] for f in frames])
    u = np.array([f[1] for f in frames])
    got = free_space(pts, cs, o, u, finger_width_m=FW, finger_length_m=FL)
    np.testing.assert_allclose(got, d, atol=1e-12)
    monkeypatch.setattr(rg, "_FREE_CHUNK", 100)  # many small chunks of (point, contact) pairs
    np.testing.assert_allclose(free_space(pts, cs, o, u, finger_width_m=FW, finger_length_m=FL), d, atol=1e-12)


def test_free_space_box_membership_at_its_corners():
    # one probe per contact, next to a corner of its box — 0.1 mm inside, or 0.1 mm outside
    # across one face; contacts 1 m apart so each probe can only fall in its own box
    rng = np.random.default_rng(24)
    n, eps, tip = 240, 1e-4, 0.01
    lims = np.array([[0.0, 0.07], [-FW / 2, FW / 2], [-tip, FL - tip]])  # along outward, side, up
    frames = [frame(rng) for _ in range(n)]
    cs = np.column_stack([np.arange(n) * 1.0, rng.normal(size=(n, 2))])
    corner = rng.integers(0, 2, (n, 3))
    local = lims[np.arange(3), corner] + np.where(corner == 0, eps, -eps)   # just inside
    face = rng.integers(-1, 3, n)                                            # -1: stay inside
    out = face >= 0
    local[out, face[out]] += np.where(corner[out, face[out]] == 0, -2 * eps, 2 * eps)
    probes = np.array([c + l[0] * o + l[1] * s + l[2] * u for c, l, (o, u, s) in zip(cs, local, frames)])
    got = free_space(probes, cs, np.array([f[0] for f in frames]), np.array([f[1] for f in frames]),
                     finger_width_m=FW, finger_length_m=FL, tip_depth_m=tip)
    want = np.where(out, 0.07, np.where(corner[:, 0] == 0, 0.001, 0.069))
    assert out.sum() > 100 and (~out).sum() > 30
    np.testing.assert_allclose(got, want, atol=1e-12)


def test_selective_score():
    np.testing.assert_allclose(selective_score([0.02, 0.07, 0.045, 0.0, 0.09], 0.07), [0.0, 1.0, 0.5, 0.0, 1.0])
    np.testing.assert_allclose(selective_score(0.07, [0.045, 0.03]), [0.5, 0.2])  # the tighter jaw decides
    assert float(selective_score(0.05, 0.05, low_m=0.0, high_m=0.1)) == pytest.approx(0.5)


K = np.array([[600.0, 0.0, 320.0], [0.0, 600.0, 240.0], [0.0, 0.0, 1.0]])


def project(p):
    return np.column_stack([K[0, 0] * p[:, 0] / p[:, 2] + K[0, 2], K[1, 1] * p[:, 1] / p[:, 2] + K[1, 2]])


def test_rectangle_contacts_back_project_the_closing_line():
    rects = np.array([[400.0, 300.0, 0.3, 12.0, 60.0], [100.0, 50.0, 2.0, 8.0, 30.0]])
    z = np.array([0.5, 0.8])
    centre, p, q = rectangle_contacts(rects, z, K)
    np.testing.assert_allclose(centre, [[80 * 0.5 / 600, 60 * 0.5 / 600, 0.5],
                                        [-220 * 0.8 / 600, -190 * 0.8 / 600, 0.8]])
    np.testing.assert_allclose(np.linalg.norm(q - p, axis=1), rects[:, 4] * z / 600.0)
    np.testing.assert_allclose(p[:, 2], z)
    np.testing.assert_allclose(q[:, 2], z)
    corners = params_to_corners(rects)
    np.testing.assert_allclose(project(p), 0.5 * (corners[:, 0] + corners[:, 3]), atol=1e-9)
    np.testing.assert_allclose(project(q), 0.5 * (corners[:, 1] + corners[:, 2]), atol=1e-9)


def test_contact_free_space_and_score_of_a_rectangle_next_to_a_wall():
    rect = np.array([[400.0, 300.0, 0.0, 12.0, 60.0]])       # closing along +x: q is the +x jaw
    z = 0.5
    _, p, q = rectangle_contacts(rect, [z], K)
    x = q[0, 0] + 0.041
    g = np.stack(np.meshgrid(np.linspace(-0.009, 0.009, 10), np.linspace(-0.02, 0.02, 10)), -1).reshape(-1, 2)
    pts = np.column_stack([np.full(len(g), x), q[0, 1] + g[:, 0], z + g[:, 1]])
    m_p, m_q = contact_free_space(pts, rect, [z], K, finger_width_m=FW, finger_length_m=FL)
    assert m_p[0] == 0.07 and m_q[0] == pytest.approx(0.041)
    assert selective_score(m_p, m_q)[0] == pytest.approx((0.041 - 0.02) / 0.05)
