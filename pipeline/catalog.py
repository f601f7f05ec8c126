"""Catalog YAML: named sources of meshes and grasps, resolved into entries; the analysts' API.

A catalog file looks like::

    root: .                      # optional, relative to this file; paths cannot leave it
    gripper: grippers/franka_panda.yaml   # optional gripper spec (relative to this file)
    params:                      # optional per-stage parameter overrides
      grasps: {n_grasps: 200}
    sources:
      ycb:
        kind: meshes
        glob: "meshes/ycb/*/textured.obj"   # relative to root
        units: m                            # m, mm, cm or in
        scale: 1.0                          # optional extra factor (e.g. a URDF scale)
        id: "{parent}"                      # object_id template: {parent} {stem} {name}
        masses: meshes/ycb/masses.csv       # optional, columns object,mass_kg
        categories: meshes/ycb/categories.csv  # optional, columns object,category[,material][,class]
      planner:
        kind: grasps                        # user grasps to label (Parquet)
        path: grasps/planner.parquet        # columns object_id, center, axis, width[, approach]
      bin_scenes:
        kind: rendered_scenes               # scenes rendered from a mesh source
        meshes: ycb
        scenes: 12
        draw: random                        # or cycle: scene i takes the next objects in id order
        render: {objects_per_scene: [3, 5], width: 640, height: 480}   # RenderParams fields
        # trials: 3                         # optional: each scene rendered 3 times, same layout, new noise
      realsense:
        kind: captures                      # real RGB-D frames
        format: npz                         # depth in metres, NaN invalid, K in the file
        glob: "captures/realsense/*.npz"
        depth_units: m
      tum:
        kind: captures
        format: png                         # uint16 depth PNG + colour image
        depth: "tum/*_depth.png"            # glob of depth images
        color: "{dir}/{stem}.png"           # colour file for each depth file ({dir} {stem} {name})
        camera: tum/CAMERA.json             # intrinsics (and depth_png_units_per_meter)
        depth_units_per_meter: 5000         # required for PNG depth unless the camera file has it
      graspnet:
        kind: captures
        format: png
        depth: "graspnet/*/depth.png"
        color: "{dir}/color.png"
        camera: graspnet/CAMERA.json
        workspace: {mask: "{dir}/workspace_mask.png"}   # GraspNet's table region, non-zero = in
      bins:
        kind: captures
        format: npy                         # bin-picking convention: depth_N.npy + color_N.png
        depth: "bins/depth_*.npy"           # float metres, invalid = NaN or <= 0
        color: "{dir}/color_{match}.png"    # {match}: what the glob's single * matched ("N")
        masks: "{dir}/segmask_{match}.png"  # per-frame object mask, non-zero = object
        intrinsics: {fx: 552.5, fy: 552.5, cx: 255.5, cy: 191.5}   # required for npy
        cam_to_base: [1, 0, 0, 0,  0, -1, 0, 0,  0, 0, -1, 0.8,  0, 0, 0, 1]
        workspace: {box: {x: [-0.2, 0.2], y: [-0.15, 0.15], z: [0.005, 0.3]}}

Capture sources (``kind: captures``)
------------------------------------
- ``format``: ``npz`` (``glob:`` of ``.npz`` files with depth, colour and ``K``), ``png``
  (``depth:`` glob of 16-bit PNGs, ``color:`` template) or ``npy`` (``depth:`` glob of ``.npy``
  float-metre arrays, ``color:`` template; needs ``camera:`` or ``intrinsics:``, and takes
  only K from the camera file: an integer array needs ``depth_units_per_meter``).
- Templates of per-frame files (``color``, ``workspace.mask``, ``masks``) are relative to the
  root and may use ``{dir}`` (the depth/npz file's folder, relative to the root), ``{stem}``,
  ``{name}`` and ``{match}`` (what the single ``*`` of the glob's file-name part matched, e.g.
  ``0`` for ``depth_0.npy`` under ``depth_*.npy``). Every such file must exist.
- Colour of another size than the depth is resampled onto the depth grid when the aspect ratios
  agree within 1 % (else the frame is quarantined); ``camera`` / ``intrinsics`` are the
  *depth* image's.
- ``workspace``: exactly one of ``{mask: "<template>"}`` (a per-frame image, non-zero =
  inside, the depth's size), ``{polygon: [[u, v], ...]}`` (≥ 3 pixel vertices, pixel centres at
  integer coordinates, even-odd rule), ``{box_px: [u0, v0, u1, v1]}`` (inclusive integer pixel
  box, ``u0 < u1``, ``v0 < v1``) or ``{box: {x: [lo, hi], y: [lo, hi], z: [lo, hi]}}`` (metres in
  the robot base frame; needs ``cam_to_base``). Without it the workspace is found automatically.
- ``masks: "<template>"``: a per-frame object mask (e.g. ``segmask_N.png``); several non-zero
  values are one instance each, a binary mask's 8-connected components are the instances.
- ``cam_to_base``: 16 numbers row-major (the frame's ``pose_source`` is then ``declared``, else
  ``support``: the pose is estimated from the dominant plane).

Validation collects every problem (unknown keys, bad units, globs that match nothing, paths
escaping the root, duplicate ids, unreadable masses or grasp files, per-frame files that do not
exist, malformed workspaces) before anything runs.
"""
from __future__ import annotations

import csv
import glob as _glob
import dataclasses
import json
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

__all__ = [
    "UNITS",
    "CatalogError",
    "Problem",
    "MeshEntry",
    "GraspSource",
    "FrameEntry",
    "SceneSource",
    "CatalogSpec",
    "read_catalog",
    "validate_catalog",
    "Catalog",
]

#: metres per declared unit
UNITS = {"m": 1.0, "cm": 0.01, "mm": 0.001, "in": 0.0254}
_MESH_SUFFIXES = {".obj", ".stl", ".ply", ".off", ".glb", ".gltf"}
_TOP_KEYS = {"root", "allow_outside_root", "gripper", "params", "sources", "datasets", "description"}
_MESH_KEYS = {"kind", "glob", "units", "scale", "id", "masses", "categories", "sample_grasps",
              "description"}
_GRASP_KEYS = {"kind", "path", "description"}
_ID_FIELDS = {"parent", "stem", "name", "source"}


class CatalogError(ValueError):
    """The catalog cannot be used; ``problems`` lists every reason found."""

    def __init__(self, problems: list["Problem"]):
        self.problems = problems
        super().__init__("invalid catalog:\n" + "\n".join(f"  - {p}" for p in problems))


@dataclass(frozen=True)
class Problem:
    where: str
    message: str

    def __str__(self) -> str:
        return f"{self.where}: {self.message}"


