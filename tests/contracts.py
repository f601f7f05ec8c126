"""The stage contract suite, in the style of scikit-learn's ``check_estimator``
(``sklearn/utils/estimator_checks.py``): many small named checks, a generator that yields the
checks that apply to one stage, and a driver that runs them all.

Every stage is taken from its declaration (:func:`graspforge.stages.declarations`), so a new
stage module is checked with no edit here. A check is ``check(stage, data)``: ``stage`` is the
:class:`graspforge.stage.Stage`, ``data`` a :class:`ContractData` (the shared stores, built once
per test module, and a scratch folder); a check copies what it mutates. Each check's docstring
says what it asserts. The checks are:

=================================  ==========================================================
``check_deterministic``            same inputs and seed → identical bytes, on every entry
``check_output_schema``            tables and arrays are exactly what the datasets declare
``check_inputs_untouched``         stored files and in-memory inputs unchanged by a call
``check_rerun_writes_nothing``     a rerun is "cached" and touches no file
``check_resume_after_failure``     a failure injected mid-run, then a rerun == a clean run
``check_empty_input``              empty upstream data → empty output or BadInput
``check_bad_input``                unreadable files / degenerate datasets → BadInput (and a
                                   quarantined marker / a skipped stage with that reason)
``check_seed_changes_output``      a stage that draws gives other output for another seed
``check_seed_ignored``             a stage that does not draw gives the same output for any seed
``check_params_round_trip``        params → canonical JSON → ``build_params`` == params
``check_unknown_param_fails``      an unknown param name fails, naming it
``check_one_and_two_workers``      real runs on 1 and 2 workers write identical files
=================================  ==========================================================

The shared data (see :func:`write_contract_catalog`): four YCB meshes (with classes and
materials), two user grasps on one of them, eight scenes rendered from the meshes, four stacked
layouts with deformable sheets and two RealSense frames, with trimmed params; every per-entry unit
computed in-process with ``run_batch`` in DAG order (:func:`build_entry_store`); the datasets
committed and every dataset stage run in-process on them (:func:`build_dataset_store`); and two
real runs of the catalog on Dask clusters of one and two workers (:func:`build_worker_stores`).
"""
from __future__ import annotations

import contextlib
import dataclasses
import json
import random
import shutil
import traceback
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator, Protocol

import numpy as np
import pyarrow as pa
import yaml

from graspforge import schemas
from graspforge import stage as decl
from graspforge.hashing import canonical_json, digest, sha256_file, sha256_hex
from graspforge.pipeline import execute
from graspforge.pipeline.catalog import read_catalog
from graspforge.pipeline.dataset_stages import dataset_kwargs, run_dataset_stages
from graspforge.pipeline.execute import as_unit_output, run_batch, stage_kwargs
from graspforge.pipeline.params import build_params
from graspforge.pipeline.plan import Plan, Unit, make_plan
from graspforge.pipeline.registry import array_specs, stages as registry_stages, table_schema
from graspforge.pipeline.store import Store, write_parquet_bytes
from graspforge.stages import BadInput, declarations
from graspforge.stages.models.forest import serial_map

from tests.helpers import SHARED, ycb

__all__ = ["ContractData", "EntryStore", "DatasetStore", "WorkerStores", "write_contract_catalog",
           "build_entry_store", "build_dataset_store", "build_worker_stores", "yield_stage_checks",
           "all_stage_checks", "check_stage", "SEED", "OTHER_SEED"]

#: the run seed of every shared store, and the other seed of the seed checks
SEED, OTHER_SEED = 0, 1
#: four YCB meshes (the soup can's has degenerate faces to drop) and two RealSense frames
OBJECTS = ("011_banana", "055_baseball", "061_foam_brick", "005_tomato_soup_can")
CAPTURES = ("cheezit", "pepper")
#: user grasps (a ``kind: grasps`` source) on the foam brick: across its x and its z extent,
#: through its bounding-box centre (so the grasps stage reads a UserGrasps table too)
USER_GRASPS = {"object_id": ["061_foam_brick"] * 2,
               "center": [[-0.0183, 0.0172, 0.0253]] * 2,
               "axis": [[1.0, 0.0, 0.0], [0.0, 0.0, 1.0]],
               "width": [0.053, 0.052]}
#: few grasps and candidates, 2 replicas, few trees: the model stages still see both classes in
#: every fold (8 scenes at 320x240, 3 folds). A name is set where the stage's params have it,
#: at the top level or in a nested group (``n_trees`` may live in ``model``).
PARAMS = {
    "grasps": {"n_grasps": 15},
    "candidates": {"n_candidates": 24},
    "replicas": {"n_replicas": 2},
    "pfc_forest": {"n_trees": 4, "trees_per_task": 2, "n_folds": 2},
    "screening": {"variants": [], "n_folds": 3, "n_inner": 2, "n_trees": 6, "trees_per_task": 6,
                  "n_repeats": 1, "k_grid": [4, 8]},
    "forest": {"n_trees": 8, "trees_per_task": 4, "n_folds": 3, "ablations": [],
               "baselines": ["logistic"]},
    "evaluation": {"n_resamples": 50},
    "rectangle_forest": {"n_trees": 4, "n_folds": 2, "beta_sweep": [0.5], "omega_sweep": [],
                         "trees_sweep": [2], "subsets": ["rgb"], "n_resamples": 100},
    # the transparent-object sweep and study (off by default): on here, at one missing ratio
    "depth_sweep": {"enabled": True, "ratios": [0.5]},
    "transparent_study": {"n_trees": 4, "n_inner_folds": 2, "n_resamples": 100, "target": "any"},
    "target_study": {"n_resamples": 200},
    # the physics check is off by default: on here, so its stages' contracts run the real path
    "convex_parts": {"enabled": True},
    "grasp_sim": {"n_per_object": 2},
}


def _placed(stage_name: str, wanted: dict[str, Any]) -> dict[str, Any]:
    """``wanted`` as a params mapping of the stage: each name where its params class has it
    (top level first, else the first nested group that has it); names it lacks are dropped."""
    s = registry_stages().get(stage_name)
    if s is None:
        return {}
    default = build_params(s.params, {}, stage_name)
    top = {f.name for f in dataclasses.fields(s.params)}
    out: dict[str, Any] = {}
    for k, v in wanted.items():
        if k in top:
            out[k] = v
            continue
        for f in dataclasses.fields(s.params):
            sub = getattr(default, f.name)
            if dataclasses.is_dataclass(sub) and k in {g.name for g in dataclasses.fields(sub)}:
                out.setdefault(f.name, {})[k] = v
                break
    return out


# =============================================================================================
# the shared data
# =============================================================================================
def write_contract_catalog(folder: Path) -> Path:
    """The contract catalog: every entry kind a stage can apply to (objects, rendered scenes,
    real captures) and user grasps, small enough for the whole DAG to run in seconds."""
    folder.mkdir(parents=True, exist_ok=True)
    for oid in OBJECTS:
        (folder / "meshes" / oid).mkdir(parents=True, exist_ok=True)
        shutil.copyfile(ycb(oid), folder / "meshes" / oid / "model.obj")
    (folder / "rs").mkdir(exist_ok=True)
    for name in CAPTURES:
        shutil.copyfile(SHARED / "captures/realsense_tabletop/npz" / f"{name}.npz", folder / "rs" / f"{name}.npz")
    import pyarrow.parquet as pq

    pq.write_table(pa.table(USER_GRASPS), folder / "user_grasps.parquet")
    # class and material (METHODS G, I): the shipped table's rows for the four scans
    table = (Path(__file__).resolve().parents[1] / "catalog" / "categories" / "ycb.csv").read_text().splitlines()
    (folder / "categories.csv").write_text("\n".join([table[0]] + [r for r in table[1:]
                                                                    if r.split(",")[0] in OBJECTS]) + "\n")
    cat = {
        "sources": {
            "ycb": {"kind": "meshes", "glob": "meshes/*/model.obj", "units": "m", "id": "{parent}",
                    "categories": "categories.csv"},
            "planner": {"kind": "grasps", "path": "user_grasps.parquet"},
            "bin": {"kind": "rendered_scenes", "meshes": "ycb", "scenes": 8,
                    "render": {"objects_per_scene": [3, 4], "width": 320, "height": 240,
                               "fx": 300.0, "fy": 300.0, "bin_height": 0.05, "pack": False,
                               # half the scans clear (METHODS H1), on all three backgrounds
                               "transparent_fraction": 0.5,
                               "backgrounds": ["matte", "patterned", "reflective"]}},
            # stacked rigid / deformable layouts (METHODS I1): two of the three-layer type and two
            # of a rigid object on a sheet (the unit tests build the other two types), so the
            # study's stratified bootstrap has two layouts per type to draw from
            "stacks": {"kind": "rendered_scenes", "meshes": "ycb", "scenes": 4,
                       "render": {"objects_per_scene": [3, 3], "width": 320, "height": 240,
                                  "fx": 300.0, "fy": 300.0, "bin_height": 0.05, "pack": False,
                                  "material_looks": True,
                                  "layouts": ["multi_layer", "rigid_on_deformable"]}},
            "rs": {"kind": "captures", "format": "npz", "glob": "rs/*.npz", "depth_units": "m"},
        },
        "params": {k: p for k, v in PARAMS.items() if (p := _placed(k, v))},
    }
    path = folder / "catalog.yaml"
    path.write_text(yaml.safe_dump(cat, sort_keys=False))
    return path


