"""Shared geometry helpers (private): ray casting, hit points, frames, rotations."""
from __future__ import annotations

import numpy as np
import trimesh
from trimesh.ray.ray_pyembree import RayMeshIntersector

__all__ = [
    "cached_on_mesh",
    "intersector",
    "cast_first",
    "first_hit_faces",
    "hit_distance",
    "hit_tables",
    "HitTables",
    "rotate_planar",
    "axis_angle_planar",
    "surface_centroid",
    "center_of_mass",
    "rodrigues",
    "perpendicular_basis",
    "unit",
]


def intersector(mesh: trimesh.Trimesh) -> RayMeshIntersector:
    """The embree intersector of ``mesh``.

    The mesh's own ``mesh.ray`` is reused when it is an embree intersector: its scene is cached
    on the mesh (and dropped by trimesh if the mesh changes), so stages that cast rays on the
    same mesh object build the BVH once between them.
    """
    ray = getattr(mesh, "ray", None)
    return ray if isinstance(ray, RayMeshIntersector) else RayMeshIntersector(mesh)


#: Key of the per-mesh hit tables in the mesh's own trimesh cache (dropped when it changes).
_TABLES_KEY = "graspforge_hit_tables"


class HitTables:
    """Per-face float64 data for recomputing first hits (cached per mesh, see :func:`hit_tables`).

    Attributes
    ----------
    n : tuple of 3 float64 (F,) arrays
        Components of the outward unit face normals.
    p : tuple of 3 float64 (F,) arrays
        Components of each face's first vertex.
    """

    __slots__ = ("n", "p")

    def __init__(self, mesh: trimesh.Trimesh):
        fn = np.asarray(mesh.face_normals, dtype=np.float64)
        p0 = np.asarray(mesh.vertices, dtype=np.float64)[np.asarray(mesh.faces)[:, 0]]
        self.n = tuple(np.ascontiguousarray(fn[:, i]) for i in range(3))
        self.p = tuple(np.ascontiguousarray(p0[:, i]) for i in range(3))


def cached_on_mesh(mesh: trimesh.Trimesh, key: str, make):
    """``make(mesh)``, built once and kept in the mesh's own trimesh cache.

    trimesh drops its cache when the mesh's vertices or faces change, so the value can never be
    stale; meshes without a usable cache just rebuild it. Used for what several stages derive
    from one mesh object: ray tables, the centre of mass, the fcl BVH.
    """
    cache = getattr(mesh, "_cache", None)
    try:
        value = cache[key] if cache is not None else None
    except Exception:  # pragma: no cover - a trimesh without item access on its cache
        cache, value = None, None
    if value is None:
        value = make(mesh)
        if cache is not None:
            try:
                cache[key] = value
            except Exception:  # pragma: no cover
                pass
    return value


def hit_tables(mesh: trimesh.Trimesh) -> HitTables:
    """The :class:`HitTables` of ``mesh``, built once and kept in the mesh's trimesh cache."""
    return cached_on_mesh(mesh, _TABLES_KEY, HitTables)


def first_hit_faces(isect: RayMeshIntersector, origins, directions) -> np.ndarray:
    """Embree's first-hit triangle of each ray, int (R,), -1 for a miss.

    ``origins`` and ``directions`` are sequences of 3 float64 component arrays (planar layout;
    the origins' components share one shape S, the directions' broadcast to it) or ``(R, 3)``
    arrays. Returns an array of shape S. Same query as ``isect.intersects_first`` (embree in
    float32 on the intersector's scaled scene), but the scaled float32 inputs are written in
    one rounding from float64, without trimesh's extra copies and re-normalisation (the
    direction's length does not change which triangle is hit first).
    """
    wrap = getattr(isect, "_scene", None)
    if isinstance(origins, np.ndarray) and origins.ndim == 2:
        origins = tuple(origins[:, i] for i in range(3))
        directions = tuple(directions[:, i] for i in range(3))
    shape = np.broadcast_shapes(*(np.shape(x) for x in origins))
    r = int(np.prod(shape))
    if r == 0:
        return np.full(shape, -1, dtype=np.int64)
    if not all(hasattr(wrap, a) for a in ("scene", "origin", "scale")):  # pragma: no cover
        # not trimesh's embree wrapper: use the public query
        o = np.stack([np.broadcast_to(x, shape).reshape(-1) for x in origins], axis=1)
        d = np.stack([np.broadcast_to(x, shape).reshape(-1) for x in directions], axis=1)
        return np.asarray(isect.intersects_first(o, d)).reshape(shape)
    o32 = np.empty((r, 3), dtype=np.float32)
    d32 = np.empty((r, 3), dtype=np.float32)
    o3 = o32.reshape(shape + (3,))
    d3 = d32.reshape(shape + (3,))
    o0 = np.asarray(wrap.origin, dtype=np.float64)
    sc = float(wrap.scale)
    tmp = np.empty(shape, dtype=np.float64)
    for i in range(3):
        np.subtract(origins[i], o0[i], out=tmp)
        np.multiply(tmp, sc, out=o3[..., i], casting="same_kind")
        d3[..., i] = directions[i]
    tri = wrap.scene.run(o32, d32)
    return np.asarray(tri).reshape(shape)


