"""Tests of the evaluation statistics (METHODS A5, E).

Expected values come from published worked examples (Newcombe 1998; the Holm example of the
Wikipedia "Holm–Bonferroni method" article), from hand computation written out below, from
scikit-learn, or from brute force written here (itertools enumeration, explicit row resampling,
pairwise sums) — never from the code under test.
"""
from __future__ import annotations

import itertools

import numpy as np
import pytest
from graspforge.stages.models import statistics as st
from graspforge.stages.common.errors import BadInput
from sklearn import metrics as skm

# --------------------------------------------------------------------------------------------
# Wilson
# --------------------------------------------------------------------------------------------

@pytest.mark.parametrize("k, n, low, high", [
    (81, 263, 0.2553, 0.3662),     # Newcombe (1998), Table I, method 3 (score, no CC)
    (15, 148, 0.0624, 0.1605),
    (0, 20, 0.0000, 0.1611),
])
def test_wilson_newcombe_table1(k, n, low, high):
    lo, hi = st.wilson_interval(k, n)
    assert round(lo, 4) == low and round(hi, 4) == high


def test_wilson_vectorised_and_edges():
    lo, hi = st.wilson_interval(np.array([0, 20]), np.array([20, 20]))
    assert lo[0] == 0.0 and hi[1] == 1.0
    assert abs(lo[1] - (1 - hi[0])) < 1e-12            # symmetry k ↔ n − k
    assert all(np.isnan(st.wilson_interval(0, 0)))
    with pytest.raises(BadInput):
        st.wilson_interval(5, 3)


# --------------------------------------------------------------------------------------------
# Holm
# --------------------------------------------------------------------------------------------

def test_holm_published_example():
    # Wikipedia, "Holm–Bonferroni method", example: p = 0.01, 0.04, 0.03, 0.005 at α = 0.05;
    # H1 and H4 are rejected. Adjusted by hand: sorted 0.005·4 = 0.02, 0.01·3 = 0.03,
    # 0.03·2 = 0.06, 0.04·1 = 0.04 → running max 0.06.
    adj = st.holm([0.01, 0.04, 0.03, 0.005])
    np.testing.assert_allclose(adj, [0.03, 0.06, 0.06, 0.02], atol=1e-15)
    assert list(adj <= 0.05) == [True, False, False, True]


def test_holm_hand_cases_and_monotone():
    # sorted 0.01·3 = 0.03, 0.2·2 = 0.4, 0.5·1 = 0.5
    np.testing.assert_allclose(st.holm([0.2, 0.5, 0.01]), [0.4, 0.5, 0.03])
    # 0.6·2 = 1.2 → capped at 1; the running max keeps the larger one at 1
    np.testing.assert_allclose(st.holm([0.7, 0.6]), [1.0, 1.0])
    np.testing.assert_allclose(st.holm([0.3]), [0.3])
    rng = np.random.default_rng(3)
    p = rng.random(12) ** 3
    adj = st.holm(p)
    o = np.argsort(p)
    assert np.all(np.diff(adj[o]) >= 0) and np.all(adj >= p) and np.all(adj <= 1)


# --------------------------------------------------------------------------------------------
# sign-flip test
# --------------------------------------------------------------------------------------------

def _brute_sign_flip(d):
    d = np.asarray(d, dtype=float)
    obs = abs(d.sum())
    tol = 1e-9 * np.abs(d).sum()
    hits = total = 0
    for signs in itertools.product((1.0, -1.0), repeat=d.shape[0]):
        total += 1
        hits += abs(np.dot(signs, d)) >= obs - tol
    return hits / total


@pytest.mark.parametrize("d", [
    [1, 2, 3, 4],
    [3, 3, 3, -3, 0, 0, 1],                     # ties and zeros
    [0, 0, 0],
    [2, -1, 0, 1, 1, 2, 3, -2, 1, 0],           # counts as in papers/002 (0..3 differences)
    [0.5, 0.25, -0.125, 0.75, 0.3, 0.1, 0.2, -0.4, 0.6],
    [1e-3, 2e-3, 3e-3, -1e-3, 5e-3],
])
def test_sign_flip_exact_matches_brute_force(d):
    r = st.sign_flip_test(d)
    assert r.p_value == pytest.approx(_brute_sign_flip(d), abs=1e-15)
    assert r.n_nonzero == int(np.count_nonzero(d))


def test_sign_flip_random_small_inputs():
    rng = np.random.default_rng(11)
    for n in range(1, 11):
        d = rng.integers(-3, 4, size=n).astype(float)
        assert st.sign_flip_test(d).p_value == pytest.approx(_brute_sign_flip(d), abs=1e-15)


