"""Dataset-level evaluation (METHODS A5, D, E): metric tables, paired tests, acceptance.

Pure functions over in-memory Arrow tables (no dask, no paths); every number comes from
:mod:`graspforge.stages.models.statistics`, this module only selects rows, shares resampling designs
and builds the output tables (``METRICS``, ``COMPARISONS``, ``ACCEPTANCE`` schemas).

Documented choices
------------------
- **Clusters.** Scene path: ``frame_id`` (every row of a scene, and every replica row of a
  frame, belongs to that frame's cluster). PFC path: ``object_id``. Optional ``strata`` (a
  mapping cluster → category) make the bootstrap stratified (each stratum keeps its number of
  clusters, :func:`statistics.cluster_multiplicities`).
- **One design per table (paired bootstrap).** :func:`evaluate_scene` draws ONE multiplicity
  matrix ``M[b, c]`` over the sorted unique frames of ``predictions`` and uses it for every model
  and every metric; a model that covers only some frames uses the columns of its frames. The
  replica table gets its own design over its frames, shared by all its conditions, and the PFC
  table its own over objects. Each design is drawn from
  ``np.random.SeedSequence(seed, spawn_key=(tag,))`` with ``tag`` a stable 32-bit hash of
  ``"scene"``, ``"replicas"`` or ``"pfc"``, so it depends only on the seed and the set of
  clusters (not on row order, models or worker count).
- **Metric names.** ``ece_width`` / ``ece_freq`` are :func:`statistics.ece` with equal-width /
  equal-frequency bins (``n_bins``). Label metrics use ``score >= threshold``.
- **Undefined metrics are NaN**, never 0 and never an error: AUC with one class; precision with
  nothing predicted positive; recall with no positive; F1 with ``2TP + FP + FN = 0``. Undefined
  bootstrap replicates are left out of the interval (all undefined: NaN bounds).
- **Intervals** are 95 % (``1 − alpha``) percentile intervals over ``n_resamples`` resamples.
- **Paired comparisons.** For each non-reference model, rows are paired with the reference's
  by ``candidate_id`` (``grasp_id`` on the PFC path); only candidates both models scored count.
  The per-cluster metric (``brier``: mean squared error of the score; ``accuracy``: fraction of
  correct hard predictions; ``mae``: mean absolute error; ``roc_auc``: the AUC of the cluster's
  rows, ties one half, only clusters holding both classes, so ``n_clusters`` can be smaller)
  is computed per cluster for both, and
  ``d_c = metric_model − metric_reference`` goes to the exact two-sided sign-flip test (Monte
  Carlo with ``n_mc`` draws beyond ``max_exact`` non-zero clusters; ``exact`` says which). Holm
  adjusts the p-values within each family ``f"{path}:{metric}"`` (the non-reference models).
  The Monte-Carlo draws of one test come from a generator seeded by (seed, path, family, model).
- **Acceptance** (METHODS D): a candidate is accepted when ``score >= τ_p`` AND
  ``clearance_m >= tau_c_m`` AND ``reach_margin_m >= tau_r_m`` (a null clearance or reach fails
  the gate). Coverage = accepted / all, accepted precision = feasible / accepted, Wilson
  intervals (rows as independent, :func:`statistics.acceptance_table`).
- **Replica metrics** go to path ``"scene_replicas"`` (model ``replica_model``, one row per
  condition), so that their ``clean`` condition (the clean frames of the candidates that have
  replicas) never collides with the ``scene`` path's clean rows of the same model.
- **Determinism.** Rows are put in a canonical order before any arithmetic and output rows are
  sorted (models alphabetically; metrics and conditions in fixed orders, unknown conditions
  sorted after the known ones), so equal inputs in any row order give identical tables.
"""
from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass

import numpy as np
import pyarrow as pa
from graspforge.schemas import (
    ACCEPTANCE,
    COMPARISONS,
    METRICS,
    PFC_PREDICTIONS,
    REPLICA_PREDICTIONS,
    SCENE_PREDICTIONS,
)

from graspforge.stages.models import statistics as st
from graspforge import seeds as seeding
from graspforge.stages.common.tables import table
from graspforge.stages.common.errors import BadInput

__all__ = [
    "CONDITIONS",
    "PFC_METRICS",
    "SCENE_METRICS",
    "EvaluationParams",
    "bootstrap_design",
    "evaluate_pfc",
    "evaluate_scene",
]

