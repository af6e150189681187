"""SimArm against the Arm contract and the firmware's behaviour, in simulated time (no sleeps)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from robot_daemon import jaco2_kinematics as kin
from robot_daemon.arm import (
    Arm,
    ArmInitError,
    ArmOperationError,
    ArmTimeout,
    MotionLimits,
    MotionStatus,
)
from robot_daemon.sim_arm import SimArm
from shared.geometry import matrix_from_quat, matrix_from_rotvec, quat_from_matrix, rotation_angle_between

MODEL = kin.J2N6S300
HOME_T = kin.forward(MODEL.home_q_rad)
HOME_P = HOME_T[:3, 3]
HOME_Q = quat_from_matrix(HOME_T[:3, :3])
SLOW = MotionLimits(max_speed_m_s=0.1, max_angular_speed_rad_s=0.6)
FAST = MotionLimits(max_speed_m_s=0.2, max_angular_speed_rad_s=1.07)
# The measured pose carries the per-cycle IK residual (≤ 10 µm), so rates from it get a little slack.
RATE_SLACK = 1.05


def connected_arm(**kwargs) -> SimArm:
    arm = SimArm(**kwargs)
    arm.connect()
    arm.poll(0.0)
    return arm


def trapezoid_duration(distance, speed, accel):
    if distance >= speed * speed / accel:
        return distance / speed + speed / accel
    return 2.0 * math.sqrt(distance / accel)


def run(arm, t0, duration, *, dt=0.01, until=None):
    """Poll every ``dt`` for ``duration`` seconds (or until ``until(snapshot)``); return the snapshots."""
    snapshots = []
    steps = int(round(duration / dt))
    for i in range(1, steps + 1):
        snapshot = arm.poll(t0 + i * dt)
        snapshots.append(snapshot)
        if until is not None and until(snapshot):
            break
    return snapshots


def positions(snapshots):
    return np.array([s.position_m for s in snapshots])


def assert_no_jumps(snapshots, limits, dt=0.01):
    p = positions(snapshots)
    speeds = np.linalg.norm(np.diff(p, axis=0), axis=1) / dt
    assert speeds.max() <= limits.max_speed_m_s * RATE_SLACK
    R = [matrix_from_quat(s.orientation_wxyz) for s in snapshots]
    angular = [rotation_angle_between(a, b) / dt for a, b in zip(R, R[1:])]
    assert max(angular, default=0.0) <= limits.max_angular_speed_rad_s * RATE_SLACK


def pose_error(snapshot, position, orientation_wxyz):
    distance = np.linalg.norm(np.array(snapshot.position_m) - position)
    angle = rotation_angle_between(matrix_from_quat(snapshot.orientation_wxyz), matrix_from_quat(orientation_wxyz))
    return distance, angle


# --- the contract -----------------------------------------------------------------------------------------


def test_is_an_arm():
    arm = SimArm()
    assert isinstance(arm, Arm)
    assert arm.backend_name == "sim"


def test_calls_before_connect_and_after_close_raise():
    arm = SimArm()
    with pytest.raises(ArmOperationError):
        arm.poll(0.0)
    with pytest.raises(ArmOperationError):
        arm.move_to(HOME_P, HOME_Q, SLOW)
    arm.connect()
    arm.poll(0.0)
    arm.close()
    arm.close()  # idempotent
    with pytest.raises(ArmOperationError):
        arm.poll(1.0)


def test_starts_idle_at_home_with_the_joint_angles_in_the_snapshot():
    arm = connected_arm()
    snapshot = arm.poll(0.5)
    assert snapshot.status == MotionStatus.IDLE and snapshot.healthy
    assert snapshot.t_monotonic_s == 0.5
    np.testing.assert_allclose(snapshot.joint_angles_rad, MODEL.home_q_rad)
    np.testing.assert_allclose(snapshot.position_m, [0.2128, -0.2566, 0.5069], atol=1e-4)
    assert snapshot.fingers == (0.0, 0.0, 0.0)
    # The pose is the forward kinematics of the reported joints.
    T = kin.forward(snapshot.joint_angles_rad)
    np.testing.assert_allclose(snapshot.position_m, T[:3, 3])
    assert rotation_angle_between(matrix_from_quat(snapshot.orientation_wxyz), T[:3, :3]) < 1e-9


def test_start_configuration_outside_the_limits_is_refused():
    q = MODEL.home_q_rad.copy()
    q[1] = 0.1
    with pytest.raises(ValueError, match="joint 2"):
        SimArm(start_q_rad=q)
    with pytest.raises(ValueError, match="model"):
        SimArm(model="j2n7s300")


# --- reaching, stalling, replacing ---------------------------------------------------------------------------


def test_reaches_a_reachable_goal_in_the_time_the_limits_allow():
    arm = connected_arm()
    goal = HOME_P + np.array([0.1, -0.1, -0.1])
    arm.move_to(goal, HOME_Q, SLOW)
    snapshots = run(arm, 0.0, 4.0)
    statuses = [s.status for s in snapshots]
    assert statuses[0] == MotionStatus.MOVING
    first_reached = statuses.index(MotionStatus.REACHED)
    t_reached = snapshots[first_reached].t_monotonic_s
    # Rest-to-rest time along the 0.173 m line; "reached" (1 cm) comes during the final deceleration.
    total = trapezoid_duration(np.linalg.norm(goal - HOME_P), SLOW.max_speed_m_s, SLOW.max_accel_m_s2)
    last_cm = math.sqrt(2 * 0.01 / SLOW.max_accel_m_s2)
    assert total - last_cm - 0.03 <= t_reached <= total + 0.03
    distance, angle = pose_error(snapshots[first_reached], goal, HOME_Q)
    assert distance <= 0.01 and angle <= math.radians(2)
    assert all(s == MotionStatus.REACHED for s in statuses[first_reached:])
    # Settled exactly on the goal, not just within tolerance.
    distance, angle = pose_error(snapshots[-1], goal, HOME_Q)
    assert distance < 1e-4 and angle < 1e-3
    assert_no_jumps(snapshots, SLOW)


def test_moves_in_a_straight_line():
    arm = connected_arm()
    goal = HOME_P + np.array([0.0, -0.15, 0.05])
    arm.move_to(goal, HOME_Q, FAST)
    p = positions(run(arm, 0.0, 2.0))
    direction = (goal - HOME_P) / np.linalg.norm(goal - HOME_P)
    off_line = (p - HOME_P) - np.outer((p - HOME_P) @ direction, direction)
    assert np.linalg.norm(off_line, axis=1).max() < 1e-4


def test_rotation_goal_is_reached():
    arm = connected_arm()
    R_goal = matrix_from_rotvec([0.0, 0.0, 0.5]) @ HOME_T[:3, :3]
    q_goal = quat_from_matrix(R_goal)
    arm.move_to(HOME_P, q_goal, SLOW)
    snapshots = run(arm, 0.0, 3.0, until=lambda s: s.status != MotionStatus.MOVING)
    assert snapshots[-1].status == MotionStatus.REACHED
    expected = trapezoid_duration(0.5, SLOW.max_angular_speed_rad_s, SLOW.max_angular_accel_rad_s2)
    assert snapshots[-1].t_monotonic_s <= expected + 0.03
    assert_no_jumps(snapshots, SLOW)


def test_unreachable_goal_stops_short_without_exception_or_jump():
    arm = connected_arm()
    shoulder = MODEL.shoulder_position_m
    outward = (HOME_P - shoulder) / np.linalg.norm(HOME_P - shoulder)
    goal = shoulder + 1.2 * outward  # 1.2 m: well beyond the 0.911 m reach
    arm.move_to(goal, HOME_Q, FAST)
    snapshots = run(arm, 0.0, 10.0, until=lambda s: s.status != MotionStatus.MOVING)
    final = snapshots[-1]
    assert final.status == MotionStatus.STALLED
    assert final.healthy and "stopped short" in final.detail
    reach = np.linalg.norm(np.array(final.position_m) - shoulder)
    assert np.linalg.norm(HOME_P - shoulder) + 0.1 < reach <= 0.912
    assert_no_jumps(snapshots, FAST)
    # Then it holds still.
    later = run(arm, final.t_monotonic_s, 1.0)
    assert all(s.position_m == final.position_m and s.status == MotionStatus.STALLED for s in later)
    # A new, reachable goal is taken up from there.
    arm.move_to(HOME_P, HOME_Q, FAST)
    back = run(arm, later[-1].t_monotonic_s, 6.0, until=lambda s: s.status != MotionStatus.MOVING)
    assert back[-1].status == MotionStatus.REACHED and back[-1].detail == ""


def test_goal_below_the_base_stalls_on_a_joint_limit_or_singularity():
    arm = connected_arm()
    arm.move_to(HOME_P + np.array([0.0, 0.0, -0.9]), HOME_Q, FAST)
    snapshots = run(arm, 0.0, 10.0, until=lambda s: s.status != MotionStatus.MOVING)
    assert snapshots[-1].status == MotionStatus.STALLED and snapshots[-1].detail
    assert_no_jumps(snapshots, FAST)
    assert kin.joint_limit_violation(snapshots[-1].joint_angles_rad) == ""


def test_replacing_the_goal_mid_motion_is_continuous():
    arm = connected_arm()
    first = HOME_P + np.array([0.2, 0.0, 0.0])
    second = HOME_P + np.array([0.0, -0.2, -0.1])
    arm.move_to(first, HOME_Q, FAST)
    before = run(arm, 0.0, 0.8)
    assert before[-1].status == MotionStatus.MOVING
    arm.move_to(second, HOME_Q, FAST)
    after = run(arm, 0.8, 5.0, until=lambda s: s.status == MotionStatus.REACHED)
    assert after[-1].status == MotionStatus.REACHED
    snapshots = before + after
    assert_no_jumps(snapshots, FAST)
    # No velocity jump: consecutive 10 ms velocities differ by at most the acceleration limit (plus IK noise).
    v = np.diff(positions(snapshots), axis=0) / 0.01
    assert np.linalg.norm(np.diff(v, axis=0), axis=1).max() <= FAST.max_accel_m_s2 * 0.01 * 1.5


def test_stop_decelerates_within_the_acceleration_limit():
    arm = connected_arm()
    arm.move_to(HOME_P + np.array([0.0, -0.4, 0.0]), HOME_Q, FAST)
    cruising = run(arm, 0.0, 1.0)
    p_stop = np.array(cruising[-1].position_m)
    arm.stop()
    braking = run(arm, 1.0, 1.0)
    assert all(s.status == MotionStatus.STOPPED for s in braking)
    p = positions(braking)
    travelled = np.linalg.norm(p[-1] - p_stop)
    v = FAST.max_speed_m_s
    assert travelled == pytest.approx(v * v / (2 * FAST.max_accel_m_s2), abs=0.003)
    still_from = int(math.ceil((v / FAST.max_accel_m_s2 + 0.02) / 0.01))
    assert np.ptp(p[still_from:], axis=0).max() < 1e-9  # at rest after v/a
    speeds = np.linalg.norm(np.diff(np.vstack([p_stop, p]), axis=0), axis=1) / 0.01
    assert np.all(np.diff(speeds) <= 1e-3)  # only slowing down


def test_stop_while_idle_reports_stopped():
    arm = connected_arm()
    arm.stop()
    snapshot = arm.poll(0.1)
    assert snapshot.status == MotionStatus.STOPPED
    np.testing.assert_allclose(snapshot.joint_angles_rad, MODEL.home_q_rad)


# --- home and fingers -------------------------------------------------------------------------------------


def test_home_moves_back_to_the_home_pose_in_joint_space():
    start = MODEL.home_q_rad + np.array([0.5, -0.3, 0.4, 2 * np.pi + 0.3, -0.2, -0.4])
    arm = connected_arm(start_q_rad=start)
    arm.home()
    snapshots = run(arm, 0.0, 10.0, until=lambda s: s.status != MotionStatus.HOMING)
    assert snapshots[0].status == MotionStatus.HOMING
    final = snapshots[-1]
    assert final.status == MotionStatus.IDLE
    # Continuous joints take the short way: joint 4 ends a full turn from the home angle, not unwound.
    expected = MODEL.home_q_rad + np.array([0, 0, 0, 2 * np.pi, 0, 0])
    np.testing.assert_allclose(final.joint_angles_rad, expected, atol=1e-12)
    np.testing.assert_allclose(final.position_m, HOME_P, atol=1e-9)
    # Synchronised joint move at 20 °/s: the biggest joint error (0.5 rad) sets the time.
    expected_time = trapezoid_duration(0.5, math.radians(20), math.radians(200))
    assert final.t_monotonic_s == pytest.approx(expected_time, abs=0.05)


def test_stop_during_home_halts():
    arm = connected_arm(start_q_rad=MODEL.home_q_rad + 0.5 * np.array([0, 1, 0, 0, 0, 0]))
    arm.home()
    run(arm, 0.0, 1.0)
    arm.stop()
    snapshots = run(arm, 1.0, 1.0)
    assert snapshots[-1].status == MotionStatus.STOPPED
    q = np.array([s.joint_angles_rad for s in snapshots])
    assert np.ptp(q[-20:], axis=0).max() == 0.0
    assert not np.allclose(q[-1], MODEL.home_q_rad, atol=1e-3)


def test_goal_during_home_takes_over_smoothly():
    arm = connected_arm(start_q_rad=MODEL.home_q_rad + np.array([0.6, 0.0, 0.0, 0.0, 0.0, 0.0]))
    arm.home()
    homing = run(arm, 0.0, 1.0)
    arm.move_to(HOME_P + np.array([0.05, 0.05, 0.0]), HOME_Q, FAST)
    moving = run(arm, 1.0, 4.0, until=lambda s: s.status == MotionStatus.REACHED)
    assert moving[-1].status == MotionStatus.REACHED
    # From the last homing cycles on (the joint-space Home cruises at constant joint rates by then), the tool
    # velocity changes no faster than the cartesian acceleration limit: the goal starts from the moving state.
    v = np.diff(positions(homing[-3:] + moving), axis=0) / 0.01
    assert np.linalg.norm(v[0]) > 0.05  # it was moving at the switch
    assert np.linalg.norm(np.diff(v, axis=0), axis=1).max() <= FAST.max_accel_m_s2 * 0.01 * 1.5


def test_fingers_close_in_about_a_second_and_a_quarter():
    arm = connected_arm()
    arm.set_fingers((6800, 6800, 3400))
    snapshots = run(arm, 0.0, 2.0)
    fingers = np.array([s.fingers for s in snapshots])
    t = np.array([s.t_monotonic_s for s in snapshots])
    closed_at = t[np.argmax(fingers[:, 0] >= 6800)]
    assert 1.0 <= closed_at <= 1.5
    assert fingers[-1].tolist() == [6800.0, 6800.0, 3400.0]
    assert np.all(np.diff(fingers[:, 0]) >= 0)
    assert snapshots[-1].status == MotionStatus.IDLE  # the arm itself did not move
    np.testing.assert_allclose(snapshots[-1].joint_angles_rad, MODEL.home_q_rad)
    arm.set_fingers((0, 0, 0))
    opened = run(arm, 2.0, 1.5)
    assert opened[-1].fingers == (0.0, 0.0, 0.0)


@pytest.mark.parametrize("fingers", [(7000, 0, 0), (-1, 0, 0), (0, 0), (0, float("nan"), 0), "open"])
def test_bad_finger_commands_raise_and_change_nothing(fingers):
    arm = connected_arm()
    with pytest.raises(ValueError):
        arm.set_fingers(fingers)
    assert run(arm, 0.0, 0.5)[-1].fingers == (0.0, 0.0, 0.0)


# --- bad input never moves the arm ------------------------------------------------------------------------


@pytest.mark.parametrize(
    "position, orientation, limits",
    [
        ((np.nan, 0.0, 0.5), HOME_Q, SLOW),
        ((0.1, 0.2), HOME_Q, SLOW),
        (HOME_P + 0.05, (1.0, 0.0, 0.0, 0.1), SLOW),
        (HOME_P + 0.05, HOME_Q, MotionLimits(max_speed_m_s=float("nan"))),
        (HOME_P + 0.05, HOME_Q, MotionLimits(max_angular_speed_rad_s=-1.0)),
        (HOME_P + 0.05, HOME_Q, None),
    ],
)
def test_bad_goals_raise_and_do_not_move_the_arm(position, orientation, limits):
    arm = connected_arm()
    with pytest.raises(ValueError):
        arm.move_to(position, orientation, limits)
    snapshot = run(arm, 0.0, 0.5)[-1]
    assert snapshot.status == MotionStatus.IDLE
    np.testing.assert_allclose(snapshot.joint_angles_rad, MODEL.home_q_rad)


def test_speed_limits_beyond_the_firmware_range_are_clamped_into_it():
    arm = connected_arm()
    arm.move_to(HOME_P + np.array([0.0, -0.4, 0.0]), HOME_Q, MotionLimits(max_speed_m_s=0.5))
    speeds = np.linalg.norm(np.diff(positions(run(arm, 0.0, 1.5)), axis=0), axis=1) / 0.01
    assert speeds.max() == pytest.approx(0.2, rel=0.02)


@pytest.mark.parametrize("limits", [MotionLimits(max_speed_m_s=0.02), MotionLimits(max_angular_speed_rad_s=0.1)])
def test_speed_limits_below_the_firmware_minimum_are_refused_as_by_the_real_arm(limits):
    arm = connected_arm()
    with pytest.raises(ArmOperationError, match="firmware's minimum"):
        arm.move_to(HOME_P + np.array([0.0, -0.1, 0.0]), HOME_Q, limits)
    snapshot = run(arm, 0.0, 0.5)[-1]
    assert snapshot.status == MotionStatus.IDLE
    np.testing.assert_allclose(snapshot.joint_angles_rad, MODEL.home_q_rad)


def test_time_must_be_finite_and_not_go_backwards():
    arm = connected_arm()
    arm.poll(1.0)
    with pytest.raises(ValueError, match="backwards"):
        arm.poll(0.5)
    for bad in (float("nan"), float("inf"), "1.0", None):
        with pytest.raises(ValueError):
            arm.poll(bad)


def test_a_long_gap_between_polls_integrates_the_whole_motion():
    arm = connected_arm()
    goal = HOME_P + np.array([0.0, 0.0, 0.1])
    arm.move_to(goal, HOME_Q, FAST)
    snapshot = arm.poll(30.0)
    assert snapshot.status == MotionStatus.REACHED
    assert pose_error(snapshot, goal, HOME_Q)[0] < 1e-4


def test_clock_makes_a_command_take_effect_when_it_was_given():
    goal = HOME_P + np.array([0.0, -0.3, 0.0])
    now = {"t": 0.0}
    with_clock = connected_arm(clock=lambda: now["t"])
    without = connected_arm()
    now["t"] = 0.8  # the command comes 0.8 s after the last poll
    with_clock.move_to(goal, HOME_Q, FAST)
    without.move_to(goal, HOME_Q, FAST)
    moved_with = np.linalg.norm(np.array(with_clock.poll(1.0).position_m) - HOME_P)
    moved_without = np.linalg.norm(np.array(without.poll(1.0).position_m) - HOME_P)
    # 0.2 s of motion from rest versus 1.0 s.
    assert moved_with == pytest.approx(0.5 * FAST.max_accel_m_s2 * 0.2**2, abs=2e-3)
    assert moved_without > 0.1


def test_a_cycle_whose_solve_just_misses_its_tolerance_moves_on(monkeypatch):
    # An ill-conditioned wrist can end a cycle's solve as an IKFailure within 0.1 mm / 0.06° of the point: the arm
    # moves on to that configuration (it used to raise AttributeError out of poll, which ended the daemon).
    exact = kin.inverse
    near_misses = []

    def inverse_that_just_misses(T, seed, **kwargs):
        result = exact(T, seed, **kwargs)
        if result and len(near_misses) < 5:
            near_misses.append(result)
            return kin.IKFailure("not converged (test)", result.q_rad, 5e-5, math.radians(0.03), 20)
        return result

    monkeypatch.setattr(kin, "inverse", inverse_that_just_misses)
    arm = connected_arm()
    target = HOME_P + np.array([0.05, 0.0, 0.0])
    arm.move_to(target, HOME_Q, SLOW)
    snapshots = run(arm, 0.0, 3.0, until=lambda s: s.status is MotionStatus.REACHED)
    assert len(near_misses) == 5
    assert snapshots[-1].status is MotionStatus.REACHED
    # During the near misses the reported pose is the forward kinematics of the joints it moved to.
    q = np.array(snapshots[2].joint_angles_rad)
    assert np.allclose(snapshots[2].position_m, kin.forward(q, model=MODEL)[:3, 3], atol=1e-12)


# --- faults -------------------------------------------------------------------------------------------------


def test_usb_fault_reports_unhealthy_while_the_firmware_goes_on_until_a_reconnect_stops_it():
    arm = connected_arm()
    target = HOME_P + np.array([0.0, -0.3, 0.0])
    arm.move_to(target, HOME_Q, FAST)
    run(arm, 0.0, 0.5)
    arm.inject_fault("usb")
    snapshots = run(arm, 0.5, 0.5)
    assert all(not s.healthy and "USB" in s.detail for s in snapshots)
    # Without a host the arm's controller executes what it has: still moving towards the goal.
    travelled = positions(snapshots)
    assert np.linalg.norm(travelled[-1] - travelled[0]) > 0.05
    assert np.linalg.norm(travelled[-1] - target) < np.linalg.norm(travelled[0] - target)
    arm.stop()  # accepted and ignored, like the vendor setters without an arm
    assert run(arm, 1.0, 0.1)[-1].status == MotionStatus.MOVING
    with pytest.raises(ArmInitError, match="USB"):
        arm.connect()  # no arm to find
    arm.inject_fault(None)
    arm.connect()  # the fresh InitAPI + EraseAllTrajectories: stopped where it is
    after = run(arm, 1.1, 0.3)
    assert after[0].healthy and after[0].status == MotionStatus.IDLE and after[0].detail == ""
    assert all(s.position_m == after[0].position_m for s in after)


def test_timeout_and_init_faults_raise_the_arm_errors():
    arm = connected_arm()
    arm.inject_fault("timeout")
    with pytest.raises(ArmTimeout):
        arm.poll(0.1)
    with pytest.raises(ArmTimeout):
        arm.stop()
    arm.inject_fault(None)
    arm.poll(0.2)
    fresh = SimArm()
    fresh.inject_fault("init")
    with pytest.raises(ArmInitError):
        fresh.connect()
    fresh.close()  # fine after a failed connect
    with pytest.raises(ValueError, match="unknown fault"):
        fresh.inject_fault("segfault")


# --- the spherical-wrist model -----------------------------------------------------------------------------------


def test_spherical_wrist_model_moves_too():
    model = kin.J2S6S300
    arm = connected_arm(model="j2s6s300")
    T = kin.forward(model.home_q_rad, model=model)
    q_home = quat_from_matrix(T[:3, :3])
    np.testing.assert_allclose(arm.poll(0.0).position_m, T[:3, 3])
    goal = T[:3, 3] + np.array([0.05, 0.05, 0.05])
    arm.move_to(goal, q_home, FAST)
    snapshots = run(arm, 0.0, 3.0, until=lambda s: s.status != MotionStatus.MOVING)
    assert snapshots[-1].status == MotionStatus.REACHED
    joints = np.array(snapshots[-1].joint_angles_rad)
    np.testing.assert_allclose(kin.forward(joints, model=model)[:3, 3], snapshots[-1].position_m)
