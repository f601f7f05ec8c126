"""The store: content-addressed unit cache, versioned datasets, run manifests, ``current.json``.

Layout (paths relative to the store root)::

    cache/<stage>/<kk>/<key>.json        unit marker, written last: the unit is done iff it exists
    cache/<stage>/<kk>/<key>.parquet     the unit's table (one entry's rows)
    cache/<stage>/<kk>/<key>.npz         the unit's arrays (a mesh, patches); never pickled
    cache/<stage>/index.json             the markers of the stage's units the last commit used
    cache/_parts/<dataset>/<kk>/<key>.parquet   one Parquet part (a shard of consecutive units),
                                         content-addressed, linked into dataset versions
    <dataset>/v<major>/<version>/        a committed dataset version (Parquet parts, or
                                         index.parquet + <dataset>.zarr for array datasets)
    runs/<run_id>/manifest.json          what a run did, with what, and how long it took
    current.json                         the committed version of every dataset

The root is a local folder or an fsspec URL (``s3://bucket/prefix``, ``gs://…``, ``memory://…``).
:class:`Store` is written once, on the byte-level operations of a storage backend
(:mod:`graspforge.pipeline.backends`), which keeps these promises its own way:

On a local folder (:class:`~.backends.LocalBackend`) every file is written under a temporary
name in its final folder and moved into place with ``os.replace``, so a reader (or a killed run)
never sees half a file, and a dataset version folder is filled under a temporary name and
renamed into place.

On object storage (:class:`~.backends.FsspecBackend`) there is no rename, but one PUT of one
object is atomic (readers see the old object or the new one). So: a unit's files are single
PUTs with the marker last; a dataset version folder is written file by file directly in place,
then a completion marker ``<dataset>/v<major>/<version>.complete.json`` (files, rows) is written
beside it; a version without that marker is half-written (a killed run): a rerun writes it again
with identical bytes (the version is named by its content) and ``gc`` removes it.
``current.json`` is one PUT, written last: the commit point. A version is visible only when
``current.json`` names it, on both kinds of store. Credentials and endpoints come from the
environment (fsspec's ``FSSPEC_<PROTOCOL>_<OPTION>`` variables, or the backend's own, e.g.
``AWS_ENDPOINT_URL_S3`` and ``AWS_ACCESS_KEY_ID``/``AWS_SECRET_ACCESS_KEY`` for s3fs), so Dask
workers that are given the store URL see the same store.

Dataset versions are named by the hash of the unit keys they are made from, so rebuilding the
same content is a no-op, and a version becomes visible only when ``current.json`` names it,
which the runner does after every task has returned.
"""
from __future__ import annotations

import contextlib
import datetime as _dt
import io
import json
import re
from pathlib import Path
from typing import Any, Callable, Iterable

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from .backends import (LOCK_OBJECT, FsspecBackend, LocalBackend, Staging, StorageBackend, StoreError,
                       atomic_write_bytes, is_url, open_backend)

__all__ = ["Store", "atomic_write_bytes", "write_parquet_bytes", "StoreError", "is_url", "LOCK_OBJECT",
           "StorageBackend", "LocalBackend", "FsspecBackend"]

_ROW_GROUP = 128 * 1024
_ROWS_PER_PART = 1 << 20
#: ``cache/_parts/``: Parquet parts of table datasets, named by the units they hold
PARTS = "_parts"


def write_parquet_bytes(table: pa.Table) -> bytes:
    """Serialise a table to Parquet with fixed settings: same table -> same bytes."""
    buf = io.BytesIO()
    pq.write_table(table, buf, compression="zstd", row_group_size=_ROW_GROUP)
    return buf.getvalue()


def _npz_bytes(arrays: dict[str, np.ndarray]) -> bytes:
    buf = io.BytesIO()
    # np.savez writes zip entries with a fixed timestamp, so the bytes are deterministic.
    np.savez(buf, **{k: np.ascontiguousarray(v) for k, v in sorted(arrays.items())})
    return buf.getvalue()


def _fill_arrays(group, arrays: dict[str, np.ndarray], chunk_rows: int) -> None:
    for aname, arr in sorted(arrays.items()):
        chunks = (max(1, min(chunk_rows, arr.shape[0])),) + arr.shape[1:]
        z = group.create_array(aname, shape=arr.shape, chunks=chunks, dtype=arr.dtype)
        if arr.shape[0]:
            z[...] = arr


