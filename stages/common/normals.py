"""Contact normals: the hit face's normal, or one smoothed over a small surface neighbourhood.

Real scans (YCB) are noisy at the scale of their triangles: the normal of the single face a ray
hits can be several degrees off the surface's, which matters at the friction-cone edge. Dex-Net
smooths normals over 1–3 mm of surface. This module gives both, behind one switch:

- ``"face"``: the outward unit normal of the hit face (what the stages used so far);
- ``"smoothed"``: the area-weighted mean of the face normals of the surface within a Euclidean
  ball of radius ``r`` around the contact point, counting only surface on the contact's own side
  (face normal · reference normal ``> same_side_cos``, 0 by default), so that the two sides of a
  thin wall (closer than ``r``) do not cancel.

The approximation (:class:`NormalField`), built once per mesh:

1. *Samples.* Every face is cut into ``k_f²`` congruent sub-triangles, ``k_f = ceil(longest
   edge / grid_m)`` (``grid_m = 2·radius_m`` by default, coarsened if needed so that there are
   at most ``max_samples``); each sub-triangle is a sample at its centroid carrying the face's
   normal and ``area_f / k_f²``. Fine meshes (edges ≤ 2r: scans) have ``k_f = 1``, one sample
   per face at its centroid (the usual "faces whose centroid is in the ball" rule); large faces
   of coarse meshes are covered finely enough that a ball of radius ``r`` inside one face sees
   only that face. (A grid of spacing r instead of 2r was measured: no better on the analytic
   cases, 2–5x slower to build on YCB scans.)
2. *Nodes.* The smoothed normal is evaluated exactly (on the samples) at nodes: the mesh's
   vertices for faces with ``k_f = 1`` (shared between faces, so the field is continuous across
   edges) and the ``(k+1)(k+2)/2`` points of the regular grid of each face with ``k_f > 1``.
   At node ``x`` with reference normal ``m`` (area-weighted vertex normal, or the face's own
   normal for a grid node), ``N(x) = Σ a_s n_s`` over samples ``s`` with ``|c_s − x| ≤ r`` and
   ``n_s·m > same_side_cos``, normalised; an empty or cancelling neighbourhood gives ``m``.
   On a dense mesh (samples on average closer than ``r/3``) samples are first merged per cell
   of an ``r/3`` voxel grid *and* per normal class (the dominant axis and sign of the normal,
   6 classes), keeping their summed ``a·n``, area and area-weighted centroid: a merged sample
   never mixes the two sides of a wall, and a ball holds at most about ``9π`` samples per
   side whatever the tessellation (measured on an 80k-face sphere of 3 cm at r = 2 mm: mean
   error to the radial normal 0.10° merged, 0.04° unmerged, 0.29° for the face normal). The
   neighbourhoods come from a KD-tree query (scipy ``cKDTree.sparse_distance_matrix``, nodes in
   spatially sorted chunks) and three ``bincount`` sums.
3. *Query* (:meth:`NormalField.at`, :meth:`NormalField.at_planar`): the linear
   (barycentric) interpolation, renormalised, of the node normals of the (sub-)triangle that
   holds the contact. Within one (sub-)triangle it is affine in the point, so it is
   precomputed as ``N = A p + c`` (12 numbers per sub-triangle): 12 gathers and 18 flops per
   contact and no tree query at run time. On a gridded face the contact's barycentric
   coordinates (a precomputed 2×3 matrix per face, clipped into the triangle) first select the
   grid cell and which half of it. A (sub-)triangle whose three node normals are not pairwise
   within 90° (a sliver across a thin wall's rim, a fold in a noisy scan) would interpolate
   through zero: its corners all take their normalised sum instead (the face normal if that
   vanishes), so the result never degenerates.

The smoothed normal is the surface's, not the face's: on a face folded over by scan noise
(its own normal points into the object) it follows the neighbourhood and so has
``N·n_face < 0``. Which side a ray hit (a jaw facing the surface, a ray exiting it) is a
property of the face hit and should keep being decided with the face normal; the smoothed
normal is for the friction-cone angle.

What this means on simple shapes: inside a flat face, farther than ``r + grid_m`` from its
edges, the smoothed normal equals the face normal (to rounding); within that distance of an
edge the field blends towards the neighbouring faces (the definition does; grid interpolation
adds at most ``grid_m``). On a fine mesh the same holds at ``r`` plus one triangle from a sharp
edge. (With the default side test a face meeting a grid node's face at exactly 90° has
``n·m = 0`` and does not count, so trimesh's 12-triangle box keeps its exact face normals
everywhere; on a fine tessellation of it an edge vertex's reference is the 45° vertex normal
and both faces count.) On a finely tessellated curved surface it behaves like Phong shading
with vertex normals averaged over the r-ball, which removes the facets' own error and averages
out vertex noise over ``≈ π r² / a_face`` faces.
"""
from __future__ import annotations

