"""The missing-depth family (METHODS H5): exact shares per object, blobs, identity at r = 0."""
import numpy as np
import pytest
from scipy import ndimage

from graspforge.stages.scene.missing_depth import remove_missing_depth, target_labels
from graspforge.stages.scene.rgbd import Frame, SceneObject


def _frame(transparent=(True, False, True)):
    h, w = 120, 160
    depth = np.full((h, w), 0.7, dtype=np.float32)
    masks = np.zeros((h, w), dtype=np.int16)
    masks[10:60, 10:70] = 1
    masks[70:110, 20:60] = 2
    masks[20:100, 90:150] = 3
    depth[masks > 0] = 0.65
    rng = np.random.default_rng(0)
    depth[rng.random((h, w)) < 0.1] = np.nan  # holes already there are not counted
    objs = [SceneObject(f"o{k}", np.eye(4), False, t) for k, t in enumerate(transparent)]
    return Frame("f", np.zeros((h, w, 3), np.uint8), depth, np.eye(3), np.eye(4), masks, objs)


@pytest.mark.parametrize("r", [0.1, 0.3, 0.5, 0.7])
def test_removes_exactly_the_requested_share_of_each_target(r):
    f = _frame()
    out = remove_missing_depth(f, r, np.random.default_rng(1), blob_px=4.0)
    valid = np.isfinite(f.depth)
    total = 0
    for k in (1, 3):  # the transparent ones
        n = int(((f.masks == k) & valid).sum())
        removed = int((out.removed & (f.masks == k)).sum())
        assert removed == round(r * n)
        total += removed
    assert not (out.removed & (f.masks == 2)).any()  # opaque object untouched
    assert not (out.removed & (f.masks == 0)).any()  # background untouched
    assert not (out.removed & ~valid).any()  # only valid pixels are removed
    assert out.n_removed == total == int(out.removed.sum())
    assert np.isnan(out.depth[out.removed]).all()
    keep = ~out.removed
    np.testing.assert_array_equal(out.depth[keep], f.depth[keep])


def test_removed_pixels_form_blobs_not_salt_and_pepper():
    f = _frame()
    out = remove_missing_depth(f, 0.3, np.random.default_rng(2), blob_px=6.0)
    # neighbours of removed pixels are far more often removed than the share would give by chance
    inside = (f.masks == 3) & np.isfinite(f.depth)
    nb = ndimage.convolve(out.removed.astype(float), np.ones((3, 3)) / 8.0, mode="constant") \
        - out.removed / 8.0
    frac_nb = nb[out.removed & inside].mean()
    assert frac_nb > 0.6  # uniform random removal would give about 0.3 * 0.9


def test_ratio_zero_is_the_nominal_depth_and_draws_nothing():
    f = _frame()
    g = np.random.default_rng(3)
    state = g.bit_generator.state
    out = remove_missing_depth(f, 0.0, g)
    assert out.depth is f.depth and out.n_removed == 0
    assert g.bit_generator.state == state


def test_targets_and_frames_without_targets():
    f = _frame((False, False, False))
    assert target_labels(f) == []
    out = remove_missing_depth(f, 0.5, np.random.default_rng(0))
    assert out.n_removed == 0 and out.depth is f.depth
    assert target_labels(f, "objects") == [1, 2, 3]
    out = remove_missing_depth(f, 0.5, np.random.default_rng(0), targets="objects")
    assert out.n_removed == sum(round(0.5 * int(((f.masks == k) & np.isfinite(f.depth)).sum()))
                                for k in (1, 2, 3))
    with pytest.raises(ValueError):
        remove_missing_depth(f, 1.5, np.random.default_rng(0))


def test_deterministic_for_a_seed():
    f = _frame()
    a = remove_missing_depth(f, 0.4, np.random.default_rng(7))
    b = remove_missing_depth(f, 0.4, np.random.default_rng(7))
    np.testing.assert_array_equal(a.removed, b.removed)
