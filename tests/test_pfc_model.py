"""PFC regression forest (METHODS A5): features, trees, flat-array prediction, baselines."""
import numpy as np
import pyarrow as pa
import pytest
import trimesh
from graspforge.schemas import PATCH_PAIRS, disc_size
from graspforge.stages.common.errors import BadInput
from graspforge.stages.models.balanced_forest import predict_one_fast, predict_proba_fast
from graspforge.stages.mesh.grasps import GraspParams, sample_grasps
from graspforge.stages.mesh.patch_pairs import join_patch_pairs
from graspforge.stages.mesh.patches import extract_patches
from graspforge.stages.models.pfc_model import (
    DISC_SENTINEL_M,
    RegressionForestParams,
    feature_names,
    fit_antipodality_line,
    fit_regression_forest,
    fit_regression_tree,
    fit_regression_tree_sklearn,
    median_baseline,
    pfc_features,
    predict_line,
    predict_reference,
    regression_forest,
)
from graspforge.stages.mesh.robustness import RobustnessParams, label_robustness

SMALL = RegressionForestParams(n_trees=12, max_depth=8, min_samples_leaf=2)


def _synthetic(n, f=6, seed=0):
    """PFC-like targets that depend on an 'antipodality' column (0) plus noise."""
    rng = np.random.default_rng(seed)
    X = rng.standard_normal((n, f)).astype(np.float32)
    X[:, 0] = rng.uniform(0, 0.5, n)  # antipodality angle, rad
    y = np.clip(0.9 - 1.4 * X[:, 0] + 0.1 * X[:, 1] + rng.normal(0, 0.05, n), 0, 1)
    return X, y


@pytest.fixture(scope="module")
def box_pairs():
    box = trimesh.creation.box(extents=(0.04, 0.06, 0.08))
    g = sample_grasps(box, object_id="box", params=GraspParams(n_grasps=12),
                      rng=np.random.default_rng(0))
    rob = label_robustness(box, g, params=RobustnessParams(), rng=np.random.default_rng(1))
    return join_patch_pairs({"com": [0.0, 0.0, 0.0]}, g, rob, extract_patches(box, g))


def test_pfc_features_on_real_patch_pairs(box_pairs):
    t = box_pairs
    assert t.schema.equals(PATCH_PAIRS.schema) and t.num_rows > 0
    X, names = pfc_features(t)
    nd = disc_size()
    assert X.dtype == np.float32 and X.shape == (t.num_rows, 6 + 6 + 1 + 3 + 2 * nd + 3)
    assert names == feature_names() and len(set(names)) == X.shape[1]
    assert names[:3] == ("c1_x", "c1_y", "c1_z") and names[12] == "friction"
    assert names[13:16] == ("axis_x", "axis_y", "axis_z")
    assert names[16] == "d1_000" and names[16 + nd] == "d2_000" and names[15 + nd] == "d1_176"
    assert names[-3:] == ("antipodality", "width", "com_distance")
    assert np.isfinite(X).all()
    col = {n: i for i, n in enumerate(names)}
    c1 = np.array(t.column("c1").to_pylist())
    assert np.allclose(X[:, col["c1_x"]:col["c1_z"] + 1], c1, atol=1e-7)
    assert np.allclose(X[:, col["axis_x"]:col["axis_z"] + 1], t.column("axis").to_pylist(),
                       atol=1e-7)
    for c in ("friction", "antipodality", "width", "com_distance"):
        assert np.allclose(X[:, col[c]], t.column(c).to_numpy(), atol=1e-7)
    d1 = np.array(t.column("d1").to_pylist(), dtype=np.float32)
    assert np.array_equal(X[:, col["d1_000"]:col["d1_000"] + nd], d1)
    # misses keep the patch sentinel: their share is 1 - hit fraction (a box has misses)
    miss = (X[:, col["d1_000"]:col["d1_000"] + nd] == np.float32(DISC_SENTINEL_M)).mean(axis=1)
    assert np.allclose(miss, 1 - t.column("d1_hit_fraction").to_numpy())
    assert miss.max() > 0


