"""Dataset stages end to end (pfc_forest, forest, evaluation) on a real LocalCluster: what they
commit, that no held-out scene or object reaches any fitted quantity, caching, worker-count
independence and the skip reasons of data they cannot learn from."""
from __future__ import annotations

import shutil

import numpy as np
import pytest

from graspforge.pipeline.params import build_params
import yaml

from graspforge.pipeline.catalog import Catalog
from graspforge.pipeline.runner import RunOptions, run_pipeline
from graspforge.pipeline.store import Store
from graspforge.schemas.descriptors import REGISTRY
from graspforge.stages.models.balanced_forest import predict_proba_fast
from graspforge.stages.models.pfc_forest import PfcForestParams, pfc_forest
from graspforge.stages.models.forest import SceneForestParams, _filled, feature_matrix, scene_forest, serial_map
from tests.helpers import dataset_files, ycb

OBJECTS = ["011_banana", "055_baseball", "061_foam_brick", "005_tomato_soup_can"]
FOREST = {"model": {"n_trees": 16}, "trees_per_task": 8, "n_folds": 4, "ablations": ["no_balancing"]}
SCREEN = {"n_folds": 4, "n_inner": 2, "model": {"n_trees": 12}, "trees_per_task": 12, "n_repeats": 2,
          "k_grid": [4, 8, 16, 32],
          "variants": ["no_stability", "marginal", "no_latency", "impurity_ranked", "permutation_ranked"]}
PFC = {"model": {"n_trees": 8}, "trees_per_task": 4, "n_folds": 4}


def _catalog(folder):
    folder.mkdir(parents=True, exist_ok=True)
    for oid in OBJECTS:
        (folder / "meshes" / oid).mkdir(parents=True, exist_ok=True)
        shutil.copyfile(ycb(oid), folder / "meshes" / oid / "model.obj")
    cat = {
        "sources": {
            "ycb": {"kind": "meshes", "glob": "meshes/*/model.obj", "units": "m", "id": "{parent}"},
            "bin": {"kind": "rendered_scenes", "meshes": "ycb", "scenes": 8,
                    # the sample catalog's tray: low walls, objects spread out (feasible grasps)
                    "render": {"objects_per_scene": [3, 4], "width": 320, "height": 240,
                               "fx": 300.0, "fy": 300.0, "bin_height": 0.05, "pack": False}},
        },
        "params": {"grasps": {"n_grasps": 40}, "candidates": {"n_candidates": 24},
                   "replicas": {"n_replicas": 2}, "forest": FOREST, "pfc_forest": PFC,
                   "screening": SCREEN,
                   "evaluation": {"n_resamples": 200},
                   # the rectangle forests on this small catalog: few trees, one point per sweep
                   "rectangle_forest": {"forest": {"n_trees": 6}, "n_folds": 3, "beta_sweep": [0.5],
                                        "omega_sweep": [0.3], "trees_sweep": [3], "subsets": ["rgb"],
                                        "n_resamples": 200}},
    }
    path = folder / "catalog.yaml"
    path.write_text(yaml.safe_dump(cat, sort_keys=False))
    return path


@pytest.fixture(scope="module")
def run2(tmp_path_factory, cluster2):
    folder = tmp_path_factory.mktemp("models")
    cat = _catalog(folder / "cat")
    result = run_pipeline(cat, folder / "store", RunOptions(scheduler=cluster2, progress=False))
    return cat, folder / "store", result


def _read(store_root, name):
    store = Store(store_root)
    return store.read_dataset(name, store.current()["datasets"][name])


def test_model_datasets_are_committed(run2):
    cat, store_root, result = run2
    stages = result.manifest["dataset_stages"]
    for name in ("pfc_forest", "screening", "forest", "evaluation"):
        assert stages[name]["status"] == "ok", stages[name]
    labels = _read(store_root, "candidate_labels")
    preds = _read(store_root, "scene_predictions").to_pandas()
    models = {"forest", "forest_all", "forest_uncalibrated", "logistic", "svm_rbf", "xgboost",
              "sklearn_rf", "forest[no_stability]", "forest[marginal]", "forest[no_latency]",
              "forest[impurity_ranked]", "forest[permutation_ranked]", "forest[no_balancing]"}
    assert set(preds["model"]) == models
    # every labelled candidate is scored exactly once per model, out of fold
    for m, g in preds.groupby("model"):
        assert sorted(g["candidate_id"]) == sorted(labels["candidate_id"].to_pylist()), m
    assert preds["score"].between(0, 1).all()
    feas = dict(zip(labels["candidate_id"].to_pylist(), labels["feasible"].to_pylist()))
    assert (preds["label"] == preds["candidate_id"].map(feas)).all()
    # one fold per scene
    assert (preds.groupby("frame_id")["fold"].nunique() == 1).all()

    pfc = _read(store_root, "pfc_predictions").to_pandas()
    assert set(pfc["model"]) == {"forest", "median", "antipodality_line"}
    assert (pfc.groupby("object_id")["fold"].nunique() == 1).all()
    pp = _read(store_root, "patch_pairs")
    assert sorted(pfc.loc[pfc.model == "forest", "grasp_id"]) == sorted(pp["grasp_id"].to_pylist())

    metrics = _read(store_root, "metrics").to_pandas()
    row = metrics[(metrics.path == "scene") & (metrics.model == "forest") & (metrics.metric == "roc_auc")]
    assert len(row) == 1 and row.ci_low.iloc[0] <= row.value.iloc[0] <= row.ci_high.iloc[0]
    assert row.n_clusters.iloc[0] == 8
    assert set(metrics[metrics.path == "pfc"].metric) == {"mae", "weighted_auc"}
    acc = _read(store_root, "acceptance").to_pandas()
    assert sorted(set(acc.threshold)) == [0.60, 0.72, 0.82]
    # latency and timing notes for the report
    lat = result.manifest["latency"]["scene_seconds"]
    assert set(lat) == set(preds["frame_id"]) and all(v["features_s"] > 0 for v in lat.values())
    # the frozen set's own descriptor time: its groups' own work and preparations, at most all
    assert all(0 < v["features_selected_s"] <= v["features_s"] for v in lat.values())
    assert result.manifest["pfc_timing"]["predict_ms_per_grasp"] > 0