#: Output metric name -> :data:`statistics.METRICS` name, in output order.
SCENE_METRICS: dict[str, str] = {
    "accuracy": "accuracy", "precision": "precision", "recall": "recall", "f1": "f1",
    "roc_auc": "roc_auc", "ece_width": "ece_uniform", "ece_freq": "ece_quantile",
    "brier": "brier",
}
PFC_METRICS: dict[str, str] = {"mae": "mae", "weighted_auc": "weighted_auc"}
#: Perturbation conditions of the replica table, in output order.
CONDITIONS = ("clean", "lighting", "depth_dropout", "calibration", "all")

# per-cluster metrics of the paired comparisons: per-row score whose cluster mean is the metric
_SCENE_COMPARE = ("brier", "accuracy", "mae", "roc_auc")
_PFC_COMPARE = ("mae", "brier")
_MAX_EXACT_LIMIT = 44                     # statistics.sign_flip_test's exact enumeration limit


@dataclass(frozen=True)
class EvaluationParams:
    """Parameters of :func:`evaluate_scene` and :func:`evaluate_pfc` (see the module notes).

    Attributes
    ----------
    n_resamples : int
        Cluster-bootstrap resamples (METHODS E: 1000).
    alpha : float
        ``1 − alpha`` intervals (bootstrap and Wilson).
    threshold : float
        Hard prediction ``score >= threshold`` of the label metrics and per-scene accuracy.
    n_bins : int
        ECE bins.
    acceptance_thresholds : tuple of float
        Acceptance levels ``τ_p`` of the acceptance table (papers/000: 0.60, 0.72, 0.82).
    tau_c_m : float
        Clearance gate of acceptance, metres (METHODS D: 8 mm).
    tau_r_m : float
        Reach-margin gate of acceptance, metres (0: inside the reach shell).
    reference_model : str
        Model the scene comparisons are made against.
    replica_model : str
        Model name written for the replica (robustness) metrics: the forest that scored them.
    scene_comparison_metrics : tuple of str
        Per-scene metrics compared (each its own Holm family ``scene:<metric>``); from
        ``brier``, ``accuracy``, ``mae``, ``roc_auc`` (the AUC within each scene, over the
        scenes that hold both classes).
    pfc_comparison_metrics : tuple of str
        Per-object metrics compared on the PFC path (``mae``, ``brier`` = squared error).
    pfc_reference_model : str
        Reference of the PFC comparisons.
    max_exact : int
        Sign-flip test exact up to this many non-zero cluster differences (at most 44).
    n_mc : int
        Monte-Carlo sign draws beyond ``max_exact``.
    """

    n_resamples: int = 1000
    alpha: float = 0.05
    threshold: float = 0.5
    n_bins: int = 10
    acceptance_thresholds: tuple[float, ...] = (0.60, 0.72, 0.82)
    tau_c_m: float = 0.008
    tau_r_m: float = 0.0
    reference_model: str = "forest"
    replica_model: str = "forest"
    scene_comparison_metrics: tuple[str, ...] = ("brier", "accuracy", "roc_auc")
    pfc_comparison_metrics: tuple[str, ...] = ("mae",)
    pfc_reference_model: str = "forest"
    max_exact: int = 30
    n_mc: int = 100_000

    def __post_init__(self):
        for name in ("acceptance_thresholds", "scene_comparison_metrics", "pfc_comparison_metrics"):
            v = getattr(self, name)
            if isinstance(v, str):
                raise TypeError(f"{name} must be a sequence, not the string {v!r}")
            object.__setattr__(self, name, tuple(v))
        for name in ("n_resamples", "n_bins", "n_mc"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"{name} must be a positive integer, got {v!r}")
        if isinstance(self.max_exact, bool) or not isinstance(self.max_exact, int) \
                or not 0 <= self.max_exact <= _MAX_EXACT_LIMIT:
            raise ValueError(f"max_exact must be an integer in [0, {_MAX_EXACT_LIMIT}], "
                             f"got {self.max_exact!r}")
        if not 0.0 < self.alpha < 1.0:
            raise ValueError(f"alpha must lie in (0, 1), got {self.alpha!r}")
        if not 0.0 <= self.threshold <= 1.0:
            raise ValueError(f"threshold must lie in [0, 1], got {self.threshold!r}")
        if not all(isinstance(t, (int, float)) and 0.0 <= t <= 1.0
                   for t in self.acceptance_thresholds):
            raise ValueError("acceptance_thresholds must be numbers in [0, 1], got "
                             f"{self.acceptance_thresholds!r}")
        for name in ("tau_c_m", "tau_r_m"):
            if not math.isfinite(getattr(self, name)):
                raise ValueError(f"{name} must be finite")
        for name in ("reference_model", "replica_model", "pfc_reference_model"):
            if not isinstance(getattr(self, name), str) or not getattr(self, name):
                raise ValueError(f"{name} must be a non-empty string")
        for name, allowed in (("scene_comparison_metrics", _SCENE_COMPARE),
                              ("pfc_comparison_metrics", _PFC_COMPARE)):
            v = getattr(self, name)
            bad = [m for m in v if m not in allowed]
            if bad or len(set(v)) != len(v):
                raise ValueError(f"{name} {v!r}: distinct names from {allowed}")

    def to_json(self) -> dict:
        """Plain JSON-able dict (tuples as lists); :meth:`from_json` inverts it."""
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}

    @classmethod
    def from_json(cls, d: dict) -> EvaluationParams:
        return cls(**d)


