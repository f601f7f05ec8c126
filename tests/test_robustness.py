"""Force closure and Monte-Carlo robustness against analytic cases and a per-sample reference."""
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from graspforge.schemas import ROBUSTNESS
from graspforge.stages.common.geometry import center_of_mass, intersector
from graspforge.stages.common.normals import NormalParams
from graspforge.stages.mesh.grasps import GraspParams, sample_grasps
from graspforge.stages.mesh.objects import prepare_object
from graspforge.stages.common.tables import column_vec3
from graspforge.stages.mesh.robustness import (PROFILES, RobustnessParams, draw_perturbations,
                                          force_closure, grasp_keys, label_robustness)

MUSTARD = (Path(__file__).resolve().parents[1].parent / "shared" / "data" / "meshes" / "ycb"
           / "006_mustard_bottle" / "textured.obj")
ZERO = replace(PROFILES["dexnet2016"], name="zero", n_samples=30, grasp_trans_sigma_m=0.0,
               grasp_rot_sigma_rad=0.0, object_trans_sigma_m=0.0, object_rot_sigma_rad=0.0,
               friction_std=0.0)


@pytest.fixture(scope="module")
def mustard():
    o = prepare_object(MUSTARD.read_bytes(), "obj", object_id="mustard", source="ycb",
                       path="m", units="m")
    g = sample_grasps(o.mesh, object_id="mustard", params=GraspParams(n_grasps=60),
                      rng=np.random.default_rng(11))
    return o.mesh, g


def _tilted(theta, n=1):
    """Unit axes tilted by theta from +x, about random in-plane directions."""
    rng = np.random.default_rng(0)
    psi = rng.uniform(0, 2 * np.pi, n)
    return np.stack([np.full(n, np.cos(theta)), np.sin(theta) * np.cos(psi),
                     np.sin(theta) * np.sin(psi)], axis=1)


def test_box_face_grasp_closes_for_any_positive_friction():
    box = trimesh.creation.box(extents=(0.05, 0.06, 0.06))
    isect = intersector(box)
    mu = np.array([1e-6, 0.01, 0.3, 1.0, 5.0])
    c = np.tile([[0.0, 0.01, -0.02]], (5, 1))
    assert force_closure(isect, c, np.tile([[1.0, 0, 0]], (5, 1)), mu, 0.08).all()
    # a line that misses, or starts with a jaw inside the object, fails
    assert not force_closure(isect, [[0, 0.5, 0]], [[1.0, 0, 0]], [0.5], 0.08).any()
    assert not force_closure(isect, [[0, 0, 0]], [[1.0, 0, 0]], [0.5], 0.04).any()


@pytest.mark.parametrize("mu", [0.2, 0.5, 1.0])
def test_box_tilted_axis_closes_iff_tan_theta_le_mu(mu):
    box = trimesh.creation.box(extents=(0.04, 0.2, 0.2))
    isect = intersector(box)
    th = math.atan(mu)
    for theta, expect in ((th - 0.01, True), (th + 0.01, False)):
        v = _tilted(theta, 20)
        got = force_closure(isect, np.zeros((20, 3)), v, np.full(20, mu), 0.08)
        assert (got == expect).all()


@pytest.mark.parametrize("mu", [0.3, 0.5, 0.8])
def test_sphere_chord_closes_iff_tan_theta_le_mu(mu):
    """A chord at distance s from the centre meets the normals at θ = asin(s / r)."""
    r = 0.03
    sphere = trimesh.creation.icosphere(subdivisions=5, radius=r)
    isect = intersector(sphere)
    rng = np.random.default_rng(2)
    n = 40
    v = rng.normal(size=(n, 3)); v /= np.linalg.norm(v, axis=1, keepdims=True)
    p = np.cross(v, rng.normal(size=(n, 3))); p /= np.linalg.norm(p, axis=1, keepdims=True)
    margin = math.radians(3)  # face normals of subdivision 5 deviate < 1 degree
    for theta, expect in ((math.atan(mu) - margin, True), (math.atan(mu) + margin, False)):
        centers = r * math.sin(theta) * p
        assert (force_closure(isect, centers, v, np.full(n, mu), 0.08) == expect).all()


