"""The plugin's Zenoh link against a stand-in daemon on loopback (a Zenoh peer listening on a free port)."""

from __future__ import annotations

import contextlib
import socket
import time

import pytest

zenoh = pytest.importorskip("zenoh")

from shared import codec  # noqa: E402
from shared.keys import CHANNEL_BY_NAME, TrackerKeys  # noqa: E402
from shared.messages import (  # noqa: E402
    ArmCommand,
    ArmMode,
    ArmState,
    CommandKind,
    EyeStatus,
    GoalMethod,
    GoalPose,
    GoalRefusal,
    HeadsetPose,
)
from shared.transport import TransportConfig, open_session, publisher_options  # noqa: E402
from pupil_plugin.zenoh_link import LinkStatus, ZenohLink  # noqa: E402

KEYS = TrackerKeys("t1", "arm1")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class FakeDaemon:
    """What the robot daemon declares, on a peer listening on loopback."""

    def __init__(self, port: int, *, alive: bool = True):
        self.session = open_session(TransportConfig(mode="peer", listen=(f"tcp/127.0.0.1:{port}",)))
        robot = KEYS.robot
        self.goals = self.session.declare_subscriber(robot.goal, zenoh.handlers.FifoChannel(64))
        self.commands = self.session.declare_subscriber(robot.command, zenoh.handlers.FifoChannel(64))
        self.eye = self.session.declare_subscriber(KEYS.eye_status, zenoh.handlers.FifoChannel(256))
        self.trackers = self.session.liveliness().declare_subscriber(robot.trackers_alive,
                                                                     zenoh.handlers.FifoChannel(64), history=True)
        self.state = self.session.declare_publisher(robot.state, **publisher_options(CHANNEL_BY_NAME["state"]))
        self.refusal = self.session.declare_publisher(robot.refusal, **publisher_options(CHANNEL_BY_NAME["refusal"]))
        self.token = self.session.liveliness().declare_token(robot.alive) if alive else None

    def recv(self, sub, message_type, timeout_s=5.0):
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            sample = sub.try_recv()
            if sample is not None:
                return codec.decode(sample.payload.to_bytes(), expected=message_type)
            time.sleep(0.005)
        return None

    def tracker_token_events(self, timeout_s=5.0, want=None):
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            sample = self.trackers.try_recv()
            if sample is not None and (want is None or (sample.kind == zenoh.SampleKind.PUT) == want):
                return str(sample.key_expr)
            time.sleep(0.005)
        return None

    def close(self):
        if self.token is not None:
            self.token.undeclare()
        for e in (self.goals, self.commands, self.eye, self.trackers, self.state, self.refusal):
            e.undeclare()
        self.session.close()


def arm_state(connected=True) -> ArmState:
    return ArmState(t_unix_ns=time.time_ns(), robot_id="arm1", backend="sim", mode=ArmMode.IDLE, connected=connected,
                    position_m=(0.1, -0.3, 0.4), orientation_wxyz=(1, 0, 0, 0), fingers=(0, 0, 0))


def goal(seq=1) -> GoalPose:
    return GoalPose(sequence=seq, t_unix_ns=time.time_ns(), position_m=(0.0, -0.5, 0.2),
                    orientation_wxyz=(0, 1, 0, 0), method=GoalMethod.CLOSEST_MARKER, target_id="marker:7",
                    quality=0.9, tracker_id="t1")


def link_for(port, **kwargs) -> ZenohLink:
    cfg = TransportConfig.from_dict({"connect": [f"tcp/127.0.0.1:{port}"]}, role="tracker")
    return ZenohLink(cfg, KEYS, retry_s=0.1, **kwargs)


@contextlib.contextmanager
def daemon_and_link(port, **kwargs):
    """A fake daemon and a started link to it, both closed afterwards."""
    daemon = FakeDaemon(port)
    link = link_for(port, **kwargs).start()
    try:
        yield daemon, link
    finally:
        link.close()
        daemon.close()


@pytest.fixture
def port():
    return free_port()


def test_goal_command_and_state_round_trip(port):
    daemon = FakeDaemon(port)
    link = link_for(port).start()
    try:
        assert link.wait_for(lambda s: s.daemon_alive, 10), link.status
        assert daemon.tracker_token_events(want=True) == KEYS.alive  # the deadman sees the tracker
        link.send_goal(goal(5))
        link.send_command(ArmCommand(sequence=6, t_unix_ns=time.time_ns(), kind=CommandKind.HOME, tracker_id="t1"))
        got = daemon.recv(daemon.goals, GoalPose)
        assert got.sequence == 5 and got.target_id == "marker:7" and got.position_m == (0.0, -0.5, 0.2)
        cmd = daemon.recv(daemon.commands, ArmCommand)
        assert cmd.kind is CommandKind.HOME and cmd.sequence == 6
        assert link.wait_for(lambda s: s.goals_sent == 1 and s.commands_sent == 1, 5)

        daemon.state.put(codec.encode(arm_state(connected=False)))
        assert link.wait_for(lambda s: s.arm_state is not None, 5)
        assert not link.status.arm_connected and "NOT connected" in link.status.summary()
        daemon.state.put(codec.encode(arm_state(connected=True)))
        assert link.wait_for(lambda s: s.arm_connected, 5), link.status.summary()

        refusal = GoalRefusal(t_unix_ns=time.time_ns(), robot_id="arm1", sequence=5, check="workspace",
                              reason="outside the box", tracker_id="t1")
        daemon.refusal.put(codec.encode(refusal))
        assert link.wait_for(lambda s: s.last_refusal == refusal, 5)
        daemon.refusal.put(b"\x00garbage")
        assert link.wait_for(lambda s: s.decode_errors == 1, 5)
    finally:
        link.close()
        daemon.close()
    assert not link.status.running and not link.status.connected


