"""Nested-fold feature selection of one outer training part (METHODS C, papers/000 Eq. 2–7).

:func:`select_features` screens the descriptor columns of the rows it is given (the training
part of one outer fold, or every row for the frozen final set) and never anything else. It
strings the pure primitives of :mod:`.screening` together:

1. **Stability.** ``ε = stability_eps(X)`` (nominal rows), ``S = stability(replicas, ε)``
   (no replicas: ``S = 1`` for every feature, ``info["stability_source"]`` says so), ``τ =
   fit_stability_threshold(S)``; the pool is ``S ≥ τ``. ``stability_filter=False`` (ablation)
   lets every feature with a finite ``S`` through (a NaN ``S``, i.e. no row with two finite
   replicas, never passes: its gate would be 0 anyway).
2. **Gate.** Mutual information on the pool (NaN imputed with the given rows' medians, like
   :mod:`.scene_forest`), ``G = gate(S, I, α)``; the threshold is the gate of a feature with
   ``S = τ`` and ``I`` = the 95 % quantile of the MI against permuted labels
   (:func:`.stability.gate_threshold`). Gated pool = ``G ≥`` threshold.
3. **Correlation groups** (Spearman ``|ρ|`` within a family) on the gated pool.
4. **Phase 1** (one ``map`` call, one task per inner fold by scene, :func:`.splits.group_folds`):
   the provisional balanced forest is fitted on the inner-training rows of the gated pool
   (NaN filled with the inner-training medians) and the CPI (conditional, or marginal for the
   ablation) is computed on the inner-validation rows with ``n_repeats``. CPI mean = mean over
   folds × repeats; **spread = the standard deviation over all folds × repeats** (``ddof=0``,
   assembled exactly from each fold's repeat mean and repeat std by the law of total
   variance: ``sqrt(mean_f σ_f² + var_f μ_f)``), so it holds both the permutation noise and
   the fold-to-fold variation.
5. **Redundancy order** ``R, order = redundancy(cpi, |ρ|, λ)``.
6. **Phase 2** (one ``map`` call, one task per (k, inner fold)): a provisional forest on the
   first ``k`` features of the order, ``E = 1 −`` balanced accuracy of the *raw* forest score
   thresholded at 0.5 on the inner-validation rows; ``E_val(k)`` = mean over inner folds. Why
   0.5 and balanced accuracy: every tree is grown on a class-balanced bootstrap, so the raw
   score is an estimate under equal priors whose natural cut is 0.5 (no calibration is fitted
   inside the selection), and balanced accuracy (mean of the two class recalls) scores it
   under the same equal priors, so ``E`` does not reward predicting the majority class and
   does not move with the class ratio of a fold. The forests of all ``k`` of one fold share
   their tree seeds (common random numbers: differences between ``k`` are not bootstrap
   noise), and the columns of a prefix are used in index order, so the ``k = p`` forest is the
   phase-1 forest of that fold: its error is taken from phase 1 rather than refitted.
7. **Subset size.** ``T_inf(k)`` = own seconds of the descriptor groups the first ``k``
   features need + each shared preparation they need counted once
   (:data:`.descriptors.GROUP_PREPS`) + ``forest_seconds``
   (:func:`.stability.latency_curve`); ``J(k) = E_val(k) + β T_inf(k)/T_inf(p) + γ k/p`` with
   ``p`` = the gated pool size (the largest prefix; ``β = 0`` when ``latency_term=False``),
   ``k* = argmin J`` (smallest ``k`` on ties), ``selected = order[:k*]``.

Fallbacks: if no feature passes the stability threshold (or the gate), that threshold is
lowered to the best feature's value so at least one goes on; ``info["fallback"]`` lists it and
the provenance table carries the threshold actually applied.

Determinism: inner folds, MI jitter, label permutations, tree seeds and CPI permutations are
drawn from ``np.random.SeedSequence(seed, spawn_key=(tag, ...))`` keyed by the task identity
(inner fold), never by execution order, so the result is identical for any ``map``. Tasks are
module-level functions that read the large arrays from ``shared`` (one dict, passed to both
``map`` calls) and small arguments from their item tuples.
"""
from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
import pyarrow as pa

from graspforge import seeds as seeding
from graspforge.stages.models import stability
from graspforge.stages.scene.descriptors import GROUP_PREPS
from graspforge.stages.common.errors import BadInput
from graspforge.stages.models.balanced_forest import ForestParams, fit_tree, forest_from_trees, predict_proba_fast
from graspforge.stages.models.forest import _filled, _medians, serial_map
from graspforge.stages.models.splits import group_folds

__all__ = ["ScreeningParams", "SelectionParams", "SelectionResult", "VARIANTS", "balanced_error",
           "k_values", "ranked_selection", "select_features", "variant_params"]

#: screening variants the ``screening`` stage can add (METHODS E ablations and ranked baselines)
VARIANTS = ("no_stability", "marginal", "no_latency", "impurity_ranked", "permutation_ranked")

