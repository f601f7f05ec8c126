"""What a run must do: the cache key of every (stage, entry) unit and which are missing.

The key of a unit is the sha256 of the canonical JSON of
``{stage, version, params, schema version, seed, inputs}`` where ``inputs`` holds the entry's
content fingerprint (objects) or the keys of the upstream units of the same entry, which commit
to their own inputs in turn (a Merkle chain), plus the fingerprint of any user grasps of the
entry. Changing one mesh therefore changes only that mesh's keys.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from graspforge import schemas

from graspforge.hashing import canonical_json, digest, sha256_file, sha256_hex
from graspforge.seeds import rng as seeded_rng
from graspforge.stage import Stage

from .catalog import CatalogSpec, FrameEntry, GraspSource, MeshEntry, SceneSource
from .params import build_params, gripper_spec, merge
from .registry import resolve, stages as all_stages
from .store import Store

__all__ = ["Unit", "Plan", "make_plan", "QuarantineRow", "read_user_grasps", "SceneEntry",
           "scene_entries", "entry_changes", "dataset_stage_status", "MARKER_INDEX",
           "read_marker_index", "write_marker_index"]

#: ``cache/<stage>/index.json``: the markers of the units of a stage that the last commit used,
#: by key, written by the runner after its commit. Planning reads this one file per stage
#: instead of one marker per unit; a unit it does not list falls back to its own marker file.
#: A marker never changes once written (a unit's outputs are a pure function of its key), so
#: an index entry is exactly what the marker file says; the marker file stays the truth.
MARKER_INDEX = "index.json"


def _index_rel(stage: str) -> str:
    return f"cache/{stage}/{MARKER_INDEX}"


def read_marker_index(store: Store, stage: str) -> dict[str, dict[str, Any]]:
    """The markers ``cache/<stage>/index.json`` lists, by unit key (empty if there is none or
    it cannot be read: planning then reads the marker files, as before the index existed)."""
    import json

    try:
        got = json.loads(store.read_bytes(_index_rel(stage)))
    except FileNotFoundError:
        return {}
    except (OSError, ValueError) as exc:  # unreadable: ignore it (the marker files are the truth)
        import logging

        logging.getLogger("graspforge").debug("ignoring the marker index of %s: %s", stage, exc)
        return {}
    if not isinstance(got, dict) or got.get("format") != 1 or got.get("stage") != stage:
        return {}
    return {str(k): m for k, m in (got.get("markers") or {}).items()
            if isinstance(m, dict) and m.get("key") == k and m.get("stage") == stage}


def write_marker_index(store: Store, stage: str, markers: dict[str, dict[str, Any]]) -> None:
    """Replace the stage's marker index with ``markers`` (key -> marker; one atomic write)."""
    import json

    body = {"format": 1, "stage": stage, "markers": markers}
    store.write_bytes(_index_rel(stage), json.dumps(body, sort_keys=True, separators=(",", ":")).encode())


@dataclass(frozen=True)
class Unit:
    stage: str
    entry_id: str
    key: str
    upstream: dict[str, str]
    user_grasps: tuple[tuple[str, str], ...] = ()  # (source name, fingerprint)
    #: per object of a rendered scene: (object_id, its unit key of each scene stage, in order)
    scene_objects: tuple[tuple[str, ...], ...] = ()


@dataclass(frozen=True)
class SceneEntry:
    """One scene of a ``kind: rendered_scenes`` source, with the objects the plan chose for it."""

    entry_id: str
    source: str
    index: int
    object_ids: tuple[str, ...]
    render: tuple[tuple[str, Any], ...]

    kind = "rendered"
    rel_path = ""


