"""Baseline classifiers (METHODS E): separation, determinism, training-only imputation."""
import numpy as np
import pytest
from graspforge.stages.models.baselines import (
    BASELINES,
    BaselineParams,
    fit_predict,
    impute_median,
)
from graspforge.stages.common.errors import BadInput
from sklearn.metrics import roc_auc_score

SMALL = BaselineParams(xgb_n_estimators=50, rf_n_estimators=40)


def _separable(n, seed, f=5):
    """Linearly separable, imbalanced (about 30 % positives), with a margin and some NaNs."""
    rng = np.random.default_rng(seed)
    X = rng.standard_normal((n, f))
    w = np.array([1.5, -1.0, 0.7, 0.0, 0.0][:f])
    s = X @ w - 0.8
    keep = np.abs(s) > 0.2
    X, s = X[keep], s[keep]
    y = (s > 0).astype(np.int64)
    X[rng.random(X.shape) < 0.02] = np.nan
    return X, y


@pytest.fixture(scope="module")
def data():
    Xtr, ytr = _separable(400, 0)
    Xte, yte = _separable(300, 1)
    return Xtr, ytr, Xte, yte


@pytest.mark.parametrize("name", BASELINES)
def test_separates_linearly_separable_data(data, name):
    Xtr, ytr, Xte, yte = data
    assert 0.15 < ytr.mean() < 0.45
    p = fit_predict(name, Xtr, ytr, Xte, params=BaselineParams(), seed=0)
    assert p.dtype == np.float64 and p.shape == (Xte.shape[0],)
    assert np.isfinite(p).all() and p.min() >= 0.0 and p.max() <= 1.0
    assert roc_auc_score(yte, p) > 0.95


@pytest.mark.parametrize("name", BASELINES)
def test_deterministic_and_test_rows_never_change_the_fit(data, name):
    Xtr, ytr, Xte, _ = data
    a = fit_predict(name, Xtr, ytr, Xte, params=SMALL, seed=3)
    b = fit_predict(name, Xtr, ytr, Xte, params=SMALL, seed=3)
    assert np.array_equal(a, b)
    # other test rows (NaN, inf, huge values) leave the predictions of the shared rows unchanged
    Xte2 = Xte.copy()
    Xte2[:20] = np.nan
    Xte2[20:40, 0] = 1e6
    Xte2[40:60, 1] = -np.inf
    c = fit_predict(name, Xtr, ytr, Xte2, params=SMALL, seed=3)
    assert np.array_equal(a[60:], c[60:])
    # ... and the rows they replaced were imputed with the TRAINING medians
    _, _, med = impute_median(Xtr)
    filled = Xte[:20].copy()
    filled[:] = med
    d = fit_predict(name, Xtr, ytr, filled, params=SMALL, seed=3)
    assert np.array_equal(c[:20], d)


def test_rf_seed_matters(data):
    Xtr, ytr, Xte, _ = data
    a = fit_predict("sklearn_rf", Xtr, ytr, Xte, params=SMALL, seed=1)
    b = fit_predict("sklearn_rf", Xtr, ytr, Xte, params=SMALL, seed=2)
    assert not np.array_equal(a, b)


def test_impute_median_uses_training_medians_only():
    Xtr = np.array([[1.0, np.nan, np.nan], [3.0, 5.0, np.inf], [np.nan, 7.0, -np.inf],
                    [2.0, 6.0, np.nan]])
    Xte = np.array([[np.nan, np.nan, np.nan], [100.0, -np.inf, 4.0]])
    before = Xte.copy()
    tr, te, med = impute_median(Xtr, Xte)
    assert np.array_equal(med, [2.0, 6.0, 0.0])  # column 2 has no finite training value
    assert np.array_equal(tr, [[1, 6, 0], [3, 5, 0], [2, 7, 0], [2, 6, 0]])
    assert np.array_equal(te, [[2, 6, 0], [100, 6, 4]])
    assert np.array_equal(Xte, before, equal_nan=True)  # inputs are not modified
    te2 = impute_median(Xtr, np.full((5, 3), 1e9))[1]
    assert np.array_equal(impute_median(Xtr, te2)[2], med)  # the test set never moves them
    assert impute_median(Xtr)[1] is None
    t32, e32, m32 = impute_median(Xtr.astype(np.float32), Xte.astype(np.float32))
    assert t32.dtype == e32.dtype == np.float32 and np.array_equal(m32, med)


def test_single_class_and_bad_inputs(data):
    Xtr, ytr, Xte, _ = data
    for name in BASELINES:
        with pytest.raises(BadInput, match="single class"):
            fit_predict(name, Xtr, np.zeros_like(ytr), Xte, seed=0)
    with pytest.raises(BadInput, match="single class"):
        fit_predict("logistic", Xtr, np.ones(len(ytr), dtype=bool), Xte, seed=0)
    with pytest.raises(BadInput, match="unknown baseline"):
        fit_predict("knn", Xtr, ytr, Xte, seed=0)
    with pytest.raises(BadInput, match="0/1"):
        fit_predict("logistic", Xtr, ytr * 2, Xte, seed=0)
    with pytest.raises(BadInput, match="columns"):
        fit_predict("logistic", Xtr, ytr, Xte[:, :2], seed=0)


def test_svm_subsample_cap(data):
    Xtr, ytr, Xte, yte = data
    params = BaselineParams(svm_max_train_rows=120)
    p = fit_predict("svm_rbf", Xtr, ytr, Xte, params=params, seed=0)
    assert np.array_equal(p, fit_predict("svm_rbf", Xtr, ytr, Xte, params=params, seed=0))
    assert roc_auc_score(yte, p) > 0.9