Map = Callable[[Callable[..., Any], Sequence[tuple], dict[str, Any]], list[Any]]

_DEFAULT_GROUP_SECONDS = {"a": 0.010, "d": 0.030, "g": 0.025, "q": 0.028, "r": 0.035}
_DEFAULT_PREP_SECONDS = {"geometry": 0.035, "color": 0.004, "depth": 0.012}

# spawn-key tags of the random streams (stable: changing one changes results)
_TAG_INNER, _TAG_MI, _TAG_TREES, _TAG_CPI = 1, 2, 3, 4


def _seconds_dict(d, what: str) -> dict[str, float]:
    if not isinstance(d, dict):
        raise TypeError(f"{what} must be a dict str -> seconds")
    out = {}
    for k, v in d.items():
        if not isinstance(k, str) or isinstance(v, bool) or not isinstance(v, (int, float)):
            raise TypeError(f"{what}: {k!r}: {v!r} is not str -> number")
        if not (math.isfinite(v) and v >= 0):
            raise ValueError(f"{what}[{k!r}] must be finite and >= 0, got {v!r}")
        out[k] = float(v)
    return out


@dataclass(frozen=True)
class SelectionParams:
    """Parameters of :func:`select_features` (JSON-able; see the module docstring).

    Attributes
    ----------
    n_inner : int
        Inner folds by scene (clipped to the number of scenes).
    eps_fraction : float
        ε of Eq. 2 as a fraction of each feature's robust scale.
    stability_filter : bool
        False: the "no stability filter" ablation (every feature with a finite S passes).
    gate_alpha : float
        α of Eq. 3.
    gate_quantile, n_null_permutations, mi_neighbors :
        Quantile of the permuted-label MI that sets the gate threshold, label permutations
        behind it, neighbours of the kNN MI estimator.
    rho_threshold : float
        Spearman |ρ| above which two features of one family are linked.
    conditional : bool
        Conditional permutation importance (False: ordinary marginal permutation ablation).
    n_repeats, n_bins : int
        CPI repeats and quantile bins of the strata.
    lam : float
        λ of Eq. 5.
    beta, gamma : float
        β, γ of Eq. 6; ``latency_term=False`` (ablation) treats β as 0.
    tie_tol : float
        ``k*`` is the smallest ``k`` with ``J(k) ≤ min J + tie_tol``.
    k_grid : tuple of int
        Prefix sizes tried (clipped to the pool size, which is always included).
    model : ForestParams
        The provisional forest (60 trees of depth 12 by default; ``model.balanced_bootstrap=False``:
        the "no class balancing" ablation); ``--set screening.model.n_trees=30``.
    trees_per_task : int
        Kept for symmetry with the scene forest's configuration; a selection task always fits
        its whole provisional forest (CPI and E need every tree), so it does not split tasks.
    group_seconds : dict str -> float
        Each descriptor group's own time per scene (s).
    prep_seconds : dict str -> float
        Shared preparations per scene (s), by name of :data:`.descriptors.GROUP_PREPS`.
    forest_seconds : float
        Forest scoring time per scene (s).
    """

    n_inner: int = 3
    eps_fraction: float = 0.1
    stability_filter: bool = True
    gate_alpha: float = 0.5
    gate_quantile: float = 0.95
    n_null_permutations: int = 1
    mi_neighbors: int = 3
    rho_threshold: float = 0.8
    conditional: bool = True
    n_repeats: int = 3
    n_bins: int = 4
    lam: float = 1.0
    beta: float = 0.1
    gamma: float = 0.01
    latency_term: bool = True
    tie_tol: float = 0.0
    k_grid: tuple[int, ...] = (2, 4, 8, 12, 16, 24, 32, 48, 64, 96, 126)
    model: ForestParams = ForestParams(n_trees=60, max_depth=12, min_samples_leaf=4)
    trees_per_task: int = 60
    group_seconds: dict[str, float] = field(default_factory=lambda: dict(_DEFAULT_GROUP_SECONDS))
    prep_seconds: dict[str, float] = field(default_factory=lambda: dict(_DEFAULT_PREP_SECONDS))
    forest_seconds: float = 0.0005

    def __post_init__(self):
        def is_int(v):
            return isinstance(v, (int, np.integer)) and not isinstance(v, bool)

        def is_num(v):
            return isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, bool)

        for name in ("n_inner", "n_null_permutations", "mi_neighbors", "n_repeats", "n_bins",
                     "trees_per_task"):
            if not is_int(getattr(self, name)):
                raise TypeError(f"{name} must be an int, got {getattr(self, name)!r}")
        for name in ("eps_fraction", "gate_alpha", "gate_quantile", "rho_threshold", "lam",
                     "beta", "gamma", "tie_tol", "forest_seconds"):
            v = getattr(self, name)
            if not is_num(v) or not math.isfinite(v):
                raise TypeError(f"{name} must be a finite number, got {v!r}")
        for name in ("stability_filter", "conditional", "latency_term"):
            if not isinstance(getattr(self, name), bool):
                raise TypeError(f"{name} must be a bool")
        if self.n_inner < 2:
            raise ValueError("n_inner must be at least 2")
        if not self.eps_fraction > 0:
            raise ValueError("eps_fraction must be positive")
        if not 0.0 <= self.gate_alpha <= 1.0:
            raise ValueError("gate_alpha must lie in [0, 1]")
        if not 0.0 <= self.gate_quantile <= 1.0:
            raise ValueError("gate_quantile must lie in [0, 1]")
        if self.n_null_permutations < 1 or self.mi_neighbors < 1:
            raise ValueError("n_null_permutations and mi_neighbors must be at least 1")
        if not 0.0 <= self.rho_threshold <= 1.0:
            raise ValueError("rho_threshold must lie in [0, 1]")
        if self.n_repeats < 1 or self.n_bins < 1:
            raise ValueError("n_repeats and n_bins must be at least 1")
        if self.lam < 0 or self.beta < 0 or self.gamma < 0 or self.tie_tol < 0:
            raise ValueError("lam, beta, gamma and tie_tol must be >= 0")
        if self.trees_per_task < 1:
            raise ValueError("trees_per_task must be at least 1")
        if self.forest_seconds < 0:
            raise ValueError("forest_seconds must be >= 0")
        grid = self.k_grid
        if isinstance(grid, (list, np.ndarray)):
            grid = tuple(grid)
        if not isinstance(grid, tuple) or not grid or not all(is_int(k) and k >= 1 for k in grid):
            raise ValueError(f"k_grid must be a non-empty tuple of ints >= 1, got {self.k_grid!r}")
        object.__setattr__(self, "k_grid", tuple(int(k) for k in grid))
        object.__setattr__(self, "group_seconds", _seconds_dict(self.group_seconds, "group_seconds"))
        object.__setattr__(self, "prep_seconds", _seconds_dict(self.prep_seconds, "prep_seconds"))
        object.__setattr__(self, "forest_seconds", float(self.forest_seconds))
        if isinstance(self.model, dict):  # from JSON
            object.__setattr__(self, "model", ForestParams.from_json(self.model))
        if not isinstance(self.model, ForestParams):
            raise TypeError(f"model must be ForestParams, got {type(self.model).__name__}")

    def forest_params(self) -> ForestParams:
        """The provisional forest."""
        return self.model

    def to_json(self) -> dict:
        d = asdict(self)
        d["k_grid"] = list(d["k_grid"])
        d["model"] = self.model.to_json()
        return d

    @classmethod
    def from_json(cls, d: dict) -> SelectionParams:
        return cls(**d)


