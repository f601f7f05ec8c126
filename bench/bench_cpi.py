"""Benchmark of the (conditional) permutation importance of stages/models/stability.py.

Prints figures and ratios; asserts nothing. Pinned to one CPU.

Same forest and rows for every method: a ``fit_forest`` forest (default 100 trees, depth 12,
min leaf 4) fitted on 20k synthetic rows × 60 features in 15 correlated families of 4 (one
latent per family, features = latent + noise of increasing scale, like one descriptor at 4
radii), importance measured on 20k other rows, ``n_repeats=5``, Brier loss:

1. wall time of :func:`conditional_permutation_importance` with ``conditional=False``
   (marginal: the same work as scikit-learn) and ``conditional=True`` (strata from the
   correlation groups), against ``sklearn.inspection.permutation_importance`` on a minimal
   estimator wrapping the same forest's ``predict_proba_fast`` (``scoring="neg_brier_score"``,
   ``n_jobs=1``) and against the naive loop (same permutations as ours, column permuted,
   full ``predict_proba_fast``, Brier): medians over ``--repeats`` runs, and ratios. The fast
   result is checked bit for bit against the naive loop (marginal and conditional, seed 0).
   ``--no-kernel`` sets ``GRASPFORGE_NO_KERNEL=1`` (numpy predictor for every method);
2. agreement of the marginal importances with scikit-learn's (Spearman of the two vectors;
   the permutations differ, so not equal);
3. ranking stability between two seeds: Spearman of the importance vectors and top-10 overlap,
   for each method.

Usage::

    python bench/bench_cpi.py                       # ~3 min on one core
    python bench/bench_cpi.py --rows 5000 --repeats 1   # quick
    python bench/bench_cpi.py --no-kernel           # numpy predictor (compiled kernel off)
"""
from __future__ import annotations

import argparse
import os
import statistics
import time

import numpy as np
from graspforge.stages.models.balanced_forest import ForestParams, fit_forest, predict_proba_fast
from graspforge.stages.models.stability import (
    conditional_permutation_importance,
    correlation_groups,
    group_strata,
    permutation_indices,
)


def pin(cpu: int = 0) -> str:
    try:
        os.sched_setaffinity(0, {cpu})
        return f"pinned to CPU {cpu}"
    except (AttributeError, OSError):
        return "not pinned (no sched_setaffinity)"


def make_data(n: int, n_families: int, per_family: int, seed: int):
    """Correlated families: x_fr = z_f + s_r·e, s_r = 0.2, 0.4, 0.6, 0.8; y from 5 latents."""
    rng = np.random.default_rng(seed)
    z = rng.standard_normal((n, n_families))
    scales = 0.2 * np.arange(1, per_family + 1)
    X = (z[:, :, None] + scales * rng.standard_normal((n, n_families, per_family)))
    X = X.reshape(n, n_families * per_family).astype(np.float32)
    w = np.zeros(n_families)
    w[:5] = [1.2, -0.9, 0.7, 0.5, -0.4]
    logit = z @ w + 0.6 * z[:, 0] * z[:, 1] - 0.3
    y = (logit + rng.normal(scale=0.8, size=n) > 0).astype(np.int8)
    families = np.repeat([f"fam{f}" for f in range(n_families)], per_family)
    return X, y, families


def wrap(arrays):
    """A minimal scikit-learn classifier whose probabilities are the forest's."""
    from sklearn.base import BaseEstimator, ClassifierMixin

    class ForestEstimator(ClassifierMixin, BaseEstimator):
        def __init__(self, arrays=None):
            self.arrays = arrays

        def fit(self, X, y):
            self.classes_ = np.array([0, 1])
            return self

        def predict_proba(self, X):
            p = predict_proba_fast(self.arrays, X)
            return np.column_stack([1.0 - p, p])

        def predict(self, X):
            return (self.predict_proba(X)[:, 1] >= 0.5).astype(np.int64)

    return ForestEstimator(arrays)


def naive(arrays, X, y, groups, *, n_repeats, seed, conditional, rho):
    """Permute the column (same permutations as ours), predict everything, Brier difference."""
    y = y.astype(np.float64)
    base = np.mean((predict_proba_fast(arrays, X) - y) ** 2)
    out = np.zeros(X.shape[1])
    one = np.zeros(X.shape[0], dtype=np.int64)
    for j in range(X.shape[1]):
        strata = (group_strata(X, np.flatnonzero(groups == groups[j]), j, rho_abs=rho)
                  if conditional else one)
        vals = []
        for r in range(n_repeats):
            perm = permutation_indices(strata, seed=seed, feature=j, repeat=r)
            Xp = X.copy()
            Xp[:, j] = X[perm, j]
            vals.append(np.mean((predict_proba_fast(arrays, Xp) - y) ** 2) - base)
        out[j] = np.mean(vals)
    return out


def spearman(a, b) -> float:
    from scipy.stats import spearmanr

    return float(spearmanr(a, b).statistic)


