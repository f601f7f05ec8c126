"""The ``grasp_coverage`` dataset stage: how many grasps each object got, and why not more.

One row per usable object. The counts come from the ``grasps`` units' notes (what
:func:`graspforge.stages.mesh.grasps.sample_grasps` counted while sampling), per candidate
pair (one per draw and contact rule), in the order a pair is tested: drawn → its ray found a
second contact (``no_exit`` otherwise) → within the gripper's opening (``too_wide``) → the
open jaws close on it (``blocked`` otherwise: a jaw would start inside the body) → at least
``min_contact_dist`` apart (``too_thin``) → inside both friction cones (``outside_cone``) =
``antipodal`` → distinct (``unique``) → collision-checked (``checked``) → a collision-free
approach (kept). So ``drawn = no_exit + too_wide + blocked + too_thin + outside_cone +
antipodal`` and ``kept ≤ checked ≤ unique ≤ antipodal``.

``status`` is ``covered`` (at least ``min_grasps``), ``few`` (some), ``none``, ``user only``
(the entry does not sample; its grasps are user-supplied) or ``not counted`` (its grasps unit
was computed before counts were recorded). An object that is not covered gets a ``reason``
naming the test that removed most candidates, with the numbers.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pyarrow as pa

from graspforge import schemas
from graspforge.stage import Dataset, DatasetOutput, Stage, UnitNotes
from graspforge.stages.mesh.grasps import COVERAGE_COUNTS

__all__ = ["CoverageParams", "coverage_reason", "run", "STAGE"]


@dataclass(frozen=True)
class CoverageParams:
    """Parameters of the ``grasp_coverage`` stage.

    Attributes
    ----------
    min_grasps : int
        Grasps an object needs to count as ``covered``.
    """

    min_grasps: int = 50

    def __post_init__(self):
        if self.min_grasps < 1:
            raise ValueError("min_grasps must be >= 1")


def coverage_reason(c: dict) -> str:
    """Why an object got no (or few) grasps, from the sampler's counts (see the module docs)."""
    drawn = c.get("drawn", 0)
    if drawn == 0:
        return "no candidate was drawn"
    if c.get("antipodal", 0) == 0:
        fails = {"too_wide": "wider than the gripper's opening along every sampled axis",
                 "blocked": "the open jaws cannot close on any pair: a jaw of the open gripper "
                            "would start inside the body",
                 "too_thin": "only pairs closer than min_contact_dist (a sheet or wire thinner "
                             "than grasps.min_contact_dist)",
                 "outside_cone": "no pair inside both friction cones",
                 "no_exit": "no ray through the surface leaves the body (an open or inverted mesh?)"}
        worst = max(fails, key=lambda k: (c.get(k, 0), k))
        return f"{fails[worst]}: {c.get(worst, 0)} of {drawn} candidate pairs"
    if c.get("kept", 0) == 0:
        return (f"every approach collides: {c.get('checked', 0)} of {c.get('unique', 0)} distinct "
                f"antipodal pairs checked with the gripper, none has a free approach")
    losses = {"every approach collides": c.get("checked", 0) - c["kept"],
              "wider than the opening": c.get("too_wide", 0),
              "a jaw blocked": c.get("blocked", 0),
              "closer than min_contact_dist": c.get("too_thin", 0),
              "outside the friction cones": c.get("outside_cone", 0),
              "no exit": c.get("no_exit", 0)}
    listed = ", ".join(f"{k} {v}" for k, v in sorted(losses.items(), key=lambda kv: -kv[1]) if v)
    return f"{c['kept']} kept of {drawn} candidate pairs; lost: {listed}"


def run(objects: pa.Table, grasps: pa.Table, grasp_notes: list[dict], *,
        params: CoverageParams) -> DatasetOutput:
    """One coverage row per usable object (objects without any grasp included)."""
    ids = objects.column("object_id").to_pylist()
    sources = objects.column("source").to_pylist()
    owner = np.asarray(grasps.column("object_id").to_pylist(), dtype=object)
    origin = np.asarray(grasps.column("origin").to_pylist(), dtype=object)
    notes = {m["entry_id"]: m for m in grasp_notes}
    rows = []
    for oid, src in zip(ids, sources):
        mine = owner == oid
        n_all, n_sampled = int(mine.sum()), int((mine & (origin == "antipodal")).sum())
        counts = notes.get(oid, {}).get("coverage")
        row = {"object_id": oid, "source": src, "n_grasps": n_all, "n_sampled": n_sampled}
        row.update({k: (int(counts[k]) if counts else None) for k in COVERAGE_COUNTS if k != "kept"})
        if counts is None:
            status = "user only" if n_all and not n_sampled else "not counted"
            reason = ("the entry does not sample grasps" if status == "user only" else
                      "no sampler counts: its grasps unit is quarantined (SELECT * FROM quarantine) "
                      "or was computed before counts were recorded")
        elif n_sampled >= params.min_grasps:
            status, reason = "covered", ""
        else:
            status, reason = ("few" if n_sampled else "none"), coverage_reason(counts)
        rows.append({**row, "status": status, "reason": reason})
    table = pa.Table.from_pylist(rows, schema=schemas.GRASP_COVERAGE.schema)
    by = {s: sum(r["status"] == s for r in rows) for s in ("covered", "few", "none")}
    return DatasetOutput(tables={"grasp_coverage": table}, info={"objects": len(rows), **by})


STAGE = Stage("grasp_coverage", run, per="dataset",
              inputs={"objects": Dataset("objects"), "grasps": Dataset("grasps"),
                      "grasp_notes": UnitNotes("grasps")},
              outputs=("grasp_coverage",), params=CoverageParams, version=2,
              description="grasps per object and, where there are none or few, the reason (METHODS A2)")