@dataclass(frozen=True)
class ScreeningParams(SelectionParams):
    """Parameters of the ``screening`` dataset stage: :class:`SelectionParams` plus the outer
    folds (they must equal the forest stage's ``n_folds``: both draw the folds from the run's
    shared split seed, so fold ``k`` of screening is fold ``k`` of the forest)."""

    n_folds: int = 5
    variants: tuple[str, ...] = ()

    def __post_init__(self):
        super().__post_init__()
        if self.n_folds < 2:
            raise ValueError("n_folds must be at least 2")
        if isinstance(self.variants, list):
            object.__setattr__(self, "variants", tuple(self.variants))
        unknown = sorted(set(self.variants) - set(VARIANTS))
        if unknown:
            raise ValueError(f"unknown screening variant(s) {unknown}; known: {list(VARIANTS)}")

    def to_json(self) -> dict:
        d = super().to_json()
        d["variants"] = list(d["variants"])
        return d

    def selection(self) -> SelectionParams:
        """The per-fold selection params (everything but ``n_folds``)."""
        from dataclasses import fields

        return SelectionParams(**{f.name: getattr(self, f.name) for f in fields(SelectionParams)})


def variant_params(params: SelectionParams, variant: str) -> SelectionParams:
    """The selection params of an ablation variant (the ranked baselines use ``params``)."""
    from dataclasses import replace

    return {"no_stability": lambda: replace(params, stability_filter=False),
            "marginal": lambda: replace(params, conditional=False),
            "no_latency": lambda: replace(params, latency_term=False)}.get(variant, lambda: params)()


