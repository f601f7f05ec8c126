"""Antipodal grasp sampling and user-grasp import (METHODS A2).

Open choices (documented here, fixed by :class:`GraspParams`):

- **Candidate stream.** ``base = rng.integers(0, 2**63)`` once; candidate ``i`` (its
  ``sample_index``) uses 5 uniforms of the counter-based stream ``splitmix64(base ^ i)``: face
  choice (area-weighted), two barycentric coordinates (uniform on the triangle), two cone
  angles. Candidate ``i`` is therefore the same whatever the round size, ``n_grasps`` or
  ``oversample``; only how many candidates are drawn depends on them.
- **Axis in the friction cone.** Uniform in solid angle inside the cone of half-angle
  ``α = atan(friction)`` around the inward normal ``−n1``: ``cos θ ~ U[cos α, 1]``,
  ``φ ~ U[0, 2π)`` (not a Dirichlet mix of cone edges).
- **Contacts** (``contact_rules``, METHODS A2 as revised). Each draw ``(c1, v)`` yields up to
  two pairs, one per rule, and the contacts of both are where the open jaws touch:

  * ``"first_exit"``: ``c2`` = the first exit of the ray from ``c1 + 1e-6·v`` along ``v`` (a
    pinch of the nearest wall: the rim or wall of a cup, the edge of a plate);
  * ``"outermost"``: ``c2`` = the outermost exit within the opening, found by a ray from
    ``c1 + w_max·v`` back along ``−v`` whose first hit must face ``+v`` (else the object
    reaches past the opening): the whole object between the jaws.

  Around the pair's midpoint the jaws then close from ``w_max/2`` on both sides, as in A3
  (:func:`~graspforge.stages.mesh.robustness.close_jaws`); their first hits are the stored
  contacts and the grasp centre is re-centred on them (a shift along ``v``; the closing is
  repeated there and must make the same contacts). A pair is thus exactly what the
  unperturbed A3 closing finds, so label and features describe one physical grasp. Where a
  jaw of the open gripper would start inside the body (a thin wall whose other side lies
  within ``w_max/2``: the finger cannot get in) there is no pair (``blocked``); whether a
  finger fits beside a wall otherwise is the collision check's to decide. A pair is kept if
  ``min_contact_dist ≤ |c2 − c1|`` (2 mm: thin walls are graspable) and ``v`` lies within
  both contacts' friction cones. On convex shapes both rules give the same pair, and the
  de-duplication keeps the first-exit one.
- **De-duplication.** ``d = |x1 − x2| + α_d·(2/π)·arccos|v1·v2|`` (``x`` = grasp centre);
  greedy in ``(sample_index, rule)`` order: a candidate is dropped if an earlier *kept*
  candidate is within ``dedup_threshold``. Done before the collision check, on all antipodal candidates
  drawn so far, so the decision for candidate ``i`` depends only on candidates ``< i``.
- **Approaches.** ``K = n_approaches`` directions ``φ_k = 2πk/K`` around the axis, starting from
  ``u`` = normalised component, perpendicular to the axis, of the world axis (x, y or z) least
  aligned with it (``w = v × u``). ALL K approaches of a grasp are checked (fast enough: see
  the stage report); ``approach_index`` = the first free one, ``n_free_approaches`` = how many
  of the K are free. Grasps with no free approach are dropped.
- **Rounds.** Candidates are drawn in rounds of ``oversample · n_grasps`` until ``n_grasps``
  grasps survive or ``max_rounds`` rounds were drawn; the kept grasps are the ``n_grasps``
  survivors first in ``(sample_index, rule)`` order. ``grasp_id`` hashes ``(object_id,
  "antipodal", sample_index)`` for first-exit pairs (the ids of earlier releases) and
  ``(object_id, "antipodal/outermost", sample_index)`` for outermost ones.
"""
from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np
import pyarrow as pa
import trimesh
from scipy.spatial import cKDTree

from graspforge.schemas import GRASPS

