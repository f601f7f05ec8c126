"""Faults with real processes and signals, nothing simulated.

- the driver SIGKILLed mid-run (with its LocalCluster): nothing is visible, and the rerun
  recomputes exactly the units that had not finished, to the clean result;
- a worker process SIGKILLed while it runs a per-entry task and again while it runs a dataset
  stage task, on a cluster started with the distributed CLI (with and without a nanny): the run
  completes and commits the clean result; the same on a small rendered-scene catalog, with the
  kills inside the scene-model stages (a screening task, then a scene-forest task); the
  manifest counts the workers that left;
- a write limit (RLIMIT_FSIZE: every write past it fails with EFBIG, as on a full disk) on
  the workers or on the commit: exit code 1, one clear line naming the store, the cause and what
  to do, the previous commit intact and readable; the rerun without it gives the clean result;
- unwritable stores: a root under a file, on /proc, a ``current.json`` that is a folder.
"""
from __future__ import annotations

import contextlib
import json
import os
import resource
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pyarrow.parquet as pq
import pytest

from graspforge.pipeline.runner import RunOptions, run_pipeline
from graspforge.pipeline.store import Store, StoreError
from tests.helpers import dataset_files, write_catalog, ycb
from tests.test_dataset_stages import _catalog as _model_catalog
from tests.test_notebooks import TRIM

NAMES = ["003_cracker_box", "005_tomato_soup_can", "006_mustard_bottle", "011_banana",
         "025_mug", "055_baseball", "061_foam_brick"]
PARAMS = {"grasps": {"n_grasps": 150}}
STAGES = ["objects", "grasps", "robustness", "patches", "patch_pairs"]
DASK = Path(sys.executable).parent / "dask"


def _markers(store, stage):
    # the unit markers (cache/<stage>/<kk>/<key>.json), not the stage's marker index beside them
    return [p for p in (store / "cache" / stage).rglob("*.json") if p.name != "index.json"]


def _cli(*args):
    return [sys.executable, "-m", "graspforge", "run", *map(str, args), "--quiet", "--no-report"]


@pytest.fixture(scope="module")
def catalog(tmp_path_factory):
    return write_catalog(tmp_path_factory.mktemp("faults") / "cat", {n: ycb(n) for n in NAMES},
                         params=PARAMS)


@pytest.fixture(scope="module")
def clean(catalog, cluster2, tmp_path_factory):
    """The store of an undisturbed run of ``catalog`` (what every faulty run must equal)."""
    root = tmp_path_factory.mktemp("clean") / "store"
    run_pipeline(catalog, root, RunOptions(scheduler=cluster2, progress=False))
    return dataset_files(root)


def _committed_manifest(store: Path) -> dict:
    run = json.loads((store / "current.json").read_text())["committed_by"]
    return json.loads((store / "runs" / run / "manifest.json").read_text())


# -- the driver ------------------------------------------------------------------------------

