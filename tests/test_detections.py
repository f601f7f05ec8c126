"""Simulated and real-frame detections (METHODS I2): exact masks, bleed, misses, streams."""
import numpy as np
import pytest

from graspforge.stages.common.errors import BadInput
from graspforge.stages.scene.detections import (DETECTION_COLUMNS, DetectorParams,
                                                detections_from_masks, detections_table,
                                                simulate_detections)
from graspforge.stages.scene.rgbd import Frame, SceneObject

H, W = 100, 140

#: every error off: the detector returns the render masks
EXACT = DetectorParams(p_miss_small=0.0, p_bleed=0.0, boundary_jitter_px=0, p_class_swap=0.0,
                       conf_noise=0.0)


def _obj(cls="", mat="", deformable=False, rests_on=()):
    return SceneObject(f"id_{cls}", np.eye(4), object_class=cls, material=mat,
                       deformable=deformable, rests_on=tuple(rests_on))


def _frame(masks, objects, depth_true=None, depth=None):
    if depth is None:
        depth = np.full(masks.shape, 0.7, dtype=np.float32)
    return Frame(frame_id="f0", color=np.zeros((*masks.shape, 3), np.uint8), depth=depth,
                 K=np.eye(3), cam_to_base=np.eye(4), masks=masks, objects=list(objects),
                 depth_true=depth_true)


def _three_separate():
    """Three objects on background, well apart (no occlusion)."""
    m = np.zeros((H, W), np.int16)
    m[10:30, 20:50] = 1      # rows 10..29, cols 20..49
    m[50:90, 5:25] = 2       # rows 50..89, cols 5..24
    m[40:70, 80:131] = 3     # rows 40..69, cols 80..130
    m[60, 131] = 3           # one extra pixel widens the box by one column
    objs = [_obj("hammer", "metal"), _obj("cloth", "fabric", deformable=True),
            _obj("box", "paper")]
    return m, objs


def test_exact_when_errors_off():
    m, objs = _three_separate()
    dets = simulate_detections(_frame(m, objs), EXACT, np.random.default_rng(0))
    assert [d.label for d in dets] == [1, 2, 3]
    for d in dets:
        assert d.mask.dtype == bool
        np.testing.assert_array_equal(d.mask, m == d.label)
    assert [(d.object_class, d.material) for d in dets] == [
        ("hammer", "metal"), ("cloth", "fabric"), ("box", "paper")]
    assert [d.box for d in dets] == [(20, 10, 49, 29), (5, 50, 24, 89), (80, 40, 131, 69)]
    assert [d.area_px for d in dets] == [600, 800, 30 * 51 + 1]
    for d in dets:  # unoccluded, no noise: the base confidence
        assert d.confidence == pytest.approx(0.95)


def test_bleed_into_supporting_object_only():
    m = np.zeros((H, W), np.int16)
    m[10:90, 10:110] = 1   # big support: rows 10..89, cols 10..109
    m[12:20, 50:60] = 2    # small object on it, near its top edge: rows 12..19, cols 50..59
    m[40:50, 112:120] = 3  # an object on the table, 2 px right of the support
    objs = [_obj("box", "paper"), _obj("hammer", "metal", rests_on=(1,)), _obj("cup", "plastic")]
    depth_true = np.full((H, W), 0.8, np.float32)
    depth_true[m == 1] = 0.7
    depth_true[m == 2] = 0.68
    depth_true[m == 3] = 0.75
    params = DetectorParams(p_miss_small=0.0, p_bleed=1.0, bleed_px=6, boundary_jitter_px=0,
                            p_class_swap=0.0, conf_noise=0.0)
    dets = {d.label: d for d in
            simulate_detections(_frame(m, objs, depth_true), params, np.random.default_rng(3))}
    assert sorted(dets) == [1, 2, 3]
    # hand-made Euclidean dilation of the rectangle rows 12..19, cols 50..59 by 6 px
    vv, uu = np.mgrid[0:H, 0:W]
    du = np.maximum.reduce([50 - uu, np.zeros_like(uu), uu - 59])
    dv = np.maximum.reduce([12 - vv, np.zeros_like(vv), vv - 19])
    near = du ** 2 + dv ** 2 <= 36
    expected = (m == 2) | (near & (m == 1))
    np.testing.assert_array_equal(dets[2].mask, expected)
    # the bleed is real (not empty) and cut at the support's edge (rows < 10 are background)
    assert dets[2].mask.sum() > (m == 2).sum()
    assert not dets[2].mask[:10].any()
    assert dets[2].box == (44, 10, 65, 25)
    # objects on the table never bleed, and the support's own detection is unchanged
    np.testing.assert_array_equal(dets[1].mask, m == 1)
    np.testing.assert_array_equal(dets[3].mask, m == 3)


