"""Scene descriptors of grasp candidates (METHODS B3): 126 values in five groups.

The registry (:data:`graspforge.schemas.descriptors.REGISTRY`) names every value, its group,
physical origin, cost class and unit; :func:`compute_descriptors` returns them in registry
order. Everything is vectorised over candidates: window statistics come from integral images,
line and footprint samples are gathered with fancy indexing.

**Integral images (issue 17).** The integral images hold exactly the values of the previous
implementation's ``cumsum(cumsum(stack, axis=1), axis=2)`` over the region of interest (the
same additions in the same order, so every descriptor is bit for bit what it was), but only
what the windows read is summed (:class:`_Integral`): the sums down the columns are one
vectorised add per row (channels stored row, channel, column), and the sums along a row (a
sequential chain, the expensive pass) are taken only for the rows a window corner reads and
only as far as it reads, in channel blocks (hole filling reads Z alone, group d Z and ZZ, plane
fits all nine). Integer channels (valid count, depth edges) are exact in any order: they are
summed in full with numpy's fast integer cumulative sum, the edges only over the centre
windows. The colour channels stop where group a's last window ends; products through BLAS
(the luma) keep the region's shape, as their rounding may depend on it. Buffers are reused
per thread (a fresh 20 MB array pays a page fault per 4 kB).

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
cost on its own: its own work plus the shared preparations it needs (:data:`GROUP_PREPS`: the
candidate geometry and region of interest for every group; the colour integral images for a;
the depth integral images for d, g, q, r). Shared work is thus counted in every group that needs
it; :meth:`DescriptorResult.subset_seconds` gives the exact cost of a set of groups, each
preparation counted once (so it never exceeds the cost of all groups). Each preparation is
timed once, in its own interval; it sums the rows of the windows known before any group runs
(candidate centres at every radius, jaw ends). Rows only a group's own windows read (contact
normals of q, hole filling in d, q, r) are summed on demand by the first group that reads them
and counted in that group's own time (groups run in the order a, d, g, q, r).
"""
from __future__ import annotations

import functools
import math
import threading
import time
import weakref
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
_POOL = threading.local()


def _buffer(owner, shape, dtype) -> np.ndarray:
    """An uninitialised array for ``owner``'s lifetime, from a per-thread pool: the integral
    images are large (tens of MB) and a fresh allocation pays a page fault per 4 kB on first
    touch; the buffer goes back to the pool when ``owner`` is collected. (Contents are never
    read before written: no value depends on the pool.)"""
    free = getattr(_POOL, "free", None)
    if free is None:
        free = _POOL.free = []
    size = int(np.prod(shape))
    dtype = np.dtype(dtype)
    fits = [k for k, buf in enumerate(free) if buf.dtype == dtype and buf.size >= size]
    if fits:  # the smallest that fits
        flat = free.pop(min(fits, key=lambda k: free[k].size))
    else:
        flat = np.empty(size, dtype=dtype)
    weakref.finalize(owner, _release, flat)
    return flat[:size].reshape(shape)


def _release(flat: np.ndarray) -> None:
    free = getattr(_POOL, "free", None)
    if free is None:
        free = _POOL.free = []
    if len(free) < _POOL_SIZE and sum(b.nbytes for b in free) + flat.nbytes <= _POOL_BYTES:
        free.append(flat)


#: buffers kept per thread (a frame's colour, depth, count and edge integrals, and a replica's),
#: at most this many bytes in all (a 640 x 480 frame's are about 35 MB)
_POOL_SIZE = 8
_POOL_BYTES = 160 * 2 ** 20


