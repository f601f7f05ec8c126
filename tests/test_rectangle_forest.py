"""The ``rectangle_forest`` stage on planted data (METHODS G3–G6): the cascade's fusion beats
each level alone when the levels carry independent evidence, outputs are deterministic for
any task order, and the metrics equal an independent recomputation from the predictions."""
from __future__ import annotations

import numpy as np
import pyarrow as pa
import pytest

from graspforge import schemas
from graspforge.stages.common import rectangle_geometry as rg
from graspforge.stages.models import joint_forest as jf
from graspforge.stages.models import rectangle_forest as rf
from graspforge.stages.scene.regions import RegionParams, feature_indices, n_region_features

N_CLASSES, PER_CLASS, FRAMES_PER_OBJECT, SURFELS = 4, 3, 6, 8
#: doubled rectangle angle (deg, in the object's PCA frame) of class c = 2a + b
DOUBLED_DEG = (0.0, 140.0, -140.0, 180.0)
NOISE = 0.5
#: thumbnails off: 150 pooled values per region in the regions stage's layout
RP = RegionParams(thumbnail_px=0)
F = n_region_features(RP)


def _planted(seed: int = 0):
    """Single-object frames whose class ``c = 2a + b`` the two levels see only in part: the
    object row's RGB features show bit ``a``, every surfel's show bit ``b`` (each with
    independent noise). Alone, a level narrows the class to two; their fusion names it. Each
    frame's one positive rectangle sits at the object's centroid with the class's angle
    (``DOUBLED_DEG``/2 from the object's major axis), its negative turned by 90°."""
    rng = np.random.default_rng(seed)
    rgb = feature_indices("rgb", RP)
    rows, rects, labels = [], [], []
    n_obj = N_CLASSES * PER_CLASS
    cid = 0
    for o in range(n_obj):
        c = o % N_CLASSES
        a, b = divmod(c, 2)
        for k in range(FRAMES_PER_OBJECT):
            fid = f"s-{o:02d}-{k}"
            cen = rng.uniform(200, 440, 2)
            axis = rng.uniform(0, np.pi)
            ext = np.array([30.0, 12.0])

            def feats(bit):
                x = rng.normal(0, NOISE, F).astype(np.float32)
                x[rgb[bit::2]] += 1.0  # every other RGB feature, offset by the bit
                return x

            base = {"frame_id": fid, "hypothesis": 1, "object_id": f"obj{o:02d}", "n_px": 900,
                    "centroid_m": [0.0, 0.0, 0.5], "normal": [0.0, 0.0, -1.0], "depth_m": 0.5,
                    "valid_share": 1.0, "hypothesis_source": "masks"}
            rows.append({**base, "region_id": 0, "level": "object", "parent_region": -1,
                         "centroid_px": list(cen), "axis_angle": axis, "extent_px": list(ext),
                         "features": feats(a).tolist(), "crop": None, "crop_origin_px": None,
                         "crop_cell_px": None})
            for s in range(SURFELS):
                rows.append({**base, "region_id": 1 + s, "level": "surfel", "parent_region": 0, "n_px": 100,
                             "centroid_px": list(cen), "axis_angle": axis, "extent_px": list(ext),
                             "features": feats(b).tolist(), "crop": None, "crop_origin_px": None,
                             "crop_cell_px": None})
            phi = np.mod(axis + np.radians(DOUBLED_DEG[c]) / 2, np.pi)
            good = rg.params_to_corners(np.array([[cen[0], cen[1], phi, 12.0, 60.0]]))[0]
            bad = rg.params_to_corners(np.array([[cen[0], cen[1], np.mod(phi + np.pi / 2, np.pi), 12.0, 60.0]]))[0]
            for corners, pos in ((good, True), (bad, False)):
                rects.append({"candidate_id": cid, "frame_id": fid, "corners": corners.reshape(8).tolist(),
                              "positive": pos})
                labels.append({"candidate_id": cid, "frame_id": fid, "object_id": f"obj{o:02d}", "pfc": 0.9 if pos else 0.1,
                               "n_samples": 10, "collision_free": True, "reachable": True, "feasible": pos})
                cid += 1
    regions = pa.Table.from_pylist(rows, schema=schemas.REGIONS.table_schema(RP))
    cats = pa.Table.from_pylist([{"object_id": f"obj{o:02d}", "source": "t", "category": f"class{o % N_CLASSES}",
                                  "material": None} for o in range(n_obj)], schema=schemas.OBJECT_CATEGORIES.schema)
    return (regions, pa.Table.from_pylist(rects, schema=schemas.RECTANGLES.schema),
            pa.Table.from_pylist(labels, schema=schemas.CANDIDATE_LABELS.schema), cats)


def _serial(fn, items, shared):
    return [fn(shared, *it) for it in items]


def _reversed(fn, items, shared):
    items = list(items)
    out = [fn(shared, *it) for it in reversed(items)]
    return out[::-1]


PARAMS = rf.RectangleForestParams(forest=jf.JointForestParams(n_trees=20, max_depth=5), n_folds=3,
                                  beta_sweep=(0.0, 1.0), omega_sweep=(), trees_sweep=(5,), subsets=("depth",),
                                  regressor=True, n_resamples=200)


@pytest.fixture(scope="module")
def planted():
    data = _planted()
    out = rf.run(*data, None, None, seed=3, split_seed=5, map=_serial, params=PARAMS)
    return data, out


def _metric(out, split, variant, metric, setting=""):
    m = out.tables["rectangle_metrics"].to_pandas()
    row = m[(m.split == split) & (m.variant == variant) & (m.metric == metric) & (m.setting == setting)]
    assert len(row) == 1, (split, variant, metric, setting)
    return row.iloc[0]