from dataclasses import dataclass

import math

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from graspforge.stages.common.geometry import cached_on_mesh

__all__ = [
    "NORMAL_MODES",
    "DEFAULT_NORMAL_MODE",
    "DEFAULT_NORMAL_RADIUS_M",
    "NormalField",
    "normal_field",
    "contact_normals",
    "NormalParams",
]

#: Values of the ``normals`` parameter.
NORMAL_MODES = ("face", "smoothed")
#: Default mode and radius (see bench/bench_normals.py for the figures behind them).
DEFAULT_NORMAL_MODE = "smoothed"
DEFAULT_NORMAL_RADIUS_M = 0.003
#: Bound on the number of samples of a field (coarse meshes with large faces are gridded at a
#: spacing ``grid_m ≥ 2·radius_m`` that keeps them under it).
MAX_SAMPLES = 400_000
#: Nodes are processed in chunks of this many in the neighbourhood query (bounds memory).
_NODE_CHUNK = 40_000


def _unit_rows(v: np.ndarray, fallback: np.ndarray) -> np.ndarray:
    n = np.sqrt(np.einsum("ij,ij->i", v, v))
    bad = ~(n > 1e-300)
    out = v / np.where(bad, 1.0, n)[:, None]
    out[bad] = fallback[bad]
    return out


def _grid(k: int):
    """Local grid of a face cut in k² sub-triangles, in the face's barycentric ``(b1, b2)``.

    Node ``(i, j)`` (``i + j ≤ k``) is at ``(i/k, j/k)``, local index ``j(k+1) − j(j−1)/2 + i``.
    Sub-triangles: the *lower* ones of cell ``(i, j)`` (``i + j ≤ k−1``), nodes
    ``(i, j), (i+1, j), (i, j+1)``, local index ``jk − j(j−1)/2 + i``; then the *upper* ones
    (``i + j ≤ k−2``), nodes ``(i+1, j+1), (i, j+1), (i+1, j)``, local index
    ``k(k+1)/2 + j(k−1) − j(j−1)/2 + i``.

    Returns
    -------
    nodes : float64 (n_k, 2)
    cents : float64 (k², 2)
        Sub-triangle centroids.
    tris : int64 (k², 3)
        Local node indices of each sub-triangle (the order above).
    ij : int64 (k², 3)
        ``(i, j, upper)`` of each sub-triangle.
    """
    def nid(i, j):
        return j * (k + 1) - j * (j - 1) // 2 + i

    nodes = [(i / k, j / k) for j in range(k + 1) for i in range(k + 1 - j)]
    cents, tris, ij = [], [], []
    for j in range(k):
        for i in range(k - j):
            cents.append(((i + 1 / 3) / k, (j + 1 / 3) / k))
            tris.append((nid(i, j), nid(i + 1, j), nid(i, j + 1)))
            ij.append((i, j, 0))
    for j in range(k - 1):
        for i in range(k - 1 - j):
            cents.append(((i + 2 / 3) / k, (j + 2 / 3) / k))
            tris.append((nid(i + 1, j + 1), nid(i, j + 1), nid(i + 1, j)))
            ij.append((i, j, 1))
    return (np.array(nodes, dtype=np.float64), np.array(cents, dtype=np.float64),
            np.array(tris, dtype=np.int64), np.array(ij, dtype=np.int64))


