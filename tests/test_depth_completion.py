"""Depth completion with variance (stages/scene/depth_completion.py, METHODS H2) against
analytic depth images: planes and a sphere cap seen through a pinhole, holes of known shape,
planted see-through pixels."""
from pathlib import Path

import numpy as np
import pytest

from graspforge.stages.scene.depth_completion import (Completion, CompletionParams,
                                                      complete_depth, confidence_from)

H, W = 480, 640
FX = FY = 600.0
CX, CY = 319.5, 239.5
U, V = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
RX, RY = (U - CX) / FX, (V - CY) / FY  # ray (RX, RY, 1)

#: guarantees stated in the module docstring and checked here
PLANE_HOLE_MAX_ERR_M = 5e-5     # noise-free tilted plane, holes up to 40 px radius: 0.05 mm
SPHERE_HOLE_MAX_ERR_M = 4e-3    # sphere cap R 10 cm at 0.65 m, holes up to 20 px radius: 4 mm
SPHERE_HOLE_MEAN_ERR_M = 1.5e-3


def _plane_depth(n, d):
    """z of the plane n·p + d = 0 along every pixel's ray."""
    n = np.asarray(n, dtype=np.float64)
    return -d / (n[0] * RX + n[1] * RY + n[2])


def _sphere_depth(c, r):
    """z of the nearer intersection with the sphere (centre c, radius r), inf where missed."""
    c = np.asarray(c, dtype=np.float64)
    rr = RX * RX + RY * RY + 1.0
    rc = RX * c[0] + RY * c[1] + c[2]
    disc = rc * rc - rr * (c @ c - r * r)
    with np.errstate(invalid="ignore"):
        t = (rc - np.sqrt(disc)) / rr
    return np.where(disc > 0, t, np.inf)


def _disc(r0, c0, rad):
    return (V - r0) ** 2 + (U - c0) ** 2 <= rad ** 2


def _tilted_plane():
    n = np.array([0.3, -0.5, -1.0])
    n /= np.linalg.norm(n)
    return _plane_depth(n, 0.7)  # 0.60 .. 1.26 m, about 35° to the optical axis


def _plane_holes(seed=0):
    rng = np.random.default_rng(seed)
    big = {}
    holes = np.zeros((H, W), dtype=bool)
    for (r0, c0, rad) in [(100, 100, 40), (330, 420, 40), (300, 160, 25), (240, 320, 10),
                          (400, 560, 5), (60, 470, 3), (0, 639, 30)]:  # the last one cut by the corner
        m = _disc(r0, c0, rad)
        holes |= m
        big[(r0, c0, rad)] = m
    holes |= rng.random((H, W)) < 0.02  # random single-pixel holes
    return holes, big


def _auc(scores_pos, scores_neg):
    """ROC-AUC by the rank-sum (Mann–Whitney) formula, ties given their average rank."""
    s = np.concatenate([scores_pos, scores_neg]).astype(np.float64)
    order = np.argsort(s, kind="mergesort")
    ranks = np.empty(len(s))
    ranks[order] = np.arange(1, len(s) + 1)
    _, inv, counts = np.unique(s, return_inverse=True, return_counts=True)
    sums = np.bincount(inv, weights=ranks)
    ranks = (sums / counts)[inv]
    n_p, n_n = len(scores_pos), len(scores_neg)
    return (ranks[:n_p].sum() - n_p * (n_p + 1) / 2) / (n_p * n_n)


def test_auc_helper_against_brute_force():
    rng = np.random.default_rng(3)
    a = rng.integers(0, 5, 40).astype(float)
    b = rng.integers(0, 5, 30).astype(float)
    brute = np.mean([(x > y) + 0.5 * (x == y) for x in a for y in b])
    assert _auc(a, b) == pytest.approx(brute, abs=1e-12)


# ----------------------------------------------------------------- hole filling accuracy

def test_tilted_plane_holes_filled_exactly():
    z = _tilted_plane()
    holes, _ = _plane_holes()
    d = np.where(holes, np.nan, z).astype(np.float32)
    res = complete_depth(d)
    assert res.filled.sum() == holes.sum() and not (res.filled & ~holes).any()
    err = np.abs(res.depth_completed.astype(np.float64) - z)
    assert err[holes].max() <= PLANE_HOLE_MAX_ERR_M, err[holes].max()
    # valid, noise-free pixels keep their measured depth
    assert err[~holes].max() <= 1e-6


