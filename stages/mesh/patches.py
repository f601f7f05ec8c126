"""Local surface patches at both contacts of each grasp (METHODS A4).

Grid: ``P × P`` pixels over ``width_m × width_m`` in the plane perpendicular to the axis ``v``,
centred on the contact. In-plane orientation rule: rows follow ``u`` = the grasp's approach
direction (stored in ``grasps.approach``, perpendicular to ``v``), columns follow
``w = v × u``; pixel ``[i, j]`` is centred at ``contact + g_i·u + g_j·w`` with
``g = linspace(−width/2, width/2, P)``. Both contacts use the SAME ``(u, w)``, so pixel
``[i, j]`` of patch 1 and of patch 2 lie on one line parallel to the axis.

Rays: at ``c1`` along ``+v`` starting ``standoff_m`` before the contact plane, at ``c2`` along
``−v`` likewise (both toward the object). ``depth`` = signed distance of the first hit from the
contact plane along the ray, positive into the object (``t − standoff_m``); the first hit is used
whichever way its face points. Misses, and all pixels of a contact that does not exist (NaN,
user grasps), hold ``sentinel_m`` with ``mask = False``.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pyarrow as pa
import trimesh

from graspforge.stages.common.geometry import first_hit_faces, hit_distance, hit_tables, intersector
from graspforge.stages.common.tables import column_vec3

__all__ = ["PatchParams", "PatchArrays", "extract_patches", "pixel_offsets"]


@dataclass(frozen=True)
class PatchParams:
    """Parameters of :func:`extract_patches` (and of the disc in ``patch_pairs``).

    Attributes
    ----------
    size_px : int
        P, pixels per side.
    width_m : float
        Side of the patch, m (pixel centres span ``[−width/2, width/2]``).
    standoff_m : float
        Ray origins sit this far before the contact plane, m.
    sentinel_m : float
        Depth stored for misses, m.
    """

    size_px: int = 15
    width_m: float = 0.05
    standoff_m: float = 0.05
    sentinel_m: float = 0.05


@dataclass
class PatchArrays:
    """Patches of G grasps, row-aligned with the grasps table.

    Attributes
    ----------
    grasp_id : int64 (G,)
    depth : float32 (G, 2, P, P), m; index 1 of axis 1 is contact 1 (c1), then c2
    mask : bool (G, 2, P, P), True where the pixel's ray hit
    """

    grasp_id: np.ndarray
    depth: np.ndarray
    mask: np.ndarray


def pixel_offsets(size_px: int, width_m: float) -> np.ndarray:
    """In-plane pixel coordinates ``(g_i, g_j)``, float64 (P, P, 2), row-major, m."""
    g = np.linspace(-0.5 * width_m, 0.5 * width_m, size_px)
    gi, gj = np.meshgrid(g, g, indexing="ij")
    return np.stack([gi, gj], axis=-1)


def extract_patches(mesh: trimesh.Trimesh, grasps: pa.Table, *,
                    params: PatchParams = PatchParams()) -> PatchArrays:
    """Cast the patch rays of every grasp (one batched ray query) (METHODS A4).

    Parameters
    ----------
    mesh : trimesh.Trimesh
        Prepared mesh, metres.
    grasps : pyarrow.Table
        ``grasps`` rows of this object (``grasp_id``, ``axis``, ``approach``, ``c1``, ``c2``).
    params : PatchParams

    Returns
    -------
    PatchArrays
        In the order of ``grasps``.
    """
    p = params.size_px
    g = grasps.num_rows
    ids = np.asarray(grasps.column("grasp_id").to_numpy(zero_copy_only=False), dtype=np.int64)
    depth = np.full((g, 2, p, p), params.sentinel_m, dtype=np.float32)
    mask = np.zeros((g, 2, p, p), dtype=bool)
    if g == 0:
        return PatchArrays(ids, depth, mask)
    v = column_vec3(grasps, "axis")
    u = column_vec3(grasps, "approach")
    w = np.cross(v, u)
    # per contact side (G·2 of them, c1 then c2 of each grasp): plane centre, direction
    c = np.stack([column_vec3(grasps, "c1"), column_vec3(grasps, "c2")], axis=1).reshape(-1, 3)
    d = np.stack([v, -v], axis=1).reshape(-1, 3)  # toward the object
    uu = np.repeat(u, 2, axis=0)
    ww = np.repeat(w, 2, axis=0)
    base = c - params.standoff_m * d
    valid = np.isfinite(base).all(axis=1) & np.isfinite(uu).all(axis=1) \
        & np.isfinite(ww).all(axis=1)
    dep = np.full((2 * g, p * p), params.sentinel_m)
    hit = np.zeros((2 * g, p * p), dtype=bool)
    sides = np.flatnonzero(valid)
    if len(sides):
        if len(sides) < len(valid):
            base, uu, ww, d = base[sides], uu[sides], ww[sides], d[sides]
        off = pixel_offsets(p, params.width_m).reshape(p * p, 2)
        gi, gj = off[:, 0], off[:, 1]
        # pixel (i, j) of a side: base + g_i·u + g_j·w, planar layout (sides, P·P)
        o = []
        for k in range(3):
            ok = np.multiply.outer(uu[:, k], gi)
            ok += np.multiply.outer(ww[:, k], gj)
            ok += base[:, k:k + 1]
            o.append(ok)
        dd = tuple(np.ascontiguousarray(d[:, k:k + 1]) for k in range(3))
        isect = intersector(mesh)
        tri = first_hit_faces(isect, o, dd)
        t, _, _ = hit_distance(hit_tables(isect.mesh), tri, o, dd)
        with np.errstate(invalid="ignore"):
            h = (tri >= 0) & np.isfinite(t)  # a grazing hit has no distance: a miss
        t -= params.standoff_m
        dv = np.where(h, t, params.sentinel_m)
        if len(sides) < len(valid):
            dep[sides] = dv
            hit[sides] = h
        else:
            dep, hit = dv, h
    depth = dep.reshape(g, 2, p, p).astype(np.float32)
    mask = hit.reshape(g, 2, p, p)
    return PatchArrays(ids, depth, mask)


# -- the stage ---------------------------------------------------------------------------------
def run(mesh, grasps, *, params: PatchParams) -> dict[str, np.ndarray]:
    """The ``patches`` stage: the two contact patches of every grasp, as arrays."""
    p = extract_patches(mesh, grasps, params=params)
    return {"grasp_id": p.grasp_id, "depth": p.depth, "mask": p.mask}


def _declare():
    from graspforge.stage import Loaded, Stage, Table

    return Stage("patches", run, per="object", inputs={"mesh": Loaded("objects"), "grasps": Table("grasps")},
                 outputs=("patches",), params=PatchParams, version=1,
                 description="local surface patches at both contacts, ray cast (METHODS A4)")


STAGE = _declare()
