"""Compiled forest traversal (stages/_forest_kernel.c via stages/models/forest_kernel.py): built and loaded,
bit-identical to the numpy traversal and equal to the scikit-learn reference, and the fallback
to numpy (library missing or stale, GRASPFORGE_NO_KERNEL=1, forests it does not take)."""
import importlib.machinery
import logging
import os
import pickle
import shutil
import threading

import numpy as np
import pytest
from graspforge.stages.models import forest_arrays as _forest_arrays
from graspforge.stages.models import forest_kernel as _kernel
from graspforge.stages.models.forest_arrays import (
    ForestArrays,
    floor_float32,
    traverse_batch,
    traverse_batch_numpy,
    traverse_one,
    traverse_one_numpy,
)
from graspforge.stages.models.balanced_forest import (
    ForestParams,
    fit_forest,
    predict_one_fast,
    predict_proba_fast,
    predict_proba_reference,
)


@pytest.fixture(scope="module")
def kernel():
    """The library loaded afresh, ignoring GRASPFORGE_NO_KERNEL: it must be built (CI builds it
    with `pip install -e .`), so a missing one fails here instead of skipping."""
    with pytest.MonkeyPatch.context() as mp:
        mp.delenv(_kernel.ENV_DISABLE, raising=False)
        k, err = _kernel._load()
    assert k is not None, f"forest kernel not loaded: {err}"
    return k


def _disabled_here() -> bool:
    return os.environ.get(_kernel.ENV_DISABLE, "").strip() not in ("", "0")


def test_kernel_built_and_active(kernel):
    assert kernel.path.endswith(tuple(importlib.machinery.EXTENSION_SUFFIXES))
    assert kernel.exact, "kernel summation does not reproduce numpy's (probe failed)"
    if not _disabled_here():   # the public predictors run the kernel
        assert _kernel.KERNEL is not None, _kernel.LOAD_ERROR
        assert _kernel.LOAD_ERROR is None


def _problem(seed, n, f):
    rng = np.random.default_rng(seed)
    X = rng.normal(size=(n, f))
    y = (X[:, 0] + (X[:, 1] * X[:, min(2, f - 1)] if f > 1 else 0)
         + rng.normal(scale=0.7, size=n) > 0.3).astype(int)
    hard = (y == 0) & (np.abs(X[:, 0]) < 0.3)
    return X, y, hard


def _queries(a: ForestArrays, rng, n=300):
    """Random rows, plus rows with one feature exactly on a split threshold (float64, cast by
    the predictor), on its float32 floor and on the next float32 up."""
    f = a.n_features
    Xq = rng.normal(scale=1.5, size=(n, f))
    internal = np.flatnonzero(a.left != np.arange(a.n_nodes))
    if internal.size:
        pick = rng.choice(internal, size=3 * n)
        Xb = rng.normal(size=(3 * n, f))
        t32 = floor_float32(a.threshold[pick]).astype(np.float64)
        up = np.nextafter(floor_float32(a.threshold[pick]), np.float32(np.inf)).astype(np.float64)
        Xb[np.arange(3 * n), a.feature[pick]] = np.r_[a.threshold[pick[:n]], t32[n:2 * n],
                                                      up[2 * n:]]
        Xq = np.vstack([Xq, Xb])
    return Xq


def _check_all_paths(kernel, forest_or_arrays, Xq, ref=None):
    a = getattr(forest_or_arrays, "arrays", forest_or_arrays)
    x32 = np.ascontiguousarray(Xq, dtype=np.float32)
    kb = kernel.batch(a, x32)
    nb = traverse_batch_numpy(a, x32)
    np.testing.assert_array_equal(kb, nb)                                  # bit-identical
    ko = np.array([kernel.one(a, r) for r in x32])
    no = np.array([traverse_one_numpy(a, r) for r in x32])
    np.testing.assert_array_equal(ko, no)
    np.testing.assert_allclose(ko, kb, rtol=0, atol=1e-12)
    if ref is not None:
        np.testing.assert_allclose(kb, ref, rtol=0, atol=1e-12)
        np.testing.assert_allclose(ko, ref, rtol=0, atol=1e-12)


@pytest.mark.parametrize("depth,n_features,n_trees", [(1, 1, 3), (2, 5, 9), (5, 3, 17),
                                                      (8, 12, 25), (12, 40, 20), (18, 7, 30)])
