"""First-target preselection (METHODS I2–I4, paper 002): hand-built masks and depths.

Every expected number below is worked out by hand in the comments (pixel counts of rectangles,
dilation rings, α·β·overlap fractions), never taken from the code under test.
"""
import itertools
import math
import re
from dataclasses import replace
from fractions import Fraction

import numpy as np
import pytest

from graspforge.stages.models.statistics import sign_flip_test
from graspforge.stages.scene import target_selection as ts
from graspforge.stages.scene.target_selection import (
    OTHER_SCORE, PressedRisk, SelectionParams, contour_length, is_deformable, is_rigid_like,
    material_score, normalise, pressed_risk, refine_mask, select_target)

P0 = SelectionParams()


def _rect(shape, r0, r1, c0, c1):
    """Bool mask with rows r0..r1-1, cols c0..c1-1 set."""
    m = np.zeros(shape, dtype=bool)
    m[r0:r1, c0:c1] = True
    return m


# --------------------------------------------------------------------------------------------
# I2 refine_mask: one test per path
# --------------------------------------------------------------------------------------------

def test_refine_few_valid_depths_keeps_mask():
    shape = (40, 40)
    mask = _rect(shape, 5, 25, 5, 25)  # 400 px
    depth = np.zeros(shape)
    rows, cols = np.nonzero(mask)
    depth[rows[:119], cols[:119]] = 500.0  # 119 valid depths < 120
    out, path = refine_mask(mask, depth, P0)
    assert path == "few_depths"
    assert np.array_equal(out, mask)
    # one more valid depth (120) and it is no longer the few-depths path
    depth[rows[119], cols[119]] = 500.0
    _, path = refine_mask(mask, depth, P0)
    assert path != "few_depths"


def test_refine_band_removes_far_table_leak_exactly():
    shape = (60, 80)
    depth = np.full(shape, 700.0)  # the table
    obj = _rect(shape, 10, 30, 10, 30)  # 20 x 20 = 400 px object at 500 mm
    depth[obj] = 500.0
    depth[20, 20] = 0.0  # sensor holes inside the object: invalid, removed by the band,
    depth[15, 15] = np.nan  # then filled back by the 3x3 closing
    mask = _rect(shape, 10, 30, 10, 40)  # the detector mask bleeds 10 columns onto the table
    # Z: 398 depths at 500, 200 at 700 -> 20th percentile 500 -> band keeps <= 518 mm
    out, path = refine_mask(mask, depth, P0)
    assert path == "refined"
    assert np.array_equal(out, obj)  # exactly rows 10..29, cols 10..29
    assert not out[:, 30:].any()


def test_refine_band_fallback():
    shape = (40, 40)
    mask = _rect(shape, 5, 25, 5, 25)  # 400 px
    depth = np.full(shape, 700.0)
    depth[5:10, 5:25] = 500.0  # 100 px near, 300 px far
    # 20th percentile of 400 values: position 79.8 -> among the 100 near ones -> 500 mm;
    # the band keeps 100 px < 120 -> fall back to the input mask
    out, path = refine_mask(mask, depth, P0)
    assert path == "band"
    assert np.array_equal(out, mask)


def test_refine_morphology_fallback_on_a_thin_line():
    shape = (30, 220)
    depth = np.full(shape, 700.0)
    near = _rect(shape, 10, 11, 5, 205)  # a 1-px line of 200 px at 500 mm
    depth[near] = 500.0
    mask = near | _rect(shape, 20, 21, 5, 205)  # plus a far line at 700 mm, cut by the band
    # 20th percentile 500 -> the band keeps the near line (200 px); no 3x3 square fits in it,
    # so the opening empties it -> fall back to the whole input mask (not the band's result)
    out, path = refine_mask(mask, depth, P0)
    assert path == "morphology"
    assert np.array_equal(out, mask)


