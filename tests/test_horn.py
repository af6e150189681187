"""Horn's quaternion absolute orientation against independent oracles (Kabsch/SVD written here, scipy)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from pupil_plugin.core.horn import (
    NoRigidFit,
    RigidFit,
    horn_absolute_orientation,
    horn_fit,
    horn_n_matrix,
    rigid_transform_pair,
)
from shared.geometry import check_transform, matrix_from_quat, rotation_angle_between


def kabsch(points_a, points_b, weights):
    """Weighted least-squares rigid fit by SVD (Umeyama without scale): the oracle."""
    w = weights / weights.sum()
    ca, cb = w @ points_a, w @ points_b
    H = ((points_b - cb) * w[:, None]).T @ (points_a - ca)
    U, _, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(Vt.T @ U.T))
    R = Vt.T @ np.diag([1.0, 1.0, d]) @ U.T
    return R, ca - R @ cb


def random_case(rng, n, noise_m=0.0):
    R = Rotation.random(random_state=rng).as_matrix()
    t = rng.uniform(-2, 2, 3)
    points_b = rng.uniform(-1, 1, (n, 3))
    points_a = points_b @ R.T + t + rng.normal(0, noise_m, (n, 3))
    return R, t, points_a, points_b


@pytest.mark.parametrize("seed", range(20))
def test_exact_points_recover_the_transform(seed):
    rng = np.random.default_rng(seed)
    R, t, points_a, points_b = random_case(rng, int(rng.integers(3, 40)))
    fit = horn_absolute_orientation(points_a, points_b)
    assert isinstance(fit, RigidFit) and fit
    check_transform(fit.T_a_b)
    assert rotation_angle_between(fit.T_a_b[:3, :3], R) < 1e-9
    np.testing.assert_allclose(fit.T_a_b[:3, 3], t, atol=1e-9)
    assert fit.rms_m < 1e-9
    np.testing.assert_allclose(matrix_from_quat(fit.quat_wxyz), fit.T_a_b[:3, :3], atol=1e-12)
    assert fit.quat_wxyz[0] >= 0


def noisy_weighted_case(seed):
    """Noisy points with random weights, and the SVD oracle's fit to them."""
    rng = np.random.default_rng(100 + seed)
    n = int(rng.integers(4, 60))
    _, _, points_a, points_b = random_case(rng, n, noise_m=0.05)
    weights = rng.uniform(0.1, 3.0, n)
    return points_a, points_b, weights, *kabsch(points_a, points_b, weights)


@pytest.mark.parametrize("seed", range(20))
def test_noisy_weighted_points_match_the_svd_oracle(seed):
    points_a, points_b, weights, R_ref, t_ref = noisy_weighted_case(seed)
    fit = horn_absolute_orientation(points_a, points_b, weights=weights)
    assert rotation_angle_between(fit.T_a_b[:3, :3], R_ref) < 1e-8
    np.testing.assert_allclose(fit.T_a_b[:3, 3], t_ref, atol=1e-8)
    residuals = np.linalg.norm(points_a - (points_b @ R_ref.T + t_ref), axis=1)
    np.testing.assert_allclose(fit.residuals_m, residuals, atol=1e-8)
    np.testing.assert_allclose(fit.rms_m, np.sqrt(weights @ residuals**2 / weights.sum()), rtol=1e-8)


@pytest.mark.parametrize("seed", range(10))
def test_rotation_matches_scipy_align_vectors(seed):
    rng = np.random.default_rng(200 + seed)
    _, _, points_a, points_b = random_case(rng, 25, noise_m=0.02)
    weights = rng.uniform(0.5, 2.0, 25)
    fit = horn_absolute_orientation(points_a, points_b, weights=weights)
    wn = weights / weights.sum()
    a0 = points_a - wn @ points_a
    b0 = points_b - wn @ points_b
    rotation, _ = Rotation.align_vectors(a0, b0, weights=weights)
    assert rotation_angle_between(fit.T_a_b[:3, :3], rotation.as_matrix()) < 1e-8


def test_zero_weights_ignore_outliers():
    rng = np.random.default_rng(7)
    R, t, points_a, points_b = random_case(rng, 10)
    points_a[3] += (5.0, -3.0, 1.0)
    weights = np.ones(10)
    weights[3] = 0.0
    fit = horn_absolute_orientation(points_a, points_b, weights=weights)
    assert rotation_angle_between(fit.T_a_b[:3, :3], R) < 1e-9
    assert fit.residuals_m[3] > 1.0


def test_rotations_near_180_degrees():
    rng = np.random.default_rng(3)
    points_b = rng.uniform(-1, 1, (8, 3))
    for axis in np.eye(3):
        R = Rotation.from_rotvec(np.pi * axis).as_matrix()
        fit = horn_absolute_orientation(points_b @ R.T, points_b)
        assert rotation_angle_between(fit.T_a_b[:3, :3], R) < 1e-9


def test_coplanar_points_are_enough():
    rng = np.random.default_rng(4)
    R, t, _, _ = random_case(rng, 3)
    points_b = np.column_stack([rng.uniform(-1, 1, (6, 2)), np.zeros(6)])
    fit = horn_absolute_orientation(points_b @ R.T + t, points_b)
    assert rotation_angle_between(fit.T_a_b[:3, :3], R) < 1e-9


def test_n_matrix_quadratic_form_is_the_alignment_score():
    rng = np.random.default_rng(5)
    a, b = rng.normal(size=(6, 3)), rng.normal(size=(6, 3))
    N = horn_n_matrix(b.T @ a)
    for _ in range(5):
        q = Rotation.random(random_state=rng).as_quat()[[3, 0, 1, 2]]
        score = np.sum(a * (b @ matrix_from_quat(q).T))
        assert q @ N @ q == pytest.approx(score, rel=1e-10, abs=1e-10)


