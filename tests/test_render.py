"""Rendered bin scenes: closed-form depth, an independent ray cast, poses, noise, determinism."""
from __future__ import annotations

import math

import numpy as np
import pyarrow as pa
import pytest
import trimesh
from trimesh.ray.ray_triangle import RayMeshIntersector as PlainIntersector

from graspforge.schemas import FRAMES
from graspforge.stages import BadInput
from graspforge.stages.scene.rgbd import Frame, frame_from_record, frame_record, layout_from_list
from graspforge.stages.scene.render import (
    RenderParams,
    add_depth_holes,
    add_sensor_noise,
    backproject,
    camera_pose,
    choose_objects,
    object_look,
    pixel_rays,
    render_depth,
    render_scene,
)

W, H = 160, 120
K_SMALL = np.array([[150.0, 0.0, 79.5], [0.0, 150.0, 59.5], [0.0, 0.0, 1.0]])

#: No sensor noise, no holes, no colour noise (depth = the exact first hit).
CLEAN = dict(noise_a=0.0, noise_b=0.0, edge_hole_prob=0.0, reflective_hole_prob=0.0,
             color_noise=0.0, depth_range_m=(0.0, 100.0))


def _look_down(height: float, tilt_deg: float = 0.0, target=(0.0, 0.0, 0.0)) -> np.ndarray:
    """Camera → base of a camera looking at ``target``, tilted about base x (built here)."""
    th = math.radians(tilt_deg)
    T = np.eye(4)
    # straight down: x_c = +x, y_c = -y, z_c = -z; then rotate about base x by the tilt
    Rx = np.array([[1, 0, 0], [0, math.cos(th), -math.sin(th)], [0, math.sin(th), math.cos(th)]])
    T[:3, :3] = Rx @ np.diag([1.0, -1.0, -1.0])
    T[:3, 3] = np.asarray(target) - T[:3, :3][:, 2] * height / math.cos(th)
    return T


def _rays_cam(K, w, h):
    """Unnormalised camera-frame rays (x/z, y/z, 1) through pixel centres, computed here."""
    u, v = np.meshgrid(np.arange(w, dtype=float), np.arange(h, dtype=float))
    return np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], axis=-1)


def _primitives() -> dict[str, trimesh.Trimesh]:
    box = trimesh.creation.box(extents=(0.08, 0.05, 0.03))
    cyl = trimesh.creation.cylinder(radius=0.03, height=0.07, sections=24)
    ball = trimesh.creation.icosphere(subdivisions=2, radius=0.025)
    a = trimesh.creation.box(extents=(0.06, 0.02, 0.02))
    b = trimesh.creation.box(extents=(0.02, 0.04, 0.02),
                             transform=trimesh.transformations.translation_matrix((0.02, 0.03, 0)))
    ell = trimesh.util.concatenate([a, b])
    return {"box": box, "cyl": cyl, "ball": ball, "ell": ell}


# --------------------------------------------------------------------------- closed forms


def test_plane_straight_down_depth_is_the_height():
    top = 0.1
    slab = trimesh.creation.box(extents=(4, 4, 0.2),
                                transform=trimesh.transformations.translation_matrix((0, 0, top - 0.1)))
    cam = _look_down(0.8, target=(0.0, 0.0, top))  # camera centre at z = top + 0.8
    depth, tri = render_depth(slab, K_SMALL, cam, W, H)
    assert depth.shape == (H, W) and tri.shape == (H, W)
    assert (tri >= 0).all()
    np.testing.assert_allclose(depth, 0.8, atol=1e-9)


@pytest.mark.parametrize("tilt", [15.0, 35.0])
def test_plane_tilted_depth_matches_ray_plane_intersection(tilt):
    top = 0.05
    slab = trimesh.creation.box(extents=(6, 6, 0.1),
                                transform=trimesh.transformations.translation_matrix((0, 0, top - 0.05)))
    cam = _look_down(0.7, tilt, target=(0.0, 0.0, top))
    depth, _ = render_depth(slab, K_SMALL, cam, W, H)
    r = _rays_cam(K_SMALL, W, H)  # camera-frame ray with z = 1: the hit is s·r, depth = s
    rb = r @ cam[:3, :3].T
    s = (top - cam[2, 3]) / rb[..., 2]
    np.testing.assert_allclose(depth, s, rtol=1e-9, atol=1e-9)


