"""Cascade fusion and selective grasp of the rectangle forests (METHODS G4, G5), pure numpy.

A frame's object hypotheses ``h = 0..H−1`` each have one object-forest prediction and the
predictions of their surfels (``parent[s] = h``). These functions combine them:

- **Class posterior** (G4): ``E_h = β·p_h + (1 − β)·mean_{s ∈ h} p_s``; a hypothesis without
  surfels keeps ``p_h``.
- **Rectangles** are averaged in the vector space ``(x, y, cos 2φ, sin 2φ, h, w)`` (pixels;
  the angle doubled, so φ and φ + π, the same grasp, average to the same direction): the
  surfel mean is the plain mean of the surfels' rectangles, the fused rectangle
  ``β·r_h + (1 − β)·r̄_s`` with the same β as the posterior; a level without a rectangle
  (leaves that held no target) leaves the other one alone. A frame whose top-1 hypothesis
  has no rectangle at all counts as wrong.
- **Selective grasp** (G5) picks, per hypothesis, the candidate rectangle whose jaw boxes are
  most free (:func:`graspforge.stages.common.rectangle_geometry.selective_score`); ties keep
  the earliest candidate in the order fused, object, surfel mean, surfels, so an open table
  (every box empty) gives the fused rectangle.
- **Top-1 per frame**: the hypothesis with the largest maximum class posterior (the most
  confident recognition; ties: the first), so a single-object frame's top-1 is its object.
"""
from __future__ import annotations

import numpy as np

__all__ = ["rect_vector", "rect_from_vector", "fuse_posteriors", "fuse_rectangles",
           "choose_selective", "top1_per_frame"]


def rect_vector(rects: np.ndarray) -> np.ndarray:
    """(N, 5) rectangles ``x, y, φ, h, w`` → (N, 6) ``x, y, cos 2φ, sin 2φ, h, w``."""
    r = np.asarray(rects, dtype=np.float64).reshape(-1, 5)
    return np.stack([r[:, 0], r[:, 1], np.cos(2 * r[:, 2]), np.sin(2 * r[:, 2]), r[:, 3], r[:, 4]], axis=1)


def rect_from_vector(v: np.ndarray) -> np.ndarray:
    """Inverse of :func:`rect_vector` for averaged vectors: φ = atan2(s, c)/2 in [0, π)."""
    v = np.asarray(v, dtype=np.float64).reshape(-1, 6)
    phi = np.mod(0.5 * np.arctan2(v[:, 3], v[:, 2]), np.pi)
    return np.stack([v[:, 0], v[:, 1], phi, v[:, 4], v[:, 5]], axis=1)


def _group_mean(values: np.ndarray, parent: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Mean of ``values`` (S, K) per parent in ``[0, n)``; rows with a parent outside, or with a
    NaN (a surfel whose leaves held no rectangle), are ignored.
    Returns the means (n, K) (NaN without members) and the member counts (n,)."""
    parent = np.asarray(parent, dtype=np.int64)
    ok = (parent >= 0) & (parent < n) & np.isfinite(values).all(axis=1)
    count = np.bincount(parent[ok], minlength=n).astype(np.float64)
    sums = np.zeros((n, values.shape[1]))
    np.add.at(sums, parent[ok], values[ok])
    with np.errstate(invalid="ignore", divide="ignore"):
        return sums / count[:, None], count


def fuse_posteriors(p_obj: np.ndarray, p_surf: np.ndarray, parent: np.ndarray, beta: float
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Fused class posteriors.

    Parameters
    ----------
    p_obj : float (H, C)
        Object-forest posteriors of the hypotheses.
    p_surf : float (S, C)
        Surfel-forest posteriors of the surfels.
    parent : int (S,)
        Hypothesis of each surfel (row of ``p_obj``).
    beta : float
        Weight of the object level, in [0, 1].

    Returns
    -------
    fused : float (H, C)
        ``β·p_obj + (1 − β)·mean p_surf`` (``p_obj`` where a hypothesis has no surfels).
    surf_mean : float (H, C)
        Mean surfel posterior per hypothesis (NaN rows without surfels): the surfel-only
        prediction.
    """
    p_obj = np.asarray(p_obj, dtype=np.float64)
    mean, count = _group_mean(np.asarray(p_surf, dtype=np.float64).reshape(-1, p_obj.shape[1]),
                              parent, p_obj.shape[0])
    fused = np.where(count[:, None] > 0, beta * p_obj + (1.0 - beta) * np.nan_to_num(mean), p_obj)
    return fused, mean


def fuse_rectangles(r_obj: np.ndarray, r_surf: np.ndarray, parent: np.ndarray, beta: float
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Surfel-mean and fused rectangles (H, 5) each, from the object rectangles (H, 5) and the
    surfel rectangles (S, 5) (see the module docstring); without surfels both are the object's."""
    r_obj = np.asarray(r_obj, dtype=np.float64).reshape(-1, 5)
    v_obj = rect_vector(r_obj)
    mean, count = _group_mean(rect_vector(r_surf), parent, r_obj.shape[0])
    has = count[:, None] > 0
    obj_ok = np.isfinite(v_obj).all(axis=1, keepdims=True)
    v_mean = np.where(has, mean, v_obj)
    # either level missing (no surfel, or leaves without a rectangle): the other one alone
    v_fused = np.where(has & obj_ok, beta * v_obj + (1.0 - beta) * v_mean, np.where(obj_ok, v_obj, v_mean))
    return rect_from_vector(v_mean), rect_from_vector(v_fused)


def choose_selective(scores: np.ndarray, valid: np.ndarray | None = None) -> np.ndarray:
    """Index of the best candidate per row: argmax of ``scores`` (H, K) over the valid ones,
    ties to the lowest index (``np.argmax`` keeps the first maximum)."""
    s = np.asarray(scores, dtype=np.float64)
    if valid is not None:
        s = np.where(valid, s, -np.inf)
    s = np.where(np.isnan(s), -np.inf, s)
    return np.argmax(s, axis=1)


def top1_per_frame(confidence: np.ndarray, frame_codes: np.ndarray, n_frames: int) -> np.ndarray:
    """Row of the most confident hypothesis of each frame (−1 for a frame without one).

    ``confidence`` (H,), ``frame_codes`` (H,) in ``[0, n_frames)``; ties go to the first row.
    """
    conf = np.asarray(confidence, dtype=np.float64)
    codes = np.asarray(frame_codes, dtype=np.int64)
    order = np.lexsort((np.arange(conf.shape[0]), -np.nan_to_num(conf, nan=-np.inf), codes))
    first = np.ones(order.shape[0], dtype=bool)
    first[1:] = codes[order][1:] != codes[order][:-1]
    out = np.full(n_frames, -1, dtype=np.int64)
    out[codes[order][first]] = order[first]
    return out
