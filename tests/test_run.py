"""The pipeline end to end on real meshes, on real LocalClusters: outputs, determinism across
worker counts, caching, incremental reruns, --only, user grasps and bad input."""
from __future__ import annotations

import hashlib
import json
import shutil

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import trimesh
import yaml

from graspforge.pipeline.catalog import Catalog
from graspforge.pipeline.query import run_query
from graspforge.pipeline.runner import RunOptions, StrictFailure, run_pipeline
from graspforge.pipeline.store import Store
from tests.helpers import AWKWARD, dataset_files, write_catalog, ycb

MESHES = {"011_banana": ycb("011_banana"), "061_foam_brick": ycb("061_foam_brick"),
          "025_mug": ycb("025_mug")}


def run(catalog, store, scheduler, **kw):
    return run_pipeline(catalog, store, RunOptions(scheduler=scheduler, progress=False, **kw))


@pytest.fixture(scope="module")
def small(tmp_path_factory, cluster2):
    """A 3-mesh catalog run once on two workers (shared by the read-only checks below)."""
    folder = tmp_path_factory.mktemp("small")
    cat = write_catalog(folder / "cat", MESHES, masses={"011_banana": 0.066})
    result = run(cat, folder / "store", cluster2)
    return cat, folder / "store", result


def test_every_dataset_is_committed_and_aligned(small):
    cat, store_root, result = small
    store = Store(store_root)
    cur = store.current()["datasets"]
    # the mesh half and the patch-pair regression with its evaluation (no scenes: no scene model)
    assert set(cur) == {"objects", "object_categories", "grasps", "robustness", "patches", "patch_pairs", "quarantine",
                        "grasp_coverage", "pfc_predictions", "metrics", "comparisons", "acceptance",
                        "convex_parts", "grasp_sim"}  # the physics check (A6): off, empty
    assert result.manifest["dataset_stages"]["forest"]["status"] == "skipped"
    grasps = store.read_dataset("grasps", cur["grasps"])
    rob = store.read_dataset("robustness", cur["robustness"])
    pairs = store.read_dataset("patch_pairs", cur["patch_pairs"])
    patches = store.read_dataset("patches", cur["patches"])
    objects = store.read_dataset("objects", cur["objects"])
    assert sorted(objects["object_id"].to_pylist()) == sorted(MESHES)
    assert 0 < grasps.num_rows <= 20 * len(MESHES)
    gid = grasps["grasp_id"].to_pylist()
    assert len(set(gid)) == len(gid)
    assert rob["grasp_id"].to_pylist() == gid == pairs["grasp_id"].to_pylist()
    assert patches["index"]["grasp_id"].to_pylist() == gid
    np.testing.assert_array_equal(patches["arrays"]["grasp_id"][...], np.array(gid))
    assert patches["arrays"]["depth"].shape == (len(gid), 2, 15, 15)
    n = rob["n_samples"].to_numpy()
    s = rob["n_success"].to_numpy()
    np.testing.assert_allclose(rob["pfc"].to_numpy(), (s + 1) / (n + 2))
    np.testing.assert_allclose(rob["pfc_mean"].to_numpy(), s / n)
    assert (n == 100).all()  # dexnet2016
    # masses come from the catalog, and are null when it has none
    m = dict(zip(objects["object_id"].to_pylist(), objects["mass_kg"].to_pylist()))
    assert m["011_banana"] == pytest.approx(0.066) and m["025_mug"] is None


def test_manifest_records_config_versions_and_inputs(small):
    cat, store_root, result = small
    man = json.loads(result.manifest_path.read_text())
    for oid, src in MESHES.items():
        assert man["inputs"][oid]["sha256"] == hashlib.sha256(src.read_bytes()).hexdigest()
    assert man["params"]["grasps"]["n_grasps"] == 20
    assert man["params"]["robustness"]["profile"] == "dexnet2016"
    assert {"numpy", "trimesh", "pyarrow", "dask", "python-fcl", "mujoco", "coacd"} <= set(man["versions"])
    assert "not installed" not in {man["versions"][k] for k in ("mujoco", "coacd", "scikit-learn", "xgboost-cpu")}
    assert man["committed"] and man["stages"]["objects"]["computed"] == len(MESHES)
    assert json.loads((store_root / "current.json").read_text())["committed_by"] == result.run_id


