"""Grasp-rectangle geometry, the rectangle metric (METHODS G1) and selective-grasp free space (G5).

Pure numpy helpers, no stage. Conventions follow :mod:`graspforge.stages.scene.rectangles`:

- image ``x`` = column, ``y`` = row, pixels;
- corners ``(N, 4, 2)``: corner 0 → 1 runs along the closing direction and is as long as the
  opening ``w``; corner 1 → 2 runs across a jaw and is as long as the jaw (finger) width ``h``;
- parameters ``(N, 5)``: columns ``x, y, phi, h, w`` — centre (px), angle of the closing
  direction to the image horizontal (rad, in ``[0, π)``: a closing direction has no sign),
  finger width and opening (px).

The rectangle metric (G1): a prediction is correct when its angle lies within 30° (mod π) of
some ground-truth rectangle's — inclusive: exactly 30° counts — AND their Jaccard index
(polygon intersection over union) is strictly above 0.25. Accuracy is the share of images whose
top-1 prediction is correct; images without a ground-truth rectangle are left out.

Selective grasp (G5): the free space at a jaw contact is the mode of the distances, along the
closing line and away from the grasp, of the obstacle points in a box outside the contact (see
:func:`free_space` for the box); ``r^κ = clip((min(m_p, m_q) − 20 mm) / (70 mm − 20 mm), 0, 1)``.
"""
from __future__ import annotations

import math

import numpy as np

__all__ = [
    "corners_to_params",
    "params_to_corners",
    "angle_difference",
    "polygon_area",
    "polygon_iou",
    "paired_iou",
    "rectangle_matches",
    "top1_accuracy",
    "has_truth",
    "region_frame",
    "encode_targets",
    "decode_targets",
    "free_space",
    "selective_score",
    "rectangle_contacts",
    "contact_free_space",
]

#: Slack on the 30° rule, rad: angles recovered from corners carry ~1e-15 rad of rounding, and an
#: exact 30° must count (the rule is inclusive).
_ANGLE_SLACK = 1e-9
#: Pairs clipped at once in :func:`paired_iou` (bounds the (pairs, vertices, 2) work arrays).
_PAIR_CHUNK = 1 << 15
#: Candidate (point, contact) pairs tested at once in :func:`free_space`.
_FREE_CHUNK = 1 << 21


# ----------------------------------------------------------------------------------------------
# Parameters <-> corners


def corners_to_params(corners) -> np.ndarray:
    """Grasp rectangles from their corners.

    Parameters
    ----------
    corners : float (N, 4, 2)
        Corners in the module's order (0 → 1 along the closing direction), pixels.

    Returns
    -------
    float64 (N, 5)
        Columns ``x, y, phi, h, w``: centre (mean of the corners, px), angle of ``c1 − c0``
        mod π (rad, ``[0, π)``), ``h = |c2 − c1|`` and ``w = |c1 − c0|`` (px).
    """
    c = np.asarray(corners, dtype=np.float64).reshape(-1, 4, 2)
    a = c[:, 1] - c[:, 0]
    phi = np.mod(np.arctan2(a[:, 1], a[:, 0]), np.pi)
    phi = np.where(phi >= np.pi, 0.0, phi)  # mod can round up to exactly π
    centre = c.mean(axis=1)
    h = np.linalg.norm(c[:, 2] - c[:, 1], axis=1)
    w = np.linalg.norm(a, axis=1)
    return np.column_stack([centre, phi, h, w])


def params_to_corners(rects) -> np.ndarray:
    """Corners of grasp rectangles ``(x, y, phi, h, w)``.

    Same order and formula as :func:`graspforge.stages.scene.rectangles.rectangle_corners`
    (``u, v = x, y``, ``angle = phi``, ``width_px = w``, ``height_px = h``), without its imports.

    Parameters
    ----------
    rects : float (N, 5)
        Columns ``x, y, phi, h, w`` (px, rad, px, px).

    Returns
    -------
    float64 (N, 4, 2)
    """
    r = np.asarray(rects, dtype=np.float64).reshape(-1, 5)
    a = np.stack([np.cos(r[:, 2]), np.sin(r[:, 2])], axis=-1)
    n = np.stack([-a[:, 1], a[:, 0]], axis=-1)
    hw = 0.5 * r[:, 4:5] * a
    hh = 0.5 * r[:, 3:4] * n
    c = r[:, :2]
    return np.stack([c - hw - hh, c + hw - hh, c + hw + hh, c - hw + hh], axis=1)


