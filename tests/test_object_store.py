"""The store on object storage: a real S3 API (moto's server on loopback) through s3fs.

The same catalog is run into ``s3://…/store`` and into a local folder on a LocalCluster whose
workers see the endpoint and credentials through the environment only (as on a cluster); the
committed datasets are byte-identical, a rerun computes nothing, the catalog API and the
read-only query read the S3 store, ``gc`` prunes it, and a driver really SIGKILLed between
writing its dataset versions and committing (and again in the middle of a version) leaves
``current.json`` at the old commit, a stale ``lock.json`` that names it, and a rerun that
completes to the clean result.
"""
from __future__ import annotations

import json
import socket
import subprocess
import sys
import textwrap

import pytest

from graspforge.pipeline.catalog import Catalog
from graspforge.pipeline.query import QueryError, run_query
from graspforge.pipeline.runner import RunOptions, StoreLocked, run_pipeline
from graspforge.pipeline.store import Store
from tests.helpers import REPO, dataset_files, moto_s3, write_catalog, ycb

BUCKET = "graspforge-test"
URL = f"s3://{BUCKET}/store"
MESHES = {"011_banana": ycb("011_banana"), "061_foam_brick": ycb("061_foam_brick")}
PARAMS = {"grasps": {"n_grasps": 10}}


@pytest.fixture(scope="module")
def s3():
    """A moto S3 server on 127.0.0.1 with one bucket; endpoint and credentials in os.environ
    (what s3fs/botocore read in this process, its subprocesses and the workers started after)."""
    with moto_s3(BUCKET) as (env, _):
        yield env


@pytest.fixture(scope="module")
def cluster(s3):
    """A LocalCluster started after the S3 environment is set, so its workers inherit it (the
    session fixtures' workers may have started before)."""
    from distributed import LocalCluster

    with LocalCluster(n_workers=1, threads_per_worker=1, processes=True, dashboard_address=":0") as c:
        yield c.scheduler_address


def _run(cat, root, scheduler, **kw):
    return run_pipeline(cat, root, RunOptions(scheduler=scheduler, progress=False, **kw))


def s3_dataset_files(store: Store) -> dict[str, bytes]:
    """Like ``tests.helpers.dataset_files`` for a store on object storage."""
    out = {}
    for name, info in store.current()["datasets"].items():
        base = store._p(info["path"])
        store.fs.invalidate_cache()
        for p in sorted(store.fs.find(base)):
            if p.startswith(base + "/"):
                out[f"{name}/{p[len(base) + 1:]}"] = store.fs.cat_file(p)
    return out


def _objects(store: Store) -> dict[str, str]:
    store.fs.invalidate_cache()
    return {p: d.get("ETag", "") for p, d in store.fs.find(store._p(""), detail=True).items()}


@pytest.fixture(scope="module")
def both(tmp_path_factory, cluster):
    folder = tmp_path_factory.mktemp("objstore")
    cat = write_catalog(folder / "cat", MESHES, params=PARAMS)
    local = _run(cat, folder / "local", cluster)
    remote = _run(cat, URL, cluster)
    return cat, folder / "local", local, remote


def test_s3_store_is_byte_identical_to_a_local_one(both):
    _, local_root, local, remote = both
    store = Store(URL)
    assert not store.is_local and remote.committed
    assert store.current()["committed_by"] == remote.run_id
    fl, fr = dataset_files(local_root), s3_dataset_files(store)
    assert fl.keys() == fr.keys() and any(k.startswith("patches/patches.zarr/") for k in fl)
    assert [k for k in fl if fl[k] != fr[k]] == []
    assert local.manifest["outputs"] == remote.manifest["outputs"]
    # every unit was written by the worker, marker last; no temporaries; the lock is released
    assert not store.exists("lock.json") and store.lock_holder() is None
    assert store.runs() == [remote.run_id]
    assert str(remote.manifest_path) == f"{URL}/runs/{remote.run_id}/manifest.json"
    assert remote.manifest["store"] == URL


