"""``GoalPublisher`` against a real daemon process (SimArm) on a free loopback port: paced, re-stamped and
renumbered goals; what became of each (reached, refused); the same recording published twice; the arm states on the
recording's clock; no daemon → a clear error."""

from __future__ import annotations

import time
from dataclasses import replace

import pytest

from pupil_plugin.demo_cli import Daemon, daemon_config_text, free_loopback_port
from pupil_plugin.goal_publisher import GoalPublisher, PublishError
from pupil_plugin.replay_config import PublishSettings
from robot_daemon.config import config_from_text
from shared.messages import GoalMethod, GoalPose
from shared.transport import TransportConfig

T_START = 500.0  # recording start, Pupil time
OLD_UNIX_NS = 1_600_000_000_000_000_000  # a recording's goals are old: the publisher must re-stamp them


def settings(port: int, **changes) -> PublishSettings:
    transport = replace(TransportConfig.defaults("tracker"), connect=(f"tcp/127.0.0.1:{port}",))
    return PublishSettings(robot_id="demo", transport=transport, **{"connect_timeout_s": 15.0, **changes})


def goal(sequence: int, position=(0.3, -0.35, 0.21), orientation=(0.7071067811865476, 0.0, 0.7071067811865476, 0.0)):
    return GoalPose(sequence=sequence, t_unix_ns=OLD_UNIX_NS, position_m=position, orientation_wxyz=orientation,
                    method=GoalMethod.CLOSEST_MARKER, target_id="group:box", quality=0.5, tracker_id="t1")


@pytest.fixture(scope="module")
def daemon(tmp_path_factory):
    folder = tmp_path_factory.mktemp("daemon")
    port = free_loopback_port()
    (folder / "daemon.toml").write_text(daemon_config_text(port, time_scale=5.0), encoding="utf-8")
    process = Daemon(folder / "daemon.toml", folder / "daemon.log", port)
    yield process
    assert process.stop() == 0, process.log_tail()


def test_the_demo_daemon_config_is_a_valid_daemon_config():
    config = config_from_text(daemon_config_text(7788, time_scale=2.5))
    assert config.robot.robot_id == "demo" and config.robot.backend == "sim"
    assert config.zenoh.listen == ("tcp/127.0.0.1:7788",) and config.sim.time_scale == 2.5


def test_a_free_port_is_bindable():
    import socket

    port = free_loopback_port()
    with socket.socket() as s:
        s.bind(("127.0.0.1", port))


def test_goals_are_paced_restamped_and_followed_to_the_arm(daemon):
    with GoalPublisher(settings(daemon.port), tracker_id="t1", t_start_pupil_s=T_START) as publisher:
        started_ns, started_s = time.time_ns(), time.monotonic()
        publisher.start_clock()
        publisher.submit(goal(10), T_START + 0.5)  # due half a second after the start
        publisher.submit(goal(11, position=(0.3, -0.35, 2.5)), T_START + 1.5)  # outside the workspace
        publisher.submit(goal(11), T_START + 2.5)  # the pipeline's number again: sent with a number of its own
        assert publisher.wait_until_settled(30.0), publisher.deliveries
        reached, outside, repeated = publisher.deliveries
    assert reached.sent and reached.reached and not reached.refusal
    assert started_ns // 1_000_000 <= reached.sent_sequence < outside.sent_sequence < repeated.sent_sequence
    # Each left in the order decided, no earlier than its paced time, stamped when it left (not with its old stamp).
    for delivery, due_s in zip((reached, outside, repeated), (0.5, 1.5, 2.5)):
        assert delivery.t_sent_monotonic_s - started_s >= due_s and delivery.lateness_s >= 0.0
    assert started_ns <= reached.t_sent_unix_ns < outside.t_sent_unix_ns < repeated.t_sent_unix_ns
    assert abs(reached.reached_position_m[0] - 0.3) < 0.01 and reached.reach_time_s > 0
    assert outside.refusal.startswith("workspace") and not outside.reached
    assert repeated.reached and not repeated.refusal
    # Arm states arrive throughout and map onto the recording's clock from the start.
    assert len(publisher.arm_states) > 20
    first = publisher.pupil_s_from_unix_ns(publisher.arm_states[0].t_unix_ns)
    assert T_START - 1.0 < first < T_START + 1.0


