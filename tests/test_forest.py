"""Balanced, calibrated forest (stages/models/balanced_forest.py): hand-counted leaves and OOB weights, fast vs
reference predictor, calibration, bootstrap balance, determinism, artifacts."""
import hashlib
import io
import json

import numpy as np
import pytest
from graspforge.stages.common.errors import BadInput
from graspforge.stages.models.balanced_forest import (
    ArtifactChecksumError,
    ForestParams,
    acceptance,
    apply_calibration,
    calibrate_forest,
    command_score,
    draw_bootstrap,
    export_arrays,
    fit_calibration,
    fit_forest,
    fit_tree,
    fit_tree_on_sample,
    forest_from_files,
    predict_calibrated,
    predict_one_fast,
    predict_proba_fast,
    predict_proba_reference,
    forest_files,
)

# --- a hand-made 8-row dataset, one feature, stumps with fixed bootstrap counts --------------
#   x = 0..7, y = 0 0 0 1 0 1 1 1
X8 = np.arange(8, dtype=np.float32).reshape(-1, 1)
Y8 = np.array([0, 0, 0, 1, 0, 1, 1, 1])
STUMP = ForestParams(n_trees=2, max_depth=1, min_samples_leaf=1, max_features=1,
                     class_weight=None, oob_max_per_class=None)
# Tree 1: counts 2 1 0 1 0 1 2 1 -> in bag: 0,1 (3 negative draws) | 3,5,6,7 (5 positive draws).
# The only pure split is x <= 2 (midpoint of 1 and 3).
#   left  n=3, n_pos=0 -> (0+1)/(3+2) = 1/5;   right n=5, n_pos=5 -> 6/7.
#   OOB rows: 2 (y=0, x=2 -> left, f=1/5), 4 (y=0, x=4 -> right, f=6/7); no OOB positive.
#   balanced Brier = mean over negatives only = (1/25 + 36/49) / 2.
C1 = np.array([2, 1, 0, 1, 0, 1, 2, 1])
B1 = (1 / 25 + 36 / 49) / 2
# Tree 2: counts 1 0 1 2 1 0 1 1 -> in bag 0(-),2(-),3(+,+),4(-),6(+),7(+); 7 draws.
#   Weighted Gini of the candidate splits (x<=1, 2.5, 3.5, 5, 6.5): 0.381, 0.229, 0.476,
#   0.343, 0.429 -> split at 2.5: left {0,2} n=2, n_pos=0 -> 1/4; right n=5, n_pos=4 -> 5/7.
#   OOB rows: 1 (y=0 -> left, f=1/4), 5 (y=1 -> right, f=5/7).
#   balanced Brier = ((1 - 5/7)^2 + (1/4)^2) / 2.
C2 = np.array([1, 0, 1, 2, 1, 0, 1, 1])
B2 = ((2 / 7) ** 2 + (1 / 4) ** 2) / 2


def test_laplace_leaves_and_oob_weight_by_hand():
    _, t1 = fit_tree_on_sample(X8, Y8, C1, params=STUMP, seed=0)
    _, t2 = fit_tree_on_sample(X8, Y8, C2, params=STUMP, seed=0)
    assert t1.threshold[0] == pytest.approx(2.0) and t2.threshold[0] == pytest.approx(2.5)
    l1, r1 = int(t1.left[0]), int(t1.right[0])
    assert (t1.n_boot[l1], t1.n_boot_pos[l1]) == (3, 0)
    assert (t1.n_boot[r1], t1.n_boot_pos[r1]) == (5, 5)
    assert t1.leaf_prob[l1] == pytest.approx(1 / 5)
    assert t1.leaf_prob[r1] == pytest.approx(6 / 7)
    assert t1.n_oob == 2 and t1.oob_brier == pytest.approx(B1)
    assert t1.weight == pytest.approx(1 - B1)
    l2, r2 = int(t2.left[0]), int(t2.right[0])
    assert (t2.n_boot[l2], t2.n_boot_pos[l2]) == (2, 0)
    assert (t2.n_boot[r2], t2.n_boot_pos[r2]) == (5, 4)
    assert t2.leaf_prob[l2] == pytest.approx(1 / 4)
    assert t2.leaf_prob[r2] == pytest.approx(5 / 7)
    assert t2.n_oob == 2 and t2.weight == pytest.approx(1 - B2)

    # p_RF = Σ w_t f_t / Σ w_t on both predictors; x = 2.2 goes right in tree 1, left in tree 2.
    arrays = export_arrays([t1, t2], n_features=1)
    w1, w2 = 1 - B1, 1 - B2
    cases = {2.2: (w1 * 6 / 7 + w2 * 1 / 4) / (w1 + w2),
             0.5: (w1 * 1 / 5 + w2 * 1 / 4) / (w1 + w2),
             6.0: (w1 * 6 / 7 + w2 * 5 / 7) / (w1 + w2),
             2.0: (w1 * 1 / 5 + w2 * 1 / 4) / (w1 + w2)}    # x == threshold goes left
    xs = np.array(list(cases)).reshape(-1, 1)
    np.testing.assert_allclose(predict_proba_fast(arrays, xs), list(cases.values()), rtol=1e-12)
    for x, p in cases.items():
        assert predict_one_fast(arrays, np.array([x])) == pytest.approx(p, rel=1e-12)


