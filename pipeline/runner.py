"""Driver side: plan, execute on dask.distributed, commit.

``run_pipeline`` is what ``graspforge run`` calls. It plans the units (:mod:`.plan`), submits
the missing ones as batched tasks, one task per (stage, batch of entries), each depending on
the same batch of its upstream stages, shows progress per stage, then commits the dataset
versions with one atomic write of ``current.json``. The data of the commit is written by
tasks submitted with the batches (:func:`_commit_jobs`): the Parquet part of each shard of
entries of a table dataset, as soon as the batches computing its units are done, and each
array dataset whole once its stage is; the driver only links the parts into version folders
and writes the small records (:func:`_commit_datasets`). Until ``current.json`` is written
nothing of the run is visible; a killed run leaves finished units (and parts) in the cache,
and the next run computes only the rest.
"""
from __future__ import annotations

import contextlib
import datetime as _dt
import logging
import math
import os
import platform
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from graspforge import __version__, schemas

from graspforge.hashing import digest

from .catalog import read_catalog
from .dataset_stages import dask_map, run_dataset_stages
from .execute import run_batch
from .plan import Plan, QuarantineRow, make_plan, params_record, write_marker_index
from .registry import stages as declared_stages
from .store import Store, StoreError

__all__ = ["RunOptions", "RunResult", "run_pipeline", "connect", "package_versions", "StoreLocked"]

log = logging.getLogger("graspforge")


class StoreLocked(RuntimeError):
    """Another run holds the store."""


def _is_store_error(store: Store, exc: OSError) -> bool:
    """An OSError about the store (a full disk, permissions, foreign content), not a dropped
    connection (``OSError`` too) or an unreadable input file outside the store."""
    if isinstance(exc, (ConnectionError, TimeoutError)) or exc.errno is None:
        return False
    names = [n for n in (exc.filename, exc.filename2) if isinstance(n, (str, bytes, os.PathLike))]
    if not names:  # a failed write() names no file; the driver and the units write only the store
        return True
    return any(store.owns_path(os.fsdecode(n)) for n in names)


@contextlib.contextmanager
def _store_errors(store: Store) -> Iterator[dict[str, str]]:
    """Turn an OSError of the store (ENOSPC, EFBIG, EACCES, EROFS, a folder where a file should
    be) into a one-line StoreError: the store, the cause, what the run was doing, what to do.
    The caller keeps ``phase["what"]`` up to date; a commit error names its dataset."""
    phase = {"what": "planning the run"}
    try:
        yield phase
    except OSError as exc:
        if not _is_store_error(store, exc):
            raise
        what = phase["what"]
        if getattr(exc, "graspforge_dataset", None):
            what = f"committing {exc.graspforge_dataset!r}"
        verb = "read" if what in ("planning the run", "reading current.json") else "write to"
        try:
            committed = store.has_current()
        except OSError:  # the store cannot even be listed: say so without a second traceback
            committed = False
        kept = "the last committed version is intact" if committed else "nothing was committed"
        raise StoreError(f"cannot {verb} the store {store.location}: {exc} while {what}. "
                         f"Free space (or fix permissions) and rerun: finished units are cached "
                         f"and {kept}.") from exc


def _names_dataset(assemble):
    """Tag an OSError raised while committing a dataset with the dataset's name."""
    import functools

    @functools.wraps(assemble)
    def wrapper(*args, **kwargs):
        try:
            return assemble(*args, **kwargs)
        except OSError as exc:
            spec = kwargs.get("spec") or next((a for a in args if isinstance(a, schemas.DatasetSpec)), None)
            if not getattr(exc, "graspforge_dataset", None):
                exc.graspforge_dataset = getattr(spec, "name", None)
            raise
    return wrapper


@dataclass
class RunOptions:
    """Everything ``graspforge run`` accepts besides the catalog and the store."""

    workers: int | None = None
    scheduler: str | None = None
    seed: int = 0
    only: list[str] | None = None
    overrides: dict[str, dict[str, Any]] = field(default_factory=dict)
    batch_size: int | None = None
    strict: bool = False
    progress: bool = True
    dashboard: bool = True


@dataclass
class RunResult:
    run_id: str
    manifest_path: Path
    manifest: dict[str, Any]
    committed: bool

    @property
    def quarantined(self) -> list[dict[str, Any]]:
        return self.manifest["quarantine"]


def package_versions() -> dict[str, str]:
    from importlib.metadata import PackageNotFoundError, version

    out = {"python": platform.python_version(), "graspforge": __version__}
    # every library whose results end up in a dataset (the physics check: mujoco, coacd)
    for name in ("numpy", "scipy", "trimesh", "embreex", "python-fcl", "pyarrow", "zarr",
                 "dask", "distributed", "duckdb", "scikit-learn", "xgboost-cpu", "mujoco", "coacd"):
        try:
            out[name] = version(name)
        except PackageNotFoundError:
            out[name] = "not installed"
    return out


@contextlib.contextmanager
def connect(workers: int | None, scheduler: str | None, dashboard: bool = True) -> Iterator[Any]:
    """A dask Client: to ``scheduler`` if given, else to a fresh LocalCluster of ``workers``
    single-threaded worker processes.

    ``scheduler`` is an address (``tcp://host:8786``) or the path of a scheduler file written
    by ``dask scheduler --scheduler-file`` (the usual hand-off on SLURM, where the address is
    known only once the job runs)."""
    from distributed import Client, LocalCluster

    if scheduler:
        target = ({"scheduler_file": scheduler} if "://" not in scheduler and Path(scheduler).is_file()
                  else {"address": scheduler})
        with Client(**target, timeout="30s") as client:
            yield client
        return
    n = workers or max(1, (os.cpu_count() or 2))
    with LocalCluster(n_workers=n, threads_per_worker=1, processes=True,
                      dashboard_address=":8787" if dashboard else None,
                      silence_logs=logging.ERROR) as cluster, Client(cluster) as client:
        yield client


@contextlib.contextmanager
def _lock(store: Store) -> Iterator[None]:
    """The run lock: an flock on a local folder, ``lock.json`` created only if absent on
    object storage (the backend decides); another holder raises StoreLocked."""
    store.check_writable()
    with store.lock(StoreLocked):
        yield


