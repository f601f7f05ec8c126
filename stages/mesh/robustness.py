"""Robustness labels: Monte-Carlo probability of force closure (METHODS A3).

For each grasp, N perturbed copies of the grasp line are closed against the mesh and tested for
two-contact force closure. All ``2·G·N`` jaw rays of a call go into one embree query.

Open choices (all documented here and fixed by the profile):

- Perturbation order: the grasp is perturbed in the object frame (centre + δ, axis rotated by
  ``expm([ξ]×)``), then the object pose perturbation ``T_o = (R_o, t_o)`` is applied to the
  object by applying ``T_o⁻¹`` to the grasp line (rays are perturbed, never the mesh).
- The object rotation ``R_o`` turns about the object's centre of mass (as :mod:`objects`
  computes it: volume centroid when watertight, else area-weighted surface centroid), so the
  perturbation does not depend on where the file put its origin.
- Randomness: ``base = rng.integers(0, 2**63)`` once per call; grasp ``g`` uses the
  counter-based stream ``key_g = splitmix64(base ^ grasp_id_g)``; sample ``s`` of grasp ``g`` is a
  pure function of ``(key_g, s)``. A label never depends on the other grasps of the call, and
  the first ``n`` samples are the same for every ``N ≥ n``.
- Jaws start at ``±max_opening/2`` from the (perturbed) centre and move inward. A side's contact
  is its first surface hit, if that lies within ``max_opening`` along its ray and faces the jaw
  (``n·d < 0``); a first hit facing away means the jaw started inside the object: no contact.
- Contacts closer than ``1e-9`` m count as coincident (``c1 = c2``), which is a failure.

Implementation (:func:`label_robustness`): grasps are processed in blocks of about
``_BLOCK_SAMPLES`` samples in planar (structure-of-arrays) layout; the object rotation's axis and
trigonometry are computed once per sample and applied to both the centre and the axis; embree
is queried directly with the scaled float32 rays (``_geometry.first_hit_faces``) and hit
distances are recomputed in float64 from cached per-face tables. Both contacts lie on the
perturbed line, so the A3 angle test reduces exactly to one between each hit face's normal and
the line (see :func:`_fc_planar`). Every step is elementwise per sample: results do not depend
on the block size or on the other grasps of the call.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pyarrow as pa
import trimesh

from graspforge.schemas import ROBUSTNESS

from graspforge.stages.common.geometry import (axis_angle_planar, center_of_mass, first_hit_faces, hit_distance,
                        hit_tables, intersector, rodrigues, rotate_planar)
from graspforge.stages.common.normals import NormalParams
from graspforge.stages.common.randomness import normal_planar, splitmix64
from graspforge.stages.common.tables import column_vec3, table

__all__ = [
    "RobustnessProfile",
    "PROFILES",
    "RobustnessParams",
    "Contacts",
    "Perturbations",
    "close_jaws",
    "force_closure",
    "grasp_keys",
    "draw_perturbations",
    "perturb_lines",
    "label_robustness",
]

#: Contacts closer than this (m) are the same point.
MIN_CONTACT_SEPARATION_M = 1e-9
#: Tolerance on the hit distance below 0 (float64 plane re-computation of an embree hit).
_T_TOL = 1e-9
#: Normals drawn per sample: grasp translation (3), grasp rotation (3), object translation (3),
#: object rotation (3), friction (1).
_N_DRAWS = 13
#: Samples (grasps × N) processed per block in :func:`label_robustness`: keeps every
#: temporary small (cache-resident, no fresh pages per call); the results do not depend on it.
_BLOCK_SAMPLES = 8192


@dataclass(frozen=True)
class RobustnessProfile:
    """One named set of Monte-Carlo parameters (METHODS A3).

    Attributes
    ----------
    name : str
    n_samples : int
        N, samples per grasp.
    grasp_trans_sigma_m, grasp_rot_sigma_rad : float
        Grasp centre noise (isotropic normal, m) and axis rotation noise (rotation vector ξ,
        isotropic normal, rad).
    object_trans_sigma_m, object_rot_sigma_rad : float
        Object pose noise, same model.
    friction_mean, friction_std : float
        μ ~ N(mean, std²), clipped at 0.
    estimator : str
        Which stored value the profile's papers use as the label: ``"pfc"`` ((S+1)/(N+2)) or
        ``"mean"`` (S/N). Both are always stored.
    """

    name: str
    n_samples: int
    grasp_trans_sigma_m: float
    grasp_rot_sigma_rad: float
    object_trans_sigma_m: float
    object_rot_sigma_rad: float
    friction_mean: float
    friction_std: float
    estimator: str


#: METHODS A3 profiles. ``dexnet2017`` changes only what A3 lists (N = 25, friction std 0.316,
#: grasp rotation 0.001 rad, object 10 mm / 0.01 rad, plain mean); the grasp translation
#: (5 mm) and friction mean (0.5) stay as in ``dexnet2016``.
PROFILES: dict[str, RobustnessProfile] = {
    "dexnet2016": RobustnessProfile("dexnet2016", 100, 0.005, 0.1, 0.005, 0.1, 0.5, 0.1, "pfc"),
    "dexnet2017": RobustnessProfile("dexnet2017", 25, 0.005, 0.001, 0.010, 0.01, 0.5, 0.316,
                                    "mean"),
}


@dataclass(frozen=True)
class RobustnessParams:
    """Parameters of :func:`label_robustness`.

    Attributes
    ----------
    profile : str or RobustnessProfile
        A key of :data:`PROFILES`, or an explicit profile (e.g. a zero-noise one in tests).
    max_opening_m : float
        Jaw opening the closing starts from, m (default: the catalog gripper's max opening).
    normals : NormalParams
        The contact normal of the friction-cone test: smoothed over ``radius_m`` of surface
        (default) or the hit face's (``mode="face"``).
    """

    profile: str | RobustnessProfile = "dexnet2016"
    max_opening_m: float = 0.08
    normals: NormalParams = field(default_factory=NormalParams)

    @classmethod
    def gripper_defaults(cls, gripper) -> dict:
        """Defaults taken from the catalog's gripper: the jaws open as wide as it does."""
        return {"max_opening_m": gripper.max_opening_m}

    def resolved(self) -> RobustnessProfile:
        """The profile object."""
        if isinstance(self.profile, RobustnessProfile):
            return self.profile
        try:
            return PROFILES[self.profile]
        except KeyError:
            raise ValueError(f"unknown robustness profile {self.profile!r}; "
                             f"known: {sorted(PROFILES)}") from None


@dataclass
class Contacts:
    """Result of closing jaws along M lines.

    Attributes
    ----------
    c1, c2 : float64 (M, 3)
        Contacts of the jaw moving along ``+axis`` (c1) and along ``−axis`` (c2), m; NaN rows
        where that jaw made no contact.
    n1, n2 : float64 (M, 3)
        Outward unit face normals at the contacts; NaN where no contact.
    ok1, ok2 : bool (M,)
        Whether each jaw made contact.
    """

    c1: np.ndarray
    c2: np.ndarray
    n1: np.ndarray
    n2: np.ndarray
    ok1: np.ndarray
    ok2: np.ndarray


def _jaw_hits(isect, c, v, opening: float, normals=None):
    """Both jaws' first hits along lines given in planar layout (one embree query).

    ``c``, ``v``: 3 arrays each (any common shape S). Jaw 1 starts at ``c − h·v`` and moves
    along ``+v``, jaw 2 starts at ``c + h·v`` and moves along ``−v`` (``h = opening/2``).

    Returns
    -------
    t : float64 (2, *S)
        Hit distance of each jaw along its ray (garbage where it has no contact).
    den : float64 (2, *S)
        ``n·d`` of each jaw's hit face and ray direction (``< 0``: the face faces the jaw).
    ok : bool (2, *S)
        The jaw made contact: a first hit with ``−tol ≤ t ≤ opening`` facing the jaw.
    nrm : tuple of 3 float64 (2, *S)
        The contact normals (garbage where no contact): the hit faces' normals, or with
        ``normals`` (a :class:`~graspforge.stages.common.normals.NormalField`) the smoothed
        normals at the hit points.
    cone : float64 (2, *S)
        ``n·d`` with those normals: what the friction-cone test uses (``den`` itself without
        ``normals``). Which side was hit (``ok``) is always the face's: a smoothed normal follows
        the surface, not a face folded over by scan noise.
    """
    h = 0.5 * opening
    shape = (2,) + np.broadcast_shapes(*(np.shape(x) for x in (*c, *v)))
    o, d = [], []
    for ci, vi in zip(c, v):
        oi = np.empty(shape)
        hv = vi * h
        np.subtract(ci, hv, out=oi[0])
        np.add(ci, hv, out=oi[1])
        di = np.empty(shape)
        di[0] = vi
        np.negative(vi, out=di[1])
        o.append(oi)
        d.append(di)
    tri = first_hit_faces(isect, o, d)
    t, den, nrm = hit_distance(hit_tables(isect.mesh), tri, o, d)
    with np.errstate(invalid="ignore"):
        ok = tri >= 0
        ok &= den < 0  # NaN compares False
        ok &= t >= -_T_TOL
        ok &= t <= opening
    if normals is None:
        return t, den, ok, nrm, den
    with np.errstate(invalid="ignore"):
        pts = tuple(oi + t * di for oi, di in zip(o, d))
    nrm = normals.at_planar(pts, np.where(ok, tri, -1))
    cone = nrm[0] * d[0]
    cone += nrm[1] * d[1]
    cone += nrm[2] * d[2]
    return t, den, ok, nrm, cone


def _fc_planar(t, den, ok, v, mu, opening: float) -> np.ndarray:
    """Two-contact force closure (METHODS A3) from :func:`_jaw_hits`' output.

    Both contacts lie on the line: ``c2 − c1 = L·v`` with ``L = opening − t1 − t2``. So
    ``|c2 − c1| = |L|·|v|`` and, at each contact, ``|n_i·d_i|/|d_i| = |n_i·v|/|v|`` (``n_i·v`` is
    ``±den_i``); the A3 test ``arccos(|n_i·d_i|/|d_i|) ≤ atan(μ)`` is then exactly
    ``den_i²·(1 + μ²) ≥ |v|²`` (``cos(atan μ) = 1/sqrt(1 + μ²)``, arccos decreasing).
    """
    vx, vy, vz = v
    vv = vx * vx
    vv += vy * vy
    vv += vz * vz
    sep = opening - t[0]
    sep -= t[1]
    np.abs(sep, out=sep)
    sep *= np.sqrt(vv)
    lim = np.square(mu)
    lim += 1.0
    with np.errstate(invalid="ignore"):
        good = ok[0] & ok[1]
        good &= sep > MIN_CONTACT_SEPARATION_M
        for i in (0, 1):
            a = np.square(den[i])
            a *= lim
            good &= a >= vv
    return good


def _planar(x: np.ndarray):
    x = np.asarray(x, dtype=np.float64).reshape(-1, 3)
    return tuple(np.ascontiguousarray(x[:, i]) for i in range(3))


def close_jaws(isect, centers: np.ndarray, axes: np.ndarray, opening: float,
               normals=None) -> Contacts:
    """Close two jaws along lines and find their contacts (one batched ray query).

    Parameters
    ----------
    isect : trimesh.ray.ray_pyembree.RayMeshIntersector
        Intersector of the object mesh (``isect.mesh``).
    centers : float64 (M, 3)
        Line centres, m.
    axes : float64 (M, 3)
        Unit line directions.
    opening : float
        Initial jaw distance, m: jaws start at ``centers ∓ opening/2 · axes``.
    normals : NormalField, optional
        Smoothed contact normals (default: the hit faces' normals).

    Returns
    -------
    Contacts
        A jaw's contact is its ray's first hit, kept if ``0 ≤ t ≤ opening`` and the face
        faces the jaw (``n·d < 0``).
    """
    c = _planar(centers)
    v = _planar(axes)
    t, _, ok, nrm, _ = _jaw_hits(isect, c, v, opening, normals)
    h = 0.5 * opening
    pts = np.empty((2, len(c[0]), 3))
    nn = np.empty((2, len(c[0]), 3))
    for i in range(3):
        pts[0, :, i] = c[i] - h * v[i] + t[0] * v[i]
        pts[1, :, i] = c[i] + h * v[i] - t[1] * v[i]
        nn[..., i] = nrm[i]
    pts[~ok] = np.nan
    nn[~ok] = np.nan
    return Contacts(pts[0], pts[1], nn[0], nn[1], ok[0].copy(), ok[1].copy())


def force_closure(isect, centers: np.ndarray, axes: np.ndarray, mu: np.ndarray,
                  max_opening: float, normals=None) -> np.ndarray:
    """Close jaws along M lines and test two-contact force closure (METHODS A3).

    Parameters
    ----------
    isect : RayMeshIntersector
    centers : float64 (M, 3)
        Line centres, m.
    axes : float64 (M, 3)
        Unit closing directions.
    mu : float64 (M,) or scalar
        Friction coefficients (≥ 0).
    max_opening : float
        Initial jaw distance, m.
    normals : NormalField, optional
        Smoothed contact normals for the cone test (default: the hit faces' normals).

    Returns
    -------
    bool (M,)
        True iff both jaws made contact, the contacts differ, and at each contact the unsigned
        angle between the normal line and the line to the other contact is ≤ atan(μ).
    """
    c = _planar(centers)
    v = _planar(axes)
    t, _, ok, _, cone = _jaw_hits(isect, c, v, max_opening, normals)
    mu = np.broadcast_to(np.asarray(mu, dtype=np.float64), c[0].shape)
    return _fc_planar(t, cone, ok, v, mu, max_opening)


def grasp_keys(grasp_ids: np.ndarray, base: int) -> np.ndarray:
    """Per-grasp stream keys ``splitmix64(base ^ grasp_id)``, uint64 (G,)."""
    ids = np.asarray(grasp_ids, dtype=np.int64).astype(np.uint64)
    return splitmix64(np.uint64(base) ^ ids)


@dataclass
class Perturbations:
    """Scaled perturbation draws of G grasps × N samples (see :func:`draw_perturbations`).

    Attributes
    ----------
    grasp_trans : float64 (G, N, 3), m
    grasp_rot : float64 (G, N, 3), rad (rotation vectors)
    object_trans : float64 (G, N, 3), m
    object_rot : float64 (G, N, 3), rad (rotation vectors)
    mu : float64 (G, N), friction coefficients (clipped at 0)
    """

    grasp_trans: np.ndarray
    grasp_rot: np.ndarray
    object_trans: np.ndarray
    object_rot: np.ndarray
    mu: np.ndarray = field(repr=False)


def draw_perturbations(keys: np.ndarray, profile: RobustnessProfile) -> Perturbations:
    """Draw N perturbations per grasp key from the counter-based normal stream.

    Sample ``s`` of key ``k`` uses ``normal(k, N, 13)[s]``: columns 0–2 grasp translation,
    3–5 grasp rotation, 6–8 object translation, 9–11 object rotation, 12 friction, each scaled by
    the profile's σ (friction: ``max(mean + std·z, 0)``). :func:`label_robustness` uses exactly
    these draws (it reads the same planar array, :func:`graspforge.stages.common.randomness.normal_planar`).
    """
    p = profile
    z = normal_planar(keys, p.n_samples, _N_DRAWS)  # (13, G, N)

    def vec(i, sigma):
        return np.moveaxis(sigma * z[i:i + 3], 0, -1)

    return Perturbations(
        grasp_trans=vec(0, p.grasp_trans_sigma_m),
        grasp_rot=vec(3, p.grasp_rot_sigma_rad),
        object_trans=vec(6, p.object_trans_sigma_m),
        object_rot=vec(9, p.object_rot_sigma_rad),
        mu=np.maximum(p.friction_mean + p.friction_std * z[12], 0.0),
    )


def perturb_lines(centers: np.ndarray, axes: np.ndarray, pert: Perturbations,
                  rotation_center: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Perturbed grasp lines in the (unperturbed) object frame.

    ``c' = c + δ_g``, ``v' = expm([ξ_g]×) v``; the object moves by ``p ↦ R_o (p − o) + o + t_o``
    (``o`` = ``rotation_center``), so the line seen in the object frame is
    ``c'' = R_oᵀ (c' − o − t_o) + o``, ``v'' = R_oᵀ v'``.

    Parameters
    ----------
    centers, axes : float64 (G, 3)
    pert : Perturbations with arrays (G, N, ...)
    rotation_center : float64 (3,), m

    Returns
    -------
    centers, axes : float64 (G, N, 3)
    """
    c = np.asarray(centers, dtype=np.float64)[:, None, :]
    v = np.asarray(axes, dtype=np.float64)[:, None, :]
    o = np.asarray(rotation_center, dtype=np.float64).reshape(1, 1, 3)
    c1 = c + pert.grasp_trans
    v1 = rodrigues(pert.grasp_rot, v)
    # R_oᵀ = expm([−ξ_o]×)
    c2 = rodrigues(-pert.object_rot, c1 - o - pert.object_trans) + o
    v2 = rodrigues(-pert.object_rot, v1)
    return c2, v2


def _count_successes(isect, centers: np.ndarray, axes: np.ndarray, keys: np.ndarray,
                     prof: RobustnessProfile, com: np.ndarray, opening: float,
                     block_samples: int = _BLOCK_SAMPLES, normals=None) -> np.ndarray:
    """S per grasp: the vectorised A3 Monte Carlo, in blocks of whole grasps, planar layout.

    Per sample (draws ``z`` of :func:`draw_perturbations`): ``v' = R_g v`` with
    ``R_g = expm([σ_r z_{3:6}]×)``; the line seen in the object frame is
    ``c'' = R_oᵀ (c + δ_g − o − t_o) + o``, ``v'' = R_oᵀ v'``, where ``R_oᵀ`` (axis, cos, sin)
    is computed once per sample and applied to both. Same model as :func:`perturb_lines`.
    Every operation is elementwise per sample, so a grasp's count does not depend on the
    block it falls in, nor on the other grasps.
    """
    g = len(centers)
    n = prof.n_samples
    out = np.zeros(g, dtype=np.int64)
    step = max(1, block_samples // max(n, 1))
    st, sr = prof.grasp_trans_sigma_m, prof.grasp_rot_sigma_rad
    ot, orr = prof.object_trans_sigma_m, prof.object_rot_sigma_rad
    for b0 in range(0, g, step):
        sl = slice(b0, min(g, b0 + step))
        z = normal_planar(keys[sl], n, _N_DRAWS)  # (13, gb, n)
        c = centers[sl]
        v = axes[sl]
        k, cos, sin = axis_angle_planar(z[3:6], sr)
        v1 = rotate_planar(k, cos, sin, tuple(v[:, i:i + 1] for i in range(3)))
        q = []
        for i in range(3):
            qi = z[i] * st
            qi += (c[:, i] - com[i])[:, None]
            qi -= z[6 + i] * ot
            q.append(qi)
        k, cos, sin = axis_angle_planar(z[9:12], orr)
        np.negative(sin, out=sin)  # R_oᵀ = rotation by −θ about the same axis
        c2 = rotate_planar(k, cos, sin, q)
        for i in range(3):
            np.add(c2[i], com[i], out=c2[i])
        v2 = rotate_planar(k, cos, sin, v1)
        mu = z[12] * prof.friction_std
        mu += prof.friction_mean
        np.maximum(mu, 0.0, out=mu)
        t, _, ok, _, cone = _jaw_hits(isect, c2, v2, opening, normals)
        fc = _fc_planar(t, cone, ok, v2, mu, opening)
        out[sl] = np.count_nonzero(fc, axis=1)
    return out


def label_robustness(mesh: trimesh.Trimesh, grasps: pa.Table, *,
                     params: RobustnessParams = RobustnessParams(),
                     rng: np.random.Generator) -> pa.Table:
    """Robustness (probability of force closure) of every grasp of one object (METHODS A3).

    Parameters
    ----------
    mesh : trimesh.Trimesh
        The prepared object mesh (metres, object frame).
    grasps : pyarrow.Table
        Rows of the ``grasps`` dataset of this object (``grasp_id``, ``object_id``, ``center``,
        ``axis`` are used).
    params : RobustnessParams
    rng : numpy.random.Generator
        Exactly one draw (``integers(0, 2**63)``) is taken from it, whatever the grasp count.

    Returns
    -------
    pyarrow.Table
        :data:`graspforge.schemas.ROBUSTNESS`, rows in the order of ``grasps``:
        ``n_success`` = S, ``pfc = (S + 1)/(N + 2)``, ``pfc_mean = S/N``.
    """
    prof = params.resolved()
    base = int(rng.integers(0, 2**63))
    g = grasps.num_rows
    ids = np.asarray(grasps.column("grasp_id").to_numpy(zero_copy_only=False), dtype=np.int64)
    if g == 0:
        s = np.zeros(0, dtype=np.int64)
    else:
        centers = column_vec3(grasps, "center")
        axes = column_vec3(grasps, "axis")
        com, _ = center_of_mass(mesh)
        s = _count_successes(intersector(mesh), centers, axes, grasp_keys(ids, base), prof,
                             np.asarray(com, dtype=np.float64), params.max_opening_m,
                             normals=params.normals.field(mesh))
    n = prof.n_samples
    return table({
        "grasp_id": pa.array(ids, type=pa.int64()),
        "object_id": grasps.column("object_id").combine_chunks(),
        "profile": pa.array([prof.name] * g, type=pa.string()),
        "n_samples": pa.array(np.full(g, n, dtype=np.int32)),
        "n_success": pa.array(s.astype(np.int32)),
        "pfc": pa.array((s + 1.0) / (n + 2.0)),
        "pfc_mean": pa.array(s / float(n)),
    }, ROBUSTNESS.schema)


# -- the stage ---------------------------------------------------------------------------------
def run(mesh, grasps, *, params: RobustnessParams, rng):
    """The ``robustness`` stage: the Monte-Carlo force-closure probability of every grasp."""
    return label_robustness(mesh, grasps, params=params, rng=rng)


def _declare():
    from graspforge.stage import Loaded, Rng, Stage, Table

    return Stage("robustness", run, per="object",
                 inputs={"mesh": Loaded("objects"), "grasps": Table("grasps"), "rng": Rng()},
                 outputs=("robustness",), params=RobustnessParams, version=2,
                 description="probability of force closure under pose, friction and centre-of-mass noise (METHODS A3)")


STAGE = _declare()
