"""Store: atomic writes, idempotent dataset versions, the commit pointer, read-only queries."""
from __future__ import annotations

import json

import numpy as np
import pyarrow as pa
import pytest

from graspforge.pipeline.query import QueryError, format_result, run_query
from graspforge.pipeline.store import Store, write_parquet_bytes

SCHEMA = pa.schema([("object_id", pa.string()), ("pfc", pa.float64())])


def _store_with_data(tmp_path) -> Store:
    store = Store(tmp_path / "store")
    t = pa.table({"object_id": ["a", "a", "b"], "pfc": [0.25, 0.75, 0.5]}, schema=SCHEMA)
    info = store.commit_table("robustness", 1, "v0001", [t], SCHEMA)
    store.write_current({"format": 1, "committed_by": "test", "datasets": {"robustness": info}})
    return store


def test_parquet_bytes_are_deterministic():
    t = pa.table({"object_id": ["x"] * 1000, "pfc": np.linspace(0, 1, 1000)}, schema=SCHEMA)
    assert write_parquet_bytes(t) == write_parquet_bytes(t.slice(0))


def test_commit_is_idempotent_and_leaves_no_temporaries(tmp_path):
    store = Store(tmp_path / "s")
    t = pa.table({"object_id": ["a"], "pfc": [0.5]}, schema=SCHEMA)
    a = store.commit_table("d", 1, "v1", [t], SCHEMA)
    mtime = (store.root / a["path"] / "part-00000.parquet").stat().st_mtime_ns
    b = store.commit_table("d", 1, "v1", [t], SCHEMA)
    assert a == b and (store.root / a["path"] / "part-00000.parquet").stat().st_mtime_ns == mtime
    assert not list(store.root.rglob(".tmp-*"))


def test_unit_round_trip_without_pickle(tmp_path):
    store = Store(tmp_path / "s")
    v = np.random.default_rng(0).normal(size=(10, 3))
    store.write_unit("objects", "ab" * 32, {"status": "ok"}, table=pa.table({"x": [1]}),
                     arrays={"vertices": v, "faces": np.arange(9).reshape(3, 3)})
    assert store.unit_marker("objects", "ab" * 32)["rows"] == 1
    back = store.read_unit_arrays("objects", "ab" * 32)
    np.testing.assert_array_equal(back["vertices"], v)
    assert store.unit_marker("objects", "cd" * 32) is None


def test_arrays_dataset_is_zarr_v3_with_index(tmp_path):
    import zarr

    store = Store(tmp_path / "s")
    idx = pa.table({"grasp_id": pa.array([1, 2], pa.int64())})
    depth = np.arange(2 * 2 * 15 * 15, dtype=np.float32).reshape(2, 2, 15, 15)
    info = store.commit_arrays("patches", 1, "v1", idx, {"depth": depth}, chunk_rows=1)
    g = zarr.open_group(str(store.root / info["path"] / "patches.zarr"), mode="r")
    assert g.metadata.zarr_format == 3
    np.testing.assert_array_equal(g["depth"][...], depth)


def test_query_views_and_formats(tmp_path):
    store = _store_with_data(tmp_path)
    cols, rows = run_query(store, "SELECT object_id, avg(pfc) AS m FROM robustness GROUP BY 1 ORDER BY 1")
    assert cols == ["object_id", "m"] and rows == [("a", 0.5), ("b", 0.5)]
    assert json.loads(format_result(cols, rows, "json"))[0] == {"object_id": "a", "m": 0.5}
    assert format_result(cols, rows, "csv").splitlines()[0] == "object_id,m"
    assert "(2 rows)" in format_result(cols, rows, "table")


@pytest.mark.parametrize("sql", [
    "COPY robustness TO 'out.csv'",
    "CREATE TABLE t AS SELECT 1",
    "INSERT INTO robustness VALUES ('c', 1.0)",
    "SELECT 1; SELECT 2",
    "SET enable_external_access = true",
    "ATTACH 'x.db'",
])
def test_query_refuses_writes(tmp_path, sql):
    store = _store_with_data(tmp_path)
    before = sorted(p for p in store.root.rglob("*"))
    with pytest.raises(QueryError):
        run_query(store, sql)
    assert sorted(p for p in store.root.rglob("*")) == before


def test_query_cannot_read_outside_the_store(tmp_path):
    store = _store_with_data(tmp_path)
    (tmp_path / "secret.csv").write_text("a\n1\n")
    with pytest.raises(QueryError, match="Permission|access"):
        run_query(store, f"SELECT * FROM read_csv('{tmp_path / 'secret.csv'}')")


def test_query_on_empty_store_says_what_to_do(tmp_path):
    with pytest.raises(QueryError, match="graspforge run"):
        run_query(Store(tmp_path / "empty"), "SELECT 1")


# -- Parquet parts, the marker index and the driver's commit (no cluster) --------------------