from graspforge.stages.common.collision import Collider, approach_directions
from graspforge.stages.common.geometry import cast_first, intersector, perpendicular_basis, unit
from graspforge.stages.common.randomness import hash_ids, splitmix64, uniform
from graspforge.stages.common.tables import column_vec3, table, vec3
from graspforge.stages.common.errors import BadInput
from graspforge.stages.common.gripper import FRANKA_PANDA, GripperSpec
from graspforge.stages.common.normals import NormalParams
from graspforge.stages.mesh.robustness import close_jaws

__all__ = ["GraspParams", "sample_grasps", "grasps_from_user", "antipodal_candidates"]

#: Offset of the second-contact ray origin from c1 along v (avoids the self-hit), m.
_RAY_EPS_M = 1e-6
#: The second-contact rules (METHODS A2), in the order their pairs are de-duplicated.
CONTACT_RULES = ("first_exit", "outermost")
#: The origin string hashed into each rule's grasp ids (first-exit ids are those of release 1).
_ID_ORIGIN = {"first_exit": "antipodal", "outermost": "antipodal/outermost"}
#: Two closings make "the same contacts" within this distance, m.
_SAME_CONTACT_M = 1e-6


@dataclass(frozen=True)
class GraspParams:
    """Parameters of :func:`sample_grasps` and :func:`grasps_from_user`.

    Attributes
    ----------
    n_grasps : int
        Grasps to keep per object (at most).
    friction : float
        μ_s of the friction cones used for sampling (half-angle ``atan(friction)``).
    min_contact_dist : float
        Smallest accepted contact distance ``|c2 − c1|``, m (METHODS A2: 2 mm, so a pinch of a
        thin wall counts; the collision check decides whether the fingers fit).
    dedup_alpha : float
        Weight α of the axis-angle term of the grasp distance, m.
    dedup_threshold : float
        Grasps closer than this (in the grasp distance) are duplicates, m.
    n_approaches : int
        K approach directions tried around each axis.
    oversample : int
        Candidates drawn per round = ``oversample · n_grasps``.
    max_rounds : int
        Most rounds of candidates. Only objects short of ``n_grasps`` use more than the first
        few (candidate ``i`` does not depend on the rounds), so a generous budget costs nothing
        on the others and finds grasps on objects where they are rare (the rim of a thin plate).
    gripper : GripperSpec or mapping
        A mapping (e.g. a ``yaml.safe_load``-ed gripper file) is validated into a spec.
    contact_rules : tuple of str
        Which second-contact rules make pairs, in de-duplication order: ``"first_exit"``,
        ``"outermost"`` or both (METHODS A2, the default; see the module docstring).
    normals : NormalParams
        The contact normals: the friction cones at c1 (where the axis is drawn) and at both
        jaw contacts, and the stored ``n1``, ``n2``. Smoothed over ``radius_m`` of surface by
        default, or the hit face's (``mode="face"``); which side a ray hit is always the face's.
    """

    n_grasps: int = 200
    friction: float = 0.5
    min_contact_dist: float = 0.002
    dedup_alpha: float = 0.05
    dedup_threshold: float = 0.0025
    n_approaches: int = 8
    oversample: int = 4
    max_rounds: int = 10
    gripper: GripperSpec = field(default=FRANKA_PANDA)
    contact_rules: tuple[str, ...] = CONTACT_RULES
    normals: NormalParams = field(default_factory=NormalParams)

    def __post_init__(self) -> None:
        rules = ((self.contact_rules,) if isinstance(self.contact_rules, str)
                 else tuple(self.contact_rules))
        if not rules or len(set(rules)) != len(rules) or not set(rules) <= set(CONTACT_RULES):
            raise ValueError(f"contact_rules must be one or both of {list(CONTACT_RULES)} "
                             f"(no repeats), got {self.contact_rules!r}")
        # stored in the canonical order: the de-duplication keeps the first rule's pair
        object.__setattr__(self, "contact_rules", tuple(r for r in CONTACT_RULES if r in rules))
        if not self.min_contact_dist > 0:
            raise ValueError(f"min_contact_dist must be > 0, got {self.min_contact_dist!r}")
        # A gripper given as a parsed YAML mapping (run config) becomes a validated spec.
        if isinstance(self.gripper, Mapping):
            object.__setattr__(self, "gripper", GripperSpec.from_mapping(self.gripper))
        if not isinstance(self.gripper, GripperSpec):
            raise ValueError(f"gripper must be a GripperSpec or a mapping, got {self.gripper!r}")
        for k in ("n_grasps", "n_approaches", "oversample", "max_rounds"):
            if int(getattr(self, k)) < 1:
                raise ValueError(f"{k} must be >= 1, got {getattr(self, k)!r}")
        if not self.friction > 0:
            raise ValueError(f"friction must be > 0, got {self.friction!r}")


