"""Region maps of object hypotheses and surfels (stage ``regions``, METHODS G2): the angle and
distance maps on an analytic plane and on a sphere, normals against the sphere's radial ones,
fixed histogram ranges, surfel counts and partitions on rendered bin scenes, the obstacle-depth
crop against an independent recomputation, and a real run checked against features recomputed
here from the frame's arrays."""
from __future__ import annotations

import math

import numpy as np
import pytest
import trimesh
from scipy import ndimage

from graspforge import schemas
from graspforge.stages.scene.regions import (MAP_GROUPS, MAPS, RegionParams, angle_map,
                                             colour_derivative, distance_map, feature_indices,
                                             pixel_normals, region_feature_names, region_pixels,
                                             run, scatter_axes, srgb_to_lab)
from tests._synthetic import intrinsics, scene_frame

NAMES = region_feature_names(RegionParams())


def _feature(table, row: int, name: str) -> float:
    return float(table.column("features")[row].as_py()[NAMES.index(name)])


def _features(table) -> np.ndarray:
    return np.array(table.column("features").to_pylist(), dtype=np.float64)


# -- feature layout ----------------------------------------------------------------------------
def test_feature_layout_names_lengths_and_groups():
    assert len(NAMES) == 5 * 3 * (8 + 2 + 64) == 1110 and len(set(NAMES)) == len(NAMES)
    assert NAMES[0] == "colour.L.hist0" and NAMES[8] == "colour.L.mean" and NAMES[9] == "colour.L.std"
    assert NAMES[10] == "colour.L.thumb0" and NAMES[-1] == "distance.e3.thumb63"
    for n in ("angle.Phi.mean", "distance.e1.thumb12", "colour_derivative.dA.hist7", "normals.z.std"):
        assert n in NAMES
    assert len(region_feature_names(RegionParams(thumbnail_px=0))) == 150
    rgb, depth = feature_indices("rgb"), feature_indices("depth")
    assert len(rgb) == 2 * 3 * 74 and len(depth) == 3 * 3 * 74
    assert sorted(np.concatenate([rgb, depth])) == list(range(1110))
    assert {NAMES[i].split(".")[0] for i in rgb} == set(MAP_GROUPS["rgb"]) == {"colour", "colour_derivative"}
    assert list(MAPS) == ["colour", "colour_derivative", "normals", "angle", "distance"]


@pytest.mark.parametrize("bad", [dict(surfels_per_image=0), dict(min_object_px=-1), dict(thumbnail_px=1.5),
                                 dict(crop_margin_m=-0.01), dict(surfel_normal_scale=0.0),
                                 dict(use_masks="yes"), dict(crop_px=0)])
def test_params_refuse_bad_values(bad):
    with pytest.raises(ValueError):
        RegionParams(**bad)


# -- the maps on analytic surfaces -------------------------------------------------------------
def test_angle_and_distance_maps_on_a_plane():
    rng = np.random.default_rng(0)
    n = np.array([0.2, -0.3, -1.0])
    n /= np.linalg.norm(n)
    a = np.cross(n, [1.0, 0.0, 0.0])
    a /= np.linalg.norm(a)
    b = np.cross(n, a)
    st = rng.uniform(-0.04, 0.04, size=(400, 2)) * [1.0, 0.5]  # longer along a than b
    pts = np.array([0.05, -0.02, 0.7]) + st[:, :1] * a + st[:, 1:] * b
    normals = np.broadcast_to(n, pts.shape).copy()
    c, axes = scatter_axes(pts, np.zeros(len(pts), np.int64), 1)
    np.testing.assert_allclose(c[0], pts.mean(axis=0), atol=1e-12)
    ang = angle_map(pts, normals, c[0], n)
    # every v_i lies in the plane: Φ = Ψ = π/2, α = 0
    np.testing.assert_allclose(ang[:, 0], math.pi / 2, atol=1e-9)
    np.testing.assert_allclose(ang[:, 1], ang[:, 0], atol=1e-12)
    np.testing.assert_allclose(ang[:, 2], 0.0, atol=1e-9)
    d = distance_map(pts, c[0], axes[0])
    np.testing.assert_allclose(d[:, 2], 0.0, atol=1e-12)                       # e3 = the normal
    np.testing.assert_allclose(np.abs(axes[0][2] @ n), 1.0, atol=1e-9)
    assert axes[0][2] @ c[0] < 0                                                  # e3 toward the camera
    np.testing.assert_allclose(np.abs(axes[0][0] @ a), 1.0, atol=0.02)           # e1 the long axis
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), np.linalg.norm(pts - c[0], axis=1), atol=1e-12)
    assert d[:, 0].var() > d[:, 1].var()


