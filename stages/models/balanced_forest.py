"""Balanced, calibrated random forest and its fast predictor (METHODS D, papers/000 Eq. 8–13).

Fitting, one independent function per tree (:func:`fit_tree`, so a runner can fan trees out):

1. **Balanced bootstrap** (:func:`draw_bootstrap`). ``m = min(n_pos, n_neg)`` positives and
   ``m`` negatives (or ``samples_per_class`` of each) are drawn *with replacement*; positives
   uniformly, negatives with probability ∝ ``1 + (hard_negative_weight - 1) · h_i``, where
   ``h_i ∈ [0, 1]`` is the row's hardness (a bool "near a valid grasp" flag or a score). With
   ``balanced_bootstrap=False`` (the "no balancing" ablation) it is an ordinary uniform
   bootstrap of ``n`` rows and hardness is ignored. The sample is a count per row (``counts``).
2. **Tree**: a scikit-learn ``DecisionTreeClassifier`` (Gini, ``max_features`` features per
   node, ``random_state`` drawn from the tree's own seed) fitted on all rows with
   ``sample_weight = counts · class_weight[y]``. Rows with count 0 are ignored by
   scikit-learn, so ``min_samples_leaf`` counts distinct in-bag rows, exactly as in
   ``RandomForestClassifier``. ``class_weight="balanced"`` is computed on the bootstrap multiset
   (``n_boot / (2 · n_boot_c)``, i.e. scikit-learn's "balanced_subsample"); under the balanced
   bootstrap that is 1 for both classes, and it matters for ``balanced_bootstrap=False`` or
   explicit ``(w0, w1)`` cell priorities.
3. **Leaves re-estimated** with Laplace smoothing ``p = (n_pos + 1) / (n + 2)``, where ``n`` and
   ``n_pos`` count bootstrap *draws* (with multiplicity, no class weight) falling in the leaf.
   ``laplace=False`` gives the plain fraction ``n_pos / n``.
4. **OOB weight**: ``w_t = 1 − B_t`` with ``B_t`` the class-balanced Brier score of the tree's
   leaf probabilities on its out-of-bag rows, ``B = ½ (mean_{oob pos} (1 − f)² +
   mean_{oob neg} f²)`` (balanced because the OOB rows are dominated by the undersampled
   class). A class without OOB rows is left out of the mean; a tree without any OOB row gets
   ``w = 1``. At most ``oob_max_per_class`` OOB rows of each class are scored (a uniform
   subsample from the tree's seed). ``oob_weights=False`` gives ``w_t = 1``.
   ``p_RF = Σ w_t f_t / Σ w_t``.

Determinism: :func:`fit_forest` draws one 63-bit seed per tree from ``rng`` up front; tree ``t``
depends only on (X, y, hard, params, seed_t), so results are identical for any ``n_jobs``.
Inputs are cast to float32 once (scikit-learn's tree dtype); predictions use the same cast.

Prediction: :func:`predict_proba_fast` traverses all trees at once over flat arrays
(:class:`ForestArrays`), :func:`predict_one_fast` is a single-row path that evaluates three
levels per step; :func:`predict_proba_reference` is the slow scikit-learn path they are
tested against. Calibration is isotonic regression on validation predictions made rank-preserving
(:func:`fit_calibration`: interpolation between the PAV blocks' centroids and a 1e-6 tie-break by
the raw score, so no two distinct raw scores tie), stored as its breakpoints and applied with
``np.interp`` (clipped at the ends). Artifacts are npz + JSON with
sha256 checksums; nothing is pickled.
"""
from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field, replace

import numpy as np

from graspforge import seeds as seeding
from graspforge.hashing import sha256_hex

from graspforge.stages.models.forest_arrays import (
    ForestArrays,
    read_npz,
    traverse_batch,
    traverse_one,
    npz_bytes,
)
from graspforge.stages.common.errors import BadInput

__all__ = [
    "SCHEMA_VERSION",
    "ArtifactChecksumError",
    "Calibration",
    "Forest",
    "ForestArrays",
    "ForestArtifact",
    "ForestParams",
    "TreeArrays",
    "acceptance",
    "apply_calibration",
    "calibrate_forest",
    "check_tree_params",
    "command_score",
    "draw_bootstrap",
    "export_arrays",
    "fit_calibration",
    "fit_forest",
    "fit_tree",
    "fit_tree_on_sample",
    "forest_from_trees",
    "forest_from_files",
    "predict_calibrated",
    "predict_one_fast",
    "predict_proba_fast",
    "predict_proba_reference",
    "forest_files",
]

#: ``ε`` of the calibration's tie-break ``(1 − ε)·m(p) + ε·p`` (:func:`fit_calibration`).
CALIBRATION_TIE_BREAK = 1e-6
#: Version of the artifact layout made by :func:`forest_files`.
SCHEMA_VERSION = "graspforge.forest/1"
_FOREST_NPZ, _CAL_NPZ, _META_JSON = "forest.npz", "calibration.npz", "forest.json"


