"""The store: content-addressed unit cache, versioned datasets, run manifests, ``current.json``.

Layout (paths relative to the store root)::

    cache/<stage>/<kk>/<key>.json        unit marker, written last: the unit is done iff it exists
    cache/<stage>/<kk>/<key>.parquet     the unit's table (one entry's rows)
    cache/<stage>/<kk>/<key>.npz         the unit's arrays (a mesh, patches); never pickled
    <dataset>/v<major>/<version>/        a committed dataset version (Parquet parts, or
                                         index.parquet + <dataset>.zarr for array datasets)
    runs/<run_id>/manifest.json          what a run did, with what, and how long it took
    current.json                         the committed version of every dataset

Every file is written under a temporary name in its final folder and moved into place with
``os.replace``, so a reader (or a killed run) never sees half a file. Dataset versions are
named by the hash of the unit keys they are made from, so rebuilding the same content is a
no-op, and a version becomes visible only when ``current.json`` names it, which the runner does
after every task has returned.
"""
from __future__ import annotations

import io
import json
import os
import shutil
import uuid
from pathlib import Path
from typing import Any, Iterable

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

__all__ = ["Store", "atomic_write_bytes", "write_parquet_bytes", "StoreError"]

_TMP_PREFIX = ".tmp-"
_ROW_GROUP = 128 * 1024
_ROWS_PER_PART = 1 << 20


class StoreError(RuntimeError):
    """The store cannot be read or written (permissions, full disk, foreign content)."""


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