def ranked_selection(X, y, hard, groups, k: int, *, method: str, params: SelectionParams,
                     seed: int) -> np.ndarray:
    """The top ``k`` descriptors by one importance over the whole pool (the baselines of METHODS E).

    ``method="impurity_ranked"``: mean decrease in impurity of a class-balanced scikit-learn
    random forest (the provisional forest's size and depth) fitted on all the given rows.
    ``method="permutation_ranked"``: ordinary (marginal) permutation importance of the
    provisional balanced forest fitted on the first inner fold's training scenes, scored on its
    validation scenes (Brier loss). Neither uses stability, the gate, groups or redundancy: they
    are what screening is compared against, at the same size ``k``.

    Returns
    -------
    int64 (k,)
        Column indices, most important first (ties to the smaller index).
    """
    from sklearn.ensemble import RandomForestClassifier

    from graspforge.stages.models.balanced_forest import fit_forest
    from graspforge.stages.models.stability import conditional_permutation_importance
    from graspforge.stages.models.splits import group_folds

    X = np.asarray(X, dtype=np.float32)
    y = np.asarray(y).astype(np.int8)
    k = int(min(max(k, 1), X.shape[1]))
    if method == "impurity_ranked":
        xf = _filled(X, _medians(X))
        rf = RandomForestClassifier(n_estimators=params.model.n_trees, max_depth=params.model.max_depth,
                                    min_samples_leaf=params.model.min_samples_leaf,
                                    class_weight="balanced_subsample", random_state=seed, n_jobs=1)
        imp = rf.fit(xf, y).feature_importances_
    elif method == "permutation_ranked":
        folds = group_folds(np.asarray(groups).astype(str), max(2, params.n_inner), seed=seed)
        tr, va = folds != 0, folds == 0
        med = _medians(X[tr])
        rng = seeding.rng(seed, 7)
        forest = fit_forest(_filled(X[tr], med), y[tr], np.asarray(hard)[tr],
                            params=params.forest_params(), rng=rng)
        imp, _ = conditional_permutation_importance(
            forest.arrays, _filled(X[va], med), y[va], np.arange(X.shape[1]),
            n_repeats=params.n_repeats, seed=seed, conditional=False)
    else:
        raise ValueError(f"unknown ranking {method!r}")
    return np.lexsort((np.arange(X.shape[1]), -np.nan_to_num(imp, nan=-np.inf)))[:k].astype(np.int64)


@dataclass
class SelectionResult:
    """What :func:`select_features` found (see the module docstring).

    Attributes
    ----------
    selected : int64 (k*,)
        Descriptor column indices, in selection (R) order.
    provenance : pa.Table
        :data:`.stability.PROVENANCE_SCHEMA`, one row per descriptor.
    curve : dict of numpy arrays
        ``k`` (clipped grid), ``e_val`` (mean inner-fold error), ``e_val_std`` (over inner
        folds, ddof=0), ``t_inf`` (s per scene), ``j`` (J(k)), aligned.
    k_star : int
    stability_threshold : float
        Fitted τ (Otsu, clipped); the gate's reference stability.
    gate_threshold : float
        Fitted gate threshold.
    info : dict
        Counts per descriptor group (``counts[step][group]`` for initial / stable / gated /
        selected), the threshold actually applied, fallbacks, timings, per-fold errors.
    order : int64 (p,)
        The whole redundancy order of the gated pool (descriptor indices).
    """

    selected: np.ndarray
    provenance: pa.Table
    curve: dict[str, np.ndarray]
    k_star: int
    stability_threshold: float
    gate_threshold: float
    info: dict[str, Any] = field(default_factory=dict)
    order: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))


# --- helpers --------------------------------------------------------------------------------


def _sub_seed(seed: int, *key: int) -> int:
    return seeding.derive_seed(int(seed), *key)


def _tree_seeds(seed: int, fold: int, n: int) -> np.ndarray:
    rng = seeding.rng(int(seed), _TAG_TREES, fold)
    return rng.integers(0, 2**63, size=n, dtype=np.int64)


def k_values(k_grid: Sequence[int], p: int) -> np.ndarray:
    """The grid clipped to ``[1, p]`` with ``p`` itself included, sorted, unique (int64)."""
    if p < 1:
        raise ValueError("p must be at least 1")
    k = np.minimum(np.asarray(k_grid, dtype=np.int64), p)
    return np.unique(np.concatenate([k[k >= 1], [p]]))


def balanced_error(y, p, *, threshold: float = 0.5) -> float:
    """``1 −`` balanced accuracy of ``p ≥ threshold`` against 0/1 ``y``.

    Balanced accuracy is the mean recall of the classes present (one class present: its
    recall, as scikit-learn's ``balanced_accuracy_score``); no rows: NaN.
    """
    y = np.asarray(y).astype(np.int64)
    pred = (np.asarray(p) >= threshold).astype(np.int64)
    n_c = np.bincount(y, minlength=2)[:2]
    hit = np.bincount(y, weights=(pred == y), minlength=2)[:2]
    present = n_c > 0
    if not present.any():
        return float("nan")
    return float(1.0 - np.mean(hit[present] / n_c[present]))