def angle_difference(phi_a, phi_b) -> np.ndarray:
    """Smallest difference of two undirected angles (mod π), rad, in ``[0, π/2]``; broadcasts."""
    d = np.mod(np.asarray(phi_a, dtype=np.float64) - np.asarray(phi_b, dtype=np.float64), np.pi)
    return np.minimum(d, np.pi - d)


# ----------------------------------------------------------------------------------------------
# Polygon areas and the Jaccard index


def polygon_area(poly) -> np.ndarray:
    """Unsigned area of simple polygons (shoelace).

    Parameters
    ----------
    poly : float (N, V, 2)

    Returns
    -------
    float64 (N,)
    """
    p = np.asarray(poly, dtype=np.float64)
    return np.abs(_signed_area(p))


def _signed_area(p: np.ndarray) -> np.ndarray:
    q = np.roll(p, -1, axis=-2)
    return 0.5 * (p[..., 0] * q[..., 1] - p[..., 1] * q[..., 0]).sum(axis=-1)


def _positive_orientation(p: np.ndarray) -> np.ndarray:
    """``p`` (N, V, 2) with each polygon's vertex order reversed where its signed area is < 0."""
    neg = _signed_area(p) < 0
    return np.where(neg[:, None, None], p[:, ::-1], p)


def _clip_area(subj: np.ndarray, clip: np.ndarray) -> np.ndarray:
    """Area of ``subj ∩ clip`` for pairs of positively oriented convex polygons (P, V, 2).

    Sutherland–Hodgman on stacked arrays: each pair's polygon is a row of vertices plus a
    count; clipping by one edge of ``clip`` emits, per input vertex, the vertex (if inside) and
    the crossing of its outgoing edge (if the edge crosses), compacted to the front. Rows only
    grow as wide as the widest polygon of the batch (≤ V + 4 for convex inputs).
    """
    P = len(subj)
    poly = subj
    count = np.full(P, subj.shape[1])
    rows = np.arange(P)[:, None]
    for e in range(clip.shape[1]):
        a = clip[:, e]                                   # (P, 2)
        d = clip[:, (e + 1) % clip.shape[1]] - a         # (P, 2)
        V = poly.shape[1]
        idx = np.arange(V)[None, :]
        valid = idx < count[:, None]
        nxt = np.where(idx + 1 < count[:, None], idx + 1, 0)
        # > 0 left of the edge, i.e. inside a positively oriented clip polygon
        s = d[:, None, 0] * (poly[..., 1] - a[:, None, 1]) - d[:, None, 1] * (poly[..., 0] - a[:, None, 0])
        s_next = s[rows, nxt]
        inside, inside_next = s >= 0, s_next >= 0
        keep_v = valid & inside
        keep_x = valid & (inside != inside_next)
        t = s / np.where(keep_x, s - s_next, 1.0)        # s - s_next != 0 where the edge crosses
        cross = poly + t[..., None] * (poly[rows, nxt] - poly)
        out = np.stack([poly, cross], axis=2).reshape(P, 2 * V, 2)
        mask = np.stack([keep_v, keep_x], axis=2).reshape(P, 2 * V)
        order = np.argsort(~mask, axis=1, kind="stable")  # kept entries first, in cyclic order
        count = mask.sum(axis=1)
        width = max(int(count.max(initial=0)), 1)
        poly = np.take_along_axis(out, order[:, :width, None], axis=1)
    idx = np.arange(poly.shape[1])[None, :]
    valid = idx < count[:, None]
    nxt = np.where(idx + 1 < count[:, None], idx + 1, 0)
    q = poly[rows, nxt]
    term = poly[..., 0] * q[..., 1] - poly[..., 1] * q[..., 0]
    # kept vertices of a convex clip stay in positive order; the clamp absorbs rounding of
    # empty or degenerate intersections
    return np.maximum(0.5 * np.where(valid, term, 0.0).sum(axis=1), 0.0)


