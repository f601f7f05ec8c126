"""Tests of the dataset-level evaluation glue (stages/models/evaluation.py).

The statistics themselves are tested in test_statistics.py; here the expected values come from
hand computation written out below, scikit-learn, brute force written here (pairwise sums,
itertools sign enumeration, explicit stacking of resampled clusters), or a published worked
example (Newcombe 1998) — never from the code under test.
"""
from __future__ import annotations

import io
import itertools

import numpy as np
import pyarrow as pa
import pytest
from graspforge.schemas import (
    ACCEPTANCE,
    COMPARISONS,
    METRICS,
    PFC_PREDICTIONS,
    REPLICA_PREDICTIONS,
    SCENE_PREDICTIONS,
)
from graspforge.stages.common.errors import BadInput
from graspforge.stages.models.evaluation import (
    EvaluationParams,
    bootstrap_design,
    evaluate_pfc,
    evaluate_scene,
)
from sklearn import metrics as skm

SCENE_ORDER = ["accuracy", "precision", "recall", "f1", "roc_auc", "ece_width", "ece_freq",
               "brier"]
FAST = EvaluationParams(n_resamples=200)


def scene_table(frame, cand, label, scores: dict, clearance=None, reach=None) -> pa.Table:
    """SCENE_PREDICTIONS rows: the same candidates scored by every model in ``scores``."""
    n = len(frame)
    clearance = np.full(n, 0.02) if clearance is None else clearance
    reach = np.full(n, 0.1) if reach is None else reach
    parts = [pa.table({"candidate_id": pa.array(cand, pa.int64()), "frame_id": pa.array(frame),
                       "fold": pa.array(np.zeros(n, np.int32)), "model": pa.array([m] * n),
                       "label": pa.array(np.asarray(label, bool)),
                       "score": pa.array(np.asarray(s, float)),
                       "clearance_m": pa.array(clearance, pa.float64()),
                       "reach_margin_m": pa.array(reach, pa.float64())})
             for m, s in scores.items()]
    return pa.concat_tables(parts).cast(SCENE_PREDICTIONS.schema)


def metric(out, model, name, path="scene", condition="clean"):
    rows = [r for r in out["metrics"].to_pylist()
            if (r["path"], r["model"], r["condition"], r["metric"]) == (path, model, condition, name)]
    assert len(rows) == 1, (path, model, condition, name, rows)
    return rows[0]


def random_scene(n_frames=12, per=(3, 9), seed=0, models=("forest", "logistic", "svm_rbf")):
    rng = np.random.default_rng(seed)
    sizes = rng.integers(*per, n_frames)
    frame = np.repeat([f"frame_{i:02d}" for i in range(n_frames)], sizes)
    n = frame.shape[0]
    perm = rng.permutation(n)
    frame = frame[perm]
    label = rng.random(n) < 0.45
    scores = {m: np.round(np.clip(0.35 * label + 0.65 * rng.random(n), 0, 1), 2) for m in models}
    return scene_table(frame, np.arange(n) * 3 + 11, label, scores)


# --------------------------------------------------------------------------------------------
# hand example
# --------------------------------------------------------------------------------------------

def _hand_table():
    #            frame  label score(forest)  score(coin)
    frame = ["A", "A", "B", "B", "C", "C"]
    label = [1, 0, 1, 0, 1, 0]
    forest = [0.9, 0.2, 0.6, 0.7, 0.4, 0.1]
    return scene_table(frame, [1, 2, 3, 4, 5, 6], label, {"forest": forest, "coin": [0.5] * 6})


