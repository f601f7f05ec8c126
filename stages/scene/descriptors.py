"""Scene descriptors of grasp candidates (METHODS B3): 126 values in five groups.

The registry (:data:`graspforge.schemas.descriptors.REGISTRY`) names every value, its group,
physical origin, cost class and unit; :func:`compute_descriptors` returns them in registry
order. Everything is vectorised over candidates: window statistics come from integral images
(one stacked cumulative sum per frame), line and footprint samples are gathered with fancy
indexing; the only Python loops run over radii and (group r) over the objects of the frame.

Data each group reads (so that perturbation replicas act physically, METHODS B4):

- **a** colour only;
- **d, g, q** camera-frame depth only (plus the static masks for q's object extent);
- **r** depth AND ``cam_to_base`` (base-frame quantities are recomputed from the frame's
  transform, never read from the candidates' ``*_base`` columns).

The candidate geometry (pixel, camera-frame centre, axis, approach, opening) is fixed: the same
candidates evaluated on a perturbed frame sample the same pixels.

Conventions and choices:

- **Windows.** A window of radius ``r`` px is the ``(2r+1)²`` square around the pixel, clipped
  to the image. Radii: :data:`~graspforge.schemas.descriptors.RADII_PX` (4, 8, 16, 32 px) and,
  for contact normals, :data:`~graspforge.schemas.descriptors.CONTACT_RADII_PX` (4, 8, 16).
- **Samples.** Points are sampled at the nearest pixel (clipped to the image). The closing line
  runs over ``centre ± opening/2 · axis`` (``line_samples`` points, camera frame, projected with
  K); the jaw lines are the finger-width segments (``jawline_samples`` points along
  ``y = approach × axis``) at the jaw ends.
- **Holes.** Window statistics use valid pixels only. A depth sample at an invalid pixel takes
  the hole-filled value: the mean valid depth of the smallest window of radius 2, 4, 8, 16, 32,
  64 px holding a valid pixel, else the frame's mean valid depth. Window statistics of a window
  without valid pixels fall back to: std 0, prominence 0, plane fit ``normal = (0, 0, −1)``
  (facing the camera), residual 0, curvature 0, offset 0 (fewer than ``min_plane_points``
  valid points also gives this fallback). No output is NaN; as a last guard any non-finite
  value is written as 0.
- **Appearance.** Colour as fractions of full scale; luma ``I = 0.299 R + 0.587 G + 0.114 B``;
  gradient by central differences (``numpy.gradient``), intensity per pixel.
- **Plane fit.** PCA of the back-projected valid points of the window (covariance from integral
  images of the coordinates and their products, centred on the frame's mean point for
  precision); the normal is the least-eigenvalue eigenvector, oriented toward the camera.
- **Contacts (q).** Moving inward from each jaw end along the closing line, the contact is the
  first sample whose surface point lies above the grasp-centre level along the approach,
  ``(c − q)·a > 0``. Without a contact on a side: the contact is the line's middle sample,
  its angle is π/2 and the opposition π.
- **Extent (q).** Samples along ``centre ± extent_half_m · axis``; the run of samples containing
  the middle one where the mask equals the candidate's object (frames with masks) or where the
  surface lies less than ``seg_tolerance_m`` below the centre's surface along the approach
  (frames without masks); saturates at ``2 · extent_half_m``.
- **Clearance (r).** The fingers at the candidate's opening (inner faces at ``±opening/2``),
  fingertips ``gripper.center_depth_m`` beyond the centre along the approach; a
  ``3 × 5`` grid over each finger's footprint (thickness × width) at the tip and over the
  palm's footprint at the palm's bottom face; each grid point is projected into the image and
  its clearance is its base-frame height above the surface point seen at that pixel.
- **Bin walls (r).** Inner bin rectangle from ``frame.layout``; without layout the workspace
  box's x/y faces and wall tops at the table height.
- **Neighbours (r).** Objects = mask labels (frames with masks), else connected components of
  the depth segmentation (valid, more than ``min_height_m`` above the table, no depth step
  above ``edge_threshold_m`` to a 4-neighbour; components under ``min_segment_px`` dropped),
  both on a grid of stride ``segment_stride_px``. The candidate's own object is its
  ``object_index`` (masks) or the largest label in the 3 × 3 grid cells around its pixel.
  Distances are horizontal (base x/y) to the nearest point of any other object, capped at
  ``neighbor_far_m`` (also the value when there is no other object).

Timing: ``DescriptorResult.seconds[g]`` is the wall time (``time.perf_counter``) group g would
cost on its own: its own work plus the shared preparations it needs (the candidate geometry and
regions of interest for every group; the colour integral images for a; the depth integral images
for d, g, q, r). Shared work is thus counted in every group that needs it;
:meth:`DescriptorResult.subset_seconds` gives the exact cost of a set of groups, each
preparation counted once (so it never exceeds the cost of all groups).
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np
import pyarrow as pa
from scipy import ndimage
from scipy.spatial import cKDTree

from graspforge import schemas
from graspforge.schemas.descriptors import CONTACT_RADII_PX, GROUPS, RADII_PX, REGISTRY

from graspforge.stages.common.tables import column_vec3, table
from graspforge.stages.scene.candidates import _pair, backproject, project, table_z, workspace_bounds
from graspforge.stages.scene.rgbd import Frame
from graspforge.stages.common.gripper import FRANKA_PANDA, GripperSpec

__all__ = ["DescriptorParams", "DescriptorResult", "compute_descriptors", "descriptor_table",
           "GROUP_PREPS"]

#: Shared preparations each group needs (see the module docstring on timing).
GROUP_PREPS: dict[str, tuple[str, ...]] = {
    "a": ("geometry", "color"), "d": ("geometry", "depth"), "g": ("geometry", "depth"),
    "q": ("geometry", "depth"), "r": ("geometry", "depth")}

_FILL_RADII = (2, 4, 8, 16, 32, 64)


@dataclass(frozen=True)
class DescriptorParams:
    """Parameters of :func:`compute_descriptors` (the radii are fixed by the registry).

    Attributes
    ----------
    line_samples : int
        Samples along the closing line (odd, so one sits at the centre).
    jawline_samples : int
        Samples along each jaw line.
    extent_half_m : float
        Half-length of the extent line, m.
    extent_samples : int
        Samples along the extent line (odd).
    edge_threshold_m : float
        Depth step between 4-neighbours that makes a depth edge, m.
    line_jump_threshold_m : float
        Step along the closing line counted by ``d_line_jump_count``, m.
    min_plane_points : int
        Fewest valid points for a plane fit.
    seg_tolerance_m : float
        Depth-segmentation tolerance of the extent (frames without masks), m.
    min_height_m : float
        Foreground height above the table for the neighbour segmentation, m.
    segment_stride_px : int
        Grid stride of the neighbour segmentation, px.
    min_segment_px : int
        Smallest depth-segmentation component kept (in grid cells).
    neighbor_far_m : float
        Cap (and no-neighbour value) of the neighbour distances, m.
    workspace_x, workspace_y, workspace_z : (float, float)
        Workspace box (as :class:`~graspforge.stages.scene.candidates.CandidateParams`; z relative to
        the table), m.
    """

    line_samples: int = 41
    jawline_samples: int = 7
    extent_half_m: float = 0.06
    extent_samples: int = 49
    edge_threshold_m: float = 0.01
    line_jump_threshold_m: float = 0.005
    min_plane_points: int = 6
    seg_tolerance_m: float = 0.015
    min_height_m: float = 0.005
    segment_stride_px: int = 2
    min_segment_px: int = 20
    neighbor_far_m: float = 0.3
    workspace_x: tuple[float, float] = (0.2, 0.8)
    workspace_y: tuple[float, float] = (-0.4, 0.4)
    workspace_z: tuple[float, float] = (-0.02, 0.4)

    def __post_init__(self) -> None:
        for f in ("line_samples", "extent_samples"):
            v = getattr(self, f)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 3 or v % 2 == 0:
                raise ValueError(f"{f} must be an odd integer >= 3, got {v!r}")
        for f in ("jawline_samples", "min_plane_points", "segment_stride_px", "min_segment_px"):
            v = getattr(self, f)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
                raise ValueError(f"{f} must be a positive integer, got {v!r}")
        for f in ("extent_half_m", "edge_threshold_m", "line_jump_threshold_m", "seg_tolerance_m",
                  "neighbor_far_m"):
            v = getattr(self, f)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"{f} must be positive, got {v!r}")
            object.__setattr__(self, f, float(v))
        if not (math.isfinite(self.min_height_m) and self.min_height_m >= 0):
            raise ValueError(f"min_height_m must be >= 0, got {self.min_height_m!r}")
        for f in ("workspace_x", "workspace_y", "workspace_z"):
            object.__setattr__(self, f, _pair(f, getattr(self, f)))


@dataclass(frozen=True)
class DescriptorResult:
    """Descriptors of C candidates.

    Attributes
    ----------
    values : float32 (C, D)
        In registry order (``D = len(REGISTRY)``), all finite.
    seconds : dict
        group -> stand-alone wall time, s (own work + the shared preparations it needs).
    own_seconds : dict
        group -> the group's own work, s.
    prep_seconds : dict
        shared preparation -> wall time, s (see :data:`GROUP_PREPS`).
    """

    values: np.ndarray
    seconds: dict[str, float]
    own_seconds: dict[str, float] = field(default_factory=dict)
    prep_seconds: dict[str, float] = field(default_factory=dict)

    def subset_seconds(self, groups) -> float:
        """Wall time of computing only ``groups``: their own work plus each shared preparation
        any of them needs, counted once."""
        groups = set(groups)
        preps = {p for g in groups for p in GROUP_PREPS[g]}
        return (sum(self.own_seconds[g] for g in groups)
                + sum(self.prep_seconds[p] for p in preps))


# -- candidate geometry ------------------------------------------------------------------------
@dataclass
class _Geo:
    u: np.ndarray  # (C,) float
    v: np.ndarray
    iu: np.ndarray  # (C,) int, nearest pixel
    iv: np.ndarray
    opening: np.ndarray
    c: np.ndarray  # (C, 3) camera frame
    x: np.ndarray
    a: np.ndarray
    y: np.ndarray
    obj: np.ndarray  # (C,) int
    line_u: np.ndarray  # (C, S) closing line pixels (int)
    line_v: np.ndarray
    jaw_u: np.ndarray  # (C, 2) jaw end pixels (int)
    jaw_v: np.ndarray
    finger_width: float  # m


def _pix(K, p, h, w):
    """Nearest in-image pixel (int) of camera-frame points (..., 3)."""
    pu, pv = project(K, p)
    iu = np.clip(np.rint(np.nan_to_num(pu, nan=0.0)), 0, w - 1).astype(np.int64)
    iv = np.clip(np.rint(np.nan_to_num(pv, nan=0.0)), 0, h - 1).astype(np.int64)
    return iu, iv


def _geometry(frame: Frame, cands: pa.Table, params: DescriptorParams,
              grip: GripperSpec) -> _Geo:
    h, w = frame.shape
    K = np.asarray(frame.K, dtype=np.float64)
    u = np.asarray(cands.column("u").to_numpy(), dtype=np.float64)
    v = np.asarray(cands.column("v").to_numpy(), dtype=np.float64)
    iu = np.clip(np.rint(u), 0, w - 1).astype(np.int64)
    iv = np.clip(np.rint(v), 0, h - 1).astype(np.int64)
    op = np.asarray(cands.column("opening").to_numpy(), dtype=np.float64)
    c = column_vec3(cands, "center")
    x = column_vec3(cands, "axis")
    a = column_vec3(cands, "approach")
    y = np.cross(a, x)
    obj = np.asarray(cands.column("object_index").to_numpy(), dtype=np.int64)
    s = np.linspace(-0.5, 0.5, params.line_samples)[None, :] * op[:, None]  # (C, S)
    line = c[:, None, :] + s[..., None] * x[:, None, :]
    lu, lv = _pix(K, line, h, w)
    jaw = c[:, None, :] + np.array([-0.5, 0.5])[None, :, None] * op[:, None, None] * x[:, None, :]
    ju, jv = _pix(K, jaw, h, w)
    return _Geo(u, v, iu, iv, op, c, x, a, y, obj, lu, lv, ju, jv, grip.finger_width_m)


def _roi(frame: Frame, g: _Geo, p: DescriptorParams, grip: GripperSpec):
    """``(v0, v1, u0, u1)``: a region of the image holding every window any descriptor of these
    candidates reads (the integral images are built on it only).

    Every sampled point lies in a box around its candidate (``±L`` along the axis, ``±W``
    along ``y``, palm to fingertips along the approach); the projection of a box is the convex
    hull of its projected corners, so their pixel bounding box, grown by the largest window
    radius, holds every window. Results do not depend on the region (up to the rounding of
    the sums)."""
    h, w = frame.shape
    pad = max(2 * max(RADII_PX), max(_FILL_RADII), max(CONTACT_RADII_PX)) + 2
    L = np.maximum.reduce([0.5 * g.opening + grip.finger_thickness_m,
                           np.full_like(g.opening, 0.5 * grip.palm_size_m[0]),
                           np.full_like(g.opening, p.extent_half_m)])
    W = max(0.5 * grip.finger_width_m, 0.5 * grip.palm_size_m[1])
    A0, A1 = -(grip.finger_length_m - grip.center_depth_m), grip.center_depth_m
    sx = np.array([-1, -1, -1, -1, 1, 1, 1, 1], dtype=np.float64)
    sy = np.array([-1, -1, 1, 1, -1, -1, 1, 1], dtype=np.float64)
    sa = np.array([A0, A1, A0, A1, A0, A1, A0, A1])
    corners = (g.c[:, None, :] + (sx[None, :] * L[:, None])[..., None] * g.x[:, None, :]
               + (sy * W)[None, :, None] * g.y[:, None, :] + sa[None, :, None] * g.a[:, None, :])
    pu, pv = project(np.asarray(frame.K, dtype=np.float64), corners)
    if not (np.all(np.isfinite(pu)) and np.all(np.isfinite(pv))):
        return 0, h, 0, w
    pu = np.concatenate([pu.ravel(), g.u])
    pv = np.concatenate([pv.ravel(), g.v])
    u0 = int(np.clip(np.floor(pu.min()) - pad, 0, w))
    u1 = int(np.clip(np.ceil(pu.max()) + pad + 1, 0, w))
    v0 = int(np.clip(np.floor(pv.min()) - pad, 0, h))
    v1 = int(np.clip(np.ceil(pv.max()) + pad + 1, 0, h))
    if u1 <= u0 or v1 <= v0:
        return 0, h, 0, w
    return v0, v1, u0, u1


# -- integral images ---------------------------------------------------------------------------
def _integrals(stack: np.ndarray) -> np.ndarray:
    """Zero-padded integral images (N, H+1, W+1), float64, of images (N, H, W)."""
    n, h, w = stack.shape
    S = np.zeros((n, h + 1, w + 1), dtype=np.float64)
    np.cumsum(stack, axis=1, out=S[:, 1:, 1:])
    np.cumsum(S[:, 1:, 1:], axis=2, out=S[:, 1:, 1:])
    return S


def _box(S: np.ndarray, iu, iv, r: int, roi):
    """Window sums (N, *shape) of the integral images ``S`` (N, h+1, w+1) of the region
    ``roi = (v0, u0, H, W)`` (its offset in, and the size of, the full image) around full-image
    pixels ``(iu, iv)`` (int arrays of one shape) with radius ``r``; also the pixel counts.
    Windows are clipped to the full image; the region must contain every clipped window."""
    ov, ou, h, w = roi
    v0, v1 = np.clip(iv - r, 0, h), np.clip(iv + r + 1, 0, h)
    u0, u1 = np.clip(iu - r, 0, w), np.clip(iu + r + 1, 0, w)
    cnt = ((v1 - v0) * (u1 - u0)).astype(np.float64)
    v0, v1, u0, u1 = v0 - ov, v1 - ov, u0 - ou, u1 - ou
    sums = S[:, v1, u1] - S[:, v0, u1] - S[:, v1, u0] + S[:, v0, u0]
    return sums, cnt


_LUMA = np.array([0.299, 0.587, 0.114])


class _Color:
    """Colour integral images: R, G, B, luma², gradient, saturation (the luma's window mean is
    the same linear combination of the R, G, B means)."""

    def __init__(self, color: np.ndarray, roi):
        full = np.asarray(color)
        H, W = full.shape[:2]
        v0, v1, u0, u1 = roi
        self.roi = (v0, u0, H, W)
        # the gradient is taken on the region grown by one pixel, so it equals the full image's
        e0, e1, f0, f1 = max(v0 - 1, 0), min(v1 + 1, H), max(u0 - 1, 0), min(u1 + 1, W)
        ext = np.tensordot(full[e0:e1, f0:f1].astype(np.float64) / 255.0, _LUMA, axes=1)
        gy, gx = np.gradient(ext) if min(ext.shape) > 1 else (np.zeros_like(ext),) * 2
        cut = (slice(v0 - e0, v0 - e0 + v1 - v0), slice(u0 - f0, u0 - f0 + u1 - u0))
        c = full[v0:v1, u0:u1]
        stack = np.empty((6,) + c.shape[:2], dtype=np.float64)
        np.multiply(np.moveaxis(c, 2, 0), 1.0 / 255.0, out=stack[:3])
        luma = np.tensordot(_LUMA, stack[:3], axes=1)
        np.square(luma, out=stack[3])
        np.hypot(gx[cut], gy[cut], out=stack[4])
        self.color = full
        mx = c.max(axis=2).astype(np.float64)
        mn = c.min(axis=2).astype(np.float64)
        with np.errstate(divide="ignore", invalid="ignore"):
            stack[5] = np.where(mx > 0, (mx - mn) / np.where(mx > 0, mx, 1.0), 0.0)
        self.S = _integrals(stack)

    def means(self, iu, iv, r, rows=slice(None)):
        """Window means of (R, G, B, luma, luma², gradient, saturation)[rows]."""
        sums, cnt = _box(self.S, iu, iv, r, self.roi)
        m = sums / cnt
        luma = np.tensordot(_LUMA, m[:3], axes=1)
        return np.concatenate([m[:3], luma[None], m[3:]])[rows]


class _Depth:
    """Depth integral images and hole-filled sampling.

    Integral images of: valid count, then (valid-masked) X, Y, Z, XX, XY, XZ, YY, YZ, ZZ of the
    back-projected points, centred on the frame's mean valid point ``p0``.
    """

    def __init__(self, frame: Frame, params: DescriptorParams, roi):
        d = np.asarray(frame.depth, dtype=np.float64)
        self.K = np.asarray(frame.K, dtype=np.float64)
        self.depth = d
        self.valid = np.isfinite(d)
        h, w = d.shape
        self.h, self.w = h, w
        v0, v1, u0, u1 = roi
        self.roi = (v0, u0, h, w)
        n_all = int(self.valid.sum())
        self.mean_depth = float(d[self.valid].mean()) if n_all else 1.0
        vv, uu = np.mgrid[v0:v1, u0:u1]
        valid = self.valid[v0:v1, u0:u1]
        P = backproject(self.K, uu, vv, np.where(valid, d[v0:v1, u0:u1], 0.0))
        m = valid.astype(np.float64)
        n = float(m.sum())
        self.p0 = np.einsum("hwk,hw->k", P, m) / n if n else np.array([0.0, 0.0, self.mean_depth])
        X = P
        X -= self.p0
        X *= m[..., None]
        X0, X1, X2 = X[..., 0], X[..., 1], X[..., 2]
        self.S = _integrals(np.stack([m, X0, X1, X2, X0 * X0, X0 * X1, X0 * X2, X1 * X1,
                                      X1 * X2, X2 * X2]))
        # depth edges: a step above the threshold to the right or lower valid neighbour
        thr = params.edge_threshold_m
        e = np.zeros((h, w), dtype=bool)
        with np.errstate(invalid="ignore"):
            sx = np.abs(d[:, 1:] - d[:, :-1]) > thr
            sy = np.abs(d[1:, :] - d[:-1, :]) > thr
        e[:, :-1] |= sx
        e[:, 1:] |= sx
        e[:-1, :] |= sy
        e[1:, :] |= sy
        self.edges = e
        self.edge_S = _integrals(e[None, v0:v1, u0:u1].astype(np.float64))

    def sample(self, iu, iv) -> np.ndarray:
        """Hole-filled depth at integer pixels (any shape), m (see the module docstring)."""
        z = self.depth[iv, iu]
        bad = ~np.isfinite(z)
        if np.any(bad):
            bu, bv = iu[bad], iv[bad]
            fill = np.full(bu.shape, np.nan)
            for r in _FILL_RADII:
                todo = np.isnan(fill)
                if not np.any(todo):
                    break
                sums, _ = _box(self.S[[0, 3]], bu[todo], bv[todo], r, self.roi)
                cnt, sz = sums
                ok = cnt > 0.5
                vals = np.where(ok, sz / np.where(ok, cnt, 1.0) + self.p0[2], np.nan)
                fill[todo] = vals
            fill[np.isnan(fill)] = self.mean_depth
            z = z.copy()
            z[bad] = fill
        return z

    def points(self, iu, iv) -> np.ndarray:
        """Hole-filled camera-frame surface points (…, 3) at integer pixels."""
        return backproject(self.K, iu, iv, self.sample(iu, iv))

    def plane(self, iu, iv, r: int, min_pts: int):
        """PCA plane fit of the window points around pixels (iu, iv) (shape (M,)).

        Returns
        -------
        normal : (M, 3) unit, toward the camera
        residual : (M,) m
        curvature : (M,)
        centroid : (M, 3) camera frame, m
        ok : (M,) bool (False: the fallback values of the module docstring)
        """
        sums, _ = _box(self.S, iu, iv, r, self.roi)
        n = sums[0]
        ok = n >= min_pts
        ns = np.where(ok, n, 1.0)
        mu = sums[1:4] / ns  # (3, M)
        sxx, sxy, sxz, syy, syz, szz = sums[4:] / ns
        cov = np.empty((len(n), 3, 3))
        cov[:, 0, 0] = sxx - mu[0] * mu[0]
        cov[:, 0, 1] = cov[:, 1, 0] = sxy - mu[0] * mu[1]
        cov[:, 0, 2] = cov[:, 2, 0] = sxz - mu[0] * mu[2]
        cov[:, 1, 1] = syy - mu[1] * mu[1]
        cov[:, 1, 2] = cov[:, 2, 1] = syz - mu[1] * mu[2]
        cov[:, 2, 2] = szz - mu[2] * mu[2]
        cov[~ok] = np.eye(3)
        lam, vec = np.linalg.eigh(cov)
        lam = np.maximum(lam, 0.0)
        nrm = vec[:, :, 0]
        cen = mu.T + self.p0
        flip = np.einsum("ij,ij->i", nrm, cen) > 0
        nrm = np.where(flip[:, None], -nrm, nrm)
        tot = lam.sum(axis=1)
        curv = np.where(tot > 0, lam[:, 0] / np.where(tot > 0, tot, 1.0), 0.0)
        res = np.sqrt(lam[:, 0])
        fallback_n = np.array([0.0, 0.0, -1.0])
        nrm = np.where(ok[:, None], nrm, fallback_n)
        res = np.where(ok, res, 0.0)
        curv = np.where(ok, curv, 0.0)
        if not np.all(ok):
            cen = np.where(ok[:, None], cen, self.points(iu, iv))
        return nrm, res, curv, cen, ok


def _angle(cosv) -> np.ndarray:
    return np.arccos(np.clip(cosv, -1.0, 1.0))


# -- groups ------------------------------------------------------------------------------------
def _group_a(col: _Color, g: _Geo) -> dict[str, np.ndarray]:
    out = {}
    means = {}
    for r in sorted(set(RADII_PX) | {2 * r for r in RADII_PX}):
        means[r] = col.means(g.iu, g.iv, r)
    for r in RADII_PX:
        m = means[r]
        out[f"a_red_r{r}"], out[f"a_green_r{r}"], out[f"a_blue_r{r}"] = m[0], m[1], m[2]
        out[f"a_intensity_std_r{r}"] = np.sqrt(np.maximum(m[4] - m[3] ** 2, 0.0))
        out[f"a_gradient_r{r}"] = m[5]
        out[f"a_saturation_r{r}"] = m[6]
        out[f"a_contrast_r{r}"] = np.abs(m[3] - means[2 * r][3])
    jl = col.means(g.jaw_u, g.jaw_v, 4)[3]  # (C, 2) luma at the jaw ends
    out["a_jaw_intensity_diff"] = np.abs(jl[:, 0] - jl[:, 1])
    line = col.color[g.line_v, g.line_u].astype(np.float64) / 255.0
    out["a_line_intensity_std"] = (line @ _LUMA).std(axis=1)
    return out


def _group_d(dep: _Depth, g: _Geo, p: DescriptorParams) -> dict[str, np.ndarray]:
    out = {}
    zc = dep.sample(g.iu, g.iv)
    zl = dep.sample(g.line_u, g.line_v)  # (C, S)
    rel = zl - zc[:, None]
    j1, j2 = rel[:, 0], rel[:, -1]
    out["d_jaw_jump_min"] = np.minimum(j1, j2)
    out["d_jaw_jump_max"] = np.maximum(j1, j2)
    out["d_jaw_asymmetry"] = np.abs(j1 - j2)
    half = p.line_samples // 2
    out["d_profile_symmetry"] = np.abs(rel[:, :half] - rel[:, ::-1][:, :half]).mean(axis=1)
    steps = np.abs(np.diff(zl, axis=1))
    out["d_line_jump_max"] = steps.max(axis=1)
    out["d_line_jump_count"] = (steps > p.line_jump_threshold_m).sum(axis=1).astype(np.float64)
    out["d_line_mean"] = rel.mean(axis=1)
    out["d_line_std"] = rel.std(axis=1)
    K = dep.K
    t = np.linspace(-0.5, 0.5, p.jawline_samples)
    fw = g.finger_width
    jaw = (g.c[:, None, None, :]
           + np.array([-0.5, 0.5])[None, :, None, None] * g.opening[:, None, None, None]
           * g.x[:, None, None, :]
           + (t * fw)[None, None, :, None] * g.y[:, None, None, :])  # (C, 2, J, 3)
    ju, jv = _pix(K, jaw, dep.h, dep.w)
    jrel = dep.sample(ju, jv) - zc[:, None, None]
    jm = jrel.mean(axis=2)
    out["d_jawline_mean_min"] = jm.min(axis=1)
    out["d_jawline_mean_max"] = jm.max(axis=1)
    out["d_jawline_std_max"] = jrel.std(axis=2).max(axis=1)
    out["d_line_hole_ratio"] = (~dep.valid[g.line_v, g.line_u]).mean(axis=1)
    out["d_center_depth"] = zc
    for r in RADII_PX:
        sums, area = _box(dep.S[[0, 3, 9]], g.iu, g.iv, r, dep.roi)
        n, sz, szz = sums
        has = n > 0.5
        ns = np.where(has, n, 1.0)
        mean_c = sz / ns  # centred on p0[2]
        out[f"d_hole_ratio_r{r}"] = 1.0 - n / area
        es, _ = _box(dep.edge_S, g.iu, g.iv, r, dep.roi)
        out[f"d_edge_density_r{r}"] = es[0] / area
        out[f"d_depth_std_r{r}"] = np.where(n > 1.5, np.sqrt(np.maximum(szz / ns - mean_c ** 2, 0.0)),
                                            0.0)
        out[f"d_prominence_r{r}"] = np.where(has, mean_c + dep.p0[2] - zc, 0.0)
    return out


def _group_g(dep: _Depth, g: _Geo, p: DescriptorParams) -> dict[str, np.ndarray]:
    out = {}
    ps = dep.points(g.iu, g.iv)
    normals = {}
    for r in RADII_PX:
        n, res, curv, cen, ok = dep.plane(g.iu, g.iv, r, p.min_plane_points)
        normals[r] = n
        out[f"g_normal_x_r{r}"], out[f"g_normal_y_r{r}"], out[f"g_normal_z_r{r}"] = n.T
        out[f"g_tilt_r{r}"] = _angle(-np.einsum("ij,ij->i", n, g.a))
        out[f"g_residual_r{r}"] = res
        out[f"g_curvature_r{r}"] = curv
        out[f"g_plane_offset_r{r}"] = np.where(ok, np.einsum("ij,ij->i", ps - cen, n), 0.0)
    out["g_normal_spread"] = _angle(np.einsum("ij,ij->i", normals[min(RADII_PX)],
                                              normals[max(RADII_PX)]))
    return out


def _first_true(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Index of the first True along axis 1 and whether there is one."""
    return np.argmax(mask, axis=1), mask.any(axis=1)