def test_small_objects_missed():
    m = np.zeros((H, W), np.int16)
    m[10:20, 10:20] = 1     # 100 px < 150
    m[40:60, 40:60] = 2     # 400 px
    objs = [_obj("screw", "metal"), _obj("box", "paper")]
    frame = _frame(m, objs)
    miss = DetectorParams(p_miss_small=1.0, p_bleed=0.0, boundary_jitter_px=0, p_class_swap=0.0)
    assert miss.min_visible_px == 150
    assert [d.label for d in simulate_detections(frame, miss, np.random.default_rng(1))] == [2]
    keep = DetectorParams(p_miss_small=0.0)
    assert [d.label for d in simulate_detections(frame, keep, np.random.default_rng(1))] == [1, 2]


def test_invisible_object_produces_nothing():
    m = np.zeros((H, W), np.int16)
    m[40:60, 40:60] = 2     # object 1 fully hidden
    dets = simulate_detections(_frame(m, [_obj("a"), _obj("b")]), EXACT, np.random.default_rng(0))
    assert [d.label for d in dets] == [2]


def _busy():
    m, objs = _three_separate()
    m = m.copy()
    m[12:18, 60:68] = 4        # a small rigid object (48 px)
    objs = objs + [_obj("screwdriver", "metal"), _obj("glove", "fabric", deformable=True)]
    m[75:95, 60:75] = 5
    return m, objs


def _same(a, b):
    assert [d.label for d in a] == [d.label for d in b]
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x.mask, y.mask)
        assert (x.box, x.object_class, x.material, x.confidence) == \
            (y.box, y.object_class, y.material, y.confidence)


def test_deterministic_and_stream_independent():
    m, objs = _busy()
    frame = _frame(m, objs)
    params = DetectorParams(p_class_swap=0.5, boundary_jitter_px=2, conf_noise=0.05,
                            p_miss_small=0.0)
    a = simulate_detections(frame, params, np.random.default_rng(42))
    b = simulate_detections(frame, params, np.random.default_rng(42))
    _same(a, b)
    c = simulate_detections(frame, params, np.random.default_rng(43))
    assert any(x.confidence != y.confidence for x, y in zip(a, c))

    # only object 4 is small (48 px < 60): changing the miss probability changes its outcome
    # only; every other object's draws, hence detections, stay identical
    kept = simulate_detections(frame, DetectorParams(**{**params.__dict__, "min_visible_px": 60,
                                                        "p_miss_small": 0.0}),
                               np.random.default_rng(7))
    missed = simulate_detections(frame, DetectorParams(**{**params.__dict__, "min_visible_px": 60,
                                                          "p_miss_small": 1.0}),
                                 np.random.default_rng(7))
    assert [d.label for d in kept] == [1, 2, 3, 4, 5]
    assert [d.label for d in missed] == [1, 2, 3, 5]
    _same([d for d in kept if d.label != 4], missed)


def test_jitter_never_empties_a_mask():
    m = np.zeros((H, W), np.int16)
    m[50, 70] = 1              # a one-pixel object
    frame = _frame(m, [_obj("pin", "metal")])
    params = DetectorParams(min_visible_px=0, boundary_jitter_px=1, p_class_swap=0.0)
    sizes = set()
    for seed in range(40):
        (d,) = simulate_detections(frame, params, np.random.default_rng(seed))
        assert d.mask[50, 70]
        sizes.add(int(d.mask.sum()))
    # eroded → empty → the pixel itself; dilated by 1 px (Euclidean) → the pixel and its 4 neighbours
    assert sizes == {1, 5}


def test_class_swap_within_family():
    m = np.zeros((H, W), np.int16)
    m[5:25, 5:25] = 1
    m[5:25, 40:60] = 2
    m[5:25, 80:100] = 3
    m[50:70, 5:25] = 4
    objs = [_obj("hammer", "metal"), _obj("screwdriver", "steel"),
            _obj("cloth", "fabric", deformable=True), _obj("cloth", "cotton", deformable=True)]
    params = DetectorParams(p_class_swap=1.0, p_miss_small=0.0, p_bleed=0.0, boundary_jitter_px=0)
    dets = simulate_detections(_frame(m, objs), params, np.random.default_rng(5))
    # rigid ↔ rigid; the deformable family has only "cloth" so it stays; materials never change
    assert [(d.object_class, d.material) for d in dets] == [
        ("screwdriver", "metal"), ("hammer", "steel"), ("cloth", "fabric"), ("cloth", "cotton")]