@dataclass
class _Candidates:
    """Antipodal candidates (all arrays row-aligned)."""

    index: np.ndarray   # int64 (C,)
    c1: np.ndarray      # (C, 3)
    c2: np.ndarray
    n1: np.ndarray
    n2: np.ndarray
    axis: np.ndarray
    rule: np.ndarray    # int8 (C,): position in CONTACT_RULES

    _FIELDS = ("index", "c1", "c2", "n1", "n2", "axis", "rule")

    def take(self, sel) -> "_Candidates":
        return _Candidates(*(getattr(self, k)[sel] for k in self._FIELDS))

    @staticmethod
    def concat(parts: list["_Candidates"]) -> "_Candidates":
        return _Candidates(*(np.concatenate([getattr(p, k) for p in parts])
                             for k in _Candidates._FIELDS))

    @staticmethod
    def empty() -> "_Candidates":
        return _Candidates(np.zeros(0, np.int64), *(np.zeros((0, 3)) for _ in range(5)),
                           np.zeros(0, np.int8))

    @property
    def center(self) -> np.ndarray:
        return 0.5 * (self.c1 + self.c2)


def antipodal_candidates(mesh: trimesh.Trimesh, isect, index: np.ndarray, base: int,
                         params: GraspParams, stats: dict | None = None) -> _Candidates:
    """Draw candidates ``index`` and keep the antipodal ones (no de-duplication, no collision).

    Parameters
    ----------
    mesh : trimesh.Trimesh
    isect : RayMeshIntersector of ``mesh``
    index : int64 (C,)
        Sample indices to draw.
    base : int
        Stream base (``rng.integers(0, 2**63)`` of the call).
    params : GraspParams
    stats : dict, optional
        Counts added to (see :data:`COVERAGE_COUNTS`), per candidate pair (one per draw and
        rule): drawn, and why those that failed did, in the order of the tests (no exit,
        wider than the opening, a jaw blocked, thinner than ``min_contact_dist``, outside a
        friction cone).

    Returns
    -------
    _Candidates
        The pairs that passed, in ``(index, rule)`` order.
    """
    index = np.asarray(index, dtype=np.int64)
    keys = splitmix64(np.uint64(base) ^ index.astype(np.uint64))
    u = uniform(keys, 1, 5)[:, 0, :]
    area = mesh.area_faces
    cdf = np.cumsum(area)
    face = np.minimum(np.searchsorted(cdf, u[:, 0] * cdf[-1], side="right"), len(area) - 1)
    tri = mesh.triangles[face]
    r1 = np.sqrt(u[:, 1:2])
    r2 = u[:, 2:3]
    c1 = (1.0 - r1) * tri[:, 0] + r1 * (1.0 - r2) * tri[:, 1] + r1 * r2 * tri[:, 2]
    normals = params.normals.field(mesh)
    n1 = mesh.face_normals[face] if normals is None else normals.at(c1, face)

    half = np.arctan(params.friction)
    cos_t = 1.0 - u[:, 3] * (1.0 - np.cos(half))
    sin_t = np.sqrt(np.maximum(0.0, 1.0 - cos_t**2))
    phi = 2.0 * np.pi * u[:, 4]
    inward = -n1
    b1, b2 = perpendicular_basis(inward)
    v = (cos_t[:, None] * inward
         + sin_t[:, None] * (np.cos(phi)[:, None] * b1 + np.sin(phi)[:, None] * b2))
    v = unit(v)

    w_max = params.gripper.max_opening_m
    cos_half = np.cos(half)
    parts = []
    for rule in params.contact_rules:
        if rule == "first_exit":  # the nearest wall's other side
            origin = c1 + _RAY_EPS_M * v
            tri2, t, n2 = cast_first(isect, origin, v)
            c2 = origin + t[:, None] * v
        else:  # outermost: where the far jaw, closing from the full opening, first touches
            origin = c1 + w_max * v
            tri2, t, n2 = cast_first(isect, origin, -v)
            c2 = origin - t[:, None] * v
        with np.errstate(invalid="ignore"):
            hit = tri2 >= 0
            # first exit: the hit must leave the body; outermost: a hit facing -v means the
            # far jaw's start is inside the body, i.e. the object reaches past the opening
            exit_ = hit & (np.einsum("ij,ij->i", n2, v) > 0)
            fits = exit_ & (np.linalg.norm(c2 - c1, axis=1) <= w_max)
        pair = _jaw_pair(isect, 0.5 * (c1 + c2), v, w_max, fits, normals)
        width = np.linalg.norm(pair.c2 - pair.c1, axis=1)
        with np.errstate(invalid="ignore"):
            thick = pair.ok & (width >= params.min_contact_dist)
            ok = (thick & (-np.einsum("ij,ij->i", v, pair.n1) >= cos_half)
                  & (np.einsum("ij,ij->i", v, pair.n2) >= cos_half))
        if stats is not None:
            no_exit = ~exit_ if rule == "first_exit" else ~hit
            for k, n in (("drawn", len(index)), ("no_exit", int(no_exit.sum())),
                         ("too_wide", int((~no_exit & ~fits).sum())),
                         ("blocked", int((fits & ~pair.ok).sum())),
                         ("too_thin", int((pair.ok & ~thick).sum())),
                         ("outside_cone", int((thick & ~ok).sum())), ("antipodal", int(ok.sum()))):
                stats[k] = stats.get(k, 0) + n
        parts.append(_Candidates(index[ok], pair.c1[ok], pair.c2[ok], pair.n1[ok], pair.n2[ok],
                                 v[ok], np.full(int(ok.sum()), CONTACT_RULES.index(rule), np.int8)))
    out = _Candidates.concat(parts)
    return out.take(np.lexsort((out.rule, out.index)))


