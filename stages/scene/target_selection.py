"""Material-aware first-target preselection in stacked rigid–deformable clutter (METHODS I2–I4,
paper 002): refine each candidate's mask with depth, score the candidates, flag deformable
objects pressed under rigid-like ones, and pick the first object to grasp.

A pure numpy/scipy module: it knows nothing of frames, stages or stores. The paper computes these
quantities on the DETECTOR masks of one frame; the depth map is the SENSOR depth (camera-frame
depth in millimetres, larger = farther from the camera = lower in the pile). Callers convert
metres to millimetres and NaN to 0.

Choices made here, where METHODS leaves room:

* **Valid depth**: a pixel whose depth is finite and ``> 0`` (NaN, ±inf, 0 and negatives are
  invalid). Medians and percentiles are taken over valid depths only.
* **Percentile**: ``numpy.percentile`` with its default linear interpolation.
* **Morphology** (I2 step 3): opening, then closing, with a 3 × 3 square. The image border is
  *neutral* (OpenCV's default border): outside the image counts as mask for an erosion and as
  background for a dilation, so neither step eats nor grows a mask where it touches the border.
  (scipy's ``binary_closing`` with its default border would erase the border row of a mask.)
* **Connectivity** (I2 step 4): 8-connected components (``np.ones((3, 3))``); ties in size go
  to the component found first in raster order.
* **Fallback** (I2): whenever a step leaves fewer than ``min_pixels`` pixels the ORIGINAL mask
  ``m_i`` is returned (not the result of the previous step); the path string says which step.
* **Contour length** (I3 term B): the number of mask pixels with at least one 4-neighbour
  outside the mask, the image border counting as outside (a filled ``h × w`` rectangle with
  ``h, w ≥ 2`` has ``2h + 2w − 4``). The boundary ratio is contour length / √area, 0 for an
  empty mask.
* **IoU sum** (term O): ``Σ_{j ≠ i} IoU(m_i, m_j)`` (the self-IoU of 1 is left out; it would
  only shift the term before normalisation).
* **Depth z_i**: median valid depth of the refined mask; NaN when it holds no valid depth. For
  E, a NaN z is replaced by the largest finite z of the frame (the candidate counts as the
  lowest, E = 0 after normalisation when the range is non-zero).
* **Normalisation**: min–max over the frame's candidates; 0.5 everywhere when the range is below
  1e-6 (one candidate included).
* **Flags**: deformable ``s_i`` when the class is in :data:`DEFORMABLE_CLASSES` OR the material
  is in :data:`DEFORMABLE_MATERIALS` (the cautious reading: anything that may be deformable is);
  rigid-like ``g_i`` when not deformable and the class is in :data:`RIGID_CLASSES` or the
  material in :data:`RIGID_MATERIALS`. An object can be neither (unknown class and material).
  Class and material strings are compared after ``strip().lower()``.
* **Material score M**: the class first, then the material, else :data:`OTHER_SCORE`. "fabric"
  is both a class and (METHODS I1) a material, so it is in both tables at 0.35.
* **Pressed risk** (I4): ``Q_ij = m_i ∩ dilate(m_j, k × k)`` (a square; outside the image is
  background). ``overlap_px[i, j] = |Q_ij|`` (diagonal 0). ``a_i`` is the area of the mask
  passed in (the refined mask in :func:`select_target`).
* **Block**: with ``use_block=False`` no candidate is blocked (``pressed_risk`` and
  ``select_target`` alike); ρ and ``above`` are still computed and P still enters the score.
  Since a blocking candidate is rigid-like, hence never deformable, hence never blocked itself,
  "all candidates blocked" cannot arise from I4 alone; the ``-1`` is kept for it regardless.
* **Target**: argmax of S over the unblocked candidates; ties go to the LOWEST index; ``-1``
  when there is no candidate or every candidate is blocked.
* **Ablation**: a term is removed by setting its weight to 0 (``dataclasses.replace``); the
  refinement and the block by ``refine=False`` / ``use_block=False``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, fields

import numpy as np
from scipy import ndimage

__all__ = [
    "SelectionParams", "PressedRisk", "Selection",
    "CLASS_SCORES", "MATERIAL_SCORES", "OTHER_SCORE",
    "DEFORMABLE_CLASSES", "DEFORMABLE_MATERIALS", "RIGID_CLASSES", "RIGID_MATERIALS",
    "REFINE_PATHS",
    "material_score", "is_deformable", "is_rigid_like", "refine_mask", "normalise",
    "contour_length", "pressed_risk", "select_target",
]

#: the paths :func:`refine_mask` reports (``select_target`` adds ``"off"`` for ``refine=False``)
REFINE_PATHS = ("few_depths", "band", "morphology", "component", "refined")

#: M by class (METHODS I3). wrench, clamp, scissors and knife are tools, so they score as "tool".
CLASS_SCORES: dict[str, float] = {
    "hammer": 0.85, "tool": 0.85, "screwdriver": 0.85, "helmet": 0.85,
    "wrench": 0.85, "clamp": 0.85, "scissors": 0.85, "knife": 0.85,  # tools
    "shoe": 0.75,
    "glove": 0.42,
    "mask": 0.35, "cloth": 0.35, "fabric": 0.35,
}
#: M by material, used when the class is not in :data:`CLASS_SCORES`. "fabric" is a material
#: in METHODS I1 as well as a class, hence listed here too.
MATERIAL_SCORES: dict[str, float] = {
    "metal": 0.85, "plastic": 0.80, "wood": 0.80, "leather": 0.80, "fabric": 0.35,
}
#: M when neither the class nor the material is known
OTHER_SCORE = 0.55

DEFORMABLE_CLASSES = frozenset({"glove", "mask", "cloth", "fabric"})
DEFORMABLE_MATERIALS = frozenset({"fabric"})
RIGID_CLASSES = frozenset({
    "tool", "hammer", "screwdriver", "wrench", "clamp", "scissors", "knife", "pliers",
    "helmet", "shoe", "box", "bottle", "can", "cup", "mug", "block", "bowl", "plate", "book",
})
RIGID_MATERIALS = frozenset({"metal", "plastic", "wood", "leather", "paper", "ceramic", "glass",
                             "rubber"})

_SQUARE3 = np.ones((3, 3), dtype=bool)
_CROSS = ndimage.generate_binary_structure(2, 1)


@dataclass(frozen=True)
class SelectionParams:
    """Parameters of METHODS I2–I4 (defaults: the paper's values).

    Attributes
    ----------
    min_pixels : int
        I2: fewest valid depths to refine at all, and fewest pixels any step may leave.
    ref_percentile : float
        I2: percentile of the mask's valid depths giving ``z_ref`` (in [0, 100]).
    band_mm : float
        I2: keep depths in ``(0, z_ref + band_mm]``, millimetres.
    dilate_px : int
        I4: side of the square dilation (odd).
    min_pair_px, min_pair_depths : int
        I4: a pair counts when ``Q_ij`` and ``Q_ji`` each have at least this many pixels / valid
        depths.
    above_margin_mm : float
        I4: ``j`` above ``i`` when ``median(Q_ji) + above_margin_mm < median(Q_ij)``.
    alpha_soft_on_rigid, alpha_soft_on_other, beta_smaller : float
        I4 factors α (``s_i ∧ g_j``; ``s_i ∧ ¬s_j``) and β (``a_j < a_i``).
    tau : float
        I4: block threshold on ρ (``ρ_i > tau``).
    w_C, w_E, w_B, w_M, w_O, w_A, w_P : float
        I3 weights, all magnitudes ``≥ 0``; O, A and P enter the score with a minus sign.
    refine : bool
        Apply the I2 refinement (``False``: the masks as given).
    use_block : bool
        Apply the I4 hard block (``False``: nothing is blocked).
    """

    min_pixels: int = 120
    ref_percentile: float = 20.0
    band_mm: float = 18.0
    dilate_px: int = 9
    min_pair_px: int = 30
    min_pair_depths: int = 20
    above_margin_mm: float = 6.0
    alpha_soft_on_rigid: float = 1.35
    alpha_soft_on_other: float = 1.20
    beta_smaller: float = 1.10
    tau: float = 0.10
    w_C: float = 0.18
    w_E: float = 0.18
    w_B: float = 0.16
    w_M: float = 0.16
    w_O: float = 0.07
    w_A: float = 0.05
    w_P: float = 0.20
    refine: bool = True
    use_block: bool = True

    def __post_init__(self):
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name in ("refine", "use_block"):
                if not isinstance(v, (bool, np.bool_)):
                    raise ValueError(f"SelectionParams.{f.name} must be a bool, got {v!r}")
                continue
            if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, float, np.integer,
                                                                     np.floating)):
                raise ValueError(f"SelectionParams.{f.name} must be a number, got {v!r}")
            if not math.isfinite(float(v)):
                raise ValueError(f"SelectionParams.{f.name} must be finite, got {v!r}")
            if v < 0:
                raise ValueError(f"SelectionParams.{f.name} must be >= 0, got {v!r}")
        for name in ("min_pixels", "dilate_px", "min_pair_px", "min_pair_depths"):
            v = getattr(self, name)
            if int(v) != v:
                raise ValueError(f"SelectionParams.{name} must be an integer, got {v!r}")
        if not 0.0 <= self.ref_percentile <= 100.0:
            raise ValueError(f"SelectionParams.ref_percentile must lie in [0, 100], "
                             f"got {self.ref_percentile!r}")
        if self.dilate_px < 1 or int(self.dilate_px) % 2 == 0:
            raise ValueError(f"SelectionParams.dilate_px must be an odd integer >= 1 (a centred "
                             f"square), got {self.dilate_px!r}")
        for name in ("alpha_soft_on_rigid", "alpha_soft_on_other", "beta_smaller"):
            if getattr(self, name) <= 0:
                raise ValueError(f"SelectionParams.{name} must be > 0, got {getattr(self, name)!r}")


# --------------------------------------------------------------------------------------------
# class and material
# --------------------------------------------------------------------------------------------

def _key(s) -> str:
    return str(s).strip().lower() if s is not None else ""


def material_score(object_class: str, material: str) -> float:
    """The I3 term M: the class's score, else the material's, else :data:`OTHER_SCORE`.

    Parameters
    ----------
    object_class, material : str
        Compared after ``strip().lower()``; ``None`` counts as unknown.

    Returns
    -------
    float
        In [0, 1] (e.g. ``("glove", "leather") → 0.42``: the class wins).
    """
    c, m = _key(object_class), _key(material)
    if c in CLASS_SCORES:
        return CLASS_SCORES[c]
    if m in MATERIAL_SCORES:
        return MATERIAL_SCORES[m]
    return OTHER_SCORE


def is_deformable(object_class: str, material: str) -> bool:
    """``s_i``: the class is in :data:`DEFORMABLE_CLASSES` or the material in
    :data:`DEFORMABLE_MATERIALS`."""
    return _key(object_class) in DEFORMABLE_CLASSES or _key(material) in DEFORMABLE_MATERIALS


def is_rigid_like(object_class: str, material: str) -> bool:
    """``g_i``: not deformable, and the class is in :data:`RIGID_CLASSES` or the material in
    :data:`RIGID_MATERIALS`. Never true for a deformable object."""
    if is_deformable(object_class, material):
        return False
    return _key(object_class) in RIGID_CLASSES or _key(material) in RIGID_MATERIALS


# --------------------------------------------------------------------------------------------
# I2 mask refinement
# --------------------------------------------------------------------------------------------

def _valid(depth_mm: np.ndarray) -> np.ndarray:
    with np.errstate(invalid="ignore"):
        return np.isfinite(depth_mm) & (depth_mm > 0)


def _open_close(mask: np.ndarray) -> np.ndarray:
    """Opening then closing with a 3 × 3 square, the image border neutral (see module doc)."""
    x = ndimage.binary_erosion(mask, _SQUARE3, border_value=1)
    x = ndimage.binary_dilation(x, _SQUARE3, border_value=0)
    x = ndimage.binary_dilation(x, _SQUARE3, border_value=0)
    return ndimage.binary_erosion(x, _SQUARE3, border_value=1)


def _check_mask_depth(mask, depth_mm) -> tuple[np.ndarray, np.ndarray]:
    m = np.asarray(mask)
    d = np.asarray(depth_mm, dtype=float)
    if m.ndim != 2:
        raise ValueError(f"mask must be 2-D (H, W), got shape {m.shape}")
    if d.shape != m.shape:
        raise ValueError(f"depth_mm shape {d.shape} differs from the mask's {m.shape}")
    return m.astype(bool), d


def refine_mask(mask: np.ndarray, depth_mm: np.ndarray,
                params: SelectionParams = SelectionParams()) -> tuple[np.ndarray, str]:
    """METHODS I2: cut a detector mask down to its near depth band, clean it, keep its largest part.

    1. ``Z`` = the valid depths in the mask; if ``|Z| < min_pixels``, keep the mask.
    2. ``z_ref`` = the ``ref_percentile``-th percentile of ``Z``;
       ``m' = m ∧ (0 < D ≤ z_ref + band_mm)``.
    3. Opening, then closing, 3 × 3 (border neutral).
    4. The largest 8-connected component.

    Whenever step 2, 3 or 4 leaves fewer than ``min_pixels`` pixels, the input mask is returned.

    Parameters
    ----------
    mask : bool array (H, W)
        The detector mask ``m_i``.
    depth_mm : float array (H, W)
        Sensor depth in millimetres; valid where finite and ``> 0``.
    params : SelectionParams

    Returns
    -------
    (mask, path) : (bool ndarray (H, W), str)
        A new array either way. ``path``: ``"few_depths"`` (fewer valid depths than
        ``min_pixels``: kept), ``"band"`` / ``"morphology"`` / ``"component"`` (that step left
        fewer than ``min_pixels`` px: the input mask), or ``"refined"``.
    """
    m, d = _check_mask_depth(mask, depth_mm)
    valid = _valid(d)
    inside = m & valid
    n_min = int(params.min_pixels)
    if int(np.count_nonzero(inside)) < n_min:
        return m.copy(), "few_depths"
    z_ref = float(np.percentile(d[inside], params.ref_percentile))
    band = inside & (d <= z_ref + float(params.band_mm))
    if int(np.count_nonzero(band)) < n_min:
        return m.copy(), "band"
    cleaned = _open_close(band)
    if int(np.count_nonzero(cleaned)) < n_min:
        return m.copy(), "morphology"
    labels, n_lab = ndimage.label(cleaned, structure=_SQUARE3)
    sizes = np.bincount(labels.ravel(), minlength=n_lab + 1)
    sizes[0] = 0
    best = int(np.argmax(sizes))  # first (raster order) among equal sizes
    if int(sizes[best]) < n_min:
        return m.copy(), "component"
    return labels == best, "refined"


# --------------------------------------------------------------------------------------------
# I3 term helpers
# --------------------------------------------------------------------------------------------

def normalise(x: np.ndarray) -> np.ndarray:
    """Min–max normalisation over the frame's candidates.

    Parameters
    ----------
    x : array_like, shape (N,)
        Finite values.

    Returns
    -------
    float ndarray, shape (N,)
        ``(x − min x) / (max x − min x)``; 0.5 everywhere when ``max − min < 1e-6``; empty for
        an empty input.
    """
    v = np.asarray(x, dtype=float)
    if v.ndim != 1:
        raise ValueError(f"normalise expects a 1-D array, got shape {v.shape}")
    if v.size == 0:
        return np.empty(0)
    if not np.all(np.isfinite(v)):
        raise ValueError("normalise expects finite values")
    lo, hi = float(v.min()), float(v.max())
    if hi - lo < 1e-6:
        return np.full(v.shape, 0.5)
    return (v - lo) / (hi - lo)


def contour_length(mask: np.ndarray) -> float:
    """Contour length of a mask, in pixels.

    Defined as the number of mask pixels with at least one 4-neighbour outside the mask, the
    image border counting as outside (a filled ``h × w`` rectangle, ``h, w ≥ 2``, gives
    ``2h + 2w − 4``; a 1-px-wide line every one of its pixels).

    Parameters
    ----------
    mask : bool array (H, W)

    Returns
    -------
    float
    """
    m = np.asarray(mask).astype(bool)
    if m.ndim != 2:
        raise ValueError(f"mask must be 2-D (H, W), got shape {m.shape}")
    inner = ndimage.binary_erosion(m, _CROSS, border_value=0)
    return float(np.count_nonzero(m & ~inner))


def _iou_sum(flat: np.ndarray) -> np.ndarray:
    """``Σ_{j≠i} IoU(m_i, m_j)`` for flattened masks (N, HW)."""
    f = flat.astype(np.float64)
    inter = f @ f.T  # exact integer counts (< 2^53)
    area = np.diag(inter).copy()
    union = area[:, None] + area[None, :] - inter
    with np.errstate(invalid="ignore", divide="ignore"):
        iou = np.where(union > 0, inter / np.where(union > 0, union, 1.0), 0.0)
    np.fill_diagonal(iou, 0.0)
    return iou.sum(axis=1)


# --------------------------------------------------------------------------------------------
# I4 pressed risk
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class PressedRisk:
    """The result of :func:`pressed_risk`.

    Attributes
    ----------
    rho : float ndarray (N,)
        ``ρ_i`` in [0, 1].
    above : bool ndarray (N, N)
        ``above[i, j]``: candidate ``j`` lies above candidate ``i`` (a counted pair with
        ``median(Q_ji) + margin < median(Q_ij)``).
    overlap_px : int ndarray (N, N)
        ``|Q_ij| = |m_i ∩ dilate(m_j)|``; diagonal 0.
    blocked : bool ndarray (N,)
        ``H_i = s_i ∧ (∃ rigid-like j above i) ∧ ρ_i > τ`` (all False with ``use_block=False``).
    reason : list of str, length N
        ``""`` when not blocked, else which rigid-like candidates press it and ρ.
    counted : bool ndarray (N, N)
        The pair (i, j) passes the pixel and valid-depth minimums both ways (symmetric).
    median_mm : float ndarray (N, N)
        Median valid depth of ``Q_ij`` for counted pairs, millimetres; NaN elsewhere.
    """

    rho: np.ndarray
    above: np.ndarray
    overlap_px: np.ndarray
    blocked: np.ndarray
    reason: list
    counted: np.ndarray
    median_mm: np.ndarray


def _dilate_square(m: np.ndarray, k: int) -> np.ndarray:
    """Dilation by a ``k × k`` square (outside = background), computed on the mask's box."""
    out = np.zeros_like(m)
    rows = np.flatnonzero(m.any(axis=1))
    if rows.size == 0:
        return out
    cols = np.flatnonzero(m.any(axis=0))
    r = k // 2
    h, w = m.shape
    r0, r1 = max(rows[0] - r, 0), min(rows[-1] + r + 1, h)
    c0, c1 = max(cols[0] - r, 0), min(cols[-1] + r + 1, w)
    out[r0:r1, c0:c1] = ndimage.binary_dilation(m[r0:r1, c0:c1], np.ones((k, k), dtype=bool),
                                                border_value=0)
    return out


def _check_stack(masks, depth_mm) -> tuple[np.ndarray, np.ndarray]:
    ms = np.asarray(masks)
    d = np.asarray(depth_mm, dtype=float)
    if ms.ndim != 3:
        raise ValueError(f"masks must be (N, H, W), got shape {ms.shape}")
    if d.shape != ms.shape[1:]:
        raise ValueError(f"depth_mm shape {d.shape} differs from the masks' {ms.shape[1:]}")
    return ms.astype(bool), d


def pressed_risk(masks: np.ndarray, depth_mm: np.ndarray, deformable, rigid_like,
                 params: SelectionParams = SelectionParams()) -> PressedRisk:
    """METHODS I4: which candidates lie above which, the pressed risk ρ and the hard block.

    ``Q_ij = m_i ∩ dilate(m_j, k × k)``. The pair counts when ``Q_ij`` and ``Q_ji`` each have
    ``≥ min_pair_px`` pixels and ``≥ min_pair_depths`` valid depths; then ``j`` lies above ``i``
    when ``median(Q_ji) + above_margin_mm < median(Q_ij)`` (medians of valid depths).

    ``ρ_i = min(1, Σ_{j above i} α_ij β_ij min(|Q_ij| / a_i, 1))`` with ``α = alpha_soft_on_rigid``
    if ``s_i ∧ g_j``, ``alpha_soft_on_other`` if ``s_i ∧ ¬s_j``, else 1, and ``β = beta_smaller``
    if ``a_j < a_i``, else 1 (``a`` = mask areas, pixels).

    Parameters
    ----------
    masks : bool array (N, H, W)
    depth_mm : float array (H, W)
        Millimetres; valid where finite and ``> 0``.
    deformable, rigid_like : bool array (N,)
        ``s`` and ``g``.
    params : SelectionParams

    Returns
    -------
    PressedRisk
    """
    ms, d = _check_stack(masks, depth_mm)
    n = ms.shape[0]
    s = np.asarray(deformable, dtype=bool).reshape(-1)
    g = np.asarray(rigid_like, dtype=bool).reshape(-1)
    if s.shape != (n,) or g.shape != (n,):
        raise ValueError(f"deformable and rigid_like must have shape ({n},), got {s.shape}, "
                         f"{g.shape}")
    valid = _valid(d)
    hw = int(np.prod(d.shape))
    flat = ms.reshape(n, hw)
    dil = np.stack([_dilate_square(ms[j], int(params.dilate_px)) for j in range(n)]) if n else ms
    dflat = dil.reshape(n, hw)
    dflat_f = dflat.astype(np.float64)
    vflat = valid.reshape(-1)
    q_px = np.rint(flat.astype(np.float64) @ dflat_f.T).astype(np.int64)  # |Q_ij|, exact counts
    q_val = np.rint((flat & vflat[None, :]).astype(np.float64) @ dflat_f.T).astype(np.int64)
    np.fill_diagonal(q_px, 0)
    np.fill_diagonal(q_val, 0)
    ok = (q_px >= params.min_pair_px) & (q_val >= params.min_pair_depths)
    counted = ok & ok.T
    np.fill_diagonal(counted, False)
    med = np.full((n, n), np.nan)
    dv = d.reshape(-1)
    for i, j in zip(*np.nonzero(counted)):
        sel = flat[i] & dflat[j] & vflat
        med[i, j] = float(np.median(dv[sel]))
    with np.errstate(invalid="ignore"):
        above = counted & (med.T + float(params.above_margin_mm) < med)
    area = flat.sum(axis=1).astype(np.float64)
    alpha = np.where(s[:, None] & g[None, :], params.alpha_soft_on_rigid,
                     np.where(s[:, None] & ~s[None, :], params.alpha_soft_on_other, 1.0))
    beta = np.where(area[None, :] < area[:, None], params.beta_smaller, 1.0)
    frac = np.minimum(q_px / np.maximum(area, 1.0)[:, None], 1.0)
    rho = np.minimum(1.0, np.sum(np.where(above, alpha * beta * frac, 0.0), axis=1))
    pressers = above & g[None, :]
    blocked = s & pressers.any(axis=1) & (rho > params.tau)
    if not params.use_block:
        blocked = np.zeros(n, dtype=bool)
    reason = []
    for i in range(n):
        if blocked[i]:
            who = ", ".join(str(j) for j in np.flatnonzero(pressers[i]))
            reason.append(f"deformable under rigid-like candidate(s) {who} "
                          f"(rho {rho[i]:.3f} > {params.tau:.2f})")
        else:
            reason.append("")
    return PressedRisk(rho=rho, above=above, overlap_px=q_px, blocked=blocked, reason=reason,
                       counted=counted, median_mm=med)


# --------------------------------------------------------------------------------------------
# selection
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Selection:
    """The result of :func:`select_target` (arrays over the N candidates).

    Attributes
    ----------
    masks : bool ndarray (N, H, W)
        The refined masks (the input masks with ``refine=False``); every term uses these.
    refine_path : list of str
        Per candidate, :func:`refine_mask`'s path, or ``"off"`` with ``refine=False``.
    z_mm : float ndarray (N,)
        Median valid depth of the refined mask, millimetres (NaN: no valid depth).
    area_px : int ndarray (N,)
        Refined mask area ``a_i``, pixels.
    contour_px : float ndarray (N,)
        :func:`contour_length` of the refined mask.
    boundary_ratio : float ndarray (N,)
        ``contour_px / √area_px`` (0 for an empty mask).
    iou_sum : float ndarray (N,)
        ``Σ_{j≠i} IoU(m_i, m_j)``.
    rho : float ndarray (N,)
        Pressed risk ``ρ_i``.
    E, B, O, A, P : float ndarray (N,)
        ``1 − N(z)``, ``N(boundary_ratio)``, ``N(iou_sum)``, ``s·N(area)``, ``N(ρ)``.
    C : float ndarray (N,)
        The confidences, raw.
    M : float ndarray (N,)
        :func:`material_score`.
    deformable, rigid_like : bool ndarray (N,)
        ``s`` and ``g``.
    above : bool ndarray (N, N)
        ``above[i, j]``: j lies above i.
    overlap_px : int ndarray (N, N)
        ``|Q_ij|``.
    blocked : bool ndarray (N,)
        The hard block ``H``.
    block_reason : list of str
        ``""`` when not blocked.
    score : float ndarray (N,)
        ``S = w_C C + w_E E + w_B B + w_M M − w_O O − w_A A − w_P P``.
    target : int
        Index of the chosen candidate; ``-1`` when N = 0 or all are blocked.
    """

    masks: np.ndarray
    refine_path: list
    z_mm: np.ndarray
    area_px: np.ndarray
    contour_px: np.ndarray
    boundary_ratio: np.ndarray
    iou_sum: np.ndarray
    rho: np.ndarray
    E: np.ndarray
    B: np.ndarray
    O: np.ndarray  # noqa: E741
    A: np.ndarray
    P: np.ndarray
    C: np.ndarray
    M: np.ndarray
    deformable: np.ndarray
    rigid_like: np.ndarray
    above: np.ndarray
    overlap_px: np.ndarray
    blocked: np.ndarray
    block_reason: list
    score: np.ndarray
    target: int


def select_target(masks: np.ndarray, depth_mm: np.ndarray, classes, materials, confidences,
                  params: SelectionParams = SelectionParams()) -> Selection:
    """METHODS I2–I4 on one frame: refine, score, block, choose.

    Parameters
    ----------
    masks : bool array (N, H, W)
        Detector masks (N may be 0).
    depth_mm : float array (H, W)
        Sensor depth, millimetres (larger = farther); valid where finite and ``> 0``.
    classes, materials : sequence of str, length N
    confidences : array_like (N,)
        Detector confidences ``C_i`` (finite; used raw).
    params : SelectionParams

    Returns
    -------
    Selection
        ``target`` = argmax of S over the unblocked candidates, the lowest index among ties.
    """
    ms, d = _check_stack(masks, depth_mm)
    n = ms.shape[0]
    classes, materials = list(classes), list(materials)
    conf = np.asarray(confidences, dtype=float).reshape(-1)
    if len(classes) != n or len(materials) != n or conf.shape != (n,):
        raise ValueError(f"need {n} classes, materials and confidences, got {len(classes)}, "
                         f"{len(materials)}, {conf.shape[0]}")
    if not np.all(np.isfinite(conf)):
        raise ValueError("confidences must be finite")
    valid = _valid(d)

    if params.refine:
        pairs = [refine_mask(ms[i], d, params) for i in range(n)]
        rm = np.stack([p[0] for p in pairs]) if n else ms.copy()
        paths = [p[1] for p in pairs]
    else:
        rm, paths = ms.copy(), ["off"] * n

    hw = int(np.prod(d.shape))
    area = rm.reshape(n, hw).sum(axis=1).astype(np.int64)
    z = np.full(n, np.nan)
    for i in range(n):
        zi = d[rm[i] & valid]
        if zi.size:
            z[i] = float(np.median(zi))
    contour = np.array([contour_length(rm[i]) for i in range(n)], dtype=float)
    ratio = np.where(area > 0, contour / np.sqrt(np.maximum(area, 1)), 0.0)
    iou = _iou_sum(rm.reshape(n, hw))
    s = np.array([is_deformable(c, m) for c, m in zip(classes, materials)], dtype=bool)
    g = np.array([is_rigid_like(c, m) for c, m in zip(classes, materials)], dtype=bool)
    mscore = np.array([material_score(c, m) for c, m in zip(classes, materials)], dtype=float)
    risk = pressed_risk(rm, d, s, g, params)

    finite_z = z[np.isfinite(z)]
    z_for_e = np.where(np.isfinite(z), z, finite_z.max() if finite_z.size else 0.0)
    E = 1.0 - normalise(z_for_e)
    B = normalise(ratio)
    O = normalise(iou)  # noqa: E741
    A = s.astype(float) * normalise(area.astype(float))
    P = normalise(risk.rho)
    S = (params.w_C * conf + params.w_E * E + params.w_B * B + params.w_M * mscore
         - params.w_O * O - params.w_A * A - params.w_P * P)

    blocked = risk.blocked
    if n == 0 or bool(np.all(blocked)):
        target = -1
    else:
        target = int(np.argmax(np.where(blocked, -np.inf, S)))  # first maximum: lowest index

    return Selection(masks=rm, refine_path=paths, z_mm=z, area_px=area, contour_px=contour,
                     boundary_ratio=ratio, iou_sum=iou, rho=risk.rho, E=E, B=B, O=O, A=A, P=P,
                     C=conf, M=mscore, deformable=s, rigid_like=g, above=risk.above,
                     overlap_px=risk.overlap_px, blocked=blocked, block_reason=list(risk.reason),
                     score=S, target=target)


#: The :class:`SelectionParams` fields :func:`reselect` may change (weights, τ, the block).
RESELECT_FIELDS = frozenset({"w_C", "w_E", "w_B", "w_M", "w_O", "w_A", "w_P", "tau", "use_block"})


def reselect(sel: Selection, params: SelectionParams) -> Selection:
    """The :class:`Selection` that :func:`select_target` would return with ``params``, from one
    computed with params that differ only in :data:`RESELECT_FIELDS` (the weights, ``tau``,
    ``use_block``): the masks, terms, ρ and the above relation do not depend on them, so only
    the score, the block, its reasons and the target are recomputed (the ablation and
    sensitivity variants of METHODS I5 cost one score each, not one selection each).

    Parameters
    ----------
    sel : Selection
        Computed by :func:`select_target` with params equal to ``params`` outside
        :data:`RESELECT_FIELDS`.
    params : SelectionParams
    """
    from dataclasses import replace as _replace

    n = len(sel.score)
    S = (params.w_C * sel.C + params.w_E * sel.E + params.w_B * sel.B + params.w_M * sel.M
         - params.w_O * sel.O - params.w_A * sel.A - params.w_P * sel.P)
    pressers = sel.above & sel.rigid_like[None, :] if n else np.zeros((0, 0), dtype=bool)
    blocked = sel.deformable & pressers.any(axis=1) & (sel.rho > params.tau) if n else np.zeros(0, bool)
    if not params.use_block:
        blocked = np.zeros(n, dtype=bool)
    reason = [(f"deformable under rigid-like candidate(s) "
               f"{', '.join(str(j) for j in np.flatnonzero(pressers[i]))} "
               f"(rho {sel.rho[i]:.3f} > {params.tau:.2f})") if blocked[i] else ""
              for i in range(n)]
    if n == 0 or bool(np.all(blocked)):
        target = -1
    else:
        target = int(np.argmax(np.where(blocked, -np.inf, S)))
    return _replace(sel, score=S, blocked=blocked, block_reason=reason, target=target)