def _fit_provisional(shared: dict, fold: int, cols, tree_seeds, fp: ForestParams):
    """The provisional forest of one inner fold on columns ``cols`` (None: all) of shared X."""
    inner = shared["inner"]
    tr, va = inner != fold, inner == fold
    X = shared["X"] if cols is None else shared["X"][:, cols]
    med = _medians(X[tr])
    xtr, xva = _filled(X[tr], med), _filled(X[va], med)
    y, hard = shared["y"], shared["hard"]
    trees = [fit_tree(xtr, y[tr], hard[tr], params=fp, seed=int(s)) for s in tree_seeds]
    return forest_from_trees(trees, n_features=xtr.shape[1], params=fp), xva, y[va]


# --- tasks (run through ``map``; module-level so they pickle by reference) --------------------


def _cpi_task(shared: dict, fold: int, tree_seeds: np.ndarray, fp: ForestParams, cpi_seed: int,
              conditional: bool, n_repeats: int, n_bins: int):
    """Phase 1: forest on the inner-train rows, CPI and error on the inner-val rows."""
    forest, xva, yva = _fit_provisional(shared, fold, None, tree_seeds, fp)
    mean, std = stability.conditional_permutation_importance(
        forest.arrays, xva, yva, shared["group_id"], n_repeats=n_repeats, seed=cpi_seed,
        conditional=conditional, n_bins=n_bins, rho_abs=shared["rho"])
    err = balanced_error(yva, predict_proba_fast(forest.arrays, xva))
    return mean, std, err


def _error_task(shared: dict, fold: int, cols: np.ndarray, tree_seeds: np.ndarray,
                fp: ForestParams) -> float:
    """Phase 2: inner-val error of the forest on the prefix columns ``cols`` (sorted)."""
    forest, xva, yva = _fit_provisional(shared, fold, cols, tree_seeds, fp)
    return balanced_error(yva, predict_proba_fast(forest.arrays, xva))


# --- the stage ------------------------------------------------------------------------------


def _counts(mask: np.ndarray, fgroup: np.ndarray, all_groups: list[str]) -> dict[str, int]:
    return {g: int(np.sum(mask & (fgroup == g))) for g in all_groups}


