"""Robust temporal averaging of gaze intersections."""

from __future__ import annotations

import numpy as np
import pytest

from pupil_plugin.core.stability_window import StabilityParams, StabilityWindow


def fill(window, rng, *, n=60, rate_hz=30.0, t0=0.0, centre=(0.0, -0.6, 0.0), noise_m=0.03, outliers=0):
    normal = np.array([0.0, 0.0, 1.0])
    for i in range(n):
        t = t0 + i / rate_hz
        point = np.asarray(centre) + rng.normal(scale=noise_m, size=3)
        n_i = normal + rng.normal(scale=0.02, size=3)
        if i < outliers:
            point = point + np.array([0.5, 0.3, 0.0])  # gaze still on the previous target
        window.add(t, point, n_i if i % 2 else -n_i)  # normals arrive with either sign
    return t


def test_robust_mean_rejects_the_previous_target():
    rng = np.random.default_rng(1)
    window = StabilityWindow()
    t = fill(window, rng, outliers=12)
    result = window.estimate(t)
    assert result
    assert np.linalg.norm(result.point_m - (0.0, -0.6, 0.0)) < 0.015
    assert abs(abs(result.normal[2]) - 1.0) < 1e-3
    assert result.n_inliers <= result.n_samples - 12 + 2


def test_not_stable_reasons():
    rng = np.random.default_rng(2)
    window = StabilityWindow(StabilityParams(window_s=2.0, min_samples=5))
    assert "need 5" in window.estimate(0.0).reason
    fill(window, rng, n=10, rate_hz=30.0)
    assert "only" in window.estimate(10 / 30).reason  # 0.3 s of data in a 2 s window
    jumpy = StabilityWindow()
    for i in range(60):
        jumpy.add(i / 30, rng.uniform(-1, 1, 3), (0, 0, 1))
    assert "not steady" in jumpy.estimate(2.0).reason


def _agreeing(window, n_samples, n_agree, centre=(0.0, -0.6, 0.0)):
    """n_samples over 1.9 s: n_agree (a majority) exactly at centre, the others 0.5 m off it along +-x, +-y, +-z
    in turn, so that the median stays at centre and the inlier distance is min_outlier_distance_m (2 cm)."""
    offsets = 0.5 * np.array([(1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0), (0, 0, 1), (0, 0, -1)])
    times = np.linspace(0.0, 1.9, n_samples)
    for i, t in enumerate(times):
        window.add(t, np.add(centre, 0.0 if i < n_agree else offsets[(i - n_agree) % 6]), (0.0, 0.0, 1.0))
    return times[-1]


@pytest.mark.parametrize("n_agree, stable", [(15, False), (16, True)])
def test_too_few_agreeing_intersections_are_not_stable(n_agree, stable):
    window = StabilityWindow(StabilityParams(min_inlier_fraction=0.8))
    t = _agreeing(window, 20, n_agree)
    result = window.estimate(t)
    if stable:  # 16 of 20 is 0.8
        assert result and result.n_inliers == 16 and np.allclose(result.point_m, (0.0, -0.6, 0.0))
    else:
        assert not result and result.reason == "gaze is not steady: 15 of 20 intersections agree"


def test_fewer_agreeing_intersections_than_min_samples_are_not_stable():
    window = StabilityWindow(StabilityParams(min_samples=5))
    t = _agreeing(window, 6, 4)  # 4 of 6 is above the 0.5 fraction but below 5 samples
    assert window.estimate(t).reason == "gaze is not steady: 4 of 6 intersections agree"


def test_out_of_order_samples_are_ignored():
    rng = np.random.default_rng(4)
    window = StabilityWindow()
    t = fill(window, rng)
    before = window.estimate(t)
    window.add(t - 0.5, (0.5, 0.3, 0.0), (0.0, 0.0, 1.0))  # late, and far from the others
    after = window.estimate(t)
    assert len(window) == 60 and after.n_samples == 60
    assert np.array_equal(after.point_m, before.point_m) and after.n_inliers == before.n_inliers


def test_old_samples_expire():
    rng = np.random.default_rng(3)
    window = StabilityWindow()
    fill(window, rng, centre=(0.5, 0.0, 0.0))
    t = fill(window, rng, t0=5.0, centre=(0.0, -0.6, 0.0))
    result = window.estimate(t)
    assert result and np.linalg.norm(result.point_m - (0.0, -0.6, 0.0)) < 0.02
    assert result.t_first_s >= 5.0


def test_bad_input():
    with pytest.raises(ValueError):
        StabilityWindow().add(0.0, (np.nan, 0, 0), (0, 0, 1))
    with pytest.raises(ValueError):
        StabilityParams(window_s=0)