def test_sign_flip_all_positive_closed_form():
    # n equal positive differences: only the all-+ and all-− patterns reach |Σ| = n: p = 2/2^n
    r = st.sign_flip_test(np.ones(12))
    assert r.p_value == 2 / 2 ** 12 and r.method == "exact"


def test_sign_flip_monte_carlo_agrees_with_exact():
    rng = np.random.default_rng(5)
    d = rng.normal(0.3, 1.0, size=20)
    exact = st.sign_flip_test(d, method="exact")
    n_mc = 200_000
    mc = st.sign_flip_test(d, method="monte_carlo", n_mc=n_mc, rng=np.random.default_rng(9))
    se = np.sqrt(exact.p_value * (1 - exact.p_value) / n_mc)
    assert mc.method == "monte_carlo" and mc.n_draws == n_mc
    assert abs(mc.p_value - exact.p_value) < 4 * se + 1 / n_mc
    # auto switches to Monte Carlo above max_exact
    assert st.sign_flip_test(d, max_exact=10, rng=np.random.default_rng(0)).method == "monte_carlo"


# --------------------------------------------------------------------------------------------
# metrics
# --------------------------------------------------------------------------------------------

def _data(n=300, seed=0, ties=True):
    rng = np.random.default_rng(seed)
    y = (rng.random(n) < 0.4).astype(float)
    p = np.clip(0.35 * y + 0.65 * rng.random(n), 0, 1)
    if ties:
        p = np.round(p, 1)
    w = rng.uniform(0.2, 3.0, n)
    return y, p, w


def test_auc_against_sklearn():
    for ties in (False, True):
        y, p, w = _data(ties=ties)
        assert st.roc_auc(y, p) == pytest.approx(skm.roc_auc_score(y, p), abs=1e-12)
        assert st.roc_auc(y, p, w) == pytest.approx(skm.roc_auc_score(y, p, sample_weight=w),
                                                    abs=1e-12)
    assert np.isnan(st.roc_auc([1, 1], [0.2, 0.3]))


def _brute_weighted_auc(y, s):
    """Every grasp i a positive of weight y_i and a negative of weight 1 − y_i; all pairs."""
    num = den = 0.0
    for i in range(len(y)):
        for j in range(len(y)):
            wij = y[i] * (1 - y[j])
            den += wij
            num += wij * (1.0 if s[i] > s[j] else 0.5 if s[i] == s[j] else 0.0)
    return num / den


def test_weighted_auc_a5_brute_force():
    rng = np.random.default_rng(2)
    y = rng.integers(0, 101, 40) / 100.0          # PFC from 100 trials
    s = np.round(y + rng.normal(0, 0.3, 40), 1)   # with ties
    assert st.weighted_auc(y, s) == pytest.approx(_brute_weighted_auc(y, s), abs=1e-12)
    # the same as expanding each grasp into a positive and a negative copy (sklearn)
    yy = np.r_[np.ones(40), np.zeros(40)]
    ref = skm.roc_auc_score(yy, np.r_[s, s], sample_weight=np.r_[y, 1 - y])
    assert st.weighted_auc(y, s) == pytest.approx(ref, abs=1e-12)
    # a constant predictor scores 1/2; binary labels give the ordinary AUC
    assert st.weighted_auc(y, np.full(40, 0.3)) == pytest.approx(0.5)
    yb, pb, _ = _data()
    assert st.weighted_auc(yb, pb) == pytest.approx(skm.roc_auc_score(yb, pb), abs=1e-12)


def test_label_metrics_against_sklearn():
    y, p, w = _data(ties=False)
    yh = (p >= 0.5).astype(float)
    for sw in (None, w):
        assert st.accuracy(y, yh, sw) == pytest.approx(skm.accuracy_score(y, yh, sample_weight=sw))
        assert st.precision(y, yh, sw) == pytest.approx(skm.precision_score(y, yh, sample_weight=sw))
        assert st.recall(y, yh, sw) == pytest.approx(skm.recall_score(y, yh, sample_weight=sw))
        assert st.f1(y, yh, sw) == pytest.approx(skm.f1_score(y, yh, sample_weight=sw))
    zeros = np.zeros(5)
    assert st.precision([1, 0, 1, 0, 0], zeros) == 0.0           # sklearn zero_division=0
    assert st.f1([0, 0, 0, 0, 0], zeros, zero_division=1.0) == 1.0