@dataclass(frozen=True)
class MeshEntry:
    """One mesh file of a ``kind: meshes`` source: the unit of work of the mesh half.

    Attributes
    ----------
    entry_id : str
        The object_id, unique across the catalog.
    path : str
        Absolute path of the mesh file.
    rel_path : str
        Path relative to the catalog root (what outputs record).
    scale : float
        Metres per file unit (declared units times ``extra_scale``).
    extra_scale : float
        The catalog's optional ``scale`` (e.g. a URDF mesh scale), on top of the units.
    """

    entry_id: str
    source: str
    path: str
    rel_path: str
    file_type: str
    units: str
    scale: float
    mass_kg: float | None
    extra_scale: float = 1.0
    sample_grasps: bool = True
    category: str | None = None
    material: str | None = None
    object_class: str | None = None  # METHODS I's class (the table's optional ``class`` column)

    kind = "object"

    @property
    def key(self) -> str:
        return f"{self.source}/{self.entry_id}"


@dataclass(frozen=True)
class GraspSource:
    """A ``kind: grasps`` source: a Parquet file of user grasps to label."""

    name: str
    path: str
    rel_path: str


@dataclass(frozen=True)
class FrameEntry:
    """One real RGB-D frame of a ``kind: captures`` source.

    Attributes
    ----------
    entry_id : str
        The frame_id (``<source>-<stem>`` unless the ``id`` template says otherwise).
    format : str
        ``"npz"`` (one file), ``"png"`` or ``"npy"`` (colour + depth files).
    paths, rel_paths : tuple of str
        Every file the frame reads (all of them enter its fingerprint), absolute and relative to
        the root, in the order of ``roles``.
    capture : tuple of (str, value)
        The :class:`graspforge.stages.scene.captures.CaptureSpec` fields declared by the catalog
        (``workspace`` and ``masks`` included, so they enter the cache key).
    roles : tuple of str
        The role of each path: ``("npz",)`` or ``("color", "depth")``, then
        ``"workspace_mask"`` and ``"masks"`` when declared, e.g.
        ``("color", "depth", "workspace_mask", "masks")``. Empty → the format's default.
    workspace : tuple or None
        The declared workspace as the spec holds it (hashable): ``("mask",)`` (the file is the
        ``"workspace_mask"`` path), ``("polygon", ((u, v), ...))``, ``("box_px", (u0, v0, u1,
        v1))`` or ``("box", ((x0, x1), (y0, y1), (z0, z1)))``; None when not declared.
    """

    entry_id: str
    source: str
    format: str
    paths: tuple[str, ...]
    rel_paths: tuple[str, ...]
    capture: tuple[tuple[str, Any], ...]
    roles: tuple[str, ...] = ()
    workspace: tuple | None = None

    kind = "real"

    def __post_init__(self) -> None:
        if not self.roles:
            object.__setattr__(self, "roles", ("npz",) if self.format == "npz" else ("color", "depth"))
        if len(self.roles) != len(self.paths) or len(self.paths) != len(self.rel_paths):
            raise ValueError(f"FrameEntry {self.entry_id}: roles, paths and rel_paths differ in length")

    @property
    def rel_path(self) -> str:
        """The depth (or npz) file, relative to the root."""
        return self.rel_paths[self.roles.index("npz" if self.format == "npz" else "depth")]

    def files(self) -> dict[str, tuple[str, str]]:
        """Role → (absolute path, path relative to the root)."""
        return {r: (p, q) for r, p, q in zip(self.roles, self.paths, self.rel_paths)}


@dataclass(frozen=True)
class SceneSource:
    """A ``kind: rendered_scenes`` source: ``scenes`` scenes from the objects of ``meshes``."""

    name: str
    meshes: str
    scenes: int
    render: tuple[tuple[str, Any], ...]
    objects: tuple[str, ...] | None = None  # the object ids scenes draw from (default: all)
    draw: str = "random"  # "random": k objects drawn per scene; "cycle": scene i takes the next k in order
    trials: int = 1  # renders per scene: the same layout (render layout_seed), independent sensor noise


@dataclass
class CatalogSpec:
    """A parsed, validated catalog."""

    path: Path
    root: Path
    raw: dict[str, Any]
    meshes: list[MeshEntry] = field(default_factory=list)
    grasp_sources: list[GraspSource] = field(default_factory=list)
    frames: list[FrameEntry] = field(default_factory=list)
    scene_sources: list[SceneSource] = field(default_factory=list)
    params: dict[str, dict[str, Any]] = field(default_factory=dict)
    gripper: dict[str, Any] | None = None
    problems: list[Problem] = field(default_factory=list)
    ignored: list[str] = field(default_factory=list)  # files a glob matched that are not meshes

    def entries_by_id(self) -> dict[str, MeshEntry]:
        return {e.entry_id: e for e in self.meshes}


def _inside(path: Path, root: Path) -> bool:
    try:
        path.resolve().relative_to(root.resolve())
        return True
    except ValueError:
        return False


def _read_masses(path: Path, where: str, problems: list[Problem]) -> dict[str, float]:
    masses: dict[str, float] = {}
    try:
        with open(path, newline="") as f:
            reader = csv.DictReader(f)
            if not reader.fieldnames or not {"object", "mass_kg"} <= set(reader.fieldnames):
                problems.append(Problem(where, f"{path.name} needs columns object,mass_kg"))
                return masses
            for i, row in enumerate(reader, start=2):
                try:
                    m = float(row["mass_kg"])
                except (TypeError, ValueError):
                    problems.append(Problem(where, f"{path.name} line {i}: mass_kg {row['mass_kg']!r} is not a number"))
                    continue
                if not m > 0:
                    problems.append(Problem(where, f"{path.name} line {i}: mass_kg must be > 0"))
                    continue
                masses[row["object"].strip()] = m
    except OSError as exc:
        problems.append(Problem(where, f"cannot read masses file: {exc.strerror}"))
    return masses


def _read_categories(path: Path, where: str, problems: list[Problem]
                     ) -> dict[str, tuple[str, str | None, str | None]]:
    """``object,category[,material][,class]`` rows → object id → (category, material or None,
    class or None). ``class`` is the finer object class of METHODS I (hammer, screwdriver, box
    …); ``category`` the recognition category of METHODS G (tool, box …)."""
    out: dict[str, tuple[str, str | None, str | None]] = {}
    try:
        with open(path, newline="") as f:
            reader = csv.DictReader(f)
            if not reader.fieldnames or not {"object", "category"} <= set(reader.fieldnames):
                problems.append(Problem(where, f"{path.name} needs columns object,category (material optional)"))
                return out
            for i, row in enumerate(reader, start=2):
                oid, cat = (row.get("object") or "").strip(), (row.get("category") or "").strip()
                mat = (row.get("material") or "").strip() or None
                cls = (row.get("class") or "").strip() or None
                if not oid or not cat:
                    problems.append(Problem(where, f"{path.name} line {i}: object and category must not be empty"))
                    continue
                if oid in out:
                    problems.append(Problem(where, f"{path.name} line {i}: object {oid!r} listed twice"))
                    continue
                out[oid] = (cat, mat, cls)
    except OSError as exc:
        problems.append(Problem(where, f"cannot read categories file: {exc.strerror}"))
    return out


def _static_prefix(pattern: str) -> str:
    """The folder part of a glob before its first wildcard (``a/b/*/c`` → ``a/b``)."""
    parts = []
    for part in Path(pattern).parts[:-1]:
        if _glob.has_magic(part):
            break
        parts.append(part)
    return str(Path(*parts)) if parts else "."


