"""Depth completion with variance (METHODS H2): fill invalid depth, predict σ and a confidence.

:func:`complete_depth` takes one depth image (camera z in metres, ``(H, W)`` float32/float64,
NaN or ``<= 0`` = invalid) and returns a :class:`Completion`: the completed depth ``d̂``
(float32 ``(H, W)``, m), a per-pixel σ (float32 ``(H, W)``, m), the confidence
``c = exp(−(σ/τ_d)²)·exp(−|d − d̂_loo|/τ_d)`` (float32 ``(H, W)`` in [0, 1]; τ_d = 5 mm; the
second factor is dropped where d is missing, :func:`confidence_from`) and the ``filled`` mask.
Pure numpy/scipy, no per-pixel Python loop, deterministic; built for real sensors (patchy
depth on transparent objects, valid pixels that see through to the table behind).

Design (all windows are box windows run as separable ``scipy.ndimage`` filters):

1. **Robust leave-one-out estimate at valid pixels**: in a ``(2·loo_radius+1)²`` window the
   valid depths are split at their local mean into a *near* and a *far* cluster (count, sum,
   sum of squares per cluster: 6 box filters; the centre pixel is removed from its own cluster,
   so the estimate is leave-one-out). When the clusters are apart by more than
   ``max(bimodal_gap_m, bimodal_gap_k·σ_sensor(z))`` the window is a mixture: a *far* pixel
   keeps its own cluster only where the far cluster holds at least ``far_majority`` of the
   window (the far side of a real step edge always does), otherwise it is taken as see-through
   and compared with the near cluster; a *near* pixel keeps its own cluster unless that holds
   less than ``near_min_frac`` (flying pixels, spikes). Otherwise the LOO mean of all valid
   neighbours. ``d̂_loo`` = the chosen cluster's mean; ``s`` = its spread (std). Zeroth order on
   purpose: a smooth detrending field was tried and smears step edges (it is not linear across
   an edge), which cost more confidence at every object border than the tilt inflation of ``s``
   costs on slanted surfaces (about 1.5× σ at 35° tilt). Where
   ``|d − d̂_loo| <= agree_k·√(σ_sensor² + s²)`` the measured depth is kept (``d̂ = d``), else
   ``d̂ = d̂_loo`` and the pixel does not support the hole fill.
2. **Hole fill** by a first-order normalized-convolution pyramid in *inverse depth*: the plane
   ``n·p + δ = 0`` seen through a pinhole has ``1/z`` exactly linear in the pixel coordinates,
   so a local weighted least-squares plane ``1/z = a + b·u + c·v`` is exact on planes whatever
   the hole layout. The 10 moments (Σw, Σwu, Σwv, Σwu², Σwuv, Σwv², Σwq, Σwuq, Σwvq, Σwq²,
   q = 1/z, w = valid ∧ agreeing, so see-through pixels do not feed the fill) are sum-pooled
   into 4 × 4-px cells and then 2 × 2 up to ``levels`` levels (exact moments of bigger blocks);
   every level fits a 3 × 3-cell box, and coarse-to-fine a cell keeps its own fit when it has
   ≥ ``min_fit_samples`` samples spread in 2-D and a leverage ``(1 + Mahalanobis²)/n <=
   max_leverage`` at its centre (no extrapolation from one side of a hole), else the bilinearly
   upsampled parameters of the coarser level (the whole-image plane above the top). Parameters
   are in absolute pixel coordinates, so blending them is still exact on a plane. A hole pixel
   gets ``1/(a + b u + c v)`` from the bilinearly read level-2 parameters. Edge-aware
   fallback: where the fit's RMS residual exceeds ``max(mix_sigma_m, 3·σ_sensor)`` (the window straddles a step
   edge, a plane would blend box top and table) the pixel takes the mean depth of the nearest
   supported 4 × 4 cell instead (nearest surface at 4-px resolution), keeping the large σ.
3. **σ**. Valid pixels: ``σ² = σ_sensor(z)² + s² + (density_weight_m·h)²`` with ``h`` the invalid
   share of a ``(2·density_radius+1)²`` window (valid pixels amid many holes — transparent
   objects — are less trustworthy). Filled pixels: ``σ² = σ_sensor(d̂)² + σ_fit² +
   (hole_sigma_per_px·dist·d̂)²`` with σ_fit the RMS residual of the fitted plane (converted
   from inverse depth, ``δz = z²·δq``) and ``dist`` the distance in pixels to the nearest
   supporting pixel (distance transform on 4 × 4 cells, at least 1): σ grows inside big holes.
   ``σ_sensor(z) = noise_a + noise_b·z²`` (the renderer's model).
4. ``c`` by :func:`confidence_from` with residual ``d − d̂_loo`` at valid pixels and NaN
   (second factor dropped) at filled ones. Invalid pixels outside ``region``: ``d̂ = σ = NaN``,
   ``c = 0``, ``filled = False``. Valid pixels outside the region are scored like any other
   and support the fill.

Guarantees checked by ``tests/test_depth_completion.py`` (640 × 480, f = 600 px, noise-free
unless said): a tilted plane (35°, 0.60–1.26 m) with disc holes up to 40 px radius, one cut by
the image corner, and 2 % single-pixel holes: filled depth within 0.05 mm of the truth (measured
0.0001 mm); the same with sensor noise: median fill error < 0.5 mm, max < 3 mm (measured 0.10 /
1.7 mm); a sphere cap (R 10 cm, top at 0.65 m) on a plane, holes of 8–20 px radius on the cap:
max error ≤ 4 mm, mean ≤ 1.5 mm (measured 2.6 / 1.0 mm; a first-order fill cuts the chord, so
it errs away from the camera); holes straddling a 6 cm step edge: max error ≤ 6 mm (measured
4.1 mm, where a plane blend would be off by up to 3 cm); σ at the centre of a 40 px hole more
than twice σ 1 px inside its rim; planted see-through pixels (box top with 30 % holes, 25 %
table depth, the rest 3× noise): ROC-AUC of 1 − c ≥ 0.95 against all clean valid pixels and
≥ 0.9 against the clean pixels of the same patch (measured 0.997 / 0.990); a cluster of valid
pixels 3 cm too far amid 40 % holes on a noisy plane: AUC ≥ 0.95 (measured 0.999). The
valid-pixel stage runs in blocks of ``_STRIP`` rows with a halo (cache-sized; the result does
not depend on the block size). Cost: see
``bench/bench_depth_completion.py`` (a 640 × 480 frame is about 7 × 640 × 480 box filters, one
pass of per-pixel arithmetic and a pyramid on quarter-size images).
"""
from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np
from scipy import ndimage as ndi