def _copy_store(src: Path, dst: Path) -> Path:
    """A copy of a local store (modification times kept, the run lock left out)."""
    shutil.copytree(src, dst, ignore=shutil.ignore_patterns(".lock"))
    return dst


def _params_of(plan: Plan, s: decl.Stage) -> dict[str, Any]:
    """What ``run_batch`` takes as params: the stage's own and those its ParamsOf inputs name."""
    return {n: plan.params[n] for n in (s.name, *s.upstream) if n in plan.params}


@dataclass
class EntryStore:
    """A planned store with every per-entry unit computed in-process (``run_batch``, DAG order).

    ``call`` runs one unit's function on the unit's real inputs, exactly as ``run_batch`` wires
    them; ``fresh`` holds each stage's first such call of every entry (shared by the checks
    that only look at the output or at the inputs around it)."""

    catalog: Path
    root: Path
    plan: Plan
    summaries: dict[str, list[dict]]
    _fresh: dict[str, "FreshCalls"] = field(default_factory=dict, repr=False)

    @property
    def store(self) -> Store:
        return Store(self.root)

    def units(self, s: decl.Stage) -> list[Unit]:
        return [self.plan.units[(s.name, e)] for e in self.plan.entries_of(s)]

    def batch(self, s: decl.Stage, units: list[Unit], root: Path, *, entries=None,
              fingerprints=None) -> list[dict]:
        """``run_batch`` of ``units`` into the store at ``root``."""
        plan = self.plan
        return run_batch(s.name, units, entries or plan.entries, _params_of(plan, s), plan.seed,
                         str(root), fingerprints or plan.fingerprints, plan.grasp_sources,
                         gripper=plan.gripper if s.uses_gripper else None)

    def kwargs(self, s: decl.Stage, entry_id: str, *, seed: int | None = None, entry=None,
               fingerprint: str | None = None) -> dict[str, Any]:
        """The unit's keyword arguments as ``run_batch`` builds them (loaded values decoded
        afresh from the store, never from the worker cache)."""
        execute._LOADED.clear()
        plan = self.plan
        return stage_kwargs(s, plan.units[(s.name, entry_id)], entry or plan.entries[entry_id],
                            store=self.store, seed=plan.seed if seed is None else seed,
                            fingerprint=fingerprint or plan.fingerprints[entry_id],
                            params_of=_params_of(plan, s), grasp_sources=plan.grasp_sources,
                            gripper=plan.gripper if s.uses_gripper else None)

    def call(self, s: decl.Stage, kwargs: dict[str, Any], scramble: int = 0) -> decl.UnitOutput:
        """The stage function on ``kwargs`` (global random state scrambled first)."""
        _scramble_global_random(scramble)
        return as_unit_output(s.func(**kwargs, params=self.plan.params[s.name]))

    def stored(self, s: decl.Stage, entry_id: str) -> dict[str, bytes]:
        """The bytes of the unit ``run_batch`` stored (see :func:`unit_bytes`)."""
        key = self.plan.units[(s.name, entry_id)].key
        m = self.store.unit_marker(s.name, key)
        assert m is not None and m["status"] == "ok", (
            f"{s.name}/{entry_id}: the clean catalog's unit is not ok: {m and m.get('reason')}")
        out = {}
        if m["table"]:
            out["table"] = self.store.read_bytes(Store._unit_rel(s.name, key, ".parquet"))
        if m["arrays"]:
            out.update(_array_bytes(self.store.read_unit_arrays(s.name, key)))
        return out

    def fresh(self, s: decl.Stage) -> "FreshCalls":
        """One call of the stage function per entry (memoised), with what the call changed:
        in-memory inputs (compared before/after) and files (the store and the catalog's)."""
        if s.name not in self._fresh:
            before = _tree(self.root), _tree(self.catalog.parent)
            calls = {}
            for i, eid in enumerate(self.plan.entries_of(s)):
                kw = self.kwargs(s, eid)
                held = _snapshot(kw)
                try:
                    out, err = self.call(s, kw, scramble=1000 + i), None
                except Exception as exc:  # noqa: BLE001 (a check reports it)
                    out, err = None, _described(exc)
                calls[eid] = FreshCall(out, err, _changed(held, _snapshot(kw)))
            self._fresh[s.name] = FreshCalls(calls, _tree_diff(before[0], _tree(self.root)),
                                             _tree_diff(before[1], _tree(self.catalog.parent)))
        return self._fresh[s.name]


@dataclass
class FreshCall:
    output: decl.UnitOutput | decl.DatasetOutput | None
    error: str | None
    changed_inputs: list[str]


@dataclass
class FreshCalls:
    calls: dict[str, FreshCall]
    store_changes: list[str]
    catalog_changes: list[str]


def build_entry_store(catalog: Path, root: Path, seed: int = SEED) -> EntryStore:
    """Plan ``catalog`` into a new store at ``root`` and compute every per-entry unit in-process,
    one batch per stage, in DAG order."""
    store = Store(root)
    plan = make_plan(read_catalog(catalog), store, seed=seed)
    es = EntryStore(catalog, Path(root), plan, {})
    for s in plan.stages:
        es.summaries[s.name] = es.batch(s, es.units(s), Path(root))
    return es