def test_scene_metrics_by_hand():
    out = evaluate_scene(_hand_table(), None, params=FAST, seed=0)
    # forest, hard predictions (>= 0.5): 1 0 1 1 0 0 -> TP 2 (A1, B1), FP 1 (B0), FN 1 (C1), TN 2
    f = {m: metric(out, "forest", m)["value"] for m in SCENE_ORDER}
    assert f["accuracy"] == pytest.approx(4 / 6)
    assert f["precision"] == pytest.approx(2 / 3)
    assert f["recall"] == pytest.approx(2 / 3)
    assert f["f1"] == pytest.approx(2 * 2 / (2 * 2 + 1 + 1))
    # squared errors 0.01, 0.04, 0.16, 0.49, 0.36, 0.01
    assert f["brier"] == pytest.approx(1.07 / 6)
    # positives 0.9, 0.6, 0.4 vs negatives 0.2, 0.7, 0.1: 3 + 2 + 2 of 9 pairs ordered correctly
    assert f["roc_auc"] == pytest.approx(7 / 9)
    # every row alone in its equal-width bin (and in its equal-frequency bin: floor(10·k/6)
    # = 0, 1, 3, 5, 6, 8 are distinct): ECE = mean |y - p| = 2.1 / 6
    assert f["ece_width"] == pytest.approx(2.1 / 6)
    assert f["ece_freq"] == pytest.approx(2.1 / 6)
    # coin (0.5 everywhere, so all predicted positive): TP 3, FP 3, FN 0, TN 0
    c = {m: metric(out, "coin", m)["value"] for m in SCENE_ORDER}
    assert (c["accuracy"], c["precision"], c["recall"]) == pytest.approx((0.5, 0.5, 1.0))
    assert c["f1"] == pytest.approx(6 / 9)
    assert c["brier"] == pytest.approx(0.25) and c["roc_auc"] == pytest.approx(0.5)
    r = metric(out, "forest", "accuracy")
    assert (r["n_rows"], r["n_clusters"], r["n_resamples"]) == (6, 3, 200)
    # per-scene accuracy: forest 1, 1/2, 1/2; coin 1/2 in every scene -> d = -1/2, 0, 0
    comp = {r["metric"]: r for r in out["comparisons"].to_pylist()}
    assert comp["accuracy"]["mean_difference"] == pytest.approx(-1 / 6)
    # per-scene Brier: forest (0.01+0.04)/2, (0.16+0.49)/2, (0.36+0.01)/2; coin 0.25 each
    d = np.array([0.25 - 0.025, 0.25 - 0.325, 0.25 - 0.185])
    assert comp["brier"]["mean_difference"] == pytest.approx(d.mean())
    # exact sign flips of three differences: the fraction of the 8 sign patterns s with
    # |s·d| >= |Σd|
    t_obs = abs(d.sum())
    hits = sum(abs(np.dot(s, d)) >= t_obs - 1e-12 for s in itertools.product([1, -1], repeat=3))
    assert comp["brier"]["p_value"] == pytest.approx(hits / 8)
    assert comp["brier"]["exact"] and comp["brier"]["family"] == "scene:brier"
    assert comp["brier"]["reference"] == "forest" and comp["brier"]["n_clusters"] == 3


def test_tables_follow_schemas_and_fixed_order():
    out = evaluate_scene(random_scene(), None, params=FAST, seed=1)
    assert set(out) == {"metrics", "comparisons", "acceptance"}
    assert out["metrics"].schema == METRICS.schema
    assert out["comparisons"].schema == COMPARISONS.schema
    assert out["acceptance"].schema == ACCEPTANCE.schema
    m = out["metrics"].to_pydict()
    assert m["model"] == [x for x in ("forest", "logistic", "svm_rbf") for _ in SCENE_ORDER]
    assert m["metric"] == SCENE_ORDER * 3
    assert set(m["path"]) == {"scene"} and set(m["condition"]) == {"clean"}
    c = out["comparisons"].to_pydict()
    assert c["family"] == ["scene:brier"] * 2 + ["scene:accuracy"] * 2 + ["scene:roc_auc"] * 2
    assert c["model"] == ["logistic", "svm_rbf"] * 3
    a = out["acceptance"].to_pydict()
    assert a["model"] == [x for x in ("forest", "logistic", "svm_rbf") for _ in range(3)]
    assert a["threshold"] == [0.60, 0.72, 0.82] * 3


def _ipc_bytes(tbl: pa.Table) -> bytes:
    sink = io.BytesIO()
    with pa.ipc.new_stream(sink, tbl.schema) as w:
        w.write_table(tbl)
    return sink.getvalue()