def _resolve(base: Path, rel: str, root: Path, allow_outside: bool, where: str,
             problems: list[Problem]) -> Path | None:
    p = (base / rel)
    if not allow_outside and not _inside(p, root):
        problems.append(Problem(where, f"path {rel!r} leaves the catalog root {root} "
                                       "(set allow_outside_root: true if that is intended)"))
        return None
    return p


def _mesh_source(name: str, cfg: dict, spec: CatalogSpec, allow_outside: bool) -> None:
    where = f"sources.{name}"
    problems = spec.problems
    for k in sorted(set(cfg) - _MESH_KEYS):
        problems.append(Problem(where, f"unknown key {k!r} (known: {', '.join(sorted(_MESH_KEYS))})"))
    n_before = len(problems)  # every problem of the source is reported, not only the first
    units = cfg.get("units")
    if not isinstance(units, str) or units not in UNITS:
        problems.append(Problem(where, f"units must be one of {', '.join(UNITS)}; got {units!r}"))
    scale = cfg.get("scale", 1.0)
    if (not isinstance(scale, (int, float)) or isinstance(scale, bool)
            or not (np.isfinite(scale) and scale > 0)):
        problems.append(Problem(where, f"scale must be a positive finite number; got {scale!r}"
                                       + (" (a string: drop the quotes)" if isinstance(scale, str) else "")))
    if not isinstance(cfg.get("sample_grasps", True), bool):
        problems.append(Problem(where, f"sample_grasps must be true or false; got {cfg['sample_grasps']!r}"))
    pattern = cfg.get("glob")
    if not isinstance(pattern, str) or not pattern:
        problems.append(Problem(where, "glob is required (a pattern relative to the catalog root)"))
    elif Path(pattern).is_absolute() and not allow_outside:
        problems.append(Problem(where, f"glob {pattern!r} is absolute: make it relative to the root"))
    elif not allow_outside and not _inside(spec.root / _static_prefix(pattern), spec.root):
        # refused before globbing: "../../**" would otherwise walk the whole file system
        problems.append(Problem(where, f"glob {pattern!r} leaves the catalog root {spec.root} "
                                       "(set allow_outside_root: true if that is intended)"))
    template = cfg.get("id", "{stem}")
    fields = set(re.findall(r"{(\w*)}", template)) if isinstance(template, str) else set()
    if not fields or fields - _ID_FIELDS:
        problems.append(Problem(where, f"id template {template!r} may use only "
                                       + ", ".join("{%s}" % f for f in sorted(_ID_FIELDS))))
    if len(problems) > n_before:
        return
    masses: dict[str, float] = {}
    if "masses" in cfg:
        mp = _resolve(spec.root, str(cfg["masses"]), spec.root, allow_outside, where, problems)
        if mp is not None:
            masses = _read_masses(mp, where, problems)
    categories: dict[str, tuple[str, str | None, str | None]] = {}
    if "categories" in cfg:
        cp = _resolve(spec.root, str(cfg["categories"]), spec.root, allow_outside, where, problems)
        if cp is not None:
            categories = _read_categories(cp, where, problems)
    root = spec.root
    matched = sorted(Path(p) for p in _glob.glob(str(root / pattern), recursive=True) if Path(p).is_file())
    files = [p for p in matched if p.suffix.lower() in _MESH_SUFFIXES]
    # sidecar files a glob picks up (.mtl, textures, licences) are not meshes: listed, not entries
    spec.ignored += [str(p) for p in matched if p.suffix.lower() not in _MESH_SUFFIXES]
    if not files:
        problems.append(Problem(where, f"glob {pattern!r} matches no file under {root}"))
        return
    for p in files:
        if not allow_outside and not _inside(p, root):
            problems.append(Problem(where, f"{p} resolves outside the catalog root (a symlink?)"))
            continue
        oid = template.format(parent=p.parent.name, stem=p.stem, name=p.name, source=name)
        try:
            rel = str(p.resolve().relative_to(root.resolve()))
        except ValueError:
            rel = str(p.resolve())
        spec.meshes.append(MeshEntry(
            entry_id=oid, source=name, path=str(p.resolve()), rel_path=rel,
            file_type=p.suffix.lower().lstrip("."), units=units,
            scale=float(UNITS[units] * scale), mass_kg=masses.get(oid), extra_scale=float(scale),
            sample_grasps=bool(cfg.get("sample_grasps", True)),
            category=categories.get(oid, (None, None, None))[0],
            material=categories.get(oid, (None, None, None))[1],
            object_class=categories.get(oid, (None, None, None))[2],
        ))


def _grasp_source(name: str, cfg: dict, spec: CatalogSpec, allow_outside: bool) -> None:
    where = f"sources.{name}"
    for k in sorted(set(cfg) - _GRASP_KEYS):
        spec.problems.append(Problem(where, f"unknown key {k!r} (known: {', '.join(sorted(_GRASP_KEYS))})"))
    rel = cfg.get("path")
    if not isinstance(rel, str):
        spec.problems.append(Problem(where, "path is required (a Parquet file of grasps)"))
        return
    p = _resolve(spec.root, rel, spec.root, allow_outside, where, spec.problems)
    if p is None:
        return
    if not p.is_file():
        spec.problems.append(Problem(where, f"grasp file {rel!r} does not exist"))
        return
    import pyarrow.parquet as pq

    try:
        names = set(pq.read_schema(p).names)
    except Exception as exc:  # pyarrow raises several types for a non-Parquet file
        spec.problems.append(Problem(where, f"{rel!r} is not a readable Parquet file ({exc})"))
        return
    missing = {"object_id", "center", "axis", "width"} - names
    if missing:
        spec.problems.append(Problem(where, f"{rel!r} lacks columns {', '.join(sorted(missing))}"))
        return
    spec.grasp_sources.append(GraspSource(name=name, path=str(p.resolve()), rel_path=rel))


_CAPTURE_KEYS = {"kind", "format", "glob", "depth", "color", "id", "camera", "depth_units",
                 "depth_units_per_meter", "invalid", "intrinsics", "cam_to_base", "workspace",
                 "masks", "description"}
_CAPTURE_FORMATS = ("npz", "png", "npy")
_FILE_FIELDS = {"dir", "stem", "name", "match"}
_WORKSPACE_KINDS = ("mask", "polygon", "box_px", "box")
_SCENE_KEYS = {"kind", "meshes", "objects", "scenes", "draw", "render", "description", "trials"}
#: how a scene source picks each scene's objects (see :func:`graspforge.pipeline.plan.scene_entries`)
SCENE_DRAWS = ("random", "cycle")


def _template(where: str, template: str, allowed: set[str], problems: list[Problem]) -> bool:
    fields = set(re.findall(r"{(\w*)}", template))
    try:
        template.format(**{f: "x" for f in allowed})
        malformed = False
    except (ValueError, IndexError, KeyError):  # "{dir", "{0}", "{dir.x}" …
        malformed = True
    if fields - allowed or malformed:
        problems.append(Problem(where, f"template {template!r} may use only "
                                       + ", ".join("{%s}" % f for f in sorted(allowed))
                                       + (" (and its braces must pair)" if malformed else "")))
        return False
    return True