def _merge_samples(pos, nw, area, cell):
    """Merge samples per (voxel of side ``cell``, normal class); see the module docstring.

    ``pos`` (S, 3) centroids, ``nw`` (S, 3) area-weighted normals, ``area`` (S,).
    Returns merged ``(pos, nw, area)``, in a deterministic (sorted key) order.
    """
    if len(pos) == 0:
        return pos, nw, area
    q = np.floor((pos - pos.min(axis=0)) / cell).astype(np.int64)
    ax = np.argmax(np.abs(nw), axis=1)
    sign = nw[np.arange(len(nw)), ax] < 0
    cls = ax * 2 + sign
    span = q.max(axis=0) + 1
    if np.prod(span.astype(np.float64)) * 6 < 2.0**62:
        key = ((q[:, 0] * span[1] + q[:, 1]) * span[2] + q[:, 2]) * 6 + cls
        _, inv = np.unique(key, return_inverse=True)
    else:  # pragma: no cover - a mesh over 2^20 cells wide
        _, inv = np.unique(np.column_stack([q, cls]), axis=0, return_inverse=True)
    inv = inv.reshape(-1)
    n = int(inv.max()) + 1
    a = np.bincount(inv, weights=area, minlength=n)
    out_p = np.stack([np.bincount(inv, weights=pos[:, c] * area, minlength=n) for c in range(3)],
                     axis=1)
    out_p /= np.where(a > 0, a, 1.0)[:, None]
    out_n = np.stack([np.bincount(inv, weights=nw[:, c], minlength=n) for c in range(3)], axis=1)
    return out_p, out_n, a


