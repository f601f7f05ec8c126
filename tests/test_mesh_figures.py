"""The report's mesh-half pictures (report/mesh_figures.py): the orthographic ray-cast renderer
against analytic shapes whose silhouettes and shading are known, the projection of known points,
the jaw segments, the fixed grasp sample, and the section of a small real run (a small box with
grasps, a 20 cm cube with none, a sphere), with and without a ``grasp_sim`` dataset."""
from __future__ import annotations

import base64
import json
import math
import re

import numpy as np
import pandas as pd
import pyarrow as pa
import pytest
import trimesh

from graspforge import schemas
from graspforge.pipeline.runner import RunOptions, run_pipeline
from graspforge.pipeline.store import Store
from graspforge.report.html import build_report
from graspforge.report.mesh_figures import (AMBIENT, LIGHT_FROM, MAX_TILES, VIEW_FROM, fit_camera,
                                            grasp_sample, jaw_segments, occluded, render)
from tests.helpers import write_catalog
from tests.browser import render_in_chromium
from tests.test_report import _assert_offline, _figures, _rendered

BOX = (0.04, 0.06, 0.10)


def _section(text: str) -> str:
    m = re.search(r'<section id="objects">(.*?)</section>', text, flags=re.S)
    assert m, "no objects section"
    return m.group(1)


# --- the renderer ------------------------------------------------------------------------------

def test_sphere_silhouette_has_the_area_of_a_disc():
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=0.05)
    cam = fit_camera(sphere.vertices, size_px=200)
    r = render(sphere, cam)
    area = r.mask.sum() * cam.pixel_m ** 2
    assert area == pytest.approx(math.pi * 0.05 ** 2, rel=0.02)
    # the disc is centred: the image centre looks at the sphere's centre
    ii, jj = np.nonzero(r.mask)
    assert ii.mean() == pytest.approx(99.5, abs=0.5) and jj.mean() == pytest.approx(99.5, abs=0.5)
    assert not r.mask[0].any() and not r.mask[:, 0].any()  # the margin


def test_box_silhouette_has_its_analytic_projected_area():
    box = trimesh.creation.box(extents=BOX)
    cam = fit_camera(box.vertices, size_px=200)
    r = render(box, cam)
    a, b, c = BOX
    d = np.abs(VIEW_FROM)
    expected = d[0] * b * c + d[1] * a * c + d[2] * a * b  # orthographic: |d_i| times face i's area
    assert r.mask.sum() * cam.pixel_m ** 2 == pytest.approx(expected, rel=0.02)


def test_the_face_facing_the_light_is_the_brightest_and_shading_is_lambert():
    box = trimesh.creation.box(extents=BOX)
    cam = fit_camera(box.vertices, size_px=160)
    r = render(box, cam)
    normals = box.face_normals[r.tri[r.mask]]
    lam = AMBIENT + (1 - AMBIENT) * np.clip(normals @ LIGHT_FROM, 0, 1)
    np.testing.assert_allclose(r.shade[r.mask], lam, atol=1e-9)
    seen = np.unique(np.round(normals, 6), axis=0)
    assert len(seen) == 3  # a 3/4 view shows three faces of a box
    brightest = normals[np.argmax(r.shade[r.mask])]
    assert np.allclose(brightest, seen[np.argmax(seen @ LIGHT_FROM)])
    assert np.isnan(r.shade[~r.mask]).all() and np.isnan(r.depth[~r.mask]).all()
    # lit head-on, a face seen straight on is uniformly at full brightness
    top = fit_camera(box.vertices, view_from=(0, 0, 1), up=(0, 1, 0), size_px=64)
    rt = render(box, top, light_from=(0, 0, 1))
    assert rt.mask.any() and np.allclose(rt.shade[rt.mask], 1.0)


