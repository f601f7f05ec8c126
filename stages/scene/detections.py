"""Per-frame object detections for first-target preselection (METHODS I2).

A detection is ``c_i = (box, mask m_i, class, material, confidence C_i)``. It comes from one
of two sources, with one representation (:class:`Detection`):

- **rendered scenes**: :func:`simulate_detections` simulates an instance detector from the
  renderer's ground truth (``frame.masks``, ``frame.objects``, ``frame.depth_true``);
- **real frames**: :func:`detections_from_masks` turns real per-frame instance masks (a label
  image) plus a ``label → (class, material)`` table into detections, unchanged.

The simulated detector
----------------------
Every outcome below is a **simulation proxy** for the errors a Mask R-CNN-class detector
makes in clutter (missed small or mostly hidden objects, masks bleeding into the object below,
ragged boundaries, confusions between similar classes, lower scores under occlusion). The
rates are :class:`DetectorParams` fields; none of them is fitted to a real detector.

For object ``k`` (mask label ``k ≥ 1``) let ``V_k = {masks == k}`` be its visible pixels and
``|V_k|`` their count. The detector, per object:

1. **Miss.** If ``|V_k| < min_visible_px`` the object is missed (no detection) with probability
   ``p_miss_small``. Objects with at least ``min_visible_px`` visible pixels are never missed.
   An object with no visible pixel never produces a detection.
2. **Bleed.** If the object rests on other objects (``rests_on`` non-empty: stacked clutter),
   with probability ``p_bleed`` its mask also takes the pixels of its supporting objects
   (labels in ``rests_on``) within ``bleed_px`` of ``V_k``: ``M = V_k ∪ (D(V_k, bleed_px) ∩
   ⋃_{j ∈ rests_on} V_j)``. An object on the table never bleeds; the supporting object's own
   detection is not changed (detections may overlap).
3. **Boundary jitter.** An integer ``j`` uniform in ``[-boundary_jitter_px, boundary_jitter_px]``:
   ``j > 0`` dilates the mask by ``j`` px (unrestricted: it may spill onto the background or
   other objects), ``j < 0`` erodes it by ``|j|`` px, ``j = 0`` keeps it. If the erosion empties
   the mask, the unjittered mask (after bleed) is kept.
4. **Class swap.** With probability ``p_class_swap`` the class is replaced by another class of
   the same family among the frame's classes: the distinct non-empty ``object_class`` values of
   ``frame.objects`` with the same ``deformable`` flag, the object's own class excluded, taken
   in sorted order and chosen uniformly. With no such class the class is unchanged. The
   **material is never changed** (the simulated material head is always right).
5. **Confidence.** ``C = clip(conf_base − conf_occlusion · s + conf_noise · z, 0.05, 1)``,
   ``z ~ N(0, 1)``, where ``s ∈ [0, 1]`` is the **occlusion share**, the cheap proxy that takes
   the place of the occluded fraction ``1 − visible / (visible + occluded)``:

   - the ring ``R = D(V_k, 3) \\ V_k`` (the pixels of the image within 3 px of the visible
     mask, outside it; the ring is cut at the image border);
   - a ring pixel ``p`` is *occluding* when it belongs to another object (``masks[p] ∉ {0, k}``)
     and that surface is closer to the camera than object ``k`` at the mask pixel nearest to
     ``p`` by more than ``occlusion_tol_m``: ``d(p) < d(q(p)) − occlusion_tol_m`` with ``d`` =
     ``frame.depth_true`` (``frame.depth`` when there is no noise-free depth) and ``q(p)`` the
     nearest pixel of ``V_k`` (Euclidean). NaN depths never occlude;
   - ``s = |occluding| / |R|`` (0 for an empty ring).

   An object whose visible outline is entirely bordered by closer objects (seen through a hole
   in the pile) gets ``s = 1``; an isolated object or one lying on top of the pile gets
   ``s = 0``. Occlusion is estimated from the true visible mask, before bleed and jitter.

``D(A, r)`` is the Euclidean dilation: the pixels whose centre lies within ``r`` px of a pixel
centre of ``A``; the erosion by ``r`` keeps the pixels farther than ``r`` px from every pixel
outside ``A`` (outside the image counts as outside ``A``). Both are computed with
:func:`scipy.ndimage.distance_transform_edt` on a window around the mask.

**Randomness** (deterministic given the generator). The labels ``k = 1 … n`` with ``n =
max(len(frame.objects), masks.max())`` are visited in order, and for **every** label — missed,
invisible or not, whatever the probabilities — exactly these draws are made, in this order::

    u = rng.random(5)      # u[0] miss, u[1] bleed, u[2] jitter, u[3] swap?, u[4] swap choice
    z = rng.standard_normal()   # confidence noise

with ``miss = u[0] < p_miss_small`` (small objects only), ``bleed = u[1] < p_bleed``,
``j = floor(u[2] · (2J + 1)) − J``, ``swap = u[3] < p_class_swap`` and the new class
``candidates[floor(u[4] · len(candidates))]``. So one object's outcome (or parameters that
only affect it) never shifts another object's stream.

Labels in ``masks`` beyond ``frame.objects`` (a real frame run through the simulator) are
treated as objects of unknown class and material (``""``), rigid, resting on the table.
Detections are returned sorted by label.

The real-frame path
-------------------
:func:`detections_from_masks` makes one detection per instance label ``≥ 1`` of the label image
with at least ``min_px`` pixels, its mask exactly that instance, class and material from the
table; a label missing from the table gets ``("", "")`` (unknown class and material, which
downstream material-aware scoring treats as unknown). All get the same ``confidence``.

:func:`detections_table` is the per-detection table (one row per detection, no masks).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pyarrow as pa
from scipy import ndimage

from graspforge.stages.common.errors import BadInput
from graspforge.stages.scene.rgbd import Frame

__all__ = ["DetectorParams", "Detection", "OCCLUSION_RING_PX", "CONF_MIN", "CONF_MAX",
           "simulate_detections", "detections_from_masks", "detections_table",
           "DETECTION_COLUMNS"]

#: Width of the ring around the visible mask the occlusion share is measured on, px.
OCCLUSION_RING_PX = 3
#: Confidence clip bounds.
CONF_MIN, CONF_MAX = 0.05, 1.0
#: Columns of :func:`detections_table`, in order.
DETECTION_COLUMNS = ("frame_id", "detection", "label", "object_class", "material", "confidence",
                     "box_u0", "box_v0", "box_u1", "box_v1", "area_px")

#: Uniform draws per label (miss, bleed, jitter, swap, swap choice); then one normal.
_N_UNIFORM = 5


@dataclass(frozen=True)
class DetectorParams:
    """A documented simulated instance detector (its errors are what a Mask R-CNN-class detector
    does in clutter; see the module docstring for the exact model).

    Attributes
    ----------
    min_visible_px : int
        Objects with fewer visible pixels are missed with probability ``p_miss_small``; ≥ 0.
    p_miss_small : float
        Miss probability of a small object, in [0, 1].
    p_bleed : float
        Per object resting on another: probability that its mask bleeds into the objects below,
        in [0, 1].
    bleed_px : int
        Bleed reach: Euclidean dilation by this many px, restricted to the supporting objects'
        pixels; ≥ 0.
    boundary_jitter_px : int
        Each mask is eroded or dilated by an integer uniform in ``[-J, J]`` px; ≥ 0.
    p_class_swap : float
        Probability the class is replaced by another of the same family (deformable ↔
        deformable, rigid ↔ rigid) among the frame's classes, in [0, 1].
    conf_base : float
        Confidence of an unoccluded detection before noise, in [0.05, 1].
    conf_occlusion : float
        Confidence lost at occlusion share 1; ≥ 0.
    conf_noise : float
        σ of the Gaussian confidence noise; ≥ 0.
    occlusion_tol_m : float
        A neighbouring surface occludes only when it is closer than the object by more than
        this, m; ≥ 0 (keeps side-by-side objects of nearly equal height from counting).
    """

    min_visible_px: int = 150
    p_miss_small: float = 0.7
    p_bleed: float = 0.35
    bleed_px: int = 6
    boundary_jitter_px: int = 1
    p_class_swap: float = 0.05
    conf_base: float = 0.95
    conf_occlusion: float = 0.4
    conf_noise: float = 0.03
    occlusion_tol_m: float = 0.002

    def __post_init__(self) -> None:
        for name in ("min_visible_px", "bleed_px", "boundary_jitter_px"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 0:
                raise ValueError(f"DetectorParams.{name} must be an integer ≥ 0, got {v!r}")
            object.__setattr__(self, name, int(v))
        for name in ("p_miss_small", "p_bleed", "p_class_swap", "conf_base", "conf_occlusion",
                     "conf_noise", "occlusion_tol_m"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)) \
                    or not math.isfinite(float(v)):
                raise ValueError(f"DetectorParams.{name} must be a finite number, got {v!r}")
            object.__setattr__(self, name, float(v))
        for name in ("p_miss_small", "p_bleed", "p_class_swap"):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                raise ValueError(f"DetectorParams.{name} must be a probability in [0, 1], got {v!r}")
        if not CONF_MIN <= self.conf_base <= CONF_MAX:
            raise ValueError(f"DetectorParams.conf_base must be in [{CONF_MIN}, {CONF_MAX}], "
                             f"got {self.conf_base!r}")
        for name in ("conf_occlusion", "conf_noise", "occlusion_tol_m"):
            if getattr(self, name) < 0.0:
                raise ValueError(f"DetectorParams.{name} must be ≥ 0, got {getattr(self, name)!r}")


@dataclass(frozen=True)
class Detection:
    """One detected instance.

    Attributes
    ----------
    label : int
        The ground-truth mask label ``k ≥ 1`` this detection came from (real frames: the
        instance label); ``-1`` unknown (not produced by this module's functions).
    mask : bool (H, W)
        The detected mask (never empty).
    box : tuple of 4 int
        ``(u0, v0, u1, v1)``: inclusive pixel bounds of ``mask`` (u column, v row).
    object_class : str
        Detected class (``""`` unknown).
    material : str
        Detected material (``""`` unknown).
    confidence : float
        Detector score in [0, 1].
    """

    label: int
    mask: np.ndarray
    box: tuple[int, int, int, int]
    object_class: str
    material: str
    confidence: float

    @property
    def area_px(self) -> int:
        """Pixels in ``mask``."""
        return int(np.count_nonzero(self.mask))


# --------------------------------------------------------------------------- morphology helpers

def _bbox(mask: np.ndarray) -> tuple[int, int, int, int] | None:
    """``(u0, v0, u1, v1)`` inclusive bounds of a bool (H, W) mask, None when empty."""
    rows = np.flatnonzero(mask.any(axis=1))
    if rows.size == 0:
        return None
    cols = np.flatnonzero(mask.any(axis=0))
    return int(cols[0]), int(rows[0]), int(cols[-1]), int(rows[-1])


def _window(box: tuple[int, int, int, int], r: int, shape: tuple[int, int]) -> tuple[slice, slice]:
    """Row/column slices of ``box`` grown by ``r`` px, clipped to the image."""
    u0, v0, u1, v1 = box
    h, w = shape
    return slice(max(v0 - r, 0), min(v1 + r + 1, h)), slice(max(u0 - r, 0), min(u1 + r + 1, w))


def _dilate(mask: np.ndarray, r: int) -> np.ndarray:
    """Euclidean dilation of a non-empty bool (H, W) mask by ``r`` px (a new array)."""
    if r <= 0:
        return mask.copy()
    box = _bbox(mask)
    if box is None:
        return mask.copy()
    win = _window(box, r, mask.shape)
    out = np.zeros_like(mask)
    out[win] = ndimage.distance_transform_edt(~mask[win]) <= r
    return out


def _erode(mask: np.ndarray, r: int) -> np.ndarray:
    """Euclidean erosion of a bool (H, W) mask by ``r`` px; outside the image is background."""
    if r <= 0:
        return mask.copy()
    box = _bbox(mask)
    if box is None:
        return mask.copy()
    win = _window(box, 0, mask.shape)
    padded = np.pad(mask[win], 1, constant_values=False)
    out = np.zeros_like(mask)
    out[win] = (ndimage.distance_transform_edt(padded) > r)[1:-1, 1:-1]
    return out


def _occlusion_share(masks: np.ndarray, k: int, visible: np.ndarray, depth: np.ndarray,
                     tol: float) -> float:
    """The occlusion share ``s`` of label ``k`` (see the module docstring), in [0, 1]."""
    box = _bbox(visible)
    if box is None:
        return 0.0
    win = _window(box, OCCLUSION_RING_PX, masks.shape)
    vis = visible[win]
    dist, idx = ndimage.distance_transform_edt(~vis, return_indices=True)
    ring = (dist <= OCCLUSION_RING_PX) & ~vis
    n_ring = int(np.count_nonzero(ring))
    if n_ring == 0:
        return 0.0
    lab = masks[win]
    d = depth[win]
    d_near = d[idx[0], idx[1]]  # object depth at the nearest visible pixel
    with np.errstate(invalid="ignore"):
        occ = ring & (lab != 0) & (lab != k) & (d < d_near - tol)
    return float(np.count_nonzero(occ)) / n_ring


def _check_masks(masks, frame_id: str, shape: tuple[int, int] | None = None) -> np.ndarray:
    if masks is None:
        raise BadInput(f"frame {frame_id!r}: no instance masks; detections need frame.masks")
    m = np.asarray(masks)
    if m.ndim != 2 or not np.issubdtype(m.dtype, np.integer):
        raise BadInput(f"frame {frame_id!r}: masks must be an integer (H, W) label image, got "
                       f"{m.dtype} {m.shape}")
    if shape is not None and m.shape != tuple(shape):
        raise BadInput(f"frame {frame_id!r}: masks {m.shape} do not match depth {tuple(shape)}")
    if m.size and m.min() < 0:
        raise BadInput(f"frame {frame_id!r}: negative mask labels")
    return m


# --------------------------------------------------------------------------- public API

def simulate_detections(frame: Frame, params: DetectorParams,
                        rng: np.random.Generator) -> list[Detection]:
    """Simulate the instance detector on a rendered frame (METHODS I2).

    Parameters
    ----------
    frame : Frame
        Needs ``masks`` int (H, W) (0 background, ``k ≥ 1`` = ``objects[k - 1]``); uses
        ``objects`` (class, material, ``deformable``, ``rests_on``) and ``depth_true`` (float32
        (H, W), m; ``depth`` when None) for the occlusion share.
    params : DetectorParams
    rng : numpy.random.Generator
        Consumed exactly ``5`` uniforms and ``1`` standard normal per label ``1 … n`` (module
        docstring), whatever the outcomes.

    Returns
    -------
    list of Detection
        Sorted by label; missed and invisible objects are absent.

    Raises
    ------
    BadInput
        The frame has no masks, or masks of the wrong shape or type.
    """
    masks = _check_masks(frame.masks, frame.frame_id, frame.depth.shape)
    objects = list(frame.objects)
    n = max(len(objects), int(masks.max()) if masks.size else 0)
    depth_ref = frame.depth_true if frame.depth_true is not None else frame.depth
    depth_ref = np.asarray(depth_ref, dtype=np.float64)
    counts = np.bincount(masks.ravel().astype(np.int64), minlength=n + 1)

    # families: sorted distinct non-empty classes per deformable flag
    families: dict[bool, list[str]] = {False: [], True: []}
    for so in objects:
        if so.object_class and so.object_class not in families[bool(so.deformable)]:
            families[bool(so.deformable)].append(so.object_class)
    for fam in families.values():
        fam.sort()

    jit = params.boundary_jitter_px
    out: list[Detection] = []
    for k in range(1, n + 1):
        u = rng.random(_N_UNIFORM)
        z = float(rng.standard_normal())
        if k <= len(objects):
            so = objects[k - 1]
            cls, mat, deformable, rests_on = (so.object_class, so.material, bool(so.deformable),
                                              tuple(int(j) for j in so.rests_on))
        else:
            cls, mat, deformable, rests_on = "", "", False, ()
        n_vis = int(counts[k])
        if n_vis == 0:
            continue
        if n_vis < params.min_visible_px and u[0] < params.p_miss_small:
            continue
        visible = masks == k

        mask = visible
        supports = [j for j in rests_on if j != k]
        if supports and u[1] < params.p_bleed and params.bleed_px > 0:
            below = np.isin(masks, np.asarray(supports, dtype=masks.dtype))
            mask = visible | (_dilate(visible, params.bleed_px) & below)

        j = min(int(math.floor(u[2] * (2 * jit + 1))) - jit, jit)
        if j > 0:
            mask = _dilate(mask, j)
        elif j < 0:
            eroded = _erode(mask, -j)
            if eroded.any():
                mask = eroded

        if u[3] < params.p_class_swap:
            cands = [c for c in families[deformable] if c != cls]
            if cands:
                cls = cands[min(int(math.floor(u[4] * len(cands))), len(cands) - 1)]

        s = _occlusion_share(masks, k, visible, depth_ref, params.occlusion_tol_m)
        conf = params.conf_base - params.conf_occlusion * s + params.conf_noise * z
        conf = float(min(max(conf, CONF_MIN), CONF_MAX))

        out.append(Detection(label=k, mask=mask, box=_bbox(mask), object_class=cls,
                             material=mat, confidence=conf))
    return out


def detections_from_masks(masks: np.ndarray, classes: dict[int, tuple[str, str]], *,
                          confidence: float = 1.0, min_px: int = 1) -> list[Detection]:
    """Detections of a real frame from its instance masks (METHODS I2, real-frame path).

    Parameters
    ----------
    masks : int (H, W)
        Instance labels, 0 background, ``k ≥ 1`` an instance.
    classes : dict of int → (str, str)
        ``label → (object_class, material)``. A label missing from the table gets ``("", "")``
        (unknown class and material); entries for labels not in ``masks`` are ignored.
    confidence : float, keyword
        The confidence every detection gets, in [0, 1].
    min_px : int, keyword
        Instances with fewer pixels are dropped; ≥ 1.

    Returns
    -------
    list of Detection
        One per kept label, sorted by label; ``mask`` is exactly ``masks == label``.
    """
    if isinstance(min_px, bool) or not isinstance(min_px, (int, np.integer)) or min_px < 1:
        raise ValueError(f"min_px must be an integer ≥ 1, got {min_px!r}")
    if not (isinstance(confidence, (int, float, np.integer, np.floating))
            and 0.0 <= float(confidence) <= 1.0):
        raise ValueError(f"confidence must be in [0, 1], got {confidence!r}")
    m = _check_masks(masks, "<masks>")
    if m.size == 0 or m.max() == 0:
        return []
    counts = np.bincount(m.ravel().astype(np.int64))
    slices = ndimage.find_objects(m.astype(np.int64))
    out: list[Detection] = []
    for k in np.flatnonzero(counts):
        k = int(k)
        if k == 0 or counts[k] < min_px:
            continue
        sv, su = slices[k - 1]
        cls, mat = classes.get(k, ("", ""))
        out.append(Detection(label=k, mask=m == k,
                             box=(int(su.start), int(sv.start), int(su.stop) - 1, int(sv.stop) - 1),
                             object_class=str(cls), material=str(mat),
                             confidence=float(confidence)))
    return out


def detections_table(frame_id: str, dets: list[Detection]) -> pa.Table:
    """One row per detection (masks left out).

    Parameters
    ----------
    frame_id : str
    dets : list of Detection

    Returns
    -------
    pyarrow.Table
        Columns :data:`DETECTION_COLUMNS`: ``frame_id`` string, ``detection`` int32 (position
        ``0 … n-1`` in ``dets``), ``label`` int32, ``object_class``, ``material`` string,
        ``confidence`` float64, ``box_u0, box_v0, box_u1, box_v1`` int32 (inclusive px),
        ``area_px`` int64 (pixels in the mask).
    """
    n = len(dets)
    box = np.array([d.box for d in dets], dtype=np.int32).reshape(n, 4)
    return pa.table({
        "frame_id": pa.array([str(frame_id)] * n, type=pa.string()),
        "detection": pa.array(np.arange(n, dtype=np.int32), type=pa.int32()),
        "label": pa.array([int(d.label) for d in dets], type=pa.int32()),
        "object_class": pa.array([d.object_class for d in dets], type=pa.string()),
        "material": pa.array([d.material for d in dets], type=pa.string()),
        "confidence": pa.array([float(d.confidence) for d in dets], type=pa.float64()),
        "box_u0": pa.array(box[:, 0], type=pa.int32()),
        "box_v0": pa.array(box[:, 1], type=pa.int32()),
        "box_u1": pa.array(box[:, 2], type=pa.int32()),
        "box_v1": pa.array(box[:, 3], type=pa.int32()),
        "area_px": pa.array([d.area_px for d in dets], type=pa.int64()),
    })
