"""Driver side: plan, execute on dask.distributed, commit.

``run_pipeline`` is what ``graspforge run`` calls. It plans the units (:mod:`.plan`), submits
the missing ones as batched tasks, one task per (stage, batch of entries), each depending on
the same batch of its upstream stages, shows progress per stage, then assembles the committed
dataset versions from the unit cache and commits them with one atomic write of
``current.json``. Until that write nothing of the run is visible; a killed run leaves finished
units in the cache, and the next run computes only the rest.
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

from graspforge import __version__, schemas

from graspforge.hashing import digest

from .catalog import read_catalog
from .dataset_stages import dask_map, run_dataset_stages
from .execute import run_batch
from .plan import Plan, QuarantineRow, make_plan, params_record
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
            spec = kwargs.get("spec", args[2] if len(args) > 2 else None)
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


def _execute(plan: Plan, store: Store, client: Any, opts: RunOptions) -> dict[str, list[dict]]:
    """Submit every missing unit as batched tasks and wait; return summaries per stage.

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
    return results


def _known_blocked(store: Store, plan: Plan, unit) -> bool:
    """True if an upstream unit is already stored as quarantined (no task needed)."""
    for st, key in unit.upstream.items():
        m = store.unit_marker(st, key)
        if m is not None and m["status"] != "ok":
            return True
    return False


def _commit_datasets(plan: Plan, store: Store) -> tuple[dict[str, dict], list[dict], dict[str, list[str]]]:
    """Assemble each output dataset from its units (sorted by entry) and the quarantine table.

    Also returns, for each stage that declares an ``empty_note``, the entries whose unit is
    usable but holds no rows (an object no grasp fits): not bad input, but worth telling."""
    out: dict[str, dict] = {}
    quarantine: list[QuarantineRow] = list(plan.quarantine)
    empty: dict[str, list[str]] = {s.empty_note.key: [] for s in plan.stages if s.empty_note}
    for s in plan.stages:
        ok: list[tuple[str, str]] = []
        eids = plan.entries_of(s)
        markers = _parallel(lambda e: store.unit_marker(s.name, plan.units[(s.name, e)].key), eids)
        for eid, m in zip(eids, markers):
            unit = plan.units[(s.name, eid)]
            if m is None:
                continue  # blocked by an upstream quarantine
            if m["status"] == "ok":
                ok.append((eid, unit.key))
                if s.empty_note is not None and m.get("rows") == 0:
                    empty[s.empty_note.key].append(eid)
            else:
                quarantine.append(QuarantineRow(entry=f"{plan.entries[eid].source}/{eid}",
                                                source=plan.entries[eid].source, stage=s.name,
                                                reason=m.get("reason", ""), path=m.get("path", ""),
                                                fingerprint=m.get("fingerprint", "")))
        for name in s.outputs:
            spec = schemas.DATASETS[name]
            version = digest({"dataset": name, "schema": spec.version, "units": ok})[:20]
            out[name] = _assemble(store, s.name, spec, version, ok, plan.params[s.name])
            out[name]["schema_version"] = spec.version
    q = schemas.QUARANTINE
    rows = sorted({(r.entry, r.source, r.stage, r.reason, r.path, r.fingerprint) for r in quarantine})
    qtable = pa.Table.from_pylist([dict(zip(q.schema.names, r)) for r in rows], schema=q.schema)
    out[q.name] = store.commit_table(q.name, q.major, digest({"rows": rows})[:20], [qtable], q.schema)
    out[q.name]["schema_version"] = q.version
    return out, [dict(zip(q.schema.names, r)) for r in rows], empty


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
    if digest({"dataset": name, "schema": spec.version, "units": units})[:20] != str(version):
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
            digest({"dataset": spec.name, "schema": spec.version, "units": units})[:20] != info["version"]:
        return None
    where, start = {}, 0
    for u, n in zip(units, rows):
        where[u] = (start, n)
        start += n
    if not any(u in where for u in ok):
        return None
    return info, where, start


def _record_assembly(store: Store, spec: schemas.DatasetSpec, version: str,
                     ok: list[tuple[str, str]], rows: list[int]) -> None:
    store.write_unit(_ASSEMBLED, _assembly_key(spec, version),
                     {"status": "ok", "dataset": spec.name, "version": version,
                      "units": [list(u) for u in ok], "unit_rows": [int(n) for n in rows]})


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
            if plan.missing:
                t_up = cluster.client_started()
                phase["what"] = "computing the units (a worker could not write its unit files)"
                results = _execute(plan, store, cluster.client, opts)
                compute_seconds = time.perf_counter() - t_up
            exec_seconds = time.perf_counter() - t_exec
            t_commit = time.perf_counter()
            phase["what"] = "committing the datasets"
            datasets, quarantine, no_rows = _commit_datasets(plan, store)
            commit_seconds = time.perf_counter() - t_commit
            t_ds = time.perf_counter()
            ds_outputs, ds_stats, ds_notes = run_dataset_stages(
                plan.dataset_stages, plan.dataset_params, opts.seed, store, datasets,
                lambda st: (phase.update(what=f"running the dataset stage {st!r}"), cluster.map_for(st))[1],
                lambda st: _ok_markers(plan, store, st), echo=echo)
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
