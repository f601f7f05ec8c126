"""Parallel-jaw gripper geometry: a spec and its collision boxes at a grasp pose.

Gripper frame of a grasp (all vectors in the object frame):

- ``x`` = closing axis ``v`` (from contact 1 toward contact 2),
- ``z`` = approach: the direction the gripper moves to reach the object; the fingers extend
  along ``+z`` toward the object and the palm sits at ``−z``,
- ``y = z × x`` (right-handed).

The grasp centre lies between the finger pads, ``center_depth_m`` behind the fingertips
(measured along ``−z``). The gripper is modelled by three boxes: two fingers at the OPEN width
(inner faces at ``±max_opening_m / 2`` along ``x``) and a palm box right behind the finger bases.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Any, Mapping

import numpy as np

__all__ = ["GripperSpec", "FRANKA_PANDA", "gripper_boxes", "load_gripper"]


@dataclass(frozen=True)
class GripperSpec:
    """Sizes of a parallel-jaw gripper, m.

    Attributes
    ----------
    name : str
    max_opening_m : float
        Largest distance between the finger pads.
    finger_thickness_m : float
        Finger size along the closing axis ``x``.
    finger_width_m : float
        Finger size along ``y``.
    finger_length_m : float
        Finger size along the approach ``z``.
    palm_size_m : tuple of 3 floats
        Palm box size along ``(x, y, z)``.
    center_depth_m : float
        How far the grasp centre sits behind the fingertips along ``−z``; in
        ``[0, finger_length_m]`` so the centre lies between the fingers.
    """

    name: str = "franka_panda"
    max_opening_m: float = 0.08
    finger_thickness_m: float = 0.01
    finger_width_m: float = 0.02
    finger_length_m: float = 0.045
    palm_size_m: tuple[float, float, float] = (0.2, 0.06, 0.04)
    center_depth_m: float = 0.015

    def __post_init__(self) -> None:
        for f in ("max_opening_m", "finger_thickness_m", "finger_width_m", "finger_length_m"):
            _positive(f, getattr(self, f))
        palm = tuple(self.palm_size_m)
        if len(palm) != 3:
            raise ValueError(f"palm_size_m must hold 3 sizes (x, y, z) in m, got {palm!r}")
        for i, p in enumerate(palm):
            _positive(f"palm_size_m[{i}]", p)
        object.__setattr__(self, "palm_size_m", tuple(float(p) for p in palm))
        d = self.center_depth_m
        if not (isinstance(d, (int, float)) and math.isfinite(d)
                and 0.0 <= d <= self.finger_length_m):
            raise ValueError(
                f"center_depth_m must lie in [0, finger_length_m={self.finger_length_m}] m "
                f"(the grasp centre must be between the fingers), got {d!r}")

    @classmethod
    def from_mapping(cls, mapping: Mapping[str, Any]) -> "GripperSpec":
        """Build a spec from a parsed YAML mapping, refusing unknown or missing keys.

        Raises
        ------
        ValueError
            With the offending key and why (unknown key, missing key, non-positive size …).
        """
        if not isinstance(mapping, Mapping):
            raise ValueError(f"a gripper spec must be a mapping, got {type(mapping).__name__}")
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(mapping) - known)
        if unknown:
            raise ValueError(f"unknown gripper keys {unknown}; known keys: {sorted(known)}")
        missing = sorted(k for k in known - {"name"} if k not in mapping)
        if missing:
            raise ValueError(f"gripper spec lacks {missing}")
        kw = dict(mapping)
        if "name" in kw and not isinstance(kw["name"], str):
            raise ValueError("gripper name must be a string")
        palm = kw["palm_size_m"]
        if not isinstance(palm, (list, tuple)):
            raise ValueError(f"palm_size_m must be a list of 3 sizes in m, got {palm!r}")
        kw["palm_size_m"] = tuple(palm)
        for k in known - {"name", "palm_size_m"}:
            v = kw[k]
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                raise ValueError(f"{k} must be a number in m, got {v!r}")
            kw[k] = float(v)
        return cls(**kw)


def _positive(name: str, value: Any) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not (
            math.isfinite(value) and value > 0):
        raise ValueError(f"{name} must be a positive finite size in m, got {value!r}")


#: The default gripper (see catalog/grippers/franka_panda.yaml for the sources of the values).
FRANKA_PANDA = GripperSpec()


def load_gripper(mapping: Mapping[str, Any]) -> GripperSpec:
    """A :class:`GripperSpec` from a ``yaml.safe_load``-ed gripper file (see :meth:`from_mapping`)."""
    return GripperSpec.from_mapping(mapping)


def gripper_boxes(center: np.ndarray, axis: np.ndarray, approach: np.ndarray,
                  spec: GripperSpec) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The three collision boxes of the open gripper at G grasp poses.

    Parameters
    ----------
    center : float64 (G, 3)
        Grasp centres, m.
    axis : float64 (G, 3)
        Unit closing axes (gripper ``x``).
    approach : float64 (G, 3)
        Unit approach directions perpendicular to ``axis`` (gripper ``z``).
    spec : GripperSpec

    Returns
    -------
    rotations : float64 (G, 3, 3, 3)
        ``rotations[g, b]`` maps box-frame to object-frame coordinates; its columns are
        ``(x, y, z)`` of the gripper (the same for the three boxes of a pose).
    centers : float64 (G, 3, 3)
        Box centres, m; boxes ordered (finger at ``−x``, finger at ``+x``, palm).
    sizes : float64 (3, 3)
        Full box sizes along the box axes, m.
    """
    x = np.asarray(axis, dtype=np.float64).reshape(-1, 3)
    z = np.asarray(approach, dtype=np.float64).reshape(-1, 3)
    c = np.asarray(center, dtype=np.float64).reshape(-1, 3)
    y = np.cross(z, x)
    rot = np.stack([x, y, z], axis=-1)  # columns x, y, z
    s = spec
    half_gap = 0.5 * s.max_opening_m
    fx = half_gap + 0.5 * s.finger_thickness_m
    fz = s.center_depth_m - 0.5 * s.finger_length_m
    pz = s.center_depth_m - s.finger_length_m - 0.5 * s.palm_size_m[2]
    local = np.array([[-fx, 0.0, fz], [fx, 0.0, fz], [0.0, 0.0, pz]])  # (3 boxes, 3)
    centers = c[:, None, :] + np.einsum("gij,bj->gbi", rot, local)
    rotations = np.broadcast_to(rot[:, None], (len(c), 3, 3, 3)).copy()
    finger = (s.finger_thickness_m, s.finger_width_m, s.finger_length_m)
    sizes = np.array([finger, finger, s.palm_size_m], dtype=np.float64)
    return rotations, centers, sizes
