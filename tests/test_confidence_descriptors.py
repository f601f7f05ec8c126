"""Confidence-weighted descriptors (METHODS H3) against closed-form frames: planes, box steps,
planted outliers, hand-made confidence and filled maps."""
from __future__ import annotations

import re

import numpy as np
import pytest

from graspforge.schemas.confidence_descriptors import (CONFIDENCE_GROUPS, CONFIDENCE_REGISTRY,
                                                       CONTACT_RADIUS_PX, by_group, names)
from graspforge.schemas.descriptors import RADII_PX
from graspforge.schemas.descriptors import names as descriptor_names
from graspforge.stages.scene.candidates import make_candidates
from graspforge.stages.scene.confidence_descriptors import (ConfidenceDescriptorParams,
                                                            compute_confidence_descriptors,
                                                            confidence_descriptor_table)
from graspforge.stages.scene.descriptors import DescriptorParams, _geometry, compute_descriptors
from graspforge.stages.scene.rgbd import Frame
from graspforge.stages.common.gripper import FRANKA_PANDA

from ._synthetic import intrinsics, plane_depth, scene_frame, top_down

SHAPE = (240, 320)
N = names()
P = ConfidenceDescriptorParams()


def col(values, name, groups=("w", "f", "c")):
    return values[:, names(groups).index(name)].astype(np.float64)


def flat_frame(depth):
    K = intrinsics(SHAPE)
    return Frame("f", np.full(SHAPE + (3,), 128, np.uint8), depth.astype(np.float32), K,
                 top_down())


def compute(fr, cand, depth, conf, filled=None, **kw):
    filled = np.zeros(SHAPE, bool) if filled is None else filled
    return compute_confidence_descriptors(fr, cand, depth, conf, filled, params=P, **kw)


def tilted_plane():
    K = intrinsics(SHAPE)
    n = np.array([0.2, -0.1, -1.0])
    n /= np.linalg.norm(n)
    return n, plane_depth(K, SHAPE, n, n @ np.array([0.0, 0.0, 0.7]))


# -- registry ----------------------------------------------------------------------------------
def test_registry():
    assert len(set(N)) == len(N) == len(CONFIDENCE_REGISTRY)
    assert set(d.group for d in CONFIDENCE_REGISTRY) == set(CONFIDENCE_GROUPS) == set("wfc")
    groups = by_group()
    assert 20 <= len(groups["w"]) <= 30 and len(groups["c"]) >= 8
    for d in CONFIDENCE_REGISTRY:
        assert re.fullmatch(rf"{d.group}_{re.escape(d.origin)}(_r\d+)?", d.name), d.name
        assert d.cost in ("cheap", "medium") and d.unit and d.description
    # w and f: the same descriptors (origins, units, radii) in the same order, prefix differs
    assert ([(d.origin, d.unit, d.name[2:]) for d in groups["w"]]
            == [(d.origin, d.unit, d.name[2:]) for d in groups["f"]])
    # an origin belongs to w and f together, or to c alone
    wf = {d.origin for d in groups["w"]}
    assert not wf & {d.origin for d in groups["c"]}
    assert names(["c"]) == [d.name for d in groups["c"]]
    assert names(("w", "f", "c")) == N
    for r in RADII_PX:  # multi-scale families exist
        assert f"w_residual_r{r}" in N and f"f_depth_std_r{r}" in N and f"c_uncertainty_r{r}" in N


def test_params_validated():
    with pytest.raises(ValueError):
        ConfidenceDescriptorParams(line_samples=40)
    with pytest.raises(ValueError):
        ConfidenceDescriptorParams(min_weight=0.0)
    with pytest.raises(ValueError):
        ConfidenceDescriptorParams(jaw_radius_px=-1)


# -- w with c = 1 is f; f is the existing descriptors on a complete depth -----------------------
def _scene():
    fr = scene_frame(SHAPE, spheres=[((0.5, 0.0, 0.04), 0.04), ((0.45, 0.06, 0.03), 0.03)],
                     boxes=[(0.55, 0.6, -0.05, 0.0, 0.05)], masks=False)
    rng = np.random.default_rng(2)
    us, vs = rng.integers(20, SHAPE[1] - 20, 15), rng.integers(20, SHAPE[0] - 20, 15)
    cand = make_candidates(fr, us, vs, rng.uniform(0, np.pi, 15), rng.uniform(0.02, 0.08, 15))
    return fr, cand


