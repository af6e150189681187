"""The daemon's control loop in-process (no Zenoh): intake, gating, faults, recovery, restarts.

The arm is a real ``SimArm`` wrapped to record every call, on an injected clock, so each test steps time itself.
The property tests check every goal that reached ``move_to`` against an oracle written here from the config's
numbers (not by calling the envelope), and feed the intake random and mutated bytes.
"""

from __future__ import annotations

import dataclasses
import math

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from robot_daemon.arm import ArmError, ArmInitError, ArmTimeout, MotionStatus
from robot_daemon.config import DaemonConfig, config_from_dict
from robot_daemon.safety_envelope import KeepOutBox, KeepOutCylinder
from robot_daemon.service import Controller, CycleInput, LivelinessEvent
from robot_daemon.sim_arm import SimArm
from shared.codec import encode
from shared.keys import RobotKeys
from shared.messages import ArmCommand, ArmMode, CommandKind, GoalPose

UNIX0_NS = 1_765_000_000_000_000_000
KEYS = RobotKeys("arm1")
TARGET = (0.30, -0.30, 0.40)  # reachable from home, clear of the table and the base


class Clock:
    def __init__(self, t_s: float = 100.0):
        self.t_s = t_s

    def __call__(self) -> float:
        return self.t_s

    def unix_ns(self) -> int:
        return UNIX0_NS + int(round(self.t_s * 1e9))


class RecordingArm:
    """A SimArm that records what the daemon asked of it, and where the arm was when it asked."""

    def __init__(self, arm: SimArm):
        self.arm = arm
        self.backend_name = arm.backend_name
        self.calls: list[tuple] = []
        self.position_m = None
        self.connect_error: ArmError | None = None

    def connect(self):
        self.calls.append(("connect",))
        if self.connect_error is not None:
            raise self.connect_error
        self.arm.connect()

    def close(self):
        self.calls.append(("close",))
        self.arm.close()

    def poll(self, t):
        snapshot = self.arm.poll(t)
        self.position_m = snapshot.position_m
        return snapshot

    def move_to(self, position_m, orientation_wxyz, limits):
        self.calls.append(("move_to", tuple(position_m), limits, self.position_m))
        self.arm.move_to(position_m, orientation_wxyz, limits)

    def stop(self):
        self.calls.append(("stop",))
        self.arm.stop()

    def home(self):
        self.calls.append(("home",))
        self.arm.home()

    def set_fingers(self, fingers):
        self.calls.append(("set_fingers", tuple(fingers)))
        self.arm.set_fingers(fingers)

    def names(self) -> list[str]:
        return [c[0] for c in self.calls]

    @property
    def moves(self) -> list[tuple]:
        return [c for c in self.calls if c[0] == "move_to"]


def make(config: DaemonConfig | None = None, **sections):
    config = config or config_from_dict(sections)
    clock = Clock()
    arm = RecordingArm(SimArm(clock=clock))
    controller = Controller(arm, config, clock_s=clock, clock_unix_ns=clock.unix_ns)
    return controller, arm, clock


def alive(tracker_id="t1", present=True) -> LivelinessEvent:
    return LivelinessEvent(KEYS.tracker_alive(tracker_id), present)


def goal(clock, sequence=1, position=TARGET, *, tracker="t1", age_s=0.0, orientation=(1.0, 0.0, 0.0, 0.0)):
    return encode(GoalPose(sequence=sequence, t_unix_ns=clock.unix_ns() - int(age_s * 1e9), position_m=position,
                           orientation_wxyz=orientation, method="gaze_intersection", target_id="gaze", quality=0.8,
                           tracker_id=tracker))


def command(clock, sequence, kind, *, tracker="t1"):
    return encode(ArmCommand(sequence=sequence, t_unix_ns=clock.unix_ns(), kind=kind, tracker_id=tracker))


def run(controller, clock, inputs=CycleInput(), *, dt_s=0.01):
    clock.t_s += dt_s
    return controller.cycle(inputs)


def started(**sections):
    """A controller whose arm is connected and whose tracker t1 is alive."""
    controller, arm, clock = make(**sections)
    out = run(controller, clock, CycleInput(liveliness=(alive(),)))
    assert out.ready and out.state.tracker_alive and out.state.mode is ArmMode.IDLE
    return controller, arm, clock