class _Integral:
    """Zero-padded integral images of N channels over a region of the image, EXACTLY the values
    of ``S = zeros(N, H+1, W+1); S[:, 1:, 1:] = cumsum(cumsum(stack, axis=1), axis=2)`` (the
    sequential sums of numpy's ``cumsum``: down each column, then along each row), built so that
    only what the windows read is summed:

    - the channels are stored ``(H+1, N, W+1)`` (row, channel, column), so the column sums are
      one vectorised add per row (``T[i] += T[i-1]``: the same additions, in the same order, as
      the cumulative sum down the columns);
    - the sums along a row (a sequential chain, the expensive pass) are taken only for the rows
      a window corner reads, as far as it reads, per channel block (:meth:`rows`, on demand;
      what is summed is kept).

    Windows must lie in the region (clipped to the image). The buffer comes from a per-thread
    pool (:func:`_buffer`).

    ``roi = (v0, v1, u0, u1)`` is the region, ``shape = (h, w)`` the full image's.
    """

    def __init__(self, n: int, roi, shape, dtype=np.float64, blocks=None):
        v0, v1, u0, u1 = roi
        self.off = (v0, u0)
        self.shape = shape
        self.T = _buffer(self, (v1 - v0 + 1, n, u1 - u0 + 1), dtype)
        self.T[0] = 0
        self.T[:, :, 0] = 0
        #: channel blocks summed along the rows independently (a window reading only some
        #: channels pays for their rows only)
        self.blocks = tuple(blocks) if blocks is not None else ((0, n),)
        #: per block and padded row: how many columns (1 …) are already summed along the row
        self.upto = np.zeros((len(self.blocks), v1 - v0 + 1), dtype=np.int64)
        self.upto[:, 0] = u1 - u0  # the zero row

    @property
    def planes(self) -> np.ndarray:
        """(H, N, W) view the channels are written to (``planes[:, k]`` = channel k)."""
        return self.T[1:, :, 1:]

    def accumulate(self, rows: bool = False) -> None:
        """Cumulative sums down the columns (call once, after the channels are written);
        ``rows``: then along every row too (integer channels: their sums are exact in any
        order, and numpy's integer cumulative sum is fast)."""
        T = self.T
        for i in range(2, T.shape[0]):
            np.add(T[i - 1], T[i], out=T[i])
        if rows:
            body = T[1:, :, 1:]
            np.add.accumulate(body, axis=-1, out=body)
            self.upto[:] = T.shape[2] - 1

    def rows(self, rr, cc, blocks=None) -> None:
        """Make ``T[rr[k], :, :cc[k] + 1]`` complete in the channel ``blocks`` (None: all)."""
        for b in (range(len(self.blocks)) if blocks is None else blocks):
            self._rows(rr, cc, b)

    def _rows(self, rr, cc, b: int) -> None:
        """Make ``T[rr[k], :, :cc[k] + 1]`` complete integral-image values (region
        coordinates, padded) for channel block ``b``: the sequential sum along each row, taken
        only as far as a corner reads, and continued exactly from the last sum when a later
        window reads further."""
        rr = rr.ravel()
        cc = cc.ravel()
        up = self.upto[b]
        need = up[rr] < cc
        if not need.any():
            return
        rr, cc = rr[need], cc[need]
        o = np.lexsort((cc, rr))
        rr, cc = rr[o], cc[o]
        last = np.ones(len(rr), dtype=bool)
        last[:-1] = rr[1:] != rr[:-1]
        rr, cc = rr[last], cc[last]  # unique rows, the furthest column each is read to
        c0, c1 = self.blocks[b]
        T = self.T[:, c0:c1]
        fresh = up[rr] == 0
        if fresh.any():
            fr, fc = rr[fresh], cc[fresh]
            acc = np.add.accumulate
            for i, c in zip(fr.tolist(), fc.tolist()):  # in place, each as far as it is read
                seg = T[i, :, 1:c + 1]
                acc(seg, axis=-1, out=seg)
            up[fr] = fc
        # rows summed up to column a continue from T[a]: the cumulative sum of T[a], V[a+1], …
        # is T[a], T[a] + V[a+1], … (its first element is copied), batched by a
        cr, cc = rr[~fresh], cc[~fresh]
        if len(cr):
            ca = up[cr]
            for a in np.unique(ca).tolist():
                sel = ca == a
                rows, c = cr[sel], int(cc[sel].max())
                if len(rows) == 1:
                    seg = T[int(rows[0]), :, a:c + 1]
                    np.add.accumulate(seg, axis=-1, out=seg)
                else:
                    blk = T[rows, :, a:c + 1]
                    np.add.accumulate(blk, axis=-1, out=blk)
                    T[rows, :, a + 1:c + 1] = blk[:, :, 1:]
                up[rows] = c

    def corners(self, iu, iv, r):
        """Window corners in region coordinates (the windows clipped to the full image) and
        the windows' pixel counts; ``r`` an int or one radius per pixel."""
        h, w = self.shape
        ov, ou = self.off
        v0, v1 = np.maximum(iv - r, 0), np.minimum(iv + r + 1, h)
        u0, u1 = np.maximum(iu - r, 0), np.minimum(iu + r + 1, w)
        cnt = ((v1 - v0) * (u1 - u0)).astype(np.float64)
        return (v0 - ov, v1 - ov, u0 - ou, u1 - ou), cnt

    def need(self, windows, blocks=None) -> None:
        """Sum (now, in one pass) what the windows read: ``windows`` = ``[(iu, iv, radii),
        …]``."""
        rr, cc = [], []
        for iu, iv, radii in windows:
            for r in radii:
                (v0, v1, _, u1), _ = self.corners(iu, iv, r)
                rr += [v0.ravel(), v1.ravel()]
                cc += [u1.ravel(), u1.ravel()]
        self.rows(np.concatenate(rr), np.concatenate(cc), blocks)

    def box(self, iu, iv, r, ch=slice(None), blocks=None):
        """Window sums around pixels ``(iu, iv)`` (int arrays of one shape) with radius ``r``
        (an int or an array of that shape):
        ``(N', *shape)`` for a channel slice ``ch`` (``(*shape,)`` for an int), float64, C
        order; and the pixel counts. ``blocks``: the channel blocks ``ch`` lies in (None:
        all)."""
        (v0, v1, u0, u1), cnt = self.corners(iu, iv, r)
        self.rows(np.concatenate([v0.ravel(), v1.ravel()]), np.concatenate([u1.ravel(), u1.ravel()]),
                  blocks)
        T = self.T
        s = T[v1, ch, u1] - T[v0, ch, u1] - T[v1, ch, u0] + T[v0, ch, u0]
        if s.ndim > v0.ndim:  # channels last after fancy indexing: (…, N') -> (N', …)
            s = np.ascontiguousarray(np.moveaxis(s, -1, 0))
        return s.astype(np.float64, copy=False), cnt