def check_tree_params(n_trees: int, max_depth: int, min_samples_leaf: int, max_features) -> None:
    """Validate the tree-shape params shared by the classification and regression forests."""
    if n_trees < 1 or max_depth < 1 or min_samples_leaf < 1:
        raise ValueError("n_trees, max_depth and min_samples_leaf must be at least 1")
    mf = max_features
    if isinstance(mf, str):
        if mf not in ("sqrt", "log2"):
            raise ValueError(f"max_features {mf!r}: use 'sqrt', 'log2', an int or a float")
    elif isinstance(mf, bool) or not isinstance(mf, (int, float)):
        raise TypeError(f"max_features {mf!r}: use 'sqrt', 'log2', an int or a float")
    elif isinstance(mf, int) and mf < 1 or isinstance(mf, float) and not 0.0 < mf <= 1.0:
        raise ValueError(f"max_features {mf!r} out of range")


@dataclass(frozen=True)
class ForestParams:
    """Parameters of the balanced, calibrated forest (METHODS D).

    Attributes
    ----------
    n_trees, max_depth, min_samples_leaf : int
        Forest size and tree limits (paper: 300, 18, 4).
    max_features : str, int or float
        Features tried per node: ``"sqrt"``, ``"log2"``, a count, or a fraction in (0, 1].
    hard_negative_weight : float
        Relative draw probability of a fully hard negative (``h = 1``) against an easy one
        (``h = 0``) in the balanced bootstrap; ``1`` disables hard-negative mining.
    balanced_bootstrap : bool
        Tree-level balanced bootstrap (default) or an ordinary bootstrap (ablation).
    samples_per_class : int or None
        Draws per class of the balanced bootstrap; ``None``: the minority class size.
    class_weight : "balanced", None or (w0, w1)
        Class weights in the impurity (``"balanced"`` computed on each bootstrap sample).
    criterion : str
        Impurity of the scikit-learn tree (``"gini"`` or ``"entropy"``).
    laplace : bool
        Laplace-smoothed leaves ``(n_pos + 1) / (n + 2)``; else ``n_pos / n``.
    oob_weights : bool
        Tree weights ``1 − balanced OOB Brier``; else equal weights.
    oob_max_per_class : int or None
        Cap on the OOB rows of each class scored per tree (``None``: all).
    calibrate : bool
        Whether :func:`calibrate_forest` fits the isotonic map (else it stays the identity).
    tau_p : float
        Acceptance threshold on the calibrated probability.
    tau_c_m : float
        Acceptance threshold on the approach clearance (metres; paper: 8 mm).
    tau_r : float
        Acceptance threshold on the reachability margin (same unit as the ``reach`` input;
        the default 0 means "inside the reachable workspace").
    eta_p, eta_c, eta_m : float
        Command-score weights of calibrated confidence, normalised clearance and normalised
        motion cost (placeholders: the paper fixes them from validation trials).
    """

    n_trees: int = 300
    max_depth: int = 18
    min_samples_leaf: int = 4
    max_features: str | int | float = "sqrt"
    hard_negative_weight: float = 3.0
    balanced_bootstrap: bool = True
    samples_per_class: int | None = None
    class_weight: str | tuple[float, float] | None = "balanced"
    criterion: str = "gini"
    laplace: bool = True
    oob_weights: bool = True
    oob_max_per_class: int | None = 20000
    calibrate: bool = True
    tau_p: float = 0.72
    tau_c_m: float = 0.008
    tau_r: float = 0.0
    eta_p: float = 0.6
    eta_c: float = 0.25
    eta_m: float = 0.15

    def __post_init__(self):
        check_tree_params(self.n_trees, self.max_depth, self.min_samples_leaf, self.max_features)
        if not self.hard_negative_weight >= 1.0:
            raise ValueError("hard_negative_weight must be >= 1")
        if self.samples_per_class is not None and self.samples_per_class < 1:
            raise ValueError("samples_per_class must be >= 1 or None")
        cw = self.class_weight
        if isinstance(cw, list):
            object.__setattr__(self, "class_weight", tuple(cw))
            cw = self.class_weight
        if not (cw is None or cw == "balanced"
                or (isinstance(cw, tuple) and len(cw) == 2 and all(w > 0 for w in cw))):
            raise ValueError(f"class_weight {cw!r}: use 'balanced', None or (w0, w1) > 0")
        if self.criterion not in ("gini", "entropy", "log_loss"):
            raise ValueError(f"criterion {self.criterion!r}")
        if self.oob_max_per_class is not None and self.oob_max_per_class < 1:
            raise ValueError("oob_max_per_class must be >= 1 or None")
        if not 0.0 <= self.tau_p <= 1.0:
            raise ValueError("tau_p must lie in [0, 1]")

    def to_json(self) -> dict:
        d = asdict(self)
        if isinstance(d["class_weight"], tuple):
            d["class_weight"] = list(d["class_weight"])
        return d

    @classmethod
    def from_json(cls, d: dict) -> ForestParams:
        return cls(**d)