def paired_iou(a, b) -> np.ndarray:
    """Jaccard index of polygon pairs ``a[i]``, ``b[i]``.

    Parameters
    ----------
    a, b : float (P, V, 2)
        Convex polygons, either vertex orientation, pixels.

    Returns
    -------
    float64 (P,)
        Intersection area over union area (0 where the union is empty; NaN for NaN corners).
    """
    a = _positive_orientation(np.asarray(a, dtype=np.float64))
    b = _positive_orientation(np.asarray(b, dtype=np.float64))
    out = np.zeros(len(a))
    if not len(a):
        return out
    area_a, area_b = _signed_area(a), _signed_area(b)
    for s in range(0, len(a), _PAIR_CHUNK):
        sl = slice(s, s + _PAIR_CHUNK)
        inter = _clip_area(a[sl], b[sl])
        union = area_a[sl] + area_b[sl] - inter
        with np.errstate(invalid="ignore", divide="ignore"):
            out[sl] = np.where(union > 0, inter / np.where(union > 0, union, 1.0), 0.0)
        nan = ~(np.isfinite(a[sl]).all(axis=(1, 2)) & np.isfinite(b[sl]).all(axis=(1, 2)))
        out[sl][nan] = np.nan
    return out


def polygon_iou(a, b) -> np.ndarray:
    """Exact Jaccard index of every pair of convex quadrilaterals.

    Parameters
    ----------
    a : float (N, 4, 2)
    b : float (M, 4, 2)
        Convex polygons (grasp rectangles), either vertex orientation, pixels.

    Returns
    -------
    float64 (N, M)
        ``|a_i ∩ b_j| / |a_i ∪ b_j|``; intersections by convex clipping (:func:`paired_iou`),
        only for pairs whose bounding boxes overlap (the others are 0).
    """
    a = np.asarray(a, dtype=np.float64).reshape(-1, 4, 2)
    b = np.asarray(b, dtype=np.float64).reshape(-1, 4, 2)
    out = np.zeros((len(a), len(b)))
    if not (len(a) and len(b)):
        return out
    lo_a, hi_a, lo_b, hi_b = a.min(axis=1), a.max(axis=1), b.min(axis=1), b.max(axis=1)
    # bounding-box overlap (NaN boxes pass, so NaN corners give NaN like paired_iou)
    apart = ((lo_a[:, None] > hi_b[None]) | (lo_b[None] > hi_a[:, None])).any(axis=-1)
    i, j = np.nonzero(~apart)
    out[i, j] = paired_iou(a[i], b[j])
    return out


# ----------------------------------------------------------------------------------------------
# The rectangle metric


def _paired_matches(pa: np.ndarray, pb: np.ndarray, max_angle_deg: float, min_jaccard: float) -> np.ndarray:
    """Rectangle rule for corner pairs (P, 4, 2): angle within the limit (inclusive), IoU > min."""
    phi_a, phi_b = corners_to_params(pa)[:, 2], corners_to_params(pb)[:, 2]
    ok = angle_difference(phi_a, phi_b) <= math.radians(max_angle_deg) + _ANGLE_SLACK
    out = np.zeros(len(pa), dtype=bool)
    k = np.flatnonzero(ok)
    out[k] = paired_iou(pa[k], pb[k]) > min_jaccard  # IoU only where the angle already passes
    return out


def rectangle_matches(pred, truth, *, max_angle_deg: float = 30.0, min_jaccard: float = 0.25) -> np.ndarray:
    """Which predicted rectangles match which ground-truth rectangles (the rectangle metric).

    Parameters
    ----------
    pred : float (N, 4, 2)
    truth : float (M, 4, 2)
        Corners, pixels (module order: 0 → 1 along the closing direction).
    max_angle_deg : float
        Largest angle difference (mod π) of the closing directions, degrees; inclusive — a
        difference of exactly ``max_angle_deg`` (up to 1e-9 rad of rounding) matches.
    min_jaccard : float
        The Jaccard index must be strictly greater.

    Returns
    -------
    bool (N, M)
    """
    pa = np.asarray(pred, dtype=np.float64).reshape(-1, 4, 2)
    pb = np.asarray(truth, dtype=np.float64).reshape(-1, 4, 2)
    i, j = np.meshgrid(np.arange(len(pa)), np.arange(len(pb)), indexing="ij")
    i, j = i.ravel(), j.ravel()
    # cheap box test first: apart pairs have IoU 0 and can never match
    lo_a, hi_a, lo_b, hi_b = pa.min(axis=1), pa.max(axis=1), pb.min(axis=1), pb.max(axis=1)
    near = ~((lo_a[i] > hi_b[j]) | (lo_b[j] > hi_a[i])).any(axis=-1)
    i, j = i[near], j[near]
    out = np.zeros((len(pa), len(pb)), dtype=bool)
    out[i, j] = _paired_matches(pa[i], pb[j], max_angle_deg, min_jaccard)
    return out