def hit_distance(tab: HitTables, tri: np.ndarray, origins, directions):
    """Hit distance recomputed in float64 from the hit triangle's plane, planar layout.

    ``t = n·(p0 − o) / (n·d)``. Rows with ``tri < 0`` get the values of face 0 (mask them).

    Returns
    -------
    t, denom : float64 arrays of ``tri``'s shape
        Distance along the ray and ``n·d``.
    nrm : tuple of 3 float64 arrays
        The hit face's normal components.
    """
    idx = np.reshape(tri, -1)
    shape = np.shape(tri)
    nrm = tuple(tab.n[i].take(idx, mode="clip").reshape(shape) for i in range(3))
    num = None
    denom = None
    with np.errstate(divide="ignore", invalid="ignore"):
        for i in range(3):
            q = tab.p[i].take(idx, mode="clip").reshape(shape)
            q -= origins[i]
            q *= nrm[i]
            num = q if num is None else np.add(num, q, out=num)
            e = nrm[i] * directions[i]
            denom = e if denom is None else np.add(denom, e, out=denom)
        t = num / denom
    return t, denom, nrm


def cast_first(isect: RayMeshIntersector, origins: np.ndarray, directions: np.ndarray):
    """First hit of each ray, with the hit distance recomputed in float64.

    Embree works in float32; the triangle index it returns is kept, and the distance along the
    ray is recomputed exactly from the triangle's plane, ``t = n·(p0 − o) / (n·d)``.

    Parameters
    ----------
    isect : RayMeshIntersector
    origins, directions : float64 (R, 3)
        Ray origins (m) and unit directions.

    Returns
    -------
    tri : int64 (R,)
        Hit triangle, -1 for a miss.
    t : float64 (R,)
        Distance along the ray to the hit (m); NaN for a miss.
    normal : float64 (R, 3)
        Outward unit face normal of the hit triangle; NaN for a miss.
    """
    origins = np.asarray(origins, dtype=np.float64).reshape(-1, 3)
    directions = np.asarray(directions, dtype=np.float64).reshape(-1, 3)
    r = len(origins)
    if r == 0:
        return np.full(0, -1, dtype=np.int64), np.full(0, np.nan), np.full((0, 3), np.nan)
    o = tuple(origins[:, i] for i in range(3))
    d = tuple(directions[:, i] for i in range(3))
    tri = first_hit_faces(isect, o, d).astype(np.int64)
    t, _, nrm = hit_distance(hit_tables(isect.mesh), tri, o, d)
    # A ray grazing its triangle's plane has no usable distance: treat it as a miss.
    tri[~np.isfinite(t)] = -1
    miss = tri < 0
    t[miss] = np.nan
    nrm = np.stack(nrm, axis=1)
    nrm[miss] = np.nan
    return tri, t, nrm


def rotate_planar(k, cos, sin, v):
    """Rodrigues rotation with precomputed trigonometry, planar layout.

    ``v cosθ + (k × v) sinθ + k (k·v)(1 − cosθ)`` for unit axes ``k`` (3 arrays), ``cos``,
    ``sin`` of the angles, and vectors ``v`` (3 arrays, broadcast against ``k``). Reusing one
    ``(k, cos, sin)`` for several vectors applies the same rotation without recomputing it.

    Returns
    -------
    tuple of 3 float64 arrays
    """
    kx, ky, kz = k
    vx, vy, vz = v
    a = kx * vx
    a += ky * vy
    a += kz * vz
    a *= 1.0 - cos
    out = []
    for ki, vi, cr in ((kx, vx, ky * vz - kz * vy), (ky, vy, kz * vx - kx * vz),
                       (kz, vz, kx * vy - ky * vx)):
        cr *= sin
        cr += vi * cos
        cr += ki * a
        out.append(cr)
    return tuple(out)


