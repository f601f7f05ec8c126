"""The ``targets`` stage and the first-target study (METHODS I2–I5) on hand-built frames: the
variants, the block on a built stack, the outcome rules, the layout bootstrap and the paired
tests against independent computations."""
from __future__ import annotations

import itertools

import numpy as np
import pandas as pd
import pytest

from graspforge.stages.models import target_study as ts
from graspforge.stages.models.statistics import holm
from graspforge.stages.scene.detections import detections_from_masks
from graspforge.stages.scene.rgbd import Frame, SceneObject
from graspforge.stages.scene.targets import VARIANTS, TargetParams, frame_targets, variant_params
from graspforge.stages.scene.target_selection import SelectionParams

H, W = 80, 100


def _stack_frame(rigid_on_cloth: bool) -> tuple[Frame, dict]:
    """A cloth (label 1, 60 × 80 px) and a hammer (label 2, 16 × 40 px inside it): the hammer
    22 mm closer than the cloth (lying on it), or the cloth draped over the hammer (the cloth
    closer where they overlap)."""
    masks = np.zeros((H, W), np.int16)
    depth = np.full((H, W), 0.80, np.float32)  # table
    masks[10:70, 10:90] = 1
    depth[10:70, 10:90] = 0.742
    if rigid_on_cloth:
        masks[30:46, 30:70] = 2
        depth[30:46, 30:70] = 0.720
        rests = ((), (1,))
    else:  # the hammer beside, the cloth's edge draped over its left part
        masks[30:46, 60:95] = 2
        depth[30:46, 60:95] = 0.720
        masks[30:46, 60:72] = 1
        depth[30:46, 60:72] = 0.715
        rests = ((2,), ())
    objs = [SceneObject("cloth-1", np.eye(4), object_class="cloth", material="fabric",
                        deformable=True, rests_on=rests[0]),
            SceneObject("048_hammer", np.eye(4), object_class="hammer", material="metal",
                        rests_on=rests[1])]
    f = Frame(frame_id="f-t0", color=np.zeros((H, W, 3), np.uint8), depth=depth, K=np.eye(3),
              cam_to_base=np.eye(4), masks=masks, objects=objs)
    return f, {1: ("cloth", "fabric"), 2: ("hammer", "metal")}


def _sel(table, variant):
    t = table.to_pandas()
    t = t[t.variant == variant]
    return t, (int(t[t.selected].label.iloc[0]) if t.selected.any() else -1)


def test_rigid_on_cloth_blocks_the_cloth_in_ours_but_not_without_the_block():
    f, classes = _stack_frame(True)
    dets = detections_from_masks(f.masks, classes, confidence=0.9)
    # only the confidence is weighed (E, B, M, P, A off) and the cloth's is higher, so only
    # the block keeps it from being chosen
    dets[0] = type(dets[0])(**{**dets[0].__dict__, "confidence": 1.0})
    tab = frame_targets(f, dets, TargetParams(selection=SelectionParams(w_E=0.0, w_M=0.0, w_B=0.0, w_P=0.0, w_A=0.0)))
    assert tab.num_rows == len(VARIANTS) * 2
    rows, chosen = _sel(tab, "ours")
    cloth = rows[rows.label == 1].iloc[0]
    assert cloth.blocked and "rigid-like" in cloth.block_reason and cloth.rho > 0.10
    assert chosen == 2
    _, no_h = _sel(tab, "no_H")
    assert no_h == 1  # with the block off, the cloth wins on confidence alone
    _, hi = _sel(tab, "highest")
    assert hi == 2  # the hammer is closer
    # every variant chooses at most one detection, and the rows name the ground-truth objects
    t = tab.to_pandas()
    assert (t.groupby("variant").selected.sum() <= 1).all()
    assert set(t.object_id) == {"cloth-1", "048_hammer"}


def test_cloth_draped_over_a_rigid_is_not_blocked():
    f, classes = _stack_frame(False)
    tab = frame_targets(f, detections_from_masks(f.masks, classes), TargetParams())
    rows, _ = _sel(tab, "ours")
    assert not rows.blocked.any()


def test_variant_params():
    b = SelectionParams()
    assert variant_params("ours", b) is b
    assert variant_params("no_M", b).w_M == 0 and variant_params("no_M", b).w_P == b.w_P
    assert variant_params("no_H", b).use_block is False
    assert variant_params("no_refinement", b).refine is False
    assert variant_params("tau+20%", b).tau == pytest.approx(0.12)
    assert variant_params("w_P-20%", b).w_P == pytest.approx(0.16)
    with pytest.raises(ValueError, match="unknown variant"):
        variant_params("no_Z", b)


def test_frame_targets_with_no_detection_is_empty():
    f, _ = _stack_frame(True)
    assert frame_targets(f, [], TargetParams()).num_rows == 0