def test_same_inputs_any_row_order_give_identical_bytes():
    t = random_scene(seed=2)
    a = evaluate_scene(t, None, params=FAST, seed=5)
    perm = np.random.default_rng(0).permutation(t.num_rows)
    b = evaluate_scene(t.take(perm), None, params=FAST, seed=5)
    for k in a:
        assert _ipc_bytes(a[k]) == _ipc_bytes(b[k]), k
    c = evaluate_scene(t, None, params=FAST, seed=6)
    assert not c["metrics"].column("ci_low").equals(a["metrics"].column("ci_low"))


def test_intervals_contain_the_estimate():
    out = evaluate_scene(random_scene(n_frames=40, seed=3), None, params=FAST, seed=2)
    rows = out["metrics"].to_pylist()
    assert rows
    for r in rows:
        assert r["ci_low"] <= r["value"] <= r["ci_high"], r
        assert r["ci_low"] < r["ci_high"], r


def test_undefined_metrics_are_nan_not_a_crash():
    # every label positive: AUC undefined; a model that never predicts positive: precision undefined
    frame = ["a", "a", "b", "b", "c"]
    t = scene_table(frame, range(5), [1] * 5, {"forest": [0.9, 0.8, 0.4, 0.6, 0.7],
                                                "never": [0.1] * 5})
    out = evaluate_scene(t, None, params=FAST, seed=0)
    auc = metric(out, "forest", "roc_auc")
    assert np.isnan(auc["value"]) and np.isnan(auc["ci_low"]) and np.isnan(auc["ci_high"])
    assert metric(out, "forest", "recall")["value"] == pytest.approx(4 / 5)
    assert np.isnan(metric(out, "never", "precision")["value"])
    assert metric(out, "never", "recall")["value"] == 0.0
    assert metric(out, "never", "accuracy")["value"] == 0.0


# --------------------------------------------------------------------------------------------
# bootstrap glue: whole frames, one shared design
# --------------------------------------------------------------------------------------------

def _explicit_interval(fn, y, p, frames, ids, M, alpha=0.05):
    """Percentile interval of ``fn`` over explicitly stacked resamples of whole frames."""
    rows_of = {c: np.flatnonzero(frames == c) for c in ids}
    reps = []
    for m_row in M:
        rows = np.concatenate([np.repeat(rows_of[c], k) for c, k in zip(ids, m_row) if k])
        yb, pb = y[rows], p[rows]
        one_class = yb.min() == yb.max()
        reps.append(np.nan if fn is _auc and one_class else fn(yb, pb))   # AUC undefined
    reps = np.asarray(reps, float)
    return np.quantile(reps[np.isfinite(reps)], [alpha / 2, 1 - alpha / 2])


def _acc(yb, pb):
    return np.mean(yb == (pb >= 0.5))


def _brier(yb, pb):
    return np.mean((pb - yb) ** 2)


def _auc(yb, pb):
    return skm.roc_auc_score(yb, pb)


def test_resamples_are_whole_frames_shared_by_all_models():
    t = random_scene(n_frames=9, seed=4)
    out = evaluate_scene(t, None, params=EvaluationParams(n_resamples=60), seed=8)
    ids, M = bootstrap_design(t.column("frame_id").to_numpy(zero_copy_only=False),
                              n_resamples=60, seed=8, design="scene")
    assert M.shape == (60, 9) and np.all(M.sum(axis=1) == 9)      # 9 whole frames per resample
    for model in ("forest", "logistic", "svm_rbf"):
        sub = t.filter(pa.compute.equal(t.column("model"), model))
        frames = np.asarray(sub.column("frame_id").to_pylist())
        y = np.asarray(sub.column("label").to_pylist(), float)
        p = np.asarray(sub.column("score").to_pylist(), float)
        for name, fn in (("accuracy", _acc), ("roc_auc", _auc), ("brier", _brier)):
            lo, hi = _explicit_interval(fn, y, p, frames, ids, M)
            r = metric(out, model, name)
            assert (r["ci_low"], r["ci_high"]) == pytest.approx((lo, hi), abs=1e-12), (model, name)


