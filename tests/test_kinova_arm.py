"""KinovaArm's behaviour, call by call: an in-process worker over a recording fake raw layer."""

from __future__ import annotations

import logging
import math

import numpy as np
import pytest
from kinova_fake.fake_raw import HOME_POSE, NORMAL_STANDBY, FakeRaw, LocalWorker, point_fields
from scipy.spatial.transform import Rotation

from robot_daemon.arm import Arm, ArmInitError, ArmOperationError, ArmUnavailable, MotionLimits, MotionStatus
from robot_daemon.kinova.kinova_arm import EthernetSettings, KinovaArm, speeds_for_firmware

CONNECT = ["GetAPIVersion", "InitAPI", "GetDevices", "SetActiveDevice", "GetClientConfigurations",
           "StartControlAPI", "StopControlAPI", "EraseAllTrajectories", "StartControlAPI", "GetQuickStatus"]
HALT = ["StopControlAPI", "EraseAllTrajectories", "StartControlAPI"]
HOME = ["GetQuickStatus", "StopControlAPI", "EraseAllTrajectories", "StartControlAPI", "MoveHome"]
LIMITS = MotionLimits(max_speed_m_s=0.1, max_angular_speed_rad_s=0.6)


class Rig:
    """A KinovaArm whose every new worker is a LocalWorker over the same FakeRaw."""

    def __init__(self, raw: FakeRaw | None = None, **arm_options):
        self.raw = raw or FakeRaw()
        self.workers: list[LocalWorker] = []
        arm_options.setdefault("home_settle_s", 0.0)
        self.arm = KinovaArm("/unused/USBCommandLayerUbuntu.so", worker_factory=self._new_worker, **arm_options)

    def _new_worker(self):
        self.workers.append(LocalWorker(self.raw))
        return self.workers[-1]

    def calls_since(self, mark: int) -> list[str]:
        return self.raw.names()[mark:]

    @property
    def mark(self) -> int:
        return len(self.raw.calls)


def quat_wxyz(rotation: Rotation) -> tuple[float, ...]:
    x, y, z, w = rotation.as_quat()
    return (w, x, y, z)


def set_pose(raw: FakeRaw, position, rotation: Rotation) -> None:
    raw.pose = [*position, *rotation.as_euler("XYZ")]


@pytest.fixture()
def rig():
    rig = Rig()
    rig.arm.connect()
    yield rig
    rig.arm.close()


# --- connect / close -------------------------------------------------------------------------------------------


def test_connect_of_a_homed_arm_does_not_move_it():
    rig = Rig()
    rig.arm.connect()
    assert rig.raw.names() == CONNECT + ["GetCartesianPosition"]
    assert isinstance(rig.arm, Arm)
    assert rig.arm.backend_name == "kinova-usb"
    assert rig.arm.device_info["serial"] == "PJ00900006509031-0"
    snapshot = rig.arm.poll(0.0)
    assert snapshot.healthy and snapshot.status is MotionStatus.IDLE


def test_connect_starts_homing_an_arm_away_from_home_without_waiting_for_it():
    rig = Rig(FakeRaw(retract_type=NORMAL_STANDBY), home_timeout_s=60.0, call_timeout_s=1.5)
    rig.arm.connect()  # returns while the worker runs MoveHome (in the fake: until release())
    assert rig.raw.names() == CONNECT + ["GetCartesianPosition"]
    worker = rig.workers[0]
    assert worker.pending == "move_home"
    timeouts = dict(worker.timeouts)
    assert timeouts["move_home"] == 60.0 and timeouts["read_pose"] == 1.5
    snapshot = rig.arm.poll(0.0)
    assert snapshot.healthy and snapshot.status is MotionStatus.HOMING
    worker.release()
    assert rig.arm.poll(1.0).status is MotionStatus.IDLE
    assert rig.raw.names() == CONNECT + ["GetCartesianPosition"] + HOME + ["GetCartesianPosition"]


def test_stop_works_while_connect_homes():
    rig = Rig(FakeRaw(retract_type=NORMAL_STANDBY))
    rig.arm.connect()
    homing = rig.workers[0]
    mark = rig.mark
    rig.arm.stop()
    assert not homing.alive and len(rig.workers) == 2
    assert rig.calls_since(mark) == CONNECT + ["GetCartesianPosition"]  # a fresh start-up erases; no MoveHome
    snapshot = rig.arm.poll(1.0)
    assert snapshot.healthy and snapshot.status is MotionStatus.STOPPED