def test_sphere_depth_is_the_ray_sphere_intersection_and_backprojects_onto_it():
    c = np.array([0.03, -0.02, 0.0])
    rad = 0.1
    sph = trimesh.creation.icosphere(subdivisions=5, radius=rad)
    sph.apply_translation(c)
    cam = _look_down(0.6, 10.0, target=c)
    depth, tri = render_depth(sph, K_SMALL, cam, W, H)
    # closed form: |o + s r - c|² = rad², r = R (x/z, y/z, 1) so s is the camera depth
    r = _rays_cam(K_SMALL, W, H) @ cam[:3, :3].T
    oc = cam[:3, 3] - c
    a = np.einsum("ijk,ijk->ij", r, r)
    b = np.einsum("ijk,k->ij", r, oc)
    disc = b * b - a * (oc @ oc - rad * rad)
    s = (-b - np.sqrt(np.maximum(disc, 0))) / a
    # incidence cosine of the analytic hit (grazing pixels are dominated by faceting)
    cos_inc = np.sqrt(np.maximum(disc, 0)) / (np.sqrt(a) * rad)
    sure_hit = cos_inc > 0.3
    sure_miss = disc < -a * (0.01 * rad) ** 2
    assert sure_hit.sum() > 500
    assert (tri[sure_hit] >= 0).all() and (tri[sure_miss] < 0).all()
    assert np.isnan(depth[sure_miss]).all()
    # facets lie inside the sphere by at most the sagitta (~1.5e-5 m at subdivision 5)
    np.testing.assert_allclose(depth[sure_hit], s[sure_hit], atol=1e-4)
    p = backproject(depth, K_SMALL)
    pb = p @ cam[:3, :3].T + cam[:3, 3]
    hit = tri >= 0
    dist = np.linalg.norm(pb[hit] - c, axis=1)
    assert np.all(dist <= rad + 1e-9) and np.all(dist >= rad - 3e-5)
    assert np.isnan(p[~hit]).all()


def test_pixel_rays_are_unit_and_project_back_to_their_pixel():
    d = pixel_rays(K_SMALL, W, H)
    assert d.shape == (H, W, 3)
    np.testing.assert_allclose(np.linalg.norm(d, axis=2), 1.0, atol=1e-12)
    uvw = d @ K_SMALL.T
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    np.testing.assert_allclose(uvw[..., 0] / uvw[..., 2], u, atol=1e-9)
    np.testing.assert_allclose(uvw[..., 1] / uvw[..., 2], v, atol=1e-9)


def test_camera_pose_looks_at_the_bin_centre_from_the_stated_height():
    for tilt in (0.0, 25.0):
        p = RenderParams(camera_tilt_deg=tilt, camera_height_m=0.8, table_z=0.02)
        T = camera_pose(p)
        R, c = T[:3, :3], T[:3, 3]
        np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
        assert np.linalg.det(R) == pytest.approx(1.0)
        assert c[2] == pytest.approx(0.82)
        z = R[:, 2]
        s = (0.02 - c[2]) / z[2]
        np.testing.assert_allclose((c + s * z)[:2], p.bin_center, atol=1e-12)
        assert math.degrees(math.acos(-z[2])) == pytest.approx(tilt, abs=1e-9)
    K = RenderParams().K
    assert K[0, 2] == pytest.approx(319.5) and K[1, 2] == pytest.approx(239.5)


# --------------------------------------------------------------------------- scenes


def _params(**kw):
    base = dict(width=W, height=H, fx=150.0, fy=150.0, camera_height_m=0.75)
    base.update(kw)
    return RenderParams(**base)


