"""Stability screening (stages/models/stability.py, METHODS C): hand-computed stability, ε and
thresholds, fast CPI against a naive permute-and-predict loop, CPI vs marginal permutation on
constructed copies and surrogates, groups, strata, redundancy order, J(k), latency, provenance."""
import numpy as np
import pyarrow as pa
import pytest
from graspforge.stages.models import cpi as _cpi
from graspforge.stages.models.balanced_forest import ForestParams, fit_forest, predict_proba_fast
from graspforge.stages.models.stability import (
    PROVENANCE_SCHEMA,
    conditional_permutation_importance,
    correlation_groups,
    fit_stability_threshold,
    gate,
    gate_threshold,
    group_strata,
    latency_curve,
    latency_model,
    mutual_information,
    mutual_information_null,
    permutation_indices,
    provenance_table,
    redundancy,
    stability,
    stability_eps,
    subset_search,
)

# --- stability and ε ----------------------------------------------------------------------


def test_constant_feature_is_perfectly_stable():
    reps = np.full((5, 4, 1), 3.7)
    assert stability(reps, eps=[1e-3])[0] == 1.0
    reps0 = np.zeros((5, 4, 1))                      # constant at exactly 0: 0 / (0 + ε)
    assert stability(reps0, eps=[1e-12])[0] == 1.0


def test_stability_by_hand():
    # Row 0 replicas 1, 2, 3, 10: median 2.5, |dev| 1.5 0.5 0.5 7.5 -> MAD 1.0
    # Row 1 replicas 4, 4, 4, 5: median 4, |dev| 0 0 0 1 -> MAD 0
    # Row 2 replicas 2, 2, NaN, 2 (NaN ignored): median 2, MAD 0
    reps = np.array([[1, 2, 3, 10], [4, 4, 4, 5], [2, 2, np.nan, 2]], float)[:, :, None]
    eps = 0.5
    ratios = [1.0 / (2.5 + eps), 0.0, 0.0]
    assert stability(reps, eps=[eps])[0] == pytest.approx(1 - np.median(ratios))
    # Rows with fewer than 2 finite replicas are ignored: row 2 drops out, median of 2 ratios.
    reps[2, :3, 0] = np.nan
    assert stability(reps, eps=[eps])[0] == pytest.approx(1 - np.mean(ratios[:2]))


def test_sign_flipping_feature_has_low_stability():
    rng = np.random.default_rng(0)
    v = rng.uniform(0.5, 2.0, size=200)
    flips = np.stack([v, -v, v, -v], axis=1)[:, :, None]          # median 0, MAD |v|
    steady = (v[:, None] * rng.uniform(0.98, 1.02, size=(200, 4)))[:, :, None]
    reps = np.concatenate([flips, steady], axis=2)
    eps = stability_eps(v[:, None].repeat(2, axis=1))
    S = stability(reps, eps=eps)
    assert S[0] < 0.0 and S[1] > 0.9
    assert S[0] < fit_stability_threshold(S) <= S[1]


def test_stability_row_chunks_do_not_change_the_result(monkeypatch):
    from graspforge.stages.models import stability as stability_module

    rng = np.random.default_rng(1)
    reps = rng.normal(1.0, 0.3, size=(50, 5, 3))
    reps[rng.random(reps.shape) < 0.1] = np.nan
    whole = stability(reps, eps=[0.1, 0.1, 0.1])
    monkeypatch.setattr(stability_module, "_STABILITY_CHUNK", 7 * 5 * 3)        # 7-row chunks
    assert np.array_equal(stability(reps, eps=[0.1, 0.1, 0.1]), whole)


