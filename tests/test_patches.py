"""Patch extraction against flat and spherical surfaces; the patch_pairs join."""
import numpy as np
import pyarrow as pa
import pytest
import trimesh

from graspforge.schemas import PATCH_PAIRS, disc_size
from graspforge.stages.mesh.grasps import GraspParams, grasps_from_user
from graspforge.stages.mesh.patch_pairs import disc_mask, join_patch_pairs
from graspforge.stages.mesh.patches import PatchParams, extract_patches, pixel_offsets
from graspforge.stages.mesh.robustness import RobustnessParams, label_robustness


def _user(mesh, center, axis, approach):
    t = pa.table({"center": [list(center)], "axis": [list(axis)], "approach": [list(approach)],
                  "width": [0.05]})
    return grasps_from_user(mesh, t, object_id="o", origin="user", params=GraspParams())


def test_flat_faces_give_zero_depth():
    box = trimesh.creation.box(extents=(0.04, 0.06, 0.06))
    g = _user(box, (0, 0, 0), (1, 0, 0), (0, 0, 1))
    p = extract_patches(box, g)
    assert p.depth.shape == (1, 2, 15, 15) and p.depth.dtype == np.float32
    disc = disc_mask()
    assert disc.sum() == disc_size() == 177
    for side in (0, 1):
        assert p.mask[0, side][disc].all()
        assert np.abs(p.depth[0, side][disc]).max() <= 1e-9


def test_small_face_misses_hold_sentinel():
    box = trimesh.creation.box(extents=(0.04, 0.03, 0.03))
    g = _user(box, (0, 0, 0), (1, 0, 0), (0, 0, 1))
    p = extract_patches(box, g, params=PatchParams(sentinel_m=0.05))
    off = pixel_offsets(15, 0.05)
    inside = (np.abs(off[..., 0]) < 0.015) & (np.abs(off[..., 1]) < 0.015)
    for side in (0, 1):
        assert np.array_equal(p.mask[0, side], inside)
        assert np.all(p.depth[0, side][~inside] == np.float32(0.05))
        assert np.abs(p.depth[0, side][inside]).max() <= 1e-9


def test_sphere_depth_follows_closed_form():
    r = 0.03
    s = trimesh.creation.icosphere(subdivisions=5, radius=r)
    g = _user(s, (0, 0, 0), (0, 0, 1), (1, 0, 0))  # contact 1 at the south pole
    p = extract_patches(s, g)
    off = pixel_offsets(15, 0.05)
    rho = np.hypot(off[..., 0], off[..., 1])
    expect = r - np.sqrt(np.maximum(r**2 - rho**2, 0))
    disc = disc_mask()
    assert (rho[disc] < r).all()
    for side in (0, 1):
        assert p.mask[0, side][disc].all()
        assert np.abs(p.depth[0, side][disc] - expect[disc]).max() < 5e-5  # faceting
    # the orientation rule: rows follow the approach (+x here); the sphere is symmetric, so
    # check on a box offset along x instead
    box = trimesh.creation.box(extents=(0.02, 0.06, 0.04))
    box.apply_translation((0.02, 0, 0))  # occupies x in [0.01, 0.03]
    gb = _user(box, (0.02, 0, 0), (0, 0, 1), (1, 0, 0))
    pb = extract_patches(box, gb).mask[0, 0]
    assert np.array_equal(pb, (off[..., 0] > -0.01) & (off[..., 0] < 0.01)
                          & (np.abs(off[..., 1]) < 0.03))


def test_join_patch_pairs():
    box = trimesh.creation.box(extents=(0.04, 0.06, 0.06))
    t = pa.table({"center": [[0, 0, 0], [0, 0.01, 0]], "axis": [[1, 0, 0], [1, 0, 0]],
                  "width": [0.04, 0.04]})
    g = grasps_from_user(box, t, object_id="o", origin="user", params=GraspParams())
    rob = label_robustness(box, g, params=RobustnessParams(), rng=np.random.default_rng(0))
    p = extract_patches(box, g)
    obj = {"com": [0.0, 0.0, 0.0]}
    out = join_patch_pairs(obj, g, rob.take([1, 0]), p)  # labels in another order still join
    assert out.schema.equals(PATCH_PAIRS.schema)
    assert out.column("grasp_id").to_pylist() == g.column("grasp_id").to_pylist()
    assert out.column("n_success").to_pylist() == rob.column("n_success").to_pylist()
    assert np.allclose(out.column("com_distance").to_numpy(), [0.0, 0.01])
    d1 = np.array(out.column("d1").to_pylist(), dtype=np.float32)
    assert np.array_equal(d1, p.depth[:, 0][:, disc_mask()])
    hit = out.column("d1_hit_fraction").to_numpy()
    assert hit[0] == 1.0 and 0.5 < hit[1] < 1.0  # the off-centre grasp's disc overhangs the face
    assert np.allclose(hit, p.mask[:, 0][:, disc_mask()].mean(axis=1))
    with pytest.raises(ValueError, match="do not match"):
        join_patch_pairs(obj, g, rob.slice(0, 1), p)


def test_missing_contacts_hold_sentinel_and_do_not_disturb_other_grasps():
    box = trimesh.creation.box(extents=(0.04, 0.06, 0.06))
    t = pa.table({"center": [[0, 0.5, 0], [0, 0.01, 0]], "axis": [[1, 0, 0], [1, 0, 0]],
                  "approach": [[0, 0, 1], [0, 0, 1]], "width": [0.04, 0.04]})
    g = grasps_from_user(box, t, object_id="o", origin="user", params=GraspParams())
    assert np.isnan(np.array(g.column("c1").to_pylist()[0], dtype=float)).all()
    p = extract_patches(box, g, params=PatchParams(sentinel_m=0.05))
    assert not p.mask[0].any() and np.all(p.depth[0] == np.float32(0.05))
    alone = extract_patches(box, g.slice(1, 1), params=PatchParams(sentinel_m=0.05))
    assert np.array_equal(p.depth[1], alone.depth[0]) and np.array_equal(p.mask[1], alone.mask[0])
    assert p.mask[1][:, 7, 7].all()