__all__ = ["CompletionParams", "Completion", "complete_depth", "confidence_from"]

_COORD_SCALE = 64.0  # pixel coordinates are divided by this in the moment sums (conditioning)
_CELL = 4  # hole-distance cells (the level-2 cells of the fill pyramid), pixels


@dataclass(frozen=True)
class CompletionParams:
    """Parameters of :func:`complete_depth` (lengths in metres, windows in pixels).

    Attributes
    ----------
    enabled : bool
        Read by the ``frames`` stage: off, it stores NaN maps and zero confidence without
        calling :func:`complete_depth`.
    tau_d_m : float
        τ_d of the confidence formula, m (> 0).
    noise_a, noise_b : float
        Sensor noise ``σ_sensor(z) = noise_a + noise_b·z²`` (m, 1/m), >= 0.
    loo_radius : int
        Half-width of the leave-one-out window at valid pixels (>= 1).
    density_radius : int
        Half-width of the window of the invalid share ``h`` (>= 1); equal to ``loo_radius``
        (the default) it reuses that window's count and costs no extra filter.
    density_weight_m : float
        σ added (in quadrature) per unit of invalid share around a valid pixel, m (>= 0).
    hole_sigma_per_px : float
        σ added per pixel of distance to supporting data at z = 1 m (scales with z), m (>= 0).
    bimodal_gap_m, bimodal_gap_k : float
        Near and far clusters count as two surfaces when their means are apart by more than
        ``max(bimodal_gap_m, bimodal_gap_k·σ_sensor(z))`` (> 0).
    far_majority : float
        A far pixel in a mixture keeps its cluster only if that holds this share (0, 1].
    near_min_frac : float
        A near pixel in a mixture keeps its cluster only if that holds this share [0, 1).
    agree_k : float
        The measured depth is kept where ``|d − d̂_loo| <= agree_k·σ_local`` (> 0).
    min_fit_samples : int
        Fewest samples of a plane fit in the hole-fill pyramid (>= 3).
    max_leverage : float
        A cell keeps its own fit only where the leverage of its centre,
        ``(1 + Mahalanobis²(centre; samples))/n``, is at most this (0, 1]: a fit seen from one
        side of a hole (few samples, far from their centroid) gives way to the coarser level.
    mix_sigma_m : float
        A hole pixel whose plane fit has an RMS residual above ``max(mix_sigma_m,
        3·σ_sensor(d̂))`` (m, > 0) — the window
        straddles a step edge — takes the mean depth of the nearest supported 4 × 4 cell
        instead of the blended plane (its σ keeps the large fit residual).
    levels : int
        Pyramid levels of the hole fill (>= 1; a hole wider than ``3·2^levels`` px takes
        the global plane).
    """

    enabled: bool = True
    tau_d_m: float = 0.005
    noise_a: float = 0.0005
    noise_b: float = 0.0019
    loo_radius: int = 4
    density_radius: int = 4
    density_weight_m: float = 0.01
    hole_sigma_per_px: float = 0.0002
    bimodal_gap_m: float = 0.008
    bimodal_gap_k: float = 4.0
    far_majority: float = 0.5
    near_min_frac: float = 0.2
    agree_k: float = 3.0
    min_fit_samples: int = 6
    max_leverage: float = 0.1
    mix_sigma_m: float = 0.006
    levels: int = 7

    def __post_init__(self) -> None:
        if not isinstance(self.enabled, bool):
            raise ValueError(f"enabled must be true or false, got {self.enabled!r}")
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name == "enabled":
                continue
            if f.type in ("int", int):
                if isinstance(v, bool) or not isinstance(v, (int, np.integer)):
                    raise ValueError(f"{f.name} must be an integer, got {v!r}")
                object.__setattr__(self, f.name, int(v))
            else:
                if isinstance(v, bool) or not isinstance(v, (int, float, np.floating, np.integer)) \
                        or not np.isfinite(v):
                    raise ValueError(f"{f.name} must be a finite number, got {v!r}")
                object.__setattr__(self, f.name, float(v))

        def need(ok, msg):
            if not ok:
                raise ValueError(msg)

        need(self.tau_d_m > 0, f"tau_d_m must be > 0, got {self.tau_d_m}")
        need(self.noise_a >= 0 and self.noise_b >= 0,
             f"noise_a and noise_b must be >= 0, got {self.noise_a}, {self.noise_b}")
        need(self.loo_radius >= 1, f"loo_radius must be >= 1, got {self.loo_radius}")
        need(self.density_radius >= 1, f"density_radius must be >= 1, got {self.density_radius}")
        need(self.density_weight_m >= 0, f"density_weight_m must be >= 0, got {self.density_weight_m}")
        need(self.hole_sigma_per_px >= 0, f"hole_sigma_per_px must be >= 0, got {self.hole_sigma_per_px}")
        need(self.bimodal_gap_m > 0, f"bimodal_gap_m must be > 0, got {self.bimodal_gap_m}")
        need(self.bimodal_gap_k > 0, f"bimodal_gap_k must be > 0, got {self.bimodal_gap_k}")
        need(0 < self.far_majority <= 1, f"far_majority must lie in (0, 1], got {self.far_majority}")
        need(0 <= self.near_min_frac < 1, f"near_min_frac must lie in [0, 1), got {self.near_min_frac}")
        need(self.agree_k > 0, f"agree_k must be > 0, got {self.agree_k}")
        need(self.min_fit_samples >= 3, f"min_fit_samples must be >= 3, got {self.min_fit_samples}")
        need(self.mix_sigma_m > 0, f"mix_sigma_m must be > 0, got {self.mix_sigma_m}")
        need(0 < self.max_leverage <= 1, f"max_leverage must lie in (0, 1], got {self.max_leverage}")
        need(1 <= self.levels <= 16, f"levels must lie in [1, 16], got {self.levels}")


