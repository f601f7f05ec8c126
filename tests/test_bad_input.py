"""Bad input at scale: every shared mesh, generated broken files, absurd units, huge meshes and
broken catalogs each end as a committed object, a quarantine row with a specific reason, or a
clear validation error; never a crash of the run."""
from __future__ import annotations

import os
import re
import tracemalloc
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
import trimesh
import yaml

from graspforge.pipeline.catalog import validate_catalog
from graspforge.pipeline.cli import main as cli_main
from graspforge.pipeline.runner import RunOptions, run_pipeline
from graspforge.pipeline.store import Store
from graspforge.stages import BadInput
from graspforge.stages.mesh.objects import ObjectParams, prepare_object

from tests._synthetic import binary_stl as _binary_stl, tiled_spheres as _tiled_spheres
from tests.helpers import SHARED, ycb

MESHES = SHARED / "meshes"
SUFFIXES = {".obj", ".stl", ".ply", ".off", ".glb", ".gltf"}


def _mesh_files(folder: Path) -> list[Path]:
    return [p for p in folder.rglob("*") if p.is_file() and p.suffix.lower() in SUFFIXES]


def _run_objects(catalog: Path, store: Path, scheduler: str):
    """``--only objects``; returns (committed ids, {entry: reason} of the objects stage, result)."""
    r = run_pipeline(catalog, store, RunOptions(scheduler=scheduler, progress=False, only=["objects"]))
    s = Store(store)
    cur = s.current()["datasets"]
    objects = set(s.read_dataset("objects", cur["objects"])["object_id"].to_pylist())
    q = {x["entry"].split("/", 1)[1]: x["reason"]
         for x in s.read_dataset("quarantine", cur["quarantine"]).to_pylist() if x["stage"] == "objects"}
    return objects, q, r


# -- 1. the whole of ../shared/data/meshes ---------------------------------------------------
def test_every_shared_mesh_is_committed_or_quarantined_with_a_specific_reason(tmp_path, cluster2):
    cat = tmp_path / "catalog.yaml"
    cat.write_text(yaml.safe_dump({"root": str(MESHES), "sources": {
        "ycb": {"kind": "meshes", "glob": "ycb/*/textured.obj", "units": "m", "id": "{parent}"},
        # the procedural shapes are unitless: their URDFs scale them by 0.015
        "procedural": {"kind": "meshes", "glob": "procedural/random_urdfs/*/*.obj", "units": "m",
                       "scale": 0.015, "id": "{source}-{stem}"},
        "robosuite": {"kind": "meshes", "glob": "robosuite/**/*", "units": "m", "id": "{source}-{name}"},
        # mostly CAD parts in mm; the metre and inch ones must be refused with a units hint
        "awkward": {"kind": "meshes", "glob": "awkward/*", "units": "mm", "id": "{source}-{name}"},
    }}))
    spec = validate_catalog(cat)
    assert not spec.problems, spec.problems
    files = {d: len(_mesh_files(MESHES / d)) for d in ("ycb", "procedural", "robosuite", "awkward")}
    assert len(spec.meshes) == sum(files.values()) and files["procedural"] == 1000
    objects, q, r = _run_objects(cat, tmp_path / "store", cluster2)
    entries = {e.entry_id for e in spec.meshes}
    assert objects | set(q) == entries and not objects & set(q)
    assert len(objects) + len(q) == sum(files.values())
    # an unforeseen exception is quarantined as "unexpected <Type>: ...": none may be
    assert not [x for x in q.values() if x.startswith("unexpected") or not x.strip()], q
    by_source = Counter((e.source, e.entry_id in objects) for e in spec.meshes)
    assert by_source[("ycb", True)] == 52 and by_source[("robosuite", True)] == 17
    assert by_source[("procedural", True)] >= 990  # with the 0.015 scale nearly all are usable
    for oid in ("awkward-empty.obj", "awkward-points_ascii.ply"):
        assert oid in q
    assert "NaN" in q["procedural-168"]  # a real shape with non-finite vertices
    assert "check the catalog's units" in q["awkward-unit_cube.STL"]  # 1 mm cube: really metres
    summary = Counter(x.split(":")[0].split(" (")[0] if not x.startswith("largest extent") else "extent"
                      for x in q.values())
    print(f"\nshared meshes: {len(entries)} entries, {len(objects)} committed, {len(q)} quarantined "
          f"{dict(summary)}; objects stage {r.manifest['stages']['objects']}")


# -- 2. generated bad files ------------------------------------------------------------------
def _ycb_mesh() -> trimesh.Trimesh:
    m = trimesh.load(ycb("011_banana"), force="mesh", process=False)
    return trimesh.Trimesh(m.vertices, m.faces, process=True)