def _fake_catalog(tmp_path, n: int):
    """A catalog of ``n`` mesh entries (copies of one small mesh: planning hashes the files,
    it does not parse them)."""
    from tests.helpers import write_catalog, ycb

    return write_catalog(tmp_path / "cat", {f"o{i:03d}": ycb("061_foam_brick") for i in range(n)})


def _objects_plan(cat, store):
    from graspforge.pipeline.catalog import read_catalog
    from graspforge.pipeline.plan import make_plan

    return make_plan(read_catalog(cat), store, seed=0, only=["objects"])


def _fake_units(plan, store, quarantined=()):
    """A marker (and a one-row table) for every objects unit of the plan, as a worker writes it."""
    from graspforge import schemas

    for (stage, eid), u in sorted(plan.units.items()):
        if eid in quarantined:
            store.write_unit(stage, u.key, {"status": "quarantined", "reason": "bad mesh", "entry_id": eid})
            continue
        row = {"object_id": eid, "source": "test", "n_vertices": len(eid), "volume_m3": 1e-3 * len(eid)}
        store.write_unit(stage, u.key, {"status": "ok", "entry_id": eid},
                         table=pa.Table.from_pylist([row], schema=schemas.OBJECTS.schema))


def _committed_bytes(store, info) -> dict[str, bytes]:
    return {f: store.read_bytes(f"{info['path']}/{f}") for f in info["files"]}


def test_shards_depend_on_the_entries_only_and_a_change_moves_at_most_two():
    from graspforge.pipeline.runner import _SHARD_MAX, _shards

    ids = [f"{i:04d}" for i in range(3000)]
    shards = _shards(ids)
    assert [e for s in shards for e in s] == ids and 1 < len(shards) < len(ids)
    assert max(map(len, shards)) <= _SHARD_MAX
    # one entry removed and one added: every other shard is the same list of entries
    changed = sorted(set(ids) - {"1500"} | {"0700x"})
    before, after = {tuple(s) for s in shards}, {tuple(s) for s in _shards(changed)}
    assert len(after - before) <= 4 and len(before - after) <= 4


def test_parts_are_linked_into_the_version_with_their_bytes(tmp_path):
    store = Store(tmp_path / "s")
    a, b = pa.table({"object_id": ["a"], "pfc": [0.5]}, schema=SCHEMA), \
        pa.table({"object_id": ["b", "c"], "pfc": [0.25, 0.75]}, schema=SCHEMA)
    assert store.write_part("d", "k1" * 32, [a], SCHEMA) == 1 and store.write_part("d", "k2" * 32, [b], SCHEMA) == 2
    info = store.commit_parts("d", 1, "v1", ["k1" * 32, "k2" * 32], 3, SCHEMA)
    assert info["files"] == ["part-00000.parquet", "part-00001.parquet"] and info["rows"] == 3
    assert _committed_bytes(store, info) == {"part-00000.parquet": write_parquet_bytes(a),
                                             "part-00001.parquet": write_parquet_bytes(b)}
    assert store.read_dataset("d", info).to_pylist() == pa.concat_tables([a, b]).to_pylist()
    # the bytes of a part depend on its rows, not on how they were chunked
    assert store.write_part("d", "k3" * 32, [b.slice(0, 1), b.slice(1)], SCHEMA) == 2
    assert store.read_bytes(store.part_rel("d", "k3" * 32)) == write_parquet_bytes(b)
    empty = store.commit_parts("d", 1, "v0", [], 0, SCHEMA)
    assert empty["files"] == ["part-00000.parquet"] and empty["rows"] == 0


def test_plan_from_the_marker_index_equals_plan_from_the_markers(tmp_path, monkeypatch):
    from graspforge.pipeline.plan import read_marker_index, write_marker_index

    cat, store = _fake_catalog(tmp_path, 6), Store(tmp_path / "s")
    plan = _objects_plan(cat, store)
    done = sorted(plan.units)[:4]
    _fake_units(plan, store)
    for k in sorted(plan.units)[4:]:  # two units not done
        store.remove(store._unit_rel(k[0], plan.units[k].key, ".json"))
    from_files = _objects_plan(cat, store)
    assert sorted(from_files.missing) == sorted(plan.units)[4:]
    write_marker_index(store, "objects", {plan.units[k].key: store.unit_marker(*k[:1], plan.units[k].key)
                                          for k in done})
    assert len(read_marker_index(store, "objects")) == 4
    reads = []
    real = Store.unit_marker
    monkeypatch.setattr(Store, "unit_marker", lambda self, st, key: reads.append(key) or real(self, st, key))
    from_index = _objects_plan(cat, store)
    assert from_index.missing == from_files.missing and from_index.markers == from_files.markers
    assert sorted(reads) == sorted(plan.units[k].key for k in sorted(plan.units)[4:])  # only the others
    # an index that cannot be read is ignored: the marker files decide
    store.write_bytes("cache/objects/index.json", b"{not json")
    assert _objects_plan(cat, store).missing == from_files.missing


