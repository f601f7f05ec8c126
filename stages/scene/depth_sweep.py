"""The ``depth_sweep`` stage (METHODS H5): every frame replayed with a growing share of its
transparent objects' depth missing, and everything depth-derived recomputed.

For each frame and each level ``ℓ = 0 … L−1`` with missing ratio ``r_ℓ`` (level 0 is the
nominal frame, ``r = 0``; then ``ratios``, default 0.1 … 0.7):

1. :func:`.missing_depth.remove_missing_depth` removes ``r`` of each transparent object's valid
   depth pixels as blobs (a test-time-only replica family; its own generator stream per level);
2. the depth is completed again (:func:`.frames.with_completion`, the ``frames`` stage's
   completion params), giving ``d̂``, σ and c on the perturbed depth;
3. the descriptors are recomputed on the perturbed frame: the 126 of METHODS B3 (only the
   depth-reading groups d, g, q, r; group a reads colour, which the family leaves alone), then
   the confidence-weighted groups w and f and the cue group c (METHODS H3,
   :mod:`.confidence_descriptors`).

Level 0 recomputes nothing the ``frames`` and ``descriptors`` stages already did differently:
its depth IS the stored depth, its completion the stored completion (same function, same
input), its 126 values equal the ``descriptors`` dataset bit for bit (tests/test_depth_sweep.py).

Rows: ``depth_sweep`` (Zarr, row-aligned with the candidates: ``values[candidate, level,
descriptor]``, descriptors in the order of :func:`sweep_feature_names`), and one
``depth_sweep_levels`` row per (frame, level): the ratio, the pixels removed, and the
histograms of ``1 − c`` over valid pixels whose measured depth is wrong (``|d − d_true| >
wrong_depth_m``) and right, over the workspace and over the transparent objects, from which the
study pools the ROC-AUC of the confidence exactly (up to the bin width) over any set of frames.
Frames without a noise-free depth (real captures) have empty histograms.

The stage is off by default (``enabled: false``: no rows, nothing computed): it costs about
``L`` times the descriptors of a frame. ``catalog/transparent.yaml`` turns it on.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field, replace

import numpy as np
import pyarrow as pa

from graspforge.schemas.transparent import DEPTH_SWEEP_LEVELS
from graspforge.schemas.confidence_descriptors import CONFIDENCE_REGISTRY
from graspforge.schemas.descriptors import REGISTRY
from graspforge.stages.scene.confidence_descriptors import (ConfidenceDescriptorParams,
                                                            compute_confidence_descriptors)
from graspforge.stages.scene.descriptors import _Evaluator
from graspforge.stages.scene.missing_depth import TARGETS, remove_missing_depth
from graspforge.stages.scene.rgbd import Frame

__all__ = ["SweepParams", "sweep_feature_names", "sweep_frame", "confidence_histograms", "run",
           "STAGE"]


def sweep_feature_names() -> list[str]:
    """The descriptor axis of ``depth_sweep.values``: the 126 of METHODS B3, then the
    confidence groups w, f, c (:data:`CONFIDENCE_REGISTRY` order)."""
    return [d.name for d in REGISTRY] + [d.name for d in CONFIDENCE_REGISTRY]


@dataclass(frozen=True)
class SweepParams:
    """Parameters of the ``depth_sweep`` stage.

    Attributes
    ----------
    enabled : bool
        Off (default): the stage writes no rows and computes nothing.
    ratios : tuple of float
        Missing ratios r of the levels after the nominal one, each in (0, 1], increasing.
    blob_px : float
        σ of the missing-depth blobs, px.
    targets : str
        ``"transparent"`` or ``"objects"`` (:mod:`.missing_depth`).
    wrong_depth_m : float
        A valid measured depth is wrong when ``|d − d_true|`` exceeds this, m (1 cm).
    hist_bins : int
        Bins of the ``1 − c`` histograms on [0, 1].
    confidence_descriptors : ConfidenceDescriptorParams
    """

    enabled: bool = False
    ratios: tuple[float, ...] = (0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7)
    blob_px: float = 6.0
    targets: str = "transparent"
    wrong_depth_m: float = 0.01
    hist_bins: int = 200
    confidence_descriptors: ConfidenceDescriptorParams = field(
        default_factory=ConfidenceDescriptorParams)

    def __post_init__(self) -> None:
        if not isinstance(self.enabled, bool):
            raise ValueError(f"enabled must be true or false, got {self.enabled!r}")
        r = tuple(float(x) for x in self.ratios)
        if any(not (0.0 < x <= 1.0) for x in r) or any(b <= a for a, b in zip(r, r[1:])):
            raise ValueError(f"ratios must be increasing numbers in (0, 1], got {self.ratios!r}")
        object.__setattr__(self, "ratios", r)
        if self.targets not in TARGETS:
            raise ValueError(f"targets must be one of {TARGETS}, got {self.targets!r}")
        if not (self.blob_px > 0 and self.wrong_depth_m > 0):
            raise ValueError("blob_px and wrong_depth_m must be > 0")
        if isinstance(self.hist_bins, bool) or not isinstance(self.hist_bins, int) \
                or self.hist_bins < 2:
            raise ValueError(f"hist_bins must be an integer >= 2, got {self.hist_bins!r}")

    @property
    def levels(self) -> tuple[float, ...]:
        """Missing ratio of every level, the nominal 0 first."""
        return (0.0, *self.ratios)


def confidence_histograms(frame: Frame, confidence: np.ndarray, depth: np.ndarray, *,
                          region: np.ndarray | None, wrong_depth_m: float, bins: int):
    """Histograms (int64 (bins,) each) of ``1 − c`` over the valid pixels of ``region`` whose
    measured depth is wrong / right against ``frame.depth_true``; None without a true depth."""
    truth = getattr(frame, "depth_true", None)
    if truth is None:
        return None
    valid = np.isfinite(depth) & np.isfinite(truth)
    if region is not None:
        valid &= region
    err = np.abs(np.where(valid, depth, 0.0) - np.where(valid, truth, 0.0))
    wrong = valid & (err > wrong_depth_m)
    right = valid & ~wrong
    u = np.clip(1.0 - np.asarray(confidence, dtype=np.float64), 0.0, 1.0)
    code = np.minimum((u * bins).astype(np.int64), bins - 1)
    return (np.bincount(code[wrong], minlength=bins).astype(np.int64),
            np.bincount(code[right], minlength=bins).astype(np.int64))


def sweep_frame(frame: Frame, candidates: pa.Table, *, params: SweepParams, descriptor_params,
                completion_params, gripper, rng: np.random.Generator):
    """Values (float32 (C, L, D)), one levels row per level (dicts of DEPTH_SWEEP_LEVELS
    columns) and per-level seconds per step (completion, descriptors, confidence)."""
    from graspforge.stages.scene.frames import with_completion
    from graspforge.stages.scene.missing_depth import target_labels

    levels = params.levels
    C, D = candidates.num_rows, len(REGISTRY) + len(CONFIDENCE_REGISTRY)
    values = np.zeros((C, len(levels), D), dtype=np.float32)
    seeds = rng.integers(0, 2 ** 63, size=len(levels), dtype=np.int64)
    ev = _Evaluator(frame, candidates, descriptor_params, gripper) if C else None
    nominal = ev.evaluate(frame)[0] if C else None
    labels = target_labels(frame, params.targets)
    tmask = (np.isin(frame.masks, labels) if labels else np.zeros(frame.depth.shape, bool))
    rows, seconds = [], []
    for lv, (r, seed) in enumerate(zip(levels, seeds)):
        t = {}
        miss = remove_missing_depth(frame, r, np.random.default_rng(int(seed)),
                                    blob_px=params.blob_px, targets=params.targets)
        if r == 0.0 and frame.depth_completed is not None:
            fr = frame  # the stored completion of the unchanged depth
            t["completion"] = 0.0
        else:
            fr, t["completion"] = with_completion(replace(frame, depth=miss.depth), completion_params)
        t0 = time.perf_counter()
        if C:
            base = nominal.copy() if r == 0.0 else ev.evaluate(fr, "dgqr", out=nominal.copy())[0]
            values[:, lv, :len(REGISTRY)] = base
        t["descriptors"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        filled = ~np.isfinite(fr.depth) & np.isfinite(fr.depth_completed)
        if C:
            conf, _ = compute_confidence_descriptors(
                fr, candidates, fr.depth_completed, fr.confidence, filled,
                params=params.confidence_descriptors, gripper=gripper)
            values[:, lv, len(REGISTRY):] = conf
        t["confidence_descriptors"] = time.perf_counter() - t0
        hists = [confidence_histograms(fr, fr.confidence, fr.depth, region=reg,
                                       wrong_depth_m=params.wrong_depth_m, bins=params.hist_bins)
                 for reg in (fr.workspace, tmask)]
        rows.append({
            "frame_id": frame.frame_id, "level": lv, "missing_ratio": float(r),
            "n_target_valid": miss.n_target_valid, "n_removed": miss.n_removed,
            "valid_depth_fraction": float(np.isfinite(fr.depth).mean()),
            "hist_wrong": None if hists[0] is None else hists[0][0].tolist(),
            "hist_right": None if hists[0] is None else hists[0][1].tolist(),
            "transparent_hist_wrong": None if hists[1] is None else hists[1][0].tolist(),
            "transparent_hist_right": None if hists[1] is None else hists[1][1].tolist(),
        })
        seconds.append(t)
    return values, rows, seconds


def run(frame: Frame, candidates: pa.Table, descriptor_params, frame_params, gripper, *,
        params: SweepParams, rng):
    """The ``depth_sweep`` stage (see the module docstring)."""
    from graspforge.stage import UnitOutput

    ids = np.asarray(candidates.column("candidate_id").to_numpy(zero_copy_only=False), dtype=np.int64)
    if not params.enabled:
        empty = pa.Table.from_pylist([], schema=DEPTH_SWEEP_LEVELS.schema)
        return UnitOutput(table=empty, arrays={"candidate_id": ids[:0], "values": np.zeros(
            (0, len(params.levels), len(sweep_feature_names())), dtype=np.float32)})
    values, rows, seconds = sweep_frame(frame, candidates, params=params,
                                        descriptor_params=descriptor_params,
                                        completion_params=frame_params.completion,
                                        gripper=gripper, rng=rng)
    t = pa.Table.from_pylist(rows, schema=DEPTH_SWEEP_LEVELS.schema)
    steps = sorted(seconds[0]) if seconds else []
    return UnitOutput(table=t, arrays={"candidate_id": ids, "values": values},
                      info={"level_seconds": {s: [float(x[s]) for x in seconds] for s in steps},
                            "n_candidates": int(candidates.num_rows)})


def _declare():
    from graspforge.stage import Gripper, Loaded, ParamsOf, Rng, Stage, Table

    return Stage("depth_sweep", run, per="frame",
                 inputs={"frame": Loaded("frames"), "candidates": Table("candidates"),
                         "descriptor_params": ParamsOf("descriptors"),
                         "frame_params": ParamsOf("frames"), "gripper": Gripper(), "rng": Rng()},
                 outputs=("depth_sweep", "depth_sweep_levels"), params=SweepParams, version=1,
                 description="descriptors and depth confidence recomputed with a growing share of "
                             "the transparent objects' depth missing (METHODS H5; off by default)")


STAGE = _declare()