@dataclass
class DatasetStore:
    """The entry store's datasets committed, and every dataset stage run on them in-process
    (``run_dataset_stages`` with the serial ``map``)."""

    entry: EntryStore
    root: Path
    datasets: dict[str, dict]     # the committed per-entry datasets (name -> store info)
    outputs: dict[str, dict]      # what the dataset stages committed
    stats: dict[str, dict]
    _fresh: dict[str, FreshCalls] = field(default_factory=dict, repr=False)

    @property
    def store(self) -> Store:
        return Store(self.root)

    @property
    def plan(self) -> Plan:
        return self.entry.plan

    def available(self, s: decl.Stage | None = None) -> dict[str, dict]:
        """Every committed dataset (less ``s``'s own outputs)."""
        out = {**self.datasets, **self.outputs}
        return {k: v for k, v in out.items() if s is None or k not in s.outputs}

    def unit_notes(self, store: Store):
        from graspforge.pipeline.runner import _ok_markers

        return lambda st: _ok_markers(self.plan, store, st)

    def run(self, stages: list[decl.Stage], root: Path, datasets: dict[str, dict] | None = None):
        """``run_dataset_stages`` on the store at ``root`` (serial map, the plan's params)."""
        store = Store(root)
        return run_dataset_stages(stages, self.plan.dataset_params, self.plan.seed, store,
                                  self.available(stages[0]) if datasets is None else datasets,
                                  lambda _st: serial_map, self.unit_notes(store), echo=lambda *_: None)

    def read(self, name: str):
        info = self.available()[name]
        return self.store.read_dataset(name, info)

    def kwargs(self, s: decl.Stage, *, seed: int | None = None, read: Callable[[str], Any] | None = None,
               has: Callable[[str], bool] | None = None) -> dict[str, Any]:
        """The stage's keyword arguments as ``run_dataset_stages`` builds them."""
        avail = self.available(s)
        present = {n for n in (*s.datasets_in, *s.datasets_optional)
                   if n in avail and avail[n].get("rows", 1) > 0}
        return dataset_kwargs(s, read=read or self.read, has=has or (lambda n: n in present),
                              seed=self.plan.seed if seed is None else seed, map=serial_map,
                              unit_notes=self.unit_notes(self.entry.store))

    def call(self, s: decl.Stage, kwargs: dict[str, Any], scramble: int = 0) -> decl.DatasetOutput:
        _scramble_global_random(scramble)
        out = s.func(**kwargs, params=self.plan.dataset_params[s.name])
        assert isinstance(out, decl.DatasetOutput), (
            f"dataset stage {s.name} returned {type(out).__name__}, not a DatasetOutput")
        return out

    def fresh(self, s: decl.Stage) -> FreshCalls:
        """One call of the dataset stage (memoised), with what it changed (see EntryStore.fresh)."""
        if s.name not in self._fresh:
            before = _tree(self.root)
            kw = self.kwargs(s)
            held = _snapshot(kw)
            try:
                out, err = self.call(s, kw, scramble=2000), None
            except Exception as exc:  # noqa: BLE001
                out, err = None, _described(exc)
            self._fresh[s.name] = FreshCalls({"dataset": FreshCall(out, err, _changed(held, _snapshot(kw)))},
                                             _tree_diff(before, _tree(self.root)), [])
        return self._fresh[s.name]


def build_dataset_store(entry: EntryStore, root: Path) -> DatasetStore:
    """Copy the entry store to ``root``, commit its datasets and run every dataset stage."""
    from graspforge.pipeline.runner import _commit_datasets

    _copy_store(entry.root, root)
    store = Store(root)
    datasets, _, _ = _commit_datasets(entry.plan, store)
    ds = DatasetStore(entry, Path(root), datasets, {}, {})
    ds.outputs, ds.stats, _ = ds.run(entry.plan.dataset_stages, root, datasets=datasets)
    return ds


@dataclass
class WorkerStores:
    """Two real runs of the catalog (``run_pipeline``): on one worker and on two."""

    one: Path
    two: Path
    manifests: dict[int, dict]


def build_worker_stores(catalog: Path, folder: Path, scheduler1: str, scheduler2: str) -> WorkerStores:
    """Run the whole catalog on the cluster of one worker and on that of two."""
    from graspforge.pipeline.runner import RunOptions, run_pipeline

    manifests = {}
    for n, sched in ((1, scheduler1), (2, scheduler2)):
        res = run_pipeline(catalog, folder / f"workers{n}", RunOptions(scheduler=sched, seed=SEED,
                                                                      progress=False))
        manifests[n] = res.manifest
    return WorkerStores(folder / "workers1", folder / "workers2", manifests)


class ContractData(Protocol):
    """What a check is handed: the shared stores (built on first use) and a scratch folder."""

    entry: EntryStore
    dataset: DatasetStore
    workers: WorkerStores
    tmp: Path


# =============================================================================================
# helpers
# =============================================================================================
def _scramble_global_random(k: int) -> None:
    """Reseed the global generators (a stage must never draw from them)."""
    np.random.seed(7919 * k + 13)
    random.seed(7919 * k + 13)


def _described(exc: BaseException) -> str:
    return f"{type(exc).__name__}: {exc}\n" + "".join(traceback.format_exception(exc, limit=-4))


def _array_bytes(arrays: dict[str, Any] | None) -> dict[str, bytes]:
    out = {}
    for k, v in sorted((arrays or {}).items()):
        a = np.asarray(v)
        out[f"array {k}"] = f"{a.dtype.str}{a.shape}".encode() + np.ascontiguousarray(a).tobytes()
    return out


def unit_bytes(out: decl.UnitOutput) -> dict[str, bytes]:
    """A unit's output as bytes: the table as Parquet (``write_parquet_bytes``, what the store
    writes), each array as dtype + shape + its bytes."""
    b = {"table": write_parquet_bytes(out.table)} if out.table is not None else {}
    return {**b, **_array_bytes(out.arrays)}


def dataset_bytes(out: decl.DatasetOutput) -> dict[str, bytes]:
    """A dataset stage's output as bytes: tables as Parquet, artifacts file by file."""
    b = {f"table {n}": write_parquet_bytes(t) for n, t in sorted(out.tables.items())}
    for n, art in sorted(out.artifacts.items()):
        b[f"artifact {n} format"] = str(art.format).encode()
        for f, data in art.files.items():
            b[f"artifact {n}/{f}"] = bytes(data)
    return b


def _bytes_diff(a: dict[str, bytes], b: dict[str, bytes]) -> list[str]:
    return sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k))


def _table_diff(a: bytes, b: bytes) -> str:
    """Which columns of two Parquet tables differ (for messages)."""
    import pyarrow.parquet as pq

    ta, tb = (pq.read_table(pa.BufferReader(x)) for x in (a, b))
    if ta.schema != tb.schema or ta.num_rows != tb.num_rows:
        return f"{ta.num_rows} rows {ta.schema.names} vs {tb.num_rows} rows {tb.schema.names}"
    cols = [c for c in ta.column_names if not ta.column(c).equals(tb.column(c))]
    return f"columns {cols} differ" if cols else "same values, other bytes"


def _tree(root: Path) -> dict[str, tuple[int, int, str]]:
    """rel path -> (size, mtime_ns, sha256) of every file under ``root``."""
    out = {}
    if not root.exists():
        return out
    for p in sorted(root.rglob("*")):
        if p.is_file() and p.name != ".lock":
            st = p.stat()
            out[str(p.relative_to(root))] = (st.st_size, st.st_mtime_ns, sha256_file(p))
    return out


def _tree_diff(before: dict, after: dict) -> list[str]:
    """'added x', 'removed x', 'rewritten x' (bytes), 'touched x' (mtime only)."""
    out = [f"added {k}" for k in sorted(set(after) - set(before))]
    out += [f"removed {k}" for k in sorted(set(before) - set(after))]
    for k in sorted(set(before) & set(after)):
        if before[k][2] != after[k][2]:
            out.append(f"rewritten {k}")
        elif before[k][1] != after[k][1]:
            out.append(f"touched {k}")
    return out


def _snapshot(obj: Any, path: str = "", out: dict | None = None, seen: set | None = None) -> dict[str, bytes]:
    """Everything of an in-memory input that a stage could change, by path → bytes: arrays
    (dtype, shape, bytes), tables (Parquet), meshes (vertices, faces), dataclass fields,
    mappings and sequences, scalars; generators and file handles are left out."""
    import trimesh

    out = {} if out is None else out
    seen = set() if seen is None else seen
    if isinstance(obj, (np.random.Generator, execute.EntryFiles)) or callable(obj):
        return out
    if isinstance(obj, (np.ndarray, np.generic)):
        a = np.asarray(obj)
        out[path] = f"{a.dtype.str}{a.shape}".encode() + (a.tobytes() if a.dtype != object else repr(a.tolist()).encode())
        return out
    if id(obj) in seen:
        return out
    if isinstance(obj, pa.Table):
        out[path] = write_parquet_bytes(obj)
    elif isinstance(obj, trimesh.Trimesh):
        seen.add(id(obj))
        _snapshot(np.asarray(obj.vertices), f"{path}.vertices", out, seen)
        _snapshot(np.asarray(obj.faces), f"{path}.faces", out, seen)
    elif dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        seen.add(id(obj))
        for f in dataclasses.fields(obj):
            _snapshot(getattr(obj, f.name), f"{path}.{f.name}", out, seen)
    elif isinstance(obj, dict):
        seen.add(id(obj))
        for k, v in obj.items():
            _snapshot(v, f"{path}[{k!r}]", out, seen)
    elif isinstance(obj, (list, tuple)):
        seen.add(id(obj))
        for i, v in enumerate(obj):
            _snapshot(v, f"{path}[{i}]", out, seen)
    elif obj is None or isinstance(obj, (str, bytes, int, float, bool)):
        out[path] = repr(obj).encode()
    elif hasattr(obj, "shape") and hasattr(obj, "dtype") and hasattr(obj, "__getitem__"):  # zarr array
        _snapshot(np.asarray(obj[...]), path, out, seen)
    elif hasattr(obj, "arrays") and callable(getattr(obj, "arrays")):  # zarr group
        for name, arr in sorted(obj.arrays()):
            _snapshot(np.asarray(arr[...]), f"{path}/{name}", out, seen)
    return out