def test_killed_driver_resumes_redoing_only_unfinished_units(tmp_path, catalog, clean, cluster2):
    store = tmp_path / "store"
    log = open(tmp_path / "run.log", "w")
    proc = subprocess.Popen(_cli("--catalog", catalog, "--store", store, "--workers", 2, "--batch-size", 1),
                            stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    deadline = time.monotonic() + 180
    while not _markers(store, "robustness") and time.monotonic() < deadline and proc.poll() is None:
        time.sleep(0.05)
    assert proc.poll() is None, "the run finished before it could be killed; give it more work"
    os.killpg(proc.pid, signal.SIGKILL)  # the driver, its LocalCluster and every worker
    proc.wait()
    time.sleep(0.5)  # a unit write in flight when the group died is finished or never visible
    done_before = {s: len(_markers(store, s)) for s in STAGES}
    assert 0 < done_before["robustness"] < len(NAMES)
    # nothing is visible: no commit pointer, no run manifest. An array dataset's version may
    # already be whole on disk (its commit job runs on the workers as soon as its stage is
    # done, docs/store.md): a complete folder named by its content, which nothing names and
    # the resumed run reuses; never a half-written one (those stay under .tmp- names)
    assert not (store / "current.json").exists()
    versions = [p for p in store.iterdir() if p.name not in {"cache", "runs", ".lock"} and not p.name.startswith(".tmp-")]
    assert {p.name for p in versions} <= {"patches"}, versions
    for p in versions:
        got = [v for major in p.iterdir() for v in major.iterdir()]
        assert all(v.name.startswith(".tmp-") or (v / "index.parquet").is_file() and (v / "patches.zarr").is_dir()
                   for v in got), got
    assert not list((store / "runs").glob("*/manifest.json"))

    resumed = run_pipeline(catalog, store, RunOptions(scheduler=cluster2, progress=False))
    for s in STAGES:  # every finished unit is reused; only the unfinished ones are computed
        st = resumed.manifest["stages"][s]
        assert (st["cached"], st["computed"]) == (done_before[s], len(NAMES) - done_before[s]), s
    assert not list(store.rglob(".tmp-*"))
    assert dataset_files(store) == clean


# -- workers ---------------------------------------------------------------------------------

def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextlib.contextmanager
def _cli_cluster(folder: Path, n_workers: int, nanny: bool):
    """``dask scheduler`` + ``n_workers`` single-threaded ``dask worker`` processes on loopback."""
    port = _free_port()
    address = f"tcp://127.0.0.1:{port}"
    log = open(folder / "cluster.log", "w")
    procs = [subprocess.Popen([str(DASK), "scheduler", "--host", "127.0.0.1", "--port", str(port),
                               "--dashboard-address", ":0"], stdout=log, stderr=subprocess.STDOUT)]
    time.sleep(1.0)
    procs += [subprocess.Popen([str(DASK), "worker", address, "--nthreads", "1",
                                "--nanny" if nanny else "--no-nanny", "--dashboard-address", ":0",
                                "--local-directory", str(folder / f"w{i}")],
                               stdout=log, stderr=subprocess.STDOUT) for i in range(n_workers)]
    from distributed import Client

    try:
        with Client(address, timeout="30s") as client:
            client.wait_for_workers(n_workers, timeout=90)
            yield address, client, procs
    finally:
        for p in procs[::-1]:
            p.terminate()
        for p in procs:
            try:
                p.wait(timeout=30)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()


# a lambda, so it travels by value: the workers cannot import this test module
_executing = lambda dask_worker: sorted(str(ts.key) for ts in dask_worker.state.executing)  # noqa: E731


def _kill_worker_running(client, prefix: str, driver: subprocess.Popen, timeout: float = 240,
                         stuck=lambda: None) -> dict:
    """SIGKILL the worker process that is executing a task whose key starts with ``prefix``
    (``stuck()``: a reason to give up early, or None)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and driver.poll() is None:
        if (why := stuck()) is not None:
            raise AssertionError(why)
        running = client.run(_executing, on_error="ignore")
        for addr, keys in sorted(running.items()):
            key = next((k for k in keys if k.startswith(prefix)), None)
            if key is None:
                continue
            pid = client.run(os.getpid, workers=[addr], on_error="ignore").get(addr)
            if pid is None:
                continue
            os.kill(pid, signal.SIGKILL)
            return {"address": addr, "pid": pid, "key": key}
        time.sleep(0.05)
    raise AssertionError(stuck() or f"no worker ran a {prefix!r} task while the run was going "
                         f"(driver exit code {driver.poll()})")


def _gone(pid: int, timeout: float = 30) -> bool:
    import psutil

    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            if psutil.Process(pid).status() == psutil.STATUS_ZOMBIE:
                return True
        except psutil.NoSuchProcess:
            return True
        time.sleep(0.1)
    return False


@pytest.mark.parametrize("nanny", [False, True], ids=["no-nanny", "nanny"])
def test_worker_sigkilled_mid_stage_the_run_completes_to_the_clean_result(tmp_path, catalog, clean, nanny):
    # without a nanny a killed worker is gone for good: three workers, two killed, one finishes
    n_workers = 2 if nanny else 3
    store = tmp_path / "store"
    with _cli_cluster(tmp_path, n_workers, nanny) as (address, client, procs):
        log = open(tmp_path / "run.log", "w")
        driver = subprocess.Popen(_cli("--catalog", catalog, "--store", store, "--scheduler", address,
                                       "--batch-size", 1), stdout=log, stderr=subprocess.STDOUT)
        try:
            # a per-entry task (a robustness batch: Monte-Carlo labels) ...
            first = _kill_worker_running(client, "robustness-", driver)
            # ... and a task of the dataset stage that fits the PFC forest on the committed pairs
            second = _kill_worker_running(client, "pfc_forest-", driver)
            rc = driver.wait(timeout=400)
        finally:
            if driver.poll() is None:
                driver.kill()
        assert rc == 0, (tmp_path / "run.log").read_text()[-3000:]
        assert _gone(first["pid"]) and _gone(second["pid"])
        if not nanny:  # the killed processes are the `dask worker` processes themselves
            assert sorted(p.returncode for p in procs[1:] if p.poll() is not None) == [-9, -9]
        alive = len(client.scheduler_info()["workers"])
        assert alive == (n_workers if nanny else n_workers - 2)

    m = _committed_manifest(store)
    assert m["committed"] and m["cluster"]["mode"] == "scheduler"
    assert m["cluster"]["workers"] == n_workers  # at the start of the run
    _assert_workers_left(m["cluster"], n_workers, nanny)
    assert m["dataset_stages"]["pfc_forest"]["status"] == "ok"
    for s in STAGES:
        st = m["stages"][s]
        assert st["units"] == len(NAMES) and st["quarantined"] == 0, (s, st)
    assert m["quarantine"] == []
    assert not list(store.rglob(".tmp-*"))
    assert dataset_files(store) == clean


def _assert_workers_left(cluster: dict, n_workers: int, nanny: bool) -> None:
    """Two kills: two workers left; a nanny brings each back under a new address."""
    assert cluster["workers_left"] == 2, cluster
    assert cluster["workers_joined"] == (2 if nanny else 0), cluster
    assert cluster["workers_at_end"] == (n_workers if nanny else n_workers - 2), cluster


# the scene-model stages: a small rendered-scene catalog (4 scans, 8 scenes), the notebooks'
# trimmed models (no screening variants or forest ablations, few trees)
# every dataset stage of the scene catalog (grasp_coverage of its meshes, cornell_export and
# rectangle_forest of its rendered scenes)
SCENE_DATASET_STAGES = ["grasp_coverage", "cornell_export", "pfc_forest", "screening", "forest", "evaluation",
                        "rectangle_forest"]
#: dataset stages this catalog skips with a reason: no missing-depth sweep (off by default), no
#: stacked layout
SKIPPED_DATASET_STAGES = ["transparent_study", "target_study"]


@pytest.fixture(scope="module")
def scene_catalog(tmp_path_factory):
    import yaml

    cat = _model_catalog(tmp_path_factory.mktemp("faults-scenes") / "cat")
    raw = yaml.safe_load(cat.read_text())
    for stage, over in TRIM.items():
        raw["params"].setdefault(stage, {}).update(over)
    cat.write_text(yaml.safe_dump(raw, sort_keys=False))
    return cat


@pytest.fixture(scope="module")
def scene_clean(scene_catalog, cluster2, tmp_path_factory):
    """The committed dataset files of an undisturbed run of ``scene_catalog``."""
    root = tmp_path_factory.mktemp("scene-clean") / "store"
    result = run_pipeline(scene_catalog, root, RunOptions(scheduler=cluster2, progress=False))
    for s in SCENE_DATASET_STAGES:
        assert result.manifest["dataset_stages"][s]["status"] == "ok", s
    return dataset_files(root)


def _stuck_replicating(folder: Path):
    """A check that the scheduler is stuck replicating a scatter to a killed worker.

    ``Scheduler.replicate`` (behind ``client.scatter(..., broadcast=True)``) fixes its target
    workers when it starts and retries a removed one forever (dask/distributed#5704), so a
    worker killed mid-replication would hang the run. ``dask_map`` no longer broadcasts; this
    makes a regression fail in seconds instead of at the test's timeout. (Scattered data lost
    with a worker is expected: dask_map resubmits the tasks that needed it.)"""
    def check():
        text = (folder / "cluster.log").read_text(errors="replace")
        if "failed during replication" in text:
            return ("the scheduler is stuck replicating a broadcast scatter to the killed worker "
                    "(dask/distributed#5704); the run would hang")
        return None
    return check


def _wait(driver: subprocess.Popen, timeout: float, stuck) -> int:
    deadline = time.monotonic() + timeout
    while driver.poll() is None:
        if (why := stuck()) is not None:
            raise AssertionError(why)
        if time.monotonic() > deadline:
            raise subprocess.TimeoutExpired(driver.args, timeout)
        time.sleep(0.2)
    return driver.returncode


@pytest.mark.parametrize("nanny", [False, True], ids=["no-nanny", "nanny"])
def test_worker_sigkilled_in_the_scene_model_stages_the_run_completes_to_the_clean_result(
        tmp_path, scene_catalog, scene_clean, nanny):
    """``dask_map`` submits a dataset stage's tasks as ``<stage>-<fn>-<i>-<token>``: kill the
    worker running a screening task (a fold's forest or permutation-importance task), then the
    one running a scene-forest task (trees of a fold, a baseline)."""
    n_workers = 2 if nanny else 3
    store = tmp_path / "store"
    with _cli_cluster(tmp_path, n_workers, nanny) as (address, client, procs):
        log = open(tmp_path / "run.log", "w")
        driver = subprocess.Popen(_cli("--catalog", scene_catalog, "--store", store,
                                       "--scheduler", address), stdout=log, stderr=subprocess.STDOUT)
        stuck = _stuck_replicating(tmp_path)
        try:
            first = _kill_worker_running(client, "screening-", driver, stuck=stuck)
            second = _kill_worker_running(client, "forest-", driver, stuck=stuck)
            rc = _wait(driver, 400, stuck)
        finally:
            if driver.poll() is None:
                driver.kill()
        assert rc == 0, (tmp_path / "run.log").read_text()[-3000:]
        assert _gone(first["pid"]) and _gone(second["pid"])
        if not nanny:
            assert sorted(p.returncode for p in procs[1:] if p.poll() is not None) == [-9, -9]

    m = _committed_manifest(store)
    assert m["committed"] and m["cluster"]["workers"] == n_workers
    _assert_workers_left(m["cluster"], n_workers, nanny)
    assert sorted(m["dataset_stages"]) == sorted(SCENE_DATASET_STAGES + SKIPPED_DATASET_STAGES)
    assert all(m["dataset_stages"][s]["status"] == "skipped" for s in SKIPPED_DATASET_STAGES)
    for s in SCENE_DATASET_STAGES:
        st = m["dataset_stages"][s]
        assert st["status"] == "ok" and not st["cached"], (s, st)
    assert m["quarantine"] == []
    assert not list(store.rglob(".tmp-*"))
    assert dataset_files(store) == scene_clean


# -- a full disk -----------------------------------------------------------------------------

def _limit_writes(max_bytes: int):
    """preexec_fn: every file write past ``max_bytes`` fails with EFBIG (SIGXFSZ ignored, as
    Python does anyway), in the driver and in every LocalCluster worker it spawns."""
    def apply():
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (max_bytes, max_bytes))
    return apply


def _error_line(stderr: str) -> str:
    """The one ``error:`` line (a busy dashboard port may add a warning line of distributed's)."""
    lines = [x for x in stderr.splitlines() if x.startswith("error:")]
    assert len(lines) == 1, stderr
    return lines[0]


def _committed_state(store: Path) -> tuple[bytes, dict]:
    cur = (store / "current.json").read_bytes()
    return cur, dataset_files(store)


def _all_readable(store: Path) -> None:
    """Every committed dataset reads (Parquet through pyarrow, Zarr index tables too)."""
    cur = json.loads((store / "current.json").read_text())
    for name, info in cur["datasets"].items():
        root = store / info["path"]
        assert root.is_dir() and not root.name.startswith(".tmp-"), name
        for f in info["files"]:
            if f.endswith(".parquet"):
                pq.read_table(root / f)


@pytest.mark.parametrize("where,limit", [("commit", 900_000), ("workers", 200_000)])
def test_full_disk_gives_a_clear_error_and_keeps_the_last_commit(tmp_path, catalog, clean, cluster2, where, limit):
    """900 kB: every unit file fits (a mesh's npz is ~0.6 MB) but a committed 7-object dataset
    does not (patches ~1.2 MB): the commit fails. 200 kB: the objects stage's first unit write
    fails on a worker. Both after a good commit of a smaller catalog into the same store."""
    store = tmp_path / "store"
    small = write_catalog(tmp_path / "small", {n: ycb(n) for n in NAMES[-2:]}, params=PARAMS)
    run_pipeline(small, store, RunOptions(scheduler=cluster2, progress=False))
    before = _committed_state(store)

    proc = subprocess.run(_cli("--catalog", catalog, "--store", store, "--workers", 2, "--batch-size", 1),
                          capture_output=True, text=True, timeout=400, preexec_fn=_limit_writes(limit))
    assert proc.returncode == 1, proc.stdout + proc.stderr
    # no traceback of the run's (the LocalCluster's workers do log each failed task attempt,
    # "Compute Failed ... Traceback: ...", at ERROR level: distributed's, not the run's)
    assert "Traceback (most recent call last)" not in proc.stderr, proc.stderr
    err = _error_line(proc.stderr)
    assert proc.stderr.strip().splitlines()[-1] == err
    assert err.startswith(f"error: cannot write to the store {store.resolve()}: [Errno 27] File too large"), err
    assert err.endswith("Free space (or fix permissions) and rerun: finished units are cached "
                        "and the last committed version is intact."), err
    if where == "commit":
        assert "while committing 'patches'" in err, err
        assert len(_markers(store, "patch_pairs")) == len(NAMES)  # the work itself was done
    else:
        assert "while computing the units" in err, err
    # the previous commit is untouched and reads; nothing half-written is named by it
    assert _committed_state(store) == before
    _all_readable(store)
    assert len(list((store / "runs").glob("*/manifest.json"))) == 1

    if where == "commit":  # with space again the rerun only commits, to the clean result
        rerun = run_pipeline(catalog, store, RunOptions(scheduler=cluster2, progress=False))
        assert all(rerun.manifest["stages"][s]["computed"] == 0 for s in STAGES)
        assert not list(store.rglob(".tmp-*"))
        assert dataset_files(store) == clean


# -- unwritable stores -----------------------------------------------------------------------

def test_store_on_a_file_is_refused_with_the_reason(tmp_path):
    (tmp_path / "afile").write_text("not a folder")
    cat = write_catalog(tmp_path / "cat", {"011_banana": ycb("011_banana")})
    with pytest.raises(StoreError, match="cannot write to the store"):
        run_pipeline(cat, tmp_path / "afile" / "store", RunOptions(workers=1, progress=False))
    assert not Store(tmp_path / "afile2").current()


def test_unwritable_stores_exit_1_with_one_clear_line(tmp_path):
    cat = write_catalog(tmp_path / "cat", {"011_banana": ycb("011_banana")})
    # /proc refuses new files even to root; a commit point that is a folder is foreign content
    odd = tmp_path / "odd"
    (odd / "current.json").mkdir(parents=True)
    cases = {"/proc/graspforge-store": "cannot write to the store /proc/graspforge-store: ",
             str(odd): f"cannot read the store {odd.resolve()}: [Errno 21] Is a directory: "}
    for root, start in cases.items():
        proc = subprocess.run(_cli("--catalog", cat, "--store", root, "--workers", 1),
                              capture_output=True, text=True, timeout=120)
        assert proc.returncode == 1, proc.stderr
        assert _error_line(proc.stderr).startswith("error: " + start), proc.stderr
        assert "Traceback" not in proc.stderr, proc.stderr
        assert not list(Path(root).glob("cache")) if root.startswith("/proc") else not (odd / "cache").exists()
