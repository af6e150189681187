"""Firmware-like profiles: limits at every 10 ms sample, arrival, synchronisation, replanning, braking."""

from __future__ import annotations

import numpy as np
import pytest

from robot_daemon.arm import MotionLimits
from robot_daemon import trajectory as traj
from shared.geometry import matrix_from_rotvec, rotvec_from_matrix

DT = 0.01
EPS = 1e-9


def random_limits(rng):
    return MotionLimits(
        max_speed_m_s=rng.uniform(0.04, 0.2),
        max_angular_speed_rad_s=rng.uniform(0.16, 1.07),
        max_accel_m_s2=rng.uniform(0.1, 0.64),
        max_angular_accel_rad_s2=rng.uniform(0.5, 2.75),
    )


def random_rotation(rng, scale=1.0):
    return matrix_from_rotvec(scale * rng.normal(size=3))


def trapezoid_duration(distance, speed, accel):
    """Rest-to-rest time of a continuous trapezoidal (or triangular) profile."""
    if distance >= speed * speed / accel:
        return distance / speed + speed / accel
    return 2.0 * np.sqrt(distance / accel)


def measured_rates(a: traj.CartesianState, b: traj.CartesianState):
    """Velocity and angular velocity between two samples, from the poses alone."""
    v = (b.position_m - a.position_m) / DT
    w = rotvec_from_matrix(b.R_base_tool @ a.R_base_tool.T) / DT
    return v, w


def run(state, goal, *, max_steps=5000, on_step=None):
    """Step until arrival; check the limits between every pair of samples. Returns (samples, steps)."""
    limits = goal.limits
    samples = [state]
    prev_v, prev_w = state.velocity_m_s, state.angular_velocity_rad_s
    for step in range(1, max_steps + 1):
        nxt = traj.step_toward(state, goal)
        v, w = measured_rates(state, nxt)
        assert np.max(np.abs(v - nxt.velocity_m_s)) <= 1e-9
        assert np.max(np.abs(w - nxt.angular_velocity_rad_s)) <= 1e-7
        speed_cap = max(limits.max_speed_m_s, np.linalg.norm(prev_v))
        angular_cap = max(limits.max_angular_speed_rad_s, np.linalg.norm(prev_w))
        assert np.linalg.norm(v) <= speed_cap + EPS
        assert np.linalg.norm(w) <= angular_cap + 1e-7
        assert np.linalg.norm(v - prev_v) <= limits.max_accel_m_s2 * DT + EPS
        assert np.linalg.norm(w - prev_w) <= limits.max_angular_accel_rad_s2 * DT + 1e-7
        prev_v, prev_w = v, w
        state = nxt
        samples.append(state)
        if on_step is not None:
            replacement = on_step(step, state)
            if replacement is not None:
                goal, limits = replacement, replacement.limits
        if traj.has_arrived(state, goal):
            return samples, step, goal
    raise AssertionError(f"no arrival within {max_steps} steps")


def test_rest_to_rest_respects_limits_arrives_and_takes_the_synchronised_time():
    rng = np.random.default_rng(1)
    for _ in range(40):
        limits = random_limits(rng)
        R0 = random_rotation(rng)
        start = traj.CartesianState.at_rest(rng.uniform(-0.5, 0.5, 3), R0)
        scale = rng.choice([1e-3, 1e-2, 1.0])
        goal = traj.CartesianGoal.of(start.position_m + scale * rng.uniform(-0.5, 0.5, 3),
                                     random_rotation(rng, scale) @ R0, limits)
        samples, steps, _ = run(start, goal)
        # One shared profile: normalised to the fraction of the path, the tighter of the two speed (and of the
        # two acceleration) caps applies.
        distance = np.linalg.norm(goal.position_m - start.position_m)
        angle = np.linalg.norm(rotvec_from_matrix(goal.R_base_tool @ R0.T))
        speed = min(limits.max_speed_m_s / distance, limits.max_angular_speed_rad_s / angle)
        accel = min(limits.max_accel_m_s2 / distance, limits.max_angular_accel_rad_s2 / angle)
        expected = trapezoid_duration(1.0, speed, accel)
        assert expected <= steps * DT <= expected + 0.03
        assert samples[-1].is_at_rest
        np.testing.assert_array_equal(samples[-1].position_m, goal.position_m)