def test_stratified_design_keeps_strata():
    frames = [f"f{i}" for i in range(10)]
    strata = {f: ("bin" if i < 6 else "shelf") for i, f in enumerate(frames)}
    ids, M = bootstrap_design(frames[::-1], n_resamples=50, seed=0, design="scene", strata=strata)
    assert list(ids) == sorted(frames)
    in_bin = np.array([strata[f] == "bin" for f in ids])
    assert np.all(M[:, in_bin].sum(axis=1) == 6) and np.all(M[:, ~in_bin].sum(axis=1) == 4)
    t = random_scene(n_frames=10, seed=5)
    strata_t = {f"frame_{i:02d}": ("bin" if i < 6 else "shelf") for i in range(10)}
    out = evaluate_scene(t, None, params=FAST, seed=0, strata=strata_t)
    assert out["metrics"].num_rows == 3 * 8
    with pytest.raises(BadInput, match="no stratum"):
        evaluate_scene(t, None, params=FAST, seed=0, strata={"frame_00": "bin"})


# --------------------------------------------------------------------------------------------
# paired comparisons
# --------------------------------------------------------------------------------------------

def test_perfect_model_auc_one_and_small_holm_adjusted_p():
    rng = np.random.default_rng(6)
    n_frames, per = 10, 5
    frame = np.repeat([f"s{i}" for i in range(n_frames)], per)
    label = np.tile([1, 0, 1, 0, 0], n_frames).astype(bool)
    n = frame.shape[0]
    scores = {"forest": rng.uniform(0.05, 0.95, n),            # the (random) reference
              "perfect": label.astype(float),
              "noisy": np.clip(0.5 * label + 0.5 * rng.random(n), 0, 1)}
    out = evaluate_scene(scene_table(frame, np.arange(n), label, scores), None, params=FAST,
                         seed=3)
    auc = metric(out, "perfect", "roc_auc")
    assert (auc["value"], auc["ci_low"], auc["ci_high"]) == (1.0, 1.0, 1.0)
    assert metric(out, "perfect", "brier")["value"] == 0.0
    rows = {(r["family"], r["model"]): r for r in out["comparisons"].to_pylist()}
    r = rows[("scene:brier", "perfect")]
    # perfect Brier is 0 in every scene, the random reference's is > 0: all 10 differences are
    # negative, so only the observed signs and their mirror reach |Σd|: p = 2 / 2^10
    assert r["exact"] and r["n_clusters"] == n_frames
    assert r["p_value"] == pytest.approx(2 / 2**10)
    per_scene = [np.mean((scores["forest"][frame == s] - label[frame == s]) ** 2)
                 for s in np.unique(frame)]
    assert r["mean_difference"] == pytest.approx(-np.mean(per_scene))
    # Holm over the family {noisy, perfect}: the smallest p is doubled
    assert r["p_holm"] == pytest.approx(2 * r["p_value"]) and r["p_holm"] < 0.01
    for row in rows.values():
        assert row["p_holm"] >= row["p_value"]


def test_per_scene_auc_comparison_by_hand():
    # scenes A-C as in the hand table, plus D with positives only (no AUC: left out)
    frame = ["A", "A", "B", "B", "C", "C", "D", "D"]
    label = [1, 0, 1, 0, 1, 0, 1, 1]
    forest = [0.9, 0.2, 0.6, 0.7, 0.4, 0.1, 0.3, 0.8]
    t = scene_table(frame, np.arange(8) + 1, label, {"forest": forest, "coin": [0.5] * 8})
    out = evaluate_scene(t, None, params=FAST, seed=0)
    r = {c["metric"]: c for c in out["comparisons"].to_pylist()}["roc_auc"]
    # per-scene AUC: forest 1, 0, 1; coin 1/2 (ties) in each -> d = -1/2, +1/2, -1/2
    assert r["family"] == "scene:roc_auc" and r["n_clusters"] == 3
    assert r["mean_difference"] == pytest.approx(-1 / 6)
    # exact: 8 sign patterns of (±1/2)^3, |Σ| >= 1/2 for all of them
    assert r["exact"] and r["p_value"] == pytest.approx(1.0)