def scene_entries(src: SceneSource, object_ids: list[str], seed: int,
                  classes: dict[str, tuple[str, str]] | None = None) -> list[SceneEntry]:
    """Expand a scene source: scene ``i`` places ``k`` objects of the sorted object ids of its
    mesh source, with ``k`` uniform in ``objects_per_scene`` from the scene's own seed (so adding a
    mesh changes only the draws, never the ids). ``draw: random`` draws them without
    replacement; ``draw: cycle`` takes the next ``k`` ids in order, wrapping around (every object
    appears equally often: scene ``i`` of a one-object source shows object ``i mod n``).

    Per scene the render params get: ``layout = layouts[i mod len]`` when ``layouts`` is set
    (METHODS I1's interaction types, balanced over the scenes); ``object_classes`` (object id,
    class, material) of its objects listed in ``classes`` (the mesh source's categories table);
    and with ``trials: T > 1`` the scene becomes ``T`` frames ``<scene>-t0 … -t{T-1}`` with the
    same objects and ``layout_seed = derive_seed(seed, "layout", <scene>)`` (same layout and
    light, independent sensor noise: METHODS I5's trials)."""
    from graspforge.seeds import derive_seed

    render = dict(src.render)
    lo, hi = render.get("objects_per_scene", (3, 6))
    layouts = tuple(render.get("layouts") or ())
    trials = int(getattr(src, "trials", 1))
    ids = sorted(object_ids)
    out = []
    nxt = 0
    for i in range(src.scenes):
        sid = f"{src.name}-{i:04d}"
        rng = seeded_rng(seed, "scene_objects", sid)
        k = int(min(len(ids), rng.integers(int(lo), int(hi) + 1)))
        if getattr(src, "draw", "random") == "cycle":
            chosen = tuple(ids[(nxt + j) % len(ids)] for j in range(k))
            nxt += k
        else:
            chosen = tuple(ids[j] for j in rng.choice(len(ids), size=k, replace=False)) if k else ()
        r = dict(src.render)
        if layouts:
            r["layout"] = layouts[i % len(layouts)]
        known = tuple((o, *classes[o]) for o in chosen if classes and o in classes)
        if known:
            r["object_classes"] = known
        if trials > 1:
            r["layout_seed"] = derive_seed(seed, "layout", sid)
        rt = tuple(sorted(r.items())) if r != dict(src.render) else src.render
        for t in range(trials):
            fid = sid if trials == 1 else f"{sid}-t{t}"
            out.append(SceneEntry(entry_id=fid, source=src.name, index=i, object_ids=chosen, render=rt))
    return out


@dataclass(frozen=True)
class QuarantineRow:
    entry: str
    source: str
    stage: str
    reason: str
    path: str = ""
    fingerprint: str = ""


@dataclass
class Plan:
    """The resolved work of a run (what ``graspforge status`` prints, too)."""

    seed: int
    stages: list[Stage]
    params: dict[str, Any]
    entries: dict[str, MeshEntry | FrameEntry | SceneEntry]
    fingerprints: dict[str, str]
    units: dict[tuple[str, str], Unit]
    missing: dict[tuple[str, str], Unit]
    grasp_sources: dict[str, GraspSource] = field(default_factory=dict)
    quarantine: list[QuarantineRow] = field(default_factory=list)
    gripper: Any = None
    dataset_stages: list[Stage] = field(default_factory=list)
    dataset_params: dict[str, Any] = field(default_factory=dict)
    #: the marker of every unit found done while planning, by (stage, key): from the stage's
    #: marker index or the unit's marker file (what the runner would otherwise read again)
    markers: dict[tuple[str, str], dict[str, Any]] = field(default_factory=dict)
    #: per stage, the markers its index held (the runner rewrites an index only if it differs)
    indexed: dict[str, dict[str, dict[str, Any]]] = field(default_factory=dict)

    def stage(self, name: str) -> Stage:
        return next(s for s in self.stages if s.name == name)

    def entries_of(self, stage: Stage) -> list[str]:
        """Entry ids the stage has a unit for, sorted."""
        return [e for e in self.entries if (stage.name, e) in self.units]

    def summary(self) -> dict[str, dict[str, int]]:
        out = {}
        for s in self.stages:
            total = sum(1 for (st, _) in self.units if st == s.name)
            todo = sum(1 for (st, _) in self.missing if st == s.name)
            out[s.name] = {"units": total, "to_compute": todo, "cached": total - todo}
        return out


_USER_COLUMNS = ("center", "axis", "width", "approach")


def read_user_grasps(src: GraspSource, object_id: str | None = None) -> pa.Table:
    """The rows of a grasp source (optionally of one object), columns normalised."""
    filters = [("object_id", "=", object_id)] if object_id is not None else None
    t = pq.read_table(src.path, filters=filters)
    cols = ["object_id"] + [c for c in _USER_COLUMNS if c in t.column_names]
    return t.select(cols)


