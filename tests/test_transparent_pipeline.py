"""The transparent-object system end to end on a real store (METHODS H1-H5).

One small pipeline (tests/transparent_store.py: six YCB scans, two of them rendered
transparent, 16 bin scenes at 320x240 on three backgrounds, the sweep at r = 0.3 and 0.5, six
trees) run on a 2-worker LocalCluster up to ``transparent_study``. Checked against independent recomputations:

- the completion stored with every frame is ``complete_depth`` of its depth in its workspace;
- the sweep's level 0 is the nominal frame: its 126 values equal the ``descriptors`` dataset
  bit for bit, its confidence groups equal a fresh ``compute_confidence_descriptors``;
- each level removes exactly ``Σ_k round(r·|V_k|)`` pixels (recounted from the frame arrays);
- the confidence separates wrong from right depth on the transparent scenes (pooled AUC);
- the study's tables are those of the same stage function run serially in this process
  (identical bytes whatever ran it).
"""
from __future__ import annotations

import numpy as np
import pytest

from graspforge.pipeline.catalog import Catalog

from tests.transparent_store import PARAMS, RATIOS  # noqa: E402


@pytest.fixture(scope="module")
def store(transparent_store):
    return transparent_store[0]


def _frames(cat):
    ds = cat.store.read_dataset("frames", cat._datasets()["frames"])
    return ds["index"].to_pylist(), ds["arrays"]


def test_frames_carry_the_completion_of_their_depth(store):
    from graspforge.stages.scene.depth_completion import CompletionParams, complete_depth

    cat = Catalog(store=store)
    rows, arrays = _frames(cat)
    assert rows and all(r["has_completion"] for r in rows)
    for r in rows[:4]:
        g = arrays[r["frame_id"]]
        depth = np.asarray(g["depth"][...])
        ws = np.asarray(g["workspace"][...]).astype(bool)
        c = complete_depth(depth, region=ws, params=CompletionParams())
        for name in ("depth_completed", "depth_sigma", "confidence"):
            np.testing.assert_array_equal(np.asarray(g[name][...]), getattr(c, name), err_msg=name)
        conf = np.asarray(g["confidence"][...])
        assert conf.dtype == np.float32 and conf.min() >= 0 and conf.max() <= 1
    # the three maps load with the frames, as xarray too
    xa = cat.load("frames", as_xarray=True)
    assert {"depth_completed", "depth_sigma", "confidence", "depth_true"} <= set(xa.data_vars)


def test_level_zero_is_the_nominal_frame(store):
    from graspforge.schemas.descriptors import REGISTRY
    from graspforge.stages.scene.confidence_descriptors import compute_confidence_descriptors
    from graspforge.stages.scene.rgbd import frame_from_record

    cat = Catalog(store=store)
    sweep = cat.store.read_dataset("depth_sweep", cat._datasets()["depth_sweep"])
    ids = sweep["index"].column("candidate_id").to_numpy()
    values = np.asarray(sweep["arrays"]["values"][...])
    assert values.shape[1] == 1 + len(RATIOS)
    desc = cat.load("descriptors", as_pandas=True).set_index("candidate_id")
    names = [d.name for d in REGISTRY]
    np.testing.assert_array_equal(values[:, 0, :len(names)], desc.loc[ids, names].to_numpy(np.float32))
    # the confidence groups of one frame, recomputed here from the stored frame
    rows, arrays = _frames(cat)
    row = rows[0]
    frame = frame_from_record(row, {k: np.asarray(arrays[row["frame_id"]][k][...])
                                    for k in arrays[row["frame_id"]].array_keys()})
    cands = cat.load("candidates", filters=[("frame_id", "=", row["frame_id"])])
    filled = ~np.isfinite(frame.depth) & np.isfinite(frame.depth_completed)
    conf, _ = compute_confidence_descriptors(frame, cands, frame.depth_completed, frame.confidence, filled)
    sel = np.searchsorted(ids, cands.column("candidate_id").to_numpy()) if np.all(np.diff(ids) > 0) else \
        np.array([int(np.flatnonzero(ids == c)[0]) for c in cands.column("candidate_id").to_numpy()])
    np.testing.assert_array_equal(values[sel, 0, len(names):], conf)
    # depth removal changes the depth groups at higher levels, never the appearance group
    a = np.array([d.group == "a" for d in REGISTRY])
    np.testing.assert_array_equal(values[:, 1:, :len(names)][:, :, a],
                                  np.repeat(values[:, :1, :len(names)][:, :, a], len(RATIOS), axis=1))


def test_each_level_removes_exactly_the_requested_share(store):
    cat = Catalog(store=store)
    rows, arrays = _frames(cat)
    levels = cat.load("depth_sweep_levels", as_pandas=True)
    checked = 0
    for r in rows:
        g = arrays[r["frame_id"]]
        masks, depth = np.asarray(g["masks"][...]), np.asarray(g["depth"][...])
        labels = [k for k, t in enumerate(r["transparent"], start=1) if t]
        valid = np.isfinite(depth)
        n_valid = [int(((masks == k) & valid).sum()) for k in labels]
        lv = levels[levels.frame_id == r["frame_id"]].sort_values("level")
        assert lv.missing_ratio.tolist() == [0.0, *RATIOS]
        for ratio, n_removed, n_target in zip(lv.missing_ratio, lv.n_removed, lv.n_target_valid):
            assert n_target == sum(n_valid)
            assert n_removed == sum(round(ratio * n) for n in n_valid)
        checked += bool(labels)
    assert checked >= 4  # frames with a transparent object


def test_confidence_separates_wrong_depth(store):
    cat = Catalog(store=store)
    met = cat.load("transparent_metrics", as_pandas=True)
    auc = met[(met.metric == "confidence_auc_transparent") & (met.missing_ratio == 0)]
    assert len(auc) == 1 and auc.value.iloc[0] > 0.7
    # share of wrong depth on the transparent pixels: the sensor model makes some
    assert 0.05 < auc.extra.iloc[0] < 0.9


def test_study_tables_are_reproduced_by_a_serial_run(store):
    from graspforge.stages.models import transparent_study as ts

    cat = Catalog(store=store)
    ds = cat._datasets()
    rd = lambda n: cat.store.read_dataset(n, ds[n])  # noqa: E731
    from graspforge.pipeline.params import build_params
    from graspforge.seeds import derive_seed

    params = build_params(ts.TransparentStudyParams, PARAMS["transparent_study"], "transparent_study")
    seed = derive_seed(0, "transparent_study", "dataset")  # the engine's: run seed 0
    out = ts.run(rd("depth_sweep"), rd("depth_sweep_levels"), rd("candidate_labels"), rd("frames"),
                 params=params, seed=seed, map=lambda fn, items, shared: [fn(shared, *i) for i in items])
    for name, table in out.tables.items():
        import pandas as pd

        stored = cat.load(name)
        pd.testing.assert_frame_equal(stored.to_pandas(), table.cast(stored.schema).to_pandas(),
                                      check_exact=True, obj=name)  # NaN equals NaN here
    met = out.tables["transparent_metrics"].to_pandas()
    assert set(met.method) >= set(ts.METHODS)
    succ = met[(met.metric == "success") & (met.split == "test")]
    assert len(succ) == len(ts.METHODS) * (1 + len(RATIOS))
    ok = succ.dropna(subset=["value"])
    assert ((ok.lo <= ok.value) & (ok.value <= ok.hi)).all()
