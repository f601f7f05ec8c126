"""Antipodal sampling, user grasps and gripper collision checks against analytic geometry."""
import dataclasses

import numpy as np
import pyarrow as pa
import pytest
import trimesh

from graspforge.schemas import GRASPS
from graspforge.stages.common.randomness import hash_ids
from graspforge.stages.common.tables import column_vec3
from graspforge.stages.common.gripper import FRANKA_PANDA, GripperSpec, gripper_boxes, load_gripper
from graspforge.stages.common.normals import NormalParams
from graspforge.stages.mesh.grasps import GraspParams, grasps_from_user, sample_grasps

REPO = __import__("pathlib").Path(__file__).resolve().parents[1]


def _sample(mesh, seed=0, **kw):
    return sample_grasps(mesh, object_id="obj", params=GraspParams(**kw),
                         rng=np.random.default_rng(seed))


def _user(mesh, centers, axes, approaches=None, width=0.05):
    cols = {"center": pa.array(np.asarray(centers, float).tolist(), pa.list_(pa.float64())),
            "axis": pa.array(np.asarray(axes, float).tolist(), pa.list_(pa.float64())),
            "width": pa.array(np.full(len(centers), width))}
    if approaches is not None:
        cols["approach"] = pa.array([None if a is None else list(a) for a in approaches],
                                    pa.list_(pa.float64()))
    return grasps_from_user(mesh, pa.table(cols), object_id="obj", origin="user",
                            params=GraspParams())


def test_box_grasps_are_across_parallel_faces():
    ext = np.array([0.04, 0.06, 0.1])  # the 0.1 m side is wider than the 0.08 m opening
    box = trimesh.creation.box(extents=ext)
    g = _sample(box, n_grasps=100)
    assert g.schema.equals(GRASPS.schema) and g.num_rows == 100
    n1, n2 = column_vec3(g, "n1"), column_vec3(g, "n2")
    v, c1, c2 = column_vec3(g, "axis"), column_vec3(g, "c1"), column_vec3(g, "c2")
    k = np.argmax(np.abs(n1), axis=1)
    # normals are exact face normals of parallel faces
    assert np.allclose(np.abs(n1).max(axis=1), 1.0, atol=1e-12)
    assert np.allclose(n2, -n1, atol=1e-12)
    assert not (k == 2).any(), "no grasp across the 0.1 m side"
    # the contacts lie on the two faces: their separation along the face normal is the extent
    sep = np.abs(np.einsum("ij,ij->i", c2 - c1, n1))
    assert np.allclose(sep, ext[k], atol=1e-9)
    width = g.column("width").to_numpy()
    assert np.allclose(width, ext[k] / np.abs(np.einsum("ij,ij->i", v, n1)), atol=1e-9)
    assert (width <= 0.08).all()
    # axis within the friction cone of both contacts
    half = np.arctan(0.5)
    assert (g.column("antipodality").to_numpy() <= half + 1e-12).all()
    assert np.allclose(column_vec3(g, "center"), 0.5 * (c1 + c2))
    si = g.column("sample_index").to_numpy()
    assert (np.diff(si) > 0).all()
    assert np.array_equal(g.column("grasp_id").to_numpy(), hash_ids("obj", "antipodal", si))
    appr = column_vec3(g, "approach")
    assert np.allclose(np.einsum("ij,ij->i", appr, v), 0, atol=1e-12)
    assert (g.column("n_free_approaches").to_numpy() >= 1).all()


def test_user_grasp_across_box_faces_is_exact():
    box = trimesh.creation.box(extents=(0.04, 0.06, 0.07))
    # approach −y: the palm (0.03–0.07 m behind the centre) stays clear of the box, which ends
    # 0.02 m from the centre on that side
    g = _user(box, [[0.0, 0.01, -0.005]], [[1.0, 0, 0]], [[0, -1.0, 0]])
    assert g.schema.equals(GRASPS.schema)
    assert np.allclose(column_vec3(g, "c1"), [[-0.02, 0.01, -0.005]], atol=1e-12)
    assert np.allclose(column_vec3(g, "c2"), [[0.02, 0.01, -0.005]], atol=1e-12)
    assert np.allclose(column_vec3(g, "n1"), [[-1, 0, 0]]) and np.allclose(column_vec3(g, "n2"), [[1, 0, 0]])
    assert g.column("width").to_numpy()[0] == pytest.approx(0.04, abs=1e-12)
    assert g.column("antipodality").to_numpy()[0] == pytest.approx(0.0, abs=1e-7)
    assert g.column("approach_index").to_pylist() == [-1]
    assert g.column("n_free_approaches").to_pylist() == [1]