def test_kernel_equals_numpy_and_reference_on_fitted_forests(kernel, depth, n_features, n_trees):
    X, y, hard = _problem(100 + depth, n=900, f=n_features)
    forest = fit_forest(X, y, hard, params=ForestParams(n_trees=n_trees, max_depth=depth,
                                                        min_samples_leaf=2),
                        rng=np.random.default_rng(depth), keep_estimators=True)
    Xq = _queries(forest.arrays, np.random.default_rng(depth))
    _check_all_paths(kernel, forest, Xq, predict_proba_reference(forest, Xq))
    # The public predictors go through the kernel and agree with the reference.
    if _kernel.KERNEL is not None:
        np.testing.assert_array_equal(predict_proba_fast(forest.arrays, Xq),
                                      kernel.batch(forest.arrays, Xq.astype(np.float32)))
        assert predict_one_fast(forest.arrays, Xq[0]) == kernel.one(
            forest.arrays, Xq[0].astype(np.float32))


def _random_forest(rng, n_trees, n_features, max_depth, p_split=0.8) -> ForestArrays:
    """Random trees of uneven depth (some single leaves), flat layout of export_arrays."""
    feat, thr, left, right, val = [], [], [], [], []
    roots, depth_max = [], 0
    w = rng.random(n_trees) + 0.1
    w /= w.sum()
    for t in range(n_trees):
        roots.append(len(feat))
        stack = [(len(feat), 0)]
        feat.append(0), thr.append(0.0), left.append(0), right.append(0), val.append(0.0)
        while stack:
            i, d = stack.pop()
            depth_max = max(depth_max, d)
            if d < max_depth and rng.random() < (p_split if d else 0.85):
                feat[i] = int(rng.integers(n_features))
                thr[i] = float(rng.normal())
                for side in (left, right):
                    side[i] = len(feat)
                    stack.append((len(feat), d + 1))
                    feat.append(0), thr.append(0.0), left.append(0), right.append(0)
                    val.append(0.0)
            else:
                left[i] = right[i] = i
                val[i] = w[t] * rng.random()
    return ForestArrays(feature=np.array(feat, np.int32), threshold=np.array(thr),
                        left=np.array(left, np.int32), right=np.array(right, np.int32),
                        value=np.array(val), roots=np.array(roots, np.int32), tree_weight=w,
                        oob_brier=np.full(n_trees, np.nan), n_oob=np.zeros(n_trees, np.int64),
                        n_features=n_features, max_depth=depth_max)


@pytest.mark.parametrize("seed,n_trees,n_features,max_depth", [
    (0, 1, 1, 0),          # one single-leaf tree
    (1, 5, 2, 3),          # root leaves among stumps
    (2, 60, 6, 21),        # deep, uneven, more steps than 18
    (3, 1500, 4, 9),       # 1500 * 3 block steps > 4096: the heap scratch of gf_predict_one
])
def test_kernel_equals_numpy_on_random_trees(kernel, seed, n_trees, n_features, max_depth):
    rng = np.random.default_rng(seed)
    a = _random_forest(rng, n_trees, n_features, max_depth)
    Xq = _queries(a, rng, n=60 if n_trees > 100 else 300)
    _check_all_paths(kernel, a, Xq)


def test_kernel_sums_tree_groups_like_numpy(kernel, monkeypatch):
    monkeypatch.setattr(_forest_arrays, "_NODES_PER_GROUP", 300)     # many tree groups
    monkeypatch.setattr(_forest_arrays, "_GROUPED_MIN_ROWS", 64)
    a = _random_forest(np.random.default_rng(7), 80, 5, 10)
    assert len(_forest_arrays._tree_groups(a)) > 5
    Xq = _queries(a, np.random.default_rng(8), n=200)          # 800 rows: grouped passes too
    _check_all_paths(kernel, a, Xq)
    np.testing.assert_array_equal(kernel.batch(a, Xq[:9].astype(np.float32)),
                                  traverse_batch_numpy(a, Xq[:9].astype(np.float32)))


def test_kernel_input_forms(kernel):
    a = _random_forest(np.random.default_rng(3), 20, 6, 8)
    X = np.random.default_rng(4).normal(size=(50, 12)).astype(np.float32)
    ro = X[:, ::2].copy()
    ro.flags.writeable = False
    expect = [traverse_one_numpy(a, np.ascontiguousarray(X[i, ::2])) for i in range(50)]
    assert [kernel.one(a, X[i, ::2]) for i in range(50)] == expect            # strided
    assert [kernel.one(a, ro[i]) for i in range(50)] == expect                # read-only
    assert [kernel.one(a, ro[i].astype(np.float64)) for i in range(50)] == expect
    np.testing.assert_array_equal(kernel.batch(a, X[:, ::2]), traverse_batch_numpy(a, ro))
    assert kernel.batch(a, np.zeros((0, 6), np.float32)).shape == (0,)
    with pytest.raises(ValueError):
        kernel.one(a, X[0, :5])
    with pytest.raises(ValueError):
        kernel.batch(a, X[:, :5])