def select_features(X, y, hard, groups, replicas, *, names, families, params: SelectionParams,
                    seed: int, map: Map = serial_map, feature_groups=None) -> SelectionResult:
    """Nested-fold screening of one outer training part; see the module docstring.

    Parameters
    ----------
    X : float32 (N, D)
        Nominal descriptors of the given rows (NaN allowed).
    y : int (N,)
        0/1 labels.
    hard : bool (N,)
        Hard negatives (drawn more often by the balanced bootstrap).
    groups : (N,)
        Scene id of each row (inner folds keep scenes whole).
    replicas : float32 (N, B, D) or None
        Descriptors recomputed on the perturbation replicas (None: no stability information).
    names, families : str (D,)
        Descriptor names and correlation families (the registry's group letters a/d/g/q/r).
    params : SelectionParams
    seed : int
        Non-negative seed.
    map : callable
        ``map(fn, items, shared) -> [fn(shared, *item) for item in items]``, in item order.
    feature_groups : str (D,), optional
        Descriptor group of each column for the latency model (keys of
        ``params.group_seconds``); default ``families``.

    Returns
    -------
    SelectionResult

    Raises
    ------
    BadInput
        Bad shapes, fewer than 2 scenes, a class missing from an inner training part, or a
        group / preparation without a time.
    """
    t_start = time.perf_counter()
    X = np.ascontiguousarray(X, dtype=np.float32)
    if X.ndim != 2:
        raise BadInput(f"X must be 2-D (rows, descriptors), got shape {X.shape}")
    n, d = X.shape
    y = np.asarray(y)
    if y.shape != (n,) or not np.isin(y, (0, 1)).all():
        raise BadInput(f"y must hold one 0/1 label per row ({n},), got shape {y.shape}")
    y = y.astype(np.int8)
    hard = np.asarray(hard, dtype=bool)
    groups = np.asarray(groups).astype(str)
    if hard.shape != (n,) or groups.shape != (n,):
        raise BadInput("hard and groups must have one entry per row")
    names = [str(s) for s in names]
    fam = np.asarray(families).astype(str)
    fgroup = fam if feature_groups is None else np.asarray(feature_groups).astype(str)
    if len(names) != d or fam.shape != (d,) or fgroup.shape != (d,):
        raise BadInput(f"names, families and feature_groups need {d} entries")
    if isinstance(seed, bool) or int(seed) != seed or seed < 0:
        raise BadInput(f"seed must be a non-negative integer, got {seed!r}")
    seed = int(seed)
    if y.min() == y.max():
        raise BadInput("selection needs both classes among the given rows")
    missing = sorted(set(fgroup) - set(params.group_seconds))
    if missing:
        raise BadInput(f"params.group_seconds has no time for descriptor groups {missing}")
    preps_needed = sorted({p for g in set(fgroup) for p in GROUP_PREPS.get(g, ())})
    missing = [p for p in preps_needed if p not in params.prep_seconds]
    if missing:
        raise BadInput(f"params.prep_seconds has no time for preparations {missing}")
    all_groups = sorted(set(fgroup))
    timings: dict[str, float] = {}
    fallback: list[str] = []

    # 1. stability ----------------------------------------------------------------------------
    t0 = time.perf_counter()
    eps = stability.stability_eps(X, fraction=params.eps_fraction)
    if replicas is None:
        S = np.ones(d)
        source = "none: no replicas, S = 1 for every feature"
    else:
        R = np.asarray(replicas)
        if R.ndim != 3 or R.shape[0] != n or R.shape[2] != d:
            raise BadInput(f"replicas must have shape ({n}, B, {d}), got {R.shape}")
        S = stability.stability(R, eps=eps)
        source = f"replicas ({R.shape[1]} per row)"
    tau = stability.fit_stability_threshold(S)
    finite_s = np.isfinite(S)
    tau_applied = tau if params.stability_filter else -np.inf
    pool = finite_s & (S >= tau_applied)
    if not pool.any():
        if not finite_s.any():
            raise BadInput("no descriptor has a finite stability (replicas all NaN?)")
        tau_applied = float(np.max(S[finite_s]))
        pool = finite_s & (S >= tau_applied)
        fallback.append("stability")
    pool_idx = np.flatnonzero(pool)
    timings["stability"] = time.perf_counter() - t0

    # 2. gate ---------------------------------------------------------------------------------
    t0 = time.perf_counter()
    med_all = _medians(X)
    Xp = _filled(X[:, pool_idx], med_all[pool_idx])
    mi_seed = _sub_seed(seed, _TAG_MI)
    mi = np.full(d, np.nan)
    mi[pool_idx] = stability.mutual_information(Xp, y, seed=mi_seed,
                                                n_neighbors=params.mi_neighbors)
    null = stability.mutual_information_null(Xp, y, seed=mi_seed, n_neighbors=params.mi_neighbors,
                                             n_permutations=params.n_null_permutations)
    G = np.full(d, np.nan)
    G[pool_idx] = stability.gate(S[pool_idx], mi[pool_idx], alpha=params.gate_alpha)
    g_thr = stability.gate_threshold(tau, null, alpha=params.gate_alpha,
                                     quantile=params.gate_quantile)
    g_applied = g_thr
    gated = pool & (G >= g_applied)
    if not gated.any():
        g_applied = float(np.nanmax(G[pool_idx]))
        gated = pool & (G >= g_applied)
        fallback.append("gate")
    gidx = np.flatnonzero(gated)
    p = int(gidx.size)
    timings["gate"] = time.perf_counter() - t0

    # 3. correlation groups -------------------------------------------------------------------
    t0 = time.perf_counter()
    Xg = np.ascontiguousarray(X[:, gidx])               # NaN kept: tasks fill per inner fold
    gid_p, rho_p = stability.correlation_groups(_filled(Xg, med_all[gidx]), fam[gidx],
                                                threshold=params.rho_threshold)
    timings["groups"] = time.perf_counter() - t0

    # 4. inner folds, phase 1 -----------------------------------------------------------------
    t0 = time.perf_counter()
    # stratified by whether a scene holds a positive, so that every inner training part sees
    # both classes whenever two scenes hold positives (rare positives: a few scenes hold them)
    pos_groups = np.unique(groups[y == 1])
    inner = group_folds(groups, params.n_inner, seed=_sub_seed(seed, _TAG_INNER),
                        strata=np.isin(groups, pos_groups))
    n_inner = int(inner.max()) + 1
    for f in range(n_inner):
        yt = y[inner != f]
        if yt.min() == yt.max():
            raise BadInput(f"inner fold {f}: the training part has a single class; use fewer "
                           "inner folds (params.n_inner) or more scenes")
    fp = params.forest_params()
    seeds = [_tree_seeds(seed, f, fp.n_trees) for f in range(n_inner)]
    shared = {"X": Xg, "y": y, "hard": hard, "inner": inner, "group_id": gid_p, "rho": rho_p}
    items1 = [(f, seeds[f], fp, _sub_seed(seed, _TAG_CPI, f), params.conditional,
               params.n_repeats, params.n_bins) for f in range(n_inner)]
    out1 = map(_cpi_task, items1, shared)
    mu = np.array([o[0] for o in out1], dtype=np.float64)           # (folds, p)
    sd = np.array([o[1] for o in out1], dtype=np.float64)
    err_full = np.array([o[2] for o in out1], dtype=np.float64)
    cpi_mean = mu.mean(axis=0)
    cpi_std = np.sqrt(np.maximum((sd ** 2).mean(axis=0) + mu.var(axis=0), 0.0))
    timings["phase1"] = time.perf_counter() - t0

    # 5. redundancy order ---------------------------------------------------------------------
    _, order_p = stability.redundancy(cpi_mean, rho_p, lam=params.lam)
    order = gidx[order_p]

    # 6. phase 2 ------------------------------------------------------------------------------
    t0 = time.perf_counter()
    ks = k_values(params.k_grid, p)
    items2 = [(f, np.sort(order_p[:k]), seeds[f], fp) for k in ks[:-1] for f in range(n_inner)]
    out2 = np.asarray(map(_error_task, items2, shared), dtype=np.float64) if items2 else \
        np.zeros(0)
    err = np.vstack([out2.reshape(ks.size - 1, n_inner), err_full[None, :]])   # (K, folds)
    e_val = err.mean(axis=1)
    e_std = err.std(axis=1)
    timings["phase2"] = time.perf_counter() - t0

    # 7. latency, J(k), k* --------------------------------------------------------------------
    prep_shared = {pr: (params.prep_seconds[pr],
                        tuple(g for g in all_groups if pr in GROUP_PREPS.get(g, ())))
                   for pr in preps_needed}
    t_inf = stability.latency_curve(order, fgroup, ks, params.group_seconds,
                                    params.forest_seconds, shared=prep_shared)
    beta = params.beta if params.latency_term else 0.0
    k_star, J = stability.subset_search(e_val, t_inf, ks, p, beta=beta, gamma=params.gamma,
                                        tie_tol=params.tie_tol)
    selected = order[:k_star].astype(np.int64)

    # provenance ------------------------------------------------------------------------------
    gid = np.full(d, -1, dtype=np.int64)
    gid[gidx] = gid_p
    rho = np.zeros((d, d))
    rho[np.ix_(gidx, gidx)] = rho_p
    cm = np.full(d, np.nan)
    cs = np.full(d, np.nan)
    cm[gidx], cs[gidx] = cpi_mean, cpi_std
    prov = stability.provenance_table(
        names, fam, stability=S, eps=eps, stability_threshold=tau_applied, mi=mi, gate=G,
        gate_threshold=g_applied, group_id=gid, cpi_mean=cm, cpi_std=cs, rho_abs=rho,
        k_star=k_star, lam=params.lam)
    psel = np.asarray(prov.column("selected").to_numpy(zero_copy_only=False))
    if set(np.flatnonzero(psel)) != set(selected.tolist()):
        raise RuntimeError("provenance and selection disagree (internal error)")

    sel_mask = np.zeros(d, dtype=bool)
    sel_mask[selected] = True
    info = {
        "stability_source": source,
        "replicas": replicas is not None,
        "stability_threshold_applied": float(tau_applied),
        "gate_threshold_applied": float(g_applied),
        "fallback": fallback,
        "counts": {"initial": _counts(np.ones(d, bool), fgroup, all_groups),
                   "stable": _counts(pool, fgroup, all_groups),
                   "gated": _counts(gated, fgroup, all_groups),
                   "selected": _counts(sel_mask, fgroup, all_groups)},
        "n_initial": d, "n_stable": int(pool.sum()), "n_gated": p, "n_selected": int(k_star),
        "n_inner": n_inner, "rows": n, "scenes": int(np.unique(groups).size),
        "beta_used": float(beta),
        "cpi_spread": "std over inner folds x repeats (ddof=0)",
        "e_val": "1 - balanced accuracy of the raw forest score at 0.5, mean over inner folds",
        "e_val_folds": err,
        "tasks": len(items1) + len(items2),
        "seconds": {**timings, "total": time.perf_counter() - t_start},
    }
    curve = {"k": ks.astype(np.int64), "e_val": e_val, "e_val_std": e_std,
             "t_inf": np.asarray(t_inf, dtype=np.float64), "j": np.asarray(J, dtype=np.float64)}
    return SelectionResult(selected=selected, provenance=prov, curve=curve, k_star=int(k_star),
                           stability_threshold=float(tau), gate_threshold=float(g_thr), info=info,
                           order=order.astype(np.int64))