def _warm_up() -> None:
    """Import every stage and run each declared ``warm_up`` once in a worker, so the first
    unit of a stage does not pay for library start-up (counted as cluster start, not compute)."""
    for s in declared_stages().values():
        if s.warm_up is not None:
            s.warm_up()


def _peak_rss_mib() -> float:
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux: KiB


def _batches(entry_ids: list[str], size: int) -> list[list[str]]:
    return [entry_ids[i:i + size] for i in range(0, len(entry_ids), size)]


class _Progress:
    """One bar per stage: entries done/total, rate, ETA (tqdm on stderr)."""

    def __init__(self, totals: dict[str, int], enabled: bool):
        self.bars = {}
        if not enabled:
            return
        from tqdm import tqdm

        for i, (name, total) in enumerate(t for t in totals.items() if t[1]):
            self.bars[name] = tqdm(total=total, desc=f"{name:<12}", unit="entry", position=i,
                                   leave=True, dynamic_ncols=True, mininterval=0.5, file=sys.stderr)

    def update(self, stage: str, n: int) -> None:
        if stage in self.bars:
            self.bars[stage].update(n)

    def close(self) -> None:
        for b in self.bars.values():
            b.close()


def _execute(plan: Plan, store: Store, client: Any,
             opts: RunOptions) -> tuple[dict[str, list[dict]], dict[str, dict[str, Any]]]:
    """Submit every missing unit as batched tasks and wait; return summaries per stage and the
    commit's jobs (:func:`_commit_jobs`, submitted with the batches, not waited for).

    Entries of each family (objects; frames) are cut into the same batches for every stage of
    that family, so a task depends on the same batch of its upstream stages; a stage that reads
    scene objects waits for every objects task.
    """
    from distributed import as_completed

    n_workers = max(1, len(client.scheduler_info().get("workers", {})))
    family = {"object": [e for e, x in plan.entries.items() if x.kind == "object"],
              "frame": [e for e, x in plan.entries.items() if x.kind != "object"]}
    batches = {}
    for fam, ids in family.items():
        size = opts.batch_size or max(1, min(64, math.ceil(len(ids) / (4 * n_workers))))
        batches[fam] = _batches(ids, size)
    futures: dict[tuple[str, int], Any] = {}
    stage_of: dict[Any, str] = {}
    unit_future: dict[tuple[str, str], Any] = {}  # (stage, entry) -> the batch that computes it
    known = {s.name for s in plan.stages}
    for s in plan.stages:
        # the stage's own params and those of the stages its ParamsOf inputs name
        params = {n: plan.params[n] for n in (s.name, *s.upstream) if n in plan.params}
        for b, batch in enumerate(batches[s.per]):
            units = [plan.missing[(s.name, e)] for e in batch if (s.name, e) in plan.missing]
            units = [u for u in units if not _known_blocked(store, plan, u)]
            if not units:
                continue
            deps = [futures[(u, b)] for u in s.upstream if u in known and (u, b) in futures]
            if s.scene_stages and any(u.scene_objects for u in units):
                deps += [f for (st, _), f in futures.items() if st in s.scene_stages]
            needed = {u.entry_id for u in units}
            fut = client.submit(run_batch, s.name, units, {e: plan.entries[e] for e in needed},
                                params, plan.seed, str(store.root),
                                {e: plan.fingerprints[e] for e in needed}, plan.grasp_sources,
                                *deps, gripper=plan.gripper if s.uses_gripper else None,
                                key=f"{s.name}-b{b}-{digest([u.key for u in units])[:12]}",
                                pure=False, retries=2)
            futures[(s.name, b)] = fut
            stage_of[fut.key] = s.name
            for u in units:
                unit_future[(s.name, u.entry_id)] = fut
    # the commit's work (Parquet parts, array datasets) as tasks that start as soon as the
    # batches they read are done, ahead of queued batches: it overlaps the rest of the compute
    commit = _commit_jobs(plan, store, _cluster_submit(client, unit_future))
    totals = {s.name: 0 for s in plan.stages}
    for (st, e), u in plan.missing.items():
        if not _known_blocked(store, plan, u):
            totals[st] += 1
    bar = _Progress(totals, opts.progress)
    results: dict[str, list[dict]] = {s.name: [] for s in plan.stages}
    try:
        for fut in as_completed(list(futures.values())):
            rows = fut.result()  # re-raises a task's exception (a bug, not bad input)
            st = stage_of[fut.key]
            results[st].extend(rows)
            bar.update(st, len(rows))
    finally:
        bar.close()
    return results, commit


def _known_blocked(store: Store, plan: Plan, unit) -> bool:
    """True if an upstream unit is already stored as quarantined (no task needed)."""
    for st, key in unit.upstream.items():
        if (st, unit.entry_id) in plan.missing:  # no marker when planned: not stored quarantined
            continue
        m = plan.markers.get((st, key)) or store.unit_marker(st, key)
        if m is not None and m["status"] != "ok":
            return True
    return False


#: Parquet parts of a table dataset: runs of consecutive entries (in entry order) cut where an
#: entry id hashes to 0 mod _SHARD_MEAN (so about _SHARD_MEAN entries per part), and after
#: _SHARD_MAX entries at most. The cuts depend on the entry ids alone, never on workers or
#: batches, and adding or removing an entry changes one part (two where it moves a cut).
_SHARD_MEAN = 32
_SHARD_MAX = 128


def _shards(eids: list[str]) -> list[list[str]]:
    """Cut sorted entry ids into the content-defined runs of :data:`_SHARD_MEAN` (see above)."""
    from graspforge.hashing import sha256_hex

    out: list[list[str]] = []
    for e in eids:
        if not out or len(out[-1]) >= _SHARD_MAX or int(sha256_hex(e.encode())[:8], 16) % _SHARD_MEAN == 0:
            out.append([])
        out[-1].append(e)
    return out


def _version_name(spec: schemas.DatasetSpec, ok: list[tuple[str, str]]) -> str:
    """A dataset version's name: the hash of its dataset, schema version and units and, for a
    table, of its layout in parts (the shard rule), so a name always means the same bytes
    (a version written whole in one part, as before parts, has another name)."""
    what: dict[str, Any] = {"dataset": spec.name, "schema": spec.version, "units": ok}
    if spec.format == "parquet":
        what["layout"] = f"parts/{_SHARD_MEAN}/{_SHARD_MAX}"
    return digest(what)[:20]