_LUMA = np.array([0.299, 0.587, 0.114])

#: colour window radii: the group's radii and their doubles (``a_contrast``)
_COLOR_RADII = tuple(sorted(set(RADII_PX) | {2 * r for r in RADII_PX}))


class _Color:
    """Colour integral images: R, G, B, luma², gradient, saturation (the luma's window mean is
    the same linear combination of the R, G, B means).

    They start at the region's corner (the sums' order) but end where the last window of
    group a ends (candidate centres at :data:`_COLOR_RADII`, jaw ends at radius 4; the region
    also holds the other groups' reads), and those windows' rows are summed here. The two luma
    products (BLAS) run on the whole region, as before: their rounding may depend on the
    array's length."""

    def __init__(self, color: np.ndarray, roi, g: "_Geo | None" = None):
        full = np.asarray(color)
        H, W = full.shape[:2]
        v0, v1, u0, u1 = roi
        # the gradient is taken on the region grown by one pixel, so it equals the full image's
        e0, e1, f0, f1 = max(v0 - 1, 0), min(v1 + 1, H), max(u0 - 1, 0), min(u1 + 1, W)
        ext = np.tensordot(np.divide(full[e0:e1, f0:f1], 255.0), _LUMA, axes=1)
        c = full[v0:v1, u0:u1]
        rgb = np.empty((3,) + c.shape[:2], dtype=np.float64)
        np.multiply(np.moveaxis(c, 2, 0), 1.0 / 255.0, out=rgb)
        luma = np.tensordot(_LUMA, rgb, axes=1)
        self.color = full
        # where the windows of group a end
        if g is not None:
            r = max(_COLOR_RADII)
            t1 = min(v1, max(int(g.iv.max()) + r + 1, int(g.jaw_v.max()) + 5))
            s1 = min(u1, max(int(g.iu.max()) + r + 1, int(g.jaw_u.max()) + 5))
        else:
            t1, s1 = v1, u1
        hh, ww = t1 - v0, s1 - u0
        et, ft = min(t1 + 1, H) - e0, min(s1 + 1, W) - f0  # the trimmed region grown by one
        if min(ext.shape) > 1 and min(et, ft) > 1:
            gy, gx = np.gradient(ext[:et, :ft])  # central differences: local
        else:
            gy, gx = np.gradient(ext) if min(ext.shape) > 1 else (np.zeros_like(ext),) * 2
        cut = (slice(v0 - e0, v0 - e0 + hh), slice(u0 - f0, u0 - f0 + ww))
        self.I = I = _Integral(6, (v0, t1, u0, s1), (H, W))
        pl = I.planes
        pl[:, :3] = rgb[:, :hh, :ww].transpose(1, 0, 2)
        np.square(luma[:hh, :ww], out=pl[:, 3])
        np.hypot(gx[cut], gy[cut], out=pl[:, 4])
        c = c[:hh, :ww]
        mx = np.maximum(np.maximum(c[..., 0], c[..., 1]), c[..., 2])
        mn = np.minimum(np.minimum(c[..., 0], c[..., 1]), c[..., 2])
        sat = pl[:, 5]
        sat[...] = 0.0
        np.divide((mx - mn).astype(np.float64), mx.astype(np.float64), out=sat, where=mx > 0)
        I.accumulate()
        if g is not None:
            I.need([(g.iu, g.iv, _COLOR_RADII), (g.jaw_u, g.jaw_v, (4,))])

    def means(self, iu, iv, r, rows=slice(None)):
        """Window means of (R, G, B, luma, luma², gradient, saturation)[rows]."""
        sums, cnt = self.I.box(iu, iv, r)
        m = sums / cnt
        luma = np.tensordot(_LUMA, m[:3], axes=1)
        return np.concatenate([m[:3], luma[None], m[3:]])[rows]


