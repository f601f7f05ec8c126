"""Benchmark of the balanced forest (stages/models/balanced_forest.py): fit throughput and prediction latency.

Prints figures and ratios; asserts nothing.

1. Fit: :func:`fit_forest` against ``sklearn.ensemble.RandomForestClassifier`` (same n_trees,
   max_depth, min_samples_leaf, max_features, n_jobs=1) on the same synthetic data.
   Default 100k rows × 300 features × 50 trees; ``--big``: 1M rows × 300 features.
2. Prediction: a 300-tree, depth-18 forest; single-row and batch (1, 100, 10k rows) latency of
   the fast predictor, with the compiled kernel (``stages/_forest_kernel.c``) and with the
   numpy traversal, against scikit-learn's ``predict_proba`` over the *same* trees (a
   ``RandomForestClassifier`` whose ``estimators_`` are the forest's trees), medians over
   repeats, pinned to CPU 0.

Usage::

    python bench/bench_forest.py                 # ~5 min on 2 cores
    python bench/bench_forest.py --big           # 1M rows for the fit part (~5 GB RAM)
    python bench/bench_forest.py --skip-fit      # prediction part only
"""
from __future__ import annotations

import argparse
import contextlib
import os
import resource
import statistics
import time

import numpy as np
from graspforge.stages.models import forest_kernel as _kernel
from graspforge.stages.models.balanced_forest import (
    ForestParams,
    fit_forest,
    predict_one_fast,
    predict_proba_fast,
    predict_proba_reference,
)


def make_data(n: int, f: int, seed: int):
    """Synthetic grasp-like data: 30 % positives, label noise, hard negatives near the border."""
    rng = np.random.default_rng(seed)
    X = rng.standard_normal((n, f), dtype=np.float32)
    k = min(12, f)
    w = rng.normal(size=k)
    logit = X[:, :k] @ w + 0.8 * X[:, 0] * X[:, 1] - 1.0
    y = (logit + rng.normal(scale=1.5, size=n) > 0).astype(np.int8)
    hard = (y == 0) & (np.abs(logit) < 0.5)
    return X, y, hard


def rss_gib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20


def median_time(fn, repeats: int, warm: int = 3) -> float:
    for _ in range(warm):
        fn()
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return statistics.median(ts)


class numpy_path:
    """Within the block the fast predictors use the numpy traversal (the kernel is set aside)."""

    def __enter__(self):
        self.k, _kernel.KERNEL = _kernel.KERNEL, None

    def __exit__(self, *exc):
        _kernel.KERNEL = self.k


def bench_fit(n: int, f: int, trees: int, depth: int, leaf: int):
    from sklearn.ensemble import RandomForestClassifier

    X, y, hard = make_data(n, f, 0)
    print(f"\n== fit: {n} rows × {f} features × {trees} trees, depth {depth}, min leaf {leaf}, "
          f"n_jobs=1 (positives {y.mean():.1%}, hard negatives {hard.mean():.1%}); "
          f"data {X.nbytes / 2**30:.2f} GiB float32")
    params = ForestParams(n_trees=trees, max_depth=depth, min_samples_leaf=leaf)
    t = time.perf_counter()
    forest = fit_forest(X, y, hard, params=params, rng=np.random.default_rng(1), n_jobs=1)
    t_ours = time.perf_counter() - t
    print(f"fit_forest           : {t_ours:8.2f} s  {n / t_ours:10.0f} rows/s  "
          f"({forest.arrays.n_nodes} nodes, max depth {forest.arrays.max_depth}, "
          f"peak RSS {rss_gib():.2f} GiB)")
    m = int(min(y.sum(), (1 - y).sum()))
    print(f"  (balanced bootstrap: {2 * m} draws per tree = {2 * m / n:.0%} of the rows)")
    rf = RandomForestClassifier(n_estimators=trees, max_depth=depth, min_samples_leaf=leaf,
                                max_features="sqrt", n_jobs=1, random_state=1)
    t = time.perf_counter()
    rf.fit(X, y)
    t_sk = time.perf_counter() - t
    print(f"sklearn RandomForest : {t_sk:8.2f} s  {n / t_sk:10.0f} rows/s  "
          f"(peak RSS {rss_gib():.2f} GiB)")
    print(f"ratio fit_forest / sklearn time: {t_ours / t_sk:.2f}")


