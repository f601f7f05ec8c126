"""Baseline classifiers of the evaluation (METHODS E), under the same split and budget.

Every baseline is fitted on the training part of a split and scores its test part with
:func:`fit_predict` (probability of class 1). The preprocessing is the same for all and is
fitted on the training rows only:

1. :func:`impute_median`: each NaN/±inf value is replaced by its column's median over the
   finite *training* values (0 for a column without any), in training and test rows alike;
2. for ``logistic`` and ``svm_rbf`` only: standardisation (``StandardScaler``, training mean
   and standard deviation; constant columns keep scale 1).

Models (sizes in :class:`BaselineParams`), all class-balanced:

==============  ==========================================================================
``logistic``    ``LogisticRegression(max_iter=2000, C=1, class_weight="balanced")`` (lbfgs)
``svm_rbf``     ``SVC(kernel="rbf", C=1, gamma="scale", class_weight="balanced")`` with
                Platt probabilities: the equivalent of ``SVC(probability=True)`` (sigmoid on
                seeded, stratified 5-fold out-of-fold decision values, final SVC on all rows)
                written as ``CalibratedClassifierCV(svc, method="sigmoid", ensemble=False)``,
                since scikit-learn 1.9 deprecates ``probability=True``. Fitted on at most
                ``svm_max_train_rows`` training rows (a class-stratified subsample from the
                seed, default 20 000), since the kernel fit grows quadratically or worse with
                N; ``None`` uses all rows.
``xgboost``     ``XGBClassifier(n_estimators=300, max_depth=6, learning_rate=0.1,
                tree_method="hist", n_jobs=1, scale_pos_weight=n_neg/n_pos)``
``sklearn_rf``  ``RandomForestClassifier(n_estimators=300, max_depth=18, min_samples_leaf=4,
                max_features="sqrt", class_weight="balanced", n_jobs=1)`` (the paper
                forest's size, without its balanced bootstrap, Laplace leaves or OOB weights)
==============  ==========================================================================

Determinism: the model seeds (``random_state`` of scikit-learn / xgboost, and the SVM
subsample) are derived from ``seed`` by ``np.random.default_rng(seed)``; with ``n_jobs=1``
the same inputs and seed give bit-identical outputs. A test row never influences the fit.
"""
from __future__ import annotations

import warnings
from dataclasses import asdict, dataclass

import numpy as np

from graspforge import seeds as seeding
from graspforge.stages.common.errors import BadInput

__all__ = ["BASELINES", "BaselineParams", "fit_predict", "impute_median"]

#: Names accepted by :func:`fit_predict`.
BASELINES = ("logistic", "svm_rbf", "xgboost", "sklearn_rf")


@dataclass(frozen=True)
class BaselineParams:
    """Sizes of the baselines (see the module docstring for the full model specs).

    Attributes
    ----------
    logistic_max_iter : int
        lbfgs iterations of the logistic regression.
    logistic_c : float
        Inverse L2 strength of the logistic regression.
    svm_c : float
        SVM box constraint.
    svm_gamma : str or float
        RBF width (``"scale"``: ``1 / (F · Var(X))`` of the standardised training rows).
    svm_max_train_rows : int or None
        Training rows the SVM is fitted on at most (class-stratified subsample); ``None``: all.
    xgb_n_estimators, xgb_max_depth : int
    xgb_learning_rate : float
    xgb_tree_method : str
    rf_n_estimators, rf_max_depth, rf_min_samples_leaf : int
    rf_max_features : str, int or float
    n_jobs : int
        Threads of xgboost and the scikit-learn forest (1: deterministic and comparable to the
        single-core budget of the paper forest).
    """

    logistic_max_iter: int = 2000
    logistic_c: float = 1.0
    svm_c: float = 1.0
    svm_gamma: str | float = "scale"
    svm_max_train_rows: int | None = 20_000
    xgb_n_estimators: int = 300
    xgb_max_depth: int = 6
    xgb_learning_rate: float = 0.1
    xgb_tree_method: str = "hist"
    rf_n_estimators: int = 300
    rf_max_depth: int = 18
    rf_min_samples_leaf: int = 4
    rf_max_features: str | int | float = "sqrt"
    n_jobs: int = 1

    def __post_init__(self):
        for k in ("logistic_max_iter", "xgb_n_estimators", "xgb_max_depth", "rf_n_estimators",
                  "rf_max_depth", "rf_min_samples_leaf", "n_jobs"):
            if int(getattr(self, k)) < 1:
                raise ValueError(f"{k} must be >= 1, got {getattr(self, k)!r}")
        if self.svm_max_train_rows is not None and self.svm_max_train_rows < 2:
            raise ValueError("svm_max_train_rows must be >= 2 or None")
        if not (self.logistic_c > 0 and self.svm_c > 0 and self.xgb_learning_rate > 0):
            raise ValueError("logistic_c, svm_c and xgb_learning_rate must be > 0")

    def to_json(self) -> dict:
        return asdict(self)