def test_noisy_plane_holes_within_sensor_noise():
    z = _tilted_plane()
    holes, _ = _plane_holes(seed=1)
    rng = np.random.default_rng(1)
    sig = 0.0005 + 0.0019 * z * z
    d = np.where(holes, np.nan, z + rng.normal(0.0, 1.0, z.shape) * sig).astype(np.float32)
    res = complete_depth(d)
    err = np.abs(res.depth_completed.astype(np.float64) - z)[holes]
    # the fill averages many samples: well below the per-pixel noise (1.2 .. 3.5 mm here)
    assert np.median(err) < 0.5e-3, np.median(err)
    assert err.max() < 3e-3, err.max()


def test_sphere_cap_on_plane_holes_on_the_sphere():
    table = _plane_depth([0.0, -0.3, -1.0] / np.linalg.norm([0.0, -0.3, -1.0]), 0.75)
    sph_c = np.array([0.0, 0.0, 0.75])
    z = np.minimum(table, _sphere_depth(sph_c, 0.10))
    holes = np.zeros((H, W), dtype=bool)
    for (r0, c0, rad) in [(240, 320, 20), (200, 290, 10), (275, 345, 12), (240, 265, 8)]:
        holes |= _disc(r0, c0, rad)
    on_sphere = _sphere_depth(sph_c, 0.10) < table
    # every hole lies on the cap, 12 px inside its rim at least
    from scipy.ndimage import binary_erosion
    assert (holes <= binary_erosion(on_sphere, iterations=12)).all()
    d = np.where(holes, np.nan, z).astype(np.float32)
    res = complete_depth(d)
    err = np.abs(res.depth_completed.astype(np.float64) - z)[holes]
    assert err.max() <= SPHERE_HOLE_MAX_ERR_M, err.max()
    assert err.mean() <= SPHERE_HOLE_MEAN_ERR_M, err.mean()
    # the cap is convex towards the camera: a first-order fill can only err too far
    assert np.median(res.depth_completed[holes] - z[holes]) > 0


def test_sigma_grows_inside_a_big_hole():
    z = _tilted_plane()
    holes, _ = _plane_holes()
    rng = np.random.default_rng(2)
    d = np.where(holes, np.nan, z + rng.normal(0.0, 1e-3, z.shape)).astype(np.float32)
    res = complete_depth(d)
    for (r0, c0) in [(100, 100), (330, 420)]:  # the 40 px holes
        centre = res.depth_sigma[r0, c0]
        near_edge = res.depth_sigma[r0, c0 + 39]  # 1 px inside the rim
        assert np.isfinite(centre) and np.isfinite(near_edge)
        assert centre > 2.0 * near_edge, (centre, near_edge)
        assert res.confidence[r0, c0] < res.confidence[r0, c0 + 39]
    # and it grows along a radius
    prof = res.depth_sigma[100, 100:140]
    assert prof[0] > prof[20] > prof[39]


# ----------------------------------------------------------------- confidence

def test_confidence_from_formula_and_monotone():
    tau = 0.005
    s = np.linspace(0.0, 0.02, 41)
    r = np.linspace(-0.03, 0.03, 61)
    S, R = np.meshgrid(s, r, indexing="ij")
    c32 = confidence_from(S, R, tau)
    assert c32.dtype == np.float32 and c32.shape == S.shape
    c = c32.astype(np.float64)
    np.testing.assert_allclose(c, np.exp(-(S / tau) ** 2) * np.exp(-np.abs(R) / tau), rtol=1e-6,
                               atol=1e-30)
    assert (c >= 0).all() and (c <= 1).all()
    # strictly decreasing in σ (each residual) and in |residual| (each σ) where not underflowed
    ok = c[1:, :] > 1e-30
    assert (np.diff(c, axis=0)[ok] < 0).all()
    half = c[:, 30:]  # residual 0 .. 0.03
    ok = half[:, 1:] > 1e-30
    assert (np.diff(half, axis=1)[ok] < 0).all()
    # symmetric in the residual, NaN residual drops the second factor, NaN σ gives 0
    np.testing.assert_allclose(c[:, :30][:, ::-1], c[:, 31:])
    np.testing.assert_allclose(confidence_from(s, np.nan, tau), np.exp(-(s / tau) ** 2), rtol=1e-6)
    assert confidence_from(np.nan, 0.0, tau) == 0.0
    assert confidence_from(0.0, 0.0, tau) == 1.0
    with pytest.raises(ValueError):
        confidence_from(0.001, 0.0, 0.0)