def _user_grasp_fingerprints(src: GraspSource, known: set[str], stage: str) -> tuple[dict[str, str], list[QuarantineRow]]:
    """Per object, the fingerprint of its user grasps; rows naming an unknown object are
    quarantined under ``stage`` (the stage that reads user grasps)."""
    t = read_user_grasps(src)
    q: list[QuarantineRow] = []
    fps: dict[str, str] = {}
    ids = t.column("object_id").to_pylist()
    for oid in sorted(set(map(str, ids))):
        rows = t.filter(pc.equal(t.column("object_id"), oid))
        if oid not in known:
            q.append(QuarantineRow(entry=f"{src.name}/{oid}", source=src.name, stage=stage,
                                   reason=f"{rows.num_rows} grasp(s) name object_id {oid!r}, "
                                          "which no mesh source of the catalog provides",
                                   path=src.rel_path))
            continue
        h = [oid]
        for c in _USER_COLUMNS:
            if c in rows.column_names:
                col = rows.column(c).combine_chunks()
                if pa.types.is_list(col.type) or pa.types.is_fixed_size_list(col.type):
                    col = col.flatten()
                h.append(sha256_hex(np.asarray(col.to_numpy(zero_copy_only=False), dtype=np.float64).tobytes()))
        fps[oid] = digest(h)
    return fps, q


def make_plan(catalog: CatalogSpec, store: Store, *, seed: int, only: list[str] | None = None,
              overrides: dict[str, dict[str, Any]] | None = None) -> Plan:
    """Resolve stages, params and keys, and find which units the store lacks."""
    stages, ds = resolve(only)
    merged = merge(catalog.params, overrides)
    unknown = sorted(set(merged) - set(all_stages()))
    if unknown:
        raise ValueError(f"params given for unknown stage(s) {', '.join(unknown)}")
    params = {s.name: build_params(s.params, merged.get(s.name, {}), s.name, catalog.gripper) for s in stages}
    ds_params = {d.name: build_params(d.params, merged.get(d.name, {}), d.name) for d in ds}
    gripper = gripper_spec(catalog.gripper)
    meshes = {e.entry_id: e for e in sorted(catalog.meshes, key=lambda e: e.entry_id)}
    fingerprints = {eid: sha256_file(e.path) for eid, e in meshes.items()}
    entries: dict[str, Any] = dict(meshes)
    if any(s.per == "frame" or s.scene_only for s in stages):
        for f in catalog.frames:
            fingerprints[f.entry_id] = digest([sha256_file(p) for p in f.paths])
            entries[f.entry_id] = f
        for src in catalog.scene_sources:
            ids = [e.entry_id for e in meshes.values() if e.source == src.meshes
                   and (src.objects is None or e.entry_id in src.objects)]
            classes = {e.entry_id: (e.object_class or e.category, e.material or "")
                       for e in meshes.values() if e.source == src.meshes and e.category is not None}
            for sc in scene_entries(src, ids, seed, classes):
                fingerprints[sc.entry_id] = digest({"index": sc.index, "objects": sc.object_ids})
                entries[sc.entry_id] = sc
    entries = dict(sorted(entries.items()))
    # a stage with no entry to work on (e.g. the scene half of a mesh-only catalog) is left out,
    # so it commits no empty dataset
    kinds = {e.kind for e in entries.values()}
    in_scenes = {oid for e in entries.values() if e.kind == "rendered" for oid in e.object_ids}
    stages = [s for s in stages if kinds & set(s.kinds) and (not s.scene_only or in_scenes)]

    quarantine: list[QuarantineRow] = []
    user: dict[str, list[tuple[str, str]]] = {}
    reader = next((s.name for s in all_stages().values() if s.uses_user_grasps), "user grasps")
    for src in sorted(catalog.grasp_sources, key=lambda s: s.name):
        fps, q = _user_grasp_fingerprints(src, set(meshes), reader)
        quarantine += q
        for oid, fp in fps.items():
            user.setdefault(oid, []).append((src.name, fp))

    units: dict[tuple[str, str], Unit] = {}
    for eid, e in entries.items():
        entry_fp = _entry_fingerprint(e, fingerprints[eid])
        for s in stages:
            if e.kind not in s.kinds or (s.scene_only and eid not in in_scenes):
                continue
            upstream = {u: units[(u, eid)].key for u in s.upstream}
            ug = tuple(user.get(eid, ())) if s.uses_user_grasps else ()
            so = tuple((oid, *(units[(st, oid)].key for st in s.scene_stages))
                       for oid in e.object_ids) if s.scene_stages and e.kind == "rendered" else ()
            key = digest({
                "stage": s.name, "version": s.version,
                "schema": [schemas.DATASETS[o].version for o in s.outputs],
                "params": params[s.name], "seed": seed,
                "inputs": upstream if s.upstream else entry_fp,
                "user_grasps": ug, "scene_objects": so,
                "gripper": gripper if s.uses_gripper else None,
            })
            units[(s.name, eid)] = Unit(s.name, eid, key, upstream, ug, so)
    # one index per stage, then one marker file per unit the index does not list (all of them
    # on a fresh store, only the new ones after a commit)
    indexed = {s.name: read_marker_index(store, s.name) for s in stages}
    markers: dict[tuple[str, str], dict[str, Any]] = {}
    missing: dict[tuple[str, str], Unit] = {}
    for k, u in units.items():
        m = indexed[u.stage].get(u.key)
        if m is None:
            m = store.unit_marker(u.stage, u.key)
        if m is None:
            missing[k] = u
        else:
            markers[(u.stage, u.key)] = m
    return Plan(seed=seed, stages=stages, params=params, entries=entries, fingerprints=fingerprints,
                units=units, missing=missing,
                grasp_sources={s.name: s for s in catalog.grasp_sources}, quarantine=quarantine,
                gripper=gripper, dataset_stages=ds, dataset_params=ds_params,
                markers=markers, indexed=indexed)