def test_from_rest_the_path_is_a_straight_line_and_a_synchronised_slerp():
    rng = np.random.default_rng(2)
    for _ in range(6):
        R0 = random_rotation(rng)
        start = traj.CartesianState.at_rest(rng.uniform(-0.5, 0.5, 3), R0)
        goal = traj.CartesianGoal.of(rng.uniform(-0.5, 0.5, 3), random_rotation(rng) @ R0, random_limits(rng))
        samples, _, _ = run(start, goal)
        delta = goal.position_m - start.position_m
        total_rotation = rotvec_from_matrix(goal.R_base_tool @ R0.T)
        for s in samples:
            fraction = (s.position_m - start.position_m) @ delta / (delta @ delta)
            off_line = s.position_m - start.position_m - fraction * delta
            assert np.linalg.norm(off_line) < 1e-9
            assert -1e-9 <= fraction <= 1 + 1e-9
            # Orientation on the geodesic at the same fraction: slerp(R0, R_goal, fraction).
            expected_R = matrix_from_rotvec(fraction * total_rotation) @ R0
            assert np.linalg.norm(rotvec_from_matrix(s.R_base_tool @ expected_R.T)) < 1e-5


def test_pure_translation_and_pure_rotation():
    limits = MotionLimits(max_speed_m_s=0.2, max_angular_speed_rad_s=1.07)
    start = traj.CartesianState.at_rest([0.3, 0.0, 0.4], np.eye(3))
    goal = traj.CartesianGoal.of([0.3, 0.5, 0.4], np.eye(3), limits)
    samples, steps, _ = run(start, goal)
    assert all(np.array_equal(s.R_base_tool, np.eye(3)) for s in samples)
    assert steps * DT == pytest.approx(trapezoid_duration(0.5, 0.2, 0.64), abs=0.03)

    goal = traj.CartesianGoal.of([0.3, 0.0, 0.4], matrix_from_rotvec([0.0, 0.0, 2.0]), limits)
    samples, steps, _ = run(start, goal)
    assert all(np.array_equal(s.position_m, start.position_m) for s in samples)
    assert steps * DT == pytest.approx(trapezoid_duration(2.0, 1.07, 2.75), abs=0.03)


def test_goal_at_the_present_pose_is_reached_at_once():
    start = traj.CartesianState.at_rest([0.1, 0.2, 0.3], np.eye(3))
    goal = traj.CartesianGoal.of([0.1, 0.2, 0.3], np.eye(3), MotionLimits())
    nxt = traj.step_toward(start, goal)
    assert nxt.is_at_rest and traj.has_arrived(nxt, goal)


def test_replacing_the_goal_mid_motion_keeps_every_limit_and_arrives_at_the_new_goal():
    rng = np.random.default_rng(3)
    replaced = 0
    for _ in range(16):
        limits = random_limits(rng)
        start = traj.CartesianState.at_rest(rng.uniform(-0.3, 0.3, 3), random_rotation(rng))
        first = traj.CartesianGoal.of(rng.uniform(-0.3, 0.3, 3), random_rotation(rng), limits)
        second = traj.CartesianGoal.of(rng.uniform(-0.3, 0.3, 3), random_rotation(rng), limits)
        switch_at = int(rng.integers(1, 150))

        def on_step(step, state, switch_at=switch_at, second=second):
            return second if step == switch_at else None

        samples, steps, final_goal = run(start, first, on_step=on_step)
        if steps <= switch_at:  # arrived at the first goal before the switch
            continue
        replaced += 1
        assert final_goal is second
        np.testing.assert_array_equal(samples[-1].position_m, second.position_m)
        # No detour: about as long as braking to rest, then a rest-to-rest move from there.
        at_switch = samples[switch_at]
        braking = max(np.linalg.norm(at_switch.velocity_m_s) / limits.max_accel_m_s2,
                      np.linalg.norm(at_switch.angular_velocity_rad_s) / limits.max_angular_accel_rad_s2)
        distance = np.linalg.norm(second.position_m - at_switch.position_m)
        angle = np.linalg.norm(rotvec_from_matrix(second.R_base_tool @ at_switch.R_base_tool.T))
        speed = min(limits.max_speed_m_s / distance, limits.max_angular_speed_rad_s / angle)
        accel = min(limits.max_accel_m_s2 / distance, limits.max_angular_accel_rad_s2 / angle)
        assert (steps - switch_at) * DT <= 2 * braking + trapezoid_duration(1.0, speed, accel) + 0.05
    assert replaced >= 10