def test_eps_by_hand_and_keeps_zero_centred_feature_finite():
    # Column 0: -2 -1 0 1 2: median 0, MAD 1 -> eps = 0.1 * 1.4826.
    # Column 1: 0 0 0 0 5: MAD 0, mean |dev| = 1 -> eps = 0.1 * 1.2533.
    # Column 2: constant 7 -> eps = max(1e-12, 7e-9).
    X = np.array([[-2, 0, 7], [-1, 0, 7], [0, 0, 7], [1, 0, 7], [2, 5, 7]], float)
    assert stability_eps(X) == pytest.approx([0.14826, 0.12533, 7e-9])
    # Replicas -a, 0, +a around a zero-centred candidate: median 0, MAD a. Without ε the ratio
    # would be a / 0 = inf for every row.
    a = np.array([0.01, 0.02, 0.03, 0.04, 0.05])
    reps = np.stack([-a, np.zeros(5), a], axis=1)[:, :, None]
    S = stability(reps, eps=stability_eps(X[:, :1]))
    assert np.isfinite(S[0])
    assert S[0] == pytest.approx(1 - 0.03 / 0.14826)


def test_stability_threshold_otsu_and_band():
    # Two clusters 0.55..0.6 and 0.8..0.85: cut between 0.6 and 0.8 -> 0.7.
    S = np.array([0.55, 0.58, 0.6, 0.8, 0.82, 0.85, np.nan])
    assert fit_stability_threshold(S) == pytest.approx(0.7)
    # All-stable pool: Otsu would cut between 0.95 and 0.99; the band caps it at 0.9.
    assert fit_stability_threshold([0.95, 0.96, 0.99, 0.99]) == 0.9
    # All-unstable: the cut (~0.2) is raised to the 0.5 floor; a single value gives the floor.
    assert fit_stability_threshold([-3.0, 0.1, 0.3, 0.35]) == 0.5
    assert fit_stability_threshold([0.7]) == 0.5


# --- mutual information and the gate ------------------------------------------------------


def test_gate_formula_and_threshold():
    G = gate([0.81, -2.0, np.nan, 1.0], [0.04, 0.5, 0.5, 0.0], alpha=0.5, eps=1e-6)
    assert G == pytest.approx([np.sqrt(0.81 * (0.04 + 1e-6)), 0.0, 0.0, np.sqrt(1e-6)])
    thr = gate_threshold(0.64, np.array([[0.0, 0.01], [0.02, 0.09]]), quantile=1.0)
    assert thr == pytest.approx(np.sqrt(0.64 * (0.09 + 1e-6)))
    # A perfectly stable constant feature fails; a slightly unstable, informative one passes.
    assert G[3] < thr
    assert gate([0.6], [0.2])[0] > thr


def test_mutual_information_ranks_and_null():
    rng = np.random.default_rng(3)
    n = 1500
    y = rng.integers(0, 2, n)
    X = np.column_stack([y + 0.3 * rng.standard_normal(n), rng.standard_normal(n),
                         np.full(n, 2.0)])
    X[::10, 0] = np.nan                                 # imputed with the column median
    mi = mutual_information(X, y, seed=0)
    assert mi.shape == (3,)
    assert mi[0] > 0.3 and mi[1] < 0.02 and mi[2] < 0.02
    assert np.array_equal(mi, mutual_information(X, y, seed=0))        # seeded
    null = mutual_information_null(X, y, seed=0, n_permutations=2)
    assert null.shape == (2, 3) and null.max() < 0.03


# --- correlation groups and strata --------------------------------------------------------


def test_correlation_groups_respect_families_and_chain():
    rng = np.random.default_rng(4)
    n = 2000
    z, w = rng.standard_normal(n), rng.standard_normal(n)
    X = np.column_stack([
        z,                                   # 0 g
        z + 0.1 * rng.standard_normal(n),    # 1 g  (with 0)
        rng.standard_normal(n),              # 2 g  alone
        z + 0.1 * rng.standard_normal(n),    # 3 a  correlated with 0 but another family
        w,                                   # 4 a  chain 4-5-6: |rho| 4-5, 5-6 ~ 0.85,
        w + 0.6 * rng.standard_normal(n),    # 5 a  4-6 ~ 0.75 < 0.8
        np.zeros(n),                         # 6 a  (filled below)
    ])
    X[:, 6] = X[:, 5] + 0.6 * rng.standard_normal(n)
    fam = np.array(["g", "g", "g", "a", "a", "a", "a"])
    gid, rho = correlation_groups(X, fam, threshold=0.8)
    assert rho.shape == (7, 7) and np.allclose(np.diag(rho), 1.0)
    assert rho[0, 3] > 0.95 and rho[4, 6] < 0.8 < min(rho[4, 5], rho[5, 6])
    assert list(gid) == [0, 0, 1, 2, 3, 3, 3]