def _number(x: Any) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and bool(np.isfinite(x))


def _single_star(pattern: str) -> bool:
    """The glob's file-name part holds exactly one ``*`` and no other wildcard."""
    last = Path(pattern).name
    return last.count("*") == 1 and not any(c in last for c in "?[")


def _glob_match(pattern: str, name: str) -> str | None:
    """What the single ``*`` of the glob's file-name part matched in ``name`` (else None)."""
    if not _single_star(pattern):
        return None
    pre, post = Path(pattern).name.split("*")
    if not (name.startswith(pre) and name.endswith(post) and len(name) >= len(pre) + len(post)):
        return None
    return name[len(pre):len(name) - len(post)]


def _capture_workspace(where: str, ws: Any, has_pose: bool, problems: list[Problem]
                       ) -> tuple[tuple, str | None] | None:
    """The catalog's ``workspace:`` → (the spec's workspace tuple, mask template or None);
    None (with problems added) when it is malformed."""
    example = "e.g. workspace: {box_px: [100, 50, 540, 430]}"
    if not isinstance(ws, dict):
        problems.append(Problem(where, "workspace must be a mapping with exactly one of "
                                       f"{', '.join(_WORKSPACE_KINDS)}; {example}"))
        return None
    unknown = sorted(map(str, set(ws) - set(_WORKSPACE_KINDS)))
    kinds = [k for k in _WORKSPACE_KINDS if k in ws]
    if unknown:
        problems.append(Problem(where, f"workspace has unknown key(s) {', '.join(unknown)} "
                                       f"(known: {', '.join(_WORKSPACE_KINDS)})"))
    if len(kinds) != 1:
        problems.append(Problem(where, f"workspace must have exactly one of "
                                       f"{', '.join(_WORKSPACE_KINDS)}; got "
                                       f"{', '.join(kinds) or 'none'} (pick one)"))
    if unknown or len(kinds) != 1:
        return None
    kind, v = kinds[0], ws[kinds[0]]
    if kind == "mask":
        if not isinstance(v, str) or not v:
            problems.append(Problem(where, "workspace.mask is a template of the per-frame mask "
                                           "image, e.g. \"{dir}/workspace_mask.png\""))
            return None
        if not _template(f"{where}.workspace.mask", v, _FILE_FIELDS, problems):
            return None
        return ("mask",), v
    if kind == "polygon":
        ok = (isinstance(v, list) and all(isinstance(p, list) and len(p) == 2
                                          and all(_number(c) for c in p) for p in v))
        if not ok or len(v) < 3:
            got = f"{len(v)} vertices" if ok else repr(v)
            problems.append(Problem(where, "workspace.polygon needs at least 3 [u, v] pixel "
                                           f"vertices (finite numbers); got {got}"))
            return None
        return ("polygon", tuple((float(u), float(w)) for u, w in v)), None
    if kind == "box_px":
        ok = (isinstance(v, list) and len(v) == 4
              and all(isinstance(c, int) and not isinstance(c, bool) for c in v))
        if not ok or not (v[0] < v[2] and v[1] < v[3]):
            problems.append(Problem(where, "workspace.box_px is [u0, v0, u1, v1]: 4 integer pixel "
                                           "indices, inclusive, with u0 < u1 and v0 < v1; got "
                                           f"{v!r}"))
            return None
        return ("box_px", tuple(int(c) for c in v)), None
    # box: metres in the robot base frame
    ok = (isinstance(v, dict) and set(v) == {"x", "y", "z"}
          and all(isinstance(v[a], list) and len(v[a]) == 2 and all(_number(c) for c in v[a])
                  and v[a][0] < v[a][1] for a in "xyz"))
    if not ok:
        problems.append(Problem(where, "workspace.box is {x: [lo, hi], y: [lo, hi], z: [lo, hi]} "
                                       f"in metres (base frame) with lo < hi; got {v!r}"))
    if not has_pose:
        problems.append(Problem(where, "workspace.box needs cam_to_base: a metric box is in the "
                                       "robot base frame, which only a declared camera pose "
                                       "defines (add cam_to_base, 16 numbers row-major, or use "
                                       "workspace polygon, box_px or mask)"))
    if not ok or not has_pose:
        return None
    return ("box", tuple((float(v[a][0]), float(v[a][1])) for a in "xyz")), None