def test_refine_component_fallback_many_small_blobs():
    shape = (30, 60)
    mask = np.zeros(shape, dtype=bool)
    for k in range(4):  # four 8x8 = 64 px blobs, 4-px gaps (closing bridges only <= 2 px)
        c0 = 2 + 12 * k
        mask[5:13, c0:c0 + 8] = True
    depth = np.full(shape, 700.0)
    depth[mask] = 500.0
    mask[25, 2:52] = True  # a far 1-px line (50 px at 700 mm): the band removes it
    out, path = refine_mask(mask, depth, P0)  # 256 px survive the morphology, largest 64 < 120
    assert path == "component"
    assert np.array_equal(out, mask)


def test_refine_keeps_largest_8_connected_component():
    shape = (50, 60)
    a = _rect(shape, 2, 12, 2, 12)    # 100 px
    b = _rect(shape, 12, 22, 12, 22)  # 100 px, touching a only at a corner (8-connected)
    c = _rect(shape, 30, 42, 40, 52)  # 144 px, the largest 4-connected component
    mask = a | b | c
    depth = np.full(shape, 500.0)
    out, path = refine_mask(mask, depth, P0)
    assert path == "refined"
    assert np.array_equal(out, a | b)  # 200 px as one 8-connected component


def test_refine_keeps_a_mask_touching_the_image_border():
    shape = (30, 30)
    mask = _rect(shape, 0, 20, 0, 20)
    depth = np.full(shape, 500.0)
    out, path = refine_mask(mask, depth, P0)
    assert path == "refined"
    assert np.array_equal(out, mask)  # the closing must not eat the border rows


# --------------------------------------------------------------------------------------------
# I3 helpers
# --------------------------------------------------------------------------------------------

def test_normalise():
    assert np.array_equal(normalise(np.array([3.0, 3.0, 3.0])), [0.5, 0.5, 0.5])
    assert np.array_equal(normalise(np.array([1.0, 1.0 + 1e-7])), [0.5, 0.5])  # range < 1e-6
    assert np.allclose(normalise(np.array([2.0, 4.0, 6.0, 3.0])), [0.0, 0.5, 1.0, 0.25])
    assert normalise(np.array([])).shape == (0,)
    assert np.array_equal(normalise(np.array([7.0])), [0.5])


def test_contour_length_of_rectangles():
    shape = (20, 20)
    # 5 x 8 rectangle: top and bottom rows 8 + 8, side columns 3 + 3 -> 22
    assert contour_length(_rect(shape, 4, 9, 6, 14)) == 22.0
    # the image border counts as outside: the same rectangle in the corner
    assert contour_length(_rect(shape, 0, 5, 0, 8)) == 22.0
    assert contour_length(_rect(shape, 3, 4, 2, 9)) == 7.0  # a line: every pixel
    assert contour_length(np.zeros(shape, dtype=bool)) == 0.0


def test_material_score_and_flags():
    assert material_score("glove", "leather") == 0.42  # the class wins
    assert material_score("unknown", "unknown") == OTHER_SCORE == 0.55
    assert material_score("widget", "metal") == 0.85
    assert material_score("widget", "wood") == 0.80
    assert material_score("Hammer ", "fabric") == 0.85
    for c in ("wrench", "clamp", "scissors", "knife", "screwdriver", "tool", "helmet"):
        assert material_score(c, "") == 0.85
    assert material_score("shoe", "") == 0.75
    assert material_score("cloth", "") == material_score("mask", "") == 0.35
    assert is_deformable("glove", "leather") and not is_rigid_like("glove", "leather")
    assert is_rigid_like("hammer", "metal") and not is_deformable("hammer", "metal")
    assert is_deformable("widget", "fabric") and not is_rigid_like("widget", "fabric")
    assert is_rigid_like("widget", "rubber")
    assert not is_deformable("widget", "unknown") and not is_rigid_like("widget", "unknown")


def test_params_validation():
    with pytest.raises(ValueError, match="w_P"):
        SelectionParams(w_P=-0.2)
    with pytest.raises(ValueError, match="dilate_px"):
        SelectionParams(dilate_px=8)
    with pytest.raises(ValueError, match="ref_percentile"):
        SelectionParams(ref_percentile=120.0)
    with pytest.raises(ValueError, match="min_pixels"):
        SelectionParams(min_pixels=-1)
    assert replace(P0, w_M=0.0).w_M == 0.0


