"""Ground-truth feasibility labels of rendered-scene grasp candidates (METHODS B5).

A candidate is **feasible** iff

1. its grasp line, seen in the frame of the target object (the object under its centre,
   ``frame.objects[object_index - 1]``), has mesh-level robustness (METHODS A3) ``≥ τ_pfc``;
2. the open gripper at the candidate pose (base frame) touches nothing: no object of the scene
   (the target included), no bin wall, not the table, not the layout's distractor (a turntable
   or robot base beside the bin);
3. the pose is reachable: centre inside a simple workspace and approach tilt ``≤ max_tilt``.

Choices (all documented here; the numeric ones are :class:`LabelParams` fields):

- **Target.** ``object_index ≥ 1`` selects ``frame.objects[object_index - 1]`` (the mask id under
  the centre, METHODS B1/B2). ``0`` (background) and ``-1`` (unknown) mean no target: ``object_id``,
  ``pfc`` and ``n_samples`` are null and the candidate is infeasible; collision and reach are
  still computed. An index beyond the scene's objects is inconsistent input (:class:`BadInput`).
- **Deformable targets.** A stacked layout's sheets (cloth, glove, mask: METHODS I1) are in the
  collision world (``frame.sheets``, base frame) like any object; a candidate centred on one keeps
  its ``object_id`` but gets no ``pfc`` (rigid-body robustness says nothing about fabric) and is
  never feasible.
- **Robustness in the object frame.** The line ``(center_base, axis_base)`` is mapped into the
  object frame with the inverse of the object's pose (``c_o = Rᵀ(c − t)``, ``v_o = Rᵀv``; the pose
  must be rigid) and labelled by :func:`graspforge.stages.mesh.robustness.label_robustness` on the
  object's mesh, one call per object holding all its candidates, ``grasp_id = candidate_id``.
  The jaws close from the gripper's max opening (A3), so ``pfc`` is the same label the mesh half
  gives the same grasp line. The stored ``pfc`` is the profile's estimator (``dexnet2016``:
  ``(S+1)/(N+2)``; ``dexnet2017``: ``S/N``).
- **Randomness.** Exactly one draw ``seed = rng.integers(0, 2**63)`` per call; every per-object
  robustness call gets a fresh ``np.random.default_rng(seed)``, so each candidate's Monte-Carlo
  stream is ``splitmix64(base(seed) ^ candidate_id)`` whatever object it targets, whatever else is
  in the scene and in whatever order the candidates come. Since the A3 noise lives in the object
  frame, a candidate's ``pfc`` does not depend on where the object is placed.
- **Collision geometry.** The three boxes of :func:`graspforge.stages.common.gripper.gripper_boxes`
  (gripper ``x`` = closing axis, ``z`` = approach; the approach is first made exactly
  perpendicular to the axis) are checked with python-fcl against: each scene object's mesh at its
  pose (one ``BVHModel`` per mesh, cached on the mesh like the ray tables of
  :mod:`graspforge.stages.common.geometry`; only transforms are set), the four bin walls
  (boxes from ``frame.layout``: axis-aligned in the base frame, on the table, ``bin_height`` high,
  ``bin_wall`` thick around ``bin_inner``) and the table (a :data:`TABLE_THICKNESS_M` thick,
  :data:`TABLE_SIZE_M` wide box whose top is ``z = table_z``). A layout with ``bin_height = 0``
  (a tabletop scene) has no walls. The layout's ``distractor`` (``(kind, x, y, size_x, size_y,
  height)``, see :class:`~graspforge.stages.scene.rgbd.Layout`) is a solid obstacle standing on the
  table: a turntable an exact fcl cylinder (the renderer draws the inscribed 64-gon, within
  0.15 mm of it at a 0.12 m radius), a robot base an fcl box.
- **Finger opening** (``finger_opening``): ``"candidate"`` (default) places the fingers' inner
  faces at ``± opening / 2`` — the pre-grasp width the robot commands, which is why candidates
  carry discrete openings (METHODS B2): a narrow opening that clears a neighbour must not be
  marked colliding because a wider one would hit it. Openings above the gripper's maximum are
  clipped to it; a missing/non-finite opening uses the maximum. ``"max"`` always uses the
  gripper's max opening (the Dex-Net convention, pose-only labels). Either way a candidate whose
  opening is narrower than the target collides with the target (the fingers would land on it).
- **Touching.** Every gripper box is shrunk by ``touch_tolerance_m`` on each side before the
  test, so exact face contact (e.g. a fingertip resting on the table top, an inner face flush with
  the object) is not a collision; any real overlap deeper than that is.
- **Surface BVHs.** As in :mod:`graspforge.stages.common.collision`, an object is its surface: a box
  entirely inside an object without touching its surface is not detected (finger boxes sit
  outside the grasp; only a gripper buried in a large object would be missed). Bin walls and
  the table are solid fcl boxes.
- **Broad phase.** World AABBs of the gripper boxes (vectorised) and of every obstacle are
  compared first; fcl is called only on overlapping pairs, palm first, with an early exit at a
  pose's first contact.
- **Reach.** ``reach_min_m ≤ |center_base| ≤ reach_max_m`` (distance from the base origin),
  ``table_z + height_min_m ≤ center_z ≤ table_z + height_max_m`` and the angle between the
  approach and ``−z_base`` ``≤ max_tilt_rad``. A proxy for inverse kinematics, not IK.
- **Real frames** (no objects): supported. ``object_id``/``pfc``/``n_samples`` are null and
  ``feasible`` is False for every candidate; ``collision_free`` is checked against the table,
  bin and distractor when ``frame.layout`` is known (it then ignores the unknown objects) and is
  null when it is not; ``reachable`` is computed, with ``table_z = default_table_z_m`` when there
  is no layout.
- **Degenerate rows** (non-finite centre/axis/approach, or an approach parallel to the axis):
  ``collision_free`` null, ``reachable`` False, infeasible; ``pfc`` null.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import fcl
import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import trimesh

from graspforge import seeds as seeding
from graspforge.schemas import CANDIDATE_LABELS

from graspforge.stages.common.collision import object_bvh
from graspforge.stages.common.errors import BadInput
from graspforge.stages.scene.rgbd import Frame, Layout
from graspforge.stages.common.gripper import FRANKA_PANDA, GripperSpec, gripper_boxes
from graspforge.stages.mesh.robustness import RobustnessParams, label_robustness
from graspforge.stages.common.tables import column_vec3, table, vec3

__all__ = [
    "LabelParams",
    "TABLE_THICKNESS_M",
    "TABLE_SIZE_M",
    "label_candidates",
    "scene_obstacles",
    "SceneCollider",
    "reachable",
]

#: Thickness of the table box below ``z = table_z``, m.
TABLE_THICKNESS_M = 0.05
#: Side of the (square, centred on the base origin) table box, m: wider than any workspace.
TABLE_SIZE_M = 10.0
#: Tolerance of the rigid-pose check (``RᵀR = I``, ``det R = 1``).
_RIGID_TOL = 1e-6


@dataclass(frozen=True)
class LabelParams:
    """Parameters of :func:`label_candidates`.

    Attributes
    ----------
    tau_pfc : float
        Robustness threshold τ_pfc: feasible needs ``pfc ≥ tau_pfc``.
    gripper : GripperSpec
        Gripper whose boxes are checked (default Franka Panda).
    robustness : RobustnessParams or None
        A3 Monte-Carlo parameters; None (default) means profile ``dexnet2016`` with
        ``max_opening_m`` = the gripper's. An explicit value must use the gripper's max opening.
    finger_opening : str
        ``"candidate"`` (fingers at the candidate's opening, clipped to the maximum) or ``"max"``
        (always the gripper's max opening); see the module docstring.
    touch_tolerance_m : float
        Gripper boxes are shrunk by this much on every side: contact closer than this is touching,
        not collision, m.
    max_tilt_rad : float
        Largest angle between the approach and ``−z_base``.
    reach_min_m, reach_max_m : float
        Bounds on the distance of the grasp centre from the base origin, m.
    height_min_m, height_max_m : float
        Bounds on the centre's height above the table top, m.
    default_table_z_m : float
        Table height assumed for the height bounds when the frame has no layout (real frames), m.
    """

    tau_pfc: float = 0.5
    gripper: GripperSpec = FRANKA_PANDA
    robustness: RobustnessParams | None = None
    finger_opening: str = "candidate"
    touch_tolerance_m: float = 1e-4
    max_tilt_rad: float = math.pi / 4
    reach_min_m: float = 0.25
    reach_max_m: float = 0.85
    height_min_m: float = 0.0
    height_max_m: float = 0.4
    default_table_z_m: float = 0.0

    def __post_init__(self) -> None:
        if self.robustness is None:
            object.__setattr__(self, "robustness",
                               RobustnessParams(max_opening_m=self.gripper.max_opening_m))
        elif not math.isclose(self.robustness.max_opening_m, self.gripper.max_opening_m,
                              rel_tol=0.0, abs_tol=1e-12):
            raise ValueError(
                f"robustness.max_opening_m={self.robustness.max_opening_m} must equal the "
                f"gripper's max_opening_m={self.gripper.max_opening_m} (A3 closes the jaws from "
                "the gripper's max opening); leave robustness=None to derive it")
        self.robustness.resolved()  # unknown profile -> ValueError now, not at run time
        if self.finger_opening not in ("candidate", "max"):
            raise ValueError(f"finger_opening must be 'candidate' or 'max', "
                             f"got {self.finger_opening!r}")
        if not (0.0 <= self.tau_pfc <= 1.0):
            raise ValueError(f"tau_pfc must lie in [0, 1], got {self.tau_pfc!r}")
        t = self.touch_tolerance_m
        if not (math.isfinite(t) and 0.0 <= t < 0.5 * self.gripper.finger_thickness_m):
            raise ValueError(f"touch_tolerance_m must lie in [0, finger_thickness/2), m; got {t!r}")
        if not (0.0 <= self.max_tilt_rad <= math.pi):
            raise ValueError(f"max_tilt_rad must lie in [0, pi], got {self.max_tilt_rad!r}")
        if not (0.0 <= self.reach_min_m <= self.reach_max_m):
            raise ValueError(f"need 0 <= reach_min_m <= reach_max_m, got "
                             f"{self.reach_min_m!r}, {self.reach_max_m!r}")
        if not (self.height_min_m <= self.height_max_m):
            raise ValueError(f"need height_min_m <= height_max_m, got "
                             f"{self.height_min_m!r}, {self.height_max_m!r}")


# --------------------------------------------------------------------------- geometry helpers

def _rigid(pose: np.ndarray, what: str) -> tuple[np.ndarray, np.ndarray]:
    """``(R, t)`` of a rigid 4×4 pose, or BadInput."""
    p = np.asarray(pose, dtype=np.float64)
    if p.shape != (4, 4) or not np.all(np.isfinite(p)):
        raise BadInput(f"{what}: pose must be a finite 4x4 matrix, got shape {p.shape}")
    r, t = p[:3, :3], p[:3, 3]
    if (not np.allclose(r.T @ r, np.eye(3), atol=_RIGID_TOL)
            or abs(np.linalg.det(r) - 1.0) > _RIGID_TOL
            or not np.allclose(p[3], [0, 0, 0, 1], atol=_RIGID_TOL)):
        raise BadInput(f"{what}: pose is not a rigid transform (rotation not orthonormal, a "
                       "scale, or a bad last row); scale the mesh instead of the pose")
    return r, t


#: Key of the fcl BVH in the mesh's own trimesh cache (dropped by trimesh when the mesh changes).
def _layout_boxes(layout: Layout) -> list[tuple[np.ndarray, np.ndarray, str]]:
    """(centre, full size, name) of the table, the four bin walls (none when ``bin_height`` is
    0) and the distractor (its bounding box; name ``"distractor:<kind>"``), base frame."""
    z0 = float(layout.table_z)
    cx, cy = (float(x) for x in np.asarray(layout.bin_center, dtype=np.float64))
    ix, iy = (float(x) for x in np.asarray(layout.bin_inner, dtype=np.float64))
    h, w = float(layout.bin_height), float(layout.bin_wall)
    out = [(np.array([0.0, 0.0, z0 - 0.5 * TABLE_THICKNESS_M]),
            np.array([TABLE_SIZE_M, TABLE_SIZE_M, TABLE_THICKNESS_M]), "table")]
    if h > 0 and w > 0:
        zc = z0 + 0.5 * h
        for s in (-1.0, 1.0):  # walls normal to x, long enough to cover the corners
            out.append((np.array([cx + s * (0.5 * ix + 0.5 * w), cy, zc]),
                        np.array([w, iy + 2 * w, h]), "bin_wall"))
        for s in (-1.0, 1.0):  # walls normal to y, between the x walls
            out.append((np.array([cx, cy + s * (0.5 * iy + 0.5 * w), zc]),
                        np.array([ix, w, h]), "bin_wall"))
    if layout.distractor is not None:
        _, dx, dy, sx, sy, dh = (float(x) for x in layout.distractor)
        out.append((np.array([dx, dy, z0 + 0.5 * dh]), np.array([sx, sy, dh]),
                    f"distractor:{layout.distractor_kind}"))
    return out


def _layout_geometry(size: np.ndarray, name: str):
    """The fcl shape of a :func:`_layout_boxes` entry (centred at the origin, axis z)."""
    if name == "distractor:turntable":
        return fcl.Cylinder(0.5 * float(size[0]), float(size[2]))
    return fcl.Box(*map(float, size))


def scene_obstacles(frame: Frame, meshes: dict[str, trimesh.Trimesh]):
    """The collision obstacles of a frame in the base frame.

    Parameters
    ----------
    frame : Frame
    meshes : dict of str to trimesh.Trimesh
        Object meshes (object frame, metres) by ``object_id``.

    Returns
    -------
    objects : list of fcl.CollisionObject
        Every scene object (its mesh BVH at its pose; one BVH per mesh), then
        the table, bin walls and distractor when ``frame.layout`` is known.
    names : list of str
        ``"object:<k>"`` (``k`` = mask id), ``"table"``, ``"bin_wall"``,
        ``"distractor:turntable"`` or ``"distractor:robot_base"``.
    lo, hi : float64 (K, 3)
        World axis-aligned bounds of each obstacle (for the broad phase).

    Raises
    ------
    BadInput
        An object has no mesh in ``meshes`` or a non-rigid pose.
    """
    objs, names, lo, hi = [], [], [], []
    for k, so in enumerate(frame.objects, start=1):
        mesh = meshes.get(so.object_id)
        if mesh is None:
            raise BadInput(f"frame {frame.frame_id!r}: no mesh for scene object "
                           f"{so.object_id!r} (object {k})")
        r, t = _rigid(so.pose, f"frame {frame.frame_id!r} object {k} ({so.object_id!r})")
        objs.append(fcl.CollisionObject(object_bvh(mesh), fcl.Transform(r, t)))
        names.append(f"object:{k}")
        wv = np.asarray(mesh.vertices, dtype=np.float64) @ r.T + t
        lo.append(wv.min(axis=0))
        hi.append(wv.max(axis=0))
    if frame.layout is not None:
        for c, s, name in _layout_boxes(frame.layout):
            objs.append(fcl.CollisionObject(_layout_geometry(s, name),
                                            fcl.Transform(np.eye(3), c)))
            names.append(name)
            lo.append(c - 0.5 * s)
            hi.append(c + 0.5 * s)
    lo = np.asarray(lo, dtype=np.float64).reshape(-1, 3)
    hi = np.asarray(hi, dtype=np.float64).reshape(-1, 3)
    return objs, names, lo, hi


class SceneCollider:
    """Checks open-gripper poses against a fixed set of obstacles (python-fcl).

    The three gripper boxes are built once and moved with ``setTransform``; obstacles never move.

    Parameters
    ----------
    obstacles : list of fcl.CollisionObject
    lo, hi : float64 (K, 3)
        World AABBs of the obstacles.
    spec : GripperSpec
    touch_tolerance_m : float
        Shrink of every gripper box on each side, m.
    """

    def __init__(self, obstacles, lo: np.ndarray, hi: np.ndarray, spec: GripperSpec,
                 touch_tolerance_m: float = 1e-4):
        self.spec = spec
        self._obstacles = list(obstacles)
        self._lo = np.asarray(lo, dtype=np.float64).reshape(-1, 3)
        self._hi = np.asarray(hi, dtype=np.float64).reshape(-1, 3)
        self._tol = float(touch_tolerance_m)
        _, _, sizes = gripper_boxes(np.zeros((1, 3)), np.array([[1.0, 0, 0]]),
                                    np.array([[0, 0, 1.0]]), spec)
        self._sizes = sizes - 2.0 * self._tol  # (3 boxes, 3)
        self._boxes = [fcl.CollisionObject(fcl.Box(*map(float, s)), fcl.Transform())
                       for s in self._sizes]
        self._order = (2, 0, 1)  # palm first: the largest box, the most likely to hit
        self._request = fcl.CollisionRequest(num_max_contacts=1, enable_contact=False)

    def hits(self, centers: np.ndarray, axes: np.ndarray, approaches: np.ndarray,
             openings: np.ndarray | None = None) -> np.ndarray:
        """Index of the first obstacle each pose touches, -1 where collision-free.

        Parameters
        ----------
        centers, axes, approaches : float64 (P, 3)
            Grasp centres (m), unit closing axes, unit approaches perpendicular to the axes.
        openings : float64 (P,) or None
            Distance between the fingers' inner faces, m (≤ the gripper's max opening);
            None = the max opening.

        Returns
        -------
        int64 (P,)
            The obstacle found first (palm tested first, then the fingers; obstacles in order),
            not necessarily the only one.
        """
        rots, ctrs, _ = gripper_boxes(centers, axes, approaches, self.spec)
        p = len(ctrs)
        if openings is not None:
            shift = 0.5 * (self.spec.max_opening_m - np.asarray(openings, dtype=np.float64))
            x = rots[:, 0, :, 0]  # gripper x in the base frame
            ctrs[:, 0] += shift[:, None] * x  # finger at -x moves inward
            ctrs[:, 1] -= shift[:, None] * x
        out = np.full(p, -1, dtype=np.int64)
        if p == 0 or not self._obstacles:
            return out
        # Broad phase: world AABB half extents of each box, |R| @ (size / 2).
        half = np.einsum("pij,bj->pbi", np.abs(rots[:, 0]), 0.5 * self._sizes)  # (P, 3, 3)
        blo, bhi = ctrs - half, ctrs + half
        near = np.all((blo[:, :, None, :] <= self._hi[None, None])
                      & (bhi[:, :, None, :] >= self._lo[None, None]), axis=-1)  # (P, 3, K)
        cand = np.flatnonzero(near.any(axis=(1, 2)))
        obs, boxes, req = self._obstacles, self._boxes, self._request
        for i in cand:  # fcl has no batch API
            r = rots[i, 0]
            found = -1
            for b in self._order:
                ks = np.flatnonzero(near[i, b])
                if len(ks) == 0:
                    continue
                boxes[b].setTransform(fcl.Transform(r, ctrs[i, b]))
                for k in ks:
                    if fcl.collide(boxes[b], obs[k], req, fcl.CollisionResult()):
                        found = int(k)
                        break
                if found >= 0:
                    break
            out[i] = found
        return out


def reachable(centers: np.ndarray, approaches: np.ndarray, table_z: float,
              params: LabelParams) -> np.ndarray:
    """Workspace and tilt test of grasp poses (base frame).

    Parameters
    ----------
    centers : float64 (P, 3)
        Grasp centres, m.
    approaches : float64 (P, 3)
        Approach directions (normalised here).
    table_z : float
        Table-top height, m.
    params : LabelParams

    Returns
    -------
    bool (P,)
        ``reach_min ≤ |c| ≤ reach_max``, ``table_z + height_min ≤ c_z ≤ table_z + height_max``
        and ``angle(approach, −z) ≤ max_tilt``; False for non-finite rows.
    """
    c = np.asarray(centers, dtype=np.float64).reshape(-1, 3)
    a = np.asarray(approaches, dtype=np.float64).reshape(-1, 3)
    with np.errstate(invalid="ignore", divide="ignore"):
        d = np.linalg.norm(c, axis=1)
        cos_tilt = -a[:, 2] / np.linalg.norm(a, axis=1)
        tilt = np.arccos(np.clip(cos_tilt, -1.0, 1.0))
        h = c[:, 2] - table_z
        ok = (d >= params.reach_min_m) & (d <= params.reach_max_m)
        ok &= (h >= params.height_min_m) & (h <= params.height_max_m)
        ok &= tilt <= params.max_tilt_rad + 1e-12
    return ok


# --------------------------------------------------------------------------- the stage

def _ints(tbl: pa.Table, name: str, dtype, fill) -> np.ndarray:
    col = tbl.column(name).combine_chunks()
    if col.null_count:
        col = col.fill_null(fill)
    return np.asarray(col.to_numpy(zero_copy_only=False), dtype=dtype)


def label_candidates(frame: Frame, candidates: pa.Table, meshes: dict[str, trimesh.Trimesh], *,
                     params: LabelParams = LabelParams(),
                     rng: np.random.Generator) -> pa.Table:
    """Ground-truth feasibility of the candidates of one frame (METHODS B5).

    Parameters
    ----------
    frame : Frame
        The frame the candidates come from; rendered frames carry ``objects`` (poses object →
        base) and ``layout``. Real frames (no objects) are supported, see the module docstring.
    candidates : pyarrow.Table
        Rows of the ``candidates`` dataset of this frame; ``candidate_id``, ``frame_id``,
        ``center_base``, ``axis_base``, ``approach_base``, ``opening`` and ``object_index`` are
        used.
    meshes : dict of str to trimesh.Trimesh
        Prepared meshes (object frame, metres) of at least every ``object_id`` in the frame.
    params : LabelParams
    rng : numpy.random.Generator
        Exactly one draw (``integers(0, 2**63)``) is taken from it.

    Returns
    -------
    pyarrow.Table
        :data:`graspforge.schemas.CANDIDATE_LABELS`, rows in candidate order.

    Raises
    ------
    BadInput
        A candidate of another frame, an ``object_index`` beyond the scene's objects, a scene
        object without mesh or with a non-rigid pose.
    """
    seed = int(rng.integers(0, 2**63))
    # a stacked layout's deformable sheets are obstacles too; they are not catalog meshes
    if frame.sheets:
        meshes = {**meshes, **frame.sheets}
    n = candidates.num_rows
    ids = _ints(candidates, "candidate_id", np.int64, 0)
    fids = candidates.column("frame_id").combine_chunks()
    if n and pc.any(pc.not_equal(fids, frame.frame_id)).as_py():
        raise BadInput(f"candidates of another frame given for frame {frame.frame_id!r}")
    obj_index = _ints(candidates, "object_index", np.int64, -1)
    n_obj = len(frame.objects)
    bad = np.flatnonzero(obj_index > n_obj)
    if len(bad):
        raise BadInput(f"frame {frame.frame_id!r}: candidate {int(ids[bad[0]])} has object_index "
                       f"{int(obj_index[bad[0]])} but the scene holds {n_obj} objects")
    c = column_vec3(candidates, "center_base")
    v = column_vec3(candidates, "axis_base")
    a = column_vec3(candidates, "approach_base")
    with np.errstate(invalid="ignore", divide="ignore"):
        v = v / np.linalg.norm(v, axis=1, keepdims=True)
        a = a - v * np.sum(a * v, axis=1, keepdims=True)  # exactly perpendicular to the axis
        an = np.linalg.norm(a, axis=1, keepdims=True)
        a = a / an
    valid = np.all(np.isfinite(c) & np.isfinite(v) & np.isfinite(a), axis=1) & (an[:, 0] > 1e-9)

    spec = params.gripper
    if params.finger_opening == "max":
        opening = np.full(n, spec.max_opening_m)
    else:
        col = candidates.column("opening").combine_chunks()
        opening = np.asarray(col.fill_null(np.nan).to_numpy(zero_copy_only=False)
                             if col.null_count else col.to_numpy(zero_copy_only=False),
                             dtype=np.float64)
        opening = np.where(np.isfinite(opening), np.minimum(opening, spec.max_opening_m),
                           spec.max_opening_m)
        opening = np.maximum(opening, 0.0)

    # --- robustness in each target object's frame (one call per object, all its candidates)
    pfc = np.full(n, np.nan)
    n_samples = np.zeros(n, dtype=np.int32)
    has_target = valid & (obj_index >= 1)
    # a deformable sheet has no rigid-body robustness: no pfc, never feasible (its id is kept)
    soft = np.array([bool(frame.objects[int(k) - 1].deformable) if k >= 1 else False
                     for k in obj_index], dtype=bool)
    object_id: list[str | None] = [frame.objects[int(k) - 1].object_id if (s_ and valid[i]) else None
                                   for i, (k, s_) in enumerate(zip(obj_index, soft))]
    has_target &= ~soft
    rob = params.robustness
    prof = rob.resolved()
    for k in np.unique(obj_index[has_target]):
        so = frame.objects[int(k) - 1]
        mesh = meshes.get(so.object_id)
        if mesh is None:
            raise BadInput(f"frame {frame.frame_id!r}: no mesh for scene object "
                           f"{so.object_id!r} (object {int(k)})")
        r, t = _rigid(so.pose, f"frame {frame.frame_id!r} object {int(k)} ({so.object_id!r})")
        rows = np.flatnonzero(has_target & (obj_index == k))
        g = pa.table({
            "grasp_id": pa.array(ids[rows], type=pa.int64()),
            "object_id": pa.array([so.object_id] * len(rows), type=pa.string()),
            "center": vec3((c[rows] - t) @ r),  # Rᵀ(c − t), row-wise
            "axis": vec3(v[rows] @ r),
        })
        res = label_robustness(mesh, g, params=rob, rng=seeding.rng(int(seed)))
        col = "pfc" if prof.estimator == "pfc" else "pfc_mean"
        pfc[rows] = np.asarray(res.column(col).to_numpy(), dtype=np.float64)
        n_samples[rows] = np.asarray(res.column("n_samples").to_numpy(), dtype=np.int32)
        for i in rows:
            object_id[i] = so.object_id

    # --- collisions against every object, the bin, the distractor and the table
    collision_free = np.zeros(n, dtype=bool)
    known = frame.layout is not None or n_obj > 0
    if known and valid.any():
        obs, _, lo, hi = scene_obstacles(frame, meshes)
        coll = SceneCollider(obs, lo, hi, spec, params.touch_tolerance_m)
        rows = np.flatnonzero(valid)
        collision_free[rows] = coll.hits(c[rows], v[rows], a[rows], opening[rows]) < 0
    cf_valid = valid & known

    # --- reach
    table_z = (float(frame.layout.table_z) if frame.layout is not None
               else params.default_table_z_m)
    reach = np.zeros(n, dtype=bool)
    reach[valid] = reachable(c[valid], a[valid], table_z, params)

    with np.errstate(invalid="ignore"):
        feasible = has_target & (pfc >= params.tau_pfc) & collision_free & cf_valid & reach
    return table({
        "candidate_id": pa.array(ids, type=pa.int64()),
        "frame_id": pa.array([frame.frame_id] * n, type=pa.string()),
        "object_id": pa.array(object_id, type=pa.string()),
        "pfc": pa.array(pfc, mask=~has_target, type=pa.float64()),
        "n_samples": pa.array(n_samples, mask=~has_target, type=pa.int32()),
        "collision_free": pa.array(collision_free, mask=~cf_valid, type=pa.bool_()),
        "reachable": pa.array(reach, type=pa.bool_()),
        "feasible": pa.array(feasible, type=pa.bool_()),
    }, CANDIDATE_LABELS.schema)


# -- the stage ---------------------------------------------------------------------------------
def run(frame: Frame, candidates: pa.Table, meshes, poses, *, params: LabelParams, rng):
    """The ``candidate_labels`` stage: feasibility of every candidate of a rendered scene from
    its objects' meshes. ``poses`` is not read: it declares that the usable objects are those
    the frame was rendered with (an object whose poses failed is in neither)."""
    return label_candidates(frame, candidates, meshes, params=params, rng=rng)


def _declare():
    from graspforge.stage import Loaded, Rng, SceneObjects, Stage, Table

    return Stage("candidate_labels", run, per="frame", kinds=("rendered",),
                 inputs={"frame": Loaded("frames"), "candidates": Table("candidates"),
                         "meshes": SceneObjects("objects"), "poses": SceneObjects("poses"), "rng": Rng()},
                 outputs=("candidate_labels",), params=LabelParams, version=2,
                 description="ground truth of rendered candidates: robustness, collision and reach (METHODS B5)")


STAGE = _declare()