def test_a_known_point_projects_onto_the_expected_pixel():
    box = trimesh.creation.box(extents=BOX)
    cam = fit_camera(box.vertices, size_px=200)
    x, y, z = cam.project([cam.center + 10 * cam.pixel_m * cam.right + 5 * cam.pixel_m * cam.up])[0]
    assert (x, y, z) == pytest.approx((99.5 + 10, 99.5 - 5, 0.0), abs=1e-9)
    # the middle of the top face (+z, facing up and toward the camera) is seen where it projects
    p = np.array([0.0, 0.0, BOX[2] / 2])
    x, y, z = cam.project([p])[0]
    i, j = int(round(y)), int(round(x))
    assert r_tri_normal(box, cam, i, j) == pytest.approx((0, 0, 1))
    r = render(box, cam)
    assert r.depth[i, j] == pytest.approx(z, abs=2 * cam.pixel_m)
    # a point on the far side is hidden, one on the near surface is not
    assert occluded(cam, r, [[0.0, 0.0, -BOX[2] / 2], p]).tolist() == [True, False]


def r_tri_normal(mesh, cam, i, j):
    r = render(mesh, cam)
    assert r.tri[i, j] >= 0
    return tuple(mesh.face_normals[r.tri[i, j]])


def test_jaw_segments_join_the_contacts_with_a_tick_across_each():
    box = trimesh.creation.box(extents=BOX)
    cam = fit_camera(box.vertices, size_px=200)
    c1 = np.array([[0.0, -0.03, 0.0], [0.0, 0.0, 0.0]])
    c2 = np.array([[0.0, 0.03, 0.0], [0.0, 0.0, 0.0]])  # the second grasp has no length on screen
    segs = jaw_segments(cam, c1, c2, tick_px=4.0)
    assert segs.shape == (2, 3, 2, 2)
    np.testing.assert_allclose(segs[0, 0], cam.project(np.stack([c1[0], c2[0]]))[:, :2])
    axis = segs[0, 0, 1] - segs[0, 0, 0]
    for k, contact in ((1, segs[0, 0, 0]), (2, segs[0, 0, 1])):
        tick = segs[0, k, 1] - segs[0, k, 0]
        assert np.linalg.norm(tick) == pytest.approx(8.0)
        assert abs(tick @ axis) < 1e-9
        np.testing.assert_allclose(segs[0, k].mean(axis=0), contact)
    assert np.isfinite(segs[1]).all()


def test_the_grasp_sample_is_fixed_and_independent_of_row_order():
    rng = np.random.default_rng(3)
    df = pd.DataFrame({"object_id": np.repeat(["b", "a", "c"], [100, 30, 60]),
                       "grasp_id": rng.integers(0, 2**62, 190)})
    s1 = grasp_sample(df, per_object=40)
    s2 = grasp_sample(df.sample(frac=1.0, random_state=11), per_object=40)
    pd.testing.assert_frame_equal(s1, s2)
    assert s1["object_id"].value_counts().to_dict() == {"a": 30, "b": 40, "c": 40}
    for oid, g in s1.groupby("object_id"):
        assert g["grasp_id"].tolist() == sorted(df[df["object_id"] == oid]["grasp_id"])[:40]


# --- the section of a real run -------------------------------------------------------------------

@pytest.fixture(scope="module")
def real(tmp_path_factory, cluster1):
    folder = tmp_path_factory.mktemp("mesh_figures")
    shapes = {"box_small": trimesh.creation.box(extents=(0.04, 0.05, 0.06)),
              "box_wide": trimesh.creation.box(extents=(0.2, 0.2, 0.2)),
              "ball": trimesh.creation.icosphere(subdivisions=3, radius=0.03)}
    files = {}
    for name, mesh in shapes.items():
        files[name] = folder / f"{name}.obj"
        mesh.export(files[name])
    cat = write_catalog(folder / "cat", files, params={"grasps": {"n_grasps": 30, "max_rounds": 2}})
    root = folder / "store"
    res = run_pipeline(cat, root, RunOptions(scheduler=cluster1, progress=False,
                                             only=["grasp_coverage", "robustness"]))
    assert res.committed and not res.quarantined
    path = build_report(root, out=folder / "report.html")
    return root, res, path.read_text(), path