def test_pfc_features_maps_nonfinite_disc_to_sentinel_and_handles_chunks(box_pairs):
    t = box_pairs.slice(0, 4)
    d1 = np.array(t.column("d1").to_pylist(), dtype=np.float32)
    d1[0, :5] = np.nan
    d1[1, 3] = np.inf
    arr = pa.FixedSizeListArray.from_arrays(pa.array(d1.reshape(-1), pa.float32()), d1.shape[1])
    mask = np.array([False, False, True, False])  # row 2: a null disc
    arr = pa.FixedSizeListArray.from_arrays(arr.values, d1.shape[1], mask=pa.array(mask))
    t2 = t.set_column(t.schema.get_field_index("d1"), "d1", arr)
    X, names = pfc_features(t2)
    j = names.index("d1_000")
    assert (X[0, j:j + 5] == np.float32(DISC_SENTINEL_M)).all()
    assert X[1, j + 3] == np.float32(DISC_SENTINEL_M)
    assert (X[2, j:j + disc_size()] == np.float32(DISC_SENTINEL_M)).all()
    assert np.array_equal(X[3, j:j + disc_size()], d1[3])
    # several chunks and a sliced (offset) table give the same rows
    full, _ = pfc_features(box_pairs)
    chunked = pa.concat_tables([box_pairs.slice(0, 5), box_pairs.slice(5)])
    assert np.array_equal(pfc_features(chunked)[0], full)
    assert np.array_equal(pfc_features(box_pairs.slice(3, 4))[0], full[3:7])
    with pytest.raises(BadInput, match="no column"):
        pfc_features(box_pairs.drop_columns(["width"]))


def test_flat_prediction_equals_sklearn_reference():
    X, y = _synthetic(400, seed=1)
    params = RegressionForestParams(n_trees=15, max_depth=10, min_samples_leaf=3)
    seeds = np.random.default_rng(2).integers(0, 2**63, size=params.n_trees)
    fitted = [fit_regression_tree_sklearn(X, y, params=params, seed=s) for s in seeds]
    arrays = regression_forest([t for _, t in fitted], X.shape[1])
    Xq = np.random.default_rng(3).standard_normal((500, X.shape[1])) * 1.5
    ref = predict_reference([e for e, _ in fitted], Xq)
    assert np.abs(predict_proba_fast(arrays, Xq) - ref).max() < 1e-9
    one = np.array([predict_one_fast(arrays, x) for x in Xq[:100]])
    assert np.abs(one - ref[:100]).max() < 1e-9
    # the forest helper gives the same arrays as fitting tree by tree from the same seeds
    arr2 = fit_regression_forest(X, y, params=params, rng=np.random.default_rng(2))
    assert np.array_equal(arr2.value, arrays.value) and np.array_equal(arr2.feature,
                                                                        arrays.feature)


def test_leaf_values_are_weighted_means_on_tiny_data():
    X = np.array([[0.0], [1.0], [2.0], [3.0], [10.0], [11.0], [12.0], [13.0]], np.float32)
    y = np.array([0.1, 0.2, 0.3, 0.4, 0.9, 0.8, 0.7, 0.6])
    params = RegressionForestParams(n_trees=1, max_depth=1, min_samples_leaf=1, max_features=1.0)
    seed = 7
    tree = fit_regression_tree(X, y, params=params, seed=seed)
    rng = np.random.default_rng(seed)
    counts = np.bincount(rng.integers(0, 8, size=8), minlength=8)   # the tree's own bootstrap
    assert tree.depth == 1 and tree.n_nodes == 3 and tree.weight == 1.0
    thr = tree.threshold[0]
    for leaf, side in ((tree.left[0], X[:, 0] <= thr), (tree.right[0], X[:, 0] > thr)):
        w = counts * side
        assert tree.n_boot[leaf] == w.sum()
        assert tree.leaf_prob[leaf] == pytest.approx((w * y).sum() / w.sum(), abs=1e-15)
    assert np.isnan(tree.leaf_prob[0]) and tree.feature[tree.left[0]] == -1
    assert (counts > 1).any() and (counts == 0).any()  # multiplicities and OOB rows occur
    oob = counts == 0
    pred = np.where(X[:, 0] <= thr, tree.leaf_prob[tree.left[0]], tree.leaf_prob[tree.right[0]])
    assert tree.oob_brier == pytest.approx(np.mean((y[oob] - pred[oob]) ** 2))
    assert tree.n_oob == oob.sum()
    # no bootstrap: every row once; an unsplit tree's leaf is the plain mean
    stump = fit_regression_tree(X[:4], y[:4], params=RegressionForestParams(
        n_trees=1, max_depth=1, min_samples_leaf=4, bootstrap=False), seed=0)
    assert stump.n_nodes == 1 and stump.leaf_prob[0] == pytest.approx(y[:4].mean(), abs=1e-15)