# --------------------------------------------------------------------------------------------
# I4 pressed risk and block
# --------------------------------------------------------------------------------------------

def _hammer_on_cloth():
    """Cloth (index 0) 60x60 at 700 mm with a hammer (index 1) 10x30 lying on it at 675 mm.

    The cloth's visible mask is the square minus the hammer: 3600 - 300 = 3300 px.
    Q_cloth,hammer = cloth ∩ dilate(hammer, 9x9): the 18x38 box around the hammer minus the
    hammer = 684 - 300 = 384 px. Q_hammer,cloth: hammer pixels within Chebyshev 4 of the cloth =
    300 minus the 2 x 22 core (rows 39..40, cols 29..50) = 256 px.
    """
    shape = (80, 80)
    square = _rect(shape, 10, 70, 10, 70)
    hammer = _rect(shape, 35, 45, 25, 55)
    cloth = square & ~hammer
    depth = np.full(shape, 800.0)
    depth[cloth] = 700.0
    depth[hammer] = 675.0
    return np.stack([cloth, hammer]), depth


def test_rigid_on_cloth_blocks_the_cloth():
    masks, depth = _hammer_on_cloth()
    s = np.array([True, False])
    g = np.array([False, True])
    r = pressed_risk(masks, depth, s, g, P0)
    assert r.overlap_px[0, 1] == 384 and r.overlap_px[1, 0] == 256
    assert r.above[0, 1] and not r.above[1, 0]
    # alpha = 1.35 (deformable under rigid-like), beta = 1.10 (hammer 300 < cloth 3300)
    assert r.rho[0] == pytest.approx(1.35 * 1.10 * 384 / 3300)  # 0.1728
    assert r.rho[1] == 0.0
    assert r.blocked.tolist() == [True, False]
    assert "rigid" in r.reason[0] and re.search(r"candidate\(s\) 1\b", r.reason[0])
    assert r.reason[1] == ""
    r_off = pressed_risk(masks, depth, s, g, replace(P0, use_block=False))
    assert not r_off.blocked.any()
    assert r_off.rho[0] == pytest.approx(r.rho[0])


def test_cloth_draped_on_rigid_blocks_nothing():
    shape = (80, 80)
    square = _rect(shape, 10, 70, 10, 70)
    cloth = _rect(shape, 35, 45, 25, 55)  # 300 px, closer
    hammer = square & ~cloth              # 3300 px, below
    depth = np.full(shape, 800.0)
    depth[hammer] = 700.0
    depth[cloth] = 675.0
    masks = np.stack([hammer, cloth])
    r = pressed_risk(masks, depth, np.array([False, True]), np.array([True, False]), P0)
    assert r.above[0, 1] and not r.above[1, 0]  # the cloth lies above the hammer
    # alpha = 1 (the hammer is not deformable), beta = 1.10 (cloth 300 < 3300): 0.128 > tau ...
    assert r.rho[0] == pytest.approx(1.0 * 1.10 * 384 / 3300)
    assert r.rho[0] > P0.tau
    assert r.rho[1] == 0.0
    assert not r.blocked.any()  # ... yet a rigid object is never blocked
    sel = select_target(masks, depth, ["hammer", "cloth"], ["metal", "fabric"], [0.5, 0.5], P0)
    assert not sel.blocked.any() and sel.target in (0, 1)


def test_rigid_under_rigid_is_not_blocked():
    masks, depth = _hammer_on_cloth()  # the same geometry, but the bottom object is a box
    r = pressed_risk(masks, depth, np.array([False, False]), np.array([True, True]), P0)
    assert r.above[0, 1]
    assert r.rho[0] == pytest.approx(1.0 * 1.10 * 384 / 3300)  # alpha 1: not deformable
    assert r.rho[0] > P0.tau
    assert not r.blocked.any()


