"""The real daemon in a subprocess against the test's own Zenoh session on loopback (the test plays the tracker),
with the simulated arm at 4x time: goals, refusals, commands, a killed or frozen tracker, a restart mid-motion."""

from __future__ import annotations

import math
import signal
import time

import msgpack
import pytest
import zenoh
from test_daemon_support import (ROBOT_ID, DaemonProcess, TrackerProcess, TrackerSession, _wait_for, free_port,
                                  write_config)

from shared.keys import TrackerKeys
from shared.messages import ArmMode, CommandKind

pytestmark = pytest.mark.timeout(120)

HOME = (0.2128, -0.2566, 0.5069)
A = (0.30, -0.30, 0.40)
B = (0.15, -0.40, 0.45)
FAR = (-0.25, -0.45, 0.35)
CONFIG = """
[safety]
min_goal_interval_s = 0.1
"""


def near(p, q, tol_m=0.01) -> bool:
    return math.dist(p, q) <= tol_m


@pytest.fixture(scope="module")
def daemon(tmp_path_factory):
    directory = tmp_path_factory.mktemp("daemon")
    port = free_port()
    process = DaemonProcess(write_config(directory / "daemon.toml", port, CONFIG), directory / "daemon.log")
    with process:
        yield process, port
    assert process.proc.returncode == 0, process.log()


@pytest.fixture(scope="module")
def tracker(daemon):
    _, port = daemon
    with TrackerSession(port, "t1") as session:
        state = session.wait_state(lambda s: s.connected and s.tracker_alive)
        session.orientation = state.orientation_wxyz  # the home orientation: reachable everywhere used here
        yield session


def settle(tracker, position) -> None:
    """Move to ``position`` and wait for the arrival."""
    tracker.wait_standing()  # a goal is taken from a standing arm only
    start = len(tracker.states)
    payload = tracker.send_goal(position, tracker.orientation)
    sequence = _sequence_of(payload)
    tracker.wait_state(lambda s: s.goal_sequence == sequence and s.goal_reached and near(s.position_m, position),
                       after=start)
    tracker.wait_standing(after=start)  # "reached" is 1 cm out: the daemon takes the next goal once the arm stands


def _sequence_of(payload: bytes) -> int:
    return msgpack.unpackb(payload)["body"]["sequence"]


def test_goals_are_executed_and_arrival_is_reported(tracker):
    for position in (A, B):
        start = len(tracker.states)
        payload = tracker.send_goal(position, tracker.orientation)
        sequence = _sequence_of(payload)
        moving = tracker.wait_state(lambda s: s.goal_sequence == sequence, after=start)
        assert moving.mode is ArmMode.MOVING and not moving.goal_reached
        arrived = tracker.wait_state(lambda s: s.goal_sequence == sequence and s.goal_reached, after=start)
        assert arrived.mode is ArmMode.IDLE and near(arrived.position_m, position)
        tracker.wait_standing(after=start)


@pytest.mark.parametrize("position, check", [
    ((1.5, 0.0, 0.3), "workspace"),
    ((0.0, -0.85, 0.7), "reach"),
    ((0.3, -0.5, 0.01), "keep_out"),
])
def test_unsafe_goals_are_refused_with_their_reason_and_never_move_the_arm(tracker, position, check):
    count = len(tracker.refusals)
    payload = tracker.send_goal(position, tracker.orientation)
    refusal = tracker.wait_refusals(count + 1)[count]
    assert (refusal.check, refusal.sequence, refusal.tracker_id) == (check, _sequence_of(payload), "t1")
    assert refusal.reason and refusal.robot_id == "arm1"
    state, _ = tracker.status()
    assert state.last_refusal.startswith(check) and state.goal_sequence != refusal.sequence
    assert all(s.goal_sequence != refusal.sequence for s in tracker.states)


def _accepted(tracker, payload: bytes) -> None:
    """Wait until the daemon executes the goal ``payload``; a refusal of it fails at once, naming the reason."""
    sequence = _sequence_of(payload)

    def answered():
        tracker._drain()
        refused = [r for r in tracker.refusals if r.sequence == sequence]
        assert not refused, f"goal {sequence} refused: {refused[0].check}: {refused[0].reason}"
        return any(s.goal_sequence == sequence for s in tracker.states)

    _wait_for(answered, 10.0, f"goal {sequence} to be executed")