def test_angle_map_on_a_tilted_normal():
    # v = +x, n_P = +z, n_i tilted by β toward v: Φ = π/2 − β, Ψ = π/2,
    # α = atan2((n_P × (v × n))·n, n_P·n) with v × n = (0, −cos β, 0), n_P × that = (cos β, 0, 0)
    for beta in (0.3, -0.7, 1.2):
        p = np.array([[0.0, 0.0, 1.0]])
        n = np.array([[math.sin(beta), 0.0, math.cos(beta)]])
        ang = angle_map(p, n, np.array([0.5, 0.0, 1.0]), np.array([0.0, 0.0, 1.0]))[0]
        assert ang[0] == pytest.approx(math.pi / 2 - beta)
        assert ang[1] == pytest.approx(math.pi / 2)
        assert ang[2] == pytest.approx(math.atan2(math.cos(beta) * math.sin(beta), math.cos(beta)))


def _step_response(d: float) -> float:
    """Σ_σ of a unit step's Gaussian-derivative response at distance d (px) from the edge."""
    return sum(math.exp(-d * d / (2 * s * s)) / (s * math.sqrt(2 * math.pi)) for s in (1.0, 2.0, 4.0))


def test_colour_derivative_of_a_grey_step_edge():
    yy, xx = np.mgrid[0:64, 0:64]
    for edge, dist in ((xx >= 32, 0.5), (xx + yy >= 64, 0.5 / math.sqrt(2))):  # vertical, diagonal
        img = np.repeat(np.where(edge[..., None], 180, 60), 3, axis=-1).astype(np.uint8)
        lab = srgb_to_lab(img)
        h = float(lab[..., 0].max() - lab[..., 0].min())
        assert np.abs(lab[..., 1:]).max() < 1e-3                      # grey: a* = b* = 0
        d = colour_derivative(lab)
        assert d[8:56, 8:56, 0].max() == pytest.approx(h * _step_response(dist), rel=0.03)
        assert np.abs(d[..., 1:]).max() < 1e-2                         # no chroma edge
        far = np.abs((xx - 32) if dist == 0.5 else (xx + yy - 64) / math.sqrt(2)) > 20
        assert d[..., 0][far].max() < 1e-3 * h


def test_thumbnail_cells_outside_the_region_hold_the_range_midpoint(sphere_frame):
    t = run(sphere_frame, params=RegionParams())
    # the disc's bounding box: its corner cells (1/8 of the side from each corner) hold no disc pixel
    for c in (0, 7, 56, 63):
        assert _feature(t, 0, f"colour.L.thumb{c}") == 50.0
        assert _feature(t, 0, f"normals.x.thumb{c}") == 0.0
        assert _feature(t, 0, f"angle.Phi.thumb{c}") == pytest.approx(math.pi / 2)
    # the centre cells look straight at the camera: normal ≈ (0, 0, −1)
    for c in (27, 28, 35, 36):
        assert _feature(t, 0, f"normals.z.thumb{c}") < -0.95
    assert t.schema.equals(schemas.REGIONS.table_schema(RegionParams()))
    t0 = run(sphere_frame, params=RegionParams(thumbnail_px=0, crop_px=8))
    assert len(t0.column("features")[0].as_py()) == 150 and len(t0.column("crop")[0].as_py()) == 64
    assert t0.schema.equals(schemas.REGIONS.table_schema(RegionParams(thumbnail_px=0, crop_px=8)))


def test_hypotheses_from_depth_without_masks():
    spheres = [((0.42, -0.06, 0.03), 0.03), ((0.58, 0.06, 0.03), 0.03)]
    f = scene_frame((240, 320), spheres=spheres, masks=False)
    t = run(f, params=RegionParams())
    lv = t.column("level").to_pylist()
    assert lv.count("object") == 2 and set(t.column("hypothesis_source").to_pylist()) == {"depth"}
    assert t.column("object_id").null_count == t.num_rows
    # each depth segment is one sphere: its visible centroid lies above the sphere's centre
    # (off-axis, perspective shifts it a little toward the camera)
    T = f.cam_to_base
    cents = np.array(t.column("centroid_m").to_pylist()[:2]) @ T[:3, :3].T + T[:3, 3]
    for cb, r in spheres:
        d = np.linalg.norm(cents[:, :2] - np.asarray(cb[:2]), axis=1)
        assert d.min() < 0.2 * r
    # no valid depth: no regions
    f.depth[:] = np.nan
    empty = run(f, params=RegionParams())
    assert empty.num_rows == 0 and empty.schema.equals(schemas.REGIONS.table_schema(RegionParams()))


