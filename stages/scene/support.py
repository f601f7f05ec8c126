"""The surface the objects rest on, and the default workspace on it (real and rendered frames).

Real RGB-D frames show more than a table: robot parts and turntables taller than the table, bin
walls and rims, the floor beyond the table's edge, walls behind it. The *largest* plane is often
not the one the objects rest on, and a metric workspace box in a base frame that is only an
estimate lands candidates anywhere. This module finds the support surface and the workspace from
the depth image alone, so a frame without a declared camera pose still gets both.

Support surface (:func:`find_support`, choices documented here and fixed by
:class:`SupportParams`)
----------------------------------------------------------------------------------------------
1. **Points.** The valid pixels of a regular grid (stride chosen so at most ``sample_points``
   remain), back-projected to the camera frame. Deterministic: no random subsample.
2. **Plane hypotheses.** Sequential RANSAC: the dominant plane of the points
   (:func:`graspforge.stages.scene.captures.fit_plane`, least-squares refined), its inliers removed,
   again, up to ``max_planes`` planes holding at least ``min_share`` of the points each. The
   inlier distance grows with range like the axial noise of RGB-D sensors:
   ``threshold_m + threshold_per_m2 · z_med²`` (``z_med``: median valid depth).
3. **Choice.** Every normal is turned toward the camera (``d > 0``). A plane whose inliers are
   seen at more than ``max_view_angle_deg`` from its normal (a wall seen edge-on) is dropped.
   The others are scored ``inlier share − below_weight · below share``, where *below* counts
   the points more than ``below_margin`` beyond the plane (farther from the camera than the
   plane, on its far side). A turntable, a robot plate or a bin rim is a plane *above* the
   table: the table itself lies below it, so it scores low; the table has at most the floor
   beyond its edge below it. The best score wins.

Height of a point ``p`` above the support: ``n·p + d`` (metres, camera side positive).

Workspace (:func:`support_region`)
----------------------------------
The support inliers on a coarse grid (``grid_px``), closed morphologically, the connected
components holding at least ``min_component_share`` of the largest (only those lying inside
another one's holes when there are such: a bin's floor inside the table around the bin, whose
walls separate the two), their convex hull (objects
lying on the surface, and those at its edge, occlude it: the hull gives their footprint back),
eroded by ``workspace_margin_m`` (converted to pixels at the inliers' median depth; a quarter of
it for an enclosed floor, whose walls bound it already and which objects lean against). Objects
are segmented over the region before the erosion; only candidate centres must lie inside it.
A support cell holds mostly inliers and little measured off the plane (a wall thinner than a
cell still separates), sensor holes are neither support nor structure, and a component that
touches the image border is never an enclosed floor. A catalog
workspace (mask image, pixel polygon or box, metric box) replaces it.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from graspforge.stages.scene.rgbd import Frame

__all__ = ["SupportParams", "Support", "find_support", "support_region", "attach_support",
           "heights", "base_from_plane", "frame_with_support"]


@dataclass(frozen=True)
class SupportParams:
    """Parameters of :func:`find_support` and of the automatic workspace.

    Attributes
    ----------
    max_planes : int
        Plane hypotheses of the sequential RANSAC.
    iterations : int
        RANSAC triples per hypothesis.
    threshold_m : float
        Inlier distance at 0 m range, m.
    threshold_per_m2 : float
        Growth of the inlier distance with the squared median depth, 1/m.
    min_share : float
        Smallest share of the valid points a plane must hold.
    max_view_angle_deg : float
        Planes seen at a larger angle between their normal and the line of sight are dropped.
    below_margin : float
        Points farther than this many inlier distances beyond a plane count as below it.
    below_weight : float
        Weight of the below share in the score.
    sample_points : int
        At most this many grid points are fitted.
    grid_px : int
        Cell size of the coarse grid of the workspace region, px.
    min_component_share : float
        Inlier components smaller than this share of the largest are left out of the region.
    workspace_margin_m : float
        The automatic workspace is the support region eroded by this margin, m.
    """

    max_planes: int = 4
    iterations: int = 256
    threshold_m: float = 0.008
    threshold_per_m2: float = 0.003
    min_share: float = 0.05
    max_view_angle_deg: float = 80.0
    below_margin: float = 3.0
    below_weight: float = 1.0
    sample_points: int = 20000
    grid_px: int = 8
    min_component_share: float = 0.2
    workspace_margin_m: float = 0.02

    def __post_init__(self) -> None:
        for f in ("max_planes", "iterations", "sample_points", "grid_px"):
            v = getattr(self, f)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
                raise ValueError(f"{f} must be a positive integer, got {v!r}")
        for f in ("threshold_m", "threshold_per_m2", "min_share", "max_view_angle_deg",
                  "below_margin", "below_weight", "min_component_share", "workspace_margin_m"):
            v = getattr(self, f)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
                raise ValueError(f"{f} must be a finite number >= 0, got {v!r}")
            object.__setattr__(self, f, float(v))
        if not 0 < self.max_view_angle_deg <= 90:
            raise ValueError(f"max_view_angle_deg must lie in (0, 90], got {self.max_view_angle_deg}")
        if not self.threshold_m > 0:
            raise ValueError("threshold_m must be > 0")


@dataclass
class Support:
    """A support surface found in a depth image.

    Attributes
    ----------
    plane : float64 (4,)
        ``(nx, ny, nz, d)``, camera frame, unit ``n`` toward the camera (``d > 0``).
    inliers : bool (H, W)
        Valid pixels within ``threshold`` of the plane.
    threshold : float
        The inlier distance used, m.
    inlier_share : float
        Share of the valid pixels that are inliers.
    hypotheses : list of dict
        Every plane considered: ``plane``, ``inlier_share``, ``below_share``, ``view_angle_deg``,
        ``score``, ``chosen`` (for the manifest and the tests).
    """

    plane: np.ndarray
    inliers: np.ndarray
    threshold: float
    inlier_share: float
    hypotheses: list


def _grid_points(depth: np.ndarray, K: np.ndarray, max_points: int):
    """Back-projected valid pixels of a regular grid: points (N, 3), their pixel rows/cols."""
    valid = np.isfinite(depth)
    n = int(valid.sum())
    s = max(1, int(math.ceil(math.sqrt(n / max(1, max_points)))))
    vv, uu = np.mgrid[0:depth.shape[0]:s, 0:depth.shape[1]:s]
    vv, uu = vv.reshape(-1), uu.reshape(-1)
    keep = valid[vv, uu]
    vv, uu = vv[keep], uu[keep]
    z = depth[vv, uu].astype(np.float64)
    p = np.stack([(uu - K[0, 2]) * z / K[0, 0], (vv - K[1, 2]) * z / K[1, 1], z], axis=1)
    return p, vv, uu


def _oriented(n: np.ndarray, d: float) -> tuple[np.ndarray, float]:
    return (-n, -d) if d < 0 else (n, d)


def find_support(depth: np.ndarray, K: np.ndarray, rng: np.random.Generator,
                 params: SupportParams = SupportParams()) -> Support | None:
    """The support surface of a depth image (see the module docstring for the rules).

    Parameters
    ----------
    depth : float (H, W)
        Camera z, m, NaN invalid.
    K : float64 (3, 3)
    rng : numpy.random.Generator
        RANSAC triples (drawn in hypothesis order).
    params : SupportParams

    Returns
    -------
    Support or None
        None when no plane holds ``min_share`` of the valid points (or fewer than 3 are valid).
    """
    from graspforge.stages.scene.captures import fit_plane
    from graspforge.stages.common.errors import BadInput

    depth = np.asarray(depth, dtype=np.float64)
    K = np.asarray(K, dtype=np.float64)
    pts, _, _ = _grid_points(depth, K, params.sample_points)
    if len(pts) < 3:
        return None
    zmed = float(np.median(pts[:, 2]))
    thr = params.threshold_m + params.threshold_per_m2 * zmed * zmed
    remaining = np.ones(len(pts), dtype=bool)
    hyps = []
    cos_max = math.cos(math.radians(params.max_view_angle_deg))
    for _ in range(params.max_planes):
        if remaining.sum() < max(3, params.min_share * len(pts)):
            break
        try:
            n, d, _ = fit_plane(pts[remaining], rng, iterations=params.iterations,
                                threshold_m=thr, max_points=params.sample_points)
        except BadInput:
            break
        n, d = _oriented(np.asarray(n, dtype=np.float64), float(d))
        h = pts @ n + d
        inl = np.abs(h) < thr
        share = float(inl.mean())
        if share < params.min_share:
            break
        below = float((h < -params.below_margin * thr).mean())
        c = pts[inl].mean(axis=0)
        view = float(n @ (-c) / max(np.linalg.norm(c), 1e-12))
        hyps.append({"plane": [*map(float, n), float(d)], "inlier_share": share,
                     "below_share": below,
                     "view_angle_deg": math.degrees(math.acos(min(1.0, max(-1.0, view)))),
                     "score": share - params.below_weight * below,
                     "facing": view >= cos_max, "chosen": False})
        remaining &= ~inl
    ok = [i for i, hy in enumerate(hyps) if hy["facing"]]
    if not ok:
        return None
    best = max(ok, key=lambda i: (hyps[i]["score"], -i))
    hyps[best]["chosen"] = True
    plane = np.asarray(hyps[best]["plane"], dtype=np.float64)
    hfull = heights(depth, K, plane)
    inliers = np.abs(hfull) < thr  # NaN (invalid) compares False
    valid = np.isfinite(depth)
    return Support(plane=plane, inliers=inliers, threshold=thr,
                   inlier_share=float(inliers.sum() / max(1, valid.sum())), hypotheses=hyps)


def heights(depth: np.ndarray, K: np.ndarray, plane: np.ndarray) -> np.ndarray:
    """Signed height of every pixel's surface point above a camera-frame plane, float64 (H, W),
    m (camera side positive); NaN where the depth is invalid."""
    depth = np.asarray(depth, dtype=np.float64)
    h, w = depth.shape
    n, d = np.asarray(plane[:3], dtype=np.float64), float(plane[3])
    u = (np.arange(w, dtype=np.float64) - K[0, 2]) / K[0, 0]
    v = (np.arange(h, dtype=np.float64) - K[1, 2]) / K[1, 1]
    # n·p = z (n_x x' + n_y y' + n_z) with x' = (u - cx)/fx, y' = (v - cy)/fy
    return depth * (n[0] * u[None, :] + n[1] * v[:, None] + n[2]) + d


def support_region(support: Support, depth: np.ndarray, K: np.ndarray,
                   params: SupportParams = SupportParams()) -> np.ndarray:
    """The pixels of the support surface's region, bool (H, W): the convex hull of its main
    inlier components on the coarse grid, eroded by ``workspace_margin_m`` (module docstring)."""
    return _region(support, depth, K, params)[0]


def _region(support: Support, depth: np.ndarray, K: np.ndarray, params: SupportParams
            ) -> tuple[np.ndarray, float]:
    """:func:`support_region` and the erosion it used, px."""
    from scipy import ndimage
    from scipy.spatial import ConvexHull, QhullError

    H, W = depth.shape
    g = params.grid_px
    hc, wc = -(-H // g), -(-W // g)
    def cell_sum(a):
        pad = np.zeros((hc * g, wc * g), dtype=np.float64)
        pad[:H, :W] = a
        return pad.reshape(hc, g, wc, g).sum(axis=(1, 3))

    nvalid = cell_sum(np.isfinite(depth))
    holes = nvalid < 0.5 * g * g  # mostly invalid depth: unknown
    ninl = cell_sum(support.inliers)
    # a support cell is mostly inliers and holds almost nothing measured off the plane: a wall
    # thinner than a cell, straddling two, must still cut the floor from the table around it
    cells = (ninl >= 0.5 * np.maximum(nvalid, 1.0)) & (nvalid - ninl <= 0.15 * g * g)
    cells &= ~holes  # holes join nothing: a wall broken by holes still separates
    lab, n = ndimage.label(cells)  # 4-connected: a one-cell wall separates
    if n == 0:
        return np.zeros((H, W), dtype=bool), 0.0
    sizes = np.bincount(lab.reshape(-1))[1:]
    comps = np.arange(1, n + 1)
    keep = comps[sizes >= params.min_component_share * sizes.max()]
    inner = _enclosed_floor(lab, keep, sizes, cells, holes, params)
    if inner is not None:
        keep = inner
    cv, cu = np.nonzero(np.isin(lab, keep))
    # cell corners in pixel coordinates: the hull covers whole cells
    corners = np.concatenate([np.stack([cu * g + a, cv * g + b], axis=1)
                              for a in (0, g) for b in (0, g)]).astype(np.float64) - 0.5
    try:
        hull = ConvexHull(corners)
    except QhullError:
        return np.zeros((H, W), dtype=bool), 0.0
    r = _margin_px(support, depth, K, params)
    if inner is not None:
        r *= 0.25  # a floor enclosed by walls: they bound it already (objects lean on them)
    return _eroded_polygon(corners[hull.vertices], H, W, r), r


def _margin_px(support: Support, depth: np.ndarray, K: np.ndarray, params: SupportParams) -> float:
    """``workspace_margin_m`` in pixels at the support inliers' median depth."""
    zin = depth[support.inliers]
    zref = float(np.median(zin)) if zin.size else 1.0
    return params.workspace_margin_m * float(K[0, 0]) / max(zref, 1e-6)