def test_plain_fraction_and_equal_weights_when_disabled():
    p = ForestParams(n_trees=1, max_depth=1, min_samples_leaf=1, max_features=1,
                     class_weight=None, laplace=False, oob_weights=False)
    _, t1 = fit_tree_on_sample(X8, Y8, C2, params=p, seed=0)
    assert t1.leaf_prob[t1.right[0]] == pytest.approx(4 / 5)
    assert t1.leaf_prob[t1.left[0]] == 0.0
    assert t1.weight == 1.0


# --- balanced bootstrap --------------------------------------------------------------------


def test_balanced_bootstrap_equal_classes_and_hard_negatives_favoured():
    y = np.r_[np.ones(100, int), np.zeros(900, int)]
    hard = np.zeros(1000, bool)
    hard[100:200] = True                      # 100 hard negatives, 800 easy ones
    params = ForestParams(hard_negative_weight=3.0)
    rng = np.random.default_rng(0)
    tot = np.zeros(1000)
    for _ in range(200):
        c = draw_bootstrap(y, hard, params=params, rng=rng)
        assert c[y == 1].sum() == 100 and c[y == 0].sum() == 100
        tot += c
    # Expected draws per hard negative / per easy one = 3 (weights 3 vs 1).
    ratio = tot[100:200].mean() / tot[200:].mean()
    assert 2.6 < ratio < 3.4
    # Positives are drawn uniformly: each about 200 times (1 per tree).
    assert abs(tot[:100].mean() - 200) < 1e-9
    # Scores in [0, 1] interpolate: h = 0.5 -> weight 2.
    h = np.where(hard, 0.5, 0.0)
    tot2 = sum(draw_bootstrap(y, h, params=params, rng=rng) for _ in range(200))
    assert 1.7 < tot2[100:200].mean() / tot2[200:].mean() < 2.3


def test_each_tree_sees_a_balanced_sample():
    rng = np.random.default_rng(1)
    X = rng.normal(size=(600, 5))
    y = (rng.random(600) < 0.2).astype(int)
    m = min(y.sum(), (1 - y).sum())
    for seed in range(5):
        t = fit_tree(X, y, None, params=ForestParams(n_trees=1, max_depth=6), seed=seed)
        assert t.n_boot.sum() == 2 * m and t.n_boot_pos.sum() == m


def test_unbalanced_ablation_is_an_ordinary_bootstrap():
    y = np.r_[np.ones(50, int), np.zeros(450, int)]
    c = draw_bootstrap(y, None, params=ForestParams(balanced_bootstrap=False),
                       rng=np.random.default_rng(0))
    assert c.sum() == 500


# --- fast predictor against the scikit-learn reference -------------------------------------


def _random_problem(seed, n=800, f=7):
    rng = np.random.default_rng(seed)
    X = rng.normal(size=(n, f))
    y = (X[:, 0] + X[:, 1] * X[:, 2] + rng.normal(scale=0.7, size=n) > 0.3).astype(int)
    hard = (y == 0) & (np.abs(X[:, 0]) < 0.3)
    return X, y, hard