@pytest.mark.parametrize(
    ("points_a", "points_b", "weights", "reason"),
    [
        (np.zeros((2, 3)), np.zeros((2, 3)), None, "2 weighted points"),
        (np.eye(3), np.eye(3), [1, 1, 0], "2 weighted points"),
        (np.zeros((0, 3)), np.zeros((0, 3)), None, "0 weighted points"),
        ([[0, 0, 0], [1, 1, 1], [2, 2, 2], [3, 3, 3]], np.eye(4, 3), None, "collinear"),
        (np.eye(4, 3), [[0, 0, 0], [1, 0, 0], [2, 0, 0], [5, 0, 0]], None, "collinear"),
        (np.ones((4, 3)), np.ones((4, 3)), None, "collinear or coincident"),
        ([[np.nan, 0, 0], [1, 0, 0], [0, 1, 0]], np.eye(3), None, "non-finite"),
        (np.eye(3), np.eye(3), [1, np.inf, 1], "non-finite"),
        (np.eye(3), np.eye(3), [1, -1, 1], "negative"),
    ],
)
def test_degenerate_inputs_give_a_reason(points_a, points_b, weights, reason):
    fit = horn_absolute_orientation(points_a, points_b, weights=weights)
    assert isinstance(fit, NoRigidFit) and not fit
    assert reason in fit.reason


@pytest.mark.parametrize(
    ("points_a", "points_b", "weights"),
    [
        (np.eye(3), np.eye(4, 3), None),
        (np.eye(3)[:, :2], np.eye(3)[:, :2], None),
        (np.eye(3), np.eye(3), [1, 1]),
    ],
)
def test_bad_shapes_raise(points_a, points_b, weights):
    with pytest.raises(ValueError):
        horn_absolute_orientation(points_a, points_b, weights=weights)


# --- the fast path localisation uses ------------------------------------------------------------------


@pytest.mark.parametrize("seed", range(10))
def test_horn_fit_matches_the_svd_oracle_and_returns_the_inverse(seed):
    points_a, points_b, weights, R_ref, t_ref = noisy_weighted_case(seed)
    points = np.concatenate((points_a, np.ones((len(points_a), 1)), points_b), axis=1)
    T_a_b, T_b_a, q = horn_fit(points, np.sqrt(weights))
    assert rotation_angle_between(T_a_b[:3, :3], R_ref) < 1e-9
    np.testing.assert_allclose(T_a_b[:3, 3], t_ref, atol=1e-9)
    np.testing.assert_allclose(T_b_a @ T_a_b, np.eye(4), atol=1e-12)
    np.testing.assert_allclose(matrix_from_quat(np.array(q)), T_a_b[:3, :3], atol=1e-12)


@pytest.mark.parametrize(
    ("points_a", "points_b", "reason"),
    [
        (np.array([[0.0, 0, 0], [1, 1, 1], [2, 2, 2], [3, 3, 3]]), np.eye(4, 3), "points_a are collinear"),
        (np.eye(4, 3), np.array([[0.0, 0, 0], [1, 0, 0], [2, 0, 0], [5, 0, 0]]), "points_b are collinear"),
        (np.eye(4, 3), np.eye(4, 3), None),
        # nearly collinear, but by far more than the threshold: the minors test must not call it collinear
        (np.array([[0.0, 0, 0], [1, 0, 0], [2, 1e-4, 0], [3, 0, 0]]), np.eye(4, 3), None),
    ],
)
def test_horn_fit_collinearity_agrees_with_the_eigenvalue_test(points_a, points_b, reason):
    points = np.concatenate((points_a, np.ones((4, 1)), points_b), axis=1)
    fit = horn_fit(points, np.ones(4))
    if reason is None:
        assert not isinstance(fit, NoRigidFit)
    else:
        assert isinstance(fit, NoRigidFit) and reason in fit.reason


def test_horn_fit_reports_non_finite_points_whatever_their_weight():
    points = np.concatenate((np.eye(4, 3), np.ones((4, 1)), np.eye(4, 3)), axis=1)
    points[2, 5] = np.nan
    for root_weights in (np.ones(4), np.array([1.0, 1, 0, 1])):
        fit = horn_fit(points, root_weights)
        assert isinstance(fit, NoRigidFit) and "non-finite" in fit.reason


def test_points_far_from_the_origin_keep_their_precision():
    rng = np.random.default_rng(7)
    R, t, points_a, points_b = random_case(rng, 12)
    offset = np.array([4e5, -2e6, 3e3])  # e.g. map coordinates in metres
    fit = horn_absolute_orientation(points_a + offset, points_b + offset)
    assert rotation_angle_between(fit.T_a_b[:3, :3], R) < 1e-9
    np.testing.assert_allclose(fit.T_a_b[:3, 3], t + offset - R @ offset, atol=1e-6)


def test_rigid_transform_pair_is_a_transform_and_its_inverse():
    rng = np.random.default_rng(8)
    R, t, _, _ = random_case(rng, 3)
    both = rigid_transform_pair(*R.ravel().tolist(), *t.tolist())
    assert both.shape == (2, 4, 4)
    np.testing.assert_array_equal(both[0][:3, :3], R)
    np.testing.assert_array_equal(both[0][:3, 3], t)
    np.testing.assert_allclose(both[1] @ both[0], np.eye(4), atol=1e-12)
    np.testing.assert_array_equal(both[:, 3], [[0, 0, 0, 1], [0, 0, 0, 1]])


def test_n_matrix_needs_a_3x3_cross_covariance():
    with pytest.raises(ValueError, match="3, 3"):
        horn_n_matrix(np.eye(4))