def test_zero_noise_box_face_grasp_all_successes():
    box = trimesh.creation.box(extents=(0.05, 0.06, 0.06))
    g = sample_grasps(box, object_id="b", params=GraspParams(n_grasps=10),
                      rng=np.random.default_rng(0))
    out = label_robustness(box, g, params=RobustnessParams(profile=ZERO),
                           rng=np.random.default_rng(1))
    assert out.schema.equals(ROBUSTNESS.schema)
    assert out.column("n_success").to_pylist() == [30] * 10
    assert np.allclose(out.column("pfc").to_numpy(), 31 / 32)
    assert np.allclose(out.column("pfc_mean").to_numpy(), 1.0)


def _label(mesh, g, prof, seed=4):
    return label_robustness(mesh, g, params=RobustnessParams(profile=prof),
                            rng=np.random.default_rng(seed))


def test_pfc_monotone_in_friction_and_noise(mustard):
    mesh, g = mustard
    base = replace(PROFILES["dexnet2016"], n_samples=60)
    s_hi = _label(mesh, g, base).column("n_success").to_numpy()
    s_lo = _label(mesh, g, replace(base, friction_mean=0.25)).column("n_success").to_numpy()
    # same draws, smaller μ in every sample: never more successes
    assert (s_lo <= s_hi).all() and s_lo.sum() < s_hi.sum()
    noisy = replace(base, grasp_trans_sigma_m=0.015, grasp_rot_sigma_rad=0.3)
    s_noisy = _label(mesh, g, noisy).column("n_success").to_numpy()
    assert s_noisy.mean() < s_hi.mean() - 3


def test_label_independent_of_other_grasps(mustard):
    mesh, g = mustard
    all3 = _label(mesh, g.slice(0, 3), "dexnet2016")
    alone = _label(mesh, g.slice(2, 1), "dexnet2016")
    assert all3.slice(2, 1).equals(alone)
    assert _label(mesh, g.slice(0, 3), "dexnet2016").equals(all3)  # determinism


def _ref_close(isect, mesh, o, d, w, field=None):
    """First surface hit along one ray, from all hits (independent of the batched path); its
    normal is the face's, or ``field``'s smoothed one at the hit (the side test stays the face's)."""
    tris, _ = isect.intersects_id(o[None], d[None], multiple_hits=True)
    best = None
    for tri in tris:
        n = mesh.face_normals[tri]
        denom = float(n @ d)
        if denom == 0:
            continue
        t = float(n @ (mesh.vertices[mesh.faces[tri, 0]] - o)) / denom
        if t >= -1e-9 and (best is None or t < best[0]):
            best = (t, n, tri)
    if best is None or best[0] > w or float(best[1] @ d) >= 0:
        return None
    p = o + best[0] * d
    return p, (best[1] if field is None else field.at(p[None], np.array([best[2]]))[0])


def _ref_fc(a, b, mu):
    (c1, n1), (c2, n2) = a, b
    dd = c2 - c1
    dist = math.sqrt(float(dd @ dd))
    if dist <= 1e-9:
        return False
    lim = math.atan(mu)
    ang1 = math.acos(min(1.0, abs(float(n1 @ dd)) / dist))
    ang2 = math.acos(min(1.0, abs(float(n2 @ -dd)) / dist))
    return ang1 <= lim and ang2 <= lim