@dataclass(frozen=True, eq=False)
class TreeArrays:
    """One fitted tree in scikit-learn's node order (node 0 is the root).

    Attributes
    ----------
    feature : int32 (n_nodes,)
        Split feature, -1 at leaves.
    threshold : float64 (n_nodes,)
        Split threshold (left iff ``float32(x) <= threshold``), 0 at leaves.
    left, right : int32 (n_nodes,)
        Child node ids, -1 at leaves.
    leaf_prob : float64 (n_nodes,)
        Smoothed leaf probability ``f_t`` at leaves, NaN at internal nodes.
    n_boot, n_boot_pos : int64 (n_nodes,)
        Bootstrap draws (with multiplicity) and positive draws reaching each leaf (0 at
        internal nodes).
    weight : float
        Unnormalised tree weight ``w_t``.
    oob_brier : float
        Class-balanced OOB Brier score (NaN without OOB rows).
    n_oob : int
        OOB rows scored.
    depth : int
        Depth of the deepest leaf.
    seed : int
        The tree's seed.
    """

    feature: np.ndarray
    threshold: np.ndarray
    left: np.ndarray
    right: np.ndarray
    leaf_prob: np.ndarray
    n_boot: np.ndarray
    n_boot_pos: np.ndarray
    weight: float
    oob_brier: float
    n_oob: int
    depth: int
    seed: int

    @property
    def n_nodes(self) -> int:
        return int(self.feature.shape[0])


@dataclass(frozen=True, eq=False)
class Calibration:
    """Monotone map ``p_RF → p_cal``: piecewise linear through the isotonic breakpoints.

    Attributes
    ----------
    x_thresholds, y_thresholds : float64 (K,)
        Breakpoints of the map (:func:`fit_calibration`: the isotonic blocks' centroids, plus
        0 and 1, strictly increasing); outside ``[x_0, x_{K-1}]`` the ends are held. The
        identity is ``([0, 1], [0, 1])``.
    """

    x_thresholds: np.ndarray
    y_thresholds: np.ndarray

    @classmethod
    def identity(cls) -> Calibration:
        return cls(np.array([0.0, 1.0]), np.array([0.0, 1.0]))

    def __post_init__(self):
        x, y = self.x_thresholds, self.y_thresholds
        if x.ndim != 1 or x.shape != y.shape or x.size < 1:
            raise ValueError("calibration: x/y thresholds must be equal-length 1-D arrays")
        if np.any(np.diff(x) < 0) or np.any(np.diff(y) < 0):
            raise ValueError("calibration: thresholds must be non-decreasing")


@dataclass(frozen=True, eq=False)
class Forest:
    """A fitted forest: flat arrays, calibration map and the params it was fitted with.

    ``estimators`` (the scikit-learn trees) and ``trees`` (their :class:`TreeArrays`) are kept
    only when asked for, for the reference path; they are never saved.
    """

    arrays: ForestArrays
    params: ForestParams
    calibration: Calibration = field(default_factory=Calibration.identity)
    estimators: tuple | None = field(default=None, repr=False)
    trees: tuple | None = field(default=None, repr=False)

    def predict_raw(self, X) -> np.ndarray:
        return predict_proba_fast(self.arrays, X)

    def predict_proba(self, X) -> np.ndarray:
        return predict_calibrated(self, X)


class ArtifactChecksumError(ValueError):
    """A forest artifact file does not match the checksum recorded in ``forest.json``."""


# --- input checks -------------------------------------------------------------------------


def _as_x32(X, n_features: int | None = None, *, what: str = "X") -> np.ndarray:
    X = np.asarray(X)
    if X.ndim != 2:
        raise BadInput(f"{what} must be 2-D (rows, features), got shape {X.shape}")
    if n_features is not None and X.shape[1] != n_features:
        raise BadInput(f"{what} has {X.shape[1]} features, the forest expects {n_features}")
    x32 = np.ascontiguousarray(X, dtype=np.float32)
    if not np.isfinite(x32).all():
        raise BadInput(f"{what} holds NaN or infinite values (or values beyond float32)")
    return x32


def _check_xy(X, y, hard):
    x32 = _as_x32(X)
    y = np.asarray(y)
    if y.shape != (x32.shape[0],):
        raise BadInput(f"y has shape {y.shape}, expected ({x32.shape[0]},)")
    if not np.isin(y, (0, 1)).all():
        raise BadInput("y must hold 0/1 labels")
    y = y.astype(np.int8)
    if hard is None:
        h = np.zeros(y.shape, dtype=np.float64)
    else:
        h = np.asarray(hard, dtype=np.float64)
        if h.shape != y.shape:
            raise BadInput(f"hard has shape {h.shape}, expected {y.shape}")
        if not (np.isfinite(h).all() and h.min(initial=0.0) >= 0.0 and h.max(initial=0.0) <= 1.0):
            raise BadInput("hard must be a bool array or scores in [0, 1]")
    if not (y == 1).any() or not (y == 0).any():
        raise BadInput("training labels hold a single class; the forest needs both")
    return x32, y, h