def test_brier_mae_against_sklearn():
    y, p, w = _data(ties=False)
    assert st.brier(y, p, w) == pytest.approx(skm.brier_score_loss(y, p, sample_weight=w))
    assert st.mae(y, p, w) == pytest.approx(skm.mean_absolute_error(y, p, sample_weight=w))


def test_ece_hand_example():
    p = np.array([0.05, 0.15, 0.15, 0.85, 0.95])
    y = np.array([0, 0, 1, 1, 1])
    # equal width, 10 bins: bin0 {0.05|0}: 1/5·0.05; bin1 {0.15,0.15|0,1}: 2/5·|0.5−0.15|;
    # bin8 {0.85|1}: 1/5·0.15; bin9 {0.95|1}: 1/5·0.05 → 0.01 + 0.14 + 0.03 + 0.01 = 0.19
    assert st.ece(y, p) == pytest.approx(0.19, abs=1e-12)
    # equal frequency, 2 bins: median (inverted CDF) 0.15 → (−∞, 0.15] = {0.05, 0.15, 0.15}:
    # 3/5·|1/3 − 0.35/3| = 0.13; (0.15, ∞) = {0.85, 0.95}: 2/5·|1 − 0.9| = 0.04 → 0.17
    assert st.ece(y, p, n_bins=2, strategy="quantile") == pytest.approx(0.17, abs=1e-12)
    # p = 1 falls into the last equal-width bin; p = 0.1 opens bin 1: 1/2·0.1 + 1/2·0 = 0.05
    assert st.ece([0, 1], [0.1, 1.0]) == pytest.approx(0.05)
    # weights act as repeated rows
    assert st.ece(y, p, [1, 2, 1, 1, 1]) == pytest.approx(
        st.ece(np.r_[y, 0], np.r_[p, 0.15]), abs=1e-12)


def _brute_ece_quantile(y, p, n_bins):
    edges = np.quantile(p, np.arange(1, n_bins) / n_bins, method="inverted_cdf")
    b = np.searchsorted(edges, p, side="left")     # bin k: (e_k, e_{k+1}]
    tot = 0.0
    for k in range(n_bins):
        m = b == k
        if m.any():
            tot += m.mean() * abs(y[m].mean() - p[m].mean())
    return tot


def test_ece_quantile_against_numpy_quantile_edges():
    for seed in range(4):
        y, p, _ = _data(n=97, seed=seed, ties=seed % 2 == 0)
        for nb in (3, 10):
            assert st.ece(y, p, n_bins=nb, strategy="quantile") == pytest.approx(
                _brute_ece_quantile(y, p, nb), abs=1e-12)


def test_acceptance_table_hand_example():
    y = np.array([1, 1, 0, 1, 0, 0, 1, 0, 1, 1])
    s = np.array([0.95, 0.85, 0.83, 0.75, 0.72, 0.65, 0.61, 0.55, 0.40, 0.10])
    rows = st.acceptance_table(y, s)
    # ≥ 0.60: 7 accepted, 4 correct; ≥ 0.72: 5 accepted, 3 correct; ≥ 0.82: 3, 2
    assert [(r.n_accepted, r.n_correct) for r in rows] == [(7, 4), (5, 3), (3, 2)]
    assert rows[1].coverage == 0.5 and rows[1].precision == 0.6
    lo, hi = st.wilson_interval(3, 5)
    assert (rows[1].precision_low, rows[1].precision_high) == (lo, hi)
    gated = st.acceptance_table(y, s, thresholds=[0.6], gate=s < 0.9)
    assert (gated[0].n_accepted, gated[0].n_correct) == (6, 3)
    assert np.isnan(st.acceptance_table(y, s, thresholds=[0.99])[0].precision)


# --------------------------------------------------------------------------------------------
# cluster bootstrap
# --------------------------------------------------------------------------------------------

def _clustered(n_clusters=12, seed=0, ties=True):
    rng = np.random.default_rng(seed)
    sizes = rng.integers(3, 12, n_clusters)
    cl = np.repeat(np.arange(n_clusters) * 7 + 100, sizes)     # non-contiguous labels
    perm = rng.permutation(cl.shape[0])                          # rows not grouped by cluster
    cl = cl[perm]
    n = cl.shape[0]
    y = (rng.random(n) < 0.45).astype(float)
    p = np.clip(0.3 * y + 0.7 * rng.random(n), 0, 1)
    if ties:
        p = np.round(p, 1)
    strata = np.where(cl % 3 == 0, "a", np.where(cl % 3 == 1, "b", "c"))
    return y, p, cl, strata, rng.uniform(0.5, 2.0, n)