@pytest.mark.parametrize("mode", ["face", "smoothed"])
def test_vectorised_equals_per_sample_reference(mustard, mode):
    mesh, g = mustard
    g5 = g.slice(0, 5)
    prof = replace(PROFILES["dexnet2016"], n_samples=20)
    seed = 9
    normals = NormalParams(mode=mode)
    field = normals.field(mesh)
    out = label_robustness(mesh, g5, params=RobustnessParams(profile=prof, normals=normals),
                           rng=np.random.default_rng(seed))
    base = int(np.random.default_rng(seed).integers(0, 2**63))
    pert = draw_perturbations(grasp_keys(g5.column("grasp_id").to_numpy(), base), prof)
    com, _ = center_of_mass(mesh)
    isect = intersector(mesh)
    centers, axes = column_vec3(g5, "center"), column_vec3(g5, "axis")
    expected = []
    for i in range(5):
        s = 0
        for k in range(20):
            rg = Rotation.from_rotvec(pert.grasp_rot[i, k])
            ro_inv = Rotation.from_rotvec(pert.object_rot[i, k]).inv()
            c = centers[i] + pert.grasp_trans[i, k]
            v = rg.apply(axes[i])
            c = ro_inv.apply(c - com - pert.object_trans[i, k]) + com
            v = ro_inv.apply(v)
            a = _ref_close(isect, mesh, c - 0.04 * v, v, 0.08, field)
            b = _ref_close(isect, mesh, c + 0.04 * v, -v, 0.08, field)
            s += int(a is not None and b is not None and _ref_fc(a, b, pert.mu[i, k]))
        expected.append(s)
    assert out.column("n_success").to_pylist() == expected
    assert 0 < sum(expected) < 100  # the case is not trivial


def test_label_independent_of_block_size(mustard, monkeypatch):
    """Blocks only bound the temporaries: counts are the same for any block size."""
    import graspforge.stages.mesh.robustness as rob
    mesh, g = mustard
    ref = _label(mesh, g, "dexnet2016")
    for block in (1, 150, 10**6):
        monkeypatch.setattr(rob, "_BLOCK_SAMPLES", block)
        assert _label(mesh, g, "dexnet2016").equals(ref)


def test_label_path_equals_perturb_lines_and_force_closure(mustard):
    """The fused planar path of label_robustness = perturb_lines + force_closure, same draws."""
    mesh, g = mustard
    prof = PROFILES["dexnet2016"]
    seed = 5
    out = _label(mesh, g, prof, seed=seed)
    base = int(np.random.default_rng(seed).integers(0, 2**63))
    pert = draw_perturbations(grasp_keys(g.column("grasp_id").to_numpy(), base), prof)
    com, _ = center_of_mass(mesh)
    from graspforge.stages.mesh.robustness import perturb_lines
    pc, pv = perturb_lines(column_vec3(g, "center"), column_vec3(g, "axis"), pert, com)
    fc = force_closure(intersector(mesh), pc.reshape(-1, 3), pv.reshape(-1, 3),
                       pert.mu.reshape(-1), 0.08, RobustnessParams().normals.field(mesh))
    assert out.column("n_success").to_pylist() == fc.reshape(g.num_rows, -1).sum(1).tolist()


def test_prefix_of_samples_is_stable(mustard):
    """The first n samples of a grasp are the same for every N >= n (counter-based streams)."""
    mesh, g = mustard
    keys = grasp_keys(g.column("grasp_id").to_numpy(), 123)
    a = draw_perturbations(keys, replace(PROFILES["dexnet2016"], n_samples=10))
    b = draw_perturbations(keys, PROFILES["dexnet2016"])
    assert np.array_equal(a.grasp_rot, b.grasp_rot[:, :10]) and np.array_equal(a.mu, b.mu[:, :10])


def test_perturbation_moments():
    """Scaled draws have the profile's standard deviations and friction mean (clipped at 0)."""
    prof = PROFILES["dexnet2016"]
    p = draw_perturbations(np.arange(400, dtype=np.uint64), prof)
    for arr, sigma in ((p.grasp_trans, prof.grasp_trans_sigma_m),
                       (p.grasp_rot, prof.grasp_rot_sigma_rad),
                       (p.object_trans, prof.object_trans_sigma_m),
                       (p.object_rot, prof.object_rot_sigma_rad)):
        assert arr.shape == (400, 100, 3)
        assert abs(arr.std() / sigma - 1.0) < 0.01 and abs(arr.mean()) < 0.01 * sigma
    assert abs(p.mu.mean() - prof.friction_mean) < 0.002 and (p.mu >= 0).all()