# --- fitting ------------------------------------------------------------------------------


def draw_bootstrap(y, hard, *, params: ForestParams, rng: np.random.Generator) -> np.ndarray:
    """Draw one tree's bootstrap sample (see the module docstring, step 1).

    Parameters
    ----------
    y : int (N,)
        0/1 labels.
    hard : float or bool (N,) or None
        Hardness ``h ∈ [0, 1]`` of each row (used for negatives only).
    params : ForestParams
    rng : numpy.random.Generator

    Returns
    -------
    int64 (N,)
        How many times each row was drawn.
    """
    y = np.asarray(y)
    n = y.shape[0]
    if not params.balanced_bootstrap:
        return np.bincount(rng.integers(0, n, size=n), minlength=n).astype(np.int64)
    pos = np.flatnonzero(y == 1)
    neg = np.flatnonzero(y == 0)
    m = params.samples_per_class or min(pos.size, neg.size)
    draw_pos = pos[rng.integers(0, pos.size, size=m)]
    h = np.zeros(n) if hard is None else np.asarray(hard, dtype=np.float64)
    wneg = 1.0 + (params.hard_negative_weight - 1.0) * h[neg]
    draw_neg = rng.choice(neg, size=m, replace=True, p=wneg / wneg.sum())
    return np.bincount(np.concatenate([draw_pos, draw_neg]), minlength=n).astype(np.int64)


def _apply_chunked(est, x32, rows, chunk=65536):
    out = np.empty(rows.size, dtype=np.intp)
    for s in range(0, rows.size, chunk):
        out[s:s + chunk] = est.apply(x32[rows[s:s + chunk]], check_input=False)
    return out


def fit_tree_on_sample(X, y, counts, *, params: ForestParams, seed: int,
                       rng: np.random.Generator | None = None):
    """Fit one tree on a given bootstrap sample; steps 2–4 of the module docstring.

    Parameters
    ----------
    X : float32 (N, F)
        Features. Float32 C-contiguous input is used as is (no copy, and not re-checked for
        NaN: :func:`fit_forest` / :func:`fit_tree` check once); anything else is cast/checked.
    y : int (N,)
        0/1 labels.
    counts : int (N,)
        Bootstrap multiplicity of each row (0: out of bag).
    params : ForestParams
    seed : int
        The scikit-learn ``random_state`` (0 ≤ seed < 2**32).
    rng : numpy.random.Generator, optional
        Source of the OOB subsample when a class has more than ``oob_max_per_class`` OOB rows.

    Returns
    -------
    (sklearn.tree.DecisionTreeClassifier, TreeArrays)
    """
    from sklearn.tree import DecisionTreeClassifier

    if isinstance(X, np.ndarray) and X.dtype == np.float32 and X.flags.c_contiguous:
        x32 = X          # fit_forest checked it once; no copy or finiteness pass per tree
    else:
        x32 = _as_x32(X)
    y = np.asarray(y).astype(np.int8, copy=False)
    counts = np.asarray(counts, dtype=np.int64)
    n_draw = np.bincount(y, weights=counts, minlength=2)
    if n_draw.min() == 0:
        raise BadInput("a bootstrap sample holds a single class")
    cw = params.class_weight
    if cw == "balanced":
        cwv = n_draw.sum() / (2.0 * n_draw)
    elif cw is None:
        cwv = np.ones(2)
    else:
        cwv = np.asarray(cw, dtype=np.float64)
    est = DecisionTreeClassifier(criterion=params.criterion, max_depth=params.max_depth,
                                 min_samples_leaf=params.min_samples_leaf,
                                 max_features=params.max_features, random_state=int(seed))
    est.fit(x32, y, sample_weight=counts * cwv[y], check_input=False)
    tr = est.tree_
    nn = tr.node_count
    is_leaf = tr.children_left == -1
    inbag = np.flatnonzero(counts > 0)
    leaf_in = _apply_chunked(est, x32, inbag)
    n_boot = np.bincount(leaf_in, weights=counts[inbag], minlength=nn).astype(np.int64)
    n_boot_pos = np.bincount(leaf_in, weights=counts[inbag] * y[inbag], minlength=nn)
    n_boot_pos = n_boot_pos.astype(np.int64)
    with np.errstate(invalid="ignore", divide="ignore"):
        if params.laplace:
            p = (n_boot_pos + 1.0) / (n_boot + 2.0)
        else:
            p = n_boot_pos / n_boot.astype(np.float64)
    leaf_prob = np.where(is_leaf, p, np.nan)

    # OOB weight: class-balanced Brier on (a capped subsample of) the out-of-bag rows.
    oob = counts == 0
    briers, n_oob = [], 0
    for c in (1, 0):
        rows = np.flatnonzero(oob & (y == c))
        cap = params.oob_max_per_class
        if cap is not None and rows.size > cap:
            r = rng if rng is not None else seeding.rng(int(seed))
            rows = np.sort(r.choice(rows, size=cap, replace=False))
        if rows.size:
            f = leaf_prob[_apply_chunked(est, x32, rows)]
            briers.append(float(np.mean((c - f) ** 2)))
            n_oob += rows.size
    brier = float(np.mean(briers)) if briers else float("nan")
    weight = 1.0 if (not params.oob_weights or not briers) else 1.0 - brier

    feature = np.where(is_leaf, -1, tr.feature).astype(np.int32)
    threshold = np.where(is_leaf, 0.0, tr.threshold).astype(np.float64)
    ta = TreeArrays(feature=feature, threshold=threshold,
                    left=tr.children_left.astype(np.int32), right=tr.children_right.astype(np.int32),
                    leaf_prob=leaf_prob, n_boot=np.where(is_leaf, n_boot, 0),
                    n_boot_pos=np.where(is_leaf, n_boot_pos, 0), weight=float(weight),
                    oob_brier=brier, n_oob=int(n_oob), depth=int(tr.max_depth), seed=int(seed))
    return est, ta