def test_daemon_liveliness_loss_is_seen_and_closing_withdraws_the_token(port):
    daemon = FakeDaemon(port)
    link = link_for(port).start()
    try:
        assert link.wait_for(lambda s: s.daemon_alive, 10)
        assert daemon.tracker_token_events(want=True) == KEYS.alive
        daemon.token.undeclare()
        daemon.token = None
        assert link.wait_for(lambda s: not s.daemon_alive, 5)
        assert "no robot daemon is alive" in link.status.summary()
        link.close()
        assert daemon.tracker_token_events(want=False) == KEYS.alive
    finally:
        link.close()
        daemon.close()


def test_a_host_loop_that_stops_ticking_withdraws_the_token_until_it_ticks_again(port):
    # The lease sees a frozen process only; a hung host loop keeps the session alive, so the link watches it.
    with daemon_and_link(port, host_silence_s=1.0) as (daemon, link):
        assert daemon.tracker_token_events(want=True) == KEYS.alive
        assert daemon.tracker_token_events(timeout_s=1.5, want=False) is None  # before the first tick: kept
        for _ in range(30):  # a loop that runs keeps it (ticks 0.05 s apart, far inside the 1 s)
            link.tick()
            assert daemon.tracker_token_events(timeout_s=0.05, want=False) is None
        # No tick any more: withdrawn, and the status says why.
        assert daemon.tracker_token_events(want=False) == KEYS.alive
        assert link.wait_for(lambda s: "stalled" in s.detail, 5), link.status
        link.tick()  # the loop runs again
        assert daemon.tracker_token_events(want=True) == KEYS.alive


def test_without_host_silence_the_token_needs_no_tick(port):
    with daemon_and_link(port) as (daemon, _link):
        assert daemon.tracker_token_events(want=True) == KEYS.alive
        assert daemon.tracker_token_events(timeout_s=0.6, want=False) is None
    with pytest.raises(ValueError, match="host_silence_s"):
        link_for(port, host_silence_s=0.0)


def test_no_daemon_reports_why_and_connects_once_it_starts(port):
    link = link_for(port).start()
    daemon = None
    try:
        assert link.wait_for(lambda s: "no robot daemon reachable" in s.detail, 10), link.status
        assert not link.status.connected and not link.status.daemon_alive
        daemon = FakeDaemon(port)
        assert link.wait_for(lambda s: s.daemon_alive, 10), link.status
    finally:
        link.close()
        if daemon is not None:
            daemon.close()


def test_eye_status_is_latest_wins_and_counted(port):
    daemon = FakeDaemon(port)
    link = link_for(port)  # not started: nothing drains the slot
    statuses = [EyeStatus(t_pupil_s=float(i), t_unix_ns=i, confidence=1.0, gaze_normal=(0, 0, 1),
                          eye_center_m=(0, 0, 0), is_closed=False, blink=False, double_blink=False,
                          is_fixating=False, dispersion=0.0, tracker_id="t1") for i in range(5)]
    for s in statuses:
        link.publish_eye_status(s)
    assert link.status.superseded == 4
    link.start()
    try:
        assert link.wait_for(lambda s: s.daemon_alive, 10)
        link.publish_eye_status(statuses[-1])
        got = daemon.recv(daemon.eye, EyeStatus)
        assert got.t_pupil_s == 4.0
    finally:
        link.close()
        daemon.close()


def test_wrong_message_types_are_refused():
    link = link_for(free_port())
    with pytest.raises(ValueError, match="GoalPose"):
        link.send_goal("not a goal")
    with pytest.raises(ValueError, match="HeadsetPose"):
        link.publish_headset_pose(goal())
    with pytest.raises(ValueError, match="ArmCommand"):
        link.send_command(HeadsetPose(t_pupil_s=0.0, t_unix_ns=0, valid=False, reason="x"))
    with pytest.raises(ValueError, match="TransportConfig"):
        ZenohLink({"connect": []}, KEYS)
    assert isinstance(link.status, LinkStatus) and not link.status.running
    link.close()  # never started: harmless