def test_forest_model_artifact_loads_and_scores(run2):
    cat, store_root, _ = run2
    art = Catalog(cat, store=store_root).load("forest_model")
    # the run's model is the forest on the frozen (screened on all rows) feature set
    fs = _read(store_root, "feature_selection").to_pandas()
    frozen = fs[(fs.fold == -1) & (fs.variant == "main") & fs.selected].sort_values("rank")
    assert list(art.selected_indices) == frozen["feature_index"].tolist()
    names = [d.name for d in REGISTRY]
    assert art.feature_names == tuple(names[i] for i in art.selected_indices)
    data = feature_matrix(_read(store_root, "descriptors"), _read(store_root, "candidate_labels"))
    med = np.load(Store(store_root).root / Store(store_root).current()["datasets"]["forest_model"]["path"]
                  / "medians.npy")
    x = data["X"][:, art.selected_indices]
    p = art.forest.predict_proba(_filled(x, med))
    assert p.shape == (len(data["y"]),) and np.all((p >= 0) & (p <= 1))
    # the final forest saw every row: it must separate its own training data
    raw = predict_proba_fast(art.forest.arrays, _filled(x, med))
    assert raw[data["y"] == 1].mean() > raw[data["y"] == 0].mean()


def _recording_map(log):
    def run(fn, items, shared):
        log.extend(items)
        return serial_map(fn, items, shared)
    return run


def test_no_held_out_scene_reaches_fitting(run2):
    _, store_root, _ = run2
    desc, labels = _read(store_root, "descriptors"), _read(store_root, "candidate_labels")
    params = build_params(SceneForestParams, FOREST, "forest")
    log: list = []
    res = scene_forest(desc, labels, None, params=params, seed=7, map=_recording_map(log))
    data = feature_matrix(desc, labels)
    frame_of = dict(zip(data["candidate_id"], data["frame_id"]))
    cid = data["candidate_id"]
    test_frames = [{frame_of[c] for c in sp["test"]} for sp in res.splits]
    assert set().union(*test_frames) == set(data["frame_id"])  # every scene tested once
    for sp, tf in zip(res.splits, test_frames):
        for part in ("fit", "val"):
            assert not ({frame_of[c] for c in sp[part]} & tf), part
    fit_sets = [set(sp["fit"]) for sp in res.splits]
    train_sets = [set(sp["fit"]) | set(sp["val"]) for sp in res.splits]
    trees = [it for it in log if it[0] == "trees"]
    bases = [it for it in log if it[0] == "baseline"]
    assert trees and bases
    for it in trees:
        rows = set(cid[it[1]])
        # a chunk of trees fits one fold's fitting part (calibration forest), its whole training
        # part (the refitted scoring forest) or the final model (all rows)
        assert rows in fit_sets or rows in train_sets or rows == set(cid), \
            "tree rows are not a fitting or training part"
    for _, name, train, test, *_ in bases:
        assert not ({frame_of[c] for c in cid[train]} & {frame_of[c] for c in cid[test]}), name


def test_no_held_out_object_reaches_the_regression(run2):
    _, store_root, _ = run2
    pp = _read(store_root, "patch_pairs")
    log: list = []
    res = pfc_forest(pp, params=build_params(PfcForestParams, PFC, "pfc_forest"), seed=3, map=_recording_map(log))
    preds = res.predictions.to_pandas()
    t = pp.sort_by([("object_id", "ascending"), ("grasp_id", "ascending")])
    objects = np.asarray(t["object_id"].to_pylist())
    fold_objects = preds.groupby("fold")["object_id"].agg(set).to_dict()
    for rows, *_ in log:
        trained = set(objects[rows])
        held = [k for k, objs in fold_objects.items() if not (objs & trained)]
        assert len(held) == 1, "a tree chunk must train on every object but one fold's"
    assert len(log) == 4 * 2  # 4 folds x 2 chunks of 4 trees