class NormalField:
    """Smoothed contact normals of one mesh (see the module docstring for the approximation).

    Parameters
    ----------
    mesh : trimesh.Trimesh
        Outward-oriented mesh (metres).
    radius_m : float
        Radius of the surface neighbourhood, m (> 0).
    same_side_cos : float
        Surface counts towards a node's normal only where its normal · the node's reference
        normal exceeds this (0: the same side; keeps the two sides of a thin wall apart).
    grid_m : float, optional
        Node and sample spacing on faces longer than it; default ``2·radius_m``.
    merge_m : float, optional
        Voxel side for merging samples; default ``radius_m / 3`` where the samples are on
        average closer than that (dense meshes), else 0 (no merging).
    max_samples : int
        Bound on the sample count; ``grid_m`` grows to keep under it.

    Attributes
    ----------
    radius_m, grid_m, merge_m, same_side_cos : float
    n_nodes, n_samples : int
        Nodes evaluated and (merged) samples summed over.
    build_s : float
        Wall time of the construction, s.
    """

    def __init__(self, mesh: trimesh.Trimesh, radius_m: float = DEFAULT_NORMAL_RADIUS_M, *,
                 same_side_cos: float = 0.0, grid_m: float | None = None,
                 merge_m: float | None = None, max_samples: int = MAX_SAMPLES):
        import time

        t0 = time.perf_counter()
        radius_m = float(radius_m)
        if not (radius_m > 0 and math.isfinite(radius_m)):
            raise ValueError(f"radius_m must be a positive finite length, got {radius_m!r}")
        self.radius_m = radius_m
        self.same_side_cos = float(same_side_cos)
        verts = np.asarray(mesh.vertices, dtype=np.float64)
        faces = np.asarray(mesh.faces, dtype=np.int64)
        fn = np.asarray(mesh.face_normals, dtype=np.float64)
        area = np.asarray(mesh.area_faces, dtype=np.float64)
        nf, nv = len(faces), len(verts)
        tri = verts[faces]  # (F, 3, 3)
        v0 = tri[:, 0]
        e1 = tri[:, 1] - v0
        e2 = tri[:, 2] - v0
        longest = np.sqrt(np.max(np.stack([np.einsum("ij,ij->i", e, e) for e in
                                            (e1, e2, tri[:, 2] - tri[:, 1])], axis=1), axis=1))
        longest[~np.isfinite(longest)] = 0.0

        grid = 2.0 * radius_m if grid_m is None else float(grid_m)
        k = np.maximum(1, np.ceil(longest / grid - 1e-9)).astype(np.int64)
        while int(np.sum(k * k)) > max_samples and k.max() > 1:
            grid *= 1.25
            k = np.maximum(1, np.ceil(longest / grid - 1e-9)).astype(np.int64)
        self.grid_m = grid

        # --- per-face barycentric matrices: (b1, b2) = M (p − v0)
        d00 = np.einsum("ij,ij->i", e1, e1)
        d01 = np.einsum("ij,ij->i", e1, e2)
        d11 = np.einsum("ij,ij->i", e2, e2)
        den = d00 * d11 - d01 * d01
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = np.where(den > 0, 1.0 / den, 0.0)
        m1 = (d11[:, None] * e1 - d01[:, None] * e2) * inv[:, None]
        m2 = (d00[:, None] * e2 - d01[:, None] * e1) * inv[:, None]
        self._uniform = bool((k == 1).all())
        if not self._uniform:  # (b1, b2) = (M1·p + o1, M2·p + o2)
            self._m1 = tuple(np.ascontiguousarray(m1[:, i]) for i in range(3)) + (
                -np.einsum("ij,ij->i", m1, v0),)
            self._m2 = tuple(np.ascontiguousarray(m2[:, i]) for i in range(3)) + (
                -np.einsum("ij,ij->i", m2, v0),)
            self._kf = k.astype(np.float64)
            self._tri_k = self._kf * (self._kf + 1.0) * 0.5
        self._fn = tuple(np.ascontiguousarray(fn[:, i]) for i in range(3))

        # --- nodes, samples, and each face's node slots and sub-triangles
        fine = k == 1
        ff = np.flatnonzero(fine)
        vn = np.zeros((nv, 3))  # area-weighted vertex normals: the side of vertex nodes
        for c in range(3):
            w = (fn[:, c] * area)[ff]
            for j in range(3):
                vn[:, c] += np.bincount(faces[ff, j], weights=w, minlength=nv)
        used = np.zeros(nv, dtype=bool)
        used[faces[ff].ravel()] = True
        vid = np.flatnonzero(used)
        node_of_vertex = np.full(nv, -1, dtype=np.int64)
        node_of_vertex[vid] = np.arange(len(vid))
        node_pos = [verts[vid]]
        node_ref = [_unit_rows(vn[vid], np.tile([0.0, 0.0, 1.0], (len(vid), 1)))]
        samp_pos = [tri[ff].mean(axis=1)]
        samp_nw = [fn[ff] * area[ff, None]]
        samp_a = [area[ff]]
        # sub-triangles: per face, k² of them; each has 3 node ids and its (i, j, upper)
        n_sub = k * k
        sub_off = np.zeros(nf + 1, dtype=np.int64)
        sub_off[1:] = np.cumsum(n_sub)
        ns = int(sub_off[-1])
        sub_nodes = np.empty((ns, 3), dtype=np.int64)
        sub_face = np.repeat(np.arange(nf), n_sub)
        sub_ij = np.zeros((ns, 3), dtype=np.int64)
        sub_nodes[sub_off[ff]] = node_of_vertex[faces[ff]]
        nxt = len(vid)
        for kk in np.unique(k[~fine]):
            kk = int(kk)
            fsel = np.flatnonzero(k == kk)
            gn, gc, gt, gij = _grid(kk)
            pos = (v0[fsel, None, :] + gn[None, :, 0:1] * e1[fsel, None, :]
                   + gn[None, :, 1:2] * e2[fsel, None, :])
            node_pos.append(pos.reshape(-1, 3))
            node_ref.append(np.repeat(fn[fsel], len(gn), axis=0))
            base = nxt + len(gn) * np.arange(len(fsel))
            rows = sub_off[fsel][:, None] + np.arange(len(gt))  # (Fk, k²)
            sub_nodes[rows] = base[:, None, None] + gt[None, :, :]
            sub_ij[rows] = gij[None, :, :]
            nxt += len(fsel) * len(gn)
            cp = (v0[fsel, None, :] + gc[None, :, 0:1] * e1[fsel, None, :]
                  + gc[None, :, 1:2] * e2[fsel, None, :])
            samp_pos.append(cp.reshape(-1, 3))
            sa = np.repeat(area[fsel] / (kk * kk), len(gc))
            samp_nw.append(np.repeat(fn[fsel], len(gc), axis=0) * sa[:, None])
            samp_a.append(sa)
        node_pos = np.concatenate(node_pos)
        node_ref = np.concatenate(node_ref)
        samp_pos = np.concatenate(samp_pos)
        samp_nw = np.concatenate(samp_nw)
        samp_a = np.concatenate(samp_a)
        if merge_m is None:  # merge only where it pays: samples under r/3 apart on average
            spacing = math.sqrt(float(samp_a.sum()) / max(len(samp_a), 1))
            merge = radius_m / 3.0 if spacing < radius_m / 3.0 else 0.0
        else:
            merge = float(merge_m)
        self.merge_m = merge
        if merge > 0:
            samp_pos, samp_nw, samp_a = _merge_samples(samp_pos, samp_nw, samp_a, merge)
        self.n_nodes = len(node_pos)
        self.n_samples = len(samp_pos)

        # --- node normals: area-weighted sums over the r-ball, same side only
        acc = np.zeros((self.n_nodes, 3))
        if self.n_samples and self.n_nodes:
            stree = cKDTree(samp_pos)
            snn = np.sqrt(np.einsum("ij,ij->i", samp_nw, samp_nw))
            sdir = samp_nw / np.where(snn > 0, snn, 1.0)[:, None]
            # planar copies: 1-D gathers per pair are much cheaper than row gathers + einsum
            sd32 = [np.ascontiguousarray(sdir[:, c], dtype=np.float32) for c in range(3)]
            snw = [np.ascontiguousarray(samp_nw[:, c]) for c in range(3)]
            order = np.lexsort(np.floor(node_pos / (4.0 * radius_m)).T[::-1])
            for a in range(0, self.n_nodes, _NODE_CHUNK):
                sel = order[a:a + _NODE_CHUNK]
                ntree = cKDTree(node_pos[sel])
                pr = ntree.sparse_distance_matrix(stree, radius_m, output_type="ndarray")
                i = np.ascontiguousarray(pr["i"])
                j = np.ascontiguousarray(pr["j"])
                del pr
                ref = node_ref[sel]
                dot = sd32[0].take(j)
                dot *= ref[:, 0].astype(np.float32).take(i)
                for c in (1, 2):
                    t = sd32[c].take(j)
                    t *= ref[:, c].astype(np.float32).take(i)
                    dot += t
                keep = dot > np.float32(self.same_side_cos)
                if not keep.all():
                    i, j = i[keep], j[keep]
                for c in range(3):
                    acc[sel, c] = np.bincount(i, weights=snw[c].take(j), minlength=len(sel))
        nn = _unit_rows(acc, node_ref)

        # --- per sub-triangle affine map N = A p + c. A (sub-)triangle whose corner normals are
        # not pairwise within 90° (a sliver across a thin wall's rim, a fold) would interpolate
        # through ~0: its corners all take their normalised sum (the face normal if that
        # vanishes), so every result has a norm ≥ 1/√3 before renormalising.
        sfn = fn[sub_face]
        corner = nn[sub_nodes]  # (Ns, 3 corners, 3)
        pd = np.stack([np.einsum("sc,sc->s", corner[:, a], corner[:, b])
                       for a, b in ((0, 1), (0, 2), (1, 2))], axis=1)
        bad = np.flatnonzero(pd.min(axis=1) <= 0.0)
        if len(bad):
            corner[bad] = _unit_rows(corner[bad].sum(axis=1), sfn[bad])[:, None, :]
        kk = k[sub_face].astype(np.float64)
        i_, j_, up = (sub_ij[:, 0].astype(np.float64), sub_ij[:, 1].astype(np.float64),
                      sub_ij[:, 2] == 1)
        # lower: N = N0 + a (N1 − N0) + b (N2 − N0); upper (N0 = (i+1, j+1), N1 = (i, j+1),
        # N2 = (i+1, j)): N = N1 + N2 − N0 + a (N0 − N1) + b (N0 − N2); a = k b1 − i, b = k b2 − j
        n0, n1, n2 = corner[:, 0], corner[:, 1], corner[:, 2]
        upc = up[:, None]
        dcon = np.where(upc, n1 + n2 - n0, n0)
        ea = np.where(upc, n0 - n1, n1 - n0)
        gb = np.where(upc, n0 - n2, n2 - n0)
        sm1, sm2, sv0 = m1[sub_face], m2[sub_face], v0[sub_face]
        amat = kk[:, None, None] * (ea[:, :, None] * sm1[:, None, :]
                                    + gb[:, :, None] * sm2[:, None, :])
        cvec = dcon - i_[:, None] * ea - j_[:, None] * gb - np.einsum("sij,sj->si", amat, sv0)
        self._a = tuple(tuple(np.ascontiguousarray(amat[:, i, j]) for j in range(3))
                        for i in range(3))
        self._c = tuple(np.ascontiguousarray(cvec[:, i]) for i in range(3))
        self._sub_off = sub_off[:-1]
        self.build_s = time.perf_counter() - t0

    # ------------------------------------------------------------------ queries

    def _sub_local(self, p, f):
        """Local sub-triangle index of contacts on gridded faces (flat arrays), int64."""
        take = (lambda a: a.take(f, mode="clip"))
        m1, m2 = self._m1, self._m2
        b1 = p[0] * take(m1[0])
        b1 += p[1] * take(m1[1])
        b1 += p[2] * take(m1[2])
        b1 += take(m1[3])
        b2 = p[0] * take(m2[0])
        b2 += p[1] * take(m2[1])
        b2 += p[2] * take(m2[2])
        b2 += take(m2[3])
        np.maximum(b1, 0.0, out=b1)
        np.maximum(b2, 0.0, out=b2)
        s = b1 + b2
        np.maximum(s, 1.0, out=s)
        kf = take(self._kf)
        np.divide(kf, s, out=s)
        b1 *= s  # k·b1, k·b2 (clipped into the triangle)
        b2 *= s
        km1 = kf - 1.0
        i = np.minimum(np.floor(b1), km1)
        j = np.minimum(np.floor(b2), km1)
        # exactly on a node of the hypotenuse: step back into a valid cell
        top = (i + j) > km1
        if top.any():
            di = top & (i > 0)
            i -= di
            j -= top & ~di
        up = (b1 - i) + (b2 - j) > 1.0
        # lower cell: jk − j(j−1)/2 + i;
        # upper cell: k(k+1)/2 + j(k−1) − j(j−1)/2 + i = lower + k(k+1)/2 − j
        loc = j * kf
        loc -= j * (j - 1.0) * 0.5
        loc += i
        loc += up * (take(self._tri_k) - j)
        with np.errstate(invalid="ignore"):  # NaN points (garbage rows of a caller): any index
            return loc.astype(np.int64)

    def at_planar(self, points, faces):
        """Smoothed unit normals at contacts given in planar layout.

        Parameters
        ----------
        points : sequence of 3 float64 arrays (any common shape S)
            Contact points (m), on their faces (a point slightly off its triangle, within
            rounding, gets the extension of the sub-triangle's interpolation).
        faces : int array of shape S
            The face each contact lies on; ``< 0`` for none.

        Returns
        -------
        tuple of 3 float64 arrays of shape S
            Unit normals; NaN where ``faces < 0``.
        """
        shape = np.shape(faces)
        f = np.asarray(faces).reshape(-1)
        p = [np.broadcast_to(np.asarray(x, dtype=np.float64), shape).reshape(-1) for x in points]
        miss = f < 0
        anymiss = bool(miss.any())
        if anymiss:
            f = np.where(miss, 0, f)
        if self._uniform:
            sub = f
        else:
            sub = self._sub_off.take(f, mode="clip")
            sel = np.flatnonzero(self._kf.take(f, mode="clip") > 1.0)
            if len(sel):
                sub[sel] += self._sub_local([x.take(sel) for x in p], f.take(sel))
        out = []
        for c in range(3):
            a = self._a[c]
            r = a[0].take(sub, mode="clip")
            r *= p[0]
            t = a[1].take(sub, mode="clip")
            t *= p[1]
            r += t
            a[2].take(sub, out=t, mode="clip")
            t *= p[2]
            r += t
            r += self._c[c].take(sub, mode="clip")
            out.append(r)
        nrm = out[0] * out[0]
        nrm += out[1] * out[1]
        nrm += out[2] * out[2]
        np.sqrt(nrm, out=nrm)
        with np.errstate(divide="ignore", invalid="ignore"):
            np.divide(1.0, nrm, out=nrm)
        for c in range(3):
            out[c] *= nrm
            if anymiss:
                out[c][miss] = np.nan
            out[c] = out[c].reshape(shape)
        return tuple(out)

    def at(self, points: np.ndarray, faces: np.ndarray) -> np.ndarray:
        """Smoothed unit normals at contacts, float64 (M, 3) (NaN rows where ``faces < 0``).

        ``points``: float64 (M, 3), m, on their faces; ``faces``: int (M,).
        """
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        f = np.asarray(faces).reshape(-1)
        if len(f) != len(pts):
            raise ValueError(f"{len(pts)} points but {len(f)} faces")
        return np.stack(self.at_planar(tuple(pts[:, i] for i in range(3)), f), axis=1)

    def face(self, faces: np.ndarray) -> np.ndarray:
        """The faces' own unit normals, float64 (M, 3) (NaN rows where ``faces < 0``)."""
        f = np.asarray(faces).reshape(-1)
        out = np.stack([c.take(f, mode="clip") for c in self._fn], axis=1)
        out[f < 0] = np.nan
        return out