def standing(controller, clock):
    """Cycles until the arm has finished its motion (arrived or stopped short) and stands still."""
    until(controller, clock, lambda o: o.state.mode is not ArmMode.MOVING)
    for _ in range(20):
        run(controller, clock)


def until(controller, clock, predicate, *, max_cycles=2000, dt_s=0.01):
    for _ in range(max_cycles):
        out = run(controller, clock, dt_s=dt_s)
        if predicate(out):
            return out
    raise AssertionError(f"condition not reached; last state {out.state}")


# --- goals -------------------------------------------------------------------------------------------------


def test_a_goal_is_executed_and_its_arrival_reported():
    controller, arm, clock = started()
    home_orientation = arm.arm.poll(clock.t_s).orientation_wxyz
    out = run(controller, clock, CycleInput(goal=goal(clock, 1, orientation=home_orientation)))
    assert out.refusals == () and out.changed and out.state.mode is ArmMode.MOVING and out.state.goal_sequence == 1
    (move,) = arm.moves
    assert move[1] == TARGET and move[2].max_speed_m_s == pytest.approx(0.1)
    out = until(controller, clock, lambda o: o.state.goal_reached)
    assert out.state.mode is ArmMode.IDLE
    assert np.linalg.norm(np.subtract(out.state.position_m, TARGET)) <= 0.01
    assert controller.status()["accepted_goals"] == 1


def test_a_goal_accepted_after_an_arrival_is_not_reported_reached_in_its_own_cycle():
    controller, arm, clock = started()
    reachable = arm.arm.poll(clock.t_s).orientation_wxyz
    run(controller, clock, CycleInput(goal=goal(clock, 1, orientation=reachable)))
    until(controller, clock, lambda o: o.state.goal_reached)
    standing(controller, clock)
    clock.t_s += 1.0
    out = run(controller, clock, CycleInput(goal=goal(clock, 2, (0.25, -0.35, 0.45), orientation=reachable)))
    assert out.refusals == () and len(arm.moves) == 2
    assert out.state.goal_sequence == 2 and out.state.mode is ArmMode.MOVING and not out.state.goal_reached
    assert out.changed  # subscribers see goal 2 under way, not goal 1's arrival relabelled


@pytest.mark.parametrize("payload, field", [
    (b"", None),
    (b"\xc1", None),
    (msgpack.packb({"type": "goal_pose", "v": 2, "body": {}}), "v"),
    (msgpack.packb([1, 2, 3]), None),
])
def test_malformed_payloads_are_refused_as_decode_and_counted(payload, field):
    controller, arm, clock = started()
    out = run(controller, clock, CycleInput(goal=payload, commands=(payload,)))
    assert [r.check for r in out.refusals] == ["decode", "decode"]
    assert all(r.sequence == -1 and r.tracker_id == "unknown" and r.reason for r in out.refusals)
    assert out.refusals[0].reason.startswith("goal: ") and out.refusals[1].reason.startswith("command: ")
    if field:
        assert field in out.refusals[0].reason
    assert out.state.last_refusal.startswith("decode: command")
    assert controller.status()["refusals"] == {"decode": 2}
    assert "move_to" not in arm.names() and "stop" not in arm.names()


def test_a_goal_on_the_command_key_is_refused():
    controller, arm, clock = started()
    out = run(controller, clock, CycleInput(commands=(goal(clock, 1),)))
    (refusal,) = out.refusals
    assert refusal.check == "decode" and "expected arm_command, got goal_pose" in refusal.reason


def test_replays_are_refused_by_sequence():
    controller, arm, clock = started(safety={"min_goal_interval_s": 0.0})
    first = goal(clock, 7)
    assert run(controller, clock, CycleInput(goal=first)).refusals == ()
    standing(controller, clock)  # the goal is judged, not "busy"
    first = goal(clock, 7)  # the same sequence, fresh again
    out = run(controller, clock, CycleInput(goal=first))
    assert [(r.check, r.sequence, r.tracker_id) for r in out.refusals] == [("sequence", 7, "t1")]
    out = run(controller, clock, CycleInput(goal=goal(clock, 6)))
    assert out.refusals[0].check == "sequence"
    assert len(arm.moves) == 1 and controller.status()["refusals"] == {"sequence": 2}


