"""Benchmark of the joint forest (stages/models/joint_forest.py, METHODS G3/G4): fit and prediction time.

Prints figures and ratios; asserts nothing. Pinned to one CPU, medians over repeats, each
against ``sklearn.ensemble.RandomForestClassifier`` (same n_trees, max_depth, max_features
``sqrt``, entropy criterion, bootstrap, ``n_jobs=1``) run in the same process on the same data:

1. Fit: seconds per tree of :func:`fit_forest` (class + rectangle objective, random
   thresholds) and of scikit-learn's classifier (class labels only, exhaustive thresholds).
   Default 20k rows × 1,100 features, 10 classes, 30 % of the rows without a rectangle.
2. Prediction per "frame" (``--frame`` rows, default 90 regions) of a 50-tree forest:
   :meth:`JointForest.predict` (class posterior, count-weighted mean and mixture mode of the
   rectangle), the same without the mode search, the traversal alone
   (:meth:`JointForest.apply`), and scikit-learn's ``predict_proba``.

BLAS is limited to one thread (threadpoolctl), so the pinned process does not oversubscribe
its core.

Usage::

    python bench/bench_joint_forest.py                     # ~3 min on a shared 2-core machine
    python bench/bench_joint_forest.py --rows 25000 --fit-trees 50 --repeats 1
"""
from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
from _common import pin_one_core
from threadpoolctl import threadpool_limits

from graspforge.stages.models.joint_forest import JointForestParams, fit_forest


def make_data(n: int, f: int, n_classes: int, seed: int):
    """Features, class labels from a few features, 6-D targets from others, 30 % NaN targets."""
    rng = np.random.default_rng(seed)
    X = rng.standard_normal((n, f), dtype=np.float32)
    w = rng.normal(size=(8, n_classes))
    y = np.argmax(X[:, :8] @ w + rng.gumbel(size=(n, n_classes)), axis=1)
    T = np.tanh(X[:, 8:14].astype(np.float64) + X[:, :6]) + 0.1 * rng.normal(size=(n, 6))
    T[:, 4:] = np.abs(T[:, 4:]) * 40.0 + 10.0                      # h, w in pixels
    T[rng.random(n) < 0.3] = np.nan
    return X, y, T


def median_time(fn, repeats: int, warm: int = 1) -> float:
    for _ in range(warm):
        fn()
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return statistics.median(ts)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rows", type=int, default=20_000)
    ap.add_argument("--features", type=int, default=1_100)
    ap.add_argument("--classes", type=int, default=10)
    ap.add_argument("--fit-trees", type=int, default=10, help="trees per timed fit")
    ap.add_argument("--pred-trees", type=int, default=50, help="trees of the prediction forest")
    ap.add_argument("--depth", type=int, default=6)
    ap.add_argument("--repeats", type=int, default=3, help="timed fits of each model")
    ap.add_argument("--frame", type=int, default=90, help="rows (regions) per predicted frame")
    ap.add_argument("--frames", type=int, default=20, help="timed frames")
    args = ap.parse_args()
    from sklearn.ensemble import RandomForestClassifier

    print(pin_one_core(), "; BLAS limited to 1 thread")
    threadpool_limits(1)
    X, y, T = make_data(args.rows, args.features, args.classes, 0)
    Xq, _, _ = make_data(args.frame * args.frames, args.features, args.classes, 1)
    print(f"data: {args.rows} rows × {args.features} features float32 ({X.nbytes / 2**20:.0f} MiB), "
          f"{args.classes} classes, {np.isnan(T[:, 0]).mean():.0%} rows without a rectangle; "
          f"depth {args.depth}, max_features ceil(sqrt(D)) = {int(np.ceil(np.sqrt(args.features)))}")

    # --- fit ---------------------------------------------------------------------------
    nt = args.fit_trees
    params = JointForestParams(n_trees=nt, max_depth=args.depth)
    seeds = iter(range(10**6))
    t_ours = median_time(lambda: fit_forest(X, y, T, n_classes=args.classes, params=params,
                                            seed=next(seeds)), args.repeats, warm=0) / nt

    def sk_fit(n_trees):
        return RandomForestClassifier(n_estimators=n_trees, max_depth=args.depth,
                                      max_features="sqrt", criterion="entropy", bootstrap=True,
                                      n_jobs=1, random_state=next(seeds)).fit(X, y)

    t_sk = median_time(lambda: sk_fit(nt), args.repeats, warm=0) / nt
    print(f"\n== fit, median of {args.repeats} fits of {nt} trees, seconds per tree")
    print(f"joint_forest.fit_forest      : {t_ours:8.3f} s/tree  "
          f"({t_ours * 50:6.1f} s per 50 trees)")
    print(f"sklearn RandomForestClassifier: {t_sk:8.3f} s/tree  ({t_sk * 50:6.1f} s per 50 trees)")
    print(f"ratio joint / sklearn: {t_ours / t_sk:.2f}")

    # --- predict -----------------------------------------------------------------------
    pt = args.pred_trees
    t = time.perf_counter()
    forest = fit_forest(X, y, T, n_classes=args.classes,
                        params=JointForestParams(n_trees=pt, max_depth=args.depth), seed=7)
    t_fit = time.perf_counter() - t
    rf = sk_fit(pt)
    frames = [Xq[i * args.frame:(i + 1) * args.frame] for i in range(args.frames)]
    it = iter(range(10**9))

    def nxt():
        return frames[next(it) % len(frames)]

    t_pred = median_time(lambda: forest.predict(nxt()), args.frames)
    t_nomode = median_time(lambda: forest.predict(nxt(), mode=False), args.frames)
    t_apply = median_time(lambda: forest.apply(nxt()), args.frames)
    t_skp = median_time(lambda: rf.predict_proba(nxt()), args.frames)
    p = forest.predict(frames[0])
    print(f"\n== predict, {pt}-tree forest ({forest.n_nodes} nodes, fitted in {t_fit:.1f} s), "
          f"median over {args.frames} frames of {args.frame} rows")
    print(f"JointForest.predict (proba, mean, mode): {t_pred * 1e3:8.2f} ms/frame")
    print(f"JointForest.predict(mode=False)        : {t_nomode * 1e3:8.2f} ms/frame")
    print(f"JointForest.apply (traversal only)     : {t_apply * 1e3:8.2f} ms/frame")
    print(f"sklearn predict_proba                  : {t_skp * 1e3:8.2f} ms/frame")
    print(f"ratio to sklearn: predict {t_pred / t_skp:.2f}, predict(mode=False) "
          f"{t_nomode / t_skp:.2f}, apply {t_apply / t_skp:.2f}")
    print(f"(mean summed leaf target count per row {p.rect_count.mean():.0f}; "
          f"median |mode − mean| {np.median(np.abs(p.rect_mode - p.rect_mean)):.3g} raw units)")


if __name__ == "__main__":
    main()
