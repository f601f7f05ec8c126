"""The store: content-addressed unit cache, versioned datasets, run manifests, ``current.json``.

Layout (paths relative to the store root)::

    cache/<stage>/<kk>/<key>.json        unit marker, written last: the unit is done iff it exists
    cache/<stage>/<kk>/<key>.parquet     the unit's table (one entry's rows)
    cache/<stage>/<kk>/<key>.npz         the unit's arrays (a mesh, patches); never pickled
    <dataset>/v<major>/<version>/        a committed dataset version (Parquet parts, or
                                         index.parquet + <dataset>.zarr for array datasets)
    runs/<run_id>/manifest.json          what a run did, with what, and how long it took
    current.json                         the committed version of every dataset

The root is a local folder or an fsspec URL (``s3://bucket/prefix``, ``gs://…``, ``memory://…``).

On a local folder every file is written under a temporary name in its final folder and moved
into place with ``os.replace``, so a reader (or a killed run) never sees half a file, and a
dataset version folder is filled under a temporary name and renamed into place.

On object storage there is no rename, but one PUT of one object is atomic (readers see the old
object or the new one). So: a unit's files are single PUTs with the marker last; a dataset
version folder is written file by file directly in place, then a completion marker
``<dataset>/v<major>/<version>.complete.json`` (files, rows) is written beside it; a version
without that marker is half-written (a killed run): a rerun writes it again with identical bytes
(the version is named by its content) and ``gc`` removes it. ``current.json`` is one PUT,
written last: the commit point. A version is visible only when ``current.json`` names it, on
both kinds of store. Credentials and endpoints come from the environment (fsspec's
``FSSPEC_<PROTOCOL>_<OPTION>`` variables, or the backend's own, e.g. ``AWS_ENDPOINT_URL_S3``
and ``AWS_ACCESS_KEY_ID``/``AWS_SECRET_ACCESS_KEY`` for s3fs), so Dask workers that are given
the store URL see the same store.

Dataset versions are named by the hash of the unit keys they are made from, so rebuilding the
same content is a no-op, and a version becomes visible only when ``current.json`` names it,
which the runner does after every task has returned.
"""
from __future__ import annotations

import contextlib
import datetime as _dt
import io
import json
import os
import shutil
import socket
import sys
import tempfile
import uuid
from pathlib import Path
from typing import Any, Iterable, Iterator

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

__all__ = ["Store", "atomic_write_bytes", "write_parquet_bytes", "StoreError", "is_url"]

_TMP_PREFIX = ".tmp-"
_ROW_GROUP = 128 * 1024
_ROWS_PER_PART = 1 << 20
_COMPLETE = ".complete.json"   # object stores: written after every file of a dataset version
LOCK_OBJECT = "lock.json"      # object stores: the run lock (created only if absent)
# protocols whose fsspec backend implements pipe_file(mode="create") as a server-side
# conditional PUT (s3fs: If-None-Match: *), i.e. an atomic create-if-absent
_EXCLUSIVE_CREATE = {"s3", "s3a"}


class StoreError(RuntimeError):
    """The store cannot be read or written (permissions, full disk, foreign content)."""


