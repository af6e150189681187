"""Fixation: weighted dispersion (Eq. 4.3–4.4) and the angular variant, against numpy / scipy / cv2 oracles."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from scipy.spatial.distance import pdist

from pupil_plugin.core.camera import CameraIntrinsics
from pupil_plugin.core.fixation_detector import (FixationDetector, FixationParams, GazePoint, max_pairwise_angle_deg,
                                                 rays_from_norm_pos, weighted_centroid, weighted_dispersion)

WORLD = CameraIntrinsics(1280, 720, np.array([[910.0, 0, 640.5], [0, 905.0, 361.0], [0, 0, 1]]),
                         np.array([0.12, -0.25, 0.001, -0.0005, 0.1]))


def test_thesis_table6_defaults():
    p = FixationParams()
    assert (p.minimum_fixation_duration_s, p.dispersion_threshold) == (1.0, 0.07)


@settings(max_examples=50, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(2, 200))
def test_weighted_dispersion_matches_numpy_weighted_covariance(seed, n):
    rng = np.random.default_rng(seed)
    points = rng.uniform(0, 1, (n, 2))
    weights = rng.uniform(0.01, 1, n)
    cov = np.cov(points.T, aweights=weights, bias=True)  # the oracle: numpy's weighted (biased) covariance
    assert weighted_dispersion(points, weights) == pytest.approx(math.sqrt(np.trace(cov)), rel=1e-9, abs=1e-12)
    np.testing.assert_allclose(weighted_centroid(points, weights), np.average(points, axis=0, weights=weights))


def test_equal_weights_give_the_population_std():
    points = np.array([[0.0, 0.0], [0.2, 0.0], [0.0, 0.4], [0.2, 0.4]])
    # σ_u = 0.1, σ_v = 0.2 → sqrt(0.01 + 0.04)
    assert weighted_dispersion(points, np.ones(4)) == pytest.approx(math.sqrt(0.05))


def test_zero_weight_samples_do_not_count():
    points = np.array([[0.5, 0.5], [0.52, 0.5], [0.0, 1.0]])
    assert weighted_dispersion(points, [1.0, 1.0, 0.0]) == pytest.approx(0.01)


def test_dispersion_edge_cases():
    assert math.isnan(weighted_dispersion(np.zeros((0, 2)), np.zeros(0)))
    assert math.isnan(weighted_dispersion([[0.1, 0.2]], [0.0]))
    assert weighted_dispersion([[0.1, 0.2]], [1.0]) == 0.0
    assert np.all(np.isnan(weighted_centroid([[0.1, 0.2]], [0.0])))


@pytest.mark.parametrize("points, weights, match", [
    (np.zeros((3, 3)), np.ones(3), "norm_pos"), (np.zeros((3, 2)), np.ones(2), "confidence"),
    (np.full((2, 2), np.nan), np.ones(2), "finite"), (np.zeros((2, 2)), [-1.0, 1.0], ">= 0")])
def test_dispersion_bad_input(points, weights, match):
    with pytest.raises(ValueError, match=match):
        weighted_dispersion(points, weights)


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(2, 60))
def test_max_pairwise_angle_matches_scipy_pdist(seed, n):
    d = np.random.default_rng(seed).normal(size=(n, 3)) + [0, 0, 3]
    oracle = np.degrees(np.arccos(np.clip(1.0 - pdist(d, "cosine"), -1, 1))).max()
    assert max_pairwise_angle_deg(d) == pytest.approx(oracle, abs=1e-6)


def test_max_pairwise_angle_edge_cases():
    assert max_pairwise_angle_deg(np.zeros((0, 3))) == 0.0
    assert max_pairwise_angle_deg([[0, 0, 1]]) == 0.0
    assert max_pairwise_angle_deg([[0, 0, 1], [1, 0, 0]]) == pytest.approx(90.0)
    with pytest.raises(ValueError, match="shape"):
        max_pairwise_angle_deg([[0, 1]])


def test_rays_from_norm_pos_use_a_bottom_left_origin_and_undistort():
    norm = np.array([[0.5, 0.5], [0.1, 0.9], [0.8, 0.2]])
    rays = rays_from_norm_pos(norm, WORLD)
    pixels = np.column_stack([norm[:, 0] * 1280, (1 - norm[:, 1]) * 720])
    xy = cv2.undistortPoints(pixels.reshape(-1, 1, 2), WORLD.K, WORLD.D).reshape(-1, 2)
    oracle = np.column_stack([xy, np.ones(3)])
    oracle /= np.linalg.norm(oracle, axis=1, keepdims=True)
    np.testing.assert_allclose(rays, oracle, atol=1e-7)
    assert rays[1, 1] < 0 < rays[2, 1]  # v near 1 is the top of the image: camera y points down


def still(t0, t1, target, rng, *, noise=0.005, fps=120.0, confidence=0.95):
    return [GazePoint(float(t), tuple(np.asarray(target) + rng.normal(0, noise, 2)), confidence)
            for t in np.arange(t0, t1, 1 / fps)]


def run(detector, points):
    return [detector.update(p) for p in points]


def test_still_gaze_fixates_once_the_window_is_full():
    rng = np.random.default_rng(0)
    states = run(FixationDetector(), still(0.0, 1.5, (0.4, 0.6), rng))
    times = np.array([s.t_pupil_s for s in states])
    fixating = np.array([s.is_fixating for s in states])
    assert not fixating[times < 0.99].any() and fixating[times >= 1.0].all()
    assert "shorter" in states[10].reason and not states[10]
    last = states[-1]
    assert last and last.reason == "" and last.dispersion < 0.01
    np.testing.assert_allclose(last.centroid_norm_pos, (0.4, 0.6), atol=0.003)
    assert math.isnan(last.dispersion_deg)


def test_a_saccade_ends_the_fixation_until_a_new_window_fills():
    rng = np.random.default_rng(1)
    points = still(0.0, 1.5, (0.3, 0.3), rng) + still(1.5, 3.0, (0.7, 0.6), rng)
    states = run(FixationDetector(), points)
    t = np.array([s.t_pupil_s for s in states])
    fixating = np.array([s.is_fixating for s in states])
    assert fixating[(t > 1.2) & (t < 1.5)].all()
    assert not fixating[(t > 1.55) & (t < 2.45)].any()
    assert fixating[t > 2.55].all()
    assert "dispersion" in states[int(np.searchsorted(t, 2.0))].reason


def test_low_confidence_samples_are_ignored_and_too_many_of_them_refuse():
    rng = np.random.default_rng(2)
    points = still(0.0, 1.2, (0.5, 0.5), rng)
    garbage = [GazePoint(p.t_pupil_s, tuple(rng.uniform(0, 1, 2)), 0.1) if 0.5 < p.t_pupil_s < 0.7 else p
               for p in points]
    assert run(FixationDetector(), garbage)[-1].is_fixating  # weighting alone would not survive this garbage
    mostly_bad = [GazePoint(p.t_pupil_s, p.norm_pos, 0.2) if p.t_pupil_s > 0.3 else p for p in points]
    last = run(FixationDetector(), mostly_bad)[-1]
    assert not last and "too few confident" in last.reason
    none = run(FixationDetector(), [GazePoint(0.0, (0.5, 0.5), 0.0)])[-1]
    assert not none and "no confident" in none.reason


def test_the_thesis_section_5_1_threshold_is_stricter():
    rng = np.random.default_rng(3)
    points = still(0.0, 1.2, (0.5, 0.5), rng, noise=0.035)  # dispersion ≈ 0.035·√2 ≈ 0.05
    assert run(FixationDetector(), points)[-1].is_fixating
    assert not run(FixationDetector(FixationParams(dispersion_threshold=0.03)), points)[-1].is_fixating


def test_angular_variant_thresholds_degrees():
    rng = np.random.default_rng(4)
    points = still(0.0, 1.2, (0.5, 0.5), rng, noise=0.004)
    params = FixationParams(method="angular", max_dispersion_deg=3.0)
    last = run(FixationDetector(params, intrinsics=WORLD), points)[-1]
    assert last.is_fixating and 0.5 < last.dispersion_deg < 3.0
    tight = FixationParams(method="angular", max_dispersion_deg=0.3)
    last = run(FixationDetector(tight, intrinsics=WORLD), points)[-1]
    assert not last.is_fixating and "deg" in last.reason


def test_angular_method_without_intrinsics_waits_for_them_with_a_reason():
    # A host learns the world intrinsics with its first frame; gaze before it must not break the detector.
    rng = np.random.default_rng(7)
    points = still(0.0, 1.3, (0.5, 0.5), rng, noise=0.004)
    detector = FixationDetector(FixationParams(method="angular"))
    states = run(detector, points[:-1])
    assert not any(states) and all("intrinsics" in s.reason for s in states)
    assert all(math.isnan(s.dispersion_deg) for s in states)
    detector.set_intrinsics(WORLD)
    last = detector.update(points[-1])  # the window so far is re-projected through the new intrinsics
    assert last and last.reason == ""
    window = [p.norm_pos for p in points if p.t_pupil_s >= points[-1].t_pupil_s - 1.0 - 1e-9]
    oracle = np.degrees(np.arccos(np.clip(1.0 - pdist(rays_from_norm_pos(window, WORLD), "cosine"), -1, 1))).max()
    assert last.dispersion_deg == pytest.approx(oracle, abs=1e-6)


def test_set_intrinsics_needs_camera_intrinsics():
    with pytest.raises(ValueError, match="CameraIntrinsics"):
        FixationDetector().set_intrinsics("not a camera")
    with pytest.raises(ValueError, match="CameraIntrinsics"):
        FixationDetector(intrinsics=WORLD.K)


def test_weighted_method_reports_the_angle_once_it_has_intrinsics():
    rng = np.random.default_rng(8)
    points = still(0.0, 1.2, (0.5, 0.5), rng, noise=0.004)
    detector = FixationDetector()
    assert math.isnan(run(detector, points)[-1].dispersion_deg)
    detector.set_intrinsics(WORLD)
    state = detector.update(GazePoint(1.2, (0.5, 0.5), 0.9))
    assert state and 0.5 < state.dispersion_deg < 3.0


def test_streaming_angle_equals_pdist_over_the_window():
    # Up to ~600 samples per window (past the ray buffer's first capacity), a camera change midway.
    rng = np.random.default_rng(9)
    n = 3000
    t = np.cumsum(rng.uniform(0.001, 0.004, n))
    pos = np.clip(0.5 + np.cumsum(rng.normal(0, 0.003, (n, 2)), axis=0), 0.05, 0.95)
    conf = rng.uniform(0.0, 1.0, n)
    other = CameraIntrinsics(640, 480, np.array([[600.0, 0, 320.0], [0, 600.0, 240.0], [0, 0, 1]]), np.zeros(5))
    d = FixationDetector(FixationParams(method="angular"), intrinsics=WORLD)
    for k in range(n):
        if k == n // 2:
            d.set_intrinsics(other)
        state = d.update(GazePoint(float(t[k]), (float(pos[k, 0]), float(pos[k, 1])), float(conf[k])))
        if k % 89:
            continue
        first = max(0, int(np.searchsorted(t, t[k] - 1.0, side="right")) - 1)
        sel = slice(first, k + 1)
        keep = conf[sel] >= 0.6
        rays = rays_from_norm_pos(pos[sel][keep], WORLD if k < n // 2 else other)
        oracle = np.degrees(np.arccos(np.clip(1.0 - pdist(rays, "cosine"), -1, 1))).max() if keep.sum() > 1 else 0.0
        assert state.dispersion_deg == pytest.approx(oracle, abs=1e-5)


def test_clock_reset_and_bad_input():
    d = FixationDetector()
    rng = np.random.default_rng(5)
    run(d, still(10.0, 11.5, (0.5, 0.5), rng))
    assert not d.update(GazePoint(1.0, (0.5, 0.5), 0.9)).is_fixating
    with pytest.raises(ValueError, match="GazePoint"):
        d.update((1.0, (0.5, 0.5), 0.9))


def test_after_pupil_time_is_set_back_steady_gaze_fixates_again_on_the_new_samples_only():
    d = FixationDetector()
    rng = np.random.default_rng(6)
    run(d, still(1000.0, 1002.0, (0.2, 0.3), rng))
    states = run(d, still(0.0, 1.5, (0.7, 0.6), rng))  # Pupil time set back by 1000 s, gaze elsewhere
    times = np.array([s.t_pupil_s for s in states])
    fixating = np.array([s.is_fixating for s in states])
    # A fresh 1 s window is needed: nothing before t = 1 s, every sample from then on.
    assert not fixating[times < 0.99].any() and fixating[times >= 1.0].all()
    np.testing.assert_allclose(states[-1].centroid_norm_pos, (0.7, 0.6), atol=0.003)


@pytest.mark.parametrize("kwargs", [dict(minimum_fixation_duration_s=0), dict(dispersion_threshold=-1),
                                    dict(method="3d"), dict(min_confidence=1.5), dict(max_dispersion_deg=math.nan)])
def test_bad_params_raise(kwargs):
    with pytest.raises(ValueError):
        FixationParams(**kwargs)


def test_streaming_dispersion_equals_the_batch_formula_over_the_window():
    rng = np.random.default_rng(6)
    n = 9000  # more than one exact re-summation period
    t = np.cumsum(rng.uniform(0.002, 0.012, n))
    pos = np.clip(0.5 + np.cumsum(rng.normal(0, 0.004, (n, 2)), axis=0), 0, 1)
    conf = rng.uniform(0.0, 1.0, n)
    d = FixationDetector()
    for k in range(n):
        state = d.update(GazePoint(float(t[k]), (float(pos[k, 0]), float(pos[k, 1])), float(conf[k])))
        if k % 97:
            continue
        first = max(0, int(np.searchsorted(t, t[k] - 1.0, side="right")) - 1)  # one sample at/before the horizon
        sel = slice(first, k + 1)
        keep = conf[sel] >= 0.6
        if keep.any():
            # sqrt of a rounded-to-zero variance is ~1e-8; thresholds are ~1e-2
            assert state.dispersion == pytest.approx(weighted_dispersion(pos[sel][keep], conf[sel][keep]), abs=1e-6)
            assert state.n_confident == keep.sum()
