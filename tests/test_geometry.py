"""shared.geometry against independent oracles: OpenCV's Rodrigues and scipy's Rotation."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from shared import geometry as g

finite = st.floats(-1e3, 1e3, allow_nan=False, allow_infinity=False)
unit_quats = (
    st.tuples(*[st.floats(-1, 1, allow_nan=False) for _ in range(4)])
    .map(np.array)
    .filter(lambda q: np.linalg.norm(q) > 1e-3)
    .map(lambda q: q / np.linalg.norm(q))
)
angles = st.floats(-np.pi, np.pi, allow_nan=False)


def scipy_matrix(q_wxyz):
    return Rotation.from_quat(np.asarray(q_wxyz)[[1, 2, 3, 0]]).as_matrix()


def same_rotation_quat(q_a, q_b, atol=1e-9):
    return np.allclose(q_a, q_b, atol=atol) or np.allclose(q_a, -np.asarray(q_b), atol=atol)


# --- quaternions ------------------------------------------------------------------------------------


@given(unit_quats)
def test_matrix_from_quat_matches_scipy(q):
    assert np.allclose(g.matrix_from_quat(q), scipy_matrix(q), atol=1e-12)


@given(unit_quats)
def test_quat_round_trip_is_canonical(q):
    q_back = g.quat_from_matrix(g.matrix_from_quat(q))
    assert q_back[0] >= 0
    assert same_rotation_quat(q_back, q)


@given(unit_quats)
def test_q_and_minus_q_are_one_rotation(q):
    assert np.allclose(g.matrix_from_quat(q), g.matrix_from_quat(-q), atol=1e-12)
    assert np.allclose(g.quat_from_matrix(g.matrix_from_quat(-q)), g.quat_from_matrix(g.matrix_from_quat(q)))


@pytest.mark.parametrize("axis", [(1, 0, 0), (0, 1, 0), (0, 0, 1), (1, 1, 0), (1, -2, 3)])
def test_180_degree_rotations_survive_the_round_trip(axis):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    R = cv2.Rodrigues(axis * np.pi)[0]
    q = g.quat_from_matrix(R)
    assert abs(q[0]) < 1e-9
    assert np.allclose(g.matrix_from_quat(q), R, atol=1e-12)
    assert np.isclose(np.linalg.norm(g.rotvec_from_matrix(R)), np.pi)


@given(unit_quats, unit_quats)
def test_quat_multiply_composes_like_matrices(q_a, q_b):
    product = g.quat_multiply(q_a, q_b)
    assert np.allclose(g.matrix_from_quat(product), g.matrix_from_quat(q_a) @ g.matrix_from_quat(q_b), atol=1e-9)
    assert np.allclose(g.quat_multiply(q_a, g.quat_conjugate(q_a)), (1, 0, 0, 0), atol=1e-12)


def test_quaternion_input_checks():
    with pytest.raises(ValueError, match="unit quaternion"):
        g.matrix_from_quat((1.0, 1.0, 0.0, 0.0))
    with pytest.raises(ValueError, match="shape"):
        g.matrix_from_quat((1.0, 0.0, 0.0))
    with pytest.raises(ValueError, match="non-finite"):
        g.matrix_from_quat((np.nan, 0.0, 0.0, 0.0))
    with pytest.raises(ValueError, match="normalise"):
        g.quat_normalize((0.0, 0.0, 0.0, 0.0))


# --- rotation vectors ------------------------------------------------------------------------------


@given(st.tuples(finite, finite, finite).map(np.array).filter(lambda v: np.linalg.norm(v) < 3.1))
def test_rotvec_matches_cv2_rodrigues(rotvec):
    expected = cv2.Rodrigues(rotvec.reshape(3, 1))[0]
    assert np.allclose(g.matrix_from_rotvec(rotvec), expected, atol=1e-9)
    assert np.allclose(g.rotvec_from_matrix(expected), rotvec, atol=1e-7)


def test_zero_rotation_vector():
    assert np.array_equal(g.matrix_from_rotvec((0, 0, 0)), np.eye(3))
    assert np.array_equal(g.rotvec_from_matrix(np.eye(3)), np.zeros(3))


# --- Kinova Euler XYZ --------------------------------------------------------------------------------


@given(angles, st.floats(-np.pi / 2 + 1e-3, np.pi / 2 - 1e-3), angles)
def test_euler_xyz_is_scipy_intrinsic_XYZ(theta_x, theta_y, theta_z):
    R = g.matrix_from_euler_xyz(theta_x, theta_y, theta_z)
    assert np.allclose(R, Rotation.from_euler("XYZ", [theta_x, theta_y, theta_z]).as_matrix(), atol=1e-12)
    assert np.allclose(R, g.rot_x(theta_x) @ g.rot_y(theta_y) @ g.rot_z(theta_z))
    back = g.euler_xyz_from_matrix(R)
    assert np.allclose(g.matrix_from_euler_xyz(*back), R, atol=1e-9)
    assert np.all((back[[0, 2]] > -np.pi) & (back[[0, 2]] <= np.pi))
    difference = back - Rotation.from_matrix(R).as_euler("XYZ")
    assert np.allclose(np.angle(np.exp(1j * difference)), 0.0, atol=1e-6)  # equal modulo 2π


@given(angles, st.sampled_from([np.pi / 2, -np.pi / 2]), angles)
def test_euler_xyz_at_gimbal_lock_reproduces_the_rotation(theta_x, theta_y, theta_z):
    R = g.matrix_from_euler_xyz(theta_x, theta_y, theta_z)
    back = g.euler_xyz_from_matrix(R)
    assert back[2] == 0.0
    assert np.isclose(back[1], theta_y)
    assert np.allclose(g.matrix_from_euler_xyz(*back), R, atol=1e-9)


def test_kinova_home_pose_euler_convention():
    # Firmware home (kinova_demo pose_action_client.py): ThetaX/Y/Z = 1.6377, 1.1132, 0.1341 rad.
    # With R = Rx Ry Rz, the tool z axis (third column) is (sin θy, -cos θy sin θx, cos θy cos θx).
    tx, ty, tz = 1.6377, 1.1132, 0.1341
    R = g.matrix_from_euler_xyz(tx, ty, tz)
    assert np.allclose(R[:, 2], (np.sin(ty), -np.cos(ty) * np.sin(tx), np.cos(ty) * np.cos(tx)))


# --- transforms ---------------------------------------------------------------------------------------


def random_transform(rng):
    q = rng.normal(size=4)
    return g.transform_from(g.matrix_from_quat(q / np.linalg.norm(q)), rng.uniform(-2, 2, 3))


def test_compose_invert_apply():
    rng = np.random.default_rng(7)
    T_a_b, T_b_c = random_transform(rng), random_transform(rng)
    points_c = rng.uniform(-1, 1, (10, 3))
    T_a_c = g.compose(T_a_b, T_b_c)
    assert np.allclose(g.apply_transform(T_a_c, points_c), g.apply_transform(T_a_b, g.apply_transform(T_b_c, points_c)))
    assert np.allclose(g.compose(T_a_c, g.invert_transform(T_a_c)), np.eye(4), atol=1e-12)
    assert np.allclose(g.invert_transform(T_a_b), np.linalg.inv(T_a_b), atol=1e-12)
    assert g.apply_transform(T_a_b, points_c[0]).shape == (3,)


def test_transform_checks_name_the_problem():
    with pytest.raises(ValueError, match="shape"):
        g.compose(np.eye(3))
    with pytest.raises(ValueError, match="last row"):
        bad = np.eye(4)
        bad[3, 0] = 1
        g.invert_transform(bad)
    with pytest.raises(ValueError, match="reflection"):
        g.check_rotation_matrix(np.diag([1.0, 1.0, -1.0]))
    with pytest.raises(ValueError, match="orthonormal"):
        g.check_rotation_matrix(np.diag([1.0, 2.0, 1.0]))
    with pytest.raises(ValueError, match="translation"):
        g.transform_from(np.eye(3), (0, np.inf, 0))
    with pytest.raises(ValueError, match="points"):
        g.apply_transform(np.eye(4), np.zeros((3, 2)))


# --- angles and means --------------------------------------------------------------------------------


@given(unit_quats, unit_quats)
def test_rotation_angle_between_matches_scipy(q_a, q_b):
    R_a, R_b = g.matrix_from_quat(q_a), g.matrix_from_quat(q_b)
    expected = (Rotation.from_matrix(R_a).inv() * Rotation.from_matrix(R_b)).magnitude()
    assert np.isclose(g.rotation_angle_between(R_a, R_b), expected, atol=1e-7)


@settings(max_examples=50)
@given(unit_quats, st.integers(2, 20), st.integers(0, 2**31 - 1))
def test_mean_rotation_of_small_perturbations_matches_scipy(q, n, seed):
    rng = np.random.default_rng(seed)
    center = Rotation.from_quat(q[[1, 2, 3, 0]])
    samples = center * Rotation.from_rotvec(rng.normal(scale=0.05, size=(n, 3)))
    weights = rng.uniform(0.1, 1.0, n)
    ours = g.mean_rotation(samples.as_matrix(), weights)
    theirs = samples.mean(weights=weights).as_matrix()
    assert g.rotation_angle_between(ours, theirs) < 1e-6


def test_mean_rotation_ignores_quaternion_sign_and_handles_identical_inputs():
    R = g.matrix_from_euler_xyz(0.3, -1.2, 2.0)
    assert np.allclose(g.mean_rotation([R, R, R]), R, atol=1e-12)
    with pytest.raises(ValueError, match="weights"):
        g.mean_rotation([R], [0.0])
    with pytest.raises(ValueError, match="shape"):
        g.mean_rotation(np.zeros((0, 3, 3)))