def has_truth(truth_corners_per_image: list) -> np.ndarray:
    """Bool (n_images,): the images with at least one ground-truth rectangle (the evaluated ones)."""
    return np.array([np.asarray(t).reshape(-1, 4, 2).shape[0] > 0 for t in truth_corners_per_image],
                    dtype=bool)


def top1_accuracy(pred_corners_per_image: list, truth_corners_per_image: list, **kw) -> tuple[np.ndarray, float]:
    """Rectangle-metric accuracy of each image's top-1 prediction.

    Parameters
    ----------
    pred_corners_per_image : list of float (4, 2) or (K, 4, 2)
        Per image, its predicted rectangle, or its predictions best first (only the first is
        scored); ``K = 0`` (no prediction) counts as wrong.
    truth_corners_per_image : list of float (M, 4, 2)
        Per image, its ground-truth rectangles; ``M = 0`` leaves the image out.
    **kw
        ``max_angle_deg``, ``min_jaccard`` of :func:`rectangle_matches`.

    Returns
    -------
    correct : bool (n_images,)
        Whether the top-1 prediction matches some ground-truth rectangle; False for images
        left out (no ground truth) — :func:`has_truth` gives the evaluated images.
    accuracy : float
        ``correct[has_truth].mean()``; NaN when no image has ground truth.
    """
    if len(pred_corners_per_image) != len(truth_corners_per_image):
        raise ValueError(f"{len(pred_corners_per_image)} prediction lists for "
                         f"{len(truth_corners_per_image)} ground-truth lists")
    kw = {"max_angle_deg": 30.0, "min_jaccard": 0.25, **kw}
    n = len(truth_corners_per_image)
    top = np.full((n, 4, 2), np.nan)  # NaN corners never match
    for k, p in enumerate(pred_corners_per_image):  # per image, not per rectangle
        p = np.asarray(p, dtype=np.float64).reshape(-1, 4, 2)
        if len(p):
            top[k] = p[0]
    truths = [np.asarray(t, dtype=np.float64).reshape(-1, 4, 2) for t in truth_corners_per_image]
    counts = np.array([len(t) for t in truths], dtype=np.int64)
    image = np.repeat(np.arange(n), counts)
    truth = np.concatenate(truths, axis=0) if n else np.zeros((0, 4, 2))
    # every truth rectangle against its own image's top-1 prediction, all images at once
    hit = _paired_matches(top[image], truth, kw["max_angle_deg"], kw["min_jaccard"])
    correct = np.bincount(image, weights=hit, minlength=n) > 0
    evaluated = counts > 0
    acc = float(correct[evaluated].mean()) if evaluated.any() else float("nan")
    return correct, acc


# ----------------------------------------------------------------------------------------------
# Region-relative regression targets


def region_frame(xy, *, min_extent_px: float = 0.5) -> tuple[np.ndarray, float, np.ndarray]:
    """Centroid, major-axis angle and extent of one image region (PCA of its pixels).

    Parameters
    ----------
    xy : float (P, 2)
        Pixel coordinates ``(x, y)`` of the region.
    min_extent_px : float
        Floor of the extents (a one-pixel or one-line region still has a usable frame).

    Returns
    -------
    centroid : float64 (2,)
    axis_angle : float
        Angle of the major axis to the image horizontal, rad. Its sign (the axis is a line) is
        fixed so the third central moment along it is ≥ 0 — a convention that rotates with the
        region; for a symmetric region (|third moment| tiny) the angle is taken in ``[0, π)``.
    extent : float64 (2,)
        Standard deviations of the pixels along the major and the minor axis, px (the extent
        :func:`encode_targets` expects).
    """
    p = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    c = p.mean(axis=0)
    d = p - c
    evals, evecs = np.linalg.eigh(d.T @ d / len(p))
    major = evecs[:, 1]
    std = np.sqrt(np.maximum(evals[::-1], 0.0))
    t = d @ major
    m3 = float(np.mean(t ** 3))
    angle = math.atan2(major[1], major[0])
    if abs(m3) > 1e-9 * max(std[0], 1e-12) ** 3:
        angle = angle + (math.pi if m3 < 0 else 0.0)
        angle = math.atan2(math.sin(angle), math.cos(angle))
    else:
        angle = angle % math.pi
    return c, angle, np.maximum(std, min_extent_px)