def test_malformed_payloads_and_replays_are_refused_and_counted(tracker):
    settle(tracker, A)
    _, before = tracker.status()
    replay = tracker.make_goal(B, tracker.orientation)
    tracker.put_goal(replay)
    _accepted(tracker, replay)
    bad = [(tracker.put_goal, b"\x93\x01\x02"),
           (tracker.put_command, b"not msgpack at all \xff"),
           (tracker.put_goal, msgpack.packb({"type": "goal_pose", "v": 9, "body": {}})),
           (tracker.put_goal, replay)]
    count = len(tracker.refusals)
    for i, (put, payload) in enumerate(bad, start=1):
        put(payload)  # one at a time: the daemon keeps only the newest sample per key and cycle
        tracker.wait_refusals(count + i)
    refusals = tracker.refusals[count:]
    assert [r.check for r in refusals] == ["decode", "decode", "decode", "sequence"]
    assert "goal: payload" in refusals[0].reason and refusals[1].reason.startswith("command: ")
    assert "unsupported version 9" in refusals[2].reason
    assert refusals[3].sequence == _sequence_of(replay) and "replays" in refusals[3].reason
    _, after = tracker.status()
    assert after["refusals"].get("decode", 0) - before["refusals"].get("decode", 0) == 3
    assert after["refusals"].get("sequence", 0) - before["refusals"].get("sequence", 0) == 1
    assert after["accepted_goals"] - before["accepted_goals"] == 1


def test_commands_gripper_home_and_stop(tracker):
    tracker.wait_standing(timeout_s=30)  # a gripper command during an earlier test's goal is refused (busy)
    tracker.send_command(CommandKind.GRIPPER_CLOSE)
    tracker.wait_state(lambda s: s.fingers == (6800.0, 6800.0, 6800.0))
    tracker.send_command(CommandKind.GRIPPER_OPEN)
    tracker.wait_state(lambda s: s.fingers == (0.0, 0.0, 0.0))
    start = len(tracker.states)
    tracker.send_command(CommandKind.HOME)
    tracker.wait_state(lambda s: s.mode is ArmMode.HOMING, after=start)
    home = tracker.wait_state(lambda s: s.mode is ArmMode.IDLE, after=start, timeout_s=30)
    assert near(home.position_m, HOME, 0.005)
    tracker.wait_standing()
    payload = tracker.send_goal(FAR, tracker.orientation)
    start = len(tracker.states)
    tracker.wait_state(lambda s: s.goal_sequence == _sequence_of(payload) and s.mode is ArmMode.MOVING)
    tracker.send_command(CommandKind.STOP)
    stopped = tracker.wait_state(lambda s: s.mode is ArmMode.STOPPED, after=start)
    assert stopped.detail.startswith("stop command") and not near(stopped.position_m, FAR, 0.05)
    time.sleep(0.3)  # the arm must stay where it braked, not resume
    still, _ = tracker.status()
    assert still.mode is ArmMode.STOPPED and near(still.position_m, stopped.position_m, 0.02)


def test_a_killed_tracker_stops_the_arm_at_the_loss_of_its_token(daemon, tracker):
    _, port = daemon
    settle(tracker, HOME)
    tokens = tracker.session.liveliness().declare_subscriber(TrackerKeys("tk", ROBOT_ID).alive,
                                                             zenoh.handlers.FifoChannel(16), history=True)
    victim = TrackerProcess(port, "tk")
    try:
        _wait_alive(tracker, "tk")
        start = len(tracker.states)  # goal_sequence 1 is in earlier states too (t1's first goal)
        payload = tracker.send_goal(FAR, tracker.orientation, tracker_id="tk", sequence=1)
        tracker.wait_state(lambda s: s.goal_sequence == _sequence_of(payload) and s.mode is ArmMode.MOVING,
                           after=start)
        before_kill = len(tracker.states)
        victim.signal(signal.SIGKILL)
        # The first state after the kill that is not the motion to FAR is the stop, and it names the lost tracker.
        stopped = tracker.wait_state(lambda s: s.mode is not ArmMode.MOVING, after=before_kill)
        kinds = _token_changes(tokens, until_kind=zenoh.SampleKind.DELETE)
    finally:
        tokens.undeclare()
        victim.close()
    assert kinds[-1] == zenoh.SampleKind.DELETE  # the kill is seen as the token's loss
    assert stopped.mode is ArmMode.STOPPED and stopped.detail == "tracker tk lost"
    assert stopped.goal_sequence == _sequence_of(payload) and not stopped.goal_reached
    assert not near(stopped.position_m, FAR, 0.05)  # stopped under way, not at the goal
    _, status = tracker.status()
    assert status["trackers_alive"] == ["t1"]