def test_sphere_contacts_on_surface():
    r = 0.03
    s = trimesh.creation.icosphere(subdivisions=4, radius=r)
    g = _sample(s, n_grasps=100)
    assert g.num_rows == 100
    sag = r * (1 - np.cos(np.max(s.face_angles)))  # generous faceting bound
    for c in ("c1", "c2"):
        rad = np.linalg.norm(column_vec3(g, c), axis=1)
        assert (rad <= r + 1e-12).all() and (rad >= r - sag).all()
    assert (g.column("width").to_numpy() <= 2 * r + 1e-12).all()


def test_cylinder_diameter_width():
    r, sections = 0.02, 256
    cyl = trimesh.creation.cylinder(radius=r, height=0.1, sections=sections)
    phi = np.linspace(0, np.pi, 7)
    axes = np.stack([np.cos(phi), np.sin(phi), np.zeros_like(phi)], axis=1)
    centers = np.zeros((len(phi), 3)); centers[:, 2] = np.linspace(-0.03, 0.03, len(phi))
    g = _user(cyl, centers, axes)
    w = g.column("width").to_numpy()
    assert (w <= 2 * r + 1e-12).all() and (w >= 2 * r * np.cos(np.pi / sections) - 1e-12).all()


def test_dedup_metric_holds_and_seed_determinism():
    box = trimesh.creation.box(extents=(0.03, 0.03, 0.03))
    g = _sample(box, seed=5, n_grasps=150, dedup_threshold=0.004)
    x, v = column_vec3(g, "center"), column_vec3(g, "axis")
    d = (np.linalg.norm(x[:, None] - x[None], axis=2)
         + 0.05 * (2 / np.pi) * np.arccos(np.clip(np.abs(v @ v.T), 0, 1)))
    np.fill_diagonal(d, np.inf)
    assert d.min() >= 0.004
    again = _sample(box, seed=5, n_grasps=150, dedup_threshold=0.004)
    assert g.equals(again)
    assert not g.equals(_sample(box, seed=6, n_grasps=150, dedup_threshold=0.004))


def test_sample_index_does_not_depend_on_round_size():
    m = trimesh.creation.box(extents=(0.05, 0.04, 0.06))
    small = _sample(m, seed=1, n_grasps=20)
    big = _sample(m, seed=1, n_grasps=60, oversample=7)
    assert small.num_rows == 20
    assert small.equals(big.slice(0, 20))


def _palm_max_z(a, x=np.array([1.0, 0, 0]), spec=FRANKA_PANDA):
    """Highest z of the palm box for approach a (analytic: centre + half extents)."""
    y = np.cross(a, x)
    zc = (spec.center_depth_m - spec.finger_length_m - spec.palm_size_m[2] / 2) * a[2]
    return zc + 0.5 * (spec.palm_size_m[0] * abs(x[2]) + spec.palm_size_m[1] * abs(y[2])
                       + spec.palm_size_m[2] * abs(a[2]))


def test_collision_free_in_space_and_rejected_by_a_ceiling():
    cube = trimesh.creation.box(extents=(0.04, 0.04, 0.04))
    free = _user(cube, [[0, 0, 0]], [[1.0, 0, 0]])
    assert free.column("n_free_approaches").to_pylist() == [8]
    assert free.column("approach_index").to_pylist() == [0]
    # documented basis for axis +x: u = +y (least-aligned world axis, lower index), w = x × y = z
    assert np.allclose(column_vec3(free, "approach"), [[0, 1, 0]])

    ceiling = trimesh.creation.box(extents=(0.3, 0.3, 0.002))
    ceiling.apply_translation((0, 0, 0.051))
    scene = trimesh.util.concatenate([cube, ceiling])
    phi = 2 * np.pi * np.arange(8) / 8
    approaches = np.stack([np.zeros(8), np.cos(phi), np.sin(phi)], axis=1)
    expect_free = np.array([_palm_max_z(a) < 0.05 for a in approaches])
    assert 0 < expect_free.sum() < 8  # the test exercises both outcomes
    g = _user(scene, [[0, 0, 0]], [[1.0, 0, 0]])
    assert g.column("n_free_approaches").to_pylist() == [int(expect_free.sum())]
    assert g.column("approach_index").to_pylist() == [int(np.argmax(expect_free))]
    # given approaches: from above (−z, palm into the ceiling) vs from below
    g2 = _user(scene, [[0, 0, 0], [0, 0, 0]], [[1.0, 0, 0]] * 2, [[0, 0, -1.0], [0, 0, 1.0]])
    assert g2.column("n_free_approaches").to_pylist() == [0, 1]
    # a wall right where the +x finger goes rejects every approach
    wall = trimesh.creation.box(extents=(0.004, 0.2, 0.2))
    wall.apply_translation((0.045, 0, 0))
    g3 = _user(trimesh.util.concatenate([cube, wall]), [[0, 0, 0]], [[1.0, 0, 0]])
    assert g3.column("n_free_approaches").to_pylist() == [0]
    # and sampling on cube + wall keeps no grasp whose +x-side finger would sit in the wall
    gs = _sample(trimesh.util.concatenate([cube, wall]), n_grasps=50)
    n1 = column_vec3(gs, "n1")
    c = column_vec3(gs, "center")
    across_x = np.abs(n1[:, 0]) > 0.99
    assert not (across_x & (np.abs(c[:, 0]) < 0.021)).any()