@dataclass(frozen=True)
class Completion:
    """Result of :func:`complete_depth`; every array is ``(H, W)``.

    Attributes
    ----------
    depth_completed : np.ndarray
        float32, m: d̂ (measured depth where it agrees with its neighbourhood, the robust local
        estimate where it does not, the pyramid fill in holes; NaN where not filled).
    depth_sigma : np.ndarray
        float32, m: σ of d̂ (NaN where d̂ is NaN).
    confidence : np.ndarray
        float32 in [0, 1] (0 where d̂ is NaN).
    filled : np.ndarray
        bool: pixels that were invalid and got a value.
    """

    depth_completed: np.ndarray
    depth_sigma: np.ndarray
    confidence: np.ndarray
    filled: np.ndarray


def confidence_from(sigma, residual, tau_d_m) -> np.ndarray:
    """``exp(−(σ/τ)²)·exp(−|residual|/τ)``; where ``residual`` is NaN the second factor is
    dropped; where σ is NaN the confidence is 0. Broadcasts; float32 in [0, 1]."""
    tau = float(tau_d_m)
    if not np.isfinite(tau) or tau <= 0:
        raise ValueError(f"tau_d_m must be a finite number > 0, got {tau_d_m!r}")
    s = np.asarray(sigma, dtype=np.float64)
    r = np.abs(np.asarray(residual, dtype=np.float64))
    with np.errstate(invalid="ignore", over="ignore"):
        arg = np.square(s / tau) + np.where(np.isnan(r), 0.0, r / tau)
        c = np.exp(-arg)
    c = np.where(np.isnan(c), 0.0, c)
    return c.astype(np.float32)


