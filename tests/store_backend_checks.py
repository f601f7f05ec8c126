"""Checks every storage backend of the store must pass, in the style of zarr-python's
``zarr.testing.store.StoreTests``.

A subclass (``class TestMyBackend(BackendChecks)``) provides two fixtures:

- ``store``: a fresh, empty :class:`~graspforge.pipeline.store.Store` on the backend;
- ``unwritable_store``: a Store on the same kind of backend that cannot be written.

The first group checks the backend's byte-level operations, the second the Store written on
top of them (units, dataset versions, ``current.json``, manifests, gc, the run lock): the same
files, byte for byte, and the same visibility rules on every backend.
"""
from __future__ import annotations

import datetime
import io
import json
import os

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from graspforge.pipeline import store as store_mod
from graspforge.pipeline.backends import LOCK_OBJECT, Staging, StorageBackend
from graspforge.pipeline.store import Store, StoreError, write_parquet_bytes

SCHEMA = pa.schema([("object_id", pa.string()), ("pfc", pa.float64())])
KEY = "ab" * 32


class _Killed(BaseException):
    """A run killed at a chosen point (not an Exception: nothing may swallow it)."""


class _Fail(Exception):
    pass


def _table(n: int = 3, offset: int = 0) -> pa.Table:
    return pa.table({"object_id": [f"o{i}" for i in range(offset, offset + n)],
                     "pfc": [i / 10 for i in range(offset, offset + n)]}, schema=SCHEMA)


def _npz(arrays: dict[str, np.ndarray]) -> bytes:
    buf = io.BytesIO()
    np.savez(buf, **{k: np.ascontiguousarray(v) for k, v in sorted(arrays.items())})
    return buf.getvalue()


def _files(store: Store, rel: str) -> dict[str, bytes]:
    """The files below ``rel``, by key relative to it."""
    return {k[len(rel) + 1:]: store.read_bytes(k) for k in store.backend.list_prefix(rel)}


def _temporaries(store: Store) -> list[str]:
    return [k for k in store.backend.list_prefix("") if any(p.startswith(".tmp-") for p in k.split("/"))]


def _record_writes(monkeypatch, backend: StorageBackend) -> list[str]:
    """Keys the backend writes from now on, in order (a folder commit as ``commit:<key>``)."""
    log: list[str] = []
    set_, set_many, commit = backend.set, backend.set_many, backend.commit_folder

    def rec_set(key, data, **kw):
        log.append(key)
        return set_(key, data, **kw)

    def rec_set_many(items):
        log.extend(items)
        return set_many(items)

    def rec_commit(staging, record):
        log.append(f"commit:{staging.key}")
        return commit(staging, record)

    monkeypatch.setattr(backend, "set", rec_set)
    monkeypatch.setattr(backend, "set_many", rec_set_many)
    monkeypatch.setattr(backend, "commit_folder", rec_commit)
    return log


def _zarr_reference(tmp_path, fill) -> dict[str, bytes]:
    """The files zarr writes for ``fill(group)`` into a plain local folder (a path string)."""
    import zarr

    ref = tmp_path / "reference.zarr"
    fill(zarr.open_group(str(ref), mode="w", zarr_format=3))
    return {p.relative_to(ref).as_posix(): p.read_bytes() for p in sorted(ref.rglob("*")) if p.is_file()}