def _changed(before: dict[str, bytes], after: dict[str, bytes]) -> list[str]:
    return sorted(k.lstrip(".") for k in set(before) | set(after) if before.get(k) != after.get(k))


def _ok_reason(stage_name: str, exc: BaseException) -> str:
    reason = str(exc).strip()
    assert reason, f"{stage_name} raised BadInput with an empty reason"
    return reason


def _entry_ids(s: decl.Stage, data: ContractData) -> list[str]:
    """Every entry the stage has a unit for; the catalog must give it every kind it applies to."""
    plan = data.entry.plan
    ids = plan.entries_of(s)
    assert ids, f"{s.name} has no unit in the contract catalog"
    kinds = {plan.entries[e].kind for e in ids}
    assert set(s.kinds) <= kinds, (f"{s.name} applies to {s.kinds} but the contract catalog "
                                   f"gives it only {sorted(kinds)}: add such entries")
    return ids


def _fingerprint(entry) -> str:
    """The content fingerprint ``make_plan`` gives an entry's files."""
    if entry.kind == "object":
        return sha256_file(entry.path)
    return digest([sha256_file(p) for p in getattr(entry, "paths", ())])


def _with_paths(entry, new: dict[str, str]):
    """``entry`` reading ``new[old path]`` instead of each of its files."""
    if entry.kind == "object":
        return dataclasses.replace(entry, path=new.get(entry.path, entry.path))
    if hasattr(entry, "paths"):
        return dataclasses.replace(entry, paths=tuple(new.get(p, p) for p in entry.paths))
    return entry


def _entry_paths(entry) -> list[str]:
    return [entry.path] if entry.kind == "object" else list(getattr(entry, "paths", ()))


def _patched(cls, name: str, fail_on: int, counter: list[int] | None = None):
    """Context: ``cls.name`` raises OSError on its ``fail_on``-th call (counted in ``counter``)."""
    real = getattr(cls, name)
    calls = counter if counter is not None else [0]

    def failing(self, *a, **k):
        calls[0] += 1
        if calls[0] == fail_on:
            raise OSError(f"injected failure in {cls.__name__}.{name} (call {fail_on})")
        return real(self, *a, **k)

    @contextlib.contextmanager
    def ctx():
        setattr(cls, name, failing)
        try:
            yield calls
        finally:
            setattr(cls, name, real)

    return ctx()


def _cache_files(root: Path, stage_name: str) -> dict[str, bytes]:
    """The unit files of a stage: every non-marker file's bytes, and each marker's outcome
    (its timings left out)."""
    out = {}
    base = root / "cache" / stage_name
    for p in sorted(base.rglob("*")) if base.exists() else []:
        if not p.is_file():
            continue
        rel = str(p.relative_to(base))
        if p.suffix == ".json":
            m = json.loads(p.read_text())
            keep = {k: m.get(k) for k in ("status", "reason", "rows", "table", "arrays", "entry_id",
                                          "fingerprint", "key", "outputs")}
            out[rel] = canonical_json(keep).encode()
        else:
            out[rel] = p.read_bytes()
    return out


def _committed_files(root: Path, names: tuple[str, ...]) -> dict[str, bytes]:
    """Bytes of every committed file of the datasets ``names`` (as current.json names them)."""
    cur = json.loads((root / "current.json").read_text())["datasets"]
    out = {}
    for name in names:
        if name not in cur:
            continue
        folder = root / cur[name]["path"]
        for p in sorted(folder.rglob("*")):
            if p.is_file():
                out[f"{name}/{p.relative_to(folder)}"] = p.read_bytes()
    return out


# -- validation of an output against the declaration -------------------------------------------
def _unit_problems(s: decl.Stage, out: decl.UnitOutput, params: Any) -> list[str]:
    """Why a unit's output is not what its datasets declare (empty: it is)."""
    problems = []
    schema = table_schema(s, params)
    if schema is None and out.table is not None:
        problems.append("returned a table, but none of its outputs stores one")
    elif schema is not None:
        if out.table is None:
            problems.append(f"returned no table; its output {s.outputs[0]!r} stores one")
        elif not isinstance(out.table, pa.Table):
            problems.append(f"table is a {type(out.table).__name__}, not a pyarrow Table")
        elif not out.table.schema.equals(schema):
            problems.append(f"table schema differs from table_schema():\n{out.table.schema}\n"
                            f"--- expected ---\n{schema}")
    try:
        specs = array_specs(s, params)
    except Exception as exc:  # noqa: BLE001 (the declaration's shapes cannot be resolved)
        return problems + [f"array_specs({s.name}) fails: {type(exc).__name__}: {exc}"]
    zarr = [schemas.DATASETS[o] for o in s.outputs if schemas.DATASETS[o].format == "zarr"]
    arrays = out.arrays or {}
    if zarr and set(arrays) != set(specs):
        problems.append(f"arrays {sorted(arrays)} != declared {sorted(specs)}")
    aligned = any(z.aligned_with for z in zarr)
    rows = set()
    axes: dict[str, int] = {}  # a named axis (H, W, B, D) has one size across the unit's arrays
    for name, (dtype, shape) in specs.items():
        if name not in arrays:
            continue
        a = np.asarray(arrays[name])
        if a.dtype != np.dtype(dtype):
            problems.append(f"array {name}: dtype {a.dtype}, declared {dtype}")
        trailing = a.shape[1:] if aligned else a.shape
        declared = f"{'(N, ' if aligned else '('}{', '.join(map(str, shape))})"
        if len(trailing) != len(shape) or (aligned and a.ndim == 0):
            problems.append(f"array {name}: shape {a.shape}, declared {declared}")
            continue
        for got, want in zip(trailing, shape):
            if isinstance(want, str):
                if axes.setdefault(want, got) != got:
                    problems.append(f"array {name}: axis {want} is {got}, {axes[want]} in another array")
            elif got != want:
                problems.append(f"array {name}: shape {a.shape}, declared {declared}")
                break
        if aligned:
            rows.add(a.shape[0])
    if aligned and len(rows) > 1:
        problems.append(f"row-aligned arrays have different row counts {sorted(rows, key=str)}")
    for name, a in arrays.items():
        if not isinstance(a, np.ndarray) or a.dtype == object:
            problems.append(f"array {name} is not a plain ndarray (npz stores them without pickle)")
    return problems


def _dataset_problems(s: decl.Stage, out: decl.DatasetOutput, params: Any, complete: bool) -> list[str]:
    problems = []
    got = set(out.tables) | set(out.artifacts)
    if got - set(s.outputs):
        problems.append(f"undeclared outputs {sorted(got - set(s.outputs))}")
    if complete and set(s.outputs) - got:
        problems.append(f"declared outputs missing: {sorted(set(s.outputs) - got)}")
    for name, t in out.tables.items():
        if name not in schemas.DATASETS:
            problems.append(f"table {name!r} has no dataset spec")
            continue
        want = schemas.DATASETS[name].table_schema(params)
        if not isinstance(t, pa.Table) or not t.schema.equals(want):
            problems.append(f"table {name}: schema differs from its spec's table_schema():\n"
                            f"{getattr(t, 'schema', type(t).__name__)}\n--- expected ---\n{want}")
    for name, art in out.artifacts.items():
        if name in schemas.DATASETS:
            problems.append(f"artifact {name!r} is declared as a table dataset")
        if not isinstance(art, decl.Artifact) or not str(art.format) or not art.files:
            problems.append(f"artifact {name!r}: not an Artifact with a format and files")
        elif not all(isinstance(k, str) and isinstance(v, (bytes, bytearray)) for k, v in art.files.items()):
            problems.append(f"artifact {name!r}: files must be name -> bytes")
    return problems