def test_sign_flip_of_differences_summing_to_zero_is_one():
    from graspforge.stages.models import statistics as st

    for d in ([-0.5, 0.0, 0.0, 0.5], [0.25, -0.25, 0.5, -0.5]):
        assert st.sign_flip_test(np.array(d)).p_value == 1.0
    r = st.sign_flip_test(np.array([0.5, -0.5] * 20), max_exact=10, rng=np.random.default_rng(0))
    assert r.p_value == 1.0 and r.method == "monte_carlo"


def test_comparison_errors():
    t = random_scene(seed=7, models=("logistic", "svm_rbf"))
    with pytest.raises(BadInput, match="reference model 'forest'"):
        evaluate_scene(t, None, params=FAST, seed=0)
    out = evaluate_scene(t, None, params=EvaluationParams(n_resamples=50,
                                                         reference_model="logistic"), seed=0)
    assert set(out["comparisons"].column("model").to_pylist()) == {"svm_rbf"}
    dup = pa.concat_tables([t, t.slice(0, 1)])
    with pytest.raises(BadInput, match="repeated candidate_id"):
        evaluate_scene(dup, None, params=FAST, seed=0)


# --------------------------------------------------------------------------------------------
# acceptance
# --------------------------------------------------------------------------------------------

def test_acceptance_gate_and_wilson_against_newcombe():
    n = 263
    label = np.zeros(n, bool)
    label[:15] = True                                    # 15 feasible candidates, rows 0-14
    clearance = np.full(n, 0.010)
    reach = np.full(n, 0.05)
    clearance[200:220] = 0.005                           # < tau_c = 8 mm: rejected
    reach[220:240] = -0.01                               # outside the reach shell: rejected
    clearance[240:263] = np.nan                          # unknown clearance: rejected
    forest = np.full(n, 0.3)
    forest[100:181] = 0.9                                # 81 accepted, none feasible
    forest[200:] = 0.9                                   # high score, gate fails
    logistic = np.full(n, 0.3)
    logistic[:148] = 0.95                                # 148 accepted, 15 feasible
    logistic[200:] = 0.95
    cl = pa.array(clearance, pa.float64(), from_pandas=True)   # NaN -> null
    t = scene_table([f"f{i % 7}" for i in range(n)], np.arange(n), label,
                    {"forest": forest, "logistic": logistic}, clearance=cl, reach=reach)
    assert t.column("clearance_m").null_count == 2 * 23
    acc = {(r["model"], r["threshold"]): r
           for r in evaluate_scene(t, None, params=FAST, seed=0)["acceptance"].to_pylist()}
    for thr in (0.60, 0.72, 0.82):
        f = acc[("forest", thr)]
        assert (f["n"], f["n_accepted"], f["n_true_accepted"]) == (263, 81, 0)
        # Newcombe (1998) Table I: 81 / 263 -> 0.2553 to 0.3662 (Wilson score, no CC)
        assert (round(f["coverage_low"], 4), round(f["coverage_high"], 4)) == (0.2553, 0.3662)
        assert f["coverage"] == pytest.approx(81 / 263) and f["accepted_precision"] == 0.0
        g = acc[("logistic", thr)]
        assert (g["n_accepted"], g["n_true_accepted"]) == (148, 15)
        # Newcombe (1998) Table I: 15 / 148 -> 0.0624 to 0.1605
        assert (round(g["precision_low"], 4), round(g["precision_high"], 4)) == (0.0624, 0.1605)
        assert g["accepted_precision"] == pytest.approx(15 / 148)
    strict = EvaluationParams(n_resamples=20, acceptance_thresholds=(0.92,), tau_c_m=0.0,
                              tau_r_m=-1.0)
    acc2 = evaluate_scene(t, None, params=strict, seed=0)["acceptance"].to_pylist()
    # looser gates: only the null clearances still fail; forest's 0.9 is below 0.92
    assert [(r["model"], r["n_accepted"]) for r in acc2] == [("forest", 0),
                                                             ("logistic", 148 + 40)]
    assert np.isnan(acc2[0]["accepted_precision"])


