"""Confidence-weighted descriptors of grasp candidates (METHODS H3).

Inputs beside the frame and its candidates come from a depth-completion stage: the completed
depth ``d̂`` (camera z, m; no NaN inside the workspace), a per-pixel depth confidence
``c ∈ [0, 1]`` and the ``filled`` mask (pixels whose depth was completed, not measured). The
registry is :data:`graspforge.schemas.confidence_descriptors.CONFIDENCE_REGISTRY`; three groups:

- **w** a subset of the depth-derived groups d, g, q of :mod:`.descriptors` on ``d̂`` with the
  per-pixel weight ``ω = c`` (in place of the binary valid mask);
- **f** the same code on ``d̂`` with ``ω = 1`` (completion without confidence). w and f run
  through one implementation (:class:`_Weighted`): with ``c ≡ 1`` they are equal bit for bit;
- **c** cues read from ``c`` and ``filled`` only.

Conventions (window, sample and contact geometry are those of :mod:`.descriptors`, whose
private helpers ``_geometry``, ``_roi``, ``_Integral``, ``_first_true``, ``_run_extent`` and
``_angle`` are used here):

- **Weights.** ``ω = c`` (w) or ``1`` (f) where ``d̂`` is finite, ``0`` where it is NaN;
  NaN confidence counts as 0 and ``c`` is clipped to ``[0, 1]``.
- **Window statistics** (integral images over the candidates' region of interest of ω, ωX, ωY,
  ωZ, ωXX, ωXY, ωXZ, ωYY, ωYZ, ωZZ of the back-projected points, centred on the region's
  weighted mean point, and of the count of pixels with ``ω > 0``): weighted mean, weighted
  standard deviation of z, weighted PCA plane fit (weighted covariance; normal = least
  eigenvector toward the camera; residual = sqrt of the least eigenvalue; curvature = least /
  sum). A window statistic needs ``Σω ≥ min_weight`` (pixel equivalents) and at least
  ``min_plane_points`` pixels with ``ω > 0`` (2 for the std); otherwise the fallback of
  :mod:`.descriptors`: std 0, normal ``(0, 0, −1)``, residual 0, curvature 0.
- **Depth samples** (closing line, extent line; the centre is the closing line's middle
  sample) read ``d̂`` at the sample pixel, in w and f alike, with the pixel's weight ``q = ω``
  (w: ``c``, f: 1). Where ``d̂`` is NaN (outside the workspace) the sample takes the hole
  filling of :mod:`.descriptors` with weights: the weighted mean depth of the smallest window
  of radius 2, 4, 8, 16, 32, 64 px holding a pixel with ``ω > 0`` and ``Σω ≥
  min_sample_weight``, else the region's weighted mean depth (1 m without any weight); its
  weight is 0. (In f this is exactly the hole filling of :mod:`.descriptors` on ``d̂``.)
- **Line profile** (d): jaw jumps are profile end minus profile centre (camera z); the line
  std is the q-weighted std of the profile, the profile symmetry the ``q(s)·q(−s)``-weighted
  mean of ``|z(s) − z(−s)|`` (plain means when the weights sum to under 1e-9); the line jump
  the largest step of the profile.
- **Contacts** (q): as in :mod:`.descriptors`, on the profile's back-projected points: moving
  inward from each jaw end, the first sample above the grasp-centre level along the approach;
  the normal is the weighted plane fit of radius
  :data:`~graspforge.schemas.confidence_descriptors.CONTACT_RADIUS_PX` at the contact pixel.
  Without a contact on a side: the line's middle sample, angle π/2, opposition π.
- **Extent** (q): always the depth segmentation (masks are not read, so w and f read only
  ``d̂`` and ω): the run of extent-line samples, containing the middle one, whose profile
  surface lies less than ``seg_tolerance_m`` below the centre's surface along the approach;
  saturates at ``2 · extent_half_m``.
- **Cues** (c): jaw windows are the radius-``jaw_radius_px`` squares at the two jaw-end pixels
  (clipped to the image); centre windows those of :data:`~graspforge.schemas.descriptors.
  RADII_PX`; line samples the closing line's ``line_samples`` pixels (nearest pixel).
- No output is NaN; as a last guard any non-finite value is written as 0.

Timing: ``seconds[g]`` is group g's stand-alone wall time (``time.perf_counter``): its own
work (w and f include building their integral images) plus the shared candidate geometry.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
import pyarrow as pa

from graspforge.schemas.confidence_descriptors import (CONFIDENCE_GROUPS, CONFIDENCE_REGISTRY,
                                                       CONTACT_RADIUS_PX)
from graspforge.schemas.descriptors import RADII_PX
from graspforge.stages.common.gripper import FRANKA_PANDA, GripperSpec
from graspforge.stages.common.tables import table
from graspforge.stages.scene.candidates import backproject, project
from graspforge.stages.scene.descriptors import (_FILL_RADII, DescriptorParams, _angle, _first_true, _run_extent,
                                                 _geometry, _Integral, _roi)
from graspforge.stages.scene.rgbd import Frame

__all__ = ["ConfidenceDescriptorParams", "compute_confidence_descriptors",
           "confidence_descriptor_table"]

_GROUP_ORDER = tuple(CONFIDENCE_GROUPS)  # w, f, c


@dataclass(frozen=True)
class ConfidenceDescriptorParams:
    """Parameters of :func:`compute_confidence_descriptors` (window radii of the multi-scale
    descriptors are fixed by the registry; the shared ones default as in
    :class:`~graspforge.stages.scene.descriptors.DescriptorParams`).

    Attributes
    ----------
    line_samples : int
        Samples along the closing line (odd).
    extent_half_m : float
        Half-length of the extent line, m.
    extent_samples : int
        Samples along the extent line (odd).
    seg_tolerance_m : float
        Depth-segmentation tolerance of the extent, m.
    min_plane_points : int
        Fewest pixels with positive weight for a plane fit.
    min_weight : float
        Least weight sum (pixel equivalents) of a window statistic (std, plane fit).
    min_sample_weight : float
        Least weight sum of a hole-filling window (below it: the next larger window).
    jaw_radius_px : int
        Radius of the cue group's jaw-end windows, px.
    """

    line_samples: int = 41
    extent_half_m: float = 0.06
    extent_samples: int = 49
    seg_tolerance_m: float = 0.015
    min_plane_points: int = 6
    min_weight: float = 1.0
    min_sample_weight: float = 1e-3
    jaw_radius_px: int = 4

    def __post_init__(self) -> None:
        self.descriptor_params()  # validates the shared fields
        for f, hi in (("jaw_radius_px", 32),):
            v = getattr(self, f)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or not 0 <= v <= hi:
                raise ValueError(f"{f} must be an integer in [0, {hi}], got {v!r}")
        for f in ("min_weight", "min_sample_weight"):
            v = getattr(self, f)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"{f} must be positive, got {v!r}")
            object.__setattr__(self, f, float(v))

    def descriptor_params(self) -> DescriptorParams:
        """The :class:`DescriptorParams` of the shared geometry (closing line, region)."""
        return DescriptorParams(line_samples=self.line_samples, extent_half_m=self.extent_half_m,
                                extent_samples=self.extent_samples,
                                seg_tolerance_m=self.seg_tolerance_m,
                                min_plane_points=self.min_plane_points)


# -- weighted integral images ------------------------------------------------------------------
# channels: 0 ω, 1 ωZ, 2 ωZZ, 3 ωX, 4 ωY, 5 ωXX, 6 ωXY, 7 ωXZ, 8 ωYY, 9 ωYZ (centred on
# p0);
# blocks: (ω, ωZ) for samples | ωZZ for the std | the rest for plane fits
_BLOCKS = ((0, 2), (2, 3), (3, 10))


class _Weighted:
    """Weighted integral images of one weight map on the completed depth (see the module
    docstring), over the region of interest ``roi``."""

    def __init__(self, K, depth, weight, roi, p: ConfidenceDescriptorParams):
        h, w = depth.shape
        self.K, self.h, self.w, self.p = K, h, w, p
        self.depth, self.weight = depth, weight
        v0, v1, u0, u1 = roi
        vv, uu = np.arange(v0, v1)[:, None], np.arange(u0, u1)[None, :]
        d = np.asarray(depth[v0:v1, u0:u1], dtype=np.float64)
        fin = np.isfinite(d)
        m = np.where(fin, np.asarray(weight[v0:v1, u0:u1], dtype=np.float64), 0.0)
        z = np.where(fin, d, 0.0)
        planes = ((uu - K[0, 2]) * z / K[0, 0], (vv - K[1, 2]) * z / K[1, 1], z)
        tot = float(m.sum())
        if tot > 0:
            self.p0 = np.array([float(np.einsum("hw,hw->", P, m)) / tot for P in planes])
        else:
            self.p0 = np.array([0.0, 0.0, float(d[fin].mean()) if fin.any() else 1.0])
        self.F = F = _Integral(10, roi, (h, w), blocks=_BLOCKS)
        pl = F.planes
        xc, yc, zc = (np.subtract(planes[k], self.p0[k]) for k in range(3))
        wx, wy, wz = m * xc, m * yc, m * zc
        pl[:, 0] = m
        pl[:, 1] = wz
        np.multiply(wz, zc, out=pl[:, 2])
        pl[:, 3] = wx
        pl[:, 4] = wy
        np.multiply(wx, xc, out=pl[:, 5])
        np.multiply(wx, yc, out=pl[:, 6])
        np.multiply(wx, zc, out=pl[:, 7])
        np.multiply(wy, yc, out=pl[:, 8])
        np.multiply(wy, zc, out=pl[:, 9])
        F.accumulate()
        self.N = N = _Integral(1, roi, (h, w), dtype=np.int32)
        N.planes[:, 0] = m > 0
        N.accumulate(rows=True)

    def sample(self, iu, iv):
        """Depth samples at integer pixels (any shape): ``(z, q)`` (module docstring)."""
        p = self.p
        z = self.depth[iv, iu].astype(np.float64)
        q = self.weight[iv, iu]
        bad = ~np.isfinite(z)
        if bad.any():
            bu, bv = iu[bad], iv[bad]
            fill = np.full(bu.shape, np.nan)
            for r in _FILL_RADII:
                todo = np.isnan(fill)
                if not todo.any():
                    break
                (fw, fz), _ = self.F.box(bu[todo], bv[todo], r, slice(0, 2), blocks=(0,))
                fn, _ = self.N.box(bu[todo], bv[todo], r, 0)
                good = (fn > 0) & (fw >= p.min_sample_weight)
                fill[todo] = np.where(good, fz / np.where(good, fw, 1.0) + self.p0[2], np.nan)
            fill[np.isnan(fill)] = self.p0[2]
            z[bad] = fill
            q = np.where(bad, 0.0, q)
        return z, q

    def std(self, iu, iv, r):
        """Weighted std of z in the windows (radius ``r``: int or per pixel)."""
        s, _ = self.F.box(iu, iv, r, slice(0, 3), blocks=(0, 1))
        n, _ = self.N.box(iu, iv, r, 0)
        ok = (n >= 2) & (s[0] >= self.p.min_weight)
        ws = np.where(ok, s[0], 1.0)
        mz = s[1] / ws
        return np.where(ok, np.sqrt(np.maximum(s[2] / ws - mz * mz, 0.0)), 0.0)

    def plane(self, iu, iv, r):
        """Weighted PCA plane fit of the windows: ``(normal (M, 3), residual, curvature, ok)``."""
        s, _ = self.F.box(iu, iv, r)
        n, _ = self.N.box(iu, iv, r, 0)
        sw = s[0]
        ok = (n >= self.p.min_plane_points) & (sw >= self.p.min_weight)
        ws = np.where(ok, sw, 1.0)
        mz, mx, my = s[1] / ws, s[3] / ws, s[4] / ws
        szz, sxx, sxy, sxz, syy, syz = (s[k] / ws for k in (2, 5, 6, 7, 8, 9))
        cov = np.empty((len(sw), 3, 3))
        cov[:, 0, 0] = sxx - mx * mx
        cov[:, 0, 1] = cov[:, 1, 0] = sxy - mx * my
        cov[:, 0, 2] = cov[:, 2, 0] = sxz - mx * mz
        cov[:, 1, 1] = syy - my * my
        cov[:, 1, 2] = cov[:, 2, 1] = syz - my * mz
        cov[:, 2, 2] = szz - mz * mz
        cov[~ok] = np.eye(3)
        lam, vec = np.linalg.eigh(cov)
        lam = np.maximum(lam, 0.0)
        nrm = vec[:, :, 0]
        cen = np.stack([mx, my, mz], axis=1) + self.p0
        flip = np.einsum("ij,ij->i", nrm, cen) > 0
        nrm = np.where(flip[:, None], -nrm, nrm)
        tot = lam.sum(axis=1)
        curv = np.where(tot > 0, lam[:, 0] / np.where(tot > 0, tot, 1.0), 0.0)
        nrm = np.where(ok[:, None], nrm, np.array([0.0, 0.0, -1.0]))
        return nrm, np.where(ok, np.sqrt(lam[:, 0]), 0.0), np.where(ok, curv, 0.0), ok


def _wmean(x, q, axis=1):
    """q-weighted mean along ``axis`` (the plain mean where the weights sum to under 1e-9)."""
    sq = q.sum(axis=axis)
    ok = sq >= 1e-9
    return np.where(ok, (q * x).sum(axis=axis) / np.where(ok, sq, 1.0), x.mean(axis=axis))


def _group_wf(prefix: str, K, depth, weight, roi, g, p: ConfidenceDescriptorParams):
    """The w / f descriptors (``prefix`` = group letter) for one weight map."""
    W = _Weighted(K, depth, weight, roi, p)
    out = {}
    C, S = len(g.iu), p.line_samples
    mid = S // 2
    # extent-line pixels (projected; off-image samples are outside the object)
    E = p.extent_samples
    se = np.linspace(-p.extent_half_m, p.extent_half_m, E)
    eline = g.c[:, None, :] + se[None, :, None] * g.x[:, None, :]
    eu, ev = project(K, eline)
    on = (eu > -0.5) & (eu < W.w - 0.5) & (ev > -0.5) & (ev < W.h - 0.5)
    xu = np.clip(np.rint(np.nan_to_num(eu)), 0, W.w - 1).astype(np.int64)
    xv = np.clip(np.rint(np.nan_to_num(ev)), 0, W.h - 1).astype(np.int64)
    # closing-line and extent-line samples in one pass
    z, q = W.sample(np.concatenate([g.line_u, xu], axis=1), np.concatenate([g.line_v, xv], axis=1))
    zl, ql, ze = z[:, :S], q[:, :S], z[:, S:]
    zc = zl[:, mid]
    rel = zl - zc[:, None]
    j1, j2 = rel[:, 0], rel[:, -1]
    out["jaw_jump_min"] = np.minimum(j1, j2)
    out["jaw_jump_max"] = np.maximum(j1, j2)
    out["jaw_asymmetry"] = np.abs(j1 - j2)
    qs = ql[:, :mid] * ql[:, ::-1][:, :mid]
    out["profile_symmetry"] = _wmean(np.abs(rel[:, :mid] - rel[:, ::-1][:, :mid]), qs)
    out["line_jump_max"] = np.abs(np.diff(zl, axis=1)).max(axis=1)
    mean = _wmean(zl, ql)
    out["line_std"] = np.sqrt(np.maximum(_wmean((zl - mean[:, None]) ** 2, ql), 0.0))
    # centre windows: std and plane fits at every radius in one read
    R = len(RADII_PX)
    iu, iv = np.tile(g.iu, R), np.tile(g.iv, R)
    rr = np.repeat(np.asarray(RADII_PX, dtype=np.int64), C)
    sd = W.std(iu, iv, rr)
    nrm, res, curv, _ = W.plane(iu, iv, rr)
    normals = {}
    for k, r in enumerate(RADII_PX):
        sl = slice(k * C, (k + 1) * C)
        out[f"depth_std_r{r}"] = sd[sl]
    for k, r in enumerate(RADII_PX):
        sl = slice(k * C, (k + 1) * C)
        normals[r] = nrm[sl]
        out[f"tilt_r{r}"] = _angle(-np.einsum("ij,ij->i", nrm[sl], g.a))
    for k, r in enumerate(RADII_PX):
        out[f"residual_r{r}"] = res[k * C:(k + 1) * C]
    for k, r in enumerate(RADII_PX):
        out[f"curvature_r{r}"] = curv[k * C:(k + 1) * C]
    out["normal_spread"] = _angle(np.einsum("ij,ij->i", normals[min(RADII_PX)],
                                            normals[max(RADII_PX)]))
    # contacts on the profile
    Q = backproject(K, g.line_u, g.line_v, zl)  # (C, S, 3)
    hgt = np.einsum("csk,ck->cs", g.c[:, None, :] - Q, g.a)
    i1, f1 = _first_true(hgt[:, :mid + 1] > 0)
    i2r, f2 = _first_true(hgt[:, ::-1][:, :mid + 1] > 0)
    i1 = np.where(f1, i1, mid)
    i2 = np.where(f2, S - 1 - i2r, mid)
    rows = np.arange(C)
    cu = np.concatenate([g.line_u[rows, i1], g.line_u[rows, i2]])
    cv = np.concatenate([g.line_v[rows, i1], g.line_v[rows, i2]])
    n, _, _, _ = W.plane(cu, cv, CONTACT_RADIUS_PX)
    n1, n2 = n[:C], n[C:]
    a1 = np.where(f1, _angle(np.abs(np.einsum("ij,ij->i", n1, g.x))), np.pi / 2)
    a2 = np.where(f2, _angle(np.abs(np.einsum("ij,ij->i", n2, g.x))), np.pi / 2)
    out["angle_min"] = np.minimum(a1, a2)
    out["angle_max"] = np.maximum(a1, a2)
    out["opposition"] = np.where(f1 & f2, _angle(-np.einsum("ij,ij->i", n1, n2)), np.pi)
    width = np.linalg.norm(Q[rows, i2] - Q[rows, i1], axis=1)
    out["contact_width"] = width
    out["width_ratio"] = width / g.opening
    # extent (depth segmentation of the profile)
    Qe = backproject(K, xu, xv, ze)
    below = np.einsum("csk,ck->cs", Qe - Q[:, mid][:, None, :], g.a)
    inside = on & (below < p.seg_tolerance_m)
    extent = _run_extent(inside, p.extent_half_m)
    out["extent_ratio"] = extent / g.opening
    return {f"{prefix}_{k}": v for k, v in out.items()}


def _group_c(conf, filled, roi, g, p: ConfidenceDescriptorParams):
    h, w = conf.shape
    out = {}
    v0, v1, u0, u1 = roi
    I = _Integral(1, roi, (h, w))
    I.planes[:, 0] = conf[v0:v1, u0:u1]
    I.accumulate()
    # jaw windows: means from the integral image, minima from the gathered window pixels
    r = p.jaw_radius_px
    sj, cnt = I.box(g.jaw_u, g.jaw_v, r, 0)  # (C, 2)
    jm = sj / cnt
    off = np.arange(-r, r + 1)
    wu = np.clip(g.jaw_u[..., None, None] + off[None, None, None, :], 0, w - 1)
    wv = np.clip(g.jaw_v[..., None, None] + off[None, None, :, None], 0, h - 1)
    jmin = conf[wv, wu].reshape(len(g.iu), 2, -1).min(axis=2)
    out["c_jaw_conf_mean_min"] = jm.min(axis=1)
    out["c_jaw_conf_mean_max"] = jm.max(axis=1)
    out["c_jaw_conf_min_min"] = jmin.min(axis=1)
    out["c_jaw_conf_min_max"] = jmin.max(axis=1)
    out["c_line_filled_share"] = filled[g.line_v, g.line_u].mean(axis=1)
    cl = conf[g.line_v, g.line_u]
    out["c_line_conf_mean"] = cl.mean(axis=1)
    out["c_line_conf_min"] = cl.min(axis=1)
    C, R = len(g.iu), len(RADII_PX)
    rr = np.repeat(np.asarray(RADII_PX, dtype=np.int64), C)
    s, cnt = I.box(np.tile(g.iu, R), np.tile(g.iv, R), rr, 0)
    unc = 1.0 - s / cnt
    for k, rad in enumerate(RADII_PX):
        out[f"c_uncertainty_r{rad}"] = unc[k * C:(k + 1) * C]
    return out


_DEFAULT_PARAMS = ConfidenceDescriptorParams()


# -- public ------------------------------------------------------------------------------------
def _columns(groups) -> np.ndarray:
    return np.array([j for j, d in enumerate(CONFIDENCE_REGISTRY) if d.group in groups],
                    dtype=np.int64)


def _check_groups(groups) -> tuple[str, ...]:
    groups = tuple(groups)
    bad = [x for x in groups if x not in CONFIDENCE_GROUPS]
    if bad:
        raise ValueError(f"unknown confidence-descriptor groups {bad}; known: "
                         f"{list(CONFIDENCE_GROUPS)}")
    return tuple(x for x in _GROUP_ORDER if x in groups)


def compute_confidence_descriptors(frame: Frame, candidates: pa.Table, depth_completed, confidence,
                                   filled, *,
                                   params: ConfidenceDescriptorParams = _DEFAULT_PARAMS,
                                   gripper: GripperSpec = FRANKA_PANDA,
                                   groups=("w", "f", "c")) -> tuple[np.ndarray, dict[str, float]]:
    """The confidence descriptors of a frame's candidates (see the module docstring).

    Parameters
    ----------
    frame : Frame
        Its ``K`` and shape are read (its own ``depth`` is not: ``depth_completed`` replaces it).
    candidates : pyarrow.Table
        CANDIDATES rows of this frame (C rows).
    depth_completed : float (H, W)
        Completed depth ``d̂``, camera z, m (NaN allowed outside the workspace).
    confidence : float (H, W)
        Per-pixel depth confidence in ``[0, 1]`` (NaN → 0, clipped).
    filled : bool (H, W)
        Pixels whose depth the completion filled in.
    params : ConfidenceDescriptorParams
    gripper : GripperSpec
        Sizes the region of interest (as :func:`~graspforge.stages.scene.descriptors.
        compute_descriptors`).
    groups : iterable of str
        Subset of ``"w"``, ``"f"``, ``"c"``; the columns come in registry order.

    Returns
    -------
    values : float32 (C, D)
        ``D`` = the registry's descriptors of ``groups``, in registry order, all finite.
    seconds : dict
        group -> stand-alone wall time, s (own work + the shared candidate geometry).
    """
    groups = _check_groups(groups)
    shape = tuple(frame.shape)
    d = np.asarray(depth_completed)
    c = np.asarray(confidence)
    fl = np.asarray(filled)
    for name, a in (("depth_completed", d), ("confidence", c), ("filled", fl)):
        if a.shape != shape:
            raise ValueError(f"{name} must have the frame's shape {shape}, got {a.shape}")
    cols = _columns(groups)
    C = candidates.num_rows
    if C == 0:
        return np.zeros((0, len(cols)), dtype=np.float32), {x: 0.0 for x in groups}
    clock = time.perf_counter
    t0 = clock()
    dp = params.descriptor_params()
    geo = _geometry(frame, candidates, dp, gripper)
    roi = _roi(frame, geo, dp, gripper)
    K = np.asarray(frame.K, dtype=np.float64)
    t_geo = clock() - t0
    conf = None
    vals: dict[str, np.ndarray] = {}
    seconds: dict[str, float] = {}
    for grp in groups:
        t0 = clock()
        if grp in "wc" and conf is None:
            conf = np.clip(np.nan_to_num(np.asarray(c, dtype=np.float64), nan=0.0), 0.0, 1.0)
        if grp == "w":
            vals.update(_group_wf("w", K, d, conf, roi, geo, params))
        elif grp == "f":
            vals.update(_group_wf("f", K, d, np.ones(shape), roi, geo, params))
        else:
            vals.update(_group_c(conf, fl.astype(bool), roi, geo, params))
        seconds[grp] = clock() - t0 + t_geo
    block = np.empty((C, len(cols)), dtype=np.float64)
    for k, j in enumerate(cols):
        block[:, k] = vals[CONFIDENCE_REGISTRY[j].name]
    if len(vals) != len(cols):
        raise AssertionError(f"computed {len(vals)} descriptors, the registry has {len(cols)}")
    return np.where(np.isfinite(block), block, 0.0).astype(np.float32), seconds


def confidence_descriptor_schema(groups=("w", "f", "c")) -> pa.Schema:
    """``candidate_id`` (int64), ``frame_id`` (string), one float32 column per descriptor."""
    groups = _check_groups(groups)
    return pa.schema([("candidate_id", pa.int64()), ("frame_id", pa.string())]
                     + [(CONFIDENCE_REGISTRY[j].name, pa.float32()) for j in _columns(groups)])


def confidence_descriptor_table(candidates: pa.Table, values: np.ndarray,
                                groups=("w", "f", "c")) -> pa.Table:
    """Rows ``candidate_id``, ``frame_id``, then one float32 column per descriptor of
    ``groups`` (registry order), from :func:`compute_confidence_descriptors`'s values."""
    schema = confidence_descriptor_schema(groups)
    values = np.asarray(values, dtype=np.float32)
    D = len(schema) - 2
    if values.shape != (candidates.num_rows, D):
        raise ValueError(f"values must be (C={candidates.num_rows}, D={D}), got {values.shape}")
    cols = {"candidate_id": candidates.column("candidate_id"),
            "frame_id": candidates.column("frame_id")}
    for k, f in enumerate(schema.names[2:]):
        cols[f] = pa.array(np.ascontiguousarray(values[:, k]), type=pa.float32())
    return table(cols, schema)
