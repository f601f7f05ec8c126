"""The stages of the DAG: what each reads, writes, which params and which version.

Each :class:`Stage` wraps a pure function of :mod:`graspforge.stages` with an adapter that
turns stored upstream outputs into its arguments and its return value into a stored unit
(a table and/or arrays). Adapters are the only place where the pipeline meets the stages.

Two families of per-entry stages: ``per="object"`` (one mesh of a mesh source) and
``per="frame"`` (one real capture or one rendered scene). A frame stage may also read the
objects of its scene (``scene_objects``): rendering and labelling do.

Bump ``version`` by hand whenever a stage's output would change for the same inputs; the
version is part of every cache key, so the bump recomputes exactly what it affects.
"""
from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np
import pyarrow as pa

from graspforge import schemas

from .hashing import sha256_hex

__all__ = ["Stage", "UnitContext", "UnitOutput", "stages", "resolve_stages", "build_params",
           "FRAME_KINDS"]

#: entry kinds of the frame family
FRAME_KINDS = ("real", "rendered")


@dataclass
class UnitOutput:
    """What one unit stores: a table (one entry's rows) and/or named arrays, and ``info`` for
    its marker (timings and notes that are not part of any dataset)."""

    table: pa.Table | None = None
    arrays: dict[str, np.ndarray] | None = None
    info: dict[str, Any] = field(default_factory=dict)


@dataclass
class UnitContext:
    """Everything an adapter may use for one (stage, entry) unit.

    ``load_table(stage)`` / ``load_arrays(stage)`` read the stored output of an upstream unit of
    the same entry; ``mesh()`` is the entry's prepared mesh, ``frame()`` its frame,
    ``scene_meshes()`` the prepared meshes of the objects of its scene (usable ones only).
    """

    entry: Any
    params: Any
    rng: np.random.Generator
    fingerprint: str
    load_table: Callable[[str], pa.Table]
    load_arrays: Callable[[str], dict[str, np.ndarray]]
    user_grasps: list[tuple[str, pa.Table]] = field(default_factory=list)
    load_mesh: Callable[[], Any] | None = None
    load_frame: Callable[[], Any] | None = None
    load_scene_meshes: Callable[[], dict[str, Any]] | None = None
    load_scene_poses: Callable[[], dict[str, tuple]] | None = None
    gripper: Any = None
    stage_params: dict[str, Any] = field(default_factory=dict)
    _mesh: Any = None

    def mesh(self):
        """The prepared mesh of the entry: from ``load_mesh`` (the runner's per-worker cache) or
        rebuilt from the ``objects`` unit's arrays. Both give the same arrays, bit for bit."""
        if self._mesh is None:
            if self.load_mesh is not None:
                self._mesh = self.load_mesh()
            else:
                from graspforge.stages.mesh.objects import mesh_from_arrays

                a = self.load_arrays("objects")
                self._mesh = mesh_from_arrays(a["vertices"], a["faces"])
        return self._mesh

    def frame(self):
        if self.load_frame is not None:
            return self.load_frame()
        from graspforge.stages.scene.rgbd import frame_from_record

        return frame_from_record(self.load_table("frames").to_pylist()[0], self.load_arrays("frames"))

    def scene_meshes(self) -> dict[str, Any]:
        return self.load_scene_meshes() if self.load_scene_meshes is not None else {}

    def scene_poses(self) -> dict[str, tuple]:
        """Stored stable poses of the scene's usable objects: (rotations, probs, hull)."""
        return self.load_scene_poses() if self.load_scene_poses is not None else {}