def test_lower_speed_cap_mid_motion_is_reached_by_decelerating():
    fast = MotionLimits(max_speed_m_s=0.2, max_angular_speed_rad_s=1.07)
    slow = MotionLimits(max_speed_m_s=0.05, max_angular_speed_rad_s=1.07)
    state = traj.CartesianState.at_rest([0.0, 0.0, 0.0], np.eye(3))
    goal = traj.CartesianGoal.of([1.0, 0.0, 0.0], np.eye(3), fast)
    for _ in range(100):  # 1 s: cruising at 0.2 m/s
        state = traj.step_toward(state, goal)
    assert np.linalg.norm(state.velocity_m_s) == pytest.approx(0.2)
    slow_goal = traj.CartesianGoal.of([1.0, 0.0, 0.0], np.eye(3), slow)
    speeds = [0.2]
    for _ in range(40):
        state = traj.step_toward(state, slow_goal)
        speeds.append(float(np.linalg.norm(state.velocity_m_s)))
    changes = np.diff(speeds)
    assert np.all(changes <= 1e-12) and np.all(changes >= -0.64 * DT - 1e-12)
    assert speeds[-1] == pytest.approx(0.05)


def test_stop_brakes_in_a_straight_line_at_the_acceleration_limit():
    limits = MotionLimits(max_speed_m_s=0.2, max_angular_speed_rad_s=1.07)
    state = traj.CartesianState.at_rest([0.0, 0.0, 0.0], np.eye(3))
    goal = traj.CartesianGoal.of([1.0, 1.0, 0.0], matrix_from_rotvec([0.0, 0.0, 3.0]), limits)
    for _ in range(100):
        state = traj.step_toward(state, goal)
    v0 = state.velocity_m_s.copy()
    p0 = state.position_m.copy()
    steps = 0
    while not state.is_at_rest:
        nxt = traj.step_stop(state, limits)
        assert np.linalg.norm(nxt.velocity_m_s - state.velocity_m_s) <= limits.max_accel_m_s2 * DT + EPS
        assert np.linalg.norm(nxt.angular_velocity_rad_s - state.angular_velocity_rad_s) <= (
            limits.max_angular_accel_rad_s2 * DT + EPS)
        state = nxt
        steps += 1
        assert steps < 1000
    speed = np.linalg.norm(v0)
    assert steps * DT == pytest.approx(speed / limits.max_accel_m_s2, abs=0.02)
    travelled = state.position_m - p0
    assert np.linalg.norm(travelled) == pytest.approx(speed**2 / (2 * limits.max_accel_m_s2), abs=0.003)
    assert np.linalg.norm(np.cross(travelled, v0)) < 1e-9  # along the old velocity


def test_stop_at_rest_stays_put():
    state = traj.CartesianState.at_rest([0.1, 0.2, 0.3], np.eye(3))
    nxt = traj.step_stop(state, MotionLimits())
    assert nxt.is_at_rest
    np.testing.assert_array_equal(nxt.position_m, state.position_m)


# --- joint space ----------------------------------------------------------------------------------------------


def test_joint_move_is_synchronised_within_per_joint_limits():
    rng = np.random.default_rng(4)
    for _ in range(10):
        q0 = rng.uniform(-3, 3, 6)
        q_goal = rng.uniform(-3, 3, 6)
        speeds = rng.uniform(0.2, 1.0, 6)
        accels = rng.uniform(1.0, 4.0, 6)
        state = traj.JointState(q0, np.zeros(6))
        prev = state
        fractions = []
        for step in range(1, 10000):
            state = traj.step_joints_toward(state, q_goal, speeds, accels)
            assert np.all(np.abs(state.qdot_rad_s) <= speeds + EPS)
            assert np.all(np.abs(state.qdot_rad_s - prev.qdot_rad_s) <= accels * DT + EPS)
            fractions.append((state.q_rad - q0) / (q_goal - q0))
            prev = state
            if state.is_at_rest and np.array_equal(state.q_rad, q_goal):
                break
        else:
            raise AssertionError("joint move did not arrive")
        fractions = np.array(fractions)
        # Every joint is at the same fraction of its move at every sample.
        assert np.max(np.ptp(fractions, axis=1)) < 1e-6
        spans = np.abs(q_goal - q0)
        per_joint = [trapezoid_duration(1.0, s / d, a / d) for s, a, d in zip(speeds, accels, spans)]
        expected = trapezoid_duration(1.0, min(s / d for s, d in zip(speeds, spans)),
                                      min(a / d for a, d in zip(accels, spans)))
        assert max(per_joint) <= expected <= step * DT <= expected + 0.03


