"""Jaco² kinematics against an independent DH chain, Kinova's published poses, scipy, and round trips."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import minimize
from scipy.spatial.transform import Rotation

from robot_daemon import jaco2_kinematics as kin
from shared.geometry import euler_xyz_from_matrix, matrix_from_rotvec, rotation_angle_between, rotvec_from_matrix

# --- an independent chain: the reference table typed in, plain matrices ----------------------------------

PI = np.pi
# (a, alpha, d, theta sign, theta offset) per joint, as printed in the Kinova reference page.
TABLE_J2N6 = [
    (0.0, PI / 2, 0.2755, -1, 0.0),
    (0.41, PI, 0.0, 1, -PI / 2),
    (0.0, PI / 2, -0.0098, 1, PI / 2),
    (0.0, PI / 3, -0.250082, 1, 0.0),
    (0.0, PI / 3, -0.085563, 1, -PI),
    (0.0, PI, -0.202782, 1, PI / 2),
]
TABLE_J2S6 = [
    (0.0, PI / 2, -0.2755, 1, -PI),
    (0.41, PI, 0.0, 1, PI / 2),
    (0.0, PI / 2, -0.0098, 1, PI / 2),
    (0.0, PI / 2, -0.3111, 1, 0.0),
    (0.0, PI / 2, 0.0, 1, 0.0),
    (0.0, PI, -0.2638, 1, -PI / 2),
]


def Rz(t):
    return np.array([[np.cos(t), -np.sin(t), 0, 0], [np.sin(t), np.cos(t), 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]])


def Rx(t):
    return np.array([[1, 0, 0, 0], [0, np.cos(t), -np.sin(t), 0], [0, np.sin(t), np.cos(t), 0], [0, 0, 0, 1]])


def Tz(d):
    T = np.eye(4)
    T[2, 3] = d
    return T


def Tx(a):
    T = np.eye(4)
    T[0, 3] = a
    return T


def reference_forward(q, table, root=np.eye(4)):
    T = root.copy()
    for qi, (a, alpha, d, sign, offset) in zip(q, table):
        T = T @ Rz(sign * qi + offset) @ Tz(d) @ Tx(a) @ Rx(alpha)
    return T


def random_q(rng, model, n=None):
    low = np.where(model.limited, model.lower_rad, -2 * PI)
    high = np.where(model.limited, model.upper_rad, 2 * PI)
    return rng.uniform(low, high, size=(n, 6) if n else 6)


# --- forward kinematics -------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "model, table, root",
    [(kin.J2N6S300, TABLE_J2N6, np.eye(4)), (kin.J2S6S300, TABLE_J2S6, Rx(PI))],
    ids=["j2n6s300", "j2s6s300"],
)
def test_forward_matches_independent_dh_chain(model, table, root):
    rng = np.random.default_rng(7)
    for q in random_q(rng, model, 200):
        T = kin.forward(q, model=model)
        T_ref = reference_forward(q, table, root)
        # The reference table rounds the wrist offsets to the micrometre.
        np.testing.assert_allclose(T[:3, 3], T_ref[:3, 3], atol=3e-6)
        np.testing.assert_allclose(T[:3, :3], T_ref[:3, :3], atol=1e-9)


def test_j2n6_home_pose_matches_published_numbers():
    T = kin.forward([4.8047, 2.9248, 1.002, 4.2032, 1.4458, 1.3233])
    np.testing.assert_allclose(T[:3, 3], [0.2128, -0.2566, 0.5069], atol=1e-4)
    np.testing.assert_allclose(euler_xyz_from_matrix(T[:3, :3]), [1.653, 1.116, 0.121], atol=1e-3)
    # Kinova's Euler "XYZ" is scipy's intrinsic 'XYZ' (R = Rx·Ry·Rz).
    np.testing.assert_allclose(Rotation.from_matrix(T[:3, :3]).as_euler("XYZ"), [1.653, 1.116, 0.121], atol=1e-3)


def test_j2n6_home_pose_agrees_with_the_firmware_home():
    # Firmware home as reported by the arm (kinova_demo pose_action_client.py): same base frame, tool point
    # and Euler convention, within a few millimetres and about a degree.
    T = kin.forward(kin.J2N6S300.home_q_rad)
    assert np.linalg.norm(T[:3, 3] - [0.2123, -0.2572, 0.5096]) < 0.004
    R_firmware = Rotation.from_euler("XYZ", [1.6377, 1.1132, 0.1341]).as_matrix()
    assert np.degrees(rotation_angle_between(T[:3, :3], R_firmware)) < 1.5


def test_j2s6_candle_pose_height():
    T = kin.forward(np.radians([270, 180, 180, 0, 180, 0]), model=kin.J2S6S300)
    assert T[2, 3] == pytest.approx(1.260, abs=5e-4)
    assert T[2, 3] - kin.J2S6S300.shoulder_position_m[2] == pytest.approx(0.985, abs=5e-4)


def test_j2n6_maximum_reach_is_about_911_mm_and_singular():
    model = kin.J2N6S300
    shoulder = model.shoulder_position_m
    bounds = [(lo, hi) if np.isfinite(lo) else (None, None) for lo, hi in zip(model.lower_rad, model.upper_rad)]
    rng = np.random.default_rng(3)
    best_q, best = None, 0.0
    for q0 in random_q(rng, model, 4):
        res = minimize(lambda q: -np.linalg.norm(kin.forward(q, model=model)[:3, 3] - shoulder), q0, bounds=bounds)
        if -res.fun > best:
            best_q, best = res.x, -res.fun
    assert best == pytest.approx(0.911, abs=1.5e-3)
    # Fully stretched, the arm cannot move outward: the Jacobian loses rank.
    assert kin.singularity_measure(best_q, model=model) < 1e-4
    assert kin.singularity_measure(model.home_q_rad, model=model) > 1e-2


def test_link_frames_start_at_root_and_end_at_tool():
    q = kin.J2S6S300.home_q_rad
    frames = kin.link_frames(q, model=kin.J2S6S300)
    assert frames.shape == (7, 4, 4)
    np.testing.assert_allclose(frames[0], Rx(PI), atol=1e-15)
    np.testing.assert_allclose(frames[6], kin.forward(q, model=kin.J2S6S300))


# --- Jacobian and singularity measure --------------------------------------------------------------------------


@pytest.mark.parametrize("model", [kin.J2N6S300, kin.J2S6S300], ids=lambda m: m.name)
def test_jacobian_matches_finite_differences(model):
    rng = np.random.default_rng(11)
    h = 1e-6
    for q in random_q(rng, model, 20):
        T = kin.forward(q, model=model)
        J_numeric = np.empty((6, 6))
        for i in range(6):
            dq = np.zeros(6)
            dq[i] = h
            T_plus = kin.forward(q + dq, model=model)
            J_numeric[:3, i] = (T_plus[:3, 3] - T[:3, 3]) / h
            J_numeric[3:, i] = rotvec_from_matrix(T_plus[:3, :3] @ T[:3, :3].T) / h
        np.testing.assert_allclose(kin.jacobian(q, model=model), J_numeric, atol=2e-6)


def test_singularity_measure_ignores_base_rotation():
    # Turning the whole arm about the base axis changes nothing about its conditioning.
    rng = np.random.default_rng(5)
    for q in random_q(rng, kin.J2N6S300, 10):
        turned = q.copy()
        turned[0] += rng.uniform(-PI, PI)
        assert kin.singularity_measure(turned) == pytest.approx(kin.singularity_measure(q), rel=1e-9)


def test_spherical_candle_pose_is_singular():
    assert kin.singularity_measure(np.radians([270, 180, 180, 0, 180, 0]), model=kin.J2S6S300) < 1e-9


# --- joint limits -----------------------------------------------------------------------------------------


def test_joint_limits_are_the_urdf_ones():
    deg = np.degrees
    assert deg(kin.J2N6S300.lower_rad[[1, 2]]) == pytest.approx([47, 19])
    assert deg(kin.J2N6S300.upper_rad[[1, 2]]) == pytest.approx([313, 341])
    assert list(kin.J2N6S300.limited) == [False, True, True, False, False, False]
    assert deg(kin.J2S6S300.lower_rad[4]) == pytest.approx(30)
    assert deg(kin.J2S6S300.upper_rad[4]) == pytest.approx(330)


def test_joint_limit_violation_names_the_joint():
    q = kin.J2N6S300.home_q_rad.copy()
    assert kin.joint_limit_violation(q) == ""
    q[1] = np.radians(40)
    assert "joint 2" in kin.joint_limit_violation(q) and "47" in kin.joint_limit_violation(q)
    q = kin.J2N6S300.home_q_rad.copy()
    q[2] = np.radians(350)
    assert "joint 3" in kin.joint_limit_violation(q) and "above" in kin.joint_limit_violation(q)
    q = kin.J2N6S300.home_q_rad.copy()
    q[[0, 3, 4, 5]] += 20 * PI  # continuous joints: any angle
    assert kin.joint_limit_violation(q) == ""


# --- inverse kinematics ---------------------------------------------------------------------------------------


@pytest.mark.parametrize("model", [kin.J2N6S300, kin.J2S6S300], ids=lambda m: m.name)
def test_ik_round_trip_on_random_reachable_poses(model):
    rng = np.random.default_rng(2024)
    solved = 0
    for _ in range(60):
        q_true = random_q(rng, model)
        # Keep away from the limits so the seed's neighbourhood holds the solution.
        q_true = np.clip(q_true, model.lower_rad + 0.2, model.upper_rad - 0.2)
        if kin.singularity_measure(q_true, model=model) < 5e-3:
            continue
        T_goal = kin.forward(q_true, model=model)
        seed = q_true + rng.normal(0.0, 0.15, 6)
        result = kin.inverse(T_goal, seed, model=model)
        assert result, getattr(result, "reason", "")
        solved += 1
        T = kin.forward(result.q_rad, model=model)
        assert np.linalg.norm(T[:3, 3] - T_goal[:3, 3]) <= 1e-6
        assert rotation_angle_between(T[:3, :3], T_goal[:3, :3]) <= 1e-5
        assert result.position_error_m <= 1e-6 and result.rotation_error_rad <= 1e-5
        assert kin.joint_limit_violation(result.q_rad, model=model) == ""
        np.testing.assert_allclose(result.T_base_tool, T)
        assert result.singularity_m == pytest.approx(kin.singularity_measure(result.q_rad, model=model))
    assert solved >= 40


def test_ik_from_the_solution_takes_no_step():
    q = kin.J2N6S300.home_q_rad
    result = kin.inverse(kin.forward(q), q)
    assert result and result.iterations == 0
    np.testing.assert_array_equal(result.q_rad, q)


def test_ik_large_rotation_from_seed():
    # 150° away in orientation: the residual goes through the quaternion branch and still converges.
    model = kin.J2N6S300
    q_true = model.home_q_rad.copy()
    q_true[5] += np.radians(150)
    result = kin.inverse(kin.forward(q_true), model.home_q_rad)
    assert result
    assert rotation_angle_between(kin.forward(result.q_rad)[:3, :3], kin.forward(q_true)[:3, :3]) < 1e-5


def test_ik_unreachable_goal_is_a_falsy_result():
    model = kin.J2N6S300
    T = kin.forward(model.home_q_rad)
    direction = T[:3, 3] - model.shoulder_position_m
    T[:3, 3] = model.shoulder_position_m + 1.2 * direction / np.linalg.norm(direction)
    result = kin.inverse(T, model.home_q_rad)
    assert not result
    assert isinstance(result, kin.IKFailure) and result.reason
    assert result.position_error_m > 0.2  # 1.2 m is ~0.29 m beyond the 0.911 m reach
    assert kin.joint_limit_violation(result.q_rad) == ""


@pytest.mark.parametrize("joint, angle_deg, limit", [(1, 40.0, "47"), (2, 10.0, "19")])
def test_ik_goal_beyond_a_joint_limit_ends_pinned_at_it(joint, angle_deg, limit):
    model = kin.J2N6S300
    q_beyond = model.home_q_rad.copy()
    q_beyond[joint] = np.radians(angle_deg)
    seed = np.clip(q_beyond, model.lower_rad, model.upper_rad)
    result = kin.inverse(kin.forward(q_beyond), seed)
    assert not result
    assert f"joint {joint + 1} at its limit ({limit}°)" in result.reason
    assert kin.joint_limit_violation(result.q_rad) == ""


def test_ik_failure_reports_non_convergence_with_few_iterations():
    model = kin.J2N6S300
    T_goal = kin.forward(model.home_q_rad + 0.5)
    result = kin.inverse(T_goal, model.home_q_rad, max_iterations=1)
    assert not result and "not converged after 1 iterations" in result.reason


# --- input checks -----------------------------------------------------------------------------------------


@pytest.mark.parametrize("q", [np.zeros(5), np.zeros((6, 1)), [np.nan] * 6, [0, 0, 0, np.inf, 0, 0]])
def test_bad_joint_angles_raise(q):
    with pytest.raises(ValueError):
        kin.forward(q)
    with pytest.raises(ValueError):
        kin.jacobian(q)
    with pytest.raises(ValueError):
        kin.inverse(np.eye(4), q)


def test_bad_goal_transforms_raise():
    q = kin.J2N6S300.home_q_rad
    with pytest.raises(ValueError):
        kin.inverse(np.eye(3), q)
    bad = np.eye(4)
    bad[:3, :3] *= 2.0
    with pytest.raises(ValueError):
        kin.inverse(bad, q)
    nan = np.eye(4)
    nan[0, 3] = np.nan
    with pytest.raises(ValueError):
        kin.inverse(nan, q)


def test_bad_solver_options_raise():
    q = kin.J2N6S300.home_q_rad
    T = kin.forward(q)
    with pytest.raises(ValueError, match="tolerances"):
        kin.inverse(T, q, tol_m=0.0)
    with pytest.raises(ValueError, match="max_iterations"):
        kin.inverse(T, q, max_iterations=0)


def test_model_by_name():
    assert kin.model_by_name("j2n6s300") is kin.J2N6S300
    assert kin.model_by_name("j2s6s300") is kin.J2S6S300
    with pytest.raises(ValueError, match="j2n7s300"):
        kin.model_by_name("j2n7s300")


def test_model_arrays_are_read_only():
    with pytest.raises(ValueError):
        kin.J2N6S300.d_m[0] = 1.0
    with pytest.raises(ValueError, match="shape"):
        kin.Jaco2Model(name="bad", a_m=np.zeros(5), alpha_rad=np.zeros(6), d_m=np.zeros(6), theta_sign=np.ones(6),
                       theta_offset_rad=np.zeros(6), T_base_root=np.eye(4), lower_rad=np.zeros(6),
                       upper_rad=np.zeros(6), home_q_rad=np.zeros(6))


def test_rotation_residual_matches_geometry_everywhere():
    # The IK's fast rotation residual must agree with shared.geometry for every angle up to 180°.
    rng = np.random.default_rng(9)
    for angle in np.concatenate([[0.0, 1e-9, 1e-4], rng.uniform(0, PI, 200), [PI - 1e-6]]):
        axis = rng.normal(size=3)
        rotvec = axis / np.linalg.norm(axis) * angle
        A = np.eye(4)
        A[:3, :3] = matrix_from_rotvec(rng.normal(size=3))
        B = np.eye(4)
        B[:3, :3] = matrix_from_rotvec(rotvec) @ A[:3, :3]
        B[:3, 3] = rng.normal(size=3)
        error = kin._pose_error(B, A)
        np.testing.assert_allclose(error[:3], B[:3, 3])
        assert rotation_angle_between(matrix_from_rotvec(error[3:]), matrix_from_rotvec(rotvec)) < 1e-6