def _fit_tree(x32, y, h, params, seed):
    rng = seeding.rng(int(seed))
    counts = draw_bootstrap(y, h, params=params, rng=rng)
    sk_seed = int(rng.integers(0, 2**32 - 1))
    return fit_tree_on_sample(x32, y, counts, params=params, seed=sk_seed, rng=rng)


def fit_tree(X, y, hard, *, params: ForestParams, seed: int) -> TreeArrays:
    """Fit one tree of the forest from its own seed (a unit of work a runner can fan out).

    The tree's generator is ``np.random.default_rng(seed)``: it draws the balanced bootstrap
    (:func:`draw_bootstrap`), then the scikit-learn ``random_state``, then any OOB subsample.

    Parameters
    ----------
    X : (N, F) array, cast to float32 (pass float32 C-contiguous to avoid a copy)
    y : int (N,)
        0/1 labels.
    hard : (N,) bool / float in [0, 1], or None
        Hardness of each row (negatives near valid grasps).
    params : ForestParams
    seed : int
        The tree's seed (any non-negative int).

    Returns
    -------
    TreeArrays
    """
    x32, y, h = _check_xy(X, y, hard)
    return _fit_tree(x32, y, h, params, seed)[1]


def fit_forest(X, y, hard=None, *, params: ForestParams, rng: np.random.Generator,
               n_jobs: int = 1, keep_estimators: bool = False) -> Forest:
    """Fit the balanced forest (uncalibrated; see :func:`calibrate_forest`).

    Parameters
    ----------
    X : (N, F) array
        Training features (cast to float32 once).
    y : int (N,)
        0/1 labels (1: feasible grasp).
    hard : (N,) bool / float in [0, 1], or None
        Hardness of each row; only negatives use it.
    params : ForestParams
    rng : numpy.random.Generator
        Source of the per-tree seeds (``params.n_trees`` draws of ``integers(0, 2**63)``).
    n_jobs : int
        Threads fitting trees (scikit-learn releases the GIL); the result does not depend on it.
    keep_estimators : bool
        Keep the scikit-learn trees on the result (for :func:`predict_proba_reference`).

    Returns
    -------
    Forest
    """
    x32, y, h = _check_xy(X, y, hard)
    seeds = rng.integers(0, 2**63, size=params.n_trees, dtype=np.int64)
    if n_jobs == 1:
        fitted = [_fit_tree(x32, y, h, params, s) for s in seeds]
    else:
        from joblib import Parallel, delayed

        fitted = Parallel(n_jobs=n_jobs, prefer="threads")(
            delayed(_fit_tree)(x32, y, h, params, s) for s in seeds)
    forest = forest_from_trees([t for _, t in fitted], n_features=x32.shape[1], params=params)
    if keep_estimators:
        forest = replace(forest, estimators=tuple(e for e, _ in fitted),
                         trees=tuple(t for _, t in fitted))
    return forest


