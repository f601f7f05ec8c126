"""Gripper-object collision checks with python-fcl (private).

One ``fcl.BVHModel`` per object, built once (:func:`object_bvh`); the three box ``CollisionObject``s are built once per
call and only moved with ``setTransform``. fcl has no batch API, so poses are checked in a
Python loop, with an early exit at the first colliding box of a pose.

Most checked poses collide (75–95 % on YCB scans: the palm sunk into the object), and most of
the loop's time went to proving it. A vectorised proof runs first: a pose whose box holds one
of a fixed subset of the mesh's vertices more than ``_INSIDE_MARGIN_M`` inside its faces
collides (the surface enters the box at that vertex, which fcl's box-triangle test reports
too); fcl decides every other pose. Results are fcl's, pose for pose (``python
bench/bench_mesh_half.py`` checks it on the YCB scans).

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

#: how far inside a box's faces a vertex must lie to prove a collision, m (far above the
#: rounding of the transform, far below anything the gripper geometry resolves)
_INSIDE_MARGIN_M = 1e-6
#: vertices tested per pose (every k-th of the mesh), and poses × vertices per numpy block
_PROBE_VERTICES = 32
_PROBE_PAIRS = 262_144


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
        self._half = 0.5 * np.asarray(sizes, dtype=np.float64) - _INSIDE_MARGIN_M  # (3 boxes, 3)
        v = np.asarray(mesh.vertices, dtype=np.float64)
        self._probe = v[::max(1, -(-len(v) // _PROBE_VERTICES))]  # (≤ _PROBE_VERTICES, 3)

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
        out = ~self._holds_a_vertex(rots[:, 0], ctrs)
        obj, boxes, req = self._object, self._boxes, self._request
        for p in np.flatnonzero(out):  # fcl has no batch API: one collide per box per pose
            r = rots[p, 0]
            for b in self._order:
                boxes[b].setTransform(fcl.Transform(r, ctrs[p, b]))
                if fcl.collide(boxes[b], obj, req, fcl.CollisionResult()):
                    out[p] = False
                    break
        return out


    def _holds_a_vertex(self, rot: np.ndarray, ctrs: np.ndarray) -> np.ndarray:
        """bool (P,): some box of the pose holds a probe vertex strictly inside (a proof of
        collision). ``rot`` (P, 3, 3) box-to-object rotations, ``ctrs`` (P, 3 boxes, 3)."""
        hit = np.zeros(len(ctrs), dtype=bool)
        px, py, pz = (self._probe[:, i] for i in range(3))
        step = max(1, _PROBE_PAIRS // max(len(px), 1))
        for a in range(0, len(ctrs), step):
            r = rot[a:a + step]
            for b in self._order:
                idx = np.flatnonzero(~hit[a:a + step])
                if not len(idx):
                    break
                rr, cc = r[idx], ctrs[a + idx, b]
                inside = None
                for j in range(3):  # |(v − c) · box axis j| < half size j, axis by axis
                    ax = rr[:, :, j]
                    d = px[None, :] * ax[:, 0:1]
                    d += py[None, :] * ax[:, 1:2]
                    d += pz[None, :] * ax[:, 2:3]
                    d -= np.einsum("pi,pi->p", cc, ax)[:, None]
                    ok = np.abs(d, out=d) < self._half[b, j]
                    inside = ok if inside is None else np.logical_and(inside, ok, out=inside)
                hit[a + idx] |= inside.any(axis=1)
        return hit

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