def test_fingers_are_initialised_after_the_homing_at_connect():
    rig = Rig(FakeRaw(retract_type=NORMAL_STANDBY), init_fingers=True, init_fingers_timeout_s=7.0)
    rig.arm.connect()
    assert rig.raw.names() == CONNECT + ["GetCartesianPosition"]
    worker = rig.workers[0]
    worker.release()
    assert rig.arm.poll(1.0).status is MotionStatus.HOMING  # homed; InitFingers now blocks the worker
    assert worker.pending == "init_fingers" and dict(worker.timeouts)["init_fingers"] == 7.0
    worker.release()
    assert rig.arm.poll(2.0).status is MotionStatus.IDLE
    assert rig.raw.names() == CONNECT + ["GetCartesianPosition"] + HOME + [
        "InitFingers", "SetCartesianControl", "GetCartesianPosition"]


def test_connect_can_skip_homing_and_can_init_fingers():
    rig = Rig(FakeRaw(retract_type=NORMAL_STANDBY), home_on_connect=False, init_fingers=True)
    rig.arm.connect()
    assert rig.raw.names() == CONNECT + ["InitFingers", "SetCartesianControl", "GetCartesianPosition"]
    assert rig.arm.poll(0.0).status is MotionStatus.IDLE


def test_a_reconnect_after_a_fault_never_moves_the_arm(caplog):
    """RetractType tells where the arm is, not whether it was homed since power-up: only the first
    successful connect homes; a recovery warns instead (and leaves the fingers alone too)."""
    rig = Rig(FakeRaw(), init_fingers=True)
    rig.arm.connect()
    assert rig.raw.names() == CONNECT + ["InitFingers", "SetCartesianControl", "GetCartesianPosition"]
    rig.arm.move_to((0.35, -0.30, 0.30), (1.0, 0.0, 0.0, 0.0), LIMITS)
    rig.raw.pose = [0.35, -0.30, 0.30, 0.0, 0.0, 0.0]
    assert rig.arm.poll(1.0).status is MotionStatus.REACHED
    assert rig.raw.retract_type == NORMAL_STANDBY  # the goal took the arm away from Home
    rig.raw.codes["GetCartesianPosition"] = [1022]  # one USB hiccup
    assert not rig.arm.poll(2.0).healthy
    with pytest.raises(ArmUnavailable):
        rig.arm.stop()
    mark = rig.mark
    with caplog.at_level(logging.WARNING, logger="robot_daemon.kinova.kinova_arm"):
        rig.arm.connect()
    assert rig.calls_since(mark) == CONNECT + ["GetCartesianPosition"]
    assert rig.workers[-1].pending is None and rig.arm.poll(3.0).status is MotionStatus.IDLE
    assert any("not at Home" in r.getMessage() and "home command" in r.getMessage() for r in caplog.records)


def test_the_first_successful_connect_homes_even_after_failed_attempts():
    rig = Rig(FakeRaw(retract_type=NORMAL_STANDBY, codes={"InitAPI": [1015]}))
    with pytest.raises(ArmUnavailable):
        rig.arm.connect()
    rig.arm.connect()
    assert rig.workers[-1].pending == "move_home"
    rig.workers[-1].release()
    assert rig.arm.poll(0.0).status is MotionStatus.IDLE
    rig.arm.close()
    mark = rig.mark
    rig.raw.retract_type = NORMAL_STANDBY
    rig.arm.connect()  # not the first successful one
    assert rig.calls_since(mark) == CONNECT + ["GetCartesianPosition"] and rig.workers[-1].pending is None


def test_connect_is_idempotent(rig):
    mark = rig.mark
    rig.arm.connect()
    assert rig.calls_since(mark) == [] and len(rig.workers) == 1