def _edges(d: np.ndarray, thr: float) -> np.ndarray:
    """Depth edges: a step above ``thr`` to the right or lower valid neighbour (both pixels)."""
    e = np.zeros(d.shape, dtype=bool)
    with np.errstate(invalid="ignore"):
        sx = np.abs(d[:, 1:] - d[:, :-1]) > thr
        sy = np.abs(d[1:, :] - d[:-1, :]) > thr
    e[:, :-1] |= sx
    e[:, 1:] |= sx
    e[:-1, :] |= sy
    e[1:, :] |= sy
    return e


#: the depth integral's channels: where X, Y, Z and the products (X, Y), … are stored, and the
#: order :meth:`_Depth.box` returns (count, X, Y, Z, XX, XY, XZ, YY, YZ, ZZ)
_F_X = (2, 3, 0)
_F_PRODUCTS = (((0, 0), 4), ((0, 1), 5), ((0, 2), 6), ((1, 1), 7), ((1, 2), 8), ((2, 2), 1))
_F_ORDER = np.array([2, 3, 0, 4, 5, 6, 7, 8, 1])


class _Depth:
    """Depth integral images and hole-filled sampling.

    Integral images (:class:`_Integral`) over the region of interest of the (valid-masked) Z,
    ZZ, X, Y, XX, XY, XZ, YY, YZ of the back-projected points, centred on the region's mean
    valid point ``p0`` (float64, in the channel blocks Z | ZZ | the rest), and of the valid
    count (int32); the depth-edge indicator's (int32) covers group d's centre windows. The rows
    the candidate-centre windows read (every radius) are summed here; rows other windows need
    (contacts, hole filling) are summed on demand by the group that first reads them.
    """

    def __init__(self, frame: Frame, params: DescriptorParams, roi, g: "_Geo | None" = None):
        # the depth as given (float32); read as float64 where used (the same values)
        self.raw = raw = np.asarray(frame.depth)
        self.K = np.asarray(frame.K, dtype=np.float64)
        self.valid = np.isfinite(raw)
        h, w = raw.shape
        self.h, self.w = h, w
        self.thr = params.edge_threshold_m
        self._edges = self._depth = self._mean_depth = None
        v0, v1, u0, u1 = roi
        vv, uu = np.arange(v0, v1)[:, None], np.arange(u0, u1)[None, :]
        valid = self.valid[v0:v1, u0:u1]
        # the back-projection (as candidates.backproject: the same operations, so the same
        # values), its three planes kept contiguous
        K = self.K
        z = np.where(valid, raw[v0:v1, u0:u1].astype(np.float64), 0.0)
        planes = ((uu - K[0, 2]) * z / K[0, 0], (vv - K[1, 2]) * z / K[1, 1], z)
        P = np.stack(planes, axis=-1)
        m = valid.astype(np.float64)
        n = float(m.sum())
        self.p0 = p0 = (np.einsum("hwk,hw->k", P, m) / n if n
                        else np.array([0.0, 0.0, self.mean_depth]))
        del P
        # channels Z, ZZ, X, Y, XX, XY, XZ, YY, YZ in blocks: Z (hole filling), ZZ (with Z:
        # group d), the rest (plane fits)
        self.F = F = _Integral(9, roi, (h, w), blocks=((0, 1), (1, 2), (2, 9)))
        # centred masked coordinates (contiguous arrays: a ufunc whose inputs and output are
        # interleaved views of one array copies them first), their products, then the sums
        # down the columns (row i+1 += row i, in order)
        pl = F.planes
        X = []
        for k in range(3):
            x = np.subtract(planes[k], p0[k])
            np.multiply(x, m, out=x)
            pl[:, _F_X[k]] = x
            X.append(x)
        for (ia, ib), j in _F_PRODUCTS:
            np.multiply(X[ia], X[ib], out=pl[:, j])
        del X
        F.accumulate()
        # valid count (every window) and depth edges (group d's centre windows only: counts
        # are exact whatever the region, so the edges' integral covers just those windows;
        # edges of a box grown by one pixel equal the full image's)
        self.N = N = _Integral(1, roi, (h, w), dtype=np.int32)
        N.planes[:, 0] = valid
        N.accumulate(rows=True)
        if g is not None:
            r = max(RADII_PX)
            eb = (max(int(g.iv.min()) - r, 0), min(int(g.iv.max()) + r + 1, h),
                  max(int(g.iu.min()) - r, 0), min(int(g.iu.max()) + r + 1, w))
        else:
            eb = roi
        c0, c1, r0, r1 = eb
        a0, a1, b0, b1 = max(c0 - 1, 0), min(c1 + 1, h), max(r0 - 1, 0), min(r1 + 1, w)
        self.E = E = _Integral(1, eb, (h, w), dtype=np.int32)
        E.planes[:, 0] = _edges(raw[a0:a1, b0:b1].astype(np.float64),
                                self.thr)[c0 - a0:c1 - a0, r0 - b0:r1 - b0]
        E.accumulate(rows=True)
        if g is not None:
            F.need([(g.iu, g.iv, RADII_PX)])

    @property
    def depth(self) -> np.ndarray:
        """The full frame's depth, float64 (converted when first read)."""
        if self._depth is None:
            self._depth = np.asarray(self.raw, dtype=np.float64)
        return self._depth

    @property
    def mean_depth(self) -> float:
        """The frame's mean valid depth (1 m without any), computed when first read."""
        if self._mean_depth is None:
            valid = self.valid
            self._mean_depth = (float(self.raw[valid].astype(np.float64).mean())
                                if int(valid.sum()) else 1.0)
        return self._mean_depth

    @property
    def edges(self) -> np.ndarray:
        """Full-frame depth edges (bool (h, w)), computed when first read."""
        if self._edges is None:
            self._edges = _edges(self.depth, self.thr)
        return self._edges

    def box(self, iu, iv, r: int):
        """All ten window sums (count, X, Y, Z, XX, XY, XZ, YY, YZ, ZZ) and the pixel counts."""
        s, cnt = self.F.box(iu, iv, r)
        n, _ = self.N.box(iu, iv, r, 0)
        return np.concatenate([n[None], s[_F_ORDER]]), cnt

    def sample(self, iu, iv) -> np.ndarray:
        """Hole-filled depth at integer pixels (any shape), m (see the module docstring)."""
        z = self.raw[iv, iu].astype(np.float64)
        bad = ~np.isfinite(z)
        if np.any(bad):
            bu, bv = iu[bad], iv[bad]
            fill = np.full(bu.shape, np.nan)
            for r in _FILL_RADII:
                todo = np.isnan(fill)
                if not np.any(todo):
                    break
                cnt, _ = self.N.box(bu[todo], bv[todo], r, 0)
                sz, _ = self.F.box(bu[todo], bv[todo], r, 0, blocks=(0,))
                ok = cnt > 0.5
                vals = np.where(ok, sz / np.where(ok, cnt, 1.0) + self.p0[2], np.nan)
                fill[todo] = vals
            left = np.isnan(fill)
            if left.any():
                fill[left] = self.mean_depth
            z[bad] = fill
        return z

    def samples(self, *pixels) -> list[np.ndarray]:
        """:meth:`sample` of several pixel sets ``(iu, iv)`` in one pass (each value is the one
        :meth:`sample` gives)."""
        shapes = [np.shape(u) for u, _ in pixels]
        z = self.sample(np.concatenate([np.ravel(u) for u, _ in pixels]),
                        np.concatenate([np.ravel(v) for _, v in pixels]))
        out, k = [], 0
        for sh in shapes:
            n = int(np.prod(sh))
            out.append(z[k:k + n].reshape(sh))
            k += n
        return out

    def points(self, iu, iv) -> np.ndarray:
        """Hole-filled camera-frame surface points (…, 3) at integer pixels."""
        return backproject(self.K, iu, iv, self.sample(iu, iv))

    def planes(self, iu, iv, radii, min_pts: int):
        """:meth:`plane` at several radii, in one pass (one read of the integral images, one
        batch of eigen-decompositions; each value is the one :meth:`plane` gives): a list of
        its results, one per radius."""
        M, R = len(iu), len(radii)
        rr = np.repeat(np.asarray(radii, dtype=np.int64), M)
        res = self.plane(np.tile(iu, R), np.tile(iv, R), rr, min_pts)
        return [tuple(x[k * M:(k + 1) * M] for x in res) for k in range(R)]

    def plane(self, iu, iv, r, min_pts: int):
        """PCA plane fit of the window points around pixels (iu, iv) (shape (M,)) of radius
        ``r`` (an int, or one per pixel).

        Returns
        -------
        normal : (M, 3) unit, toward the camera
        residual : (M,) m
        curvature : (M,)
        centroid : (M, 3) camera frame, m
        ok : (M,) bool (False: the fallback values of the module docstring)
        """
        sums, _ = self.box(iu, iv, r)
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
    t = np.linspace(-0.5, 0.5, p.jawline_samples)
    jaw = (g.c[:, None, None, :]
           + np.array([-0.5, 0.5])[None, :, None, None] * g.opening[:, None, None, None]
           * g.x[:, None, None, :]
           + (t * g.finger_width)[None, None, :, None] * g.y[:, None, None, :])  # (C, 2, J, 3)
    ju, jv = _pix(dep.K, jaw, dep.h, dep.w)
    # centre (C,), closing line (C, S) and jaw lines (C, 2, J), sampled in one pass
    zc, zl, zj = dep.samples((g.iu, g.iv), (g.line_u, g.line_v), (ju, jv))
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
    jrel = zj - zc[:, None, None]
    jm = jrel.mean(axis=2)
    out["d_jawline_mean_min"] = jm.min(axis=1)
    out["d_jawline_mean_max"] = jm.max(axis=1)
    out["d_jawline_std_max"] = jrel.std(axis=2).max(axis=1)
    out["d_line_hole_ratio"] = (~dep.valid[g.line_v, g.line_u]).mean(axis=1)
    out["d_center_depth"] = zc
    # every radius in one read of each integral image
    C, R = len(g.iu), len(RADII_PX)
    iu, iv = np.tile(g.iu, R), np.tile(g.iv, R)
    rr = np.repeat(np.asarray(RADII_PX, dtype=np.int64), C)
    n_all, area_all = dep.N.box(iu, iv, rr, 0)
    es_all, _ = dep.E.box(iu, iv, rr, 0)
    (sz_all, szz_all), _ = dep.F.box(iu, iv, rr, slice(0, 2), blocks=(0, 1))  # Z, ZZ
    for k, r in enumerate(RADII_PX):
        sl = slice(k * C, (k + 1) * C)
        n, area, es, sz, szz = n_all[sl], area_all[sl], es_all[sl], sz_all[sl], szz_all[sl]
        has = n > 0.5
        ns = np.where(has, n, 1.0)
        mean_c = sz / ns  # centred on p0[2]
        out[f"d_hole_ratio_r{r}"] = 1.0 - n / area
        out[f"d_edge_density_r{r}"] = es / area
        out[f"d_depth_std_r{r}"] = np.where(n > 1.5, np.sqrt(np.maximum(szz / ns - mean_c ** 2, 0.0)),
                                            0.0)
        out[f"d_prominence_r{r}"] = np.where(has, mean_c + dep.p0[2] - zc, 0.0)
    return out