def _part_key(name: str, schema_version: str, ok: list[tuple[str, str]]) -> str:
    """A part is named by what fixes its bytes: the dataset, its schema and its units."""
    return digest({"part": name, "schema": schema_version, "units": [list(u) for u in ok]})


def _is_ok(m: dict | None) -> bool:
    return m is not None and m.get("status") == "ok"


def _owned_by(table: pa.Table, entry_id: str) -> bool:
    """Are the rows of a slice all the entry's (a check that a part's record is right)?"""
    col = next((c for c in ("frame_id", "object_id") if c in table.column_names), None)
    return col is None or all(v == entry_id for v in table.column(col).to_pylist())


def _unit_rows_from(store: Store, stage: str, ok: list[tuple[str, str]],
                    previous: dict[str, tuple[str, int, int]]) -> list[pa.Table]:
    """The table of each unit of ``ok``: sliced from a committed part where ``previous`` says
    it lies (each such file read once), else read from its unit file. A unit's rows are a pure
    function of its key, so both give the same rows (and a part's bytes depend on its rows)."""
    files: dict[str, pa.Table | None] = {}
    out = []
    for eid, key in ok:
        got = None
        if key in previous:
            rel, start, n = previous[key]
            if rel not in files:
                try:
                    files[rel] = pq.ParquetFile(pa.BufferReader(store.read_bytes(rel))).read()
                except (OSError, pa.ArrowException) as exc:  # gone or unreadable: the unit files
                    log.debug("not slicing %s: %s", rel, exc)
                    files[rel] = None
            t = files[rel]
            if t is not None and start + n <= t.num_rows and _owned_by(t.slice(start, n), eid):
                got = t.slice(start, n)
        out.append(got if got is not None else store.read_unit_table(stage, key))
    return out


def _shard_task(store_root: str, stage: str, outputs: list[tuple[str, str, pa.Schema]],
                units: list[tuple[str, str]], known: dict[str, dict], *_after: Any,
                previous: dict[str, dict[str, tuple[str, int, int]]] | None = None) -> dict[str, Any]:
    """Write the Parquet parts of one shard (a worker task, or a thread when no cluster runs).

    Parameters
    ----------
    store_root : str
    stage : str
    outputs : list of (dataset, schema version, schema)
        The stage's table datasets.
    units : list of (entry_id, key)
        The shard's units, in entry order.
    known : dict
        Markers the driver already has (key -> marker); the others are read here.
    _after
        Futures of the batches that compute the shard's units (Dask orders the tasks).
    previous : dict, optional
        Per dataset, where unchanged units lie in the committed version's parts
        (:func:`_previous_parts`): those rows are sliced from there, one read per part
        instead of one per unit.

    Returns
    -------
    dict
        ``markers``: the markers read here (key -> marker; None: no unit, an upstream was
        quarantined); ``parts``: dataset -> (part key or None if no unit is ok, rows per ok unit).
    """
    store = Store(store_root)
    read = {k: store.unit_marker(stage, k) for _, k in units if k not in known}
    markers = {**known, **read}
    ok = [(e, k) for e, k in units if _is_ok(markers.get(k))]
    parts = {}
    for name, version, schema in outputs:
        key = _part_key(name, version, ok) if ok else None
        rows = [markers[k].get("rows") for _, k in ok]
        if key is not None and (any(n is None for n in rows) or not store.has_part(name, key)):
            tables = _unit_rows_from(store, stage, ok, (previous or {}).get(name, {}))
            rows = [t.num_rows for t in tables]
            if not store.has_part(name, key):
                try:
                    store.write_part(name, key, tables, schema)
                except OSError as exc:  # a full disk names the dataset (see _store_errors)
                    exc.graspforge_dataset = name
                    raise
        parts[name] = (key, [int(n) for n in rows])
    return {"markers": read, "parts": parts}


def _arrays_task(store_root: str, stage: str, name: str, params: Any, units: list[tuple[str, str]],
                 known: dict[str, dict], *_after: Any) -> dict[str, Any]:
    """Assemble one array (Zarr) dataset version of a stage whole (a worker task, or a thread):
    ``markers`` read here, ``info`` the version's record (see :func:`_assemble`)."""
    store = Store(store_root)
    read = {k: store.unit_marker(stage, k) for _, k in units if k not in known}
    markers = {**known, **read}
    ok = [(e, k) for e, k in units if _is_ok(markers.get(k))]
    spec = schemas.DATASETS[name]
    version = _version_name(spec, ok)
    return {"markers": read, "info": _assemble(store, stage, spec, version, ok, params)}


class _Done:
    """A finished job (the future-like result of work that needed no task)."""

    def __init__(self, value):
        self.value = value

    def result(self):
        return self.value


def _cluster_submit(client: Any, unit_future: dict[tuple[str, str], Any]):
    """``submit(fn, stage, entries, tag, *args)`` for :func:`_commit_jobs` on the Dask cluster: the
    task depends on the batches that compute any of ``entries`` of ``stage``, and its priority
    puts it ahead of queued batches, so a shard is written as soon as its units are."""
    def submit(fn, stage: str, eids: list[str], tag: str, *args, **kwargs):
        deps = list({id(f): f for e in eids if (f := unit_future.get((stage, e))) is not None}.values())
        return client.submit(fn, *args, *deps, **kwargs, pure=False, retries=2, priority=10,
                             key=f"commit-{stage}-{tag}")
    return submit