def _entry_fingerprint(e: Any, file_fp: str) -> dict[str, Any]:
    """What identifies an entry's content: its files' hashes and every catalog setting that
    changes what the first stage makes of them."""
    if e.kind == "object":
        return {"file": file_fp, "object_id": e.entry_id, "source": e.source, "path": e.rel_path,
                "units": e.units, "scale": e.scale, "extra_scale": e.extra_scale,
                "mass_kg": e.mass_kg, "sample_grasps": e.sample_grasps,
                # only when set: a catalog without categories keeps its keys
                **({"category": e.category, "material": e.material} if e.category is not None else {}),
                **({"object_class": e.object_class} if e.object_class is not None else {})}
    if e.kind == "real":
        return {"files": file_fp, "frame_id": e.entry_id, "source": e.source,
                "paths": e.rel_paths, "capture": e.capture}
    return {"scene": file_fp, "frame_id": e.entry_id, "source": e.source, "render": e.render}


def params_record(plan: Plan) -> dict[str, Any]:
    """Params as plain JSON (for the manifest)."""
    import json

    return {k: json.loads(canonical_json(v)) for k, v in {**plan.params, **plan.dataset_params}.items()}


def _committed_manifest(store: Store) -> dict[str, Any] | None:
    run = store.current().get("committed_by")
    if not run:
        return None
    try:
        return store.read_json(f"runs/{run}/manifest.json")
    except FileNotFoundError:
        return None


def entry_changes(plan: Plan, store: Store) -> dict[str, Any]:
    """Catalog entries against the committed run's inputs: new, changed (content fingerprint
    differs) and removed entry ids, sorted; ``run`` is the committed run (None: nothing yet)."""
    m = _committed_manifest(store)
    before = {e: i["sha256"] for e, i in (m or {}).get("inputs", {}).items()}
    now = {e: plan.fingerprints[e] for e in plan.entries}
    return {"run": m.get("run_id") if m else None,
            "new": sorted(set(now) - set(before)),
            "changed": sorted(e for e in set(now) & set(before) if now[e] != before[e]),
            "removed": sorted(set(before) - set(now))}


def dataset_stage_status(plan: Plan, store: Store, changes: dict[str, Any]) -> dict[str, str]:
    """Would a run redo each dataset stage? Their keys hash the input dataset versions, which
    are known only after the units are assembled, so this reasons from what feeds them: any
    unit to compute, any entry added or removed, or params that differ from the committed
    run's, means "rerun"; otherwise "up to date" (or "not committed" if it never ran)."""
    import json

    m = _committed_manifest(store) or {}
    busy = bool(plan.missing) or bool(changes["new"] or changes["removed"] or changes["changed"])
    out = {}
    for d in plan.dataset_stages:
        ran = m.get("dataset_stages", {}).get(d.name)
        same = json.loads(canonical_json(plan.dataset_params[d.name])) == m.get("params", {}).get(d.name)
        if ran is None:
            out[d.name] = "not committed: will run"
        elif busy or not same:
            out[d.name] = "rerun (" + ("its inputs change" if busy else "params changed") + ")"
        else:
            out[d.name] = "up to date" + (f" (last: {ran['status']})" if ran.get("status") != "ok" else "")
    return out