# =============================================================================================
# the checks
# =============================================================================================
def check_deterministic(s: decl.Stage, data: ContractData) -> None:
    """Same inputs and seed → identical output bytes. Per-entry stages: on every entry the
    stage has a unit for (every kind it applies to), a fresh call of the function (global random
    state reseeded) equals, byte for byte, the unit ``run_batch`` stored when the store was
    built (table as Parquet, each array's dtype, shape and bytes). Dataset stages: two calls on
    the committed datasets (the global random state reseeded between them) give identical
    tables (Parquet bytes) and artifact files."""
    if s.per == "dataset":
        first = data.dataset.fresh(s).calls["dataset"]
        assert first.error is None, f"{s.name} failed on the contract datasets: {first.error}"
        again = data.dataset.call(s, data.dataset.kwargs(s), scramble=2001)
        a, b = dataset_bytes(first.output), dataset_bytes(again)
        assert not _bytes_diff(a, b), f"{s.name} is not deterministic: {_bytes_diff(a, b)} differ"
        return
    fresh = data.entry.fresh(s)
    bad = []
    for eid in _entry_ids(s, data):
        call = fresh.calls[eid]
        assert call.error is None, f"{s.name}/{eid} failed: {call.error}"
        stored, now = data.entry.stored(s, eid), unit_bytes(call.output)
        for k in _bytes_diff(stored, now):
            why = _table_diff(stored[k], now[k]) if k == "table" and k in stored and k in now else ""
            bad.append(f"{eid}: {k} {why}")
    assert not bad, f"{s.name} is not deterministic (stored unit vs a fresh call): {bad}"


def check_output_schema(s: decl.Stage, data: ContractData) -> None:
    """Per-entry stages, on every entry: the table's schema equals ``table_schema(stage,
    params)`` (no table where it declares none) and the arrays are exactly those of
    ``array_specs(stage, params)`` with their dtypes and (trailing, for row-aligned arrays)
    shapes; unit-side arrays of a stage without a Zarr output must be plain ndarrays. Dataset
    stages: it returns every declared output and nothing else; each table's schema equals its
    spec's ``table_schema(params)``, each artifact has a format and byte files."""
    if s.per == "dataset":
        call = data.dataset.fresh(s).calls["dataset"]
        assert call.error is None, f"{s.name} failed on the contract datasets: {call.error}"
        problems = _dataset_problems(s, call.output, data.dataset.plan.dataset_params[s.name], True)
        assert not problems, f"{s.name}: " + "\n".join(problems)
        return
    fresh = data.entry.fresh(s)
    bad = {}
    for eid in _entry_ids(s, data):
        call = fresh.calls[eid]
        assert call.error is None, f"{s.name}/{eid} failed: {call.error}"
        problems = _unit_problems(s, call.output, data.entry.plan.params[s.name])
        if problems:
            bad[eid] = problems
    assert not bad, f"{s.name}: outputs differ from the declaration: " + json.dumps(bad, indent=1)


def check_inputs_untouched(s: decl.Stage, data: ContractData) -> None:
    """A call changes none of its inputs: no file of the store or of the catalog (meshes,
    captures) is added, removed, rewritten or touched (mtime), and no in-memory input changes
    (mesh vertices and faces, frame arrays and fields, upstream tables and arrays, scene
    objects, user grasps, params of other stages; for dataset stages the dataset tables, the
    Zarr arrays and the unit notes), compared before and after the call on every entry."""
    fresh = (data.dataset if s.per == "dataset" else data.entry).fresh(s)
    changed = {e: c.changed_inputs for e, c in fresh.calls.items() if c.changed_inputs}
    assert not fresh.store_changes, f"{s.name} changed the store: {fresh.store_changes[:10]}"
    assert not fresh.catalog_changes, f"{s.name} changed the catalog's files: {fresh.catalog_changes[:10]}"
    assert not changed, f"{s.name} changed its in-memory inputs: {changed}"
    assert all(c.error is None for c in fresh.calls.values()), (
        f"{s.name} failed: {[c.error for c in fresh.calls.values() if c.error][:1]}")


def check_rerun_writes_nothing(s: decl.Stage, data: ContractData) -> None:
    """On a copy of the store where everything is computed: per-entry stages — ``run_batch`` of
    all the stage's units again reports every unit "cached"; dataset stages — a second
    ``run_dataset_stages`` (the first built the store) reports the stage ok and cached. Either
    way no file of the store is added, removed, rewritten or touched."""
    if s.per == "dataset":
        root = _copy_store(data.dataset.root, data.tmp / "store")
        before = _tree(root)
        _, stats, _ = data.dataset.run([s], root)
        assert stats[s.name].get("cached") is True and stats[s.name]["status"] == "ok", (
            f"{s.name} rerun: {stats[s.name]}")
    else:
        root = _copy_store(data.entry.root, data.tmp / "store")
        before = _tree(root)
        out = data.entry.batch(s, data.entry.units(s), root)
        assert [r["status"] for r in out] == ["cached"] * len(out), (
            f"{s.name} rerun: {[(r['entry_id'], r['status']) for r in out]}")
    changes = _tree_diff(before, _tree(root))
    assert not changes, f"{s.name} rerun wrote to the store: {changes[:10]}"


def check_resume_after_failure(s: decl.Stage, data: ContractData) -> None:
    """A failure injected mid-run, then a rerun, gives exactly the clean run's files.
    Per-entry stages: on a copy of the store without the stage's units, ``Store.write_unit``
    raises on its 2nd call (the 2nd unit of the batch), the batch fails; the rerun reports the
    1st unit cached and computes the rest; the stage's unit files (tables, arrays, and each
    marker's outcome) equal those of the clean store. Dataset stages: on a copy without the
    stage's marker and outputs, the 2nd store write of the stage (a commit of an output, or
    its marker) raises; the rerun commits outputs whose files equal the clean store's."""
    if s.per == "dataset":
        ds = data.dataset
        root = _copy_store(ds.root, data.tmp / "store")
        shutil.rmtree(root / "cache" / s.name)
        for name in s.outputs:
            shutil.rmtree(root / ds.outputs[name]["path"])
        counter = [0]
        with _patched(Store, "commit_table", 2, counter), _patched(Store, "commit_artifact", 2, counter), \
                _patched(Store, "write_unit", 2, counter):
            try:
                ds.run([s], root)
            except OSError:
                pass
            else:
                raise AssertionError(f"{s.name}: the injected failure did not stop the stage "
                                     f"({counter[0]} store writes)")
        outputs, stats, _ = ds.run([s], root)
        assert stats[s.name]["status"] == "ok" and not stats[s.name].get("cached"), stats[s.name]
        assert _cache_files(root, s.name) == _cache_files(ds.root, s.name), f"{s.name}: marker differs after resume"
        for name in s.outputs:
            a = {p.relative_to(root / outputs[name]["path"]): p.read_bytes()
                 for p in (root / outputs[name]["path"]).rglob("*") if p.is_file()}
            b = {p.relative_to(ds.root / ds.outputs[name]["path"]): p.read_bytes()
                 for p in (ds.root / ds.outputs[name]["path"]).rglob("*") if p.is_file()}
            assert outputs[name]["path"] == ds.outputs[name]["path"] and a == b, (
                f"{s.name}: output {name} differs after resume")
        return
    units = data.entry.units(s)
    assert len(units) >= 2, f"{s.name}: the contract catalog gives it {len(units)} unit(s); a batch needs 2"
    root = _copy_store(data.entry.root, data.tmp / "store")
    shutil.rmtree(root / "cache" / s.name)
    with _patched(Store, "write_unit", 2) as calls:
        try:
            data.entry.batch(s, units, root)
        except OSError:
            pass
        else:
            raise AssertionError(f"{s.name}: the injected failure did not stop the batch ({calls[0]} writes)")
    out = data.entry.batch(s, units, root)
    assert [r["status"] for r in out] == ["cached"] + ["ok"] * (len(units) - 1), (
        f"{s.name} resume: {[(r['entry_id'], r['status'], r.get('reason')) for r in out]}")
    a, b = _cache_files(root, s.name), _cache_files(data.entry.root, s.name)
    assert a == b, f"{s.name}: unit files differ after resume: {_bytes_diff(a, b)[:10]}"