@dataclass(frozen=True)
class Stage:
    """A per-entry stage of the DAG.

    Attributes
    ----------
    name : str
        Stage name (``--only`` takes it).
    run : callable
        Adapter ``(UnitContext) -> UnitOutput``.
    inputs : tuple of str
        Upstream stages whose units of the same entry this stage reads.
    outputs : tuple of str
        Datasets its units are assembled into: a Parquet dataset takes the unit's table, an
        aligned Zarr dataset its arrays (row index from the first column's id array), a
        per-entry Zarr dataset (frames) the table as index and the arrays per entry.
    params : type
        Frozen dataclass of the stage's parameters.
    version : int
        Bumped by hand when the output changes for the same inputs.
    per : str
        ``"object"`` or ``"frame"``.
    kinds : tuple of str
        Entry kinds it applies to (``"object"``, ``"real"``, ``"rendered"``).
    scene_objects : bool
        Also reads the ``objects`` units of the entry's scene objects (rendered scenes).
    uses_gripper : bool
        Its output depends on the catalog's gripper spec (part of its cache key).
    scene_only : bool
        An object stage run only for the objects rendered scenes use (stable poses).
    """

    name: str
    run: Callable[[UnitContext], UnitOutput]
    inputs: tuple[str, ...]
    outputs: tuple[str, ...]
    params: type
    version: int
    per: str = "object"
    kinds: tuple[str, ...] = ("object",)
    scene_objects: bool = False
    uses_gripper: bool = False
    scene_only: bool = False

    @property
    def output(self) -> str:
        return self.outputs[0]

    @property
    def spec(self) -> schemas.DatasetSpec:
        return schemas.DATASETS[self.output]

    def table_schema(self) -> pa.Schema | None:
        """The schema a unit's table must have (None: the stage stores no table)."""
        for name in self.outputs:
            spec = schemas.DATASETS[name]
            if name == "descriptors":
                return schemas.descriptors_schema()
            if spec.format == "parquet" or (spec.format == "zarr" and not spec.aligned_with):
                return spec.schema
        return None


# -- mesh-half adapters ---------------------------------------------------------------------
def _objects(ctx: UnitContext) -> UnitOutput:
    from graspforge.stages import BadInput
    from graspforge.stages.mesh.objects import mesh_arrays, prepare_object

    e = ctx.entry
    try:
        size_mb = Path(e.path).stat().st_size / 2**20
        if size_mb > ctx.params.max_file_mb:  # refused unread: a multi-GB file costs nothing
            raise BadInput(f"{e.rel_path} is {size_mb:.0f} MiB, more than objects.max_file_mb="
                           f"{ctx.params.max_file_mb:g}: decimate the mesh or raise the limit")
        data = Path(e.path).read_bytes()
    except OSError as exc:
        raise BadInput(f"cannot read {e.rel_path}: {exc.strerror}") from None
    if sha256_hex(data) != ctx.fingerprint:
        raise BadInput(f"{e.rel_path} changed while the run was being planned; rerun to pick it up")
    prep = prepare_object(data, e.file_type, object_id=e.entry_id, source=e.source, path=e.rel_path,
                          units=e.units, scale=e.extra_scale, mass_kg=e.mass_kg, params=ctx.params)
    v, f = mesh_arrays(prep.mesh)
    return UnitOutput(table=pa.Table.from_pylist([prep.row], schema=schemas.OBJECTS.schema),
                      arrays={"vertices": v, "faces": f})


def _grasps(ctx: UnitContext) -> UnitOutput:
    from graspforge.stages.mesh.grasps import grasps_from_user, sample_grasps

    mesh, e = ctx.mesh(), ctx.entry
    parts = []
    if e.sample_grasps:
        parts.append(sample_grasps(mesh, object_id=e.entry_id, params=ctx.params, rng=ctx.rng))
    for origin, table in ctx.user_grasps:
        parts.append(grasps_from_user(mesh, table, object_id=e.entry_id, origin=origin, params=ctx.params))
    table = pa.concat_tables(parts) if parts else schemas.GRASPS.empty()
    return UnitOutput(table=table)