def _group_g(dep: _Depth, g: _Geo, p: DescriptorParams) -> dict[str, np.ndarray]:
    out = {}
    ps = dep.points(g.iu, g.iv)
    normals = {}
    for r, (n, res, curv, cen, ok) in zip(RADII_PX, dep.planes(g.iu, g.iv, RADII_PX,
                                                                p.min_plane_points)):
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


def _run_extent(inside: np.ndarray, extent_half_m: float) -> np.ndarray:
    """Length (m) of the run of ``inside`` samples (C, E) through the middle sample, the
    samples ``2·extent_half_m/(E − 1)`` apart, at most ``2·extent_half_m``; the middle sample
    counts as inside."""
    E = inside.shape[1]
    em = E // 2
    inside[:, em] = True
    right_out, rf = _first_true(~inside[:, em:])
    left_out, lf = _first_true(~inside[:, em::-1])
    n_right = np.where(rf, right_out - 1, E - 1 - em)
    n_left = np.where(lf, left_out - 1, em)
    step = 2 * extent_half_m / (E - 1)
    return np.minimum((n_right + n_left + 1) * step, 2 * extent_half_m)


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
    for r, (n, _, _, _, _) in zip(CONTACT_RADII_PX, dep.planes(cu, cv, CONTACT_RADII_PX,
                                                               p.min_plane_points)):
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
    if frame.masks is not None:
        masks = np.asarray(frame.masks)
        own = np.where(g.obj > 0, g.obj, masks[g.iv, g.iu])
        inside = on & (masks[iv, iu] == own[:, None]) & (own[:, None] > 0)
    else:
        ps = dep.points(g.iu, g.iv)
        Qe = dep.points(iu, iv)
        below = np.einsum("csk,ck->cs", Qe - ps[:, None, :], g.a)
        inside = on & (below < p.seg_tolerance_m)
    extent = _run_extent(inside, p.extent_half_m)
    out["q_extent"] = extent
    out["q_extent_margin"] = g.opening - extent
    out["q_extent_ratio"] = extent / g.opening
    out["q_opening"] = g.opening.copy()
    out["q_contacts_found"] = f1.astype(np.float64) + f2.astype(np.float64)
    out["q_contact_offset"] = np.abs(np.einsum("ij,ij->i", 0.5 * (q1 + q2) - g.c, g.x))
    h1, h2 = hgt[rows, i1], hgt[rows, i2]
    out["q_contact_height_diff"] = np.abs(h1 - h2)
    return out