def _capture_source(name: str, cfg: dict, spec: CatalogSpec, allow_outside: bool) -> None:
    """Real frames. Only what can be checked without reading the frames is checked here (every
    problem of the source is reported); a frame whose files turn out unreadable or whose depth
    convention is missing is quarantined."""
    where = f"sources.{name}"
    problems = spec.problems
    n_before = len(problems)
    for k in sorted(set(cfg) - _CAPTURE_KEYS):
        problems.append(Problem(where, f"unknown key {k!r} (known: {', '.join(sorted(_CAPTURE_KEYS))})"))
    fmt = cfg.get("format")
    if fmt not in _CAPTURE_FORMATS:
        problems.append(Problem(where, f"format must be npz, png or npy; got {fmt!r}"))
        return
    capture: dict[str, Any] = {"format": fmt}
    if "camera" in cfg:
        cp = _resolve(spec.root, str(cfg["camera"]), spec.root, allow_outside, where, problems)
        if cp is not None:
            try:
                from graspforge.stages.scene.captures import parse_camera_json

                K, units = parse_camera_json(json.loads(cp.read_text()))
                capture["K"] = tuple(float(x) for x in np.asarray(K, dtype=float).reshape(9))
                if units is not None and fmt != "npy":  # npy depth is float metres
                    capture["depth_units_per_meter"] = float(units)
            except (OSError, ValueError, KeyError, TypeError) as exc:
                problems.append(Problem(where, f"cannot read camera file {cfg['camera']!r}: {exc}"))
    if "intrinsics" in cfg:
        k = cfg["intrinsics"]
        try:
            capture["K"] = (float(k["fx"]), 0.0, float(k["cx"]), 0.0, float(k["fy"]), float(k["cy"]),
                            0.0, 0.0, 1.0)
        except (KeyError, TypeError, ValueError):
            problems.append(Problem(where, "intrinsics needs numbers fx, fy, cx, cy"))
    if fmt == "npy" and "camera" not in cfg and "intrinsics" not in cfg:
        problems.append(Problem(where, "format npy needs the depth image's intrinsics: add camera: "
                                       "<CAMERA.json> or intrinsics: {fx, fy, cx, cy}"))
    if "depth_units_per_meter" in cfg:
        dupm = cfg["depth_units_per_meter"]
        if isinstance(dupm, bool) or not isinstance(dupm, (int, float)) or not (np.isfinite(dupm) and dupm > 0):
            problems.append(Problem(where, f"depth_units_per_meter must be a positive number; got {dupm!r}"))
        else:
            capture["depth_units_per_meter"] = float(dupm)
    if fmt in ("npz", "npy"):
        units = cfg.get("depth_units")
        if units is not None and units != "m":
            problems.append(Problem(where, f"{fmt} depth must be in metres (depth_units: m)"))
        elif units == "m":
            capture["depth_units_per_meter"] = 1.0
        capture.setdefault("invalid", cfg.get("invalid", "nan"))
    else:
        capture["invalid"] = cfg.get("invalid", "zero")
    if capture["invalid"] not in ("nan", "zero"):
        problems.append(Problem(where, f"invalid must be nan or zero; got {capture['invalid']!r}"))
    if "cam_to_base" in cfg:
        try:
            t = np.asarray(cfg["cam_to_base"], dtype=float).reshape(-1)
        except (TypeError, ValueError):
            t = np.zeros(0)
        if t.size != 16 or not np.isfinite(t).all():
            problems.append(Problem(where, "cam_to_base is 16 numbers (a row-major 4x4 transform)"))
        else:
            capture["cam_to_base"] = tuple(map(float, t))
    pkey = "glob" if fmt == "npz" else "depth"
    pattern = cfg.get(pkey)
    if not isinstance(pattern, str) or not pattern:
        problems.append(Problem(where, f"{pkey} is required (a pattern relative to the catalog root)"))
        pattern = None
    elif Path(pattern).is_absolute() and not allow_outside:
        problems.append(Problem(where, f"{pkey} {pattern!r} is absolute: make it relative to the root"))
    elif not allow_outside and not _inside(spec.root / _static_prefix(pattern), spec.root):
        problems.append(Problem(where, f"{pkey} {pattern!r} leaves the catalog root {spec.root} "
                                       "(set allow_outside_root: true if that is intended)"))
    template = cfg.get("id", "{source}-{stem}")
    if not isinstance(template, str):
        problems.append(Problem(where, f"id template must be a string; got {template!r}"))
    else:
        _template(where, template, {"source", "stem", "parent", "name"}, problems)
    # per-frame files: role -> template
    templates: dict[str, str] = {}
    color_t = cfg.get("color")
    if fmt in ("png", "npy"):
        if not isinstance(color_t, str) or not color_t:
            problems.append(Problem(where, f"color is required for {fmt} captures, e.g. "
                                           "\"{dir}/{stem}.jpg\""))
        elif _template(where, color_t, _FILE_FIELDS, problems):
            templates["color"] = color_t
    elif "color" in cfg:
        problems.append(Problem(where, "color is for png and npy captures (an npz holds its colour)"))
    if "workspace" in cfg:
        got = _capture_workspace(where, cfg["workspace"], "cam_to_base" in cfg, problems)
        if got is not None:
            capture["workspace"], mask_t = got
            if mask_t is not None:
                templates["workspace_mask"] = mask_t
    if "masks" in cfg:
        mt = cfg["masks"]
        if not isinstance(mt, str) or not mt:
            problems.append(Problem(where, "masks is a template of the per-frame object mask image "
                                           "(non-zero = object), e.g. \"{dir}/segmask_{match}.png\""))
        elif _template(where, mt, _FILE_FIELDS, problems):
            templates["masks"] = mt
            capture["masks"] = "segmask"
    if "{match}" in "".join(templates.values()) and pattern is not None and not _single_star(pattern):
        problems.append(Problem(where, f"{{match}} needs the {pkey} glob's file name to hold exactly "
                                       f"one '*' (and no ? or [...]); got {pattern!r}"))
    if len(problems) > n_before or pattern is None:
        return
    try:
        from graspforge.stages.scene.captures import CaptureSpec

        CaptureSpec(**capture)
    except ValueError as exc:  # a combination the loader would refuse
        problems.append(Problem(where, str(exc)))
        return
    files = sorted(Path(p) for p in _glob.glob(str(spec.root / pattern), recursive=True) if Path(p).is_file())
    if not files:
        problems.append(Problem(where, f"{pattern!r} matches no file under {spec.root}"))
        return
    roles = ("npz",) if fmt == "npz" else ("color", "depth")
    roles += tuple(r for r in ("workspace_mask", "masks") if r in templates)
    what = {"color": "colour file", "workspace_mask": "workspace mask", "masks": "object mask"}
    key = {"color": "color", "workspace_mask": "workspace.mask", "masks": "masks"}
    for p in files:
        if not allow_outside and not _inside(p, spec.root):
            problems.append(Problem(where, f"{p} resolves outside the catalog root (a symlink?)"))
            continue
        rel = str(p.resolve().relative_to(spec.root.resolve())) if _inside(p, spec.root) else str(p)
        fid = template.format(source=name, stem=p.stem, parent=p.parent.name, name=p.name)
        fields = {"dir": str(Path(rel).parent), "stem": p.stem, "name": p.name,
                  "match": _glob_match(pattern, p.name) or ""}
        paths, rels, ok = [], [], True
        for role in roles:
            if role in ("npz", "depth"):
                paths.append(str(p.resolve()))
                rels.append(rel)
                continue
            frel = templates[role].format(**fields)
            fp = _resolve(spec.root, frel, spec.root, allow_outside, where, problems)
            if fp is None:
                ok = False
                continue
            if not fp.is_file():
                problems.append(Problem(where, f"{what[role]} {frel!r} (for {rel}) does not exist: "
                                               f"check the {key[role]} template or add the file"))
                ok = False
                continue
            paths.append(str(fp.resolve()))
            rels.append(frel)
        if not ok:
            continue
        spec.frames.append(FrameEntry(entry_id=fid, source=name, format=fmt, paths=tuple(paths),
                                      rel_paths=tuple(rels), capture=tuple(sorted(capture.items())),
                                      roles=roles, workspace=capture.get("workspace")))


def _scene_source(name: str, cfg: dict, spec: CatalogSpec, allow_outside: bool) -> None:
    where = f"sources.{name}"
    for k in sorted(set(cfg) - _SCENE_KEYS):
        spec.problems.append(Problem(where, f"unknown key {k!r} (known: {', '.join(sorted(_SCENE_KEYS))})"))
    n = cfg.get("scenes")
    if not isinstance(n, int) or isinstance(n, bool) or n < 1:
        spec.problems.append(Problem(where, f"scenes must be a positive integer; got {n!r}"))
        return
    meshes = cfg.get("meshes")
    if not isinstance(meshes, str):
        spec.problems.append(Problem(where, "meshes must name a kind: meshes source of this catalog"))
        return
    render = cfg.get("render") or {}
    if not isinstance(render, dict):
        spec.problems.append(Problem(where, "render maps RenderParams fields to values"))
        return
    objects = cfg.get("objects")
    if objects is not None and (not isinstance(objects, list) or not all(isinstance(o, str) for o in objects)):
        spec.problems.append(Problem(where, "objects is a list of object ids of the mesh source"))
        return
    draw = cfg.get("draw", "random")
    if draw not in SCENE_DRAWS:
        spec.problems.append(Problem(where, f"draw must be one of {', '.join(SCENE_DRAWS)}; got {draw!r}"))
        return
    trials = cfg.get("trials", 1)
    if not isinstance(trials, int) or isinstance(trials, bool) or trials < 1:
        spec.problems.append(Problem(where, f"trials must be a positive integer; got {trials!r}"))
        return
    if "layout_seed" in render or "object_classes" in render:
        spec.problems.append(Problem(where, "render.layout_seed and render.object_classes are set by the "
                                            "plan (from trials and the mesh source's categories table)"))
        return
    spec.scene_sources.append(SceneSource(name=name, meshes=meshes, scenes=n,
                                          render=tuple(sorted((k, _freeze(v)) for k, v in render.items())),
                                          objects=tuple(objects) if objects else None, draw=draw,
                                          trials=trials))


