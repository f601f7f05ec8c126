"""The joint classification/rectangle forest (stages/models/joint_forest.py, METHODS G3, G4).

Expected values come from independent computations: brute-force covariances and determinants
(``np.cov``, ``np.linalg.det`` in a loop), hand-computed entropies, grouped means of the
training rows, and planted structure in synthetic data.
"""
from __future__ import annotations

import math
import pickle

import numpy as np
import pytest

from graspforge.stages.models.joint_forest import (
    JointForest,
    JointForestParams,
    class_gain,
    fit_forest,
    fit_tree,
    mixture_mode,
    rect_gain,
)

# --- gains ----------------------------------------------------------------------------------


def _brute_rect_gain(T, mask, reg, weights=None):
    """I_r by the formula, one split at a time, with np.cov and np.linalg.det."""
    w = np.ones(len(T)) if weights is None else np.asarray(weights)
    fin = np.isfinite(T).all(axis=1)
    T, mask, w = T[fin], mask[fin], w[fin]

    def logdet(rows):
        if w[rows].sum() < 2:
            return None
        cov = np.cov(T[rows].T, fweights=w[rows].astype(int), ddof=1)
        return math.log(np.linalg.det(cov + reg * np.eye(6)))

    m_p = w.sum()
    if m_p < 2:
        return 0.0
    ld_p = logdet(np.ones(len(T), dtype=bool))
    g = ld_p
    for rows in (mask, ~mask):
        ld = logdet(rows)
        g -= w[rows].sum() / m_p * (ld_p if ld is None else ld)
    return g


@pytest.mark.parametrize("case", range(6))
def test_rect_gain_matches_brute_force(case):
    rng = np.random.default_rng(100 + case)
    n = int(rng.integers(5, 14))
    T = rng.normal(size=(n, 6)) * rng.uniform(0.2, 3.0, size=6) + rng.normal(size=6)
    T[rng.random(n) < 0.2] = np.nan                     # rows without a target
    masks = rng.random((12, n)) < rng.uniform(0.1, 0.9)
    masks[0] = False                                    # empty left child
    masks[1] = True
    reg = [1e-3, 0.5, 1e-3, 2.0, 1e-3, 0.1][case]
    weights = rng.integers(1, 4, size=n) if case % 2 else None
    got = rect_gain(T, masks, reg, weights=weights)
    want = np.array([_brute_rect_gain(T, m, reg, weights) for m in masks])
    np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-9)
    assert rect_gain(T, masks[3], reg, weights=weights) == pytest.approx(want[3], rel=1e-9, abs=1e-9)
    # the regularisation matters: a different ridge gives a different gain
    other = np.array([_brute_rect_gain(T, m, reg * 10, weights) for m in masks[2:]])
    assert not np.allclose(got[2:], other)


def test_rect_gain_small_children_take_the_parent_logdet():
    rng = np.random.default_rng(7)
    T = rng.normal(size=(6, 6))
    mask = np.array([True, False, False, False, False, False])      # a 1-row child
    ld_p = math.log(np.linalg.det(np.cov(T.T) + 1e-3 * np.eye(6)))
    ld_r = math.log(np.linalg.det(np.cov(T[1:].T) + 1e-3 * np.eye(6)))
    assert rect_gain(T, mask, 1e-3) == pytest.approx(ld_p - (1 / 6) * ld_p - (5 / 6) * ld_r)
    assert rect_gain(T[:1], mask[:1], 1e-3) == 0.0                   # parent below 2 rows


def test_class_gain_hand_computed():
    # H([4, 4]) = ln 2; H([3, 1]) = −(¾ ln ¾ + ¼ ln ¼) = 0.5623351446
    assert class_gain([4, 4], [3, 1]) == pytest.approx(math.log(2) - 0.5623351446, abs=1e-9)
    assert class_gain([2, 2], [2, 0]) == pytest.approx(math.log(2))  # a perfect split
    assert class_gain([3, 0], [1, 0]) == 0.0                         # a pure parent
    # 3 classes, vectorised: ln 3 − (4/6) ln 2 = 0.6365141683; the no-op split gains 0
    g = class_gain([2, 2, 2], [[2, 2, 0], [1, 1, 1], [2, 2, 2]])
    np.testing.assert_allclose(g, [0.6365141683, 0.0, 0.0], atol=1e-9)
    with pytest.raises(ValueError):
        class_gain([1, 1], [2, 0])