# -- the stage ---------------------------------------------------------------------------------
def run(descriptors: pa.Table, candidate_labels: pa.Table, replicas, *, params: ScreeningParams,
        seed: int, split_seed: int, map: Map):
    """The ``screening`` dataset stage: the selection of every outer training part (and of all
    rows: the frozen set), with the ablation variants and ranked baselines out of fold.

    Outer folds are independent, so they are screened side by side on threads (each feeds the
    cluster its own small tasks); results are gathered in fold order, never in finishing order.
    """
    from concurrent.futures import ThreadPoolExecutor

    from graspforge import schemas
    from graspforge.schemas.descriptors import REGISTRY
    from graspforge.stage import DatasetOutput
    from graspforge.stages.models.forest import feature_matrix, hard_negatives, replica_arrays, replica_matrix

    data = feature_matrix(descriptors, candidate_labels)
    X, y, groups = data["X"], data["y"], data["frame_id"].astype(str)
    if len(set(groups)) < 2 or y.min() == y.max():
        raise BadInput("screening needs labelled candidates of both classes in at least 2 scenes")
    hard = hard_negatives(y, data["frame_id"], data["object_id"])
    rep = replica_matrix(replica_arrays(replicas), data["candidate_id"])
    names = [d.name for d in REGISTRY]
    families = [d.group for d in REGISTRY]
    p = params
    folds = group_folds(groups, p.n_folds, seed=split_seed)
    n_folds = int(folds.max()) + 1
    sp = p.selection()

    def screen_fold(k):
        """Every selection of one outer training part (k = -1: all rows, the frozen set)."""
        rows = np.flatnonzero(folds != k) if k >= 0 else np.arange(len(y))
        args = (X[rows], y[rows], hard[rows], groups[rows], None if rep is None else rep[rows])
        kw = {"names": names, "families": families, "seed": seed + 1 + k, "map": map}
        main = select_features(*args, params=sp, **kw)
        found = [("main", main)]
        for v in (p.variants if k >= 0 else ()):  # the variants are compared out of fold only
            if v in ("impurity_ranked", "permutation_ranked"):  # same size k* as the main set
                found.append((v, ranked_selection(X[rows], y[rows], hard[rows], groups[rows],
                                                  main.k_star, method=v, params=sp, seed=seed + 1 + k)))
            else:
                found.append((v, select_features(*args, params=variant_params(sp, v), **kw)))
        return found

    ks = (*range(n_folds), -1)
    with ThreadPoolExecutor(max_workers=min(len(ks), 3)) as pool:
        per_fold = list(pool.map(screen_fold, ks))
    prov, curves, info = [], [], {}
    for k, found in zip(ks, per_fold):
        main = found[0][1]
        info[str(k)] = {"k_star": int(main.k_star), **{kk: v for kk, v in main.info.items()
                                                        if isinstance(v, (int, float, str, dict))}}
        for v, res in found:
            if isinstance(res, np.ndarray):
                prov.append(_ranked_provenance(res, k, v, names, families, main.k_star))
            else:
                prov.append(_with_fold(res.provenance, k, v))
                curves.append(_curve_rows(res, k, v))
    spec = schemas.FEATURE_SELECTION
    table = pa.concat_tables([t.select(spec.schema.names).cast(spec.schema) for t in prov])
    curve = pa.concat_tables([c.cast(schemas.SUBSET_CURVE.schema) for c in curves])
    return DatasetOutput(tables={"feature_selection": table, "subset_curve": curve},
                         info={"folds": n_folds, "per_fold": info})


