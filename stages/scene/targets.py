"""The ``targets`` stage: which object to grasp first in a frame (METHODS I2–I4, papers/002).

Per frame: the detections (:mod:`.detections`: simulated from the render's ground truth for a
rendered scene; the frame's own instance masks and the catalog's class/material table for a
real capture), then :func:`.target_selection.select_target` under every selection *variant*:

- ``ours``: METHODS I2–I4 with :class:`TargetParams.selection` (the paper's values);
- ``highest``: the baseline that takes the detection of least median depth on the raw masks
  (no refinement, no block, no score);
- the ablations ``no_M``, ``no_P``, ``no_O``, ``no_A``, ``no_B`` (that weight 0), ``no_H`` (no
  hard block) and ``no_refinement`` (raw masks);
- the sensitivity variants ``w_M±20%``, ``w_P±20%``, ``tau±20%``.

One row per (variant, detection) with every term raw and normalised, ρ, the block flag and its
reason, the score and whether the detection is the variant's target
(:data:`graspforge.schemas.TARGETS`). The third baseline of METHODS I5 (the best-scored grasp
anywhere) needs no detection: the study takes it from the ``candidates`` dataset.

Depth: the sensor depth (``frame.depth``, m) in millimetres, NaN → 0 (invalid). Randomness: the
simulated detector's draws come from the unit's generator (:func:`.detections.simulate_detections`
documents their order); the selection draws nothing.

Real frames: a capture's instance labels (``frame.masks`` from its ``segmask`` files) become
detections with confidence 1; their class and material come from ``instance_classes`` rows
``[frame_id, label, class, material]`` (a label not listed: ``""`` / ``""``, which scores
M = 0.55 and is neither deformable nor rigid-like). A frame without masks has no detection (no
rows; its unit notes say so).
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
import pyarrow as pa

from graspforge.schemas.targets import TARGETS
from graspforge.stage import Entry, Loaded, Rng, Stage, UnitOutput
from graspforge.stages.scene.detections import (DetectorParams, detections_from_masks,
                                                simulate_detections)
from graspforge.stages.scene.rgbd import Frame
from graspforge.stages.scene.target_selection import SelectionParams, reselect, select_target

__all__ = ["TargetParams", "VARIANTS", "variant_params", "frame_targets", "run", "STAGE"]

#: Selection variants in output order (``highest`` is not a :class:`SelectionParams` variant).
VARIANTS = ("ours", "highest", "no_M", "no_P", "no_H", "no_O", "no_A", "no_B", "no_refinement",
            "w_M-20%", "w_M+20%", "w_P-20%", "w_P+20%", "tau-20%", "tau+20%")


@dataclass(frozen=True)
class TargetParams:
    """Params of the ``targets`` stage.

    Attributes
    ----------
    detector : DetectorParams
        The simulated detector (rendered scenes).
    selection : SelectionParams
        METHODS I2–I4 (``ours``; every other variant is derived from it).
    variants : bool
        Also compute the ablation and sensitivity variants (False: ``ours`` and ``highest``).
    instance_classes : tuple of (frame_id, label, class, material)
        Real frames: the class and material of each instance label.
    """

    detector: DetectorParams = field(default_factory=DetectorParams)
    selection: SelectionParams = field(default_factory=SelectionParams)
    variants: bool = True
    instance_classes: tuple = ()

    def __post_init__(self) -> None:
        rows = []
        for r in self.instance_classes:
            if len(r) != 4:
                raise ValueError(f"instance_classes rows are [frame_id, label, class, material], got {r!r}")
            rows.append((str(r[0]), int(r[1]), str(r[2] or ""), str(r[3] or "")))
        object.__setattr__(self, "instance_classes", tuple(rows))


def variant_params(name: str, base: SelectionParams) -> SelectionParams:
    """The :class:`SelectionParams` of a variant (``ours`` → ``base``)."""
    if name == "ours":
        return base
    if name in ("no_M", "no_P", "no_O", "no_A", "no_B"):
        return replace(base, **{f"w_{name[3:]}": 0.0})
    if name == "no_H":
        return replace(base, use_block=False)
    if name == "no_refinement":
        return replace(base, refine=False)
    for key, attr in (("w_M", "w_M"), ("w_P", "w_P"), ("tau", "tau")):
        if name.startswith(key + "-") or name.startswith(key + "+"):
            f = 0.8 if name[len(key)] == "-" else 1.2
            return replace(base, **{attr: getattr(base, attr) * f})
    raise ValueError(f"unknown variant {name!r} (known: {', '.join(VARIANTS)})")


def _rows(frame_id, source, variant, dets, sel, target, object_ids) -> list[dict]:
    out = []
    for i, d in enumerate(dets):
        z = float(sel.z_mm[i])
        out.append({
            "frame_id": frame_id, "source": source, "variant": variant, "detection": i,
            "label": int(d.label), "object_id": object_ids.get(int(d.label)),
            "object_class": d.object_class, "material": d.material,
            "confidence": float(d.confidence), "area_px": int(sel.area_px[i]),
            "z_mm": z if np.isfinite(z) else None, "refine_path": sel.refine_path[i],
            "boundary_ratio": float(sel.boundary_ratio[i]), "iou_sum": float(sel.iou_sum[i]),
            "rho": float(sel.rho[i]), "E": float(sel.E[i]), "B": float(sel.B[i]),
            "O": float(sel.O[i]), "A": float(sel.A[i]), "P": float(sel.P[i]),
            "C": float(sel.C[i]), "M": float(sel.M[i]), "deformable": bool(sel.deformable[i]),
            "rigid_like": bool(sel.rigid_like[i]), "blocked": bool(sel.blocked[i]),
            "block_reason": sel.block_reason[i], "score": float(sel.score[i]),
            "selected": i == target})
    return out


def frame_targets(frame: Frame, dets: list, params: TargetParams, source: str = "") -> pa.Table:
    """The ``targets`` rows of one frame's detections (every variant; module docstring)."""
    depth_mm = np.nan_to_num(np.asarray(frame.depth, dtype=np.float64) * 1000.0, nan=0.0)
    masks = (np.stack([d.mask for d in dets]) if dets
             else np.zeros((0,) + frame.depth.shape, dtype=bool))
    classes = [d.object_class for d in dets]
    materials = [d.material for d in dets]
    conf = np.array([d.confidence for d in dets], dtype=np.float64)
    object_ids = {k: o.object_id for k, o in enumerate(frame.objects, start=1)}
    names = VARIANTS if params.variants else ("ours", "highest")
    # two selections (refined and raw masks); every other variant only re-scores the refined one
    base = select_target(masks, depth_mm, classes, materials, conf, params.selection)
    raw = select_target(masks, depth_mm, classes, materials, conf,
                        replace(params.selection, refine=False))
    rows: list[dict] = []
    for name in names:
        if name == "highest":
            sel = reselect(raw, replace(params.selection, use_block=False))
            z = np.where(np.isfinite(sel.z_mm), sel.z_mm, np.inf)
            target = int(np.argmin(z)) if len(dets) and np.isfinite(z).any() else -1
        else:
            sel = (base if name == "ours" else raw if name == "no_refinement"
                   else reselect(base, variant_params(name, params.selection)))
            target = int(sel.target)
        rows += _rows(frame.frame_id, source, name, dets, sel, target, object_ids)
    return pa.Table.from_pylist(rows, schema=TARGETS.schema)


def run(entry, frame: Frame, *, params: TargetParams, rng) -> UnitOutput:
    """Detect, then select under every variant (module docstring)."""
    note = {}
    if entry.kind == "rendered":
        dets = simulate_detections(frame, params.detector, rng)
    elif frame.masks is None:
        dets = []
        note["no_detections"] = "the capture declares no instance masks (segmask files)"
    else:
        table = {lab: (cls, mat) for fid, lab, cls, mat in params.instance_classes
                 if fid == frame.frame_id}
        dets = detections_from_masks(frame.masks, table)
    note["n_detections"] = len(dets)
    return UnitOutput(table=frame_targets(frame, dets, params, source=entry.source), info=note)


STAGE = Stage("targets", run, per="frame",
              inputs={"entry": Entry(), "frame": Loaded("frames"), "rng": Rng()},
              outputs=("targets",), params=TargetParams, version=1,
              description="detections and the first target to grasp under every selection variant "
                          "(METHODS I2-I4)")