def test_joint_stop_brakes_each_joint():
    state = traj.JointState(np.zeros(3), np.array([1.0, -0.5, 0.0]))
    steps = 0
    while not state.is_at_rest:
        nxt = traj.step_joints_stop(state, 2.0)
        assert np.all(np.abs(nxt.qdot_rad_s - state.qdot_rad_s) <= 2.0 * DT + EPS)
        state = nxt
        steps += 1
    assert steps * DT == pytest.approx(0.5, abs=0.011)
    assert state.q_rad[2] == 0.0


# --- input checks -----------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "limits, expected",
    [
        (MotionLimits(0.3, 0.6, 0.64, 2.75), MotionLimits(0.2, 0.6, 0.64, 2.75)),
        (MotionLimits(0.01, 0.6, 0.64, 2.75), MotionLimits(0.04, 0.6, 0.64, 2.75)),
        (MotionLimits(0.1, 1.2, 0.64, 2.75), MotionLimits(0.1, 1.07, 0.64, 2.75)),
        (MotionLimits(0.1, 0.1, 0.64, 2.75), MotionLimits(0.1, 0.16, 0.64, 2.75)),
        (MotionLimits(0.1, 0.6, 1.0, 3.0), MotionLimits(0.1, 0.6, 0.64, 2.75)),
        (MotionLimits(0.1, 0.6, 0.2, 1.0), MotionLimits(0.1, 0.6, 0.2, 1.0)),
        (MotionLimits(0.04, 0.16, 0.64, 2.75), MotionLimits(0.04, 0.16, 0.64, 2.75)),
        (MotionLimits(0.2, 1.07, 0.01, 0.01), MotionLimits(0.2, 1.07, 0.01, 0.01)),
    ],
)
def test_limits_are_brought_into_the_firmware_ranges(limits, expected):
    assert traj.firmware_limits(limits) == expected


@pytest.mark.parametrize(
    "limits",
    [
        MotionLimits(max_accel_m_s2=0.0),
        MotionLimits(max_speed_m_s=-0.1),
        MotionLimits(max_speed_m_s=float("nan")),
        MotionLimits(max_angular_accel_rad_s2=float("inf")),
        MotionLimits(max_speed_m_s="0.1"),
        MotionLimits(max_speed_m_s=True),
    ],
)
def test_limits_that_are_not_positive_numbers_are_refused(limits):
    with pytest.raises(ValueError, match="limits"):
        traj.firmware_limits(limits)


def test_limits_must_be_motion_limits():
    with pytest.raises(ValueError, match="MotionLimits"):
        traj.firmware_limits({"max_speed_m_s": 0.1})


def test_goal_holds_the_applied_limits():
    goal = traj.CartesianGoal.of([0, 0, 0], np.eye(3), MotionLimits(max_speed_m_s=0.5))
    assert goal.limits.max_speed_m_s == 0.2


def test_bad_goals_and_states_raise():
    with pytest.raises(ValueError):
        traj.CartesianGoal.of([0, 0], np.eye(3), MotionLimits())
    with pytest.raises(ValueError):
        traj.CartesianGoal.of([0, 0, np.nan], np.eye(3), MotionLimits())
    with pytest.raises(ValueError):
        traj.CartesianGoal.of([0, 0, 0], 2 * np.eye(3), MotionLimits())
    with pytest.raises(ValueError):
        traj.CartesianState.at_rest([0, 0, 0], np.diag([1.0, 1.0, -1.0]))
    state = traj.CartesianState.at_rest([0, 0, 0], np.eye(3))
    goal = traj.CartesianGoal.of([0, 0, 1], np.eye(3), MotionLimits())
    for dt in (0.0, -0.01, float("nan")):
        with pytest.raises(ValueError, match="dt_s"):
            traj.step_toward(state, goal, dt_s=dt)
    joints = traj.JointState(np.zeros(6), np.zeros(6))
    with pytest.raises(ValueError, match="q_goal_rad"):
        traj.step_joints_toward(joints, np.zeros(5), 1.0, 1.0)
    with pytest.raises(ValueError, match="positive"):
        traj.step_joints_toward(joints, np.ones(6), 0.0, 1.0)