def _frame(axis_angle, extent, n: int):
    a = np.broadcast_to(np.asarray(axis_angle, dtype=np.float64), (n,))
    e = np.broadcast_to(np.asarray(extent, dtype=np.float64), (n, 2))
    if not (e > 0).all():
        raise ValueError("extent must be > 0 along both axes")
    return a, np.cos(a), np.sin(a), e


def encode_targets(rects, centroid, axis_angle, extent) -> np.ndarray:
    """Rectangles relative to their object region, as regression targets.

    Parameters
    ----------
    rects : float (N, 5)
        ``x, y, phi, h, w`` (px, rad, px, px).
    centroid : float (N, 2)
        Region centroid, px.
    axis_angle : float (N,)
        Angle of the region's major axis to the image horizontal, rad (taken as a direction:
        adding π negates ``x', y'``; :func:`region_frame` fixes its sign).
    extent : float (N, 2)
        Region scale along its major and minor axis, px: the standard deviations of its pixels
        (as :func:`region_frame` returns); any positive scale inverts with the same value.

    Returns
    -------
    float64 (N, 6)
        ``x', y'``: the rectangle centre minus the centroid in the region frame (major, minor
        axis; minor = major turned +90°), divided by ``extent``; ``cos 2φ', sin 2φ'`` with
        ``φ' = φ − axis_angle`` (doubled: a closing direction is defined mod π); ``h, w`` (px).
        Rotating a rectangle and its region together leaves them unchanged.
    """
    r = np.asarray(rects, dtype=np.float64).reshape(-1, 5)
    _, ca, sa, e = _frame(axis_angle, extent, len(r))
    d = r[:, :2] - np.asarray(centroid, dtype=np.float64).reshape(-1, 2)
    along = ca * d[:, 0] + sa * d[:, 1]
    across = -sa * d[:, 0] + ca * d[:, 1]
    rel = 2.0 * (r[:, 2] - np.asarray(axis_angle, dtype=np.float64))
    return np.column_stack([along / e[:, 0], across / e[:, 1], np.cos(rel), np.sin(rel), r[:, 3], r[:, 4]])


def decode_targets(targets, centroid, axis_angle, extent) -> np.ndarray:
    """Inverse of :func:`encode_targets`: (N, 6) targets -> (N, 5) rectangles ``x, y, phi, h, w``.

    ``φ = atan2(sin 2φ', cos 2φ') / 2 + axis_angle`` mod π, so a non-unit ``(cos, sin)`` pair
    (e.g. a mean of unit vectors from a forest's leaves) decodes to its direction; a zero pair
    decodes to ``φ' = 0``.
    """
    t = np.asarray(targets, dtype=np.float64).reshape(-1, 6)
    a, ca, sa, e = _frame(axis_angle, extent, len(t))
    along, across = t[:, 0] * e[:, 0], t[:, 1] * e[:, 1]
    xy = np.asarray(centroid, dtype=np.float64).reshape(-1, 2) + np.column_stack(
        [ca * along - sa * across, sa * along + ca * across])
    phi = np.mod(0.5 * np.arctan2(t[:, 3], t[:, 2]) + a, np.pi)
    phi = np.where(phi >= np.pi, 0.0, phi)
    return np.column_stack([xy, phi, t[:, 4], t[:, 5]])


# ----------------------------------------------------------------------------------------------
# Selective grasp: free space at the jaw contacts (G5)