def _eroded_polygon(P: np.ndarray, H: int, W: int, r: float) -> np.ndarray:
    """Pixels (centres) of a convex polygon eroded by a disc of radius ``r`` px, bool (H, W).

    The erosion of a convex polygon is the intersection of its edges' half-planes moved ``r``
    inward. Edges along (or beyond) the image border are not moved: a table running off the
    image keeps its edge pixels. ``P`` (N, 2): vertices (u, v) counter-clockwise in (u, v)."""
    Q = np.roll(P, -1, axis=0)
    e = Q - P
    L = np.hypot(e[:, 0], e[:, 1])
    ok = L > 1e-12
    P, e, L, Q = P[ok], e[ok], L[ok], Q[ok]
    n = np.stack([-e[:, 1], e[:, 0]], axis=1) / L[:, None]  # inward (left of a CCW edge)
    lo, hi = -0.5 + 1e-9, np.array([W - 0.5, H - 0.5]) - 1e-9
    border = (((P[:, 0] <= lo) & (Q[:, 0] <= lo)) | ((P[:, 1] <= lo) & (Q[:, 1] <= lo))
              | ((P[:, 0] >= hi[0]) & (Q[:, 0] >= hi[0])) | ((P[:, 1] >= hi[1]) & (Q[:, 1] >= hi[1])))
    thr = np.where(border, 0.0, float(r)) + np.einsum("ij,ij->i", P, n)
    u = np.arange(W, dtype=np.float64)
    v = np.arange(H, dtype=np.float64)
    region = np.ones((H, W), dtype=bool)
    for (nx, ny), t in zip(n, thr):
        region &= (ny * v)[:, None] + (nx * u)[None, :] >= t
    return region