def is_url(root: Any) -> bool:
    """True for an fsspec URL (``s3://…``); ``file://`` URLs and plain paths are local."""
    return isinstance(root, str) and "://" in root and not root.startswith("file://")


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` so that readers see the old file or the new one, never half."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.parent / f"{_TMP_PREFIX}{uuid.uuid4().hex}-{path.name}"
    try:
        with open(tmp, "wb") as f:
            f.write(data)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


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
            z = g.create_array(aname, shape=arr.shape, chunks=arr.shape, dtype=arr.dtype)
            z[...] = arr


class _RemoteRoot(str):
    """The URL of an object-store root: a ``str`` (so ``str(store.root)`` is the URL), but
    ``root / "x"`` fails loudly instead of building a local path by mistake."""

    def __truediv__(self, other):
        raise TypeError(f"the store {self} is on object storage: use the Store methods "
                        "(exists, read_json, read_bytes, write_bytes, list, url), not store.root / …")


class Store:
    """A graspforge store rooted at a local folder or at an fsspec URL.

    Parameters
    ----------
    root : str or Path
        The store folder (created on first write), or a URL such as ``s3://bucket/prefix``.
    storage_options : dict, optional
        Passed to the fsspec filesystem of a URL (default: none, i.e. the environment's
        configuration). Workers build their own ``Store`` from the URL alone, so prefer the
        environment (``FSSPEC_S3_ENDPOINT_URL``, ``AWS_*``) for anything a cluster needs.

    Attributes
    ----------
    root : Path or str
        The resolved local folder, or the URL (a ``str``) of an object store.
    is_local : bool
    location : str
        What to show a user: the folder or the URL.
    """

    def __init__(self, root: str | Path, storage_options: dict[str, Any] | None = None):
        if isinstance(root, Store):
            root, storage_options = root.root, storage_options or root.storage_options
        if is_url(str(root)) and not isinstance(root, Path):
            from fsspec.core import url_to_fs

            url = str(root).rstrip("/")
            # no listings cache: other processes (the workers, another run) write the store,
            # and s3fs answers cat_file/exists from a cached listing of the parent folder
            self.storage_options = {"use_listings_cache": False, **(storage_options or {})}
            self.fs, base = url_to_fs(url, **self.storage_options)
            self._base = base.rstrip("/")
            self.root = _RemoteRoot(url)
            self.is_local = False
        else:
            root = str(root)[len("file://"):] if str(root).startswith("file://") else root
            self.root = Path(root).expanduser().resolve()
            self.storage_options, self.fs, self._base = {}, None, str(self.root)
            self.is_local = True
        self.location = str(self.root)

    def __repr__(self) -> str:
        return f"Store({self.location!r})"

    # -- generic access by relative path (both kinds of store) ------------------------------
    def _p(self, rel: str) -> str:
        """The fsspec path (no protocol) of ``rel`` on an object store."""
        return f"{self._base}/{rel}".rstrip("/") if rel else self._base

    def url(self, rel: str = "") -> str:
        """The local path or URL of ``rel`` (for messages and for other tools)."""
        if self.is_local:
            return str(self.root / rel) if rel else str(self.root)
        return f"{self.root}/{rel}" if rel else str(self.root)

    def _fresh(self, rel: str = "") -> None:
        # fsspec caches listings per process; another process (a worker) may have written since
        with contextlib.suppress(Exception):
            self.fs.invalidate_cache(self._p(rel))

    def exists(self, rel: str) -> bool:
        if self.is_local:
            return (self.root / rel).exists()
        self._fresh(rel)
        return bool(self.fs.exists(self._p(rel)))

    def read_bytes(self, rel: str) -> bytes:
        """The bytes of one file; FileNotFoundError if it is missing."""
        if self.is_local:
            return (self.root / rel).read_bytes()
        return self.fs.cat_file(self._p(rel))

    def read_json(self, rel: str) -> Any:
        if self.is_local:
            return json.loads((self.root / rel).read_text())
        return json.loads(self.read_bytes(rel))

    def write_bytes(self, rel: str, data: bytes) -> str:
        """Write one file atomically (a rename locally, one PUT on object storage); return
        its path or URL."""
        if self.is_local:
            atomic_write_bytes(self.root / rel, data)
        else:
            self.fs.pipe_file(self._p(rel), data)
        return self.url(rel)

    def list(self, rel: str = "") -> list[str]:
        """Names of the entries directly in folder ``rel`` (sorted; empty if there is none)."""
        if self.is_local:
            d = self.root / rel
            return sorted(p.name for p in d.iterdir()) if d.is_dir() else []
        self._fresh(rel)
        try:
            return sorted(p.rstrip("/").rsplit("/", 1)[-1] for p in self.fs.ls(self._p(rel), detail=False)
                          if p.rstrip("/") != self._p(rel))
        except FileNotFoundError:
            return []

    def remove(self, rel: str) -> None:
        """Delete a file or a folder with everything in it (missing: nothing to do)."""
        if self.is_local:
            p = self.root / rel
            if p.is_dir():
                shutil.rmtree(p)
            else:
                p.unlink(missing_ok=True)
            return
        self._fresh(rel)
        with contextlib.suppress(FileNotFoundError):
            self.fs.rm(self._p(rel), recursive=True)
        self._fresh(rel)

    @property
    def _pafs(self):
        """The object store as a pyarrow filesystem (for pyarrow.dataset / parquet reads)."""
        from pyarrow.fs import FSSpecHandler, PyFileSystem

        return PyFileSystem(FSSpecHandler(self.fs))

    def _zarr_store(self, rel: str, read_only: bool):
        from zarr.storage import FsspecStore

        return FsspecStore.from_url(self.url(rel), storage_options=self.storage_options or None,
                                    read_only=read_only)

    # -- unit cache -------------------------------------------------------------------------
    def _unit(self, stage: str, key: str, suffix: str) -> Path:
        return self.root / "cache" / stage / key[:2] / f"{key}{suffix}"

    @staticmethod
    def _unit_rel(stage: str, key: str, suffix: str) -> str:
        return f"cache/{stage}/{key[:2]}/{key}{suffix}"

    def unit_marker(self, stage: str, key: str) -> dict[str, Any] | None:
        """The marker of a finished unit, or None if the unit has not been completed."""
        if not self.is_local:
            try:
                return json.loads(self.read_bytes(self._unit_rel(stage, key, ".json")))
            except FileNotFoundError:
                return None
        p = self._unit(stage, key, ".json")
        try:
            return json.loads(p.read_text())
        except FileNotFoundError:
            return None

    def write_unit(self, stage: str, key: str, marker: dict[str, Any], table: pa.Table | None = None,
                   arrays: dict[str, np.ndarray] | None = None) -> dict[str, Any]:
        """Store one unit's outputs, then its marker (the commit point of the unit)."""
        marker = dict(marker, stage=stage, key=key, table=table is not None, arrays=arrays is not None)
        if self.is_local:
            def put(suffix, data):
                atomic_write_bytes(self._unit(stage, key, suffix), data)
        else:
            def put(suffix, data):  # one PUT each: atomic per object
                self.fs.pipe_file(self._p(self._unit_rel(stage, key, suffix)), data)
        if table is not None:
            put(".parquet", write_parquet_bytes(table))
            marker["rows"] = table.num_rows
        if arrays is not None:
            put(".npz", _npz_bytes(arrays))
        put(".json", json.dumps(marker, sort_keys=True, indent=1).encode())
        return marker

    def read_unit_table(self, stage: str, key: str) -> pa.Table:
        # ParquetFile.read skips the dataset layer of pq.read_table: ~3x faster on the small
        # per-entry files, which a commit reads by the thousand
        if not self.is_local:
            return pq.ParquetFile(pa.BufferReader(self.read_bytes(self._unit_rel(stage, key, ".parquet")))).read()
        return pq.ParquetFile(self._unit(stage, key, ".parquet")).read()

    def read_unit_arrays(self, stage: str, key: str) -> dict[str, np.ndarray]:
        src = (self._unit(stage, key, ".npz") if self.is_local
               else io.BytesIO(self.read_bytes(self._unit_rel(stage, key, ".npz"))))
        with np.load(src, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}

    # -- datasets -------------------------------------------------------------------------
    @staticmethod
    def _version_rel(name: str, major: int, version: str) -> str:
        return f"{name}/v{major}/{version}"

    def dataset_dir(self, name: str, major: int, version: str) -> Path | str:
        """The folder (local Path) or URL (str) of a dataset version."""
        if not self.is_local:
            return self.url(self._version_rel(name, major, version))
        return self.root / name / f"v{major}" / version

    def _completion(self, rel: str) -> dict[str, Any] | None:
        try:
            return json.loads(self.read_bytes(rel + _COMPLETE))
        except FileNotFoundError:
            return None

    def has_version(self, rel: str) -> bool:
        """Is the dataset version at ``rel`` (an ``info["path"]``) complete? Locally a version
        folder exists only whole (renamed into place); on object storage its completion marker
        must exist (a half-written folder of a killed run does not count)."""
        if self.is_local:
            return (self.root / rel).exists()
        return self._completion(rel) is not None

    def version_exists(self, name: str, major: int, version: str) -> bool:
        return self.has_version(self._version_rel(name, major, version))

    def _write_version(self, name: str, major: int, version: str, fill) -> Path | str:
        """Make a dataset version folder: ``fill(folder)`` writes its files into a local folder.

        Locally the folder is temporary and renamed into place; on object storage it is a local
        temporary folder whose files are uploaded in place, then the completion marker. An
        existing (complete) version is kept as it is (idempotent)."""
        final = self.dataset_dir(name, major, version)
        if not self.is_local:
            rel = self._version_rel(name, major, version)
            if self._completion(rel) is None:
                with tempfile.TemporaryDirectory(prefix="graspforge-") as tmp:
                    fill(Path(tmp))
                    files = sorted(p for p in Path(tmp).rglob("*") if p.is_file())
                    self.fs.pipe({self._p(f"{rel}/{p.relative_to(tmp).as_posix()}"): p.read_bytes()
                                  for p in files})
                    self._mark_complete(rel, sorted(p.name for p in Path(tmp).iterdir()), 0)
            return final
        if not final.exists():
            tmp = final.parent / f"{_TMP_PREFIX}{uuid.uuid4().hex}"
            tmp.mkdir(parents=True)
            try:
                fill(tmp)
                os.replace(tmp, final)
            except BaseException:
                shutil.rmtree(tmp, ignore_errors=True)
                raise
        return final

    def _mark_complete(self, rel: str, files: list[str], rows: int) -> dict[str, Any]:
        done = {"files": files, "rows": rows,
                "written": _dt.datetime.now(_dt.timezone.utc).isoformat()}
        self.fs.pipe_file(self._p(rel + _COMPLETE), json.dumps(done, sort_keys=True).encode())
        return done

    def commit_artifact(self, name: str, major: int, version: str, fill) -> dict[str, Any]:
        """Write a version of a file artifact (a model folder): ``fill(folder)`` writes its
        files. Returns ``path`` (relative to the root) and ``files`` (the folder's names)."""
        final = self._write_version(name, major, version, fill)
        rel = self._version_rel(name, major, version)
        if self.is_local:
            return {"path": str(final.relative_to(self.root)), "files": sorted(p.name for p in final.iterdir())}
        return {"path": rel, "files": self._completion(rel)["files"]}

    def _info(self, final: Path, version: str, fmt: str, files: list[str], rows: int) -> dict[str, Any]:
        return {"path": str(final.relative_to(self.root)), "version": version, "format": fmt,
                "files": files, "rows": rows}

    def commit_table(self, name: str, major: int, version: str, tables: Iterable[pa.Table],
                     schema: pa.Schema) -> dict[str, Any]:
        """Write a dataset version of Parquet parts of at most 1 M rows."""
        def parts():
            table = pa.concat_tables([t.select(schema.names).cast(schema) for t in tables]
                                     or [schema.empty_table()])
            for i in range(max(1, -(-table.num_rows // _ROWS_PER_PART))):
                part = table.slice(i * _ROWS_PER_PART, _ROWS_PER_PART)
                yield f"part-{i:05d}.parquet", write_parquet_bytes(part), part.num_rows

        if not self.is_local:  # parts PUT in place, then the completion marker
            rel = self._version_rel(name, major, version)
            done = self._completion(rel)
            if done is None:
                made = list(parts())
                self.fs.pipe({self._p(f"{rel}/{n}"): b for n, b, _ in made})
                done = self._mark_complete(rel, [n for n, _, _ in made], sum(r for _, _, r in made))
            return {"path": rel, "version": version, "format": "parquet", "files": done["files"],
                    "rows": done["rows"]}

        def fill(tmp: Path) -> None:
            for fname, data, _ in parts():
                (tmp / fname).write_bytes(data)

        final = self._write_version(name, major, version, fill)
        files = sorted(p.name for p in final.glob("*.parquet"))
        rows = sum(pq.ParquetFile(final / f).metadata.num_rows for f in files)
        return self._info(final, version, "parquet", files, rows)

    def _commit_zarr(self, name: str, major: int, version: str, index: pa.Table, write) -> dict[str, Any]:
        """An array dataset version on object storage: index.parquet, the zarr group through
        ``zarr.storage.FsspecStore`` (``write(group)``), then the completion marker."""
        import zarr

        rel = self._version_rel(name, major, version)
        done = self._completion(rel)
        if done is None:
            self.fs.pipe_file(self._p(f"{rel}/index.parquet"), write_parquet_bytes(index))
            group = zarr.open_group(store=self._zarr_store(f"{rel}/{name}.zarr", read_only=False),
                                    mode="w", zarr_format=3)
            write(group)
            done = self._mark_complete(rel, ["index.parquet", f"{name}.zarr"], index.num_rows)
        return {"path": rel, "version": version, "format": "zarr", "files": done["files"],
                "rows": done["rows"]}

    def commit_arrays(self, name: str, major: int, version: str, index: pa.Table,
                      arrays: dict[str, np.ndarray], chunk_rows: int = 4096) -> dict[str, Any]:
        """Write a Zarr v3 dataset of row-aligned arrays with its row-index table."""
        import zarr

        if not self.is_local:
            return self._commit_zarr(name, major, version, index,
                                     lambda g: _fill_arrays(g, arrays, chunk_rows))

        def fill(tmp: Path) -> None:
            (tmp / "index.parquet").write_bytes(write_parquet_bytes(index))
            group = zarr.open_group(str(tmp / f"{name}.zarr"), mode="w", zarr_format=3)
            _fill_arrays(group, arrays, chunk_rows)

        final = self._write_version(name, major, version, fill)
        return self._info(final, version, "zarr", ["index.parquet", f"{name}.zarr"],
                          pq.ParquetFile(final / "index.parquet").metadata.num_rows)

    def commit_groups(self, name: str, major: int, version: str, index: pa.Table,
                      groups: Iterable[tuple[str, dict[str, np.ndarray]]]) -> dict[str, Any]:
        """Write a Zarr v3 dataset with one group of whole-chunk arrays per entry (frames of
        varying sizes) and its index table."""
        import zarr

        if not self.is_local:
            return self._commit_zarr(name, major, version, index, lambda g: _fill_groups(g, groups))

        def fill(tmp: Path) -> None:
            (tmp / "index.parquet").write_bytes(write_parquet_bytes(index))
            root = zarr.open_group(str(tmp / f"{name}.zarr"), mode="w", zarr_format=3)
            _fill_groups(root, groups)

        final = self._write_version(name, major, version, fill)
        return self._info(final, version, "zarr", ["index.parquet", f"{name}.zarr"],
                          pq.ParquetFile(final / "index.parquet").metadata.num_rows)

    def parquet_dataset(self, info: dict[str, Any]):
        """A ``pyarrow.dataset.Dataset`` of a committed table (of the row index of an array
        dataset), on the store's filesystem; nothing is read until it is scanned."""
        import pyarrow.dataset as pads

        files = ["index.parquet"] if info["format"] == "zarr" else info["files"]
        if self.is_local:
            return pads.dataset([str(self.root / info["path"] / f) for f in files], format="parquet")
        return pads.dataset([self._p(f"{info['path']}/{f}") for f in files], format="parquet",
                            filesystem=self._pafs)

    def read_dataset(self, name: str, info: dict[str, Any], filters: Any = None,
                     columns: list[str] | None = None):
        """A committed dataset: a pyarrow Table, or for array datasets a dict with the index
        table and the opened zarr group."""
        if not self.is_local:
            return self._read_remote(name, info, filters, columns)
        path = self.root / info["path"]
        if info["format"] == "parquet":
            return pq.read_table(path, filters=filters, columns=columns)
        if info["format"] == "forest":  # a model artifact: npz + JSON, checksums verified
            from graspforge.stages.forest import load_forest

            return load_forest(path)
        import zarr

        return {"index": pq.read_table(path / "index.parquet", filters=filters),
                "arrays": zarr.open_group(str(path / f"{name}.zarr"), mode="r")}

    def _read_remote(self, name: str, info: dict[str, Any], filters: Any, columns: list[str] | None):
        rel = info["path"]
        if info["format"] == "parquet":  # exactly the committed parts, via pyarrow.dataset
            return pq.read_table([self._p(f"{rel}/{f}") for f in info["files"]], filesystem=self._pafs,
                                 filters=filters, columns=columns)
        if info["format"] == "forest":  # a few small files: fetch them, verify, load in memory
            from graspforge.stages.forest import load_forest

            with tempfile.TemporaryDirectory(prefix="graspforge-") as tmp:
                for f in info["files"]:
                    Path(tmp, f).write_bytes(self.read_bytes(f"{rel}/{f}"))
                return load_forest(tmp)
        import zarr

        return {"index": pq.read_table(self._p(f"{rel}/index.parquet"), filesystem=self._pafs,
                                       filters=filters),
                "arrays": zarr.open_group(store=self._zarr_store(f"{rel}/{name}.zarr", read_only=True),
                                          mode="r")}

    # -- runs and the commit point ---------------------------------------------------------
    def current(self) -> dict[str, Any]:
        try:
            return self.read_json("current.json")
        except FileNotFoundError:
            return {}

    def write_current(self, current: dict[str, Any]) -> None:
        """Commit: one atomic replace (one PUT on object storage) makes every named dataset
        version visible together."""
        data = json.dumps(current, sort_keys=True, indent=1).encode()
        if not self.is_local:
            self.fs.pipe_file(self._p("current.json"), data)
            return
        path = self.root / "current.json"
        tmp = path.parent / f"{_TMP_PREFIX}{uuid.uuid4().hex}-current.json"
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)

    def write_manifest(self, run_id: str, manifest: dict[str, Any]) -> Path | str:
        data = json.dumps(manifest, sort_keys=True, indent=1, default=str).encode()
        if not self.is_local:
            return self.write_bytes(f"runs/{run_id}/manifest.json", data)
        path = self.root / "runs" / run_id / "manifest.json"
        atomic_write_bytes(path, data)
        return path

    def runs(self) -> list[str]:
        if not self.is_local:
            self._fresh("runs")
            return sorted(p.rstrip("/").split("/")[-2] for p in self.fs.glob(self._p("runs/*/manifest.json")))
        return sorted(p.name for p in (self.root / "runs").glob("*") if (p / "manifest.json").exists())

    def gc(self, keep: int) -> dict[str, Any]:
        """Delete dataset versions that neither ``current.json`` nor the last ``keep`` runs name.

        Run manifests stay (the run history); the unit cache stays (it is what makes reruns and
        resumes cheap). Returns what was removed and the bytes freed. Call it under the store
        lock (``graspforge gc`` does). On object storage half-written versions (no completion
        marker) are removed too; the marker goes first, so an interrupted gc leaves nothing
        that looks complete.
        """
        if keep < 1:
            raise ValueError("keep must be at least 1 (the committed run is always kept)")
        named = {info["path"] for info in self.current().get("datasets", {}).values()}
        for run in self.runs()[-keep:]:
            m = self.read_json(f"runs/{run}/manifest.json")
            named |= {info["path"] for info in m.get("outputs", {}).values()}
        if not self.is_local:
            return self._gc_remote(named, keep)
        removed, freed = [], 0
        for vdir in sorted(self.root.glob("*/v[0-9]*/*")):
            rel = str(vdir.relative_to(self.root))
            if not vdir.is_dir() or vdir.name.startswith(_TMP_PREFIX) or rel in named:
                continue
            if vdir.parts[-3] in ("cache", "runs"):
                continue
            freed += sum(f.stat().st_size for f in vdir.rglob("*") if f.is_file())
            shutil.rmtree(vdir)
            removed.append(rel)
        return {"removed": removed, "bytes_freed": freed, "kept_runs": self.runs()[-keep:]}

    def _gc_remote(self, named: set[str], keep: int) -> dict[str, Any]:
        import re

        removed, freed = [], 0
        for ds in self.list(""):
            if ds in ("cache", "runs") or "." in ds:
                continue
            for major in self.list(ds):
                if not re.fullmatch(r"v[0-9]+", major):
                    continue
                entries = self.list(f"{ds}/{major}")
                versions = {e[: -len(_COMPLETE)] if e.endswith(_COMPLETE) else e for e in entries}
                for v in sorted(versions):
                    rel = f"{ds}/{major}/{v}"
                    if rel in named:
                        continue
                    if v in entries:
                        with contextlib.suppress(FileNotFoundError):
                            freed += int(self.fs.du(self._p(rel)))
                    self.remove(rel + _COMPLETE)  # first: the version stops counting as complete
                    self.remove(rel)
                    removed.append(rel)
        return {"removed": removed, "bytes_freed": freed, "kept_runs": self.runs()[-keep:]}

    def check_writable(self) -> None:
        """Fail early, with the reason, if the store cannot be written."""
        if not self.is_local:
            rel = f"{_TMP_PREFIX}probe-{uuid.uuid4().hex}"
            try:
                self.fs.pipe_file(self._p(rel), b"ok")
                self.fs.rm(self._p(rel))
            except Exception as exc:  # botocore, aiohttp, permission errors: all say why
                raise StoreError(f"cannot write to the store {self.root}: {type(exc).__name__}: {exc}. "
                                 "Check the URL (bucket and prefix), the credentials and the endpoint "
                                 "in the environment (e.g. AWS_ACCESS_KEY_ID, AWS_SECRET_ACCESS_KEY, "
                                 "AWS_ENDPOINT_URL_S3 or FSSPEC_S3_ENDPOINT_URL).") from None
            return
        try:
            self.root.mkdir(parents=True, exist_ok=True)
            probe = self.root / f"{_TMP_PREFIX}probe-{uuid.uuid4().hex}"
            probe.write_bytes(b"ok")
            probe.unlink()
        except OSError as exc:
            raise StoreError(f"cannot write to the store {self.root}: {exc.strerror}. "
                             "Check the path, its permissions and free disk space.") from None

    def clean_temporaries(self) -> int:
        """Remove temporaries left by a killed run (they are never visible to readers).

        On object storage nothing is written under a temporary name (a half-written dataset
        version is rewritten by the rerun, or removed by ``gc``): 0."""
        if not self.is_local:
            return 0
        n = 0
        for p in self.root.rglob(f"{_TMP_PREFIX}*"):
            if p.is_dir():
                shutil.rmtree(p, ignore_errors=True)
            else:
                p.unlink(missing_ok=True)
            n += 1
        return n

    # -- the run lock on object storage ---------------------------------------------------
    @property
    def exclusive_create(self) -> bool:
        """Does this object store create ``lock.json`` only-if-absent atomically (server side)?"""
        protocols = self.fs.protocol if isinstance(self.fs.protocol, (tuple, list)) else (self.fs.protocol,)
        return bool(set(protocols) & _EXCLUSIVE_CREATE)

    def lock_holder(self) -> dict[str, Any] | None:
        """What ``lock.json`` says about the run holding an object store (None: unlocked)."""
        try:
            return self.read_json(LOCK_OBJECT)
        except FileNotFoundError:
            return None

    def break_lock(self) -> dict[str, Any] | None:
        """Remove a stale ``lock.json`` (its run died); return what it said."""
        holder = self.lock_holder()
        self.remove(LOCK_OBJECT)
        return holder

    @contextlib.contextmanager
    def object_lock(self, error: type[Exception] = StoreError) -> Iterator[dict[str, Any]]:
        """Hold the run lock of an object store: ``lock.json`` (run token, host, pid, time,
        command) created only if absent, removed at the end.

        Where the backend does a conditional PUT (s3fs: ``If-None-Match: *``; AWS S3, MinIO and
        other servers that honour it) two runs cannot both create it. Elsewhere fsspec checks
        then writes, which leaves a race between runs started at the same moment. The lock
        does not expire: a run that is killed hard (SIGKILL, a lost node) leaves it, and the
        next run fails naming the holder until someone removes it
        (``python -m graspforge.pipeline.store break-lock URL``). Schedulers must serialise
        runs themselves too (flock on the host, SLURM ``--dependency=singleton``, a
        Kubernetes CronJob with ``concurrencyPolicy: Forbid``).
        """
        if self.is_local:
            raise StoreError("object_lock is for object stores; local stores use an flock")
        me = {"token": uuid.uuid4().hex, "host": socket.gethostname(), "pid": os.getpid(),
              "since": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
              "argv": sys.argv, "exclusive_create": self.exclusive_create}
        try:
            self.fs.pipe_file(self._p(LOCK_OBJECT), json.dumps(me, indent=1).encode(), mode="create")
        except FileExistsError:
            h = self.lock_holder() or {}
            raise error(
                f"another graspforge run holds the store {self.root}: {self.url(LOCK_OBJECT)} names "
                f"host {h.get('host', '?')} pid {h.get('pid', '?')} since {h.get('since', '?')} "
                f"({' '.join(map(str, h.get('argv') or [])) or 'unknown command'}). Wait for it to "
                f"finish; if that run is dead (killed, node lost), remove the stale lock with "
                f"`python -m graspforge.pipeline.store break-lock {self.root}` and rerun "
                "(the rerun resumes from the unit cache)") from None
        try:
            yield me
        finally:
            with contextlib.suppress(Exception):  # remove it only if it is still ours
                if (self.lock_holder() or {}).get("token") == me["token"]:
                    self.remove(LOCK_OBJECT)


def _main(argv: list[str] | None = None) -> int:
    """``python -m graspforge.pipeline.store break-lock|lock-holder STORE``"""
    import argparse

    p = argparse.ArgumentParser(prog="python -m graspforge.pipeline.store")
    p.add_argument("command", choices=["break-lock", "lock-holder"])
    p.add_argument("store", help="the store URL (s3://bucket/prefix)")
    a = p.parse_args(argv)
    store = Store(a.store)
    if store.is_local:
        print("a local store is locked with flock: the lock goes with the process; nothing to do")
        return 0
    holder = store.break_lock() if a.command == "break-lock" else store.lock_holder()
    print(json.dumps(holder, indent=1) if holder else f"{store.url(LOCK_OBJECT)}: no lock")
    return 0


if __name__ == "__main__":
    raise SystemExit(_main())