def _token_changes(subscriber, *, until_kind, timeout_s=10.0) -> list:
    """The kinds of the liveliness samples received, polled with a deadline until one of ``until_kind`` came."""
    kinds, deadline = [], time.monotonic() + timeout_s
    while until_kind not in kinds:
        assert time.monotonic() < deadline, f"no liveliness {until_kind} within {timeout_s} s (got {kinds})"
        while (sample := subscriber.try_recv()) is not None:
            kinds.append(sample.kind)
        time.sleep(0.01)
    return kinds


def test_a_frozen_tracker_stops_the_arm_when_its_lease_runs_out(daemon, tracker):
    _, port = daemon
    tokens = tracker.session.liveliness().declare_subscriber(TrackerKeys("tf", ROBOT_ID).alive,
                                                             zenoh.handlers.FifoChannel(16), history=True)
    victim = TrackerProcess(port, "tf")
    try:
        _wait_alive(tracker, "tf")
        victim.signal(signal.SIGSTOP)
        # Keep the arm busy with goals from the frozen tracker until the daemon notices (the Zenoh lease).
        sequence, targets, stopped = 0, [A, FAR], None
        start = len(tracker.states)
        deadline = time.monotonic() + 5.0
        while stopped is None and time.monotonic() < deadline:
            sequence += 1
            tracker.send_goal(targets[sequence % 2], tracker.orientation, tracker_id="tf", sequence=sequence)
            try:
                stopped = tracker.wait_state(lambda s: s.detail == "tracker tf lost", after=start, timeout_s=0.25)
            except TimeoutError:
                pass
        kinds = _token_changes(tokens, until_kind=zenoh.SampleKind.DELETE)
        frozen_not_gone = victim.proc.poll() is None
    finally:
        tokens.undeclare()
        victim.close()
    # The process never ended: its token went because its Zenoh lease ran out, and that stopped the arm.
    assert stopped is not None and frozen_not_gone and kinds[-1] == zenoh.SampleKind.DELETE
    assert stopped.mode is ArmMode.STOPPED
    assert any(s.mode is ArmMode.MOVING for s in tracker.states[start:])
    # Goals from the lost tracker are refused from then on.
    count = len(tracker.refusals)
    tracker.send_goal(A, tracker.orientation, tracker_id="tf", sequence=sequence + 1)
    assert tracker.wait_refusals(count + 1)[count].check == "tracker_alive"


def _wait_alive(tracker, tracker_id):
    deadline = time.monotonic() + 10.0
    while tracker_id not in tracker.status()[1]["trackers_alive"]:
        assert time.monotonic() < deadline, f"the daemon never saw tracker {tracker_id}"
        time.sleep(0.02)


def test_a_daemon_restarted_mid_motion_executes_no_stale_goal(tmp_path):
    port = free_port()
    config = write_config(tmp_path / "daemon.toml", port, CONFIG)
    first = DaemonProcess(config, tmp_path / "first.log").start()
    try:
        with TrackerSession(port, "t1") as tracker:
            orientation = tracker.wait_state(lambda s: s.connected and s.tracker_alive).orientation_wxyz
            stale = tracker.send_goal(FAR, orientation)
            tracker.wait_state(lambda s: s.goal_sequence == _sequence_of(stale) and s.mode is ArmMode.MOVING)
            first.kill()  # a crash mid-motion; systemd would restart it
    finally:
        first.kill()
    with DaemonProcess(config, tmp_path / "second.log") as second, TrackerSession(port, "t1") as tracker:
        tracker.wait_state(lambda s: s.connected and s.tracker_alive)
        tracker.put_goal(stale)  # the same goal again: a retrying tracker, or a replay
        refusal = tracker.wait_refusals(1)[0]
        assert refusal.check == "freshness" and refusal.sequence == _sequence_of(stale)
        state, status = tracker.status()
        assert status["accepted_goals"] == 0 and state.goal_sequence == -1
        assert all(s.mode is not ArmMode.MOVING and s.goal_sequence == -1 for s in tracker.states)
        assert near(state.position_m, HOME, 0.005)  # the simulated arm restarts at home and stayed there
    assert second.proc.returncode == 0