def impute_median(X_train, X_test=None):
    """Replace NaN/±inf by training-column medians (fitted on ``X_train`` only).

    Parameters
    ----------
    X_train : (N, F) array
    X_test : (M, F) array, optional
        Filled with the *training* medians; its values never affect them.

    Returns
    -------
    X_train_filled : (N, F)
        A copy (inputs are never modified), float32 when ``X_train`` is float32 (saves memory
        on large tables), else float64.
    X_test_filled : (M, F) or None
        Likewise, in the dtype of ``X_train_filled``.
    medians : float64 (F,)
        Median of each column's finite training values; 0 for a column without any.
    """
    dt = np.float32 if np.asarray(X_train).dtype == np.float32 else np.float64
    xtr = np.array(X_train, dtype=dt)                  # copies: inputs stay untouched
    if xtr.ndim != 2:
        raise BadInput(f"X_train must be 2-D (rows, features), got shape {xtr.shape}")
    bad = ~np.isfinite(xtr)
    if xtr.shape[0] == 0:
        med = np.zeros(xtr.shape[1])
    elif bad.any():
        with warnings.catch_warnings():            # all-NaN columns: handled below
            warnings.simplefilter("ignore", RuntimeWarning)
            med = np.nanmedian(np.where(bad, np.nan, xtr), axis=0)
    else:
        med = np.median(xtr, axis=0)
    med = np.where(np.isfinite(med), med, 0.0).astype(np.float64)
    xtr[bad] = np.take(med, np.nonzero(bad)[1])
    xte = None
    if X_test is not None:
        xte = np.array(X_test, dtype=dt)
        if xte.ndim != 2 or xte.shape[1] != xtr.shape[1]:
            raise BadInput(f"X_test has shape {xte.shape}, expected (rows, {xtr.shape[1]})")
        bt = ~np.isfinite(xte)
        xte[bt] = np.take(med, np.nonzero(bt)[1])
    return xtr, xte, med


def _seeds(seed: int) -> tuple[int, int]:
    """(model random_state < 2**31, subsample seed) derived from ``seed``."""
    rng = seeding.rng(int(seed))
    return int(rng.integers(0, 2**31 - 1)), int(rng.integers(0, 2**63))


def _check(name, X_train, y_train, X_test):
    if name not in BASELINES:
        raise BadInput(f"unknown baseline {name!r}; choose one of {', '.join(BASELINES)}")
    X_train, X_test = np.asarray(X_train), np.asarray(X_test)
    if X_train.ndim != 2 or X_test.ndim != 2 or X_train.shape[1] != X_test.shape[1]:
        raise BadInput(f"X_train {X_train.shape} and X_test {X_test.shape} must be 2-D with "
                       "the same number of columns")
    y = np.asarray(y_train)
    if y.shape != (X_train.shape[0],):
        raise BadInput(f"y_train has shape {y.shape}, expected ({X_train.shape[0]},)")
    if y.dtype == bool:
        y = y.astype(np.int64)
    if not np.isin(y, (0, 1)).all():
        raise BadInput("y_train must hold 0/1 labels")
    y = y.astype(np.int64)
    n_pos = int(y.sum())
    if n_pos == 0 or n_pos == y.size:
        raise BadInput(f"baseline {name!r}: the training labels hold a single class "
                       f"({y.size} rows, {n_pos} positive); a classifier needs both")
    return X_train, y, X_test