def test_unit_confidence_w_equals_f_bitwise():
    fr, cand = _scene()
    depth = fr.depth.astype(np.float64)
    depth[:30, :40] = np.nan  # outside the workspace: the hole-filling fallback runs too
    vals, sec = compute(fr, cand, depth, np.ones(SHAPE))
    w = vals[:, [N.index(d.name) for d in by_group()["w"]]]
    f = vals[:, [N.index(d.name) for d in by_group()["f"]]]
    np.testing.assert_array_equal(w.view(np.uint32), f.view(np.uint32))
    assert np.any(w != 0)
    # a confidence that is not 1 changes w (and only w)
    rng = np.random.default_rng(0)
    conf = rng.uniform(0.05, 1.0, SHAPE)
    v2, _ = compute(fr, cand, depth, conf)
    w2 = v2[:, [N.index(d.name) for d in by_group()["w"]]]
    f2 = v2[:, [N.index(d.name) for d in by_group()["f"]]]
    np.testing.assert_array_equal(f2, f)
    assert np.any(w2 != w)


def test_f_on_a_complete_depth_is_the_descriptors_of_groups_d_g_q():
    fr, cand = _scene()  # no holes, no masks: q's extent is the depth segmentation too
    vals, _ = compute(fr, cand, fr.depth.astype(np.float64), np.ones(SHAPE))
    ref = compute_descriptors(fr, cand, params=DescriptorParams()).values
    D = descriptor_names()
    rename = {"angle_min": f"q_angle_min_r{CONTACT_RADIUS_PX}",
              "angle_max": f"q_angle_max_r{CONTACT_RADIUS_PX}",
              "opposition": f"q_opposition_r{CONTACT_RADIUS_PX}"}
    checked = 0
    for d in by_group()["f"]:
        o = d.name[2:]
        src = rename.get(o) or next((f"{g}_{o}" for g in "dgq" if f"{g}_{o}" in D), None)
        assert src is not None, d.name
        np.testing.assert_allclose(col(vals, d.name), ref[:, D.index(src)].astype(np.float64),
                                   rtol=1e-5, atol=2e-6, err_msg=d.name)
        checked += 1
    assert checked == len(by_group()["f"])


# -- analytic geometry -------------------------------------------------------------------------
def test_tilted_plane_normal_tilt_and_residual():
    n, depth = tilted_plane()
    fr = flat_frame(depth)
    us, vs = np.array([160, 120, 200, 150]), np.array([120, 100, 140, 90])
    cand = make_candidates(fr, us, vs, [0.0, 0.5, 1.0, 2.0], 0.04)
    conf = np.random.default_rng(3).uniform(0.2, 1.0, SHAPE)  # any weights fit a plane exactly
    vals, _ = compute(fr, cand, depth, conf)
    assert np.all(np.isfinite(vals))
    tilt = np.arccos(n @ np.array([0.0, 0.0, -1.0]))  # approach +z_cam (top-down camera)
    assert tilt > 0.2
    for g in "wf":
        for r in RADII_PX:
            np.testing.assert_allclose(col(vals, f"{g}_tilt_r{r}"), tilt, atol=2e-4)
            assert np.all(col(vals, f"{g}_residual_r{r}") < 2e-5)
            assert np.all(col(vals, f"{g}_curvature_r{r}") < 1e-8)
        np.testing.assert_allclose(col(vals, f"{g}_normal_spread"), 0.0, atol=1e-3)
        np.testing.assert_allclose(col(vals, f"{g}_jaw_asymmetry"),
                                   np.abs(col(vals, f"{g}_jaw_jump_max")
                                          - col(vals, f"{g}_jaw_jump_min")), atol=1e-7)


def test_box_step_jaw_jump_is_the_box_height():
    # a 3 cm wide, 5 cm high box under a camera 0.7 m above the table; opening 6 cm: the jaw
    # ends lie on the table either side of the box
    fr = scene_frame(SHAPE, boxes=[(0.485, 0.515, -0.05, 0.05, 0.05)], masks=False)
    K = fr.K
    cand = make_candidates(fr, [round(K[0, 2])], [round(K[1, 2])], 0.0, 0.06)
    rng = np.random.default_rng(4)
    depth = fr.depth.astype(np.float64) + rng.normal(0.0, 3e-4, SHAPE)  # 0.3 mm noise
    conf = rng.uniform(0.3, 1.0, SHAPE)
    vals, _ = compute(fr, cand, depth, conf)
    for g in "wf":
        np.testing.assert_allclose(col(vals, f"{g}_jaw_jump_min"), 0.05, atol=2e-3)
        np.testing.assert_allclose(col(vals, f"{g}_jaw_jump_max"), 0.05, atol=2e-3)
        assert col(vals, f"{g}_jaw_asymmetry")[0] < 2e-3
        assert col(vals, f"{g}_line_jump_max")[0] > 0.045  # the edges
        assert abs(col(vals, f"{g}_contact_width")[0] - 0.03) <= 2 * 0.06 / (P.line_samples - 1)
        step = 2 * P.extent_half_m / (P.extent_samples - 1)
        assert abs(col(vals, f"{g}_extent_ratio")[0] * 0.06 - 0.03) <= 1.5 * step