def test_rerun_is_cached_and_writes_nothing(run2):
    cat, store_root, _ = run2
    before = dataset_files(store_root)
    again = run_pipeline(cat, store_root, RunOptions(workers=1, progress=False))
    for name in ("pfc_forest", "screening", "forest", "evaluation"):
        assert again.manifest["dataset_stages"][name].get("cached") is True
    assert again.manifest["cluster"]["mode"].startswith("none")
    assert dataset_files(store_root) == before


def test_one_and_two_workers_give_identical_model_datasets(run2, tmp_path, cluster1):
    cat, store_root, _ = run2
    run_pipeline(cat, tmp_path / "store", RunOptions(scheduler=cluster1, progress=False))
    a, b = dataset_files(store_root), dataset_files(tmp_path / "store")
    for name in ("scene_predictions", "replica_predictions", "pfc_predictions", "metrics",
                 "comparisons", "acceptance", "forest_model", "feature_selection", "subset_curve"):
        ka = {k: v for k, v in a.items() if k.startswith(name + "/")}
        kb = {k: v for k, v in b.items() if k.startswith(name + "/")}
        assert ka and ka == kb, name


def test_stages_without_enough_data_are_skipped_with_a_reason(tmp_path, cluster1):
    (tmp_path / "m" / "banana").mkdir(parents=True)
    shutil.copyfile(ycb("011_banana"), tmp_path / "m" / "banana" / "model.obj")
    cat = tmp_path / "catalog.yaml"
    cat.write_text(yaml.safe_dump({
        "sources": {"ycb": {"kind": "meshes", "glob": "m/*/model.obj", "units": "m", "id": "{parent}"}},
        "params": {"grasps": {"n_grasps": 20}}}))
    res = run_pipeline(cat, tmp_path / "store", RunOptions(scheduler=cluster1, progress=False))
    st = res.manifest["dataset_stages"]
    assert st["pfc_forest"]["status"] == "skipped" and "2 objects" in st["pfc_forest"]["reason"]
    assert st["forest"]["status"] == "skipped" and "descriptors" in st["forest"]["reason"]
    assert st["evaluation"]["status"] == "skipped"
    assert res.committed and "pfc_predictions" not in Store(tmp_path / "store").current()["datasets"]


def test_screening_of_a_fold_never_sees_its_held_out_scenes(run2):
    """Scramble the descriptors of one outer fold's test scenes: that fold's selection (and its
    provenance numbers) must not move; the frozen set, screened on all rows, may."""
    from graspforge.stages.models import screening
    from graspforge.stages.models.splits import group_folds

    _, store_root, _ = run2
    store = Store(store_root)
    cur = store.current()["datasets"]
    desc, labels = _read(store_root, "descriptors"), _read(store_root, "candidate_labels")
    params = build_params(screening.STAGE.params, SCREEN, "screening")
    replicas = store.read_dataset("replicas", cur["replicas"])

    def screen(descriptors):
        out = screening.run(descriptors, labels, replicas, params=params, seed=11, split_seed=5,
                            map=serial_map)
        return out.tables["feature_selection"].to_pandas()

    base = screen(desc)
    frames = np.asarray(labels["frame_id"].to_pylist())
    folds = group_folds(np.unique(frames), 4, seed=5)
    held = set(np.unique(frames)[folds == 0])
    d = desc.to_pandas()
    rng = np.random.default_rng(0)
    rows = d.frame_id.isin(held).to_numpy()
    cols = [c for c in d.columns if c not in ("candidate_id", "frame_id")]
    d.loc[rows, cols] = rng.permutation(d.loc[rows, cols].to_numpy())  # scramble held-out rows
    import pyarrow as pa
    scrambled = screen(pa.Table.from_pandas(d, schema=desc.schema, preserve_index=False))
    a, b = base[base.fold == 0].reset_index(drop=True), scrambled[scrambled.fold == 0].reset_index(drop=True)
    assert a.equals(b), "fold 0's screening changed when only its held-out scenes changed"
    assert not base[base.fold == -1].reset_index(drop=True).equals(
        scrambled[scrambled.fold == -1].reset_index(drop=True)), "the scramble had no effect at all"


def test_report_of_the_real_run_renders_every_figure_in_chromium(run2):
    """The report of a real pipeline run (not synthetic tables): every section has its data,
    every figure renders in headless Chromium, and the page logs nothing."""
    import re

    from graspforge.report.html import build_report
    from tests.browser import render_in_chromium

    _, store_root, result = run2
    path = build_report(store_root, result.run_id)
    html = path.read_text()
    assert 'class="section-error"' not in html and "not in this run" not in html
    names = re.findall(r'data-figure="([^"]+)"', html)
    assert {"roc", "pr", "reliability", "coverage", "latency_ecdf", "robustness", "pfc_residuals",
            "pool_contraction", "subset_frontier", "cpi_vs_marginal"} <= set(names)
    dom, console = render_in_chromium(path)
    loaded = int(re.search(r'data-figures-loaded="(\d+)"', dom).group(1))
    total = int(re.search(r'data-figures-total="(\d+)"', dom).group(1))
    assert loaded == total == len(names)
    assert console == []
    assert "forest_all" in html  # the selected-against-unselected comparison is there