def test_deformable_under_a_non_rigid_is_not_blocked():
    masks, depth = _hammer_on_cloth()  # the same geometry; the top object changes
    # a glove on the cloth: alpha 1 (both deformable), rho 0.128 > tau, but no rigid-like presser
    r = pressed_risk(masks, depth, np.array([True, True]), np.array([False, False]), P0)
    assert r.above[0, 1] and r.rho[0] == pytest.approx(1.0 * 1.10 * 384 / 3300)
    assert not r.blocked.any()
    # an unknown object (neither flag) on the cloth: alpha 1.20 (s_i and not s_j)
    r = pressed_risk(masks, depth, np.array([True, False]), np.array([False, False]), P0)
    assert r.rho[0] == pytest.approx(1.20 * 1.10 * 384 / 3300)
    assert not r.blocked.any()


@pytest.mark.parametrize("dz, is_above", [(6.0, False), (7.0, True)])
def test_above_needs_more_than_the_margin(dz, is_above):
    masks, depth = _hammer_on_cloth()
    depth[masks[1]] = 700.0 - dz  # 694 + 6 < 700 is false; 693 + 6 < 700 is true
    r = pressed_risk(masks, depth, np.array([True, False]), np.array([False, True]), P0)
    assert bool(r.above[0, 1]) is is_above
    assert bool(r.blocked[0]) is is_above
    assert not r.above[1, 0]


def _side_by_side(h, knock_out=0):
    """Cloth rows 0..59, cols 0..39 at 700 mm; hammer rows 20..20+h-1, cols 40..59 at 675 mm,
    touching the cloth's right edge. |Q_hammer,cloth| = 4h (cols 40..43), |Q_cloth,hammer| =
    4(h + 8) (cols 36..39, rows 16..h+23). ``knock_out`` of the hammer's Q pixels lose depth."""
    shape = (60, 70)
    cloth = _rect(shape, 0, 60, 0, 40)
    hammer = _rect(shape, 20, 20 + h, 40, 60)
    depth = np.full(shape, 800.0)
    depth[cloth] = 700.0
    depth[hammer] = 675.0
    q = np.argwhere(_rect(shape, 20, 20 + h, 40, 44))
    depth[q[:knock_out, 0], q[:knock_out, 1]] = 0.0
    return np.stack([cloth, hammer]), depth


def test_pair_with_too_few_overlap_pixels_does_not_count():
    s, g = np.array([True, False]), np.array([False, True])
    masks, depth = _side_by_side(7)  # |Q_hammer,cloth| = 28 < 30
    r = pressed_risk(masks, depth, s, g, P0)
    assert r.overlap_px[1, 0] == 28 and r.overlap_px[0, 1] == 60
    assert not r.above.any() and r.rho[0] == 0.0
    masks, depth = _side_by_side(8)  # 32 >= 30: now it counts
    r = pressed_risk(masks, depth, s, g, P0)
    assert r.overlap_px[1, 0] == 32 and r.overlap_px[0, 1] == 64
    assert r.above[0, 1]
    assert r.rho[0] == pytest.approx(1.35 * 1.10 * 64 / 2400)
    assert not r.blocked[0]  # 0.0396 <= 0.10


def test_pair_with_too_few_valid_depths_does_not_count():
    s, g = np.array([True, False]), np.array([False, True])
    masks, depth = _side_by_side(8, knock_out=13)  # 32 px, 19 valid depths < 20
    r = pressed_risk(masks, depth, s, g, P0)
    assert r.overlap_px[1, 0] == 32
    assert not r.above.any() and r.rho[0] == 0.0
    masks, depth = _side_by_side(8, knock_out=12)  # 20 valid depths: counts
    assert pressed_risk(masks, depth, s, g, P0).above[0, 1]


# --------------------------------------------------------------------------------------------
# select_target
# --------------------------------------------------------------------------------------------

_CLOTH_HAMMER = (["cloth", "hammer"], ["fabric", "metal"])