# --------------------------------------------------------------------------------------------
# input handling
# --------------------------------------------------------------------------------------------

def _require(tbl: pa.Table, spec, what: str) -> None:
    if not isinstance(tbl, pa.Table):
        raise BadInput(f"{what} must be a pyarrow Table, got {type(tbl).__name__}")
    missing = [f.name for f in spec.schema if f.name not in tbl.column_names]
    if missing:
        raise BadInput(f"{what} lacks columns {missing} (schema {spec.name})")
    if tbl.num_rows == 0:
        raise BadInput(f"{what} has no rows: nothing to evaluate")


def _col(tbl: pa.Table, name: str, what: str, *, dtype=None, nullable: bool = False) -> np.ndarray:
    c = tbl.column(name)
    if not nullable and c.null_count:
        raise BadInput(f"{what}: column {name!r} holds {c.null_count} null values")
    if dtype is float:
        a = np.asarray(c.cast(pa.float64()).to_numpy(zero_copy_only=False), dtype=float)
        if not nullable and not np.all(np.isfinite(a)):
            raise BadInput(f"{what}: column {name!r} holds non-finite values")
        return a
    return np.asarray(c.to_numpy(zero_copy_only=False))


def _unit_interval(a: np.ndarray, name: str, what: str) -> None:
    if np.any((a < 0) | (a > 1)):
        raise BadInput(f"{what}: column {name!r} must lie in [0, 1]")


def _rng(seed: int, *names: str) -> np.random.Generator:
    """The generator of one resampling family (names hashed under this module's namespace)."""
    try:
        return seeding.rng(seed, *(str(n) for n in names), namespace="graspforge.evaluation")
    except ValueError as exc:
        raise BadInput(str(exc)) from None