def _explicit_rows(M_row, ids, cl):
    rows = []
    for c, m in zip(ids, M_row):
        rows.extend(list(np.flatnonzero(cl == c)) * int(m))
    return np.array(rows, dtype=int)


def _slow_metric(name, y, p, w):
    yh = (p >= 0.5).astype(float)
    if name == "accuracy":
        return skm.accuracy_score(y, yh, sample_weight=w)
    if name == "precision":
        return skm.precision_score(y, yh, sample_weight=w, zero_division=0)
    if name == "recall":
        return skm.recall_score(y, yh, sample_weight=w, zero_division=0)
    if name == "f1":
        return skm.f1_score(y, yh, sample_weight=w, zero_division=0)
    if name == "roc_auc":
        return skm.roc_auc_score(y, p, sample_weight=w) if 0 < y.mean() < 1 else np.nan
    if name == "brier":
        return skm.brier_score_loss(y, p, sample_weight=w)
    if name == "mae":
        return skm.mean_absolute_error(y, p, sample_weight=w)
    if name == "ece_uniform":
        w = np.ones_like(y) if w is None else w
        b = np.minimum((p * 10).astype(int), 9)
        return sum(abs(np.sum(w[b == k] * (y[b == k] - p[b == k]))) for k in range(10)) / w.sum()
    if name == "ece_quantile":                  # integer weights: as repeated rows
        rep = np.ones(y.shape[0], dtype=int) if w is None else w.astype(int)
        return _brute_ece_quantile(np.repeat(y, rep), np.repeat(p, rep), 10)
    raise KeyError(name)


@pytest.mark.parametrize("metric", ["accuracy", "precision", "recall", "f1", "roc_auc", "brier",
                                    "mae", "ece_uniform", "ece_quantile"])
@pytest.mark.parametrize("weighted", [False, True])
def test_fast_paths_equal_explicit_resampling(metric, weighted):
    y, p, cl, strata, w = _clustered(seed=1)
    if metric == "ece_quantile":
        w = np.round(w * 2)                       # integer weights 1..4 (brute force repeats rows)
    ids, M = st.cluster_multiplicities(cl, n_resamples=40, rng=np.random.default_rng(4),
                                       strata=strata)
    sw = w if weighted else None
    res = st.cluster_bootstrap(metric, y, p, cl, multiplicities=M, sample_weight=sw)
    slow = []
    for m_row in M:
        r = _explicit_rows(m_row, ids, cl)
        slow.append(_slow_metric(metric, y[r], p[r], None if sw is None else w[r]))
    np.testing.assert_allclose(res.replicates, slow, rtol=1e-10, atol=1e-12)
    full = np.arange(y.shape[0])
    assert res.estimate == pytest.approx(_slow_metric(metric, y[full], p[full],
                                                      None if sw is None else w), abs=1e-12)


def test_weighted_auc_bootstrap_equals_explicit_resampling():
    rng = np.random.default_rng(8)
    _, p, cl, _, _ = _clustered(seed=2)
    y = rng.integers(0, 11, p.shape[0]) / 10.0
    ids, M = st.cluster_multiplicities(cl, n_resamples=25, rng=np.random.default_rng(1))
    res = st.cluster_bootstrap("weighted_auc", y, p, cl, multiplicities=M)
    slow = [_brute_weighted_auc(y[r], p[r]) for r in (_explicit_rows(m, ids, cl) for m in M)]
    np.testing.assert_allclose(res.replicates, slow, rtol=1e-10)


def test_bootstrap_never_splits_a_cluster_and_keeps_strata():
    y, p, cl, strata, _ = _clustered(seed=3)
    seen_rows, seen_w = [], []

    def by_rows(yb, pb):
        seen_rows.append(pb.copy())
        return float(np.mean(yb == (pb >= 0.5)))

    res = st.cluster_bootstrap(by_rows, y, np.arange(y.shape[0]), cl, n_resamples=30,
                               rng=np.random.default_rng(0), strata=strata,
                               return_multiplicities=True)
    M, ids = res.multiplicities, res.cluster_ids
    assert M.shape == (30, ids.shape[0])
    # every resample's rows: each row appears exactly M[b, its cluster] times (whole clusters)
    code = np.searchsorted(ids, cl)
    for b, rows in enumerate(seen_rows[1:]):                       # [0] is the point estimate
        counts = np.bincount(rows, minlength=y.shape[0])
        np.testing.assert_array_equal(counts, M[b, code])
    # strata keep their number of clusters
    s_of = {c: s for c, s in zip(cl, strata)}
    for s in "abc":
        members = np.array([s_of[c] == s for c in ids])
        assert np.all(M[:, members].sum(axis=1) == members.sum())

    def by_weights(yb, pb, wb):
        seen_w.append(wb.copy())
        return 0.0

    st.cluster_bootstrap(by_weights, y, p, cl, multiplicities=M, weights_to_fn=True)
    for b, wb in enumerate(seen_w[1:]):
        np.testing.assert_array_equal(wb, M[b, code])              # constant within clusters


