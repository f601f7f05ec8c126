"""The stage contract: how a stage of the DAG declares what it reads, writes and needs.

A stage is a pure function plus a :class:`Stage` declaration beside it, in the stage's own
module (``stages/<group>/<name>.py``). The declaration is data: the engine
(:mod:`graspforge.pipeline`) wires every input from it, derives cache keys, seeds, the order of
work and what ``--only`` brings in, and stores what the function returns. The engine knows no
stage by name; a stage knows nothing of Dask, paths or the store.

Three families, one declaration:

- ``per="object"``: one unit per mesh of a mesh source;
- ``per="frame"``: one unit per frame (a real capture or a rendered scene);
- ``per="dataset"``: one unit per run, reading whole committed datasets.

The function is called with keyword arguments: one per entry of ``inputs`` (name → what to
pass), plus ``params`` (the validated params object). A per-entry function returns a
``pyarrow.Table`` (the unit's rows), a ``dict`` of arrays, or a :class:`UnitOutput` (both, plus
notes); a dataset function returns a :class:`DatasetOutput`. Bad input is reported by raising
:class:`graspforge.stages.BadInput` with a reason: the entry is quarantined, the run goes on.

Bump ``version`` whenever the output would change for the same inputs: it is part of every
cache key, so the bump recomputes exactly what it affects. See ``docs/stage-contract.md``.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable, Mapping

import numpy as np

__all__ = ["Stage", "UnitOutput", "DatasetOutput", "Artifact", "Note", "Input",
           "Entry", "EntryFiles", "Table", "Arrays", "Loaded", "SceneObjects", "ParamsOf",
           "Gripper", "UserGrasps", "Rng",
           "Dataset", "UnitNotes", "Seed", "Map", "FAMILIES", "FRAME_KINDS"]

#: the three stage families
FAMILIES = ("object", "frame", "dataset")
#: entry kinds of the frame family
FRAME_KINDS = ("real", "rendered")


# -- inputs -----------------------------------------------------------------------------------
@dataclass(frozen=True)
class Input:
    """Something the engine passes to a stage function (one keyword argument)."""


@dataclass(frozen=True)
class Entry(Input):
    """The catalog entry of the unit (ids, source, its settings); never to be read from disk."""


@dataclass(frozen=True)
class EntryFiles(Input):
    """The entry's input files: an object with ``sizes`` (role → bytes) and ``read()`` (role →
    content), which checks the content against the fingerprint the run was planned with and
    turns an unreadable file into ``BadInput``."""


@dataclass(frozen=True)
class Table(Input):
    """The table of the same entry's unit of ``stage`` (chains the cache key on it)."""

    stage: str


@dataclass(frozen=True)
class Arrays(Input):
    """The arrays (name → ndarray) of the same entry's unit of ``stage``."""

    stage: str


@dataclass(frozen=True)
class Loaded(Input):
    """The same entry's unit of ``stage`` decoded by that stage's ``load`` (a mesh, a frame),
    cached per worker process by unit key."""

    stage: str


@dataclass(frozen=True)
class SceneObjects(Input):
    """For a rendered scene: object id → the decoded unit of ``stage`` of each object placed in
    it, in the scene's order, usable objects only (an object quarantined by any
    ``SceneObjects`` stage of the declaration is left out of all of them)."""

    stage: str


@dataclass(frozen=True)
class ParamsOf(Input):
    """The validated params of another stage of the same family; the unit chains on that
    stage's unit of the same entry, so a change of those params recomputes it."""

    stage: str


@dataclass(frozen=True)
class Gripper(Input):
    """The catalog's gripper (part of the cache key)."""


@dataclass(frozen=True)
class UserGrasps(Input):
    """``[(source name, table)]``: the user-supplied grasps of the entry, by grasp source."""


@dataclass(frozen=True)
class Rng(Input):
    """The unit's ``numpy.random.Generator`` (seeded from run seed, stage and entry)."""


@dataclass(frozen=True)
class Dataset(Input):
    """A committed dataset of the run (dataset stages). A required one that is absent or empty
    skips the stage with its reason; an optional one is passed as ``None`` then."""

    name: str
    optional: bool = False


@dataclass(frozen=True)
class UnitNotes(Input):
    """The notes (markers: seconds, rows, stage notes) of the run's usable units of a
    per-entry ``stage``, each with its ``entry_id``."""

    stage: str


@dataclass(frozen=True)
class Seed(Input):
    """An int seed derived from the run seed: the stage's own (``name=None``), or one shared
    by every stage that names the same ``name`` (e.g. outer folds common to two stages)."""

    name: str | None = None


@dataclass(frozen=True)
class Map(Input):
    """``map(fn, items, shared)``: runs ``fn(shared, *item)`` for every item as a task of the
    cluster (``shared`` sent once), results in item order. Serial outside a run."""


# -- outputs ----------------------------------------------------------------------------------
@dataclass
class UnitOutput:
    """What one per-entry unit stores: a table (the entry's rows) and/or named arrays, and
    ``info`` for its marker (timings and notes that are not part of any dataset)."""

    table: Any = None
    arrays: dict[str, np.ndarray] | None = None
    info: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class Artifact:
    """A file artifact of a dataset stage (a model folder): its format name (recorded in the
    store, so readers know what it is) and its files (name -> bytes, written in this order)."""

    format: str
    files: dict[str, bytes]