@dataclass
class _Pair:
    """Contacts of the open jaws closing on lines (row-aligned; NaN where ``~ok``)."""

    c1: np.ndarray
    c2: np.ndarray
    n1: np.ndarray
    n2: np.ndarray
    ok: np.ndarray


def _jaw_pair(isect, centers: np.ndarray, axes: np.ndarray, opening: float,
              where: np.ndarray, normals=None) -> _Pair:
    """Where the open jaws touch, closing along each line from ``opening/2`` on both sides.

    The jaws close about ``centers`` (A3's unperturbed closing); the contacts' midpoint is
    then closed on again, and a pair is ``ok`` only if both closings make both contacts at
    the same points (within :data:`_SAME_CONTACT_M`), so the stored centre reproduces them.

    Parameters
    ----------
    isect : RayMeshIntersector
    centers : float64 (C, 3)
        Points on each line, m.
    axes : float64 (C, 3)
        Unit closing axes ``v``.
    opening : float
        ``w_max``, m.
    where : bool (C,)
        Lines to close on (the others get ``ok = False``).
    normals : NormalField, optional
        Smoothed contact normals (default: the hit faces').

    Returns
    -------
    _Pair
    """
    n = len(centers)
    c1 = np.full((n, 3), np.nan)
    c2, n1, n2 = c1.copy(), c1.copy(), c1.copy()
    ok = np.zeros(n, dtype=bool)
    sel = np.flatnonzero(where)
    if len(sel):
        first = close_jaws(isect, centers[sel], axes[sel], opening, normals)
        both = first.ok1 & first.ok2
        mid = 0.5 * (first.c1 + first.c2)
        again = close_jaws(isect, np.where(both[:, None], mid, centers[sel]), axes[sel], opening)
        with np.errstate(invalid="ignore"):
            same = (both & again.ok1 & again.ok2
                    & (np.linalg.norm(again.c1 - first.c1, axis=1) <= _SAME_CONTACT_M)
                    & (np.linalg.norm(again.c2 - first.c2, axis=1) <= _SAME_CONTACT_M))
        c1[sel], c2[sel], n1[sel], n2[sel] = first.c1, first.c2, first.n1, first.n2
        ok[sel] = same
    return _Pair(c1, c2, n1, n2, ok)