# --- fitting ----------------------------------------------------------------------------------


def _planted(n, seed, nan_share=0.2):
    """3 classes by thresholds on feature 0; rectangle piecewise constant in feature 1."""
    rng = np.random.default_rng(seed)
    X = rng.uniform(-1, 1, size=(n, 6)).astype(np.float32)
    y = np.digitize(X[:, 0], [-0.33, 0.33])
    T = rng.normal(scale=0.1, size=(n, 6))
    T[:, 0] += np.where(X[:, 1] > 0, 2.0, -2.0)
    T[:, 4] += np.where(X[:, 1] > 0.5, 3.0, 0.0)
    T[:, 2] += 5.0                                                   # an offset, undone by std.
    T[rng.random(n) < nan_share] = np.nan
    return X, y, T


def test_recovers_planted_classes_and_rectangles():
    X, y, T = _planted(1500, 0)
    Xt, yt, Tt = _planted(600, 1, nan_share=0.0)
    err = {}
    for omega in (0.6, 0.0):
        # every feature a candidate: the test is of the objective, not of the candidate draw
        params = JointForestParams(n_trees=10, omega=omega, n_features=6)
        f = fit_forest(X, y, T, n_classes=3, params=params, seed=3)
        p = f.predict(Xt)
        assert p.proba.shape == (600, 3) and np.allclose(p.proba.sum(axis=1), 1.0)
        assert (p.proba.argmax(axis=1) == yt).mean() > 0.95
        err[omega] = np.abs(p.rect_mean - Tt)[:, [0, 4]].mean(axis=0)
        if omega == 0.6:
            sd = np.nanstd(T, axis=0)[[0, 4]]
            assert (err[omega] < 0.1 * sd).all(), (err[omega], sd)
            assert (np.abs(p.rect_mode - Tt)[:, [0, 4]].mean(axis=0) < 0.15 * sd).all()
            assert np.abs(p.rect_mean[:, 2] - 5.0).max() < 0.1
    # the class split does not reveal the rectangle: without the rectangle term it is lost
    assert (err[0.0] > 5 * err[0.6]).all(), err


def test_leaf_statistics_match_the_training_rows():
    """One tree without bootstrap: a leaf holds exactly the training rows that reach it."""
    X, y, T = _planted(400, 5, nan_share=0.3)
    T[::17, 3] = np.nan                                              # partly NaN: no target
    params = JointForestParams(n_trees=1, max_depth=3, bootstrap=False, min_rect_samples=1)
    f = fit_forest(X, y, T, n_classes=3, params=params, seed=0)
    leaf = f.apply(X)[:, 0]
    p = f.predict(X)
    fin = np.isfinite(T).all(axis=1)
    for lf in np.unique(leaf):
        rows = leaf == lf
        hist = np.bincount(y[rows], minlength=3) / rows.sum()
        np.testing.assert_allclose(p.proba[rows], np.broadcast_to(hist, (rows.sum(), 3)))
        assert (p.rect_count[rows] == (rows & fin).sum()).all()
        if (rows & fin).any():
            np.testing.assert_allclose(p.rect_mean[rows],
                                       np.broadcast_to(T[rows & fin].mean(axis=0), (rows.sum(), 6)),
                                       rtol=1e-9, atol=1e-9)
            # a single Gaussian: its mode is its mean
            np.testing.assert_allclose(p.rect_mode[rows], p.rect_mean[rows], atol=1e-6)


def _serial_reversed(fn, items, shared):
    """A map that runs items last to first, each through a pickle round trip (like a cluster)."""
    items = list(items)
    out = [None] * len(items)
    fn = pickle.loads(pickle.dumps(fn))
    for i in reversed(range(len(items))):
        sh = pickle.loads(pickle.dumps(shared))
        out[i] = fn(sh, *pickle.loads(pickle.dumps(items[i])))
    return out