def test_same_seed_same_arrays_and_n_jobs_independent():
    X, y = _synthetic(300, seed=4)
    a = fit_regression_tree(X, y, params=SMALL, seed=123)
    b = fit_regression_tree(X, y, params=SMALL, seed=123)
    for k in ("feature", "threshold", "left", "right", "leaf_prob", "n_boot"):
        assert np.array_equal(getattr(a, k), getattr(b, k), equal_nan=True), k
    c = fit_regression_tree(X, y, params=SMALL, seed=124)
    assert not (c.n_nodes == a.n_nodes and np.array_equal(c.threshold, a.threshold))
    f1 = fit_regression_forest(X, y, params=SMALL, rng=np.random.default_rng(5))
    f2 = fit_regression_forest(X, y, params=SMALL, rng=np.random.default_rng(5), n_jobs=2)
    for k in ("feature", "threshold", "left", "right", "value", "roots"):
        assert np.array_equal(getattr(f1, k), getattr(f2, k)), k


def test_bad_inputs():
    X, y = _synthetic(20)
    with pytest.raises(BadInput, match="NaN"):
        fit_regression_tree(np.where(X > 1, np.nan, X), y, params=SMALL, seed=0)
    with pytest.raises(BadInput, match="shape"):
        fit_regression_tree(X, y[:-1], params=SMALL, seed=0)
    with pytest.raises(ValueError):
        RegressionForestParams(max_features=1.5)


def test_forest_beats_median_baseline():
    X, y = _synthetic(1200, seed=6)
    tr, te = slice(0, 800), slice(800, None)
    arrays = fit_regression_forest(X[tr], y[tr], params=RegressionForestParams(n_trees=30),
                                   rng=np.random.default_rng(0))
    mae_forest = np.abs(predict_proba_fast(arrays, X[te]) - y[te]).mean()
    mae_median = np.abs(median_baseline(y[tr]) - y[te]).mean()
    assert mae_forest < 0.6 * mae_median
    line = fit_antipodality_line(X[tr, 0], y[tr])
    assert np.abs(predict_line(line, X[te, 0]) - y[te]).mean() < mae_median


def test_antipodality_line_recovers_slope():
    rng = np.random.default_rng(8)
    a = rng.uniform(0, 0.6, 2000)
    y = 0.85 - 0.9 * a + rng.normal(0, 0.01, a.size)
    a[:3] = np.nan  # left out of the fit
    b0, b1 = fit_antipodality_line(a, y)
    assert b0 == pytest.approx(0.85, abs=0.005) and b1 == pytest.approx(-0.9, abs=0.01)
    p = predict_line((b0, b1), np.array([0.0, 0.5, 5.0, -5.0]))
    assert p[0] == pytest.approx(b0) and p[1] == pytest.approx(b0 + 0.5 * b1)
    assert p[2] == 0.0 and p[3] == 1.0  # clipped to [0, 1]
    assert fit_antipodality_line(np.full(5, 0.2), np.arange(5.0)) == (2.0, 0.0)


def test_median_baseline():
    assert median_baseline([0.1, 0.9, 0.4]) == 0.4
    assert median_baseline(np.array([0.2, 0.4, np.nan, 0.6, 0.8])) == pytest.approx(0.5)
    with pytest.raises(BadInput):
        median_baseline([np.nan])


# -- the stage's summary features (pfc_forest.summary_features) ----------------------------------


def _with_discs(t, d1, d2):
    """``t`` with its disc columns replaced (float32 (rows, D) each)."""
    for name, d in (("d1", d1), ("d2", d2)):
        arr = pa.FixedSizeListArray.from_arrays(pa.array(d.reshape(-1), pa.float32()), d.shape[1])
        t = t.set_column(t.schema.get_field_index(name), name, arr)
    return t


