"""Catalog parsing and validation: every problem is found and said clearly."""
from __future__ import annotations

import os
from pathlib import Path

import pytest
import yaml

from graspforge.pipeline.catalog import Catalog, CatalogError, read_catalog, validate_catalog

from tests.helpers import BUNDLED, REPO, write_catalog, ycb


def _write(folder: Path, cat: dict) -> Path:
    p = folder / "catalog.yaml"
    p.write_text(yaml.safe_dump(cat))
    return p


def test_bundled_sample_catalog_resolves_ids_units_and_masses():
    spec = read_catalog(BUNDLED / "sample.yaml")
    ids = [e.entry_id for e in spec.meshes]
    assert "011_banana" in ids and len(ids) == len(set(ids)) >= 5
    banana = spec.entries_by_id()["011_banana"]
    masses = dict(line.split(",") for line in (BUNDLED / "meshes/ycb/masses.csv").read_text().split()[1:])
    assert banana.mass_kg == pytest.approx(float(masses["011_banana"]))
    assert banana.scale == 1.0 and banana.rel_path == "meshes/ycb/011_banana/model.obj"
    assert spec.gripper["max_opening_m"] > 0


def test_units_become_metres_per_file_unit(tmp_path):
    for units, factor in {"mm": 0.001, "cm": 0.01, "in": 0.0254, "m": 1.0}.items():
        p = write_catalog(tmp_path / units, {"a": ycb("011_banana")}, units=units)
        assert read_catalog(p).meshes[0].scale == pytest.approx(factor)


def test_escaping_the_root_is_refused(tmp_path):
    inner = tmp_path / "cat"
    inner.mkdir()
    (tmp_path / "outside.obj").write_text("v 0 0 0\n")
    p = _write(inner, {"sources": {"x": {"kind": "meshes", "glob": "../*.obj", "units": "m"}}})
    problems = validate_catalog(p).problems
    assert any("outside the catalog root" in str(q) or "leaves the catalog root" in str(q) for q in problems)
    # a symlink inside the root that points out of it is refused too
    (inner / "m").mkdir()
    os.symlink(tmp_path / "outside.obj", inner / "m" / "link.obj")
    p = _write(inner, {"sources": {"x": {"kind": "meshes", "glob": "m/*.obj", "units": "m"}}})
    assert any("outside the catalog root" in str(q) for q in validate_catalog(p).problems)
    # masses path escaping the root
    p = _write(inner, {"sources": {"x": {"kind": "meshes", "glob": "m/*.obj", "units": "m",
                                         "masses": "../../etc/passwd"}}})
    assert any("leaves the catalog root" in str(q) for q in validate_catalog(p).problems)
    # a gripper spec outside the catalog's folder and root
    p = _write(inner, {"gripper": "../../g.yaml",
                       "sources": {"x": {"kind": "meshes", "glob": "m/*.obj", "units": "m"}}})
    assert any("gripper" in str(q) and "leaves" in str(q) for q in validate_catalog(p).problems)