# --------------------------------------------------------------------------- helpers

def _pool2(a):
    """2 × 2 sum pooling over the last two axes (an odd size is padded with a zero row/column)."""
    h, w = a.shape[-2:]
    if h % 2 or w % 2:
        pad = [(0, 0)] * (a.ndim - 2) + [(0, h % 2), (0, w % 2)]
        a = np.pad(a, pad)
    return a[..., 0::2, 0::2] + a[..., 1::2, 0::2] + a[..., 0::2, 1::2] + a[..., 1::2, 1::2]


def _up2(p, shape=None):
    """Bilinear 2× upsampling over the last two axes (cell-centre aligned, edges clamped),
    cropped to ``shape`` (the finer level's size) when given."""
    h, w = p.shape[-2:]
    out = np.empty(p.shape[:-2] + (2 * h, w), dtype=p.dtype)
    prev = np.concatenate([p[..., :1, :], p[..., :-1, :]], axis=-2)
    nxt = np.concatenate([p[..., 1:, :], p[..., -1:, :]], axis=-2)
    out[..., 0::2, :] = 0.75 * p + 0.25 * prev
    out[..., 1::2, :] = 0.75 * p + 0.25 * nxt
    p = out
    out = np.empty(p.shape[:-2] + (2 * h, 2 * w), dtype=p.dtype)
    prev = np.concatenate([p[..., :, :1], p[..., :, :-1]], axis=-1)
    nxt = np.concatenate([p[..., :, 1:], p[..., :, -1:]], axis=-1)
    out[..., :, 0::2] = 0.75 * p + 0.25 * prev
    out[..., :, 1::2] = 0.75 * p + 0.25 * nxt
    if shape is not None:
        out = out[..., :shape[0], :shape[1]]
    return out


def _box3(a):
    """3 × 3 box sum over the last two axes, zeros outside."""
    pad = [(0, 0)] * (a.ndim - 2) + [(1, 1), (1, 1)]
    ap = np.pad(a, pad)
    r = ap[..., :-2, :] + ap[..., 1:-1, :] + ap[..., 2:, :]
    return r[..., :-2] + r[..., 1:-1] + r[..., 2:]


def _box(a, size, mode="constant"):
    """Box sum (not mean) over the last two axes."""
    if a.ndim == 3:
        return ndi.uniform_filter(a, size=(1, size, size), mode=mode) * float(size * size)
    return ndi.uniform_filter(a, size=size, mode=mode) * float(size * size)


def _plane_fit(M, ext, n_min, centre=None, max_lev=1.0):
    """Weighted LS plane q = a + b x + c y from the 10 moments ``M`` (10, h, w).
    Returns params (a, b, c, residual variance) as (4, h, w) and the reliability mask: at least
    ``n_min`` samples spread in 2-D and, when ``centre`` = (xc, yc) is given, a leverage
    ``(1 + Mahalanobis²(centre))/n <= max_lev`` at the cell centre (no far extrapolation)."""
    S0 = M[0]
    with np.errstate(invalid="ignore", divide="ignore"):
        inv = np.where(S0 > 0, 1.0 / S0, 0.0)
    mx, my, mq = M[1] * inv, M[2] * inv, M[6] * inv
    cxx = M[3] * inv - mx * mx
    cxy = M[4] * inv - mx * my
    cyy = M[5] * inv - my * my
    cxq = M[7] * inv - mx * mq
    cyq = M[8] * inv - my * mq
    cqq = M[9] * inv - mq * mq
    det = cxx * cyy - cxy * cxy
    ok = (S0 >= n_min) & (det > 0.02 * (ext * ext / 12.0) ** 2)
    idet = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
    if centre is not None:
        ex = centre[0] - mx
        ey = centre[1] - my
        m2 = (cyy * ex * ex - 2.0 * cxy * ex * ey + cxx * ey * ey) * idet
        ok &= (1.0 + m2) * inv <= max_lev
    b = (cyy * cxq - cxy * cyq) * idet
    c = (cxx * cyq - cxy * cxq) * idet
    a = mq - b * mx - c * my
    rv = np.maximum(cqq - b * cxq - c * cyq, 0.0)
    return np.stack([a, b, c, rv]), ok