def _fill_groups(root, groups: Iterable[tuple[str, dict[str, np.ndarray]]]) -> None:
    for entry_id, arrays in groups:
        g = root.create_group(entry_id)
        for aname, arr in sorted(arrays.items()):
            # an empty array (a frame without sheets) still needs chunks of size >= 1
            z = g.create_array(aname, shape=arr.shape, chunks=tuple(max(1, n) for n in arr.shape),
                               dtype=arr.dtype)
            if arr.size:
                z[...] = arr


class Store:
    """A graspforge store rooted at a local folder or at an fsspec URL.

    Parameters
    ----------
    root : str, Path, Store or StorageBackend
        The store folder (created on first write), or a URL such as ``s3://bucket/prefix``,
        or a backend (:mod:`graspforge.pipeline.backends`) to use as it is.
    storage_options : dict, optional
        Passed to the fsspec filesystem of a URL (default: none, i.e. the environment's
        configuration). Workers build their own ``Store`` from the URL alone, so prefer the
        environment (``FSSPEC_S3_ENDPOINT_URL``, ``AWS_*``) for anything a cluster needs.

    Attributes
    ----------
    backend : StorageBackend
        The byte-level operations everything here is written with.
    root : Path or str
        The resolved local folder, or the URL (a ``str``) of an object store.
    location : str
        What to show a user: the folder or the URL.
    """

    def __init__(self, root: str | Path | Store | StorageBackend,
                 storage_options: dict[str, Any] | None = None):
        if isinstance(root, Store):  # the same store (with other fsspec options if given)
            root, storage_options = ((root.backend, None) if storage_options is None
                                     else (root.root, storage_options or root.storage_options))
        self.backend: StorageBackend = open_backend(root, storage_options)

    def __repr__(self) -> str:
        return f"Store({self.location!r})"

    # -- what the store is ------------------------------------------------------------------
    @property
    def root(self) -> Path | str:
        return self.backend.root

    @property
    def location(self) -> str:
        return self.backend.location

    @property
    def storage_options(self) -> dict[str, Any]:
        return self.backend.storage_options

    @property
    def fs(self):
        """The fsspec filesystem of an object store (None for a local folder)."""
        return self.backend.fs

    @property
    def is_local(self) -> bool:
        """Deprecated: use the Store methods (``has_current``, ``owns_path``, ``lock``…)."""
        return self.backend.is_local

    def _p(self, rel: str) -> str:
        """The filesystem path (no protocol) of ``rel``."""
        return self.backend.fs_path(rel)

    @property
    def _pafs(self):
        """The store as a pyarrow filesystem (for pyarrow.dataset / parquet reads)."""
        return self.backend.arrow_filesystem

    def url(self, rel: str = "") -> str:
        """The local path or URL of ``rel`` (for messages and for other tools)."""
        return self.backend.url(rel)

    def owns_path(self, name: str | bytes | Any) -> bool:
        """Does a file name (an ``OSError.filename``) lie inside this store?"""
        return self.backend.owns(name)

    # -- generic access by relative path ----------------------------------------------------
    def exists(self, rel: str) -> bool:
        return self.backend.exists(rel)

    def read_bytes(self, rel: str) -> bytes:
        """The bytes of one file; FileNotFoundError if it is missing."""
        return self.backend.get(rel)

    def read_json(self, rel: str) -> Any:
        return json.loads(self.backend.get(rel))

    def write_bytes(self, rel: str, data: bytes) -> str:
        """Write one file atomically (a rename locally, one PUT on object storage); return
        its path or URL."""
        self.backend.set(rel, data)
        return self.url(rel)

    def list(self, rel: str = "") -> list[str]:
        """Names of the entries directly in folder ``rel`` (sorted; empty if there is none)."""
        return self.backend.list_dir(rel)

    def remove(self, rel: str) -> None:
        """Delete a file or a folder with everything in it (missing: nothing to do)."""
        self.backend.delete(rel)

    def _zarr_store(self, rel: str, read_only: bool):
        return self.backend.zarr_store(rel, read_only)

    def _read_parquet(self, rels: list[str] | str, **kw) -> pa.Table:
        paths = [self._p(r) for r in rels] if isinstance(rels, list) else self._p(rels)
        return pq.read_table(paths, filesystem=self._pafs, **kw)

    # -- unit cache -------------------------------------------------------------------------
    @staticmethod
    def _unit_rel(stage: str, key: str, suffix: str) -> str:
        return f"cache/{stage}/{key[:2]}/{key}{suffix}"

    def _unit(self, stage: str, key: str, suffix: str) -> Path | str:
        """The native location (a local Path, or the URL) of one file of a unit."""
        return self.backend.locate(self._unit_rel(stage, key, suffix))

    def unit_marker(self, stage: str, key: str) -> dict[str, Any] | None:
        """The marker of a finished unit, or None if the unit has not been completed."""
        try:
            return self.read_json(self._unit_rel(stage, key, ".json"))
        except FileNotFoundError:
            return None

    def write_unit(self, stage: str, key: str, marker: dict[str, Any], table: pa.Table | None = None,
                   arrays: dict[str, np.ndarray] | None = None) -> dict[str, Any]:
        """Store one unit's outputs (each file atomic), then its marker (the commit point of
        the unit)."""
        marker = dict(marker, stage=stage, key=key, table=table is not None, arrays=arrays is not None)
        if table is not None:
            self.backend.set(self._unit_rel(stage, key, ".parquet"), write_parquet_bytes(table))
            marker["rows"] = table.num_rows
        if arrays is not None:
            self.backend.set(self._unit_rel(stage, key, ".npz"), _npz_bytes(arrays))
        self.backend.set(self._unit_rel(stage, key, ".json"),
                         json.dumps(marker, sort_keys=True, indent=1).encode())
        return marker

    def read_unit_table(self, stage: str, key: str) -> pa.Table:
        # ParquetFile.read skips the dataset layer of pq.read_table: ~3x faster on the small
        # per-entry files, which a commit reads by the thousand
        return pq.ParquetFile(pa.BufferReader(self.read_bytes(self._unit_rel(stage, key, ".parquet")))).read()

    def read_unit_arrays(self, stage: str, key: str) -> dict[str, np.ndarray]:
        with self.backend.open(self._unit_rel(stage, key, ".npz")) as f, \
                np.load(f, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}

    # -- datasets -------------------------------------------------------------------------
    @staticmethod
    def _version_rel(name: str, major: int, version: str) -> str:
        return f"{name}/v{major}/{version}"

    def dataset_dir(self, name: str, major: int, version: str) -> Path | str:
        """The folder (local Path) or URL (str) of a dataset version."""
        return self.backend.locate(self._version_rel(name, major, version))

    def has_version(self, rel: str) -> bool:
        """Is the dataset version at ``rel`` (an ``info["path"]``) complete? Locally a version
        folder exists only whole (renamed into place); on object storage its completion marker
        must exist (a half-written folder of a killed run does not count)."""
        return self.backend.has_folder(rel)

    def version_exists(self, name: str, major: int, version: str) -> bool:
        return self.has_version(self._version_rel(name, major, version))

    def _write_version(self, name: str, major: int, version: str,
                       write: Callable[[str], tuple[list[str], int]]) -> tuple[str, dict[str, Any]]:
        """Make a dataset version folder: ``write(prefix)`` writes its files under the key
        ``prefix`` and returns (the names in the folder, its rows); then the version is made
        complete (renamed into place, or its completion marker written). An existing complete
        version is kept as it is (idempotent). Returns the version's key and its record."""
        rel = self._version_rel(name, major, version)
        done = self.backend.folder_record(rel)
        if done is None:
            staging = self.backend.stage_folder(rel)
            try:
                files, rows = write(staging.prefix)
                done = self._mark_complete(staging, files, rows)
            except BaseException:
                self.backend.abort_folder(staging)
                raise
        return rel, done

    def _mark_complete(self, staging: Staging, files: list[str], rows: int) -> dict[str, Any]:
        """The commit point of a dataset version (its files are all written)."""
        done = {"files": files, "rows": rows,
                "written": _dt.datetime.now(_dt.timezone.utc).isoformat()}
        self.backend.commit_folder(staging, done)
        return done

    def _rows(self, rel: str, done: dict[str, Any], files: list[str]) -> int:
        """The rows a version's record names; a backend that keeps no record beyond the folder
        itself (a local folder) has them counted from the Parquet footers."""
        if done.get("rows") is not None:
            return int(done["rows"])
        return sum(pq.read_metadata(self._p(f"{rel}/{f}"), filesystem=self._pafs).num_rows for f in files)

    def commit_artifact(self, name: str, major: int, version: str, fill) -> dict[str, Any]:
        """Write a version of a file artifact (a model folder): ``fill(folder)`` writes its
        files into a local folder. Returns ``path`` (relative to the root) and ``files`` (the
        folder's names)."""
        def write(prefix: str) -> tuple[list[str], int]:
            with self.backend.writing_dir(prefix) as d:
                fill(d)
                files = sorted(p.name for p in d.iterdir())
            return files, 0

        rel, done = self._write_version(name, major, version, write)
        return {"path": rel, "files": done["files"]}

    # -- Parquet parts: shards of a table dataset, written by workers ----------------------
    @staticmethod
    def part_rel(name: str, key: str) -> str:
        """Where the part ``key`` of dataset ``name`` lies (relative to the root)."""
        return f"cache/{PARTS}/{name}/{key[:2]}/{key}.parquet"

    def has_part(self, name: str, key: str) -> bool:
        return self.backend.is_file(self.part_rel(name, key))

    def write_part(self, name: str, key: str, tables: list[pa.Table], schema: pa.Schema) -> int:
        """Write the rows of ``tables`` (in order) as the part ``key`` of dataset ``name``, one
        atomic file; return its rows.

        The table is made one chunk per column before it is encoded: Parquet's page
        boundaries follow the chunks of the table written, so the bytes then depend on the
        rows alone (not on how many unit files, or which slices, they came from)."""
        fixed = [t if t.schema.equals(schema) else t.select(schema.names).cast(schema) for t in tables]
        table = pa.concat_tables(fixed or [schema.empty_table()]).combine_chunks()
        self.backend.set(self.part_rel(name, key), write_parquet_bytes(table))
        return table.num_rows

    def commit_parts(self, name: str, major: int, version: str, parts: list[str], rows: int,
                     schema: pa.Schema) -> dict[str, Any]:
        """A table dataset version made of existing parts (``write_part`` keys, in row order):
        each becomes ``part-<i>.parquet`` of the version folder by :meth:`StorageBackend.copy`
        (a hard link locally, a server-side copy on object storage), so nothing is decoded or
        encoded here. No parts: one empty part, as :meth:`commit_table` writes."""
        def write(prefix: str) -> tuple[list[str], int]:
            if not parts:
                self.backend.set(f"{prefix}/part-00000.parquet", write_parquet_bytes(schema.empty_table()))
                return ["part-00000.parquet"], 0
            names = [f"part-{i:05d}.parquet" for i in range(len(parts))]
            for n, key in zip(names, parts):
                self.backend.copy(self.part_rel(name, key), f"{prefix}/{n}")
            return names, rows

        rel, done = self._write_version(name, major, version, write)
        files = [f for f in done["files"] if f.endswith(".parquet")]
        return {"path": rel, "version": version, "format": "parquet", "files": files,
                "rows": rows if parts else self._rows(rel, done, files)}  # the parts' rows are known

    def commit_table(self, name: str, major: int, version: str, tables: Iterable[pa.Table],
                     schema: pa.Schema) -> dict[str, Any]:
        """Write a dataset version of Parquet parts of at most 1 M rows."""
        def write(prefix: str) -> tuple[list[str], int]:
            table = pa.concat_tables([t.select(schema.names).cast(schema) for t in tables]
                                     or [schema.empty_table()])
            parts = [table.slice(i * _ROWS_PER_PART, _ROWS_PER_PART)
                     for i in range(max(1, -(-table.num_rows // _ROWS_PER_PART)))]
            names = [f"part-{i:05d}.parquet" for i in range(len(parts))]
            self.backend.set_many({f"{prefix}/{n}": write_parquet_bytes(p) for n, p in zip(names, parts)})
            return names, sum(p.num_rows for p in parts)

        rel, done = self._write_version(name, major, version, write)
        files = [f for f in done["files"] if f.endswith(".parquet")]
        return {"path": rel, "version": version, "format": "parquet", "files": files,
                "rows": self._rows(rel, done, files)}

    def _commit_zarr(self, name: str, major: int, version: str, index: pa.Table, fill) -> dict[str, Any]:
        """An array dataset version: index.parquet, then the zarr v3 group ``<name>.zarr``
        (``fill(group)`` creates its arrays), then completion."""
        import zarr

        files = ["index.parquet", f"{name}.zarr"]

        def write(prefix: str) -> tuple[list[str], int]:
            self.backend.set(f"{prefix}/index.parquet", write_parquet_bytes(index))
            group = zarr.open_group(store=self._zarr_store(f"{prefix}/{name}.zarr", read_only=False),
                                    mode="w", zarr_format=3)
            fill(group)
            return files, index.num_rows

        rel, done = self._write_version(name, major, version, write)
        return {"path": rel, "version": version, "format": "zarr", "files": files,
                "rows": self._rows(rel, done, ["index.parquet"])}

    def commit_arrays(self, name: str, major: int, version: str, index: pa.Table,
                      arrays: dict[str, np.ndarray], chunk_rows: int = 4096) -> dict[str, Any]:
        """Write a Zarr v3 dataset of row-aligned arrays with its row-index table."""
        return self._commit_zarr(name, major, version, index, lambda g: _fill_arrays(g, arrays, chunk_rows))

    def commit_groups(self, name: str, major: int, version: str, index: pa.Table,
                      groups: Iterable[tuple[str, dict[str, np.ndarray]]]) -> dict[str, Any]:
        """Write a Zarr v3 dataset with one group of whole-chunk arrays per entry (frames of
        varying sizes) and its index table."""
        return self._commit_zarr(name, major, version, index, lambda g: _fill_groups(g, groups))

    def parquet_dataset(self, info: dict[str, Any]):
        """A ``pyarrow.dataset.Dataset`` of a committed table (of the row index of an array
        dataset), on the store's filesystem; nothing is read until it is scanned."""
        import pyarrow.dataset as pads

        files = ["index.parquet"] if info["format"] == "zarr" else info["files"]
        return pads.dataset([self._p(f"{info['path']}/{f}") for f in files], format="parquet",
                            filesystem=self._pafs)

    def read_dataset(self, name: str, info: dict[str, Any], filters: Any = None,
                     columns: list[str] | None = None):
        """A committed dataset: a pyarrow Table, for array datasets a dict with the index
        table and the opened zarr group, for a file artifact (a model) its files
        (name -> bytes; ``Catalog.load`` decodes them with the producing stage's ``load``)."""
        rel = info["path"]
        if info["format"] == "parquet":  # exactly the committed parts
            return self._read_parquet([f"{rel}/{f}" for f in info["files"]], filters=filters, columns=columns)
        if info["format"] != "zarr":  # an artifact: its files, as committed
            return {f: self.read_bytes(f"{rel}/{f}") for f in info["files"]}
        import zarr

        return {"index": self._read_parquet(f"{rel}/index.parquet", filters=filters),
                "arrays": zarr.open_group(store=self._zarr_store(f"{rel}/{name}.zarr", read_only=True),
                                          mode="r")}

    # -- runs and the commit point ---------------------------------------------------------
    def current(self) -> dict[str, Any]:
        try:
            return self.read_json("current.json")
        except FileNotFoundError:
            return {}

    def has_current(self) -> bool:
        """Is there a ``current.json`` (a committed run)? Cheap: nothing is parsed."""
        return self.backend.is_file("current.json")

    def write_current(self, current: dict[str, Any]) -> None:
        """Commit: one atomic, durable replace (one PUT on object storage) makes every named
        dataset version visible together."""
        self.backend.set("current.json", json.dumps(current, sort_keys=True, indent=1).encode(),
                         durable=True)

    def write_manifest(self, run_id: str, manifest: dict[str, Any]) -> Path | str:
        """Write ``runs/<run_id>/manifest.json``; return its local Path or its URL."""
        rel = f"runs/{run_id}/manifest.json"
        self.backend.set(rel, json.dumps(manifest, sort_keys=True, indent=1, default=str).encode())
        return self.backend.locate(rel)

    def runs(self) -> list[str]:
        return sorted(k.split("/")[1] for k in self.backend.list_prefix("runs")
                      if k.count("/") == 2 and k.endswith("/manifest.json"))

    def gc(self, keep: int) -> dict[str, Any]:
        """Delete dataset versions that neither ``current.json`` nor the last ``keep`` runs name.

        Run manifests stay (the run history); the unit cache stays (it is what makes reruns and
        resumes cheap). Returns what was removed and the bytes freed. Call it under the store
        lock (``graspforge gc`` does). Half-written versions (on object storage: no completion
        marker) are removed too; the marker goes first, so an interrupted gc leaves nothing
        that looks complete.
        """
        if keep < 1:
            raise ValueError("keep must be at least 1 (the committed run is always kept)")
        named = {info["path"] for info in self.current().get("datasets", {}).values()}
        for run in self.runs()[-keep:]:
            m = self.read_json(f"runs/{run}/manifest.json")
            named |= {info["path"] for info in m.get("outputs", {}).values()}
        removed, freed = [], 0
        for ds in self.list(""):
            if ds in ("cache", "runs") or "." in ds:
                continue
            for major in self.list(ds):
                if not re.fullmatch(r"v[0-9]+", major):
                    continue
                for v in self.backend.list_folders(f"{ds}/{major}"):
                    rel = f"{ds}/{major}/{v}"
                    if rel in named:
                        continue
                    freed += self.backend.size(rel)
                    self.backend.delete_folder(rel)
                    removed.append(rel)
        return {"removed": removed, "bytes_freed": freed, "kept_runs": self.runs()[-keep:]}

    def check_writable(self) -> None:
        """Fail early, with the reason, if the store cannot be written."""
        self.backend.check_writable()

    def clean_temporaries(self) -> int:
        """Remove temporaries left by a killed run (they are never visible to readers).

        On object storage nothing is written under a temporary name (a half-written dataset
        version is rewritten by the rerun, or removed by ``gc``): 0."""
        return self.backend.clean_temporaries()

    # -- the run lock ---------------------------------------------------------------------
    @property
    def exclusive_create(self) -> bool:
        """Is the lock created only-if-absent atomically (an flock; a server-side conditional
        PUT of ``lock.json``)?"""
        return self.backend.exclusive_create

    def lock(self, error: type[Exception] = StoreError) -> contextlib.AbstractContextManager:
        """Hold the run lock of the store for the block, or raise ``error`` naming who holds it.

        A local folder: an ``flock`` on ``<root>/.lock`` (it goes with the process). Object
        storage: ``lock.json`` (run token, host, pid, time, command) created only if absent and
        removed at the end; it does not expire: a run killed hard leaves it, and the next run
        fails naming the holder until someone removes it
        (``python -m graspforge.pipeline.store break-lock URL``). See
        :meth:`graspforge.pipeline.backends.FsspecBackend.lock` for what is atomic where."""
        return self.backend.lock(error)

    def object_lock(self, error: type[Exception] = StoreError) -> contextlib.AbstractContextManager:
        """Deprecated alias of :meth:`lock` (which works on both kinds of store)."""
        return self.lock(error)

    def lock_holder(self) -> dict[str, Any] | None:
        """What ``lock.json`` says about the run holding an object store (None: unlocked, or a
        local store, whose flock leaves no record)."""
        return self.backend.lock_holder()

    def break_lock(self) -> dict[str, Any] | None:
        """Remove a stale ``lock.json`` (its run died); return what it said."""
        return self.backend.break_lock()


def _main(argv: list[str] | None = None) -> int:
    """``python -m graspforge.pipeline.store break-lock|lock-holder STORE``"""
    import argparse

    p = argparse.ArgumentParser(prog="python -m graspforge.pipeline.store")
    p.add_argument("command", choices=["break-lock", "lock-holder"])
    p.add_argument("store", help="the store URL (s3://bucket/prefix)")
    a = p.parse_args(argv)
    store = Store(a.store)
    holder = store.break_lock() if a.command == "break-lock" else store.lock_holder()
    print(json.dumps(holder, indent=1) if holder else store.backend.no_lock_message())
    return 0


if __name__ == "__main__":
    raise SystemExit(_main())