@pytest.mark.parametrize("depth", [1, 3, 8, 18])
def test_fast_predictors_equal_reference(depth):
    X, y, hard = _random_problem(depth)
    params = ForestParams(n_trees=15, max_depth=depth, min_samples_leaf=2)
    forest = fit_forest(X, y, hard, params=params, rng=np.random.default_rng(5),
                        keep_estimators=True)
    rng = np.random.default_rng(10 + depth)
    Xq = rng.normal(scale=1.5, size=(400, X.shape[1]))
    # Inputs on and next to split thresholds (float64, cast like scikit-learn does).
    a = forest.arrays
    internal = np.flatnonzero(a.left != np.arange(a.n_nodes))
    pick = rng.choice(internal, size=200)
    Xb = rng.normal(size=(200, X.shape[1]))
    thr = a.threshold[pick]
    Xb[np.arange(200), a.feature[pick]] = np.where(rng.random(200) < 0.5, thr,
                                                   np.nextafter(thr, np.inf))
    Xq = np.vstack([Xq, Xb])
    ref = predict_proba_reference(forest, Xq)
    fast = predict_proba_fast(a, Xq)
    np.testing.assert_allclose(fast, ref, rtol=0, atol=1e-9)
    one = np.array([predict_one_fast(a, x) for x in Xq])
    np.testing.assert_allclose(one, ref, rtol=0, atol=1e-9)
    # A row's result does not depend on the other rows of the call.
    np.testing.assert_array_equal(np.concatenate([predict_proba_fast(a, Xq[:7]),
                                                  predict_proba_fast(a, Xq[7:])]), fast)


def test_batch_result_independent_of_batch_size_and_tree_grouping(monkeypatch):
    from graspforge.stages.models import forest_arrays as _forest_arrays

    X, y, hard = _random_problem(11, n=600)
    forest = fit_forest(X, y, hard, params=ForestParams(n_trees=12, max_depth=10),
                        rng=np.random.default_rng(0), keep_estimators=True)
    monkeypatch.setattr(_forest_arrays, "_NODES_PER_GROUP", 150)   # several tree groups
    monkeypatch.setattr(_forest_arrays, "_GROUPED_MIN_ROWS", 64)
    forest.arrays._cache.clear()
    Xq = np.random.default_rng(1).normal(size=(300, X.shape[1]))
    full = predict_proba_fast(forest.arrays, Xq)                      # grouped passes
    assert len(forest.arrays._cache["groups"]) > 2
    small = np.concatenate([predict_proba_fast(forest.arrays, Xq[i:i + 10])
                            for i in range(0, 300, 10)])               # one pass
    np.testing.assert_array_equal(full, small)
    np.testing.assert_allclose(full, predict_proba_reference(forest, Xq), rtol=0, atol=1e-9)


def test_predict_rejects_bad_input():
    X, y, hard = _random_problem(0, n=200)
    f = fit_forest(X, y, hard, params=ForestParams(n_trees=2, max_depth=3),
                   rng=np.random.default_rng(0))
    with pytest.raises(BadInput):
        predict_proba_fast(f.arrays, X[:, :3])
    bad = X[:2].copy()
    bad[0, 0] = np.nan
    with pytest.raises(BadInput):
        predict_proba_fast(f.arrays, bad)
    with pytest.raises(BadInput):
        fit_forest(X, np.zeros(200, int), None, params=ForestParams(n_trees=1),
                   rng=np.random.default_rng(0))


# --- calibration, acceptance, command score ------------------------------------------------


def _ece(p, y, bins=10):
    """Equal-width ECE: Σ_b n_b/N · |mean(y_b) - mean(p_b)|."""
    idx = np.minimum((p * bins).astype(int), bins - 1)
    total = 0.0
    for b in range(bins):
        sel = idx == b
        if sel.any():
            total += sel.mean() * abs(y[sel].mean() - p[sel].mean())
    return total