def test_blocked_candidate_is_never_the_target():
    masks, depth = _hammer_on_cloth()
    # only confidence and boundary count: the cloth scores best (C 1 vs 0, B 1 vs 0)
    params = replace(P0, w_E=0.0, w_M=0.0, w_O=0.0, w_A=0.0, w_P=0.0)
    sel = select_target(masks, depth, *_CLOTH_HAMMER, [1.0, 0.0], params)
    assert sel.refine_path == ["refined", "refined"]
    assert np.array_equal(sel.masks, masks)  # the refinement leaves these rectangles alone
    assert sel.score[0] > sel.score[1]
    assert sel.blocked.tolist() == [True, False]
    assert sel.target == 1
    assert "rigid" in sel.block_reason[0] and sel.block_reason[1] == ""
    assert sel.rho[0] == pytest.approx(1.35 * 1.10 * 384 / 3300)
    sel_nb = select_target(masks, depth, *_CLOTH_HAMMER, [1.0, 0.0], replace(params, use_block=False))
    assert not sel_nb.blocked.any()
    assert sel_nb.target == 0  # without the block the cloth is chosen


def test_all_blocked_or_empty_gives_minus_one(monkeypatch):
    empty = select_target(np.zeros((0, 20, 20), bool), np.full((20, 20), 500.0), [], [], [], P0)
    assert empty.target == -1 and empty.score.shape == (0,)
    # I4 alone cannot block every candidate (the presser is rigid-like, hence never blocked),
    # so force the block to check that select_target then chooses none
    masks, depth = _hammer_on_cloth()

    def all_blocked(m, d, s, g, params):
        n = m.shape[0]
        return PressedRisk(rho=np.ones(n), above=np.zeros((n, n), bool),
                           overlap_px=np.zeros((n, n), int), blocked=np.ones(n, bool),
                           reason=["forced"] * n, counted=np.zeros((n, n), bool),
                           median_mm=np.full((n, n), np.nan))

    monkeypatch.setattr(ts, "pressed_risk", all_blocked)
    assert select_target(masks, depth, *_CLOTH_HAMMER, [0.5, 0.5], P0).target == -1


def test_refine_off_uses_masks_as_given():
    shape = (60, 80)
    depth = np.full(shape, 700.0)
    depth[10:30, 10:30] = 500.0
    mask = _rect(shape, 10, 30, 10, 40)  # 600 px incl. 200 px of table
    on = select_target(mask[None], depth, ["box"], ["plastic"], [0.9], P0)
    off = select_target(mask[None], depth, ["box"], ["plastic"], [0.9], replace(P0, refine=False))
    assert on.area_px.tolist() == [400] and on.refine_path == ["refined"]
    assert off.area_px.tolist() == [600] and off.refine_path == ["off"]
    assert np.array_equal(off.masks[0], mask)


def test_score_terms_and_formula():
    shape = (60, 70)
    depth = np.full(shape, 800.0)
    rects = [(5, 15, 5, 25), (30, 46, 5, 21), (5, 20, 40, 50)]  # 10x20, 16x16, 15x10; far apart
    z = [600.0, 650.0, 620.0]
    masks = np.stack([_rect(shape, *r) for r in rects])
    for m, zi in zip(masks, z):
        depth[m] = zi
    classes, materials = ["hammer", "glove", "widget"], ["metal", "leather", "unobtainium"]
    conf = np.array([0.9, 0.6, 0.75])
    sel = select_target(masks, depth, classes, materials, conf, P0)
    # raw inputs by hand
    area = np.array([200, 256, 150])
    contour = np.array([2 * 10 + 2 * 20 - 4, 2 * 16 + 2 * 16 - 4, 2 * 15 + 2 * 10 - 4])  # 56 60 46
    ratio = contour / np.sqrt(area)
    assert sel.area_px.tolist() == area.tolist()
    assert sel.contour_px.tolist() == contour.tolist()
    assert np.allclose(sel.boundary_ratio, ratio)
    assert sel.z_mm.tolist() == z
    assert sel.iou_sum.tolist() == [0.0, 0.0, 0.0] and sel.rho.tolist() == [0.0, 0.0, 0.0]
    # normalised terms by hand
    assert np.allclose(sel.E, [1.0, 0.0, 0.6])  # 1 - (z - 600)/50
    assert np.allclose(sel.B, (ratio - ratio.min()) / (ratio.max() - ratio.min()))
    assert np.allclose(sel.O, 0.5) and np.allclose(sel.P, 0.5)  # constant -> 0.5
    assert np.allclose(sel.A, [0.0, 1.0, 0.0])  # only the glove is deformable; largest area
    assert np.allclose(sel.M, [0.85, 0.42, 0.55])
    assert np.allclose(sel.C, conf)
    assert sel.deformable.tolist() == [False, True, False]
    assert sel.rigid_like.tolist() == [True, False, False]
    # S recomputed with the documented weights
    s = (0.18 * sel.C + 0.18 * sel.E + 0.16 * sel.B + 0.16 * sel.M
         - 0.07 * sel.O - 0.05 * sel.A - 0.20 * sel.P)
    assert np.allclose(sel.score, s, atol=1e-12)
    assert sel.target == int(np.argmax(s)) == 0
    # ablating M (weight 0) drops exactly its contribution
    sel_nm = select_target(masks, depth, classes, materials, conf, replace(P0, w_M=0.0))
    assert np.allclose(sel.score - sel_nm.score, 0.16 * sel.M, atol=1e-12)