def _unit(v: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return v / np.where(n > 0, n, 1.0)


def free_space(points, contacts, outward, up, *, finger_width_m: float, finger_length_m: float,
               box_m: float = 0.07, bin_m: float = 0.002, tip_depth_m: float | None = None) -> np.ndarray:
    """Free space outside each jaw contact: the mode of the obstacle distances in its box.

    The box of a contact ``c`` lies in the frame ``o`` = ``outward``, ``u`` = ``up`` made
    orthogonal to ``o`` (Gram–Schmidt), ``s = o × u``. A point ``p`` is inside when, with
    ``d = p − c``,

    - ``0 ≤ d·o ≤ box_m`` (outside the contact, along the closing line, away from the grasp),
    - ``|d·s| ≤ finger_width_m / 2`` (across the finger),
    - ``−tip ≤ d·u ≤ finger_length_m − tip`` with ``tip = tip_depth_m`` (how far the fingertips
      reach past the contact, away from the palm; default ``finger_length_m / 2``: the finger
      pad centred on the contact). Passing the gripper's ``center_depth_m`` gives the box the
      finger of :func:`graspforge.stages.common.gripper.gripper_boxes` occupies.

    Parameters
    ----------
    points : float (P, 3)
        Obstacle points (camera frame), m — whatever the caller counts as clutter (e.g. the
        scene without the support plane).
    contacts : float (K, 3)
        Jaw contact points, m.
    outward : float (K, 3)
        Directions along the closing line away from the grasp centre (normalised here).
    up : float (K, 3)
        The approach reversed: from the fingertips toward the palm (for a camera looking down,
        toward the camera, ``(0, 0, −1)``).
    finger_width_m, finger_length_m : float
        Finger size across the closing line and along the approach, m.
    box_m : float
        Box length along ``outward``, m; an empty box scores this.
    bin_m : float
        Histogram bin of the distances ``d·o``, m (bins ``[k·bin_m, (k+1)·bin_m)`` from 0,
        the last one cut at ``box_m`` and closed).
    tip_depth_m : float or None
        See above.

    Returns
    -------
    float64 (K,)
        Per contact, the mode ``m`` of the distances ``d·o`` of the points inside its box: the
        centre of the lowest bin with the largest count, m; ``box_m`` when the box is empty.
    """
    if not (box_m > 0 and bin_m > 0 and finger_width_m > 0 and finger_length_m > 0):
        raise ValueError("box_m, bin_m, finger_width_m and finger_length_m must be > 0")
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    c = np.asarray(contacts, dtype=np.float64).reshape(-1, 3)
    o = _unit(np.broadcast_to(np.asarray(outward, dtype=np.float64), c.shape))
    u = np.broadcast_to(np.asarray(up, dtype=np.float64), c.shape)
    u = _unit(u - (u * o).sum(axis=1, keepdims=True) * o)
    s = np.cross(o, u)
    tip = 0.5 * finger_length_m if tip_depth_m is None else float(tip_depth_m)
    lo_u, hi_u = -tip, finger_length_m - tip
    n_bins = max(int(math.ceil(box_m / bin_m - 1e-9)), 1)
    edges = np.minimum(np.arange(n_bins + 1) * bin_m, box_m)
    centres = 0.5 * (edges[:-1] + edges[1:])
    out = np.full(len(c), float(box_m))
    if not (len(pts) and len(c)):
        return out
    # Candidates first: points sorted along the cloud's widest axis, each box's axis-aligned
    # bounds cut a contiguous run of them (searchsorted); the exact box test runs on those pairs.
    half = np.array([0.5 * box_m, 0.5 * finger_width_m, 0.5 * (hi_u - lo_u)])
    mid = c + half[0] * o + (0.5 * (lo_u + hi_u)) * u
    reach = np.abs(o) * half[0] + np.abs(s) * half[1] + np.abs(u) * half[2]   # (K, 3) AABB half-sizes
    ax = int(np.argmax(np.ptp(pts, axis=0)))
    order = np.argsort(pts[:, ax], kind="stable")
    sorted_pts = pts[order]
    xs = np.ascontiguousarray(sorted_pts[:, ax])
    others = [i for i in range(3) if i != ax]
    lo, hi = mid - reach, mid + reach
    start = np.searchsorted(xs, mid[:, ax] - reach[:, ax], side="left")
    count = np.searchsorted(xs, mid[:, ax] + reach[:, ax], side="right") - start
    # chunks of contacts holding about _FREE_CHUNK candidate pairs each
    cum = np.cumsum(count)
    cuts = np.unique(np.concatenate([[0], np.searchsorted(cum, np.arange(1, cum[-1] // _FREE_CHUNK + 1)
                                                           * _FREE_CHUNK, side="right"), [len(c)]]))
    for k0, k1 in zip(cuts[:-1], cuts[1:]):
        n_k = count[k0:k1]
        total = int(n_k.sum())
        if not total:
            continue
        k_loc = np.repeat(np.arange(k1 - k0), n_k)
        offset = np.arange(total) - np.repeat(np.cumsum(n_k) - n_k, n_k)
        k_idx = k0 + k_loc
        idx = start[k_idx] + offset
        near = np.ones(total, dtype=bool)
        for i in others:  # the bounds on the other two axes: a cheap cut before the exact test
            v = sorted_pts[idx, i]
            near &= (v >= lo[k_idx, i]) & (v <= hi[k_idx, i])
        idx, k_loc, k_idx = idx[near], k_loc[near], k_idx[near]
        d = sorted_pts[idx] - c[k_idx]
        do = np.einsum("ij,ij->i", d, o[k_idx])
        ds = np.einsum("ij,ij->i", d, s[k_idx])
        du = np.einsum("ij,ij->i", d, u[k_idx])
        inside = ((do >= 0) & (do <= box_m) & (np.abs(ds) <= half[1]) & (du >= lo_u) & (du <= hi_u))
        b = np.minimum((do[inside] / bin_m).astype(np.int64), n_bins - 1)
        hist = np.bincount(k_loc[inside] * n_bins + b, minlength=(k1 - k0) * n_bins).reshape(-1, n_bins)
        mode = centres[np.argmax(hist, axis=1)]  # argmax: the first (lowest) maximal bin
        out[k0:k1] = np.where(hist.any(axis=1), mode, box_m)
    return out


def selective_score(m_p, m_q, *, low_m: float = 0.02, high_m: float = 0.07) -> np.ndarray:
    """``r^κ = clip((min(m_p, m_q) − low_m) / (high_m − low_m), 0, 1)``; broadcasts (m in, unitless out)."""
    m = np.minimum(np.asarray(m_p, dtype=np.float64), np.asarray(m_q, dtype=np.float64))
    return np.clip((m - low_m) / (high_m - low_m), 0.0, 1.0)


def rectangle_contacts(rects, depth_at_centre, K) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Grasp centre and jaw contacts of rectangles, camera frame (camera looking down).

    The closing line lies at the centre's depth, parallel to the image plane, so its direction
    is ``(cos φ, sin φ, 0)`` and the opening ``w`` px spans ``w · z / f`` m with
    ``f = (fx + fy) / 2`` (the inverse of the ``rectangles`` stage's projection).

    Parameters
    ----------
    rects : float (N, 5)
        ``x, y, phi, h, w`` (px, rad, px, px).
    depth_at_centre : float (N,)
        Depth ``z`` of the rectangle centre, m.
    K : float (3, 3)
        Camera intrinsics.

    Returns
    -------
    centre, contact_p, contact_q : float64 (N, 3)
        ``centre`` back-projected from pixel ``(x, y)`` at depth ``z``; ``contact_p`` at the
        corner-0/3 end of the closing line (``centre − w z / (2f) · a``), ``contact_q`` at the
        corner-1/2 end (``centre + w z / (2f) · a``).
    """
    r = np.asarray(rects, dtype=np.float64).reshape(-1, 5)
    z = np.broadcast_to(np.asarray(depth_at_centre, dtype=np.float64), (len(r),))
    K = np.asarray(K, dtype=np.float64)
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    centre = np.column_stack([(r[:, 0] - cx) * z / fx, (r[:, 1] - cy) * z / fy, z])
    half = 0.5 * r[:, 4] * z / (0.5 * (fx + fy))
    a = np.column_stack([np.cos(r[:, 2]), np.sin(r[:, 2]), np.zeros(len(r))])
    return centre, centre - half[:, None] * a, centre + half[:, None] * a


def contact_free_space(points, rects, depth_at_centre, K, *, finger_width_m: float, finger_length_m: float,
                       box_m: float = 0.07, bin_m: float = 0.002,
                       tip_depth_m: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Free space ``m_p, m_q`` (N,) at both jaw contacts of rectangles seen by a downward camera.

    :func:`rectangle_contacts` then :func:`free_space` with ``outward`` = away from the other
    contact and ``up = (0, 0, −1)`` (toward the camera); ``selective_score(m_p, m_q)`` is G5's
    ``r^κ`` and its argmax over the candidate rectangles the selective grasp.
    """
    _, p, q = rectangle_contacts(rects, depth_at_centre, K)
    out = _unit(p - q)
    up = np.broadcast_to(np.array([0.0, 0.0, -1.0]), p.shape)
    m = free_space(points, np.concatenate([p, q]), np.concatenate([out, -out]), np.concatenate([up, up]),
                   finger_width_m=finger_width_m, finger_length_m=finger_length_m, box_m=box_m,
                   bin_m=bin_m, tip_depth_m=tip_depth_m)
    return m[:len(p)], m[len(p):]