def test_isotonic_calibration_lowers_ece():
    rng = np.random.default_rng(0)
    z = rng.normal(size=40000)
    y = (rng.random(z.size) < 1 / (1 + np.exp(-z))).astype(int)
    score = 1 / (1 + np.exp(-3 * z))              # over-confident
    cal = fit_calibration(score[:20000], y[:20000])
    p_cal = apply_calibration(cal, score[20000:])
    before, after = _ece(score[20000:], y[20000:]), _ece(p_cal, y[20000:])
    assert before > 0.08 and after < 0.02 and after < before / 4
    assert p_cal.min() >= 0 and p_cal.max() <= 1
    # Close to scikit-learn's isotonic step map (it interpolates between its blocks' centroids)
    from sklearn.isotonic import IsotonicRegression

    iso = IsotonicRegression(y_min=0, y_max=1, out_of_bounds="clip").fit(score[:20000],
                                                                          y[:20000])
    q = np.r_[0.0, score[20000:20500], 1.0]
    assert np.mean(np.abs(apply_calibration(cal, q) - iso.predict(q))) < 0.02


def _auc(y, p):
    from sklearn.metrics import roc_auc_score

    return roc_auc_score(y, p)


def test_calibration_keeps_the_raw_ranking_exactly():
    """Isotonic plateaus tie scores (the step map lost AUC); the map must be strictly increasing."""
    rng = np.random.default_rng(3)
    n = 400
    raw = rng.random(n)
    y = (rng.random(n) < 0.2 + 0.5 * raw).astype(int)
    cal = fit_calibration(raw[:150], y[:150])           # few rows: long plateaus
    assert np.all(np.diff(cal.x_thresholds) > 0) and np.all(np.diff(cal.y_thresholds) > 0)
    test = raw[150:]
    p = apply_calibration(cal, test)
    assert np.unique(p).size == np.unique(test).size          # no new ties
    np.testing.assert_array_equal(np.argsort(p, kind="stable"), np.argsort(test, kind="stable"))
    assert _auc(y[150:], p) == _auc(y[150:], test)              # Spearman 1, AUC unchanged
    ends = apply_calibration(cal, np.array([0.0, 1e-9, 1.0 - 1e-9, 1.0]))
    assert np.all(np.diff(ends) > 0) and 0.0 <= ends[0] and ends[-1] <= 1.0
    # the plateau map of plain isotonic regression does tie them (what this guards against)
    from sklearn.isotonic import IsotonicRegression

    iso = IsotonicRegression(y_min=0, y_max=1, out_of_bounds="clip").fit(raw[:150], y[:150])
    assert np.unique(iso.predict(test)).size < np.unique(test).size
    # tie_break=0: the centroid map, flat only outside the first and last centroids
    flat = fit_calibration(raw[:150], y[:150], tie_break=0.0)
    inner = (test > flat.x_thresholds[1]) & (test < flat.x_thresholds[-2])
    assert np.unique(apply_calibration(flat, test[inner])).size == inner.sum()


def test_calibration_of_one_class_or_one_block_still_keeps_ranking():
    raw = np.array([0.1, 0.2, 0.3, 0.6, 0.9])
    for y in (np.zeros(5), np.ones(5), np.array([1, 1, 0, 0, 0])):   # one PAV block each
        p = apply_calibration(fit_calibration(raw, y), raw)
        assert np.all(np.diff(p) > 0) and p.min() >= 0 and p.max() <= 1
        np.testing.assert_allclose(p, y.mean(), atol=1e-5)             # ≈ the block's mean
    with pytest.raises(ValueError):
        fit_calibration(raw, np.zeros(5), tie_break=1.0)


def test_acceptance_and_command_score_by_hand():
    p = ForestParams(tau_p=0.72, tau_c_m=0.008, tau_r=0.0, eta_p=0.5, eta_c=0.3, eta_m=0.2)
    pc = np.array([0.72, 0.71, 0.9, 0.9, 0.9])
    cl = np.array([0.008, 0.02, 0.0079, 0.01, 0.01])
    rc = np.array([0.0, 0.1, 0.1, -0.01, 0.2])
    assert acceptance(pc, cl, rc, params=p).tolist() == [True, False, False, False, True]
    q = command_score([0.8, 0.5], [0.5, 1.0], [0.25, 0.0], params=p)
    np.testing.assert_allclose(q, [0.4 + 0.15 - 0.05, 0.25 + 0.3])