SPHERE_C, SPHERE_R = (0.5, 0.0, 0.04), 0.04  # base frame: resting on the table (z = 0)


@pytest.fixture(scope="module")
def sphere_frame():
    f = scene_frame((240, 320), spheres=[(SPHERE_C, SPHERE_R)])
    f.workspace = np.ones(f.depth.shape, dtype=bool)
    f.support_inliers = f.masks == 0
    return f


def _points(frame):
    K = frame.K
    h, w = frame.depth.shape
    vv, uu = np.mgrid[0:h, 0:w].astype(float)
    z = frame.depth.astype(float)
    return np.stack([(uu - K[0, 2]) * z / K[0, 0], (vv - K[1, 2]) * z / K[1, 1], z], -1)


def test_normals_of_a_sphere_are_radial(sphere_frame):
    f = sphere_frame
    T = f.cam_to_base
    c_cam = T[:3, :3].T @ (np.asarray(SPHERE_C) - T[:3, 3])
    P = _points(f)
    mask = f.masks == 1
    n = pixel_normals(P, mask, 2)[mask]
    want = (P[mask] - c_cam) / SPHERE_R
    err = np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", n, want), -1, 1)))
    # away from the silhouette (the window is whole there) within a few degrees (the steep
    # parts are sampled unevenly); at the rim the one-sided window gives the normal of its
    # centroid, a few pixels inwards
    inner = ndimage.binary_erosion(mask, iterations=3)[mask]
    assert np.percentile(err[inner], 95) < 4.0 and err[inner].max() < 6.0, err[inner].max()
    assert np.median(err) < 1.5 and err.max() < 20.0, (np.median(err), err.max())
    assert np.all(np.einsum("ij,ij->i", n, P[mask]) < 0)  # toward the camera
    # the stage's own normals of the hypothesis (same fit), in a few degrees
    rp = region_pixels(f, RegionParams())
    assert rp.n_objects == 1 and np.array_equal(rp.objects == 1, mask)
    e2 = np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", rp.normals[mask], want), -1, 1)))
    assert np.percentile(e2[inner], 95) < 4.0


def test_sphere_distance_map_is_bounded_by_the_radius(sphere_frame):
    f = sphere_frame
    P = _points(f)[f.masks == 1]
    c, axes = scatter_axes(P, np.zeros(len(P), np.int64), 1)
    d = distance_map(P, c[0], axes[0])
    assert np.abs(d).max() <= SPHERE_R * 1.02
    # the table row's histograms: the distance map lies in ±r, i.e. the middle bins of ±0.15 m
    # (bin width 0.0375 m: bins 2..5 span ±0.075 m)
    t = run(f, params=RegionParams())
    assert t.column("level")[0].as_py() == "object"
    for ch in ("e1", "e2", "e3"):
        h = [_feature(t, 0, f"distance.{ch}.hist{b}") for b in range(8)]
        assert sum(h) == pytest.approx(1.0, abs=1e-5)
        assert h[0] == h[1] == h[6] == h[7] == 0.0
    # the object's Φ against the analytic one: n radial, v toward the region centroid
    T = f.cam_to_base
    c_cam = T[:3, :3].T @ (np.asarray(SPHERE_C) - T[:3, 3])
    v = c[0] - P
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    phi = np.arccos(np.clip(np.einsum("ij,ij->i", (P - c_cam) / SPHERE_R, v), -1, 1))
    assert _feature(t, 0, "angle.Phi.mean") == pytest.approx(phi.mean(), abs=0.02)


