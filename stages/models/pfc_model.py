"""Regression of the probability of force closure from patch-pair features (METHODS A5).

Features (:func:`pfc_features`), in this order, ``F = 3·6 + 1 + 2·D + 3`` columns (``D`` = disc
pixels of the schema, 177 → F = 373):

====================  =====  ===========================================================
names                 count  meaning (units)
====================  =====  ===========================================================
``c1_x … c2_z``       6      contact points, m, object frame
``n1_x … n2_z``       6      outward unit normals at the contacts
``friction``          1      μ the grasp was sampled with
``axis_x … axis_z``   3      unit closing axis v (c1 → c2)
``d1_000 … d1_176``   D      inscribed-disc depths at contact 1, m (row-major disc pixels)
``d2_000 … d2_176``   D      the same at contact 2
``antipodality``      1      max angle between the axis and the contact normal lines, rad
``width``             1      ``|c2 − c1|``, m
``com_distance``      1      distance of the grasp centre to the centre of mass, m
====================  =====  ===========================================================

Misses. ``patch_pairs`` already stores a disc pixel whose ray missed as the patch sentinel
(:attr:`PatchParams.sentinel_m`, 0.05 m: "the surface is at least a full patch width away"),
so a miss is a finite value the trees can split on and the features keep it unchanged. Any disc
value that is still not finite (NaN, ±inf, or a null list) is mapped to the same sentinel, so
misses have a single encoding. Geometry columns are NOT filled: a user grasp without a contact
has NaN ``c*``, ``n*``, ``antipodality``; such rows must be imputed (e.g.
:func:`graspforge.stages.models.baselines.impute_median`, training medians) or dropped before fitting,
as the forest refuses non-finite input.

Forest (:class:`RegressionForestParams`): Breiman's regression forest. Each tree
(:func:`fit_regression_tree`, one independent unit of work per seed) draws an ordinary bootstrap
of ``N`` rows with ``np.random.default_rng(seed)`` (a count per row), then a scikit-learn
``random_state`` from the same generator, and fits a ``DecisionTreeRegressor`` (squared error,
``max_features`` features tried per node) with the counts as ``sample_weight`` (zero-count rows
are ignored by scikit-learn, so ``min_samples_leaf`` counts distinct in-bag rows, as in
``RandomForestRegressor``). A leaf's value is the count-weighted mean of the in-bag targets
reaching it, recomputed in float64 and stored in :attr:`TreeArrays.leaf_prob`; every tree has
weight 1, so :func:`graspforge.stages.models.balanced_forest.predict_proba_fast` /
:func:`~graspforge.stages.models.balanced_forest.predict_one_fast` on :func:`regression_forest` give the plain
mean of the trees. :attr:`TreeArrays.oob_brier` holds the tree's out-of-bag mean squared error
(the Brier score of a [0, 1] target), ``n_boot_pos`` is unused (0).

Baselines of papers/003: the training median (:func:`median_baseline`) and a least-squares line
on the antipodality angle (:func:`fit_antipodality_line`, :func:`predict_line`, clipped to
[0, 1]).
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
import pyarrow as pa
from graspforge import seeds as seeding
from graspforge.schemas import PATCH_PAIRS

from graspforge.stages.models.forest_arrays import ForestArrays
from graspforge.stages.common.errors import BadInput
from graspforge.stages.models.balanced_forest import TreeArrays, check_tree_params, export_arrays
from graspforge.stages.mesh.patches import PatchParams

__all__ = [
    "DISC_SENTINEL_M",
    "RegressionForestParams",
    "feature_names",
    "fit_antipodality_line",
    "fit_regression_forest",
    "fit_regression_tree",
    "fit_regression_tree_sklearn",
    "median_baseline",
    "pfc_features",
    "predict_line",
    "predict_reference",
    "regression_forest",
]

#: Value of a disc pixel whose ray missed, m (the patch stage's sentinel; see module docstring).
DISC_SENTINEL_M = float(PatchParams().sentinel_m)

_VEC_COLS = ("c1", "c2", "n1", "n2")
_N_DISC = PATCH_PAIRS.schema.field("d1").type.list_size


def feature_names(n_disc: int = _N_DISC) -> tuple[str, ...]:
    """Column names of :func:`pfc_features` for discs of ``n_disc`` pixels."""
    xyz = ("x", "y", "z")
    names = [f"{c}_{a}" for c in _VEC_COLS for a in xyz]
    names.append("friction")
    names += [f"axis_{a}" for a in xyz]
    for d in ("d1", "d2"):
        names += [f"{d}_{i:03d}" for i in range(n_disc)]
    names += ["antipodality", "width", "com_distance"]
    return tuple(names)


def _column(table: pa.Table, name: str) -> pa.Array:
    if name not in table.column_names:
        raise BadInput(f"patch_pairs table has no column {name!r}")
    return table.column(name).combine_chunks()


def _fixed_list(table: pa.Table, name: str, size: int | None) -> np.ndarray:
    """A fixed-size list column as float64 ``(rows, size)``; null rows become NaN."""
    col = _column(table, name)
    if not pa.types.is_fixed_size_list(col.type):
        raise BadInput(f"column {name!r} must be a fixed-size list, not {col.type}")
    k = col.type.list_size
    if size is not None and k != size:
        raise BadInput(f"column {name!r} holds {k} values per row, expected {size}")
    n = len(col)
    # .values ignores the array's offset: slice the flat child explicitly (zero-copy).
    vals = col.values.slice(col.offset * k, n * k)
    out = np.asarray(vals.to_numpy(zero_copy_only=False), dtype=np.float64).reshape(n, k)
    if col.null_count:
        out = out.copy()
        out[np.asarray(col.is_null().to_numpy(zero_copy_only=False), dtype=bool)] = np.nan
    return out


def _scalar(table: pa.Table, name: str) -> np.ndarray:
    col = _column(table, name)
    if not (pa.types.is_floating(col.type) or pa.types.is_integer(col.type)):
        raise BadInput(f"column {name!r} must be numeric, not {col.type}")
    if col.null_count:
        col = col.cast(pa.float64()).fill_null(np.nan)
    return np.asarray(col.to_numpy(zero_copy_only=False), dtype=np.float64)


def pfc_features(table: pa.Table) -> tuple[np.ndarray, tuple[str, ...]]:
    """Feature matrix of a ``patch_pairs`` table (METHODS A4), vectorised.

    Parameters
    ----------
    table : pyarrow.Table
        Rows of :data:`graspforge.schemas.PATCH_PAIRS` (extra columns are ignored).

    Returns
    -------
    X : float32 (N, F)
        Columns as in the module docstring (F = 373 for the schema's 177-pixel discs). Disc
        misses hold :data:`DISC_SENTINEL_M`; geometry columns may hold NaN (user grasps without
        a contact), see the module docstring.
    names : tuple of str (F,)
        ``"c1_x"``, …, ``"friction"``, ``"axis_x"``, …, ``"d1_000"``, …, ``"com_distance"``.
    """
    n = table.num_rows
    parts = [_fixed_list(table, c, 3) for c in _VEC_COLS]
    parts.append(_scalar(table, "friction")[:, None])
    parts.append(_fixed_list(table, "axis", 3))
    discs = [_fixed_list(table, d, None) for d in ("d1", "d2")]
    if discs[0].shape[1] != discs[1].shape[1]:
        raise BadInput("d1 and d2 hold discs of different sizes")
    parts += [np.where(np.isfinite(d), d, DISC_SENTINEL_M) for d in discs]
    parts += [_scalar(table, c)[:, None] for c in ("antipodality", "width", "com_distance")]
    X = np.empty((n, sum(p.shape[1] for p in parts)), dtype=np.float32)
    j = 0
    for p in parts:
        X[:, j:j + p.shape[1]] = p
        j += p.shape[1]
    return X, feature_names(discs[0].shape[1])


# --- forest -------------------------------------------------------------------------------


@dataclass(frozen=True)
class RegressionForestParams:
    """Parameters of the PFC regression forest (METHODS A5).

    Attributes
    ----------
    n_trees : int
        Trees in the forest.
    max_depth : int
        Deepest split level.
    min_samples_leaf : int
        Fewest distinct in-bag rows in a leaf.
    max_features : str, int or float
        Features tried per node: a fraction in (0, 1] of F (default 1/3, Breiman's regression
        rule ``F/3``), a count, ``"sqrt"`` or ``"log2"``.
    bootstrap : bool
        Ordinary bootstrap of N rows per tree (else every row once, count 1).
    """

    n_trees: int = 100
    max_depth: int = 18
    min_samples_leaf: int = 4
    max_features: str | int | float = 1.0 / 3.0
    bootstrap: bool = True

    def __post_init__(self):
        check_tree_params(self.n_trees, self.max_depth, self.min_samples_leaf, self.max_features)

    def to_json(self) -> dict:
        return asdict(self)


def _check_xy(X, y):
    X = np.asarray(X)
    if X.ndim != 2:
        raise BadInput(f"X must be 2-D (rows, features), got shape {X.shape}")
    x32 = np.ascontiguousarray(X, dtype=np.float32)
    if not np.isfinite(x32).all():
        raise BadInput("X holds NaN or infinite values (or values beyond float32); impute first")
    y = np.asarray(y, dtype=np.float64)
    if y.shape != (x32.shape[0],):
        raise BadInput(f"y has shape {y.shape}, expected ({x32.shape[0]},)")
    if not np.isfinite(y).all():
        raise BadInput("y holds NaN or infinite values")
    if x32.shape[0] == 0:
        raise BadInput("no training rows")
    return x32, y


def _fit(x32, y, params: RegressionForestParams, seed: int):
    from sklearn.tree import DecisionTreeRegressor

    n = x32.shape[0]
    rng = seeding.rng(int(seed))
    if params.bootstrap:
        counts = np.bincount(rng.integers(0, n, size=n), minlength=n).astype(np.int64)
    else:
        counts = np.ones(n, dtype=np.int64)
    sk_seed = int(rng.integers(0, 2**32 - 1))
    est = DecisionTreeRegressor(criterion="squared_error", max_depth=params.max_depth,
                                min_samples_leaf=params.min_samples_leaf,
                                max_features=params.max_features, random_state=sk_seed)
    est.fit(x32, y, sample_weight=counts.astype(np.float64), check_input=False)
    tr = est.tree_
    nn = tr.node_count
    is_leaf = tr.children_left == -1
    inbag = np.flatnonzero(counts > 0)
    leaf_in = est.apply(x32[inbag], check_input=False)
    w = counts[inbag].astype(np.float64)
    n_boot = np.bincount(leaf_in, weights=w, minlength=nn)
    s = np.bincount(leaf_in, weights=w * y[inbag], minlength=nn)
    with np.errstate(invalid="ignore", divide="ignore"):
        leaf_value = np.where(is_leaf, s / n_boot, np.nan)
    oob = np.flatnonzero(counts == 0)
    if oob.size:
        oob_mse = float(np.mean((y[oob] - leaf_value[est.apply(x32[oob], check_input=False)])
                                ** 2))
    else:
        oob_mse = float("nan")
    ta = TreeArrays(
        feature=np.where(is_leaf, -1, tr.feature).astype(np.int32),
        threshold=np.where(is_leaf, 0.0, tr.threshold).astype(np.float64),
        left=tr.children_left.astype(np.int32), right=tr.children_right.astype(np.int32),
        leaf_prob=leaf_value, n_boot=np.where(is_leaf, n_boot, 0).astype(np.int64),
        n_boot_pos=np.zeros(nn, dtype=np.int64), weight=1.0, oob_brier=oob_mse,
        n_oob=int(oob.size), depth=int(tr.max_depth), seed=int(seed))
    return est, ta


def fit_regression_tree(X, y, *, params: RegressionForestParams = RegressionForestParams(),
                        seed: int) -> TreeArrays:
    """Fit one regression tree from its own seed (a unit of work a runner can fan out).

    Parameters
    ----------
    X : (N, F) array
        Finite features, cast to float32 (pass float32 C-contiguous to avoid a copy).
    y : float (N,)
        Targets (PFC in [0, 1]).
    params : RegressionForestParams
    seed : int
        The tree's seed: ``np.random.default_rng(seed)`` draws the bootstrap, then the
        scikit-learn ``random_state``.

    Returns
    -------
    TreeArrays
        ``leaf_prob`` = count-weighted in-bag mean of ``y`` per leaf, ``n_boot`` = bootstrap
        draws per leaf, ``weight`` = 1, ``oob_brier`` = OOB mean squared error.
    """
    x32, y = _check_xy(X, y)
    return _fit(x32, y, params, seed)[1]


def fit_regression_tree_sklearn(X, y, *, params: RegressionForestParams = RegressionForestParams(),
                                seed: int):
    """:func:`fit_regression_tree` that also returns the fitted scikit-learn tree.

    For reference checks (:func:`predict_reference`); never saved. Returns
    ``(sklearn.tree.DecisionTreeRegressor, TreeArrays)``.
    """
    x32, y = _check_xy(X, y)
    return _fit(x32, y, params, seed)


def regression_forest(trees, n_features: int) -> ForestArrays:
    """Flat arrays of independently fitted regression trees (equal weights).

    ``predict_proba_fast(arrays, X)`` / ``predict_one_fast(arrays, x)`` of the result give the
    mean of the trees' leaf values.
    """
    trees = list(trees)
    if any(t.weight != 1.0 for t in trees):
        raise ValueError("regression trees carry weight 1 (the forest is their plain mean)")
    return export_arrays(trees, n_features=int(n_features))


def fit_regression_forest(X, y, *, params: RegressionForestParams = RegressionForestParams(),
                          rng: np.random.Generator, n_jobs: int = 1) -> ForestArrays:
    """Fit a whole regression forest (convenience for :func:`fit_regression_tree` per tree).

    Draws ``params.n_trees`` seeds ``rng.integers(0, 2**63)`` up front; tree ``t`` depends only
    on (X, y, params, seed_t), so the result does not depend on ``n_jobs`` (threads).

    Returns
    -------
    ForestArrays
    """
    x32, y = _check_xy(X, y)
    seeds = rng.integers(0, 2**63, size=params.n_trees, dtype=np.int64)
    if n_jobs == 1:
        trees = [_fit(x32, y, params, s)[1] for s in seeds]
    else:
        from joblib import Parallel, delayed

        trees = Parallel(n_jobs=n_jobs, prefer="threads")(
            delayed(lambda s: _fit(x32, y, params, s)[1])(s) for s in seeds)
    return regression_forest(trees, x32.shape[1])


def predict_reference(estimators, X) -> np.ndarray:
    """Slow reference: the mean over scikit-learn trees of ``tree_.value[tree_.apply(x32)]``.

    Uses scikit-learn's own leaf values (its weighted leaf means), not the flat arrays.
    (N, F) → float64 (N,).
    """
    x32 = np.ascontiguousarray(X, dtype=np.float32)
    out = np.zeros(x32.shape[0])
    for est in estimators:
        out += est.tree_.value[est.tree_.apply(x32), 0, 0]
    return out / len(estimators)


# --- baselines (papers/003) ---------------------------------------------------------------


def median_baseline(y_train) -> float:
    """The training median of PFC (the constant predictor of papers/003).

    Non-finite targets are ignored; raises :class:`BadInput` when none is left.
    """
    y = np.asarray(y_train, dtype=np.float64).reshape(-1)
    y = y[np.isfinite(y)]
    if y.size == 0:
        raise BadInput("median baseline: no finite training targets")
    return float(np.median(y))


def fit_antipodality_line(angle_train, y_train) -> tuple[float, float]:
    """Least-squares line ``y ≈ intercept + slope · angle`` on the antipodality angle (rad).

    Pairs with a non-finite angle or target are left out. With a single distinct angle the
    slope is 0 and the intercept the mean target.

    Returns
    -------
    (intercept, slope) : (float, float)
    """
    a = np.asarray(angle_train, dtype=np.float64).reshape(-1)
    y = np.asarray(y_train, dtype=np.float64).reshape(-1)
    if a.shape != y.shape:
        raise BadInput(f"angle has {a.size} values, y has {y.size}")
    ok = np.isfinite(a) & np.isfinite(y)
    a, y = a[ok], y[ok]
    if a.size == 0:
        raise BadInput("antipodality line: no finite (angle, target) pairs")
    am, ym = a.mean(), y.mean()
    sxx = float(np.sum((a - am) ** 2))
    if sxx == 0.0:
        return float(ym), 0.0
    slope = float(np.sum((a - am) * (y - ym)) / sxx)
    return float(ym - slope * am), slope


def predict_line(coef, angle) -> np.ndarray:
    """``clip(intercept + slope · angle, 0, 1)``, float64 like ``angle`` (NaN stays NaN)."""
    intercept, slope = (float(c) for c in coef)
    a = np.asarray(angle, dtype=np.float64)
    return np.clip(intercept + slope * a, 0.0, 1.0)