# --------------------------------------------------------------------------------------------
# replicas
# --------------------------------------------------------------------------------------------

def test_replica_conditions_and_frame_clusters():
    rng = np.random.default_rng(9)
    frame = np.repeat(["r0", "r1", "r2", "r3", "r4", "r5"], 4)
    n = frame.shape[0]
    label = rng.random(n) < 0.5
    parts = []
    for cond, replicas in (("all", (6, 7)), ("clean", (-1,)), ("lighting", (0, 1)),
                           ("calibration", (4, 5)), ("depth_dropout", (2, 3))):
        for rep in replicas:
            parts.append(pa.table({
                "candidate_id": pa.array(np.arange(n), pa.int64()), "frame_id": frame,
                "fold": pa.array(np.zeros(n, np.int32)), "model": ["forest"] * n,
                "replica": pa.array(np.full(n, rep, np.int32)), "condition": [cond] * n,
                "label": label, "score": np.round(rng.random(n), 2)}))
    rep_t = pa.concat_tables(parts).cast(REPLICA_PREDICTIONS.schema)
    scene = random_scene(n_frames=5, seed=1, models=("forest",))
    out = evaluate_scene(scene, rep_t, params=FAST, seed=4)
    rows = [r for r in out["metrics"].to_pylist() if r["path"] == "scene_replicas"]
    assert [r["condition"] for r in rows[::8]] == ["clean", "lighting", "depth_dropout",
                                                    "calibration", "all"]
    assert {r["model"] for r in rows} == {"forest"}
    assert [r["metric"] for r in rows[:8]] == SCENE_ORDER
    by = {(r["condition"], r["metric"]): r for r in rows}
    assert by[("clean", "brier")]["n_rows"] == n and by[("lighting", "brier")]["n_rows"] == 2 * n
    assert by[("lighting", "brier")]["n_clusters"] == 6
    # every replica row of a frame resamples with its frame: explicit stacking of whole frames
    ids, M = bootstrap_design(frame, n_resamples=200, seed=4, design="replicas")
    sub = rep_t.filter(pa.compute.equal(rep_t.column("condition"), "lighting"))
    fr = np.asarray(sub.column("frame_id").to_pylist())
    y = np.asarray(sub.column("label").to_pylist(), float)
    p = np.asarray(sub.column("score").to_pylist(), float)
    assert by[("lighting", "brier")]["value"] == pytest.approx(skm.brier_score_loss(y, p))
    lo, hi = _explicit_interval(_brier, y, p, fr, ids, M)
    r = by[("lighting", "brier")]
    assert (r["ci_low"], r["ci_high"]) == pytest.approx((lo, hi), abs=1e-12)
    # the scene path keeps its own clean rows
    assert len([r for r in out["metrics"].to_pylist() if r["path"] == "scene"]) == 8
    # a second model (the unselected forest) gets its own rows, same numbers for the same scores
    other = rep_t.set_column(rep_t.schema.get_field_index("model"), "model",
                             pa.array(["forest_all"] * rep_t.num_rows))
    both = evaluate_scene(scene, pa.concat_tables([rep_t, other]), params=FAST, seed=4)
    rows2 = [r for r in both["metrics"].to_pylist() if r["path"] == "scene_replicas"]
    assert [r["model"] for r in rows2] == ["forest"] * len(rows) + ["forest_all"] * len(rows)
    for a, b in zip(rows, rows2[len(rows):]):
        assert (a["condition"], a["metric"]) == (b["condition"], b["metric"])
        assert a["value"] == b["value"] or (np.isnan(a["value"]) and np.isnan(b["value"]))


# --------------------------------------------------------------------------------------------
# PFC path
# --------------------------------------------------------------------------------------------