def _freeze(v: Any) -> Any:
    return tuple(_freeze(x) for x in v) if isinstance(v, list) else v


_SOURCE_KINDS = {"meshes": _mesh_source, "grasps": _grasp_source, "captures": _capture_source,
                 "rendered_scenes": _scene_source}


class _UniqueKeyLoader(yaml.SafeLoader):
    """``safe_load`` that refuses duplicate keys: YAML keeps the last silently, so a source
    pasted twice under one name would lose the first without a word."""

    def construct_mapping(self, node, deep=False):
        seen = set()
        for key_node, _ in node.value:
            key = self.construct_object(key_node, deep=deep)
            if key in seen:
                raise yaml.constructor.ConstructorError(
                    None, None, f"duplicate key {key!r}", key_node.start_mark)
            seen.add(key)
        return super().construct_mapping(node, deep=deep)


def _parse(path: Path) -> CatalogSpec:
    path = Path(path)
    problems: list[Problem] = []
    try:
        raw = yaml.load(path.read_text(), Loader=_UniqueKeyLoader)
    except OSError as exc:
        raise CatalogError([Problem(str(path), f"cannot read catalog: {exc.strerror}")]) from None
    except yaml.YAMLError as exc:
        raise CatalogError([Problem(str(path), f"not valid YAML: {exc}")]) from None
    except UnicodeDecodeError as exc:
        raise CatalogError([Problem(str(path), f"not a text file: {exc}")]) from None
    if not isinstance(raw, dict):
        raise CatalogError([Problem(str(path), "a catalog is a YAML mapping with a 'sources' key")])
    for k in sorted(set(raw) - _TOP_KEYS):
        problems.append(Problem(str(path.name), f"unknown top-level key {k!r}"))
    base = path.parent.resolve()
    if not isinstance(raw.get("root", "."), str):
        problems.append(Problem("root", f"root must be a path (a string); got {raw['root']!r}"))
    root = (base / str(raw.get("root", "."))).resolve()
    spec = CatalogSpec(path=path.resolve(), root=root, raw=raw, problems=problems)
    allow_outside = raw.get("allow_outside_root", False)
    if not isinstance(allow_outside, bool):
        # bool("no") is True: a string here must not open the root
        problems.append(Problem("allow_outside_root", f"must be true or false; got {allow_outside!r}"))
        allow_outside = False
    if not root.is_dir():
        problems.append(Problem("root", f"{root} is not a folder"))
        return spec
    params = raw.get("params") or {}
    if not isinstance(params, dict) or not all(isinstance(v, dict) for v in params.values()):
        problems.append(Problem("params", "params maps a stage name to a mapping of values"))
    else:
        spec.params = params
    if "gripper" in raw:
        # relative to the catalog file; it may live beside the catalog or under the root
        gp = (base / str(raw["gripper"]))
        if not allow_outside and not (_inside(gp, base) or _inside(gp, root)):
            problems.append(Problem("gripper", f"path {raw['gripper']!r} leaves the catalog's folder "
                                               "and root (set allow_outside_root: true if intended)"))
            gp = None
        try:
            g = yaml.safe_load(Path(gp).read_text()) if gp else None
            if gp is None:
                pass
            elif not isinstance(g, dict):
                problems.append(Problem("gripper", "the gripper spec must be a YAML mapping"))
            else:
                spec.gripper = g
        except (OSError, yaml.YAMLError) as exc:
            problems.append(Problem("gripper", f"cannot read gripper spec {raw['gripper']!r}: {exc}"))
    sources = raw.get("sources")
    if not isinstance(sources, dict) or not sources:
        problems.append(Problem(path.name, "'sources' must map source names to their settings"))
        return spec
    for name, cfg in sources.items():
        if not isinstance(cfg, dict):
            problems.append(Problem(f"sources.{name}", "a source is a mapping with a 'kind'"))
            continue
        kind = cfg.get("kind")
        if kind not in _SOURCE_KINDS:
            problems.append(Problem(f"sources.{name}", f"kind must be one of {', '.join(_SOURCE_KINDS)}; got {kind!r}"))
            continue
        _SOURCE_KINDS[kind](str(name), cfg, spec, allow_outside)
    mesh_sources = {e.source for e in spec.meshes}
    for sc in spec.scene_sources:
        if sc.meshes not in mesh_sources:
            problems.append(Problem(f"sources.{sc.name}", f"meshes: {sc.meshes!r} is not a kind: meshes "
                                    "source with files in this catalog"))
        else:
            known = {e.entry_id for e in spec.meshes if e.source == sc.meshes}
            missing = sorted(set(sc.objects or ()) - known)
            if missing:
                problems.append(Problem(f"sources.{sc.name}", f"objects not in {sc.meshes}: {', '.join(missing)}"))
            try:
                from graspforge.stages.scene.render import RenderParams

                RenderParams(**dict(sc.render))
            except (TypeError, ValueError) as exc:
                problems.append(Problem(f"sources.{sc.name}", f"render: {exc}"))
    seen: dict[str, str] = {}
    for e in [*spec.meshes, *spec.frames]:
        if e.entry_id in seen:
            problems.append(Problem(f"sources.{e.source}",
                                    f"object_id {e.entry_id!r} also comes from {seen[e.entry_id]}: "
                                    "change the id template so ids are unique"))
        seen.setdefault(e.entry_id, e.rel_path)
    return spec


def validate_catalog(path: str | Path) -> CatalogSpec:
    """Parse and check a catalog without raising for its problems (``spec.problems``)."""
    try:
        spec = _parse(Path(path))
    except CatalogError as exc:
        spec = CatalogSpec(path=Path(path), root=Path(path).parent, raw={})
        spec.problems = exc.problems
        return spec
    spec.problems += _param_problems(spec)
    return spec


def _param_problems(spec: CatalogSpec) -> list[Problem]:
    """Build every stage's params from the catalog's overrides, as a run would (a string
    where a number belongs, a negative count, an unknown name)."""
    from .params import build_params
    from .registry import stages

    table = stages()
    problems = []
    for name, overrides in (spec.params or {}).items():
        if name not in table:
            problems.append(Problem(f"params.{name}", "no stage of that name; stages are " + ", ".join(table)))
            continue
        try:
            build_params(table[name].params, overrides, name, spec.gripper)
        except (TypeError, ValueError) as exc:
            where, _, why = str(exc).partition(": ")
            if not where.startswith(f"params.{name}"):
                where, why = f"params.{name}", str(exc)
            problems.append(Problem(where, why))
    return problems