def test_planted_outliers_move_f_but_not_w():
    n, clean = tilted_plane()
    fr = flat_frame(clean)
    cand = make_candidates(fr, [160, 150], [120, 110], [0.0, 0.0], 0.04)
    ref, _ = compute(fr, cand, clean, np.ones(SHAPE))
    depth = clean.copy()
    conf = np.ones(SHAPE)
    # a 6 x 8 patch 3 cm nearer the camera, with zero confidence, inside the radius-8 windows
    # but off the closing lines (rows 110 and 120, sampled at their pixels)
    patch = (slice(113, 119), slice(152, 160))
    depth[patch] -= 0.03
    conf[patch] = 0.0
    vals, _ = compute(fr, cand, depth, conf)
    # the clean plane without the patch's pixels (NaN there, unit confidence elsewhere)
    cut = clean.copy()
    cut[patch] = np.nan
    holed, _ = compute(fr, cand, cut, np.ones(SHAPE))
    tilt = np.arccos(n @ np.array([0.0, 0.0, -1.0]))
    for r in (8, 16, 32):
        # f sees the outliers
        assert np.all(col(vals, f"f_residual_r{r}") > 1e-3 * (8 / r) ** 2), r
        assert np.all(np.abs(col(vals, f"f_depth_std_r{r}") - col(ref, f"f_depth_std_r{r}"))
                      > 1e-3 * (8 / r) ** 2), r
        # w ignores them: the clean plane's values
        assert np.all(col(vals, f"w_residual_r{r}") < 2e-5)
        np.testing.assert_allclose(col(vals, f"w_tilt_r{r}"), tilt, atol=2e-4)
        np.testing.assert_allclose(col(vals, f"w_depth_std_r{r}"),
                                   col(holed, f"f_depth_std_r{r}"), atol=1e-6)
        np.testing.assert_allclose(col(vals, f"w_depth_std_r{r}"), col(ref, f"w_depth_std_r{r}"),
                                   rtol=0.1)  # the std over fewer pixels of the same plane
        np.testing.assert_allclose(col(vals, f"w_curvature_r{r}"), 0.0, atol=1e-8)
    # the lines do not cross the patch: line descriptors agree between w, f and clean
    for o in ("jaw_jump_min", "jaw_jump_max", "line_std"):
        np.testing.assert_allclose(col(vals, f"w_{o}"), col(ref, f"w_{o}"), atol=1e-6)


# -- cues --------------------------------------------------------------------------------------
def _cue_case():
    depth = plane_depth(intrinsics(SHAPE), SHAPE, np.array([0.0, 0.0, -1.0]), -0.7)
    fr = flat_frame(depth)
    cand = make_candidates(fr, [160, 130], [120, 100], [0.0, 0.0], [0.04, 0.05])
    return fr, cand, depth


def test_cues_constant_confidence_and_half_filled_line():
    fr, cand, depth = _cue_case()
    filled = np.zeros(SHAPE, bool)
    filled[:, :161] = True  # columns up to the first centre: its closing line's left half
    vals, _ = compute(fr, cand, depth, np.full(SHAPE, 0.5), filled, groups=("c",))
    assert vals.shape == (2, len(names(["c"])))
    for o in ("jaw_conf_mean_min", "jaw_conf_mean_max", "jaw_conf_min_min", "jaw_conf_min_max",
              "line_conf_mean", "line_conf_min"):
        np.testing.assert_allclose(col(vals, f"c_{o}", ("c",)), 0.5, atol=1e-12)
    for r in RADII_PX:
        np.testing.assert_allclose(col(vals, f"c_uncertainty_r{r}", ("c",)), 0.5, atol=1e-12)
    share = col(vals, "c_line_filled_share", ("c",))
    # 41 samples over ~17 px: a pixel holds 2-3 samples (nearest-pixel rounding)
    g = _geometry(fr, cand, P.descriptor_params(), FRANKA_PANDA)
    per_px = P.line_samples / (g.line_u[0].max() - g.line_u[0].min() + 1)
    assert abs(share[0] - 0.5) <= per_px / P.line_samples
    np.testing.assert_allclose(share[0], np.mean(g.line_u[0] <= 160), rtol=1e-6)  # float32
    assert share[1] == 1.0  # the second candidate's line lies left of column 161