def test_summary_features_recover_planes_spheres_and_steps(box_pairs):
    from graspforge.stages.models.pfc_forest import (NEAR_RADIUS_PX, STEP_M, _disc_geometry,
                                                     summary_features)

    t = box_pairs.slice(0, 4)
    x, y, pitch = _disc_geometry(disc_size(), 0.05)
    assert pitch == pytest.approx(0.05 / 14) and x.shape == (disc_size(),)
    r = np.hypot(x, y)
    s = DISC_SENTINEL_M
    d1 = np.empty((4, disc_size()), np.float32)
    d2 = np.empty_like(d1)
    d1[0] = 0.3 * x - 0.4 * y                                  # a plane: tilt atan(0.5)
    d2[0] = 0.0
    d1[1] = 25.0 * r ** 2                                      # z = r²/(2R), R = 2 cm
    d2[1] = np.where(r <= 0.015, 0.0, s)                       # flat, misses outside 1.5 cm
    d1[2] = np.where(r <= NEAR_RADIUS_PX * pitch + 1e-9, np.where(x < -1e-9, -0.004, 0.0), 0.0)
    d2[2] = s                                                  # all miss
    d1[3] = np.where(x > 0.001, 0.002, 0.0)                    # small step (below STEP_M)
    d2[3] = 0.0
    S, names = summary_features(_with_discs(t, d1, d2))
    f = {n: S[:, i] for i, n in enumerate(names)}
    assert S.shape == (4, 24) and S.dtype == np.float32 and len(set(names)) == 24
    assert f["tilt1_near"][0] == pytest.approx(np.arctan(0.5), abs=1e-5)
    assert f["tilt1_disc"][0] == pytest.approx(np.arctan(0.5), abs=1e-5)
    assert f["rough1_disc"][0] < 1e-6 and abs(f["curv1_disc"][0]) < 1e-3
    assert f["tilt2_disc"][0] < 1e-6 and f["tilt_max_disc"][0] == f["tilt1_disc"][0]
    assert f["curv1_disc"][1] == pytest.approx(50.0, rel=1e-3)  # 1/R
    assert f["tilt1_disc"][1] < 1e-5 and f["rough1_disc"][1] < 1e-6
    assert f["hit2_disc"][1] == pytest.approx(np.mean(r <= 0.015)) and f["hit2_near"][1] == 1.0
    # a ledge 4 mm in front of the contact plane within the near radius
    assert f["front1"][2] == pytest.approx(-0.004) and f["step1"][2] > 0.3 and f["front1"][0] <= 0
    assert f["front1"][1] == pytest.approx(0.0, abs=1e-9)      # nothing in front of a convex cap
    # no hits: fits are NaN (filled with training medians by the stage), front = the sentinel
    assert np.isnan(f["tilt2_disc"][2]) and np.isnan(f["rough2_near"][2]) and f["hit2_disc"][2] == 0
    assert f["front2"][2] == pytest.approx(s) and f["step2"][2] == 0
    assert f["step1"][3] == 0 and STEP_M > 0.002
    # the per-contact angles: their max is the stored antipodality
    S0, _ = summary_features(box_pairs)
    a = box_pairs.column("antipodality").to_numpy()
    col = {n: i for i, n in enumerate(names)}
    assert np.allclose(np.maximum(S0[:, col["angle1"]], S0[:, col["angle2"]]), a, atol=1e-5)


def test_forest_feature_sets_and_stage(box_pairs):
    from graspforge.stages.models.pfc_forest import (PfcForestParams, forest_features, pfc_forest,
                                                     summary_features)

    X, names = pfc_features(box_pairs)
    for fs, k in (("a4", 373), ("a4+summary", 397), ("summary", 27)):
        F, fn = forest_features(box_pairs, fs)
        assert F.shape == (box_pairs.num_rows, k) and len(fn) == k and len(set(fn)) == k
    F, fn = forest_features(box_pairs, "a4+summary")
    assert np.array_equal(F[:, :373], X) and fn[:373] == names
    assert np.array_equal(F[:, 373:], summary_features(box_pairs)[0], equal_nan=True)
    with pytest.raises(ValueError, match="features"):
        forest_features(box_pairs, "pixels")
    with pytest.raises(ValueError, match="features"):
        PfcForestParams(features="pixels")
    # two fake objects, a tiny forest: every row predicted once per model, finite
    ids = ["a" if i % 2 else "b" for i in range(box_pairs.num_rows)]
    t = box_pairs.set_column(box_pairs.schema.get_field_index("object_id"), "object_id",
                             pa.array(ids, pa.string()))
    for fs, k in (("a4+summary", 397), ("summary", 27)):
        res = pfc_forest(t, params=PfcForestParams(n_folds=2, features=fs, model=SMALL), seed=0)
        assert res.info["n_features"] == k and res.info["features"] == fs
        p = res.predictions.column("prediction").to_numpy()
        assert res.predictions.num_rows == 3 * t.num_rows and np.isfinite(p).all()
