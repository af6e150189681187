"""The simulated depth camera's errors against the thesis' measurements (Table 1, Eq. 4.1, Table 4)."""

from __future__ import annotations

import numpy as np
import pytest

from pupil_plugin.simulator.depth_noise import DepthNoise, raw_depth_mean_m

# thesis Table 1: true distance, mean measured, standard deviation (metres)
TABLE_1 = [(0.750, 0.7406, 0.0020), (1.250, 1.2685, 0.0028), (1.750, 1.7841, 0.0069), (2.250, 2.3033, 0.0116),
           (2.750, 2.8389, 0.0293)]


def eq_4_1(z):
    return -0.0158 * z**3 + 0.0798 * z**2 + 0.8361 * z + 0.0933


def _wall(distance_m, shape=(300, 400)):
    return np.full(shape, distance_m, dtype=np.float32)


@pytest.mark.parametrize("true_m, mean_m, std_m", TABLE_1)
def test_wall_statistics_match_table_1(true_m, mean_m, std_m):
    noise = DepthNoise(dropout_probability=0.0)
    frames = np.stack([noise.apply(_wall(true_m), np.random.default_rng(i)) for i in range(5)])
    values = frames[frames > 0].astype(np.float64)
    assert values.size == frames.size  # a flat wall in range: every pixel valid
    # mean within the polynomial's own fit to Table 1 (Table 4: <= 1.6 mm) plus sampling error
    assert abs(values.mean() - mean_m) < 0.0025
    assert values.std() == pytest.approx(np.hypot(std_m, 0.001 / np.sqrt(12)), rel=0.05)  # + 1 mm quantisation
    # Eq. 4.1 removes the bias (thesis Table 4: corrected averages within 1.6 mm)
    assert abs(eq_4_1(values).mean() - true_m) < 0.002


def test_raw_mean_is_the_inverse_of_eq_4_1():
    z = np.linspace(0.6, 4.0, 50)
    np.testing.assert_allclose(eq_4_1(raw_depth_mean_m(z)), z, atol=1e-6)


@pytest.mark.parametrize("true_m, low, high", [(0.60, 0, 0), (0.69, 0, 0), (1.0, 1, 1), (3.0, 0.95, 1), (3.45, 0, 0.2),
                                              (5.0, 0, 0)])
def test_depth_outside_range_is_invalid(true_m, low, high):
    """The range applies to what the camera measures: 3.45 m reads as ~3.66 m (the bias), so it is mostly lost."""
    out = DepthNoise(dropout_probability=0.0).apply(_wall(true_m, (50, 50)), np.random.default_rng(0))
    assert low <= np.mean(out > 0) <= high


def test_no_surface_nan_and_negative_are_invalid():
    depth = np.array([[0.0, np.nan, -1.0, 1.0]], dtype=np.float32)
    out = DepthNoise.none().apply(depth, np.random.default_rng(0))
    np.testing.assert_array_equal(out, [[0, 0, 0, 1.0]])
    assert out.dtype == np.float32


def test_none_is_exact():
    depth = np.random.default_rng(3).uniform(0.1, 5.0, (40, 60)).astype(np.float32)
    np.testing.assert_array_equal(DepthNoise.none().apply(depth, np.random.default_rng(0)), depth)


def test_quantised_to_millimetres():
    out = DepthNoise().apply(_wall(1.2), np.random.default_rng(1))
    mm = out[out > 0] * 1000
    np.testing.assert_allclose(mm, np.round(mm), atol=2e-3)


def test_edges_lose_far_side_and_fly():
    """A near plate (1.0 m) in front of a far wall (2.0 m): the shadow side of the edge is mostly lost."""
    depth = _wall(2.0, (200, 200))
    depth[:, :100] = 1.0
    noise = DepthNoise(std_scale=0.0, bias=False, dropout_probability=0.0, far_hole_probability=0.8,
                       near_hole_probability=0.2, flying_probability=0.5)
    out = noise.apply(depth, np.random.default_rng(5))
    far_edge, near_edge = out[:, 100], out[:, 99]
    assert 0.65 < np.mean(far_edge == 0) < 0.95
    assert 0.1 < np.mean(near_edge == 0) < 0.35
    flying = out[:, 99:101][(out[:, 99:101] > 1.0) & (out[:, 99:101] < 2.0)]
    assert flying.size > 20  # between the two surfaces
    # away from the edge nothing changes
    np.testing.assert_array_equal(out[:, :98], 1.0)
    np.testing.assert_array_equal(out[:, 102:], 2.0)


def test_tilted_plane_is_not_an_edge():
    """A plane seen at a grazing angle changes depth smoothly: no holes."""
    rows = np.linspace(1.2, 2.4, 240, dtype=np.float32)[:, None]  # 5 mm per pixel
    depth = np.repeat(rows, 320, axis=1)
    out = DepthNoise(dropout_probability=0.0).apply(depth, np.random.default_rng(0))
    assert np.all(out > 0)


def test_dropout_fraction():
    out = DepthNoise(dropout_probability=0.01).apply(_wall(1.5, (400, 500)), np.random.default_rng(2))
    assert 0.007 < np.mean(out == 0) < 0.013


def test_seeded_and_deterministic():
    depth = _wall(1.7, (60, 80))
    depth[:, 40:] = 2.5
    a = DepthNoise().apply(depth, np.random.default_rng(42))
    b = DepthNoise().apply(depth, np.random.default_rng(42))
    c = DepthNoise().apply(depth, np.random.default_rng(43))
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)


@pytest.mark.parametrize("kwargs", [dict(range_m=(2.0, 1.0)), dict(range_m=(-1.0, 2.0)), dict(std_scale=-1.0),
                                    dict(quantum_m=float("nan")), dict(far_hole_probability=1.5),
                                    dict(dropout_probability=-0.1)])
def test_bad_parameters_raise(kwargs):
    with pytest.raises(ValueError):
        DepthNoise(**kwargs)


def test_bad_input_raises():
    with pytest.raises(ValueError, match="shape"):
        DepthNoise().apply(np.zeros(10, np.float32), np.random.default_rng(0))
    with pytest.raises(ValueError, match="Generator"):
        DepthNoise().apply(np.zeros((4, 4), np.float32), 3)