def _dedup(c: _Candidates, alpha: float, threshold: float) -> np.ndarray:
    """Greedy de-duplication in index order (``c`` sorted by index); bool keep mask (C,).

    Vectorised: candidate pairs from a KD-tree on the centres (``|x1 − x2| < threshold`` is
    necessary), the full distance on those pairs, then a fixed-point sweep that settles, at
    each pass, every candidate whose earlier conflicting neighbours are all settled.
    """
    n = len(c.index)
    keep = np.ones(n, dtype=bool)
    if n < 2:
        return keep
    x = c.center
    pairs = cKDTree(x).query_pairs(r=threshold, output_type="ndarray")
    if len(pairs) == 0:
        return keep
    i, j = np.sort(pairs, axis=1).T  # i < j: j is the later one
    cosang = np.clip(np.abs(np.einsum("ij,ij->i", c.axis[i], c.axis[j])), 0.0, 1.0)
    d = np.linalg.norm(x[i] - x[j], axis=1) + alpha * (2.0 / np.pi) * np.arccos(cosang)
    conflict = d < threshold
    i, j = i[conflict], j[conflict]
    if len(i) == 0:
        return keep
    status = np.zeros(n, dtype=np.int8)  # 0 open, 1 kept, 2 dropped
    has_earlier = np.zeros(n, dtype=bool)
    has_earlier[j] = True
    status[~has_earlier] = 1
    while (status == 0).any():
        # dropped if an earlier neighbour is kept
        hit = j[(status[i] == 1) & (status[j] == 0)]
        status[hit] = 2
        # kept if every earlier neighbour is dropped
        blocking = np.bincount(j[status[i] != 2], minlength=n)
        status[(status == 0) & (blocking == 0)] = 1
    return status == 1


def _antipodality(axis: np.ndarray, n1: np.ndarray, n2: np.ndarray) -> np.ndarray:
    """Largest unsigned angle between the axis and the contact normal lines, rad (NaN if none)."""
    a1 = np.arccos(np.clip(np.abs(np.einsum("ij,ij->i", axis, n1)), 0.0, 1.0))
    a2 = np.arccos(np.clip(np.abs(np.einsum("ij,ij->i", axis, n2)), 0.0, 1.0))
    return np.maximum(a1, a2)