def _group_q(frame: Frame, dep: _Depth, g: _Geo, p: DescriptorParams) -> dict[str, np.ndarray]:
    out = {}
    C = len(g.u)
    S = p.line_samples
    mid = S // 2
    Q = dep.points(g.line_u, g.line_v)  # (C, S, 3)
    hgt = np.einsum("csk,ck->cs", g.c[:, None, :] - Q, g.a)  # > 0: above the centre level
    i1, f1 = _first_true(hgt[:, :mid + 1] > 0)
    i2r, f2 = _first_true(hgt[:, ::-1][:, :mid + 1] > 0)
    i2 = S - 1 - i2r
    i1 = np.where(f1, i1, mid)
    i2 = np.where(f2, i2, mid)
    rows = np.arange(C)
    cu = np.concatenate([g.line_u[rows, i1], g.line_u[rows, i2]])
    cv = np.concatenate([g.line_v[rows, i1], g.line_v[rows, i2]])
    q1, q2 = Q[rows, i1], Q[rows, i2]
    for r in CONTACT_RADII_PX:
        n, _, _, _, _ = dep.plane(cu, cv, r, p.min_plane_points)
        n1, n2 = n[:C], n[C:]
        a1 = np.where(f1, _angle(np.abs(np.einsum("ij,ij->i", n1, g.x))), np.pi / 2)
        a2 = np.where(f2, _angle(np.abs(np.einsum("ij,ij->i", n2, g.x))), np.pi / 2)
        out[f"q_angle_min_r{r}"] = np.minimum(a1, a2)
        out[f"q_angle_max_r{r}"] = np.maximum(a1, a2)
        out[f"q_angle_sum_r{r}"] = a1 + a2
        out[f"q_opposition_r{r}"] = np.where(f1 & f2, _angle(-np.einsum("ij,ij->i", n1, n2)),
                                             np.pi)
    width = np.linalg.norm(q2 - q1, axis=1)
    out["q_contact_width"] = width
    out["q_width_ratio"] = width / g.opening
    # object extent along the axis
    E = p.extent_samples
    se = np.linspace(-p.extent_half_m, p.extent_half_m, E)
    line = g.c[:, None, :] + se[None, :, None] * g.x[:, None, :]
    eu, ev = project(dep.K, line)
    on = ((eu > -0.5) & (eu < dep.w - 0.5) & (ev > -0.5) & (ev < dep.h - 0.5))
    iu = np.clip(np.rint(np.nan_to_num(eu)), 0, dep.w - 1).astype(np.int64)
    iv = np.clip(np.rint(np.nan_to_num(ev)), 0, dep.h - 1).astype(np.int64)
    em = E // 2
    if frame.masks is not None:
        masks = np.asarray(frame.masks)
        own = np.where(g.obj > 0, g.obj, masks[g.iv, g.iu])
        inside = on & (masks[iv, iu] == own[:, None]) & (own[:, None] > 0)
    else:
        ps = dep.points(g.iu, g.iv)
        Qe = dep.points(iu, iv)
        below = np.einsum("csk,ck->cs", Qe - ps[:, None, :], g.a)
        inside = on & (below < p.seg_tolerance_m)
    inside[:, em] = True
    right_out, rf = _first_true(~inside[:, em:])
    left_out, lf = _first_true(~inside[:, em::-1])
    n_right = np.where(rf, right_out - 1, E - 1 - em)
    n_left = np.where(lf, left_out - 1, em)
    step = 2 * p.extent_half_m / (E - 1)
    extent = np.minimum((n_right + n_left + 1) * step, 2 * p.extent_half_m)
    out["q_extent"] = extent
    out["q_extent_margin"] = g.opening - extent
    out["q_extent_ratio"] = extent / g.opening
    out["q_opening"] = g.opening.copy()
    out["q_contacts_found"] = f1.astype(np.float64) + f2.astype(np.float64)
    out["q_contact_offset"] = np.abs(np.einsum("ij,ij->i", 0.5 * (q1 + q2) - g.c, g.x))
    h1, h2 = hgt[rows, i1], hgt[rows, i2]
    out["q_contact_height_diff"] = np.abs(h1 - h2)
    return out


