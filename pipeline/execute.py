"""Worker side: run one batch of units of one stage and store each unit's output.

A Dask task is one batch (many entries), never one grasp. Each unit is independent: its
randomness comes from its identity (:mod:`graspforge.seeds`), its output goes to its own
content-addressed files, and bad input becomes a quarantined marker instead of an exception,
so one broken mesh or frame never takes the batch, or the run, down with it.

Every argument of a stage function is wired from its declaration's inputs
(:mod:`graspforge.stage`); nothing here knows a stage by name.
"""
from __future__ import annotations

import os
import time
import traceback
from collections import OrderedDict
from typing import Any, Callable

import pyarrow as pa

from graspforge import stage as decl
from graspforge.hashing import digest, sha256_hex
from graspforge.seeds import rng as seeded_rng

from .catalog import GraspSource
from .plan import Unit, read_user_grasps
from .registry import stages, table_schema
from .store import Store

__all__ = ["run_batch", "as_unit_output", "EntryFiles", "stage_kwargs"]


class _LRU:
    """Per-worker-process cache by unit key (content-addressed, so always valid). Dask runs a
    batch's downstream stages where its upstream results live, so the stages of one entry
    usually share one mesh (and its embree scene) or one frame instead of reloading them."""

    def __init__(self, size: int):
        self.size = size
        self.items: OrderedDict[str, Any] = OrderedDict()

    def get(self, key: str, make: Callable[[], Any]) -> Any:
        if key in self.items:
            self.items.move_to_end(key)
            return self.items[key]
        value = self.items[key] = make()
        while len(self.items) > self.size:
            self.items.popitem(last=False)
        return value


_LOADED: dict[str, _LRU] = {}


def loaded(store: Store, stage_name: str, key: str) -> Any:
    """The unit ``key`` of ``stage_name`` decoded by that stage's ``load`` (cached per worker)."""
    s = stages()[stage_name]
    if s.load is None:
        raise TypeError(f"stage {stage_name!r} declares no load, so it cannot be a Loaded input")
    cache = _LOADED.setdefault(stage_name, _LRU(s.load_cache))

    def make():
        table = store.read_unit_table(stage_name, key) if table_schema(s) is not None else None
        return s.load(table, store.read_unit_arrays(stage_name, key))

    return cache.get(key, make)


class EntryFiles:
    """The files of one entry for an :class:`graspforge.stage.EntryFiles` input: ``sizes``
    (role -> bytes on disk) and ``read()`` (role -> content), which checks the content
    against the fingerprint the run was planned with. Unreadable files raise ``BadInput``."""

    def __init__(self, entry: Any, fingerprint: str):
        self.entry, self.fingerprint = entry, fingerprint
        if entry.kind == "object":
            self.files = [("mesh", entry.path, entry.rel_path)]
        else:
            self.files = list(zip(getattr(entry, "roles", ()), getattr(entry, "paths", ()),
                                  getattr(entry, "rel_paths", ())))

    @staticmethod
    def _bad(rel: str, exc: OSError):
        from graspforge.stages import BadInput

        return BadInput(f"cannot read {rel}: {exc.strerror or exc}")

    @property
    def sizes(self) -> dict[str, int]:
        out = {}
        for role, path, rel in self.files:
            try:
                out[role] = os.stat(path).st_size
            except OSError as exc:
                raise self._bad(rel, exc) from None
        return out

    def read(self) -> dict[str, bytes]:
        from graspforge.stages import BadInput

        out = {}
        for role, path, rel in self.files:
            try:
                with open(path, "rb") as f:
                    out[role] = f.read()
            except OSError as exc:
                raise self._bad(rel, exc) from None
        shas = [sha256_hex(b) for b in out.values()]
        now = shas[0] if self.entry.kind == "object" else digest(shas)
        if out and now != self.fingerprint:
            where = self.files[0][2] if len(self.files) == 1 else self.entry.rel_path or self.entry.entry_id
            raise BadInput(f"{where} changed while the run was being planned; rerun to pick it up")
        return out


def _usable(store: Store, unit: Unit, scene_stages: tuple[str, ...]):
    """(object_id, {stage: key}) of the scene's objects whose units of every scene stage are ok."""
    for oid, *keys in unit.scene_objects:
        ks = dict(zip(scene_stages, keys))
        ms = [store.unit_marker(st, k) for st, k in ks.items()]
        if all(m is not None and m["status"] == "ok" for m in ms):
            yield oid, ks