class Store:
    """A graspforge store rooted at a local folder.

    Parameters
    ----------
    root : str or Path
        The store folder (created on first write).
    """

    def __init__(self, root: str | Path):
        self.root = Path(root).expanduser().resolve()

    # -- unit cache -------------------------------------------------------------------------
    def _unit(self, stage: str, key: str, suffix: str) -> Path:
        return self.root / "cache" / stage / key[:2] / f"{key}{suffix}"

    def unit_marker(self, stage: str, key: str) -> dict[str, Any] | None:
        """The marker of a finished unit, or None if the unit has not been completed."""
        p = self._unit(stage, key, ".json")
        try:
            return json.loads(p.read_text())
        except FileNotFoundError:
            return None

    def write_unit(self, stage: str, key: str, marker: dict[str, Any], table: pa.Table | None = None,
                   arrays: dict[str, np.ndarray] | None = None) -> dict[str, Any]:
        """Store one unit's outputs, then its marker (the commit point of the unit)."""
        marker = dict(marker, stage=stage, key=key, table=table is not None, arrays=arrays is not None)
        if table is not None:
            atomic_write_bytes(self._unit(stage, key, ".parquet"), write_parquet_bytes(table))
            marker["rows"] = table.num_rows
        if arrays is not None:
            atomic_write_bytes(self._unit(stage, key, ".npz"), _npz_bytes(arrays))
        atomic_write_bytes(self._unit(stage, key, ".json"),
                           json.dumps(marker, sort_keys=True, indent=1).encode())
        return marker

    def read_unit_table(self, stage: str, key: str) -> pa.Table:
        # ParquetFile.read skips the dataset layer of pq.read_table: ~3x faster on the small
        # per-entry files, which a commit reads by the thousand
        return pq.ParquetFile(self._unit(stage, key, ".parquet")).read()

    def read_unit_arrays(self, stage: str, key: str) -> dict[str, np.ndarray]:
        with np.load(self._unit(stage, key, ".npz"), allow_pickle=False) as z:
            return {k: z[k] for k in z.files}

    # -- datasets -------------------------------------------------------------------------
    def dataset_dir(self, name: str, major: int, version: str) -> Path:
        return self.root / name / f"v{major}" / version

    def _write_version(self, name: str, major: int, version: str, fill) -> Path:
        """Make a dataset version folder atomically: ``fill(tmp)`` writes into a temporary
        folder that is renamed into place; an existing version is kept as it is (idempotent)."""
        final = self.dataset_dir(name, major, version)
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

    def _info(self, final: Path, version: str, fmt: str, files: list[str], rows: int) -> dict[str, Any]:
        return {"path": str(final.relative_to(self.root)), "version": version, "format": fmt,
                "files": files, "rows": rows}

    def commit_table(self, name: str, major: int, version: str, tables: Iterable[pa.Table],
                     schema: pa.Schema) -> dict[str, Any]:
        """Write a dataset version of Parquet parts of at most 1 M rows."""
        def fill(tmp: Path) -> None:
            table = pa.concat_tables([t.select(schema.names).cast(schema) for t in tables]
                                     or [schema.empty_table()])
            for i in range(max(1, -(-table.num_rows // _ROWS_PER_PART))):
                part = table.slice(i * _ROWS_PER_PART, _ROWS_PER_PART)
                (tmp / f"part-{i:05d}.parquet").write_bytes(write_parquet_bytes(part))

        final = self._write_version(name, major, version, fill)
        files = sorted(p.name for p in final.glob("*.parquet"))
        rows = sum(pq.ParquetFile(final / f).metadata.num_rows for f in files)
        return self._info(final, version, "parquet", files, rows)

    def commit_arrays(self, name: str, major: int, version: str, index: pa.Table,
                      arrays: dict[str, np.ndarray], chunk_rows: int = 4096) -> dict[str, Any]:
        """Write a Zarr v3 dataset of row-aligned arrays with its row-index table."""
        import zarr

        def fill(tmp: Path) -> None:
            (tmp / "index.parquet").write_bytes(write_parquet_bytes(index))
            group = zarr.open_group(str(tmp / f"{name}.zarr"), mode="w", zarr_format=3)
            for aname, arr in sorted(arrays.items()):
                chunks = (max(1, min(chunk_rows, arr.shape[0])),) + arr.shape[1:]
                z = group.create_array(aname, shape=arr.shape, chunks=chunks, dtype=arr.dtype)
                if arr.shape[0]:
                    z[...] = arr

        final = self._write_version(name, major, version, fill)
        return self._info(final, version, "zarr", ["index.parquet", f"{name}.zarr"],
                          pq.ParquetFile(final / "index.parquet").metadata.num_rows)

    def commit_groups(self, name: str, major: int, version: str, index: pa.Table,
                      groups: Iterable[tuple[str, dict[str, np.ndarray]]]) -> dict[str, Any]:
        """Write a Zarr v3 dataset with one group of whole-chunk arrays per entry (frames of
        varying sizes) and its index table."""
        import zarr

        def fill(tmp: Path) -> None:
            (tmp / "index.parquet").write_bytes(write_parquet_bytes(index))
            root = zarr.open_group(str(tmp / f"{name}.zarr"), mode="w", zarr_format=3)
            for entry_id, arrays in groups:
                g = root.create_group(entry_id)
                for aname, arr in sorted(arrays.items()):
                    z = g.create_array(aname, shape=arr.shape, chunks=arr.shape, dtype=arr.dtype)
                    z[...] = arr

        final = self._write_version(name, major, version, fill)
        return self._info(final, version, "zarr", ["index.parquet", f"{name}.zarr"],
                          pq.ParquetFile(final / "index.parquet").metadata.num_rows)

    def read_dataset(self, name: str, info: dict[str, Any], filters: Any = None,
                     columns: list[str] | None = None):
        """A committed dataset: a pyarrow Table, or for array datasets a dict with the index
        table and the opened zarr group."""
        path = self.root / info["path"]
        if info["format"] == "parquet":
            return pq.read_table(path, filters=filters, columns=columns)
        if info["format"] == "forest":  # a model artifact: npz + JSON, checksums verified
            from graspforge.stages.forest import load_forest

            return load_forest(path)
        import zarr

        return {"index": pq.read_table(path / "index.parquet", filters=filters),
                "arrays": zarr.open_group(str(path / f"{name}.zarr"), mode="r")}

    # -- runs and the commit point ---------------------------------------------------------
    def current(self) -> dict[str, Any]:
        try:
            return json.loads((self.root / "current.json").read_text())
        except FileNotFoundError:
            return {}

    def write_current(self, current: dict[str, Any]) -> None:
        """Commit: one atomic replace makes every named dataset version visible together."""
        data = json.dumps(current, sort_keys=True, indent=1).encode()
        path = self.root / "current.json"
        tmp = path.parent / f"{_TMP_PREFIX}{uuid.uuid4().hex}-current.json"
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)

    def write_manifest(self, run_id: str, manifest: dict[str, Any]) -> Path:
        path = self.root / "runs" / run_id / "manifest.json"
        atomic_write_bytes(path, json.dumps(manifest, sort_keys=True, indent=1, default=str).encode())
        return path

    def runs(self) -> list[str]:
        return sorted(p.name for p in (self.root / "runs").glob("*") if (p / "manifest.json").exists())

    def gc(self, keep: int) -> dict[str, Any]:
        """Delete dataset versions that neither ``current.json`` nor the last ``keep`` runs name.

        Run manifests stay (the run history); the unit cache stays (it is what makes reruns and
        resumes cheap). Returns what was removed and the bytes freed. Call it under the store
        lock (``graspforge gc`` does).
        """
        if keep < 1:
            raise ValueError("keep must be at least 1 (the committed run is always kept)")
        named = {info["path"] for info in self.current().get("datasets", {}).values()}
        for run in self.runs()[-keep:]:
            m = json.loads((self.root / "runs" / run / "manifest.json").read_text())
            named |= {info["path"] for info in m.get("outputs", {}).values()}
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

    def check_writable(self) -> None:
        """Fail early, with the reason, if the store cannot be written."""
        try:
            self.root.mkdir(parents=True, exist_ok=True)
            probe = self.root / f"{_TMP_PREFIX}probe-{uuid.uuid4().hex}"
            probe.write_bytes(b"ok")
            probe.unlink()
        except OSError as exc:
            raise StoreError(f"cannot write to the store {self.root}: {exc.strerror}. "
                             "Check the path, its permissions and free disk space.") from None

    def clean_temporaries(self) -> int:
        """Remove temporaries left by a killed run (they are never visible to readers)."""
        n = 0
        for p in self.root.rglob(f"{_TMP_PREFIX}*"):
            if p.is_dir():
                shutil.rmtree(p, ignore_errors=True)
            else:
                p.unlink(missing_ok=True)
            n += 1
        return n