def _independent_scene(frame: Frame, meshes: dict) -> tuple[trimesh.Trimesh, np.ndarray]:
    """The frame's geometry rebuilt here: posed meshes, four wall boxes, a table slab."""
    lay = frame.layout
    parts, owner = [], []
    for k, obj in enumerate(frame.objects, start=1):
        m = meshes[obj.object_id].copy()
        m.apply_transform(obj.pose)
        parts.append(m)
        owner.append(np.full(len(m.faces), k))
    cx, cy = lay.bin_center
    ix, iy = lay.bin_inner
    w, h, z0 = lay.bin_wall, lay.bin_height, lay.table_z
    for (ex, ey), (ox, oy) in [((ix + 2 * w, w), (0, iy / 2 + w / 2)), ((ix + 2 * w, w), (0, -iy / 2 - w / 2)),
                               ((w, iy), (ix / 2 + w / 2, 0)), ((w, iy), (-ix / 2 - w / 2, 0))]:
        parts.append(trimesh.creation.box(extents=(ex, ey, h), transform=trimesh.transformations
                                          .translation_matrix((cx + ox, cy + oy, z0 + h / 2))))
        owner.append(np.zeros(12))
    parts.append(trimesh.creation.box(extents=(4, 4, 0.1), transform=trimesh.transformations
                                      .translation_matrix((cx, cy, z0 - 0.05))))
    owner.append(np.zeros(12))
    return trimesh.util.concatenate(parts), np.concatenate(owner).astype(int)


@pytest.fixture(scope="module")
def clean_scene():
    meshes = _primitives()
    p = _params(camera_tilt_deg=20.0, **CLEAN)
    f = render_scene(meshes, scene_id="s0", params=p, rng=np.random.default_rng(7))
    return meshes, p, f


def test_scene_frame_types_and_shapes(clean_scene):
    meshes, p, f = clean_scene
    assert f.frame_id == "s0"
    assert f.depth.dtype == np.float32 and f.depth.shape == (H, W)
    assert f.masks.dtype == np.int16 and f.masks.shape == (H, W)
    assert f.color.dtype == np.uint8 and f.color.shape == (H, W, 3)
    assert f.K.shape == (3, 3) and f.cam_to_base.shape == (4, 4)
    assert len(f.objects) == 4  # small primitives all fit
    assert [o.object_id for o in f.objects] == list(meshes)
    assert set(np.unique(f.masks)) <= set(range(len(f.objects) + 1))
    assert f.layout.table_z == p.table_z
    for k in range(1, len(f.objects) + 1):
        assert (f.masks == k).sum() > 20  # every placed object is visible
        assert f.color[f.masks == k].mean() > 10


def test_scene_depth_and_masks_agree_with_an_independent_ray_cast(clean_scene):
    meshes, p, f = clean_scene
    geo, owner = _independent_scene(f, meshes)
    rng = np.random.default_rng(0)
    sel = rng.choice(W * H, size=1500, replace=False)
    r = _rays_cam(f.K, W, H).reshape(-1, 3)[sel]
    rb = r @ f.cam_to_base[:3, :3].T
    norm = np.linalg.norm(rb, axis=1)
    origins = np.tile(f.cam_to_base[:3, 3], (len(sel), 1))
    loc, ray_idx, tri_idx = PlainIntersector(geo).intersects_location(origins, rb / norm[:, None],
                                                                      multiple_hits=False)
    expect = np.full(len(sel), np.nan)
    expect_mask = np.zeros(len(sel), dtype=int)
    dist = np.linalg.norm(loc - origins[ray_idx], axis=1)
    expect[ray_idx] = dist / norm[ray_idx]  # camera depth = distance / |(x/z, y/z, 1)|
    expect_mask[ray_idx] = owner[tri_idx]
    got = f.depth.reshape(-1)[sel].astype(np.float64)
    both = np.isfinite(expect) & np.isfinite(got)
    assert (np.isfinite(expect) == np.isfinite(got)).mean() > 0.995
    close = np.abs(got[both] - expect[both]) < 1e-5  # float32 depth storage ~ 6e-8 m
    assert close.mean() > 0.995
    assert (f.masks.reshape(-1)[sel] == expect_mask).mean() > 0.995
    assert len(set(expect_mask[expect_mask > 0])) == len(f.objects)


