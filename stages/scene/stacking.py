"""Stacked rigid–deformable layouts (METHODS I1): objects resting on what lies beneath them.

The scatter layout of :mod:`.render` puts every object on the bin floor, apart. The four
interaction types of papers/002 need objects on top of each other and deformable items:

=======================  ===========================================================================
``rigid_on_deformable``  a sheet on the floor, the first rigid object resting on it, the rest beside
``deformable_on_rigid``  the first rigid object on the floor, a sheet draped over it, the rest beside
``adjacent``             a sheet on the floor, every rigid object beside it (touching nothing)
``multi_layer``          a sheet on the floor, the first rigid object on it, a second sheet draped
                         over that object (three layers), the rest beside
=======================  ===========================================================================

Deformable items (``cloth``, ``glove``, ``mask``) are procedural sheets: a ``G × G`` grid of
vertices over a rectangle (cloth 0.22 × 0.16 m, glove 0.20 × 0.11 m, mask 0.17 × 0.09 m, times a
scale uniform in [0.85, 1.15]), cut to the item's outline (a glove: palm, four fingers and a
thumb; a mask: a rounded rectangle; a cloth: the whole rectangle), triangulated per grid cell.

Placement is a **height-field drop without physics** (choice: deterministic, cheap, and what
decides the support graph; nothing topples, slides or settles):

- a rigid object in its stable pose and a yaw is lowered at its (x, y) until it touches: on a
  grid of vertical lines over its footprint (:data:`DROP_STEP_M` apart, at most 64 × 64) the
  scene's top surface ``H`` (a ray cast down on everything placed so far, the table when it
  misses) and the object's bottom surface ``B`` (a ray cast up on the object) give the height
  ``z = max(H − B)``; the object rests on every owner of ``H`` where ``H − B ≥ z − CONTACT_M``;
- a sheet is draped: its vertices take the height ``H`` under them, spread by a 3 × 3 grey
  dilation and smoothed (Gaussian, σ one cell) so it spans gaps like fabric over an edge, never
  below ``H``, plus the sheet's thickness and folds (two ridge families ``A·max(0, sin(2π p·u/λ
  + φ))`` with amplitude ``A`` in ``fold_amplitude_m`` and period λ in [0.03, 0.06] m); it rests
  on every object under a vertex within ``CONTACT_M`` of the (dilated, smoothed) height.

"On X": a rigid object's centre is drawn within the middle half of X's footprint box, a
sheet's centre within 1 cm of X's footprint centre, moved (clipped) as little as needed for
the sheet to fit in the bin; "beside":
its footprint keeps ``place_clearance_m`` to every footprint placed so far (sheets included),
like the scatter layout. Everything stays inside the bin. An object that cannot be placed on
its support in ``place_tries`` draws is placed beside (if that fails too, it is dropped); a
sheet that does not fit is drawn again at 0.8× its size, up to three times, then dropped.

The support graph is returned as 1-based labels (the order of the returned list = mask labels),
the same convention as :attr:`~graspforge.stages.scene.rgbd.SceneObject.rests_on`.

Random draws (after the light), in order: for every item of the type's build list, the sheet
kind (one integer), its scale, fold parameters (6 uniforms) and then its placement draws, or a
rigid object's stable pose and its placement draws. Same meshes, params and generator state →
the same layout.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import trimesh

__all__ = ["LAYOUT_TYPES", "DEFORMABLE_KINDS", "SHEET_SIZES_M", "StackedItem", "build_stacked",
           "sheet_mesh", "sheet_outline", "DROP_STEP_M", "CONTACT_M"]

LAYOUT_TYPES = ("rigid_on_deformable", "deformable_on_rigid", "adjacent", "multi_layer")
DEFORMABLE_KINDS = ("cloth", "glove", "mask")
#: Full extents (along the sheet's x, y) before the per-item scale, m.
SHEET_SIZES_M = {"cloth": (0.22, 0.16), "glove": (0.20, 0.11), "mask": (0.17, 0.09)}
#: Spacing of the vertical drop lines over a footprint, m.
DROP_STEP_M = 0.003
#: Height tolerance that makes a touching surface a support, m.
CONTACT_M = 0.002
#: Gap left between a dropped object and what it rests on, m (keeps the meshes apart for fcl).
REST_GAP_M = 0.0005


@dataclass
class StackedItem:
    """One placed item: ``object_id``, base-frame ``mesh`` (rigid: object frame) and ``pose``
    (object → base; identity for sheets), the support labels ``rests_on`` (1-based), whether it
    is a deformable sheet, its kind (``cloth`` …; ``""`` rigid)."""

    object_id: str
    mesh: trimesh.Trimesh
    pose: np.ndarray
    rests_on: tuple[int, ...]
    deformable: bool
    kind: str = ""


# --------------------------------------------------------------------------- sheets


def sheet_outline(kind: str, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Whether sheet-local points lie inside the item's outline.

    Parameters
    ----------
    kind : {"cloth", "glove", "mask"}
    u, v : float arrays (same shape)
        Coordinates normalised to the sheet's rectangle, in [−1, 1] (u along its length).

    Returns
    -------
    bool array of that shape
    """
    if kind == "cloth":
        return np.ones(np.shape(u), dtype=bool)
    if kind == "mask":  # rounded rectangle: corners cut by a circle of radius 0.35
        r = 0.35
        du = np.maximum(np.abs(u) - (1 - r), 0.0)
        dv = np.maximum(np.abs(v) - (1 - r), 0.0)
        return du * du + dv * dv <= r * r
    if kind == "glove":  # palm on u < 0.1, four fingers toward +u, a thumb at +v
        palm = (u <= 0.1) & (u >= -1.0) & (np.abs(v) <= 0.62)
        fingers = np.zeros(np.shape(u), dtype=bool)
        for c in (-0.47, -0.16, 0.16, 0.47):
            fingers |= (u > 0.0) & (np.abs(v - c) <= 0.12) & (u <= 1.0 - 0.15 * abs(c))
        thumb = (u > -0.55) & (u <= -0.05) & (v > 0.5) & (v <= 1.0) & (v - 0.5 <= 0.9 * (u + 0.55))
        return palm | fingers | thumb
    raise ValueError(f"unknown deformable kind {kind!r} (known: {', '.join(DEFORMABLE_KINDS)})")