def export_arrays(trees, *, n_features: int) -> ForestArrays:
    """Concatenate trees into :class:`ForestArrays` (weights normalised and baked into leaves).

    Parameters
    ----------
    trees : sequence of TreeArrays
    n_features : int

    Returns
    -------
    ForestArrays
    """
    trees = list(trees)
    if not trees:
        raise ValueError("a forest needs at least one tree")
    w = np.array([t.weight for t in trees], dtype=np.float64)
    if not (np.isfinite(w).all() and (w >= 0).all() and w.sum() > 0):
        raise ValueError("tree weights must be finite, non-negative and not all 0")
    wn = w / w.sum()
    sizes = np.array([t.n_nodes for t in trees], dtype=np.int64)
    offs = np.concatenate([[0], np.cumsum(sizes)[:-1]])
    feat, thr, left, right, val = [], [], [], [], []
    for t, off, wt in zip(trees, offs, wn):
        leaf = t.left < 0
        ids = np.arange(t.n_nodes) + off
        feat.append(np.where(leaf, 0, t.feature))
        thr.append(np.where(leaf, 0.0, t.threshold))
        left.append(np.where(leaf, ids, t.left + off))
        right.append(np.where(leaf, ids, t.right + off))
        val.append(np.where(leaf, wt * t.leaf_prob, 0.0))
    return ForestArrays(
        feature=np.concatenate(feat).astype(np.int32),
        threshold=np.concatenate(thr).astype(np.float64),
        left=np.concatenate(left).astype(np.int32), right=np.concatenate(right).astype(np.int32),
        value=np.concatenate(val).astype(np.float64), roots=offs.astype(np.int32),
        tree_weight=wn, oob_brier=np.array([t.oob_brier for t in trees], dtype=np.float64),
        n_oob=np.array([t.n_oob for t in trees], dtype=np.int64), n_features=int(n_features),
        max_depth=int(max(t.depth for t in trees)))


def forest_from_trees(trees, *, n_features: int, params: ForestParams) -> Forest:
    """Assemble a :class:`Forest` (identity calibration) from independently fitted trees."""
    return Forest(arrays=export_arrays(trees, n_features=n_features), params=params)


# --- prediction ---------------------------------------------------------------------------


def predict_proba_fast(arrays: ForestArrays, X) -> np.ndarray:
    """Raw forest probability ``p_RF`` of many rows, all trees traversed at once.

    Level-synchronous: the node of every (row, tree) pair is an ``(n_chunk, T)`` index array
    advanced ``max_depth`` times (leaves point to themselves); rows are processed in chunks of
    about 65k pairs so the state stays in cache.

    Parameters
    ----------
    arrays : ForestArrays
    X : (N, F) array
        Cast to float32 (like scikit-learn); must be finite.

    Returns
    -------
    float64 (N,)
    """
    return traverse_batch(arrays, _as_x32(X, arrays.n_features))


def predict_one_fast(arrays: ForestArrays, x) -> float:
    """Raw forest probability of one row, for single-candidate latency.

    Cuts every tree into complete 3-level blocks (built once per ``arrays`` and cached, about
    0.1 s for 300 deep trees): each step gathers the 7 tests of the current block of all trees,
    packs them into a byte and looks the exit up in one table, so a depth-18 forest takes 6
    numpy steps instead of 18.

    Parameters
    ----------
    arrays : ForestArrays
    x : (F,) array

    Returns
    -------
    float
    """
    x = np.asarray(x)
    if x.shape != (arrays.n_features,):
        raise BadInput(f"x has shape {x.shape}, the forest expects ({arrays.n_features},)")
    x32 = x.astype(np.float32)
    if not np.isfinite(x32).all():
        raise BadInput("x holds NaN or infinite values (or values beyond float32)")
    return traverse_one(arrays, x32)


def predict_proba_reference(forest: Forest, X) -> np.ndarray:
    """The slow reference: ``p_RF = Σ w_t f_t / Σ w_t`` tree by tree with scikit-learn.

    Each tree's leaf comes from scikit-learn's ``tree_.apply``, its value from the tree's own
    :class:`TreeArrays` (``leaf_prob``) and its unnormalised ``weight``; the flat arrays are
    not used. Needs a forest fitted with ``keep_estimators=True``. (N, F) → float64 (N,).
    """
    if forest.estimators is None or forest.trees is None:
        raise ValueError("the reference path needs fit_forest(..., keep_estimators=True)")
    x32 = _as_x32(X, forest.arrays.n_features)
    num = np.zeros(x32.shape[0])
    den = 0.0
    for est, tree in zip(forest.estimators, forest.trees):
        num += tree.weight * tree.leaf_prob[est.tree_.apply(x32)]
        den += tree.weight
    return num / den


# --- calibration, acceptance, command score ------------------------------------------------