def _search_approaches(collider: Collider, centers: np.ndarray, axes: np.ndarray,
                       k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Check all K approaches of each grasp.

    Returns
    -------
    first : int32 (G,)
        Index of the first free approach, -1 if none.
    n_free : int32 (G,)
    approach : float64 (G, 3)
        The first free approach (approach 0 where none is free).
    """
    g = len(centers)
    dirs = approach_directions(axes, k)  # (G, K, 3)
    free = collider.free(np.repeat(centers, k, axis=0), np.repeat(axes, k, axis=0),
                         dirs.reshape(-1, 3)).reshape(g, k)
    n_free = free.sum(axis=1).astype(np.int32)
    first = np.where(n_free > 0, np.argmax(free, axis=1), -1).astype(np.int32)
    approach = dirs[np.arange(g), np.maximum(first, 0)]
    return first, n_free, approach


def _grasp_table(object_id: str, origin: str, sample_index: np.ndarray, center, axis, approach,
                 width, c1, c2, n1, n2, friction: float, approach_index, n_free,
                 ids: np.ndarray | None = None, rules=None) -> pa.Table:
    """GRASPS rows; ``ids`` default to ``hash_ids(object_id, origin, sample_index)``, ``rules``
    (the contact rule per row) to ``"jaws"`` (user grasps: the jaws' closing contacts)."""
    g = len(sample_index)
    if ids is None:
        ids = hash_ids(object_id, origin, sample_index)
    if rules is None:
        rules = ["jaws"] * g
    return table({
        "grasp_id": pa.array(ids, type=pa.int64()),
        "object_id": pa.array([object_id] * g, type=pa.string()),
        "origin": pa.array([origin] * g, type=pa.string()),
        "sample_index": pa.array(np.asarray(sample_index, dtype=np.int64)),
        "contact_rule": pa.array(list(rules), type=pa.string()),
        "center": vec3(center),
        "axis": vec3(axis),
        "approach": vec3(approach),
        "width": pa.array(np.asarray(width, dtype=np.float64)),
        "c1": vec3(c1),
        "c2": vec3(c2),
        "n1": vec3(n1),
        "n2": vec3(n2),
        "friction": pa.array(np.full(g, float(friction))),
        "antipodality": pa.array(_antipodality(axis, n1, n2) if g else np.zeros(0)),
        "approach_index": pa.array(np.asarray(approach_index, dtype=np.int32)),
        "n_free_approaches": pa.array(np.asarray(n_free, dtype=np.int32)),
    }, GRASPS.schema)


#: what :func:`sample_grasps` counts per object (``stats``), in the order a candidate is tested
COVERAGE_COUNTS = ("drawn", "no_exit", "too_wide", "blocked", "too_thin", "outside_cone",
                   "antipodal", "unique", "checked", "kept")


def sample_grasps(mesh: trimesh.Trimesh, *, object_id: str,
                  params: GraspParams = GraspParams(),
                  rng: np.random.Generator, stats: dict | None = None) -> pa.Table:
    """Sample collision-free antipodal grasps of one object (METHODS A2).

    Parameters
    ----------
    mesh : trimesh.Trimesh
        Prepared mesh (metres, object frame).
    object_id : str
    params : GraspParams
    rng : numpy.random.Generator
        Exactly one draw (``integers(0, 2**63)``) is taken.
    stats : dict, optional
        Filled with the counts of :data:`COVERAGE_COUNTS` (candidates drawn, each rejection,
        antipodal, after de-duplication, collision-checked, kept); the draws do not depend on it.

    Returns
    -------
    pyarrow.Table
        :data:`graspforge.schemas.GRASPS` with ``origin="antipodal"``, at most ``n_grasps``
        rows sorted by ``sample_index``; ``grasp_id = hash_ids(object_id, "antipodal",
        sample_index)``. See the module docstring for every sampling choice.

    Raises
    ------
    BadInput
        If the mesh has no faces (nothing to grasp).
    """
    if len(mesh.faces) == 0 or len(mesh.vertices) == 0:
        raise BadInput("the mesh has no faces: nothing to sample grasps on")
    base = int(rng.integers(0, 2**63))
    isect = intersector(mesh)
    per_round = params.oversample * params.n_grasps
    counts: dict = {}
    uniq = None
    parts: list[_Candidates] = []
    checked = 0            # deduplicated candidates already collision-checked (prefix)
    kept_parts: list[tuple[_Candidates, np.ndarray, np.ndarray, np.ndarray]] = []
    n_kept = 0
    collider = None
    for r in range(params.max_rounds):
        idx = np.arange(r * per_round, (r + 1) * per_round, dtype=np.int64)
        parts.append(antipodal_candidates(mesh, isect, idx, base, params, counts))
        allc = _Candidates.concat(parts)
        uniq = allc.take(_dedup(allc, params.dedup_alpha, params.dedup_threshold))
        # Earlier candidates' dedup decisions never change, so ``uniq[:checked]`` is stable.
        while checked < len(uniq.index) and n_kept < params.n_grasps:
            need = params.n_grasps - n_kept
            # Check a chunk a little larger than needed (most grasps of an isolated object pass).
            stop = min(len(uniq.index), checked + max(need + need // 4, 8))
            chunk = uniq.take(slice(checked, stop))
            if collider is None:
                collider = Collider(mesh, params.gripper)
            first, n_free, approach = _search_approaches(collider, chunk.center, chunk.axis,
                                                         params.n_approaches)
            ok = first >= 0
            kept_parts.append((chunk.take(ok), first[ok], n_free[ok], approach[ok]))
            n_kept += int(ok.sum())
            checked = stop
        if n_kept >= params.n_grasps:
            break

    if kept_parts:
        kc = _Candidates.concat([p[0] for p in kept_parts])
        first = np.concatenate([p[1] for p in kept_parts])
        n_free = np.concatenate([p[2] for p in kept_parts])
        approach = np.concatenate([p[3] for p in kept_parts])
    else:
        kc = _Candidates.empty()
        first = n_free = np.zeros(0, np.int32)
        approach = np.zeros((0, 3))
    sel = slice(0, params.n_grasps)  # already in (sample_index, rule) order
    kc = kc.take(sel)
    if stats is not None:
        stats.update({k: int(counts.get(k, 0))
                      for k in COVERAGE_COUNTS[:COVERAGE_COUNTS.index("antipodal") + 1]})
        stats.update(unique=0 if uniq is None else len(uniq.index), checked=int(checked),
                     kept=int(len(kc.index)))
    first, n_free, approach = first[sel], n_free[sel], approach[sel]
    rules = np.asarray(CONTACT_RULES, dtype=object)[kc.rule]
    ids = np.zeros(len(kc.index), dtype=np.int64)
    for k, rule in enumerate(CONTACT_RULES):
        mine = kc.rule == k
        ids[mine] = hash_ids(object_id, _ID_ORIGIN[rule], kc.index[mine])
    return _grasp_table(object_id, "antipodal", kc.index, kc.center, kc.axis, approach,
                        np.linalg.norm(kc.c2 - kc.c1, axis=1), kc.c1, kc.c2, kc.n1, kc.n2,
                        params.friction, first, n_free, ids=ids, rules=rules)


def grasps_from_user(mesh: trimesh.Trimesh, table_: pa.Table, *, object_id: str, origin: str,
                     params: GraspParams = GraspParams()) -> pa.Table:
    """Turn user-supplied grasps of one object into ``grasps`` rows.

    Parameters
    ----------
    mesh : trimesh.Trimesh
        Prepared mesh (metres, object frame).
    table_ : pyarrow.Table
        Columns ``center`` (3 floats, m), ``axis`` (3 floats), ``width`` (m) and optionally
        ``approach`` (3 floats; null rows allowed), already filtered to this object.
    object_id, origin : str
        ``origin`` is the name of the grasp source (stored, and hashed into ``grasp_id``).
    params : GraspParams

    Returns
    -------
    pyarrow.Table
        :data:`graspforge.schemas.GRASPS`, one row per input row, in input order,
        ``sample_index`` = row index, ``grasp_id = hash_ids(object_id, origin, row)``.

    Notes
    -----
    - Contacts: the jaws close along the given line from the gripper's max opening (the same
      routine as the robustness label, no perturbation). Missing contacts are NaN; then
      ``center`` and ``width`` stay as given, else ``center`` is the contacts' midpoint (a shift
      along the axis only) and ``width = |c2 − c1|``.
    - Approach: a given approach is projected perpendicular to the axis and checked with fcl
      (``approach_index = -1``, ``n_free_approaches`` 1 or 0). Otherwise the K approaches are
      searched as for sampled grasps; if none is free, approach 0 is stored with
      ``approach_index = 0`` and ``n_free_approaches = 0``. User grasps are never dropped.

    Raises
    ------
    BadInput
        Missing columns, non-finite values, zero axis, approach parallel to the axis.
    """
    for col in ("center", "axis", "width"):
        if col not in table_.column_names:
            raise BadInput(f"user grasps lack the column {col!r} (need center, axis, width)")
    try:
        center = column_vec3(table_, "center")
        axis_in = column_vec3(table_, "axis")
        appr_in = (column_vec3(table_, "approach") if "approach" in table_.column_names
                   else np.full((table_.num_rows, 3), np.nan))
    except ValueError as exc:
        raise BadInput(f"user grasps: {exc}") from None
    width_in = np.asarray(table_.column("width").to_numpy(zero_copy_only=False), dtype=np.float64)
    g = table_.num_rows
    if not (np.isfinite(center).all() and np.isfinite(axis_in).all()
            and np.isfinite(width_in).all()):
        raise BadInput("user grasps: center, axis and width must be finite on every row")
    norm = np.linalg.norm(axis_in, axis=1)
    if (norm <= 1e-12).any():
        raise BadInput(f"user grasps: zero axis on rows {np.flatnonzero(norm <= 1e-12)[:10]}")
    axis = axis_in / norm[:, None]

    isect = intersector(mesh)
    ct = close_jaws(isect, center, axis, params.gripper.max_opening_m, params.normals.field(mesh))
    both = ct.ok1 & ct.ok2
    center_out = np.where(both[:, None], 0.5 * (ct.c1 + ct.c2), center)
    width = np.where(both, np.linalg.norm(ct.c2 - ct.c1, axis=1), width_in)

    given = np.isfinite(appr_in).all(axis=1)
    approach = np.zeros((g, 3))
    approach_index = np.zeros(g, dtype=np.int32)
    n_free = np.zeros(g, dtype=np.int32)
    collider = Collider(mesh, params.gripper) if g else None
    if given.any():
        a = appr_in[given]
        ax = axis[given]
        a = a - ax * np.einsum("ij,ij->i", a, ax)[:, None]
        an = np.linalg.norm(a, axis=1)
        if (an <= 1e-9).any():
            raise BadInput("user grasps: an approach is parallel to its axis")
        a = a / an[:, None]
        approach[given] = a
        approach_index[given] = -1
        n_free[given] = collider.free(center_out[given], ax, a).astype(np.int32)
    if (~given).any():
        first, nf, a = _search_approaches(collider, center_out[~given], axis[~given],
                                          params.n_approaches)
        approach[~given] = a
        approach_index[~given] = np.maximum(first, 0)
        n_free[~given] = nf
    return _grasp_table(object_id, origin, np.arange(g, dtype=np.int64), center_out, axis,
                        approach, width, ct.c1, ct.c2, ct.n1, ct.n2, params.friction,
                        approach_index, n_free)


# -- the stage ---------------------------------------------------------------------------------
def run(entry, mesh, user_grasps, *, params: GraspParams, rng):
    """The ``grasps`` stage: sampled antipodal pairs (if the entry samples) and user grasps."""
    from graspforge.stage import UnitOutput

    parts, counts = [], {}
    if entry.sample_grasps:
        parts.append(sample_grasps(mesh, object_id=entry.entry_id, params=params, rng=rng, stats=counts))
    for origin, t in user_grasps:
        parts.append(grasps_from_user(mesh, t, object_id=entry.entry_id, origin=origin, params=params))
    table = pa.concat_tables(parts) if parts else GRASPS.empty()
    # the sampler's counts go to the unit's notes: grasp_coverage turns them into a reason
    return UnitOutput(table=table, info={"coverage": counts} if counts else {})


def _declare():
    from graspforge.stage import Entry, Loaded, Note, Rng, Stage, UserGrasps

    return Stage("grasps", run, per="object",
                 inputs={"entry": Entry(), "mesh": Loaded("objects"), "user_grasps": UserGrasps(),
                         "rng": Rng()},
                 outputs=("grasps",), params=GraspParams, version=2,
                 empty_note=Note("objects_without_grasps",
                                 "{n} object(s) without a grasp: {entries} (each one's reason: "
                                 "SELECT object_id, reason FROM grasp_coverage WHERE status = 'none')"),
                 description="antipodal contact pairs sampled on the mesh, plus user grasps (METHODS A2)")


STAGE = _declare()