def test_failed_connect_raises_and_leaves_an_unhealthy_closed_arm():
    rig = Rig(FakeRaw(codes={"InitAPI": [1015]}))
    with pytest.raises(ArmUnavailable) as info:
        rig.arm.connect()
    assert info.value.code == 1015
    assert rig.raw.names() == ["GetAPIVersion", "InitAPI", "CloseAPI"]
    snapshot = rig.arm.poll(1.0)
    assert not snapshot.healthy and "1015" in snapshot.detail
    with pytest.raises(ArmUnavailable):
        rig.arm.move_to((0.3, 0.0, 0.4), (1.0, 0.0, 0.0, 0.0), LIMITS)
    rig.arm.close()
    rig.arm.close()
    rig.raw.codes.clear()
    rig.arm.connect()  # a new worker: recovered
    assert rig.arm.poll(2.0).healthy


def test_close_stops_the_arm_and_is_idempotent(rig):
    mark = rig.mark
    rig.arm.close()
    rig.arm.close()
    assert rig.calls_since(mark) == ["EraseAllTrajectories", "StopControlAPI", "CloseAPI"]
    snapshot = rig.arm.poll(0.0)
    assert not snapshot.healthy and snapshot.status is MotionStatus.STOPPED


def test_close_while_homing_stops_the_arm_through_a_fresh_worker():
    rig = Rig()
    rig.arm.connect()
    rig.raw.pose = [0.4, 0.0, 0.3, 0.0, 0.0, 0.0]
    rig.arm.home()
    homing = rig.workers[-1]
    mark = rig.mark
    rig.arm.close()
    assert not homing.alive and len(rig.workers) == 2 and not rig.workers[-1].alive
    # The new worker's start-up erases the FIFO; then it closes as usual. No MoveHome.
    assert rig.calls_since(mark) == CONNECT + ["GetCartesianPosition", "EraseAllTrajectories", "StopControlAPI",
                                               "CloseAPI"]
    assert not rig.arm.poll(0.0).healthy


def test_close_never_raises_even_when_the_stopping_worker_cannot_start():
    rig = Rig()
    rig.arm.connect()
    rig.arm.home()
    rig.raw.codes["InitAPI"] = [2002]
    rig.arm.close()
    assert not rig.workers[0].alive and not rig.workers[1].alive
    assert not rig.arm.poll(0.0).healthy
    rig.raw.codes.clear()
    rig.arm.connect()
    assert rig.arm.poll(1.0).healthy


def test_close_after_the_worker_died_erases_the_fifo_it_left():
    rig = Rig()
    rig.arm.connect()
    rig.arm.move_to((0.6, 0.0, 0.2), (1.0, 0.0, 0.0, 0.0), LIMITS)
    rig.workers[-1].die()
    assert not rig.arm.poll(1.0).healthy
    mark = rig.mark
    rig.arm.close()
    assert rig.calls_since(mark) == CONNECT + ["GetCartesianPosition", "EraseAllTrajectories", "StopControlAPI",
                                               "CloseAPI"]
    mark = rig.mark
    rig.arm.close()
    assert rig.calls_since(mark) == []


def test_close_before_connect_and_context_manager():
    KinovaArm("/unused.so", worker_factory=lambda: None).close()
    rig = Rig()
    with rig.arm as arm:
        assert arm.poll(0.0).healthy
    assert rig.raw.names()[-1] == "CloseAPI"


# --- goals -----------------------------------------------------------------------------------------------------


def test_goal_orientation_travels_as_kinova_euler_xyz(rig):
    rotation = Rotation.from_euler("ZYX", [0.7, -0.4, 2.1])
    mark = rig.mark
    rig.arm.move_to((0.35, -0.25, 0.45), quat_wxyz(rotation), LIMITS)
    assert rig.calls_since(mark) == ["SetCartesianControl", "SendAdvanceTrajectory"]
    fields = point_fields(rig.raw.payloads("SendAdvanceTrajectory")[-1])
    np.testing.assert_allclose(fields["Cartesian"][:3], (0.35, -0.25, 0.45), atol=1e-7)
    sent = Rotation.from_euler("XYZ", fields["Cartesian"][3:])  # scipy's upper-case XYZ = Rx·Ry·Rz
    assert (sent.inv() * rotation).magnitude() < 1e-6
    assert fields["LimitationsActive"] == 1 and fields["HandMode"] == 0
    np.testing.assert_allclose(fields["Limitations"][:2], (0.1, 0.6), rtol=1e-6)
    assert rig.arm.poll(0.0).status is MotionStatus.MOVING