# -- empty input ----------------------------------------------------------------------------
def _empty_loaded(up: decl.Stage, store: Store, key: str):
    """The upstream unit decoded with no rows (a mesh without vertices or faces; a frame
    whose images have no pixel rows when its index row cannot go)."""
    table = store.read_unit_table(up.name, key) if table_schema(up) is not None else None
    arrays = {k: (a[:0] if a.ndim else a) for k, a in store.read_unit_arrays(up.name, key).items()}
    try:
        return up.load(None if table is None else table.slice(0, 0), arrays)
    except Exception:  # noqa: BLE001 (a one-row index: keep the row, empty the arrays)
        return up.load(table, arrays)


def _emptied_entry(s: decl.Stage, data: ContractData, eid: str) -> tuple[dict[str, Any], list[str], bool]:
    """The unit's kwargs with every upstream data input emptied: tables of rows cut to no
    rows, row-aligned arrays too, no scene objects, no user grasps, 0-byte input files. The
    entry's own record (the table or loaded value of a stage that declares ``load``: a mesh, a
    frame) stays, unless the stage reads nothing else: then that mesh or frame is emptied (it is
    what the stage works through). Returns (kwargs, id columns of the emptied tables, whether a
    table was emptied)."""
    es = data.entry
    plan = es.plan
    entry = plan.entries[eid]
    new = {}
    for p in _entry_paths(entry):
        q = data.tmp / f"empty-{len(new)}{Path(p).suffix}"
        q.write_bytes(b"")
        new[p] = str(q)
    empty_entry = _with_paths(entry, new)
    kw = es.kwargs(s, eid, entry=empty_entry, fingerprint=_fingerprint(empty_entry))
    unit = plan.units[(s.name, eid)]
    others = any(isinstance(i, (decl.Table, decl.Arrays, decl.SceneObjects, decl.EntryFiles))
                 for i in s.inputs.values())
    ids, table_emptied = [], False
    for arg, inp in s.inputs.items():
        if isinstance(inp, decl.Table) and registry_stages()[inp.stage].load is None:
            ids.append(kw[arg].schema.names[0])
            kw[arg] = kw[arg].slice(0, 0)
            table_emptied = True
        elif isinstance(inp, decl.Arrays):
            up = registry_stages()[inp.stage]
            if any(schemas.DATASETS[o].format == "zarr" and schemas.DATASETS[o].aligned_with
                   for o in up.outputs):
                kw[arg] = {k: (a[:0] if a.ndim else a) for k, a in kw[arg].items()}
        elif isinstance(inp, decl.SceneObjects):
            kw[arg] = {}
        elif isinstance(inp, decl.UserGrasps):
            kw[arg] = []
        elif isinstance(inp, decl.Loaded) and not others:
            kw[arg] = _empty_loaded(registry_stages()[inp.stage], es.store, unit.upstream[inp.stage])
    return kw, ids, table_emptied


def _empty_dataset(name: str, value: Any):
    """A committed dataset's value with no rows (a table, or an array dataset's index and arrays)."""
    if isinstance(value, pa.Table):
        return value.slice(0, 0)
    if isinstance(value, dict) and "index" in value:
        arrays = {n: np.asarray(a[...])[:0] for n, a in sorted(value["arrays"].arrays())}
        return {"index": value["index"].slice(0, 0), "arrays": arrays}
    raise TypeError(f"no empty form of dataset {name} ({type(value).__name__})")


def check_empty_input(s: decl.Stage, data: ContractData) -> None:
    """Empty upstream data → a valid empty output of the stage's schema, or BadInput with a
    non-empty reason; never another exception. Per-entry stages, on the first entry of each
    kind: upstream tables of rows with no rows (an object without grasps, a frame without
    candidates), their row-aligned arrays too, no scene objects, no user grasps, 0-byte input
    files, and, for a stage that reads nothing but a loaded mesh or frame, that mesh or frame
    without vertices or pixel rows (the entry's own record stays otherwise). A returned output must pass the schema check, and every table that carries an
    emptied table's id column, every row-aligned array, and (when no table was emptied) every
    table must hold no rows (a stage reading only its catalog entry has nothing to empty: only
    its schema is checked). Dataset stages: every required dataset with no rows, every optional
    one absent (None, as the engine passes an empty one) and no unit notes."""
    if s.per == "dataset":
        ds = data.dataset
        kw = ds.kwargs(s, has=lambda n: True)
        for arg, inp in s.inputs.items():
            if isinstance(inp, decl.Dataset):
                kw[arg] = None if inp.optional else _empty_dataset(inp.name, kw[arg])
            elif isinstance(inp, decl.UnitNotes):
                kw[arg] = []
        try:
            out = ds.call(s, kw)
        except BadInput as exc:
            _ok_reason(s.name, exc)
            return
        except Exception as exc:  # noqa: BLE001
            raise AssertionError(f"{s.name} on empty datasets raised {_described(exc)}") from None
        problems = _dataset_problems(s, out, ds.plan.dataset_params[s.name], False)
        problems += [f"table {n} has {t.num_rows} rows" for n, t in out.tables.items() if t.num_rows]
        assert not problems, f"{s.name} on empty datasets: " + "\n".join(problems)
        return
    plan = data.entry.plan
    firsts = {}
    for eid in _entry_ids(s, data):
        firsts.setdefault(plan.entries[eid].kind, eid)
    for kind, eid in firsts.items():
        kw, ids, table_emptied = _emptied_entry(s, data, eid)
        try:
            out = data.entry.call(s, kw)
        except BadInput as exc:
            _ok_reason(s.name, exc)
            continue
        except Exception as exc:  # noqa: BLE001
            raise AssertionError(f"{s.name}/{eid} ({kind}) on empty input raised {_described(exc)}") from None
        problems = _unit_problems(s, out, plan.params[s.name])
        t = out.table
        # a stage that reads only the catalog entry (its settings: object_categories) has no
        # data to empty: its one record per entry is its whole output
        entry_only = not any(isinstance(i, (decl.Table, decl.Arrays, decl.Loaded, decl.SceneObjects,
                                            decl.UserGrasps, decl.EntryFiles)) for i in s.inputs.values())
        if t is not None and t.num_rows and not entry_only and (not table_emptied or set(ids) & set(t.column_names)):
            problems.append(f"its table has {t.num_rows} rows (of {[c for c in ids if c in t.column_names] or 'nothing'})")
        aligned = any(schemas.DATASETS[o].aligned_with for o in s.outputs
                      if schemas.DATASETS[o].format == "zarr")
        if aligned:
            problems += [f"array {k} has {len(a)} rows" for k, a in (out.arrays or {}).items() if len(a)]
        assert not problems, f"{s.name}/{eid} ({kind}) on empty input: " + "\n".join(problems)


# -- bad input ------------------------------------------------------------------------------
def _garbage(data: bytes) -> bytes:
    return np.random.default_rng(12345).integers(0, 256, size=max(len(data), 64), dtype=np.uint8).tobytes()