# --- determinism ---------------------------------------------------------------------------


def _same_arrays(a, b):
    sa, sb = a.saved(), b.saved()
    return sa.keys() == sb.keys() and all(np.array_equal(sa[k], sb[k]) for k in sa)


def test_same_seed_same_forest_any_n_jobs():
    X, y, hard = _random_problem(3, n=600)
    params = ForestParams(n_trees=8, max_depth=8)
    f1 = fit_forest(X, y, hard, params=params, rng=np.random.default_rng(42), n_jobs=1)
    f2 = fit_forest(X, y, hard, params=params, rng=np.random.default_rng(42), n_jobs=1)
    f3 = fit_forest(X, y, hard, params=params, rng=np.random.default_rng(42), n_jobs=2)
    f4 = fit_forest(X, y, hard, params=params, rng=np.random.default_rng(43), n_jobs=1)
    assert _same_arrays(f1.arrays, f2.arrays) and _same_arrays(f1.arrays, f3.arrays)
    assert not _same_arrays(f1.arrays, f4.arrays)
    Xq = np.random.default_rng(0).normal(size=(50, X.shape[1]))
    np.testing.assert_array_equal(predict_proba_fast(f1.arrays, Xq),
                                  predict_proba_fast(f3.arrays, Xq))
    # fit_tree is the unit of work: same seed -> same tree.
    t1 = fit_tree(X, y, hard, params=params, seed=7)
    t2 = fit_tree(X, y, hard, params=params, seed=7)
    assert np.array_equal(t1.threshold, t2.threshold) and t1.weight == t2.weight


# --- quality -------------------------------------------------------------------------------


def test_beats_chance_and_calibrated_in_unit_interval():
    from sklearn.metrics import roc_auc_score

    rng = np.random.default_rng(0)
    n = 3000
    X = rng.normal(size=(n, 10))
    y = (X[:, 0] - X[:, 1] + 0.5 * rng.normal(size=n) > 1.0).astype(int)   # ~20 % positive
    tr, va, te = slice(0, 1800), slice(1800, 2400), slice(2400, n)
    forest = fit_forest(X[tr], y[tr], None, params=ForestParams(n_trees=30, max_depth=10),
                        rng=np.random.default_rng(1), n_jobs=2)
    forest = calibrate_forest(forest, X[va], y[va])
    p_raw = predict_proba_fast(forest.arrays, X[te])
    p_cal = predict_calibrated(forest, X[te])
    assert roc_auc_score(y[te], p_raw) > 0.9
    assert p_cal.min() >= 0.0 and p_cal.max() <= 1.0
    assert roc_auc_score(y[te], p_cal) > 0.88      # monotone map: ranking kept (up to ties)


# --- artifacts -----------------------------------------------------------------------------


def test_artifacts_round_trip_without_pickle():
    X, y, hard = _random_problem(4, n=700)
    params = ForestParams(n_trees=6, max_depth=9)
    forest = fit_forest(X[:500], y[:500], hard[:500], params=params,
                        rng=np.random.default_rng(2))
    forest = calibrate_forest(forest, X[500:], y[500:])
    names = [f"d{i}" for i in range(X.shape[1])]
    sel = np.array([3, 9, 11, 20, 21, 40, 41])
    files = forest_files(forest, feature_names=names, selected_indices=sel, seed=2, params=params)
    assert list(files)[-1] == "forest.json"  # written last by the engine
    meta = json.loads(files["forest.json"])
    for f in ("forest.npz", "calibration.npz"):
        assert meta["files"][f] == hashlib.sha256(files[f]).hexdigest()
        with np.load(io.BytesIO(files[f]), allow_pickle=False) as z:
            assert all(z[k].dtype != object for k in z.files)
    assert meta["thresholds"] == {"tau_p": 0.72, "tau_c_m": 0.008, "tau_r": 0.0}
    assert meta["selected_indices"] == sel.tolist() and meta["feature_names"] == names
    art = forest_from_files(files)
    assert art.forest.params == params and art.seed == 2
    np.testing.assert_array_equal(art.selected_indices, sel)
    Xq = np.random.default_rng(9).normal(size=(100, X.shape[1]))
    np.testing.assert_array_equal(predict_calibrated(art.forest, Xq),
                                  predict_calibrated(forest, Xq))
    assert all(predict_one_fast(art.forest.arrays, x) == predict_one_fast(forest.arrays, x)
               for x in Xq[:10])
    # The same forest gives the same bytes.
    again = forest_files(forest, feature_names=names, selected_indices=sel, seed=2)
    assert again == files


