"""Worker side: run one batch of units of one stage and store each unit's output.

A Dask task is one batch (many entries), never one grasp. Each unit is independent: its
randomness comes from its identity (:mod:`.seeds`), its output goes to its own content-
addressed files, and bad input becomes a quarantined marker instead of an exception, so one
broken mesh or frame never takes the batch, or the run, down with it.
"""
from __future__ import annotations

import time
import traceback
from collections import OrderedDict
from typing import Any, Callable

from .catalog import GraspSource
from .plan import Unit, read_user_grasps
from .registry import UnitContext, stages
from .seeds import unit_rng
from .store import Store

__all__ = ["run_batch"]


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


_MESHES = _LRU(48)
_FRAMES = _LRU(8)


def _mesh(store: Store, key: str):
    from graspforge.stages.mesh.objects import mesh_from_arrays

    def make():
        a = store.read_unit_arrays("objects", key)
        return mesh_from_arrays(a["vertices"], a["faces"])

    return _MESHES.get(key, make)


def _frame(store: Store, key: str):
    from graspforge.stages.scene.rgbd import frame_from_record

    return _FRAMES.get(key, lambda: frame_from_record(store.read_unit_table("frames", key).to_pylist()[0],
                                                      store.read_unit_arrays("frames", key)))


def _usable(store: Store, unit: Unit):
    """(object_id, objects key, poses key) of the scene's objects whose mesh and poses are ok."""
    for oid, key, pkey in unit.scene_objects:
        m, p = store.unit_marker("objects", key), store.unit_marker("poses", pkey)
        if m is not None and m["status"] == "ok" and p is not None and p["status"] == "ok":
            yield oid, key, pkey


def _scene_meshes(store: Store, unit: Unit) -> dict[str, Any]:
    """Prepared meshes of the scene's usable objects, in the scene's order."""
    return {oid: _mesh(store, key) for oid, key, _ in _usable(store, unit)}


def _scene_poses(store: Store, unit: Unit) -> dict[str, tuple]:
    out = {}
    for oid, _, pkey in _usable(store, unit):
        a = store.read_unit_arrays("poses", pkey)
        out[oid] = (a["rotations"], a["probs"], a["hull_vertices"])
    return out


def _upstream_status(store: Store, unit: Unit) -> str | None:
    """None if every upstream unit is ok, else the name of the first quarantined one."""
    for stage, key in unit.upstream.items():
        m = store.unit_marker(stage, key)
        if m is None:
            raise RuntimeError(f"upstream unit {stage}/{unit.entry_id} ({key[:12]}) is missing; "
                               "the scheduler ran this task too early")
        if m["status"] != "ok":
            return stage
    for oid, key, pkey in unit.scene_objects:
        if store.unit_marker("objects", key) is None or store.unit_marker("poses", pkey) is None:
            raise RuntimeError(f"scene object {oid} of {unit.entry_id} is not prepared yet")
    return None


def run_batch(stage_name: str, units: list[Unit], entries: dict[str, Any], params: Any,
              seed: int, store_root: str, fingerprints: dict[str, str],
              grasp_sources: dict[str, GraspSource], *_after: Any,
              gripper: Any = None, stage_params: dict[str, Any] | None = None) -> list[dict[str, Any]]:
    """Run ``units`` of ``stage_name``; return one small summary per unit.

    ``_after`` carries the futures of upstream batches so Dask orders the tasks; their values
    are not used.
    """
    from graspforge.stages import BadInput

    stage = stages()[stage_name]
    schema = stage.table_schema()
    store = Store(store_root)
    out = []
    for unit in units:
        entry = entries[unit.entry_id]
        if store.unit_marker(stage_name, unit.key) is not None:  # done by an earlier attempt
            out.append({"entry_id": unit.entry_id, "key": unit.key, "status": "cached", "seconds": 0.0})
            continue
        blocked = _upstream_status(store, unit)
        if blocked is not None:
            out.append({"entry_id": unit.entry_id, "key": unit.key, "status": "skipped",
                        "reason": f"upstream {blocked} quarantined", "seconds": 0.0})
            continue
        ctx = UnitContext(
            entry=entry, params=params, rng=unit_rng(seed, stage_name, unit.entry_id),
            fingerprint=fingerprints[unit.entry_id],
            load_table=lambda s, u=unit: store.read_unit_table(s, u.upstream[s]),
            load_arrays=lambda s, u=unit: store.read_unit_arrays(s, u.upstream[s]),
            user_grasps=[(name, read_user_grasps(grasp_sources[name], unit.entry_id))
                         for name, _ in unit.user_grasps],
            load_mesh=(lambda u=unit: _mesh(store, u.upstream["objects"])) if "objects" in unit.upstream else None,
            load_frame=(lambda u=unit: _frame(store, u.upstream["frames"])) if "frames" in unit.upstream else None,
            load_scene_meshes=lambda u=unit: _scene_meshes(store, u),
            load_scene_poses=lambda u=unit: _scene_poses(store, u),
            gripper=gripper, stage_params=stage_params or {},
        )
        t0 = time.perf_counter()
        marker = {"entry_id": unit.entry_id, "source": entry.source, "path": entry.rel_path,
                  "fingerprint": fingerprints[unit.entry_id]}
        try:
            result = stage.run(ctx)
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
                                f"of {stage.output}:\n{result.table.schema}")
            store.write_unit(stage_name, unit.key, marker, table=result.table, arrays=result.arrays)
        else:
            store.write_unit(stage_name, unit.key, marker)
        out.append({k: marker.get(k) for k in ("entry_id", "status", "reason", "seconds")}
                   | {"key": unit.key} | (result.info if result is not None else {}))
    return out