def test_cues_linear_confidence():
    fr, cand, depth = _cue_case()
    uu = np.broadcast_to(np.arange(SHAPE[1], dtype=np.float64), SHAPE)
    conf = uu / (SHAPE[1] - 1)
    vals, _ = compute(fr, cand, depth, conf, groups=("c",))
    g = _geometry(fr, cand, P.descriptor_params(), FRANKA_PANDA)
    ju = g.jaw_u.astype(np.float64)  # (C, 2)
    r = P.jaw_radius_px
    s = SHAPE[1] - 1
    c = lambda name: col(vals, name, ("c",))  # noqa: E731
    # a window's mean of a linear map is the centre value; its minimum the left edge's
    np.testing.assert_allclose(c("c_jaw_conf_mean_min"), ju.min(1) / s, atol=1e-12)
    np.testing.assert_allclose(c("c_jaw_conf_mean_max"), ju.max(1) / s, atol=1e-12)
    np.testing.assert_allclose(c("c_jaw_conf_min_min"), (ju.min(1) - r) / s, atol=1e-12)
    np.testing.assert_allclose(c("c_jaw_conf_min_max"), (ju.max(1) - r) / s, atol=1e-12)
    np.testing.assert_allclose(c("c_line_conf_mean"), g.line_u.mean(1) / s, atol=1e-12)
    np.testing.assert_allclose(c("c_line_conf_min"), g.line_u.min(1) / s, atol=1e-12)
    for rad in RADII_PX:
        np.testing.assert_allclose(c(f"c_uncertainty_r{rad}"), 1 - g.iu / s, atol=1e-12)
    np.testing.assert_allclose(c("c_line_filled_share"), 0.0)


# -- robustness, table, timings ----------------------------------------------------------------
def test_finite_with_nan_outside_workspace_nan_confidence_and_border_candidates():
    fr = scene_frame(SHAPE, spheres=[((0.5, 0.0, 0.04), 0.04)], masks=False, layout=False)
    us, vs = np.array([0, 319, 5, 160, 60]), np.array([0, 239, 200, 120, 50])
    cand = make_candidates(fr, us, vs, [0.0, 1.0, 2.0, 0.3, 2.5], 0.08)
    depth = fr.depth.astype(np.float64)
    depth[:60, :80] = np.nan  # a large region outside the workspace
    rng = np.random.default_rng(1)
    conf = rng.random(SHAPE)
    conf[rng.random(SHAPE) < 0.3] = np.nan
    conf[100:140, 140:180] = 0.0  # no confidence at all around the centre candidate
    filled = rng.random(SHAPE) < 0.2
    vals, sec = compute(fr, cand, depth, conf, filled)
    assert vals.dtype == np.float32 and vals.shape == (5, len(N))
    assert np.all(np.isfinite(vals))
    assert set(sec) == {"w", "f", "c"} and all(s > 0 for s in sec.values())
    # the candidate without confidence gets the fallbacks in w (not in f)
    k = 3
    for r in (4, 8, 16):
        assert col(vals, f"w_residual_r{r}")[k] == 0.0 and col(vals, f"w_curvature_r{r}")[k] == 0.0
        assert col(vals, f"f_residual_r{r}")[k] > 0.0
    # values are deterministic, and group subsets are the matching columns
    again, _ = compute(fr, cand, depth, conf, filled)
    np.testing.assert_array_equal(again, vals)
    sub, sec2 = compute(fr, cand, depth, conf, filled, groups=("c", "w"))
    assert set(sec2) == {"w", "c"}
    np.testing.assert_array_equal(sub, vals[:, [N.index(x) for x in names(("w", "c"))]])


def test_table_and_input_checks():
    fr, cand, depth = _cue_case()
    vals, _ = compute(fr, cand, depth, np.ones(SHAPE))
    tab = confidence_descriptor_table(cand, vals)
    assert tab.column_names == ["candidate_id", "frame_id"] + N
    assert tab.column("candidate_id").to_pylist() == cand.column("candidate_id").to_pylist()
    assert str(tab.schema.field(N[0]).type) == "float"
    sub, _ = compute(fr, cand, depth, np.ones(SHAPE), groups=("f",))
    assert confidence_descriptor_table(cand, sub, groups=("f",)).column_names[2:] == names("f")
    with pytest.raises(ValueError):
        confidence_descriptor_table(cand, sub)  # wrong width for all groups
    empty, sec = compute(fr, cand.slice(0, 0), depth, np.ones(SHAPE))
    assert empty.shape == (0, len(N))
    assert confidence_descriptor_table(cand.slice(0, 0), empty).num_rows == 0
    with pytest.raises(ValueError):
        compute(fr, cand, depth[:-1], np.ones(SHAPE))
    with pytest.raises(ValueError):
        compute(fr, cand, depth, np.ones(SHAPE), groups=("x",))