def test_objects_are_rigid_inside_the_bin_resting_on_the_table_without_overlap(clean_scene):
    meshes, p, f = clean_scene
    cx, cy = p.bin_center
    mgr = trimesh.collision.CollisionManager()
    for obj in f.objects:
        T = obj.pose
        R = T[:3, :3]
        np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-9)
        assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-9)
        np.testing.assert_array_equal(T[3], [0, 0, 0, 1])
        v = meshes[obj.object_id].vertices @ R.T + T[:3, 3]
        assert abs(v[:, 2].min() - p.table_z) < 1e-3
        assert v[:, 0].min() >= cx - p.bin_inner[0] / 2 - 1e-9
        assert v[:, 0].max() <= cx + p.bin_inner[0] / 2 + 1e-9
        assert v[:, 1].min() >= cy - p.bin_inner[1] / 2 - 1e-9
        assert v[:, 1].max() <= cy + p.bin_inner[1] / 2 + 1e-9
        mgr.add_object(obj.object_id, meshes[obj.object_id], transform=T)
    assert not mgr.in_collision_internal()


def test_resting_poses_are_stable_poses_of_the_shapes(clean_scene):
    meshes, p, f = clean_scene
    by_id = {o.object_id: o.pose for o in f.objects}
    # the box rests on one of its faces: one of its axes is vertical
    Rb = by_id["box"][:3, :3]
    assert np.isclose(np.abs(Rb[2]).max(), 1.0, atol=1e-9)
    # the cylinder of height 0.07 > diameter 0.06 still has its axis vertical or horizontal
    zc = abs(by_id["cyl"][:3, :3][2, 2])
    assert np.isclose(zc, 1.0, atol=1e-6) or np.isclose(zc, 0.0, atol=0.05)


def test_same_seed_same_arrays_other_seed_differs():
    meshes = _primitives()
    p = _params()
    a = render_scene(meshes, scene_id="x", params=p, rng=np.random.default_rng(3))
    b = render_scene(meshes, scene_id="x", params=p, rng=np.random.default_rng(3))
    c = render_scene(meshes, scene_id="x", params=p, rng=np.random.default_rng(4))
    assert np.array_equal(a.depth, b.depth, equal_nan=True)
    assert np.array_equal(a.masks, b.masks) and np.array_equal(a.color, b.color)
    assert all(np.array_equal(x.pose, y.pose) for x, y in zip(a.objects, b.objects))
    assert not np.array_equal(a.depth, c.depth, equal_nan=True)
    assert not np.array_equal(a.masks, c.masks)


def test_objects_that_do_not_fit_are_dropped_and_masks_follow_the_placed_ones():
    meshes = {"huge": trimesh.creation.box(extents=(0.6, 0.5, 0.05)), **_primitives()}
    f = render_scene(meshes, scene_id="d", params=_params(**CLEAN), rng=np.random.default_rng(1))
    ids = [o.object_id for o in f.objects]
    assert "huge" not in ids and ids == list(_primitives())
    assert f.masks.max() == len(ids)


def test_flat_mesh_is_refused():
    quad = trimesh.Trimesh([[0, 0, 0], [0.05, 0, 0], [0.05, 0.05, 0], [0, 0.05, 0]],
                           [[0, 1, 2], [0, 2, 3]])
    with pytest.raises(BadInput, match="flat|hull"):
        render_scene({"q": quad}, scene_id="f", params=_params(), rng=np.random.default_rng(0))


# --------------------------------------------------------------------------- noise


@pytest.mark.parametrize("z", [0.5, 1.5, 3.0])
def test_depth_noise_sigma_grows_as_a_plus_b_z_squared(z):
    a, b = 0.001, 0.002
    p = RenderParams(noise_a=a, noise_b=b, edge_hole_prob=0.0, reflective_hole_prob=0.0)
    flat = np.full((480, 640), z)
    noisy = add_sensor_noise(flat, reflective=None, params=p, rng=np.random.default_rng(5))
    e = noisy.astype(np.float64) - z
    sigma = a + b * z * z
    assert np.isfinite(e).all()
    assert abs(e.mean()) < 5 * sigma / math.sqrt(e.size)
    assert e.std() == pytest.approx(sigma, rel=0.01)


