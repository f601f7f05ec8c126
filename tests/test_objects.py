"""Object preparation: units, measurements, repairs, quarantine reasons."""
import hashlib
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest
import trimesh

from graspforge.schemas import OBJECTS
from graspforge.stages import BadInput
from graspforge.stages.mesh.objects import ObjectParams, mesh_arrays, mesh_from_arrays, prepare_object

from tests.helpers import AWKWARD, YCB

DATA = YCB.parent


def _stl(mesh: trimesh.Trimesh) -> bytes:
    return mesh.export(file_type="stl")


def _prep(data, file_type="stl", units="m", **kw):
    return prepare_object(data, file_type, object_id="o", source="s", path="p", units=units,
                          params=kw.pop("params", ObjectParams()), **kw)


def test_box_in_mm_becomes_metres_with_exact_volume_and_com():
    box = trimesh.creation.box(extents=(40.0, 60.0, 100.0))
    box.apply_translation((10.0, -5.0, 20.0))
    data = _stl(box)
    o = _prep(data, units="mm", mass_kg=0.25)
    r = o.row
    assert set(r) == set(OBJECTS.schema.names)
    pa.Table.from_pylist([r], schema=OBJECTS.schema)  # row fits the schema
    assert r["scale"] == pytest.approx(0.001)
    assert np.allclose(r["extents"], [0.04, 0.06, 0.1], atol=1e-9)
    assert r["watertight"] and r["com_method"] == "volume"
    assert r["volume_m3"] == pytest.approx(0.04 * 0.06 * 0.1, rel=1e-9)
    assert r["area_m2"] == pytest.approx(2 * (0.04 * 0.06 + 0.04 * 0.1 + 0.06 * 0.1), rel=1e-9)
    assert np.allclose(r["com"], [0.01, -0.005, 0.02], atol=1e-12)
    assert r["mass_kg"] == 0.25 and r["n_bodies"] == 1
    assert r["fingerprint"] == hashlib.sha256(data).hexdigest()
    assert r["n_faces"] == 12 and r["n_vertices"] == 8  # STL's split vertices were merged


def test_inverted_box_is_fixed():
    box = trimesh.creation.box(extents=(0.05, 0.05, 0.05))
    box.invert()
    o = _prep(_stl(box))
    assert "fix_normals" in o.row["repairs"]
    assert o.row["volume_m3"] == pytest.approx(0.05**3, rel=1e-6)  # STL stores float32


def _open_box() -> trimesh.Trimesh:
    box = trimesh.creation.box(extents=(0.05, 0.06, 0.07))
    top = np.flatnonzero(box.face_normals[:, 2] > 0.5)  # the two triangles of the +z face
    keep = np.ones(len(box.faces), bool)
    keep[top] = False
    return trimesh.Trimesh(box.vertices, box.faces[keep], process=False)


def test_open_mesh_kept_as_surface():
    o = _prep(_stl(_open_box()), params=ObjectParams(fill_holes=False))
    r = o.row
    assert r["watertight"] is False and r["com_method"] == "surface" and r["volume_m3"] is None
    # area-weighted centroid of the 5 remaining faces: only z moves, toward the bottom
    areas = np.array([0.05 * 0.06, 2 * 0.05 * 0.07, 2 * 0.06 * 0.07])
    zs = np.array([-0.035, 0.0, 0.0])
    assert np.allclose(r["com"], [0, 0, (areas * zs).sum() / areas.sum()], atol=1e-8)


def test_open_mesh_repaired_by_fill_holes():
    r = _prep(_stl(_open_box())).row
    assert r["watertight"] and "fill_holes" in r["repairs"]
    assert r["volume_m3"] == pytest.approx(0.05 * 0.06 * 0.07, rel=1e-9)


def test_mesh_arrays_roundtrip_bit_identical():
    o = _prep(_stl(trimesh.creation.icosphere(2, radius=0.03)))
    v, f = mesh_arrays(o.mesh)
    m2 = mesh_from_arrays(v, f)
    assert np.array_equal(m2.vertices, o.mesh.vertices) and np.array_equal(m2.faces, o.mesh.faces)
    assert np.array_equal(m2.face_normals, o.mesh.face_normals)


def test_real_ycb_mesh_loads_watertight():
    p = DATA / "ycb" / "003_cracker_box" / "textured.obj"
    r = _prep(p.read_bytes(), "obj").row
    assert r["watertight"] and r["n_bodies"] == 1 and r["com_method"] == "volume"
    assert 0.1 < max(r["extents"]) < 0.3


@pytest.mark.parametrize("data, file_type, units, match", [
    (b"", "stl", "m", "empty file"),
    ((DATA / "awkward" / "points_ascii.ply").read_bytes(), "ply", "m", "points only"),
    (b"v 0 0 0\nv 0.1 0 0\nv nan 0.1 0\nv 0 0 0.1\nf 1 2 3\nf 1 2 4\n", "obj", "m", "NaN"),
    (b"v 0 0 0\nv 0.1 0 0\nv 0.2 0 0\nf 1 2 3\n", "obj", "m", "zero surface area"),
    (b"v 0 0 0\nv 0.1 0 0\nv 0 0.1 0\nf 1 2 3\n", "obj", "furlongs", "unknown units"),
    (b"solid x\n this is not an stl \x00\x01", "stl", "m", "cannot parse|no geometry"),
])
def test_quarantine_reasons(data, file_type, units, match):
    with pytest.raises(BadInput, match=match):
        _prep(data, file_type, units=units)


def test_absurd_units_give_extent_reason():
    box = trimesh.creation.box(extents=(0.4, 0.2, 0.1))  # authored in metres, declared mm
    with pytest.raises(BadInput, match=r"largest extent 0\.0004 m after converting from mm"):
        _prep(_stl(box), units="mm")
    big = trimesh.creation.box(extents=(40.0, 20.0, 10.0))  # mm declared as m: 40 m
    with pytest.raises(BadInput, match="check the catalog's units"):
        _prep(_stl(big), units="m")


def test_too_many_faces_refused():
    with pytest.raises(BadInput, match="max_faces"):
        _prep(_stl(trimesh.creation.icosphere(3, radius=0.05)), params=ObjectParams(max_faces=100))


def test_plain_obj_fast_path_matches_trimesh_reader():
    """The vectorised OBJ reader gives trimesh's geometry (an independent reader) on real
    scans, and declines anything that is not a plain triangle OBJ."""
    import glob
    import io

    from graspforge.stages.mesh.obj_format import parse_plain_obj
    from graspforge.stages.mesh.objects import _geometry_only

    paths = sorted(glob.glob(str(YCB / "*" / "textured.obj")))[:8]
    for p in paths:
        data = Path(p).read_bytes()
        fast = parse_plain_obj(data)
        assert fast is not None, p
        raw = trimesh.load(io.BytesIO(data), file_type="obj", process=False, skip_materials=True)
        a = trimesh.Trimesh(*fast, process=True)
        b = trimesh.Trimesh(*_geometry_only(raw), process=True)
        assert len(a.faces) == len(b.faces) and a.area == pytest.approx(b.area, rel=1e-12)
        np.testing.assert_array_equal(np.sort(a.triangles.reshape(-1, 9), axis=0),
                                      np.sort(b.triangles.reshape(-1, 9), axis=0))
    for name in ("polygonfaces.obj", "negative_indices.obj", "nancolor.obj", "empty.obj"):
        assert parse_plain_obj((AWKWARD / name).read_bytes()) is None, name