def test_driver_commit_in_parts_is_the_same_whatever_was_there_before(tmp_path, monkeypatch):
    """The commit on the driver's threads (no cluster): parts per shard, identical bytes on a
    fresh store and on one where earlier commits left parts; a changed entry rewrites only its
    shard's part; the rows read back in entry order, quarantined entries left out."""
    from graspforge.pipeline import runner

    monkeypatch.setattr(runner, "_SHARD_MEAN", 3)
    cat, a = _fake_catalog(tmp_path, 24), Store(tmp_path / "a")
    plan = _objects_plan(cat, a)
    _fake_units(plan, a, quarantined={"o005"})
    out, quarantine, _ = runner._commit_datasets(plan, a)
    info = out["objects"]
    assert len(info["files"]) > 2 and info["rows"] == 23
    assert a.read_dataset("objects", info)["object_id"].to_pylist() == [f"o{i:03d}" for i in range(24) if i != 5]
    assert [q["entry"] for q in quarantine] == ["test/o005"]
    assert runner.committed_units(a, "objects", info["version"]) == {
        e: plan.units[("objects", e)].key for e in plan.entries if e != "o005"}
    # the same units on another store, committed after a commit of a subset: the same bytes
    b = Store(tmp_path / "b")
    sub = _objects_plan(cat, b)
    _fake_units(sub, b, quarantined={"o005"})
    first = dict(sub.units)
    sub.units = {k: u for k, u in first.items() if k[1] != "o010"}
    runner._commit_datasets(sub, b)
    sub.units = first
    again = runner._commit_datasets(_objects_plan(cat, b), b)[0]["objects"]
    assert again["path"] == info["path"] and _committed_bytes(b, again) == _committed_bytes(a, info)
    # the next commit of the same store reads no unit file (the index and the parts suffice)
    monkeypatch.setattr(Store, "read_unit_table", lambda *a_: pytest.fail("a unit file was read"))
    monkeypatch.setattr(Store, "unit_marker", lambda *a_: pytest.fail("a marker file was read"))
    assert runner._commit_datasets(_objects_plan(cat, b), b)[0]["objects"] == again


def test_a_killed_commit_exposes_nothing_and_the_rerun_completes_it(tmp_path, monkeypatch):
    from graspforge.pipeline import runner

    class Killed(BaseException):
        pass

    monkeypatch.setattr(runner, "_SHARD_MEAN", 3)
    cat, store = _fake_catalog(tmp_path, 12), Store(tmp_path / "s")
    plan = _objects_plan(cat, store)
    _fake_units(plan, store)
    real, calls = type(store.backend).copy, []

    def copy_then_die(self, src, dst):
        calls.append(dst)
        if len(calls) == 2:
            raise Killed()
        return real(self, src, dst)

    monkeypatch.setattr(type(store.backend), "copy", copy_then_die)
    with pytest.raises(Killed):
        runner._commit_datasets(plan, store)
    assert not list((store.root / "objects").rglob("*.parquet")) or \
        all(".tmp-" in str(p) for p in (store.root / "objects").rglob("*.parquet"))
    assert not store.has_current()
    monkeypatch.setattr(type(store.backend), "copy", real)
    store.clean_temporaries()
    info = runner._commit_datasets(_objects_plan(cat, store), store)[0]["objects"]
    clean = Store(tmp_path / "clean")
    _fake_units(_objects_plan(cat, clean), clean)
    ref = runner._commit_datasets(_objects_plan(cat, clean), clean)[0]["objects"]
    assert info == ref and _committed_bytes(store, info) == _committed_bytes(clean, ref)


def test_a_rewritten_part_slices_unchanged_units_from_the_committed_parts(tmp_path, monkeypatch):
    from graspforge.pipeline import runner

    monkeypatch.setattr(runner, "_SHARD_MEAN", 4)
    cat, store = _fake_catalog(tmp_path, 16), Store(tmp_path / "s")
    plan = _objects_plan(cat, store)
    _fake_units(plan, store)
    out = runner._commit_datasets(plan, store)[0]
    store.write_current({"format": 1, "committed_by": "test", "datasets": out})
    # edit one mesh: its unit gets a new key; only that unit file may be read
    mesh = cat.parent / "meshes" / "o007" / "model.obj"
    mesh.write_bytes(mesh.read_bytes() + b"\n# edited\n")
    again = _objects_plan(cat, store)
    assert [e for _, e in again.missing] == ["o007"]
    _fake_units(again, store)
    read, real = [], Store.read_unit_table
    monkeypatch.setattr(Store, "read_unit_table", lambda self, st, k: read.append(k) or real(self, st, k))
    info = runner._commit_datasets(_objects_plan(cat, store), store)[0]["objects"]
    assert read == [again.units[("objects", "o007")].key]
    monkeypatch.setattr(Store, "read_unit_table", real)
    clean = Store(tmp_path / "clean")
    _fake_units(_objects_plan(cat, clean), clean)
    ref = runner._commit_datasets(_objects_plan(cat, clean), clean)[0]["objects"]
    assert info == ref and _committed_bytes(store, info) == _committed_bytes(clean, ref)