def _enclosed_floor(lab, keep, sizes, cells, holes, params):
    """Support components enclosed by a bigger one and by structure (measured, not support: bin
    walls): a bin's floor inside the table around the bin. Sensor holes count as part of the
    enclosing surface (they neither open a ring nor close one), so a table cut up by holes
    encloses nothing of its own; so does the image border. Returns the floor's components (every piece of at least 5 % of
    the largest), or None."""
    from scipy import ndimage

    measured = ~cells & ~holes  # walls and objects
    edge_comps = np.unique(np.concatenate([lab[0], lab[-1], lab[:, 0], lab[:, -1]]))
    best = None
    for i in keep:
        A = (lab == i) | holes
        # the image border closes a ring the view cuts off (a bin reaching the image edge)
        around = ndimage.binary_fill_holes(np.pad(A, 1, constant_values=True))[1:-1, 1:-1] & ~A
        if not around.any():
            continue
        reg, nr = ndimage.label(around, structure=np.ones((3, 3), bool))
        ok = np.zeros(nr + 1, dtype=bool)
        for r in range(1, nr + 1):
            R = reg == r
            ok[r] = measured[R].sum() >= 0.1 * R.sum()
        inside = np.unique(lab[ok[reg] & (reg > 0) & (lab > 0)])
        inside = inside[~np.isin(inside, edge_comps)]  # a floor inside a ring is in view
        if not len(inside):
            continue
        tot = sizes[inside - 1].sum()
        if tot >= params.min_component_share * sizes[i - 1] and (best is None or tot > best[0]):
            best = (tot, inside[sizes[inside - 1] >= 0.05 * sizes[inside - 1].max()])
    return None if best is None else best[1]