@pytest.mark.parametrize("limits, expected", [
    (MotionLimits(max_speed_m_s=0.5, max_angular_speed_rad_s=2.0), (0.2, 1.07)),
    (MotionLimits(max_speed_m_s=0.04, max_angular_speed_rad_s=0.16), (0.04, 0.16)),
    (MotionLimits(max_speed_m_s=0.15, max_angular_speed_rad_s=0.9), (0.15, 0.9)),
])
def test_speeds_above_the_firmware_maximum_are_lowered(rig, limits, expected):
    assert speeds_for_firmware(limits) == pytest.approx(expected)
    rig.arm.move_to((0.3, 0.0, 0.4), (1.0, 0.0, 0.0, 0.0), limits)
    fields = point_fields(rig.raw.payloads("SendAdvanceTrajectory")[-1])
    np.testing.assert_allclose(fields["Limitations"][:2], expected, rtol=1e-6)


@pytest.mark.parametrize("limits, words", [
    (MotionLimits(max_speed_m_s=0.02, max_angular_speed_rad_s=0.6), ["max_speed_m_s = 0.02 m/s", "minimum of 0.04"]),
    (MotionLimits(max_speed_m_s=0.1, max_angular_speed_rad_s=0.1),
     ["max_angular_speed_rad_s = 0.1 rad/s", "minimum of 0.16"]),
])
def test_speeds_below_the_firmware_minimum_are_refused_never_raised(rig, limits, words):
    rig.arm.move_to((0.3, 0.0, 0.4), (1.0, 0.0, 0.0, 0.0), LIMITS)
    mark = rig.mark
    with pytest.raises(ArmOperationError) as info:
        rig.arm.move_to((0.3, 0.1, 0.4), (1.0, 0.0, 0.0, 0.0), limits)
    for word in words:
        assert word in str(info.value)
    with pytest.raises(ArmOperationError):
        speeds_for_firmware(limits)
    assert rig.calls_since(mark) == []  # nothing sent, least of all a faster point


def test_a_new_goal_erases_the_old_one_but_the_first_does_not(rig):
    mark = rig.mark
    rig.arm.move_to((0.3, 0.0, 0.4), (1.0, 0.0, 0.0, 0.0), LIMITS)
    rig.arm.move_to((0.3, 0.1, 0.4), (1.0, 0.0, 0.0, 0.0), LIMITS)
    assert rig.calls_since(mark) == ["SetCartesianControl", "SendAdvanceTrajectory",
                                     "EraseAllTrajectories", "SetCartesianControl", "SendAdvanceTrajectory"]


def test_goal_is_resent_every_100_ms_of_poll_time_until_reached(rig):
    goal = (0.3, -0.1, 0.4)
    rig.arm.move_to(goal, (1.0, 0.0, 0.0, 0.0), LIMITS)
    first = rig.raw.payloads("SendAdvanceTrajectory")[-1]
    mark = rig.mark
    for t in (10.0, 10.05, 10.1, 10.15, 10.2, 10.25):
        rig.arm.poll(t)
    names = rig.calls_since(mark)
    assert names.count("GetCartesianPosition") == 6
    assert names.count("SendAdvanceTrajectory") == 2
    assert "SetCartesianControl" not in names and "EraseAllTrajectories" not in names
    assert set(rig.raw.payloads("SendAdvanceTrajectory")[-2:]) == {first}
    set_pose(rig.raw, goal, Rotation.identity())
    assert rig.arm.poll(10.3).status is MotionStatus.REACHED
    mark = rig.mark
    for t in (10.4, 10.5, 10.6):
        assert rig.arm.poll(t).status is MotionStatus.REACHED
    assert rig.calls_since(mark) == ["GetCartesianPosition"] * 3


@pytest.mark.parametrize("offset_m, angle_deg, reached", [
    ((0.009, 0.0, 0.0), 0.0, True),
    ((0.006, 0.006, 0.006), 0.0, False),  # 1.04 cm: element-wise within 1 cm, but not by distance
    ((0.0, 0.0, 0.011), 0.0, False),
    ((0.0, 0.0, 0.0), 1.9, True),
    ((0.0, 0.0, 0.0), 2.1, False),
])
def test_arrival_is_one_centimetre_and_two_degrees(rig, offset_m, angle_deg, reached):
    goal_rotation = Rotation.from_euler("XYZ", [1.6, 1.1, 0.1])
    rig.arm.move_to((0.3, -0.2, 0.5), quat_wxyz(goal_rotation), LIMITS)
    measured = Rotation.from_rotvec(np.radians(angle_deg) * np.array([0.6, 0.0, 0.8])) * goal_rotation
    set_pose(rig.raw, np.add((0.3, -0.2, 0.5), offset_m), measured)
    assert (rig.arm.poll(0.0).status is MotionStatus.REACHED) == reached