@pytest.mark.parametrize("position, check", [
    ((1.5, 0.0, 0.3), "workspace"),
    ((0.0, -0.85, 0.7), "reach"),
    ((0.3, -0.5, 0.01), "keep_out"),
    ((-0.2, 0.25, 0.1), "path"),  # straight through the base column from home
])
def test_unsafe_goals_are_refused_with_the_envelope_check(position, check):
    controller, arm, clock = started()
    out = run(controller, clock, CycleInput(goal=goal(clock, 1, position)))
    assert [r.check for r in out.refusals] == [check] and out.refusals[0].reason
    assert out.state.last_refusal.startswith(check) and arm.moves == []


def test_stale_and_future_goals_are_refused():
    controller, arm, clock = started()
    out = run(controller, clock, CycleInput(goal=goal(clock, 1, age_s=0.6)))
    assert out.refusals[0].check == "freshness" and "old" in out.refusals[0].reason
    out = run(controller, clock, CycleInput(goal=goal(clock, 2, age_s=-1.0)))
    assert out.refusals[0].check == "freshness" and "future" in out.refusals[0].reason
    assert arm.moves == []


def test_no_goal_without_a_live_tracker_and_loss_stops_the_arm():
    controller, arm, clock = make()
    run(controller, clock)
    out = run(controller, clock, CycleInput(goal=goal(clock, 1)))
    assert out.ready and out.refusals[0].check == "tracker_alive" and "none" in out.refusals[0].reason
    run(controller, clock, CycleInput(liveliness=(alive(),)))
    out = run(controller, clock, CycleInput(goal=goal(clock, 2, tracker="t9")))
    assert out.refusals[0].check == "tracker_alive" and "'t9'" in out.refusals[0].reason
    out = run(controller, clock, CycleInput(goal=goal(clock, 3)))
    assert out.refusals == () and out.state.mode is ArmMode.MOVING
    out = run(controller, clock, CycleInput(liveliness=(alive(present=False),)))
    assert arm.names()[-1] == "stop"
    assert out.state.mode is ArmMode.STOPPED and out.state.detail == "tracker t1 lost" and not out.state.tracker_alive
    out = run(controller, clock, CycleInput(goal=goal(clock, 4)))
    assert out.refusals[0].check == "tracker_alive" and len(arm.moves) == 1


def test_allowed_trackers_only():
    controller, arm, clock = make(tracker={"allowed": ["t1"]})
    out = run(controller, clock, CycleInput(liveliness=(alive("intruder"),)))
    assert not out.state.tracker_alive  # its token does not count
    out = run(controller, clock, CycleInput(goal=goal(clock, 1, tracker="intruder")))
    assert out.refusals[0].check == "tracker" and "not allowed" in out.refusals[0].reason
    out = run(controller, clock, CycleInput(liveliness=(alive("intruder", False),)))
    assert "stop" not in arm.names()


def test_a_command_from_a_tracker_outside_the_allowed_list_is_refused_and_never_moves_the_arm():
    controller, arm, clock = started(tracker={"allowed": ["t1"]})  # t1 is alive: only the allow-list refuses
    out = run(controller, clock, CycleInput(commands=(command(clock, 1, CommandKind.HOME, tracker="intruder"),)))
    assert [(r.check, r.tracker_id) for r in out.refusals] == [("tracker", "intruder")]
    assert "not allowed" in out.refusals[0].reason
    assert arm.names() == ["connect"] and out.state.mode is ArmMode.IDLE
    assert controller.status()["accepted_commands"] == 0


def test_losing_one_of_two_trackers():
    for stop_on_any_loss, stops in ((True, True), (False, False)):
        controller, arm, clock = make(tracker={"stop_on_any_loss": stop_on_any_loss})
        run(controller, clock, CycleInput(liveliness=(alive("t1"), alive("t2"))))
        out = run(controller, clock, CycleInput(liveliness=(alive("t2", False),)))
        assert ("stop" in arm.names()) is stops and out.state.tracker_alive
        out = run(controller, clock, CycleInput(liveliness=(alive("t1", False),)))
        assert "stop" in arm.names() and not out.state.tracker_alive