def _robustness(ctx: UnitContext) -> UnitOutput:
    from graspforge.stages.mesh.robustness import label_robustness

    return UnitOutput(table=label_robustness(ctx.mesh(), ctx.load_table("grasps"),
                                             params=ctx.params, rng=ctx.rng))


def _patches(ctx: UnitContext) -> UnitOutput:
    from graspforge.stages.mesh.patches import extract_patches

    p = extract_patches(ctx.mesh(), ctx.load_table("grasps"), params=ctx.params)
    return UnitOutput(arrays={"grasp_id": p.grasp_id, "depth": p.depth, "mask": p.mask})


def _patch_pairs(ctx: UnitContext) -> UnitOutput:
    from graspforge.stages.mesh.patch_pairs import join_patch_pairs
    from graspforge.stages.mesh.patches import PatchArrays

    a = ctx.load_arrays("patches")
    obj_row = ctx.load_table("objects").to_pylist()[0]
    table = join_patch_pairs(obj_row, ctx.load_table("grasps"), ctx.load_table("robustness"),
                             PatchArrays(grasp_id=a["grasp_id"], depth=a["depth"], mask=a["mask"]),
                             params=ctx.params)
    return UnitOutput(table=table)


# -- scene-half adapters --------------------------------------------------------------------
def _poses(ctx: UnitContext) -> UnitOutput:
    from graspforge.stages.scene.render import stable_poses

    rots, probs, hull = stable_poses(ctx.mesh(), ctx.params)
    oid = ctx.entry.entry_id
    table = pa.Table.from_pylist(
        [{"object_id": oid, "pose_index": i, "rotation": [float(x) for x in r.reshape(9)],
          "probability": float(p)} for i, (r, p) in enumerate(zip(rots, probs))],
        schema=schemas.STABLE_POSES.schema)
    return UnitOutput(table=table, arrays={"rotations": rots, "probs": probs, "hull_vertices": hull})

def _read(path: str, rel: str) -> bytes:
    from graspforge.stages import BadInput

    try:
        return Path(path).read_bytes()
    except OSError as exc:
        raise BadInput(f"cannot read {rel}: {exc.strerror or exc}") from None


def _frames(ctx: UnitContext) -> UnitOutput:
    from graspforge.stages.scene.rgbd import frame_record

    e = ctx.entry
    if e.kind == "rendered":
        from graspforge.stages import BadInput
        from graspforge.stages.scene.render import RenderParams, render_scene

        meshes = ctx.scene_meshes()
        if not meshes:
            raise BadInput("none of the scene's objects is usable (all quarantined)")
        frame = render_scene(meshes, scene_id=e.entry_id, params=RenderParams(**dict(e.render)),
                             rng=ctx.rng, poses=ctx.scene_poses())
    else:
        from graspforge.stages.scene.captures import CaptureSpec, load_frame

        spec = CaptureSpec(**dict(e.capture))
        files = {role: _read(path, rel) for role, path, rel in zip(e.roles, e.paths, e.rel_paths)}
        frame = load_frame(files, frame_id=e.entry_id, spec=spec, rng=ctx.rng, estimate_pose=False)
    frame = _with_support(frame, ctx)
    row, arrays = frame_record(frame, source=e.source, kind=e.kind)
    return UnitOutput(table=pa.Table.from_pylist([row], schema=schemas.FRAMES.schema), arrays=arrays)


def _with_support(frame, ctx: UnitContext):
    from graspforge.stages.scene.support import frame_with_support

    # a stream of its own: the render's and the loader's draws stay what they were
    rng = np.random.Generator(np.random.PCG64(ctx.rng.bit_generator.seed_seq.spawn(1)[0]))
    return frame_with_support(frame, ctx.params, rng, kind=ctx.entry.kind)


def _candidates(ctx: UnitContext) -> UnitOutput:
    from graspforge.stages.scene.candidates import generate_candidates

    stats: dict = {}
    table = generate_candidates(ctx.frame(), params=ctx.params, rng=ctx.rng, stats=stats)
    # the search's frame statistics ride along for frame_diagnostics (not part of the dataset)
    return UnitOutput(table=table, arrays={"frame_stats": stats["frame"]})


