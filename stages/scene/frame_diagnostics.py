"""Why a frame has few candidates: one ``frame_diagnostics`` row per frame, never a silent zero.

For every frame the row holds the candidates found and the shares behind them (valid depth,
support-plane inliers, workspace, foreground, object hypotheses, lines passing the tests). A
frame with fewer than ``min_candidates`` candidates is *flagged* and gets the first reason that
applies, in this order (each says what to do):

1. ``too little valid depth``: less than ``min_valid_share`` of the pixels has depth;
2. ``no support surface``: no plane holds enough of the valid depth and the frame has no masks;
3. ``no foreground inside the workspace``: nothing rises ``min_height_m`` above the support
   inside the workspace (or every segment there was dropped as structure or noise);
4. ``every line failed the antipodal test``: object hypotheses exist, but no closing line
   across them has both jaw contacts inside the friction cone;
5. ``too few grasp positions``: lines pass, but fewer than ``min_candidates`` survive the
   other tests, the workspace height range and non-maximum suppression.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pyarrow as pa

from graspforge.schemas import FRAME_DIAGNOSTICS

from graspforge.stages.scene.candidates import CandidateParams, evaluate_lines, prepare
from graspforge.stages.scene.rgbd import Frame

__all__ = ["DiagnosticsParams", "diagnose_frame", "frame_stats", "STAT_KEYS"]


@dataclass(frozen=True)
class DiagnosticsParams:
    """Parameters of :func:`diagnose_frame`.

    Attributes
    ----------
    min_candidates : int
        A frame with fewer candidates is flagged.
    min_valid_share : float
        Below this share of valid-depth pixels the reason is "too little valid depth".
    """

    min_candidates: int = 10
    min_valid_share: float = 0.2

    def __post_init__(self) -> None:
        v = self.min_candidates
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 0:
            raise ValueError(f"min_candidates must be a non-negative integer, got {v!r}")
        w = self.min_valid_share
        if isinstance(w, bool) or not isinstance(w, (int, float)) or not 0 <= w <= 1:
            raise ValueError(f"min_valid_share must lie in [0, 1], got {w!r}")
        object.__setattr__(self, "min_valid_share", float(w))


#: Frame statistics the candidate search measures (:func:`frame_stats`), in the order of the
#: float64 vector the ``candidates`` unit stores beside its table.
STAT_KEYS = ("foreground_share", "workspace_share", "instances", "lines", "antipodal_lines",
             "passing_lines", "dropped_small", "dropped_long", "dropped_border", "from_masks")


def frame_stats(prep, lines: dict | None) -> np.ndarray:
    """The statistics of one frame's candidate search, float64 (len(STAT_KEYS),).

    Parameters
    ----------
    prep : graspforge.stages.scene.candidates.Prepared
    lines : dict or None
        :func:`~graspforge.stages.scene.candidates.evaluate_lines` of the frame (None: not evaluated,
        no object hypothesis).
    """
    ws = prep.workspace
    out = {"foreground_share": float(prep.foreground.sum() / ws.sum()) if ws.any() else 0.0,
           "workspace_share": float(ws.mean()), "instances": prep.n_instances,
           "lines": 0, "antipodal_lines": 0, "passing_lines": 0,
           "from_masks": float(prep.source == "masks")}
    if lines is not None:
        ok = lines["fit"] & lines["antipodal"] & lines["gap"] & lines["fingers"] & lines["palm"]
        out.update(lines=ok.size, antipodal_lines=int(lines["antipodal"].sum()),
                   passing_lines=int(ok.sum()))
    for k in ("small", "long", "border"):
        out[f"dropped_{k}"] = prep.dropped.get(k, 0)
    return np.array([float(out[k]) for k in STAT_KEYS], dtype=np.float64)


def diagnose_frame(frame: Frame, candidates: pa.Table, *, params: DiagnosticsParams,
                   candidate_params: CandidateParams, source: str, kind: str,
                   stats: np.ndarray | None = None) -> pa.Table:
    """The ``frame_diagnostics`` row of one frame.

    Parameters
    ----------
    frame : Frame
        With its support surface and workspace (as stored by the ``frames`` stage).
    candidates : pyarrow.Table
        The frame's candidates (CANDIDATES schema).
    params : DiagnosticsParams
    candidate_params : CandidateParams
        The params the candidates were generated with.
    source, kind : str
        The frame's catalog source and kind (``real`` / ``rendered``).
    stats : float64 (len(STAT_KEYS),) or None
        :func:`frame_stats` as the candidate search measured them (the pipeline stores them
        with the candidates); None: measured here again.

    Returns
    -------
    pyarrow.Table
        One row, FRAME_DIAGNOSTICS schema.
    """
    p = candidate_params
    if stats is None:
        prep = prepare(frame, p)
        stats = frame_stats(prep, evaluate_lines(frame, p, prep) if prep.n_instances else None)
    st = dict(zip(STAT_KEYS, np.asarray(stats, dtype=np.float64).tolist()))
    n = int(candidates.num_rows)
    depth = np.asarray(frame.depth)
    valid_share = float(np.isfinite(depth).mean())
    sup_share = None
    if frame.support_inliers is not None:
        nv = int(np.isfinite(depth).sum())
        sup_share = float((frame.support_inliers & np.isfinite(depth)).sum() / max(nv, 1))
    flagged = n < params.min_candidates
    row = {"frame_id": frame.frame_id, "source": source, "kind": kind, "candidates": n,
           "min_candidates": int(params.min_candidates), "support_inlier_share": sup_share,
           "foreground_share": st["foreground_share"], "valid_depth_share": valid_share,
           "workspace_share": st["workspace_share"], "instances": int(st["instances"]),
           "passing_lines": int(st["passing_lines"]), "antipodal_lines": int(st["antipodal_lines"]),
           "lines": int(st["lines"]), "flagged": bool(flagged),
           "reason": _reason(frame, st, params, p, valid_share, n) if flagged else None}
    return pa.Table.from_pylist([row], schema=FRAME_DIAGNOSTICS.schema)


def _reason(frame, st, params, p, valid_share, n) -> str:
    if valid_share < params.min_valid_share:
        return (f"too little valid depth: {valid_share:.0%} of the pixels (needs "
                f"{params.min_valid_share:.0%}); check the depth convention and the sensor range")
    if not st["from_masks"] and frame.support_plane is None and frame.layout is None:
        return ("no support surface: no plane facing the camera holds enough of the valid depth; "
                "declare the frame's workspace (mask, polygon or box) or give object masks")
    if st["instances"] == 0:
        dropped = ", ".join(f"{int(st['dropped_' + k])} {k}" for k in ("small", "long", "border")
                            if st["dropped_" + k])
        return (f"no foreground inside the workspace: nothing rises {p.min_height_m * 1e3:.0f} mm "
                f"above the support surface in the workspace ({st['workspace_share']:.0%} of the "
                "image)" + (f"; segments dropped: {dropped}" if dropped else ""))
    if st["antipodal_lines"] == 0:
        return (f"every line failed the antipodal test: {int(st['lines'])} lines across "
                f"{int(st['instances'])} object hypotheses, no pair of jaw contacts inside the "
                "friction cone")
    return (f"too few grasp positions: {n} candidates, {int(st['passing_lines'])} of "
            f"{int(st['lines'])} lines pass every test ({int(st['antipodal_lines'])} antipodal)")


# -- the stage ---------------------------------------------------------------------------------
def run(entry, frame: Frame, candidates, candidate_arrays, candidate_params, *, params: DiagnosticsParams):
    """The ``frame_diagnostics`` stage: one row per frame saying why it has few candidates."""
    return diagnose_frame(frame, candidates, params=params, candidate_params=candidate_params,
                          source=entry.source, kind=entry.kind, stats=candidate_arrays["frame_stats"])


def _declare():
    from graspforge.stage import Arrays, Entry, Loaded, ParamsOf, Stage, Table

    return Stage("frame_diagnostics", run, per="frame",
                 inputs={"entry": Entry(), "frame": Loaded("frames"), "candidates": Table("candidates"),
                         "candidate_arrays": Arrays("candidates"), "candidate_params": ParamsOf("candidates")},
                 outputs=("frame_diagnostics",), params=DiagnosticsParams, version=1,
                 description="per frame: support, workspace, objects found and why candidates are few")


STAGE = _declare()
