"""Perturbation replicas (METHODS B4): recomputed descriptors, each family acting physically."""
from __future__ import annotations

import numpy as np
import pytest

from graspforge.schemas import REPLICA_PARAMS
from graspforge.schemas.descriptors import REGISTRY, names
from graspforge.stages.scene.candidates import CandidateParams, generate_candidates
from graspforge.stages.scene.descriptors import DescriptorParams, compute_descriptors
from graspforge.stages.scene.replicas import (ReplicaDraw, ReplicaParams, compute_replicas,
                                        draw_replicas, perturb_frame)

from ._synthetic import scene_frame

SHAPE = (240, 320)
DP = DescriptorParams()
GROUP = np.array([d.group for d in REGISTRY])
N = names()
OFF = dict(photometric=False, dropout=False, hand_eye=False)


@pytest.fixture(scope="module")
def scene():
    out = []
    for masks in (True, False):
        fr = scene_frame(SHAPE, spheres=[((0.45, 0.05, 0.04), 0.04), ((0.58, -0.05, 0.03), 0.03)],
                         boxes=[(0.40, 0.46, -0.10, -0.04, 0.05)], masks=masks)
        cand = generate_candidates(fr, params=CandidateParams(n_candidates=20),
                                   rng=np.random.default_rng(0))
        out.append((fr, cand, compute_descriptors(fr, cand, params=DP).values))
    return out


def replicas(fr, cand, seed=0, **kw):
    return compute_replicas(fr, cand, params=ReplicaParams(n_replicas=3, **kw),
                            descriptor_params=DP, rng=np.random.default_rng(seed))


def same(a, b):
    return np.array_equal(a.view(np.uint32), b.view(np.uint32))


def test_all_off_is_identity_bitwise(scene):
    for fr, cand, nominal in scene:
        vals, tab = replicas(fr, cand, **OFF)
        assert vals.shape == (cand.num_rows, 3, len(REGISTRY)) and vals.dtype == np.float32
        for b in range(3):
            assert same(vals[:, b], nominal)
        assert tab.schema.equals(REPLICA_PARAMS.schema) and tab.num_rows == 3


@pytest.mark.parametrize("family,changed", [("photometric", "a"), ("dropout", "dgqr"),
                                            ("hand_eye", "r")])
def test_each_family_changes_only_its_groups(scene, family, changed):
    kw = dict(OFF, **{family: True})
    for fr, cand, nominal in scene:
        vals, _ = replicas(fr, cand, seed=5, **kw)
        for g in "adgqr":
            sel = GROUP == g
            unchanged = all(same(np.ascontiguousarray(vals[:, b][:, sel]),
                                 np.ascontiguousarray(nominal[:, sel])) for b in range(3))
            if g in changed and g in "adgr":  # these must move; q may stay where no contact moves
                assert not unchanged, (family, g)
            elif g not in changed:
                assert unchanged, (family, g)


def test_draws_bounded_and_deterministic():
    p = ReplicaParams(n_replicas=50)
    draws = draw_replicas("f", params=p, rng=np.random.default_rng(1))
    assert [d.replica for d in draws] == list(range(50))
    for d in draws:
        assert abs(d.brightness) <= 0.15 and abs(d.contrast) <= 0.15
        assert 0 <= d.dropout_fraction <= 0.08
        assert np.linalg.norm(d.offset_t) <= 0.002 + 1e-15
        assert np.linalg.norm(d.offset_r) <= np.deg2rad(0.5) + 1e-15
    again = draw_replicas("f", params=p, rng=np.random.default_rng(1))
    assert draws == again
    # switching a family off leaves the other families' draws unchanged
    off = draw_replicas("f", params=ReplicaParams(n_replicas=50, photometric=False),
                        rng=np.random.default_rng(1))
    assert [d.offset_t for d in off] == [d.offset_t for d in draws]
    assert all(d.brightness == 0 and d.contrast == 0 for d in off)


def test_perturb_frame_analytic():
    fr = scene_frame(SHAPE, spheres=[((0.5, 0.0, 0.04), 0.04)],
                     colors=[[100, 100, 100], [60, 120, 180]])
    before = (fr.color.copy(), fr.depth.copy(), fr.cam_to_base.copy())
    # brightness only: c' = c + 20 (a whole number of levels: no rounding ties)
    out = perturb_frame(fr, ReplicaDraw("f", 0, brightness=20 / 255))
    np.testing.assert_array_equal(out.color, np.minimum(fr.color.astype(int) + 20, 255))
    # dropout: exactly round(f · n_valid) more NaN
    n_valid = int(np.isfinite(fr.depth).sum())
    out = perturb_frame(fr, ReplicaDraw("f", 0, dropout_fraction=0.05, dropout_seed=7))
    assert int(np.isnan(out.depth).sum()) == round(0.05 * n_valid)
    np.testing.assert_array_equal(out.color, fr.color)
    # hand-eye translation: every base-frame point moves by offset_t
    out = perturb_frame(fr, ReplicaDraw("f", 0, offset_t=(0.0, 0.0, 0.002)))
    np.testing.assert_allclose(out.cam_to_base[:3, 3] - fr.cam_to_base[:3, 3], [0, 0, 0.002],
                               atol=1e-15)
    np.testing.assert_array_equal(out.cam_to_base[:3, :3], fr.cam_to_base[:3, :3])
    # rotation: a rigid transform turned by the offset angle
    out = perturb_frame(fr, ReplicaDraw("f", 0, offset_r=(0.0, 0.0, 0.005)))
    R = out.cam_to_base[:3, :3]
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    dR = R @ fr.cam_to_base[:3, :3].T
    np.testing.assert_allclose(np.arccos((np.trace(dR) - 1) / 2), 0.005, rtol=1e-6)
    # the input is untouched
    np.testing.assert_array_equal(fr.color, before[0])
    np.testing.assert_array_equal(fr.depth, before[1])
    np.testing.assert_array_equal(fr.cam_to_base, before[2])