def _codes(labels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    ids, codes = np.unique(labels, return_inverse=True)
    return ids, codes.reshape(-1).astype(np.int64)


_DESIGNS = ("scene", "replicas", "pfc")


def bootstrap_design(clusters, *, n_resamples: int, seed: int, design: str,
                     strata: Mapping | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The cluster-bootstrap design that :func:`evaluate_scene` / :func:`evaluate_pfc` share.

    Parameters
    ----------
    clusters : array_like, shape (N,)
        Cluster label per row (``frame_id`` or ``object_id``); only the set of labels matters.
    n_resamples : int
    seed : int
        The ``seed`` given to the evaluation.
    design : {"scene", "replicas", "pfc"}
        Which table's design: scene predictions, replica predictions or PFC predictions.
    strata : mapping of label to str, optional
        Stratum of every cluster.

    Returns
    -------
    cluster_ids : numpy.ndarray, shape (C,)
        Sorted unique cluster labels (the columns of ``M``).
    M : numpy.ndarray of int64, shape (n_resamples, C)
        ``M[b, c]``: how often cluster ``c`` is drawn in resample ``b``
        (:func:`statistics.cluster_multiplicities` with the generator
        ``SeedSequence(seed, spawn_key=(tag(design),))``).
    """
    if design not in _DESIGNS:
        raise BadInput(f"design must be one of {_DESIGNS}, got {design!r}")
    ids = np.unique(np.asarray(clusters))
    per = None
    if strata is not None:
        missing = [c for c in ids if c not in strata]
        if missing:
            raise BadInput(f"strata gives no stratum for clusters {missing[:3]}"
                           f"{' …' if len(missing) > 3 else ''}")
        per = np.array([str(strata[c]) for c in ids])
    _, M = st.cluster_multiplicities(ids, n_resamples=n_resamples, rng=_rng(seed, design),
                                     strata=per)
    return ids, M


def _sorted(tbl: pa.Table, keys: list[str]) -> pa.Table:
    return tbl.sort_by([(k, "ascending") for k in keys])


def _unique_ids(ids: np.ndarray, what: str, model: str, id_name: str) -> None:
    if np.unique(ids).shape[0] != ids.shape[0]:
        raise BadInput(f"{what}: model {model!r} has repeated {id_name} values (one prediction "
                       "per candidate and model expected)")


# --------------------------------------------------------------------------------------------
# building blocks
# --------------------------------------------------------------------------------------------

def _metric_rows(path: str, model: str, condition: str, metrics: Mapping[str, str],
                 y: np.ndarray, p: np.ndarray, codes: np.ndarray, M: np.ndarray,
                 params: EvaluationParams) -> list[dict]:
    """Bootstrapped metric rows of one (model, condition); ``codes`` index the columns of ``M``."""
    present = np.unique(codes)
    Mm = M[:, present]                                    # the shared design, this model's clusters
    rows = []
    for out_name, stat_name in metrics.items():
        r = st.cluster_bootstrap(stat_name, y, p, codes, multiplicities=Mm, alpha=params.alpha,
                                 threshold=params.threshold, n_bins=params.n_bins,
                                 zero_division=np.nan)
        rows.append({"path": path, "model": model, "condition": condition, "metric": out_name,
                     "value": r.estimate, "ci_low": r.low, "ci_high": r.high,
                     "n_rows": int(y.shape[0]), "n_clusters": int(present.shape[0]),
                     "n_resamples": int(M.shape[0])})
    return rows


def _row_score(metric: str, y: np.ndarray, p: np.ndarray, threshold: float) -> np.ndarray:
    """Per-row quantity whose cluster mean is the per-cluster metric of a comparison."""
    if metric == "brier":
        return (p - y) ** 2
    if metric == "mae":
        return np.abs(p - y)
    if metric == "accuracy":
        return ((p >= threshold) == (y == 1)).astype(float)
    raise BadInput(f"unknown comparison metric {metric!r}")


def _cluster_auc(y: np.ndarray, p: np.ndarray, codes: np.ndarray) -> np.ndarray:
    """AUC of every cluster's rows (NaN where a cluster lacks a class), ``(max code + 1,)``."""
    out = np.full(int(codes.max()) + 1 if codes.size else 0, np.nan)
    order = np.argsort(codes, kind="stable")
    c = codes[order]
    starts = np.flatnonzero(np.r_[True, c[1:] != c[:-1]]) if c.size else np.zeros(0, int)
    for a, b in zip(starts, np.r_[starts[1:], c.size]):
        rows = order[a:b]
        if 0 < y[rows].sum() < rows.size:
            out[c[a]] = st.roc_auc(y[rows], p[rows])
    return out


def _comparison_rows(path: str, by_model: dict, reference: str, metrics: tuple[str, ...],
                     params: EvaluationParams, seed: int, what: str, id_name: str) -> list[dict]:
    """Paired sign-flip tests of every non-reference model against ``reference``, Holm per family.

    ``by_model[m] = (ids, cluster_codes, y, p)`` with ``ids`` sorted and unique.
    """
    if reference not in by_model:
        raise BadInput(f"{what}: the reference model {reference!r} is not among the models "
                       f"{sorted(by_model)}; set the reference model parameter")
    others = sorted(m for m in by_model if m != reference)
    ids_r, codes_r, y_r, p_r = by_model[reference]
    paired = {}
    for m in others:
        ids_m, codes_m, y_m, p_m = by_model[m]
        _, im, ir = np.intersect1d(ids_m, ids_r, assume_unique=True, return_indices=True)
        if im.shape[0] == 0:
            raise BadInput(f"{what}: model {m!r} shares no {id_name} with the reference "
                           f"{reference!r}, so they cannot be compared")
        if np.any(codes_m[im] != codes_r[ir]) or np.any(y_m[im] != y_r[ir]):
            raise BadInput(f"{what}: model {m!r} and the reference {reference!r} disagree on the "
                           f"cluster or label of the same {id_name}")
        paired[m] = (im, ir)
    rows = []
    for metric in metrics:
        family = f"{path}:{metric}"
        block = []
        for m in others:
            im, ir = paired[m]
            _, _, y_m, p_m = by_model[m]
            if metric == "roc_auc":   # per-cluster AUC: clusters holding both classes
                a_m = _cluster_auc(y_r[ir], p_m[im], codes_r[ir])
                a_r = _cluster_auc(y_r[ir], p_r[ir], codes_r[ir])
                d = (a_m - a_r)[np.isfinite(a_r)]
                if d.size == 0:
                    continue
            else:
                diff = (_row_score(metric, y_m[im], p_m[im], params.threshold)
                        - _row_score(metric, y_r[ir], p_r[ir], params.threshold))
                _, d = st.per_cluster(diff, codes_r[ir], reduce="mean")
            res = st.sign_flip_test(d, max_exact=params.max_exact, n_mc=params.n_mc,
                                    rng=_rng(seed, "signflip", family, m))
            block.append({"path": path, "family": family, "model": m, "reference": reference,
                          "metric": metric, "mean_difference": float(np.mean(d)),
                          "p_value": res.p_value, "n_clusters": int(d.shape[0]),
                          "exact": res.method != "monte_carlo"})
        if block:
            adj = st.holm([r["p_value"] for r in block])
            for r, a in zip(block, adj):
                r["p_holm"] = float(a)
        rows.extend(block)
    return rows


def _metrics_table(rows: list[dict]) -> pa.Table:
    return table({f.name: [r[f.name] for r in rows] for f in METRICS.schema}, METRICS.schema)


def _comparisons_table(rows: list[dict]) -> pa.Table:
    return table({f.name: [r[f.name] for r in rows] for f in COMPARISONS.schema},
                 COMPARISONS.schema)


def _model_slices(keys: np.ndarray) -> dict[str, slice]:
    """Contiguous row range of each value of ``keys`` (a column the table is sorted by)."""
    starts = np.flatnonzero(np.r_[True, keys[1:] != keys[:-1]])
    ends = np.append(starts[1:], keys.shape[0])
    return {str(keys[a]): slice(int(a), int(b)) for a, b in zip(starts, ends)}


# --------------------------------------------------------------------------------------------
# public API
# --------------------------------------------------------------------------------------------

def evaluate_scene(predictions: pa.Table, replica_predictions: pa.Table | None = None, *,
                   params: EvaluationParams = EvaluationParams(), seed: int,
                   strata: Mapping[str, str] | None = None) -> dict[str, pa.Table]:
    """Evaluate the scene classifiers: metrics with intervals, paired tests, acceptance.

    Parameters
    ----------
    predictions : pyarrow.Table
        ``SCENE_PREDICTIONS`` rows: out-of-fold scores of every model (``label`` bool,
        ``score`` in [0, 1], ``clearance_m`` / ``reach_margin_m`` in metres, nullable).
    replica_predictions : pyarrow.Table, optional
        ``REPLICA_PREDICTIONS`` rows (forest scores per perturbation condition); ``None`` or
        empty: no robustness rows.
    params : EvaluationParams
    seed : int
        Non-negative seed of the bootstrap designs and Monte-Carlo sign flips.
    strata : mapping of str to str, optional
        Scene category of every ``frame_id`` (stratified bootstrap).

    Returns
    -------
    dict of str to pyarrow.Table
        ``"metrics"`` (``METRICS``: path ``scene``, condition ``clean``, one row per model ×
        metric of :data:`SCENE_METRICS`; then path ``scene_replicas``, model ``replica_model``,
        one row per condition × metric), ``"comparisons"`` (``COMPARISONS``: families
        ``scene:<metric>``), ``"acceptance"`` (``ACCEPTANCE``: model × threshold).

    Raises
    ------
    BadInput
        Missing columns, no rows, nulls in ids/labels/scores, scores outside [0, 1], repeated
        candidates of a model, a missing reference model, or fewer than 2 scenes (the
        intervals resample scenes). Labels of one class are not bad input: the metrics that
        need both classes (ROC-AUC) are NaN, the others are reported.
    """
    what = "scene predictions"
    _require(predictions, SCENE_PREDICTIONS, what)
    tbl = _sorted(predictions, ["model", "frame_id", "candidate_id"])
    models = _col(tbl, "model", what).astype(str)
    frames = _col(tbl, "frame_id", what)
    cand = _col(tbl, "candidate_id", what).astype(np.int64)
    y = _col(tbl, "label", what).astype(float)
    p = _col(tbl, "score", what, dtype=float)
    _unit_interval(p, "score", what)
    clear = _col(tbl, "clearance_m", what, dtype=float, nullable=True)
    reach = _col(tbl, "reach_margin_m", what, dtype=float, nullable=True)
    with np.errstate(invalid="ignore"):
        gate = (clear >= params.tau_c_m) & (reach >= params.tau_r_m)   # NaN (null) fails
    frame_ids, codes = _codes(frames)
    if len(frame_ids) < 2:
        raise BadInput(f"{what}: {len(frame_ids)} scene; intervals resample scenes, so at least 2 are needed")
    _, M = bootstrap_design(frame_ids, n_resamples=params.n_resamples, seed=seed, design="scene",
                            strata=strata)

    metric_rows, accept_rows, by_model = [], [], {}
    for model, sl in _model_slices(models).items():
        ids_m = cand[sl]
        _unique_ids(ids_m, what, model, "candidate_id")
        metric_rows += _metric_rows("scene", model, "clean", SCENE_METRICS, y[sl], p[sl],
                                    codes[sl], M, params)
        order = np.argsort(ids_m, kind="stable")
        by_model[model] = (ids_m[order], codes[sl][order], y[sl][order], p[sl][order])
        for r in st.acceptance_table(y[sl], p[sl], thresholds=params.acceptance_thresholds,
                                     gate=gate[sl], alpha=params.alpha):
            accept_rows.append({
                "model": model, "threshold": r.threshold, "n": r.n, "n_accepted": r.n_accepted,
                "n_true_accepted": r.n_correct, "coverage": r.coverage,
                "coverage_low": r.coverage_low, "coverage_high": r.coverage_high,
                "accepted_precision": r.precision, "precision_low": r.precision_low,
                "precision_high": r.precision_high})

    if replica_predictions is not None and replica_predictions.num_rows:
        metric_rows += _replica_rows(replica_predictions, params, seed, strata)

    comp_rows = _comparison_rows("scene", by_model, params.reference_model,
                                 params.scene_comparison_metrics, params, seed, what,
                                 "candidate_id")
    acceptance = table({f.name: [r[f.name] for r in accept_rows] for f in ACCEPTANCE.schema},
                       ACCEPTANCE.schema)
    return {"metrics": _metrics_table(metric_rows), "comparisons": _comparisons_table(comp_rows),
            "acceptance": acceptance}


def _replica_rows(replicas: pa.Table, params: EvaluationParams, seed: int,
                  strata: Mapping | None) -> list[dict]:
    """Forest metrics per perturbation condition, clusters = frames (all replicas of a frame)."""
    what = "replica predictions"
    _require(replicas, REPLICA_PREDICTIONS, what)
    has_model = "model" in replicas.column_names
    tbl = _sorted(replicas, (["model"] if has_model else []) + ["condition", "frame_id", "candidate_id",
                                                                "replica"])
    cond = _col(tbl, "condition", what).astype(str)
    model = (_col(tbl, "model", what).astype(str) if has_model
             else np.full(tbl.num_rows, params.replica_model, dtype=object).astype(str))
    frames = _col(tbl, "frame_id", what)
    y = _col(tbl, "label", what).astype(float)
    p = _col(tbl, "score", what, dtype=float)
    _unit_interval(p, "score", what)
    frame_ids, codes = _codes(frames)
    _, M = bootstrap_design(frame_ids, n_resamples=params.n_resamples, seed=seed,
                            design="replicas", strata=strata)
    rows = []
    for m in sorted(set(model), key=lambda x: (x != params.replica_model, x)):
        in_m = model == m
        slices = _model_slices(cond[in_m])
        base = np.flatnonzero(in_m)
        known = [c for c in CONDITIONS if c in slices]
        for c in known + sorted(set(slices) - set(CONDITIONS)):
            sl = base[slices[c]]
            rows += _metric_rows("scene_replicas", m, c, SCENE_METRICS, y[sl], p[sl], codes[sl],
                                 M, params)
    return rows


def evaluate_pfc(predictions: pa.Table, *, params: EvaluationParams = EvaluationParams(),
                 seed: int, strata: Mapping[str, str] | None = None) -> dict[str, pa.Table]:
    """Evaluate the PFC regressions (METHODS A5): MAE and weighted AUC, paired MAE tests.

    Parameters
    ----------
    predictions : pyarrow.Table
        ``PFC_PREDICTIONS`` rows: out-of-fold predictions of every model (``pfc`` label in
        [0, 1], ``prediction`` any finite real).
    params : EvaluationParams
    seed : int
        Non-negative seed of the bootstrap design (clusters = ``object_id``) and sign flips.
    strata : mapping of str to str, optional
        Category of every ``object_id`` (stratified bootstrap).

    Returns
    -------
    dict of str to pyarrow.Table
        ``"metrics"`` (path ``pfc``, condition ``clean``, model × {mae, weighted_auc}; weighted
        AUC: each grasp a positive of weight ``pfc`` and a negative of weight ``1 − pfc``) and
        ``"comparisons"`` (families ``pfc:<metric>`` against ``pfc_reference_model``).
    """
    what = "pfc predictions"
    _require(predictions, PFC_PREDICTIONS, what)
    tbl = _sorted(predictions, ["model", "object_id", "grasp_id"])
    models = _col(tbl, "model", what).astype(str)
    objects = _col(tbl, "object_id", what)
    gid = _col(tbl, "grasp_id", what).astype(np.int64)
    y = _col(tbl, "pfc", what, dtype=float)
    _unit_interval(y, "pfc", what)
    p = _col(tbl, "prediction", what, dtype=float)
    object_ids, codes = _codes(objects)
    if len(object_ids) < 2:
        raise BadInput(f"{what}: {len(object_ids)} object; intervals resample objects, so at least 2 are needed")
    _, M = bootstrap_design(object_ids, n_resamples=params.n_resamples, seed=seed, design="pfc",
                            strata=strata)

    metric_rows, by_model = [], {}
    for model, sl in _model_slices(models).items():
        _unique_ids(gid[sl], what, model, "grasp_id")
        metric_rows += _metric_rows("pfc", model, "clean", PFC_METRICS, y[sl], p[sl], codes[sl],
                                    M, params)
        order = np.argsort(gid[sl], kind="stable")
        by_model[model] = (gid[sl][order], codes[sl][order], y[sl][order], p[sl][order])
    comp_rows = _comparison_rows("pfc", by_model, params.pfc_reference_model,
                                 params.pfc_comparison_metrics, params, seed, what, "grasp_id")
    return {"metrics": _metrics_table(metric_rows), "comparisons": _comparisons_table(comp_rows)}


# -- the stage ---------------------------------------------------------------------------------
def run(scene_predictions, replica_predictions, pfc_predictions, *, params: EvaluationParams, seed: int):
    """The ``evaluation`` dataset stage: metrics with cluster-bootstrap intervals, paired
    comparisons and the acceptance table of every model whose predictions the run has."""
    from graspforge import schemas
    from graspforge.stage import DatasetOutput

    metrics, comparisons, acceptance = [], [], []
    if scene_predictions is not None:
        out = evaluate_scene(scene_predictions, replica_predictions, params=params, seed=seed)
        metrics.append(out["metrics"])
        comparisons.append(out["comparisons"])
        acceptance.append(out["acceptance"])
    if pfc_predictions is not None:
        out = evaluate_pfc(pfc_predictions, params=params, seed=seed)
        metrics.append(out["metrics"])
        comparisons.append(out["comparisons"])

    def cat(parts, spec):
        return pa.concat_tables([p.cast(spec.schema) for p in parts]) if parts else spec.empty()

    return DatasetOutput(tables={"metrics": cat(metrics, schemas.METRICS),
                                 "comparisons": cat(comparisons, schemas.COMPARISONS),
                                 "acceptance": cat(acceptance, schemas.ACCEPTANCE)})


def _declare():
    from graspforge.stage import Dataset, Seed, Stage

    return Stage("evaluation", run, per="dataset",
                 inputs={"scene_predictions": Dataset("scene_predictions", optional=True),
                         "replica_predictions": Dataset("replica_predictions", optional=True),
                         "pfc_predictions": Dataset("pfc_predictions", optional=True), "seed": Seed()},
                 outputs=("metrics", "comparisons", "acceptance"), params=EvaluationParams, version=2,
                 description="bootstrap intervals, Holm-corrected comparisons and acceptance of every model (METHODS E)")


STAGE = _declare()