def test_arrival_compares_rotations_not_euler_triplets(rig):
    """At gimbal lock (θy = π/2) only θx + θz matters: (0.2, π/2, 0.3) and (0.7, π/2, -0.2) are one rotation."""
    goal = Rotation.from_euler("XYZ", [0.2, math.pi / 2, 0.3])
    rig.arm.move_to((0.3, -0.2, 0.5), quat_wxyz(goal), LIMITS)
    rig.raw.pose = [0.3, -0.2, 0.5, 0.7, math.pi / 2, -0.2]
    assert rig.arm.poll(0.0).status is MotionStatus.REACHED
    rig.arm.move_to((0.3, -0.2, 0.5), quat_wxyz(Rotation.from_euler("XYZ", [3.1, 0.2, -3.1])), LIMITS)
    rig.raw.pose = [0.3, -0.2, 0.5, 3.1 - 2 * math.pi, 0.2, -3.1 + 2 * math.pi]  # wrapped angles
    assert rig.arm.poll(1.0).status is MotionStatus.REACHED


def test_no_progress_for_a_second_is_a_stall_and_abandons_the_goal(rig):
    rig.arm.move_to((0.6, 0.0, 0.2), (1.0, 0.0, 0.0, 0.0), LIMITS)
    rig.raw.pose = [0.3, -0.2, 0.5, 0.0, 0.0, 0.0]
    for t in (5.0, 5.5, 5.99):
        assert rig.arm.poll(t).status is MotionStatus.MOVING
    mark = rig.mark
    snapshot = rig.arm.poll(6.0)
    assert snapshot.status is MotionStatus.STALLED and "no progress" in snapshot.detail
    assert rig.calls_since(mark) == ["GetCartesianPosition"] + HALT
    mark = rig.mark
    rig.arm.poll(6.5)
    assert rig.calls_since(mark) == ["GetCartesianPosition"]  # nothing re-sent
    rig.arm.move_to((0.3, -0.2, 0.45), (1.0, 0.0, 0.0, 0.0), LIMITS)
    assert "EraseAllTrajectories" not in rig.calls_since(mark)  # the halt emptied the FIFO


def test_slow_progress_is_not_a_stall(rig):
    rig.arm.move_to((0.6, 0.0, 0.2), (1.0, 0.0, 0.0, 0.0), LIMITS)
    for i in range(8):
        rig.raw.pose = [0.3 + 0.006 * i, -0.2, 0.5, 0.0, 0.0, 0.0]
        assert rig.arm.poll(0.7 * i).status is MotionStatus.MOVING


def test_bad_goals_raise_and_send_nothing(rig):
    mark = rig.mark
    for position, orientation in [((0.3, float("nan"), 0.4), (1.0, 0.0, 0.0, 0.0)),
                                  ((0.3, 0.4), (1.0, 0.0, 0.0, 0.0)),
                                  ((0.3, 0.0, 0.4), (1.0, 0.1, 0.0, 0.0)),
                                  ((0.3, 0.0, 0.4), (float("inf"), 0.0, 0.0, 0.0))]:
        with pytest.raises(ValueError):
            rig.arm.move_to(position, orientation, LIMITS)
    with pytest.raises(ValueError):
        rig.arm.move_to((0.3, 0.0, 0.4), (1.0, 0.0, 0.0, 0.0), MotionLimits(max_speed_m_s=float("nan")))
    with pytest.raises(ValueError):
        rig.arm.move_to((0.3, 0.0, 0.4), (1.0, 0.0, 0.0, 0.0), {"max_speed_m_s": 0.1})
    assert rig.calls_since(mark) == []


# --- stop, home, fingers ----------------------------------------------------------------------------------------