def test_planted_far_cluster_amid_holes_less_confident():
    """Valid pixels set 3 cm too far amid holes (a see-through cluster) on a noisy plane."""
    z = _tilted_plane()
    rng = np.random.default_rng(9)
    d = z + rng.normal(0.0, 1.0, z.shape) * (0.0005 + 0.0019 * z * z)
    patch = (V >= 200) & (V < 240) & (U >= 300) & (U < 340)
    roll = rng.random((H, W))
    d[patch & (roll < 0.4)] = np.nan
    planted = patch & (roll >= 0.4) & (roll < 0.65)
    d[planted] += 0.03
    res = complete_depth(d.astype(np.float32))
    clean = np.isfinite(d) & ~planted
    c = res.confidence
    assert np.median(c[planted]) < 0.1 * np.median(c[clean]), (np.median(c[planted]),
                                                               np.median(c[clean]))
    assert np.percentile(c[planted], 90) < np.percentile(c[clean & patch], 10)
    assert _auc(1.0 - c[planted], 1.0 - c[clean]) > 0.95


def _box_scene(seed=0):
    """A table plane (0.75 m, slightly tilted) with a 6 cm high box; a patch of the box top is
    'transparent': 30 % holes, 25 % see-through (the table's depth behind), the rest true depth
    with 3x the sensor noise. Elsewhere sensor noise and 3 % random holes."""
    rng = np.random.default_rng(seed)
    nt = np.array([0.0, -0.25, -1.0])
    nt /= np.linalg.norm(nt)
    table = _plane_depth(nt, 0.75)
    top = _plane_depth(nt, 0.69)  # parallel to the table, 6 cm nearer
    box = (V >= 140) & (V < 340) & (U >= 200) & (U < 440)
    z = np.where(box, top, table)
    sig = 0.0005 + 0.0019 * z * z
    meas = z + rng.normal(0.0, 1.0, z.shape) * sig
    patch = (V >= 190) & (V < 290) & (U >= 260) & (U < 380)
    roll = rng.random((H, W))
    hole = np.where(patch, roll < 0.30, rng.random((H, W)) < 0.03)
    see = patch & (roll >= 0.30) & (roll < 0.55)
    noisy = patch & (roll >= 0.55)
    meas = np.where(see, table + rng.normal(0.0, 1.0, z.shape) * sig, meas)
    meas = np.where(noisy, z + 3.0 * rng.normal(0.0, 1.0, z.shape) * sig, meas)
    meas = np.where(hole, np.nan, meas).astype(np.float32)
    return meas, z, see, patch


def test_see_through_pixels_get_low_confidence():
    meas, z, see, patch = _box_scene()
    res = complete_depth(meas)
    valid = np.isfinite(meas)
    assert (np.abs(meas[see] - z[see]) > 0.04).all()  # see-through: 5 .. 6 cm too far
    wrong = see
    clean = valid & ~see
    c = res.confidence
    auc_all = _auc(1.0 - c[wrong], 1.0 - c[clean])
    auc_patch = _auc(1.0 - c[wrong], 1.0 - c[clean & patch])
    assert auc_all > 0.95, auc_all
    assert auc_patch > 0.9, auc_patch
    assert np.median(c[wrong]) < 0.5 * np.median(c[clean & patch])
    # the robust estimate puts the see-through pixels back on the box top
    err_meas = np.abs(meas[see] - z[see])
    err_hat = np.abs(res.depth_completed[see] - z[see])
    assert np.median(err_hat) < 0.1 * np.median(err_meas)
    # the step edge between box and table is not taken for see-through on either side
    rows = slice(160, 320)
    far_side = c[rows, 444:450][valid[rows, 444:450]]   # table just right of the box
    near_side = c[rows, 432:438][valid[rows, 432:438]]  # box top just left of its edge
    assert np.median(far_side) > 0.3 and np.median(near_side) > 0.3, (np.median(far_side),
                                                                        np.median(near_side))
    # holes in the patch are filled near the box top, not the table
    hp = patch & ~valid
    assert np.median(np.abs(res.depth_completed[hp] - z[hp])) < 0.004