def test_deterministic_bytes_and_map():
    X, y, T = _planted(500, 2)
    params = JointForestParams(n_trees=6)
    a = fit_forest(X, y, T, n_classes=3, params=params, seed=11).files()
    b = fit_forest(X, y, T, n_classes=3, params=params, seed=11).files()
    c = fit_forest(X, y, T, n_classes=3, params=params, seed=11, map=_serial_reversed).files()
    d = fit_forest(X, y, T, n_classes=3, params=params, seed=12).files()
    assert a == b == c
    assert a["joint_forest.npz"] != d["joint_forest.npz"]
    assert set(a) == {"joint_forest.npz", "joint_forest.json"}


def test_fit_tree_is_the_forests_tree():
    X, y, T = _planted(300, 4, nan_share=0.0)
    params = JointForestParams(n_trees=3)
    f = fit_forest(X, y, T, n_classes=3, params=params, seed=9)
    Ts = (T - f.arrays["target_mean"]) / f.arrays["target_std"]
    tr = fit_tree(X, y, Ts, n_classes=3, params=params, seed=9, tree=2)
    r = f.arrays["roots"]
    np.testing.assert_array_equal(tr["feature"], f.arrays["feature"][r[2]:])
    np.testing.assert_array_equal(tr["left"] + r[2], f.arrays["left"][r[2]:])
    np.testing.assert_array_equal(tr["class_counts"], f.arrays["class_counts"][r[2]:])
    assert tr["depth"].max() <= params.max_depth
    assert tr["n_samples"][0] == len(y)                               # the bootstrap draws N