def _pfc_table(obj, gid, pfc, preds: dict) -> pa.Table:
    n = len(obj)
    parts = [pa.table({"grasp_id": pa.array(gid, pa.int64()), "object_id": obj,
                       "fold": pa.array(np.zeros(n, np.int32)), "model": [m] * n,
                       "pfc": pa.array(pfc, pa.float64()),
                       "n_samples": pa.array(np.full(n, 100, np.int32)),
                       "prediction": pa.array(p, pa.float64())}) for m, p in preds.items()]
    return pa.concat_tables(parts).cast(PFC_PREDICTIONS.schema)


def test_pfc_weighted_auc_mae_and_comparisons_brute_force():
    obj = np.array(["mug", "mug", "mug", "box", "box", "can", "can", "can", "drill", "drill"])
    y = np.array([0.9, 0.2, 0.55, 1.0, 0.0, 0.35, 0.35, 0.7, 0.1, 0.8])
    preds = {"forest": np.array([0.8, 0.3, 0.5, 0.9, 0.1, 0.5, 0.2, 0.5, 0.3, 0.7]),   # ties
             "median": np.full(10, 0.5),
             "antipodality_line": np.array([0.6, 0.4, 0.7, 0.6, 0.4, 0.3, 0.6, 0.5, 0.2, 1.1])}
    out = evaluate_pfc(_pfc_table(obj, np.arange(10) * 7, y, preds), params=FAST, seed=1)
    m = out["metrics"].to_pylist()
    assert [(r["model"], r["metric"]) for r in m] == [(a, b) for a in
                                                      ("antipodality_line", "forest", "median")
                                                      for b in ("mae", "weighted_auc")]
    assert {r["path"] for r in m} == {"pfc"} and {r["n_clusters"] for r in m} == {4}
    for model, s in preds.items():
        # brute force: every grasp a positive of weight y and a negative of weight 1 - y,
        # all ordered pairs (i, j), a grasp against itself included (a tie)
        num = sum(y[i] * (1 - y[j]) * (1.0 if s[i] > s[j] else 0.5 if s[i] == s[j] else 0.0)
                  for i in range(10) for j in range(10))
        auc = num / (y.sum() * (1 - y).sum())
        row = {r["metric"]: r for r in m if r["model"] == model}
        assert row["weighted_auc"]["value"] == pytest.approx(auc, abs=1e-12)
        assert row["mae"]["value"] == pytest.approx(np.mean(np.abs(s - y)))
        assert row["mae"]["ci_low"] <= row["mae"]["value"] <= row["mae"]["ci_high"]
    assert next(r for r in m if r["model"] == "median"
                and r["metric"] == "weighted_auc")["value"] == pytest.approx(0.5)
    # per-object MAE differences, exact sign flips by enumeration, Holm of two by hand
    comp = out["comparisons"].to_pylist()
    assert [(r["family"], r["model"], r["reference"]) for r in comp] == [
        ("pfc:mae", "antipodality_line", "forest"), ("pfc:mae", "median", "forest")]
    p_raw = []
    for r in comp:
        d = np.array([np.mean(np.abs(preds[r["model"]] - y)[obj == o])
                      - np.mean(np.abs(preds["forest"] - y)[obj == o])
                      for o in sorted(set(obj))])
        t_obs = abs(d.sum())
        hits = sum(abs(np.dot(sg, d)) >= t_obs - 1e-12
                   for sg in itertools.product([1, -1], repeat=4))
        assert r["mean_difference"] == pytest.approx(d.mean())
        assert r["p_value"] == pytest.approx(hits / 16) and r["exact"] and r["n_clusters"] == 4
        p_raw.append(hits / 16)
    lo, hi = sorted(p_raw)
    holm = {lo: min(1, 2 * lo), hi: min(1, max(2 * lo, hi))}
    assert [r["p_holm"] for r in comp] == pytest.approx([holm[p] for p in p_raw])