def test_the_same_recording_published_twice_reaches_the_arm_both_times(daemon):
    # The pipeline numbers a recording's goals alike on every replay (their recorded Unix ms). Between the runs the
    # daemon stops the arm (the tracker's token went) and keeps reporting run 1's goal until it takes run 2's.
    runs = []
    for _ in range(2):
        with GoalPublisher(settings(daemon.port), tracker_id="twice", t_start_pupil_s=T_START) as publisher:
            publisher.start_clock()
            # Due after the daemon's minimum interval between goals (the previous test's may have just gone).
            publisher.submit(replace(goal(1_600_000_000_000), tracker_id="twice"), T_START + 0.6)
            assert publisher.wait_until_settled(30.0), publisher.deliveries
            runs.append(publisher.deliveries[0])
    first, second = runs
    assert first.reached and not first.refusal, first
    assert second.reached and not second.refusal and not second.stopped, second
    assert second.sent_sequence > first.sent_sequence


def test_speed_scales_the_pacing(daemon):
    # Two publishers whose clocks start together: at speed 4 a goal decided 2 s into the recording is due 0.5 s after
    # the start, so it leaves before one decided 1 s in at speed 1 (unscaled it would leave a second after that one).
    fast = GoalPublisher(settings(daemon.port, speed=4.0), tracker_id="t2", t_start_pupil_s=T_START)
    reference = GoalPublisher(settings(daemon.port), tracker_id="t2ref", t_start_pupil_s=T_START)
    with fast, reference:
        started_s = time.monotonic()
        fast.start_clock()
        reference.start_clock()
        fast.submit(replace(goal(1), tracker_id="t2"), T_START + 2.0)
        # Outside the workspace: refused, so the arm answers only the fast publisher's goal.
        reference.submit(replace(goal(1, position=(0.3, -0.35, 2.5)), tracker_id="t2ref"), T_START + 1.0)
        assert fast.wait_until_settled(30.0) and reference.wait_until_settled(30.0)
    (delivery,) = fast.deliveries
    (marker,) = reference.deliveries
    assert delivery.reached and marker.refusal and not marker.reached
    assert delivery.t_sent_monotonic_s - started_s >= 0.5  # never before its paced time
    assert delivery.t_sent_unix_ns < marker.t_sent_unix_ns


def test_no_daemon_is_a_clear_error():
    publisher = GoalPublisher(settings(free_loopback_port(), connect_timeout_s=1.0), tracker_id="t3",
                              t_start_pupil_s=T_START)
    with pytest.raises(PublishError, match="no ready daemon for robot 'demo'"):
        publisher.open()


def test_submit_refuses_what_is_not_a_goal():
    publisher = GoalPublisher(settings(free_loopback_port()), tracker_id="t4", t_start_pupil_s=T_START)
    with pytest.raises(ValueError, match="GoalPose"):
        publisher.submit({"position_m": (0, 0, 0)}, T_START)


def test_replay_publish_sends_the_recordings_goal_to_the_arm(daemon, tmp_path, capsys):
    from pupil_plugin.cli import main
    from test_replay import simulate

    rec = simulate(tmp_path / "gaze")
    config = tmp_path / "replay.toml"
    config.write_text(f'[pipeline]\nmode = "gaze_intersection"\ntracker_id = "cli"\n[publish]\nrobot_id = "demo"\n'
                      f'speed = 2.0\n[zenoh]\nconnect = ["tcp/127.0.0.1:{daemon.port}"]\n')
    code = main(["replay", str(rec), "--config", str(config), "--publish", "--out", str(tmp_path / "out"), "--quiet"])
    out = capsys.readouterr().out
    assert code == 0, out
    assert "(gaze): reached by the arm" in out
    tables = (tmp_path / "out" / "report" / "report.json").read_text()
    assert '"reached": true' in tables