# --- commands -----------------------------------------------------------------------------------------------


def test_commands_stop_home_and_gripper():
    controller, arm, clock = started()
    run(controller, clock, CycleInput(goal=goal(clock, 1)))
    out = run(controller, clock, CycleInput(commands=(command(clock, 1, CommandKind.STOP),)))
    assert out.refusals == () and arm.names()[-1] == "stop"
    assert out.state.mode is ArmMode.STOPPED and out.state.detail == "stop command 1 from t1"
    run(controller, clock, CycleInput(commands=(command(clock, 2, CommandKind.GRIPPER_CLOSE),)))
    assert arm.calls[-1] == ("set_fingers", (6800.0, 6800.0, 6800.0))
    out = until(controller, clock, lambda o: o.state.fingers == (6800.0,) * 3)
    run(controller, clock, CycleInput(commands=(command(clock, 3, CommandKind.GRIPPER_OPEN),)))
    assert arm.calls[-1] == ("set_fingers", (0.0, 0.0, 0.0))
    out = run(controller, clock, CycleInput(commands=(command(clock, 4, CommandKind.HOME),)))
    assert arm.names()[-1] == "home" and out.state.mode is ArmMode.HOMING
    out = until(controller, clock, lambda o: o.state.mode is ArmMode.IDLE, dt_s=0.05)
    home = arm.arm.model.home_q_rad
    assert np.allclose(arm.arm.poll(clock.t_s).joint_angles_rad, home, atol=1e-6)
    assert controller.status()["accepted_commands"] == 4


def test_a_gripper_command_while_the_arm_moves_to_a_goal_is_refused_busy():
    # On the Jaco² a finger command replaces the trajectory FIFO with one point where the arm is: the arm would halt
    # mid-goal for the fingers.
    controller, arm, clock = started(safety={"min_command_interval_s": 0.0})
    run(controller, clock, CycleInput(goal=goal(clock, 1)))
    out = run(controller, clock, CycleInput(commands=(command(clock, 1, CommandKind.GRIPPER_CLOSE),)))
    assert out.state.mode is ArmMode.MOVING
    assert [r.check for r in out.refusals] == ["busy"] and "moving to a goal" in out.refusals[0].reason
    assert "set_fingers" not in arm.names()
    until(controller, clock, lambda o: o.state.mode is not ArmMode.MOVING)  # arrived or stopped short: standing
    out = run(controller, clock, CycleInput(commands=(command(clock, 1, CommandKind.GRIPPER_CLOSE),)))
    assert out.refusals == () and arm.calls[-1] == ("set_fingers", (6800.0, 6800.0, 6800.0))


def test_a_stop_needs_no_live_tracker_but_home_does():
    controller, arm, clock = make()
    run(controller, clock)
    out = run(controller, clock, CycleInput(commands=(command(clock, 1, CommandKind.HOME),)))
    assert out.refusals[0].check == "tracker_alive"
    out = run(controller, clock, CycleInput(commands=(command(clock, 2, CommandKind.STOP),)))
    assert out.refusals == () and arm.names()[-1] == "stop"


def test_a_stop_in_the_same_cycle_as_a_goal_wins():
    controller, arm, clock = started()
    out = run(controller, clock, CycleInput(goal=goal(clock, 1), commands=(command(clock, 1, CommandKind.STOP),)))
    assert arm.names()[-2:] == ["move_to", "stop"] and out.state.mode is ArmMode.STOPPED


def test_every_command_of_a_cycle_is_handled_in_order_and_a_stop_is_never_lost():
    controller, arm, clock = started(safety={"min_command_interval_s": 0.0})
    run(controller, clock, CycleInput(goal=goal(clock, 1)))
    out = run(controller, clock, CycleInput(commands=(command(clock, 1, CommandKind.STOP),
                                                      command(clock, 2, CommandKind.GRIPPER_CLOSE))))
    assert out.refusals == () and arm.names()[-2:] == ["stop", "set_fingers"]
    out = run(controller, clock, CycleInput(commands=(command(clock, 3, CommandKind.GRIPPER_OPEN),
                                                      command(clock, 4, CommandKind.STOP))))
    assert out.refusals == () and arm.names()[-2:] == ["set_fingers", "stop"]
    assert out.state.mode is ArmMode.STOPPED and controller.status()["accepted_commands"] == 4