def test_query_and_catalog_api_read_the_committed_store(small):
    cat, store_root, _ = small
    cols, rows = run_query(Store(store_root), "SELECT count(*) FROM grasps g JOIN robustness r USING (grasp_id)")
    t = Catalog(cat, store=store_root).load("grasps")
    assert rows[0][0] == t.num_rows
    banana = Catalog(cat, store=store_root).load("robustness", filters=[("object_id", "=", "011_banana")])
    assert set(banana["object_id"].to_pylist()) == {"011_banana"}


def test_rerun_with_nothing_changed_does_no_work(small, cluster2):
    cat, store_root, _ = small
    before = {p: p.stat().st_mtime_ns for p in store_root.rglob("*") if "runs" not in p.parts}
    current = (store_root / "current.json").read_bytes()
    again = run(cat, store_root, cluster2)
    assert all(s["computed"] == 0 for s in again.manifest["stages"].values())
    assert not again.committed and (store_root / "current.json").read_bytes() == current
    after = {p: p.stat().st_mtime_ns for p in store_root.rglob("*") if "runs" not in p.parts}
    assert after == before


def test_one_and_two_workers_give_identical_bytes(tmp_path, cluster1, cluster2):
    cat = write_catalog(tmp_path / "cat", MESHES)
    a = run(cat, tmp_path / "a", cluster1)
    b = run(cat, tmp_path / "b", cluster2, batch_size=1)
    fa, fb = dataset_files(tmp_path / "a"), dataset_files(tmp_path / "b")
    assert fa.keys() == fb.keys() and len(fa) >= 6
    assert all(fa[k] == fb[k] for k in fa)
    assert a.manifest["outputs"] == b.manifest["outputs"]
    # another seed gives other labels
    c = run(cat, tmp_path / "c", cluster2, seed=1)
    assert c.manifest["outputs"]["robustness"]["version"] != a.manifest["outputs"]["robustness"]["version"]


def test_editing_adding_removing_meshes_recomputes_only_those(tmp_path, cluster2):
    cat = write_catalog(tmp_path / "cat", MESHES)
    run(cat, tmp_path / "store", cluster2)
    # edit: the banana scaled by 0.9; add: the baseball
    banana = tmp_path / "cat/meshes/011_banana/model.obj"
    m = trimesh.load(banana, force="mesh", process=False)
    m.apply_scale(0.9)
    m.export(banana)
    shutil.copytree(ycb("055_baseball").parent, tmp_path / "cat/meshes/055_baseball")
    # status names the edit and the addition before anything runs
    from graspforge.pipeline.catalog import read_catalog
    from graspforge.pipeline.plan import dataset_stage_status, entry_changes, make_plan

    store = Store(tmp_path / "store")
    plan = make_plan(read_catalog(cat), store, seed=0)
    ch = entry_changes(plan, store)
    assert (ch["new"], ch["changed"], ch["removed"]) == (["055_baseball"], ["011_banana"], [])
    assert dataset_stage_status(plan, store, ch)["pfc_forest"].startswith("rerun")
    r = run(cat, tmp_path / "store", cluster2)
    assert {k: v["computed"] for k, v in r.manifest["stages"].items()} == {
        "objects": 2, "object_categories": 2, "grasps": 2, "robustness": 2, "patches": 2, "patch_pairs": 2,
        "convex_parts": 2, "grasp_sim": 2}  # the physics check is off: empty units, no CoACD
    # the result equals a clean build of the edited catalog
    clean = run(cat, tmp_path / "clean", cluster2)
    assert dataset_files(tmp_path / "store") == dataset_files(tmp_path / "clean")
    # remove one: it disappears from the committed version, nothing is recomputed
    shutil.rmtree(tmp_path / "cat/meshes/025_mug")
    ch = entry_changes(make_plan(read_catalog(cat), store, seed=0), store)
    assert (ch["new"], ch["changed"], ch["removed"]) == ([], [], ["025_mug"])
    r = run(cat, tmp_path / "store", cluster2)
    assert all(v["computed"] == 0 for v in r.manifest["stages"].values())
    objects = pq.read_table(tmp_path / "store" / r.manifest["outputs"]["objects"]["path"])
    assert "025_mug" not in objects["object_id"].to_pylist()
    assert clean.manifest["outputs"]["objects"]["rows"] == 4