def fit_calibration(p_val, y_val, *, tie_break: float = CALIBRATION_TIE_BREAK) -> Calibration:
    """Rank-preserving isotonic map from validation forest scores to outcomes.

    1. Isotonic regression (PAV) of ``y_val`` on ``p_val`` gives blocks of equal fitted value
       (plateaus). Applied as a step function, a plateau ties every score inside it, and the
       test ranking inside it is lost: the calibrated AUC falls below the raw one (on the
       default run 0.882 → 0.877, within folds 0.891 → 0.867).
    2. So the map is the linear interpolation between the blocks' *centroids* (mean validation
       score of a block, its fitted value), which is strictly increasing between the first and
       the last centroid (PAV block values strictly increase), held outside them.
    3. A tie-break ``p_cal = (1 − ε)·m(p) + ε·p`` (``ε = tie_break``, 1e-6) makes it strictly
       increasing on all of [0, 1], so it never ties two distinct raw scores and the
       calibrated ranking equals the raw one exactly (AUC unchanged within a fold).

    The result is still piecewise linear: its breakpoints are the centroids plus the ends 0 and
    1, with ``y = (1 − ε)·m(x) + ε·x``; :func:`apply_calibration` interpolates them (clipped
    outside [0, 1], where no forest score lies).

    Parameters
    ----------
    p_val : float (N,)
        Raw forest probabilities on validation rows (never the training rows).
    y_val : int (N,)
        Their 0/1 labels.
    tie_break : float
        ``ε`` in [0, 1); 0 keeps the centroid map's flat ends.

    Returns
    -------
    Calibration
        Strictly increasing breakpoints (``tie_break > 0``).
    """
    from sklearn.isotonic import IsotonicRegression

    p_val = np.asarray(p_val, dtype=np.float64)
    y_val = np.asarray(y_val, dtype=np.float64)
    if p_val.ndim != 1 or p_val.shape != y_val.shape or p_val.size < 2:
        raise BadInput("calibration needs at least two validation scores with labels")
    if not 0.0 <= tie_break < 1.0:
        raise ValueError("tie_break must lie in [0, 1)")
    iso = IsotonicRegression(y_min=0.0, y_max=1.0, increasing=True, out_of_bounds="clip")
    fitted = iso.fit(p_val, y_val).predict(p_val)
    order = np.argsort(p_val, kind="stable")
    ps, fs = p_val[order], fitted[order]
    # PAV blocks: runs of equal fitted value in score order (equal scores share a block)
    starts = np.flatnonzero(np.r_[True, fs[1:] != fs[:-1]])
    xs = np.add.reduceat(ps, starts) / np.diff(np.r_[starts, ps.size])
    ys = fs[starts]
    if xs[0] > 0.0:
        xs, ys = np.r_[0.0, xs], np.r_[ys[0], ys]
    if xs[-1] < 1.0:
        xs, ys = np.r_[xs, 1.0], np.r_[ys, ys[-1]]
    ys = np.clip((1.0 - tie_break) * ys + tie_break * xs, 0.0, 1.0)
    return Calibration(xs, ys)


def apply_calibration(cal: Calibration, p) -> np.ndarray:
    """``p_cal``: linear interpolation between the breakpoints, ends held. (N,) → (N,)."""
    return np.interp(np.asarray(p, dtype=np.float64), cal.x_thresholds, cal.y_thresholds)


def calibrate_forest(forest: Forest, X_val, y_val) -> Forest:
    """Fit the isotonic map on validation rows; identity when ``params.calibrate`` is False."""
    if not forest.params.calibrate:
        return replace(forest, calibration=Calibration.identity())
    p = predict_proba_fast(forest.arrays, X_val)
    return replace(forest, calibration=fit_calibration(p, y_val))


def predict_calibrated(forest: Forest, X) -> np.ndarray:
    """Calibrated probability ``p_cal`` (N,) of rows ``X`` (N, F)."""
    return apply_calibration(forest.calibration, predict_proba_fast(forest.arrays, X))


def acceptance(p_cal, clearance_m, reach, *, params: ForestParams) -> np.ndarray:
    """``A = 1[p_cal ≥ τ_p] · 1[clearance ≥ τ_c] · 1[reach ≥ τ_r]`` (papers/000 Eq. 12).

    Parameters
    ----------
    p_cal : float (N,)
    clearance_m : float (N,)
        Approach clearance in metres.
    reach : float (N,)
        Reachability margin (unit of ``params.tau_r``).
    params : ForestParams

    Returns
    -------
    bool (N,)
        NaN inputs are never accepted.
    """
    p_cal, c, r = (np.asarray(a, dtype=np.float64) for a in (p_cal, clearance_m, reach))
    return (p_cal >= params.tau_p) & (c >= params.tau_c_m) & (r >= params.tau_r)


def command_score(p_cal, c_norm, m_norm, *, params: ForestParams) -> np.ndarray:
    """``Q = η_p p_cal + η_c c_norm − η_m m_norm`` (papers/000 Eq. 13), float64 (N,).

    ``c_norm`` (clearance) and ``m_norm`` (motion cost) are normalised by the caller (e.g. to
    [0, 1] with caps fixed on validation data).
    """
    p_cal, c, m = (np.asarray(a, dtype=np.float64) for a in (p_cal, c_norm, m_norm))
    return params.eta_p * p_cal + params.eta_c * c - params.eta_m * m


# --- artifacts ----------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class ForestArtifact:
    """What :func:`forest_from_files` returns: the predictor and the metadata saved with it."""

    forest: Forest
    feature_names: tuple[str, ...]
    selected_indices: np.ndarray
    seed: int
    metadata: dict


