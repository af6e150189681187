"""A Zenoh router killed and restarted on the same port, every other process a client of it (topology (b) of
``shared.transport``; a Python session in ``router`` mode is a real router, reference zenoh.md §2).

1. A tracker client and a daemon-like client: the tracker's liveliness token goes DELETE at the daemon side the
   moment the router dies and PUT again once both clients have reconnected by themselves; a goal published after
   the restart arrives, one published while the router was down never does (nothing is queued for later).
2. The real daemon (``python -m robot_daemon.main``, simulated arm) as a client of the router: it stops the arm
   mid-motion when the router dies (the tracker's token is gone), never executes the goal sent while the router
   was down, and accepts and executes goals again after the restart.
"""

from __future__ import annotations

import math
import signal
import subprocess
import sys
import time

import msgpack
import pytest
import zenoh
from test_daemon_support import REPO, DaemonProcess, TrackerSession, _wait_for, free_port, write_config

from shared.keys import CHANNEL_BY_NAME, TrackerKeys
from shared.messages import ArmMode
from shared.transport import TransportConfig, open_session, publisher_options

pytestmark = pytest.mark.timeout(90)

_ROUTER_SCRIPT = """
import sys, time
from shared.transport import TransportConfig, open_session
with open_session(TransportConfig(mode="router", listen=(sys.argv[1],))):
    print("ready", flush=True)
    time.sleep(600)
"""
RECONNECT_TIMEOUT_S = 15.0  # Zenoh's connect retry backs off 1 s → 2 s → 4 s; the router is down about 1 s