def test_hand_eye_translation_shifts_heights_exactly(scene):
    fr, cand, nominal = scene[0]
    out = perturb_frame(fr, ReplicaDraw("f", 0, offset_t=(0.0, 0.0, 0.002)))
    vals = compute_descriptors(out, cand, params=DP).values.astype(np.float64)
    for name in ("r_center_height", "r_surface_height", "r_tip_height", "r_wall_top_margin"):
        j = N.index(name)
        np.testing.assert_allclose(vals[:, j] - nominal[:, j], 0.002, atol=2e-7)
    for name in ("r_clearance_min", "r_palm_clearance", "r_approach_tilt"):
        j = N.index(name)  # translation-invariant quantities
        np.testing.assert_allclose(vals[:, j], nominal[:, j], atol=1e-7)


def test_brightness_on_constant_colour_shifts_means():
    fr = scene_frame(SHAPE, spheres=[((0.5, 0.0, 0.04), 0.04)],
                     colors=[[100, 100, 100], [100, 100, 100]])
    fr.color[:] = (100, 120, 140)
    cand = generate_candidates(fr, params=CandidateParams(n_candidates=5),
                               rng=np.random.default_rng(0))
    out = perturb_frame(fr, ReplicaDraw("f", 0, brightness=20 / 255))
    vals = compute_descriptors(out, cand, params=DP).values
    for c, ch in zip((100, 120, 140), ("red", "green", "blue")):
        for r in (4, 8, 16, 32):
            np.testing.assert_allclose(vals[:, N.index(f"a_{ch}_r{r}")], (c + 20) / 255,
                                       rtol=1e-6)


def test_replicas_deterministic(scene):
    fr, cand, _ = scene[1]
    a, ta = replicas(fr, cand, seed=11)
    b, tb = replicas(fr, cand, seed=11)
    assert same(a, b) and ta.equals(tb)


# -- incremental replicas (issue 17) -----------------------------------------------------------
@pytest.mark.parametrize("kw", [dict(OFF, photometric=True), dict(OFF, dropout=True),
                                dict(OFF, hand_eye=True), dict(OFF, photometric=True, hand_eye=True),
                                {}])
def test_incremental_replicas_equal_full_recomputation_on_the_perturbed_frame(scene, kw):
    # compute_replicas recomputes only the groups a draw changes; every replica must equal
    # compute_descriptors on perturb_frame's frame bit for bit
    for fr, cand, _ in scene:
        p = ReplicaParams(n_replicas=3, **kw)
        vals, _ = compute_replicas(fr, cand, params=p, descriptor_params=DP,
                                   rng=np.random.default_rng(9))
        for d in draw_replicas(fr.frame_id, params=p, rng=np.random.default_rng(9)):
            full = compute_descriptors(perturb_frame(fr, d), cand, params=DP).values
            assert same(np.ascontiguousarray(vals[:, d.replica]), full), (kw, d.replica)


def _perturb_reference(frame, draw):
    """The perturbation written out pixel by pixel (the previous implementation)."""
    from graspforge import seeds as seeding
    from graspforge.stages.scene.replicas import _edge_pixels

    color = frame.color.copy()
    if draw.brightness != 0.0 or draw.contrast != 0.0:
        rgb = color.astype(np.float64) / 255.0
        m = float(np.mean(rgb @ np.array([0.299, 0.587, 0.114])))
        rgb = (rgb - m) * (1.0 + draw.contrast) + m + draw.brightness
        color = np.rint(np.clip(rgb, 0.0, 1.0) * 255.0).astype(np.uint8)
    depth = frame.depth.copy()
    valid = np.isfinite(depth)
    n_drop = int(round(draw.dropout_fraction * int(valid.sum())))
    if draw.dropout_fraction > 0.0 and n_drop:
        g = seeding.rng(int(draw.dropout_seed))
        edge = _edge_pixels(depth, draw.edge_threshold_m) & valid
        e_idx, o_idx = np.flatnonzero(edge), np.flatnonzero(valid & ~edge)
        n_e = min(int(round(draw.edge_fraction * n_drop)), len(e_idx))
        n_o = min(n_drop - n_e, len(o_idx))
        n_e = min(n_drop - n_o, len(e_idx))
        drop = np.concatenate([g.choice(e_idx, n_e, replace=False), g.choice(o_idx, n_o, replace=False)])
        depth.reshape(-1)[drop] = np.nan
    return color, depth


def test_perturb_frame_equals_the_pixelwise_formula(scene):
    from dataclasses import replace

    fr = replace(scene[0][0], color=scene[0][0].color.copy())
    fr.color[:5, :5] = (0, 255, 128)  # clipped at both ends
    for d in draw_replicas(fr.frame_id, params=ReplicaParams(n_replicas=6, contrast_max=0.6,
                                                              brightness_max=0.4),
                           rng=np.random.default_rng(2)):
        out = perturb_frame(fr, d)
        color, depth = _perturb_reference(fr, d)
        np.testing.assert_array_equal(out.color, color)
        np.testing.assert_array_equal(out.depth.view(np.uint32), depth.view(np.uint32))