def test_stop_halts_and_clears_the_goal(rig):
    rig.arm.move_to((0.3, 0.0, 0.4), (1.0, 0.0, 0.0, 0.0), LIMITS)
    mark = rig.mark
    rig.arm.stop()
    assert rig.calls_since(mark) == HALT
    assert rig.arm.poll(0.0).status is MotionStatus.STOPPED
    mark = rig.mark
    rig.arm.poll(0.5)
    assert rig.calls_since(mark) == ["GetCartesianPosition"]


def test_home_runs_move_home_without_blocking_and_ignores_goals_meanwhile(rig):
    rig.raw.pose = [0.4, 0.0, 0.3, 0.0, 0.0, 0.0]
    mark = rig.mark
    rig.arm.home()
    assert rig.calls_since(mark) == []  # it all happens in the worker, which MoveHome blocks
    worker = rig.workers[-1]
    assert worker.pending == "move_home" and dict(worker.timeouts)["move_home"] == 60.0
    assert rig.arm.poll(1.0).status is MotionStatus.HOMING
    rig.arm.move_to((0.3, 0.0, 0.4), (1.0, 0.0, 0.0, 0.0), LIMITS)
    rig.arm.set_fingers((100.0, 100.0, 100.0))
    snapshot = rig.arm.poll(2.0)
    assert snapshot.status is MotionStatus.HOMING and "homing in progress" in snapshot.detail
    assert rig.calls_since(mark) == []  # nothing else may reach the library while MoveHome blocks the worker
    worker.release()
    snapshot = rig.arm.poll(3.0)
    assert snapshot.status is MotionStatus.IDLE and snapshot.healthy
    assert rig.calls_since(mark) == HOME + ["GetCartesianPosition"]
    np.testing.assert_allclose(snapshot.position_m, HOME_POSE[:3], atol=1e-6)


def test_stop_while_homing_kills_the_blocked_worker_and_restarts(rig):
    rig.arm.home()
    blocked = rig.workers[-1]
    mark = rig.mark
    rig.arm.stop()
    assert not blocked.alive and len(rig.workers) == 2
    assert rig.calls_since(mark) == CONNECT + ["GetCartesianPosition"]  # no MoveHome: homed, and stop never homes
    snapshot = rig.arm.poll(0.0)
    assert snapshot.healthy and snapshot.status is MotionStatus.STOPPED


def test_fingers_are_clamped_and_the_goal_is_resent_after_them(rig):
    rig.arm.move_to((0.6, 0.0, 0.2), (1.0, 0.0, 0.0, 0.0), LIMITS)
    rig.arm.poll(0.0)
    mark = rig.mark
    rig.arm.set_fingers((7000.0, -5.0, 3400.0))
    assert rig.calls_since(mark) == ["GetControlType", "EraseAllTrajectories", "GetCartesianCommand",
                                     "SendBasicTrajectory"]
    assert point_fields(rig.raw.payloads("SendBasicTrajectory")[-1])["Fingers"] == (6800.0, 0.0, 3400.0)
    mark = rig.mark
    rig.arm.poll(0.01)
    assert rig.calls_since(mark) == ["GetCartesianPosition", "SendAdvanceTrajectory"]


def test_bad_finger_commands_raise_and_send_nothing(rig):
    mark = rig.mark
    for fingers in [(1.0, 2.0), (float("nan"), 0.0, 0.0), "abc"]:
        with pytest.raises(ValueError):
            rig.arm.set_fingers(fingers)
    assert rig.calls_since(mark) == []


# --- health ----------------------------------------------------------------------------------------------------


def test_measured_pose_becomes_the_snapshot_quaternion(rig):
    rotation = Rotation.from_euler("XYZ", [1.6377, 1.1132, 0.1341])
    set_pose(rig.raw, (0.2, -0.25, 0.5), rotation)
    rig.raw.fingers = [10.0, 20.0, 30.0]
    snapshot = rig.arm.poll(7.0)
    assert snapshot.t_monotonic_s == 7.0
    np.testing.assert_allclose(snapshot.position_m, (0.2, -0.25, 0.5), atol=1e-6)
    q = np.array(snapshot.orientation_wxyz)
    expected = np.array(quat_wxyz(rotation))
    assert min(np.abs(q - expected).max(), np.abs(q + expected).max()) < 1e-6
    assert snapshot.fingers == (10.0, 20.0, 30.0)