def _truncated(data: bytes) -> bytes:
    """The first half, cut inside a record (never right after a line break: a text file cut
    at a line break is a shorter valid file)."""
    cut = max(1, len(data) // 2)
    while cut < len(data) - 1 and data[cut - 1:cut] in (b"\n", b"\r"):
        cut += 1
    return data[:cut]


def _one_group(table: pa.Table) -> pa.Table:
    """The rows of the first scene (``frame_id``), else of the first object (``object_id``)."""
    import pyarrow.compute as pc

    for col in ("frame_id", "object_id"):
        if col in table.column_names and table.num_rows:
            first = sorted(x for x in set(table.column(col).to_pylist()) if x is not None)[0]
            return table.filter(pc.equal(table.column(col), first))
    return table


def _one_class(table: pa.Table) -> pa.Table:
    """One class: every boolean column of a table of scene or object rows (one with a
    ``frame_id`` or ``object_id``: labels, predictions) constant False; model tables (a
    feature selection) are left as they are."""
    if not {"frame_id", "object_id"} & set(table.column_names):
        return table
    for i, f in enumerate(table.schema):
        if f.type == pa.bool_():
            table = table.set_column(i, f, pa.array([False] * table.num_rows, pa.bool_()))
    return table


def _degenerate(value: Any, how: Callable[[pa.Table], pa.Table]):
    if value is None or isinstance(value, pa.Table):
        return None if value is None else how(value)
    index = value["index"]
    keep = set(how(index).column(index.schema.names[0]).to_pylist())
    mask = np.asarray([x in keep for x in index.column(index.schema.names[0]).to_pylist()], dtype=bool)
    return {"index": index.filter(pa.array(mask)),
            "arrays": {n: np.asarray(a[...])[mask] for n, a in sorted(value["arrays"].arrays())}}


def _commit_inputs(s: decl.Stage, values: dict[str, Any], root: Path) -> dict[str, dict]:
    """Commit degenerate input datasets into a scratch store; their infos."""
    store = Store(root)
    out = {}
    for name, v in values.items():
        if v is None:
            continue
        spec = schemas.DATASETS[name]
        rows = sha256_hex(write_parquet_bytes(v if isinstance(v, pa.Table) else v["index"]))
        version = digest({"contract": name, "rows": rows})[:20]
        if isinstance(v, pa.Table):
            out[name] = store.commit_table(name, spec.major, version, [v], v.schema)
        else:
            out[name] = store.commit_arrays(name, spec.major, version, v["index"], v["arrays"])
    return out


def check_bad_input(s: decl.Stage, data: ContractData) -> None:
    """Bad input → BadInput with a non-empty reason, and the engine records it and goes on.
    Stages reading files (EntryFiles): the first entry with files, its files replaced by
    garbage bytes, then by their first half (cut inside a record): a direct call raises
    BadInput; ``run_batch`` of that unit then the next one (on a copy of the store without the
    stage's units) stores a quarantined marker whose reason is that message and goes on to an
    ok unit. Dataset stages that split or resample their data (a Seed input): every input
    dataset reduced to one scene (or one object), and, where the inputs have boolean label
    columns, to one class: on one group a direct call raises BadInput and
    ``run_dataset_stages`` on those datasets committed to a scratch store reports the stage
    skipped with that reason, writes its marker and returns normally; on one class the stage
    raises BadInput the same way or returns a valid output (evaluation reports the metrics that
    are defined, NaN where both classes are needed), never another exception."""
    if s.per == "dataset":
        _check_bad_datasets(s, data)
        return
    es = data.entry
    plan = es.plan
    ids = _entry_ids(s, data)
    target = next((e for e in ids if _entry_paths(plan.entries[e])), None)
    assert target is not None, f"{s.name} reads files but no entry of the contract catalog has any"
    nxt = next(e for e in ids if e != target)
    for how in (_garbage, _truncated):
        entry = plan.entries[target]
        new = {}
        for i, p in enumerate(_entry_paths(entry)):
            q = data.tmp / f"{how.__name__}-{i}{Path(p).suffix}"
            q.write_bytes(how(Path(p).read_bytes()))
            new[p] = str(q)
        bad_entry = _with_paths(entry, new)
        fp = _fingerprint(bad_entry)
        kw = es.kwargs(s, target, entry=bad_entry, fingerprint=fp)
        try:
            es.call(s, kw)
        except BadInput as exc:
            reason = _ok_reason(s.name, exc)
        except Exception as exc:  # noqa: BLE001
            raise AssertionError(f"{s.name}/{target} on {how.__name__[1:]} files raised {_described(exc)}") from None
        else:
            raise AssertionError(f"{s.name}/{target} accepted {how.__name__[1:]} files without BadInput")
        root = data.tmp / f"store{how.__name__}"
        if not root.exists():
            _copy_store(es.root, root)
            shutil.rmtree(root / "cache" / s.name)
        units = [plan.units[(s.name, target)], plan.units[(s.name, nxt)]]
        out = es.batch(s, units, root, entries={**plan.entries, target: bad_entry},
                       fingerprints={**plan.fingerprints, target: fp})
        m = Store(root).unit_marker(s.name, units[0].key)
        assert out[0]["status"] == "quarantined" and out[0]["reason"] == reason, (
            f"{s.name}/{target}: run_batch gave {out[0]}, expected quarantined with {reason!r}")
        assert m is not None and m["status"] == "quarantined" and m["reason"] == reason, (
            f"{s.name}/{target}: stored marker {m}")
        assert out[1]["status"] in ("ok", "cached"), f"{s.name}: the batch did not go on: {out[1]}"
        shutil.rmtree(root / "cache" / s.name)  # the next variant starts without them


def _check_bad_datasets(s: decl.Stage, data: ContractData) -> None:
    ds = data.dataset
    names = [i.name for i in s.inputs.values() if isinstance(i, decl.Dataset)]
    values = {n: (ds.read(n) if n in ds.available(s) else None) for n in names}
    variants = [("one group", _one_group)]
    tables = [v if isinstance(v, pa.Table) else v["index"] for v in values.values() if v is not None]
    if any(not _one_class(t).equals(t) for t in tables):
        variants.append(("one class", _one_class))
    problems = []
    for label, how in variants:
        bad = {n: _degenerate(v, how) for n, v in values.items()}
        kw = ds.kwargs(s, read=lambda n, _b=bad: _b[n], has=lambda n, _b=bad: _b.get(n) is not None)
        try:
            out = ds.call(s, kw)
        except BadInput as exc:
            reason = _ok_reason(s.name, exc)
        except Exception as exc:  # noqa: BLE001
            problems.append(f"on {label} it raised {_described(exc)}")
            continue
        else:
            if label == "one class":  # a stage may report what is defined (metrics, NaN where
                continue              # both classes are needed) rather than refuse: no crash is the contract
            rows = {n: t.num_rows for n, t in out.tables.items()}
            problems.append(f"it accepted datasets of {label} without BadInput (returned {rows})")
            continue
        root = data.tmp / label.replace(" ", "_")
        infos = _commit_inputs(s, bad, root)
        _, stats, _ = ds.run([s], root, datasets=infos)
        st = stats[s.name]
        assert st["status"] == "skipped" and st.get("reason") == reason, (
            f"{s.name} on {label}: run_dataset_stages gave {st}, expected skipped with {reason!r}")
        m = Store(root).unit_marker(s.name, st["key"])
        assert m is not None and m["status"] == "skipped" and m["reason"] == reason, f"{s.name}: marker {m}"
    assert not problems, f"{s.name}: " + "; ".join(problems)


# -- seeds ----------------------------------------------------------------------------------
def _draws(s: decl.Stage) -> bool:
    return any(isinstance(i, (decl.Rng, decl.Seed)) for i in s.inputs.values())


def check_seed_changes_output(s: decl.Stage, data: ContractData) -> None:
    """A stage with an Rng (per-entry) or Seed (dataset) input gives other output for another
    run seed, its other inputs unchanged. Per-entry: every entry is called with the unit's
    generator of run seed 1 instead of 0. The stage must draw (advance the generator or spawn
    a child stream) on some entry, and its output bytes must differ on at least one entry; an
    entry where it drew nothing must give identical bytes. (An entry where it drew yet the
    output is the same is allowed: a random search, such as a plane fit, may settle on the
    same answer from other samples.) Dataset: the seeds derived from run seed 1 give other
    output bytes."""
    if s.per == "dataset":
        base = data.dataset.fresh(s).calls["dataset"]
        assert base.error is None, base.error
        other = data.dataset.call(s, data.dataset.kwargs(s, seed=OTHER_SEED))
        assert dataset_bytes(other) != dataset_bytes(base.output), (
            f"{s.name}: the same output for run seeds {SEED} and {OTHER_SEED}")
        return
    es = data.entry
    fresh = es.fresh(s)
    drew, differ, moved = [], [], []
    for eid in _entry_ids(s, data):
        assert fresh.calls[eid].error is None, fresh.calls[eid].error
        kw = es.kwargs(s, eid, seed=OTHER_SEED)
        rngs = [kw[a] for a, i in s.inputs.items() if isinstance(i, decl.Rng)]
        start = [r.bit_generator.state for r in rngs]
        out = es.call(s, kw)
        used = any(r.bit_generator.state != st or r.bit_generator.seed_seq.n_children_spawned
                   for r, st in zip(rngs, start))
        changed = unit_bytes(out) != unit_bytes(fresh.calls[eid].output)
        drew += [eid] if used else []
        differ += [eid] if changed else []
        moved += [eid] if changed and not used else []
    assert drew, f"{s.name} declares an Rng but drew from it on no entry of the contract catalog"
    assert differ, (f"{s.name} drew from its generator on {drew} but gave the same output for run "
                    f"seeds {SEED} and {OTHER_SEED} on every entry")
    assert not moved, f"{s.name} drew nothing on {moved} yet its output changed with the seed"


def check_seed_ignored(s: decl.Stage, data: ContractData) -> None:
    """A stage without an Rng or Seed input gives the same output bytes for any run seed: on
    every entry (dataset stages: once) a call built for run seed 1, with the global random
    state reseeded, equals the run-seed-0 call."""
    if s.per == "dataset":
        base = data.dataset.fresh(s).calls["dataset"]
        assert base.error is None, base.error
        other = data.dataset.call(s, data.dataset.kwargs(s, seed=OTHER_SEED), scramble=3000)
        assert dataset_bytes(other) == dataset_bytes(base.output), f"{s.name} output depends on the seed"
        return
    es = data.entry
    fresh = es.fresh(s)
    differ = []
    for i, eid in enumerate(_entry_ids(s, data)):
        assert fresh.calls[eid].error is None, fresh.calls[eid].error
        out = es.call(s, es.kwargs(s, eid, seed=OTHER_SEED), scramble=3000 + i)
        if unit_bytes(out) != unit_bytes(fresh.calls[eid].output):
            differ.append(eid)
    assert not differ, f"{s.name} draws nothing yet its output depends on the seed on {differ}"


# -- params ---------------------------------------------------------------------------------
def _params_cases(s: decl.Stage, data: ContractData) -> list[tuple[str, Any]]:
    plan = data.entry.plan
    run = plan.dataset_params.get(s.name) if s.per == "dataset" else plan.params.get(s.name)
    cases = [("defaults", build_params(s.params, {}, s.name))]
    if run is not None:
        cases.append(("the catalog's", run))
    return cases


def check_params_round_trip(s: decl.Stage, data: ContractData) -> None:
    """The stage's params (defaults, and those the contract catalog sets) survive
    ``canonical_json`` → ``json.loads`` → ``build_params``: an equal object of the same class
    (nested groups included) with the same canonical JSON, so a cache key names one value."""
    for label, p in _params_cases(s, data):
        assert isinstance(p, s.params), f"{s.name}: params are a {type(p).__name__}"
        text = canonical_json(p)
        try:
            back = build_params(s.params, json.loads(text), s.name)
        except Exception as exc:  # noqa: BLE001
            raise AssertionError(f"{s.name}: {label} params cannot be rebuilt from their canonical "
                                 f"JSON {text}: {_described(exc)}") from None
        assert type(back) is type(p) and back == p, (
            f"{s.name}: {label} params changed in a JSON round trip:\n{p!r}\n->\n{back!r}")
        assert canonical_json(back) == text, f"{s.name}: canonical JSON changed in a round trip"


def check_unknown_param_fails(s: decl.Stage, data: ContractData) -> None:
    """An unknown param name fails with a ValueError naming it and its dotted place
    (``params.<stage>[.<group>]``), at the top level and inside every nested group of the
    params (a ``gripper`` field, filled from the catalog's gripper spec, names the key only)."""
    bogus = "no_such_param_xyz"
    places = [((), s.name)]
    default = build_params(s.params, {}, s.name)
    for f in dataclasses.fields(s.params):
        if dataclasses.is_dataclass(getattr(default, f.name)):
            places.append(((f.name,), f"{s.name}.{f.name}"))
    for path, where in places:
        mapping: dict = {bogus: 1}
        for p in reversed(path):
            mapping = {p: mapping}
        try:
            build_params(s.params, mapping, s.name)
        except ValueError as exc:
            # a ``gripper`` field is the catalog's gripper spec (not a params group): its
            # own validation names the key, without the params path
            named = bogus in str(exc) and (path == ("gripper",) or f"params.{where}" in str(exc))
            assert named, f"{s.name}: the error does not name {where}.{bogus}: {exc}"
        except Exception as exc:  # noqa: BLE001
            raise AssertionError(f"{s.name}: unknown param {where}.{bogus} fails with "
                                 f"{type(exc).__name__}, not a ValueError naming it: "
                                 f"{_described(exc)}") from None
        else:
            raise AssertionError(f"{s.name}: unknown param {where}.{bogus} was accepted")


# -- workers --------------------------------------------------------------------------------
def check_one_and_two_workers(s: decl.Stage, data: ContractData) -> None:
    """Two real runs of the catalog (``run_pipeline`` on a Dask cluster of one worker and one
    of two) give the stage byte-identical unit files (tables, arrays, each marker's outcome)
    and byte-identical committed files of each of its outputs, none of them empty."""
    w = data.workers
    for n, m in w.manifests.items():
        if s.per == "dataset":
            assert m["dataset_stages"][s.name]["status"] == "ok", (n, m["dataset_stages"][s.name])
    if s.per != "dataset":
        a, b = _cache_files(w.one, s.name), _cache_files(w.two, s.name)
        assert a, f"{s.name}: no unit files in the one-worker store"
        assert a == b, f"{s.name}: unit files differ between 1 and 2 workers: {_bytes_diff(a, b)[:10]}"
    a, b = _committed_files(w.one, s.outputs), _committed_files(w.two, s.outputs)
    missing = [o for o in s.outputs if not any(k.startswith(o + "/") for k in a)]
    assert not missing, f"{s.name}: outputs {missing} not committed by the one-worker run"
    assert a == b, f"{s.name}: committed files differ between 1 and 2 workers: {_bytes_diff(a, b)[:10]}"


# =============================================================================================
# the generator and the driver
# =============================================================================================
def _reads_files(s: decl.Stage) -> bool:
    return any(isinstance(i, decl.EntryFiles) for i in s.inputs.values())


def yield_stage_checks(s: decl.Stage) -> Iterator[Callable[[decl.Stage, ContractData], None]]:
    """The checks that apply to ``s`` (like sklearn's ``_yield_all_checks``)."""
    yield check_params_round_trip
    yield check_unknown_param_fails
    yield check_deterministic
    yield check_output_schema
    yield check_inputs_untouched
    yield check_rerun_writes_nothing
    yield check_resume_after_failure
    yield check_empty_input
    if _reads_files(s) or (s.per == "dataset" and any(isinstance(i, decl.Seed) for i in s.inputs.values())):
        yield check_bad_input
    yield check_seed_changes_output if _draws(s) else check_seed_ignored
    yield check_one_and_two_workers


def all_stage_checks() -> list[tuple[decl.Stage, Callable]]:
    """(stage, check) for every declared stage (``declarations()``, in DAG order)."""
    order = list(registry_stages())
    decls = sorted(declarations(), key=lambda s: order.index(s.name))
    return [(s, c) for s in decls for c in yield_stage_checks(s)]


def check_stage(stage_name: str, data: ContractData) -> None:
    """Run every check that applies to one stage (like ``check_estimator``)."""
    s = registry_stages()[stage_name]
    for check in yield_stage_checks(s):
        check(s, data)
