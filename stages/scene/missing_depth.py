"""The missing-depth family (METHODS H5): remove a share of each target object's valid depth as
spatially correlated blobs, the way a sensor loses a transparent part.

It is a perturbation replica family applied at TEST time only (the ``depth_sweep`` stage replays
every frame at each ratio r; the models are fitted on the nominal frames). For a frame, a ratio
``r`` and a generator:

1. one field: white noise ``N(0, 1)`` of the image size, smoothed by a Gaussian of σ =
   ``blob_px`` pixels (:func:`scipy.ndimage.gaussian_filter`, ``mode="reflect"``);
2. per target object ``k`` (mask label), with ``V_k`` its valid depth pixels: the
   ``round(r·|V_k|)`` pixels of ``V_k`` with the LOWEST field values become NaN (a stable sort,
   so ties are broken by the pixel index). Low values of a smooth field are blobs; taking an
   exact count per object (rather than thresholding the field) makes the removed share exact
   whatever the field's statistics, and the same for a large and a small object.

Targets (``targets``): ``"transparent"`` (default: the objects the frame records as
transparent, ``Frame.objects[k - 1].transparent``), or ``"objects"`` (every mask label ≥ 1: a
real frame with masks but no transparency flags). A frame without masks, or with no target, is
returned unchanged (nothing removed) and says so in the counts.

``r = 0`` draws nothing and returns the input depth itself (bit for bit the nominal frame).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from graspforge.stages.scene.rgbd import Frame

__all__ = ["TARGETS", "MissingDepth", "target_labels", "remove_missing_depth"]

#: which mask labels lose depth
TARGETS = ("transparent", "objects")


@dataclass(frozen=True)
class MissingDepth:
    """The result of :func:`remove_missing_depth`.

    Attributes
    ----------
    depth : float32 (H, W)
        The depth with the removed pixels NaN (the input array itself when nothing is removed).
    removed : bool (H, W)
        Pixels made invalid here.
    n_target_valid : int
        Valid depth pixels of the target objects before the removal.
    n_removed : int
        ``Σ_k round(r·|V_k|)``.
    """

    depth: np.ndarray
    removed: np.ndarray
    n_target_valid: int
    n_removed: int


def target_labels(frame: Frame, targets: str = "transparent") -> list[int]:
    """Mask labels (≥ 1) of the objects the family acts on (see the module docstring)."""
    if targets not in TARGETS:
        raise ValueError(f"targets must be one of {TARGETS}, got {targets!r}")
    if frame.masks is None:
        return []
    if targets == "objects":
        return [int(k) for k in np.unique(frame.masks) if k >= 1]
    return [k for k, o in enumerate(frame.objects, start=1) if getattr(o, "transparent", False)]


def remove_missing_depth(frame: Frame, ratio: float, rng: np.random.Generator, *,
                         blob_px: float = 6.0, targets: str = "transparent") -> MissingDepth:
    """Remove ``ratio`` of each target object's valid depth pixels as blobs.

    Parameters
    ----------
    frame : Frame
        Its ``depth`` (m, NaN invalid) and ``masks`` are read, nothing is modified.
    ratio : float
        r in [0, 1].
    rng : numpy.random.Generator
        Source of the field (one ``standard_normal((H, W))`` draw when ``ratio > 0``).
    blob_px : float
        σ of the smoothing Gaussian, px: the blobs' size scale.
    targets : str
        ``"transparent"`` or ``"objects"``.

    Returns
    -------
    MissingDepth
    """
    if not 0.0 <= ratio <= 1.0:
        raise ValueError(f"ratio must be in [0, 1], got {ratio!r}")
    if not blob_px > 0:
        raise ValueError(f"blob_px must be > 0, got {blob_px!r}")
    depth = frame.depth
    valid = np.isfinite(depth)
    labels = target_labels(frame, targets)
    if labels:
        target = np.isin(frame.masks, labels) & valid
        n_target = int(target.sum())
    else:
        n_target = 0
    removed = np.zeros(depth.shape, dtype=bool)
    if ratio == 0.0 or n_target == 0:
        return MissingDepth(depth, removed, n_target, 0)
    field = ndimage.gaussian_filter(rng.standard_normal(depth.shape), sigma=float(blob_px),
                                    mode="reflect")
    masks = frame.masks.reshape(-1)
    flat_valid = valid.reshape(-1)
    f = field.reshape(-1)
    out = removed.reshape(-1)
    n_removed = 0
    for k in labels:  # a handful of objects per frame; the pixels themselves are vectorised
        idx = np.flatnonzero((masks == k) & flat_valid)
        n = int(round(ratio * idx.size))
        if n:
            out[idx[np.argsort(f[idx], kind="stable")[:n]]] = True
            n_removed += n
    new = depth.copy()
    new[removed] = np.nan
    return MissingDepth(new, removed, n_target, n_removed)