def bench_predict(n_fit: int, f: int, trees: int, depth: int, leaf: int, n_jobs: int):
    from sklearn.ensemble import RandomForestClassifier

    X, y, hard = make_data(n_fit, f, 2)
    params = ForestParams(n_trees=trees, max_depth=depth, min_samples_leaf=leaf)
    t = time.perf_counter()
    forest = fit_forest(X, y, hard, params=params, rng=np.random.default_rng(3), n_jobs=n_jobs,
                        keep_estimators=True)
    a = forest.arrays
    depths = [t_.depth for t_ in forest.trees]
    print(f"\n== predict: {trees} trees fitted on {n_fit} rows × {f} features in "
          f"{time.perf_counter() - t:.1f} s (n_jobs={n_jobs}); {a.n_nodes} nodes, "
          f"tree depth median {int(np.median(depths))}, max {a.max_depth}")
    rf = RandomForestClassifier(n_estimators=trees, n_jobs=1)
    rf.estimators_ = list(forest.estimators)
    rf.classes_ = np.array([0, 1])
    rf.n_classes_ = 2
    rf.n_outputs_ = 1
    rf.n_features_in_ = f
    Xq, _, _ = make_data(10_000, f, 4)
    # Correctness on these inputs (the tests check this too).
    ref = predict_proba_reference(forest, Xq[:2000])
    k = _kernel.KERNEL
    print(f"kernel: {k.path if k else 'NOT LOADED (' + str(_kernel.LOAD_ERROR) + ')'}")
    paths = ["kernel", "numpy"] if k else ["numpy"]
    one_res = {}
    for path in paths:
        with numpy_path() if path == "numpy" else contextlib.nullcontext():
            t = time.perf_counter()
            predict_one_fast(a, Xq[0])  # builds the path's tables once (not in the latency)
            t_build = time.perf_counter() - t
            err = np.abs(predict_proba_fast(a, Xq[:2000]) - ref).max()
            one_res[path] = np.array([predict_one_fast(a, Xq[i]) for i in range(200)])
            err1 = np.abs(one_res[path] - ref[:200]).max()
        print(f"{path:>6}: max |fast - reference|: batch {err:.1e}, one {err1:.1e}; "
              f"tables built in {t_build:.2f} s")
    if k:
        print(f"kernel == numpy path bit for bit (200 single rows): "
              f"{np.array_equal(one_res['kernel'], one_res['numpy'])}")
    try:
        os.sched_setaffinity(0, {0})
        print("pinned to CPU 0")
    except (AttributeError, OSError) as e:
        print(f"could not pin to one CPU: {e}")
    x1 = Xq[:1]
    idx = iter(range(10**9))

    def one():
        predict_one_fast(a, Xq[next(idx) % 10_000])

    def batch_of_one():   # a new row each call, like one(): a fixed row would stay in cache
        i = next(idx) % 10_000
        predict_proba_fast(a, Xq[i:i + 1])

    def timed(fn, reps, warm=3):
        """{path: median seconds} of fn under the kernel and the numpy traversal."""
        out = {}
        for path in paths:
            with numpy_path() if path == "numpy" else contextlib.nullcontext():
                out[path] = median_time(fn, reps, warm)
        return out

    t_sk1 = median_time(lambda: rf.predict_proba(x1), 300)
    rows = [("1 (predict_one_fast)", timed(one, 2000), t_sk1),
            ("1 (predict_proba_fast)", timed(batch_of_one, 500), t_sk1)]
    for nb, reps in ((100, 100), (10_000, 5)):
        xb = Xq[:nb]
        rows.append((str(nb), timed(lambda xb=xb: predict_proba_fast(a, xb), reps, warm=1),
                     median_time(lambda xb=xb: rf.predict_proba(xb), reps, warm=1)))
    kcol = "kernel" if k else "numpy"
    print(f"{'rows':>24} {'kernel ms':>10} {'numpy ms':>10} {'sklearn ms':>11} "
          f"{'numpy/kern':>10} {'sk/kernel':>10} {'kernel µs/row':>14}")
    for name, tf, ts in rows:
        nr = int(name.split()[0])
        tk, tn = tf.get("kernel", float("nan")), tf["numpy"]
        print(f"{name:>24} {tk * 1e3:10.4f} {tn * 1e3:10.4f} {ts * 1e3:11.3f} {tn / tk:9.1f}× "
              f"{ts / tf[kcol]:9.1f}× {tf[kcol] / nr * 1e6:14.2f}")
    t1 = rows[0][1]
    print(f"single-row target 0.05 ms (paper 0.21 ms): measured kernel "
          f"{t1.get('kernel', float('nan')) * 1e3:.4f} ms, numpy path {t1['numpy'] * 1e3:.4f} ms, "
          f"sklearn {rows[0][2] * 1e3:.3f} ms")


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--big", action="store_true", help="1M rows in the fit part")
    ap.add_argument("--rows", type=int, default=100_000)
    ap.add_argument("--features", type=int, default=300)
    ap.add_argument("--fit-trees", type=int, default=50)
    ap.add_argument("--pred-trees", type=int, default=300)
    ap.add_argument("--pred-fit-rows", type=int, default=20_000,
                    help="rows the 300-tree prediction forest is fitted on")
    ap.add_argument("--depth", type=int, default=18)
    ap.add_argument("--min-leaf", type=int, default=4)
    ap.add_argument("--n-jobs", type=int, default=2, help="threads fitting the prediction forest")
    ap.add_argument("--skip-fit", action="store_true")
    ap.add_argument("--skip-predict", action="store_true")
    args = ap.parse_args()
    n = 1_000_000 if args.big else args.rows
    if not args.skip_fit:
        bench_fit(n, args.features, args.fit_trees, args.depth, args.min_leaf)
    if not args.skip_predict:
        bench_predict(args.pred_fit_rows, args.features, args.pred_trees, args.depth,
                      args.min_leaf, args.n_jobs)


if __name__ == "__main__":
    main()