def top_overlap(a, b, k=10) -> int:
    return len(set(np.argsort(-a)[:k]) & set(np.argsort(-b)[:k]))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--rows", type=int, default=20000, help="fit rows = evaluation rows")
    ap.add_argument("--families", type=int, default=15)
    ap.add_argument("--per-family", type=int, default=4)
    ap.add_argument("--trees", type=int, default=100)
    ap.add_argument("--depth", type=int, default=12)
    ap.add_argument("--n-repeats", type=int, default=5)
    ap.add_argument("--repeats", type=int, default=3, help="timed runs per method (seeds 0..)")
    ap.add_argument("--cpu", type=int, default=0)
    ap.add_argument("--no-kernel", action="store_true",
                    help="numpy predictor (GRASPFORGE_NO_KERNEL=1) for every method")
    a = ap.parse_args()
    from graspforge.stages.models import forest_kernel as _kernel

    if a.no_kernel:
        os.environ[_kernel.ENV_DISABLE] = "1"
        _kernel.reload()
    print(pin(a.cpu), "| predictor:", "compiled kernel" if _kernel.KERNEL is not None
          else f"numpy ({_kernel.LOAD_ERROR})")
    from sklearn.inspection import permutation_importance

    X, y, fam = make_data(2 * a.rows, a.families, a.per_family, seed=0)
    Xf, yf, Xe, ye = X[:a.rows], y[:a.rows], X[a.rows:], y[a.rows:]
    t = time.perf_counter()
    forest = fit_forest(Xf, yf, params=ForestParams(n_trees=a.trees, max_depth=a.depth,
                                                    min_samples_leaf=4),
                        rng=np.random.default_rng(0))
    arrays = forest.arrays
    print(f"data: {a.rows} fit rows, {a.rows} evaluation rows, {X.shape[1]} features; forest "
          f"{arrays.n_trees} trees, {arrays.n_nodes} nodes, depth {arrays.max_depth} "
          f"(fit {time.perf_counter() - t:.1f} s); n_repeats={a.n_repeats}")
    groups, rho = correlation_groups(Xf, fam, threshold=0.8)
    print(f"correlation groups (|rho| > 0.8, same family): {groups.max() + 1}, sizes "
          f"{sorted(np.bincount(groups).tolist(), reverse=True)[:8]} ...")
    t = time.perf_counter()
    predict_proba_fast(arrays, Xe)
    print(f"one predict_proba_fast over the evaluation rows: {time.perf_counter() - t:.3f} s")
    est = wrap(arrays).fit(Xf, yf)

    runs = {"ours marginal": [], "ours conditional": [], "sklearn permutation_importance": [],
            "naive loop marginal": []}
    vals = {k: [] for k in runs}
    for seed in range(max(a.repeats, 2)):
        for name, times in runs.items():
            t = time.perf_counter()
            if name == "ours marginal":
                v, _ = conditional_permutation_importance(arrays, Xe, ye, groups,
                                                          n_repeats=a.n_repeats, seed=seed,
                                                          conditional=False)
            elif name == "ours conditional":
                v, _ = conditional_permutation_importance(arrays, Xe, ye, groups,
                                                          n_repeats=a.n_repeats, seed=seed,
                                                          conditional=True, rho_abs=rho)
            elif name == "naive loop marginal":
                v = naive(arrays, Xe, ye, groups, n_repeats=a.n_repeats, seed=seed,
                          conditional=False, rho=rho)
            else:
                r = permutation_importance(est, Xe, ye, scoring="neg_brier_score",
                                           n_repeats=a.n_repeats, random_state=seed, n_jobs=1)
                v = r.importances_mean
            dt = time.perf_counter() - t
            if seed < a.repeats:
                times.append(dt)
            vals[name].append(np.asarray(v))
            print(f"  seed {seed}: {name:32s} {dt:8.2f} s")
    med = {k: statistics.median(v) for k, v in runs.items()}
    sk = med["sklearn permutation_importance"]
    nv = med["naive loop marginal"]
    print("\nwall time, median of", a.repeats, "runs (one CPU):")
    for k, v in med.items():
        print(f"  {k:32s} {v:8.2f} s   sklearn / this = {sk / v:5.2f}x   naive / this = "
              f"{nv / v:5.2f}x")
    exact_c = np.array_equal(vals["ours conditional"][0],
                             naive(arrays, Xe, ye, groups, n_repeats=a.n_repeats, seed=0,
                                   conditional=True, rho=rho))
    exact_m = np.array_equal(vals["ours marginal"][0], vals["naive loop marginal"][0])
    print(f"\nbit-identical to the naive loop (seed 0): marginal {exact_m}, conditional {exact_c}")
    print("\nagreement of marginal importances, ours vs sklearn (seed 0, different "
          f"permutations): Spearman {spearman(vals['ours marginal'][0], vals['sklearn permutation_importance'][0]):.3f}, "
          f"top-10 overlap {top_overlap(vals['ours marginal'][0], vals['sklearn permutation_importance'][0])}/10")
    print(f"\nranking stability, seed 0 vs seed 1 (each n_repeats={a.n_repeats}):")
    for k, v in vals.items():
        print(f"  {k:32s} Spearman {spearman(v[0], v[1]):.3f}   top-10 overlap "
              f"{top_overlap(v[0], v[1])}/10")
    c = vals["ours conditional"][0]
    m = vals["ours marginal"][0]
    print("\ntop-10 features, marginal:   ", np.argsort(-m)[:10].tolist())
    print("top-10 features, conditional:", np.argsort(-c)[:10].tolist())
    inf = np.arange(5 * a.per_family)
    print(f"share of importance on the 5 informative families: marginal "
          f"{m[inf].clip(0).sum() / m.clip(0).sum():.3f}, conditional "
          f"{c[inf].clip(0).sum() / c.clip(0).sum():.3f}")


if __name__ == "__main__":
    main()