def _labels(frame: Frame, dep: _Depth, p: DescriptorParams, R, t, tz):
    """Object labels on the stride grid (see the module docstring), their base-frame points."""
    s = p.segment_stride_px
    d = dep.depth[::s, ::s]
    gh, gw = d.shape
    vv, uu = np.mgrid[0:gh, 0:gw] * s
    valid = np.isfinite(d)
    P = backproject(dep.K, uu, vv, np.where(valid, d, 0.0)) @ R.T + t
    if frame.masks is not None:
        lab = np.where(valid, np.asarray(frame.masks)[::s, ::s], 0).astype(np.int64)
    else:
        fg = valid & (P[..., 2] > tz + p.min_height_m)
        fg &= ~dep.edges[::s, ::s]
        lab, n = ndimage.label(fg)
        if n:
            sizes = np.bincount(lab.ravel(), minlength=n + 1)
            lab = np.where(sizes[lab] >= p.min_segment_px, lab, 0)
    return lab, P


def _group_r(frame: Frame, dep: _Depth, g: _Geo, p: DescriptorParams,
             grip: GripperSpec) -> dict[str, np.ndarray]:
    out = {}
    T = np.asarray(frame.cam_to_base, dtype=np.float64)
    R, t = T[:3, :3], T[:3, 3]
    tz = table_z(frame)
    C = len(g.u)
    cb = g.c @ R.T + t
    ab = g.a @ R.T
    # finger and palm footprints (camera frame), clearance in base z
    tip = g.c + grip.center_depth_m * g.a
    off = (0.5 * g.opening + 0.5 * grip.finger_thickness_m)[:, None] * g.x  # (C, 3)
    fingers = np.stack([tip - off, tip + off], axis=1)  # (C, 2, 3)
    gx = np.linspace(-0.5, 0.5, 3)
    gy = np.linspace(-0.5, 0.5, 5)
    ox = (gx[:, None] * np.ones_like(gy)[None, :]).ravel()
    oy = (np.ones_like(gx)[:, None] * gy[None, :]).ravel()  # (15,)
    fp = (fingers[:, :, None, :]
          + (ox * grip.finger_thickness_m)[None, None, :, None] * g.x[:, None, None, :]
          + (oy * grip.finger_width_m)[None, None, :, None] * g.y[:, None, None, :])
    palm_c = g.c - (grip.finger_length_m - grip.center_depth_m) * g.a
    pp = (palm_c[:, None, :] + (ox * grip.palm_size_m[0])[None, :, None] * g.x[:, None, :]
          + (oy * grip.palm_size_m[1])[None, :, None] * g.y[:, None, :])  # (C, 15, 3)
    rz = R[2]

    def clearance(pts):
        iu, iv = _pix(dep.K, pts, dep.h, dep.w)
        surf = dep.points(iu, iv)
        return (pts - surf) @ rz

    cf = clearance(fp)  # (C, 2, 15)
    per_finger = cf.min(axis=2)
    out["r_clearance_min"] = per_finger.min(axis=1)
    out["r_clearance_max"] = per_finger.max(axis=1)
    out["r_clearance_mean"] = cf.mean(axis=(1, 2))
    out["r_palm_clearance"] = clearance(pp).min(axis=1)
    # bin walls
    if frame.layout is not None:
        L = frame.layout
        bc, bi = np.asarray(L.bin_center, dtype=np.float64), np.asarray(L.bin_inner, dtype=np.float64)
        blo, bhi = bc - 0.5 * bi, bc + 0.5 * bi
        wall_top = tz + float(L.bin_height)
    else:
        blo = np.array([p.workspace_x[0], p.workspace_y[0]])
        bhi = np.array([p.workspace_x[1], p.workspace_y[1]])
        wall_top = tz
    corners = (fingers[:, :, None, :]
               + (np.array([-0.5, -0.5, 0.5, 0.5]) * grip.finger_thickness_m)[None, None, :, None]
               * g.x[:, None, None, :]
               + (np.array([-0.5, 0.5, -0.5, 0.5]) * grip.finger_width_m)[None, None, :, None]
               * g.y[:, None, None, :]).reshape(C, 8, 3) @ R.T + t

    def margin(xy):
        return np.minimum(np.minimum(xy[..., 0] - blo[0], bhi[0] - xy[..., 0]),
                          np.minimum(xy[..., 1] - blo[1], bhi[1] - xy[..., 1]))

    out["r_bin_wall_margin"] = margin(corners[..., :2]).min(axis=1)
    out["r_bin_wall_margin_center"] = margin(cb[:, :2])
    tipb = tip @ R.T + t
    out["r_wall_top_margin"] = tipb[:, 2] - wall_top
    # neighbours
    lab, P = _labels(frame, dep, p, R, t, tz)
    s = p.segment_stride_px
    fb = fingers @ R.T + t  # (C, 2, 3)
    if frame.masks is not None:
        own = np.where(g.obj > 0, g.obj, np.asarray(frame.masks)[g.iv, g.iu])
    else:
        gv0, gu0 = g.iv // s, g.iu // s
        own = np.zeros(C, dtype=np.int64)
        for dv in (-1, 0, 1):
            for du in (-1, 0, 1):
                own = np.maximum(own, lab[np.clip(gv0 + dv, 0, lab.shape[0] - 1),
                                          np.clip(gu0 + du, 0, lab.shape[1] - 1)])
    far = p.neighbor_far_m
    dc = np.full(C, far)
    dfg = np.full(C, far)
    flat_lab = lab.ravel()
    flat_xy = P[..., :2].reshape(-1, 2)
    order = np.argsort(flat_lab, kind="stable")
    ids, starts = np.unique(flat_lab[order], return_index=True)
    ends = np.append(starts[1:], len(order))
    qpts = np.concatenate([cb[:, :2], fb[:, 0, :2], fb[:, 1, :2]])
    for k, s0, s1 in zip(ids, starts, ends):
        if k <= 0:
            continue
        tree = cKDTree(flat_xy[order[s0:s1]])
        dist, _ = tree.query(qpts, distance_upper_bound=far)
        dist = np.minimum(dist, far)
        other = own != k
        dc = np.where(other, np.minimum(dc, dist[:C]), dc)
        dfg = np.where(other, np.minimum(dfg, np.minimum(dist[C:2 * C], dist[2 * C:])), dfg)
    out["r_neighbor_distance"] = dc
    out["r_neighbor_distance_fingers"] = dfg
    out["r_approach_tilt"] = _angle(-ab[:, 2])
    lo, hi = workspace_bounds(frame, p.workspace_x, p.workspace_y, p.workspace_z)
    m = np.minimum(cb - lo, hi - cb)
    out["r_workspace_margin_xy"] = m[:, :2].min(axis=1)
    out["r_workspace_margin_z"] = m[:, 2]
    out["r_center_height"] = cb[:, 2] - tz
    ps = dep.points(g.iu, g.iv)
    out["r_surface_height"] = ps @ rz + t[2] - tz
    out["r_tip_height"] = tipb[:, 2] - tz
    out["r_reach"] = np.linalg.norm(cb, axis=1)
    out["r_reach_xy"] = np.linalg.norm(cb[:, :2], axis=1)
    return out