def test_outputs_follow_their_schemas(planted):
    _, out = planted
    for name, table in out.tables.items():
        assert table.schema.equals(schemas.DATASETS[name].schema), name
    files = out.artifacts["rectangle_model"].files
    model = rf.load_artifact("rectangle_model", files)
    assert model["meta"]["classes"] == [f"class{c}" for c in range(N_CLASSES)]
    assert model["object"].n_trees == PARAMS.forest.n_trees


def test_fused_recognition_beats_each_level_when_each_sees_half_the_class(planted):
    _, out = planted
    for split in ("image", "object"):
        fused = _metric(out, split, "fused", "recognition_accuracy", "maps=rgbd").value
        obj = _metric(out, split, "object_only", "recognition_accuracy", "maps=rgbd").value
        surf = _metric(out, split, "surfel_only", "recognition_accuracy", "maps=rgbd").value
        assert fused >= obj + 0.2 and fused >= surf + 0.2, (split, fused, obj, surf)
        assert max(obj, surf) <= 0.65  # one bit of two: about half right
        # the depth maps carry no class signal here: recognition from them is near chance
        depth = _metric(out, split, "fused", "recognition_accuracy", "maps=depth").value
        assert depth < fused - 0.2


def test_rectangles_follow_the_class_and_fused_is_at_least_each_level(planted):
    _, out = planted
    for split in ("image", "object"):
        fused = _metric(out, split, "fused", "rectangle_accuracy").value
        assert fused >= _metric(out, split, "object_only", "rectangle_accuracy").value
        assert fused >= _metric(out, split, "surfel_only", "rectangle_accuracy").value
        assert fused > 0.5, (split, fused)
        # an open table (no crops): every jaw box is empty, so selective keeps the fused rectangle
        assert _metric(out, split, "selective", "rectangle_accuracy").value == fused


def test_metrics_equal_a_recomputation_from_the_predictions(planted):
    (regions, rects, labels, cats), out = planted
    pred = out.tables["rectangle_predictions"].to_pandas()
    truth = rects.to_pandas()
    for (split, variant), g in pred.groupby(["split", "variant"]):
        ok = []
        for _, r in g.iterrows():
            t = truth[(truth.frame_id == r.frame_id) & truth.positive]
            tc = np.stack(t.corners.to_numpy()).reshape(-1, 4, 2)
            # independent rule: angle within 30 deg (mod pi), Jaccard > 0.25 by a pixel grid
            p = np.asarray(r.corners).reshape(4, 2)
            ok.append(bool(rg.rectangle_matches(p[None], tc).any()))
            assert ok[-1] == r.correct
        m = _metric(out, split, variant, "rectangle_accuracy")
        assert m.value == pytest.approx(np.mean(ok)) and m.n_rows == len(ok)
        assert m.lo <= m.value <= m.hi


def test_same_bytes_for_any_task_order_and_seed_sensitivity(planted):
    data, out = planted
    again = rf.run(*data, None, None, seed=3, split_seed=5, map=_reversed, params=PARAMS)
    for name in out.tables:
        assert out.tables[name].equals(again.tables[name]), name
    assert out.artifacts["rectangle_model"].files == again.artifacts["rectangle_model"].files
    other = rf.run(*data, None, None, seed=4, split_seed=5, map=_serial, params=PARAMS)
    assert other.artifacts["rectangle_model"].files != out.artifacts["rectangle_model"].files


def test_no_known_object_is_a_clear_bad_input():
    from graspforge.stages import BadInput

    regions, rects, labels, cats = _planted()
    anon = regions.set_column(regions.schema.get_field_index("object_id"), "object_id",
                              pa.nulls(regions.num_rows, pa.string()))
    with pytest.raises(BadInput, match="rendered scenes"):
        rf.run(anon, rects, labels, cats, None, None, seed=0, split_seed=0, map=_serial, params=PARAMS)


@pytest.mark.parametrize("bad", [dict(n_folds=1), dict(splits=("pixel",)), dict(beta=1.5),
                                 dict(trees_sweep=(500,)), dict(subsets=("thermal",)),
                                 dict(omega_sweep=(2.0,)), dict(n_resamples=10),
                                 dict(tip_depth_m=0.05)])
def test_bad_params_are_refused(bad):
    with pytest.raises(ValueError):
        rf.RectangleForestParams(**bad)


def test_selective_candidates_must_lie_on_their_object_and_prefer_free_jaws():
    """A hand-built obstacle crop: the object (depth 0.50 m) fills the centre, a wall 2 cm
    taller (0.48 m) stands 3.5 cm beside its right edge. A rectangle across the object toward the wall gets a
    small free space, the one turned 90° a free one, a rectangle beside the object is refused."""
    K = np.array([[600.0, 0, 320], [0, 600.0, 240], [0, 0, 1]])
    cell, origin = 2.0, np.array([256.0, 176.0])  # 64 x 64 cells of 2 px: x 256..384, y 176..304
    crop = np.full((64, 64), np.nan, dtype=np.float32)
    crop[22:42, 22:42] = 0.50                      # the object: x 300..340, y 220..260 (4 cm wide)
    crop[:, 52:56] = 0.48                          # a wall at x 360..368 (3.5 cm right of the object)
    params = rf.RectangleForestParams()
    rects = np.array([[320.0, 240.0, 0.0, 20.0, 60.0],          # closes along x: right jaw faces the wall
                      [320.0, 240.0, np.pi / 2, 20.0, 60.0],    # closes along y: open space
                      [280.0, 200.0, np.pi / 2, 20.0, 60.0]])   # beside the object
    score, on_object = rf._free_space_scores(rects, 0.50, (crop, origin, cell), K, params)
    assert on_object.tolist() == [True, True, False]
    assert score[1] == pytest.approx(1.0) and score[0] < 0.5
