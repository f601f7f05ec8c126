"""The DAG as data: every stage's declaration, checked once, and what a run of ``--only`` needs.

The declarations live beside their functions (``STAGE`` in ``stages/<group>/<name>.py``,
listed by :func:`graspforge.stages.declarations`); this module is the only place the engine
imports them. It checks them as a whole (unique names, one producer per dataset, inputs that
exist in the right family, an order in which every stage follows what it reads, module name =
stage name) and answers the engine's questions: which stages, in which order, produce what.
"""
from __future__ import annotations

import functools
from typing import Any

from graspforge import schemas
from graspforge.stage import FRAME_KINDS, Stage

from .params import build_params, gripper_spec

__all__ = ["stages", "entry_stages", "dataset_stages", "resolve", "producers", "build_params",
           "gripper_spec", "FRAME_KINDS", "DeclarationError", "table_schema", "array_specs"]


class DeclarationError(ValueError):
    """The stage declarations do not form a valid DAG (a bug of a stage module)."""


def _check(decls: list[Stage]) -> None:
    seen: dict[str, Stage] = {}
    produced: dict[str, str] = {}
    for s in decls:
        if s.name in seen:
            raise DeclarationError(f"two stages are named {s.name!r}")
        module = s.func.__module__.rpartition(".")[2]
        if module != s.name:
            raise DeclarationError(f"stage {s.name!r} is declared in module {s.func.__module__}: "
                                   f"a stage lives in the module of its name")
        for o in s.outputs:
            if o in produced:
                raise DeclarationError(f"{o!r} is produced by both {produced[o]!r} and {s.name!r}")
            if o not in schemas.DATASETS and s.per != "dataset":
                raise DeclarationError(f"stage {s.name!r}: output {o!r} has no schema entry")
            produced[o] = s.name
        for dep in (*s.upstream, *s.scene_stages, *s.notes_of):
            if dep not in seen:
                raise DeclarationError(f"stage {s.name!r} reads {dep!r}, which is not declared before it")
            if seen[dep].per == "dataset":
                raise DeclarationError(f"stage {s.name!r} reads units of the dataset stage {dep!r}")
        for dep in s.upstream:
            if s.per != seen[dep].per:
                raise DeclarationError(f"stage {s.name!r} ({s.per}) reads units of {dep!r} "
                                       f"({seen[dep].per}): same-entry inputs share the family")
        for dep in s.scene_stages:
            if seen[dep].per != "object":
                raise DeclarationError(f"stage {s.name!r}: SceneObjects({dep!r}) must name an object stage")
        if s.per == "dataset":
            for d in (*s.datasets_in, *s.datasets_optional):
                if d not in produced:
                    raise DeclarationError(f"stage {s.name!r} reads dataset {d!r}, which no earlier stage produces")
        seen[s.name] = s


def _reads(s: Stage, made_by: dict[str, str]) -> list[str]:
    return [*s.upstream, *s.scene_stages, *s.notes_of,
            *(made_by[d] for d in (*s.datasets_in, *s.datasets_optional) if d in made_by)]


def ordered(decls: list[Stage]) -> list[Stage]:
    """The declarations in DAG order: families in the order object, frame, dataset; within
    one, every stage after what it reads, ties kept in discovery order (deterministic)."""
    rank = {"object": 0, "frame": 1, "dataset": 2}
    decls = sorted(decls, key=lambda s: rank[s.per])  # stable: discovery order within a family
    made_by = {o: s.name for s in decls for o in s.outputs}
    names = {s.name for s in decls}
    for s in decls:
        missing = [d for d in _reads(s, made_by) if d not in names]
        if missing:
            raise DeclarationError(f"stage {s.name!r} reads {', '.join(missing)}, which no stage declares")
    done: list[Stage] = []
    placed: set[str] = set()
    todo = list(decls)
    while todo:
        ready = next((s for s in todo if all(d in placed for d in _reads(s, made_by) if d != s.name)), None)
        if ready is None:
            raise DeclarationError("the stages read each other in a cycle: "
                                   + ", ".join(s.name for s in todo))
        done.append(ready)
        placed.add(ready.name)
        todo.remove(ready)
    return done


@functools.cache
def stages() -> dict[str, Stage]:
    """name -> Stage of every declared stage, in DAG order (see :func:`ordered`)."""
    from graspforge.stages import declarations

    decls = ordered(declarations())
    _check(decls)
    return {s.name: s for s in decls}


def entry_stages() -> dict[str, Stage]:
    return {n: s for n, s in stages().items() if s.per != "dataset"}


def dataset_stages() -> dict[str, Stage]:
    return {n: s for n, s in stages().items() if s.per == "dataset"}


def producers() -> dict[str, Stage]:
    """Dataset (or artifact) name -> the stage that writes it."""
    return {o: s for s in stages().values() for o in s.outputs}


def resolve(only: list[str] | None) -> tuple[list[Stage], list[Stage]]:
    """The per-entry and dataset stages to run, each in DAG order: everything, or the stages
    of ``only`` and everything they read (units, scene objects, datasets, unit notes)."""
    table = stages()
    if not only:
        return list(entry_stages().values()), list(dataset_stages().values())
    unknown = [s for s in only if s not in table]
    if unknown:
        raise ValueError(f"unknown stage(s) {', '.join(unknown)}; stages are {', '.join(table)}")
    made_by = producers()
    need: set[str] = set()
    todo = list(only)
    while todo:
        name = todo.pop()
        if name in need:
            continue
        need.add(name)
        s = table[name]
        todo += [*s.upstream, *s.scene_stages, *s.notes_of]
        todo += [made_by[d].name for d in (*s.datasets_in, *s.datasets_optional) if d in made_by]
    chosen = [s for s in table.values() if s.name in need]
    return [s for s in chosen if s.per != "dataset"], [s for s in chosen if s.per == "dataset"]


def table_schema(stage: Stage, params: Any = None):
    """The schema a per-entry unit's table must have (None: the stage stores no table): that
    of its first Parquet output, or of its per-entry Zarr output's index."""
    for name in stage.outputs:
        spec = schemas.DATASETS[name]
        if spec.format == "parquet" or (spec.format == "zarr" and not spec.aligned_with):
            return spec.table_schema(params)
    return None


def array_specs(stage: Stage, params: Any = None) -> dict[str, tuple]:
    """Array name -> (dtype, trailing shape) a unit's arrays must have, for every Zarr output
    (shapes resolved from the params; a row-aligned output also stores its id column)."""
    out: dict[str, tuple] = {}
    for name in stage.outputs:
        spec = schemas.DATASETS[name]
        if spec.format != "zarr":
            continue
        if spec.aligned_with:
            out[spec.schema.names[0]] = ("int64", ())
        for a in spec.resolved(params).arrays:
            out[a.name] = (a.dtype, a.shape)
    return out
