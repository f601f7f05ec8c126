"""Physical check of grasps in MuJoCo: the ``grasp_sim`` stage (METHODS A6).

An open counterpart of ACRONYM's simulated labels. Per object (one Dask task per batch of
objects, like every object stage), a sample of its mesh-half grasps and all of its
user-supplied grasps are simulated by :class:`graspforge.stages.common.physics.GraspSimulator`
(the protocol, its phases and failure rules are documented there): place the open gripper,
close with a bounded force, gravity on, lift, shake; success iff the object still touches both
pads. Stored per grasp: success, the failure mode and the object's displacement in the hand.

Open choices (fixed by :class:`GraspSimParams`):

- **Switch.** The physics check is off unless ``convex_parts.enabled`` is true (it costs far
  more than PFC): without parts this stage returns no rows, cheaply.
- **Sample.** ``n_per_object`` antipodal grasps per object: those with the smallest
  ``splitmix64(grasp_id ^ 0x5EED_A6)``, a pseudo-random choice that is a pure function of each
  grasp's id (so it does not depend on the other grasps, the batch or the seed, and growing
  ``n_per_object`` only adds grasps); every user grasp (origin other than ``antipodal``) is
  always simulated. Rows follow the order of the ``grasps`` table.
- **Mass.** The catalog's ``mass_kg`` of the object; else ``density_kg_m3`` times the mesh
  volume (watertight meshes) or the convex parts' total hull volume.
- **Collider.** The object's CoACD parts (``convex_parts``), never the raw mesh.

Determinism: one MuJoCo model per object, a fresh ``mjData`` per grasp, every per-grasp model
field set before each grasp, single-threaded stepping: the same bytes on every run and worker
count.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pyarrow as pa

from graspforge.schemas import GRASP_SIM
from graspforge.stages.common.errors import BadInput
from graspforge.stages.common.physics import GraspSimulator, SimParams
from graspforge.stages.common.randomness import splitmix64
from graspforge.stages.common.tables import column_vec3, table

__all__ = ["GraspSimParams", "select_grasps", "simulate_grasps", "run", "STAGE"]

#: salt of the sample order (any fixed constant: the choice must not follow ``grasp_id``'s own
#: order, which is the hash the sampler already uses)
_SAMPLE_SALT = np.uint64(0x5EEDA6)


@dataclass(frozen=True)
class GraspSimParams(SimParams):
    """Parameters of the ``grasp_sim`` stage: the simulation's (:class:`SimParams`: friction,
    closing force, phases, timestep, contact settings) plus the sample and the mass fallback.

    Attributes
    ----------
    n_per_object : int
        Antipodal grasps simulated per object (all user grasps are simulated in addition).
    density_kg_m3 : float
        Density used when the catalog gives no mass.
    """

    n_per_object: int = 32
    density_kg_m3: float = 1000.0

    def __post_init__(self) -> None:
        super().__post_init__()
        if isinstance(self.n_per_object, bool) or not isinstance(self.n_per_object, int) or self.n_per_object < 0:
            raise ValueError(f"n_per_object must be a non-negative integer, got {self.n_per_object!r}")
        d = self.density_kg_m3
        if not (isinstance(d, (int, float)) and math.isfinite(d) and d > 0):
            raise ValueError(f"density_kg_m3 must be positive, got {d!r}")

    def sim(self) -> SimParams:
        """The simulation's params alone."""
        from dataclasses import fields

        return SimParams(**{f.name: getattr(self, f.name) for f in fields(SimParams)})