def test_strata_singleton_and_pair_by_hand():
    X = np.column_stack([np.arange(8.0), np.arange(8.0)[::-1], np.zeros(8)])
    assert np.array_equal(group_strata(X, [0], 0), np.zeros(8))
    assert np.array_equal(group_strata(X, [2], 2), np.zeros(8))
    # Partner 1 holds 7..0; quartile edges 1.75, 3.5, 5.25 -> bins 3 3 2 2 1 1 0 0.
    assert list(group_strata(X, [0, 1], 0, n_bins=4)) == [3, 3, 2, 2, 1, 1, 0, 0]
    # Two partners: joint code, renumbered.
    Y = np.column_stack([np.zeros(8), [0, 0, 0, 0, 1, 1, 1, 1], [0, 1, 0, 1, 0, 1, 0, 1]])
    s = group_strata(Y, [0, 1, 2], 0, n_bins=2)
    assert list(s) == [0, 1, 0, 1, 2, 3, 2, 3]


def test_strata_cap_partners_by_correlation():
    rng = np.random.default_rng(5)
    z = rng.standard_normal(400)
    X = np.column_stack([z, z + 0.1 * rng.standard_normal(400), rng.standard_normal(400),
                         z + 0.5 * rng.standard_normal(400)])
    capped = group_strata(X, [0, 1, 2, 3], 0, n_bins=4, max_partners=1)
    assert np.array_equal(capped, group_strata(X, [0, 1], 0, n_bins=4))


def test_permutation_stays_within_strata():
    strata = np.array([0, 1, 0, 2, 1, 0, 2, 2, 1, 0])
    perm = permutation_indices(strata, seed=1, feature=3, repeat=0)
    assert sorted(perm) == list(range(10))
    assert np.array_equal(strata[perm], strata)
    assert np.array_equal(perm, permutation_indices(strata, seed=1, feature=3, repeat=0))
    assert not np.array_equal(perm, permutation_indices(strata, seed=1, feature=3, repeat=1))


# --- conditional permutation importance ---------------------------------------------------

SMALL = ForestParams(n_trees=50, max_depth=8, min_samples_leaf=2)


def _loss(y, p, loss):
    if loss == "brier":
        return np.mean((p - y) ** 2)
    q = np.clip(p, 1e-15, 1 - 1e-15)
    return -np.mean(y * np.log(q) + (1 - y) * np.log(1 - q))


def naive_cpi(arrays, X, y, groups, *, n_repeats, seed, conditional, loss, n_bins=4):
    """Permute the column, predict the whole matrix, take the loss difference."""
    y = np.asarray(y, float)
    base = _loss(y, predict_proba_fast(arrays, X), loss)
    d = X.shape[1]
    mean, std = np.zeros(d), np.zeros(d)
    for j in range(d):
        if conditional:
            strata = group_strata(X, np.flatnonzero(groups == groups[j]), j, n_bins=n_bins)
        else:
            strata = np.zeros(X.shape[0], dtype=int)
        vals = []
        for r in range(n_repeats):
            perm = permutation_indices(strata, seed=seed, feature=j, repeat=r)
            Xp = X.copy()
            Xp[:, j] = X[perm, j]
            vals.append(_loss(y, predict_proba_fast(arrays, Xp), loss) - base)
        mean[j], std[j] = np.mean(vals), np.std(vals)
    return mean, std


def _mixed_data(seed, n):
    rng = np.random.default_rng(seed)
    X = rng.standard_normal((n, 7))
    X[:, 1] = X[:, 0] + 0.3 * rng.standard_normal(n)
    X[:, 4] = X[:, 3] + 0.5 * rng.standard_normal(n)
    X[:, 6] = 1.5                                        # constant: no tree can split on it
    y = (X[:, 0] + 0.7 * X[:, 2] - 0.5 * X[:, 3] + 0.4 * rng.standard_normal(n) > 0.2)
    return X, y.astype(int), np.array([0, 0, 1, 2, 2, 3, 4])