def stage_kwargs(s: decl.Stage, unit: Unit, entry: Any, *, store: Store, seed: int,
                 fingerprint: str, params_of: dict[str, Any], grasp_sources: dict[str, GraspSource],
                 gripper: Any) -> dict[str, Any]:
    """The keyword arguments of a per-entry stage function for one unit, from its declaration."""
    kw: dict[str, Any] = {}
    usable = None
    for arg, inp in s.inputs.items():
        if isinstance(inp, decl.Entry):
            kw[arg] = entry
        elif isinstance(inp, decl.EntryFiles):
            kw[arg] = EntryFiles(entry, fingerprint)
        elif isinstance(inp, decl.Table):
            kw[arg] = store.read_unit_table(inp.stage, unit.upstream[inp.stage])
        elif isinstance(inp, decl.Arrays):
            kw[arg] = store.read_unit_arrays(inp.stage, unit.upstream[inp.stage])
        elif isinstance(inp, decl.Loaded):
            kw[arg] = loaded(store, inp.stage, unit.upstream[inp.stage])
        elif isinstance(inp, decl.SceneObjects):
            if usable is None:
                usable = list(_usable(store, unit, s.scene_stages))
            kw[arg] = {oid: loaded(store, inp.stage, ks[inp.stage]) for oid, ks in usable}
        elif isinstance(inp, decl.ParamsOf):
            kw[arg] = params_of[inp.stage]
        elif isinstance(inp, decl.Gripper):
            kw[arg] = gripper
        elif isinstance(inp, decl.UserGrasps):
            kw[arg] = [(name, read_user_grasps(grasp_sources[name], unit.entry_id))
                       for name, _ in unit.user_grasps]
        elif isinstance(inp, decl.Rng):
            kw[arg] = seeded_rng(seed, s.name, unit.entry_id)
        else:  # the declaration's own check refuses these; a new Input type needs wiring here
            raise TypeError(f"stage {s.name}: no wiring for input {arg!r} ({type(inp).__name__})")
    return kw


def as_unit_output(result: Any) -> decl.UnitOutput:
    """A stage's return value as a UnitOutput (a Table, a dict of arrays, or one already)."""
    if isinstance(result, decl.UnitOutput):
        return result
    if isinstance(result, pa.Table):
        return decl.UnitOutput(table=result)
    if isinstance(result, dict):
        return decl.UnitOutput(arrays=result)
    raise TypeError(f"a stage returns a pyarrow Table, a dict of arrays or a UnitOutput, "
                    f"not {type(result).__name__}")


def _upstream_status(store: Store, unit: Unit, scene_stages: tuple[str, ...]) -> str | None:
    """None if every upstream unit is ok, else the name of the first quarantined one."""
    for stage, key in unit.upstream.items():
        m = store.unit_marker(stage, key)
        if m is None:
            raise RuntimeError(f"upstream unit {stage}/{unit.entry_id} ({key[:12]}) is missing; "
                               "the scheduler ran this task too early")
        if m["status"] != "ok":
            return stage
    for oid, *keys in unit.scene_objects:
        if any(store.unit_marker(st, k) is None for st, k in zip(scene_stages, keys)):
            raise RuntimeError(f"scene object {oid} of {unit.entry_id} is not prepared yet")
    return None


def run_batch(stage_name: str, units: list[Unit], entries: dict[str, Any], params: dict[str, Any],
              seed: int, store_root: str, fingerprints: dict[str, str],
              grasp_sources: dict[str, GraspSource], *_after: Any,
              gripper: Any = None) -> list[dict[str, Any]]:
    """Run ``units`` of ``stage_name``; return one small summary per unit.

    ``params`` holds the stage's own params under its name and those its ``ParamsOf``
    inputs name. ``_after`` carries the futures of upstream batches so Dask orders the tasks;
    their values are not used.
    """
    from graspforge.stages import BadInput

    s = stages()[stage_name]
    own = params[stage_name]
    schema = table_schema(s, own)
    store = Store(store_root)
    out = []
    for unit in units:
        entry = entries[unit.entry_id]
        if store.unit_marker(stage_name, unit.key) is not None:  # done by an earlier attempt
            out.append({"entry_id": unit.entry_id, "key": unit.key, "status": "cached", "seconds": 0.0})
            continue
        blocked = _upstream_status(store, unit, s.scene_stages)
        if blocked is not None:
            out.append({"entry_id": unit.entry_id, "key": unit.key, "status": "skipped",
                        "reason": f"upstream {blocked} quarantined", "seconds": 0.0})
            continue
        t0 = time.perf_counter()
        marker = {"entry_id": unit.entry_id, "source": entry.source, "path": entry.rel_path,
                  "fingerprint": fingerprints[unit.entry_id]}
        try:
            kw = stage_kwargs(s, unit, entry, store=store, seed=seed, fingerprint=fingerprints[unit.entry_id],
                              params_of=params, grasp_sources=grasp_sources, gripper=gripper)
            result = as_unit_output(s.func(**kw, params=own))
        except BadInput as exc:
            marker.update(status="quarantined", reason=str(exc))
            result = None
        except Exception as exc:  # a bug or an input we did not foresee: quarantine, keep going
            marker.update(status="quarantined",
                          reason=f"unexpected {type(exc).__name__}: {exc}",
                          traceback=traceback.format_exc(limit=8))
            result = None
        else:
            marker.update(status="ok", **result.info)
        marker["seconds"] = time.perf_counter() - t0
        if result is not None:
            if result.table is not None and schema is not None and not result.table.schema.equals(schema):
                raise TypeError(f"stage {stage_name} returned a table that does not match the schema "
                                f"of {s.outputs[0]}:\n{result.table.schema}")
            store.write_unit(stage_name, unit.key, marker, table=result.table, arrays=result.arrays)
        else:
            store.write_unit(stage_name, unit.key, marker)
        out.append({k: marker.get(k) for k in ("entry_id", "status", "reason", "seconds")}
                   | {"key": unit.key} | (result.info if result is not None else {}))
    return out