def test_rerun_on_s3_computes_and_rewrites_nothing(both, cluster):
    cat, _, _, first = both
    store = Store(URL)
    before = {p: e for p, e in _objects(store).items() if "/runs/" not in p}
    again = _run(cat, URL, cluster)
    assert all(s["computed"] == 0 for s in again.manifest["stages"].values())
    assert all(s.get("cached") for s in again.manifest["dataset_stages"].values() if s["status"] != "skipped")
    assert not again.committed and store.current()["committed_by"] == first.run_id
    assert {p: e for p, e in _objects(store).items() if "/runs/" not in p} == before


def test_catalog_and_query_read_the_s3_store_and_refuse_writes(both):
    _, local_root, _, _ = both
    cat = Catalog(store=URL)
    rob = cat.load("robustness", filters=[("object_id", "=", "011_banana")], as_pandas=True)
    assert len(rob) and set(rob["object_id"]) == {"011_banana"}
    patches = cat.load("patches")
    assert patches["arrays"]["depth"].shape[0] == patches["index"].num_rows > 0
    assert cat.describe("patch_pairs")["rows"] == Catalog(store=local_root).describe("patch_pairs")["rows"]
    store = Store(URL)
    sql = "SELECT object_id, count(*) AS n, avg(pfc) AS m FROM robustness GROUP BY 1 ORDER BY 1"
    assert run_query(store, sql) == run_query(Store(local_root), sql)
    cols, rows = run_query(store, "SELECT count(*) FROM patches")  # the zarr dataset's index
    assert rows[0][0] == patches["index"].num_rows
    assert run_query(store, "SELECT run_id FROM runs WHERE current")[1] == [(store.current()["committed_by"],)]
    before = _objects(store)
    for bad in ["COPY robustness TO 'out.csv'", "CREATE TABLE t AS SELECT 1", "ATTACH 'x.db'",
                "SET enable_external_access = true", "SELECT 1; SELECT 2"]:
        with pytest.raises(QueryError):
            run_query(store, bad)
    # DuckDB has no file access at all on a remote store: neither the store nor the machine
    for bad in [f"SELECT * FROM read_parquet('{URL}/robustness/*/*/*.parquet')",
                f"SELECT * FROM read_csv('{REPO / 'pyproject.toml'}')"]:
        with pytest.raises(QueryError, match="Permission|access|disabled"):
            run_query(store, bad)
    assert _objects(store) == before
    # status (the plan) and the report read the S3 store; the report is one PUT beside the manifest
    from graspforge.pipeline.catalog import read_catalog
    from graspforge.pipeline.plan import entry_changes, make_plan
    from graspforge.report.html import build_report

    plan = make_plan(read_catalog(both[0]), store, seed=0)
    assert not plan.missing and entry_changes(plan, store)["run"] == store.current()["committed_by"]
    run_id = store.current()["committed_by"]
    assert build_report(URL) == f"{URL}/runs/{run_id}/report.html"
    assert store.read_bytes(f"runs/{run_id}/report.html").startswith(b"<!")
    before = _objects(store)
    # the CLI, in a subprocess that gets the endpoint from the environment alone
    p = subprocess.run([sys.executable, "-m", "graspforge", "query", "--store", URL, "--format", "json",
                        "SELECT count(*) AS n FROM grasps"], capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    assert json.loads(p.stdout)[0]["n"] == Store(local_root).current()["datasets"]["grasps"]["rows"]
    assert _objects(store) == before  # the query wrote nothing


_KILLER = """
import os, signal, sys
from graspforge.pipeline.runner import RunOptions, run_pipeline
from graspforge.pipeline.store import Store
point = sys.argv[4]  # write_current: every version is written; _mark_complete: a version's
def die(self, *a, **k):  # parts are PUT, its completion marker is not
    os.kill(os.getpid(), signal.SIGKILL)
setattr(Store, point, die)
run_pipeline(sys.argv[1], sys.argv[2], RunOptions(scheduler=sys.argv[3], progress=False,
             overrides={"grasps": {"n_grasps": int(sys.argv[5])}}))
"""


def _killed_run(cat, scheduler, point: str, n_grasps: int) -> subprocess.CompletedProcess:
    p = subprocess.run([sys.executable, "-c", textwrap.dedent(_KILLER), str(cat), URL, scheduler,
                        point, str(n_grasps)], capture_output=True, text=True, timeout=420, cwd=REPO)
    assert p.returncode == -9, p.stdout + p.stderr  # SIGKILL, at the chosen point
    return p


def test_killed_runs_leave_the_commit_and_a_named_stale_lock_then_resume(both, cluster, tmp_path):
    cat, _, _, first = both
    store = Store(URL)
    committed = store.read_bytes("current.json")

    # 1. killed between writing every dataset version and writing current.json (a listing
    # taken before must not hide what the other process writes)
    assert store.list("") and store.lock_holder() is None
    _killed_run(cat, cluster, "write_current", 12)
    assert store.read_bytes("current.json") == committed
    holder = store.lock_holder()
    assert holder and holder["exclusive_create"] and holder["host"] == socket.gethostname()
    with pytest.raises(StoreLocked, match=r"pid %d .*break-lock" % holder["pid"]):
        _run(cat, URL, cluster, overrides={"grasps": {"n_grasps": 12}})
    p = subprocess.run([sys.executable, "-m", "graspforge.pipeline.store", "break-lock", URL],
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 0 and holder["token"] in p.stdout and store.lock_holder() is None
    second = _run(cat, URL, cluster, overrides={"grasps": {"n_grasps": 12}})
    assert second.committed and all(s["computed"] == 0 for s in second.manifest["stages"].values())
    assert store.current()["datasets"]["grasps"] != json.loads(committed)["datasets"]["grasps"]

    # 2. killed in the middle of a dataset version (its parts are PUT, its marker is not)
    committed = store.read_bytes("current.json")
    _killed_run(cat, cluster, "_mark_complete", 14)
    assert store.read_bytes("current.json") == committed
    half = [f"{ds}/{m}/{v}" for ds in store.list("") if ds not in ("cache", "runs") and "." not in ds
            for m in store.list(ds) for v in store.list(f"{ds}/{m}")
            if not v.endswith(".complete.json") and not store.has_version(f"{ds}/{m}/{v}")]
    assert half, "the killed run left no half-written version"
    store.break_lock()

    # gc (the CLI, under the lock) removes the half-written and the unnamed versions only
    p = subprocess.run([sys.executable, "-m", "graspforge", "gc", "--store", URL, "--keep", "1"],
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stdout + p.stderr
    for rel in half:
        assert f"removed  {rel}" in p.stdout and not store.exists(rel)
    cur = store.current()["datasets"]
    assert all(store.has_version(info["path"]) for info in cur.values())
    first_only = {info["path"] for info in first.manifest["outputs"].values()} - {
        info["path"] for info in cur.values()}
    assert first_only and not any(store.exists(rel) for rel in first_only)
    assert Catalog(store=URL).load("grasps").num_rows == cur["grasps"]["rows"]
    assert not store.exists("lock.json")

    # the rerun writes the half-written versions again (same content, same name) and commits
    third = _run(cat, URL, cluster, overrides={"grasps": {"n_grasps": 14}})
    assert third.committed
    for rel in half:
        assert store.has_version(rel)
    local = tmp_path / "local14"
    _run(cat, local, cluster, overrides={"grasps": {"n_grasps": 14}})
    fl, fr = dataset_files(local), s3_dataset_files(store)
    assert fl.keys() == fr.keys() and [k for k in fl if fl[k] != fr[k]] == []