def test_bootstrap_interval_contains_estimate_and_is_deterministic():
    y, p, cl, strata, _ = _clustered(n_clusters=40, seed=4)
    a = st.cluster_bootstrap("accuracy", y, p, cl, n_resamples=300,
                             rng=np.random.default_rng(12), strata=strata)
    b = st.cluster_bootstrap("accuracy", y, p, cl, n_resamples=300,
                             rng=np.random.default_rng(12), strata=strata)
    assert a.low <= a.estimate <= a.high and a.low < a.high
    np.testing.assert_array_equal(a.replicates, b.replicates)
    assert a.estimate == pytest.approx(skm.accuracy_score(y, p >= 0.5))
    lo, hi = np.quantile(a.replicates, [0.025, 0.975])
    assert (a.low, a.high) == (lo, hi)


def test_single_cluster_has_zero_width():
    y, p, _, _, _ = _clustered(seed=5)
    for metric in ("accuracy", "roc_auc", "ece_quantile"):
        r = st.cluster_bootstrap(metric, y, p, np.zeros(y.shape[0]), n_resamples=50,
                                 rng=np.random.default_rng(0))
        assert r.low == r.high == pytest.approx(r.estimate)


def test_bootstrap_undefined_resamples_are_counted():
    # one cluster holds all positives: resamples without it have no AUC
    y = np.r_[np.ones(5), np.zeros(15)]
    p = np.linspace(0, 1, 20)
    cl = np.r_[np.zeros(5), np.repeat([1, 2, 3], 5)]
    r = st.cluster_bootstrap("roc_auc", y, p, cl, n_resamples=200, rng=np.random.default_rng(3),
                             return_multiplicities=True)
    assert r.n_undefined == int(np.sum(r.multiplicities[:, 0] == 0)) > 0
    assert np.isfinite(r.low) and np.isfinite(r.high)


def test_bootstrap_rejects_bad_input():
    y, p, cl, _, _ = _clustered(seed=6)
    with pytest.raises(BadInput):
        st.cluster_bootstrap("nope", y, p, cl, rng=np.random.default_rng(0))
    with pytest.raises(BadInput):
        st.cluster_bootstrap("accuracy", y, p, cl)                 # no rng
    with pytest.raises(BadInput):                                  # a cluster across strata
        st.cluster_multiplicities(cl, rng=np.random.default_rng(0),
                                  strata=np.arange(cl.shape[0]) % 2)


def test_per_cluster():
    ids, m = st.per_cluster([1, 2, 3, 4], ["b", "a", "b", "a"])
    assert list(ids) == ["a", "b"] and list(m) == [3.0, 2.0]
    assert list(st.per_cluster([1, 2, 3, 4], ["b", "a", "b", "a"], reduce="sum")[1]) == [6.0, 4.0]


@pytest.mark.parametrize("metric", ["roc_auc", "weighted_auc", "ece_quantile"])
def test_block_size_does_not_change_replicates(metric, monkeypatch):
    y, p, cl, _, w = _clustered(seed=7)
    if metric == "weighted_auc":
        y = np.round(np.random.default_rng(0).random(y.shape[0]), 1)
    ids, M = st.cluster_multiplicities(cl, n_resamples=30, rng=np.random.default_rng(2))
    big = st.cluster_bootstrap(metric, y, p, cl, multiplicities=M, sample_weight=w).replicates
    monkeypatch.setattr(st, "_CHUNK_ELEMS", 1)                     # one resample per block
    one = st.cluster_bootstrap(metric, y, p, cl, multiplicities=M, sample_weight=w).replicates
    np.testing.assert_allclose(big, one, rtol=1e-12)
    if metric == "ece_quantile":                   # and each equals ece() on the row weights
        code = np.searchsorted(ids, cl)
        ref = [st.ece(y, p, M[b, code] * w, strategy="quantile") for b in range(M.shape[0])]
        np.testing.assert_allclose(one, ref, rtol=1e-12)