def _stratified_subsample(y, m, seed):
    """Row indices of a class-stratified subsample of ``m`` rows (sorted), both classes kept."""
    rng = seeding.rng(int(seed))
    pos, neg = np.flatnonzero(y == 1), np.flatnonzero(y == 0)
    m_pos = int(np.clip(round(m * pos.size / y.size), 1, min(pos.size, m - 1)))
    m_neg = min(neg.size, m - m_pos)
    keep = np.concatenate([rng.choice(pos, m_pos, replace=False),
                           rng.choice(neg, m_neg, replace=False)])
    return np.sort(keep)


def fit_predict(name: str, X_train, y_train, X_test, *,
                params: BaselineParams = BaselineParams(), seed: int) -> np.ndarray:
    """Fit baseline ``name`` on the training rows and score the test rows.

    Parameters
    ----------
    name : str
        One of :data:`BASELINES`.
    X_train : (N, F) array
        Training features (NaN/inf allowed: imputed with training medians).
    y_train : (N,) 0/1 or bool
        Training labels; both classes must occur.
    X_test : (M, F) array
    params : BaselineParams
    seed : int
        Source of the model seeds (see the module docstring).

    Returns
    -------
    float64 (M,)
        Probability of class 1 for each test row.

    Raises
    ------
    BadInput
        Unknown name, mismatched shapes, labels other than 0/1, or a single training class.
    """
    X_train, y, X_test = _check(name, X_train, y_train, X_test)
    xtr, xte, _ = impute_median(X_train, X_test)
    if xte.shape[0] == 0:
        return np.zeros(0, dtype=np.float64)
    model_seed, sub_seed = _seeds(seed)
    n_pos = int(y.sum())
    n_neg = y.size - n_pos
    if name in ("logistic", "svm_rbf"):
        from sklearn.preprocessing import StandardScaler

        if name == "svm_rbf" and params.svm_max_train_rows is not None \
                and y.size > params.svm_max_train_rows:
            keep = _stratified_subsample(y, params.svm_max_train_rows, sub_seed)
            xtr, y = xtr[keep], y[keep]
        scaler = StandardScaler().fit(xtr)
        xtr, xte = scaler.transform(xtr), scaler.transform(xte)
        if name == "logistic":
            from sklearn.linear_model import LogisticRegression

            model = LogisticRegression(max_iter=params.logistic_max_iter, C=params.logistic_c,
                                       class_weight="balanced", random_state=model_seed)
        else:
            from sklearn.calibration import CalibratedClassifierCV
            from sklearn.model_selection import StratifiedKFold
            from sklearn.svm import SVC

            # Platt scaling on 5-fold out-of-fold decision values, then one SVC on all rows:
            # what SVC(probability=True) does inside libsvm, in the form scikit-learn >= 1.9
            # recommends (``probability`` is deprecated there and goes in 1.11).
            svc = SVC(kernel="rbf", C=params.svm_c, gamma=params.svm_gamma,
                      class_weight="balanced", random_state=model_seed)
            model = CalibratedClassifierCV(
                svc, method="sigmoid", ensemble=False,
                cv=StratifiedKFold(n_splits=5, shuffle=True, random_state=model_seed))
        model.fit(xtr, y)
    elif name == "xgboost":
        import xgboost

        model = xgboost.XGBClassifier(
            n_estimators=params.xgb_n_estimators, max_depth=params.xgb_max_depth,
            learning_rate=params.xgb_learning_rate, tree_method=params.xgb_tree_method,
            n_jobs=params.n_jobs, random_state=model_seed, scale_pos_weight=n_neg / n_pos,
            objective="binary:logistic", eval_metric="logloss")
        model.fit(xtr.astype(np.float32), y)
        xte = xte.astype(np.float32)
    else:  # sklearn_rf
        from sklearn.ensemble import RandomForestClassifier

        model = RandomForestClassifier(
            n_estimators=params.rf_n_estimators, max_depth=params.rf_max_depth,
            min_samples_leaf=params.rf_min_samples_leaf, max_features=params.rf_max_features,
            class_weight="balanced", n_jobs=params.n_jobs, random_state=model_seed)
        model.fit(xtr, y)
    proba = model.predict_proba(xte)
    col = int(np.flatnonzero(np.asarray(model.classes_) == 1)[0])
    return np.ascontiguousarray(proba[:, col], dtype=np.float64)