def test_kernel_threads_share_tables(kernel):
    a = _random_forest(np.random.default_rng(5), 40, 8, 12)
    X = np.random.default_rng(6).normal(size=(400, 8)).astype(np.float32)
    expect = [traverse_one_numpy(a, x) for x in X]
    got = [None, None]

    def work(j):
        got[j] = [kernel.one(a, x) for x in X]

    threads = [threading.Thread(target=work, args=(j,)) for j in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert got[0] == expect and got[1] == expect


def test_used_arrays_pickle_and_rebuild_their_tables(kernel):
    a = _random_forest(np.random.default_rng(11), 12, 4, 7)
    x = np.random.default_rng(12).normal(size=(40, 4)).astype(np.float32)
    before = kernel.batch(a, x)
    assert a._cache["kernel"].ref is not None
    b = pickle.loads(pickle.dumps(a))                 # no raw pointers in the copy
    assert b._cache.get("kernel") is None
    np.testing.assert_array_equal(kernel.batch(b, x), before)
    assert [kernel.one(b, r) for r in x] == [traverse_one_numpy(a, r) for r in x]


def test_forest_the_kernel_does_not_take_goes_to_numpy(kernel, monkeypatch):
    a = _random_forest(np.random.default_rng(9), 10, 3, 6)
    assert a.max_depth >= 3
    shallow = ForestArrays(**{**a.saved(), "n_features": a.n_features,
                              "max_depth": a.max_depth - 2})          # claims less depth
    x = np.random.default_rng(1).normal(size=(30, 3)).astype(np.float32)
    assert kernel.one(shallow, x[0]) is None and kernel.batch(shallow, x) is None
    monkeypatch.setattr(_kernel, "KERNEL", kernel)
    assert traverse_one(shallow, x[0]) == traverse_one_numpy(shallow, x[0])
    np.testing.assert_array_equal(traverse_batch(shallow, x), traverse_batch_numpy(shallow, x))


def test_env_var_forces_numpy(monkeypatch):
    try:
        monkeypatch.setenv(_kernel.ENV_DISABLE, "1")
        assert _kernel.reload() is None and _kernel.KERNEL is None
        assert _kernel.ENV_DISABLE in _kernel.LOAD_ERROR
        a = _random_forest(np.random.default_rng(2), 8, 3, 6)
        x = np.random.default_rng(3).normal(size=(20, 3))
        assert predict_one_fast(a, x[0]) == traverse_one_numpy(a, x[0].astype(np.float32))
        np.testing.assert_array_equal(predict_proba_fast(a, x),
                                      traverse_batch_numpy(a, x.astype(np.float32)))
        assert "kernel" not in a._cache
    finally:
        monkeypatch.undo()
        _kernel.reload()
    assert (_kernel.KERNEL is None) == _disabled_here(), _kernel.LOAD_ERROR


@pytest.mark.parametrize("why", ["missing", "abi", "older than source"])
def test_missing_or_stale_library_falls_back_with_one_debug_line(kernel, monkeypatch, caplog,
                                                                 tmp_path, why):
    monkeypatch.delenv(_kernel.ENV_DISABLE, raising=False)
    if why == "missing":
        monkeypatch.setattr(_kernel, "_library_path", lambda: None)
    elif why == "abi":
        monkeypatch.setattr(_kernel, "ABI", _kernel.ABI + 1000)
    else:   # an edited _forest_kernel.c beside a library built before
        lib = tmp_path / os.path.basename(kernel.path)
        shutil.copyfile(kernel.path, lib)
        (tmp_path / "_forest_kernel.c").write_text("/* edited */\n")
        os.utime(lib, (1e9, 1e9))
        monkeypatch.setattr(_kernel, "_library_path", lambda: str(lib))
        monkeypatch.setattr(_kernel, "__file__", str(tmp_path / "_kernel.py"))
    try:
        with caplog.at_level(logging.DEBUG, logger=_kernel.__name__):
            assert _kernel.reload() is None
        lines = [r.getMessage() for r in caplog.records if r.name == _kernel.__name__]
        assert len(lines) == 1 and "\n" not in lines[0]
        assert {"missing": "not found", "abi": "stale build",
                "older than source": "is older than _forest_kernel.c"}[why] in lines[0]
        a = _random_forest(np.random.default_rng(4), 8, 3, 6)
        x = np.random.default_rng(5).normal(size=(20, 3))
        np.testing.assert_array_equal(predict_proba_fast(a, x),
                                      traverse_batch_numpy(a, x.astype(np.float32)))
    finally:
        monkeypatch.undo()
        _kernel.reload()
    assert (_kernel.KERNEL is None) == _disabled_here(), _kernel.LOAD_ERROR
