"""Cascade fusion, selective choice and top-1 per frame (METHODS G4, G5) on hand-built cases."""
from __future__ import annotations

import numpy as np
import pytest

from graspforge.stages.models import cascade


def test_fused_posterior_is_beta_object_plus_surfel_mean():
    p_obj = np.array([[0.8, 0.2], [0.1, 0.9], [0.5, 0.5]])
    p_surf = np.array([[0.6, 0.4], [0.2, 0.8], [0.3, 0.7]])
    parent = np.array([0, 0, 1])          # hypothesis 2 has no surfels
    fused, mean = cascade.fuse_posteriors(p_obj, p_surf, parent, beta=0.6)
    assert np.allclose(mean[0], [0.4, 0.6]) and np.allclose(mean[1], [0.3, 0.7])
    assert np.isnan(mean[2]).all()
    assert np.allclose(fused[0], 0.6 * np.array([0.8, 0.2]) + 0.4 * np.array([0.4, 0.6]))
    assert np.allclose(fused[1], 0.6 * np.array([0.1, 0.9]) + 0.4 * np.array([0.3, 0.7]))
    assert np.allclose(fused[2], p_obj[2])  # no surfels: the object's posterior
    assert np.allclose(fused.sum(axis=1), 1.0)


def test_rectangle_fusion_averages_doubled_angles():
    # two surfel rectangles at 170 deg and 10 deg are the same grasp direction +-10 deg:
    # their mean must point along 0 deg (not 90 deg, the naive mean of the angles)
    r_obj = np.array([[100.0, 50.0, 0.0, 10.0, 40.0]])
    r_surf = np.array([[110.0, 50.0, np.radians(170), 10.0, 30.0],
                       [90.0, 50.0, np.radians(10), 10.0, 50.0]])
    mean, fused = cascade.fuse_rectangles(r_obj, r_surf, np.array([0, 0]), beta=0.5)
    assert mean[0, 0] == pytest.approx(100.0) and mean[0, 4] == pytest.approx(40.0)
    assert min(mean[0, 2], np.pi - mean[0, 2]) == pytest.approx(0.0, abs=1e-12)
    assert np.allclose(fused[0, [0, 1, 3, 4]], [100.0, 50.0, 10.0, 40.0])
    # beta = 1: the object's rectangle exactly; beta = 0: the surfel mean
    _, f1 = cascade.fuse_rectangles(r_obj, r_surf, np.array([0, 0]), beta=1.0)
    _, f0 = cascade.fuse_rectangles(r_obj, r_surf, np.array([0, 0]), beta=0.0)
    assert np.allclose(f1, r_obj) and np.allclose(f0[:, [0, 1, 3, 4]], mean[:, [0, 1, 3, 4]])


def test_rect_vector_round_trip_and_pi_symmetry():
    rng = np.random.default_rng(0)
    r = np.column_stack([rng.uniform(0, 640, 20), rng.uniform(0, 480, 20), rng.uniform(0, np.pi, 20),
                         rng.uniform(5, 20, 20), rng.uniform(20, 80, 20)])
    assert np.allclose(cascade.rect_from_vector(cascade.rect_vector(r)), r)
    flipped = r.copy()
    flipped[:, 2] += np.pi
    assert np.allclose(cascade.rect_vector(flipped), cascade.rect_vector(r))


def test_selective_takes_the_freest_and_keeps_the_first_on_ties():
    scores = np.array([[0.2, 0.9, 0.9, 0.1], [1.0, 1.0, 1.0, 1.0], [np.nan, 0.3, 0.1, 0.0]])
    assert cascade.choose_selective(scores).tolist() == [1, 0, 1]
    valid = np.array([[True, False, True, True]] * 3)
    assert cascade.choose_selective(scores, valid).tolist() == [2, 0, 2]


def test_top1_per_frame_is_the_most_confident_hypothesis():
    conf = np.array([0.4, 0.9, 0.7, 0.7, np.nan])
    frames = np.array([0, 0, 1, 1, 3])
    assert cascade.top1_per_frame(conf, frames, 4).tolist() == [1, 2, -1, 4]


def test_a_missing_level_leaves_the_other_rectangle():
    r_obj = np.array([[100.0, 50.0, 0.3, 10.0, 40.0], [np.nan] * 5])
    r_surf = np.array([[np.nan] * 5, [200.0, 80.0, 1.0, 12.0, 30.0]])
    mean, fused = cascade.fuse_rectangles(r_obj, r_surf, np.array([0, 1]), beta=0.6)
    assert np.allclose(fused[0], r_obj[0]) and np.allclose(mean[0], r_obj[0])  # its one surfel has none
    assert np.allclose(fused[1], r_surf[1]) and np.allclose(mean[1], r_surf[1])  # the object has none