def test_round_trip_and_row_independence():
    X, y, T = _planted(500, 6)
    f = fit_forest(X, y, T, n_classes=3, params=JointForestParams(n_trees=5), seed=1)
    files = f.files()
    g = JointForest.from_files(files)
    assert g.files() == files and g.params == f.params and g.seed == 1
    Xt = _planted(50, 7)[0]
    p, q, r = f.predict(Xt), g.predict(Xt), f.predict(Xt[3:9])
    for k in ("proba", "rect_mean", "rect_mode", "rect_count"):
        np.testing.assert_array_equal(getattr(p, k), getattr(q, k))
        np.testing.assert_array_equal(getattr(p, k)[3:9], getattr(r, k))
    assert p.rect_count.dtype == np.int64 and p.rect_mode.shape == (50, 6)
    npz = bytearray(files["joint_forest.npz"])
    npz[len(npz) // 2] ^= 0xFF
    bad = dict(files, **{"joint_forest.npz": bytes(npz)})
    with pytest.raises(ValueError, match="sha256"):
        JointForest.from_files(bad)
    with pytest.raises(ValueError, match="missing"):
        JointForest.from_files({"joint_forest.json": files["joint_forest.json"]})


def test_targets_all_nan():
    X, y, T = _planted(300, 8)
    T[:] = np.nan
    f = fit_forest(X, y, T, n_classes=3, params=JointForestParams(n_trees=4), seed=0)
    p = f.predict(X[:20])
    assert np.isnan(p.rect_mean).all() and np.isnan(p.rect_mode).all()
    assert (p.rect_count == 0).all()
    assert (p.proba.argmax(axis=1) == y[:20]).mean() > 0.8


@pytest.mark.parametrize("bad", [
    dict(n_trees=0), dict(max_depth=0), dict(min_samples_split=1), dict(n_features=0),
    dict(n_thresholds=0), dict(n_thresholds=2.5), dict(omega=1.5), dict(omega=float("nan")),
    dict(reg=0.0), dict(bootstrap="yes"), dict(min_rect_samples=0), dict(n_trees=True),
])
def test_bad_params(bad):
    with pytest.raises(ValueError):
        JointForestParams(**bad)


def test_bad_inputs():
    X, y, T = _planted(50, 9)
    p = JointForestParams(n_trees=1)
    with pytest.raises(ValueError):
        fit_forest(X, y + 1, T, n_classes=3, params=p, seed=0)       # label 3 out of range
    with pytest.raises(ValueError):
        fit_forest(X, y, T[:, :5], n_classes=3, params=p, seed=0)
    with pytest.raises(ValueError):
        fit_forest(X, y, T, n_classes=3, params=p, seed=-1)
    X2 = X.copy()
    X2[0, 0] = np.nan
    with pytest.raises(ValueError):
        fit_forest(X2, y, T, n_classes=3, params=p, seed=0)


# --- mixture mode ----------------------------------------------------------------------------


def _log_density(x, w, mu, cov):
    return math.log(sum(wi * math.exp(-0.5 * (x - m) @ np.linalg.solve(c, x - m))
                        / math.sqrt(np.linalg.det(2 * math.pi * c)) for wi, m, c in zip(w, mu, cov)))


def test_mixture_mode_identical_components_is_the_mean():
    rng = np.random.default_rng(0)
    a = rng.normal(size=(6, 6))
    cov = a @ a.T + np.eye(6)
    mu = rng.normal(size=6)
    m = mixture_mode(np.array([[1.0, 3.0, 2.0]]), np.tile(mu, (1, 3, 1)), np.tile(cov, (1, 3, 1, 1)))
    np.testing.assert_allclose(m[0], mu, atol=1e-9)


def test_mixture_mode_dominant_component_and_stationarity():
    rng = np.random.default_rng(1)
    mu = np.stack([np.zeros(6), np.full(6, 5.0)])
    cov = np.stack([np.eye(6), 2 * np.eye(6)])
    w = np.array([0.9, 0.1])
    m = mixture_mode(w[None], mu[None], cov[None])[0]
    assert np.abs(m - mu[0]).max() < 1e-3                            # not the mean (0.5)
    # two overlapping components of different shape: the result is a local maximum at least
    # as high as both means
    a = rng.normal(size=(6, 6))
    mu2 = np.stack([np.zeros(6), np.full(6, 0.8)])
    cov2 = np.stack([np.eye(6), 0.2 * (a @ a.T) + 0.5 * np.eye(6)])
    w2 = np.array([1.0, 1.5])
    m2 = mixture_mode(w2[None], mu2[None], cov2[None])[0]
    f0 = _log_density(m2, w2, mu2, cov2)
    assert f0 >= max(_log_density(c, w2, mu2, cov2) for c in mu2) - 1e-12
    h = 1e-5
    grad = [(_log_density(m2 + h * e, w2, mu2, cov2) - _log_density(m2 - h * e, w2, mu2, cov2))
            / (2 * h) for e in np.eye(6)]
    assert np.abs(grad).max() < 1e-4
    # a row without weight has no mode
    assert np.isnan(mixture_mode(np.zeros((1, 2)), mu[None], cov[None])).all()


def test_single_tree_mode_is_mean():
    X, y, T = _planted(400, 10)
    f = fit_forest(X, y, T, n_classes=3, params=JointForestParams(n_trees=1), seed=2)
    p = f.predict(X[:40])
    ok = p.rect_count > 0
    np.testing.assert_allclose(p.rect_mode[ok], p.rect_mean[ok], atol=1e-6)


def test_depth_convention_rectangle_term_off_at_root():
    """d is the depth of the node being split, root 0: with ω = 1 the objective is
    ω·(1 − e^0)·I_r = 0 at the root, so no tree splits at all."""
    X, y, T = _planted(200, 11)
    f = fit_forest(X, y, T, n_classes=3, params=JointForestParams(n_trees=3, omega=1.0), seed=0)
    assert f.n_nodes == 3
    g = fit_forest(X, y, T, n_classes=3, params=JointForestParams(n_trees=3, omega=0.9), seed=0)
    assert g.n_nodes > 3 and g.max_depth == 6


def test_predict_without_mode():
    X, y, T = _planted(300, 12)
    f = fit_forest(X, y, T, n_classes=3, params=JointForestParams(n_trees=3), seed=0)
    p, q = f.predict(X[:30]), f.predict(X[:30], mode=False)
    np.testing.assert_array_equal(p.proba, q.proba)
    np.testing.assert_array_equal(p.rect_mean, q.rect_mean)
    assert np.isnan(q.rect_mode).all() and not np.isnan(p.rect_mode).all()