@pytest.mark.parametrize("cfg, expect", [
    ({"kind": "meshes", "glob": "*.obj", "units": "furlong"}, "units must be one of"),
    ({"kind": "meshes", "glob": "nothing/*.obj", "units": "m"}, "matches no file"),
    ({"kind": "meshes", "units": "m"}, "glob is required"),
    ({"kind": "meshes", "glob": "*.obj", "units": "m", "id": "{colour}"}, "id template"),
    ({"kind": "meshes", "glob": "*.obj", "units": "m", "colour": "red"}, "unknown key 'colour'"),
    ({"kind": "meshes", "glob": "*.obj", "units": "m", "scale": -1}, "scale must be a positive"),
    ({"kind": "teleport"}, "kind must be one of"),
    ({"kind": "grasps", "path": "missing.parquet"}, "does not exist"),
])
def test_each_bad_source_gets_a_reason(tmp_path, cfg, expect):
    (tmp_path / "a.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    p = _write(tmp_path, {"sources": {"s": cfg}})
    problems = [str(q) for q in validate_catalog(p).problems]
    assert any(expect in q for q in problems), problems
    with pytest.raises(CatalogError):
        read_catalog(p)


def test_malformed_yaml_and_non_mapping(tmp_path):
    p = tmp_path / "bad.yaml"
    p.write_text("sources: [unclosed\n")
    assert "not valid YAML" in str(validate_catalog(p).problems[0])
    p.write_text("- just\n- a list\n")
    assert "YAML mapping" in str(validate_catalog(p).problems[0])
    p.write_text("!!python/object/apply:os.system ['echo pwned']\n")  # safe_load refuses tags
    assert validate_catalog(p).problems


def test_duplicate_ids_are_refused(tmp_path):
    for sub in ("a", "b"):
        (tmp_path / sub).mkdir()
        (tmp_path / sub / "same.obj").write_text("v 0 0 0\n")
    p = _write(tmp_path, {"sources": {"s": {"kind": "meshes", "glob": "*/same.obj", "units": "m",
                                            "id": "{stem}"}}})
    assert any("also comes from" in str(q) for q in validate_catalog(p).problems)


def test_bad_masses_file(tmp_path):
    (tmp_path / "a.obj").write_text("v 0 0 0\n")
    (tmp_path / "m.csv").write_text("object,mass_kg\na,heavy\n")
    p = _write(tmp_path, {"sources": {"s": {"kind": "meshes", "glob": "*.obj", "units": "m", "masses": "m.csv"}}})
    assert any("not a number" in str(q) for q in validate_catalog(p).problems)


def test_catalog_api_lists_and_describes_sources():
    cat = Catalog(BUNDLED / "sample.yaml")
    assert "ycb" in cat.list()
    d = cat.describe("ycb")
    assert d["kind"] == "meshes" and d["entries"] == len(read_catalog(BUNDLED / "sample.yaml").meshes)
    entries = cat.load("ycb")
    assert "011_banana" in entries.column("entry_id").to_pylist()
    with pytest.raises(KeyError, match="neither"):
        cat.describe("nope")


# --------------------------------------------------------------------------- capture sources:
# npy, workspace, masks (real frames copied into tmp_path)

import shutil  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402

import numpy as np  # noqa: E402
from PIL import Image  # noqa: E402

from graspforge.hashing import digest, sha256_file  # noqa: E402
from graspforge.pipeline.execute import EntryFiles  # noqa: E402
from graspforge.pipeline.params import build_params  # noqa: E402
from graspforge.stages.scene import frames  # noqa: E402
from tests.helpers import SHARED  # noqa: E402

GN = SHARED / "captures" / "graspnet_example"
RS = SHARED / "captures" / "realsense_tabletop"
_T = [1, 0, 0, 0, 0, -1, 0, 0, 0, 0, -1, 0.8, 0, 0, 0, 1]  # looking down from 0.8 m


def _capture_tree(root: Path) -> None:
    """GraspNet's frame under gn/scene0/, a RealSense frame as npy files and as an npz."""
    (root / "gn" / "scene0").mkdir(parents=True)
    for f in ("color.png", "depth.png", "workspace_mask.png", "CAMERA.json"):
        shutil.copyfile(GN / f, root / "gn" / ("scene0" if f != "CAMERA.json" else "") / f)
    (root / "bins").mkdir()
    with np.load(RS / "npz" / "cheezit.npz") as z:
        np.save(root / "bins" / "depth_0.npy", z["depth"])
        Image.fromarray(z["image"]).save(root / "bins" / "color_0.png")
        seg = np.zeros(z["depth"].shape, np.uint8)
    seg[100:180, 200:300] = 255
    seg[300:400, 400:500] = 255
    Image.fromarray(seg).save(root / "bins" / "segmask_0.png")
    (root / "rs").mkdir()
    shutil.copyfile(RS / "npz" / "cheezit.npz", root / "rs" / "cheezit.npz")


def _sources() -> dict:
    return {
        "gn": {"kind": "captures", "format": "png", "depth": "gn/*/depth.png",
               "color": "{dir}/color.png", "camera": "gn/CAMERA.json",
               "workspace": {"mask": "{dir}/workspace_mask.png"}},
        "bins": {"kind": "captures", "format": "npy", "depth": "bins/depth_*.npy",
                 "color": "{dir}/color_{match}.png", "masks": "{dir}/segmask_{match}.png",
                 "intrinsics": {"fx": 616.37, "fy": 616.2, "cx": 310.26, "cy": 236.6},
                 "workspace": {"polygon": [[50, 40], [600, 40], [600, 440], [50, 440]]}},
        "rs": {"kind": "captures", "format": "npz", "glob": "rs/*.npz", "depth_units": "m",
               "cam_to_base": _T,
               "workspace": {"box": {"x": [-0.3, 0.3], "y": [-0.3, 0.3], "z": [-0.05, 0.4]}}},
        "rs_px": {"kind": "captures", "format": "npz", "glob": "rs/*.npz", "id": "px-{stem}",
                  "workspace": {"box_px": [10, 20, 600, 460]}},
    }


def test_capture_keys_become_roles_paths_and_cache_keyed_settings(tmp_path):
    _capture_tree(tmp_path)
    spec = read_catalog(_write(tmp_path, {"sources": _sources()}))
    fr = {e.source: e for e in spec.frames}
    assert len(spec.frames) == 4
    gn, bins, rs, px = fr["gn"], fr["bins"], fr["rs"], fr["rs_px"]
    assert gn.roles == ("color", "depth", "workspace_mask")
    assert gn.rel_paths == ("gn/scene0/color.png", "gn/scene0/depth.png", "gn/scene0/workspace_mask.png")
    assert gn.rel_path == "gn/scene0/depth.png" and gn.workspace == ("mask",)
    assert bins.format == "npy" and bins.roles == ("color", "depth", "masks")
    assert bins.rel_paths == ("bins/color_0.png", "bins/depth_0.npy", "bins/segmask_0.png")
    assert bins.rel_path == "bins/depth_0.npy" and bins.entry_id == "bins-depth_0"
    assert dict(bins.capture)["masks"] == "segmask"
    assert bins.workspace == ("polygon", ((50.0, 40.0), (600.0, 40.0), (600.0, 440.0), (50.0, 440.0)))
    assert rs.roles == ("npz",) and rs.rel_path == "rs/cheezit.npz"
    assert rs.workspace == ("box", ((-0.3, 0.3), (-0.3, 0.3), (-0.05, 0.4)))
    assert px.workspace == ("box_px", (10, 20, 600, 460))
    # the workspace is part of the capture settings, so of the cache key
    for e in (gn, bins, rs, px):
        assert dict(e.capture).get("workspace") == e.workspace
        hash(e)
    from graspforge.pipeline.plan import _entry_fingerprint

    moved = _sources()
    moved["rs_px"]["workspace"]["box_px"] = [10, 20, 600, 461]
    px2 = next(e for e in read_catalog(_write(tmp_path, {"sources": moved})).frames if e.source == "rs_px")
    assert _entry_fingerprint(px, "f") != _entry_fingerprint(px2, "f")
    # the entry table of a capture source loads (nested settings as JSON text)
    rows = Catalog(tmp_path / "catalog.yaml").load("bins").to_pylist()
    assert rows[0]["roles"] == ["color", "depth", "masks"] and '"polygon"' in rows[0]["workspace"]


def test_the_frames_stage_reads_every_role(tmp_path):
    _capture_tree(tmp_path)
    spec = read_catalog(_write(tmp_path, {"sources": _sources()}))
    fr = {e.source: e for e in spec.frames}
    seen = {}
    params = build_params(frames.STAGE.params, {}, "frames")
    for name in ("gn", "bins", "rs"):
        e = fr[name]
        files = EntryFiles(e, digest([sha256_file(p) for p in e.paths]))
        out = frames.run(e, files, {}, {}, params=params, rng=np.random.default_rng(0))
        seen[name] = (out.table.to_pylist()[0], out.arrays)
    row, arrays = seen["gn"]
    assert row["workspace_source"] == "mask" and row["pose_source"] == "support"
    np.testing.assert_array_equal(arrays["workspace"].astype(bool),
                                  np.array(Image.open(GN / "workspace_mask.png")) != 0)
    row, arrays = seen["bins"]
    assert row["masks_source"] == "segmask" and row["workspace_source"] == "polygon"
    assert arrays["masks"].max() == 2 and arrays["workspace"].sum() == 550 * 400
    with np.load(RS / "npz" / "cheezit.npz") as z:
        np.testing.assert_array_equal(arrays["depth"], z["depth"])
    row, arrays = seen["rs"]
    assert row["workspace_source"] == "box" and row["pose_source"] == "declared"
    assert 0 < arrays["workspace"].sum() < arrays["workspace"].size


@pytest.mark.parametrize("change, expect", [
    (("rs", "cam_to_base", None), "workspace.box needs cam_to_base: a metric box is in the robot base frame"),
    (("rs_px", "workspace", {"box_px": [10, 20, 600, 460], "polygon": [[0, 0], [9, 0], [9, 9]]}),
     "workspace must have exactly one of mask, polygon, box_px, box; got polygon, box_px"),
    (("bins", "workspace", {"polygon": [[0, 0], [10, 10]]}),
     "workspace.polygon needs at least 3 [u, v] pixel vertices (finite numbers); got 2 vertices"),
    (("gn", "workspace", {"mask": "{dir}/table_mask.png"}),
     "workspace mask 'gn/scene0/table_mask.png' (for gn/scene0/depth.png) does not exist"),
    (("bins", "masks", "{dir}/seg_{match}.png"),
     "object mask 'bins/seg_0.png' (for bins/depth_0.npy) does not exist"),
    (("bins", "intrinsics", None), "format npy needs the depth image's intrinsics: add camera:"),
    (("rs_px", "workspace", {"box_px": [600, 20, 10, 460]}), "u0 < u1 and v0 < v1"),
    (("rs", "workspace", {"box": {"x": [0.3, -0.3], "y": [0, 1], "z": [0, 1]}}), "with lo < hi"),
    (("rs_px", "workspace", {"circle": 3}), "workspace has unknown key(s) circle"),
    (("gn", "color", "{dir}/colour.png"),
     "colour file 'gn/scene0/colour.png' (for gn/scene0/depth.png) does not exist"),
    (("bins", "depth", "bins/depth_?.npy"),
     "{match} needs the depth glob's file name to hold exactly one '*'"),
])
def test_capture_source_problems_say_what_to_do(tmp_path, change, expect):
    _capture_tree(tmp_path)
    sources = _sources()
    name, key, value = change
    if value is None:
        del sources[name][key]
    else:
        sources[name][key] = value
    problems = [str(q) for q in validate_catalog(_write(tmp_path, {"sources": sources})).problems]
    assert any(q.startswith(f"sources.{name}: ") and expect in q for q in problems), problems
    assert all(q.startswith(f"sources.{name}") for q in problems), problems  # no collateral


def test_every_problem_of_a_capture_source_is_reported(tmp_path):
    p = _write(tmp_path, {"sources": {"c": {
        "kind": "captures", "format": "npy", "depth": "nothing/*.npy", "color": "{dir}/{colour}.png",
        "workspace": {"box": {"x": [0, 1], "y": [0, 1], "z": [0, 1]}}, "masks": 3,
        "depth_units_per_meter": -1}}})
    problems = " | ".join(str(q) for q in validate_catalog(p).problems)
    for expect in ("format npy needs the depth image's intrinsics", "workspace.box needs cam_to_base",
                   "masks is a template", "template '{dir}/{colour}.png' may use only",
                   "depth_units_per_meter must be a positive number"):
        assert expect in problems, problems


def test_cli_catalog_validate_accepts_the_capture_keys(tmp_path):
    _capture_tree(tmp_path)
    cat = _write(tmp_path, {"sources": _sources()})
    p = subprocess.run([sys.executable, "-m", "graspforge", "catalog", "validate", str(cat)],
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stdout + p.stderr
    assert "ok" in p.stdout and "4 real frame(s)" in p.stdout, p.stdout
    bad = _sources()
    del bad["rs"]["cam_to_base"]
    p = subprocess.run([sys.executable, "-m", "graspforge", "catalog", "validate",
                        str(_write(tmp_path, {"sources": bad}))], capture_output=True, text=True,
                       timeout=300)
    assert p.returncode == 2 and "workspace.box needs cam_to_base" in p.stdout, p.stdout


def test_npy_takes_only_K_from_a_camera_file(tmp_path):
    _capture_tree(tmp_path)
    (tmp_path / "bins" / "CAMERA.json").write_text(
        '{"fx": 616.37, "fy": 616.2, "cx": 310.26, "cy": 236.6, "depth_png_units_per_meter": 1000}')
    sources = {"bins": {**_sources()["bins"], "camera": "bins/CAMERA.json"}}
    del sources["bins"]["intrinsics"]
    (e,) = read_catalog(_write(tmp_path, {"sources": sources})).frames
    cap = dict(e.capture)
    assert cap["K"][0] == 616.37 and "depth_units_per_meter" not in cap  # float metres stay metres


def _category_catalog(tmp_path: Path, rows: str, **scene) -> Path:
    p = write_catalog(tmp_path, {"005_tomato_soup_can": ycb("005_tomato_soup_can"),
                                 "011_banana": ycb("011_banana"), "055_baseball": ycb("055_baseball")})
    cat = yaml.safe_load(p.read_text())
    (tmp_path / "categories.csv").write_text(rows)
    cat["sources"]["test"]["categories"] = "categories.csv"
    if scene:
        cat["sources"]["scenes"] = {"kind": "rendered_scenes", "meshes": "test", **scene}
    p.write_text(yaml.safe_dump(cat))
    return p


def test_categories_table_gives_each_mesh_its_category_and_material(tmp_path):
    p = _category_catalog(tmp_path, "object,category,material\n005_tomato_soup_can,can,metal\n011_banana,fruit,\n")
    by_id = read_catalog(p).entries_by_id()
    assert (by_id["005_tomato_soup_can"].category, by_id["005_tomato_soup_can"].material) == ("can", "metal")
    assert (by_id["011_banana"].category, by_id["011_banana"].material) == ("fruit", None)
    assert (by_id["055_baseball"].category, by_id["055_baseball"].material) == (None, None)  # not listed


@pytest.mark.parametrize("rows, said", [
    ("object,kind\na,b\n", "needs columns object,category"),
    ("object,category\n011_banana,\n", "must not be empty"),
    ("object,category\n011_banana,fruit\n011_banana,food\n", "listed twice"),
])
def test_bad_categories_tables_are_refused_with_the_line(tmp_path, rows, said):
    problems = validate_catalog(_category_catalog(tmp_path, rows)).problems
    assert any(said in str(q) for q in problems), problems


def test_the_bundled_ycb_category_table_covers_every_shared_scan_with_two_per_category():
    import csv
    from collections import Counter

    rows = list(csv.DictReader(open(BUNDLED / "categories" / "ycb.csv")))
    scans = {p.parent.name for p in (REPO.parent / "shared" / "data" / "meshes" / "ycb").glob("*/textured.obj")}
    assert {r["object"] for r in rows} == scans and len(rows) == len(scans)
    assert min(Counter(r["category"] for r in rows).values()) >= 2


def test_cycle_draw_shows_every_object_equally_often_in_id_order(tmp_path):
    from graspforge.pipeline.plan import scene_entries

    p = _category_catalog(tmp_path, "object,category\n", scenes=7, draw="cycle",
                          render={"objects_per_scene": [1, 1]})
    spec = read_catalog(p)
    ids = sorted(e.entry_id for e in spec.meshes)
    got = [e.object_ids for e in scene_entries(spec.scene_sources[0], ids, seed=0)]
    assert got == [(ids[i % 3],) for i in range(7)]
    # the random draw (the default) differs from the cycle somewhere
    import dataclasses

    rnd = [e.object_ids for e in scene_entries(dataclasses.replace(spec.scene_sources[0], draw="random"),
                                               ids, seed=0)]
    assert rnd != got and all(len(o) == 1 for o in rnd)
    bad = _category_catalog(tmp_path / "b", "object,category\n", scenes=2, draw="shuffle")
    assert any("draw must be one of" in str(q) for q in validate_catalog(bad).problems)