def test_rendered_bin_floor_noise_matches_sigma_at_the_camera_height():
    h = 0.9
    p = _params(camera_height_m=h, noise_a=0.001, noise_b=0.003, edge_hole_prob=0.0,
                reflective_hole_prob=0.0, color_noise=0.0)
    clean = render_scene({}, scene_id="e", params=_params(camera_height_m=h, **CLEAN),
                         rng=np.random.default_rng(2))
    noisy = render_scene({}, scene_id="e", params=p, rng=np.random.default_rng(2))
    floor = np.abs(clean.depth - h) < 1e-9  # straight down: the floor is at depth h exactly
    assert floor.sum() > 2000
    e = noisy.depth[floor].astype(np.float64) - h
    assert e.std() == pytest.approx(0.001 + 0.003 * h * h, rel=0.05)


def test_edge_holes_are_next_to_depth_jumps():
    meshes = _primitives()
    clean = render_scene(meshes, scene_id="e", params=_params(**CLEAN), rng=np.random.default_rng(9))
    holes = render_scene(meshes, scene_id="e", params=_params(**{**CLEAN, "edge_hole_prob": 1.0}),
                         rng=np.random.default_rng(9))
    z = clean.depth.astype(np.float64)
    jump = 0.01
    e = np.zeros(z.shape, bool)
    dh = np.abs(np.diff(z, axis=1)) > jump
    dv = np.abs(np.diff(z, axis=0)) > jump
    e[:, 1:] |= dh
    e[:, :-1] |= dh
    e[1:] |= dv
    e[:-1] |= dv
    new_holes = np.isnan(holes.depth) & np.isfinite(clean.depth)
    assert e.sum() > 100
    assert np.array_equal(new_holes & ~e, np.zeros_like(e))  # holes only at edges
    assert (new_holes[e]).all()  # with probability 1 every jump pixel is a hole


def test_reflective_objects_lose_the_stated_fraction_of_pixels():
    meshes = _primitives()
    q = 0.3
    p = _params(**{**CLEAN, "reflective_fraction": 1.0, "reflective_hole_prob": q})
    f = render_scene(meshes, scene_id="r", params=p, rng=np.random.default_rng(11))
    assert all(o.reflective for o in f.objects)
    obj = f.masks > 0
    frac = np.isnan(f.depth[obj]).mean()
    n = obj.sum()
    assert abs(frac - q) < 4 * math.sqrt(q * (1 - q) / n)
    assert not np.isnan(f.depth[~obj]).any()
    none = render_scene(meshes, scene_id="r", params=_params(**CLEAN, reflective_fraction=0.0),
                        rng=np.random.default_rng(11))
    assert not any(o.reflective for o in none.objects)
    assert not np.isnan(none.depth).any()


# --------------------------------------------------------------------------- looks, choice


def test_object_look_is_a_pure_function_of_the_id():
    a, b = object_look("003_cracker_box"), object_look("003_cracker_box")
    assert all(np.array_equal(a[k], b[k]) for k in a)
    c = object_look("011_banana")
    assert not np.array_equal(a["color_a"], c["color_a"])
    # the same object has the same albedo pattern in two scenes (same pixels up to shading)
    meshes = {"box": _primitives()["box"]}
    p = _params(**CLEAN)
    f1 = render_scene(meshes, scene_id="a", params=p, rng=np.random.default_rng(1))
    f2 = render_scene(meshes, scene_id="b", params=p, rng=np.random.default_rng(2))
    look = object_look("box")
    ref = np.stack([look["color_a"], look["color_b"]])
    ref = ref / ref.sum(axis=1, keepdims=True)
    for f in (f1, f2):
        c = f.color[f.masks == 1].astype(float)
        c = c[c.sum(axis=1) > 60]  # dark pixels: chromaticity dominated by 8-bit rounding
        chrom = c / c.sum(axis=1, keepdims=True)  # shading scales the albedo: chromaticity stays
        d = np.linalg.norm(chrom[:, None, :] - ref[None], axis=2)
        assert (d.min(axis=1) < 0.03).mean() > 0.99
        which = d.argmin(axis=1)
        assert 0.05 < which.mean() < 0.95  # both colours of the pattern are visible