def _with_fold(t: pa.Table, fold: int, variant: str) -> pa.Table:
    return (t.add_column(0, "fold", pa.array(np.full(t.num_rows, fold, np.int32)))
             .add_column(1, "variant", pa.array([variant] * t.num_rows)))


def _curve_rows(res, fold: int, variant: str) -> pa.Table:
    c = res.curve
    n = len(c["k"])
    return pa.table({
        "fold": pa.array(np.full(n, fold, np.int32)), "variant": [variant] * n,
        "k": pa.array(c["k"], pa.int32()), "e_val": c["e_val"], "e_val_std": c["e_val_std"],
        "t_inf_s": c["t_inf"], "j": c["j"], "chosen": pa.array(np.asarray(c["k"]) == res.k_star)})


def _ranked_provenance(top, fold, variant, names, families, k_star) -> pa.Table:
    """Provenance rows of a ranked baseline: its top-k set, no screening quantities."""
    from graspforge import schemas

    spec = schemas.FEATURE_SELECTION
    n = len(names)
    rank = np.full(n, -1, np.int32)
    rank[top] = np.arange(len(top), dtype=np.int32)
    sel = rank >= 0
    cols = {f: pa.nulls(n, spec.schema.field(f).type) for f in spec.schema.names}
    cols.update({"fold": pa.array(np.full(n, fold, np.int32)), "variant": pa.array([variant] * n),
                 "feature_index": pa.array(np.arange(n, dtype=np.int32)), "name": pa.array(names),
                 "family": pa.array(families), "rank": pa.array(np.where(sel, rank, None), pa.int32()),
                 "k_star": pa.array(np.full(n, k_star, np.int32)), "selected": pa.array(sel),
                 "reason": pa.array(np.where(sel, "selected", "beyond_k").tolist())})
    return pa.table(cols, schema=spec.schema)


def _declare():
    from graspforge.stage import Dataset, Map as MapInput, Seed, Stage

    return Stage("screening", run, per="dataset",
                 inputs={"descriptors": Dataset("descriptors"), "candidate_labels": Dataset("candidate_labels"),
                         "replicas": Dataset("replicas", optional=True), "seed": Seed(),
                         "split_seed": Seed("outer-splits"), "map": MapInput()},
                 outputs=("feature_selection", "subset_curve"), params=ScreeningParams, version=2,
                 description="nested-fold stability screening and latency-aware subset search (METHODS C)")


STAGE = _declare()