@functools.lru_cache(maxsize=8)
def _grid(gh: int, gw: int, s: int):
    """Pixel rows and columns of the stride-``s`` grid (read-only, shared)."""
    vv, uu = np.mgrid[0:gh, 0:gw] * s
    vv.flags.writeable = uu.flags.writeable = False
    return vv, uu


def _labels(frame: Frame, dep: _Depth, p: DescriptorParams, R, t, tz):
    """Object labels on the stride grid (see the module docstring), their base-frame points."""
    s = p.segment_stride_px
    d = dep.raw[::s, ::s].astype(np.float64)
    gh, gw = d.shape
    vv, uu = _grid(gh, gw, s)
    valid = np.isfinite(d)
    P = backproject(dep.K, uu, vv, np.where(valid, d, 0.0)) @ R.T
    for k in range(3):  # + t, a column at a time (the same additions, faster than broadcasting)
        np.add(P[..., k], t[k], out=P[..., k])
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

    # the surface under the finger and palm grids and at the centres, sampled in one pass
    fu, fv = _pix(dep.K, fp, dep.h, dep.w)
    pu, pv = _pix(dep.K, pp, dep.h, dep.w)
    zf, zp, zs = dep.samples((fu, fv), (pu, pv), (g.iu, g.iv))

    def clearance(pts, iu, iv, z):
        return (pts - backproject(dep.K, iu, iv, z)) @ rz

    cf = clearance(fp, fu, fv, zf)  # (C, 2, 15)
    per_finger = cf.min(axis=2)
    out["r_clearance_min"] = per_finger.min(axis=1)
    out["r_clearance_max"] = per_finger.max(axis=1)
    out["r_clearance_mean"] = cf.mean(axis=(1, 2))
    out["r_palm_clearance"] = clearance(pp, pu, pv, zp).min(axis=1)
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
    fg = np.flatnonzero(flat_lab > 0)  # each object's points in pixel order
    order = fg[np.argsort(flat_lab[fg], kind="stable")]
    ids, starts = np.unique(flat_lab[order], return_index=True)
    ends = np.append(starts[1:], len(order))
    qpts = np.concatenate([cb[:, :2], fb[:, 0, :2], fb[:, 1, :2]])
    for k, s0, s1 in zip(ids, starts, ends):
        if k <= 0:
            continue
        # an unbalanced tree builds faster; the nearest distance (an exact search) is the same
        tree = cKDTree(flat_xy[order[s0:s1]], balanced_tree=False, compact_nodes=False)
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
    ps = backproject(dep.K, g.iu, g.iv, zs)
    out["r_surface_height"] = ps @ rz + t[2] - tz
    out["r_tip_height"] = tipb[:, 2] - tz
    out["r_reach"] = np.linalg.norm(cb, axis=1)
    out["r_reach_xy"] = np.linalg.norm(cb[:, :2], axis=1)
    return out


