"""Benchmark of the cluster bootstrap (prints figures; no assertions).

1000 resamples of 100 000 rows in 2 000 clusters (4 strata) for accuracy, F1, ROC-AUC and ECE
(equal-width and equal-frequency), against a straightforward per-resample loop (draw clusters,
gather their rows, call scikit-learn / a plain numpy ECE) run on fewer resamples and scaled to
1000. Pinned to one CPU so the figures are per core.

    python bench/bench_bootstrap.py [--rows 100000] [--clusters 2000] [--baseline 20]
"""
from __future__ import annotations

import argparse
import os
import time

import numpy as np
from graspforge.stages.models import statistics as st
from sklearn import metrics as skm


def _plain_ece(y, p, n_bins=10, quantile=False):
    if quantile:
        edges = np.quantile(p, np.arange(1, n_bins) / n_bins, method="inverted_cdf")
        b = np.searchsorted(edges, p, side="left")
    else:
        b = np.minimum((p * n_bins).astype(int), n_bins - 1)
    n = np.bincount(b, minlength=n_bins)
    d = np.bincount(b, weights=y - p, minlength=n_bins)
    return np.abs(d).sum() / n.sum()


BASELINE = {
    "accuracy": lambda y, p: skm.accuracy_score(y, p >= 0.5),
    "f1": lambda y, p: skm.f1_score(y, p >= 0.5),
    "roc_auc": skm.roc_auc_score,
    "ece_uniform": _plain_ece,
    "ece_quantile": lambda y, p: _plain_ece(y, p, quantile=True),
}


def _loop_bootstrap(fn, y, p, cl, strata, n_resamples, rng):
    """Per-resample loop: draw clusters within strata, concatenate their rows, compute."""
    ids = np.unique(cl)
    rows_of = {c: np.flatnonzero(cl == c) for c in ids}
    s_of = {c: strata[rows_of[c][0]] for c in ids}
    groups = [np.array([c for c in ids if s_of[c] == s]) for s in np.unique(strata)]
    out = []
    for _ in range(n_resamples):
        drawn = np.concatenate([rng.choice(g, size=g.shape[0], replace=True) for g in groups])
        rows = np.concatenate([rows_of[c] for c in drawn])
        out.append(fn(y[rows], p[rows]))
    return np.quantile(out, [0.025, 0.975])


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--rows", type=int, default=100_000)
    ap.add_argument("--clusters", type=int, default=2000)
    ap.add_argument("--resamples", type=int, default=1000)
    ap.add_argument("--baseline", type=int, default=20, help="resamples of the loop baseline")
    ap.add_argument("--reps", type=int, default=3)
    a = ap.parse_args()
    try:
        os.sched_setaffinity(0, {0})
        pinned = "CPU 0"
    except (AttributeError, OSError):
        pinned = "not pinned"
    rng = np.random.default_rng(0)
    cl = rng.integers(0, a.clusters, a.rows)
    strata = cl % 4
    y = (rng.random(a.rows) < 0.4).astype(float)
    p = np.clip(0.3 * y + 0.7 * rng.random(a.rows), 0, 1)
    print(f"{a.rows} rows, {a.clusters} clusters, 4 strata, {a.resamples} resamples; {pinned}")

    ts = []
    for r in range(a.reps):
        t = time.perf_counter()
        st.cluster_multiplicities(cl, n_resamples=a.resamples, rng=np.random.default_rng(r),
                                  strata=strata)
        ts.append(time.perf_counter() - t)
    print(f"drawing the (B, C) multiplicities: median {np.median(ts):.3f} s")
    print(f"{'metric':14s} {'fast (s)':>9s} {'loop (s, scaled)':>17s} {'ratio':>7s}  interval")
    for name, fn in BASELINE.items():
        ts = []
        for r in range(a.reps):
            t = time.perf_counter()
            res = st.cluster_bootstrap(name, y, p, cl, n_resamples=a.resamples,
                                       rng=np.random.default_rng(r), strata=strata)
            ts.append(time.perf_counter() - t)
        fast = float(np.median(ts))
        t = time.perf_counter()
        _loop_bootstrap(fn, y, p, cl, strata, a.baseline, np.random.default_rng(0))
        loop = (time.perf_counter() - t) / a.baseline * a.resamples
        print(f"{name:14s} {fast:9.3f} {loop:17.2f} {loop / fast:7.1f}  "
              f"{res.estimate:.4f} [{res.low:.4f}, {res.high:.4f}]")


if __name__ == "__main__":
    main()