def _commit_jobs(plan: Plan, store: Store, submit) -> dict[str, dict[str, Any]]:
    """Start the commit's reads and writes of unit data, per stage: for each shard
    (:func:`_shards`) of a stage with table datasets, its Parquet parts
    (:func:`_shard_task`); for each array dataset, its version (:func:`_arrays_task`).

    A job whose units were all done when planning and whose parts exist needs no task (that is
    every unchanged shard of an incremental run: its part is reused as it is, nothing is read).
    ``submit(fn, stage, entries, tag, *args)`` runs the others (on the cluster, or on threads).
    Returns, per stage, ``{"shards": [(units, job)], "arrays": {dataset: job}}``, a job being
    anything with ``result()``."""
    out: dict[str, dict[str, Any]] = {}
    root = str(store.root)
    for s in plan.stages:
        eids = plan.entries_of(s)
        units = {e: plan.units[(s.name, e)].key for e in eids}
        tables = [(n, schemas.DATASETS[n].version, schemas.DATASETS[n].table_schema(plan.params[s.name]))
                  for n in s.outputs if schemas.DATASETS[n].format == "parquet"]
        jobs: dict[str, Any] = {"shards": [], "arrays": {}}
        previous = None  # read once per dataset, only if some shard needs a task
        for shard in (_shards(eids) if tables else []):
            su = [(e, units[e]) for e in shard]
            known = {k: plan.markers[(s.name, k)] for _, k in su if (s.name, k) in plan.markers}
            if len(known) == len(su):  # nothing computed in this run: the parts may all exist
                ok = [(e, k) for e, k in su if _is_ok(known[k])]
                rows = [known[k].get("rows") for _, k in ok]
                parts = {n: (_part_key(n, v, ok) if ok else None, rows) for n, v, _ in tables}
                if all(None not in rows and (p is None or store.has_part(n, p)) for n, (p, rows) in parts.items()):
                    jobs["shards"].append((su, _Done({"markers": {}, "parts": parts})))
                    continue
            # the task's key names its content (and the store): never shared by other work on a
            # cluster that outlives the run (--scheduler)
            tag = f"parts-{digest([root, su])[:16]}"
            if previous is None:
                previous = {n: _previous_parts(store, schemas.DATASETS[n]) for n, _, _ in tables}
            mine = {n: {k: p[k] for _, k in su if k in p} for n, p in previous.items()}
            jobs["shards"].append((su, submit(_shard_task, s.name, shard, tag, root, s.name, tables, su, known,
                                              previous=mine)))
        for n in s.outputs:
            spec = schemas.DATASETS[n]
            if spec.format == "parquet":
                continue
            su = [(e, units[e]) for e in eids]
            known = {k: plan.markers[(s.name, k)] for _, k in su if (s.name, k) in plan.markers}
            ok = [(e, k) for e, k in su if _is_ok(known.get(k))]
            if len(known) == len(su) and store.version_exists(
                    n, spec.major, _version_name(spec, ok)):
                # nothing computed and the version exists: its record, with nothing read
                jobs["arrays"][n] = _Done(_arrays_task(root, s.name, n, plan.params[s.name], su, known))
            else:
                jobs["arrays"][n] = submit(_arrays_task, s.name, eids, f"{n}-{digest([root, su])[:16]}", root,
                                           s.name, n, plan.params[s.name], su, known)
        out[s.name] = jobs
    return out


def _thread_submit(pool):
    """``submit`` for :func:`_commit_jobs` without a cluster: the driver's threads (file reads
    and Parquet encoding release the GIL)."""
    def submit(fn, stage, eids, tag, *args, **kwargs):
        return pool.submit(fn, *args, **kwargs)
    return submit


def _commit_datasets(plan: Plan, store: Store, jobs: dict[str, dict[str, Any]] | None = None,
                     notes: dict[str, list[dict]] | None = None, timing: dict[str, float] | None = None
                     ) -> tuple[dict[str, dict], list[dict], dict[str, list[str]]]:
    """Commit each output dataset from its units (sorted by entry) and the quarantine table.

    Table datasets are made of Parquet parts that the commit jobs wrote (or found), one per
    shard, linked into the version folder: the driver decodes and encodes no unit data. Array
    datasets come whole from their job. ``jobs`` are those :func:`_execute` submitted with the
    batches; without them (nothing was computed) they run here, on threads.

    Also returns, for each stage that declares an ``empty_note``, the entries whose unit is
    usable but holds no rows (an object no grasp fits): not bad input, but worth telling.
    ``notes``, if given, receives per stage the markers of its ok units (what the dataset
    stages read as unit notes, :func:`_ok_markers` without reading them again); ``timing``, if
    given, receives ``wait_s``: the time spent waiting for the jobs (the rest is the driver's)."""
    from concurrent.futures import ThreadPoolExecutor

    with contextlib.ExitStack() as stack:
        if jobs is None:
            pool = stack.enter_context(ThreadPoolExecutor(max_workers=4))
            jobs = _commit_jobs(plan, store, _thread_submit(pool))
        t0 = time.perf_counter()
        jobs = _gathered(jobs)
        for st in jobs.values():  # the thread pool's jobs (no cluster): wait for them here too
            for j in [*(x for _, x in st["shards"]), *st["arrays"].values()]:
                j.result()
        if timing is not None:
            timing["wait_s"] = time.perf_counter() - t0
        out, quarantine, empty, ok_markers = _finish_commit(plan, store, jobs)
    if notes is not None:
        notes.update(ok_markers)
    return out, quarantine, empty


