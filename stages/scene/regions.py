"""The ``regions`` stage: object hypotheses and their surfels with pooled region maps (METHODS G2).

METHODS G2 computes five 3-channel region maps ("STEM") on an object hypothesis and on each of
its surfels (small patches of similar position and normal, 55–125 per image) and feeds them to
a CNN. Here each map is reduced to **pooled statistics and a thumbnail** (the feature vector of
a row), so that any model can use them:

Regions
-------
- **Object hypotheses.** With ``use_masks`` and masks on the frame: each instance id ``k ≥ 1``
  (rendered: ``objects[k − 1]``; real: a segmask instance), its pixels with valid depth inside
  the workspace, by the rule of :func:`graspforge.stages.scene.candidates.prepare` (a workspace
  the catalog declared applies; the automatic one, the support region shrunk by a margin, does
  not, so an object at its edge keeps its whole outline). Without masks: the depth segments of
  the same function (surface above the support surface or table, connected in 3-D, structure
  and noise dropped; small holes filled with the nearest depth), with
  :class:`~graspforge.stages.scene.candidates.CandidateParams` defaults. Either way the
  hypothesis ids equal the ``instance`` column of ``candidates`` run with those defaults. Hypotheses with fewer than
  ``min_object_px`` pixels are dropped. ``hypothesis_source`` records ``"masks"`` or ``"depth"``.
- **Surfels.** Each hypothesis gets ``k_o`` surfels, ``k_o`` proportional to its pixel area
  (largest-remainder rounding of ``surfels_per_image · n_o / Σ n``, at least 1, at most
  ``n_o // min_surfel_px``), so an image of 1–5 normal-sized objects has about
  ``surfels_per_image`` (default 90) of them. They come from ``surfel_iterations`` rounds of
  SLIC-style k-means on the features ``(p / s, n / surfel_normal_scale)`` — ``p`` the
  camera-frame point, ``s`` the object's grid step in metres (``sqrt(n_o / k_o)`` px at its
  median depth), ``n`` the pixel normal — seeded deterministically on a regular grid of step
  ``sqrt(n_o / k_o)`` px over the object's mask (the ``k_o`` cells holding most mask pixels,
  ties by cell order; the step shrinks until there are enough). Each k-means label is then split
  into its 4-connected components: its largest is its surfel when it has at least
  ``min_surfel_px`` pixels; the other pixels join an adjacent surfel by region growing (pass
  after pass, a pixel takes the label of a labelled 4-neighbour, so every surfel stays
  4-connected; pixels no surfel reaches, on an island of a holed mask, take the nearest
  surfel's). Every hypothesis pixel belongs to exactly one surfel; an object has at most ``k_o``.

Per-pixel quantities
--------------------
- **Points** ``p``: the back-projected depth, camera frame (x right, y down, z forward), m.
- **Normals** ``n``: the smallest-eigenvalue eigenvector of the scatter of the hypothesis's own
  points in the ``(2·normal_radius_px + 1)²`` window around the pixel (a small-window plane fit,
  box-filtered moments, so a pixel never mixes in another object or the table), oriented toward
  the camera (``n·p < 0``); fewer than 3 window points, or a degenerate fit, give the viewing
  direction ``−p/|p|``.
- **Colour**: CIE L*a*b* (sRGB, D65) of the RGB image.

The five maps (channels; fixed ranges: the histogram range, never per region)
-----------------------------------------------------------------------------
=====================  =====================  =================================================
map                    channels               range
=====================  =====================  =================================================
``colour``             ``L``, ``A``, ``B``    L* [0, 100]; a*, b* [−110, 110] (the sRGB gamut is
                                              a* ∈ [−86.2, 98.2], b* ∈ [−107.9, 94.5])
``colour_derivative``  ``dL``, ``dA``, ``dB`` [0, 40] L*a*b* units per pixel (clipped)
``normals``            ``x``, ``y``, ``z``    [−1, 1] (camera frame)
``angle``              ``Phi``, ``Psi``,      Φ, Ψ [0, π]; α [−π, π] (atan2's range; 0 on a
                       ``alpha``              plane)
``distance``           ``e1``, ``e2``, ``e3`` ±0.15 m
=====================  =====================  =================================================

- **Colour derivative** (the reading chosen for "per L, A, B channel, oriented derivatives at
  σ ∈ {1, 2, 4} px and θ ∈ {0, 45, 90, 135}°, magnitude of the strongest response summed over
  scales, plus L"): channel ``dC`` (C = L*, a*, b*) is ``Σ_σ max_θ |cos θ · ∂x G_σ * C + sin θ ·
  ∂y G_σ * C|``, first derivatives of a Gaussian (not scale-normalised) steered to the four
  angles, computed on the whole image (region boundaries see the neighbouring colour). The map
  keeps three channels, one per L*, a*, b*; the "plus L" of the text is the lightness already
  carried by the ``colour`` map's ``L`` channel, not repeated here. A step edge of height h gives
  ``Σ_σ exp(−d²/2σ²)/(σ√(2π)) · h`` at distance d from it (0.698 h on the edge, 0.644 h at the
  pixels beside a pixel-aligned edge), so 40 is a step of about 60 units; larger values fall
  into the last histogram bin.
- **Angle map**, per region with centroid ``c`` (mean point) and mean normal ``n_P``
  (normalised mean of its pixel normals): ``v_i = (c − p_i)/|c − p_i|`` (0 at the centroid),
  ``Φ = angle(n_i, v_i)``, ``Ψ = angle(n_P, v_i)``, ``α = atan2((n_P × (v_i × n_i))·n_i, n_P·n_i)``
  (``= atan2((v_i·n_i)(n_P·n_i) − n_P·v_i, n_P·n_i)``). On a plane Φ = Ψ = π/2 and α = 0.
- **Distance map**: the offsets ``(p_i − c)·e_k`` along the region's scatter eigenvectors
  (``e1`` largest eigenvalue, ``e3`` smallest); signs fixed: ``e3`` toward the camera
  (``e3·c < 0``), ``e1`` with ``x ≥ 0`` (else ``y ≥ 0``), ``e2 = e3 × e1``.

Features (float32, fixed length for given params: :func:`region_feature_names`)
------------------------------------------------------------------------------
For each map (order above) and channel: ``hist0`` … ``hist7`` (8 bins over the fixed range,
values outside it counted in the end bins, normalised to sum 1), ``mean``, ``std`` (population),
then ``thumb0`` … ``thumb{T²−1}`` (``T = thumbnail_px``, row-major, 0 = none): the map
resampled onto the region's bounding box by box averaging — cell ``(r, c)`` is the mean over
the region's pixels whose column lies in ``[x0 + c·w/T, x0 + (c+1)·w/T)`` and row in
``[y0 + r·h/T, …)``, with ``x0``, ``y0`` the region's first column and row and ``w``, ``h`` its
bounding box's width and height in pixels — and cells without a region
pixel hold the channel's range midpoint (L* 50, a*/b* 0, derivatives 20, normals 0, Φ/Ψ π/2,
α 0, distances 0). Names are ``"<map>.<channel>.<stat>"``, e.g. ``colour.L.hist3``,
``angle.Phi.mean``, ``distance.e1.thumb12``; 5 × 3 × (10 + T²) = 1110 values by default.
:data:`MAP_GROUPS` names the RGB (``colour``, ``colour_derivative``) and depth (``normals``,
``angle``, ``distance``) maps; :func:`feature_indices` gives their columns.

Obstacle-depth crop (object rows; null on surfel rows)
------------------------------------------------------
The measured depth (``frame.depth``) with support-plane inliers and invalid pixels set to NaN
(without a support surface only invalid pixels), in a square window centred on the object's
pixel centroid, of side ``max(bbox width, bbox height) + 2 · crop_margin_m · f / z`` px (``f``
the mean focal length, ``z`` the object's median depth; bbox in pixel edges), cut into
``crop_px × crop_px`` cells of ``crop_cell_px = side / crop_px`` px. Each cell holds the
**minimum** depth of the pixels whose centres lie in it (min-pooling: the nearest surface is
what a jaw would hit; NaN when none is valid, off the image included); a cell smaller than a
pixel that holds no pixel centre takes the pixel under its centre. ``crop_origin_px`` is the
window's top-left corner ``(x0, y0)`` in image pixels (pixel centres at integers), so cell
``(r, c)`` covers ``x ∈ [x0 + c·cell, x0 + (c+1)·cell)``, ``y ∈ [y0 + r·cell, …)``; the crop is
row-major. A later stage reads it to find obstacles near predicted jaw contacts.

Other columns: pixel statistics (centroid, major-axis angle, extents = standard deviations
along the principal axes, floored at 0.5 px), the mean point and normal, the median depth, and
``valid_share`` — masks: the share of the instance's mask pixels (inside the workspace) with
valid depth (object rows; surfel rows 1); depth segments: the share of the region's pixels
with measured, not hole-filled, depth.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pyarrow as pa
from scipy import ndimage

from graspforge import schemas
from graspforge.stage import Loaded, Stage
from graspforge.stages.scene.candidates import CandidateParams, prepare
from graspforge.stages.scene.rgbd import Frame

__all__ = ["RegionParams", "MAPS", "MAP_GROUPS", "MAP_RANGES", "region_feature_names",
           "n_region_features", "feature_indices", "region_pixels", "RegionPixels",
           "pixel_normals", "srgb_to_lab", "colour_derivative", "angle_map", "distance_map",
           "scatter_axes", "pooled_features", "obstacle_crop", "run", "STAGE"]

#: maps and their channel names, in feature order
MAPS: dict[str, tuple[str, str, str]] = {
    "colour": ("L", "A", "B"),
    "colour_derivative": ("dL", "dA", "dB"),
    "normals": ("x", "y", "z"),
    "angle": ("Phi", "Psi", "alpha"),
    "distance": ("e1", "e2", "e3"),
}
#: fixed (low, high) range of every channel, map order (see the module docstring)
MAP_RANGES: dict[str, tuple[tuple[float, float], ...]] = {
    "colour": ((0.0, 100.0), (-110.0, 110.0), (-110.0, 110.0)),
    "colour_derivative": ((0.0, 40.0),) * 3,
    "normals": ((-1.0, 1.0),) * 3,
    "angle": ((0.0, math.pi), (0.0, math.pi), (-math.pi, math.pi)),
    "distance": ((-0.15, 0.15),) * 3,
}
#: maps a model may use from the colour image or from the depth image
MAP_GROUPS: dict[str, tuple[str, ...]] = {"rgb": ("colour", "colour_derivative"),
                                          "depth": ("normals", "angle", "distance")}
N_BINS = 8
DERIVATIVE_SIGMAS = (1.0, 2.0, 4.0)
DERIVATIVE_ANGLES_DEG = (0.0, 45.0, 90.0, 135.0)


def _int(name, v, lo):
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < lo:
        raise ValueError(f"{name} must be an integer >= {lo}, got {v!r}")
    return int(v)


def _pos(name, v, *, zero_ok=False):
    if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)):
        raise ValueError(f"{name} must be a number, got {v!r}")
    v = float(v)
    if not math.isfinite(v) or v < 0 or (v == 0 and not zero_ok):
        raise ValueError(f"{name} must be finite and {'>=' if zero_ok else '>'} 0, got {v!r}")
    return v


@dataclass(frozen=True)
class RegionParams:
    """Parameters of the ``regions`` stage (see the module docstring).

    Attributes
    ----------
    use_masks : bool
        Object hypotheses from the frame's masks when it has them; False: always from depth.
    min_object_px : int
        Hypotheses with fewer pixels are dropped.
    surfels_per_image : int
        Surfels per image, shared among the hypotheses in proportion to their pixel areas.
    min_surfel_px : int
        Smallest surfel; smaller connected pieces join a neighbour, px.
    surfel_iterations : int
        k-means rounds.
    surfel_normal_scale : float
        Normal difference (unit vectors) weighing as much as one grid step of distance.
    normal_radius_px : int
        Half side of the normal's plane-fit window, px.
    thumbnail_px : int
        Side of each map's thumbnail (0: no thumbnails).
    crop_px : int
        Side of the obstacle-depth crop, cells.
    crop_margin_m : float
        Margin of the crop around the object's bounding box on each side, m.
    """

    use_masks: bool = True
    min_object_px: int = 50
    surfels_per_image: int = 90
    min_surfel_px: int = 8
    surfel_iterations: int = 5
    surfel_normal_scale: float = 0.4
    normal_radius_px: int = 2
    thumbnail_px: int = 8
    crop_px: int = 64
    crop_margin_m: float = 0.09

    def __post_init__(self):
        if not isinstance(self.use_masks, bool):
            raise ValueError(f"use_masks must be true or false, got {self.use_masks!r}")
        for f, lo in (("min_object_px", 1), ("surfels_per_image", 1), ("min_surfel_px", 1),
                      ("surfel_iterations", 1), ("normal_radius_px", 1), ("thumbnail_px", 0),
                      ("crop_px", 1)):
            object.__setattr__(self, f, _int(f, getattr(self, f), lo))
        object.__setattr__(self, "surfel_normal_scale",
                           _pos("surfel_normal_scale", self.surfel_normal_scale))
        object.__setattr__(self, "crop_margin_m",
                           _pos("crop_margin_m", self.crop_margin_m, zero_ok=True))
        if self.thumbnail_px > 64:
            raise ValueError(f"thumbnail_px must be at most 64, got {self.thumbnail_px}")
        if self.crop_px > 512:
            raise ValueError(f"crop_px must be at most 512, got {self.crop_px}")


# -- feature layout ------------------------------------------------------------------------------
def region_feature_names(params: RegionParams | None = None) -> list[str]:
    """Names of the ``features`` values, in order (see the module docstring)."""
    t = (params or RegionParams()).thumbnail_px
    stats = [f"hist{b}" for b in range(N_BINS)] + ["mean", "std"] + [f"thumb{i}" for i in range(t * t)]
    return [f"{m}.{c}.{s}" for m, chans in MAPS.items() for c in chans for s in stats]


def n_region_features(params: RegionParams | None = None) -> int:
    t = (params or RegionParams()).thumbnail_px
    return len(MAPS) * 3 * (N_BINS + 2 + t * t)


def feature_indices(groups, params: RegionParams | None = None) -> np.ndarray:
    """Columns of ``features`` belonging to the maps of ``groups`` (names of :data:`MAP_GROUPS`,
    e.g. ``("rgb",)``, ``("depth",)``, ``("rgb", "depth")``, or map names), int64, sorted."""
    if isinstance(groups, str):
        groups = (groups,)
    maps = set()
    for g in groups:
        if g in MAP_GROUPS:
            maps.update(MAP_GROUPS[g])
        elif g in MAPS:
            maps.add(g)
        else:
            raise ValueError(f"unknown map group {g!r}: one of {sorted(MAP_GROUPS)} or {sorted(MAPS)}")
    names = region_feature_names(params)
    return np.array([i for i, n in enumerate(names) if n.split(".")[0] in maps], dtype=np.int64)


# -- per-pixel quantities ------------------------------------------------------------------------
def srgb_to_lab(rgb: np.ndarray) -> np.ndarray:
    """CIE L*a*b* (D65) of 8-bit sRGB, float32 (..., 3)."""
    c = np.asarray(rgb, dtype=np.float32) / np.float32(255.0)
    lin = np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4).astype(np.float32)
    M = np.array([[0.4124564, 0.3575761, 0.1804375], [0.2126729, 0.7151522, 0.0721750],
                  [0.0193339, 0.1191920, 0.9503041]], dtype=np.float32)
    xyz = lin @ M.T / np.array([0.95047, 1.0, 1.08883], dtype=np.float32)
    d = 6.0 / 29.0
    f = np.where(xyz > d ** 3, np.cbrt(xyz), xyz / (3 * d * d) + 4.0 / 29.0).astype(np.float32)
    return np.stack([116.0 * f[..., 1] - 16.0, 500.0 * (f[..., 0] - f[..., 1]),
                     200.0 * (f[..., 1] - f[..., 2])], axis=-1).astype(np.float32)


def colour_derivative(lab: np.ndarray) -> np.ndarray:
    """The colour-derivative map of an L*a*b* image (H, W, 3): per channel
    ``Σ_σ max_θ |cos θ ∂x G_σ + sin θ ∂y G_σ|`` (module docstring), float32 (H, W, 3)."""
    lab = np.asarray(lab, dtype=np.float32)
    out = np.zeros(lab.shape, dtype=np.float32)
    th = np.deg2rad(DERIVATIVE_ANGLES_DEG)
    cs, sn = np.cos(th).astype(np.float32), np.sin(th).astype(np.float32)
    for k in range(lab.shape[-1]):
        ch = lab[..., k]
        for s in DERIVATIVE_SIGMAS:
            sy = ndimage.gaussian_filter1d(ch, s, axis=0, order=0, mode="nearest")
            gx = ndimage.gaussian_filter1d(sy, s, axis=1, order=1, mode="nearest")
            sx = ndimage.gaussian_filter1d(ch, s, axis=1, order=0, mode="nearest")
            gy = ndimage.gaussian_filter1d(sx, s, axis=0, order=1, mode="nearest")
            best = np.abs(cs[0] * gx + sn[0] * gy)
            for c, si in zip(cs[1:], sn[1:]):
                np.maximum(best, np.abs(c * gx + si * gy), out=best)
            out[..., k] += best
    return out


def _smallest_eigvec(C: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit eigenvectors of the smallest eigenvalues of symmetric 3x3 matrices C (N, 3, 3), in
    closed form (trigonometric eigenvalues, then the largest cross product of two rows of
    ``C − λ I``), and whether the fit is a plane (the middle eigenvalue is not ~0: the points are
    not collinear, nor all equal)."""
    a00, a11, a22 = C[:, 0, 0], C[:, 1, 1], C[:, 2, 2]
    a01, a02, a12 = C[:, 0, 1], C[:, 0, 2], C[:, 1, 2]
    q = (a00 + a11 + a22) / 3.0
    p1 = a01 * a01 + a02 * a02 + a12 * a12
    p2 = (a00 - q) ** 2 + (a11 - q) ** 2 + (a22 - q) ** 2 + 2.0 * p1
    pp = np.sqrt(np.maximum(p2, 0.0) / 6.0)
    ps = np.where(pp > 0, pp, 1.0)
    b00, b11, b22 = (a00 - q) / ps, (a11 - q) / ps, (a22 - q) / ps
    b01, b02, b12 = a01 / ps, a02 / ps, a12 / ps
    det = (b00 * (b11 * b22 - b12 * b12) - b01 * (b01 * b22 - b12 * b02)
           + b02 * (b01 * b12 - b11 * b02))
    phi = np.arccos(np.clip(0.5 * det, -1.0, 1.0)) / 3.0
    l1 = q + 2.0 * pp * np.cos(phi)
    l3 = q + 2.0 * pp * np.cos(phi + 2.0 * np.pi / 3.0)
    l2 = 3.0 * q - l1 - l3
    M = C - l3[:, None, None] * np.eye(3)
    r0, r1, r2 = M[:, 0], M[:, 1], M[:, 2]
    cands = np.stack([np.cross(r0, r1), np.cross(r0, r2), np.cross(r1, r2)], axis=1)  # (N, 3, 3)
    norms = np.linalg.norm(cands, axis=-1)
    best = np.argmax(norms, axis=1)
    v = np.take_along_axis(cands, best[:, None, None], axis=1)[:, 0]
    nv = np.take_along_axis(norms, best[:, None], axis=1)[:, 0]
    flat = (pp > 0) & (l2 > 1e-9 * np.maximum(l1, 1e-300)) & (nv > 0)
    return v / np.where(nv > 0, nv, 1.0)[:, None], flat