# ------------------------------------------------------------------------------- outcomes


def test_rest_closure_follows_chains():
    # 2 rests on 1, 3 rests on 2 and on 4, 4 on the table
    got = ts.rest_closure([[], [1], [2, 4], []])
    assert got == [{2, 3}, {3}, set(), {3}]


def _frame_row(rests, deformable, classes, materials, layout="rigid_on_deformable", fid="L-0001-t2"):
    n = len(rests)
    return {"frame_id": fid, "object_ids": [f"o{i}" for i in range(1, n + 1)], "rests_on": rests,
            "deformable": deformable, "object_classes": classes, "materials": materials,
            "scene_layout": layout}


def test_outcome_rules_on_a_built_stack():
    # 1 cloth on the table, 2 hammer on the cloth, 3 box beside
    fr = _frame_row([[], [1], []], [True, False, False], ["cloth", "hammer", "box"],
                    ["fabric", "metal", "paper"])
    cands = pd.DataFrame({"candidate_id": [10, 11, 12, 13], "object_index": [2, 2, 3, 1],
                          "score": [0.9, 0.95, 0.5, 0.99], "feasible": [True, False, False, False]})
    out = {r["method"]: r for r in ts.frame_outcomes(fr, {"a": 1, "b": 2, "c": 3, "d": -1}, cands)}
    assert out["a"]["disturbance"] and not out["a"]["acceptable"] and not out["a"]["success"]
    assert out["a"]["n_moved"] == 1 and "pinned" in out["a"]["reason"]
    # the hammer's best-scored candidate (11) is infeasible: acceptable, no success
    assert out["b"]["acceptable"] and not out["b"]["success"] and out["b"]["candidate_id"] == 11
    assert not out["b"]["disturbance"]
    assert out["c"]["acceptable"] and not out["c"]["success"]
    assert out["d"]["reason"].startswith("no target") and not out["d"]["acceptable"]
    assert out["a"]["layout_id"] == "L-0001" and out["a"]["trial"] == 2
    # a free cloth is pinched; a rigid with a rigid on top fails even with a feasible grasp
    fr2 = _frame_row([[], [], [2]], [True, False, False], ["cloth", "box", "hammer"],
                     ["fabric", "paper", "metal"])
    c2 = pd.DataFrame({"candidate_id": [1], "object_index": [2], "score": [1.0], "feasible": [True]})
    o2 = {r["method"]: r for r in ts.frame_outcomes(fr2, {"cloth": 1, "box": 2}, c2)}
    assert o2["cloth"]["success"] and o2["cloth"]["acceptable"]
    assert not o2["box"]["success"] and o2["box"]["disturbance"] and "rigid" in o2["box"]["reason"]


def test_layout_bootstrap_against_a_loop_and_degenerate_cases():
    sums = np.array([3, 0, 2, 1, 3, 3.0])
    counts = np.full(6, 3.0)
    strata = np.array(["a", "a", "a", "b", "b", "c"])
    lo, hi, se = ts.layout_bootstrap(sums, counts, strata, n_resamples=500, rng=np.random.default_rng(7))
    # the same draws, one resample at a time
    rng = np.random.default_rng(7)
    draws = {s: np.flatnonzero(strata == s)[rng.integers(0, (strata == s).sum(), size=(500, (strata == s).sum()))]
             for s in np.unique(strata)}
    rates = [sum(sums[draws[s][b]].sum() for s in draws) / sum(counts[draws[s][b]].sum() for s in draws)
             for b in range(500)]
    assert (lo, hi) == tuple(np.quantile(rates, [0.025, 0.975]))
    assert se == pytest.approx(np.std(rates), rel=1e-12)
    same = ts.layout_bootstrap(np.full(4, 2.0), np.full(4, 3.0), np.array(list("aabb")),
                               n_resamples=200, rng=np.random.default_rng(0))
    assert same == pytest.approx((2 / 3, 2 / 3, 0.0))