class BackendChecks:
    """Subclasses set the ``store`` and ``unwritable_store`` fixtures."""

    @pytest.fixture
    def store(self) -> Store:
        raise NotImplementedError("a subclass returns a fresh, empty Store on its backend")

    @pytest.fixture
    def unwritable_store(self) -> Store:
        raise NotImplementedError("a subclass returns a Store on a backend that cannot be written")

    @pytest.fixture
    def backend(self, store) -> StorageBackend:
        return store.backend

    # == the backend: bytes by key ============================================================
    def test_backend_is_a_storage_backend(self, store, backend):
        assert isinstance(backend, StorageBackend)
        assert store.root == backend.root and store.location == backend.location == str(store.root)

    def test_get_of_a_missing_key_raises_file_not_found(self, backend):
        with pytest.raises(FileNotFoundError):
            backend.get("nope/missing.bin")

    def test_set_then_get_round_trips_bytes_in_nested_folders(self, backend):
        data = bytes(range(256)) * 4
        backend.set("a/b/c/data.bin", data)
        assert backend.get("a/b/c/data.bin") == data

    def test_set_replaces_a_file_whole(self, store, backend):
        backend.set("k.bin", b"old" * 1000)
        backend.set("k.bin", b"new")
        assert backend.get("k.bin") == b"new"
        assert _temporaries(store) == []

    def test_a_failed_set_keeps_the_old_file_and_leaves_no_temporary(self, store, backend):
        backend.set("k.bin", b"old")
        with pytest.raises(Exception):
            backend.set("k.bin", 12345)  # not bytes: the write fails
        assert backend.get("k.bin") == b"old"
        assert _temporaries(store) == []

    def test_durable_set_writes_the_same_bytes(self, backend):
        backend.set("c.json", b"{}", durable=True)
        assert backend.get("c.json") == b"{}"

    def test_set_many_writes_every_file(self, backend):
        items = {f"m/{i}.bin": bytes([i]) * (i + 1) for i in range(5)}
        backend.set_many(items)
        assert {k: backend.get(k) for k in items} == items

    def test_open_is_a_seekable_reader(self, backend):
        backend.set("o.bin", b"0123456789")
        with backend.open("o.bin") as f:
            f.seek(4)
            assert f.read(3) == b"456" and f.tell() == 7

    def test_exists_for_files_and_folders(self, backend):
        backend.set("e/f.bin", b"x")
        assert backend.exists("e/f.bin") and backend.exists("e")
        assert not backend.exists("e/g.bin") and not backend.exists("f")

    def test_is_file_only_for_files(self, backend):
        backend.set("e/f.bin", b"x")
        assert backend.is_file("e/f.bin")
        assert not backend.is_file("e") and not backend.is_file("e/missing")

    def test_list_dir_names_direct_children_sorted(self, backend):
        for k in ("d/b/c", "d/a", "d2/x"):
            backend.set(k, b"1")
        assert backend.list_dir("d") == ["a", "b"]
        assert {"d", "d2"} <= set(backend.list_dir(""))
        assert backend.list_dir("missing") == [] and backend.list_dir("d/a") == []

    def test_list_prefix_is_recursive_and_stops_at_the_folder(self, backend):
        for k in ("d/b/c", "d/a", "d2/x"):
            backend.set(k, b"1")
        assert backend.list_prefix("d") == ["d/a", "d/b/c"]  # not d2/x
        assert {"d/a", "d/b/c", "d2/x"} <= set(backend.list_prefix(""))
        assert backend.list_prefix("missing") == []

    def test_delete_a_file_a_folder_and_nothing(self, backend):
        for k in ("d/a", "d/b/c", "d2/x"):
            backend.set(k, b"1")
        backend.delete("d/a")
        assert not backend.exists("d/a") and backend.exists("d/b/c")
        backend.delete("d")
        assert not backend.exists("d") and backend.list_prefix("d") == []
        assert backend.get("d2/x") == b"1"
        backend.delete("never/there")  # missing: nothing to do

    def test_size_counts_the_bytes_below_a_key(self, backend):
        backend.set("s/a", b"123")
        backend.set("s/b/c", b"12345")
        assert backend.size("s") == 8
        assert backend.size("missing") == 0

    def test_set_if_not_exists_refuses_a_second_create(self, backend):
        backend.set_if_not_exists("x/lock", b"first")
        with pytest.raises(FileExistsError):
            backend.set_if_not_exists("x/lock", b"second")
        assert backend.get("x/lock") == b"first"
        backend.delete("x/lock")
        backend.set_if_not_exists("x/lock", b"third")
        assert backend.get("x/lock") == b"third"

    def test_copy_gives_the_same_bytes_and_leaves_the_source(self, store, backend):
        backend.set("c/src", b"part bytes")
        backend.copy("c/src", "d/e/dst")
        assert backend.get("d/e/dst") == b"part bytes" and backend.get("c/src") == b"part bytes"
        backend.delete("d/e/dst")  # deleting the copy (gc of a version) keeps the source
        assert backend.get("c/src") == b"part bytes" and not backend.exists("d/e/dst")
        with pytest.raises(FileNotFoundError):
            backend.copy("c/missing", "d/x")
        assert _temporaries(store) == []

    def test_set_if_not_exists_leaves_no_temporary(self, store, backend):
        backend.set_if_not_exists("x/lock", b"1")
        with pytest.raises(FileExistsError):
            backend.set_if_not_exists("x/lock", b"2")
        assert _temporaries(store) == []

    def test_url_and_native_location_name_the_key(self, store, backend):
        assert store.url() == store.location
        assert store.url("a/b.json") == f"{store.location}/a/b.json"
        assert str(backend.locate("a/b.json")) == store.url("a/b.json")

    def test_owns_paths_inside_the_store_only(self, store, backend):
        backend.set("cache/x.json", b"{}")
        assert store.owns_path(store.url("cache/x.json"))
        assert store.owns_path(backend.fs_path("cache/x.json"))
        assert not store.owns_path(store.url())            # the root itself is no file of it
        assert not store.owns_path(store.location + "2/cache/x.json")  # a sibling with a longer name
        assert not store.owns_path("/elsewhere/x.json")

    def test_arrow_filesystem_reads_what_set_wrote(self, backend):
        backend.set("t/part.parquet", write_parquet_bytes(_table()))
        t = pq.read_table(backend.fs_path("t/part.parquet"), filesystem=backend.arrow_filesystem)
        assert t.equals(_table())

    def test_zarr_store_round_trip(self, backend):
        import zarr

        a = np.arange(12, dtype=np.int32).reshape(4, 3)
        g = zarr.open_group(store=backend.zarr_store("z.zarr", read_only=False), mode="w", zarr_format=3)
        g.create_array("a", shape=a.shape, chunks=(2, 3), dtype=a.dtype)[...] = a
        back = zarr.open_group(store=backend.zarr_store("z.zarr", read_only=True), mode="r")
        np.testing.assert_array_equal(back["a"][...], a)
        assert "z.zarr/zarr.json" in backend.list_prefix("z.zarr")

    def test_writing_dir_then_reading_dir(self, backend):
        with backend.writing_dir("art") as d:
            (d / "a.txt").write_bytes(b"A")
            (d / "sub").mkdir()
            (d / "sub" / "b.txt").write_bytes(b"B")
        assert backend.get("art/a.txt") == b"A" and backend.get("art/sub/b.txt") == b"B"
        with backend.reading_dir("art", ["a.txt"]) as d:
            assert (d / "a.txt").read_bytes() == b"A"

    # == the backend: folders that appear whole ==============================================
    def test_a_staged_folder_is_invisible_until_committed(self, backend):
        s = backend.stage_folder("ds/v1/x")
        assert isinstance(s, Staging) and s.key == "ds/v1/x"
        backend.set(f"{s.prefix}/a", b"1")
        assert not backend.has_folder("ds/v1/x") and backend.folder_record("ds/v1/x") is None
        backend.commit_folder(s, {"files": ["a"], "rows": 0})
        assert backend.has_folder("ds/v1/x") and backend.folder_record("ds/v1/x")["files"] == ["a"]
        assert backend.get("ds/v1/x/a") == b"1"

    def test_an_aborted_folder_stays_incomplete_and_can_be_written_again(self, store, backend):
        s = backend.stage_folder("ds/v1/x")
        backend.set(f"{s.prefix}/a", b"half")
        backend.abort_folder(s)
        assert not backend.has_folder("ds/v1/x") and _temporaries(store) == []
        s = backend.stage_folder("ds/v1/x")
        backend.set(f"{s.prefix}/a", b"whole")
        backend.commit_folder(s, {"files": ["a"], "rows": 0})
        assert backend.get("ds/v1/x/a") == b"whole"

    def test_list_folders_shows_versions_and_never_a_staging_folder(self, backend):
        for name in ("x", "y"):
            s = backend.stage_folder(f"ds/v1/{name}")
            backend.set(f"{s.prefix}/a", b"1")
            backend.commit_folder(s, {"files": ["a"], "rows": 0})
        half = backend.stage_folder("ds/v1/z")
        backend.set(f"{half.prefix}/a", b"1")  # a killed writer: neither committed nor aborted
        names = backend.list_folders("ds/v1")
        assert {"x", "y"} <= set(names) and not any(n.startswith(".tmp-") for n in names)
        assert not any(n.endswith(".json") for n in names)
        assert backend.list_folders("ds/v9") == []

    def test_delete_folder_removes_it_and_its_record(self, backend):
        s = backend.stage_folder("ds/v1/x")
        backend.set(f"{s.prefix}/a", b"1")
        backend.commit_folder(s, {"files": ["a"], "rows": 0})
        backend.delete_folder("ds/v1/x")
        assert not backend.has_folder("ds/v1/x") and not backend.exists("ds/v1/x")
        assert backend.list_folders("ds/v1") == []

    def test_size_of_a_folder_does_not_count_its_record(self, backend):
        s = backend.stage_folder("ds/v1/x")
        backend.set(f"{s.prefix}/a", b"12345")
        backend.commit_folder(s, {"files": ["a"], "rows": 0})
        assert backend.size("ds/v1/x") == 5
        backend.delete("ds/v1/x")  # the files only (what an interrupted gc may leave)
        assert backend.size("ds/v1/x") == 0

    # == the store: units ====================================================================
    def test_unit_round_trip_table_arrays_and_marker(self, store):
        v = np.random.default_rng(0).normal(size=(10, 3))
        f = np.arange(9, dtype=np.int64).reshape(3, 3)
        m = store.write_unit("objects", KEY, {"status": "ok"}, table=_table(), arrays={"vertices": v, "faces": f})
        assert m == store.unit_marker("objects", KEY)
        assert m["rows"] == 3 and m["table"] and m["arrays"] and m["stage"] == "objects" and m["key"] == KEY
        assert store.read_unit_table("objects", KEY).equals(_table())
        back = store.read_unit_arrays("objects", KEY)
        assert sorted(back) == ["faces", "vertices"]
        np.testing.assert_array_equal(back["vertices"], v)
        np.testing.assert_array_equal(back["faces"], f)

    def test_a_missing_unit_has_no_marker(self, store):
        assert store.unit_marker("objects", "cd" * 32) is None

    def test_a_unit_without_outputs_is_only_its_marker(self, store):
        m = store.write_unit("grasps", KEY, {"status": "quarantined"})
        assert not m["table"] and not m["arrays"] and "rows" not in m
        assert store.backend.list_prefix("cache") == [f"cache/grasps/ab/{KEY}.json"]

    def test_unit_marker_is_written_last(self, store, monkeypatch):
        log = _record_writes(monkeypatch, store.backend)
        store.write_unit("objects", KEY, {"status": "ok"}, table=_table(), arrays={"a": np.zeros(3)})
        assert log == [f"cache/objects/ab/{KEY}.parquet", f"cache/objects/ab/{KEY}.npz",
                       f"cache/objects/ab/{KEY}.json"]

    def test_unit_files_have_the_reference_bytes(self, store):
        arrays = {"b": np.arange(4.0), "a": np.ones((2, 2), dtype=np.float32)}
        marker = store.write_unit("objects", KEY, {"status": "ok", "z": [1, 2]}, table=_table(), arrays=arrays)
        base = f"cache/objects/ab/{KEY}"
        assert store.read_bytes(base + ".parquet") == write_parquet_bytes(_table())
        assert store.read_bytes(base + ".npz") == _npz(arrays)
        assert store.read_bytes(base + ".json") == json.dumps(marker, sort_keys=True, indent=1).encode()

    def test_unit_arrays_are_never_pickled(self, store):
        store.write_unit("objects", KEY, {"status": "ok"}, arrays={"o": np.array([{"x": 1}], dtype=object)})
        with pytest.raises(ValueError, match="pickle"):
            store.read_unit_arrays("objects", KEY)

    # == the store: dataset versions =========================================================
    def test_commit_table_round_trip(self, store):
        info = store.commit_table("robustness", 1, "v0001", [_table(2), _table(3, offset=2)], SCHEMA)
        assert info == {"path": "robustness/v1/v0001", "version": "v0001", "format": "parquet",
                        "files": ["part-00000.parquet"], "rows": 5}
        assert store.read_dataset("robustness", info).equals(_table(5))
        assert store.has_version(info["path"]) and store.version_exists("robustness", 1, "v0001")
        assert str(store.dataset_dir("robustness", 1, "v0001")) == store.url(info["path"])

    def test_commit_table_parts_have_the_reference_bytes(self, store):
        t = pa.table({"pfc": [0.5, 0.25], "object_id": ["a", "b"]})  # other order: selected and cast
        info = store.commit_table("robustness", 1, "v1", [t], SCHEMA)
        assert _files(store, info["path"]) == {
            "part-00000.parquet": write_parquet_bytes(t.select(SCHEMA.names).cast(SCHEMA))}

    def test_commit_table_of_nothing_is_one_empty_part(self, store):
        info = store.commit_table("robustness", 1, "v1", [], SCHEMA)
        assert info["files"] == ["part-00000.parquet"] and info["rows"] == 0
        assert store.read_dataset("robustness", info).schema.equals(SCHEMA)

    def test_commit_table_splits_parts_in_order(self, store, monkeypatch):
        monkeypatch.setattr(store_mod, "_ROWS_PER_PART", 2)
        info = store.commit_table("robustness", 1, "v1", [_table(5)], SCHEMA)
        assert info["files"] == ["part-00000.parquet", "part-00001.parquet", "part-00002.parquet"]
        assert info["rows"] == 5 and store.read_dataset("robustness", info).equals(_table(5))
        again = store.commit_table("robustness", 1, "v1", [_table(5)], SCHEMA)
        assert again == info  # counted back from the stored version: same files, same rows

    def test_commit_table_is_idempotent_and_writes_nothing_the_second_time(self, store, monkeypatch):
        a = store.commit_table("robustness", 1, "v1", [_table()], SCHEMA)
        before = _files(store, "robustness")
        log = _record_writes(monkeypatch, store.backend)
        b = store.commit_table("robustness", 1, "v1", [_table(7)], SCHEMA)  # same name: kept as it is
        assert a == b and log == [] and _files(store, "robustness") == before

    def test_read_dataset_applies_filters_and_columns(self, store):
        info = store.commit_table("robustness", 1, "v1", [_table(4)], SCHEMA)
        t = store.read_dataset("robustness", info, filters=[("object_id", "=", "o2")], columns=["pfc"])
        assert t.column_names == ["pfc"] and t.to_pydict() == {"pfc": [0.2]}

    def test_parquet_dataset_scans_the_committed_parts(self, store):
        info = store.commit_table("robustness", 1, "v1", [_table(4)], SCHEMA)
        assert store.parquet_dataset(info).to_table().equals(_table(4))

    def test_commit_arrays_round_trip(self, store):
        idx = pa.table({"grasp_id": pa.array([1, 2, 3], pa.int64())})
        depth = np.arange(3 * 2 * 5 * 5, dtype=np.float32).reshape(3, 2, 5, 5)
        info = store.commit_arrays("patches", 1, "v1", idx, {"depth": depth}, chunk_rows=2)
        assert info == {"path": "patches/v1/v1", "version": "v1", "format": "zarr",
                        "files": ["index.parquet", "patches.zarr"], "rows": 3}
        back = store.read_dataset("patches", info)
        assert back["index"].equals(idx) and back["arrays"].metadata.zarr_format == 3
        assert back["arrays"]["depth"].chunks == (2, 2, 5, 5)
        np.testing.assert_array_equal(back["arrays"]["depth"][...], depth)
        assert store.parquet_dataset(info).to_table().equals(idx)

    def test_commit_arrays_files_have_the_reference_bytes(self, store, tmp_path):
        idx = pa.table({"grasp_id": pa.array([1, 2, 3], pa.int64())})
        arrays = {"depth": np.arange(30, dtype=np.float32).reshape(3, 10), "n": np.arange(3)}
        info = store.commit_arrays("patches", 1, "v1", idx, arrays, chunk_rows=2)
        ref = _zarr_reference(tmp_path, lambda g: store_mod._fill_arrays(g, arrays, 2))
        got = _files(store, info["path"])
        assert got.pop("index.parquet") == write_parquet_bytes(idx)
        assert got == {f"patches.zarr/{k}": v for k, v in ref.items()}

    def test_commit_arrays_is_idempotent(self, store, monkeypatch):
        idx = pa.table({"grasp_id": pa.array([1, 2], pa.int64())})
        a = store.commit_arrays("patches", 1, "v1", idx, {"d": np.zeros((2, 3))})
        log = _record_writes(monkeypatch, store.backend)
        b = store.commit_arrays("patches", 1, "v1", idx, {"d": np.ones((2, 3))})
        assert a == b and log == []
        np.testing.assert_array_equal(store.read_dataset("patches", b)["arrays"]["d"][...], np.zeros((2, 3)))

    def test_commit_groups_round_trip_and_reference_bytes(self, store, tmp_path):
        idx = pa.table({"frame_id": ["e1", "e2"]})
        groups = [("e1", {"depth": np.ones((4, 5), np.float32)}), ("e2", {"depth": np.zeros((2, 3), np.float32),
                                                                         "mask": np.ones(3, bool)})]
        info = store.commit_groups("frames", 1, "v1", idx, iter(groups))
        assert info["files"] == ["index.parquet", "frames.zarr"] and info["rows"] == 2
        back = store.read_dataset("frames", info)
        assert back["arrays"]["e2"]["depth"].shape == (2, 3) and back["arrays"]["e2"]["mask"][...].all()
        ref = _zarr_reference(tmp_path, lambda g: store_mod._fill_groups(g, groups))
        got = _files(store, info["path"])
        assert got.pop("index.parquet") == write_parquet_bytes(idx)
        assert got == {f"frames.zarr/{k}": v for k, v in ref.items()}
        assert store.commit_groups("frames", 1, "v1", idx, []) == info  # idempotent

    def test_commit_artifact_round_trip_and_idempotence(self, store, monkeypatch):
        def fill(d):
            (d / "forest.json").write_text('{"schema_version": 1}')
            (d / "trees.npz").write_bytes(b"\x00\x01\x02")

        info = store.commit_artifact("model", 1, "v1", fill)
        assert info == {"path": "model/v1/v1", "files": ["forest.json", "trees.npz"]}
        assert _files(store, "model/v1/v1") == {"forest.json": b'{"schema_version": 1}', "trees.npz": b"\x00\x01\x02"}
        log = _record_writes(monkeypatch, store.backend)
        assert store.commit_artifact("model", 1, "v1", lambda d: 1 / 0) == info and log == []
        with store.backend.reading_dir(info["path"], info["files"]) as d:
            assert (d / "trees.npz").read_bytes() == b"\x00\x01\x02"

    def test_a_version_is_invisible_until_its_files_are_all_written(self, store, monkeypatch):
        rel = "robustness/v1/v1"
        original = store._mark_complete
        seen = {}

        def check(staging, files, rows):
            seen["files"] = files
            seen["visible"] = store.has_version(rel) or store.version_exists("robustness", 1, "v1")
            seen["written"] = [k for k in store.backend.list_prefix("") if k.endswith("part-00000.parquet")]
            return original(staging, files, rows)

        monkeypatch.setattr(store, "_mark_complete", check)
        store.commit_table("robustness", 1, "v1", [_table()], SCHEMA)
        assert seen["files"] == ["part-00000.parquet"] and seen["written"] and not seen["visible"]
        assert store.has_version(rel)

    def test_a_version_killed_before_completion_is_rewritten_by_the_rerun(self, store, monkeypatch):
        def die(*a, **k):
            raise _Killed

        monkeypatch.setattr(store, "_mark_complete", die)
        with pytest.raises(_Killed):
            store.commit_table("robustness", 1, "v1", [_table()], SCHEMA)
        assert not store.has_version("robustness/v1/v1")
        monkeypatch.undo()
        info = store.commit_table("robustness", 1, "v1", [_table()], SCHEMA)
        assert store.has_version(info["path"]) and store.read_dataset("robustness", info).equals(_table())
        assert _files(store, info["path"]) == {"part-00000.parquet": write_parquet_bytes(_table())}

    def test_commit_parts_round_trip_and_reference_bytes(self, store, monkeypatch):
        a, b = _table(2), _table(3, offset=2)
        assert store.write_part("robustness", "aa" * 32, [a], SCHEMA) == 2
        assert store.write_part("robustness", "bb" * 32, [b.slice(0, 1), b.slice(1)], SCHEMA) == 3
        assert store.has_part("robustness", "aa" * 32) and not store.has_part("robustness", "cc" * 32)
        info = store.commit_parts("robustness", 1, "v1", ["aa" * 32, "bb" * 32], 5, SCHEMA)
        assert {k: info[k] for k in ("path", "format", "files", "rows")} == {
            "path": "robustness/v1/v1", "format": "parquet", "rows": 5,
            "files": ["part-00000.parquet", "part-00001.parquet"]}
        assert _files(store, info["path"]) == {"part-00000.parquet": write_parquet_bytes(a),
                                               "part-00001.parquet": write_parquet_bytes(b)}
        assert store.read_dataset("robustness", info).equals(pa.concat_tables([a, b]))
        log = _record_writes(monkeypatch, store.backend)  # an existing version: nothing written
        assert store.commit_parts("robustness", 1, "v1", ["aa" * 32, "bb" * 32], 5, SCHEMA) == info and log == []

    def test_a_parts_version_killed_before_completion_is_invisible(self, store, monkeypatch):
        store.write_part("robustness", "aa" * 32, [_table()], SCHEMA)

        def die(*a, **k):
            raise _Killed

        monkeypatch.setattr(store, "_mark_complete", die)
        with pytest.raises(_Killed):
            store.commit_parts("robustness", 1, "v1", ["aa" * 32], 3, SCHEMA)
        assert not store.has_version("robustness/v1/v1")
        monkeypatch.undo()
        info = store.commit_parts("robustness", 1, "v1", ["aa" * 32], 3, SCHEMA)
        assert _files(store, info["path"]) == {"part-00000.parquet": write_parquet_bytes(_table())}

    def test_a_failing_zarr_version_stays_incomplete(self, store):
        def boom(_group):
            raise _Fail("the arrays could not be written")

        idx = pa.table({"i": [1]})
        with pytest.raises(_Fail):
            store._commit_zarr("patches", 1, "v1", idx, boom)
        assert not store.has_version("patches/v1/v1") and _temporaries(store) == []

    # == the store: current.json, manifests, runs ============================================
    def test_an_empty_store_has_no_current(self, store):
        assert store.current() == {} and not store.has_current() and store.runs() == []

    def test_current_round_trip_and_bytes(self, store):
        cur = {"format": 1, "committed_by": "r1", "datasets": {"b": {"path": "b/v1/x"}, "a": {"path": "a/v1/y"}}}
        store.write_current(cur)
        assert store.current() == cur and store.has_current()
        assert store.read_bytes("current.json") == json.dumps(cur, sort_keys=True, indent=1).encode()
        store.write_current({"format": 1, "datasets": {}})
        assert store.current() == {"format": 1, "datasets": {}}
        assert _temporaries(store) == []

    def test_write_current_is_durable_and_atomic(self, store, monkeypatch):
        calls = []
        set_ = store.backend.set
        monkeypatch.setattr(store.backend, "set", lambda k, d, **kw: (calls.append((k, kw)), set_(k, d, **kw)))
        store.write_current({"format": 1})
        assert calls == [("current.json", {"durable": True})]

    def test_manifest_is_written_listed_and_located(self, store):
        manifest = {"run_id": "r1", "outputs": {}, "when": datetime.date(2024, 5, 1)}
        where = store.write_manifest("r1", manifest)
        assert str(where) == store.url("runs/r1/manifest.json")
        assert store.read_bytes("runs/r1/manifest.json") == json.dumps(
            manifest, sort_keys=True, indent=1, default=str).encode()
        assert store.read_json("runs/r1/manifest.json")["when"] == "2024-05-01"

    def test_runs_are_the_folders_with_a_manifest_sorted(self, store):
        for run in ("r2", "r1", "r3"):
            store.write_manifest(run, {"run_id": run})
        store.write_bytes("runs/r0/report.html", b"<!doctype html>")  # no manifest: not a run
        store.write_bytes("runs/r4/sub/manifest.json", b"{}")          # too deep: not a run
        assert store.runs() == ["r1", "r2", "r3"]

    def test_write_bytes_returns_the_url_and_list_names_entries(self, store):
        assert store.write_bytes("runs/r1/report.html", b"<!") == store.url("runs/r1/report.html")
        assert store.list("runs") == ["r1"] and store.list("runs/r1") == ["report.html"]
        store.remove("runs")
        assert not store.exists("runs") and store.list("") == []

    def test_json_of_a_missing_file_raises_file_not_found(self, store):
        with pytest.raises(FileNotFoundError):
            store.read_json("runs/none/manifest.json")

    # == the store: gc and temporaries =======================================================
    def _three_versions(self, store):
        infos = {v: store.commit_table("robustness", 1, v, [_table(i + 1)], SCHEMA) for i, v in enumerate("abc")}
        store.write_manifest("r1", {"outputs": {"robustness": infos["a"]}})
        store.write_manifest("r2", {"outputs": {"robustness": infos["b"]}})
        store.write_current({"format": 1, "datasets": {"robustness": infos["c"]}})
        return infos

    def test_gc_removes_what_neither_current_nor_the_last_runs_name(self, store):
        infos = self._three_versions(store)
        size_a = store.backend.size(infos["a"]["path"])
        out = store.gc(keep=1)
        assert out == {"removed": [infos["a"]["path"]], "bytes_freed": size_a, "kept_runs": ["r2"]}
        assert size_a > 0 and not store.exists(infos["a"]["path"]) and not store.has_version(infos["a"]["path"])
        for v in "bc":
            assert store.read_dataset("robustness", infos[v]).num_rows == "abc".index(v) + 1

    def test_gc_keeping_every_run_removes_nothing(self, store):
        infos = self._three_versions(store)
        assert store.gc(keep=2) == {"removed": [], "bytes_freed": 0, "kept_runs": ["r1", "r2"]}
        assert all(store.has_version(i["path"]) for i in infos.values())

    def test_gc_keeps_the_cache_the_runs_and_current(self, store):
        self._three_versions(store)
        store.write_unit("objects", KEY, {"status": "ok"}, table=_table())
        before = {k: store.read_bytes(k) for k in store.backend.list_prefix("")
                  if k.startswith(("cache/", "runs/")) or k == "current.json"}
        store.gc(keep=1)
        assert {k: store.read_bytes(k) for k in before} == before

    def test_gc_refuses_to_keep_no_run(self, store):
        with pytest.raises(ValueError, match="keep must be at least 1"):
            store.gc(keep=0)

    def test_gc_removes_a_half_written_version(self, store, monkeypatch):
        store.write_current({"format": 1, "datasets": {}})
        monkeypatch.setattr(store, "_mark_complete", lambda *a, **k: (_ for _ in ()).throw(_Killed()))
        with pytest.raises(_Killed):
            store.commit_table("robustness", 1, "half", [_table()], SCHEMA)
        monkeypatch.undo()
        killed = store.backend.stage_folder("robustness/v1/killed")  # SIGKILL: no abort either
        store.backend.set(f"{killed.prefix}/part-00000.parquet", b"half")
        store.gc(keep=1)
        store.clean_temporaries()
        for rel in ("robustness/v1/half", "robustness/v1/killed"):
            assert not store.exists(rel) and not store.has_version(rel)
        assert store.backend.list_folders("robustness/v1") == [] and _temporaries(store) == []

    def test_gc_skips_foreign_folders(self, store):
        store.write_current({"format": 1, "datasets": {}})
        store.write_bytes("notes.d/v1/x/readme.txt", b"mine")   # a dotted name: not a dataset
        store.write_bytes("robustness/latest/x/readme.txt", b"mine")  # not v<major>
        assert store.gc(keep=1)["removed"] == []
        assert store.read_bytes("notes.d/v1/x/readme.txt") == b"mine"
        assert store.read_bytes("robustness/latest/x/readme.txt") == b"mine"

    def test_no_temporaries_are_left_by_any_write(self, store):
        store.write_unit("objects", KEY, {"status": "ok"}, table=_table(), arrays={"a": np.zeros(2)})
        store.commit_table("robustness", 1, "v1", [_table()], SCHEMA)
        store.commit_arrays("patches", 1, "v1", pa.table({"i": [1]}), {"a": np.zeros((1, 2))})
        store.commit_artifact("model", 1, "v1", lambda d: (d / "m.json").write_text("{}"))
        store.write_manifest("r1", {})
        store.write_current({"format": 1})
        assert _temporaries(store) == [] and store.clean_temporaries() == 0

    def test_clean_temporaries_removes_what_a_killed_writer_left(self, store):
        s = store.backend.stage_folder("robustness/v1/x")
        store.backend.set(f"{s.prefix}/part-00000.parquet", b"half")
        left = _temporaries(store)
        n = store.clean_temporaries()
        assert (n > 0) == bool(left) and _temporaries(store) == []
        assert not store.has_version("robustness/v1/x")

    def test_check_writable_passes_and_leaves_nothing(self, store):
        store.check_writable()
        assert _temporaries(store) == [] and store.backend.list_prefix("") == []

    def test_check_writable_names_the_store_and_the_cause(self, unwritable_store):
        with pytest.raises(StoreError, match=r"(?s)^cannot write to the store .+: .+\. Check the "):
            unwritable_store.check_writable()
        with pytest.raises(StoreError) as e:
            unwritable_store.check_writable()
        assert str(e.value).startswith(f"cannot write to the store {unwritable_store.root}: ")

    # == the store: the run lock =============================================================
    def test_lock_refuses_a_second_holder_then_is_released(self, store):
        store.check_writable()
        with store.lock(_Fail):
            with pytest.raises(_Fail, match=r"another graspforge run (is using|holds the store) "):
                with store.lock(_Fail):
                    pass
        with store.lock(_Fail):  # released: a new run gets it
            pass

    def test_lock_is_released_when_the_block_fails(self, store):
        store.check_writable()
        with pytest.raises(ZeroDivisionError):
            with store.lock(_Fail):
                1 / 0
        with store.lock(_Fail):
            pass
        assert store.lock_holder() is None

    def test_lock_holder_names_this_process_while_held(self, store):
        store.check_writable()
        with store.lock(_Fail):
            holder = store.lock_holder()
            if store.backend.lock_object is None:  # an flock leaves no record
                assert holder is None
            else:
                assert holder["pid"] == os.getpid() and "token" in holder
                assert holder["exclusive_create"] == store.exclusive_create
                assert json.loads(store.read_bytes(store.backend.lock_object)) == holder
        assert store.lock_holder() is None
        assert LOCK_OBJECT not in store.list("")

    def test_a_stale_lock_record_names_its_run_until_broken(self, store):
        store.check_writable()
        if store.backend.lock_object is None:  # nothing can be left behind: nothing to break
            assert store.break_lock() is None
            with store.lock(_Fail):
                pass
            return
        stale = {"token": "t0", "host": "node-7", "pid": 4242, "since": "2024-05-01T10:00:00+00:00",
                 "argv": ["graspforge", "run"], "exclusive_create": True}
        store.write_bytes(store.backend.lock_object, json.dumps(stale).encode())
        with pytest.raises(_Fail, match=r"host node-7 pid 4242 since .*\(graspforge run\).*break-lock"):
            with store.lock(_Fail):
                pass
        assert store.lock_holder() == stale  # a refused run leaves the holder's record alone
        assert store.break_lock() == stale and store.lock_holder() is None
        with store.lock(_Fail):
            pass

    def test_object_lock_is_the_same_lock(self, store):
        store.check_writable()
        with store.object_lock(_Fail):
            with pytest.raises(_Fail):
                with store.lock(_Fail):
                    pass

    def test_a_store_of_a_store_is_the_same_store(self, store):
        again = Store(store)
        assert again.backend is store.backend and again.location == store.location
        assert Store(store.backend).location == store.location
        assert repr(store) == f"Store({store.location!r})"