def base_from_plane(plane: np.ndarray) -> np.ndarray:
    """Camera → base transform with the base z axis along the plane normal (toward the camera),
    origin at the camera centre's projection on the plane, base x the camera x axis projected on
    the plane (the camera y axis if x is nearly normal to it); float64 (4, 4)."""
    n, d = np.asarray(plane[:3], dtype=np.float64), float(plane[3])
    ex = np.array([1.0, 0.0, 0.0]) - n * n[0]
    if np.linalg.norm(ex) < 1e-6:
        ex = np.array([0.0, 1.0, 0.0]) - n * n[1]
    ex /= np.linalg.norm(ex)
    ey = np.cross(n, ex)
    B = np.stack([ex, ey, n], axis=1)  # base axes in camera coordinates
    o = -d * n
    T = np.eye(4)
    T[:3, :3] = B.T
    T[:3, 3] = -B.T @ o
    return T


def attach_support(frame: Frame, params: SupportParams, rng: np.random.Generator,
                   support: Support | None = None) -> Frame:
    """Set ``frame.support_plane``, ``support_inliers`` and, unless the catalog gave one,
    ``workspace`` (the support region, ``info["workspace_source"] = "auto"``).

    Parameters
    ----------
    frame : Frame
        Modified in place and returned.
    params : SupportParams
    rng : numpy.random.Generator
        Used only when ``support`` is None.
    support : Support or None
        Already found (e.g. while estimating the camera pose), else :func:`find_support`.

    Returns
    -------
    Frame
        Without a support surface, ``support_plane`` stays None and an automatic workspace is
        empty (``workspace_source = "none"``): the frame's diagnostics say why.
    """
    if support is None:
        support = find_support(frame.depth, frame.K, rng, params)
    if support is not None:
        frame.support_plane = support.plane
        frame.support_inliers = support.inliers
    if frame.workspace is None:
        if support is None:
            frame.workspace = np.zeros(frame.depth.shape, dtype=bool)
            frame.info["workspace_source"] = "none"
        else:
            frame.workspace, r = _region(support, frame.depth, frame.K, params)
            frame.info["workspace_source"] = "auto"
            # objects are segmented within workspace_margin_m of the workspace (centres stay
            # inside): an object leaning on a bin wall keeps its outline
            frame.info["workspace_margin_px"] = round(_margin_px(support, frame.depth, frame.K, params), 3)
    return frame