def test_gripper_boxes_frame_and_spec_file():
    import yaml

    spec = load_gripper(yaml.safe_load((REPO / "catalog" / "grippers" / "franka_panda.yaml").read_text()))
    assert spec == FRANKA_PANDA
    rot, ctr, size = gripper_boxes(np.zeros((1, 3)), np.array([[1.0, 0, 0]]),
                                   np.array([[0, 0, 1.0]]), spec)
    assert np.allclose(rot[0, 0], np.eye(3))
    # inner finger faces at ±max_opening/2, fingertips center_depth ahead of the centre
    assert ctr[0, 1, 0] - size[1, 0] / 2 == pytest.approx(0.04)
    assert ctr[0, 0, 0] + size[0, 0] / 2 == pytest.approx(-0.04)
    assert ctr[0, 0, 2] + size[0, 2] / 2 == pytest.approx(spec.center_depth_m)
    # palm behind the finger bases
    assert ctr[0, 2, 2] + size[2, 2] / 2 == pytest.approx(spec.center_depth_m - spec.finger_length_m)
    with pytest.raises(ValueError, match="max_opening_m"):
        GripperSpec.from_mapping({**yaml.safe_load((REPO / "catalog/grippers/franka_panda.yaml").read_text()),
                                  "max_opening_m": -1})
    with pytest.raises(ValueError, match="unknown gripper keys"):
        GripperSpec.from_mapping({"max_opening": 0.08})


def test_user_grasp_without_contact_and_empty_inputs():
    from graspforge.schemas import PATCH_PAIRS, ROBUSTNESS
    from graspforge.stages.mesh.patch_pairs import join_patch_pairs
    from graspforge.stages.mesh.patches import extract_patches
    from graspforge.stages.mesh.robustness import RobustnessParams, label_robustness

    cube = trimesh.creation.box(extents=(0.04, 0.04, 0.04))
    g = _user(cube, [[0, 0.5, 0]], [[1.0, 0, 0]], width=0.03)  # the line misses the cube
    assert g.schema.equals(GRASPS.schema)
    assert np.isnan(column_vec3(g, "c1")).all() and np.isnan(column_vec3(g, "n2")).all()
    assert g.column("width").to_pylist() == [0.03]
    assert np.allclose(column_vec3(g, "center"), [[0, 0.5, 0]])
    p = extract_patches(cube, g)
    assert not p.mask.any()
    rob = label_robustness(cube, g, params=RobustnessParams(), rng=np.random.default_rng(0))
    assert rob.column("n_success").to_pylist() == [0]
    # empty inputs give empty, schema-exact outputs
    tiny = trimesh.creation.box(extents=(0.001, 0.001, 0.001))  # narrower than min_contact_dist (2 mm)
    e = _sample(tiny, n_grasps=10, max_rounds=1)
    assert e.num_rows == 0 and e.schema.equals(GRASPS.schema)
    r0 = label_robustness(tiny, e, params=RobustnessParams(), rng=np.random.default_rng(0))
    assert r0.num_rows == 0 and r0.schema.equals(ROBUSTNESS.schema)
    p0 = extract_patches(tiny, e)
    assert p0.depth.shape == (0, 2, 15, 15)
    j0 = join_patch_pairs({"com": [0, 0, 0]}, e, r0, p0)
    assert j0.num_rows == 0 and j0.schema.equals(PATCH_PAIRS.schema)