def _descriptors(ctx: UnitContext) -> UnitOutput:
    from graspforge.stages.scene.descriptors import compute_descriptors, descriptor_table

    cands = ctx.load_table("candidates")
    res = compute_descriptors(ctx.frame(), cands, params=ctx.params, gripper=ctx.gripper)
    return UnitOutput(table=descriptor_table(cands, res.values),
                      info={"group_seconds": res.seconds, "own_seconds": res.own_seconds,
                            "prep_seconds": res.prep_seconds, "n_candidates": cands.num_rows})


def _replicas(ctx: UnitContext) -> UnitOutput:
    from graspforge.stages.scene.replicas import compute_replicas

    cands = ctx.load_table("candidates")
    values, table = compute_replicas(ctx.frame(), cands, params=ctx.params,
                                     descriptor_params=ctx.stage_params["descriptors"],
                                     gripper=ctx.gripper, rng=ctx.rng)
    ids = np.asarray(cands.column("candidate_id").to_numpy(zero_copy_only=False), dtype=np.int64)
    return UnitOutput(table=table, arrays={"candidate_id": ids, "values": values})


def _frame_diagnostics(ctx: UnitContext) -> UnitOutput:
    from graspforge.stages.scene.frame_diagnostics import diagnose_frame

    e = ctx.entry
    return UnitOutput(table=diagnose_frame(ctx.frame(), ctx.load_table("candidates"),
                                           params=ctx.params,
                                           candidate_params=ctx.stage_params["candidates"],
                                           source=e.source, kind=e.kind,
                                           stats=ctx.load_arrays("candidates")["frame_stats"]))


def _candidate_labels(ctx: UnitContext) -> UnitOutput:
    from graspforge.stages.scene.candidate_labels import label_candidates

    return UnitOutput(table=label_candidates(ctx.frame(), ctx.load_table("candidates"),
                                             ctx.scene_meshes(), params=ctx.params, rng=ctx.rng))


def _params_types() -> dict[str, type]:
    from graspforge.stages.mesh.grasps import GraspParams
    from graspforge.stages.mesh.objects import ObjectParams
    from graspforge.stages.mesh.patches import PatchParams
    from graspforge.stages.mesh.robustness import RobustnessParams

    from graspforge.stages.scene.candidate_labels import LabelParams
    from graspforge.stages.scene.candidates import CandidateParams
    from graspforge.stages.scene.descriptors import DescriptorParams
    from graspforge.stages.scene.frame_diagnostics import DiagnosticsParams
    from graspforge.stages.scene.render import PoseParams
    from graspforge.stages.scene.replicas import ReplicaParams
    from graspforge.stages.scene.support import SupportParams

    return {"objects": ObjectParams, "grasps": GraspParams, "robustness": RobustnessParams,
            "patches": PatchParams, "patch_pairs": PatchParams, "poses": PoseParams, "frames": SupportParams,
            "candidates": CandidateParams, "descriptors": DescriptorParams,
            "replicas": ReplicaParams, "candidate_labels": LabelParams,
            "frame_diagnostics": DiagnosticsParams}