def frame_with_support(frame: Frame, params: SupportParams, rng: np.random.Generator, *,
                       kind: str) -> Frame:
    """What the ``frames`` stage does after loading or rendering a frame: find its support
    surface, give a real frame without a declared pose its base frame from the support plane
    (z along the normal, z = 0 on the surface; ``info["pose_source"] == "support"``), and set the
    automatic workspace unless the catalog declared one (:func:`attach_support`).

    Parameters
    ----------
    frame : Frame
        Modified in place and returned.
    params : SupportParams
    rng : numpy.random.Generator
    kind : str
        ``"real"`` or ``"rendered"`` (a rendered frame keeps its exact pose and layout).
    """
    support = find_support(frame.depth, frame.K, rng, params)
    if kind == "rendered":
        frame.info.setdefault("pose_source", "render")
        if frame.masks is not None:
            frame.info.setdefault("masks_source", "render")
    elif frame.info.get("pose_source", "support") == "support":
        if support is not None:
            frame.cam_to_base = base_from_plane(support.plane)
        elif np.array_equal(frame.cam_to_base, np.eye(4)):  # left to us by the loader
            from graspforge.stages.scene.captures import estimate_table_frame
            from graspforge.stages.common.errors import BadInput

            try:  # no support surface: the dominant plane, for the descriptors' sake
                frame.cam_to_base = estimate_table_frame(frame.depth, frame.K, rng)
            except BadInput:
                pass
        frame.info["pose_source"] = "support"
    return attach_support(frame, params, rng, support=support)