def select_grasps(grasps: pa.Table, n_per_object: int) -> np.ndarray:
    """Row indices (ascending) of the grasps to simulate: every non-antipodal (user) grasp and
    the ``n_per_object`` antipodal grasps of smallest ``splitmix64(grasp_id ^ salt)``."""
    if grasps.num_rows == 0:
        return np.zeros(0, dtype=np.int64)
    ids = np.asarray(grasps.column("grasp_id").to_numpy(zero_copy_only=False), dtype=np.int64)
    origin = np.asarray(grasps.column("origin").to_pylist(), dtype=object)
    sampled = np.flatnonzero(origin == "antipodal")
    user = np.flatnonzero(origin != "antipodal")
    keys = splitmix64(ids[sampled].astype(np.uint64) ^ _SAMPLE_SALT)
    order = np.lexsort((ids[sampled], keys))  # ties (never in practice) by id
    chosen = sampled[order[:n_per_object]]
    return np.sort(np.concatenate([user, chosen])).astype(np.int64)


def object_mass(objects: pa.Table, parts: list[np.ndarray], density: float) -> float:
    """The simulated mass, kg (see the module docstring)."""
    from graspforge.stages.common.physics import hull_volumes

    row = objects.to_pylist()[0] if objects.num_rows else {}
    m = row.get("mass_kg")
    if m is not None and math.isfinite(m) and m > 0:
        return float(m)
    v = row.get("volume_m3")
    if v is None or not (math.isfinite(v) and v > 0):
        v = float(hull_volumes(parts).sum())
    return float(density * v)


def simulate_grasps(parts: list[np.ndarray], mass_kg: float, grasps: pa.Table, gripper,
                    params: GraspSimParams = GraspSimParams()) -> pa.Table:
    """Simulate every row of ``grasps`` (one object); :data:`GRASP_SIM` rows in that order."""
    g = grasps.num_rows
    res = []
    if g:
        try:
            sim = GraspSimulator(parts, mass_kg, gripper, params.sim())
        except ValueError as exc:  # MuJoCo compile errors are ValueErrors too
            raise BadInput(f"the physics model of this object could not be built: {exc}") from None
        centers = column_vec3(grasps, "center")
        axes = column_vec3(grasps, "axis")
        approaches = column_vec3(grasps, "approach")
        res = [sim.simulate(centers[i], axes[i], approaches[i]) for i in range(g)]
    return table({
        "grasp_id": grasps.column("grasp_id").combine_chunks() if g else pa.array([], pa.int64()),
        "object_id": grasps.column("object_id").combine_chunks() if g else pa.array([], pa.string()),
        "origin": grasps.column("origin").combine_chunks() if g else pa.array([], pa.string()),
        "success": pa.array([r.success for r in res], type=pa.bool_()),
        "failure_mode": pa.array([r.failure_mode for r in res], type=pa.string()),
        "displacement_m": pa.array([r.displacement_m for r in res], type=pa.float64()),
        "rotation_rad": pa.array([r.rotation_rad for r in res], type=pa.float64()),
        "mass_kg": pa.array([float(mass_kg)] * g, type=pa.float64()),
    }, GRASP_SIM.schema)


# -- the stage ---------------------------------------------------------------------------------
def run(objects, parts, grasps, gripper, *, params: GraspSimParams):
    """The ``grasp_sim`` stage: no rows without convex parts (the physics switch is off)."""
    if not parts or grasps.num_rows == 0:
        return GRASP_SIM.schema.empty_table()
    chosen = grasps.take(pa.array(select_grasps(grasps, params.n_per_object)))
    mass = object_mass(objects, parts, params.density_kg_m3)
    return simulate_grasps(parts, mass, chosen, gripper, params)


def _declare():
    from graspforge.stage import Gripper, Loaded, Stage, Table

    return Stage("grasp_sim", run, per="object",
                 inputs={"objects": Table("objects"), "parts": Loaded("convex_parts"),
                         "grasps": Table("grasps"), "gripper": Gripper()},
                 outputs=("grasp_sim",), params=GraspSimParams, version=1,
                 description="physical check of a sample of grasps in MuJoCo: close, lift, shake "
                             "(METHODS A6; on with convex_parts.enabled)")


STAGE = _declare()