def _gathered(jobs: dict[str, dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """The jobs with every Dask future's result fetched in one ``gather`` (one round trip to
    the cluster instead of one per shard: ``Future.result()`` fetches each on its own)."""
    futures = [j for st in jobs.values() for j in [*(x for _, x in st["shards"]), *st["arrays"].values()]
               if getattr(j, "client", None) is not None]
    if not futures:
        return jobs
    from distributed import wait

    wait(futures)
    for f in futures:  # a failed job raises in stage order (not in the order they failed)
        if f.status == "error":
            f.result()
    got = {id(f): _Done(v) for f, v in zip(futures, futures[0].client.gather(futures))}
    return {name: {"shards": [(su, got.get(id(j), j)) for su, j in st["shards"]],
                   "arrays": {n: got.get(id(j), j) for n, j in st["arrays"].items()}}
            for name, st in jobs.items()}


def _finish_commit(plan: Plan, store: Store, jobs: dict[str, dict[str, Any]]):
    out: dict[str, dict] = {}
    quarantine: list[QuarantineRow] = list(plan.quarantine)
    empty: dict[str, list[str]] = {s.empty_note.key: [] for s in plan.stages if s.empty_note}
    ok_markers: dict[str, list[dict]] = {}
    indexes: dict[str, dict[str, dict]] = {}
    for s in plan.stages:
        got = {"shards": [(su, j.result()) for su, j in jobs[s.name]["shards"]],
               "arrays": {n: j.result() for n, j in jobs[s.name]["arrays"].items()}}
        found = {k: m for _, r in got["shards"] for k, m in r["markers"].items()}
        for r in got["arrays"].values():
            found.update(r["markers"])
        eids = plan.entries_of(s)
        ok: list[tuple[str, str]] = []
        markers: dict[str, dict] = {}
        ok_markers[s.name] = []
        for eid in eids:
            unit = plan.units[(s.name, eid)]
            m = plan.markers.get((s.name, unit.key)) or found.get(unit.key)
            if m is None and unit.key not in found:  # a job that read nothing: read it here
                m = store.unit_marker(s.name, unit.key)
            if m is None:
                continue  # blocked by an upstream quarantine
            markers[unit.key] = m
            if m["status"] == "ok":
                ok.append((eid, unit.key))
                ok_markers[s.name].append(dict(m, entry_id=eid))
                if s.empty_note is not None and m.get("rows") == 0:
                    empty[s.empty_note.key].append(eid)
            else:
                quarantine.append(QuarantineRow(entry=f"{plan.entries[eid].source}/{eid}",
                                                source=plan.entries[eid].source, stage=s.name,
                                                reason=m.get("reason", ""), path=m.get("path", ""),
                                                fingerprint=m.get("fingerprint", "")))
        for name in s.outputs:
            spec = schemas.DATASETS[name]
            if spec.format == "parquet":
                version = _version_name(spec, ok)
                out[name] = _commit_parts(store, spec, version, ok, got["shards"], plan.params[s.name])
            else:
                out[name] = dict(got["arrays"][name]["info"])
            out[name]["schema_version"] = spec.version
        indexes[s.name] = markers
    q = schemas.QUARANTINE
    rows = sorted({(r.entry, r.source, r.stage, r.reason, r.path, r.fingerprint) for r in quarantine})
    qtable = pa.Table.from_pylist([dict(zip(q.schema.names, r)) for r in rows], schema=q.schema)
    out[q.name] = store.commit_table(q.name, q.major, digest({"rows": rows})[:20], [qtable], q.schema)
    out[q.name]["schema_version"] = q.version
    for stage, markers in indexes.items():  # the next plan reads one file per stage
        if markers != plan.indexed.get(stage):  # (unchanged: not rewritten, a rerun writes nothing)
            write_marker_index(store, stage, markers)
    return out, [dict(zip(q.schema.names, r)) for r in rows], empty, ok_markers


def _commit_parts(store: Store, spec: schemas.DatasetSpec, version: str, ok: list[tuple[str, str]],
                  shards: list[tuple[list, dict]], params: Any) -> dict[str, Any]:
    """A table dataset version from its shards' parts (in entry order), and its record in
    ``cache/_assembled`` (the units and their rows, which ``committed_units`` reads)."""
    parts, rows, part_units = [], [], []
    for _, r in shards:
        key, n = r["parts"][spec.name]
        if key is not None:
            parts.append(key)
            rows += n
            part_units.append(len(n))
    if len(rows) != len(ok):  # the shards cover every ok unit, or the commit is wrong: refuse it
        raise RuntimeError(f"{spec.name}: the parts hold {len(rows)} units, the commit {len(ok)}")
    exists = store.version_exists(spec.name, spec.major, version)
    info = store.commit_parts(spec.name, spec.major, version, parts, sum(rows), spec.table_schema(params))
    if not exists:
        _record_assembly(store, spec, version, ok, rows, part_units)
    return info


_commit_parts = _names_dataset(_commit_parts)  # a full disk while committing names the dataset


def _parallel(fn, items: list) -> list:
    """``[fn(x) for x in items]`` on a few threads (file reads and Parquet decoding release the
    GIL), in order: committing a 1000-object catalog reads thousands of unit files."""
    from concurrent.futures import ThreadPoolExecutor

    if len(items) < 16:
        return [fn(x) for x in items]
    with ThreadPoolExecutor(max_workers=8) as pool:
        return list(pool.map(fn, items))


#: ``cache/_assembled/``: for each dataset version the runner assembled, the units it holds in
#: order and the rows of each, so the next commit can take unchanged units' rows from it
_ASSEMBLED = "_assembled"


def _assembly_key(spec: schemas.DatasetSpec, version: str) -> str:
    return digest({"assembled": spec.name, "major": spec.major, "version": version})


def committed_units(store: Store, name: str, version: str | None = None) -> dict[str, str]:
    """The units a committed version of dataset ``name`` was assembled from.

    Parameters
    ----------
    store : Store
    name : str
    version : str, optional
        A version the runner assembled (a run manifest's ``outputs[name]["version"]``);
        default the current one.

    Returns
    -------
    dict of str to str
        ``entry_id → unit key`` (read a unit with ``store.read_unit_arrays(stage, key)``);
        empty when nothing is committed or the version's record is missing or does not hash
        back to the version's name.
    """
    spec = schemas.DATASETS[name]
    if version is None:
        version = (store.current().get("datasets", {}).get(name) or {}).get("version")
    if not version:
        return {}
    rec = store.unit_marker(_ASSEMBLED, _assembly_key(spec, str(version)))
    if rec is None or rec.get("status") != "ok":
        return {}
    units = [(str(e), str(k)) for e, k in rec.get("units", [])]
    if _version_name(spec, units) != str(version):
        return {}
    return dict(units)


def _committed_rows(store: Store, spec: schemas.DatasetSpec, ok: list[tuple[str, str]]):
    """Where the rows of the units of ``ok`` already lie in the committed version of the
    dataset: ``(info, {(entry_id, key): (start, rows)}, total rows)``, or None.

    The committed version's record (``cache/_assembled``) must hash back to the version's
    name, which is the hash of its units (so the record cannot describe other content), and
    share at least one unit with ``ok``. A unit's rows are a pure function of its key, so the
    rows of a shared unit in that version are exactly what reading the unit file would give."""
    info = store.current().get("datasets", {}).get(spec.name)
    if not info or info.get("format") != spec.format or f"/v{spec.major}/" not in f"/{info.get('path', '')}/":
        return None
    rec = store.unit_marker(_ASSEMBLED, _assembly_key(spec, info["version"]))
    if rec is None or rec.get("status") != "ok":
        return None
    units = [(str(e), str(k)) for e, k in rec.get("units", [])]
    rows = [int(n) for n in rec.get("unit_rows", [])]
    if len(rows) != len(units) or \
            _version_name(spec, units) != info["version"]:
        return None
    where, start = {}, 0
    for u, n in zip(units, rows):
        where[u] = (start, n)
        start += n
    if ok is not None and not any(u in where for u in ok):
        return None
    return info, where, start


def _record_assembly(store: Store, spec: schemas.DatasetSpec, version: str,
                     ok: list[tuple[str, str]], rows: list[int], part_units: list[int] | None = None) -> None:
    """``part_units``: how many units each Parquet part of the version holds, in file order
    (the next commit slices unchanged units from those parts, :func:`_previous_parts`)."""
    rec = {"status": "ok", "dataset": spec.name, "version": version,
           "units": [list(u) for u in ok], "unit_rows": [int(n) for n in rows]}
    if part_units is not None:
        rec["part_units"] = [int(n) for n in part_units]
    store.write_unit(_ASSEMBLED, _assembly_key(spec, version), rec)


def _previous_parts(store: Store, spec: schemas.DatasetSpec) -> dict[str, tuple[str, int, int]]:
    """Where each unit of the committed version of a table dataset lies among its Parquet parts:
    ``unit key -> (file, first row, rows)`` (empty if unknown). The version's record must hash
    back to its name and name the units of each part, in the committed files' order."""
    found = _committed_rows(store, spec, None)
    if found is None:
        return {}
    info, where, _ = found
    rec = store.unit_marker(_ASSEMBLED, _assembly_key(spec, info["version"])) or {}
    per_part = rec.get("part_units")
    files = [f for f in info.get("files", []) if f.endswith(".parquet")]
    if not per_part or len(per_part) != len(files) or sum(per_part) != len(where):
        return {}
    out, units = {}, sorted(where.items(), key=lambda x: x[1][0])  # in row order
    i = 0
    for f, n in zip(files, per_part):
        first = units[i][1][0] if n else 0
        for (_, key), (start, rows) in units[i:i + n]:
            out[key] = (f"{info['path']}/{f}", start - first, rows)
        i += n
    return out


def _owners_match(column, where: dict[tuple[str, str], tuple[int, int]]) -> bool:
    """Does the entry column of a committed version hold each recorded unit's entry id on
    exactly the unit's rows (a check that the version reads back in the recorded order)?"""
    want = [e for (e, _), (_, n) in sorted(where.items(), key=lambda x: x[1][0]) for _ in range(n)]
    return column.to_pylist() == want


def _unit_tables(store: Store, stage: str, spec: schemas.DatasetSpec,
                 ok: list[tuple[str, str]]) -> list[pa.Table]:
    """The table of every ok unit, in order: unchanged units sliced from the committed version
    (one Parquet read instead of one per unit), the others read from their unit files."""
    prev = None
    try:
        found = _committed_rows(store, spec, ok)
        if found is not None:
            info, where, total = found
            table = store.read_dataset(spec.name, info)
            # the entry column: frame_id for the scene half (whose tables may name objects too)
            col = next((c for c in ("frame_id", "object_id") if c in table.column_names), None)
            if table.num_rows == total and (col is None or _owners_match(table.column(col), where)):
                prev = where, table
    except (OSError, ValueError, pa.ArrowException) as exc:  # unreadable: read the units instead
        log.debug("not reusing the committed %s: %s", spec.name, exc)
    where, table = prev if prev is not None else ({}, None)
    fresh = [k for e, k in ok if (e, k) not in where]
    read = dict(zip(fresh, _parallel(lambda k: store.read_unit_table(stage, k), fresh)))
    # one chunk per unit whatever the source: Parquet's page boundaries follow the chunks of
    # the table written (fixed-size list columns), so the layout must not depend on the source
    return [(table.slice(*where[u]) if u in where else read[u[1]]).combine_chunks() for u in ok]


def _unit_arrays(store: Store, stage: str, spec: schemas.DatasetSpec,
                 ok: list[tuple[str, str]]) -> list[dict[str, np.ndarray]]:
    """The arrays of every ok unit of a row-aligned array dataset, in order: unchanged units
    sliced from the committed version's arrays, the others read from their unit files."""
    id_col = spec.schema.names[0]
    names = [id_col] + [a.name for a in spec.arrays]
    prev = None
    try:
        found = _committed_rows(store, spec, ok)
        if found is not None:
            info, where, total = found
            got = store.read_dataset(spec.name, info)
            arrays = {n: got["arrays"][n][...] for n in names}
            if all(len(a) == total for a in arrays.values()) and \
                    _owners_match(got["index"].column(spec.schema.names[1]), where):
                prev = where, arrays
    except (OSError, ValueError, KeyError, pa.ArrowException) as exc:
        log.debug("not reusing the committed %s: %s", spec.name, exc)
    where, arrays = prev if prev is not None else ({}, None)
    fresh = [k for e, k in ok if (e, k) not in where]
    read = dict(zip(fresh, _parallel(lambda k: store.read_unit_arrays(stage, k), fresh)))
    out = []
    for u in ok:
        if u in where:
            a, n = where[u]
            out.append({x: arrays[x][a:a + n] for x in names})
        else:
            out.append(read[u[1]])
    return out


def _assemble(store: Store, stage: str, spec: schemas.DatasetSpec, version: str,
              ok: list[tuple[str, str]], params: Any = None) -> dict[str, Any]:
    """One dataset version from the ok units ``(entry_id, key)`` of a stage, in entry order.

    The runner uses it for array datasets (in :func:`_arrays_task`); table datasets are
    committed from their parts (:func:`_commit_parts`), and a table here is the single-part
    assembly of before, which bench/bench_incremental.py times as the baseline.

    Unchanged units' rows come from the committed version of the dataset where it records
    them (so a run that changed 1 % of a catalog reads one file per dataset and that 1 % of
    unit files, not every unit file); the bytes written are the same either way, since they
    depend only on the rows, which a unit's key fixes."""
    exists = store.version_exists(spec.name, spec.major, version)  # then nothing is read
    if spec.format == "parquet":
        schema = spec.table_schema(params)
        tables = [] if exists else _unit_tables(store, stage, spec, ok)
        info = store.commit_table(spec.name, spec.major, version, tables, schema)
        if not exists:
            _record_assembly(store, spec, version, ok, [t.num_rows for t in tables])
        return info
    if exists:
        commit = store.commit_arrays if spec.aligned_with else store.commit_groups
        return commit(spec.name, spec.major, version, spec.empty(), {} if spec.aligned_with else [])
    if not spec.aligned_with:  # one group of arrays per entry (frames of varying sizes)
        index = pa.concat_tables([store.read_unit_table(stage, k) for _, k in ok] or [spec.empty()])
        groups = ((eid, store.read_unit_arrays(stage, k)) for eid, k in ok)
        return store.commit_groups(spec.name, spec.major, version, index.cast(spec.schema), groups)
    id_col, entry_col = spec.schema.names[:2]
    arrays = _unit_arrays(store, stage, spec, ok)
    ids = np.concatenate([a[id_col] for a in arrays]) if arrays else np.zeros(0, np.int64)
    owner = [eid for (eid, _), a in zip(ok, arrays) for _ in range(len(a[id_col]))]
    index = pa.table({id_col: pa.array(ids, pa.int64()), entry_col: pa.array(owner, pa.string())})
    data = {id_col: ids}
    for a in spec.arrays:
        parts = [x[a.name] for x in arrays]
        data[a.name] = np.concatenate(parts) if parts else np.zeros((0,), a.dtype)
    info = store.commit_arrays(spec.name, spec.major, version, index.cast(spec.schema), data)
    _record_assembly(store, spec, version, ok, [len(a[id_col]) for a in arrays])
    return info


_assemble = _names_dataset(_assemble)  # a full disk while committing names the dataset


def _run_id() -> str:
    now = _dt.datetime.now(_dt.timezone.utc)
    return now.strftime("%Y%m%dT%H%M%S") + f"-{os.getpid()}-{os.urandom(2).hex()}"


def _stage_stats(plan: Plan, results: dict[str, list[dict]]) -> dict[str, Any]:
    out = {}
    for s in plan.stages:
        rows = results.get(s.name, [])
        secs = [r["seconds"] for r in rows if r["status"] == "ok"]
        summ = plan.summary()[s.name]
        out[s.name] = {
            "version": s.version, "units": summ["units"], "cached": summ["cached"],
            "computed": sum(r["status"] == "ok" for r in rows),
            "quarantined": sum(r["status"] == "quarantined" for r in rows),
            "skipped": sum(r["status"] == "skipped" for r in rows),
            "unit_seconds_total": float(np.sum(secs)) if secs else 0.0,
            "unit_seconds_median": float(np.median(secs)) if secs else 0.0,
        }
        groups = [r["group_seconds"] for r in rows if r.get("group_seconds")]
        if groups:  # the per-group feature time that screening's latency term reads
            out[s.name]["group_seconds_median"] = {
                g: float(np.median([x[g] for x in groups])) for g in sorted(groups[0])}
            out[s.name]["candidates_median"] = float(np.median([r["n_candidates"] for r in rows
                                                                 if "n_candidates" in r]))
            for part in ("own_seconds", "prep_seconds"):  # exact subset cost: own + shared preps
                got = [r[part] for r in rows if r.get(part)]
                if got:
                    out[s.name][part + "_median"] = {
                        g: float(np.median([x[g] for x in got])) for g in sorted(got[0])}
    return out


class _LazyCluster:
    """The Dask client, started on first use: a run with everything cached starts none, and a
    run whose units are cached but whose dataset stages are not starts it only for those."""

    def __init__(self, stack: contextlib.ExitStack, opts: RunOptions, echo, info: dict[str, Any]):
        self.stack, self.opts, self.echo, self.info = stack, opts, echo, info
        self.client = None
        self.bars: dict[str, Any] = {}
        self._since: float | None = None  # the scheduler's clock when the run's cluster was up
        self._start: set[str] = set()

    def client_started(self) -> float:
        """Start the cluster if needed; return the time it was ready (perf_counter)."""
        if self.client is None:
            self.client = self.stack.enter_context(
                connect(self.opts.workers, self.opts.scheduler, self.opts.dashboard))
            self.client.run(_warm_up)
            info = self.client.scheduler_info()
            self._since = self._scheduler_time()
            self._start = set(info.get("workers", {}))
            self.info.clear()
            self.info.update({"mode": "scheduler" if self.opts.scheduler else "LocalCluster",
                              "scheduler": self.client.scheduler.address,
                              "workers": len(info.get("workers", {})),
                              "dashboard": self.client.dashboard_link})
            if self.opts.progress:
                self.echo(f"dask: {self.info['workers']} worker(s), dashboard {self.client.dashboard_link}")
        return time.perf_counter()

    def _scheduler_time(self) -> float | None:
        """The scheduler's clock (its events are stamped with it), or None if it runs nothing."""
        from distributed.metrics import time as clock

        try:
            return float(self.client.run_on_scheduler(clock))
        except Exception as exc:  # noqa: BLE001 (a note never fails a run; e.g. no pickle)
            log.debug("cannot read the scheduler's clock: %s", exc)
            return None

    def record_workers(self) -> None:
        """Record in the cluster info the workers at the end of the run and how many left (or
        joined) since it started: a worker that died (SIGKILL, OOM) is removed by the scheduler,
        and one its nanny restarts comes back under a new address, so it counts as one left and
        one joined. Counted from the scheduler's remove-/add-worker events since the start (one
        call, filtered on the scheduler); where those cannot be read, from the worker sets at
        the start and the end (which misses a worker that joined and left in between)."""
        if self.client is None:
            return
        end = set(self.client.scheduler_info().get("workers", {}))
        self.info["workers_at_end"] = len(end)

        def worker_events(since, dask_scheduler=None):  # nested: sent by value, needs no graspforge
            left, joined = set(), set()
            for topic, events in dask_scheduler.get_events().items():
                for t, msg in events:
                    action = msg.get("action") if isinstance(msg, dict) else None
                    if t >= since and action in ("remove-worker", "add-worker"):
                        (left if action == "remove-worker" else joined).add(msg.get("worker", topic))
            return sorted(left), sorted(joined)

        left = joined = None
        if self._since is not None:
            try:
                left, joined = self.client.run_on_scheduler(worker_events, self._since)
            except Exception as exc:  # noqa: BLE001 (as above)
                log.debug("cannot read the scheduler's worker events: %s", exc)
        if left is None:
            left, joined = sorted(self._start - end), sorted(end - self._start)
        self.info["workers_left"] = len(left)
        self.info["workers_joined"] = len(joined)

    def map_for(self, stage: str):
        """A Dask-backed ``map`` for a dataset stage, with a progress bar of its tasks."""
        self.client_started()
        return dask_map(self.client, progress=self._progress if self.opts.progress else None,
                        label=stage)

    def _progress(self, label: str, done: int, added: int) -> None:
        """``added`` tasks submitted, ``done`` finished (increments; calls may come from threads)."""
        from tqdm import tqdm

        bar = self.bars.get(label)
        if bar is None:
            bar = self.bars[label] = tqdm(total=0, desc=f"{label:<12}", unit="task", leave=True,
                                          dynamic_ncols=True, mininterval=0.5, file=sys.stderr)
        if added:
            bar.total += added
            bar.refresh()
        if done:
            bar.update(done)

    def close_bars(self) -> None:
        for b in self.bars.values():
            b.close()


def _ok_markers(plan: Plan, store: Store, stage: str) -> list[dict]:
    """The markers of a per-entry stage's usable units in this run."""
    if stage not in {s.name for s in plan.stages}:
        return []
    eids = plan.entries_of(plan.stage(stage))
    ms = _parallel(lambda e: store.unit_marker(stage, plan.units[(stage, e)].key), eids)
    return [dict(m, entry_id=e) for e, m in zip(eids, ms) if m is not None and m["status"] == "ok"]


def run_pipeline(catalog_path: str | Path, store_root: str | Path, opts: RunOptions | None = None,
                 echo=print) -> RunResult:
    """Run the DAG on a catalog into a store; see :mod:`graspforge.pipeline.runner`."""
    opts = opts or RunOptions()
    t_start = time.perf_counter()
    started = _dt.datetime.now(_dt.timezone.utc).isoformat()
    catalog = read_catalog(catalog_path)
    store = Store(store_root)
    with _lock(store), _store_errors(store) as phase:
        store.current()  # an unreadable commit point fails the run now, not after the work
        store.clean_temporaries()
        t0 = time.perf_counter()
        plan = make_plan(catalog, store, seed=opts.seed, only=opts.only, overrides=opts.overrides)
        plan_seconds = time.perf_counter() - t0
        results: dict[str, list[dict]] = {s.name: [] for s in plan.stages}
        cluster_info: dict[str, Any] = {"mode": "none (everything cached)"}
        compute_seconds = 0.0
        with contextlib.ExitStack() as stack:
            cluster = _LazyCluster(stack, opts, echo, cluster_info)
            t_exec = time.perf_counter()
            jobs = None
            if plan.missing:
                t_up = cluster.client_started()
                phase["what"] = "computing the units (a worker could not write its unit files)"
                results, jobs = _execute(plan, store, cluster.client, opts)
                compute_seconds = time.perf_counter() - t_up
            exec_seconds = time.perf_counter() - t_exec
            t_commit = time.perf_counter()
            phase["what"] = "committing the datasets"
            ok_markers: dict[str, list[dict]] = {}
            commit_timing: dict[str, float] = {}
            datasets, quarantine, no_rows = _commit_datasets(plan, store, jobs, ok_markers, commit_timing)
            commit_seconds = time.perf_counter() - t_commit
            t_ds = time.perf_counter()
            ds_outputs, ds_stats, ds_notes = run_dataset_stages(
                plan.dataset_stages, plan.dataset_params, opts.seed, store, datasets,
                lambda st: (phase.update(what=f"running the dataset stage {st!r}"), cluster.map_for(st))[1],
                lambda st: ok_markers.get(st, []), echo=echo)  # as _ok_markers, already read
            cluster.close_bars()
            datasets.update(ds_outputs)
            dataset_seconds = time.perf_counter() - t_ds
            if cluster.client is not None:
                # peak resident memory of each worker process over its lifetime (MiB)
                cluster_info["peak_rss_mib"] = sorted(cluster.client.run(_peak_rss_mib).values())
                cluster.record_workers()  # workers at the end, and how many left during the run
        run_id = _run_id()
        phase["what"] = "reading current.json"
        previous = store.current()
        merged = dict(previous.get("datasets", {}))
        merged.update(datasets)
        changed = merged != previous.get("datasets")
        manifest = {
            "run_id": run_id, "started": started,
            "finished": _dt.datetime.now(_dt.timezone.utc).isoformat(),
            "argv": sys.argv, "catalog": str(catalog.path), "catalog_root": str(catalog.root),
            "store": str(store.root), "seed": opts.seed, "only": opts.only,
            "params": params_record(plan), "versions": package_versions(),
            "stages": _stage_stats(plan, results), "dataset_stages": ds_stats,
            "inputs": {eid: {"path": e.rel_path, "source": e.source, "sha256": plan.fingerprints[eid]}
                       for eid, e in plan.entries.items()},
            "grasp_sources": {n: s.rel_path for n, s in plan.grasp_sources.items()},
            "outputs": datasets, "quarantine": quarantine, "cluster": cluster_info,
            **no_rows,
            "timings": {"plan_s": plan_seconds, "execute_s": exec_seconds,
                        "compute_s": compute_seconds,  # from cluster up to the last task
                        "commit_s": commit_seconds, "dataset_stages_s": dataset_seconds,
                        # of commit_s: waiting for the parts and array versions the workers write
                        "commit_wait_s": commit_timing.get("wait_s", 0.0),
                        "total_s": time.perf_counter() - t_start},
            "committed": changed,
            **ds_notes,
        }
        refuse = opts.strict and bool(quarantine)
        manifest["committed"] = changed and not refuse
        phase["what"] = "writing the run manifest"
        manifest_path = store.write_manifest(run_id, manifest)
        if refuse:
            raise StrictFailure(f"{len(quarantine)} quarantined entr{'y' if len(quarantine) == 1 else 'ies'} "
                                f"and --strict: run {run_id} was not committed (see {manifest_path})")
        if changed:
            phase["what"] = "writing current.json (the commit point)"
            store.write_current({"format": 1, "committed_by": run_id, "datasets": merged})
        return RunResult(run_id=run_id, manifest_path=manifest_path, manifest=manifest,
                         committed=manifest["committed"])


class StrictFailure(RuntimeError):
    """``--strict`` and at least one quarantined entry."""


__all__ += ["StrictFailure", "StoreError"]