# -- public ------------------------------------------------------------------------------------
#: registry column indices of each group
_GROUP_COLS = {g: np.array([j for j, d in enumerate(REGISTRY) if d.group == g], dtype=np.int64)
               for g in GROUPS}


class _Evaluator:
    """The candidates of one frame, ready to be evaluated on that frame or on perturbed copies
    of it (same pixels, same camera-frame geometry; METHODS B4): the candidate geometry and the
    region of interest are computed once (the ``geometry`` preparation).

    :meth:`evaluate` computes the requested groups on a frame's colour / depth /
    ``cam_to_base`` (each group reads only what the module docstring says), with the shared
    preparations passed in (reused) or built (and returned)."""

    def __init__(self, frame: Frame, candidates: pa.Table, params: DescriptorParams,
                 gripper: GripperSpec):
        t0 = time.perf_counter()
        self.geo = _geometry(frame, candidates, params, gripper)
        self.roi = _roi(frame, self.geo, params, gripper)
        self.geometry_seconds = time.perf_counter() - t0
        self.params, self.gripper = params, gripper
        self.C = candidates.num_rows

    def color(self, frame: Frame) -> "_Color":
        return _Color(frame.color, self.roi, self.geo)

    def depth(self, frame: Frame) -> "_Depth":
        return _Depth(frame, self.params, self.roi, self.geo)

    def evaluate(self, frame: Frame, groups=GROUPS, *, col=None, dep=None, out=None):
        """Values of ``groups`` on ``frame``, written into ``out`` (float32 (C, D), registry
        order; the other groups' columns are left as they are).

        Returns ``(out, own_seconds, prep_seconds, col, dep)``; a preparation built here is
        timed in ``prep_seconds`` (``color`` / ``depth``), a reused one is not."""
        clock = time.perf_counter
        geo, p = self.geo, self.params
        prep, own = {}, {}
        if "a" in groups and col is None:
            t0 = clock()
            col = self.color(frame)
            prep["color"] = clock() - t0
        if any(g in groups for g in "dgqr") and dep is None:
            t0 = clock()
            dep = self.depth(frame)
            prep["depth"] = clock() - t0
        fns = {"a": lambda: _group_a(col, geo),
               "d": lambda: _group_d(dep, geo, p),
               "g": lambda: _group_g(dep, geo, p),
               "q": lambda: _group_q(frame, dep, geo, p),
               "r": lambda: _group_r(frame, dep, geo, p, self.gripper)}
        if out is None:
            out = np.zeros((self.C, len(REGISTRY)), dtype=np.float32)
        for name in GROUPS:
            if name not in groups:
                continue
            t0 = clock()
            vals = fns[name]()
            own[name] = clock() - t0
            cols = _GROUP_COLS[name]
            if len(vals) != len(cols):
                raise AssertionError(f"group {name}: computed {len(vals)} descriptors, the "
                                     f"registry has {len(cols)}")
            block = np.empty((self.C, len(cols)), dtype=np.float64)
            for k, j in enumerate(cols):
                block[:, k] = vals[REGISTRY[j].name]
            out[:, cols] = np.where(np.isfinite(block), block, 0.0).astype(np.float32)
        return out, own, prep, col, dep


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
    ev = _Evaluator(frame, candidates, params, gripper)
    values, own, prep, _, _ = ev.evaluate(frame)
    prep = {"geometry": ev.geometry_seconds, "color": prep["color"], "depth": prep["depth"]}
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