def _make_stages() -> dict[str, Stage]:
    p = _params_types()
    st = [
        Stage("objects", _objects, (), ("objects",), p["objects"], version=1),
        Stage("grasps", _grasps, ("objects",), ("grasps",), p["grasps"], version=1),
        Stage("robustness", _robustness, ("objects", "grasps"), ("robustness",), p["robustness"], version=1),
        Stage("patches", _patches, ("objects", "grasps"), ("patches",), p["patches"], version=1),
        Stage("patch_pairs", _patch_pairs, ("objects", "grasps", "robustness", "patches"),
              ("patch_pairs",), p["patch_pairs"], version=1),
        # once per object that a rendered scene uses (not part of the mesh half's work)
        Stage("poses", _poses, ("objects",), ("stable_poses",), p["poses"], version=1,
              scene_only=True),
    ]
    fk = FRAME_KINDS
    st += [
        # the source's settings are in the entry; the params are those of the support surface
        Stage("frames", _frames, (), ("frames",), p["frames"], version=2, per="frame", kinds=fk,
              scene_objects=True),
        Stage("candidates", _candidates, ("frames",), ("candidates",), p["candidates"], version=3,
              per="frame", kinds=fk),
        # reads the candidates' params, so it chains on their unit key
        Stage("frame_diagnostics", _frame_diagnostics, ("frames", "candidates"),
              ("frame_diagnostics",), p["frame_diagnostics"], version=1, per="frame", kinds=fk),
        Stage("descriptors", _descriptors, ("frames", "candidates"), ("descriptors",),
              p["descriptors"], version=1, per="frame", kinds=fk, uses_gripper=True),
        # reads the descriptors' params, so it chains on their unit key
        Stage("replicas", _replicas, ("frames", "candidates", "descriptors"),
              ("replicas", "replica_params"), p["replicas"], version=1, per="frame", kinds=fk,
              uses_gripper=True),
        Stage("candidate_labels", _candidate_labels, ("frames", "candidates"), ("candidate_labels",),
              p["candidate_labels"], version=1, per="frame", kinds=("rendered",),
              scene_objects=True),
    ]
    return {s.name: s for s in st}


@functools.cache
def stages() -> dict[str, Stage]:
    """name -> Stage, in topological order (built on first use: importing the engine stays cheap)."""
    return _make_stages()


def resolve_stages(only: list[str] | None) -> list[Stage]:
    """The stages to run, in topological order: ``only`` and everything it needs (a stage that
    reads scene objects needs ``objects``)."""
    table = stages()
    if not only:
        return list(table.values())
    unknown = [s for s in only if s not in table]
    if unknown:
        raise ValueError(f"unknown stage(s) {', '.join(unknown)}; stages are {', '.join(table)}")
    need: set[str] = set()
    todo = list(only)
    while todo:
        s = todo.pop()
        if s not in need:
            need.add(s)
            todo.extend(table[s].inputs)
            if table[s].scene_objects:
                todo += ["objects", "poses"]
    return [s for s in table.values() if s.name in need]


def build_params(stage: Stage, overrides: dict[str, Any], gripper: dict[str, Any] | None = None):
    """Validated params of a stage from catalog/config overrides.

    The gripper spec (catalog ``gripper:``) fills any ``gripper`` field; the robustness jaws
    open to the same gripper's maximum opening unless ``max_opening_m`` is given.
    """
    cls = stage.params
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(overrides) - names)
    if unknown:
        raise ValueError(f"params.{stage.name}: unknown parameter(s) {', '.join(unknown)}; "
                         f"known: {', '.join(sorted(names)) or 'none'}")
    kwargs = dict(overrides)
    spec = gripper_spec(gripper)
    if "gripper" in names:
        if gripper is not None:
            kwargs["gripper"] = spec
        elif isinstance(kwargs.get("gripper"), dict):
            kwargs["gripper"] = gripper_spec(kwargs["gripper"])
    if "max_opening_m" in names and "max_opening_m" not in kwargs and gripper is not None:
        kwargs["max_opening_m"] = spec.max_opening_m
    try:
        return cls(**kwargs)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"params.{stage.name}: {exc}") from None


def gripper_spec(mapping: dict[str, Any] | None):
    """The catalog's gripper (or the default Franka Panda hand)."""
    from graspforge.stages.common.gripper import FRANKA_PANDA, GripperSpec

    return FRANKA_PANDA if mapping is None else GripperSpec.from_mapping(mapping)