# -- public ------------------------------------------------------------------------------------
def compute_descriptors(frame: Frame, candidates: pa.Table, *, params: DescriptorParams,
                        gripper: GripperSpec = FRANKA_PANDA) -> DescriptorResult:
    """The 126 descriptors of a frame's candidates (see the module docstring).

    Parameters
    ----------
    frame : Frame
    candidates : pyarrow.Table
        CANDIDATES rows of this frame (C rows).
    params : DescriptorParams
    gripper : GripperSpec
        Finger and palm sizes (groups d and r).

    Returns
    -------
    DescriptorResult
        ``values`` float32 (C, 126) in registry order, and per-group wall times.
    """
    C = candidates.num_rows
    D = len(REGISTRY)
    if C == 0:
        z = {g: 0.0 for g in GROUPS}
        return DescriptorResult(np.zeros((0, D), dtype=np.float32), dict(z), dict(z),
                                {"geometry": 0.0, "color": 0.0, "depth": 0.0})
    clock = time.perf_counter
    t0 = clock()
    geo = _geometry(frame, candidates, params, gripper)
    roi = _roi(frame, geo, params, gripper)
    prep, own = {"geometry": clock() - t0}, {}
    t0 = clock()
    col = _Color(frame.color, roi)
    prep["color"] = clock() - t0
    t0 = clock()
    dep = _Depth(frame, params, roi)
    prep["depth"] = clock() - t0
    vals: dict[str, np.ndarray] = {}
    for name, fn in (("a", lambda: _group_a(col, geo)),
                     ("d", lambda: _group_d(dep, geo, params)),
                     ("g", lambda: _group_g(dep, geo, params)),
                     ("q", lambda: _group_q(frame, dep, geo, params)),
                     ("r", lambda: _group_r(frame, dep, geo, params, gripper))):
        t0 = clock()
        vals.update(fn())
        own[name] = clock() - t0
    if len(vals) != D:
        raise AssertionError(f"computed {len(vals)} descriptors, the registry has {D}")
    values = np.empty((C, D), dtype=np.float64)
    for j, d in enumerate(REGISTRY):
        values[:, j] = vals[d.name]
    values = np.where(np.isfinite(values), values, 0.0).astype(np.float32)
    seconds = {g: own[g] + sum(prep[p] for p in GROUP_PREPS[g]) for g in GROUPS}
    return DescriptorResult(values, seconds, own, prep)


