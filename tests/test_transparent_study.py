"""The transparent-object study's pieces (METHODS H4, H5): pooled AUC, the gate, top-1."""
import numpy as np
import pytest

from graspforge.stages.models.transparent_study import (METHODS, _top1, fit_gate, fuse,
                                                        method_columns, pooled_auc)


def _brute_auc(pos, neg):
    """P(pos > neg) + 0.5 P(pos == neg) by enumerating every pair."""
    pos, neg = np.asarray(pos)[:, None], np.asarray(neg)[None, :]
    return float(((pos > neg) + 0.5 * (pos == neg)).mean())


def test_pooled_auc_equals_pairwise_enumeration_on_binned_scores():
    rng = np.random.default_rng(0)
    bins = 50
    wrong = np.minimum((rng.beta(4, 2, 300) * bins).astype(int), bins - 1)
    right = np.minimum((rng.beta(2, 4, 500) * bins).astype(int), bins - 1)
    hw = np.bincount(wrong, minlength=bins)
    hr = np.bincount(right, minlength=bins)
    assert pooled_auc(hw, hr) == pytest.approx(_brute_auc(wrong, right), abs=1e-12)
    # pooling frames is summing histograms
    assert pooled_auc(hw + hw, hr + hr) == pytest.approx(pooled_auc(hw, hr))
    assert np.isnan(pooled_auc(np.zeros(bins), hr))


def test_gate_recovers_a_planted_dependence_on_confidence():
    rng = np.random.default_rng(1)
    n = 4000
    cue = rng.random(n)
    p_app = rng.uniform(0.2, 0.8, n)
    p_geo = rng.uniform(0.05, 0.95, n)
    # truth: where depth is confident the geometry model is right, else the appearance model
    g_true = 1.0 / (1.0 + np.exp(-(-4.0 + 8.0 * cue)))
    y = (rng.random(n) < g_true * p_geo + (1 - g_true) * p_app).astype(int)
    w = fit_gate(p_app, p_geo, cue, y)
    assert w.shape == (3,) and w[2] > 2.0  # the gate opens with confidence
    nll = lambda p: -np.mean(y * np.log(p) + (1 - y) * np.log(1 - p))  # noqa: E731
    w0 = fit_gate(p_app, p_geo, cue, y, constant=True)
    assert w0.shape == (1,)
    assert nll(fuse(p_app, p_geo, cue, w)) < nll(fuse(p_app, p_geo, cue, w0))
    # fuse is a convex mix: between the two models
    f = fuse(p_app, p_geo, cue, w)
    assert np.all(f >= np.minimum(p_app, p_geo) - 1e-12) and np.all(f <= np.maximum(p_app, p_geo) + 1e-12)


def test_top1_matches_a_loop():
    rng = np.random.default_rng(2)
    frame = rng.integers(0, 20, 300)
    prob = np.round(rng.random(300), 1)  # ties
    eligible = rng.random(300) < 0.7
    fc, rows = _top1(prob, frame, eligible)
    for f in np.unique(frame[eligible]):
        cand = np.flatnonzero((frame == f) & eligible)
        best = cand[np.argmax(prob[cand])]  # first of the highest: the lowest row index
        assert rows[list(fc).index(f)] == best
    assert set(fc) == set(np.unique(frame[eligible]))


def test_methods_use_disjoint_and_expected_feature_groups():
    from graspforge.schemas.confidence_descriptors import CONFIDENCE_REGISTRY
    from graspforge.schemas.descriptors import REGISTRY

    groups = np.array([d.group for d in REGISTRY] + [d.group for d in CONFIDENCE_REGISTRY])
    expect = {"rgb_only": "a", "raw_depth": "adgqr", "completed": "afr", "concat": "afrc"}
    for m, gs in expect.items():
        assert set(groups[method_columns(m)["single"]]) == set(gs)
    for m in ("gated", "no_gate"):
        cols = method_columns(m)
        assert set(groups[cols["app"]]) == {"a"} and set(groups[cols["geo"]]) == set("wcr")
    assert set(METHODS) == set(expect) | {"gated", "no_gate"}