def forest_files(forest: Forest, *, feature_names, selected_indices, seed: int,
                 params: ForestParams | None = None) -> dict[str, bytes]:
    """The files of a forest artifact: ``forest.npz``, ``calibration.npz`` and ``forest.json``.

    The npz files hold plain numeric arrays (fixed zip dates, so the same forest gives the
    same bytes); ``forest.json`` records the schema version, feature names, selected indices,
    thresholds, params, seed and the sha256 of each npz. The engine writes them (atomically,
    the JSON last); :func:`forest_from_files` reads them back.

    Parameters
    ----------
    forest : Forest
    feature_names : sequence of str (F,)
        Names of the forest's input columns, in order.
    selected_indices : int (F,)
        Indices of those columns in the full descriptor vector.
    seed : int
        The seed the forest was fitted from (recorded, not used).
    params : ForestParams, optional
        Must equal ``forest.params`` when given.

    Returns
    -------
    dict
        File name -> bytes, in write order (the JSON last).
    """
    if params is not None and params != forest.params:
        raise ValueError("params differ from the params the forest was fitted with")
    params = forest.params
    a = forest.arrays
    names = tuple(str(n) for n in feature_names)
    sel = np.asarray(selected_indices, dtype=np.int64).reshape(-1)
    if len(names) != a.n_features or sel.size != a.n_features:
        raise ValueError(f"feature_names and selected_indices must have {a.n_features} entries")
    cal = forest.calibration
    files = {_FOREST_NPZ: npz_bytes(a.saved()),
             _CAL_NPZ: npz_bytes({"x_thresholds": cal.x_thresholds, "y_thresholds": cal.y_thresholds})}
    meta = {
        "schema_version": SCHEMA_VERSION,
        "feature_names": list(names),
        "selected_indices": [int(i) for i in sel],
        "thresholds": {"tau_p": params.tau_p, "tau_c_m": params.tau_c_m, "tau_r": params.tau_r},
        "command_weights": {"eta_p": params.eta_p, "eta_c": params.eta_c, "eta_m": params.eta_m},
        "params": params.to_json(),
        "seed": int(seed),
        "n_trees": a.n_trees, "n_nodes": a.n_nodes, "n_features": a.n_features,
        "max_depth": a.max_depth,
        "files": {n: sha256_hex(b) for n, b in files.items()},
    }
    files[_META_JSON] = (json.dumps(meta, indent=2, sort_keys=True) + "\n").encode()
    return files


_FOREST_KEYS = {"feature": np.int32, "threshold": np.float64, "left": np.int32,
                "right": np.int32, "value": np.float64, "roots": np.int32,
                "tree_weight": np.float64, "oob_brier": np.float64, "n_oob": np.int64}


def forest_from_files(files: Mapping[str, bytes], where: str = "forest artifact") -> ForestArtifact:
    """Decode what :func:`forest_files` made, verifying schema and checksums (no pickle).

    ``where`` names the artifact in error messages (its store path).

    Raises
    ------
    ArtifactChecksumError
        When an npz file's sha256 differs from the one in ``forest.json``.
    ValueError
        When a file is missing, the schema version is unknown or the arrays are malformed.
    """
    missing = [n for n in (_META_JSON, _FOREST_NPZ, _CAL_NPZ) if n not in files]
    if missing:
        raise ValueError(f"{where}: missing {', '.join(missing)}")
    meta = json.loads(files[_META_JSON])
    if meta.get("schema_version") != SCHEMA_VERSION:
        raise ValueError(f"{where}/{_META_JSON}: schema {meta.get('schema_version')!r}, "
                         f"this code reads {SCHEMA_VERSION!r}")
    for name in (_FOREST_NPZ, _CAL_NPZ):
        got, want = sha256_hex(files[name]), meta["files"][name]
        if got != want:
            raise ArtifactChecksumError(f"{where}/{name}: sha256 {got} does not match {want} recorded "
                                        f"in {_META_JSON}; the file is corrupted or was replaced")
    raw = read_npz(files[_FOREST_NPZ])
    kw = {}
    for k, dt in _FOREST_KEYS.items():
        if k not in raw or raw[k].dtype != dt or raw[k].ndim != 1:
            raise ValueError(f"{where}/{_FOREST_NPZ}: array {k!r} missing or not 1-D {np.dtype(dt)}")
        kw[k] = raw[k]
    arrays = ForestArrays(n_features=int(raw["n_features"]), max_depth=int(raw["max_depth"]), **kw)
    c = read_npz(files[_CAL_NPZ])
    cal = Calibration(c["x_thresholds"].astype(np.float64), c["y_thresholds"].astype(np.float64))
    params = ForestParams.from_json(meta["params"])
    return ForestArtifact(forest=Forest(arrays=arrays, params=params, calibration=cal),
                          feature_names=tuple(meta["feature_names"]),
                          selected_indices=np.asarray(meta["selected_indices"], dtype=np.int64),
                          seed=int(meta["seed"]), metadata=meta)
