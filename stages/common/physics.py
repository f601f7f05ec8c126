"""Physical check of parallel-jaw grasps in MuJoCo (METHODS A6): the pure simulation.

One object, many grasps: :class:`GraspSimulator` compiles one MuJoCo model per object (the object
as a free body made of convex parts, the gripper of the spec) and simulates each grasp on a
fresh ``mjData``. Every field of the model a grasp changes (the hand's pose) is set before
each grasp, so a grasp's result does not depend on the other grasps simulated before it.
MuJoCo is deterministic on one thread for the same model and data, so results are identical
across runs, batches and worker counts.

The model (all lengths m, masses kg, forces N, times s):

- **Object**: a free body at the identity pose of its mesh frame, one ``mesh`` geom per convex
  part (MuJoCo collides with each part's convex hull), the total mass split over the parts in
  proportion to their hull volumes (MuJoCo derives the inertia from the hull shapes).
  Sliding friction μ (``friction``), ``condim=3`` (Coulomb, no torsional friction), elliptic
  friction cones.
- **Gripper** (gripper frame of :mod:`graspforge.stages.common.gripper`: ``x`` closing axis,
  ``z`` approach, ``y = z × x``): a palm box and two finger-pad boxes of the spec, each pad on a
  prismatic joint along ``x`` starting at the OPEN width (inner faces at ``±max_opening/2``),
  travel ``[0, max_opening/2]``. Each pad is pushed inward by a motor of constant force
  ``close_force_n`` (the bounded force; a pad's joint damping ``close_force_n / close_speed``
  bounds its closing speed). Pads and palm have gravity compensation: only the object feels
  gravity.
- **Base**: the hand hangs on three world-axis slide joints and three world-axis hinges about
  the grasp centre with a very large armature; the base is driven kinematically: before every
  step its joint positions and velocities are set to the trajectory's, so contacts see the true
  hand velocity (friction drags the object along) and the object cannot push the hand.
- **World**: gravity ``(0, 0, −9.81)`` in the object's mesh frame (YCB scans are upright), no
  table.

Phases of :meth:`GraspSimulator.simulate`:

1. **place** the open gripper at the grasp pose (``mj_forward``): any gripper-object contact
   deeper than ``collision_depth_m`` (1 mm) → ``"collision"``;
2. **close** for ``close_s`` with gravity off: both pads pushed with the bounded force; the
   object floats and may be pushed; if then it does not touch both pads → ``"missed"``;
3. **lift**: gravity on, the hand rises ``lift_m`` along +z with a smooth (cosine) profile over
   ``lift_s`` then holds ``hold_s``; no longer touching both pads → ``"slipped"``;
4. **shake**: ``6`` back-to-back segments of ``shake_s / 6`` each, one full sine period of
   ±``shake_translation_m`` along x, y, z, then ±``shake_rotation_rad`` about x, y, z (world
   axes through the grasp centre); the hand returns to the lifted pose after each; then holds
   ``hold_s``; no longer touching both pads → ``"dropped"``; else success (``"none"``).

The displacement is the object's pose in the hand frame at the end relative to that at the end
of closing: translation norm (m) and rotation angle (rad); NaN for collision and missed.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["SimParams", "SimResult", "GraspSimulator", "FAILURE_MODES", "hull_volumes"]

#: failure modes, in the order a grasp can meet them ("none" = success)
FAILURE_MODES = ("none", "collision", "missed", "slipped", "dropped")

#: armature of the base joints: the kinematic hand is ~1e6 times heavier than any object
_BASE_ARMATURE = 1e6
#: steps between checks that the lifted object still touches something (else it is lost)
_LOST_CHECK = 25
#: mass of each pad body, kg: the reflected inertia of a geared, non-backdrivable finger drive
#: (a 0.05 kg pad chatters against a 70 N soft contact; 1 kg settles in a few steps)
_PAD_MASS_KG = 1.0


@dataclass(frozen=True)
class SimParams:
    """Simulation parameters (METHODS A6). Units: m, s, N, kg, rad.

    Attributes
    ----------
    friction : float
        Sliding friction coefficient μ of pads and object (A3's 0.5).
    close_force_n : float
        Constant closing force of each pad (Franka hand: 70 N continuous).
    close_speed_m_s : float
        Free closing speed of a pad (joint damping = force / speed).
    close_s, lift_s, hold_s, shake_s : float
        Phase durations.
    lift_m : float
        Lift height.
    shake_translation_m, shake_rotation_rad : float
        Shake amplitudes (±2 cm, ±15°).
    timestep_s : float
        MuJoCo timestep (semi-implicit ``implicitfast`` integrator, Newton solver).
    solref_timeconst_s : float
        Contact stiffness as MuJoCo's ``solref`` time constant (default: 2 timesteps, the
        stiffest MuJoCo recommends); damping ratio 1.
    impratio : float
        Ratio of frictional to normal constraint impedance (elliptic cones); > 1 reduces the
        slip of soft contacts.
    collision_depth_m : float
        Initial penetration beyond which the placed gripper is in collision: 1 mm, the error of
        the colliders (CoACD's remeshed parts lie up to about 1 mm outside the scan), so a
        grasp the exact mesh lets through is not failed for the decomposition's error.
    """

    friction: float = 0.5
    close_force_n: float = 70.0
    close_speed_m_s: float = 0.2
    close_s: float = 0.3
    lift_m: float = 0.1
    lift_s: float = 0.5
    hold_s: float = 0.1
    shake_s: float = 1.0
    shake_translation_m: float = 0.02
    shake_rotation_rad: float = math.radians(15.0)
    timestep_s: float = 0.002
    solref_timeconst_s: float = 0.004
    impratio: float = 10.0
    collision_depth_m: float = 1e-3

    def __post_init__(self) -> None:
        for f in ("close_force_n", "close_speed_m_s", "close_s", "lift_s", "timestep_s",
                  "solref_timeconst_s", "impratio"):
            v = getattr(self, f)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"{f} must be a positive number, got {v!r}")
        for f in ("friction", "lift_m", "hold_s", "shake_s", "shake_translation_m",
                  "shake_rotation_rad", "collision_depth_m"):
            v = getattr(self, f)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"{f} must be a non-negative number, got {v!r}")


@dataclass(frozen=True)
class SimResult:
    """Outcome of one simulated grasp."""

    success: bool
    failure_mode: str
    displacement_m: float
    rotation_rad: float


def hull_volumes(parts: list[np.ndarray]) -> np.ndarray:
    """Volumes (m³) of the convex hulls of point sets (K parts of (V, 3))."""
    from scipy.spatial import ConvexHull

    out = np.zeros(len(parts))
    for i, p in enumerate(parts):
        try:
            out[i] = ConvexHull(np.asarray(p, dtype=np.float64)).volume
        except Exception:  # noqa: BLE001 - a flat part has no volume
            out[i] = 0.0
    return out


def _num(x) -> str:
    return " ".join(repr(float(v)) for v in np.asarray(x, dtype=np.float64).ravel())


def _frame(axis: np.ndarray, approach: np.ndarray) -> np.ndarray:
    """Rotation (columns x, y, z of the gripper) from a closing axis and an approach."""
    x = np.asarray(axis, dtype=np.float64)
    x = x / np.linalg.norm(x)
    z = np.asarray(approach, dtype=np.float64)
    z = z - x * (z @ x)
    z = z / np.linalg.norm(z)
    return np.stack([x, np.cross(z, x), z], axis=1)


def _quat(r: np.ndarray) -> np.ndarray:
    import mujoco

    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(r, dtype=np.float64).ravel())
    return q


class GraspSimulator:
    """One object's MuJoCo model; :meth:`simulate` runs one grasp on a fresh ``mjData``.

    Parameters
    ----------
    parts : list of float64 (V_k, 3)
        Vertices of the object's convex parts, m, object frame (≥ 4 non-coplanar points each).
    mass_kg : float
        Total object mass.
    gripper : GripperSpec
    params : SimParams
    """

    def __init__(self, parts, mass_kg: float, gripper, params: SimParams = SimParams()):
        import mujoco

        if not parts:
            raise ValueError("an object needs at least one convex part")
        if not (math.isfinite(mass_kg) and mass_kg > 0):
            raise ValueError(f"mass must be positive, got {mass_kg!r}")
        self.params = p = params
        self.gripper = g = gripper
        vols = hull_volumes(parts)
        keep = [i for i in range(len(parts)) if vols[i] > 1e-12]
        if not keep:
            raise ValueError("every convex part is flat")
        w = vols[keep] / vols[keep].sum()
        mu = float(p.friction)
        solref = f"{p.solref_timeconst_s!r} 1"
        assets = "\n".join(f'<mesh name="part{j}" vertex="{_num(parts[i])}"/>' for j, i in enumerate(keep))
        obj_geoms = "\n".join(
            f'<geom name="obj{j}" type="mesh" mesh="part{j}" mass="{float(mass_kg * w[j])!r}" '
            f'contype="1" conaffinity="2" friction="{mu!r} 0 0" solref="{solref}" condim="3"/>'
            for j in range(len(keep)))
        half = 0.5 * g.max_opening_m
        t, fw, fl = g.finger_thickness_m, g.finger_width_m, g.finger_length_m
        fx = half + 0.5 * t
        fz = g.center_depth_m - 0.5 * fl
        px, py, pz = g.palm_size_m
        palm_z = g.center_depth_m - fl - 0.5 * pz
        damping = p.close_force_n / p.close_speed_m_s
        grip = f'contype="2" conaffinity="1" friction="{mu!r} 0 0" solref="{solref}" condim="3"'
        pad_inertia = _PAD_MASS_KG / 12.0 * np.array([fw**2 + fl**2, t**2 + fl**2, t**2 + fw**2])
        pad = (f'<inertial pos="0 0 0" mass="{_PAD_MASS_KG!r}" diaginertia="{_num(pad_inertia)}"/>')
        arm = f'armature="{_BASE_ARMATURE!r}" damping="0" limited="false"'
        xml = f"""
<mujoco model="grasp_sim">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{p.timestep_s!r}" gravity="0 0 0" integrator="implicitfast" solver="Newton"
          cone="elliptic" impratio="{p.impratio!r}" iterations="50" tolerance="1e-10">
    <flag multiccd="enable" warmstart="enable"/>
  </option>
  <asset>
{assets}
  </asset>
  <worldbody>
    <body name="object" pos="0 0 0">
      <freejoint name="object"/>
{obj_geoms}
    </body>
    <body name="carriage" pos="0 0 0" gravcomp="1">
      <inertial pos="0 0 0" mass="1" diaginertia="0.01 0.01 0.01"/>
      <joint name="tx" type="slide" axis="1 0 0" {arm}/>
      <joint name="ty" type="slide" axis="0 1 0" {arm}/>
      <joint name="tz" type="slide" axis="0 0 1" {arm}/>
      <body name="wrist" pos="0 0 0" gravcomp="1">
        <inertial pos="0 0 0" mass="1" diaginertia="0.01 0.01 0.01"/>
        <joint name="rx" type="hinge" axis="1 0 0" {arm}/>
        <joint name="ry" type="hinge" axis="0 1 0" {arm}/>
        <joint name="rz" type="hinge" axis="0 0 1" {arm}/>
        <body name="hand" pos="0 0 0" gravcomp="1">
          <geom name="palm" type="box" size="{_num([px / 2, py / 2, pz / 2])}" pos="0 0 {palm_z!r}" mass="0.5" {grip}/>
          <body name="pad_a" pos="{-fx!r} 0 {fz!r}" gravcomp="1">
            {pad}
            <joint name="fa" type="slide" axis="1 0 0" range="0 {half!r}" damping="{damping!r}"/>
            <geom name="pad_a" type="box" size="{_num([t / 2, fw / 2, fl / 2])}" {grip}/>
          </body>
          <body name="pad_b" pos="{fx!r} 0 {fz!r}" gravcomp="1">
            {pad}
            <joint name="fb" type="slide" axis="-1 0 0" range="0 {half!r}" damping="{damping!r}"/>
            <geom name="pad_b" type="box" size="{_num([t / 2, fw / 2, fl / 2])}" {grip}/>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor joint="fa" ctrlrange="0 {p.close_force_n!r}" gear="1"/>
    <motor joint="fb" ctrlrange="0 {p.close_force_n!r}" gear="1"/>
  </actuator>
</mujoco>
"""
        self.model = m = mujoco.MjModel.from_xml_string(xml)
        self.n_parts = len(keep)
        self.mass_kg = float(m.body_mass[m.body("object").id])
        name = lambda t, n: mujoco.mj_name2id(m, t, n)  # noqa: E731
        G = mujoco.mjtObj.mjOBJ_GEOM
        self._obj_geoms = np.array([name(G, f"obj{j}") for j in range(len(keep))])
        self._pad_a, self._pad_b, self._palm = name(G, "pad_a"), name(G, "pad_b"), name(G, "palm")
        self._grip_geoms = np.array([self._pad_a, self._pad_b, self._palm])
        J = mujoco.mjtObj.mjOBJ_JOINT
        self._base_q = np.array([m.jnt_qposadr[name(J, n)] for n in ("tx", "ty", "tz", "rx", "ry", "rz")])
        self._base_v = np.array([m.jnt_dofadr[name(J, n)] for n in ("tx", "ty", "tz", "rx", "ry", "rz")])
        self._wrist = m.body("wrist").id
        self._hand = m.body("hand").id
        self._obj = m.body("object").id
        assert np.array_equal(np.diff(self._base_q), np.ones(5)) and np.array_equal(np.diff(self._base_v), np.ones(5))
        self._qs = slice(int(self._base_q[0]), int(self._base_q[0]) + 6)
        self._vs = slice(int(self._base_v[0]), int(self._base_v[0]) + 6)
        self._traj = self._trajectory()

    # -- the base trajectory (the same for every grasp, relative to the grasp pose) -------------
    def _trajectory(self) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """Per phase, the base joint positions (tx, ty, tz, rx, ry, rz, relative to the grasp
        pose) to set before every step and the velocities to set with them."""
        p = self.params
        dt = p.timestep_s

        def steps(seconds: float) -> int:
            return int(round(seconds / dt))

        n_close, n_lift, n_hold = steps(p.close_s), steps(p.lift_s), steps(p.hold_s)
        # lift: z(s) = L/2 (1 − cos(π s)), s = t / T, evaluated at the end of each step
        s = np.arange(1, n_lift + 1) / max(n_lift, 1)
        lift_q = np.zeros((n_lift, 6))
        lift_q[:, 2] = 0.5 * p.lift_m * (1 - np.cos(np.pi * s))
        top = np.zeros(6)
        top[2] = p.lift_m
        hold_q = np.tile(top, (n_hold, 1))
        n_seg = steps(p.shake_s / 6.0)
        shake_q = np.tile(top, (6 * n_seg, 1))
        if n_seg:
            u = np.arange(1, n_seg + 1) / n_seg
            for k in range(6):
                amp = p.shake_translation_m if k < 3 else p.shake_rotation_rad
                sl = slice(k * n_seg, (k + 1) * n_seg)
                shake_q[sl, k] += amp * np.sin(2 * np.pi * u)
        ends = {"close": np.zeros((n_close, 6)),
                "lift": np.concatenate([lift_q, hold_q]),
                "shake": np.concatenate([shake_q, hold_q])}
        # before step k the base is put where step k−1 left it, moving at the finite-difference
        # velocity that takes it to ends[k] in one step
        out, start = {}, np.zeros(6)
        self._traj_end = {}
        for phase in ("close", "lift", "shake"):
            q = ends[phase]
            prev = np.vstack([start, q[:-1]]) if len(q) else q
            out[phase] = (np.ascontiguousarray(prev), np.ascontiguousarray((q - prev) / dt))
            if len(q):
                start = q[-1]
            self._traj_end[phase] = start.copy()
        return out

    @property
    def n_steps(self) -> int:
        """Steps of a grasp that reaches the end of the shake."""
        return sum(len(q) for q, _ in self._traj.values())

    # -- contacts ---------------------------------------------------------------------------
    def _touching(self, d) -> tuple[bool, bool, float]:
        """(pad a touches the object, pad b touches it, deepest gripper-object penetration)."""
        n = d.ncon
        if n == 0:
            return False, False, 0.0
        geom = d.contact.geom[:n]
        dist = d.contact.dist[:n]
        obj = np.isin(geom, self._obj_geoms)
        grip = np.isin(geom, self._grip_geoms)
        pair = (obj[:, 0] & grip[:, 1]) | (obj[:, 1] & grip[:, 0])
        if not pair.any():
            return False, False, 0.0
        g = geom[pair]
        a = bool(np.any(g == self._pad_a))
        b = bool(np.any(g == self._pad_b))
        return a, b, float(max(0.0, -dist[pair].min()))

    def _object_in_hand(self, d) -> tuple[np.ndarray, np.ndarray]:
        """The object's position and rotation matrix in the hand frame."""
        rh = d.xmat[self._hand].reshape(3, 3)
        ro = d.xmat[self._obj].reshape(3, 3)
        return rh.T @ (d.xpos[self._obj] - d.xpos[self._hand]), rh.T @ ro

    # -- one grasp --------------------------------------------------------------------------
    def simulate(self, center, axis, approach) -> SimResult:
        """Simulate one grasp (object frame): its centre (m), closing axis and approach."""
        import mujoco

        m, p = self.model, self.params
        c = np.asarray(center, dtype=np.float64)
        m.body_pos[self._wrist] = c
        m.body_quat[self._hand] = _quat(_frame(axis, approach))
        m.opt.gravity[:] = 0.0
        d = mujoco.MjData(m)
        base = np.zeros(6)
        d.qpos[self._base_q] = base
        mujoco.mj_forward(m, d)
        _, _, depth = self._touching(d)
        if depth > p.collision_depth_m:
            return SimResult(False, "collision", math.nan, math.nan)
        d.ctrl[:] = p.close_force_n

        def run(phase: str) -> None:
            qs, vs = self._traj[phase]
            qa, va = self._qs, self._vs
            qpos, qvel = d.qpos, d.qvel
            watch = phase != "close"
            for k in range(len(qs)):
                qpos[qa] = qs[k]
                qvel[va] = vs[k]
                mujoco.mj_step(m, d)
                if watch and d.ncon == 0 and k % _LOST_CHECK == _LOST_CHECK - 1:
                    break  # the object touches nothing: it is falling free, lost for good
            if len(qs):
                qpos[qa] = self._traj_end[phase]
                qvel[va] = 0.0
                mujoco.mj_forward(m, d)

        run("close")
        a, b, _ = self._touching(d)
        if not (a and b):
            return SimResult(False, "missed", math.nan, math.nan)
        p0, r0 = self._object_in_hand(d)
        m.opt.gravity[:] = (0.0, 0.0, -9.81)
        try:
            run("lift")
            a, b, _ = self._touching(d)
            mode = "none"
            if not (a and b):
                mode = "slipped"
            else:
                run("shake")
                a, b, _ = self._touching(d)
                if not (a and b):
                    mode = "dropped"
        finally:
            m.opt.gravity[:] = 0.0
        p1, r1 = self._object_in_hand(d)
        disp = float(np.linalg.norm(p1 - p0))
        cosang = (np.trace(r0.T @ r1) - 1.0) / 2.0
        rot = float(math.acos(min(1.0, max(-1.0, cosang))))
        return SimResult(mode == "none", mode, disp, rot)