def test_confidence_lower_when_occluded():
    m = np.zeros((H, W), np.int16)
    m[0:60, 0:60] = 2          # a closer object with a hole ...
    m[20:40, 20:40] = 1        # ... through which object 1 is seen: its outline is all object 2
    m[20:40, 100:120] = 3      # unoccluded
    depth_true = np.full((H, W), 0.9, np.float32)
    depth_true[m == 1] = 0.75
    depth_true[m == 2] = 0.6
    depth_true[m == 3] = 0.7
    objs = [_obj("a"), _obj("b"), _obj("c")]
    dets = {d.label: d for d in
            simulate_detections(_frame(m, objs, depth_true), EXACT, np.random.default_rng(0))}
    for d in dets.values():
        assert 0.05 <= d.confidence <= 1.0
    assert dets[1].confidence < dets[3].confidence
    assert dets[1].confidence == pytest.approx(0.95 - 0.4)   # ring entirely closer: share 1
    assert dets[3].confidence == pytest.approx(0.95)
    assert dets[2].confidence == pytest.approx(0.95)         # the occluder is not penalised

    # the same layout with object 1 on top (closer than 2): nothing occludes it
    depth_true[m == 1] = 0.5
    dets = {d.label: d for d in
            simulate_detections(_frame(m, objs, depth_true), EXACT, np.random.default_rng(0))}
    assert dets[1].confidence == pytest.approx(0.95)
    # clip at the lower bound
    harsh = DetectorParams(p_miss_small=0.0, p_bleed=0.0, boundary_jitter_px=0, p_class_swap=0.0,
                           conf_noise=0.0, conf_base=0.5, conf_occlusion=2.0)
    depth_true[m == 1] = 0.75
    dets = {d.label: d for d in
            simulate_detections(_frame(m, objs, depth_true), harsh, np.random.default_rng(0))}
    assert dets[1].confidence == pytest.approx(0.05)


def test_detections_from_masks():
    m = np.zeros((20, 30), np.int16)
    m[2:5, 3:9] = 1            # rows 2..4, cols 3..8
    m[10:18, 20:22] = 2        # rows 10..17, cols 20..21
    m[0, 29] = 7               # one pixel, label missing from the table
    m[19, 0:2] = 4             # two pixels
    table = {1: ("hammer", "metal"), 2: ("cloth", "fabric"), 4: ("pin", "steel"),
             9: ("ghost", "air")}
    dets = detections_from_masks(m, table, confidence=0.8)
    assert [d.label for d in dets] == [1, 2, 4, 7]
    assert [(d.object_class, d.material) for d in dets] == [
        ("hammer", "metal"), ("cloth", "fabric"), ("pin", "steel"), ("", "")]
    assert [d.box for d in dets] == [(3, 2, 8, 4), (20, 10, 21, 17), (0, 19, 1, 19), (29, 0, 29, 0)]
    for d in dets:
        np.testing.assert_array_equal(d.mask, m == d.label)
        assert d.confidence == 0.8
    assert [d.label for d in detections_from_masks(m, table, min_px=2)] == [1, 2, 4]
    assert detections_from_masks(np.zeros((4, 4), np.int16), table) == []


def test_detections_table():
    m = np.zeros((20, 30), np.int16)
    m[2:5, 3:9] = 1
    m[10:18, 20:22] = 3
    dets = detections_from_masks(m, {1: ("hammer", "metal")}, confidence=0.9)
    t = detections_table("frame_7", dets)
    assert tuple(t.column_names) == DETECTION_COLUMNS == (
        "frame_id", "detection", "label", "object_class", "material", "confidence",
        "box_u0", "box_v0", "box_u1", "box_v1", "area_px")
    assert t.num_rows == 2
    assert t.to_pylist() == [
        dict(frame_id="frame_7", detection=0, label=1, object_class="hammer", material="metal",
             confidence=0.9, box_u0=3, box_v0=2, box_u1=8, box_v1=4, area_px=18),
        dict(frame_id="frame_7", detection=1, label=3, object_class="", material="",
             confidence=0.9, box_u0=20, box_v0=10, box_u1=21, box_v1=17, area_px=16)]
    assert detections_table("x", []).num_rows == 0


def test_bad_input():
    with pytest.raises(ValueError):
        DetectorParams(p_bleed=1.5)
    with pytest.raises(ValueError):
        DetectorParams(bleed_px=-1)
    with pytest.raises(ValueError):
        DetectorParams(conf_noise=float("nan"))
    frame = _frame(np.zeros((H, W), np.int16), [])
    frame.masks = None
    with pytest.raises(BadInput):
        simulate_detections(frame, EXACT, np.random.default_rng(0))
    with pytest.raises(ValueError):
        detections_from_masks(np.zeros((4, 4), np.int16), {}, min_px=0)