def test_study_metrics_and_exact_paired_tests():
    """Outcomes of 8 layouts × 3 trials for ours / highest / best_grasp: the study's rates and
    sign-flip p-values against a direct computation (exact enumeration of the 2^8 signs)."""
    rng = np.random.default_rng(3)
    rows = []
    types = ["rigid_on_deformable", "deformable_on_rigid", "adjacent", "multi_layer"]
    for l_, t_ in itertools.product(range(8), range(3)):
        for m, p in (("ours", 0.8), ("highest", 0.5), ("best_grasp", 0.4)):
            a, s, d = rng.random(3) < [p, p, 1 - p]
            rows.append({"frame_id": f"L-{l_:04d}-t{t_}", "layout_id": f"L-{l_:04d}",
                         "layout_type": types[l_ % 4], "trial": t_, "method": m, "target_label": 1,
                         "object_id": "o", "acceptable": bool(a), "success": bool(s),
                         "disturbance": bool(d), "n_moved": int(d), "candidate_id": None, "reason": ""})
    out = pd.DataFrame(rows)
    metrics, comps = ts._metrics(out, ts.TargetStudyParams(n_resamples=200), seed=0)
    m = pd.DataFrame(metrics)
    got = m[(m.method == "ours") & (m.layout_type == "all") & (m.metric == "tsa")].iloc[0]
    assert got.value == pytest.approx(out[out.method == "ours"].acceptable.mean())
    assert got.lo <= got.value <= got.hi and got.n_layouts == 8 and got.n_frames == 24
    assert got.paper == pytest.approx(0.867)
    col = {"tsa": "acceptable", "fsr": "success", "sdr": "disturbance"}
    ps = []
    for c in comps:
        per = out.groupby(["layout_id", "method"])[col[c["metric"]]].sum().unstack()
        d = (per["ours"] - per[c["reference"]]).to_numpy()
        t_obs = abs(d.sum())
        hits = sum(abs(np.dot(s, d)) >= t_obs - 1e-9 for s in itertools.product((-1, 1), repeat=len(d)))
        assert c["p_value"] == pytest.approx(hits / 2 ** len(d), abs=1e-12)
        ps.append(c["p_value"])
    assert len(comps) == 6
    assert [c["p_holm"] for c in comps] == pytest.approx(list(holm(ps)))


def test_real_frames_take_their_masks_and_the_instance_class_table():
    """A real capture: its instance labels become detections (confidence 1), classes from the
    ``instance_classes`` rows of that frame only; without masks, no rows and a note."""
    from types import SimpleNamespace

    from graspforge.stages.scene import targets as tg

    f, _ = _stack_frame(True)
    f.objects = []  # a real frame has no scene objects
    entry = SimpleNamespace(kind="real", source="cam", entry_id=f.frame_id)
    p = TargetParams(instance_classes=(("f-t0", 1, "cloth", "fabric"), ("f-t0", 2, "hammer", "metal"),
                                       ("other", 1, "hammer", "metal")))
    out = tg.run(entry, f, params=p, rng=np.random.default_rng(0))
    t = out.table.to_pandas()
    ours = t[t.variant == "ours"].set_index("label")
    assert ours.loc[1, "object_class"] == "cloth" and ours.loc[2, "material"] == "metal"
    assert (ours.confidence == 1.0).all() and ours.object_id.isna().all()
    assert ours.loc[1, "blocked"] and ours.loc[2, "selected"]
    # a label the table does not list: unknown class, M = 0.55, never blocked
    out = tg.run(entry, f, params=TargetParams(), rng=np.random.default_rng(0))
    t = out.table.to_pandas()
    assert set(t.object_class) == {""} and not t.blocked.any()
    assert np.allclose(t.M, 0.55)
    f.masks = None
    out = tg.run(entry, f, params=TargetParams(), rng=np.random.default_rng(0))
    assert out.table.num_rows == 0 and "no_detections" in out.info


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_variants_equal_a_full_selection_each(seed):
    """frame_targets re-scores one selection per mask set; each variant's rows must equal a
    full select_target with that variant's params (an independent computation)."""
    from graspforge.stages.scene.target_selection import select_target

    rng = np.random.default_rng(seed)
    f, classes = _stack_frame(bool(seed % 2))
    f.depth = f.depth + rng.normal(0, 0.002, f.depth.shape).astype(np.float32)
    dets = detections_from_masks(f.masks, classes, confidence=0.8)
    base = SelectionParams(tau=0.05 + 0.2 * rng.random())
    tab = frame_targets(f, dets, TargetParams(selection=base)).to_pandas()
    depth_mm = np.nan_to_num(f.depth.astype(np.float64) * 1000.0)
    m = np.stack([d.mask for d in dets])
    for name in VARIANTS:
        if name == "highest":
            continue
        full = select_target(m, depth_mm, [d.object_class for d in dets], [d.material for d in dets],
                             [d.confidence for d in dets], variant_params(name, base))
        rows = tab[tab.variant == name].sort_values("detection")
        assert rows.score.to_numpy() == pytest.approx(full.score, abs=1e-12), name
        assert rows.blocked.tolist() == full.blocked.tolist(), name
        assert rows.block_reason.tolist() == full.block_reason, name
        assert rows.selected.tolist() == [i == full.target for i in range(len(dets))], name


def test_the_study_needs_stacked_layouts():
    import pyarrow as pa

    from graspforge.stages import BadInput

    idx = pa.table({"frame_id": ["a"], "scene_layout": pa.array([None], type=pa.string())})
    empty = pa.table({"x": pa.array([], type=pa.int64())})
    with pytest.raises(BadInput, match="no stacked layout"):
        ts.run(empty, {"index": idx}, empty, empty, params=ts.TargetStudyParams(), seed=0)