def test_grasp_params_accept_gripper_mapping():
    import yaml

    m = yaml.safe_load((REPO / "catalog" / "grippers" / "franka_panda.yaml").read_text())
    assert GraspParams(gripper=m).gripper == FRANKA_PANDA
    with pytest.raises(ValueError, match="center_depth_m"):
        GraspParams(gripper={**m, "center_depth_m": 0.1})


def _cup(radius=0.03, height=0.08, wall=0.003, sections=64) -> trimesh.Trimesh:
    """A tube with a bottom (walls ``wall`` thick), open at the top."""
    tube = trimesh.creation.annulus(r_min=radius - wall, r_max=radius, height=height, sections=sections)
    bottom = trimesh.creation.cylinder(radius=radius - wall, height=wall, sections=sections)
    bottom.apply_translation([0, 0, -0.5 * height + 0.5 * wall])
    return trimesh.util.concatenate([tube, bottom])


def _rules(g) -> np.ndarray:
    return np.asarray(g.column("contact_rule").to_pylist())


def test_thin_walled_tube_is_grasped_both_ways():
    """A 2 mm-walled tube (outer diameter 64 mm). A2 as first written (first exit only, 1 cm
    minimum) finds (almost) nothing; as revised, first-exit pairs pinch the wall (one contact
    on each side of it) and outermost pairs close across the whole tube."""
    r_in, r_out = 0.030, 0.032
    tube = trimesh.creation.annulus(r_min=r_in, r_max=r_out, height=0.05, sections=128)
    old = _sample(tube, n_grasps=50, contact_rules=("first_exit",), min_contact_dist=0.01)
    assert old.num_rows <= 2
    g = _sample(tube, n_grasps=100)
    rules = _rules(g)
    assert set(rules) == {"first_exit", "outermost"}
    c1, c2 = column_vec3(g, "c1"), column_vec3(g, "c2")
    r1, r2 = (np.linalg.norm(c[:, :2], axis=1) for c in (c1, c2))
    side = np.abs(column_vec3(g, "axis")[:, 2]) < 0.9  # not through the annulus' top/bottom
    whole = (rules == "outermost") & side
    assert whole.sum() >= 10
    # across the tube: both contacts on the outer wall (faceting tolerance), a long chord
    assert np.allclose(r1[whole], r_out, atol=2e-4) and np.allclose(r2[whole], r_out, atol=2e-4)
    assert np.median(np.linalg.norm((c2 - c1)[whole, :2], axis=1)) > 0.04
    pinch = (rules == "first_exit") & side
    assert pinch.sum() >= 10
    # a pinch of the wall: one contact on each of its sides
    lo, hi = np.minimum(r1, r2)[pinch], np.maximum(r1, r2)[pinch]
    assert np.allclose(lo, r_in, atol=3e-4) and np.allclose(hi, r_out, atol=3e-4)
    # every stored pair is what the open jaws make at the stored centre (the A3 closing)
    from graspforge.stages.common.geometry import intersector
    from graspforge.stages.mesh.robustness import close_jaws
    ct = close_jaws(intersector(tube), column_vec3(g, "center"), column_vec3(g, "axis"), 0.08)
    assert (ct.ok1 & ct.ok2).all()
    assert np.abs(ct.c1 - c1).max() < 1e-6 and np.abs(ct.c2 - c2).max() < 1e-6
    with pytest.raises(ValueError, match="contact_rules"):
        GraspParams(contact_rules=("nearest",))
    assert GraspParams(contact_rules=["outermost", "first_exit"]).contact_rules == ("first_exit", "outermost")


def _boxes_touch(mesh, g, spec, n_points=40000) -> np.ndarray:
    """Independent of fcl: whether any of the 3 gripper boxes (open, at each grasp's stored
    approach) contains one of ``n_points`` points sampled on the surface. (G,) bool."""
    pts, _ = trimesh.sample.sample_surface_even(mesh, n_points, seed=0)
    rot, ctr, size = gripper_boxes(column_vec3(g, "center"), column_vec3(g, "axis"),
                                   column_vec3(g, "approach"), spec)
    local = np.einsum("gbji,gbpj->gbpi", rot, pts[None, None] - ctr[:, :, None])  # (G, 3, P, 3)
    inside = (np.abs(local) <= 0.5 * size[None, :, None, :]).all(axis=-1)
    return inside.any(axis=(1, 2))