def _as_bytes(x) -> bytes:
    return x.encode() if isinstance(x, str) else x


def _bad_files() -> dict[str, tuple[bytes, str]]:
    """name -> (bytes, the reason's expected pattern)."""
    m = _ycb_mesh()
    obj = ycb("011_banana").read_bytes()
    stl, ply = m.export(file_type="stl"), m.export(file_type="ply")
    stl_ascii = _as_bytes(m.export(file_type="stl_ascii"))
    rng = np.random.default_rng(0)
    box = trimesh.creation.box(extents=(0.05, 0.05, 0.05))
    nan_box = box.copy()
    nan_box.vertices[3] = [np.nan, 0, 0]
    inf_ply = trimesh.Trimesh(box.vertices * [1, 1, 1], box.faces, process=False)
    inf_ply.vertices[0, 2] = np.inf
    huge_count = b"\0" * 80 + np.uint32(50_000_000).tobytes() + stl[84:84 + 50 * 100]
    ply_header_huge = (b"ply\nformat binary_little_endian 1.0\nelement vertex 3\nproperty float x\n"
                       b"property float y\nproperty float z\nelement face 90000000\n"
                       b"property list uchar int vertex_indices\nend_header\n" + b"\0" * 64)
    return {
        "half.obj": (obj[: len(obj) // 2], r"ends inside a line.*truncated"),
        "half.stl": (stl[: len(stl) // 2], r"not an STL: .* header declares 16384 triangles.*truncated"),
        "half_ascii.stl": (stl_ascii[: len(stl_ascii) // 2], r"facets opened and \d+ closed: truncated"),
        "half.ply": (ply[: len(ply) // 2], r"truncated binary PLY: the header declares 8194 vertex, 16384 face"),
        "garbage.stl": (rng.bytes(5000), r"not an STL"),
        "garbage.obj": (rng.bytes(5000), r"cannot parse the file as OBJ: binary data in a text format"),
        "garbage.ply": (rng.bytes(5000), r"not a PLY file"),
        "garbage.off": (rng.bytes(5000), r"binary data in a text format"),
        "garbage.glb": (rng.bytes(5000), r"not a GLB file"),
        "zero.stl": (b"", r"empty file \(0 bytes\)"),
        "zero.obj": (b"", r"empty file \(0 bytes\)"),
        "nan.stl": (nan_box.export(file_type="stl"), r"vertices with NaN or infinite"),
        "inf.ply": (_as_bytes(inf_ply.export(file_type="ply", encoding="ascii")), r"vertices with NaN or infinite"),
        "nan.obj": (b"v 0 0 0\nv 0.1 0 0\nv 0 nan 0\nv 0 0 inf\nf 1 2 3\nf 1 3 4\n", r"2 vertices with NaN"),
        "huge_count.stl": (huge_count, r"header declares 50000000 triangles"),
        "huge_header.ply": (ply_header_huge, r"90000000 faces \(PLY header\), more than max_faces"),
    }


def test_generated_bad_files_are_quarantined_and_good_ones_committed(tmp_path, cluster2):
    root = tmp_path / "cat"
    (root / "bad").mkdir(parents=True)
    (root / "good").mkdir()
    (root / "mm").mkdir()
    expected = _bad_files()
    for name, (data, _) in expected.items():
        (root / "bad" / name).write_bytes(data)
    # a real mesh of 2.1 M faces (105 MB binary STL): refused from its header, before parsing
    (root / "bad" / "millions.stl").write_bytes(_binary_stl(_tiled_spheres(2_100_000)))
    expected["millions.stl"] = (b"", r"2100000 faces \(binary STL header\), more than max_faces=2000000")
    # absurd units: a 120 m and a 0.1 mm object declared in metres
    (root / "bad" / "120m.stl").write_bytes(trimesh.creation.box(extents=(120, 50, 30)).export(file_type="stl"))
    expected["120m.stl"] = (b"", r"largest extent 120 m after converting from m.*as mm: 0\.12 m")
    (root / "bad" / "tiny.stl").write_bytes(trimesh.creation.box(extents=(1e-4, 5e-5, 5e-5)).export(file_type="stl"))
    expected["tiny.stl"] = (b"", r"largest extent 0\.0001 m.*no units give a graspable size")
    good = {"banana.obj": ycb("011_banana").read_bytes(),
            "box.ply": trimesh.creation.box(extents=(0.05, 0.04, 0.1)).export(file_type="ply"),
            "ball.off": _as_bytes(trimesh.creation.icosphere(3, radius=0.03).export(file_type="off"))}
    for name, data in good.items():
        (root / "good" / name).write_bytes(data)
    # the same file declared in mm where it is mm: committed
    (root / "mm" / "box_mm.stl").write_bytes(trimesh.creation.box(extents=(40, 60, 100)).export(file_type="stl"))
    (root / "catalog.yaml").write_text(yaml.safe_dump({"sources": {
        "bad": {"kind": "meshes", "glob": "bad/*", "units": "m", "id": "{name}"},
        "good": {"kind": "meshes", "glob": "good/*", "units": "m", "id": "{name}"},
        "mm": {"kind": "meshes", "glob": "mm/*", "units": "mm", "id": "{name}"}}}))
    objects, q, _ = _run_objects(root / "catalog.yaml", tmp_path / "store", cluster2)
    assert objects == {*good, "box_mm.stl"}
    assert set(q) == set(expected)
    for name, (_, pattern) in expected.items():
        assert re.search(pattern, q[name]), (name, q[name])


@pytest.mark.parametrize("file_type, how", [
    ("stl", "binary STL header"), ("stl_ascii", "ASCII STL facets"), ("ply", "PLY header"),
    ("off", "OFF header"), ("obj", "OBJ face lines")])
def test_too_many_faces_refused_before_parsing(file_type, how):
    m = trimesh.creation.icosphere(3, radius=0.05)  # 1280 faces
    data = _as_bytes(m.export(file_type=file_type))
    with pytest.raises(BadInput, match=rf"1280 faces \({how}\), more than max_faces=1000"):
        prepare_object(data, "stl" if file_type == "stl_ascii" else file_type, object_id="o",
                       source="s", path="p", units="m", params=ObjectParams(max_faces=1000))


def test_refusing_millions_of_faces_costs_no_memory_beyond_the_bytes():
    data = _binary_stl(_tiled_spheres(2_100_000))  # 105 MB
    tracemalloc.start()  # numpy reports its buffers to tracemalloc
    try:
        with pytest.raises(BadInput, match="max_faces"):
            prepare_object(data, "stl", object_id="o", source="s", path="p", units="m")
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < 1_000_000, peak  # the header is read, nothing is parsed


def test_absurd_units_reason_names_the_units_that_fit():
    box = trimesh.creation.box(extents=(120.0, 40.0, 20.0)).export(file_type="stl")
    with pytest.raises(BadInput, match=r"largest extent 120 m after converting from m: outside the "
                                       r"graspable range \[0\.005, 3\] m.*as mm: 0\.12 m"):
        prepare_object(box, "stl", object_id="o", source="s", path="p", units="m")
    # a unitless procedural shape: the scale is part of the conversion and of the reason
    big = trimesh.creation.box(extents=(300.0, 40.0, 20.0)).export(file_type="stl")
    with pytest.raises(BadInput, match=r"largest extent 4\.5 m after converting from m and scale "
                                       r"0\.015.*as cm: 0\.045 m; as in: 0\.1143 m"):
        prepare_object(big, "stl", object_id="o", source="s", path="p", units="m", scale=0.015)
    # the bounds are parameters, checked like any other
    with pytest.raises(ValueError, match="min_extent_m"):
        ObjectParams(min_extent_m=2.0, max_extent_m=1.0)
    with pytest.raises(ValueError, match="max_faces"):
        ObjectParams(max_faces="many")


# -- 3. catalogs -----------------------------------------------------------------------------
def _problems(folder: Path, cat: dict | str) -> list[str]:
    p = folder / "catalog.yaml"
    p.write_text(cat if isinstance(cat, str) else yaml.safe_dump(cat))
    return [str(x) for x in validate_catalog(p).problems]


def _tri(path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("v 0 0 0\nv 0.1 0 0\nv 0 0.1 0\nf 1 2 3\n")


def test_catalog_paths_cannot_leave_the_root(tmp_path):
    inner = tmp_path / "root"
    _tri(inner / "m" / "a.obj")
    _tri(tmp_path / "outside" / "b.obj")
    src = {"kind": "meshes", "units": "m"}
    # via .., refused before globbing (no walk of the parent folders)
    assert any("leaves the catalog root" in q for q in _problems(inner, {"sources": {"s": {**src, "glob": "../outside/*.obj"}}}))
    assert any("leaves the catalog root" in q for q in _problems(inner, {"sources": {"s": {**src, "glob": "../../../**/*.obj"}}}))
    # via an absolute path
    assert any("is absolute" in q for q in _problems(inner, {"sources": {"s": {**src, "glob": str(tmp_path / "outside" / "*.obj")}}}))
    # via a symlinked folder inside the root
    os.symlink(tmp_path / "outside", inner / "link")
    assert any("leaves the catalog root" in q for q in _problems(inner, {"sources": {"s": {**src, "glob": "link/*.obj"}}}))
    os.symlink(tmp_path / "outside" / "b.obj", inner / "m" / "b.obj")  # a symlinked file
    assert any("resolves outside the catalog root" in q for q in _problems(inner, {"sources": {"s": {**src, "glob": "m/*.obj"}}}))
    # a string is not a yes: allow_outside_root must be a boolean
    probs = _problems(inner, {"allow_outside_root": "no", "sources": {"s": {**src, "glob": "../outside/*.obj"}}})
    assert any("allow_outside_root: must be true or false" in q for q in probs)
    assert any("leaves the catalog root" in q for q in probs)
    # allowed when the catalog says so
    assert not _problems(inner, {"allow_outside_root": True, "sources": {"s": {**src, "glob": "../outside/*.obj"}}})


def test_malformed_catalogs_give_clear_errors(tmp_path):
    assert "not valid YAML" in _problems(tmp_path, "sources: {a: [1, 2\n")[0]
    assert "not valid YAML" in _problems(tmp_path, "sources:\n  a: {kind: meshes}\n\tb: 1\n")[0]  # tab
    dup = "sources:\n  s: {kind: meshes, glob: '*.obj', units: m}\n  s: {kind: meshes, glob: '*.stl', units: m}\n"
    probs = _problems(tmp_path, dup)
    assert "duplicate key 's'" in probs[0] and "line 3" in probs[0]
    (tmp_path / "bin.yaml").write_bytes(b"\xff\xfe\x00garbage")
    assert validate_catalog(tmp_path / "bin.yaml").problems
    assert "YAML mapping" in _problems(tmp_path, "42\n")[0]


def test_wrong_types_are_all_listed_and_validate_exits_2(tmp_path, capsys):
    _tri(tmp_path / "a.obj")
    cat = {"root": ".", "params": {"objects": {"max_faces": "many"}, "grasps": {"n_grasps": 5, "bogus": 1},
                                   "teleport": {"x": 1}},
           "sources": {
               "strscale": {"kind": "meshes", "glob": "*.obj", "units": "m", "scale": "0.015"},
               "several": {"kind": "meshes", "glob": "*.obj", "units": "furlong", "scale": -1,
                           "id": 5, "sample_grasps": "no"},
               "infscale": {"kind": "meshes", "glob": "*.obj", "units": "m", "scale": float("inf"), "id": "i{stem}"},
               "cap": {"kind": "captures", "format": "png", "depth": "*.png", "color": "{dir}/{stem}.jpg",
                       "depth_units_per_meter": "5000"},
               "cap2": {"kind": "captures", "format": "npz", "glob": "*.npz", "cam_to_base": ["a", "b"]}}}
    probs = _problems(tmp_path, cat)
    for expect in ["sources.strscale: scale must be a positive finite number; got '0.015' (a string",
                   "sources.several: units must be one of", "sources.several: scale must be a positive",
                   "sources.several: id template 5", "sources.several: sample_grasps must be true or false",
                   "sources.infscale: scale must be a positive finite number; got inf",
                   "sources.cap: depth_units_per_meter must be a positive number; got '5000'",
                   "sources.cap2: cam_to_base is 16 numbers",
                   "params.objects: max_faces must be a positive integer; got 'many'",
                   "params.grasps: unknown parameter(s) bogus", "params.teleport: no stage of that name"]:
        assert any(expect in q for q in probs), (expect, probs)
    assert cli_main(["catalog", "validate", str(tmp_path / "catalog.yaml")]) == 2
    out = capsys.readouterr().out
    assert f"{len(probs)} problem(s)" in out and "params.objects" in out and "sources.several" in out


def test_a_file_over_max_file_mb_is_refused_unread(tmp_path, cluster2):
    root = tmp_path / "cat"
    (root / "m").mkdir(parents=True)
    big = _binary_stl(_tiled_spheres(40_000))  # ≈ 2 MB
    (root / "m" / "big.stl").write_bytes(big)
    (root / "m" / "banana.obj").write_bytes(ycb("011_banana").read_bytes())  # ≈ 0.6 MB
    (root / "catalog.yaml").write_text(yaml.safe_dump({
        "sources": {"m": {"kind": "meshes", "glob": "m/*", "units": "m", "id": "{name}"}},
        "params": {"objects": {"max_file_mb": 1.5}}}))
    objects, q, _ = _run_objects(root / "catalog.yaml", tmp_path / "store", cluster2)
    assert objects == {"banana.obj"}
    size_mb = len(big) / 2**20
    assert re.fullmatch(rf"m/big\.stl is {size_mb:.0f} MiB, more than objects\.max_file_mb=1\.5: .*", q["big.stl"]), q
