"""Nested-fold feature selection (stages/models/screening.py, METHODS C) on synthetic data with known
structure: an informative feature, a noisy copy of it, an unstable informative feature, stable
noise; stability / gate / redundancy reasons, the ablations, the latency term, J(k) and T_inf
recomputed by hand, determinism under another map."""
import json
import pickle

import numpy as np
import pyarrow as pa
import pytest
from graspforge.stages.common.errors import BadInput
from graspforge.stages.models.stability import PROVENANCE_SCHEMA
from graspforge.stages.models.screening import (
    SelectionParams,
    SelectionResult,
    balanced_error,
    select_features,
)

N_SCENES, PER_SCENE, B = 12, 40, 5


def _base(seed):
    rng = np.random.default_rng(seed)
    n = N_SCENES * PER_SCENE
    groups = np.repeat([f"scene{i:02d}" for i in range(N_SCENES)], PER_SCENE)
    return rng, n, groups


def _replicas(rng, X, noisy=(), noise=3.0):
    """Stable replicas (1 % jitter) except the ``noisy`` columns (large replica noise)."""
    n, d = X.shape
    R = X[:, None, :] + 0.01 * rng.normal(size=(n, B, d))
    for j in noisy:
        R[:, :, j] = X[:, None, j] + noise * rng.normal(size=(n, B))
    return R.astype(np.float32)


def structured(seed=0):
    """x0 informative, x1 = x0 + noise (same family), x2 informative but unstable, x3..x7 noise."""
    rng, n, groups = _base(seed)
    X = rng.normal(size=(n, 8))
    y = (X[:, 0] + 0.1 * rng.normal(size=n) > 0).astype(np.int64)
    X[:, 1] = X[:, 0] + 0.3 * rng.normal(size=n)
    X[:, 2] = X[:, 0] + 0.5 * rng.normal(size=n)
    X[rng.random(X.shape) < 0.02] = np.nan                   # some missing descriptors
    X = X.astype(np.float32)
    R = _replicas(rng, np.nan_to_num(X), noisy=(2,))
    hard = (y == 0) & (rng.random(n) < 0.3)
    names = [f"x{j}" for j in range(8)]
    families = ["g", "g", "d", "q", "a", "r", "a", "q"]
    return {"X": X, "y": y, "hard": hard, "groups": groups, "replicas": R, "names": names,
            "families": families}


def latency_data(seed=1):
    """x0 (cheap group a) strong, x1 (expensive group r) weaker but needed, x2..x7 noise in a."""
    rng, n, groups = _base(seed)
    X = rng.normal(size=(n, 8))
    y = (X[:, 0] + 0.6 * X[:, 1] + 0.15 * rng.normal(size=n) > 0).astype(np.int64)
    X = X.astype(np.float32)
    R = _replicas(rng, X)
    hard = np.zeros(n, dtype=bool)
    names = [f"x{j}" for j in range(8)]
    families = ["a", "r", "a", "a", "a", "a", "a", "a"]
    return {"X": X, "y": y, "hard": hard, "groups": groups, "replicas": R, "names": names,
            "families": families}


_KEEP = object()


def run(data, seed=0, map=None, replicas=_KEEP, **kw):
    params = SelectionParams(**kw)
    extra = {} if map is None else {"map": map}
    reps = data["replicas"] if replicas is _KEEP else replicas
    return select_features(data["X"], data["y"], data["hard"], data["groups"], reps,
                           names=data["names"], families=data["families"], params=params,
                           seed=seed, **extra)


def reasons(res: SelectionResult):
    return res.provenance.column("reason").cast(pa.string()).to_pylist()


def column(res, name):
    return res.provenance.column(name).to_pylist()


@pytest.fixture(scope="module")
def sdata():
    return structured()


@pytest.fixture(scope="module")
def sres(sdata):
    return run(sdata, seed=3)


# --- structure ------------------------------------------------------------------------------


def test_reasons_follow_the_constructed_structure(sres):
    r = reasons(sres)
    assert r[0] == "selected"
    assert int(sres.selected[0]) == 0                    # the informative feature comes first
    assert r[2] == "unstable"                            # large replica noise
    assert r[3] in ("gate", "beyond_k")                  # stable pure noise
    S = column(sres, "stability")
    assert S[2] < 0.5 and min(S[j] for j in (0, 1, 3, 4, 5, 6, 7)) > 0.9


def test_noisy_copy_ranks_below_the_original_and_is_penalised(sres):
    rank = column(sres, "rank")
    assert rank[1] is not None and rank[1] > rank[0]
    gid = column(sres, "group_id")
    assert gid[0] == gid[1]                              # same family, |rho| ~ 0.95
    assert column(sres, "redundant_with")[1] == 0
    assert column(sres, "max_rho_above")[1] > 0.8
    R, cpi = column(sres, "redundancy")[1], column(sres, "cpi_mean")[1]
    if cpi > 0:
        assert R < cpi