def normal_field(mesh: trimesh.Trimesh, radius_m: float = DEFAULT_NORMAL_RADIUS_M,
                 **kw) -> NormalField:
    """The :class:`NormalField` of ``mesh`` at ``radius_m``, cached in the mesh's trimesh cache
    (dropped by trimesh when the mesh changes), one per radius and options."""
    key = "graspforge_normal_field_" + repr((float(radius_m), sorted(kw.items())))
    return cached_on_mesh(mesh, key, lambda m: NormalField(m, radius_m, **kw))


def contact_normals(mesh: trimesh.Trimesh, points: np.ndarray, faces: np.ndarray, *,
                    mode: str = DEFAULT_NORMAL_MODE,
                    radius_m: float = DEFAULT_NORMAL_RADIUS_M) -> np.ndarray:
    """Unit outward normals at contacts for the ``normals`` parameter, float64 (M, 3).

    ``mode="face"`` returns ``mesh.face_normals[faces]``; ``"smoothed"`` the cached
    :func:`normal_field` of the mesh at ``radius_m``. NaN rows where ``faces < 0``.
    """
    if mode not in NORMAL_MODES:
        raise ValueError(f"unknown normals mode {mode!r}; known: {list(NORMAL_MODES)}")
    f = np.asarray(faces).reshape(-1)
    if mode == "face":
        out = np.asarray(mesh.face_normals, dtype=np.float64).take(np.maximum(f, 0), axis=0)
        out[f < 0] = np.nan
        return out
    return normal_field(mesh, radius_m).at(points, f)


@dataclass(frozen=True)
class NormalParams:
    """The ``normals`` parameter group of the stages that test friction cones (``grasps``,
    ``robustness``): which contact normal they use.

    Attributes
    ----------
    mode : str
        ``"smoothed"`` (default: the best agreement with the analytic normals of spheres,
        cylinders and boxes, clean and with scan-like noise; ``python bench/bench_normals.py``)
        or ``"face"`` (the hit face's own normal).
    radius_m : float
        Radius of the smoothing neighbourhood, m (Dex-Net smooths over 1–3 mm).
    """

    mode: str = DEFAULT_NORMAL_MODE
    radius_m: float = DEFAULT_NORMAL_RADIUS_M

    def __post_init__(self):
        if self.mode not in NORMAL_MODES:
            raise ValueError(f"normals.mode must be one of {list(NORMAL_MODES)}, got {self.mode!r}")
        if not self.radius_m > 0:
            raise ValueError(f"normals.radius_m must be > 0, got {self.radius_m!r}")

    def field(self, mesh: trimesh.Trimesh) -> "NormalField | None":
        """The mesh's cached :class:`NormalField`, or None for face normals."""
        return None if self.mode == "face" else normal_field(mesh, self.radius_m)