def test_corrupted_artifact_is_refused():
    X, y, hard = _random_problem(5, n=300)
    forest = fit_forest(X, y, hard, params=ForestParams(n_trees=2, max_depth=4),
                        rng=np.random.default_rng(0))
    files = forest_files(forest, feature_names=[str(i) for i in range(7)],
                         selected_indices=range(7), seed=0)
    data = bytearray(files["forest.npz"])
    data[len(data) // 2] ^= 0xFF
    files["forest.npz"] = bytes(data)
    with pytest.raises(ArtifactChecksumError, match="sha256"):
        forest_from_files(files)
    del files["calibration.npz"]
    with pytest.raises(ValueError, match="missing calibration.npz"):
        forest_from_files(files)


# --- the scene stage's fold models: calibrated on validation, refitted on train + validation -----


def _scene_tables(n_scenes=12, per=30, seed=0):
    import pyarrow as pa
    from graspforge.schemas.descriptors import REGISTRY

    rng = np.random.default_rng(seed)
    n = n_scenes * per
    cid = np.arange(n, dtype=np.int64) + 1000
    frames = [f"scene_{i // per:03d}" for i in range(n)]
    X = rng.normal(size=(n, len(REGISTRY))).astype(np.float32)
    X[rng.random(X.shape) < 0.02] = np.nan
    y = (X[:, 0] + 0.5 * X[:, 1] + rng.normal(scale=0.7, size=n) > 1.0)
    desc = pa.table({"candidate_id": cid, "frame_id": frames,
                     **{d.name: X[:, j] for j, d in enumerate(REGISTRY)}})
    labels = pa.table({"candidate_id": cid, "frame_id": frames, "feasible": y,
                       "object_id": [f"o{i % 3}" for i in range(n)]})
    return desc, labels


@pytest.mark.parametrize("refit", [True, False])
def test_fold_forest_is_refitted_on_train_and_validation(refit):
    from graspforge.stages.models import forest as sf
    from graspforge.stages.models.balanced_forest import forest_from_trees

    desc, labels = _scene_tables()
    fp = ForestParams(n_trees=6, max_depth=6)
    params = sf.SceneForestParams(n_folds=3, model=fp, baselines=(), trees_per_task=4, refit=refit)
    res = sf.scene_forest(desc, labels, None, params=params, seed=5)
    data = sf.feature_matrix(desc, labels)
    X, y, cid = data["X"], data["y"], data["candidate_id"]
    hard = sf.hard_negatives(y, data["frame_id"], data["object_id"])
    pred = res.predictions.to_pandas()
    pos = {c: i for i, c in enumerate(cid)}

    def forest_on(rows, k):
        med = sf._medians(X[rows])
        trees = [fit_tree(sf._filled(X[rows], med), y[rows], hard[rows], params=fp, seed=int(s))
                 for s in sf._seeds(5, k, fp.n_trees)]
        return forest_from_trees(trees, n_features=X.shape[1], params=fp), med

    for k, sp in enumerate(res.splits):
        fit, val, test = (np.array([pos[c] for c in sp[p]]) for p in ("fit", "val", "test"))
        cal_forest, med_fit = forest_on(fit, k)
        cal = fit_calibration(predict_proba_fast(cal_forest.arrays, sf._filled(X[val], med_fit)), y[val])
        scorer, med = forest_on(np.sort(np.r_[fit, val]), k) if refit else (cal_forest, med_fit)
        raw = predict_proba_fast(scorer.arrays, sf._filled(X[test], med))
        for model, want in (("forest_uncalibrated", raw), ("forest", apply_calibration(cal, raw))):
            got = pred[(pred.model == model) & (pred.fold == k)].set_index("candidate_id").score
            np.testing.assert_allclose(got.loc[cid[test]].to_numpy(), want, rtol=0, atol=1e-12)
