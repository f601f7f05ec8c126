"""The ``transparent_study`` dataset stage (METHODS H4, H5; papers/001): gated fusion of an
appearance and a geometry model on depth confidence, its baselines under one split and one
budget, and the missing-depth sweep.

1. **Data.** Rows are the candidates of rendered frames with a ground-truth label
   (``candidate_labels.feasible``) and their descriptors at every missing-depth level
   (``depth_sweep``: level 0 nominal, then r = 0.1 … 0.7). A candidate's object is its label's
   ``object_id``; it is transparent when its frame says so (``frames.transparent``).
2. **Split** (instance-wise, one for every method). A share ``unseen_fraction`` of the objects
   (stratified: transparent and opaque drawn separately, by the seed) is held out: no candidate
   on them is ever a training row. Frames on a held-out background (``reflective``) are test
   frames; of the other frames a share ``test_fraction`` is drawn into the test set, the rest
   are training frames (a frame is never in both). A test frame's split is ``reflective``
   (held-out background), else ``unseen`` (it shows a held-out transparent object), else
   ``seen``; a test candidate's split for AP is ``reflective``, else ``unseen`` / ``seen`` by
   its own object.
3. **Methods**, each with the same tree budget (``forest.n_trees`` in all; a fusion spends half
   on each of its two models), each calibrated by isotonic regression on out-of-fold
   predictions of ``n_inner_folds`` frame folds of the training set:

   - ``rgb_only``: group a;
   - ``raw_depth``: a + d, g, q, r on the raw depth (METHODS B3; the existing pipeline);
   - ``completed``: a + f + r (the depth groups on the completed depth without confidence:
     the cascade);
   - ``concat``: a + f + r + c (the confidence cues as plain extra features);
   - ``gated`` (the method): ``p = g·p_geo + (1 − g)·p_app``, ``p_app`` a forest on a,
     ``p_geo`` a forest on w + c + r (confidence-weighted), ``g = logistic(w₀ + w₁ p_app +
     w₂ c̄)`` with ``c̄`` the candidate's mean depth confidence (:data:`GATE_CUE`), the w fitted
     by maximum likelihood on the out-of-fold ``p_app, p_geo`` of the training frames;
   - ``no_gate`` (ablation): the same two models mixed with one constant weight ``g =
     logistic(w₀)`` fitted the same way.
4. **Sweep.** Models are fitted on nominal rows only; each test frame is scored at every level.
   Success at r: over test frames with a feasible candidate on a transparent object, the share
   whose top-1 candidate (highest calibrated p among the candidates on transparent objects;
   ``target: any``: among all) is feasible, with a Wilson interval; the line ``success_line``
   (0.8) is checked at r = 0.5 (``holds_line`` rows).
5. **Metrics** (``transparent_metrics``): success per method and r; ECE (10 equal-frequency
   bins) and AUC on nominal test candidates; AP on seen / unseen / reflective test candidates;
   the reliability diagram; the rejection sweep (top-1 rejected when its p is below a
   threshold: share rejected and success of the accepted); the confidence's ROC-AUC for wrong
   depth (from ``depth_sweep_levels``' histograms, pooled over the frames, nominal level, ties
   in a bin counted half). Intervals: Wilson (success), 95 % cluster bootstrap over frames
   (ECE, AP, AUC). ``transparent_comparisons``: exact paired sign-flip tests of per-frame
   success, ``gated`` against every other method, at every r, Holm over the whole family.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np
import pyarrow as pa

from graspforge import seeds as seeding
from graspforge.schemas.confidence_descriptors import CONFIDENCE_REGISTRY
from graspforge.schemas.descriptors import REGISTRY
from graspforge.schemas.transparent import (TRANSPARENT_COMPARISONS, TRANSPARENT_METRICS,
                                            TRANSPARENT_SELECTIONS)
from graspforge.stages.common.errors import BadInput
from graspforge.stages.models import balanced_forest as bf
from graspforge.stages.models import statistics as st

__all__ = ["TransparentStudyParams", "METHODS", "GATE_CUE", "method_columns", "fit_gate",
           "pooled_auc", "run", "STAGE"]

#: the methods of METHODS H4, in report order
METHODS = ("rgb_only", "raw_depth", "completed", "concat", "no_gate", "gated")
#: the cue feature the gate reads: ``1 − mean c`` in the candidate's 17 × 17 window; the gate's
#: input is ``c̄ = 1 −`` this value, the candidate's mean depth confidence
GATE_CUE = "c_uncertainty_r8"
_FUSIONS = ("gated", "no_gate")


@dataclass(frozen=True)
class TransparentStudyParams:
    """Parameters of the ``transparent_study`` stage (see the module docstring).

    Attributes
    ----------
    forest : ForestParams
        The balanced forest of every model; ``n_trees`` is each method's budget.
    n_inner_folds : int
        Frame folds of the training set for the out-of-fold gate and calibration.
    unseen_fraction : float
        Share of the objects held out of training.
    test_fraction : float
        Share of the frames on a seen background drawn into the test set.
    held_out_backgrounds : tuple of str
        Backgrounds only in the test set.
    target : str
        ``"transparent"``: the top-1 among candidates on transparent objects; ``"any"``: all.
    success_line : float
        The success the gated fusion should hold at ``line_ratio``.
    line_ratio : float
    rejection_thresholds : tuple of float
    n_resamples : int
        Cluster-bootstrap resamples.
    ece_bins : int
    """

    forest: bf.ForestParams = field(default_factory=lambda: bf.ForestParams(
        n_trees=60, max_depth=14, min_samples_leaf=3, oob_max_per_class=2000))
    n_inner_folds: int = 3
    unseen_fraction: float = 0.2
    test_fraction: float = 0.35
    held_out_backgrounds: tuple[str, ...] = ("reflective",)
    target: str = "transparent"
    success_line: float = 0.8
    line_ratio: float = 0.5
    rejection_thresholds: tuple[float, ...] = (0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9)
    n_resamples: int = 2000
    ece_bins: int = 10

    def __post_init__(self) -> None:
        if isinstance(self.n_inner_folds, bool) or int(self.n_inner_folds) < 2:
            raise ValueError(f"n_inner_folds must be an integer >= 2, got {self.n_inner_folds!r}")
        for k in ("unseen_fraction", "test_fraction"):
            if not 0.0 <= float(getattr(self, k)) < 1.0:
                raise ValueError(f"{k} must be in [0, 1), got {getattr(self, k)!r}")
        if self.target not in ("transparent", "any"):
            raise ValueError(f"target must be 'transparent' or 'any', got {self.target!r}")
        if self.forest.n_trees < 2:
            raise ValueError("forest.n_trees must be >= 2 (a fusion spends half on each model)")
        object.__setattr__(self, "held_out_backgrounds", tuple(self.held_out_backgrounds))
        object.__setattr__(self, "rejection_thresholds",
                           tuple(float(t) for t in self.rejection_thresholds))


def _names() -> list[str]:
    return [d.name for d in REGISTRY] + [d.name for d in CONFIDENCE_REGISTRY]


def _groups() -> np.ndarray:
    return np.array([d.group for d in REGISTRY] + [d.group for d in CONFIDENCE_REGISTRY])


def method_columns(method: str) -> dict[str, np.ndarray]:
    """Feature columns (indices into the ``depth_sweep`` descriptor axis) of each model of a
    method: ``{"single": idx}`` or ``{"app": idx, "geo": idx}`` (fusions)."""
    g = _groups()
    sel = lambda groups: np.flatnonzero(np.isin(g, list(groups)))  # noqa: E731
    if method == "rgb_only":
        return {"single": sel("a")}
    if method == "raw_depth":
        return {"single": sel("adgqr")}
    if method == "completed":
        return {"single": sel("afr")}
    if method == "concat":
        return {"single": sel("afrc")}
    if method in _FUSIONS:
        return {"app": sel("a"), "geo": sel("wcr")}
    raise ValueError(f"unknown method {method!r}; one of {METHODS}")


# -- gate ---------------------------------------------------------------------------------------
def _logistic(z):
    return 1.0 / (1.0 + np.exp(-np.clip(z, -40.0, 40.0)))


def fuse(p_app, p_geo, cue, w) -> np.ndarray:
    """``g·p_geo + (1 − g)·p_app`` with ``g = logistic(w₀ + w₁ p_app + w₂ cue)`` (a constant
    gate when ``w`` has one entry). Shapes (N,) → (N,)."""
    w = np.asarray(w, dtype=np.float64)
    z = w[0] + (w[1] * p_app + w[2] * cue if w.size == 3 else 0.0)
    g = _logistic(z)
    return g * p_geo + (1.0 - g) * p_app


def fit_gate(p_app, p_geo, cue, y, *, constant: bool = False) -> np.ndarray:
    """Maximum-likelihood gate weights (3, or 1 when ``constant``) on validation predictions,
    with a small ridge (1e-3) so separable folds stay finite; L-BFGS from zero (deterministic)."""
    from scipy.optimize import minimize

    p_app, p_geo, cue, y = (np.asarray(a, dtype=np.float64) for a in (p_app, p_geo, cue, y))
    eps = 1e-6

    def nll(w):
        p = np.clip(fuse(p_app, p_geo, cue, w), eps, 1 - eps)
        return -np.mean(y * np.log(p) + (1 - y) * np.log(1 - p)) + 1e-3 * float(w @ w)

    res = minimize(nll, np.zeros(1 if constant else 3), method="L-BFGS-B")
    return np.asarray(res.x, dtype=np.float64)


# -- confidence AUC from histograms -------------------------------------------------------------
def pooled_auc(hist_wrong: np.ndarray, hist_right: np.ndarray) -> float:
    """ROC-AUC of the score ``1 − c`` for wrong (positive) against right depth from the two
    binned histograms (ties in a bin count half): ``P(s_wrong > s_right) + ½ P(equal bin)``."""
    w = np.asarray(hist_wrong, dtype=np.float64)
    r = np.asarray(hist_right, dtype=np.float64)
    nw, nr = w.sum(), r.sum()
    if nw == 0 or nr == 0:
        return float("nan")
    below = np.cumsum(r) - r  # right-depth pixels in strictly lower bins
    return float((w * (below + 0.5 * r)).sum() / (nw * nr))


# -- data ---------------------------------------------------------------------------------------
@dataclass(frozen=True)
class _Data:
    X: np.ndarray           # float32 (N, L, D)
    y: np.ndarray           # int (N,)
    frame: np.ndarray       # frame code per row (N,)
    frames: np.ndarray      # frame ids (F,)
    obj: np.ndarray         # object id per row (object), None → ""
    transparent: np.ndarray  # bool (N,): the row's object is transparent
    cand: np.ndarray        # candidate ids (N,)
    ratios: np.ndarray      # (L,)
    background: np.ndarray  # per frame (F,)
    frame_objects: list     # per frame: list of object ids
    frame_transparent: list  # per frame: set of transparent object ids


def _assemble(sweep, levels, labels, frames) -> _Data:
    idx = sweep["index"]
    cand = idx.column("candidate_id").to_numpy().astype(np.int64)
    X = np.asarray(sweep["arrays"]["values"][:], dtype=np.float32)
    if X.ndim != 3 or X.shape[0] != cand.size or X.shape[2] != len(_names()):
        raise BadInput(f"depth_sweep values have shape {X.shape}, expected ({cand.size}, L, "
                       f"{len(_names())})")
    lv = levels.to_pandas()
    ratios = lv.groupby("level")["missing_ratio"].first().sort_index().to_numpy(np.float64)
    if ratios.size != X.shape[1]:
        raise BadInput(f"depth_sweep_levels has {ratios.size} levels, the values {X.shape[1]}")
    lab = labels.select(["candidate_id", "frame_id", "object_id", "feasible"]).to_pandas()
    lab = lab[lab.feasible.notna()].drop_duplicates("candidate_id")
    order = np.argsort(cand, kind="stable")
    pos = np.searchsorted(cand[order], lab.candidate_id.to_numpy(np.int64))
    pos = np.minimum(pos, cand.size - 1)
    hit = cand[order][pos] == lab.candidate_id.to_numpy(np.int64)
    rows = order[pos[hit]]
    lab = lab[hit]
    if rows.size == 0:
        raise BadInput("no labelled candidate has depth-sweep values: the study needs rendered "
                       "frames with candidate labels and depth_sweep enabled")
    fr = frames.select([c for c in ("frame_id", "object_ids", "transparent", "background")
                        if c in frames.column_names]).to_pylist()
    info = {r["frame_id"]: r for r in fr}
    frame_ids = lab.frame_id.to_numpy(object)
    frames_u = np.unique(frame_ids)
    code = np.searchsorted(frames_u, frame_ids)
    f_objs = [list(info.get(f, {}).get("object_ids") or []) for f in frames_u]
    f_tr = [{o for o, t in zip(info.get(f, {}).get("object_ids") or [],
                                info.get(f, {}).get("transparent") or []) if t} for f in frames_u]
    bg = np.array([info.get(f, {}).get("background") or "patterned" for f in frames_u], dtype=object)
    obj = lab.object_id.fillna("").to_numpy(object)
    transparent = np.array([o in f_tr[c] for o, c in zip(obj, code)], dtype=bool)
    return _Data(X[rows], lab.feasible.to_numpy(bool).astype(np.int64), code, frames_u, obj,
                 transparent, cand[rows], ratios, bg, f_objs, f_tr)


def _split(d: _Data, p: TransparentStudyParams, seed: int):
    """(train frame mask (F,), test frame mask (F,), split name per frame (F,), unseen ids)."""
    rng = seeding.rng(seed, "transparent_study", "split")
    objs = sorted({o for fo in d.frame_objects for o in fo})
    tr_objs = {o for s in d.frame_transparent for o in s}
    unseen: set[str] = set()
    for stratum in (sorted(o for o in objs if o in tr_objs), sorted(o for o in objs if o not in tr_objs)):
        k = int(round(p.unseen_fraction * len(stratum)))
        if k:
            unseen.update(stratum[i] for i in rng.permutation(len(stratum))[:k])
    F = d.frames.size
    split = np.full(F, "seen", dtype=object)
    for f in range(F):
        if d.background[f] in p.held_out_backgrounds:
            split[f] = "reflective"
        elif unseen & d.frame_transparent[f]:
            split[f] = "unseen"
    test = split == "reflective"
    other = np.flatnonzero(~test)
    k = int(round(p.test_fraction * other.size))
    test[other[rng.permutation(other.size)[:k]]] = True
    return ~test, test, split, unseen


# -- fitting (cluster tasks) --------------------------------------------------------------------
@dataclass(frozen=True)
class _Job:
    method: str
    model: str       # single, app, geo
    fold: int        # inner fold, -1 = all training frames
    n_trees: int


@dataclass(frozen=True)
class _Plan:
    jobs: tuple
    fold_of_row: np.ndarray  # inner fold per training row
    forest: bf.ForestParams
    seed: int


def _fit_job(shared, k: int):
    """Cluster task: fit job ``k``'s forest; returns its predictions on the held-out inner fold
    (fold ≥ 0) or on every row of every level (fold −1: the final model)."""
    plan: _Plan = shared["plan"]
    job: _Job = plan.jobs[k]
    cols = method_columns(job.method)[job.model]
    Xtr, ytr = shared["X_train"], shared["y_train"]
    fit_rows = plan.fold_of_row != job.fold
    params = replace(plan.forest, n_trees=job.n_trees, calibrate=False)
    rng = seeding.rng(plan.seed, "transparent_study", job.method, job.model, job.fold + 1)
    Xte = shared["X_test"]  # (n, L, D)
    n, L, _ = Xte.shape
    y_fit = ytr[fit_rows]
    if y_fit.size == 0 or y_fit.min() == y_fit.max():
        # a fold whose training rows hold one class: the model is that class's rate (a forest
        # cannot be fitted; sparse labels make this possible on small studies)
        rate = float(y_fit.mean()) if y_fit.size else 0.5
        return np.full(int((~fit_rows).sum()), rate) if job.fold >= 0 else np.full((n, L), rate)
    forest = bf.fit_forest(Xtr[fit_rows][:, cols], y_fit, params=params, rng=rng)
    if job.fold >= 0:
        return bf.predict_proba_fast(forest.arrays, Xtr[~fit_rows][:, cols])
    return bf.predict_proba_fast(forest.arrays, Xte[:, :, cols].reshape(n * L, cols.size)).reshape(n, L)


def _fit_all(d: _Data, train_rows, test_rows, p: TransparentStudyParams, seed: int, map):
    """Calibrated test probabilities (n_test, L) of every method, and the fusion gates."""
    tr_frames = np.unique(d.frame[train_rows])
    rng = seeding.rng(seed, "transparent_study", "inner-folds")
    fold_of_frame = np.empty(tr_frames.size, dtype=np.int64)
    fold_of_frame[rng.permutation(tr_frames.size)] = np.arange(tr_frames.size) % p.n_inner_folds
    fold_of_row = fold_of_frame[np.searchsorted(tr_frames, d.frame[train_rows])]
    jobs = []
    for m in METHODS:
        if m == "no_gate":
            continue  # shares the gated method's two models
        models = method_columns(m)
        n = p.forest.n_trees if len(models) == 1 else p.forest.n_trees // 2
        for model in models:
            for f in (*range(p.n_inner_folds), -1):
                jobs.append(_Job(m, model, f, n))
    shared = {"plan": _Plan(tuple(jobs), fold_of_row, p.forest, seed),
              "X_train": np.ascontiguousarray(d.X[train_rows, 0]), "y_train": d.y[train_rows],
              "X_test": np.ascontiguousarray(d.X[test_rows])}
    got = map(_fit_job, [(k,) for k in range(len(jobs))], shared)
    ytr = d.y[train_rows]
    oof: dict[tuple[str, str], np.ndarray] = {}
    test: dict[tuple[str, str], np.ndarray] = {}
    for job, out in zip(jobs, got):
        key = (job.method, job.model)
        if job.fold < 0:
            test[key] = out
        else:
            oof.setdefault(key, np.zeros(train_rows.size))[fold_of_row == job.fold] = out
    cue_i = _names().index(GATE_CUE)
    cue_tr = 1.0 - d.X[train_rows, 0, cue_i].astype(np.float64)
    cue_te = 1.0 - d.X[test_rows][:, :, cue_i].astype(np.float64)
    probs, gates = {}, {}
    for m in METHODS:
        if m in _FUSIONS:
            pa_, pg = oof[("gated", "app")], oof[("gated", "geo")]
            w = fit_gate(pa_, pg, cue_tr, ytr, constant=(m == "no_gate"))
            val = fuse(pa_, pg, cue_tr, w)
            raw = fuse(test[("gated", "app")], test[("gated", "geo")], cue_te, w)
            gates[m] = w
        else:
            val, raw = oof[(m, "single")], test[(m, "single")]
        cal = bf.fit_calibration(val, ytr)
        probs[m] = bf.apply_calibration(cal, raw.reshape(-1)).reshape(raw.shape)
    return probs, gates


# -- evaluation ---------------------------------------------------------------------------------
def _top1(prob, frame, eligible):
    """Index (into the rows) of the highest-probability eligible row per frame code; ties by the
    lower row index. Returns (frame codes, rows)."""
    rows = np.flatnonzero(eligible)
    if rows.size == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    order = np.lexsort((rows, -prob[rows], frame[rows]))
    r = rows[order]
    first = np.r_[True, frame[r][1:] != frame[r][:-1]]
    return frame[r][first], r[first]


def _metric_row(method, split, r, metric, value, lo=np.nan, hi=np.nan, n=0, setting="", extra=np.nan):
    return {"method": method, "split": split, "missing_ratio": float(r), "metric": metric,
            "setting": setting, "value": float(value), "lo": float(lo), "hi": float(hi),
            "n": int(n), "extra": float(extra)}


def _reliability(y, p, n_bins):
    """Equal-frequency bins: (observed rate, mean predicted) per bin."""
    order = np.argsort(p, kind="stable")
    parts = np.array_split(order, n_bins)
    return [(float(y[q].mean()), float(p[q].mean()), q.size) for q in parts if q.size]


def run(depth_sweep, depth_sweep_levels, candidate_labels, frames, *, params: TransparentStudyParams,
        seed: int, map):
    """The ``transparent_study`` stage (see the module docstring)."""
    from graspforge.stage import DatasetOutput

    p = params
    d = _assemble(depth_sweep, depth_sweep_levels, candidate_labels, frames["index"])
    train_f, test_f, split_f, unseen = _split(d, p, seed)
    train_rows = np.flatnonzero(train_f[d.frame] & ~np.isin(d.obj, sorted(unseen)) & (d.obj != ""))
    test_rows = np.flatnonzero(test_f[d.frame])
    if train_rows.size == 0 or test_rows.size == 0:
        raise BadInput(f"the split leaves {train_rows.size} training and {test_rows.size} test "
                       "candidates: the study needs more frames")
    ytr = d.y[train_rows]
    if ytr.min() == ytr.max():
        raise BadInput("the training candidates are all feasible or all infeasible")
    probs, gates = _fit_all(d, train_rows, test_rows, p, seed, map)

    yte, fte = d.y[test_rows], d.frame[test_rows]
    eligible = d.transparent[test_rows] if p.target == "transparent" else np.ones(test_rows.size, bool)
    # frames where success is possible: some eligible candidate is feasible
    possible = np.zeros(d.frames.size, bool)
    possible[fte[eligible & (yte == 1)]] = True
    # a test candidate's split (AP): the held-out background, else its own object's
    cand_split = np.where(split_f[fte] == "reflective", "reflective",
                          np.where(np.isin(d.obj[test_rows], sorted(unseen)), "unseen", "seen"))
    metrics, selections, per_frame = [], [], {}
    for m in METHODS:
        P = probs[m]
        for lv, r in enumerate(d.ratios):
            fc, rows = _top1(P[:, lv], fte, eligible & possible[fte])
            ok = yte[rows] == 1
            per_frame[(m, lv)] = (fc, ok)
            k, n = int(ok.sum()), int(ok.size)
            lo, hi = st.wilson_interval(k, n) if n else (np.nan, np.nan)
            metrics.append(_metric_row(m, "test", r, "success", k / n if n else np.nan, lo, hi, n))
            for sp in ("seen", "unseen", "reflective"):
                sel = split_f[fc] == sp
                ks, ns = int(ok[sel].sum()), int(sel.sum())
                lo, hi = st.wilson_interval(ks, ns) if ns else (np.nan, np.nan)
                metrics.append(_metric_row(m, sp, r, "success", ks / ns if ns else np.nan, lo, hi, ns))
            if lv == 0 or math.isclose(r, p.line_ratio):
                pr = P[rows, lv]
                for t in p.rejection_thresholds:
                    acc = pr >= t
                    na = int(acc.sum())
                    metrics.append(_metric_row(m, "test", r, "rejection_share", 1 - na / n if n else np.nan,
                                               n=n, setting=f"threshold={t:g}"))
                    if na:
                        lo, hi = st.wilson_interval(int(ok[acc].sum()), na)
                    metrics.append(_metric_row(m, "test", r, "rejection_success",
                                               ok[acc].mean() if na else np.nan,
                                               lo if na else np.nan, hi if na else np.nan, na,
                                               setting=f"threshold={t:g}"))
            for f, row in zip(fc, rows):
                i = test_rows[row]
                selections.append({"frame_id": d.frames[f], "split": split_f[f], "method": m,
                                   "missing_ratio": float(r), "candidate_id": int(d.cand[i]),
                                   "object_id": d.obj[i] or None, "p": float(P[row, lv]),
                                   "feasible": bool(d.y[i] == 1)})
        # calibration and ranking on the nominal test candidates
        p0 = P[:, 0]
        rng = seeding.rng(seed, "transparent_study", "bootstrap", m)
        for metric, name in (("ece_quantile", "ece"), ("roc_auc", "auc")):
            try:
                b = st.cluster_bootstrap(metric, yte, p0, fte, n_resamples=p.n_resamples, rng=rng,
                                         n_bins=p.ece_bins)
                metrics.append(_metric_row(m, "test", 0.0, name, b.estimate, b.low, b.high, yte.size))
            except (ValueError, BadInput) as exc:  # one class only
                metrics.append(_metric_row(m, "test", 0.0, name, np.nan, n=yte.size, setting=str(exc)[:60]))
        for k_bin, (obs, pred, nb) in enumerate(_reliability(yte, p0, p.ece_bins)):
            metrics.append(_metric_row(m, "test", 0.0, "reliability", obs, n=nb, setting=f"bin={k_bin}",
                                       extra=pred))
        for sp in ("seen", "unseen", "reflective"):
            rows_sp = cand_split == sp
            ys, ps = yte[rows_sp], p0[rows_sp]
            if ys.size and 0 < ys.sum() < ys.size:
                from sklearn.metrics import average_precision_score

                b = st.cluster_bootstrap(lambda y_, p_: average_precision_score(y_, p_) if 0 < y_.sum() < y_.size else np.nan,
                                         ys, ps, fte[rows_sp], n_resamples=min(p.n_resamples, 500), rng=rng)
                metrics.append(_metric_row(m, sp, 0.0, "ap", average_precision_score(ys, ps), b.low, b.high, ys.size))
            else:
                metrics.append(_metric_row(m, sp, 0.0, "ap", np.nan, n=int(ys.size)))
        if m in gates:
            for j, w in enumerate(gates[m]):
                metrics.append(_metric_row(m, "train", 0.0, "gate_weight", w, setting=f"w{j}"))
    line = [r for r in metrics if r["method"] == "gated" and r["split"] == "test" and r["metric"] == "success"
            and math.isclose(r["missing_ratio"], p.line_ratio)]
    if line:
        metrics.append(_metric_row("gated", "test", p.line_ratio, "holds_line",
                                   float(line[0]["value"] >= p.success_line), line[0]["lo"], line[0]["hi"],
                                   line[0]["n"], setting=f"line={p.success_line:g}"))
    # the confidence's own quality: pooled AUC of 1 - c for wrong depth, nominal level
    lvt = depth_sweep_levels.to_pandas()
    for lv, r in enumerate(d.ratios):
        sub = lvt[lvt.level == lv]
        for col, name in (("", "confidence_auc"), ("transparent_", "confidence_auc_transparent")):
            hw = [np.asarray(h) for h in sub[f"{col}hist_wrong"] if h is not None]
            hr = [np.asarray(h) for h in sub[f"{col}hist_right"] if h is not None]
            if hw:
                W, R = np.sum(hw, axis=0), np.sum(hr, axis=0)
                metrics.append(_metric_row("", "all", r, name, pooled_auc(W, R), n=int(W.sum() + R.sum()),
                                           extra=float(W.sum() / max(W.sum() + R.sum(), 1))))
    # paired tests: gated against every other method, per frame, at every ratio
    comps = []
    for m in METHODS:
        if m == "gated":
            continue
        for lv, r in enumerate(d.ratios):
            fa, oka = per_frame[("gated", lv)]
            fb, okb = per_frame[(m, lv)]
            common, ia, ib = np.intersect1d(fa, fb, return_indices=True)
            diff = oka[ia].astype(float) - okb[ib].astype(float)
            res = st.sign_flip_test(diff, rng=seeding.rng(seed, "transparent_study", "signflip", m, lv))
            comps.append({"method": "gated", "reference": m, "missing_ratio": float(r),
                          "difference": float(diff.mean()) if diff.size else np.nan,
                          "p_value": float(res.p_value), "p_holm": np.nan,
                          "n_frames": int(common.size), "test": res.method})
    if comps:
        adj = st.holm([c["p_value"] for c in comps])
        for c, a in zip(comps, adj):
            c["p_holm"] = float(a)
    info = {"n_train_candidates": int(train_rows.size), "n_test_candidates": int(test_rows.size),
            "n_train_frames": int(train_f.sum()), "n_test_frames": int(test_f.sum()),
            "unseen_objects": sorted(unseen),
            "test_frames_by_split": {s: int(((split_f == s) & test_f).sum()) for s in ("seen", "unseen", "reflective")},
            "frames_with_possible_success": int(possible.sum()),
            "gates": {m: [float(x) for x in w] for m, w in gates.items()}}
    return DatasetOutput(
        tables={"transparent_metrics": pa.Table.from_pylist(metrics, schema=TRANSPARENT_METRICS.schema),
                "transparent_selections": pa.Table.from_pylist(selections, schema=TRANSPARENT_SELECTIONS.schema),
                "transparent_comparisons": pa.Table.from_pylist(comps, schema=TRANSPARENT_COMPARISONS.schema)},
        info=info)


def _declare():
    from graspforge.stage import Dataset, Map as MapInput, Seed, Stage

    return Stage("transparent_study", run, per="dataset",
                 inputs={"depth_sweep": Dataset("depth_sweep"),
                         "depth_sweep_levels": Dataset("depth_sweep_levels"),
                         "candidate_labels": Dataset("candidate_labels"), "frames": Dataset("frames"),
                         "seed": Seed(), "map": MapInput()},
                 outputs=("transparent_metrics", "transparent_selections", "transparent_comparisons"),
                 params=TransparentStudyParams, version=1,
                 description="gated fusion on depth confidence and its baselines under the missing-depth "
                             "sweep, instance-wise split (METHODS H4, H5)")


STAGE = _declare()