@pytest.fixture(scope="module")
def mixed_forest():
    X, y, groups = _mixed_data(0, 3000)
    forest = fit_forest(X[:2000], y[:2000], params=SMALL, rng=np.random.default_rng(1))
    return forest, X[2000:], y[2000:], groups


@pytest.mark.parametrize("conditional", [True, False])
@pytest.mark.parametrize("loss", ["brier", "log_loss"])
def test_fast_cpi_equals_naive_exactly(mixed_forest, conditional, loss):
    forest, X, y, groups = mixed_forest
    got = conditional_permutation_importance(forest.arrays, X, y, groups, n_repeats=3, seed=7,
                                             conditional=conditional, loss=loss)
    want = naive_cpi(forest.arrays, X, y, groups, n_repeats=3, seed=7,
                     conditional=conditional, loss=loss)
    assert np.array_equal(got[0], want[0]) and np.array_equal(got[1], want[1])
    assert got[0][0] > 0.01                                # the test is not vacuous


def test_fast_cpi_exact_with_small_chunks_and_few_rows(mixed_forest, monkeypatch):
    """Row chunks, feature batches and the < 256-row single-pass predictor path."""
    forest, X, y, groups = mixed_forest
    monkeypatch.setattr(_cpi, "_PATH_ENTRIES", 50 * 8 * 37)       # 37-row chunks
    monkeypatch.setattr(_cpi, "_PRED_BYTES", 2 * 1000 * 8 * 2)    # 2 features per batch
    got = conditional_permutation_importance(forest.arrays, X, y, groups, n_repeats=2, seed=3)
    want = naive_cpi(forest.arrays, X, y, groups, n_repeats=2, seed=3, conditional=True,
                     loss="brier")
    assert np.array_equal(got[0], want[0]) and np.array_equal(got[1], want[1])
    few = slice(0, 150)
    got = conditional_permutation_importance(forest.arrays, X[few], y[few], groups,
                                             n_repeats=2, seed=3, conditional=False)
    want = naive_cpi(forest.arrays, X[few], y[few], groups, n_repeats=2, seed=3,
                     conditional=False, loss="brier")
    assert np.array_equal(got[0], want[0])


def test_fast_cpi_exact_with_many_tree_groups(monkeypatch):
    """The predictor sums tree groups separately; the fast path must follow that order."""
    from graspforge.stages.models import forest_arrays as _forest_arrays

    monkeypatch.setattr(_forest_arrays, "_NODES_PER_GROUP", 400)
    X, y, groups = _mixed_data(1, 1600)
    forest = fit_forest(X[:1000], y[:1000], params=SMALL, rng=np.random.default_rng(2))
    assert len(_forest_arrays._tree_groups(forest.arrays)) > 5
    got = conditional_permutation_importance(forest.arrays, X[1000:], y[1000:], groups,
                                             n_repeats=2, seed=5)
    want = naive_cpi(forest.arrays, X[1000:], y[1000:], groups, n_repeats=2, seed=5,
                     conditional=True, loss="brier")
    assert np.array_equal(got[0], want[0]) and np.array_equal(got[1], want[1])