def test_a_failing_getter_makes_the_arm_unhealthy_and_stopped(rig):
    """Setters succeed with no arm attached; only the pose getter tells that the arm is gone."""
    rig.arm.move_to((0.6, 0.0, 0.2), (1.0, 0.0, 0.0, 0.0), LIMITS)
    rig.raw.codes["GetCartesianPosition"] = [1015]
    mark = rig.mark
    snapshot = rig.arm.poll(1.0)
    assert not snapshot.healthy and snapshot.status is MotionStatus.STOPPED and "1015" in snapshot.detail
    assert rig.calls_since(mark) == ["GetCartesianPosition", "EraseAllTrajectories", "StopControlAPI", "CloseAPI"]
    with pytest.raises(ArmUnavailable):
        rig.arm.move_to((0.6, 0.0, 0.2), (1.0, 0.0, 0.0, 0.0), LIMITS)
    with pytest.raises(ArmUnavailable):
        rig.arm.stop()
    rig.arm.connect()
    assert rig.arm.poll(2.0).healthy


def test_a_dead_worker_is_reported_and_the_first_stop_restarts_it(rig):
    rig.arm.move_to((0.6, 0.0, 0.2), (1.0, 0.0, 0.0, 0.0), LIMITS)
    rig.workers[-1].die()
    snapshot = rig.arm.poll(1.0)
    assert not snapshot.healthy and "SIGSEGV" in snapshot.detail
    mark = rig.mark
    rig.arm.stop()  # a fresh InitAPI + EraseAllTrajectories is the only way to stop the firmware's queue
    assert len(rig.workers) == 2 and rig.calls_since(mark) == CONNECT + ["GetCartesianPosition"]
    snapshot = rig.arm.poll(2.0)
    assert snapshot.healthy and snapshot.status is MotionStatus.STOPPED


def test_a_failing_restart_on_stop_is_raised_once(rig):
    rig.workers[-1].die()
    rig.arm.poll(1.0)
    rig.raw.codes["InitAPI"] = [2002]
    with pytest.raises(ArmInitError, match="2002"):
        rig.arm.stop()
    with pytest.raises(ArmUnavailable, match="not connected"):
        rig.arm.stop()


# --- configuration ---------------------------------------------------------------------------------------------


def test_options_are_validated():
    with pytest.raises(ValueError, match="family"):
        KinovaArm("/x.so", family="can")
    with pytest.raises(ValueError, match="ethernet"):
        KinovaArm("/x.so", family="ethernet")
    with pytest.raises(ValueError, match="call_timeout_s"):
        KinovaArm("/x.so", call_timeout_s=0.0)
    with pytest.raises(ValueError, match="home_settle_s"):
        KinovaArm("/x.so", home_settle_s=-1.0)
    with pytest.raises(ValueError, match="local_ip"):
        EthernetSettings(local_ip="192.168.100.300")
    with pytest.raises(ValueError, match="robot_port"):
        EthernetSettings(local_ip="192.168.100.2", robot_port=70000)
    arm = KinovaArm("/x.so", family="ethernet", ethernet=EthernetSettings(local_ip="192.168.100.2"))
    assert arm.backend_name == "kinova-ethernet"


def test_a_refused_command_abandons_the_goal_but_keeps_the_arm(rig):
    rig.raw.codes["SendAdvanceTrajectory"] = [2100]
    with pytest.raises(ArmOperationError) as info:
        rig.arm.move_to((0.3, 0.0, 0.4), (1.0, 0.0, 0.0, 0.0), LIMITS)
    assert (info.value.code, info.value.function) == (2100, "SendAdvanceTrajectory")
    snapshot = rig.arm.poll(0.0)
    assert snapshot.healthy and snapshot.status is MotionStatus.STOPPED and "2100" in snapshot.detail
    rig.arm.move_to((0.3, 0.0, 0.4), (1.0, 0.0, 0.0, 0.0), LIMITS)  # still connected
    rig.arm.poll(1.0)
    rig.raw.codes["SendAdvanceTrajectory"] = [9999]  # the re-send is NACKed
    snapshot = rig.arm.poll(1.1)
    assert snapshot.healthy and snapshot.status is MotionStatus.STOPPED and "9999" in snapshot.detail