def test_a_real_run_has_the_section_with_its_picture_and_the_no_grasp_table(real):
    root, res, text, _ = real
    assert '<a href="#objects">2. Objects and their grasps</a>' in text
    assert text.index('<section id="summary">') < text.index('<section id="objects">')
    sec = _section(text)
    assert 'class="section-error"' not in text
    assert _figures(sec) == ["mesh_objects"]
    png = base64.b64decode(re.search(r'base64,([^"]+)"', sec).group(1))
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) < 150_000
    assert "All 3 are drawn." in sec
    for oid in ("ball", "box_small", "box_wide"):
        assert oid in sec
    assert "viridis" in sec and "from the direction" in sec and "No grasp_sim dataset" in sec
    table = re.search(r'<div id="objects-without-grasps">(.*?)</div></div>', sec, flags=re.S).group(1)
    rows = re.findall(r"<tr><td>([^<]+)</td><td>[^<]*</td><td>([^<]+)</td>", table)
    assert ("box_wide", "none") in rows
    assert "wider than the gripper&#x27;s opening" in table or "wider than the gripper's opening" in table
    _assert_offline(text)


def test_the_picture_decodes_in_chromium_without_console_messages(real):
    dom, console = render_in_chromium(real[3])
    assert console == [], console
    loaded, total = _rendered(dom)
    assert loaded == total == len(_figures(real[2]))


def test_simulated_outcomes_mark_the_grasps_when_the_run_has_grasp_sim(real):
    """A run with a ``grasp_sim`` dataset (columns as the physics stage writes them): the tiles'
    titles count the successes and the caption says what the marks mean."""
    root, res, _, _ = real
    store = Store(root)
    g = pa.concat_tables([store.read_dataset("grasps", res.manifest["outputs"]["grasps"],
                                             columns=["grasp_id", "object_id"])])
    n = g.num_rows
    success = [i % 3 != 0 for i in range(n)]
    from graspforge.schemas import GRASP_SIM
    schema = GRASP_SIM.schema
    given = {"grasp_id": g["grasp_id"], "object_id": g["object_id"], "origin": ["antipodal"] * n,
             "success": success, "failure_mode": ["none" if s else "slipped" for s in success]}
    # the physics stage's other columns (displacements, mass, …): zeros of their type
    cols = {f.name: given.get(f.name, pa.array([0] * n).cast(f.type)) for f in schema}
    sim = pa.table(cols, schema=schema)
    info = store.commit_table("grasp_sim", GRASP_SIM.major, "synthetic-0001", [sim], schema)
    manifest = json.loads(json.dumps(res.manifest))
    manifest["outputs"]["grasp_sim"] = info
    manifest["run_id"] = "20990101T000000-1-sim0"
    store.write_manifest(manifest["run_id"], manifest)
    text = build_report(root, manifest["run_id"], out=root.parent / "sim.html").read_text()
    sec = _section(text)
    assert 'class="section-error"' not in text and _figures(sec) == ["mesh_objects"]
    assert "simulated outcome (grasp_sim)" in sec and "No grasp_sim" not in sec


def test_a_big_catalog_draws_the_first_tiles_and_says_how_many_are_left_out(tmp_path):
    """Objects without a cached mesh (a synthetic store) still get a tile saying so."""
    store = Store(tmp_path / "store")
    n = MAX_TILES + 6
    rows = {f.name: [None] * n for f in schemas.OBJECTS.schema}
    rows.update(object_id=[f"obj{i:03d}" for i in range(n)], source=["s"] * n)
    table = pa.table(rows, schema=schemas.OBJECTS.schema)
    outputs = {"objects": store.commit_table("objects", schemas.OBJECTS.major, "synthetic-0001", [table],
                                             schemas.OBJECTS.schema)}
    store.write_manifest("r1", {"run_id": "r1", "outputs": outputs, "stages": {}, "committed": True})
    store.write_current({"format": 1, "committed_by": "r1", "datasets": outputs})
    sec = _section(build_report(tmp_path / "store").read_text())
    assert f"The first {MAX_TILES} by object_id are drawn; 6 are left out" in sec
    assert "No <code>grasp_coverage</code> dataset" in sec and sec.count("<tr><td>obj") == n
    assert _figures(sec) == ["mesh_objects"]