def test_E_favours_the_closer_object_and_ties_go_to_the_lowest_index():
    shape = (40, 60)
    depth = np.full(shape, 800.0)
    masks = np.stack([_rect(shape, 5, 17, 5, 17), _rect(shape, 5, 17, 35, 47)])  # 12 x 12 each
    depth[masks[0]] = 700.0
    depth[masks[1]] = 650.0  # index 1 is closer
    args = (["box", "box"], ["plastic", "plastic"], [0.5, 0.5])
    sel = select_target(masks, depth, *args, P0)
    assert sel.E.tolist() == [0.0, 1.0]
    assert sel.target == 1
    sel_ne = select_target(masks, depth, *args, replace(P0, w_E=0.0))
    assert sel_ne.score[0] == sel_ne.score[1]
    assert sel_ne.target == 0  # a tie: the lowest index


# --------------------------------------------------------------------------------------------
# the exact sign-flip test (METHODS I5 statistics) against independent enumerations
# --------------------------------------------------------------------------------------------

def _exact_sign_flip_p(d) -> Fraction:
    """Distribution of Σ s_i |d_i| over all 2^n sign patterns by DP over integer sums."""
    counts = {0: 1}
    for v in (abs(int(x)) for x in d):
        nxt: dict[int, int] = {}
        for s, c in counts.items():
            nxt[s + v] = nxt.get(s + v, 0) + c
            nxt[s - v] = nxt.get(s - v, 0) + c
        counts = nxt
    t_obs = abs(sum(int(x) for x in d))
    hits = sum(c for s, c in counts.items() if abs(s) >= t_obs)
    return Fraction(hits, 2 ** len(d))


@pytest.mark.parametrize("biased", [False, True])
@pytest.mark.parametrize("seed", [0, 1, 2, 3, 11])
def test_sign_flip_exact_matches_enumeration(seed, biased):
    rng = np.random.default_rng(seed)
    if biased:  # still in {-3..3}, shifted up so that p lands in the tail
        d = rng.choice(np.arange(-3, 4), size=40, p=[.05, .05, .1, .1, .2, .25, .25])
    else:
        d = rng.integers(-3, 4, size=40)
    res = sign_flip_test(d.astype(float), method="exact")
    assert res.method == "exact"
    assert res.n_nonzero == int(np.count_nonzero(d))
    assert abs(res.p_value - float(_exact_sign_flip_p(d))) <= 1e-12


def test_sign_flip_exact_small_case_by_itertools():
    d = [3, -1, 2, 0, 1, -3, 2, 2, -1, 1, 3, -2]  # n = 12 (one zero: it flips to itself)
    t_obs = abs(sum(d))
    hits = sum(1 for signs in itertools.product((-1, 1), repeat=len(d))
               if abs(sum(s * abs(x) for s, x in zip(signs, d))) >= t_obs)
    p = hits / 2 ** len(d)
    res = sign_flip_test(np.array(d, dtype=float), method="exact")
    assert res.method == "exact" and res.n_nonzero == 11
    assert abs(res.p_value - p) <= 1e-12
    assert abs(p - float(_exact_sign_flip_p(d))) <= 1e-15
    assert 0.0 < p < 1.0 and not math.isclose(p, 1.0)