def test_a_goal_while_the_arm_moves_is_refused_busy_and_taken_once_it_stands():
    controller, arm, clock = started(safety={"min_goal_interval_s": 0.0})
    run(controller, clock, CycleInput(goal=goal(clock, 1)))
    out = run(controller, clock, CycleInput(goal=goal(clock, 2, (0.35, -0.25, 0.35))))
    assert [(r.check, r.sequence) for r in out.refusals] == [("busy", 2)] and len(arm.moves) == 1
    assert "moving" in out.refusals[0].reason and out.state.goal_sequence == 1
    out = run(controller, clock, CycleInput(goal=goal(clock, 1)))  # judged first: a replay is a replay
    assert [r.check for r in out.refusals] == ["sequence"]
    standing(controller, clock)
    assert run(controller, clock, CycleInput(goal=goal(clock, 3, (0.35, -0.25, 0.35)))).refusals == ()
    assert len(arm.moves) == 2 and controller.status()["refusals"] == {"busy": 1, "sequence": 1}


def test_a_goal_refused_busy_uses_up_neither_its_sequence_nor_the_rate_interval():
    controller, arm, clock = started()  # min_goal_interval_s 0.5 (the default)
    reachable = arm.arm.poll(clock.t_s).orientation_wxyz
    targets = [(0.25, -0.35, 0.45), (0.30, -0.30, 0.40)]  # 8.7 cm apart: each move takes longer than 0.5 s
    run(controller, clock, CycleInput(goal=goal(clock, 1, orientation=reachable)))
    for busy_sequence, retry_sequence, target in ((2, 2, targets[0]), (3, 4, targets[1])):
        until(controller, clock, lambda o: o.state.goal_reached)
        out = run(controller, clock, CycleInput(goal=goal(clock, busy_sequence, target, orientation=reachable)))
        assert [r.check for r in out.refusals] == ["busy"]
        busy_at_s = clock.t_s
        standing(controller, clock)
        assert clock.t_s - busy_at_s < 0.5  # had the busy goal counted as accepted, the rate limit would refuse
        out = run(controller, clock, CycleInput(goal=goal(clock, retry_sequence, target, orientation=reachable)))
        assert out.refusals == () and out.state.goal_sequence == retry_sequence and arm.moves[-1][1] == target
    assert controller.status()["refusals"] == {"busy": 2} and controller.status()["accepted_goals"] == 3


def test_a_goal_while_the_arm_still_brakes_after_a_stop_is_refused_busy():
    controller, arm, clock = started(safety={"min_goal_interval_s": 0.0})
    run(controller, clock, CycleInput(goal=goal(clock, 1, (0.45, -0.1, 0.3))))
    until(controller, clock, lambda o: math.dist(o.state.position_m, arm.calls[-1][3]) > 0.02)  # under way
    out = run(controller, clock, CycleInput(commands=(command(clock, 1, CommandKind.STOP),)))
    assert out.state.mode is ArmMode.STOPPED
    for _ in range(10):  # the simulated arm brakes at its acceleration limit: not standing within 0.1 s
        run(controller, clock)
    out = run(controller, clock, CycleInput(goal=goal(clock, 2)))
    assert [r.check for r in out.refusals] == ["busy"] and "still moving" in out.refusals[0].reason
    standing(controller, clock)
    assert run(controller, clock, CycleInput(goal=goal(clock, 3))).refusals == () and len(arm.moves) == 2


def test_a_goal_in_the_cycle_the_arm_reports_arrival_waits_until_it_stands():
    # "Reached" is within 1 cm of the goal: the arm may still be at full speed, and a path from there bends.
    controller, arm, clock = started(safety={"min_goal_interval_s": 0.0})
    reachable = arm.arm.poll(clock.t_s).orientation_wxyz  # the home orientation: no joint limit on the way
    run(controller, clock, CycleInput(goal=goal(clock, 1, orientation=reachable)))
    until(controller, clock, lambda o: o.state.goal_reached)
    out = run(controller, clock, CycleInput(goal=goal(clock, 2, (0.30, -0.10, 0.40), orientation=reachable)))
    assert [r.check for r in out.refusals] == ["busy"] and "after it arrived" in out.refusals[0].reason
    standing(controller, clock)
    assert run(controller, clock, CycleInput(goal=goal(clock, 3, (0.30, -0.10, 0.40), orientation=reachable))
               ).refusals == ()