def pixel_normals(points: np.ndarray, mask: np.ndarray, radius: int) -> np.ndarray:
    """Unit normals of the masked pixels of a point image by a window plane fit.

    Parameters
    ----------
    points : float64 (H, W, 3)
        Camera-frame points, m (anything where ``mask`` is False).
    mask : bool (H, W)
        The pixels of one surface (only they enter each other's fits).
    radius : int
        Half side of the window, px.

    Returns
    -------
    float64 (H, W, 3)
        The smallest-eigenvalue eigenvector of the window's scatter, oriented toward the camera
        (``n·p < 0``); the viewing direction ``−p/|p|`` where the fit is degenerate; 0 outside
        ``mask``.
    """
    h, w = mask.shape
    out = np.zeros((h, w, 3))
    if not mask.any():
        return out
    m = mask.astype(np.float64)
    P = np.where(mask[..., None], points, 0.0)
    c0 = P[mask].mean(axis=0)  # moments about a local origin (no cancellation)
    Q = np.where(mask[..., None], P - c0, 0.0)
    size = 2 * radius + 1

    def box(a):
        return ndimage.uniform_filter(a, size=size, mode="constant", cval=0.0)

    W = box(m)[mask] * size * size
    S1 = np.stack([box(Q[..., i])[mask] for i in range(3)], -1) * size * size
    pairs = ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))
    S2 = {ij: box(Q[..., ij[0]] * Q[..., ij[1]])[mask] * size * size for ij in pairs}
    Wc = np.maximum(W, 1.0)
    mu = S1 / Wc[:, None]
    C = np.empty((len(W), 3, 3))
    for i, j in pairs:
        C[:, i, j] = C[:, j, i] = S2[(i, j)] / Wc - mu[:, i] * mu[:, j]
    n, flat = _smallest_eigvec(C)
    p = points[mask]
    view = -p / np.maximum(np.linalg.norm(p, axis=-1, keepdims=True), 1e-12)
    bad = (W < 2.5) | ~np.all(np.isfinite(n), axis=-1) | ~flat
    n = np.where(bad[:, None], view, n)
    n = np.where((np.einsum("ij,ij->i", n, p) > 0)[:, None], -n, n)
    out[mask] = n
    return out


