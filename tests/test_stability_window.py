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
