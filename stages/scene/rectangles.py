"""The ``rectangles`` stage: every labelled candidate of a rendered scene as a grasp rectangle.

A grasp rectangle (Jiang, Moseson & Saxena 2011; the Cornell grasping dataset) is the image
footprint of a parallel-jaw grasp: an oriented rectangle whose first edge (corner 0 → 1) runs
along the closing direction and is as long as the jaw opening, and whose second edge (1 → 2)
is as long as a jaw is wide. For a candidate at pixel ``(u, v)`` with in-plane closing angle
``θ``, opening ``w`` (m) and depth ``z`` (m, camera frame), with focal lengths ``fx, fy``:

    a = (cos θ, sin θ),   n = (−sin θ, cos θ)          (image x = column, y = row)
    W = w · f / z,   H = finger_width · f / z,   f = (fx + fy) / 2   (pixels)
    corners = c − W/2·a − H/2·n,  c + W/2·a − H/2·n,  c + W/2·a + H/2·n,  c − W/2·a + H/2·n

Positives are the feasible candidates (robust, collision-free, reachable: stage
``candidate_labels``), negatives the rest, so a rectangle evaluator (or a model trained on
Cornell-style data) can run on graspforge's scenes. The ``cornell_export`` dataset stage writes
them as Cornell text files.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pyarrow as pa

from graspforge import schemas
from graspforge.stage import Gripper, Loaded, Stage, Table
from graspforge.stages.common.tables import column_vec3
from graspforge.stages.scene.rgbd import Frame

__all__ = ["RectangleParams", "rectangle_corners", "run", "STAGE"]


@dataclass(frozen=True)
class RectangleParams:
    """Parameters of the ``rectangles`` stage.

    Attributes
    ----------
    jaw_width_m : float or None
        Rectangle height in metres before projection; None: the gripper's finger width.
    """

    jaw_width_m: float | None = None

    def __post_init__(self):
        if self.jaw_width_m is not None and not self.jaw_width_m > 0:
            raise ValueError("jaw_width_m must be > 0 (or None: the gripper's finger width)")


def rectangle_corners(u, v, angle, width_px, height_px) -> np.ndarray:
    """Corners of grasp rectangles (see the module docstring for the order).

    Parameters
    ----------
    u, v : float (N,)
        Centre, pixels (column, row).
    angle : float (N,)
        In-plane angle of the closing direction, rad.
    width_px, height_px : float (N,)
        Opening and jaw width, pixels.

    Returns
    -------
    float64 (N, 4, 2)
        ``(x, y)`` of the four corners of each rectangle.
    """
    u, v, angle = (np.asarray(x, dtype=np.float64) for x in (u, v, angle))
    a = np.stack([np.cos(angle), np.sin(angle)], axis=-1)
    n = np.stack([-np.sin(angle), np.cos(angle)], axis=-1)
    hw = 0.5 * np.asarray(width_px, dtype=np.float64)[:, None]
    hh = 0.5 * np.asarray(height_px, dtype=np.float64)[:, None]
    c = np.stack([u, v], axis=-1)
    return np.stack([c - hw * a - hh * n, c + hw * a - hh * n, c + hw * a + hh * n,
                     c - hw * a + hh * n], axis=1)


def run(frame: Frame, candidates: pa.Table, candidate_labels: pa.Table, gripper, *,
        params: RectangleParams) -> pa.Table:
    """One row per candidate: its rectangle corners (pixels) and whether it is a positive."""
    n = candidates.num_rows
    ids = candidates.column("candidate_id").to_numpy()
    z = column_vec3(candidates, "center")[:, 2] if n else np.zeros(0)
    f = 0.5 * (float(frame.K[0, 0]) + float(frame.K[1, 1]))
    corners = rectangle_corners(candidates.column("u").to_numpy(), candidates.column("v").to_numpy(),
                                candidates.column("angle").to_numpy(),
                                candidates.column("opening").to_numpy() * f / z,
                                np.full(n, params.jaw_width_m or gripper.finger_width_m) * f / z)
    feasible = dict(zip(candidate_labels.column("candidate_id").to_pylist(),
                        candidate_labels.column("feasible").to_pylist()))
    positive = [bool(feasible.get(int(c), False)) for c in ids]
    spec = schemas.RECTANGLES.schema
    return pa.table({
        "candidate_id": pa.array(ids, pa.int64()),
        "frame_id": pa.array([frame.frame_id] * n, pa.string()),
        "corners": pa.FixedSizeListArray.from_arrays(pa.array(corners.reshape(-1), pa.float64()), 8),
        "positive": pa.array(positive, pa.bool_()),
    }, schema=spec)


STAGE = Stage("rectangles", run, per="frame", kinds=("rendered",),
              inputs={"frame": Loaded("frames"), "candidates": Table("candidates"),
                      "candidate_labels": Table("candidate_labels"), "gripper": Gripper()},
              outputs=("rectangles",), params=RectangleParams, version=1,
              description="labelled candidates of rendered scenes as Cornell-style grasp rectangles (METHODS G1)")