class Router:
    """A Python Zenoh router on ``tcp/127.0.0.1:<port>`` in a child process; ``kill`` is a crash (SIGKILL)."""

    def __init__(self, port: int):
        self.port = port
        self.endpoint = f"tcp/127.0.0.1:{port}"
        self.proc: subprocess.Popen | None = None
        self.starts = 0

    def start(self) -> Router:
        self.proc = subprocess.Popen([sys.executable, "-c", _ROUTER_SCRIPT, self.endpoint], cwd=REPO,
                                     stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        if self.proc.stdout.readline().strip() != "ready":
            self.proc.wait(timeout=10)
            raise RuntimeError(f"the router did not start (exit {self.proc.returncode}): {self.proc.stderr.read()}")
        self.starts += 1
        return self

    def kill(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGKILL)
        if self.proc is not None:
            self.proc.wait(timeout=10)
            self.proc.stdout.close()
            self.proc.stderr.close()

    def __enter__(self) -> Router:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.kill()


def client_config(router: Router, **changes) -> TransportConfig:
    return TransportConfig(mode="client", listen=(), connect=(router.endpoint,), **changes)


def next_sample(channel, timeout_s: float, what: str):
    return _wait_for(channel.try_recv, timeout_s, what, poll_s=0.005)


def test_clients_reconnect_by_themselves_and_liveliness_follows_the_router(tmp_path):
    keys = TrackerKeys("t1", "arm1")
    with Router(free_port()) as router:
        tracker = open_session(client_config(router, lease_ms=1000))
        daemon = open_session(client_config(router))
        try:
            goal_pub = tracker.declare_publisher(keys.goal, **publisher_options(CHANNEL_BY_NAME["goal"]))
            token = tracker.liveliness().declare_token(keys.alive)  # undeclared when dropped: keep it
            goals = daemon.declare_subscriber(keys.robot.goal, zenoh.handlers.FifoChannel(1000))
            alive = daemon.liveliness().declare_subscriber(keys.robot.trackers_alive, zenoh.handlers.FifoChannel(100),
                                                           history=True)
            first = next_sample(alive, 10, "the tracker's token")
            assert first.kind == zenoh.SampleKind.PUT and str(first.key_expr) == keys.alive
            _wait_for(lambda: goal_pub.matching_status.matching, 10, "the goal subscriber to be matched")
            goal_pub.put(b"before")
            assert next_sample(goals, 5, "the goal before the restart").payload.to_bytes() == b"before"

            router.kill()
            gone = next_sample(alive, 5, "the token's DELETE")
            assert gone.kind == zenoh.SampleKind.DELETE and str(gone.key_expr) == keys.alive
            goal_pub.put(b"while down")  # no route: dropped, must not turn up after the restart

            router.start()
            back = next_sample(alive, RECONNECT_TIMEOUT_S, "the token's PUT after the restart")
            assert back.kind == zenoh.SampleKind.PUT and str(back.key_expr) == keys.alive
            _wait_for(lambda: goal_pub.matching_status.matching, 10, "the goal subscriber to be matched again")
            goal_pub.put(b"after")
            assert next_sample(goals, 5, "the goal after the restart").payload.to_bytes() == b"after"
            time.sleep(0.2)  # anything else in flight would have arrived by now
            assert goals.try_recv() is None and alive.try_recv() is None
            assert router.starts == 2
            token.undeclare()
        finally:
            tracker.close()
            daemon.close()


FAR = (-0.25, -0.45, 0.35)  # ~0.53 m from home: 2.6 s of motion at 0.05 m/s and 4x simulated time
A = (0.30, -0.30, 0.40)
B = (0.15, -0.40, 0.45)
DAEMON_EXTRA = """
[safety]
min_goal_interval_s = 0.1
max_speed_m_s = 0.05
"""


def sequence_of(payload: bytes) -> int:
    return msgpack.unpackb(payload)["body"]["sequence"]


def test_the_real_daemon_stops_when_the_router_dies_and_takes_goals_again_after_the_restart(tmp_path):
    with Router(free_port()) as router:
        section = f'[zenoh]\nmode = "client"\nconnect = ["{router.endpoint}"]\n'
        config = write_config(tmp_path / "daemon.toml", router.port, DAEMON_EXTRA, zenoh=section)
        daemon = DaemonProcess(config, tmp_path / "daemon.log")
        with daemon, TrackerSession(router.port, "t1") as tracker:
            ready = tracker.wait_state(lambda s: s.connected and s.tracker_alive and s.mode is ArmMode.IDLE)
            orientation = ready.orientation_wxyz
            far = sequence_of(tracker.send_goal(FAR, orientation))
            start = ready.position_m
            moving = tracker.wait_state(lambda s: s.goal_sequence == far and s.mode is ArmMode.MOVING
                                        and math.dist(s.position_m, start) > 0.03)  # well on its way

            router.kill()
            _wait_for(lambda: "tracker t1 lost" in daemon.log(), 5, "the daemon to stop on the lost tracker")
            stale = sequence_of(tracker.send_goal(A, orientation))  # sent while the router is down

            router.start()
            after = len(tracker.states)
            stopped = tracker.wait_state(lambda s: s.tracker_alive and s.connected, RECONNECT_TIMEOUT_S, after=after)
            assert stopped.mode is ArmMode.STOPPED and stopped.detail == "tracker t1 lost"
            assert stopped.goal_sequence == far and not stopped.goal_reached
            # it stopped where it was when the router died, short of the goal (braking adds a few mm)
            assert math.dist(stopped.position_m, FAR) > 0.1
            assert math.dist(stopped.position_m, start) >= math.dist(moving.position_m, start) - 1e-3

            b = sequence_of(tracker.send_goal(B, orientation))
            reached = tracker.wait_state(lambda s: s.goal_sequence == b and s.goal_reached, 20, after=after)
            assert math.dist(reached.position_m, B) < 0.01
            assert all(s.goal_sequence != stale for s in tracker.states)
            _, status = tracker.status()
            assert status["accepted_goals"] == 2 and status["trackers_alive"] == ["t1"]
        log = daemon.log()
        assert log.count("tracker t1 is alive") == 2 and f"goal {stale} " not in log
        assert daemon.proc.returncode == 0, log