def test_cup_wall_pinches_pass_only_where_the_fingers_fit():
    """A cup (a tube with a bottom, 6 cm wide, 3 mm walls). With the Franka's fingers
    (1 × 2 cm) a wall pinch is possible from above: the inner finger fits in the cup. With
    fingers 5 cm wide it is not: every kept grasp then encloses the whole cup. Checked by an
    independent point-in-box test against the surface, not by fcl."""
    cup = _cup()
    g = _sample(cup, n_grasps=150)
    width = g.column("width").to_numpy()
    pinch = width < 0.01
    assert pinch.sum() >= 10 and (~pinch).sum() >= 10
    assert not _boxes_touch(cup, g, FRANKA_PANDA).any()
    wide_fingers = dataclasses.replace(FRANKA_PANDA, finger_width_m=0.05)
    g2 = _sample(cup, n_grasps=150, gripper=wide_fingers)
    assert g2.num_rows >= 50
    assert (g2.column("width").to_numpy() > 0.05).all()  # nothing but whole-cup grasps
    assert not _boxes_touch(cup, g2, wide_fingers).any()


def test_stored_contact_normals_follow_the_surface_on_a_noisy_scan():
    """A 3 cm sphere with 0.3 mm vertex noise (scan-like): the stored normals of the default
    (smoothed over 3 mm) are closer to the true radial normal than the hit faces' normals."""
    sphere = trimesh.creation.icosphere(subdivisions=5, radius=0.03)
    rng = np.random.default_rng(1)
    noisy = trimesh.Trimesh(sphere.vertices + rng.normal(0, 3e-4, sphere.vertices.shape), sphere.faces)
    err = {}
    for mode in ("face", "smoothed"):
        g = _sample(noisy, n_grasps=100, normals=NormalParams(mode=mode))
        c, n = column_vec3(g, "c1"), column_vec3(g, "n1")
        radial = c / np.linalg.norm(c, axis=1, keepdims=True)
        err[mode] = np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", n, radial), -1, 1))).mean()
    assert GraspParams().normals.mode == "smoothed"
    assert err["smoothed"] < 0.5 * err["face"], err


def _fcl_only(collider, centers, axes, approaches):
    """Reference: every pose through fcl, box by box (no vectorised proof)."""
    import fcl

    rots, ctrs, _ = gripper_boxes(centers, axes, approaches, collider.spec)
    out = np.ones(len(ctrs), dtype=bool)
    for p in range(len(ctrs)):
        for b in range(3):
            collider._boxes[b].setTransform(fcl.Transform(rots[p, 0], ctrs[p, b]))
            if fcl.collide(collider._boxes[b], collider._object, collider._request,
                           fcl.CollisionResult()):
                out[p] = False
                break
    return out


@pytest.mark.parametrize("shape", ["sphere", "ycb_mug"])
def test_vertex_proof_agrees_with_fcl_pose_for_pose(shape):
    from graspforge.stages.common.collision import Collider

    if shape == "sphere":
        mesh = trimesh.creation.icosphere(subdivisions=4, radius=0.03)
    else:
        from graspforge.stages.mesh.objects import prepare_object

        p = REPO.parent / "shared" / "data" / "meshes" / "ycb" / "025_mug" / "textured.obj"
        mesh = prepare_object(p.read_bytes(), "obj", object_id="mug", source="ycb", path="",
                              units="m").mesh
    rng = np.random.default_rng(7)
    n = 600
    centers = mesh.bounds.mean(axis=0) + rng.uniform(-0.08, 0.08, (n, 3))
    axes = rng.normal(size=(n, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    app = np.cross(axes, rng.normal(size=(n, 3)))
    app /= np.linalg.norm(app, axis=1, keepdims=True)
    coll = Collider(mesh, FRANKA_PANDA)
    rots, ctrs, _ = gripper_boxes(centers, axes, app, FRANKA_PANDA)
    proof = coll._holds_a_vertex(rots[:, 0], ctrs)
    want = _fcl_only(coll, centers, axes, app)
    assert 0.2 < want.mean() < 0.9          # both outcomes are exercised
    assert proof.sum() > 0.2 * (~want).sum()  # the proof settles a good share of the collisions
    assert not (proof & want).any()          # it never calls a free pose colliding
    np.testing.assert_array_equal(coll.free(centers, axes, app), want)
    # the sphere in closed form: a pose with the palm centre inside the ball collides
    if shape == "sphere":
        assert not want[np.linalg.norm(ctrs[:, 2], axis=1) < 0.03].any()