# -- region geometry -----------------------------------------------------------------------------
def _group_mean(g: np.ndarray, x: np.ndarray, n: int) -> np.ndarray:
    """Per-group means of x (N,) or (N, k) for groups 0..n-1."""
    c = np.maximum(np.bincount(g, minlength=n), 1).astype(np.float64)
    if x.ndim == 1:
        return np.bincount(g, weights=x, minlength=n) / c
    return np.stack([np.bincount(g, weights=x[:, i], minlength=n) / c for i in range(x.shape[1])], -1)


def scatter_axes(points: np.ndarray, g: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Centroids (n, 3) and scatter eigenvectors (n, 3, 3) (rows e1, e2, e3: largest to smallest
    eigenvalue; signs as in the module docstring) of the points of groups 0..n-1."""
    c = _group_mean(g, points, n)
    d = points - c[g]
    cnt = np.maximum(np.bincount(g, minlength=n), 1).astype(np.float64)
    C = np.empty((n, 3, 3))
    for i in range(3):
        for j in range(i, 3):
            C[:, i, j] = C[:, j, i] = np.bincount(g, weights=d[:, i] * d[:, j], minlength=n) / cnt
    _, vecs = np.linalg.eigh(C)
    e = np.transpose(vecs[:, :, ::-1], (0, 2, 1)).copy()  # rows e1 (largest) .. e3
    e3 = e[:, 2]
    e3 = np.where((np.einsum("ij,ij->i", e3, c) > 0)[:, None], -e3, e3)
    e1 = e[:, 0]
    flip = (e1[:, 0] < -1e-12) | ((np.abs(e1[:, 0]) <= 1e-12) & (e1[:, 1] < 0))
    e1 = np.where(flip[:, None], -e1, e1)
    e2 = np.cross(e3, e1)
    return c, np.stack([e1, e2, e3], axis=1)


def angle_map(points: np.ndarray, normals: np.ndarray, centroid: np.ndarray,
              mean_normal: np.ndarray) -> np.ndarray:
    """Φ, Ψ, α (rad) of points (N, 3) with normals (N, 3) about their region's centroid and mean
    normal, each (N, 3) (or (3,)): float64 (N, 3) (module docstring)."""
    v = centroid - points
    r = np.linalg.norm(v, axis=-1, keepdims=True)
    v = np.where(r > 1e-12, v / np.where(r > 1e-12, r, 1.0), 0.0)
    nP = np.broadcast_to(mean_normal, points.shape)
    nv = np.einsum("ij,ij->i", normals, v)
    Pv = np.einsum("ij,ij->i", nP, v)
    Pn = np.einsum("ij,ij->i", nP, normals)
    phi = np.arccos(np.clip(nv, -1.0, 1.0))
    psi = np.arccos(np.clip(Pv, -1.0, 1.0))
    alpha = np.arctan2(nv * Pn - Pv, Pn)
    return np.stack([phi, psi, alpha], axis=-1)


def distance_map(points: np.ndarray, centroid: np.ndarray, axes: np.ndarray) -> np.ndarray:
    """Offsets (m) of points (N, 3) from their region's centroid ((N, 3) or (3,)) along its
    scatter eigenvectors ((N, 3, 3) or (3, 3), rows e1..e3): float64 (N, 3)."""
    d = points - centroid
    if axes.ndim == 2:
        return d @ axes.T
    return np.einsum("nkj,nj->nk", axes, d)


def pooled_features(values: np.ndarray, g: np.ndarray, n: int, ranges, cell: np.ndarray | None,
                    t: int) -> np.ndarray:
    """Pooled statistics of one map: per channel ``hist0..7, mean, std, thumb0..t²−1``.

    Parameters
    ----------
    values : float (N, 3)
        The map on the pixels.
    g : int (N,)
        Region of each pixel (0..n-1).
    ranges : three (low, high)
        The channels' fixed ranges.
    cell : int (N,) or None
        Thumbnail cell of each pixel (row-major, 0..t²−1); None when ``t == 0``.

    Returns
    -------
    float64 (n, 3 · (10 + t²))
    """
    cnt = np.bincount(g, minlength=n).astype(np.float64)
    cz = np.maximum(cnt, 1.0)
    blocks = []
    for k, (lo, hi) in enumerate(ranges):
        x = values[:, k].astype(np.float64)
        b = np.clip(np.floor((x - lo) / (hi - lo) * N_BINS), 0, N_BINS - 1).astype(np.int64)
        hist = np.bincount(g * N_BINS + b, minlength=n * N_BINS).reshape(n, N_BINS) / cz[:, None]
        mean = np.bincount(g, weights=x, minlength=n) / cz
        var = np.bincount(g, weights=(x - mean[g]) ** 2, minlength=n) / cz
        parts = [hist, mean[:, None], np.sqrt(var)[:, None]]
        if t:
            idx = g * t * t + cell
            s = np.bincount(idx, weights=x, minlength=n * t * t)
            c = np.bincount(idx, minlength=n * t * t)
            th = np.where(c > 0, s / np.maximum(c, 1), 0.5 * (lo + hi)).reshape(n, t * t)
            parts.append(th)
        blocks.append(np.concatenate(parts, axis=1))
    return np.concatenate(blocks, axis=1)


# -- hypotheses and surfels ----------------------------------------------------------------------
@dataclass
class RegionPixels:
    """The regions of a frame (see :func:`region_pixels`).

    Attributes
    ----------
    objects : int32 (H, W)
        Object region of each pixel: 1..n_objects in row order (region_id + 1), 0 elsewhere.
    surfels : int32 (H, W)
        Surfel of each pixel: 1..n_surfels in row order (region_id − n_objects + 1), 0 elsewhere.
    hypothesis : int32 (n_objects,)
        Each object region's hypothesis id (mask instance or depth segment, ≥ 1).
    surfel_parent : int32 (n_surfels,)
        Each surfel's object region (0-based: its region_id).
    depth : float64 (H, W)
        Depth the points come from (depth segments: small holes filled), m.
    measured : bool (H, W)
        Pixels with measured depth.
    points : float64 (H, W, 3)
        Camera-frame points (NaN where depth is NaN).
    normals : float64 (H, W, 3)
        Pixel normals (0 outside the objects).
    source : str
        ``"masks"`` or ``"depth"``.
    mask_px : int64 (n_objects,)
        Mask pixels of each instance inside the workspace, valid depth or not (masks), else the
        region's pixels.
    """

    objects: np.ndarray
    surfels: np.ndarray
    hypothesis: np.ndarray
    surfel_parent: np.ndarray
    depth: np.ndarray
    measured: np.ndarray
    points: np.ndarray
    normals: np.ndarray
    source: str
    mask_px: np.ndarray

    @property
    def n_objects(self) -> int:
        return len(self.hypothesis)

    @property
    def n_surfels(self) -> int:
        return len(self.surfel_parent)

    def labels(self) -> tuple[np.ndarray, np.ndarray]:
        """(object labels, surfel labels) as region ids + 1 (0: none), int32 (H, W) each."""
        s = np.where(self.surfels > 0, self.surfels + self.n_objects, 0).astype(np.int32)
        return self.objects, s


def _allocate(sizes: np.ndarray, total: int, min_px: int) -> np.ndarray:
    """Surfels per object: largest-remainder shares of ``total`` by pixel area, ≥ 1, ≤ n // min_px."""
    n = len(sizes)
    if n == 0:
        return np.zeros(0, np.int64)
    cap = np.maximum(sizes // min_px, 1)
    q = total * sizes / sizes.sum()
    k = np.floor(q).astype(np.int64)
    rest = total - int(k.sum())
    order = np.lexsort((np.arange(n), -(q - k)))
    k[order[:max(rest, 0)]] += 1
    return np.clip(k, 1, cap)


def _seeds(rows: np.ndarray, cols: np.ndarray, k: int, n: int) -> np.ndarray:
    """Seed cluster of each pixel (−1 none) from a grid of about ``n / k`` px cells: the ``k``
    cells holding most pixels (ties by cell order); the step shrinks until ``k`` cells hold pixels."""
    step = math.sqrt(n / k)
    r0, c0 = rows.min(), cols.min()
    for _ in range(40):
        ci = ((rows - r0) // step).astype(np.int64)
        cj = ((cols - c0) // step).astype(np.int64)
        cell = ci * (int(cj.max()) + 1) + cj
        uniq, inv, counts = np.unique(cell, return_inverse=True, return_counts=True)
        if len(uniq) >= k:
            keep = np.lexsort((np.arange(len(uniq)), -counts))[:k]
            seed = np.full(len(uniq), -1, np.int64)
            seed[np.sort(keep)] = np.arange(k)
            return seed[inv]
        step *= 0.8
    return np.arange(n, dtype=np.int64) % k  # unreachable for k <= n


def _kmeans(F: np.ndarray, seed: np.ndarray, k: int, iters: int) -> np.ndarray:
    """k-means labels of features F (N, d) from seed clusters (−1: unseeded)."""
    s = seed >= 0
    centres = _group_mean(seed[s], F[s], k)
    F32 = F.astype(np.float32)
    lab = seed
    for _ in range(max(iters, 1)):
        c32 = centres.astype(np.float32)
        d = F32 @ (-2.0 * c32.T)  # |f - c|² − |f|²: the same argmin
        d += (c32 * c32).sum(1)[None, :]
        lab = np.argmin(d, axis=1)
        cnt = np.bincount(lab, minlength=k)
        new = _group_mean(lab, F, k)
        centres = np.where((cnt > 0)[:, None], new, centres)
    return lab


def _components(lab: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """4-connected components of equal ``lab`` within ``mask`` (crop), labels 1.. (0 outside)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    h, w = mask.shape
    idx = np.full((h, w), -1, np.int64)
    n = int(mask.sum())
    idx[mask] = np.arange(n)
    a = [idx[:, :-1][(mask[:, :-1] & mask[:, 1:]) & (lab[:, :-1] == lab[:, 1:])],
         idx[:-1][(mask[:-1] & mask[1:]) & (lab[:-1] == lab[1:])]]
    b = [idx[:, 1:][(mask[:, :-1] & mask[:, 1:]) & (lab[:, :-1] == lab[:, 1:])],
         idx[1:][(mask[:-1] & mask[1:]) & (lab[:-1] == lab[1:])]]
    a, b = np.concatenate(a), np.concatenate(b)
    g = coo_matrix((np.ones(len(a)), (a, b)), shape=(n, n))
    _, comp = connected_components(g, directed=False)
    # number components in raster order of their first pixel (deterministic)
    _, first = np.unique(comp, return_index=True)
    rank = np.empty(len(first), np.int64)
    rank[np.argsort(first)] = np.arange(len(first))
    out = np.zeros((h, w), np.int64)
    out[mask] = rank[comp] + 1
    return out


def _surfels_of(mask: np.ndarray, P: np.ndarray, N: np.ndarray, k: int, f: float,
                p: RegionParams) -> np.ndarray:
    """Surfel labels 1..m of one object's crop (0 outside ``mask``)."""
    rows, cols = np.nonzero(mask)
    n = len(rows)
    if k <= 1 or n < 2:
        return mask.astype(np.int64)
    pts, nrm = P[rows, cols], N[rows, cols]
    step_px = math.sqrt(n / k)
    s_m = step_px * float(np.median(pts[:, 2])) / f
    F = np.concatenate([pts / max(s_m, 1e-9), nrm / p.surfel_normal_scale], axis=1)
    lab = _kmeans(F, _seeds(rows, cols, k, n), k, p.surfel_iterations)
    img = np.full(mask.shape, -1, np.int64)
    img[rows, cols] = lab
    comp = _components(img, mask)
    sizes = np.bincount(comp[mask])
    # the largest component of each k-means label is its surfel (if not too small)
    clab = np.full(len(sizes), -1, np.int64)
    clab[comp[mask]] = img[mask]
    order = np.lexsort((np.arange(len(sizes)), -sizes, clab))  # by label, largest first
    first = np.ones(len(order), dtype=bool)
    first[1:] = clab[order][1:] != clab[order][:-1]
    big = np.zeros(len(sizes), dtype=bool)
    big[order[first]] = True
    big &= sizes >= p.min_surfel_px
    big[0] = False
    if not big.any():
        return mask.astype(np.int64)
    new = np.zeros(len(sizes), np.int64)
    new[big] = np.arange(1, int(big.sum()) + 1)
    return _grow(new[comp], mask)


def _grow(lab: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Unlabelled pixels of ``mask`` take the label of a labelled 4-neighbour (up, down, left,
    right first), pass after pass, so every label stays 4-connected; pixels no labelled pixel
    reaches take the label of the nearest labelled pixel."""
    out = lab.copy()
    todo = mask & (out == 0)
    while todo.any():
        pad = np.pad(out, 1)
        cand = np.zeros_like(out)
        for nb in (pad[:-2, 1:-1], pad[2:, 1:-1], pad[1:-1, :-2], pad[1:-1, 2:]):
            cand = np.where((cand == 0) & (nb > 0), nb, cand)
        take = todo & (cand > 0)
        if not take.any():
            _, (iv, iu) = ndimage.distance_transform_edt(out == 0, return_indices=True)
            out[todo] = out[iv[todo], iu[todo]]
            break
        out[take] = cand[take]
        todo &= ~take
    return out


def _bbox_slices(mask: np.ndarray, pad: int):
    rows, cols = np.flatnonzero(mask.any(axis=1)), np.flatnonzero(mask.any(axis=0))
    h, w = mask.shape
    return (slice(max(0, rows[0] - pad), min(h, rows[-1] + pad + 1)),
            slice(max(0, cols[0] - pad), min(w, cols[-1] + pad + 1)))


def region_pixels(frame: Frame, params: RegionParams | None = None) -> RegionPixels:
    """The object hypotheses and surfels of a frame, with the points and normals they use
    (module docstring). Deterministic; no randomness."""
    p = params or RegionParams()
    h, w = frame.depth.shape
    K = np.asarray(frame.K, dtype=np.float64)
    f = 0.5 * (float(K[0, 0]) + float(K[1, 1]))
    empty = np.zeros((h, w), np.int32)
    raw = np.asarray(frame.depth, dtype=np.float64)
    if h * w == 0 or not np.isfinite(raw).any():
        return RegionPixels(empty, empty.copy(), np.zeros(0, np.int32), np.zeros(0, np.int32),
                            raw, np.isfinite(raw), np.full((h, w, 3), np.nan), np.zeros((h, w, 3)),
                            "masks" if p.use_masks and frame.masks is not None else "depth",
                            np.zeros(0, np.int64))
    prep = prepare(frame, CandidateParams(use_masks=p.use_masks))
    depth = prep.depth
    labels = prep.labels
    ids, counts = np.unique(labels[labels > 0], return_counts=True)
    keep = counts >= p.min_object_px
    ids, counts = ids[keep], counts[keep]
    if prep.source == "masks":
        m = np.asarray(frame.masks)
        ws = prep.workspace
        mask_px = np.array([int(((m == i) & ws).sum()) for i in ids], dtype=np.int64)
    else:
        mask_px = counts.astype(np.int64)
    lut = np.zeros(int(labels.max()) + 1, np.int32)
    lut[ids] = np.arange(1, len(ids) + 1, dtype=np.int32)
    objects = lut[labels]
    vv, uu = np.mgrid[0:h, 0:w].astype(np.float64)
    P = np.stack([(uu - K[0, 2]) * depth / K[0, 0], (vv - K[1, 2]) * depth / K[1, 1], depth], -1)
    normals = np.zeros((h, w, 3))
    surfels = np.zeros((h, w), np.int32)
    alloc = _allocate(counts.astype(np.int64), p.surfels_per_image, p.min_surfel_px)
    parents = []
    nxt = 0
    for o in range(len(ids)):
        mo = objects == o + 1
        box = _bbox_slices(mo, p.normal_radius_px)
        sub = mo[box]
        normals[box][sub] = pixel_normals(P[box], sub, p.normal_radius_px)[sub]
        s = _surfels_of(sub, P[box], normals[box], int(alloc[o]), f, p)
        ns = int(s.max())
        surfels[box][sub] = (s[sub] + nxt).astype(np.int32)
        parents.extend([o] * ns)
        nxt += ns
    return RegionPixels(objects, surfels, ids.astype(np.int32), np.asarray(parents, np.int32),
                        depth, prep.real, P, normals, prep.source, mask_px)


# -- the obstacle crop ---------------------------------------------------------------------------
def obstacle_crop(obstacle: np.ndarray, cx: float, cy: float, side: float,
                  n: int) -> tuple[np.ndarray, float, float, float]:
    """Min-pooled ``n × n`` crop of an obstacle-depth image (NaN = nothing) over the square
    window of side ``side`` px centred on ``(cx, cy)`` (module docstring).

    Returns
    -------
    crop : float32 (n, n)
    x0, y0 : float
        Top-left corner of the window, px.
    cell : float
        Cell side, px.
    """
    h, w = obstacle.shape
    side = max(float(side), 1e-6)
    cell = side / n
    x0, y0 = cx - 0.5 * side, cy - 0.5 * side
    # nearest sample at every cell centre (used where a cell holds no pixel centre)
    cc = np.arange(n) + 0.5
    su = np.rint(x0 + cc * cell).astype(np.int64)
    sv = np.rint(y0 + cc * cell).astype(np.int64)
    ok_u, ok_v = (su >= 0) & (su < w), (sv >= 0) & (sv < h)
    near = np.full((n, n), np.nan)
    near[np.ix_(ok_v, ok_u)] = obstacle[np.ix_(sv[ok_v], su[ok_u])]
    # min-pooling over the pixel centres inside the window
    c0, c1 = max(0, int(math.ceil(x0))), min(w, int(math.ceil(x0 + side)))
    r0, r1 = max(0, int(math.ceil(y0))), min(h, int(math.ceil(y0 + side)))
    out = np.full(n * n, np.inf)
    has = np.zeros(n * n, dtype=bool)
    if c1 > c0 and r1 > r0:
        ci = np.minimum(((np.arange(c0, c1) - x0) / cell).astype(np.int64), n - 1)
        ri = np.minimum(((np.arange(r0, r1) - y0) / cell).astype(np.int64), n - 1)
        idx = (ri[:, None] * n + ci[None, :]).reshape(-1)
        vals = obstacle[r0:r1, c0:c1].reshape(-1)
        vals = np.where(np.isfinite(vals), vals, np.inf)
        has[idx] = True
        np.minimum.at(out, idx, vals)
    # cells off the image, or whose pixels are all NaN, are NaN
    out = np.where(np.isfinite(out), out, np.nan)
    crop = np.where(has, out, near.reshape(-1))
    return crop.reshape(n, n).astype(np.float32), float(x0), float(y0), float(cell)


# -- the stage -----------------------------------------------------------------------------------
def _level_rows(rp: RegionPixels, lab: np.ndarray, nreg: int, maps_px: dict, t: int):
    """Statistics of the regions of one partition (labels 1..nreg of ``lab``)."""
    sel = lab > 0
    rows, cols = np.nonzero(sel)
    g = lab[rows, cols].astype(np.int64) - 1
    pts = rp.points[rows, cols]
    nrm = rp.normals[rows, cols]
    cnt = np.bincount(g, minlength=nreg).astype(np.float64)
    # image statistics
    x, y = cols.astype(np.float64), rows.astype(np.float64)
    mx, my = _group_mean(g, x, nreg), _group_mean(g, y, nreg)
    dx, dy = x - mx[g], y - my[g]
    sxx = _group_mean(g, dx * dx, nreg)
    syy = _group_mean(g, dy * dy, nreg)
    sxy = _group_mean(g, dx * dy, nreg)
    ang = np.mod(0.5 * np.arctan2(2 * sxy, sxx - syy), np.pi)
    ang = np.where(ang >= np.pi, 0.0, ang)  # [0, π)
    rr = np.sqrt(0.25 * (sxx - syy) ** 2 + sxy ** 2)
    major = np.sqrt(np.maximum(0.5 * (sxx + syy) + rr, 0.0))
    minor = np.sqrt(np.maximum(0.5 * (sxx + syy) - rr, 0.0))
    # every region has pixels (labels 1..nreg are all used): group starts of the sorted pixels
    order = np.argsort(g, kind="stable")
    starts = np.searchsorted(g[order], np.arange(nreg))
    x0, x1 = np.minimum.reduceat(x[order], starts), np.maximum.reduceat(x[order], starts)
    y0, y1 = np.minimum.reduceat(y[order], starts), np.maximum.reduceat(y[order], starts)
    # geometry
    centroid, axes = scatter_axes(pts, g, nreg)
    mn = _group_mean(g, nrm, nreg)
    nn = np.linalg.norm(mn, axis=-1, keepdims=True)
    view = -centroid / np.maximum(np.linalg.norm(centroid, axis=-1, keepdims=True), 1e-12)
    mean_normal = np.where(nn > 1e-9, mn / np.maximum(nn, 1e-12), view)
    zo = np.lexsort((pts[:, 2], g))  # by region, then depth
    zs = pts[zo, 2]
    lo = starts + (cnt.astype(np.int64) - 1) // 2
    hi = starts + cnt.astype(np.int64) // 2
    med = 0.5 * (zs[lo] + zs[hi])  # the median (mean of the middle two for even counts)
    measured = _group_mean(g, rp.measured[rows, cols].astype(np.float64), nreg)
    # maps
    values = {
        "colour": maps_px["colour"][rows, cols],
        "colour_derivative": maps_px["colour_derivative"][rows, cols],
        "normals": nrm,
        "angle": angle_map(pts, nrm, centroid[g], mean_normal[g]),
        "distance": distance_map(pts, centroid[g], axes[g]),
    }
    cell = None
    if t:
        bw, bh = x1 - x0 + 1.0, y1 - y0 + 1.0
        ci = np.minimum(((x - x0[g]) * t / bw[g]).astype(np.int64), t - 1)
        ri = np.minimum(((y - y0[g]) * t / bh[g]).astype(np.int64), t - 1)
        cell = ri * t + ci
    feats = np.concatenate([pooled_features(values[m], g, nreg, MAP_RANGES[m], cell, t)
                            for m in MAPS], axis=1).astype(np.float32)
    return {"n_px": cnt.astype(np.int32), "centroid_px": np.stack([mx, my], -1),
            "axis_angle": ang, "extent_px": np.maximum(np.stack([major, minor], -1), 0.5),
            "centroid_m": centroid, "normal": mean_normal, "depth_m": np.asarray(med, np.float64),
            "measured": measured, "features": feats, "bbox": np.stack([x0, y0, x1, y1], -1)}


def _fixed(values: np.ndarray, size: int, typ, valid: np.ndarray | None = None) -> pa.Array:
    flat = pa.array(np.ascontiguousarray(values).reshape(-1), type=typ)
    if valid is None:
        return pa.FixedSizeListArray.from_arrays(flat, size)
    mask = pa.array(~np.asarray(valid, dtype=bool))
    return pa.FixedSizeListArray.from_arrays(flat, size, mask=mask)


def run(frame: Frame, *, params: RegionParams) -> pa.Table:
    """One row per region of the frame: its object hypotheses (region_id 0..n_o − 1) then their
    surfels, with pooled region-map features and, on object rows, the obstacle-depth crop
    (schema ``regions``; see the module docstring)."""
    p = params
    schema = schemas.REGIONS.table_schema(p)
    rp = region_pixels(frame, p)
    no, ns = rp.n_objects, rp.n_surfels
    n = no + ns
    if n == 0:
        return schema.empty_table()
    t = p.thumbnail_px
    # colour maps on the box of all objects (the derivative's support around it)
    pad = int(math.ceil(4 * max(DERIVATIVE_SIGMAS))) + 1
    box = _bbox_slices(rp.objects > 0, pad)
    lab = srgb_to_lab(np.asarray(frame.color)[box])
    h, w = frame.depth.shape
    colour = np.zeros((h, w, 3), np.float32)
    deriv = np.zeros((h, w, 3), np.float32)
    colour[box] = lab
    deriv[box] = colour_derivative(lab)
    maps_px = {"colour": colour, "colour_derivative": deriv}
    obj = _level_rows(rp, rp.objects, no, maps_px, t)
    sur = _level_rows(rp, rp.surfels, ns, maps_px, t)

    def cat(k):
        return np.concatenate([obj[k], sur[k]], axis=0)

    # obstacle crops of the objects
    K = np.asarray(frame.K, dtype=np.float64)
    f = 0.5 * (float(K[0, 0]) + float(K[1, 1]))
    obstacle = np.asarray(frame.depth, dtype=np.float64).copy()
    if frame.support_inliers is not None:
        obstacle[np.asarray(frame.support_inliers, dtype=bool)] = np.nan
    cp = p.crop_px
    crops = np.full((n, cp * cp), np.nan, np.float32)
    origin = np.full((n, 2), np.nan)
    cellpx = np.full(n, np.nan)
    for i in range(no):
        x0, y0, x1, y1 = obj["bbox"][i]
        side = max(x1 - x0 + 1.0, y1 - y0 + 1.0) + 2.0 * p.crop_margin_m * f / obj["depth_m"][i]
        c, ox, oy, cs = obstacle_crop(obstacle, obj["centroid_px"][i, 0], obj["centroid_px"][i, 1],
                                      side, cp)
        crops[i], origin[i], cellpx[i] = c.reshape(-1), (ox, oy), cs
    is_obj = np.arange(n) < no
    parent = np.concatenate([np.full(no, -1, np.int32), rp.surfel_parent.astype(np.int32)])
    owner = np.concatenate([np.arange(no), rp.surfel_parent]).astype(np.int64)
    hyp = rp.hypothesis[owner].astype(np.int32)
    oids = [None] * n
    if rp.source == "masks" and frame.objects:
        names = [o.object_id for o in frame.objects]
        oids = [names[k - 1] if 1 <= k <= len(names) else None for k in hyp.tolist()]
    valid = cat("measured")
    if rp.source == "masks":
        valid[:no] = obj["n_px"] / np.maximum(rp.mask_px, 1)
    nf = n_region_features(p)
    cols = {
        "frame_id": pa.array([frame.frame_id] * n, pa.string()),
        "region_id": pa.array(np.arange(n, dtype=np.int32), pa.int32()),
        "level": pa.array(["object"] * no + ["surfel"] * ns, pa.string()),
        "hypothesis": pa.array(hyp, pa.int32()),
        "object_id": pa.array(oids, pa.string()),
        "parent_region": pa.array(parent, pa.int32()),
        "n_px": pa.array(cat("n_px"), pa.int32()),
        "centroid_px": _fixed(cat("centroid_px"), 2, pa.float64()),
        "axis_angle": pa.array(cat("axis_angle"), pa.float64()),
        "extent_px": _fixed(cat("extent_px"), 2, pa.float64()),
        "centroid_m": _fixed(cat("centroid_m"), 3, pa.float64()),
        "normal": _fixed(cat("normal"), 3, pa.float64()),
        "depth_m": pa.array(cat("depth_m"), pa.float64()),
        "valid_share": pa.array(valid, pa.float64()),
        "features": _fixed(cat("features"), nf, pa.float32()),
        "crop": _fixed(crops, cp * cp, pa.float32(), valid=is_obj),
        "crop_origin_px": _fixed(origin, 2, pa.float64(), valid=is_obj),
        "crop_cell_px": pa.array(cellpx, pa.float64(), mask=~is_obj),
        "hypothesis_source": pa.array([rp.source] * n, pa.string()),
    }
    return pa.Table.from_arrays([cols[fl.name] for fl in schema], schema=schema)


STAGE = Stage("regions", run, per="frame", inputs={"frame": Loaded("frames")},
              outputs=("regions",), params=RegionParams, version=1,
              description="object hypotheses and their surfels with pooled region maps (METHODS G2)")