def test_pfc_bad_input():
    obj = ["a", "a", "b"]
    good = _pfc_table(obj, [1, 2, 3], [0.5, 0.2, 0.9], {"forest": [0.4, 0.3, 0.8]})
    assert evaluate_pfc(good, params=FAST, seed=0)["comparisons"].num_rows == 0
    with pytest.raises(BadInput, match="must lie in"):
        evaluate_pfc(_pfc_table(obj, [1, 2, 3], [0.5, 1.2, 0.9], {"forest": [0.4, 0.3, 0.8]}),
                     params=FAST, seed=0)
    with pytest.raises(BadInput, match="lacks columns"):
        evaluate_pfc(good.drop_columns(["prediction"]), params=FAST, seed=0)
    with pytest.raises(BadInput, match="no rows"):
        evaluate_pfc(good.slice(0, 0), params=FAST, seed=0)


def test_scene_bad_input():
    t = random_scene(seed=8)
    bad = t.set_column(t.schema.get_field_index("score"), "score",
                       pa.array(np.full(t.num_rows, 1.5)))
    with pytest.raises(BadInput, match="score"):
        evaluate_scene(bad, None, params=FAST, seed=0)
    nulls = t.set_column(t.schema.get_field_index("label"), "label",
                         pa.array([None] + [True] * (t.num_rows - 1), pa.bool_()))
    with pytest.raises(BadInput, match="null"):
        evaluate_scene(nulls, None, params=FAST, seed=0)


@pytest.mark.parametrize("kwargs", [{"n_resamples": 0}, {"alpha": 1.0}, {"threshold": 1.5},
                                    {"n_bins": 0}, {"acceptance_thresholds": (0.5, 1.2)},
                                    {"scene_comparison_metrics": ("auc",)},
                                    {"pfc_comparison_metrics": ("accuracy",)},
                                    {"max_exact": 60}, {"tau_c_m": float("nan")},
                                    {"reference_model": ""}])
def test_params_validated(kwargs):
    with pytest.raises(ValueError):
        EvaluationParams(**kwargs)


def test_params_json_round_trip():
    p = EvaluationParams(acceptance_thresholds=[0.5, 0.9], scene_comparison_metrics=["brier"])
    assert p.acceptance_thresholds == (0.5, 0.9)
    assert EvaluationParams.from_json(p.to_json()) == p


# --------------------------------------------------------------------------------------------
# the report's plain verdict on the comparisons (report/html.py, scene section)
# --------------------------------------------------------------------------------------------

def test_report_states_when_a_baseline_is_significantly_better():
    import pandas as pd
    from graspforge.report.html import _headline

    t = random_scene(seed=4, models=("forest", "xgboost", "logistic"))
    out = evaluate_scene(t, None, params=FAST, seed=0)
    met = out["metrics"].to_pandas()
    comp = out["comparisons"].to_pandas()
    html = _headline(met, comp)
    for model in ("forest", "xgboost", "logistic"):   # AUC and Brier with intervals, every model
        for k in ("roc_auc", "brier"):
            r = met[(met.model == model) & (met.metric == k)].iloc[0]
            assert f"{r.value:.3f} [{r.ci_low:.3f}, {r.ci_high:.3f}]" in html
    assert "No model is significantly better than the headline model forest" in html
    # xgboost significantly lower Brier (better), logistic significantly higher (worse)
    comp = pd.DataFrame([
        {"path": "scene", "family": "scene:brier", "model": "xgboost", "reference": "forest",
         "metric": "brier", "mean_difference": -0.02, "p_value": 0.001, "p_holm": 0.002,
         "n_clusters": 12, "exact": True},
        {"path": "scene", "family": "scene:brier", "model": "logistic", "reference": "forest",
         "metric": "brier", "mean_difference": 0.03, "p_value": 0.001, "p_holm": 0.002,
         "n_clusters": 12, "exact": True},
        {"path": "scene", "family": "scene:roc_auc", "model": "logistic", "reference": "forest",
         "metric": "roc_auc", "mean_difference": 0.05, "p_value": 0.2, "p_holm": 0.4,
         "n_clusters": 10, "exact": True}])
    html = _headline(met, comp)
    assert ("Significantly better than the headline model forest (Holm-adjusted p &lt; 0.05): "
            "xgboost on Brier (-0.020, Holm p = 0.002).") in html
    assert "logistic on" not in html and "+0.050 (Holm p 0.400)" in html