def test_choose_objects_draws_a_count_in_range_without_repeats():
    ids = [f"o{i}" for i in range(10)]
    p = RenderParams(objects_per_scene=(3, 6))
    rng = np.random.default_rng(0)
    counts = set()
    for _ in range(50):
        got = choose_objects(ids, p, rng)
        assert 3 <= len(got) <= 6 and len(set(got)) == len(got) and set(got) <= set(ids)
        counts.add(len(got))
    assert counts == {3, 4, 5, 6}


# --------------------------------------------------------------------------- harder scenes


def _base_points(f: Frame) -> np.ndarray:
    """Base-frame points of a frame's depth (H, W, 3), back-projected here with K."""
    r = _rays_cam(f.K, f.depth.shape[1], f.depth.shape[0])
    pc = r * f.depth.astype(np.float64)[..., None]
    return pc @ f.cam_to_base[:3, :3].T + f.cam_to_base[:3, 3]


def test_new_params_at_their_defaults_leave_the_default_render_unchanged():
    meshes = _primitives()
    old = render_scene(meshes, scene_id="x", params=_params(), rng=np.random.default_rng(3))
    # the new fields spelled out at their defaults, and inert ones (no distractor, no holes) moved
    for kw in (dict(distractor=None, distractor_size_m=None, distractor_height_m=None,
                    distractor_gap_m=0.02, hole_fraction=0.0, hole_blob_px=6.0),
               dict(distractor_gap_m=0.5, distractor_height_m=0.2, hole_blob_px=30.0)):
        new = render_scene(meshes, scene_id="x", params=_params(**kw), rng=np.random.default_rng(3))
        assert np.array_equal(old.depth, new.depth, equal_nan=True)
        assert np.array_equal(old.masks, new.masks) and np.array_equal(old.color, new.color)
        assert all(np.array_equal(a.pose, b.pose) for a, b in zip(old.objects, new.objects))
        assert new.layout.distractor is None
    # (numbers recorded from an earlier renderer were pinned here; they moved with the
    # environment alone: the committed renderer of 2026-12-18 gives other mask counts and
    # placements with the dependencies of 2026-12-25, so they tested the environment, not the
    # code. The comparison above, every new field at its default or inert against a render
    # without them, is what the test is about.)


def _distractor_pixels(f: Frame) -> np.ndarray:
    """Pixels whose back-projected point stands inside the layout's distractor footprint above
    the table (nothing else stands there: it is outside the bin)."""
    code, x, y, sx, sy, hgt = f.layout.distractor
    P = _base_points(f)
    dx, dy = P[..., 0] - x, P[..., 1] - y
    with np.errstate(invalid="ignore"):
        inside = (np.hypot(dx, dy) <= 0.5 * sx + 1e-3 if code == 1
                  else (np.abs(dx) <= 0.5 * sx + 1e-3) & (np.abs(dy) <= 0.5 * sy + 1e-3))
        return inside & (P[..., 2] > f.layout.table_z + 1e-4)


