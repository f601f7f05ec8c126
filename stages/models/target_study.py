"""The first-target study (METHODS I5, papers/002): TSA, FSR and SDR per method, with
layout-cluster bootstrap intervals, exact paired sign-flip tests, ablations and sensitivity.

Inputs: the ``targets`` rows (every selection variant, :mod:`graspforge.stages.scene.targets`),
the ``frames`` index (objects, support graph, layout type), the ``candidates`` and their
``candidate_labels`` (ground-truth feasibility from the real fcl / robustness labeller).

**Outcomes are simulation proxies** (the paper ran a robot; this decides from the scene's
ground truth), per frame and method, for the chosen target ``k`` (a mask label):

- *resting on k*: every object that rests on ``k``, directly or through others (the transitive
  closure of the frame's ``rests_on`` graph);
- *first grasp*: for a rigid ``k``, the best-scored candidate centred on ``k`` (``candidates``'
  ``score``, ties by candidate id); for a deformable ``k`` no candidate (a free sheet is
  pinched: the rigid-body labels say nothing about fabric);
- **acceptable** (TSA): nothing rests on ``k`` (it is on top of its stack, and taking it first
  moves nothing else). Choice: a rule standing in for the paper's two human annotators
  ("physical accessibility and expected disturbance risk"), applied to every method alike;
  whether the grasp then works is FSR's business, not TSA's;
- **first-grasp success** (FSR): a rigid ``k``: its first grasp is feasible and no rigid-like
  object rests on it (a tool on top makes the lift fail); a deformable ``k``: nothing rests on it
  (a pinned sheet drags or tears out);
- **severe disturbance** (SDR): some non-target object moves: anything resting on ``k``.
  Collisions of the gripper with a neighbour are not counted as disturbance (the labeller says
  a grasp collides, not with what): a known gap of this proxy.

No target (every detection blocked, or nothing detected): not acceptable, no success, no
disturbance. Methods: ``ours`` and its ablation / sensitivity variants and ``highest`` from the
``targets`` rows; ``best_grasp`` (the best-scored grasp anywhere, no preselection: METHODS I5's
third baseline) is the frame's top candidate, its target the object under it.

Statistics: a *layout* is a scene (its trials share objects and placement, METHODS I5's 3
trials with independent sensor noise); rates are over frames; 95 % intervals from
``n_resamples`` layout-cluster bootstrap resamples stratified by layout type (per type: its
layouts drawn with replacement; the rate of the pooled frames); the 6 paired tests (ours vs
highest and vs best_grasp on TSA, FSR, SDR) are exact sign-flip tests on the per-layout count
differences, Holm-adjusted over the 6.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd
import pyarrow as pa

from graspforge import seeds as seeding
from graspforge.schemas.targets import TARGET_COMPARISONS, TARGET_METRICS, TARGET_OUTCOMES
from graspforge.stages.models import statistics as st
from graspforge.stages.scene.target_selection import is_rigid_like

__all__ = ["TargetStudyParams", "PAPER", "rest_closure", "frame_outcomes", "layout_bootstrap",
           "run", "STAGE"]

METRICS = ("tsa", "fsr", "sdr")
MAIN = ("ours", "highest", "best_grasp")
ABLATIONS = ("no_M", "no_P", "no_H", "no_O", "no_A", "no_B", "no_refinement")
SENSITIVITY = ("w_M-20%", "w_M+20%", "w_P-20%", "w_P+20%", "tau-20%", "tau+20%")
#: papers/002, Tables 2-4: (method, layout type, metric) → rate.
PAPER = {
    ("ours", "all", "tsa"): 0.867, ("ours", "all", "fsr"): 0.808, ("ours", "all", "sdr"): 0.083,
    ("highest", "all", "tsa"): 0.683, ("highest", "all", "fsr"): 0.617, ("highest", "all", "sdr"): 0.183,
    ("best_grasp", "all", "tsa"): 0.600, ("best_grasp", "all", "fsr"): 0.700,
    ("best_grasp", "all", "sdr"): 0.275,
    ("highest", "rigid_on_deformable", "tsa"): 0.533, ("best_grasp", "rigid_on_deformable", "tsa"): 0.433,
    ("ours", "rigid_on_deformable", "tsa"): 0.900,
    ("highest", "deformable_on_rigid", "tsa"): 0.700, ("best_grasp", "deformable_on_rigid", "tsa"): 0.600,
    ("ours", "deformable_on_rigid", "tsa"): 0.900,
    ("highest", "adjacent", "tsa"): 0.867, ("best_grasp", "adjacent", "tsa"): 0.767,
    ("ours", "adjacent", "tsa"): 0.933,
    ("highest", "multi_layer", "tsa"): 0.633, ("best_grasp", "multi_layer", "tsa"): 0.600,
    ("ours", "multi_layer", "tsa"): 0.733,
    ("no_O", "all", "sdr"): 0.167, ("no_A", "all", "sdr"): 0.133, ("no_B", "all", "fsr"): 0.758,
}


@dataclass(frozen=True)
class TargetStudyParams:
    """Params of the study.

    Attributes
    ----------
    n_resamples : int
        Layout-cluster bootstrap resamples (METHODS I5: 10,000).
    max_exact : int
        Exact sign-flip enumeration up to this many non-zero layout differences (Monte Carlo
        beyond, with its rng).
    """

    n_resamples: int = 10_000
    max_exact: int = 44

    def __post_init__(self) -> None:
        if int(self.n_resamples) < 100:
            raise ValueError(f"n_resamples must be >= 100, got {self.n_resamples!r}")
        if not 1 <= int(self.max_exact) <= 44:
            raise ValueError(f"max_exact must be in [1, 44], got {self.max_exact!r}")


def rest_closure(rests_on: list[list[int]]) -> list[set[int]]:
    """Per object (0-based position, labels 1-based), the labels of every object resting on it
    directly or through others."""
    n = len(rests_on)
    direct = [set() for _ in range(n)]
    for j, sup in enumerate(rests_on, start=1):
        for s in sup:
            if 1 <= int(s) <= n and int(s) != j:
                direct[int(s) - 1].add(j)
    out = []
    for k in range(n):
        seen, todo = set(), list(direct[k])
        while todo:
            j = todo.pop()
            if j not in seen and j != k + 1:
                seen.add(j)
                todo.extend(direct[j - 1])
        out.append(seen)
    return out


def _split_trial(frame_id: str) -> tuple[str, int]:
    head, _, tail = frame_id.rpartition("-t")
    if head and tail.isdigit():
        return head, int(tail)
    return frame_id, 0


def frame_outcomes(frame: dict, choices: dict[str, int], cands: pd.DataFrame) -> list[dict]:
    """Outcome rows of one frame (module docstring).

    Parameters
    ----------
    frame : dict
        Its ``frames`` row (``frame_id``, ``object_ids``, ``object_classes``, ``materials``,
        ``deformable``, ``rests_on``, ``scene_layout``).
    choices : dict method → target label (−1: none)
    cands : DataFrame
        Its candidates with ``candidate_id``, ``object_index``, ``score``, ``feasible``.
    """
    fid = frame["frame_id"]
    layout_id, trial = _split_trial(fid)
    ids = list(frame["object_ids"] or [])
    n = len(ids)
    deform = list(frame.get("deformable") or [False] * n)
    classes = list(frame.get("object_classes") or [""] * n)
    mats = list(frame.get("materials") or [""] * n)
    on_top = rest_closure([list(r or []) for r in (frame.get("rests_on") or [[]] * n)])
    c = cands.sort_values(["score", "candidate_id"], ascending=[False, True], kind="stable")
    best = {int(k): g.iloc[0] for k, g in c[c.object_index >= 1].groupby("object_index", sort=False)}
    rigid = [is_rigid_like(classes[i] or "", mats[i] or "") for i in range(n)]
    rows = []
    for method, k in choices.items():
        row = {"frame_id": fid, "layout_id": layout_id, "layout_type": frame.get("scene_layout") or "scatter",
               "trial": trial, "method": method, "target_label": int(k), "object_id": None,
               "acceptable": False, "success": False, "disturbance": False, "n_moved": 0,
               "candidate_id": None, "reason": ""}
        if k < 1 or k > n:
            row["reason"] = "no target (every detection blocked, or nothing detected)"
            rows.append(row)
            continue
        above = on_top[k - 1]
        row["object_id"] = ids[k - 1]
        row["n_moved"] = len(above)
        row["disturbance"] = bool(above)
        rigid_above = any(rigid[j - 1] for j in above)
        if deform[k - 1]:
            row["acceptable"] = not above
            row["success"] = not above
            row["reason"] = ("free sheet: pinched" if not above
                             else f"pinned sheet: {len(above)} object(s) rest on it")
        else:
            g = best.get(k)
            ok = bool(g is not None and g.feasible)
            if g is not None:
                row["candidate_id"] = int(g.candidate_id)
            row["acceptable"] = not above
            row["success"] = ok and not rigid_above
            row["reason"] = ("no grasp candidate on the target" if g is None
                             else "first grasp infeasible" if not ok
                             else "a rigid object rests on the target" if rigid_above
                             else "grasped" + (f"; {len(above)} object(s) on it moved" if above else ""))
        rows.append(row)
    return rows


def layout_bootstrap(sums: np.ndarray, counts: np.ndarray, strata: np.ndarray, *, n_resamples: int,
                     rng: np.random.Generator, alpha: float = 0.05) -> tuple[float, float, float]:
    """Percentile interval and standard error of ``Σ sums / Σ counts`` under layout resampling
    within strata.

    Parameters
    ----------
    sums, counts : float (L,)
        Per layout: successes and frames.
    strata : (L,)
        Layout type of each layout.

    Returns
    -------
    lo, hi, se : float
        The ``alpha/2`` and ``1 − alpha/2`` quantiles of the resampled rates, and their
        standard deviation (the bootstrap standard error).
    """
    tot_s = np.zeros(n_resamples)
    tot_c = np.zeros(n_resamples)
    for s in np.unique(strata):
        idx = np.flatnonzero(strata == s)
        draw = idx[rng.integers(0, len(idx), size=(n_resamples, len(idx)))]
        tot_s += sums[draw].sum(axis=1)
        tot_c += counts[draw].sum(axis=1)
    rate = tot_s / np.maximum(tot_c, 1)
    lo, hi = np.quantile(rate, [alpha / 2, 1 - alpha / 2])
    return float(lo), float(hi), float(rate.std())


def run(targets, frames, candidates, candidate_labels, *, params: TargetStudyParams, seed: int):
    """The study (module docstring): ``target_outcomes``, ``target_metrics``,
    ``target_comparisons``."""
    from graspforge.stage import DatasetOutput

    from graspforge.stages.common.errors import BadInput

    t = targets.to_pandas()
    idx = frames["index"]
    fr = ([r for r in idx.to_pylist() if r.get("scene_layout")]
          if "scene_layout" in idx.column_names else [])
    if not fr:
        raise BadInput("no stacked layout in this run (the study needs rendered scenes with "
                       "render.layout or render.layouts, e.g. catalog/targets.yaml)")
    cd = candidates.select(["candidate_id", "frame_id", "object_index", "score"]).to_pandas()
    lb = candidate_labels.select(["candidate_id", "feasible"]).to_pandas()
    cd = cd.merge(lb, on="candidate_id", how="left")
    cd["feasible"] = cd.feasible.fillna(False).astype(bool)
    by_frame = {f: g for f, g in cd.groupby("frame_id")}
    sel = t[t.selected]
    chosen = {(f, v): int(lab) for f, v, lab in zip(sel.frame_id, sel.variant, sel.label)}
    variants = [v for v in dict.fromkeys(t.variant)]
    rows = []
    empty = cd.iloc[:0]
    for rec in sorted(fr, key=lambda r: r["frame_id"]):
        f = rec["frame_id"]
        c = by_frame.get(f, empty)
        choices = {v: chosen.get((f, v), -1) for v in variants}
        top = c[c.object_index >= 1].sort_values(["score", "candidate_id"], ascending=[False, True])
        choices["best_grasp"] = int(top.object_index.iloc[0]) if len(top) else -1
        rows += frame_outcomes(rec, choices, c)
    out = pd.DataFrame(rows, columns=[f.name for f in TARGET_OUTCOMES.schema])
    metrics, comps = _metrics(out, params, seed)
    info = {"n_frames": int(out.frame_id.nunique()) if len(out) else 0,
            "n_layouts": int(out.layout_id.nunique()) if len(out) else 0,
            "layout_types": sorted(out.layout_type.unique().tolist()) if len(out) else [],
            "proxy": "outcomes decided from the support graph and the candidates' ground truth"}
    return DatasetOutput(
        tables={"target_outcomes": pa.Table.from_pandas(out, schema=TARGET_OUTCOMES.schema, preserve_index=False),
                "target_metrics": pa.Table.from_pylist(metrics, schema=TARGET_METRICS.schema),
                "target_comparisons": pa.Table.from_pylist(comps, schema=TARGET_COMPARISONS.schema)},
        info=info)


def _per_layout(out: pd.DataFrame, method: str, metric: str, layouts: np.ndarray):
    col = {"tsa": "acceptable", "fsr": "success", "sdr": "disturbance"}[metric]
    m = out[out.method == method]
    g = m.groupby("layout_id")[col].agg(["sum", "count"]).reindex(layouts).fillna(0)
    return g["sum"].to_numpy(dtype=float), g["count"].to_numpy(dtype=float)


def _metrics(out: pd.DataFrame, p: TargetStudyParams, seed: int):
    metrics, comps = [], []
    if out.empty:
        return metrics, comps
    lay = out.drop_duplicates("layout_id").set_index("layout_id").layout_type
    layouts = np.array(sorted(lay.index))
    strata = lay.reindex(layouts).to_numpy()
    types = ["all"] + sorted(set(strata))
    tables = [("main", MAIN), ("ablation", ABLATIONS), ("sensitivity", SENSITIVITY)]
    present = set(out.method)
    ours = {}
    for table, methods in tables:
        for method in methods:
            if method not in present:
                continue
            for lt in types:
                keep = np.ones(len(layouts), bool) if lt == "all" else strata == lt
                for metric in METRICS:
                    s, c = _per_layout(out, method, metric, layouts)
                    s, c = s[keep], c[keep]
                    rng = seeding.rng(seed, "target_study", "bootstrap", method, lt, metric)
                    lo, hi, se = layout_bootstrap(s, c, strata[keep], n_resamples=int(p.n_resamples), rng=rng)
                    value = float(s.sum() / max(c.sum(), 1))
                    if method == "ours":
                        ours[(lt, metric)] = value
                    metrics.append({"method": method, "section": table, "layout_type": lt, "metric": metric,
                                    "value": value, "lo": lo, "hi": hi, "se": se, "n_frames": int(c.sum()),
                                    "n_layouts": int(keep.sum()),
                                    "difference": (value - ours[(lt, metric)]
                                                   if table != "main" and (lt, metric) in ours else None),
                                    "paper": PAPER.get((method, lt, metric))})
    for ref in ("highest", "best_grasp"):
        if ref not in present or "ours" not in present:
            continue
        for metric in METRICS:
            a, ca = _per_layout(out, "ours", metric, layouts)
            b, _ = _per_layout(out, ref, metric, layouts)
            d = a - b
            nz = int(np.count_nonzero(d))
            res = st.sign_flip_test(d, max_exact=int(p.max_exact),
                                    rng=seeding.rng(seed, "target_study", "signflip", ref, metric))
            comps.append({"method": "ours", "reference": ref, "metric": metric,
                          "difference": float(d.sum() / max(ca.sum(), 1)), "p_value": float(res.p_value),
                          "p_holm": None, "n_layouts": int(len(layouts)), "n_nonzero": nz,
                          "test": res.method})
    if comps:
        for c_, adj in zip(comps, st.holm([c_["p_value"] for c_ in comps])):
            c_["p_holm"] = float(adj)
    return metrics, comps


def _declare():
    from graspforge.stage import Dataset, Seed, Stage

    return Stage("target_study", run, per="dataset",
                 inputs={"targets": Dataset("targets"), "frames": Dataset("frames"),
                         "candidates": Dataset("candidates"), "candidate_labels": Dataset("candidate_labels"),
                         "seed": Seed()},
                 outputs=("target_outcomes", "target_metrics", "target_comparisons"),
                 params=TargetStudyParams, version=1,
                 description="first-target selection against its baselines: TSA / FSR / SDR with "
                             "layout-cluster bootstrap, exact sign-flip tests, ablations and "
                             "sensitivity (METHODS I5)")


STAGE = _declare()