def _level1_moments(w, q):
    """The 10 moments of every 2 × 2 block (absolute coordinates, x = (u + ½ − W/2)/64),
    computed on quarter-size images: (10, H/2, W/2) float64. ``w``, ``q`` (H, W), even sizes."""
    H, W = w.shape
    hh = 0.5 / _COORD_SCALE
    X = ((2 * np.arange(W // 2) + 1.0 - W / 2) / _COORD_SCALE)[None, :]
    Y = ((2 * np.arange(H // 2) + 1.0 - H / 2) / _COORD_SCALE)[:, None]
    # the sums of 4 sub-pixels are exact enough in float32 (w is 0/1, |q| < ~2)
    A, B, C, D = w[0::2, 0::2], w[0::2, 1::2], w[1::2, 0::2], w[1::2, 1::2]
    wq = w * q
    Aq, Bq, Cq, Dq = wq[0::2, 0::2], wq[0::2, 1::2], wq[1::2, 0::2], wq[1::2, 1::2]
    f8 = np.float64
    AC, BD = A + C, B + D
    S0 = (AC + BD).astype(f8)
    dx = (BD - AC).astype(f8)         # Σ w·sign(δx)
    dy = ((C + D) - (A + B)).astype(f8)
    dxy = ((A + D) - (B + C)).astype(f8)  # Σ w·sign(δx)·sign(δy)
    AqCq, BqDq = Aq + Cq, Bq + Dq
    Sq = (AqCq + BqDq).astype(f8)
    dxq = (BqDq - AqCq).astype(f8)
    dyq = ((Cq + Dq) - (Aq + Bq)).astype(f8)
    Sqq = _pool2(wq * q).astype(f8)
    XS0 = X * S0
    YS0 = Y * S0
    h2S0 = (hh * hh) * S0
    M = np.empty((10,) + S0.shape)
    M[0] = S0
    M[1] = XS0 + hh * dx
    M[2] = YS0 + hh * dy
    M[3] = X * (XS0 + (2 * hh) * dx) + h2S0
    M[4] = X * (YS0 + hh * dy) + Y * (hh * dx) + (hh * hh) * dxy
    M[5] = Y * (YS0 + (2 * hh) * dy) + h2S0
    M[6] = Sq
    M[7] = X * Sq + hh * dxq
    M[8] = Y * Sq + hh * dyq
    M[9] = Sqq
    return M


def _fill_params(w, q, levels, n_min, max_lev):
    """First-order push-pull in inverse depth. ``w`` (H, W) float32 weights, ``q`` (H, W)
    centred inverse depth (0 where w = 0), sizes multiples of 4. Fits start at level 2 (4 × 4
    cells, 12 × 12-px windows). Returns the level-2 params (4, H/4, W/4) = (a, b, c, residual
    variance) and the level-2 sample counts and sums of q (2, H/4, W/4); (None, None) if there
    is no sample."""
    M = _pool2(_level1_moments(w, q))
    pyr = [(2, M)]
    for lev in range(3, levels + 1):
        if min(M.shape[-2:]) < 2:
            break
        M = _pool2(M)
        pyr.append((lev, M))
    counts = pyr[0][1][[0, 6]]
    tot = pyr[-1][1].sum(axis=(1, 2))
    if tot[0] <= 0:
        return None, None
    gparams, gok = _plane_fit(tot[:, None, None], 1e9, n_min)
    if not gok[0, 0]:  # global mean
        gparams = np.array([tot[6] / tot[0], 0.0, 0.0,
                            max(tot[9] / tot[0] - (tot[6] / tot[0]) ** 2, 0.0)])[:, None, None]
    P = None
    H, W = w.shape
    for lev, M in reversed(pyr):
        cell = 2 ** lev
        ext = 3.0 * cell / _COORD_SCALE
        h, wd = M.shape[-2:]
        xc = ((cell * (np.arange(wd) + 0.5) - W / 2) / _COORD_SCALE)[None, :]
        yc = ((cell * (np.arange(h) + 0.5) - H / 2) / _COORD_SCALE)[:, None]
        fit, ok = _plane_fit(_box3(M), ext, n_min, (xc, yc), max_lev)
        coarse = (np.broadcast_to(gparams, fit.shape) if P is None else _up2(P, fit.shape[-2:]))
        P = np.where(ok[None], fit, coarse)
    return P, counts


def _upsample(grid, cell, H, W, rows=True, cols=True):
    """Bilinear upsampling of ``grid`` (..., h, w) of ``cell``-px cells to (..., H, W), float32
    (cell-centre aligned, clamped at the borders like :func:`_up2`). Separable: columns on the
    small grid first, then contiguous row gathers; ``rows``/``cols`` False skip a pass (the
    size along that axis must then be the grid's)."""
    g = np.asarray(grid, dtype=np.float32)
    h, w = g.shape[-2:]

    def axis(n_out, n_in):
        f = np.clip((np.arange(n_out) + 0.5) / cell - 0.5, 0.0, n_in - 1.0)
        i0 = np.minimum(f.astype(np.intp), max(n_in - 2, 0))
        i1 = np.minimum(i0 + 1, n_in - 1)
        return i0, i1, (f - i0).astype(np.float32)

    if cols:
        c0, c1, tc = axis(W, w)
        g = g[..., c0] * (1 - tc) + g[..., c1] * tc  # (..., h, W)
    if not rows:
        return g
    r0, r1, tr = axis(H, h)
    a = np.take(g, r0, axis=-2)
    b = np.take(g, r1, axis=-2)
    return a + (b - a) * tr[:, None]


def _score_valid(z0, v, zr, z_ref, frac_in, p):
    """Step 1 of the module docstring on a block of rows (all (h, W)): the near/far
    leave-one-out estimate at valid pixels. Returns (agree, resid, sig_valid, dhat_valid)."""
    vf = v.astype(np.float32)
    n = 2 * p.loo_radius + 1
    zsq = zr * zr
    c_all = _box(vf, n)
    s_all = _box(zr, n)
    q_all = _box(zsq, n)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean_all = s_all / c_all
    near = v & (zr < mean_all)
    nf = near.astype(np.float32)
    znear = zr * nf
    qnear = zsq * nf
    c_n = _box(nf, n)
    s_n = _box(znear, n)
    q_n = _box(qnear, n)
    c_f, s_f, q_f = c_all - c_n, s_all - s_n, q_all - q_n
    # remove the centre from its own cluster
    c_n = c_n - nf
    s_n = s_n - znear
    q_n = q_n - qnear
    ff = vf - nf
    c_f = c_f - ff
    s_f = s_f - zr * ff
    q_f = q_f - zsq * ff
    c_a = c_n + c_f
    with np.errstate(invalid="ignore", divide="ignore"):
        mu_n = s_n / c_n
        mu_f = s_f / c_f
    zv = np.where(v, z0, np.float32(1.0))
    sig_sensor = p.noise_a + p.noise_b * zv * zv  # float32
    gap = np.maximum(np.float32(p.bimodal_gap_m), np.float32(p.bimodal_gap_k) * sig_sensor)
    with np.errstate(invalid="ignore"):
        bimodal = (c_n >= 1.5) & (c_f >= 1.5) & ((mu_f - mu_n) > gap)
    # which cluster the estimate comes from: near, far, or all valid neighbours
    keep_near = c_n >= np.float32(p.near_min_frac) * c_a       # near share >= near_min_frac
    far_minor = c_f < np.float32(p.far_majority) * c_a          # far share < far_majority
    use_near = bimodal & ((near & keep_near) | (~near & far_minor))
    use_far = bimodal & ~use_near
    cnt, ssel, qsel = c_a, s_n + s_f, q_n + q_f
    for a_sel, a_n, a_f in ((cnt, c_n, c_f), (ssel, s_n, s_f), (qsel, q_n, q_f)):
        np.copyto(a_sel, a_n, where=use_near)
        np.copyto(a_sel, a_f, where=use_far)
    lonely = v & ~(cnt >= 0.5)  # no valid neighbour: no LOO estimate
    cnt = np.where(lonely | ~v, np.float32(1.0), cnt)
    mu = ssel / cnt
    var = np.maximum(qsel / cnt - mu * mu, np.float32(0.0))
    mu = np.where(lonely, zr, mu)
    var = np.where(lonely, np.float32(0.0), var)
    d_loo = mu + z_ref
    resid = np.where(v, z0 - d_loo, np.nan)
    s_loc2 = sig_sensor * sig_sensor + var
    agree = v & (np.abs(resid) <= p.agree_k * np.sqrt(s_loc2))
    # invalid share of the density window (frac_in: the share of the window inside the image)
    nd = 2 * p.density_radius + 1
    share = c_all / np.float32(n * n) if nd == n else ndi.uniform_filter(vf, size=nd, mode="constant")
    h = np.clip(1.0 - share / np.maximum(frac_in, np.float32(1e-6)), 0.0, 1.0)
    sig_valid = np.sqrt(s_loc2 + np.square(p.density_weight_m * h))
    dhat_valid = np.where(agree, z0, d_loo)
    return agree, resid, sig_valid, dhat_valid


#: rows per block of the valid-pixel stage (cache-sized blocks; results do not depend on it)
_STRIP = 96


# --------------------------------------------------------------------------- main

def complete_depth(depth, *, region=None, params: CompletionParams = CompletionParams()) -> Completion:
    """Fill invalid depth inside ``region`` and score every pixel (see the module docstring).

    Parameters
    ----------
    depth : np.ndarray
        ``(H, W)`` float32/float64 camera z, m; NaN, ±inf or ``<= 0`` = invalid.
    region : np.ndarray or None
        ``(H, W)`` bool: invalid pixels inside are filled; None = the whole image.
    params : CompletionParams

    Returns
    -------
    Completion
    """
    if not isinstance(params, CompletionParams):
        raise TypeError(f"params must be a CompletionParams, got {type(params).__name__}")
    d = np.asarray(depth)
    if d.ndim != 2 or d.shape[0] < 1 or d.shape[1] < 1:
        raise ValueError(f"depth must be a non-empty (H, W) array, got shape {d.shape}")
    if not np.issubdtype(d.dtype, np.floating) and not np.issubdtype(d.dtype, np.integer):
        raise ValueError(f"depth must be a float array, got dtype {d.dtype}")
    Hin, Win = d.shape
    if region is None:
        reg = np.ones((Hin, Win), dtype=bool)
    else:
        reg = np.asarray(region)
        if reg.shape != d.shape:
            raise ValueError(f"region must have the depth's shape {d.shape}, got {reg.shape}")
        reg = reg.astype(bool, copy=False)
    p = params
    tau = p.tau_d_m

    z = d.astype(np.float32, copy=False)
    with np.errstate(invalid="ignore"):
        valid_in = np.isfinite(z) & (z > 0)
    out_d = np.full((Hin, Win), np.nan, dtype=np.float32)
    out_s = np.full((Hin, Win), np.nan, dtype=np.float32)
    out_c = np.zeros((Hin, Win), dtype=np.float32)
    filled = np.zeros((Hin, Win), dtype=bool)
    if not valid_in.any():
        return Completion(out_d, out_s, out_c, filled)

    # pad to a multiple of the 4-px level-2 cell; padding is invalid
    m = _CELL
    H = -(-Hin // m) * m
    W = -(-Win // m) * m
    v = np.zeros((H, W), dtype=bool)
    v[:Hin, :Win] = valid_in
    z0 = np.zeros((H, W), dtype=np.float32)
    z0[:Hin, :Win] = np.where(valid_in, z, 0.0)

    # 1. depth about a global reference (float32 sums of squares stay exact enough)
    z_ref = np.float32(z0[v].mean(dtype=np.float64))
    zr = np.where(v, z0 - z_ref, np.float32(0.0))  # 0 where invalid

    # 2. near / far clusters, leave-one-out, in blocks of rows with a halo (cache-sized)
    nd = 2 * p.density_radius + 1
    # invalid share of the window; the padding and the outside of the image count as neither
    # (the share of the window inside the image is separable: a product of two 1-D boxes)
    fr = ndi.uniform_filter1d((np.arange(H) < Hin).astype(np.float32), nd, mode="constant")
    fc = ndi.uniform_filter1d((np.arange(W) < Win).astype(np.float32), nd, mode="constant")
    frac_in = fr[:, None] * fc[None, :]
    halo = max(2 * p.loo_radius, p.density_radius)
    if H <= _STRIP + 2 * halo:
        agree, resid, sig_valid, dhat_valid = _score_valid(z0, v, zr, z_ref, frac_in, p)
    else:
        agree = np.empty((H, W), dtype=bool)
        resid = np.empty((H, W), dtype=np.float32)
        sig_valid = np.empty((H, W), dtype=np.float32)
        dhat_valid = np.empty((H, W), dtype=np.float32)
        for r0 in range(0, H, _STRIP):
            r1 = min(r0 + _STRIP, H)
            lo, hi = max(0, r0 - halo), min(H, r1 + halo)
            outs = _score_valid(z0[lo:hi], v[lo:hi], zr[lo:hi], z_ref, frac_in[lo:hi], p)
            for dst, src in zip((agree, resid, sig_valid, dhat_valid), outs):
                dst[r0:r1] = src[r0 - lo:r1 - lo]

    # 3. hole fill, first order in inverse depth, supported by agreeing valid pixels
    need_fill = ~valid_in & reg
    P2 = cnt2 = None
    if need_fill.any() and agree.any():
        w = agree.astype(np.float32)
        q = 1.0 / np.where(agree, z0, np.float32(1.0))
        q_ref = float(q[agree].mean(dtype=np.float64))
        qc = np.where(agree, q - np.float32(q_ref), np.float32(0.0))
        P2, cnt2 = _fill_params(w, qc, p.levels, p.min_fit_samples, p.max_leverage)
    if P2 is not None:
        # level-2 parameters read bilinearly at the pixels to fill: the column pass on the
        # quarter-height grid (the blend is linear, so a + b·x is formed right after it), then
        # the row blend gathered at the hole pixels only
        X = ((np.arange(W) + 0.5 - W / 2) / _COORD_SCALE).astype(np.float32)
        cols = _upsample(P2, _CELL, P2.shape[-2] * _CELL, W, rows=False)  # (4, h, W)
        part = np.stack([cols[0] + cols[1] * X[None, :], cols[2], cols[3]]).reshape(3, -1)
        nf_ = need_fill if (H, W) == (Hin, Win) else np.pad(need_fill, ((0, H - Hin), (0, W - Win)))
        rr, cc = np.nonzero(nf_)
        h2 = P2.shape[-2]
        fr = np.clip((np.arange(H) + 0.5) / _CELL - 0.5, 0.0, h2 - 1.0)
        r0 = np.minimum(fr.astype(np.intp), max(h2 - 2, 0))
        r1 = np.minimum(r0 + 1, h2 - 1)
        t = (fr - r0).astype(np.float32)[rr]
        i0 = r0[rr] * W + cc
        i1 = r1[rr] * W + cc
        g0 = part[:, i0]
        g1 = part[:, i1]
        blend = g0 + (g1 - g0) * t
        ys = ((rr + 0.5 - H / 2) / _COORD_SCALE).astype(np.float32)
        qh = blend[0] + blend[1] * ys + np.float32(q_ref)
        rv = blend[2]
        zmin = float(z0[agree].min())
        zmax = float(z0[agree].max())
        with np.errstate(divide="ignore", invalid="ignore"):
            zh = np.where(qh > 0, 1.0 / qh, np.inf)
        zh = np.clip(zh, 0.5 * zmin, 2.0 * zmax)
        sig_fit = zh * zh * np.sqrt(rv)
        # distance (px) to the nearest supporting pixel, on 4x4 cells
        cell = _CELL
        sup = cnt2[0] > 0.5  # 4x4 cells holding a supporting pixel
        dist_c, (ir, ic) = ndi.distance_transform_edt(~sup, return_indices=True)
        dist_c = dist_c.astype(np.float32) * cell
        # edge-aware fallback: where the plane fit straddles two surfaces (its residual is
        # above mix_sigma_m: a hole on a step edge) a plane blends them; take the mean depth of
        # the nearest supported 4x4 cell instead (nearest-surface, 4 px resolution)
        s_sens = p.noise_a + p.noise_b * zh * zh
        mixed = sig_fit > np.maximum(np.float32(p.mix_sigma_m), 3.0 * s_sens)
        if mixed.any():
            with np.errstate(divide="ignore", invalid="ignore"):
                cell_q = cnt2[1] / cnt2[0] + q_ref
            kr, kc = rr[mixed] // cell, cc[mixed] // cell
            nq = cell_q[ir[kr, kc], ic[kr, kc]]
            zh[mixed] = np.clip(1.0 / nq, 0.5 * zmin, 2.0 * zmax)
            s_sens = p.noise_a + p.noise_b * zh * zh
        dist = np.maximum(dist_c[rr // cell, cc // cell], 1.0)  # nearest cell, 4 px steps
        sig_h = np.sqrt(s_sens * s_sens + sig_fit * sig_fit
                        + np.square(p.hole_sigma_per_px * dist * zh))
        out_d[rr, cc] = zh
        out_s[rr, cc] = sig_h
        filled[rr, cc] = True

    out_d = np.where(valid_in, dhat_valid[:Hin, :Win], out_d)
    out_s = np.where(valid_in, sig_valid[:Hin, :Win], out_s)
    # the formula of confidence_from, in float32: residual at valid pixels, none where filled
    itau = np.float32(1.0 / tau)
    arg = np.square(out_s * itau)
    arg += np.where(valid_in, np.abs(resid[:Hin, :Win]) * itau, np.float32(0.0))
    defined = valid_in | filled
    out_c = np.where(defined, np.exp(-arg), np.float32(0.0))
    return Completion(out_d.astype(np.float32, copy=False), out_s.astype(np.float32, copy=False),
                      out_c.astype(np.float32, copy=False), filled)
