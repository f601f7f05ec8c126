"""Object preparation (METHODS A1): mesh bytes → a clean mesh in metres and its ``objects`` row.

Pure functions: the runner reads the file and hands over its bytes; nothing here touches paths.
"""
from __future__ import annotations

import hashlib
import io
import json
import re
from dataclasses import dataclass

import numpy as np
import trimesh

from graspforge.stages.common.geometry import center_of_mass
from graspforge.stages.mesh.obj_format import parse_plain_obj
from graspforge.stages.common.errors import BadInput

__all__ = [
    "UNITS",
    "ObjectParams",
    "PreparedObject",
    "prepare_object",
    "mesh_arrays",
    "mesh_from_arrays",
]

#: Declared catalog units → metres.
UNITS: dict[str, float] = {
    "m": 1.0,
    "meter": 1.0,
    "meters": 1.0,
    "metre": 1.0,
    "metres": 1.0,
    "cm": 0.01,
    "mm": 0.001,
    "in": 0.0254,
    "inch": 0.0254,
    "inches": 0.0254,
}


@dataclass(frozen=True)
class ObjectParams:
    """Parameters of :func:`prepare_object`.

    Attributes
    ----------
    min_extent_m, max_extent_m : float
        Accepted range of the largest bounding-box extent after unit conversion, m. Outside it
        the catalog's units are almost surely wrong, so the mesh is refused.
    fill_holes : bool
        Try ``trimesh.repair.fill_holes`` on meshes that are not watertight.
    max_faces : int
        Refuse meshes with more faces. Checked from the header (binary STL, PLY, OFF) or a
        count of face lines (OBJ, ASCII STL) before parsing, so a huge file is refused at the
        cost of its bytes only, and again on the parsed faces.
    max_file_mb : float
        Refuse files larger than this (MiB) before reading them, so that one multi-GB file
        costs a worker nothing. 2 M faces are ≈ 100 MiB as binary STL, ≈ 150 MiB as OBJ.
    """

    min_extent_m: float = 0.005
    max_extent_m: float = 3.0
    fill_holes: bool = True
    max_faces: int = 2_000_000
    max_file_mb: float = 512.0

    def __post_init__(self):
        # dataclasses do not check types: a catalog's ``max_faces: "many"`` would otherwise
        # fail inside every unit instead of once, at validation
        for name in ("min_extent_m", "max_extent_m"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (np.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a positive number (metres); got {v!r}")
        if not self.min_extent_m < self.max_extent_m:
            raise ValueError(f"min_extent_m ({self.min_extent_m}) must be below max_extent_m ({self.max_extent_m})")
        if not isinstance(self.fill_holes, bool):
            raise ValueError(f"fill_holes must be true or false; got {self.fill_holes!r}")
        if isinstance(self.max_faces, bool) or not isinstance(self.max_faces, int) or self.max_faces < 1:
            raise ValueError(f"max_faces must be a positive integer; got {self.max_faces!r}")
        v = self.max_file_mb
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not (np.isfinite(v) and v > 0):
            raise ValueError(f"max_file_mb must be a positive number (MiB); got {v!r}")


@dataclass
class PreparedObject:
    """A prepared mesh (metres, object frame) and its row of the ``objects`` dataset.

    ``row`` has exactly the columns of :data:`graspforge.schemas.OBJECTS`, as Python values.
    """

    mesh: trimesh.Trimesh
    row: dict


def _loader_kwargs(file_type: str) -> dict:
    """Geometry-only loading: skip materials and textures (they need PIL and change nothing)."""
    return {"skip_materials": True} if file_type in ("obj", "ply", "glb", "gltf") else {}


def _geometry_only(raw) -> tuple[np.ndarray, np.ndarray]:
    """Vertices and triangles of a loaded file, all meshes concatenated, no visuals.

    Equivalent to ``force="mesh"`` but without copying texture visuals (which needs PIL and
    would split nothing here anyway): scene meshes are placed by their node transforms.
    """
    if isinstance(raw, trimesh.Trimesh):
        return np.asarray(raw.vertices, dtype=np.float64), np.asarray(raw.faces, dtype=np.int64)
    if isinstance(raw, trimesh.Scene):
        vs, fs, offset = [], [], 0
        for node in raw.graph.nodes_geometry:
            transform, name = raw.graph[node]
            g = raw.geometry[name]
            if not isinstance(g, trimesh.Trimesh) or len(g.faces) == 0:
                continue
            v = np.asarray(g.vertices, dtype=np.float64)
            v = v @ transform[:3, :3].T + transform[:3, 3]
            vs.append(v)
            fs.append(np.asarray(g.faces, dtype=np.int64) + offset)
            offset += len(v)
        if vs:
            return np.concatenate(vs), np.concatenate(fs)
    return np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64)


def _diagnose_empty(raw) -> str:
    """Why a loaded file has no faces: points only, or nothing at all."""
    n_points = 0
    if isinstance(raw, trimesh.PointCloud):
        n_points = len(raw.vertices)
    elif isinstance(raw, trimesh.Scene):
        n_points = sum(len(g.vertices) for g in raw.geometry.values()
                       if isinstance(g, trimesh.PointCloud))
    elif isinstance(raw, trimesh.Trimesh):
        n_points = len(raw.vertices)
    if n_points:
        return f"no faces: the file holds points only ({n_points} vertices)"
    return "no geometry: the file parsed but holds no vertices or faces"


def _too_many(n: int, how: str, params: ObjectParams) -> BadInput:
    return BadInput(f"{n} faces ({how}), more than max_faces={params.max_faces}: "
                    "decimate the mesh or raise objects.max_faces")


def _text(data: bytes, ft: str) -> bytes:
    """The bytes of a text format, refused if binary, as UTF-8 (trimesh needs no guessing).

    Real text meshes hold no NUL and (almost) no control bytes; random or binary data does, and
    trimesh would otherwise fail on it with an encoding-detection error that names a missing
    module rather than the file.
    """
    a = np.frombuffer(data, dtype=np.uint8)
    ctrl = (a < 9) | ((a > 13) & (a < 32)) | (a == 127)
    n_ctrl = int(np.count_nonzero(ctrl))
    if n_ctrl and (0 in a[ctrl] or n_ctrl > 0.01 * len(a)):
        at = int(np.argmax(ctrl))
        raise BadInput(f"cannot parse the file as {ft}: binary data in a text format ({n_ctrl} "
                       f"control bytes, the first at offset {at}): corrupt, or not {ft}")
    try:
        data.decode("utf-8")
        return data
    except UnicodeDecodeError:
        return data.decode("latin-1").encode("utf-8")  # old exporters: Latin-1 comments


def _check_stl(data: bytes, params: ObjectParams) -> bytes:
    """Binary STL: the header's triangle count must match the size (84 + 50 n bytes)."""
    n = int(np.frombuffer(data, dtype="<u4", count=1, offset=80)[0]) if len(data) >= 84 else -1
    if n >= 0 and len(data) == 84 + 50 * n:
        if n > params.max_faces:
            raise _too_many(n, "binary STL header", params)
        return data
    if data[:5].lower() != b"solid":
        # binary headers may start with "solid" too, so only a size mismatch AND no "solid" is
        # proof of a broken binary file
        declared = f"its header declares {n} triangles ({84 + 50 * n} bytes)" if n >= 0 else "it has no 84-byte header"
        raise BadInput(f"not an STL: {len(data)} bytes, but {declared} and it does not start "
                       "with 'solid' (ASCII): truncated or corrupt")
    data = _text(data, "ASCII STL")
    n_facets = data.count(b"endfacet")
    if n_facets > params.max_faces:
        raise _too_many(n_facets, "ASCII STL facets", params)
    if n_facets and data.count(b"facet normal") > n_facets:
        raise BadInput(f"ASCII STL with {data.count(b'facet normal')} facets opened and "
                       f"{n_facets} closed: truncated")
    return data


_PLY_SIZES = {"char": 1, "int8": 1, "uchar": 1, "uint8": 1, "short": 2, "int16": 2, "ushort": 2,
              "uint16": 2, "int": 4, "int32": 4, "uint": 4, "uint32": 4, "float": 4, "float32": 4,
              "double": 8, "float64": 8}


def _check_ply(data: bytes, params: ObjectParams) -> bytes:
    """PLY: magic, header, face count and, for binary files, the least body size it implies."""
    if data[:3] != b"ply":
        raise BadInput("not a PLY file: it does not start with 'ply'")
    end = data.find(b"end_header", 0, 1 << 16)
    if end < 0:
        raise BadInput("PLY header has no end_header in its first 64 KiB: truncated or corrupt")
    body = data.index(b"\n", end) + 1 if b"\n" in data[end:end + 64] else len(data)
    header = _text(data[:body], "PLY header").decode("utf-8").split("\n")
    fmt, elements = None, []  # [name, count, least bytes per item]
    for line in header:
        tok = line.split()
        if not tok:
            continue
        if tok[0] == "format" and len(tok) > 1:
            fmt = tok[1]
        elif tok[0] == "element" and len(tok) == 3:
            if not re.fullmatch(r"\d+", tok[2]):
                raise BadInput(f"PLY header: element {tok[1]} has count {tok[2]!r}, not a number")
            elements.append([tok[1], int(tok[2]), 0])
        elif tok[0] == "property" and elements and len(tok) >= 3:
            if tok[1] == "list" and len(tok) == 5:
                # a face lists at least 3 indices; other lists may be empty
                least = 3 if elements[-1][0] == "face" else 0
                elements[-1][2] += _PLY_SIZES.get(tok[2], 1) + least * _PLY_SIZES.get(tok[3], 1)
            else:
                elements[-1][2] += _PLY_SIZES.get(tok[1], 1)
    n_faces = sum(c for name, c, _ in elements if name == "face")
    if n_faces > params.max_faces:
        raise _too_many(n_faces, "PLY header", params)
    if fmt in ("binary_little_endian", "binary_big_endian"):
        need = sum(c * b for _, c, b in elements)
        if len(data) - body < need:
            counts = ", ".join(f"{c} {name}" for name, c, _ in elements)
            raise BadInput(f"truncated binary PLY: the header declares {counts}, at least {need} "
                           f"bytes, but {len(data) - body} follow it")
        return data
    return _text(data, "ASCII PLY")


def _check_obj(data: bytes, params: ObjectParams) -> bytes:
    data = _text(data, "OBJ")
    # every face line is at least one triangle: a lower bound on faces without parsing
    n = data.count(b"\nf ") + data.startswith(b"f ")
    if n > params.max_faces:
        raise _too_many(n, "OBJ face lines", params)
    # a file cut short usually ends inside a vertex or face line (a complete file may lack the
    # final newline, so only a visibly broken last line counts)
    tail = data.rsplit(b"\n", 1)[-1].split()
    if tail and tail[0] in (b"v", b"vn", b"f") and len(tail) < 4:
        raise BadInput(f"the file ends inside a line ({b' '.join(tail).decode('latin-1')!r}): truncated?")
    return data


def _check_off(data: bytes, params: ObjectParams) -> bytes:
    data = _text(data, "OFF")
    lines = (ln.split(b"#", 1)[0].split() for ln in data.split(b"\n", 200)[:200])
    tokens = [t for ln in lines for t in ln]
    i = 1 if tokens and tokens[0].upper().endswith(b"OFF") else 0
    if len(tokens) > i + 1 and tokens[i + 1].isdigit() and int(tokens[i + 1]) > params.max_faces:
        raise _too_many(int(tokens[i + 1]), "OFF header", params)
    return data


def _check_gltf(data: bytes, params: ObjectParams) -> bytes:
    try:
        doc = json.loads(data)
    except (ValueError, UnicodeDecodeError) as exc:
        raise BadInput(f"not a glTF file: not JSON ({exc})") from None
    if not isinstance(doc, dict) or "asset" not in doc:
        raise BadInput("not a glTF file: the JSON has no 'asset'")
    return data


def _check_glb(data: bytes, params: ObjectParams) -> bytes:
    if data[:4] != b"glTF":
        raise BadInput("not a GLB file: it does not start with 'glTF'")
    return data


#: cheap checks on the raw bytes, before any parsing: they refuse huge, truncated or garbage
#: files with a reason that names the file's problem, and normalise text encodings
_PRECHECKS = {"stl": _check_stl, "ply": _check_ply, "obj": _check_obj, "off": _check_off,
              "gltf": _check_gltf, "glb": _check_glb}


def _extent_reason(largest_file: float, units: str, scale: float, params: ObjectParams) -> str:
    """Why an extent is implausible, and which declared units would make it plausible."""
    got = largest_file * UNITS[units.strip().lower()] * scale
    fits = [u for u in ("m", "cm", "mm", "in")
            if params.min_extent_m <= largest_file * UNITS[u] * scale <= params.max_extent_m]
    hint = ("check the catalog's units (" + "; ".join(
        f"as {u}: {largest_file * UNITS[u] * scale:.4g} m" for u in fits) + ")"
            if fits else "check the catalog's units and scale: no units give a graspable size")
    via = f" and scale {scale:g}" if scale != 1 else ""
    return (f"largest extent {got:.4g} m after converting from {units}{via}: outside the "
            f"graspable range [{params.min_extent_m:g}, {params.max_extent_m:g}] m "
            f"(objects.min_extent_m, objects.max_extent_m); {hint}")


def prepare_object(
    data: bytes,
    file_type: str,
    *,
    object_id: str,
    source: str,
    path: str,
    units: str,
    scale: float = 1.0,
    mass_kg: float | None = None,
    params: ObjectParams = ObjectParams(),
) -> PreparedObject:
    """Load, repair and measure one mesh (METHODS A1).

    Steps: cheap checks of the raw bytes (:data:`_PRECHECKS`: face counts from headers,
    truncation, binary garbage in text formats), parse geometry only (plain triangle OBJs with a vectorised fast path, everything else
    with ``trimesh.load(..., process=False)``, then vertices and faces
    of every mesh in the file concatenated, as ``force="mesh"`` would, but without visuals, so
    UV seams do not split vertices and no image library is needed), refuse files with too many faces,
    rebuild with ``process=True`` (merges duplicate vertices), drop degenerate (zero-area) faces,
    convert to metres, fix winding and inversion (``trimesh.repair.fix_normals``, per body),
    optionally fill holes, then measure.

    Parameters
    ----------
    data : bytes
        The mesh file's content.
    file_type : str
        trimesh file type (``"obj"``, ``"stl"``, ``"ply"``, ``"off"``, …), without the dot.
    object_id, source, path : str
        Catalog identity of the entry; ``path`` is relative to the catalog root.
    units : str
        Declared units of the file: one of :data:`UNITS` (``m``, ``cm``, ``mm``, ``in`` …).
    scale : float
        Extra scale applied on top of the unit conversion (e.g. a URDF's mesh scale).
    mass_kg : float or None
        Mass from the catalog, stored as given (null when None).
    params : ObjectParams

    Returns
    -------
    PreparedObject
        ``row["scale"]`` is the total factor file units → metres (units factor × ``scale``).
        ``row["repairs"]`` lists what was changed: ``"drop_degenerate_faces"``,
        ``"fix_normals"`` (winding or orientation changed), ``"fill_holes"`` (faces added).
        Open or thin meshes that stay non-watertight are kept: ``watertight=False``,
        ``volume_m3=None`` and ``com_method="surface"``. A watertight mesh whose signed volume
        is not positive after repair also falls back to the surface centroid, with volume null.

    Raises
    ------
    BadInput
        Unknown units, empty, truncated or unparseable file, no faces (points only), face
        indices out of range, non-finite vertices, too many faces, zero surface area, extents
        outside the accepted range (the reason names the units that would fit).
    """
    key = units.strip().lower() if isinstance(units, str) else units
    if key not in UNITS:
        raise BadInput(f"unknown units {units!r}: use one of m, cm, mm, in")
    if isinstance(scale, bool) or not isinstance(scale, (int, float)) or not (np.isfinite(scale) and scale > 0):
        raise BadInput(f"scale must be a positive finite number, got {scale!r}")
    factor = UNITS[key] * float(scale)
    if len(data) == 0:
        raise BadInput("empty file (0 bytes)")
    fingerprint = hashlib.sha256(data).hexdigest()
    ft = file_type.lower().lstrip(".")
    if ft in _PRECHECKS:
        data = _PRECHECKS[ft](data, params)

    plain = parse_plain_obj(data) if ft == "obj" else None
    if plain is not None:
        raw, (verts, faces) = None, plain
    else:
        try:
            raw = trimesh.load(io.BytesIO(data), file_type=ft, process=False, **_loader_kwargs(ft))
            verts, faces = _geometry_only(raw)
        except Exception as exc:  # any parser failure is the file's fault, not the run's
            raise BadInput(f"cannot parse the file as {ft}: {type(exc).__name__}: {exc}") from None
    if len(faces) == 0:
        raise BadInput(_diagnose_empty(raw))
    if len(faces) > params.max_faces:
        raise _too_many(len(faces), "parsed", params)
    if faces.ndim != 2 or faces.shape[1] != 3 or faces.min() < 0 or faces.max() >= len(verts):
        raise BadInput(f"face indices out of range ({len(verts)} vertices, indices "
                       f"{int(faces.min())}..{int(faces.max())}): truncated or corrupt")
    if not np.isfinite(verts).all():
        n_bad = int((~np.isfinite(verts)).any(axis=1).sum())
        raise BadInput(f"{n_bad} vertices with NaN or infinite coordinates")
    # the units check on the raw coordinates, before any costly processing; only vertices that
    # faces use count, as in trimesh's bounds
    used = np.zeros(len(verts), dtype=bool)
    used[faces.ravel()] = True
    with np.errstate(over="ignore", invalid="ignore"):
        largest_file = float(np.ptp(verts[used], axis=0).max())
    if not np.isfinite(largest_file * factor) or not (
            params.min_extent_m <= largest_file * factor <= params.max_extent_m):
        raise BadInput(_extent_reason(largest_file, units, float(scale), params))

    mesh = trimesh.Trimesh(verts * factor, faces, process=True)
    repairs: list[str] = []
    nondeg = mesh.nondegenerate_faces()
    if not nondeg.all():
        mesh.update_faces(nondeg)
        mesh.remove_unreferenced_vertices()
        repairs.append("drop_degenerate_faces")
    if len(mesh.faces) == 0 or not mesh.area > 0:
        raise BadInput("zero surface area: every face is degenerate")

    ext = np.asarray(mesh.extents, dtype=np.float64)
    largest = float(ext.max())
    if not (params.min_extent_m <= largest <= params.max_extent_m):
        # degenerate faces dropped: what is left may be smaller than the raw check saw
        raise BadInput(_extent_reason(largest / factor, units, float(scale), params))

    before = mesh.faces.copy()
    trimesh.repair.fix_normals(mesh, multibody=True)
    if not np.array_equal(before, mesh.faces):
        repairs.append("fix_normals")
    if params.fill_holes and not mesh.is_watertight:
        n0 = len(mesh.faces)
        trimesh.repair.fill_holes(mesh)
        if len(mesh.faces) > n0:
            repairs.append("fill_holes")
            trimesh.repair.fix_normals(mesh, multibody=True)

    watertight = bool(mesh.is_watertight)
    com, com_method = center_of_mass(mesh)
    volume = float(mesh.volume) if com_method == "volume" else None
    n_bodies = int(mesh.body_count)

    row = {
        "object_id": object_id,
        "source": source,
        "path": path,
        "fingerprint": fingerprint,
        "units": units,
        "scale": factor,
        "n_vertices": int(len(mesh.vertices)),
        "n_faces": int(len(mesh.faces)),
        "watertight": watertight,
        "repairs": repairs,
        "n_bodies": n_bodies,
        "area_m2": float(mesh.area),
        "volume_m3": volume,
        "extents": [float(x) for x in mesh.extents],
        "mass_kg": None if mass_kg is None else float(mass_kg),
        "com": [float(x) for x in com],
        "com_method": com_method,
    }
    return PreparedObject(mesh=mesh, row=row)


def mesh_arrays(mesh: trimesh.Trimesh) -> tuple[np.ndarray, np.ndarray]:
    """The prepared mesh as plain arrays for persisting (e.g. in an npz).

    Returns
    -------
    vertices : float64 (V, 3), m
    faces : int64 (F, 3)
    """
    return (np.array(mesh.vertices, dtype=np.float64, copy=True),
            np.array(mesh.faces, dtype=np.int64, copy=True))


def mesh_from_arrays(vertices: np.ndarray, faces: np.ndarray) -> trimesh.Trimesh:
    """Rebuild a mesh from :func:`mesh_arrays` output, bit-identically (``process=False``)."""
    return trimesh.Trimesh(np.asarray(vertices, dtype=np.float64),
                           np.asarray(faces, dtype=np.int64), process=False)


# -- the stage ---------------------------------------------------------------------------------
def run(entry, files, *, params: ObjectParams):
    """The ``objects`` stage: prepare one mesh file (refused unread beyond ``max_file_mb``)."""
    import pyarrow as pa

    from graspforge import schemas
    from graspforge.stage import UnitOutput

    size_mb = files.sizes["mesh"] / 2**20
    if size_mb > params.max_file_mb:  # refused unread: a multi-GB file costs nothing
        raise BadInput(f"{entry.rel_path} is {size_mb:.0f} MiB, more than objects.max_file_mb="
                       f"{params.max_file_mb:g}: decimate the mesh or raise the limit")
    data = files.read()["mesh"]
    prep = prepare_object(data, entry.file_type, object_id=entry.entry_id, source=entry.source,
                          path=entry.rel_path, units=entry.units, scale=entry.extra_scale,
                          mass_kg=entry.mass_kg, params=params)
    v, f = mesh_arrays(prep.mesh)
    return UnitOutput(table=pa.Table.from_pylist([prep.row], schema=schemas.OBJECTS.schema),
                      arrays={"vertices": v, "faces": f})


def _load(table, arrays) -> trimesh.Trimesh:
    return mesh_from_arrays(arrays["vertices"], arrays["faces"])


def _warm_up() -> None:
    """Touch embree, fcl and the repair path once, so a worker's first unit does not pay for
    library start-up (counted as cluster start, not compute)."""
    import fcl

    from graspforge.stages.common.geometry import cast_first, intersector

    box = trimesh.creation.box(extents=(0.05, 0.05, 0.05))
    cast_first(intersector(box), [[0.0, 0.0, -1.0]], [[0.0, 0.0, 1.0]])
    # an open box: repair, hole filling and body counting import lazily
    open_box = trimesh.Trimesh(box.vertices, box.faces[:-1], process=False)
    data = trimesh.exchange.obj.export_obj(open_box).encode()
    prepare_object(data, "obj", object_id="warm-up", source="", path="", units="m", params=ObjectParams())
    bvh = fcl.BVHModel()
    bvh.beginModel(len(box.vertices), len(box.faces))
    bvh.addSubModel(box.vertices, box.faces)
    bvh.endModel()


def _declare():
    from graspforge.stage import Entry, EntryFiles, Stage

    return Stage("objects", run, per="object", inputs={"entry": Entry(), "files": EntryFiles()},
                 outputs=("objects",), params=ObjectParams, version=1, load=_load, load_cache=48,
                 warm_up=_warm_up,
                 description="parse, repair and measure one mesh file (METHODS A1)")


STAGE = _declare()
