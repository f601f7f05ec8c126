"""Parallel-jaw grasp candidates on an RGB-D frame (METHODS B2).

Open choices (documented here, fixed by :class:`CandidateParams`):

- **Centres.** Pixels of a regular grid (``stride_px``, ``margin_px`` from the border, both
  scaled for images wider than ``reference_width_px``) that are foreground, inside the frame's
  workspace and have measured depth (see :func:`prepare`). Foreground = ``masks > 0`` when the
  frame has masks and ``use_masks``; else the surface lies more than ``min_height_m +
  min_height_per_m2 · z²`` above the support surface (real frames) or the table plane
  ``z = table_z`` of the base frame (rendered scenes; see :func:`table_z`), split into object
  hypotheses connected in 3-D, with structure (bin walls, robot parts) and noise dropped.
- **Target.** The object under the centre pixel: the pixels with the centre's mask id, or of
  its object hypothesis.
- **Approach.** Straight down in the base frame, ``−z_base``, expressed in the camera frame
  (``R^T (0, 0, −1)``), the same for every candidate of a frame. Tilted approaches are a later
  refinement.
- **Closing axis.** The image direction ``(cos θ, sin θ, 0)`` of the in-plane angle θ (camera
  frame: x right, y down), made perpendicular to the approach and normalised. The ``angle``
  column holds the nominal θ; with a camera looking straight down the image angle of the axis
  is exactly θ. θ takes ``n_angles`` values ``kπ/n_angles``.
- **Centre** (grasp depth). The back-projected surface point ``p`` of the pixel, moved
  ``d = clip(h − h_min, 0, grasp_depth_m)`` along the approach (into the object), where ``h`` is
  the height of ``p`` above the table and ``h_min = fingertip_beyond_center_m + tip_clearance_m``
  (default: the gripper's ``center_depth_m``, how far the fingertips reach beyond the centre,
  0.015 m for the Franka hand, + 0.005 = 0.02 m): the centre goes ``grasp_depth_m`` below the
  surface but no lower than ``h_min`` above the table, so the fingertips stay
  ``tip_clearance_m`` above it (a surface already lower than ``h_min`` keeps ``d = 0``). The
  centre must lie inside the workspace box (base frame, z relative to the table).
- **Closing line.** For each (centre, θ) the line ``p + s·axis`` at the surface height is
  sampled every ``line_step_m`` for ``|s| ≤ max(openings)/2`` and projected into the image.
  The **run** is the contiguous stretch of target samples through the centre; ``L`` and ``R``
  are its extents on the ``−axis`` and ``+axis`` sides (``(k + ½)·line_step_m`` for ``k`` target
  samples beyond the centre), its ends are the last target samples on each side.
- **Opening.** The smallest of ``openings`` that is at least ``2·max(L, R) + 2·jaw_clearance_m``
  (the jaws sit symmetrically about the centre, so each finger's inner face is at least
  ``jaw_clearance_m`` beyond the run end on its side). If none is (the run is too wide, or
  reaches the end of the sampled line) the largest is used and the candidate fails *fit*.
- **Antipodal test.** At both run ends the outward normal of the target's silhouette is
  estimated from the image: ``−Σ (du, dv)`` over the target pixels of the
  ``(2·normal_radius_px+1)²`` window around the end pixel (exact on a straight edge), mapped
  to the base frame (the image direction ``(du/fx, dv/fy, 0)`` rotated by ``R``) and reduced to
  its horizontal component. Seen from above, a silhouette edge is where a side surface turns
  away from the camera, so this is the horizontal part of the side-surface normal there — the
  depth image itself has no samples on vertical faces, which is why the silhouette (from the
  mask, or from the depth-derived foreground) is used rather than depth gradients. The candidate
  passes *antipodal* when the angle between the normal at the ``−`` end and ``−axis``, and the
  one at the ``+`` end and ``+axis`` (horizontal components), are both at most
  ``atan(friction_coef) + normal_tolerance_rad`` (default atan 0.5 ≈ 26.6° + 3°). A line across
  a box corner has its ends on adjacent faces (normals ~90° apart) and fails; a line across
  two parallel faces passes.
- **Clear jaws** (a one-view collision proxy, not the ground truth of
  :mod:`graspforge.stages.scene.candidate_labels`). With the gripper geometry of ``gripper`` (default
  :data:`~graspforge.stages.common.gripper.FRANKA_PANDA`), the fingertip height is the centre height
  minus ``center_depth_m`` and the palm bottom the centre height plus
  ``finger_length_m − center_depth_m``. Heights are those of the back-projected depth pixels
  (invalid depth counts as free). The candidate passes *gap* when no sample of the closing line
  between a run end and the finger's inner face (``±opening/2``) belongs to the target (the run
  is the target's only segment between the jaws) or rises more than ``height_tolerance_m``
  above the fingertips; *fingers* when the finger footprints (``finger_thickness_m`` ×
  ``finger_width_m`` just outside ``±opening/2``) and *palm* when the palm footprint
  (``palm_size_m`` x × y, centred) hold nothing higher than the fingertips, resp. the palm
  bottom, plus ``height_tolerance_m`` (default 1e-4 m, the labels' touch tolerance). Footprints
  are read from the height image max-filtered with square windows of side
  ``footprint_window_m`` (in pixels at the median centre depth; a little smaller in metres on
  nearer surfaces), sampled on a grid of the
  footprint at most ``window/√2`` apart, which over-covers (never under-covers, at any angle)
  the footprint by up to about half a window. The palm test, the costliest, is evaluated only
  where the other four pass; elsewhere it counts as failed.
- **Score** (deterministic, larger is better):
  ``w_a·antipodal − w_b·balance + w_c·centreness − w_o·opening/max(openings)
  − failure_penalty·n_failed``, where ``antipodal = (cos α − cos α_max)/(1 − cos α_max)``
  clipped to [−1, 1] for the worse end's angle α (1 = both normals exactly along the axis),
  ``balance = |L − R| / (opening/2)`` prefers centres in the middle of the run, ``centreness``
  = foreground fraction of the ``(2·centre_radius_px+1)²`` window around the pixel, and
  ``n_failed`` counts the failed tests among *fit*, *antipodal*, *gap*, *fingers* and *palm*.
  With the default penalty every candidate passing all tests ranks above every one failing one;
  failing candidates are kept (ranked last) so a frame still offers ``n_candidates``.
- **Ranking and NMS.** Candidates (one per centre and angle) are sorted by score (exact ties
  broken by uniform keys from ``rng``, so the result is a pure function of the frame, the params
  and the rng state); greedy non-maximum suppression then keeps a candidate unless an already
  kept one lies within ``nms_radius_px`` pixels AND its angle differs (modulo π) by less than
  ``nms_angle_tol_rad``. On object hypotheses from depth a first pass keeps at most
  ``max_per_instance`` passing candidates per hypothesis (``spread``), a second fills up. The first ``n_candidates`` kept, in rank order, are returned with
  ``index`` = rank and ``candidate_id = hash_ids(frame_id, "candidate", index)``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pyarrow as pa
from scipy.ndimage import maximum_filter

from graspforge.schemas import CANDIDATES

from graspforge.stages.common.randomness import hash_ids
from graspforge.stages.common.tables import table, vec3
from graspforge.stages.common.errors import BadInput
from graspforge.stages.scene.rgbd import Frame
from graspforge.stages.common.gripper import FRANKA_PANDA, GripperSpec

__all__ = ["CandidateParams", "generate_candidates", "make_candidates", "table_z",
           "workspace_bounds", "backproject", "project", "prepare", "Prepared",
           "metric_box_applies", "evaluate_lines"]


def _pair(name: str, value) -> tuple[float, float]:
    try:
        lo, hi = (float(x) for x in value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a pair (low, high) in m, got {value!r}") from None
    if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
        raise ValueError(f"{name} must be finite with low < high, got {value!r}")
    return lo, hi


@dataclass(frozen=True)
class CandidateParams:
    """Parameters of :func:`generate_candidates`.

    Attributes
    ----------
    n_candidates : int
        Candidates kept per frame (fewer when the frame does not offer enough).
    n_angles : int
        In-plane angles ``kπ/n_angles``, ``k = 0 … n_angles−1``.
    openings : tuple of float
        Jaw openings a candidate may get (the smallest that clears its run), m.
    grasp_depth_m : float
        Grasp centre below the surface point along the approach, at most, m (see the module
        docstring: the centre stays ``fingertip_beyond_center_m + tip_clearance_m`` above the
        table).
    fingertip_beyond_center_m : float or None
        How far the fingertips reach beyond the centre along the approach, m; None (default) =
        the gripper's ``center_depth_m`` (0.015 m for the Franka hand).
    tip_clearance_m : float
        Smallest fingertip height above the table the centre clamp keeps, m.
    min_height_m : float
        Foreground threshold above the table plane when the frame has no masks, m.
    min_height_per_m2 : float
        Added to it per squared metre of depth (``min_height_m + min_height_per_m2 · z²``: about
        three standard deviations of RGB-D axial noise at 1.2 m), 1/m.
    workspace_x, workspace_y : (float, float)
        Workspace box in the base frame, m.
    workspace_z : (float, float)
        Workspace z range relative to the table top, m.
    stride_px : int
        Spacing of the centre grid, px.
    margin_px : int
        Grid distance from the image border, px.
    nms_radius_px : float
        Suppression radius between centres, px.
    nms_angle_tol_rad : float
        Candidates closer than ``nms_radius_px`` suppress each other only if their angles differ
        by less than this (modulo π), rad.
    line_step_m : float
        Sample spacing of the closing line, m.
    jaw_clearance_m : float
        Smallest gap between a run end and the finger's inner face, m.
    friction_coef : float
        Friction coefficient of the antipodal test (cone half-angle ``atan(friction_coef)``).
    normal_tolerance_rad : float
        Added to the cone half-angle (normal estimation and angle discretisation), rad.
    normal_radius_px : int
        Half-size of the silhouette-normal window, px.
    height_tolerance_m : float
        Obstacles must rise more than this above the fingertips / palm bottom to block, m.
    footprint_window_m : float
        Side of the max-filter window of the finger and palm footprint tests, m.
    gripper : GripperSpec
        Finger and palm sizes of the jaw-clearance tests (the catalog's gripper in a pipeline).
    centre_radius_px : int
        Half-size of the centreness window, px.
    antipodal_weight, balance_weight, centre_weight, opening_weight : float
        Weights ``w_a``, ``w_b``, ``w_c``, ``w_o`` of the score (see the module docstring).
    failure_penalty : float
        Subtracted from the score per failed test.
    use_masks : bool
        Take the frame's instance masks (rendered ground truth, or a capture's segmask) as the
        foreground and the object hypotheses when it has them; False: always segment the depth
        (the rendered scenes then test the logic real frames get).
    min_instance_area_m2 : float
        Depth segments with a smaller surface area are noise, not objects, m².
    max_instance_extent_m : float
        Depth segments longer than this (along their main axis on the support) are structure
        (bin walls, robot parts, furniture), not objects, m.
    border_extent_m : float
        Depth segments touching the image border and longer than this are structure (a robot
        base or turntable running off the image), m.
    instance_jump_m, instance_jump_per_m : float
        Neighbouring foreground pixels whose depths differ by more than
        ``instance_jump_m + instance_jump_per_m · z`` belong to different segments.
    structure_gap_m, thin_structure_m : float
        Sensor holes up to ``structure_gap_m`` wide are bridged when telling structure from
        objects: a segment thinner than ``thin_structure_m`` (minor extent) that belongs to a
        bridged whole longer than ``max_instance_extent_m`` is structure (a bin wall broken
        into pieces by structured-light holes), m.
    wall_height_m : float
        A segment thinner than ``thin_structure_m``, at least three times as long as it is
        thin and rising more than this above the support is a wall or a piece of one (a bin
        wall cut up by holes), not an object lying there, m.
    instance_erosion_px : int
        The jump-free foreground is eroded by this many pixels before its components are
        labelled (the eroded-away pixels then join the nearest component), px.
    max_per_instance : int
        Candidates per object hypothesis before the others get theirs; 0 (default) =
        ``ceil(n_candidates / hypotheses)`` (candidates spread over the objects), then the rest
        in rank order.
    spread : str
        Where that cap applies: ``"depth"`` (default: object hypotheses segmented from depth,
        i.e. real frames and ``use_masks=False``; rendered scenes with their ground-truth masks
        keep the plain rank order their labels were measured with), ``"always"`` or ``"never"``.
    reference_width_px : int
        ``stride_px``, ``margin_px`` and ``nms_radius_px`` hold for images up to this wide;
        wider images scale them by ``width / reference_width_px`` (a 1280-pixel frame gets a
        centre every 8 px: the same density on the objects, a quarter of the lines).
    max_fill_px : int
        Invalid depth within this many pixels of valid depth is filled with the nearest valid
        depth for the geometry (foreground, segments, closing lines); centres stay on real depth.
    """

    n_candidates: int = 60
    n_angles: int = 8
    openings: tuple[float, ...] = (0.04, 0.06, 0.08)
    grasp_depth_m: float = 0.02
    fingertip_beyond_center_m: float | None = None
    tip_clearance_m: float = 0.005
    min_height_m: float = 0.005
    min_height_per_m2: float = 0.003
    workspace_x: tuple[float, float] = (0.2, 0.8)
    workspace_y: tuple[float, float] = (-0.4, 0.4)
    workspace_z: tuple[float, float] = (-0.02, 0.4)
    stride_px: int = 4
    margin_px: int = 8
    nms_radius_px: float = 10.0
    nms_angle_tol_rad: float = math.pi / 4
    line_step_m: float = 0.0015
    jaw_clearance_m: float = 0.005
    friction_coef: float = 0.5
    normal_tolerance_rad: float = 0.05
    normal_radius_px: int = 3
    height_tolerance_m: float = 1e-4
    footprint_window_m: float = 0.01
    gripper: GripperSpec = FRANKA_PANDA
    centre_radius_px: int = 5
    antipodal_weight: float = 0.5
    balance_weight: float = 0.5
    centre_weight: float = 0.25
    opening_weight: float = 0.1
    failure_penalty: float = 4.0
    use_masks: bool = True
    min_instance_area_m2: float = 3e-4
    max_instance_extent_m: float = 0.35
    border_extent_m: float = 0.12
    instance_jump_m: float = 0.004
    instance_jump_per_m: float = 0.005
    instance_erosion_px: int = 2
    structure_gap_m: float = 0.03
    thin_structure_m: float = 0.02
    wall_height_m: float = 0.04
    max_per_instance: int = 0
    spread: str = "depth"
    max_fill_px: int = 12
    reference_width_px: int = 640

    def __post_init__(self) -> None:
        if not isinstance(self.gripper, GripperSpec):
            raise ValueError(f"gripper must be a GripperSpec, got {type(self.gripper).__name__}")
        if self.spread not in ("depth", "always", "never"):
            raise ValueError(f"spread must be depth, always or never, got {self.spread!r}")
        if not isinstance(self.use_masks, bool):
            raise ValueError(f"use_masks must be true or false, got {self.use_masks!r}")
        for f in ("max_per_instance", "max_fill_px", "instance_erosion_px"):
            v = getattr(self, f)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 0:
                raise ValueError(f"{f} must be a non-negative integer, got {v!r}")
        for f in ("n_candidates", "n_angles", "stride_px", "reference_width_px"):
            v = getattr(self, f)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
                raise ValueError(f"{f} must be a positive integer, got {v!r}")
        for f in ("margin_px", "centre_radius_px", "normal_radius_px"):
            v = getattr(self, f)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 0:
                raise ValueError(f"{f} must be a non-negative integer, got {v!r}")
        if self.normal_radius_px < 1:
            raise ValueError(f"normal_radius_px must be >= 1, got {self.normal_radius_px!r}")
        ops = tuple(float(o) for o in self.openings)
        if not ops or any(not (math.isfinite(o) and o > 0) for o in ops):
            raise ValueError(f"openings must be positive sizes in m, got {self.openings!r}")
        object.__setattr__(self, "openings", ops)
        for f in ("workspace_x", "workspace_y", "workspace_z"):
            object.__setattr__(self, f, _pair(f, getattr(self, f)))
        if self.fingertip_beyond_center_m is None:
            object.__setattr__(self, "fingertip_beyond_center_m",
                               float(self.gripper.center_depth_m)
                               if isinstance(self.gripper, GripperSpec) else None)
        for f in ("grasp_depth_m", "fingertip_beyond_center_m", "tip_clearance_m",
                  "min_height_m", "nms_radius_px", "nms_angle_tol_rad", "jaw_clearance_m",
                  "friction_coef", "normal_tolerance_rad", "height_tolerance_m",
                  "antipodal_weight", "balance_weight", "centre_weight", "opening_weight",
                  "failure_penalty", "min_instance_area_m2", "max_instance_extent_m",
                  "border_extent_m", "instance_jump_m", "instance_jump_per_m",
                  "structure_gap_m", "thin_structure_m", "wall_height_m", "min_height_per_m2"):
            v = getattr(self, f)
            if isinstance(v, bool) or not isinstance(v, (int, float, np.floating, np.integer)):
                raise ValueError(f"{f} must be a number, got {v!r}")
            v = float(v)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{f} must be finite and >= 0, got {getattr(self, f)!r}")
            object.__setattr__(self, f, v)
        for f in ("line_step_m", "footprint_window_m"):
            v = getattr(self, f)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and 0 < v <= 0.05):
                raise ValueError(f"{f} must lie in (0, 0.05] m, got {v!r}")
            object.__setattr__(self, f, float(v))

    def pixel_scale(self, width: int) -> float:
        """Factor of the pixel-sized params for an image ``width`` pixels wide (>= 1)."""
        return max(1.0, float(width) / float(self.reference_width_px))

    @property
    def min_center_height_m(self) -> float:
        """Lowest centre height above the table the clamp allows, m."""
        return self.fingertip_beyond_center_m + self.tip_clearance_m


# -- shared RGB-D helpers (also used by descriptors and replicas) ----------------------------
def table_z(frame: Frame) -> float:
    """Height of the table top in the base frame, m: ``layout.table_z`` (rendered scenes); for
    a real frame with a declared pose, the base z of the support plane below the camera; else 0
    (a base frame estimated from the support plane has z = 0 on it)."""
    if frame.layout is not None:
        return float(frame.layout.table_z)
    if frame.support_plane is not None and frame.info.get("pose_source") == "declared":
        n, d = np.asarray(frame.support_plane[:3], dtype=np.float64), float(frame.support_plane[3])
        T = np.asarray(frame.cam_to_base, dtype=np.float64)
        return float(T[2, :3] @ (-d * n) + T[2, 3])
    return 0.0


def metric_box_applies(frame: Frame) -> bool:
    """Whether the base-frame workspace box (x and y) means anything for this frame: not when
    the base frame was only estimated from the support plane (its origin is the camera's foot,
    not the robot); the height range applies always."""
    return frame.info.get("pose_source") != "support"


def workspace_bounds(frame: Frame, wx, wy, wz) -> tuple[np.ndarray, np.ndarray]:
    """The workspace box ``(lo, hi)``, float64 (3,) each, base frame, m (z shifted by the
    table height, see :func:`table_z`)."""
    tz = table_z(frame)
    lo = np.array([wx[0], wy[0], wz[0] + tz])
    hi = np.array([wx[1], wy[1], wz[1] + tz])
    return lo, hi


def backproject(K: np.ndarray, u, v, z) -> np.ndarray:
    """Camera-frame points of pixels ``(u, v)`` at depth ``z``.

    Parameters
    ----------
    K : float64 (3, 3)
    u, v, z : arrays of one broadcast shape S (px, px, m)

    Returns
    -------
    float64 (*S, 3)
        ``((u − cx) z / fx, (v − cy) z / fy, z)`` (zero skew assumed).
    """
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    z = np.asarray(z, dtype=np.float64)
    return np.stack(np.broadcast_arrays((np.asarray(u) - cx) * z / fx,
                                        (np.asarray(v) - cy) * z / fy, z), axis=-1)


def project(K: np.ndarray, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixel coordinates ``(u, v)`` (float64, shape ``p.shape[:-1]``) of camera-frame points
    ``p`` (…, 3); points at or behind the camera (z ≤ 1e-9) give NaN."""
    z = p[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        zs = np.where(z > 1e-9, z, np.nan)
        return K[0, 0] * p[..., 0] / zs + K[0, 2], K[1, 1] * p[..., 1] / zs + K[1, 2]


def _box_sum(S: np.ndarray, v0, v1, u0, u1):
    """Sums of an image over boxes ``[v0, v1) × [u0, u1)`` from its zero-padded integral image
    ``S`` (H+1, W+1); the bounds are integer arrays already clipped to the image."""
    return S[v1, u1] - S[v0, u1] - S[v1, u0] + S[v0, u0]


def _integral(img: np.ndarray) -> np.ndarray:
    S = np.zeros((img.shape[0] + 1, img.shape[1] + 1), dtype=np.float64)
    np.cumsum(img, axis=0, out=S[1:, 1:])
    np.cumsum(S[1:, 1:], axis=1, out=S[1:, 1:])
    return S


def _approach_cam(frame: Frame) -> np.ndarray:
    R = np.asarray(frame.cam_to_base, dtype=np.float64)[:3, :3]
    return R.T @ np.array([0.0, 0.0, -1.0])


def _axes(approach: np.ndarray, angles: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit closing axes (A, 3) perpendicular to ``approach`` for image angles ``angles`` (A,),
    and a validity flag (False where the image direction is almost parallel to the approach)."""
    d = np.stack([np.cos(angles), np.sin(angles), np.zeros_like(angles)], axis=-1)
    x = d - (d @ approach)[:, None] * approach[None, :]
    n = np.linalg.norm(x, axis=-1)
    ok = n > 0.1
    return x / np.where(ok, n, 1.0)[:, None], ok


def _depth_offsets(frame: Frame, surf: np.ndarray, grasp_depth_m: float,
                   min_center_height_m: float) -> np.ndarray:
    """How far each centre moves along the approach from its surface point ``surf`` (…, 3,
    camera frame): ``clip(h − min_center_height_m, 0, grasp_depth_m)`` with ``h`` the point's
    height above the table (the approach is vertical, so this is the drop in height)."""
    T = np.asarray(frame.cam_to_base, dtype=np.float64)
    h = surf @ T[2, :3] + T[2, 3] - table_z(frame)
    return np.clip(h - min_center_height_m, 0.0, grasp_depth_m)


def make_candidates(frame: Frame, u, v, angle, opening, *, grasp_depth_m: float = 0.01,
                    min_center_height_m: float = -math.inf, score=None) -> pa.Table:
    """A CANDIDATES table for given pixels, angles and openings (in the given order).

    The same construction as :func:`generate_candidates` (top-down approach, axis from the
    angle, centre up to ``grasp_depth_m`` below the surface but at least
    ``min_center_height_m`` above the table, see the module docstring), without selection:
    tests, hand-made candidates and re-evaluations use it. The defaults (a plain 1 cm offset,
    no clamp) are the historical ones hand-made candidates rely on; pass
    ``grasp_depth_m=p.grasp_depth_m, min_center_height_m=p.min_center_height_m`` of a
    :class:`CandidateParams` ``p`` to reproduce :func:`generate_candidates`. Invalid depth at a
    pixel raises.

    Parameters
    ----------
    frame : Frame
    u, v : array_like (C,)
        Centre pixel column and row (rounded to the nearest pixel to read the depth).
    angle : array_like (C,)
        In-plane angle of the closing axis, rad.
    opening : array_like (C,)
        Jaw opening, m.
    grasp_depth_m : float
    min_center_height_m : float
        Lowest centre height above the table (``-inf``: a plain ``grasp_depth_m`` offset).
    score : array_like (C,) or None
        Stored in the ``score`` column (NaN when None).

    Returns
    -------
    pyarrow.Table
        CANDIDATES schema, ``index`` = row order.

    Raises
    ------
    BadInput
        Where the depth at a centre pixel is invalid or off the image.
    """
    u = np.asarray(u, dtype=np.float64).reshape(-1)
    v = np.asarray(v, dtype=np.float64).reshape(-1)
    angle = np.broadcast_to(np.asarray(angle, dtype=np.float64), u.shape)
    opening = np.broadcast_to(np.asarray(opening, dtype=np.float64), u.shape)
    h, w = frame.shape
    iu, iv = np.rint(u).astype(np.int64), np.rint(v).astype(np.int64)
    if np.any((iu < 0) | (iu >= w) | (iv < 0) | (iv >= h)):
        raise BadInput("candidate pixel outside the image")
    z = np.asarray(frame.depth, dtype=np.float64)[iv, iu]
    if not np.all(np.isfinite(z)):
        raise BadInput("invalid depth at a candidate centre pixel")
    a = _approach_cam(frame)
    axes, ok = _axes(a, angle)
    if not np.all(ok):
        raise BadInput("closing axis parallel to the approach (camera looks along the table)")
    p = backproject(frame.K, u, v, z)
    d = _depth_offsets(frame, p, float(grasp_depth_m), float(min_center_height_m))
    centre = p + d[:, None] * a
    obj = (np.asarray(frame.masks)[iv, iu].astype(np.int32) if frame.masks is not None
           else np.full(u.shape, -1, dtype=np.int32))
    sc = np.full(u.shape, np.nan) if score is None else np.asarray(score, dtype=np.float64)
    return _table(frame, u, v, angle, opening, centre, axes, np.broadcast_to(a, centre.shape),
                  obj, sc)


def _table(frame, u, v, angle, opening, centre, axis, approach, obj, score, instance=None,
           valid_fraction=None) -> pa.Table:
    T = np.asarray(frame.cam_to_base, dtype=np.float64)
    R, t = T[:3, :3], T[:3, 3]
    n = len(u)
    instance = np.maximum(obj, 0) if instance is None else instance
    valid_fraction = np.full(n, np.nan) if valid_fraction is None else valid_fraction
    idx = np.arange(n, dtype=np.int64)
    cols = {
        "candidate_id": pa.array(hash_ids(frame.frame_id, "candidate", idx), type=pa.int64()),
        "frame_id": pa.array([frame.frame_id] * n, type=pa.string()),
        "index": pa.array(idx.astype(np.int32), type=pa.int32()),
        "u": pa.array(u, type=pa.float64()), "v": pa.array(v, type=pa.float64()),
        "angle": pa.array(np.asarray(angle, dtype=np.float64), type=pa.float64()),
        "opening": pa.array(np.asarray(opening, dtype=np.float64), type=pa.float64()),
        "center": vec3(centre), "axis": vec3(axis), "approach": vec3(approach),
        "center_base": vec3(centre @ R.T + t), "axis_base": vec3(axis @ R.T),
        "approach_base": vec3(approach @ R.T),
        "object_index": pa.array(obj, type=pa.int32()),
        "score": pa.array(score, type=pa.float64()),
        "instance": pa.array(np.asarray(instance, dtype=np.int32), type=pa.int32()),
        "valid_depth_fraction": pa.array(np.asarray(valid_fraction, dtype=np.float64),
                                         type=pa.float64()),
    }
    return table(cols, CANDIDATES.schema)


@dataclass
class Prepared:
    """Per-pixel inputs of the candidate search of one frame (see :func:`prepare`).

    Attributes
    ----------
    depth : float64 (H, W)
        Depth with small holes filled (nearest valid pixel within ``max_fill_px``), NaN else.
    real : bool (H, W)
        Pixels whose depth was measured (not filled).
    height : float64 (H, W)
        Height above the support surface (or table), m; ``-inf`` where ``depth`` is NaN.
    workspace : bool (H, W)
        Pixels candidates may be centred on.
    foreground : bool (H, W)
        Object pixels (of the hypotheses): inside the workspace, or within the automatic
        workspace's margin of it.
    labels : int32 (H, W)
        Object hypothesis of each foreground pixel (1..n), 0 elsewhere.
    n_instances : int
    source : str
        ``"masks"`` or ``"depth"``: where the foreground came from.
    dropped : dict
        Depth segments left out, by reason (``small``, ``long``, ``border``).
    """

    depth: np.ndarray
    real: np.ndarray
    height: np.ndarray
    workspace: np.ndarray
    foreground: np.ndarray
    labels: np.ndarray
    n_instances: int
    source: str
    dropped: dict


def _fill(depth: np.ndarray, max_px: int) -> np.ndarray:
    """Invalid pixels within ``max_px`` of a valid one take the nearest valid depth."""
    from scipy import ndimage

    valid = np.isfinite(depth)
    if valid.all() or not valid.any() or max_px <= 0:
        return depth.copy()
    dist, (iv, iu) = ndimage.distance_transform_edt(~valid, return_indices=True)
    out = depth[iv, iu]
    out[dist > max_px] = np.nan
    return out


def _heights(frame: Frame, depth: np.ndarray) -> np.ndarray:
    """Height above the table or support plane of every pixel, m (NaN where depth is NaN)."""
    K = np.asarray(frame.K, dtype=np.float64)
    if frame.layout is None and frame.support_plane is not None:
        from graspforge.stages.scene.support import heights

        return heights(depth, K, frame.support_plane)
    T = np.asarray(frame.cam_to_base, dtype=np.float64)
    h, w = depth.shape
    u = (np.arange(w, dtype=np.float64) - K[0, 2]) / K[0, 0]
    v = (np.arange(h, dtype=np.float64) - K[1, 2]) / K[1, 1]
    return depth * (T[2, 0] * u[None, :] + T[2, 1] * v[:, None] + T[2, 2]) + T[2, 3] - table_z(frame)


def _extents(ll: np.ndarray, P: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Major and minor extents (m) of labelled points on the base x–y plane: the lengths of
    uniform bars with the points' variances along their principal axes (``sqrt(12 λ)``)."""
    c = np.maximum(np.bincount(ll, minlength=n + 1).astype(np.float64), 1.0)
    mx = np.bincount(ll, weights=P[:, 0], minlength=n + 1) / c
    my = np.bincount(ll, weights=P[:, 1], minlength=n + 1) / c
    dx, dy = P[:, 0] - mx[ll], P[:, 1] - my[ll]
    sxx = np.bincount(ll, weights=dx * dx, minlength=n + 1) / c
    syy = np.bincount(ll, weights=dy * dy, minlength=n + 1) / c
    sxy = np.bincount(ll, weights=dx * dy, minlength=n + 1) / c
    r = np.sqrt(0.25 * (sxx - syy) ** 2 + sxy ** 2)
    return np.sqrt(12.0 * (0.5 * (sxx + syy) + r)), np.sqrt(12.0 * np.maximum(0.5 * (sxx + syy) - r, 0.0))


def _through_holes(fg: np.ndarray, hole: np.ndarray, r: float) -> tuple[np.ndarray, int]:
    """Components of the foreground closed by a disc of radius ``r`` px across invalid depth
    only (a wall broken by sensor holes is one structure again; table pixels still separate
    objects), on a grid of cells about ``r / 8`` px wide (a coarse test: structure or not).

    Returns
    -------
    labels : int32 (H, W)
        Each pixel's closed component (0: none), constant over a cell.
    n : int
    """
    from scipy import ndimage

    h, w = fg.shape
    c = max(1, int(r // 8))
    hc, wc = -(-h // c), -(-w // c)

    def cells(a, how):
        pad = np.zeros((hc * c, wc * c), dtype=bool)
        pad[:h, :w] = a
        b = pad.reshape(hc, c, wc, c)
        return b.any(axis=(1, 3)) if how == "any" else b.all(axis=(1, 3))

    f, holes = cells(fg, "any"), cells(hole | fg, "all") & ~cells(fg, "all")
    rc = r / c
    if rc >= 1 and hole.any() and f.any():
        dil = ndimage.distance_transform_edt(~f) <= rc
        closed = ndimage.distance_transform_edt(np.pad(dil, 1))[1:-1, 1:-1] > rc
        f = f | (closed & (holes | f))
    lab, n = ndimage.label(f)
    return np.repeat(np.repeat(lab, c, axis=0), c, axis=1)[:h, :w], int(n)


def _bbox(mask: np.ndarray, pad: int) -> tuple[slice, slice]:
    """The slices of ``mask``'s bounding box grown by ``pad`` (clipped to the image)."""
    rows, cols = np.flatnonzero(mask.any(axis=1)), np.flatnonzero(mask.any(axis=0))
    h, w = mask.shape
    return (slice(max(0, rows[0] - pad), min(h, rows[-1] + pad + 1)),
            slice(max(0, cols[0] - pad), min(w, cols[-1] + pad + 1)))


def _segments(frame: Frame, depth: np.ndarray, fg: np.ndarray, p: "CandidateParams",
              hole: np.ndarray | None = None, above: np.ndarray | None = None,
              height: np.ndarray | None = None) -> tuple[np.ndarray, int, dict]:
    """Object hypotheses from depth: 4-connected foreground pixels without a depth jump
    between them (connected in 3-D, not only in the image), jump pixels given to the nearest
    segment; segments too small, too long, or long and running off the image are dropped, and
    so are thin segments (minor extent below ``thin_structure_m``) of a structure that is long
    once the foreground is closed across sensor holes (bin walls broken by holes)."""
    from scipy import ndimage

    z = np.where(fg, depth, np.nan)
    thr = p.instance_jump_m + p.instance_jump_per_m * np.nan_to_num(z, nan=0.0)
    with np.errstate(invalid="ignore"):
        jh = (np.abs(z[:, 1:] - z[:, :-1]) > np.maximum(thr[:, 1:], thr[:, :-1])) & fg[:, 1:] & fg[:, :-1]
        jv = (np.abs(z[1:] - z[:-1]) > np.maximum(thr[1:], thr[:-1])) & fg[1:] & fg[:-1]
    edge = np.zeros_like(fg)
    edge[:, 1:] |= jh
    edge[:, :-1] |= jh
    edge[1:] |= jv
    edge[:-1] |= jv
    # eroded cores: thin bridges (a shadowed seam between touching objects) do not join them
    core = ndimage.binary_erosion(fg & ~edge, iterations=p.instance_erosion_px) if p.instance_erosion_px else fg & ~edge
    lab, n = ndimage.label(core)
    dropped = {"small": 0, "long": 0, "border": 0}
    if n == 0:
        return np.zeros(fg.shape, np.int32), 0, dropped
    if (fg & (lab == 0)).any():  # jump and eroded pixels join the nearest core (fg's box)
        box = _bbox(fg, 1)
        sub = lab[box]
        _, (iv, iu) = ndimage.distance_transform_edt(sub == 0, return_indices=True)
        lab = np.zeros_like(lab)
        lab[box] = np.where(fg[box], sub[iv, iu], 0)
    K = np.asarray(frame.K, dtype=np.float64)
    T = np.asarray(frame.cam_to_base, dtype=np.float64)
    vv, uu = np.nonzero(lab)
    ll = lab[vv, uu]
    zz = depth[vv, uu]
    P = backproject(K, uu, vv, zz) @ T[:3, :3].T + T[:3, 3]
    area = np.bincount(ll, weights=zz * zz / (K[0, 0] * K[1, 1]), minlength=n + 1)
    extent, minor = _extents(ll, P, n)
    h, w = fg.shape
    # structures broken by holes: close across invalid depth, measure the closed components
    in_long = np.zeros(n + 1, dtype=bool)
    if hole is not None and hole.any():
        # on everything above the support, inside the workspace or not (a wall's pieces in the
        # workspace belong to a wall that runs outside it)
        allfg = fg if above is None else (above | fg)
        r = p.structure_gap_m * float(K[0, 0]) / max(float(np.median(zz)), 1e-6)
        clab, cn = _through_holes(allfg, hole, r)
        if cn:
            av, au = np.nonzero(allfg)
            Pa = backproject(K, au, av, depth[av, au]) @ T[:3, :3].T + T[:3, 3]
            cext, _ = _extents(clab[av, au], Pa, cn)
            long_c = cext > p.max_instance_extent_m
            in_long[np.unique(ll[long_c[clab[vv, uu]]])] = True
    border = np.zeros(n + 1, dtype=bool)
    for edge_labels in (lab[0], lab[-1], lab[:, 0], lab[:, -1]):
        border[edge_labels] = True
    small = area < p.min_instance_area_m2
    long_ = (extent > p.max_instance_extent_m) | (in_long & (minor < p.thin_structure_m))
    if height is not None:  # a wall (piece): thin, elongated and tall, unlike a lying object
        top = np.zeros(n + 1)
        top[1:] = ndimage.maximum(np.where(np.isfinite(height), height, 0.0), labels=lab,
                                  index=np.arange(1, n + 1))
        long_ |= ((minor < p.thin_structure_m) & (extent > 3.0 * minor)
                  & (top > p.wall_height_m))
    off = border & (extent > p.border_extent_m)
    keep = ~(small | long_ | off)
    keep[0] = False
    dropped = {"small": int(small[1:].sum()), "long": int((long_ & ~small)[1:].sum()),
               "border": int((off & ~small & ~long_)[1:].sum())}
    new = np.zeros(n + 1, dtype=np.int32)
    new[keep] = np.arange(1, int(keep.sum()) + 1, dtype=np.int32)
    return new[lab], int(keep.sum()), dropped


def _grown(ws: np.ndarray, r: float) -> np.ndarray:
    """The workspace grown back by the automatic workspace's margin ``r`` px: objects are
    segmented over the whole support region (an object at its edge keeps its outline), their
    centres stay inside the workspace."""
    from scipy import ndimage

    if r < 1 or ws.all() or not ws.any():
        return ws
    box = _bbox(ws, int(np.ceil(r)) + 1)
    out = np.zeros_like(ws)
    out[box] = ndimage.distance_transform_edt(~ws[box]) <= r
    return out


def prepare(frame: Frame, p: "CandidateParams") -> Prepared:
    """Filled depth, heights, workspace, foreground and object hypotheses of a frame.

    Foreground (choice): with ``use_masks`` and masks on the frame, ``masks > 0`` (inside a
    workspace the catalog declared; the automatic one is not needed then); else the pixels
    more than ``min_height_m`` above the support surface (real frames without a layout) or the
    table (rendered scenes and frames without a support plane) inside the frame's workspace,
    segmented into hypotheses by :func:`_segments`.
    """
    raw = np.asarray(frame.depth, dtype=np.float64)
    real = np.isfinite(raw)
    masked = p.use_masks and frame.masks is not None
    # holes are filled where the objects come from depth; with masks their extent is known and
    # invalid depth stays free space (the rule rendered scenes' labels were measured with)
    depth = raw if masked else _fill(raw, p.max_fill_px)
    valid = np.isfinite(depth)
    height = _heights(frame, depth)
    height = np.where(valid, height, -np.inf)
    ws = (np.ones(raw.shape, dtype=bool) if frame.workspace is None
          else np.asarray(frame.workspace, dtype=bool))
    if masked:
        if frame.info.get("workspace_source") in (None, "auto", "none"):
            ws = np.ones(raw.shape, dtype=bool)
        m = np.asarray(frame.masks)
        fg = (m > 0) & valid & ws
        labels = np.where(fg, m, 0).astype(np.int32)
        n = int(len(np.unique(labels[labels > 0])))
        return Prepared(depth, real, height, ws, fg, labels, n, "masks", {})
    # the threshold grows with range like the sensor's axial noise (far table = speckle)
    above = valid & (height > p.min_height_m + p.min_height_per_m2 * np.square(np.nan_to_num(depth)))
    fg = above & _grown(ws, float(frame.info.get("workspace_margin_px", 0.0)))
    labels, n, dropped = _segments(frame, depth, fg, p, hole=~real, above=above, height=height)
    return Prepared(depth, real, height, ws, labels > 0, labels, n, "depth", dropped)


def _nms(order_u, order_v, order_ang, n_keep: int, radius: float, tol: float,
         group=None, cap: int | None = None, first=None) -> np.ndarray:
    """Greedy NMS over candidates already in rank order; returns the kept positions (in the
    order kept).

    With ``group``, ``cap`` and ``first``: a first pass keeps only ``first`` candidates and at
    most ``cap`` per group (object hypothesis), so the best grasps of every object come before
    the tenth of one; a second pass then fills up to ``n_keep`` from everything left, in rank
    order, still suppressing neighbours of every kept candidate."""
    m = len(order_u)
    alive = np.ones(m, dtype=bool)
    kept: list[int] = []
    r2 = radius * radius

    def take(i):
        kept.append(i)
        alive[i] = False
        d2 = (order_u - order_u[i]) ** 2 + (order_v - order_v[i]) ** 2
        da = np.abs(order_ang - order_ang[i]) % np.pi
        da = np.minimum(da, np.pi - da)
        alive[:] &= ~((d2 <= r2) & (da < tol))

    if group is not None and cap is not None and first is not None and m:
        group = np.asarray(group)
        counts: dict[int, int] = {}
        eligible = np.asarray(first, dtype=bool).copy()
        while len(kept) < n_keep:
            cand = np.flatnonzero(alive & eligible)
            if not len(cand):
                break
            i = int(cand[0])
            gi = int(group[i])
            if counts.get(gi, 0) >= cap:
                eligible &= group != gi  # this object has its share for now
                continue
            counts[gi] = counts.get(gi, 0) + 1
            take(i)
    while m and len(kept) < n_keep:
        i = int(np.argmax(alive))
        if not alive[i]:
            break
        take(i)
    return np.asarray(kept, dtype=np.int64)


def _gather(img: np.ndarray, u: np.ndarray, v: np.ndarray, fill):
    """``img`` at the pixels nearest to float coordinates ``(u, v)``; ``fill`` off the image
    (or at NaN coordinates)."""
    h, w = img.shape
    ok = np.isfinite(u) & np.isfinite(v) & (u > -0.5) & (u < w - 0.5) & (v > -0.5) & (v < h - 0.5)
    iu = np.clip(np.rint(np.where(ok, u, 0.0)), 0, w - 1).astype(np.int64)
    iv = np.clip(np.rint(np.where(ok, v, 0.0)), 0, h - 1).astype(np.int64)
    return np.where(ok, img[iv, iu], fill)


def _grid(size: float, window: float) -> np.ndarray:
    """Offsets ``(i + ½)·size/n − size/2`` of ``n = ceil(size·√2/window)`` samples across
    ``size``: every point of a footprint sampled on such grids (in any orientation) lies within
    half a window, along both image axes, of a sample, so max-filtering with square windows of
    side ``window`` and sampling the grid never under-covers the footprint."""
    n = max(1, int(math.ceil(size * math.sqrt(2.0) / window)))
    return (np.arange(n) + 0.5) * (size / n) - 0.5 * size


def _footprint_max(Hmax: np.ndarray, K: np.ndarray, origin: np.ndarray, axes: np.ndarray,
                   ys: np.ndarray, xs: np.ndarray, yv: np.ndarray) -> np.ndarray:
    """Largest value of the max-filtered height image ``Hmax`` over footprint samples.

    ``origin``, ``axes``, ``ys`` (*S, 3): camera-frame footprint centres and its unit in-plane
    directions, ``xs`` (*S, X) offsets along ``axes``, ``yv`` (Y,) offsets along ``ys``;
    returns (*S,) (``-inf`` where every sample is off the image).
    """
    pts = (origin[..., None, None, :] + xs[..., :, None, None] * axes[..., None, None, :]
           + yv[:, None] * ys[..., None, None, :])  # (*S, X, Y, 3)
    u, v = project(K, pts)
    return _gather(Hmax, u, v, -np.inf).max(axis=(-2, -1))


def evaluate_lines(frame: Frame, p: CandidateParams, prep: Prepared | None = None) -> dict:
    """Every (centre, angle) line of a frame with its opening, tests and score (unranked).

    Returns a dict of arrays: ``gu``, ``gv``, ``centre``, ``instance`` (P, …) per centre;
    ``angles``, ``axes`` (A, …) per angle; ``opening``, ``score``, ``valid_depth_fraction`` and
    the boolean tests ``fit``, ``antipodal``, ``gap``, ``fingers``, ``palm`` (P, A);
    ``approach`` (3,). ``prep`` is :func:`prepare`'s result (computed when None).
    """
    g = p.gripper
    prep = prepare(frame, p) if prep is None else prep
    depth = prep.depth
    h, w = depth.shape
    K = np.asarray(frame.K, dtype=np.float64)
    fg = prep.foreground
    T = np.asarray(frame.cam_to_base, dtype=np.float64)
    R, t = T[:3, :3], T[:3, 3]
    tz = table_z(frame)
    hgt = prep.height  # height above the table / support; invalid depth = free (-inf)
    lab = prep.labels
    sc = p.pixel_scale(w)
    m, stride = int(round(p.margin_px * sc)), max(1, int(round(p.stride_px * sc)))
    gv, gu = np.mgrid[m:max(h - m, m):stride, m:max(w - m, m):stride]
    gu, gv = gu.reshape(-1), gv.reshape(-1)
    sel = fg[gv, gu] & prep.real[gv, gu] & prep.workspace[gv, gu]  # measured depth, in the workspace
    gu, gv = gu[sel], gv[sel]
    a = _approach_cam(frame)
    surf = backproject(K, gu, gv, depth[gv, gu])  # (P, 3)
    dd = _depth_offsets(frame, surf, p.grasp_depth_m, p.min_center_height_m)
    centre = surf + dd[:, None] * a
    lo, hi = workspace_bounds(frame, p.workspace_x, p.workspace_y, p.workspace_z)
    cb = centre @ R.T + t
    if not metric_box_applies(frame):  # an estimated base frame: only the height range
        lo[:2], hi[:2] = -np.inf, np.inf
    inside = np.all((cb >= lo) & (cb <= hi), axis=1)
    gu, gv, surf, centre, cb = gu[inside], gv[inside], surf[inside], centre[inside], cb[inside]
    ch = cb[:, 2] - tz  # centre height above the table (P,)
    # centreness: foreground fraction of a window (integral image)
    S = _integral(fg.astype(np.float64))
    r = p.centre_radius_px
    v0, v1 = np.clip(gv - r, 0, h), np.clip(gv + r + 1, 0, h)
    u0, u1 = np.clip(gu - r, 0, w), np.clip(gu + r + 1, 0, w)
    centreness = _box_sum(S, v0, v1, u0, u1) / ((v1 - v0) * (u1 - u0))

    angles = np.arange(p.n_angles) * (np.pi / p.n_angles)
    axes, ok = _axes(a, angles)
    angles, axes = angles[ok], axes[ok]
    ys = np.cross(a[None, :], axes)  # gripper y = z × x (A, 3)
    ops = np.unique(np.asarray(p.openings))  # sorted
    omax = float(ops[-1])
    P, A = len(gu), len(angles)

    # -- the closing line at the surface height: the target's run through the centre
    ds = p.line_step_m
    nh = int(math.ceil(0.5 * omax / ds))
    j = np.arange(-nh, nh + 1)
    pts = (surf[:, None, None, :]
           + (j * ds)[None, None, :, None] * axes[None, :, None, :])  # (P, A, n, 3)
    lu, lv = project(K, pts)
    tl = lab[gv, gu]  # target label (P,)
    tgt = _gather(lab, lu, lv, -1) == tl[:, None, None]
    tgt[..., nh] = True
    hs = _gather(hgt, lu, lv, -np.inf)
    stop = np.zeros(tgt.shape[:-1] + (1,), dtype=bool)
    right = np.argmin(np.concatenate([tgt[..., nh + 1:], stop], -1), -1)  # (P, A)
    left = np.argmin(np.concatenate([tgt[..., :nh][..., ::-1], stop], -1), -1)
    L, Rr = (left + 0.5) * ds, (right + 0.5) * ds
    need = 2.0 * np.maximum(L, Rr) + 2.0 * p.jaw_clearance_m
    k = np.searchsorted(ops, need - 1e-12, side="left")
    fit = (k < len(ops)) & (left < nh) & (right < nh)
    opening = ops[np.minimum(k, len(ops) - 1)]  # (P, A)
    # share of measured (not filled) depth along the closing line between the jaws (on the image)
    on_image = np.isfinite(lu) & np.isfinite(lv) & (lu > -0.5) & (lu < w - 0.5) & (lv > -0.5) & (lv < h - 0.5)
    within = (np.abs(j * ds)[None, None, :] <= 0.5 * opening[..., None]) & on_image
    measured = _gather(prep.real, lu, lv, False)
    valid_frac = (measured & within).sum(-1) / np.maximum(within.sum(-1), 1)

    # gap between each run end and the finger's inner face: no target, nothing above the tips
    tip_h = ch - g.center_depth_m  # (P,)
    jj = np.abs(j)[None, None, :]
    side_run = np.where(j[None, None, :] > 0, right[..., None], left[..., None])
    gap = (jj > side_run) & (jj * ds <= 0.5 * opening[..., None])
    high = hs > (tip_h[:, None, None] + p.height_tolerance_m)
    gap_ok = ~np.any(gap & (tgt | high), axis=-1)

    # -- antipodal test: silhouette normals at both run ends
    rn = p.normal_radius_px
    du, dv = np.meshgrid(np.arange(-rn, rn + 1), np.arange(-rn, rn + 1))
    du, dv = du.reshape(-1), dv.reshape(-1)
    ends = np.stack([nh - left, nh + right], axis=-1)  # (P, A, 2) sample indices
    eu = np.rint(np.take_along_axis(lu, ends, axis=-1))
    ev = np.rint(np.take_along_axis(lv, ends, axis=-1))
    win = _gather(lab, eu[..., None] + du, ev[..., None] + dv, -1) == tl[:, None, None, None]
    nu = -(win * du).sum(-1).astype(np.float64)  # (P, A, 2), outward, image
    nv = -(win * dv).sum(-1).astype(np.float64)
    ray = np.stack([(eu - K[0, 2]) / K[0, 0], (ev - K[1, 2]) / K[1, 1], np.ones_like(eu)], -1)
    dr = np.stack([nu / K[0, 0], nv / K[1, 1], np.zeros_like(nu)], -1)
    # the image direction dr at the end pixel, moved onto the plane normal to the approach
    n3 = dr - ((dr @ a) / (ray @ a))[..., None] * ray
    nn = np.linalg.norm(n3, axis=-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        cosang = np.einsum("paek,ak->pae", n3, axes) * np.array([-1.0, 1.0]) / nn
    cosang = np.where(nn > 1e-12, np.nan_to_num(cosang, nan=-1.0), -1.0).min(axis=-1)
    cmax = math.cos(min(math.atan(p.friction_coef) + p.normal_tolerance_rad, 0.5 * math.pi))
    antipodal_ok = cosang >= cmax
    antipodal = np.clip((cosang - cmax) / max(1.0 - cmax, 1e-12), -1.0, 1.0)

    # -- footprints of the fingers (open at the opening) and the palm: max-filtered heights
    sw = p.footprint_window_m
    zref = float(np.median(centre[:, 2])) if P else 1.0
    rw = max(0, int(round(0.5 * (sw * max(float(K[0, 0]), float(K[1, 1])) / zref - 1.0))))
    Hw = maximum_filter(hgt, size=2 * rw + 1, mode="constant", cval=-np.inf)
    ys = np.broadcast_to(ys[None], (P, A, 3))
    axs = np.broadcast_to(axes[None], (P, A, 3))
    fy = _grid(g.finger_width_m, sw)
    fx = 0.5 * opening[..., None] + _grid(g.finger_thickness_m, sw) + 0.5 * g.finger_thickness_m
    ctr = np.broadcast_to(centre[:, None, :], (P, A, 3))
    fmax = np.maximum(_footprint_max(Hw, K, ctr, axs, ys, fx, fy),
                      _footprint_max(Hw, K, ctr, axs, ys, -fx, fy))
    fingers_ok = fmax <= tip_h[:, None] + p.height_tolerance_m
    # the palm is checked where every other test passes (elsewhere it counts as failed)
    lift = g.finger_length_m - g.center_depth_m  # palm bottom above the centre
    palm_ok = np.zeros((P, A), dtype=bool)
    todo = np.nonzero(fit & gap_ok & fingers_ok & antipodal_ok)
    if len(todo[0]):
        px, py = _grid(g.palm_size_m[0], sw), _grid(g.palm_size_m[1], sw)
        pmax = _footprint_max(Hw, K, ctr[todo] - lift * a, axs[todo], ys[todo],
                              np.broadcast_to(px, (len(todo[0]), len(px))), py)
        palm_ok[todo] = pmax <= ch[todo[0]] + lift + p.height_tolerance_m

    n_failed = ((~fit).astype(np.int64) + ~antipodal_ok + ~gap_ok + ~fingers_ok + ~palm_ok)
    balance = np.abs(L - Rr) / (0.5 * opening)
    score = (p.antipodal_weight * antipodal - p.balance_weight * balance
             + p.centre_weight * centreness[:, None] - p.opening_weight * opening / omax
             - p.failure_penalty * n_failed)
    return {"gu": gu, "gv": gv, "centre": centre, "angles": angles, "axes": axes,
            "approach": a, "opening": opening, "score": score, "fit": fit,
            "antipodal": antipodal_ok, "gap": gap_ok, "fingers": fingers_ok, "palm": palm_ok,
            "antipodal_quality": antipodal, "balance": balance, "instance": tl,
            "valid_depth_fraction": valid_frac}


def generate_candidates(frame: Frame, *, params: CandidateParams,
                        rng: np.random.Generator, stats: dict | None = None) -> pa.Table:
    """Grasp candidates of one frame, in rank order (see the module docstring for the rules).

    Parameters
    ----------
    frame : Frame
    params : CandidateParams
    rng : numpy.random.Generator
        Breaks exact score ties only.
    stats : dict or None
        If given, ``stats["frame"]`` receives the search's frame statistics
        (:func:`graspforge.stages.scene.frame_diagnostics.frame_stats`) for the frame's diagnostics.

    Returns
    -------
    pyarrow.Table
        CANDIDATES schema, at most ``params.n_candidates`` rows, score non-increasing.

    Raises
    ------
    BadInput
        When the frame has no valid depth.
    """
    p = params
    if not np.any(np.isfinite(np.asarray(frame.depth, dtype=np.float64))):
        raise BadInput(f"frame {frame.frame_id}: no valid depth")
    prep = prepare(frame, p)
    e = evaluate_lines(frame, p, prep)
    if stats is not None:
        from graspforge.stages.scene.frame_diagnostics import frame_stats

        stats["frame"] = frame_stats(prep, e if prep.n_instances else None)
    gu, gv, centre, angles, axes, a = (e[k] for k in ("gu", "gv", "centre", "angles", "axes",
                                                        "approach"))
    P, A = len(gu), len(angles)
    score = e["score"]
    opening = e["opening"]
    score = score.reshape(-1)
    opening = opening.reshape(-1)
    pi = np.repeat(np.arange(P), A)
    ai = np.tile(np.arange(A), P)
    tie = rng.random(len(score))
    order = np.lexsort((tie, -score))
    passing = (e["fit"] & e["antipodal"] & e["gap"] & e["fingers"] & e["palm"]).reshape(-1)
    inst = np.asarray(e["instance"], dtype=np.int64)[pi]
    n_inst = len(np.unique(inst[passing])) if passing.any() else 0
    cap = p.max_per_instance or (-(-p.n_candidates // n_inst) if n_inst else p.n_candidates)
    spread = p.spread == "always" or (p.spread == "depth" and prep.source == "depth")
    pos = _nms(gu[pi[order]].astype(np.float64), gv[pi[order]].astype(np.float64),
               angles[ai[order]], p.n_candidates, p.nms_radius_px * p.pixel_scale(frame.shape[1]),
               p.nms_angle_tol_rad,
               group=inst[order] if spread else None, cap=cap, first=passing[order])
    keep = order[np.sort(pos)]  # back in rank order (score non-increasing)
    kp, ka = pi[keep], ai[keep]
    obj = (np.asarray(frame.masks)[gv[kp], gu[kp]].astype(np.int32) if frame.masks is not None
           else np.full(len(keep), -1, dtype=np.int32))
    return _table(frame, gu[kp].astype(np.float64), gv[kp].astype(np.float64), angles[ka],
                  opening[keep], centre[kp], axes[ka], np.broadcast_to(a, (len(keep), 3)), obj,
                  score[keep], inst[keep].astype(np.int32),
                  e["valid_depth_fraction"].reshape(-1)[keep])


# -- the stage ---------------------------------------------------------------------------------
def run(frame: Frame, *, params: CandidateParams, rng):
    """The ``candidates`` stage: the frame's grasp candidates; the search's frame statistics
    ride along as the unit's ``frame_stats`` array (read by ``frame_diagnostics``)."""
    from graspforge.stage import UnitOutput

    stats: dict = {}
    t = generate_candidates(frame, params=params, rng=rng, stats=stats)
    return UnitOutput(table=t, arrays={"frame_stats": stats["frame"]})


def _declare():
    from graspforge.stage import Loaded, Rng, Stage

    return Stage("candidates", run, per="frame", inputs={"frame": Loaded("frames"), "rng": Rng()},
                 outputs=("candidates",), params=CandidateParams, version=3,
                 description="grasp candidates on the objects above the support surface (METHODS B2)")


STAGE = _declare()