def test_valid_pixels_amid_holes_less_confident():
    z = _tilted_plane()
    rng = np.random.default_rng(4)
    d = z.copy()
    sparse = (V >= 100) & (V < 200) & (U >= 100) & (U < 200)
    d[sparse & (rng.random((H, W)) < 0.7)] = np.nan  # 70 % holes, the rest exact
    res = complete_depth(d.astype(np.float32))
    dense = (V >= 300) & (V < 400) & (U >= 300) & (U < 400)
    keep = np.isfinite(d)
    assert np.median(res.confidence[sparse & keep]) < np.median(res.confidence[dense & keep])
    assert np.median(res.depth_sigma[sparse & keep]) > np.median(res.depth_sigma[dense & keep])


# ----------------------------------------------------------------- contract

def test_region_outside_left_invalid():
    z = _tilted_plane()
    holes, _ = _plane_holes()
    d = np.where(holes, np.nan, z).astype(np.float32)
    region = np.zeros((H, W), dtype=bool)
    region[:, : W // 2] = True
    res = complete_depth(d, region=region)
    out = holes & ~region
    assert out.any()
    assert np.isnan(res.depth_completed[out]).all() and np.isnan(res.depth_sigma[out]).all()
    assert (res.confidence[out] == 0).all() and not res.filled[out].any()
    assert (res.filled == (holes & region)).all()
    # valid pixels outside the region are still scored and kept
    vo = ~holes & ~region
    assert np.isfinite(res.depth_completed[vo]).all() and (res.confidence[vo] > 0).all()
    # and the inside is filled as without a region
    full = complete_depth(d)
    np.testing.assert_allclose(res.depth_completed[holes & region],
                               full.depth_completed[holes & region], atol=1e-5)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_invalid_encodings_alike_dtypes_shapes(dtype):
    z = _tilted_plane()
    holes, _ = _plane_holes()
    rng = np.random.default_rng(5)
    z = z + rng.normal(0.0, 1e-3, z.shape)
    a = np.where(holes, np.nan, z).astype(dtype)
    b = np.where(holes, 0.0, z).astype(dtype)
    c = np.where(holes, -1.0, z).astype(dtype)
    ra, rb, rc = complete_depth(a), complete_depth(b), complete_depth(c)
    for r in (ra, rb, rc):
        assert isinstance(r, Completion)
        for arr in (r.depth_completed, r.depth_sigma, r.confidence):
            assert arr.shape == (H, W) and arr.dtype == np.float32
        assert r.filled.shape == (H, W) and r.filled.dtype == np.bool_
        assert np.isfinite(r.depth_completed).all() and np.isfinite(r.depth_sigma).all()
        assert (r.depth_sigma > 0).all()
        assert (r.confidence >= 0).all() and (r.confidence <= 1).all()
    for r in (rb, rc):
        for f in ("depth_completed", "depth_sigma", "confidence", "filled"):
            np.testing.assert_array_equal(getattr(ra, f), getattr(r, f))


def test_deterministic_and_input_untouched():
    meas, *_ = _box_scene(seed=7)
    before = meas.copy()
    r1 = complete_depth(meas)
    r2 = complete_depth(meas.copy())
    np.testing.assert_array_equal(meas, before)
    for f in ("depth_completed", "depth_sigma", "confidence", "filled"):
        np.testing.assert_array_equal(getattr(r1, f), getattr(r2, f))


def test_odd_sizes_all_invalid_and_tiny():
    rng = np.random.default_rng(6)
    d = (0.8 + 0.01 * rng.random((37, 53))).astype(np.float32)
    d[10:20, 10:20] = np.nan
    r = complete_depth(d)
    assert r.depth_completed.shape == (37, 53) and r.filled[10:20, 10:20].all()
    assert np.isfinite(r.depth_completed).all()
    assert np.abs(r.depth_completed[10:20, 10:20] - 0.805).max() < 0.01
    empty = complete_depth(np.full((20, 30), np.nan))
    assert np.isnan(empty.depth_completed).all() and (empty.confidence == 0).all()
    assert not empty.filled.any()
    one = np.full((5, 5), np.nan)
    one[2, 2] = 0.5
    r1 = complete_depth(one)
    assert np.allclose(r1.depth_completed, 0.5) and r1.confidence[2, 2] < 0.5


def test_params_validated_and_bad_input():
    with pytest.raises(ValueError, match="tau_d_m"):
        CompletionParams(tau_d_m=0.0)
    with pytest.raises(ValueError, match="noise_a"):
        CompletionParams(noise_a=-1.0)
    with pytest.raises(ValueError, match="loo_radius"):
        CompletionParams(loo_radius=0)
    with pytest.raises(ValueError, match="loo_radius"):
        CompletionParams(loo_radius=2.5)
    with pytest.raises(ValueError, match="far_majority"):
        CompletionParams(far_majority=1.5)
    with pytest.raises(ValueError, match="levels"):
        CompletionParams(levels=0)
    with pytest.raises(ValueError, match="density_weight_m"):
        CompletionParams(density_weight_m=float("nan"))
    assert CompletionParams().tau_d_m == 0.005
    with pytest.raises(ValueError, match="shape"):
        complete_depth(np.ones((4, 4, 1)))
    with pytest.raises(ValueError, match="region"):
        complete_depth(np.ones((4, 4)), region=np.ones((3, 4), bool))


def test_params_change_the_result():
    meas, *_ = _box_scene(seed=8)
    a = complete_depth(meas)
    b = complete_depth(meas, params=CompletionParams(tau_d_m=0.01))
    assert (b.confidence >= a.confidence - 1e-6).all() and (b.confidence > a.confidence).any()
    c = complete_depth(meas, params=CompletionParams(density_weight_m=0.0))
    assert np.median(c.depth_sigma) <= np.median(a.depth_sigma)


def test_holes_on_a_step_edge_not_blended():
    """Holes straddling the box's border: no plane blend of box top and table (6 cm apart)."""
    nt = np.array([0.0, -0.25, -1.0])
    nt /= np.linalg.norm(nt)
    table, top = _plane_depth(nt, 0.75), _plane_depth(nt, 0.69)
    box = (V >= 140) & (V < 340) & (U >= 200) & (U < 440)
    z = np.where(box, top, table)
    hole = _disc(240, 440, 15) | _disc(140, 300, 12) | _disc(340, 200, 10)
    res = complete_depth(np.where(hole, np.nan, z).astype(np.float32))
    err = np.abs(res.depth_completed.astype(np.float64) - z)[hole]
    assert err.max() <= 6e-3, err.max()  # a blend would be off by up to 3 cm
    assert np.median(err) <= 2e-3, np.median(err)
    from scipy.ndimage import distance_transform_edt
    to_edge = distance_transform_edt(box) + distance_transform_edt(~box)
    at_edge, away = hole & (to_edge <= 3), hole & (to_edge > 8)
    assert np.median(res.confidence[at_edge]) < np.median(res.confidence[away])


REALSENSE = (Path(__file__).resolve().parents[1].parent / "shared" / "data" / "captures"
             / "realsense_tabletop" / "npz" / "white_mug.npz")


def test_real_realsense_frame_contract():
    depth = np.load(REALSENSE)["depth"]
    valid = np.isfinite(depth) & (depth > 0)
    region = np.zeros(depth.shape, dtype=bool)
    region[100:400, 150:500] = True
    res = complete_depth(depth, region=region)
    assert (res.filled == (~valid & region)).all()
    defined = valid | res.filled
    assert np.isfinite(res.depth_completed[defined]).all() and np.isfinite(res.depth_sigma[defined]).all()
    assert np.isnan(res.depth_completed[~defined]).all() and (res.confidence[~defined] == 0).all()
    assert (res.confidence >= 0).all() and (res.confidence <= 1).all()
    lo, hi = np.percentile(depth[valid], [0.5, 99.5])
    assert (res.depth_completed[res.filled] > 0.5 * lo).all()
    assert (res.depth_completed[res.filled] < 2.0 * hi).all()
    # filled pixels are less confident than valid ones overall
    assert np.median(res.confidence[res.filled]) < np.median(res.confidence[valid])


def test_row_blocks_do_not_change_the_result(monkeypatch):
    """The valid-pixel stage runs in blocks of rows with a halo: same result as one block."""
    import graspforge.stages.scene.depth_completion as dc

    meas, *_ = _box_scene(seed=11)
    a = dc.complete_depth(meas)
    monkeypatch.setattr(dc, "_STRIP", 10 ** 6)
    b = dc.complete_depth(meas)
    monkeypatch.setattr(dc, "_STRIP", 37)
    c = dc.complete_depth(meas)
    for r in (b, c):
        for f in ("depth_completed", "depth_sigma", "confidence"):
            np.testing.assert_allclose(getattr(a, f), getattr(r, f), rtol=1e-5, atol=1e-7)
        np.testing.assert_array_equal(a.filled, r.filled)