def test_provenance_shape_and_selection_consistency(sres, sdata):
    prov = sres.provenance
    assert prov.schema.equals(PROVENANCE_SCHEMA)
    assert prov.num_rows == len(sdata["names"])
    assert column(sres, "feature_index") == list(range(8))
    assert column(sres, "name") == sdata["names"]
    r = reasons(sres)
    assert set(r) <= {"unstable", "gate", "redundant", "beyond_k", "selected"}
    assert r.count("selected") == sres.k_star == len(sres.selected)
    assert sorted(np.flatnonzero(column(sres, "selected")).tolist()) == sorted(sres.selected.tolist())
    # selection order = provenance R order
    rank = column(sres, "rank")
    assert [rank[j] for j in sres.selected] == list(range(sres.k_star))
    assert sres.selected.dtype == np.int64
    assert all(k == sres.k_star for k in column(sres, "k_star"))


def test_curve_aligned_with_clipped_grid(sres):
    p = sum(x not in ("unstable", "gate") for x in reasons(sres))
    grid = SelectionParams().k_grid
    want = sorted({min(k, p) for k in grid} | {p})
    c = sres.curve
    assert set(c) == {"k", "e_val", "e_val_std", "t_inf", "j"}
    assert c["k"].tolist() == want
    for key in ("e_val", "e_val_std", "t_inf", "j"):
        assert c[key].shape == (len(want),)
        assert np.isfinite(c[key]).all()
    assert ((c["e_val"] >= 0) & (c["e_val"] <= 1)).all()


def test_j_recomputed_by_hand(sres):
    prm = SelectionParams()
    c = sres.curve
    k = c["k"].astype(float)
    p = k.max()
    J = c["e_val"] + prm.beta * c["t_inf"] / c["t_inf"][k == p][0] + prm.gamma * k / p
    np.testing.assert_allclose(c["j"], J, rtol=1e-12, atol=1e-15)
    assert sres.k_star == int(c["k"][np.flatnonzero(J == J.min())[0]])


def test_info_counts(sres, sdata):
    fam = np.array(sdata["families"])
    r = np.array(reasons(sres))
    counts = sres.info["counts"]
    for g in set(fam):
        assert counts["initial"][g] == int(np.sum(fam == g))
        assert counts["stable"][g] == int(np.sum((fam == g) & (r != "unstable")))
        assert counts["gated"][g] == int(np.sum((fam == g) & ~np.isin(r, ["unstable", "gate"])))
        assert counts["selected"][g] == int(np.sum((fam == g) & (r == "selected")))
    assert sres.info["replicas"] is True


# --- ablations -------------------------------------------------------------------------------


def test_no_stability_filter_keeps_the_unstable_feature_in_the_pool(sdata):
    res = run(sdata, seed=3, stability_filter=False)
    r = reasons(res)
    assert "unstable" not in r
    assert r[2] != "unstable"
    assert sum(res.info["counts"]["stable"].values()) == 8
    assert 0 in res.selected.tolist()


def test_without_replicas_every_feature_is_stable(sdata):
    res = run(sdata, seed=3, replicas=None)
    assert "unstable" not in reasons(res)
    assert column(res, "stability") == [1.0] * 8
    assert res.info["replicas"] is False and "no replicas" in res.info["stability_source"]


def test_conditional_cpi_smaller_than_marginal_for_the_copy(sdata):
    cond = run(sdata, seed=3, conditional=True)
    marg = run(sdata, seed=3, conditional=False)
    assert column(cond, "cpi_mean")[1] < column(marg, "cpi_mean")[1]


@pytest.mark.parametrize("kw", [{"model": {"n_trees": 60, "max_depth": 12, "balanced_bootstrap": False}},
                                {"conditional": False},
                                {"latency_term": False}, {"lam": 0.0}])
def test_ablations_give_consistent_results(sdata, kw):
    res = run(sdata, seed=3, **kw)
    assert reasons(res).count("selected") == res.k_star >= 1
    assert res.curve["k"][-1] == res.info["n_gated"]


# --- latency term ----------------------------------------------------------------------------

LAT = {"k_grid": (1, 2, 3, 4, 5, 6, 7, 8), "gamma": 0.0,
       "group_seconds": {"a": 0.001, "d": 0.0, "g": 0.0, "q": 0.0, "r": 5.0},
       "prep_seconds": {"geometry": 0.02, "color": 0.001, "depth": 0.5}, "forest_seconds": 0.0002}


@pytest.fixture(scope="module")
def ldata():
    return latency_data()


def test_huge_beta_drops_the_expensive_group(ldata):
    free = run(ldata, seed=5, beta=0.0, **LAT)
    costly = run(ldata, seed=5, beta=100.0, **LAT)
    assert int(free.order[0]) == 0                      # the strong cheap feature leads
    assert 1 in free.selected.tolist()                  # the weaker r feature is needed
    assert 1 not in costly.selected.tolist()
    assert costly.k_star < free.k_star
    def t_at_k_star(res):
        return res.curve["t_inf"][int(np.flatnonzero(res.curve["k"] == res.k_star)[0])]

    assert t_at_k_star(costly) < t_at_k_star(free)
    # latency_term=False is beta = 0 exactly
    off = run(ldata, seed=5, beta=100.0, latency_term=False, **LAT)
    assert off.k_star == free.k_star
    np.testing.assert_array_equal(off.curve["j"], free.curve["j"])