def test_subtree_feature_bits_by_recursion(mixed_forest):
    a = mixed_forest[0].arrays
    bits = _cpi.subtree_feature_bits(a)

    def below(m):
        if a.left[m] == m:
            return set()
        return {int(a.feature[m])} | below(int(a.left[m])) | below(int(a.right[m]))

    for m in range(0, a.n_nodes, 7):
        got = {j for j in range(a.n_features) if int(bits[m, j // 64]) >> (j % 64) & 1}
        assert got == below(m)


def test_unused_feature_gets_exactly_zero_and_subsets_agree(mixed_forest):
    forest, X, y, groups = mixed_forest
    internal = forest.arrays.left != np.arange(forest.arrays.n_nodes)
    assert 6 not in set(forest.arrays.feature[internal])              # never split on
    mean, std = conditional_permutation_importance(forest.arrays, X, y, groups, n_repeats=2,
                                                   seed=11)
    assert mean[6] == 0.0 and std[6] == 0.0
    part = conditional_permutation_importance(forest.arrays, X, y, groups, n_repeats=2,
                                              seed=11, features=[4, 0])
    assert part[0][0] == mean[0] and part[0][4] == mean[4]
    assert np.isnan(part[0][[1, 2, 3, 5, 6]]).all()


def _copy_data(seed, n=6000):
    """y depends on x0 only (with label noise); x1 = x0 + 0.2·noise (same group); 4 noise."""
    rng = np.random.default_rng(seed)
    X = rng.standard_normal((n, 6))
    X[:, 1] = X[:, 0] + 0.2 * rng.standard_normal(n)
    y = (X[:, 0] + 0.3 * rng.standard_normal(n) > 0.3).astype(int)
    return X, y, np.array([0, 0, 1, 2, 3, 4])


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_cpi_separates_feature_from_its_copy_where_marginal_cannot(seed):
    # max_features=1: each node is offered one random feature, so the forest leans on the
    # copy about as often as on x0 -- the regime where marginal permutation credits both.
    X, y, groups = _copy_data(seed)
    params = ForestParams(n_trees=50, max_depth=8, max_features=1)
    forest = fit_forest(X[:3000], y[:3000], params=params, rng=np.random.default_rng(seed))
    Xe, ye = X[3000:], y[3000:]
    marg, _ = conditional_permutation_importance(forest.arrays, Xe, ye, groups, n_repeats=5,
                                                 seed=seed, conditional=False)
    cond, _ = conditional_permutation_importance(forest.arrays, Xe, ye, groups, n_repeats=5,
                                                 seed=seed, n_bins=8)
    noise_m, noise_c = np.abs(marg[2:]).max(), np.abs(cond[2:]).max()
    # Marginal: the copy carries a large share of x0's importance (0.27-0.7 over seeds 0-14),
    # far above noise.
    assert marg[1] > 0.2 * marg[0] and marg[1] > 10 * noise_m
    # Conditional: x0 far above noise, the copy down near it.
    assert cond[0] > 10 * noise_c
    assert cond[1] < 0.15 * cond[0]
    assert cond[1] / cond[0] < 0.3 * (marg[1] / marg[0])


@pytest.mark.parametrize("seed", [0, 1])
def test_feature_informative_only_through_partner(seed):
    # y depends on x3 only; x2 = x3 + 0.5·noise (rho ~ 0.9, same group) has real MI with y
    # and marginal importance, but no information beyond x3: its CPI is near noise level.
    rng = np.random.default_rng(100 + seed)
    n = 6000
    X = rng.standard_normal((n, 5))
    X[:, 2] = X[:, 3] + 0.5 * rng.standard_normal(n)
    y = (X[:, 3] + 0.3 * rng.standard_normal(n) > 0.0).astype(int)
    groups = np.array([0, 1, 2, 2, 3])
    forest = fit_forest(X[:3000], y[:3000], params=SMALL, rng=np.random.default_rng(seed))
    Xe, ye = X[3000:], y[3000:]
    mi = mutual_information(X[:3000], y[:3000], seed=0)
    assert mi[2] > 0.1 > max(mi[0], mi[1], mi[4])
    marg, _ = conditional_permutation_importance(forest.arrays, Xe, ye, groups, n_repeats=5,
                                                 seed=seed, conditional=False)
    cond, _ = conditional_permutation_importance(forest.arrays, Xe, ye, groups, n_repeats=5,
                                                 seed=seed, n_bins=8)
    noise_m = np.abs(marg[[0, 1, 4]]).max()
    assert marg[2] > 2 * noise_m
    assert cond[3] > 0.02
    assert abs(cond[2]) < 0.05 * cond[3]


# --- redundancy, subset size, latency ------------------------------------------------------


def test_redundancy_greedy_by_hand():
    cpi = np.array([1.0, 0.8, 0.5, np.nan])
    rho = np.array([[1, 0.99, 0.1, 0], [0.99, 1, 0.2, 0], [0.1, 0.2, 1, 0], [0, 0, 0, 1]])
    R, order = redundancy(cpi, rho, lam=1.0)
    # Step 1: 0 (R = 1). Step 2: R1 = 0.8/1.99 = 0.402, R2 = 0.5/1.1 = 0.4545 -> 2.
    # Step 3: R1 = 0.8 / (1 + max(0.99, 0.2)) = 0.402. NaN last.
    assert list(order) == [0, 2, 1, 3]
    assert R[:3] == pytest.approx([1.0, 0.8 / 1.99, 0.5 / 1.1])
    assert np.isnan(R[3])
    # lambda = 0: plain CPI order; negative CPI is not penalised.
    _, order0 = redundancy(np.array([0.2, -0.1, 0.3]), np.ones((3, 3)), lam=0.0)
    assert list(order0) == [2, 0, 1]
    R1, _ = redundancy(np.array([0.2, -0.1, 0.3]), np.ones((3, 3)), lam=1.0)
    assert R1 == pytest.approx([0.1, -0.1, 0.3])


def test_subset_search_minimiser_and_ties():
    k = np.array([1, 2, 4, 8])
    e = np.array([0.30, 0.15, 0.12, 0.11])
    t = np.array([1.0, 2.0, 3.0, 8.0])
    k_star, J = subset_search(e, t, k, 8, beta=0.1, gamma=0.05)
    # J = e + 0.1 t/8 + 0.05 k/8
    assert J == pytest.approx([0.31875, 0.1875, 0.1825, 0.26])
    assert k_star == 4
    # An exact tie goes to the smaller k; tie_tol widens that.
    k_star, _ = subset_search([0.2, 0.1, 0.1], [1, 1, 1], [1, 2, 3], 3, beta=0.0, gamma=0.0)
    assert k_star == 2
    k_star, _ = subset_search(e, t, k, 8, beta=0.1, gamma=0.05, tie_tol=0.006)
    assert k_star == 2


def test_latency_model_and_curve():
    secs = {"a": 0.010, "d": 0.004, "g": 0.006, "r": 0.020}
    shared = {"depth_integrals": (0.030, {"d", "g", "q", "r"})}
    assert latency_model(secs, ["a", "a"], 0.002) == pytest.approx(0.012)
    assert latency_model(secs, ["d", "g"], 0.002, shared=shared) == pytest.approx(0.042)
    fg = np.array(["g", "a", "g", "r"])
    T = latency_curve([2, 0, 1, 3], fg, [1, 2, 3, 4], secs, [0.001, 0.001, 0.002, 0.002])
    assert T == pytest.approx([0.007, 0.007, 0.018, 0.038])


# --- provenance ---------------------------------------------------------------------------


def test_provenance_reasons():
    d = 7
    S = np.array([0.2, 0.95, 0.95, 0.95, 0.95, 0.95, np.nan])
    G = np.array([0.0, 0.001, 0.3, 0.3, 0.3, 0.3, 0.0])
    cpi = np.array([np.nan, np.nan, 0.05, 0.04, 0.01, 0.001, np.nan])
    rho = np.eye(d)
    rho[2, 3] = rho[3, 2] = 0.95    # 3 duplicates 2: with lam 4, R3 = 0.04/4.8 < R4 = 0.01
    t = provenance_table([f"f{i}" for i in range(d)], ["g"] * d, stability=S,
                         eps=np.full(d, 0.1), stability_threshold=0.7, mi=np.full(d, 0.1),
                         gate=G, gate_threshold=0.01, group_id=np.arange(d), cpi_mean=cpi,
                         cpi_std=np.zeros(d), rho_abs=rho, k_star=2, lam=4.0)
    assert t.schema.equals(PROVENANCE_SCHEMA)
    assert t.column("reason").to_pylist() == ["unstable", "gate", "selected", "redundant",
                                              "selected", "beyond_k", "unstable"]
    assert t.column("rank").to_pylist() == [None, None, 0, 2, 1, 3, None]
    assert t.column("cpi_rank").to_pylist() == [None, None, 0, 1, 2, 3, None]
    assert t.column("redundant_with").to_pylist()[3] == 2
    assert t.column("selected").to_pylist() == [False, False, True, False, True, False, False]
    assert isinstance(t, pa.Table) and t.num_rows == d