def axis_angle_planar(xi, sigma: float = 1.0):
    """Unit axis and ``(cos, sin)`` of rotation vectors ``sigma·ξ`` given as 3 arrays.

    The axis is ``ξ/|ξ|`` (``0`` where ``ξ = 0``, an identity rotation whatever the axis).

    Returns
    -------
    k : tuple of 3 arrays; cos, sin : arrays
    """
    x, y, z = xi
    nrm = x * x
    nrm += y * y
    nrm += z * z
    np.sqrt(nrm, out=nrm)
    theta = nrm * sigma
    # |ξ| = 0 gives ξ/tiny = 0 exactly; any representable |ξ| > 0 is at least tiny.
    inv = np.maximum(nrm, np.finfo(np.float64).tiny)
    np.divide(1.0, inv, out=inv)
    return (x * inv, y * inv, z * inv), np.cos(theta), np.sin(theta)


def surface_centroid(mesh: trimesh.Trimesh) -> np.ndarray:
    """Area-weighted mean of the face centroids, float64 (3,), m."""
    a = mesh.area_faces
    return (a[:, None] * mesh.triangles_center).sum(axis=0) / a.sum()


def center_of_mass(mesh: trimesh.Trimesh) -> tuple[np.ndarray, str]:
    """Centre of mass and how it was computed (METHODS A1).

    Returns ``(mesh.center_mass, "volume")`` for a watertight mesh of positive volume (uniform
    density), else ``(surface_centroid(mesh), "surface")``. Cached in the mesh's trimesh cache
    (dropped when the mesh changes); a fresh copy of the array is returned.
    """
    hit = cached_on_mesh(mesh, "graspforge_center_of_mass", _center_of_mass)
    return np.array(hit[0], dtype=np.float64), hit[1]


def _center_of_mass(mesh: trimesh.Trimesh) -> tuple[np.ndarray, str]:
    if mesh.is_watertight:
        vol = float(mesh.volume)
        if np.isfinite(vol) and vol > 0:
            return np.asarray(mesh.center_mass, dtype=np.float64), "volume"
    return surface_centroid(mesh), "surface"


def unit(v: np.ndarray) -> np.ndarray:
    """Rows of ``v`` scaled to unit length (zero rows become NaN)."""
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        return v / n


def rodrigues(rotvec: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate vectors by ``expm([ξ]×)`` (Rodrigues' formula), vectorised.

    Parameters
    ----------
    rotvec : float64 (..., 3)
        Rotation vectors ξ (axis × angle, rad).
    v : float64 (..., 3)
        Vectors to rotate (broadcast against ``rotvec``).

    Returns
    -------
    float64 (..., 3)
        ``v cosθ + (k × v) sinθ + k (k·v)(1 − cosθ)`` with ``θ = |ξ|``, ``k = ξ/θ``.
    """
    theta = np.linalg.norm(rotvec, axis=-1, keepdims=True)
    small = theta < 1e-12
    safe = np.where(small, 1.0, theta)
    k = rotvec / safe
    c = np.cos(theta)
    s = np.sin(theta)
    v = np.broadcast_to(v, np.broadcast_shapes(v.shape, rotvec.shape))
    kv = np.sum(k * v, axis=-1, keepdims=True)
    out = v * c + np.cross(k, v) * s + k * kv * (1.0 - c)
    # For |ξ| < 1e-12 the first-order form v + ξ × v is exact to rounding.
    return np.where(small, v + np.cross(rotvec, v), out)


def perpendicular_basis(v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A deterministic orthonormal basis ``(u, w)`` of the plane perpendicular to each ``v``.

    Rule: ``u`` is the normalised component, perpendicular to ``v``, of the world axis
    (+x, +y or +z) least aligned with ``v`` (smallest ``|v·e|``, ties to the lower index);
    ``w = v × u``. Since ``|v·e| ≤ 1/√3`` for that axis, ``u`` is never ill-conditioned.
    The choice jumps where the least-aligned axis changes (no continuous choice exists on the
    sphere), which is harmless: it only fixes where the K approach angles start.

    Parameters
    ----------
    v : float64 (G, 3), unit rows

    Returns
    -------
    u, w : float64 (G, 3)
    """
    v = np.asarray(v, dtype=np.float64).reshape(-1, 3)
    k = np.argmin(np.abs(v), axis=1)
    e = np.zeros_like(v)
    e[np.arange(len(v)), k] = 1.0
    u = unit(e - v * np.sum(e * v, axis=1, keepdims=True))
    w = np.cross(v, u)
    return u, w