def read_catalog(path: str | Path) -> CatalogSpec:
    """Parse a catalog; raise :class:`CatalogError` listing every problem if it has any."""
    spec = _parse(Path(path))
    if spec.problems:
        raise CatalogError(spec.problems)
    return spec


def _entry_row(e: MeshEntry | FrameEntry) -> dict[str, Any]:
    """An entry as a table row; a frame's nested settings as JSON text (one Arrow type)."""
    row = dataclasses.asdict(e)
    if isinstance(e, FrameEntry):
        row["capture"] = json.dumps(dict(e.capture))
        row["workspace"] = None if e.workspace is None else json.dumps(e.workspace)
    return row


class Catalog:
    """What analysts use: the catalog's sources and the store's committed datasets.

    Parameters
    ----------
    path : str or Path, optional
        Catalog YAML; its sources become loadable tables of entries.
    store : str or Path, optional
        Store root; its committed datasets (``current.json``) become loadable.

    Examples
    --------
    >>> cat = Catalog("catalog/sample.yaml", store="store")      # doctest: +SKIP
    >>> cat.list()                                               # doctest: +SKIP
    ['objects', 'grasps', 'robustness', 'patches', 'patch_pairs', 'quarantine', 'ycb']
    >>> cat.load("robustness", filters=[("object_id", "=", "011_banana")]).to_pandas()  # doctest: +SKIP
    """

    def __init__(self, path: str | Path | None = None, store: str | Path | None = None):
        from .store import Store

        self.spec = read_catalog(path) if path is not None else None
        self.store = Store(store) if store is not None else None

    def _datasets(self) -> dict[str, dict]:
        return self.store.current().get("datasets", {}) if self.store else {}

    def list(self) -> list[str]:
        names = list(self._datasets())
        if self.spec is not None:
            names += [n for n in self.spec.raw.get("sources", {}) if n not in names]
        return names

    def describe(self, name: str) -> dict[str, Any]:
        """Kind, size and schema (datasets) or settings and entry count (sources)."""
        ds = self._datasets()
        if name in ds:
            from graspforge.schemas import DATASETS

            info = dict(ds[name])
            spec = DATASETS.get(name)
            if spec is not None:
                info["description"] = spec.description
                info["columns"] = {f.name: str(f.type) for f in spec.schema}
                if spec.arrays:
                    info["arrays"] = {a.name: f"{a.dtype}{list(a.shape)}: {a.description}" for a in spec.arrays}
            return info
        if self.spec is not None and name in self.spec.raw.get("sources", {}):
            cfg = dict(self.spec.raw["sources"][name])
            cfg["entries"] = sum(e.source == name for e in [*self.spec.meshes, *self.spec.frames]) + sum(
                s.scenes for s in self.spec.scene_sources if s.name == name)
            return cfg
        raise KeyError(f"{name!r} is neither a committed dataset nor a catalog source; "
                       f"known: {', '.join(self.list()) or 'nothing (no store or catalog given)'}")

    def load(self, name: str, filters: Any = None, columns: list[str] | None = None,
             as_pandas: bool = False, as_xarray: bool = False):
        """Load a committed dataset or the entry table of a catalog source.

        Parameters
        ----------
        name : str
            A committed dataset (see :meth:`list`) or a source of the catalog.
        filters : list, optional
            Row filters in pyarrow's DNF form, e.g. ``[("object_id", "=", "011_banana")]``.
            For array datasets they apply to the index table only: the default dict keeps
            the whole Zarr group, whose rows then no longer match the index; with
            ``as_xarray=True`` the arrays are cut to the same rows.
        columns : list of str, optional
            Columns to read (tables), or index columns to keep as coordinates
            (``as_xarray=True``; the first, id column is always kept).
        as_pandas : bool, default False
            Return a ``pandas.DataFrame`` instead of a ``pyarrow.Table`` (tables only).
        as_xarray : bool, default False
            Return an array dataset (format ``"zarr"``: ``patches``, ``replicas``,
            ``frames``) as an ``xarray.Dataset``; see :meth:`load_xarray`. Needs xarray
            (``pip install -e ".[notebooks]"``).

        Returns
        -------
        pyarrow.Table, pandas.DataFrame, dict, xarray.Dataset or object
            A table (``as_pandas`` gives a DataFrame); for array datasets by default a dict
            ``{"index": pyarrow.Table, "arrays": zarr.Group}``; for model artifacts the
            loaded model.

        Raises
        ------
        KeyError
            If ``name`` is neither a committed dataset nor a catalog source.
        ValueError
            If ``as_pandas`` and ``as_xarray`` are both set, or ``as_xarray`` is asked of a
            dataset that holds no arrays.
        ImportError
            If ``as_xarray`` is set and xarray is not installed.

        Examples
        --------
        >>> cat = Catalog("catalog/sample.yaml", store="store")                  # doctest: +SKIP
        >>> cat.load("robustness", filters=[("object_id", "=", "011_banana")])  # doctest: +SKIP
        >>> cat.load("replicas", as_xarray=True)["values"].dims                 # doctest: +SKIP
        ('candidate', 'B', 'D')
        """
        import pyarrow as pa

        if as_pandas and as_xarray:
            raise ValueError("as_pandas and as_xarray are exclusive; pick one")
        if as_xarray:
            return self.load_xarray(name, filters=filters, columns=columns)
        ds = self._datasets()
        if name in ds and ds[name].get("format") not in ("parquet", "zarr"):  # a model artifact
            from .registry import producers

            info = ds[name]
            files = self.store.read_dataset(name, info)
            return producers()[name].load(name, files, self.store.url(info["path"]))
        if name in ds:
            table = self.store.read_dataset(name, ds[name], filters=filters, columns=columns)
            return table.to_pandas() if as_pandas and isinstance(table, pa.Table) else table
        if self.spec is not None and name in self.spec.raw.get("sources", {}):
            rows = [_entry_row(e) for e in [*self.spec.meshes, *self.spec.frames] if e.source == name]
            table = pa.Table.from_pylist(rows) if rows else pa.table({})
            return table.to_pandas() if as_pandas else table
        raise KeyError(f"{name!r} is neither a committed dataset nor a catalog source; "
                       f"known: {', '.join(self.list())}")

    def load_xarray(self, name: str, filters: Any = None, columns: list[str] | None = None):
        """Load an array dataset (format ``"zarr"``) as an ``xarray.Dataset``.

        The rows of the index table become the first dimension, named after its first (id)
        column without ``_id`` (``grasp`` for ``patches``, ``candidate`` for ``replicas``,
        ``frame`` for ``frames``); every index column is a coordinate along it (the id column
        indexed, so ``ds.sel(candidate_id=...)`` works). The trailing dimensions take the
        names of the schema's array specs (``B``, ``D``, ``H``, ``W``); a fixed-size axis is
        ``axis<i>`` (``<array>_axis<i>`` where two arrays disagree on its size). The
        replicas' ``D`` axis carries the descriptor names (registry order) and ``B`` the
        replica numbers. Fixed-size list columns (``K``, ``cam_to_base``, ``layout``)
        become 2-D coordinates ``(<dim>, <column>_dim)`` with NaN for nulls; variable lists
        are object arrays.

        Parameters
        ----------
        name : str
            A committed array dataset: ``patches``, ``replicas`` or ``frames``.
        filters : list, optional
            pyarrow DNF filters on the index table; the arrays are cut to the same rows.
        columns : list of str, optional
            Index columns to keep as coordinates (default all; the id column always).

        Returns
        -------
        xarray.Dataset
            Values read into memory (numpy), one data variable per Zarr array.

        Raises
        ------
        ImportError
            If xarray is not installed.
        KeyError
            If ``name`` is not a committed dataset.
        ValueError
            If the dataset holds no arrays, or (``frames``) the selected frames differ in
            size, so they cannot share ``H`` and ``W``; select frames of one size with
            ``filters``, e.g. ``[("width", "=", 640)]``.

        Examples
        --------
        >>> cat = Catalog(store="store")                                        # doctest: +SKIP
        >>> reps = cat.load_xarray("replicas")                                  # doctest: +SKIP
        >>> reps["values"].std("B").mean("candidate").to_series()               # doctest: +SKIP
        """
        try:
            import xarray as xr
        except ImportError as exc:  # pragma: no cover - depends on the environment
            raise ImportError('Catalog.load(..., as_xarray=True) needs xarray: '
                              'pip install -e ".[notebooks]" (or pip install xarray)') from exc
        import pyarrow as pa
        import pyarrow.compute as pc
        import pyarrow.parquet as pq

        from graspforge.schemas import DATASETS

        ds = self._datasets()
        if name not in ds:
            raise KeyError(f"{name!r} is not a committed dataset; known: {', '.join(ds) or 'none'}")
        info = ds[name]
        if info.get("format") != "zarr":
            raise ValueError(f"{name!r} is a {info.get('format')} dataset, not an array (zarr) "
                             f"dataset; load it with Catalog.load({name!r}, as_pandas=True)")
        raw = self.store.read_dataset(name, info)
        index, group = raw["index"], raw["arrays"]
        index = index.append_column("__row", pa.array(np.arange(index.num_rows, dtype=np.int64)))
        if filters:
            index = index.filter(pq.filters_to_expression(filters))
        rows = index.column("__row").to_numpy()
        index = index.drop_columns(["__row"])
        id_col = index.column_names[0]
        dim = id_col[:-3] if id_col.endswith("_id") else "row"
        keep = [c for c in index.column_names if columns is None or c in columns or c == id_col]

        spec = DATASETS.get(name)
        specs = {a.name: a for a in spec.arrays} if spec is not None else {}
        # one group per entry (not row-aligned arrays): frames of any size
        grouped = (spec is not None and spec.format == "zarr" and not spec.aligned_with) \
            or not any(True for _ in group.array_keys())
        if grouped:  # one group per entry (frames of any size): stack those selected
            ids = index.column(id_col).to_pylist()
            arrays: dict[str, np.ndarray] = {}
            names = sorted({k for i in ids for k in group[i].array_keys()}) if ids else sorted(specs)
            for a in names:
                parts = [np.asarray(group[i][a][...]) for i in ids]
                shapes = {p.shape for p in parts}
                if len(shapes) > 1:
                    raise ValueError(f"{name}: the selected entries' {a!r} arrays differ in shape "
                                     f"({sorted(shapes)}); select entries of one size with filters, "
                                     f"e.g. [('width', '=', 640)]")
                trailing = len(specs[a].shape) if a in specs else 0
                arrays[a] = (np.stack(parts) if parts
                             else np.empty((0,) + (0,) * trailing, dtype=specs[a].dtype if a in specs else None))
        else:
            arrays = {}
            for a in sorted(group.array_keys()):
                z = group[a]
                full = rows.size == z.shape[0] and np.array_equal(rows, np.arange(z.shape[0]))
                arrays[a] = np.asarray(z[...] if full else z.get_orthogonal_selection((rows,)))
        for a in [a for a in arrays if a in index.column_names]:  # a stored copy of an index column
            if not np.array_equal(arrays[a], index.column(a).to_numpy(zero_copy_only=False)):
                raise ValueError(f"{name}: the Zarr array {a!r} disagrees with the index table's "
                                 f"column: the arrays are not aligned with the index")
            del arrays[a]  # it is the coordinate
        if not arrays:
            raise ValueError(f"{name!r} holds no arrays")

        sizes: dict[str, int] = {}
        data_vars = {}
        for a, arr in arrays.items():
            shape = specs[a].shape if a in specs else tuple(arr.shape[1:])
            dims = [dim]
            for i, (s, n) in enumerate(zip(shape, arr.shape[1:]), start=1):
                d = s if isinstance(s, str) else f"axis{i}"
                if d in sizes and sizes[d] != n:
                    d = f"{a}_{d}"
                sizes[d] = n
                dims.append(d)
            attrs = {"description": specs[a].description} if a in specs else {}
            data_vars[a] = (tuple(dims), arr, attrs)

        coords: dict[str, Any] = {}
        for c in keep:
            col = index.column(c).combine_chunks() if index.num_rows else pa.array([], index.schema.field(c).type)
            typ = col.type
            if pa.types.is_fixed_size_list(typ) and (pa.types.is_floating(typ.value_type)
                                                      or pa.types.is_integer(typ.value_type)):
                out = np.full((len(col), typ.list_size), np.nan)
                valid = col.is_valid().to_numpy(zero_copy_only=False)
                if valid.any():
                    flat = pc.list_flatten(col.filter(col.is_valid())).to_numpy(zero_copy_only=False)
                    out[valid] = flat.reshape(-1, typ.list_size)
                coords[c] = ((dim, f"{c}_dim"), out)
            elif pa.types.is_list(typ) or pa.types.is_large_list(typ) or pa.types.is_fixed_size_list(typ):
                obj = np.empty(len(col), dtype=object)
                obj[:] = col.to_pylist()
                coords[c] = (dim, obj)
            else:
                coords[c] = (dim, col.to_numpy(zero_copy_only=False))
        for axis, labels in (spec.axis_labels.items() if spec is not None else ()):
            values = list(labels())  # e.g. the descriptor names along replicas' "D"
            if axis in sizes and len(values) == sizes[axis]:
                coords[axis] = (axis, np.array(values, dtype=object))
        if "B" in sizes:
            coords["B"] = ("B", np.arange(sizes["B"]))

        out = xr.Dataset(data_vars, coords=coords,
                         attrs={"dataset": name, "version": str(info.get("version", "")),
                                "path": str(info.get("path", "")), "row_dim": dim,
                                "description": spec.description if spec is not None else ""})
        if len(np.unique(coords[id_col][1])) == len(coords[id_col][1]):
            out = out.set_xindex(id_col)
        return out

    def __repr__(self) -> str:  # pragma: no cover - convenience
        return f"Catalog({json.dumps(self.list())})"