@pytest.mark.parametrize("code", [2005, 9999])
def test_a_refused_resend_halts_the_arm_because_the_goal_is_still_queued(rig, code):
    rig.arm.move_to((0.35, -0.30, 0.30), (1.0, 0.0, 0.0, 0.0), LIMITS)
    rig.arm.poll(0.0)
    rig.raw.codes["SendAdvanceTrajectory"] = [code]
    rig.raw.pose[0] += 0.01
    mark = rig.mark
    snapshot = rig.arm.poll(0.2)
    assert snapshot.healthy and snapshot.status is MotionStatus.STOPPED and str(code) in snapshot.detail
    assert rig.calls_since(mark) == ["GetCartesianPosition", "SendAdvanceTrajectory"] + HALT
    mark = rig.mark
    rig.arm.move_to((0.3, -0.2, 0.45), (1.0, 0.0, 0.0, 0.0), LIMITS)
    assert rig.calls_since(mark) == ["SetCartesianControl", "SendAdvanceTrajectory"]  # the halt emptied the FIFO


def test_a_refused_replacing_goal_or_finger_command_halts_the_queued_goal(rig):
    rig.arm.move_to((0.35, -0.30, 0.30), (1.0, 0.0, 0.0, 0.0), LIMITS)
    rig.raw.codes["SendAdvanceTrajectory"] = [2100]
    mark = rig.mark
    with pytest.raises(ArmOperationError):
        rig.arm.move_to((0.3, 0.1, 0.4), (1.0, 0.0, 0.0, 0.0), LIMITS)
    assert rig.calls_since(mark) == ["EraseAllTrajectories", "SetCartesianControl", "SendAdvanceTrajectory"] + HALT
    rig.arm.move_to((0.35, -0.30, 0.30), (1.0, 0.0, 0.0, 0.0), LIMITS)
    rig.raw.codes["SendBasicTrajectory"] = [2100]
    mark = rig.mark
    with pytest.raises(ArmOperationError):
        rig.arm.set_fingers((100.0, 100.0, 100.0))
    assert rig.calls_since(mark)[-4:] == ["SendBasicTrajectory"] + HALT
    assert rig.arm.poll(1.0).status is MotionStatus.STOPPED


def test_a_refused_resend_whose_halt_fails_loses_the_arm(rig):
    rig.arm.move_to((0.35, -0.30, 0.30), (1.0, 0.0, 0.0, 0.0), LIMITS)
    rig.arm.poll(0.0)
    rig.raw.codes["SendAdvanceTrajectory"] = [2005]
    rig.raw.codes["StopControlAPI"] = [9999]
    snapshot = rig.arm.poll(0.2)
    assert not snapshot.healthy and snapshot.status is MotionStatus.STOPPED and "StopControlAPI" in snapshot.detail
    with pytest.raises(ArmUnavailable):
        rig.arm.move_to((0.3, -0.2, 0.45), (1.0, 0.0, 0.0, 0.0), LIMITS)


def test_a_failing_halt_loses_the_arm(rig):
    rig.raw.codes["StopControlAPI"] = [9999]
    with pytest.raises(ArmOperationError):
        rig.arm.stop()
    assert not rig.arm.poll(0.0).healthy


def test_home_on_a_vanished_arm_is_reported_at_the_next_poll(rig):
    """MoveHome never returns without an arm; the getter before it turns that into a prompt error."""
    rig.raw.codes["GetQuickStatus"] = [1015]
    rig.arm.home()
    rig.workers[-1].release()
    snapshot = rig.arm.poll(1.0)
    assert not snapshot.healthy and "1015" in snapshot.detail
    assert "MoveHome" not in rig.raw.names()


def test_a_garbage_pose_from_the_arm_loses_it_instead_of_crashing(rig):
    rig.arm.move_to((0.6, 0.0, 0.2), (1.0, 0.0, 0.0, 0.0), LIMITS)
    rig.raw.pose = [0.3, float("nan"), 0.5, 0.0, 0.0, 0.0]
    snapshot = rig.arm.poll(1.0)
    assert not snapshot.healthy and "non-finite" in snapshot.detail
    assert all(np.isfinite(snapshot.position_m)) and all(np.isfinite(snapshot.orientation_wxyz))