@pytest.mark.parametrize("kind", ["turntable", "robot_base"])
def test_distractor_stands_beside_the_bin_at_the_right_image_edge_with_mask_0(kind):
    meshes = _primitives()
    p = RenderParams(distractor=kind, **CLEAN)  # the default camera, 640 x 480
    f = render_scene(meshes, scene_id="d", params=p, rng=np.random.default_rng(3))
    plain = render_scene(meshes, scene_id="d", params=RenderParams(**CLEAN),
                         rng=np.random.default_rng(3))
    code, x, y, sx, sy, hgt = f.layout.distractor
    size, height = {"turntable": (0.24, 0.08), "robot_base": (0.15, 0.35)}[kind]
    assert (code, sx, sy, hgt) == ({"turntable": 1.0, "robot_base": 2.0}[kind], size, size, height)
    assert f.layout.distractor_kind == kind
    # beside the bin: clear of the +x wall's outer face by the gap
    wall_out = p.bin_center[0] + p.bin_inner[0] / 2 + p.bin_wall
    assert x - sx / 2 >= wall_out + p.distractor_gap_m - 1e-12
    # straddling the right border at the height of its top (tilt 0: image x = base x), unless
    # that would put it into the bin
    border = p.bin_center[0] + (p.camera_height_m - height) * (p.width - 0.5 - p.K[0, 2]) / p.fx
    assert x == pytest.approx(max(border, wall_out + p.distractor_gap_m + sx / 2), abs=1e-12)
    assert y == pytest.approx(p.bin_center[1], abs=1e-12)
    # not an object: same objects and poses as without it, mask 0 on its pixels
    assert [o.object_id for o in f.objects] == [o.object_id for o in plain.objects]
    assert all(np.array_equal(a.pose, b.pose) for a, b in zip(f.objects, plain.objects))
    px = _distractor_pixels(f)
    share = px.mean()
    assert 0.03 < share < 0.15
    assert (f.masks[px] == 0).all()
    assert np.array_equal(f.masks, plain.masks)  # it hides nothing of the objects either
    cols = np.flatnonzero(px.any(axis=0))
    assert cols.max() == p.width - 1 and cols.min() > p.width / 2  # at the right image edge
    rgb = f.color[px].astype(int)
    assert np.abs(rgb - rgb.mean(axis=1, keepdims=True)).max() <= 1  # grey
    z = _base_points(f)[..., 2][px] - p.table_z
    assert z.max() <= height + 1e-6
    if kind == "turntable":
        # its top is a plane parallel to the table at the configured height, half in view
        top = np.abs(z - height) < 1e-6
        assert top.mean() > 0.7
        r_px = (sx / 2) * p.fx / (p.camera_height_m - height)
        assert top.sum() == pytest.approx(0.5 * math.pi * r_px ** 2, rel=0.05)
    else:
        # a column rising out of view: its inner face rises from behind the +x wall (which
        # hides its foot) to far above the bin
        assert z.min() < p.bin_height and z.max() > 0.3
    # the ``frames`` row keeps it (13 numbers in a variable-length layout column)
    row, arrays = frame_record(f, source="s", kind="rendered")
    assert len(row["layout"]) == 13
    pa_type = FRAMES.schema.field("layout").type
    col = pa.array([row["layout"], row["layout"][:7], None], type=pa_type)
    assert col[0].as_py() == row["layout"] and col[2].as_py() is None
    assert layout_from_list(col[1].as_py()).distractor is None
    back = frame_from_record(row, arrays).layout
    assert back.distractor == f.layout.distractor and back.distractor_kind == kind


def test_distractor_params_are_checked():
    with pytest.raises(ValueError, match="distractor"):
        RenderParams(distractor="chair")
    with pytest.raises(ValueError, match="round"):
        RenderParams(distractor="turntable", distractor_size_m=(0.2, 0.3))
    with pytest.raises(ValueError, match="height"):
        RenderParams(distractor="robot_base", distractor_height_m=0.8)
    p = RenderParams(distractor="turntable", distractor_size_m=0.2, distractor_height_m=0.06)
    assert p.distractor_size_m == (0.2, 0.2) and p.distractor_height_m == 0.06
    for bad in (1.0, -0.1):
        with pytest.raises(ValueError, match="hole_fraction"):
            RenderParams(hole_fraction=bad)
    with pytest.raises(ValueError, match="bin_height"):
        RenderParams(bin_height=-0.01)


