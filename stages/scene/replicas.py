"""Perturbation replicas (METHODS B4): descriptors RECOMPUTED on perturbed copies of a frame.

Each replica replays the frame under three families of perturbation, each with its own switch
(all off = the identity, bit for bit):

- **photometric** (``photometric``): ``c' = clip((c − m)(1 + contrast) + m + brightness)`` on
  the colour as fractions of full scale, ``m`` = the frame's mean luma, rounded back to uint8;
  ``brightness ~ U[−brightness_max, brightness_max]``, ``contrast ~ U[−contrast_max,
  contrast_max]``;
- **depth dropout** (``dropout``): a fraction ``f ~ U[0, dropout_max]`` of the valid depth
  pixels becomes NaN, exactly ``round(f · n_valid)`` pixels: half of them (as far as there are
  enough) drawn uniformly among the valid pixels at a depth edge (a step above
  ``edge_threshold_m`` to a 4-neighbour, the pixels real sensors lose first), the rest drawn
  uniformly among the other valid pixels (random holes);
- **hand-eye offset** (``hand_eye``): ``cam_to_base' = Δ · cam_to_base`` with ``Δ`` a rigid
  transform in the base frame, translation uniform in the ball of radius ``offset_t_max_m``,
  rotation vector uniform in the ball of radius ``offset_r_max_rad`` (uniform direction,
  magnitude ``max · U^(1/3)``).

Every replica draws all its numbers whatever the switches (a disabled family is then set to
its identity value), so turning one family off does not change the draws of the others.
Replica ``b``'s dropout pixels come from its own ``dropout_seed`` (drawn from ``rng``).

The candidates stay fixed (same pixels, same camera-frame geometry); :func:`compute_replicas`
recomputes the descriptors on each perturbed frame. Since groups d, g, q read only depth and
group a only colour (see :mod:`graspforge.stages.scene.descriptors`), photometric replicas change
only a, dropout changes only the depth groups (d, g, q, r), and hand-eye offsets change only r.
So a replica recomputes exactly those groups (on its perturbed data, r on the unperturbed depth
preparation when only ``cam_to_base`` moved) and keeps the unperturbed values of the others;
the candidate geometry and region are computed once per frame, and so are what every replica's
perturbation shares (the frame's mean luma; the valid and edge pixels the dropout draws from).
The photometric map acts on each 8-bit level alone and is applied as a 256-entry table built
with the same arithmetic. Every value equals :func:`~graspforge.stages.scene.descriptors.
compute_descriptors` on :func:`perturb_frame`'s frame bit for bit (tests/test_replicas.py).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
import pyarrow as pa

from graspforge import seeds as seeding
from graspforge.schemas import REPLICA_PARAMS
from graspforge.schemas.descriptors import GROUPS, REGISTRY

from graspforge.stages.common.geometry import rodrigues
from graspforge.stages.common.tables import table, vec3
from graspforge.stages.scene.descriptors import DescriptorParams, _Evaluator
from graspforge.stages.scene.rgbd import Frame
from graspforge.stages.common.gripper import FRANKA_PANDA, GripperSpec

__all__ = ["ReplicaParams", "ReplicaDraw", "draw_replicas", "perturb_frame", "compute_replicas",
           "replica_table"]


@dataclass(frozen=True)
class ReplicaParams:
    """Parameters of the replicas (see the module docstring).

    Attributes
    ----------
    n_replicas : int
        Replicas B per frame.
    brightness_max : float
        Largest additive brightness change, fraction of full scale.
    contrast_max : float
        Largest relative contrast change.
    dropout_max : float
        Largest fraction of valid depth pixels dropped.
    offset_t_max_m : float
        Largest hand-eye translation offset, m.
    offset_r_max_rad : float
        Largest hand-eye rotation offset, rad.
    edge_fraction : float
        Share of the dropped pixels taken at depth edges (as far as there are enough).
    edge_threshold_m : float
        Depth step that makes an edge pixel, m.
    photometric, dropout, hand_eye : bool
        Family switches.
    """

    n_replicas: int = 8
    brightness_max: float = 0.15
    contrast_max: float = 0.15
    dropout_max: float = 0.08
    offset_t_max_m: float = 0.002
    offset_r_max_rad: float = float(np.deg2rad(0.5))
    edge_fraction: float = 0.5
    edge_threshold_m: float = 0.01
    photometric: bool = True
    dropout: bool = True
    hand_eye: bool = True

    def __post_init__(self) -> None:
        if isinstance(self.n_replicas, bool) or not isinstance(self.n_replicas, int) \
                or self.n_replicas < 1:
            raise ValueError(f"n_replicas must be a positive integer, got {self.n_replicas!r}")
        for f in ("brightness_max", "contrast_max", "dropout_max", "offset_t_max_m",
                  "offset_r_max_rad", "edge_fraction", "edge_threshold_m"):
            v = getattr(self, f)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (
                    math.isfinite(v) and v >= 0):
                raise ValueError(f"{f} must be finite and >= 0, got {v!r}")
            object.__setattr__(self, f, float(v))
        if self.dropout_max > 1 or self.edge_fraction > 1:
            raise ValueError("dropout_max and edge_fraction must be <= 1")
        if self.contrast_max >= 1:
            raise ValueError(f"contrast_max must be < 1, got {self.contrast_max!r}")
        for f in ("photometric", "dropout", "hand_eye"):
            if not isinstance(getattr(self, f), bool):
                raise ValueError(f"{f} must be true or false")


@dataclass(frozen=True)
class ReplicaDraw:
    """The perturbation of one replica (a REPLICA_PARAMS row plus the dropout seed).

    Attributes
    ----------
    frame_id : str
    replica : int
    brightness : float
        Additive, fraction of full scale.
    contrast : float
        Relative contrast change (multiplier ``1 + contrast`` about the mean).
    dropout_fraction : float
        Fraction of valid depth pixels removed.
    offset_t : float64 (3,)
        Hand-eye translation offset (base frame), m.
    offset_r : float64 (3,)
        Hand-eye rotation offset (rotation vector, base frame), rad.
    dropout_seed : int
        Seed of the replica's dropout pixel choice.
    edge_fraction, edge_threshold_m : float
        As :class:`ReplicaParams`.
    """

    frame_id: str
    replica: int
    brightness: float = 0.0
    contrast: float = 0.0
    dropout_fraction: float = 0.0
    offset_t: tuple[float, float, float] = (0.0, 0.0, 0.0)
    offset_r: tuple[float, float, float] = (0.0, 0.0, 0.0)
    dropout_seed: int = 0
    edge_fraction: float = 0.5
    edge_threshold_m: float = 0.01


def _ball(rng: np.random.Generator, radius: float) -> np.ndarray:
    d = rng.normal(size=3)
    d /= max(np.linalg.norm(d), 1e-300)
    return d * radius * rng.random() ** (1.0 / 3.0)


def draw_replicas(frame_id: str, *, params: ReplicaParams,
                  rng: np.random.Generator) -> list[ReplicaDraw]:
    """The B perturbations of a frame (see the module docstring).

    Parameters
    ----------
    frame_id : str
    params : ReplicaParams
    rng : numpy.random.Generator

    Returns
    -------
    list of ReplicaDraw
        ``params.n_replicas`` draws, replica ``0 … B−1``; disabled families hold identity values.
    """
    p = params
    out = []
    for b in range(p.n_replicas):
        br = float(rng.uniform(-p.brightness_max, p.brightness_max))
        ct = float(rng.uniform(-p.contrast_max, p.contrast_max))
        df = float(rng.uniform(0.0, p.dropout_max))
        seed = int(rng.integers(0, 2 ** 63))
        ot = _ball(rng, p.offset_t_max_m)
        orot = _ball(rng, p.offset_r_max_rad)
        if not p.photometric:
            br = ct = 0.0
        if not p.dropout:
            df = 0.0
        if not p.hand_eye:
            ot = orot = np.zeros(3)
        out.append(ReplicaDraw(frame_id, b, br, ct, df, tuple(float(x) for x in ot),
                               tuple(float(x) for x in orot), seed, p.edge_fraction,
                               p.edge_threshold_m))
    return out


def _edge_pixels(depth: np.ndarray, thr: float) -> np.ndarray:
    e = np.zeros(depth.shape, dtype=bool)
    with np.errstate(invalid="ignore"):
        sx = np.abs(depth[:, 1:] - depth[:, :-1]) > thr
        sy = np.abs(depth[1:, :] - depth[:-1, :]) > thr
    e[:, :-1] |= sx
    e[:, 1:] |= sx
    e[:-1, :] |= sy
    e[1:, :] |= sy
    return e


_LUMA = np.array([0.299, 0.587, 0.114])


class _Perturber:
    """The three perturbations of one frame, with what every replica shares computed once:
    the frame's mean luma (photometric) and the valid / edge pixel indices (dropout).

    The photometric map acts on each colour value alone, so it is applied as a 256-entry
    table built with exactly the arithmetic of the module docstring (same values, bit for
    bit, as applying it to every pixel)."""

    def __init__(self, frame: Frame):
        self.frame = frame
        self._mean_luma = None
        self._pixels: dict[float, tuple] = {}

    @property
    def mean_luma(self) -> float:
        if self._mean_luma is None:
            rgb = self.frame.color.astype(np.float64) / 255.0
            self._mean_luma = float(np.mean(rgb @ _LUMA))
        return self._mean_luma

    @staticmethod
    def photometric(draw: ReplicaDraw) -> bool:
        return draw.brightness != 0.0 or draw.contrast != 0.0

    @staticmethod
    def hand_eye(draw: ReplicaDraw) -> bool:
        return bool(any(draw.offset_t) or any(draw.offset_r))

    def color(self, draw: ReplicaDraw) -> np.ndarray:
        """The perturbed colour (a new array)."""
        color = self.frame.color
        if not self.photometric(draw):
            return color.copy()
        m = self.mean_luma
        if color.dtype != np.uint8:  # not 8-bit levels: pixel by pixel
            rgb = (color.astype(np.float64) / 255.0 - m) * (1.0 + draw.contrast) + m + draw.brightness
            return np.rint(np.clip(rgb, 0.0, 1.0) * 255.0).astype(np.uint8)
        levels = np.arange(256, dtype=np.float64) / 255.0
        levels = (levels - m) * (1.0 + draw.contrast) + m + draw.brightness
        lut = np.rint(np.clip(levels, 0.0, 1.0) * 255.0).astype(np.uint8)
        return np.take(lut, color)

    def dropped(self, draw: ReplicaDraw) -> np.ndarray | None:
        """Flat indices of the depth pixels the draw invalidates (None: none)."""
        if not draw.dropout_fraction > 0.0:
            return None
        thr = float(draw.edge_threshold_m)
        if thr not in self._pixels:
            depth = self.frame.depth
            valid = np.isfinite(depth)
            edge = _edge_pixels(depth, thr) & valid
            self._pixels[thr] = (int(valid.sum()), np.flatnonzero(edge),
                                 np.flatnonzero(valid & ~edge))
        n_valid, e_idx, o_idx = self._pixels[thr]
        n_drop = int(round(draw.dropout_fraction * n_valid))
        if not n_drop:
            return None
        g = seeding.rng(int(draw.dropout_seed))
        n_e = min(int(round(draw.edge_fraction * n_drop)), len(e_idx))
        n_o = min(n_drop - n_e, len(o_idx))
        n_e = min(n_drop - n_o, len(e_idx))
        return np.concatenate([g.choice(e_idx, n_e, replace=False),
                               g.choice(o_idx, n_o, replace=False)])

    def depth(self, draw: ReplicaDraw, drop=None) -> np.ndarray:
        """The perturbed depth (a new array)."""
        depth = self.frame.depth.copy()
        if drop is None:
            drop = self.dropped(draw)
        if drop is not None:
            depth.reshape(-1)[drop] = np.nan
        return depth

    def cam_to_base(self, draw: ReplicaDraw) -> np.ndarray:
        T = self.frame.cam_to_base.copy()
        if self.hand_eye(draw):
            D = np.eye(4)
            D[:3, :3] = rodrigues(np.asarray(draw.offset_r, dtype=np.float64)[None, :],
                                  np.eye(3)).T
            D[:3, 3] = draw.offset_t
            T = D @ np.asarray(self.frame.cam_to_base, dtype=np.float64)
        return T


def perturb_frame(frame: Frame, draw: ReplicaDraw) -> Frame:
    """A perturbed copy of ``frame`` (the input is not modified).

    Parameters
    ----------
    frame : Frame
    draw : ReplicaDraw

    Returns
    -------
    Frame
        Same id, K, masks, objects and layout; colour, depth and ``cam_to_base`` perturbed as
        the module docstring says. A family at its identity value leaves its array an exact
        copy.
    """
    pt = _Perturber(frame)
    return replace(frame, color=pt.color(draw), depth=pt.depth(draw),
                   cam_to_base=pt.cam_to_base(draw), objects=list(frame.objects))


def replica_table(draws: list[ReplicaDraw]) -> pa.Table:
    """REPLICA_PARAMS rows of the draws."""
    cols = {
        "frame_id": pa.array([d.frame_id for d in draws], type=pa.string()),
        "replica": pa.array([d.replica for d in draws], type=pa.int32()),
        "brightness": pa.array([d.brightness for d in draws], type=pa.float64()),
        "contrast": pa.array([d.contrast for d in draws], type=pa.float64()),
        "dropout_fraction": pa.array([d.dropout_fraction for d in draws], type=pa.float64()),
        "offset_t": vec3(np.array([d.offset_t for d in draws], dtype=np.float64).reshape(-1, 3)),
        "offset_r": vec3(np.array([d.offset_r for d in draws], dtype=np.float64).reshape(-1, 3)),
    }
    return table(cols, REPLICA_PARAMS.schema)


def compute_replicas(frame: Frame, candidates: pa.Table, *, params: ReplicaParams,
                     descriptor_params: DescriptorParams, gripper: GripperSpec = FRANKA_PANDA,
                     rng: np.random.Generator) -> tuple[np.ndarray, pa.Table]:
    """Descriptors of the same candidates on B perturbed copies of the frame.

    Parameters
    ----------
    frame : Frame
    candidates : pyarrow.Table
        C CANDIDATES rows of the frame.
    params : ReplicaParams
    descriptor_params : DescriptorParams
    gripper : GripperSpec
    rng : numpy.random.Generator
        Source of :func:`draw_replicas`.

    Returns
    -------
    values : float32 (C, B, D)
        ``values[i, b]`` = descriptors of candidate ``i`` on replica ``b`` (registry order).
    params_table : pyarrow.Table
        The B REPLICA_PARAMS rows.
    """
    draws = draw_replicas(frame.frame_id, params=params, rng=rng)
    C, B, D = candidates.num_rows, len(draws), len(REGISTRY)
    values = np.empty((C, B, D), dtype=np.float32)
    if C == 0:
        return values, replica_table(draws)
    for b, row in zip([d.replica for d in draws], _replica_values(frame, candidates, draws,
                                                                  descriptor_params, gripper)):
        values[:, b] = row
    return values, replica_table(draws)


def _replica_values(frame: Frame, candidates: pa.Table, draws, descriptor_params, gripper):
    """Descriptors of each draw's perturbed frame, recomputing only what the draw changes.

    The candidate geometry and region are computed once; each group's value depends only on
    the data it reads (METHODS B3), so a replica starts from the unperturbed values and
    recomputes group a when its colour changes, d, g, q, r when its depth loses pixels, and r
    when its ``cam_to_base`` moves (r on the unperturbed depth preparation when the depth is
    unchanged). The result equals :func:`compute_descriptors` on :func:`perturb_frame`'s frame
    bit for bit (tests/test_replicas.py)."""
    ev = _Evaluator(frame, candidates, descriptor_params, gripper)
    pt = _Perturber(frame)
    plans = []
    for d in draws:
        photometric, drop, hand_eye = pt.photometric(d), pt.dropped(d), pt.hand_eye(d)
        groups = ("a" if photometric else "") + ("dgqr" if drop is not None else "") + \
            ("r" if hand_eye and drop is None else "")
        plans.append((d, photometric, drop, hand_eye, groups))
    # the unperturbed values of the groups some replica keeps, and the unperturbed depth
    # preparation when some replica recomputes r on the unchanged depth
    keep = "".join(g for g in GROUPS if any(g not in pl[4] for pl in plans))
    nominal_dep = ev.depth(frame) if any(pl[2] is None and pl[3] for pl in plans) else None
    nominal = ev.evaluate(frame, keep, dep=nominal_dep)[0] if keep else \
        np.zeros((ev.C, len(REGISTRY)), dtype=np.float32)
    for d, photometric, drop, hand_eye, groups in plans:
        if not groups:
            yield nominal
            continue
        fr = replace(frame,
                     color=pt.color(d) if photometric else frame.color,
                     depth=pt.depth(d, drop) if drop is not None else frame.depth,
                     cam_to_base=pt.cam_to_base(d) if hand_eye else frame.cam_to_base)
        out, _, _, _, _ = ev.evaluate(fr, groups, out=nominal.copy(),
                                      dep=None if drop is not None else nominal_dep)
        yield out


# -- the stage ---------------------------------------------------------------------------------
def run(frame: Frame, candidates: pa.Table, descriptor_params, gripper, *, params: ReplicaParams, rng):
    """The ``replicas`` stage: descriptors recomputed under perturbations of the frame."""
    from graspforge.stage import UnitOutput

    values, t = compute_replicas(frame, candidates, params=params, descriptor_params=descriptor_params,
                                 gripper=gripper, rng=rng)
    ids = np.asarray(candidates.column("candidate_id").to_numpy(zero_copy_only=False), dtype=np.int64)
    return UnitOutput(table=t, arrays={"candidate_id": ids, "values": values})


def _declare():
    from graspforge.stage import Gripper, Loaded, ParamsOf, Rng, Stage, Table

    return Stage("replicas", run, per="frame",
                 inputs={"frame": Loaded("frames"), "candidates": Table("candidates"),
                         "descriptor_params": ParamsOf("descriptors"), "gripper": Gripper(), "rng": Rng()},
                 outputs=("replicas", "replica_params"), params=ReplicaParams, version=1,
                 description="descriptors under lighting, depth-dropout and calibration perturbations (METHODS B4)")


STAGE = _declare()