def test_while_homing_goals_and_gripper_commands_are_busy_but_a_stop_is_not():
    controller, arm, clock = started(safety={"min_command_interval_s": 0.0, "min_goal_interval_s": 0.0})
    run(controller, clock, CycleInput(goal=goal(clock, 1)))
    standing(controller, clock)
    out = run(controller, clock, CycleInput(commands=(command(clock, 1, CommandKind.HOME),)))
    assert out.state.mode is ArmMode.HOMING
    out = run(controller, clock, CycleInput(goal=goal(clock, 2), commands=(command(clock, 2, CommandKind.GRIPPER_OPEN),)))
    assert [r.check for r in out.refusals] == ["busy", "busy"] and "homing" in out.refusals[1].reason
    assert arm.names()[-1] == "home"
    out = run(controller, clock, CycleInput(commands=(command(clock, 3, CommandKind.STOP),)))
    assert out.refusals == () and arm.names()[-1] == "stop" and out.state.mode is ArmMode.STOPPED


# --- faults and recovery --------------------------------------------------------------------------------------


def test_link_loss_faults_stops_refuses_and_recovers_with_backoff():
    controller, arm, clock = started(robot={"reconnect_initial_s": 0.5, "reconnect_max_s": 2.0})
    run(controller, clock, CycleInput(goal=goal(clock, 1)))
    arm.arm.inject_fault("usb")
    out = run(controller, clock)
    assert out.state.mode is ArmMode.FAULT and not out.ready and not out.state.connected
    assert "unhealthy" in out.state.detail and "USB" in out.state.detail
    assert arm.names()[-1] == "stop"
    out = run(controller, clock, CycleInput(goal=goal(clock, 2), commands=(command(clock, 1, CommandKind.HOME),)))
    assert [r.check for r in out.refusals] == ["not_ready", "not_ready"] and len(arm.moves) == 1
    # Retries 0.5 s, then 1 s, then 2 s (capped) apart while the link stays down.
    connects = []
    for _ in range(700):
        before = arm.names().count("connect")
        run(controller, clock)
        if arm.names().count("connect") > before:
            connects.append(clock.t_s)
    gaps = np.diff(connects)
    assert len(connects) >= 3 and gaps[0] == pytest.approx(1.0, abs=0.02) and gaps[-1] == pytest.approx(2.0, abs=0.02)
    assert controller.status()["faults"] == 1
    arm.arm.inject_fault(None)
    out = until(controller, clock, lambda o: o.ready, max_cycles=300)
    # As on the Jaco² (a fresh worker erases the FIFO): standing, idle, and the detail says why.
    assert out.state.mode is ArmMode.IDLE and out.state.detail == "recovered from a fault"
    assert not out.state.goal_reached
    assert run(controller, clock, CycleInput(goal=goal(clock, 3))).refusals == ()
    assert arm.moves[-1][1] == TARGET


def test_a_timing_out_arm_faults_and_recovers():
    controller, arm, clock = started()
    arm.arm.inject_fault("timeout")
    out = run(controller, clock)
    assert out.state.mode is ArmMode.FAULT
    assert "ArmTimeout" in out.state.detail and "stop failed too" in out.state.detail
    arm.arm.inject_fault(None)
    out = until(controller, clock, lambda o: o.ready, max_cycles=200)
    assert out.state.connected