def test_only_runs_a_stage_and_what_it_needs(tmp_path, cluster2):
    cat = write_catalog(tmp_path / "cat", {"011_banana": MESHES["011_banana"]})
    r = run(cat, tmp_path / "store", cluster2, only=["grasps"])
    assert list(r.manifest["stages"]) == ["objects", "grasps"]
    assert set(Store(tmp_path / "store").current()["datasets"]) == {"objects", "grasps", "quarantine"}
    # the full run afterwards reuses those units
    r = run(cat, tmp_path / "store", cluster2)
    assert r.manifest["stages"]["grasps"]["computed"] == 0 and r.manifest["stages"]["robustness"]["computed"] == 1


def test_user_grasps_are_labelled_and_unknown_objects_quarantined(tmp_path, cluster2):
    box = trimesh.creation.box(extents=(0.05, 0.03, 0.1))
    (tmp_path / "box.obj").write_text(trimesh.exchange.obj.export_obj(box))
    cat_dir = tmp_path / "cat"
    grasps = pa.table({
        "object_id": ["box", "box", "ghost"],
        "center": [[0.0, 0.0, 0.0], [0.0, 0.0, 0.02], [0.0, 0.0, 0.0]],
        "axis": [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]],
        "width": [0.05, 0.03, 0.05],
    })
    cat_dir.mkdir()
    pq.write_table(grasps, cat_dir / "planner.parquet")
    cat = write_catalog(cat_dir, {"box": tmp_path / "box.obj"},
                        params={"grasps": {"n_grasps": 5}},
                        extra_sources={"planner": {"kind": "grasps", "path": "planner.parquet"}})
    run(cat, tmp_path / "store", cluster2)
    store = Store(tmp_path / "store")
    cur = store.current()["datasets"]
    g = store.read_dataset("grasps", cur["grasps"]).to_pandas()
    user = g[g["origin"] == "planner"]
    assert len(user) == 2
    # closing the jaws on a box finds the faces: contacts at ±half extent, normals exact
    row = user[user["sample_index"] == 0].iloc[0]
    np.testing.assert_allclose(sorted([row["c1"][0], row["c2"][0]]), [-0.025, 0.025], atol=1e-9)
    np.testing.assert_allclose(np.abs(row["n1"]), [1, 0, 0], atol=1e-9)
    rob = store.read_dataset("robustness", cur["robustness"]).to_pandas().set_index("grasp_id")
    # a grasp across parallel faces of a box is robust under the dexnet2016 noise
    assert (rob.loc[user["grasp_id"], "pfc"] > 0.8).all()
    q = store.read_dataset("quarantine", cur["quarantine"]).to_pylist()
    assert [x["entry"] for x in q] == ["planner/ghost"] and "no mesh source" in q[0]["reason"]


def test_awkward_meshes_are_processed_or_quarantined_with_a_reason(tmp_path, cluster2):
    folder = tmp_path / "cat"
    folder.mkdir()
    (folder / "catalog.yaml").write_text(yaml.safe_dump({
        "root": str(AWKWARD), "sources": {"awkward": {"kind": "meshes", "glob": "*", "units": "m",
                                                      "id": "{name}"}},
        "params": {"grasps": {"n_grasps": 5}, "robustness": {"profile": "dexnet2017"}}}))
    r = run(folder / "catalog.yaml", tmp_path / "store", cluster2)
    store = Store(tmp_path / "store")
    cur = store.current()["datasets"]
    objects = set(store.read_dataset("objects", cur["objects"])["object_id"].to_pylist())
    q = store.read_dataset("quarantine", cur["quarantine"]).to_pylist()
    quarantined = {x["entry"].split("/", 1)[1] for x in q if x["stage"] == "objects"}
    entries = set(r.manifest["inputs"])
    assert entries == objects | quarantined and not objects & quarantined
    assert all(x["reason"].strip() for x in q)
    unexpected = [x for x in q if x["reason"].startswith("unexpected")]
    assert not unexpected, unexpected
    assert {"empty.obj", "points_ascii.ply"} <= quarantined
    assert len(objects) >= 10
    with pytest.raises(StrictFailure):
        run(folder / "catalog.yaml", tmp_path / "store", cluster2, strict=True)