def sheet_mesh(kind: str, xy: np.ndarray, z: np.ndarray, inside: np.ndarray) -> trimesh.Trimesh:
    """Triangulate a draped grid: cells whose four corners are inside the outline.

    Parameters
    ----------
    xy : float64 (G, G, 2)
        Base-frame vertex positions, m.
    z : float64 (G, G)
        Vertex heights, m.
    inside : bool (G, G)
        Vertices inside the outline.
    """
    g0, g1 = inside.shape
    idx = np.arange(g0 * g1).reshape(g0, g1)
    cell = inside[:-1, :-1] & inside[1:, :-1] & inside[:-1, 1:] & inside[1:, 1:]
    a, b = idx[:-1, :-1][cell], idx[1:, :-1][cell]
    c, d = idx[:-1, 1:][cell], idx[1:, 1:][cell]
    faces = np.concatenate([np.stack([a, b, d], 1), np.stack([a, d, c], 1)])
    if len(faces) == 0:
        raise ValueError(f"a {kind} sheet with no cell inside its outline")
    verts = np.concatenate([xy.reshape(-1, 2), z.reshape(-1, 1)], axis=1)
    used = np.unique(faces)
    remap = np.full(len(verts), -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    return trimesh.Trimesh(vertices=verts[used], faces=remap[faces], process=False)


# --------------------------------------------------------------------------- ray helpers


class _World:
    """Everything placed so far plus the table, for vertical ray casts (rebuilt per item)."""

    def __init__(self, table_z: float):
        self.table_z = float(table_z)
        self.parts: list[tuple[np.ndarray, np.ndarray, int]] = []  # base vertices, faces, label
        self._scene = None

    def add(self, vertices: np.ndarray, faces: np.ndarray, label: int) -> None:
        self.parts.append((np.asarray(vertices, dtype=np.float64), np.asarray(faces), label))
        self._scene = None

    def top(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Height of the first surface met going down at each (x, y), float64 (n,), and its
        owner label (0: the table)."""
        n = len(xy)
        h = np.full(n, self.table_z)
        owner = np.zeros(n, dtype=np.int64)
        if not self.parts or n == 0:
            return h, owner
        if self._scene is None:
            self._scene = _cast_scene([p[0] for p in self.parts], [p[1] for p in self.parts],
                                      [p[2] for p in self.parts])
        z0 = max(float(v[:, 2].max()) for v, _, _ in self.parts) + 1.0
        org = np.column_stack([xy, np.full(n, z0)])
        t, lab = _cast(self._scene, org, np.array([0.0, 0.0, -1.0]))
        hit = np.isfinite(t)
        h[hit] = np.maximum(z0 - t[hit], self.table_z)
        owner[hit] = lab[hit]
        return h, owner


def _cast_scene(verts: list, faces: list, labels: list):
    from graspforge.stages.scene.render import _EmbreeScene, _Tables

    off, F, lab = 0, [], []
    for v, f, k in zip(verts, faces, labels):
        F.append(np.asarray(f, dtype=np.int64) + off)
        lab.append(np.full(len(f), k, dtype=np.int64))
        off += len(v)
    V = np.concatenate(verts)
    F = np.concatenate(F)
    e1, e2 = V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]]
    nrm = np.cross(e1, e2)
    ln = np.linalg.norm(nrm, axis=1, keepdims=True)
    nrm = np.divide(nrm, ln, out=np.zeros_like(nrm), where=ln > 0)
    return _EmbreeScene(V, F), _Tables(nrm, V[F[:, 0]]), np.concatenate(lab)


def _cast(scene, origins: np.ndarray, direction: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distance to the first hit along ``direction`` (NaN: miss) and the hit face's label."""
    from types import SimpleNamespace

    from graspforge.stages.scene.render import _first_hits

    emb, tab, lab = scene
    n = len(origins)
    o = tuple(np.ascontiguousarray(origins[:, i]) for i in range(3))
    d = tuple(np.full(n, float(direction[i])) for i in range(3))
    tri, t, _ = _first_hits(SimpleNamespace(_scene=emb), tab, o, d)
    return t, np.where(tri < 0, -1, lab[np.maximum(tri, 0)])


# --------------------------------------------------------------------------- placement


def _rot_z(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _footprint_box(v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return v[:, :2].min(axis=0), v[:, :2].max(axis=0)


def _drop(world: _World, mesh: trimesh.Trimesh, R: np.ndarray, xy: np.ndarray
          ) -> tuple[float, tuple[int, ...]] | None:
    """Lower the object (rotation ``R``, centre of its footprint box at ``xy``) onto the world:
    its pose's z translation and the labels it rests on (see the module docstring)."""
    v = np.asarray(mesh.vertices, dtype=np.float64) @ R.T
    lo, hi = _footprint_box(v)
    mid = 0.5 * (lo + hi)
    n_u = int(min(64, max(4, math.ceil((hi[0] - lo[0]) / DROP_STEP_M))))
    n_v = int(min(64, max(4, math.ceil((hi[1] - lo[1]) / DROP_STEP_M))))
    gu, gv = np.meshgrid(np.linspace(lo[0], hi[0], n_u), np.linspace(lo[1], hi[1], n_v))
    loc = np.column_stack([gu.ravel(), gv.ravel()])
    zmin = float(v[:, 2].min())
    scene = _cast_scene([v], [np.asarray(mesh.faces)], [1])
    org = np.column_stack([loc, np.full(len(loc), zmin - 1.0)])
    t, _ = _cast(scene, org, np.array([0.0, 0.0, 1.0]))
    ok = np.isfinite(t)
    if not ok.any():
        return None
    bottom = (zmin - 1.0) + t[ok]  # object's bottom surface, object rotated, before the shift
    H, owner = world.top(loc[ok] - mid + xy)
    gap = H - bottom
    z = float(gap.max())
    touch = gap >= z - CONTACT_M
    rests = tuple(sorted({int(k) for k in owner[touch] if k > 0}))
    return z + REST_GAP_M, rests


def _inside_bin(v_xy: np.ndarray, bin_lo: np.ndarray, bin_hi: np.ndarray) -> bool:
    return bool((v_xy.min(axis=0) >= bin_lo).all() and (v_xy.max(axis=0) <= bin_hi).all())


def _polygon(points: np.ndarray) -> np.ndarray:
    from graspforge.stages.scene.render import _polygon as poly

    return poly(points)


def _separated(a, b, gap) -> bool:
    from graspforge.stages.scene.render import _separated as sep

    return sep(a, b, gap)


def build_stacked(meshes: dict[str, trimesh.Trimesh], layout: str, params, rng: np.random.Generator,
                  poses_of: dict | None = None) -> list[StackedItem]:
    """Place the rigid ``meshes`` (in order) and the layout type's sheets (module docstring).

    Parameters
    ----------
    meshes : dict object_id → trimesh.Trimesh
        Rigid objects, object frame, m, in the scene's order (the first is the stacked one).
    layout : str
        One of :data:`LAYOUT_TYPES`.
    params : RenderParams
        ``bin_center``, ``bin_inner``, ``table_z``, ``place_tries``, ``place_clearance_m``,
        ``deformable_kinds``, ``sheet_grid``, ``sheet_thickness_m``, ``fold_amplitude_m``.
    rng : numpy.random.Generator
    poses_of : dict or None
        Precomputed stable poses (:func:`~graspforge.stages.scene.render.stable_poses`).

    Returns
    -------
    list of StackedItem
        In placement order (bottom first): the i-th item has mask label ``i + 1``.
    """
    from graspforge.stages.scene.render import stable_poses

    if layout not in LAYOUT_TYPES:
        raise ValueError(f"layout must be one of {LAYOUT_TYPES}, got {layout!r}")
    rigid = list(meshes.items())
    first = rigid[:1]
    rest = rigid[1:]
    plan: list[tuple[str, object, str, int | None]] = []  # (kind, payload, mode, support step)
    if layout == "rigid_on_deformable":
        plan = [("sheet", None, "floor", None)] + [("rigid", r, "on", 0) for r in first]
    elif layout == "deformable_on_rigid":
        plan = [("rigid", r, "floor", None) for r in first] + ([("sheet", None, "on", 0)] if first else [])
    elif layout == "adjacent":
        plan = [("sheet", None, "floor", None)] + [("rigid", r, "beside", None) for r in first]
    else:  # multi_layer
        plan = ([("sheet", None, "floor", None)] + [("rigid", r, "on", 0) for r in first]
                + ([("sheet", None, "on", 1)] if first else []))
    plan += [("rigid", r, "beside", None) for r in rest]

    cx, cy = params.bin_center
    hx, hy = params.bin_inner[0] / 2.0, params.bin_inner[1] / 2.0
    gap = float(params.place_clearance_m)
    bin_lo = np.array([cx - hx + gap, cy - hy + gap])
    bin_hi = np.array([cx + hx - gap, cy + hy - gap])
    world = _World(params.table_z)
    items: list[StackedItem] = []
    footprints: list[np.ndarray] = []
    boxes: list[tuple[np.ndarray, np.ndarray]] = []
    step_label: dict[int, int] = {}  # build step → label of the placed item
    n_sheet = 0
    for step, (kind, payload, mode, sup) in enumerate(plan):
        target = step_label.get(sup) if sup is not None else None
        if mode == "on" and target is None:
            mode = "beside"  # its support was dropped
        if kind == "sheet":
            item = _place_sheet(world, params, rng, mode, target, boxes, bin_lo, bin_hi, n_sheet)
            n_sheet += 1
        else:
            oid, mesh = payload
            known = (poses_of or {}).get(oid)
            rots, probs, _ = known if known is not None else stable_poses(mesh)
            s = int(rng.choice(len(probs), p=probs))
            item = _place_rigid(world, oid, mesh, rots[s], params, rng, mode, target, boxes,
                                footprints, bin_lo, bin_hi, gap)
        if item is None:
            continue
        items.append(item)
        label = len(items)
        step_label[step] = label
        vb = np.asarray(item.mesh.vertices, dtype=np.float64) @ item.pose[:3, :3].T + item.pose[:3, 3]
        world.add(vb, np.asarray(item.mesh.faces), label)
        footprints.append(_polygon(vb[:, :2]))
        boxes.append(_footprint_box(vb))
    return items


def _place_rigid(world, oid, mesh, base_rot, params, rng, mode, target, boxes, footprints,
                 bin_lo, bin_hi, gap) -> StackedItem | None:
    hv = np.asarray(mesh.convex_hull.vertices, dtype=np.float64)
    modes = [mode] if mode != "on" else ["on", "beside"]
    for m in modes:
        for _ in range(int(params.place_tries)):
            yaw, fx, fy = rng.random(3)
            R = _rot_z(2.0 * math.pi * yaw) @ base_rot
            pv = hv @ R.T
            lo, hi = _footprint_box(pv)
            half = 0.5 * (hi - lo)
            if m == "on":
                tlo, thi = boxes[target - 1]
                c = 0.5 * (tlo + thi) + (np.array([fx, fy]) - 0.5) * 0.5 * (thi - tlo)
            else:
                span_lo, span_hi = bin_lo + half, bin_hi - half
                if (span_lo > span_hi).any():
                    continue  # does not fit at this yaw
                c = span_lo + np.array([fx, fy]) * (span_hi - span_lo)
            poly = _polygon(pv[:, :2] - 0.5 * (lo + hi) + c)
            if not _inside_bin(poly, bin_lo, bin_hi):
                continue
            if m in ("beside", "floor") and not all(_separated(poly, q, gap) for q in footprints):
                continue
            got = _drop(world, mesh, R, c)
            if got is None:
                continue
            z, rests = got
            if m == "on" and target not in rests:
                continue  # it came to rest on something else
            pose = np.eye(4)
            pose[:3, :3] = R
            pose[:3, 3] = (c[0] - 0.5 * (lo[0] + hi[0]), c[1] - 0.5 * (lo[1] + hi[1]), z)
            return StackedItem(oid, mesh, pose, rests, False)
    return None


def _place_sheet(world, params, rng, mode, target, boxes, bin_lo, bin_hi, n_sheet
                 ) -> StackedItem | None:
    kinds = tuple(params.deformable_kinds)
    kind = kinds[int(rng.integers(len(kinds)))]
    scale = 0.85 + 0.30 * rng.random()
    fold = rng.random(6)
    g = int(params.sheet_grid)
    for attempt in range(4):
        sx, sy = (s * scale * 0.8 ** attempt for s in SHEET_SIZES_M[kind])
        for _ in range(int(params.place_tries)):
            yaw, fx, fy = rng.random(3)
            R2 = _rot_z(2.0 * math.pi * yaw)[:2, :2]
            corners = np.array([[-sx, -sy], [sx, -sy], [sx, sy], [-sx, sy]]) * 0.5 @ R2.T
            half = np.abs(corners).max(axis=0)
            span_lo, span_hi = bin_lo + half, bin_hi - half
            if (span_lo > span_hi).any():
                break
            if mode == "on":  # over the support's centre, shifted as little as fits the bin
                tlo, thi = boxes[target - 1]
                c = np.clip(0.5 * (tlo + thi) + (np.array([fx, fy]) - 0.5) * 0.02, span_lo, span_hi)
            else:
                c = span_lo + np.array([fx, fy]) * (span_hi - span_lo)
            if not _inside_bin(corners + c, bin_lo, bin_hi):
                continue
            u, v = np.meshgrid(np.linspace(-1, 1, g), np.linspace(-1, 1, g), indexing="ij")
            local = np.stack([u * sx / 2, v * sy / 2], axis=-1)
            xy = local @ R2.T + c
            H, owner = world.top(xy.reshape(-1, 2))
            H = H.reshape(g, g)
            drape = _drape(H)
            # folds: two ridge families in the sheet's own frame
            amp_lo, amp_hi = params.fold_amplitude_m
            lam = 0.03 + 0.03 * fold[2]
            f = np.zeros_like(drape)
            for j, ang in enumerate((fold[0] * math.pi, fold[0] * math.pi + 0.5 * math.pi + 0.6 * (fold[1] - 0.5))):
                dirn = np.array([math.cos(ang), math.sin(ang)])
                amp = amp_lo + (amp_hi - amp_lo) * fold[3 + j]
                f += amp * np.maximum(0.0, np.sin(2 * math.pi * (local @ dirn) / lam + 2 * math.pi * fold[5] * (j + 1)))
            z = drape + float(params.sheet_thickness_m) + f
            inside = sheet_outline(kind, u, v)
            touch = (drape - H <= CONTACT_M) & inside
            rests = tuple(sorted({int(k) for k in owner.reshape(g, g)[touch] if k > 0}))
            if mode == "on" and target not in rests:
                continue
            mesh = sheet_mesh(kind, xy, z, inside)
            return StackedItem(f"{kind}-{n_sheet + 1}", mesh, np.eye(4), rests, True, kind)
    return None


def _drape(H: np.ndarray) -> np.ndarray:
    """Sheet heights over the height field ``H`` (G, G): dilated, smoothed, never below ``H``."""
    from scipy.ndimage import gaussian_filter, grey_dilation

    t = gaussian_filter(grey_dilation(H, size=(3, 3), mode="nearest"), sigma=1.0, mode="nearest")
    return np.maximum(t, H)