def descriptor_table(candidates: pa.Table, values: np.ndarray) -> pa.Table:
    """The ``descriptors`` dataset rows: ``candidate_id``, ``frame_id`` and one float32 column
    per registry entry (:func:`graspforge.schemas.descriptors_schema`).

    Parameters
    ----------
    candidates : pyarrow.Table
        C CANDIDATES rows.
    values : float32 (C, D)
        :attr:`DescriptorResult.values`.
    """
    schema = schemas.descriptors_schema()
    values = np.asarray(values, dtype=np.float32)
    if values.shape != (candidates.num_rows, len(REGISTRY)):
        raise ValueError(f"values must be (C={candidates.num_rows}, D={len(REGISTRY)}), "
                         f"got {values.shape}")
    cols = {"candidate_id": candidates.column("candidate_id"),
            "frame_id": candidates.column("frame_id")}
    for j, d in enumerate(REGISTRY):
        cols[d.name] = pa.array(np.ascontiguousarray(values[:, j]), type=pa.float32())
    return table(cols, schema)


# -- the stage ---------------------------------------------------------------------------------
def run(frame: Frame, candidates: pa.Table, gripper, *, params: DescriptorParams):
    """The ``descriptors`` stage: the five descriptor groups of every candidate; per-group
    seconds go to the unit's notes (screening's latency term and the report read them)."""
    from graspforge.stage import UnitOutput

    res = compute_descriptors(frame, candidates, params=params, gripper=gripper)
    return UnitOutput(table=descriptor_table(candidates, res.values),
                      info={"group_seconds": res.seconds, "own_seconds": res.own_seconds,
                            "prep_seconds": res.prep_seconds, "n_candidates": candidates.num_rows})


def _declare():
    from graspforge.stage import Gripper, Loaded, Stage, Table

    return Stage("descriptors", run, per="frame",
                 inputs={"frame": Loaded("frames"), "candidates": Table("candidates"), "gripper": Gripper()},
                 outputs=("descriptors",), params=DescriptorParams, version=1,
                 description="appearance, depth-edge, geometry, antipodal and reach descriptors per candidate (METHODS B3)")


STAGE = _declare()