def test_samples_waiting_while_the_arm_connects_are_never_acted_on():
    controller, arm, clock = make()
    arm.connect_error = ArmInitError("no arm yet")
    out = run(controller, clock, CycleInput(liveliness=(alive(),)))
    assert out.state.mode is ArmMode.DISCONNECTED and "connect failed" in out.state.detail and not out.ready
    arm.connect_error = None
    clock.t_s += 1.0
    # The goal and the home command were received while the arm was not ready; this cycle connects it.
    out = run(controller, clock, CycleInput(goal=goal(clock, 1), commands=(command(clock, 1, CommandKind.HOME),)))
    assert out.ready and [r.check for r in out.refusals] == ["not_ready", "not_ready"]
    assert "before the arm was ready" in out.refusals[0].reason
    assert "move_to" not in arm.names() and "home" not in arm.names()
    assert run(controller, clock, CycleInput(goal=goal(clock, 2))).refusals == ()


def test_a_goal_from_before_a_restart_is_never_executed_after_it():
    controller, arm, clock = started()
    old = goal(clock, 5)  # decided just before the daemon crashed, never taken
    # The daemon restarts (a new controller: fresh sequence state) 0.2 s later: the goal is still well inside
    # its 500 ms age limit, so only "decided before the arm became ready" can refuse it.
    clock.t_s += 0.2
    restarted = Controller(arm, config_from_dict({}), clock_s=clock, clock_unix_ns=clock.unix_ns)
    run(restarted, clock, CycleInput(liveliness=(alive(),)))
    out = run(restarted, clock, CycleInput(goal=old))
    assert [(r.check, r.sequence) for r in out.refusals] == [("freshness", 5)]
    assert "before the arm became ready" in out.refusals[0].reason and arm.moves == []
    assert run(restarted, clock, CycleInput(goal=goal(clock, 5))).refusals == ()  # the same goal decided now
    assert len(arm.moves) == 1


def test_stop_and_close():
    controller, arm, clock = started()
    controller.stop_and_close("daemon stopped")
    assert arm.names()[-2:] == ["stop", "close"]
    assert controller.state().mode is ArmMode.DISCONNECTED and not controller.ready


def test_status_is_json_and_counts():
    import json

    controller, arm, clock = started()
    run(controller, clock, CycleInput(goal=b"junk"))
    status = json.loads(json.dumps(controller.status()))
    assert status["mode"] == "idle" and status["ready"] and status["trackers_alive"] == ["t1"]
    assert status["refusals"] == {"decode": 1} and status["backend"] == "sim"


# --- properties --------------------------------------------------------------------------------------------------


def _inside(volume, p) -> bool:
    if isinstance(volume, KeepOutBox):
        return all(lo <= x <= hi for lo, x, hi in zip(volume.min_m, p, volume.max_m))
    assert isinstance(volume, KeepOutCylinder)
    radial = math.hypot(p[0] - volume.center_xy_m[0], p[1] - volume.center_xy_m[1])
    return radial <= volume.radius_m and volume.z_min_m <= p[2] <= volume.z_max_m


def _assert_inside_envelope(config: DaemonConfig, move):
    _, target, limits, start = move
    safety = config.safety
    assert all(lo <= x <= hi for lo, x, hi in zip(safety.workspace_min_m, target, safety.workspace_max_m)), target
    assert safety.min_reach_m <= math.dist(target, safety.shoulder_m) <= safety.reach_m, target
    assert not any(_inside(v, target) for v in safety.keep_out), target
    assert limits.max_speed_m_s <= min(safety.max_speed_m_s, 0.2)
    assert limits.max_angular_speed_rad_s <= min(safety.max_angular_speed_rad_s, 1.07)
    # The straight path from where the arm was may leave a volume it starts in, but never enter one.
    entered, started_inside = False, True
    for s in np.linspace(0.0, 1.0, 400):
        p = np.add(start, s * np.subtract(target, start))
        inside = any(_inside(v, p) for v in safety.keep_out)
        started_inside = started_inside and inside
        entered = entered or (inside and not started_inside)
    assert not entered, (start, target)


coordinate = st.floats(-1.2, 1.2, allow_nan=False)
wide_positions = st.tuples(coordinate, coordinate, st.floats(-0.2, 1.3, allow_nan=False))
# Half the goals near the arm's real working volume, so that many pass and the oracle sees real moves.
plausible_positions = st.tuples(st.floats(-0.6, 0.6), st.floats(-0.7, 0.5), st.floats(0.0, 0.9))
goal_specs = st.lists(st.tuples(
    st.one_of(plausible_positions, wide_positions),
    st.integers(-2, 3),  # sequence step: replays and reversals included
    st.one_of(st.floats(0.0, 0.1), st.floats(-0.3, 0.9)),  # age in s: stale and future goals included
    st.sampled_from(["t1", "t1", "t1", "t2"]),  # t2 never declared a token
    st.floats(0.0, 0.4),  # time to the next cycle
), min_size=1, max_size=8)


@settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(goal_specs)
def test_nothing_outside_the_envelope_ever_reaches_the_arm(specs):
    config = config_from_dict({"safety": {"min_goal_interval_s": 0.2}})
    controller, arm, clock = make(config)
    run(controller, clock, CycleInput(liveliness=(alive(),)))
    sequence, accepted_at, accepted_sequences, sent = 10, [], [], 0
    for position, step, age_s, tracker, dt_s in specs:
        sequence += step
        if sequence < 0:
            continue
        sent += 1
        before = len(arm.moves)
        out = run(controller, clock, CycleInput(goal=goal(clock, sequence, position, tracker=tracker, age_s=age_s)),
                  dt_s=dt_s)
        if len(arm.moves) > before:
            assert out.refusals == ()
            _assert_inside_envelope(config, arm.moves[-1])
            assert tracker == "t1" and -0.1 <= age_s + dt_s <= 0.5  # the cycle ran dt_s after the goal was made
            assert all(sequence > s for s in accepted_sequences)
            assert not accepted_at or clock.t_s - accepted_at[-1] >= 0.2
            accepted_at.append(clock.t_s)
            accepted_sequences.append(sequence)
        else:
            assert len(out.refusals) == 1 and out.refusals[0].reason
    counts = controller.status()
    assert counts["accepted_goals"] + sum(counts["refusals"].values()) == sent


def _valid_goal_bytes(sequence: int) -> bytes:
    return encode(GoalPose(sequence=sequence, t_unix_ns=UNIX0_NS, position_m=TARGET,
                           orientation_wxyz=(1.0, 0.0, 0.0, 0.0), method="gaze_intersection", target_id="gaze",
                           quality=0.5, tracker_id="t1"))


def _mutate(data: bytes, edits) -> bytes:
    buffer = bytearray(data)
    for position, value in edits:
        if buffer:
            buffer[position % len(buffer)] = value
    return bytes(buffer)


msgpack_values = st.recursive(
    st.none() | st.booleans() | st.integers(-2**63, 2**64 - 1) | st.floats() | st.text(max_size=20)
    | st.binary(max_size=20),
    lambda children: st.lists(children, max_size=10) | st.dictionaries(st.text(max_size=10), children, max_size=10),
    max_leaves=30)
hostile = st.one_of(
    st.binary(max_size=300),
    msgpack_values.map(lambda v: msgpack.packb(v, use_bin_type=True)),
    st.tuples(st.integers(0, 10**6), st.lists(st.tuples(st.integers(0, 400), st.integers(0, 255)), min_size=1,
                                              max_size=6)).map(lambda t: _mutate(_valid_goal_bytes(t[0]), t[1])),
    st.builds(lambda body: msgpack.packb({"type": "goal_pose", "v": 1, "body": body}),
              st.dictionaries(st.sampled_from(["sequence", "t_unix_ns", "position_m", "orientation_wxyz", "x"]),
                              msgpack_values, max_size=6)),
)


@settings(max_examples=300, deadline=None)
@given(st.lists(hostile, min_size=1, max_size=4))
def test_hostile_intake_never_crashes_never_moves_and_counts_every_refusal(payloads):
    controller, arm, clock = started()
    calls_before = list(arm.calls)
    for payload in payloads:
        out = run(controller, clock, CycleInput(goal=payload, commands=(payload,)))
        assert len(out.refusals) == 2 and all(r.check and r.reason for r in out.refusals)
        assert out.state.mode is ArmMode.IDLE
    assert arm.calls == calls_before  # not one arm command
    assert sum(controller.status()["refusals"].values()) == 2 * len(payloads)


def test_controller_config_is_the_default_when_empty():
    assert dataclasses.replace(config_from_dict({}), source="x") == dataclasses.replace(DaemonConfig(), source="x")
