"""The ``poses`` stage: the stable resting poses of an object that rendered scenes use.

The poses themselves are computed by :func:`graspforge.stages.scene.render.stable_poses`
(METHODS B1); this stage stores them once per object, so every scene placing the object reads
them instead of recomputing the convex hull's stable poses.
"""
from __future__ import annotations

import numpy as np
import pyarrow as pa

from graspforge import schemas
from graspforge.stage import Entry, Loaded, Stage, UnitOutput
from graspforge.stages.scene.render import PoseParams, stable_poses

__all__ = ["run", "STAGE"]


def run(entry, mesh, *, params: PoseParams) -> UnitOutput:
    """Rotations (P, 3, 3), probabilities (P,) and hull vertices (V, 3) of one object."""
    rots, probs, hull = stable_poses(mesh, params)
    oid = entry.entry_id
    table = pa.Table.from_pylist(
        [{"object_id": oid, "pose_index": i, "rotation": [float(x) for x in r.reshape(9)],
          "probability": float(p)} for i, (r, p) in enumerate(zip(rots, probs))],
        schema=schemas.STABLE_POSES.schema)
    return UnitOutput(table=table, arrays={"rotations": rots, "probs": probs, "hull_vertices": hull})


def _load(table, arrays) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    return arrays["rotations"], arrays["probs"], arrays["hull_vertices"]


STAGE = Stage("poses", run, per="object", inputs={"entry": Entry(), "mesh": Loaded("objects")},
              outputs=("stable_poses",), params=PoseParams, version=1, scene_only=True,
              load=_load, load_cache=64,
              description="stable resting poses of the objects rendered scenes place (METHODS B1)")