@pytest.mark.parametrize("tilt", [0.0, 30.0, 45.0])
def test_tabletop_scene_has_no_bin_and_keeps_the_objects_in_view(tilt):
    meshes = _primitives()
    bin_ = render_scene(meshes, scene_id="t", params=RenderParams(camera_tilt_deg=tilt, **CLEAN),
                        rng=np.random.default_rng(5))
    p = RenderParams(camera_tilt_deg=tilt, bin_height=0.0, **CLEAN)
    f = render_scene(meshes, scene_id="t", params=p, rng=np.random.default_rng(5))
    assert f.layout.bin_height == 0.0
    # the same placement without walls
    assert [o.object_id for o in f.objects] == [o.object_id for o in bin_.objects]
    assert all(np.array_equal(a.pose, b.pose) for a, b in zip(f.objects, bin_.objects))
    height = {}
    for name, fr in (("bin", bin_), ("table", f)):
        z = _base_points(fr)[..., 2] - p.table_z
        bg = (fr.masks == 0) & np.isfinite(fr.depth)
        height[name] = z[bg]
    assert (height["bin"] > 0.01).sum() > 1000  # the walls, seen in the bin scene
    np.testing.assert_allclose(height["table"], 0.0, atol=1e-6)  # only table: no bin pixels
    # oblique views of the table still show every object whole: all its vertices project into
    # the image, and it has pixels
    R, c = f.cam_to_base[:3, :3], f.cam_to_base[:3, 3]
    for k, o in enumerate(f.objects, start=1):
        v = meshes[o.object_id].vertices @ o.pose[:3, :3].T + o.pose[:3, 3]
        uvw = ((v - c) @ R) @ f.K.T
        uv = uvw[:, :2] / uvw[:, 2:]
        assert (uv >= 0).all() and (uv[:, 0] <= p.width - 1).all() and (uv[:, 1] <= p.height - 1).all()
        assert (f.masks == k).sum() > 100


def test_hole_fraction_removes_that_share_of_the_valid_pixels_in_blobs():
    meshes = _primitives()
    f0 = render_scene(meshes, scene_id="h", params=RenderParams(), rng=np.random.default_rng(3))
    f3 = render_scene(meshes, scene_id="h", params=RenderParams(hole_fraction=0.3),
                      rng=np.random.default_rng(3))
    inv0, inv3 = np.isnan(f0.depth), np.isnan(f3.depth)
    added = inv3.mean() - inv0.mean()
    assert abs(added - 0.3) <= 0.03
    assert abs(inv3.mean() - 0.3) <= 0.03  # ~30 % of the image invalid
    # exactly that share of the valid pixels, on top of the existing holes, nothing else moved
    assert (inv3[inv0]).all()
    assert (inv3 & ~inv0).sum() == round(0.3 * (~inv0).sum())
    keep = ~inv3
    assert np.array_equal(f0.depth[keep], f3.depth[keep])
    assert np.array_equal(f0.color, f3.color) and np.array_equal(f0.masks, f3.masks)
    # blobs, not salt: a new hole's right neighbour is a new hole far more often than 30 %

    def same_right(h):
        return (h[:, :-1] & h[:, 1:]).sum() / h[:, :-1].sum()

    new = inv3 & ~inv0
    small = render_scene(meshes, scene_id="h", params=RenderParams(hole_fraction=0.3,
                                                                  hole_blob_px=2.0),
                         rng=np.random.default_rng(3))
    new_small = np.isnan(small.depth) & ~inv0
    assert same_right(new_small) > 0.6
    assert same_right(new) > same_right(new_small) > 0.6


def test_add_depth_holes_draws_nothing_at_zero_and_counts_exactly():
    z = np.full((60, 80), 0.7, np.float32)
    z[:, :10] = np.nan
    rng = np.random.default_rng(1)
    out = add_depth_holes(z, params=RenderParams(), rng=rng)
    assert np.array_equal(out, z, equal_nan=True) and out is not z
    assert rng.random() == np.random.default_rng(1).random()  # nothing drawn
    out = add_depth_holes(z, params=RenderParams(hole_fraction=0.25), rng=np.random.default_rng(2))
    assert out.dtype == np.float32
    assert np.isnan(out[:, :10]).all()
    assert np.isnan(out[:, 10:]).sum() == round(0.25 * 60 * 70)