def test_t_inf_by_hand(ldata):
    res = run(ldata, seed=5, beta=1.0, **LAT)
    rank = column(res, "rank")
    ranked = sorted((r, j) for j, r in enumerate(rank) if r is not None)
    order = [j for _, j in ranked]
    assert order == res.order.tolist()
    fam = ldata["families"]
    gs, ps = LAT["group_seconds"], LAT["prep_seconds"]
    prep_of = {"a": "color", "d": "depth", "g": "depth", "q": "depth", "r": "depth"}
    for k, t in zip(res.curve["k"], res.curve["t_inf"]):
        need = {fam[j] for j in order[:k]}
        # the geometry is shared by every group: counted once whatever the groups
        want = sum(gs[g] for g in need) + sum(ps[p] for p in {prep_of[g] for g in need}) \
            + ps["geometry"] + LAT["forest_seconds"]
        assert t == pytest.approx(want, rel=1e-12)


# --- determinism -----------------------------------------------------------------------------


def reverse_pickling_map(fn, items, shared):
    """Runs items last-first, through pickle (as a process pool would), results in item order."""
    fn = pickle.loads(pickle.dumps(fn))
    shared = pickle.loads(pickle.dumps(shared))
    items = list(items)
    out = [None] * len(items)
    for i in reversed(range(len(items))):
        out[i] = fn(shared, *pickle.loads(pickle.dumps(items[i])))
    return out


def test_identical_under_another_map(sdata, sres):
    other = run(sdata, seed=3, map=reverse_pickling_map)
    np.testing.assert_array_equal(other.selected, sres.selected)
    np.testing.assert_array_equal(other.order, sres.order)
    for key in sres.curve:
        np.testing.assert_array_equal(other.curve[key], sres.curve[key])
    assert other.provenance.equals(sres.provenance)
    assert other.gate_threshold == sres.gate_threshold
    assert other.stability_threshold == sres.stability_threshold


def test_seed_changes_the_draws(sdata, sres):
    other = run(sdata, seed=4)
    assert not np.array_equal(other.curve["e_val"], sres.curve["e_val"]) or \
        not other.provenance.equals(sres.provenance)


# --- small pieces and validation ---------------------------------------------------------------


def test_balanced_error_by_hand():
    y = np.array([0, 0, 0, 1])
    p = np.array([0.6, 0.1, 0.2, 0.9])                 # recalls 2/3 and 1
    assert balanced_error(y, p) == pytest.approx(1 - (2 / 3 + 1) / 2)
    assert balanced_error(np.array([1, 1]), np.array([0.4, 0.7])) == pytest.approx(0.5)
    assert balanced_error(y, np.array([0.5, 0.49, 0.0, 0.5])) == pytest.approx(1 - (2 / 3 + 1) / 2)


def test_params_json_roundtrip_and_validation():
    prm = SelectionParams(k_grid=[1, 2, 3])
    assert prm.k_grid == (1, 2, 3)
    d = json.loads(json.dumps(prm.to_json()))
    assert SelectionParams.from_json(d) == prm
    for bad in ({"n_inner": 1}, {"k_grid": ()}, {"k_grid": (0, 2)}, {"gate_alpha": 1.5},
                {"beta": -1.0}, {"group_seconds": {"a": -0.1}}, {"n_repeats": 0},
                {"model": {"n_trees": 0}}, {"rho_threshold": 2.0}, {"forest_seconds": float("nan")}):
        with pytest.raises((ValueError, TypeError)):
            SelectionParams(**bad)


def test_bad_inputs(sdata):
    with pytest.raises(BadInput):
        run(sdata, group_seconds={"a": 0.01})                # no time for g, d, q, r
    one_class = dict(sdata, y=np.zeros_like(sdata["y"]))
    with pytest.raises(BadInput):
        run(one_class)
    with pytest.raises(BadInput):
        run(sdata, replicas=sdata["replicas"][:, :, :5])


def test_all_unstable_falls_back_to_the_most_stable_feature(sdata):
    rng = np.random.default_rng(9)
    reps = _replicas(rng, np.nan_to_num(sdata["X"]), noisy=range(8))
    res = run(sdata, seed=3, replicas=reps)
    assert res.info["fallback"][:1] == ["stability"]
    S = np.array(column(res, "stability"))
    r = reasons(res)
    assert [j for j in range(8) if r[j] != "unstable"] == [int(np.argmax(S))]
    assert res.info["stability_threshold_applied"] == S.max() < res.stability_threshold
    assert res.k_star == 1
