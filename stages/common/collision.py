"""Gripper-object collision checks with python-fcl (private).

One ``fcl.BVHModel`` per object, built once (:func:`object_bvh`); the three box ``CollisionObject``s are built once per
call and only moved with ``setTransform``. fcl has no batch API, so poses are checked in a
Python loop, with an early exit at the first colliding box of a pose.

The BVH is the object's surface: a box entirely inside the object without touching the surface
is not detected (finger boxes sit outside the contacts along the axis, so this only matters for
a box buried in another part of a large object).
"""
from __future__ import annotations

import numpy as np
import fcl
import trimesh

from graspforge.stages.common.geometry import cached_on_mesh, perpendicular_basis
from graspforge.stages.common.gripper import GripperSpec, gripper_boxes

__all__ = ["Collider", "approach_directions", "object_bvh"]


class Collider:
    """Checks gripper poses against one object.

    Parameters
    ----------
    mesh : trimesh.Trimesh
    spec : GripperSpec
    """

    def __init__(self, mesh: trimesh.Trimesh, spec: GripperSpec):
        self.spec = spec
        self._object = fcl.CollisionObject(object_bvh(mesh), fcl.Transform())
        _, _, sizes = gripper_boxes(np.zeros((1, 3)), np.array([[1.0, 0, 0]]),
                                    np.array([[0, 0, 1.0]]), spec)
        self._boxes = [fcl.CollisionObject(fcl.Box(*map(float, s)), fcl.Transform())
                       for s in sizes]
        # The palm is the largest box and the most likely to hit: test it first.
        self._order = (2, 0, 1)
        self._request = fcl.CollisionRequest(num_max_contacts=1, enable_contact=False)

    def free(self, centers: np.ndarray, axes: np.ndarray, approaches: np.ndarray) -> np.ndarray:
        """Whether each gripper pose is collision-free.

        Parameters
        ----------
        centers, axes, approaches : float64 (P, 3)
            Grasp centres (m), unit closing axes, unit approach directions.

        Returns
        -------
        bool (P,)
        """
        rots, ctrs, _ = gripper_boxes(centers, axes, approaches, self.spec)
        out = np.ones(len(ctrs), dtype=bool)
        obj, boxes, req = self._object, self._boxes, self._request
        for p in range(len(ctrs)):  # fcl has no batch API: one collide per box per pose
            r = rots[p, 0]
            for b in self._order:
                boxes[b].setTransform(fcl.Transform(r, ctrs[p, b]))
                if fcl.collide(boxes[b], obj, req, fcl.CollisionResult()):
                    out[p] = False
                    break
        return out


def _build_bvh(mesh: trimesh.Trimesh) -> fcl.BVHModel:
    bvh = fcl.BVHModel()
    v = np.asarray(mesh.vertices, dtype=np.float64)
    f = np.asarray(mesh.faces, dtype=np.int32)
    bvh.beginModel(len(v), len(f))
    bvh.addSubModel(v, f)
    bvh.endModel()
    return bvh


def object_bvh(mesh: trimesh.Trimesh) -> fcl.BVHModel:
    """The fcl BVH of ``mesh`` (object frame), built once per mesh object (about 50 ms for 16k
    faces) and shared by every stage that checks collisions against it; it is read-only in
    queries, and only the CollisionObjects' transforms change."""
    return cached_on_mesh(mesh, "graspforge_fcl_bvh", _build_bvh)


def approach_directions(axes: np.ndarray, k: int) -> np.ndarray:
    """The K candidate approach directions around each grasp axis.

    ``a_k = cos φ_k u + sin φ_k w`` with ``φ_k = 2πk/K`` and ``(u, w)`` from
    :func:`graspforge.stages.common.geometry.perpendicular_basis` (``u`` = normalised component,
    perpendicular to the axis, of the world axis least aligned with it; ``w = v × u``).

    Parameters
    ----------
    axes : float64 (G, 3), unit
    k : int

    Returns
    -------
    float64 (G, K, 3)
    """
    u, w = perpendicular_basis(axes)
    phi = 2.0 * np.pi * np.arange(k) / k
    return (np.cos(phi)[None, :, None] * u[:, None, :]
            + np.sin(phi)[None, :, None] * w[:, None, :])