# -- fixed ranges ------------------------------------------------------------------------------
def test_a_regions_histograms_do_not_depend_on_another_region():
    spheres = [((0.42, -0.06, 0.03), 0.03), ((0.58, 0.06, 0.03), 0.03)]
    a = scene_frame((240, 320), spheres=spheres)
    b = scene_frame((240, 320), spheres=spheres)
    other = b.masks == 2
    b.color[other] = [250, 250, 10]                      # the other object: another colour
    b.depth[other] = b.depth[other] - np.float32(0.02)  # and 2 cm nearer
    p = RegionParams()
    ta, tb = run(a, params=p), run(b, params=p)
    fa, fb = _features(ta), _features(tb)
    assert ta.column("hypothesis")[0].as_py() == tb.column("hypothesis")[0].as_py() == 1
    stats = [i for i, n in enumerate(NAMES) if n.split(".")[2] in {f"hist{k}" for k in range(8)} | {"mean", "std"}]
    np.testing.assert_array_equal(fa[0, stats], fb[0, stats])  # object 1: unchanged
    assert not np.allclose(fa[1, stats], fb[1, stats])          # object 2: changed


def test_histograms_use_the_fixed_ranges():
    # a flat box top of one colour: its L* falls in the bin of [0, 100] that holds it, its
    # normals z ≈ −1 in the first bin of [−1, 1], its e3 offsets 0 in the middle of ±0.15 m
    f = scene_frame((240, 320), boxes=[(0.45, 0.55, -0.04, 0.04, 0.03)])
    t = run(f, params=RegionParams())
    m = ndimage.binary_erosion(f.masks == 1, iterations=2)
    L = _lightness(f.color[m])
    assert L.std() < 0.5
    hist = [_feature(t, 0, f"colour.L.hist{b}") for b in range(8)]
    assert hist[int(L.mean() // 12.5)] > 0.8
    assert _feature(t, 0, "normals.z.hist0") > 0.95
    assert _feature(t, 0, "distance.e3.hist4") + _feature(t, 0, "distance.e3.hist3") > 0.99
    assert _feature(t, 0, "normals.z.mean") == pytest.approx(-1.0, abs=0.01)


# -- surfels on rendered bin scenes ------------------------------------------------------------
def _primitives():
    box = trimesh.creation.box(extents=(0.08, 0.05, 0.03))
    cyl = trimesh.creation.cylinder(radius=0.03, height=0.07, sections=24)
    ball = trimesh.creation.icosphere(subdivisions=2, radius=0.025)
    a = trimesh.creation.box(extents=(0.06, 0.02, 0.02))
    b = trimesh.creation.box(extents=(0.02, 0.04, 0.02),
                             transform=trimesh.transformations.translation_matrix((0.02, 0.03, 0)))
    cube = trimesh.creation.box(extents=(0.05, 0.05, 0.06))
    return {"box": box, "cyl": cyl, "ball": ball, "ell": trimesh.util.concatenate([a, b]), "cube": cube}


CLEAN = dict(noise_a=0.0, noise_b=0.0, edge_hole_prob=0.0, reflective_hole_prob=0.0, color_noise=0.0)


@pytest.fixture(scope="module", params=[(1, False), (5, False), (5, True)],
                ids=["1-object", "5-objects", "5-objects-clean"])
def bin_scene(request):
    from graspforge.stages.scene.render import RenderParams, render_scene

    n, clean = request.param
    meshes = dict(list(_primitives().items())[:n])
    p = RenderParams(width=640, height=480, pack=False, **(CLEAN if clean else {}))
    f = render_scene(meshes, scene_id=f"bin{n}", params=p, rng=np.random.default_rng(11))
    assert len(f.objects) == n
    return f, clean, region_pixels(f, RegionParams())


def test_surfel_count_per_image(bin_scene):
    f, _, rp = bin_scene
    assert rp.n_objects == len(f.objects)
    assert 55 <= rp.n_surfels <= 125, rp.n_surfels
    # each object has surfels in proportion to its area (±2 of its share of 90)
    area = np.bincount(rp.objects.ravel(), minlength=rp.n_objects + 1)[1:]
    per = np.bincount(rp.surfel_parent, minlength=rp.n_objects)
    assert np.all(per >= 1) and np.all(per <= np.ceil(90 * area / area.sum()) + 1)


def test_every_hypothesis_pixel_is_in_exactly_one_surfel_of_its_object(bin_scene):
    f, _, rp = bin_scene
    assert np.array_equal(rp.objects > 0, rp.surfels > 0)
    s = rp.surfels[rp.surfels > 0] - 1
    o = rp.objects[rp.surfels > 0] - 1
    assert np.array_equal(rp.surfel_parent[s], o)               # inside its object
    assert set(np.unique(s)) == set(range(rp.n_surfels))        # no empty surfel
    # the masks' pixels with depth are the hypotheses (masks source)
    assert rp.source == "masks"
    for k in range(rp.n_objects):
        want = (f.masks == rp.hypothesis[k]) & np.isfinite(f.depth)
        assert np.array_equal(rp.objects == k + 1, want)


def test_surfels_are_spatially_compact(bin_scene):
    f, clean, rp = bin_scene
    area = np.bincount(rp.objects.ravel())[1:]
    per = np.bincount(rp.surfel_parent, minlength=rp.n_objects)
    rows, cols = np.nonzero(rp.surfels)
    g = rp.surfels[rows, cols] - 1
    for s in range(rp.n_surfels):
        r, c = rows[g == s], cols[g == s]
        o = rp.surfel_parent[s]
        step = math.sqrt(area[o] / per[o])  # the grid step of its object
        radius = np.sqrt((r - r.mean()) ** 2 + (c - c.mean()) ** 2).max()
        assert radius <= 3.5 * step, (s, radius, step)
        lab, k = ndimage.label(rp.surfels == s + 1)
        sizes = np.bincount(lab.ravel())[1:]
        obj_lab, obj_k = ndimage.label(rp.objects == o + 1)
        if clean and obj_k == 1:
            assert k == 1, (s, sizes)                            # 4-connected
        else:  # islands of a holed mask may join the nearest surfel
            assert sizes.max() >= 0.8 * sizes.sum(), (s, sizes)


# -- the obstacle crop -------------------------------------------------------------------------
def test_crop_is_min_pooled_obstacle_depth_and_nan_on_the_support():
    # a box to grasp, a tall box beside it (an obstacle), the table (support)
    f = scene_frame((240, 320), boxes=[(0.47, 0.53, -0.03, 0.03, 0.04), (0.56, 0.60, -0.02, 0.02, 0.12)])
    f.workspace = np.ones(f.depth.shape, dtype=bool)
    f.support_inliers = f.masks == 0
    p = RegionParams(crop_px=32)
    t = run(f, params=p)
    row = 0
    assert t.column("level")[row].as_py() == "object" and t.column("hypothesis")[row].as_py() == 1
    crop = np.asarray(t.column("crop")[row].as_py(), dtype=np.float64).reshape(32, 32)
    x0, y0 = t.column("crop_origin_px")[row].as_py()
    cell = t.column("crop_cell_px")[row].as_py()
    # the window: centred on the object's pixel centroid, bbox + 2 margins at its median depth
    m = f.masks == 1
    r, c = np.nonzero(m)
    f_px = 0.5 * (f.K[0, 0] + f.K[1, 1])
    side = max(c.max() - c.min() + 1, r.max() - r.min() + 1) + 2 * 0.09 * f_px / np.median(f.depth[m])
    assert cell * 32 == pytest.approx(side)
    assert x0 + side / 2 == pytest.approx(c.mean()) and y0 + side / 2 == pytest.approx(r.mean())
    # recomputed cell by cell: min depth of the non-support pixels whose centres fall in it
    obst = np.where(f.masks > 0, f.depth.astype(np.float64), np.nan)
    h, w = f.depth.shape
    want = np.full((32, 32), np.nan)
    for i in range(32):
        for j in range(32):
            us = np.arange(math.ceil(x0 + j * cell), math.ceil(x0 + (j + 1) * cell))
            vs = np.arange(math.ceil(y0 + i * cell), math.ceil(y0 + (i + 1) * cell))
            us, vs = us[(us >= 0) & (us < w)], vs[(vs >= 0) & (vs < h)]
            block = obst[np.ix_(vs, us)]
            if np.isfinite(block).any():
                want[i, j] = np.nanmin(block)
    np.testing.assert_allclose(crop, want, rtol=1e-6, equal_nan=True)
    support_only = ~np.isfinite(want)
    assert support_only.sum() > 0.5 * 32 * 32 and np.all(np.isnan(crop[support_only]))
    # the obstacle is in the crop, nearer than the object's top
    assert np.nanmin(crop) < float(np.median(f.depth[m])) - 0.05
    # surfel rows carry no crop
    lv = t.column("level").to_pylist()
    assert all(t.column("crop")[i].as_py() is None for i in range(len(lv)) if lv[i] == "surfel")


# -- a real run --------------------------------------------------------------------------------
def _lightness(rgb):
    """CIE L* of 8-bit sRGB (D65), written out here."""
    c = rgb.astype(np.float64) / 255.0
    lin = np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)
    y = lin @ np.array([0.2126729, 0.7151522, 0.0721750])
    fy = np.where(y > (6 / 29) ** 3, np.cbrt(y), y / (3 * (6 / 29) ** 2) + 4 / 29)
    return 116.0 * fy - 16.0


@pytest.fixture(scope="module")
def pipeline_run(tmp_path_factory, cluster1):
    import shutil

    import yaml

    from graspforge.pipeline.catalog import Catalog
    from graspforge.pipeline.runner import RunOptions, run_pipeline
    from tests.helpers import SHARED, write_catalog, ycb

    folder = tmp_path_factory.mktemp("regions")
    names = ("055_baseball", "061_foam_brick")
    path = write_catalog(folder, {n: ycb(n) for n in names})
    cat = yaml.safe_load(path.read_text())
    cat["sources"]["bin"] = {"kind": "rendered_scenes", "meshes": "test", "scenes": 2,
                             "render": {"objects_per_scene": [2, 2], "width": 320, "height": 240,
                                        "fx": 300.0, "fy": 300.0, "bin_height": 0.05, "pack": False}}
    (folder / "rs").mkdir()
    shutil.copyfile(SHARED / "captures/realsense_tabletop/npz/cheezit.npz", folder / "rs" / "cheezit.npz")
    cat["sources"]["rs"] = {"kind": "captures", "format": "npz", "glob": "rs/*.npz", "depth_units": "m"}
    path.write_text(yaml.safe_dump(cat))
    res = run_pipeline(path, folder / "store", RunOptions(scheduler=cluster1, progress=False, only=["regions"]))
    return Catalog(path, store=folder / "store"), res


def test_real_run_matches_an_independent_recomputation(pipeline_run):
    from graspforge.stages.scene.rgbd import frame_from_record

    cat, res = pipeline_run
    reg = cat.load("regions")
    frames = cat.load("frames")
    index = frames["index"].to_pylist()
    assert {r["kind"] for r in index} == {"rendered", "real"}
    assert set(reg.column("frame_id").to_pylist()) == {r["frame_id"] for r in index}
    nf = len(NAMES)
    for row in index:
        fid = row["frame_id"]
        arrays = {k: np.asarray(frames["arrays"][fid][k]) for k in ("color", "depth", "masks", "workspace", "support")}
        frame = frame_from_record(row, arrays)
        t = reg.filter(np.array(reg.column("frame_id").to_pylist()) == fid)
        lv = t.column("level").to_pylist()
        no = lv.count("object")
        assert no >= 1 and lv == ["object"] * no + ["surfel"] * (len(lv) - no)
        assert t.column("region_id").to_pylist() == list(range(len(lv)))
        assert set(t.column("hypothesis_source").to_pylist()) == {"masks" if row["has_masks"] else "depth"}
        if row["kind"] == "rendered":
            oids = t.column("object_id").to_pylist()
            hyp = t.column("hypothesis").to_pylist()
            assert all(o == row["object_ids"][k - 1] for o, k in zip(oids, hyp))
            assert 55 <= len(lv) - no <= 125 or no == 1
        objs, surfs = region_pixels(frame, RegionParams()).labels()
        for rid in range(len(lv)):
            m = (objs == rid + 1) if rid < no else (surfs == rid + 1)
            rr, cc = np.nonzero(m)
            assert t.column("n_px")[rid].as_py() == len(rr)
            np.testing.assert_allclose(t.column("centroid_px")[rid].as_py(), [cc.mean(), rr.mean()], atol=1e-9)
            feats = np.asarray(t.column("features")[rid].as_py())
            assert len(feats) == nf and np.all(np.isfinite(feats))
            L = _lightness(frame.color[m])
            assert feats[NAMES.index("colour.L.mean")] == pytest.approx(L.mean(), abs=1e-3)
            assert feats[NAMES.index("colour.L.std")] == pytest.approx(L.std(), abs=1e-3)
            hist = np.histogram(np.clip(L, 0, 100 - 1e-9), bins=8, range=(0, 100))[0] / len(L)
            np.testing.assert_allclose(feats[[NAMES.index(f"colour.L.hist{b}") for b in range(8)]], hist, atol=1e-6)
            if rid < no:
                crop = t.column("crop")[rid].as_py()
                assert crop is not None and len(crop) == 64 * 64
                if frame.support_inliers is not None:  # support pixels are never obstacles
                    z = np.asarray(crop, dtype=float)
                    assert np.isnan(z).any()
            else:
                assert t.column("parent_region")[rid].as_py() < no