@dataclass
class DatasetOutput:
    """What a dataset stage commits.

    Attributes
    ----------
    tables : dict
        Dataset name → ``pyarrow.Table``.
    artifacts : dict
        Artifact name → :class:`Artifact` (a model folder), written by the engine.
    info : dict
        Notes for the stage's marker and the manifest's ``dataset_stages`` (timings).
    notes : dict
        Top-level manifest entries (read by the report, e.g. measured latencies).
    """

    tables: dict[str, Any] = field(default_factory=dict)
    artifacts: dict[str, Artifact] = field(default_factory=dict)
    info: dict[str, Any] = field(default_factory=dict)
    notes: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class Note:
    """A run-summary note about entries whose unit is usable but holds no rows.

    ``key`` names the manifest list of those entries; ``message`` is printed by ``graspforge
    run`` with ``{n}`` (how many) and ``{entries}`` (the first few) filled in."""

    key: str
    message: str


# -- the declaration --------------------------------------------------------------------------
@dataclass(frozen=True)
class Stage:
    """One stage of the DAG.

    Attributes
    ----------
    name : str
        Stage name (``--only`` and ``params.<name>`` take it); equals its module's name.
    func : callable
        The pure function, called with one keyword per ``inputs`` entry plus ``params``.
    per : str
        ``"object"``, ``"frame"`` or ``"dataset"``.
    inputs : mapping of str to Input
        Keyword argument → what the engine passes.
    outputs : tuple of str
        Datasets (and, for dataset stages, artifacts) it writes; each dataset has one
        producer. A per-entry stage's table goes to the first Parquet (or per-entry Zarr)
        output, its arrays to the Zarr outputs.
    params : type
        Frozen dataclass of its parameters (nested dataclasses allowed).
    version : int
        Bumped by hand when the output changes for the same inputs.
    kinds : tuple of str
        Entry kinds it applies to (default: ``("object",)`` or :data:`FRAME_KINDS`).
    scene_only : bool
        An object stage run only for the objects that rendered scenes place.
    load : callable, optional
        Per-entry stages: ``load(table, arrays)`` → the in-memory value downstream ``Loaded``
        and ``SceneObjects`` inputs receive. Dataset stages: ``load(name, files, where)`` →
        the decoded artifact ``name`` (``Catalog.load`` returns it).
    load_cache : int
        How many loaded values a worker keeps (by unit key).
    warm_up : callable, optional
        Called once per worker before work starts (library start-up, JIT-free imports).
    empty_note : Note, optional
        Run-summary note about usable units without rows.
    description : str
        One line for ``docs/dag.md`` and ``graspforge status``.
    """

    name: str
    func: Callable[..., Any]
    per: str
    inputs: Mapping[str, Input]
    outputs: tuple[str, ...]
    params: type
    version: int
    kinds: tuple[str, ...] = ()
    scene_only: bool = False
    load: Callable[[Any, dict], Any] | None = None
    load_cache: int = 8
    warm_up: Callable[[], None] | None = None
    empty_note: Note | None = None
    description: str = ""

    def __post_init__(self):
        if self.per not in FAMILIES:
            raise ValueError(f"stage {self.name}: per must be one of {FAMILIES}, got {self.per!r}")
        if not self.kinds and self.per != "dataset":
            object.__setattr__(self, "kinds", ("object",) if self.per == "object" else FRAME_KINDS)
        object.__setattr__(self, "inputs", dict(self.inputs))
        object.__setattr__(self, "outputs", tuple(self.outputs))
        entry_only = (Entry, EntryFiles, Table, Arrays, Loaded, SceneObjects, ParamsOf, UserGrasps, Rng)
        dataset_only = (Dataset, UnitNotes, Seed, Map)
        for arg, inp in self.inputs.items():
            if not isinstance(inp, Input):
                raise TypeError(f"stage {self.name}: input {arg!r} is not an Input: {inp!r}")
            wrong = dataset_only if self.per != "dataset" else entry_only
            if isinstance(inp, wrong):
                raise TypeError(f"stage {self.name}: {type(inp).__name__} is not an input of a "
                                f"{self.per} stage")
            if arg == "params":
                raise ValueError(f"stage {self.name}: 'params' is passed by the engine")

    # derived views the engine uses ----------------------------------------------------------
    def _of(self, *types) -> list[Input]:
        return [i for i in self.inputs.values() if isinstance(i, types)]

    @property
    def upstream(self) -> tuple[str, ...]:
        """Same-entry stages whose units this stage's unit chains on (order of declaration)."""
        out: list[str] = []
        for i in self._of(Table, Arrays, Loaded, ParamsOf):
            if i.stage not in out:
                out.append(i.stage)
        return tuple(out)

    @property
    def scene_stages(self) -> tuple[str, ...]:
        """Object stages whose units of the scene's objects this stage reads."""
        return tuple(dict.fromkeys(i.stage for i in self._of(SceneObjects)))

    @property
    def uses_gripper(self) -> bool:
        return bool(self._of(Gripper))

    @property
    def uses_user_grasps(self) -> bool:
        return bool(self._of(UserGrasps))

    @property
    def datasets_in(self) -> tuple[str, ...]:
        """Required input datasets (dataset stages)."""
        return tuple(i.name for i in self._of(Dataset) if not i.optional)

    @property
    def datasets_optional(self) -> tuple[str, ...]:
        return tuple(i.name for i in self._of(Dataset) if i.optional)

    @property
    def notes_of(self) -> tuple[str, ...]:
        """Per-entry stages whose unit notes this dataset stage reads."""
        return tuple(i.stage for i in self._of(UnitNotes))
