"""Helpers for the tests that run the real daemon in a subprocess (no tests here).

``DaemonProcess`` starts ``python -m robot_daemon.main --config <tmp>.toml`` on a free loopback port with a fast
simulated arm; ``TrackerSession`` is the test's own Zenoh session, playing the tracker (a client, lease 1 s);
``TrackerProcess`` is a separate tracker process holding only a liveliness token, to be killed or frozen.
Everything started here is stopped by the caller's ``with`` block or fixture, and every session is closed.
"""

from __future__ import annotations

import json
import math
import os
import signal
import socket
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import zenoh

from shared.codec import decode, encode
from shared.keys import CHANNEL_BY_NAME, TrackerKeys
from shared.messages import ArmCommand, ArmMode, ArmState, GoalPose, GoalRefusal
from shared.transport import SessionOpenError, TransportConfig, open_session, publisher_options

REPO = Path(__file__).resolve().parents[1]
ROBOT_ID = "arm1"
START_TIMEOUT_S = 20.0


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def write_config(path: Path, port: int, extra: str = "", *, backend: str = "sim", zenoh: str | None = None) -> Path:
    """A daemon config on ``port`` (or with the ``zenoh`` section text given); ``extra`` adds other sections."""
    zenoh = zenoh if zenoh is not None else f'[zenoh]\nlisten = ["tcp/127.0.0.1:{port}"]\n'
    path.write_text(textwrap.dedent(f"""\
        [robot]
        robot_id = "{ROBOT_ID}"
        backend = "{backend}"
        state_rate_hz = 20.0
        [sim]
        time_scale = 4.0
        """) + textwrap.dedent(extra) + "\n" + zenoh)
    return path


def _until_matched(publisher, timeout_s: float = 5.0) -> None:
    """Wait (without failing) until a subscriber matches: a put before the daemon's subscriber is known to this
    session is dropped by Zenoh, which made a freshly restarted daemon look as if it ignored the goal."""
    deadline = time.monotonic() + timeout_s
    while not publisher.matching_status.matching and time.monotonic() < deadline:
        time.sleep(0.01)


def _wait_for(predicate, timeout_s: float, what: str, *, poll_s: float = 0.01):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        result = predicate()
        if result:
            return result
        time.sleep(poll_s)
    raise TimeoutError(f"timed out after {timeout_s} s waiting for {what}")


class DaemonProcess:
    """The real daemon as a child process; its stderr goes to ``log_path``."""

    def __init__(self, config_path: Path, log_path: Path, *, env: dict | None = None):
        self.config_path = config_path
        self.log_path = log_path
        self._env = env
        self.proc: subprocess.Popen | None = None

    def start(self) -> DaemonProcess:
        env = dict(os.environ if self._env is None else self._env)
        if self._env is None:  # the test runner's own systemd context is not the daemon's
            for name in ("NOTIFY_SOCKET", "WATCHDOG_USEC", "WATCHDOG_PID", "JOURNAL_STREAM"):
                env.pop(name, None)
        with open(self.log_path, "ab") as log:
            self.proc = subprocess.Popen([sys.executable, "-m", "robot_daemon.main", "--config", str(self.config_path)],
                                         cwd=REPO, env=env, stdout=subprocess.DEVNULL, stderr=log)
        _wait_for(lambda: "serving robot" in self.log() or self.proc.poll() is not None, START_TIMEOUT_S,
                  "the daemon to listen")
        if self.proc.poll() is not None:
            raise RuntimeError(f"the daemon exited with {self.proc.returncode}:\n{self.log()}")
        return self

    def log(self) -> str:
        return self.log_path.read_text(errors="replace") if self.log_path.exists() else ""

    def terminate(self, timeout_s: float = 10.0) -> int:
        """SIGTERM and wait; returns the exit code (killed if it does not end in time)."""
        if self.proc is None:
            return 0
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        try:
            return self.proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self.kill()
            raise

    def kill(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(timeout=10)

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        try:
            self.terminate()
        finally:
            self.kill()


class TrackerSession:
    """The test's Zenoh session: publishes goals and commands, reads state and refusals, queries the status."""

    def __init__(self, port: int, tracker_id: str = "t1", *, token: bool = True,
                 transport: TransportConfig | None = None):
        self.keys = TrackerKeys(tracker_id, ROBOT_ID)
        self.tracker_id = tracker_id
        cfg = transport or TransportConfig.from_dict({"connect": [f"tcp/127.0.0.1:{port}"]}, role="tracker")
        self.session = _wait_for(lambda: _try_open(cfg), START_TIMEOUT_S, "a session to the daemon")
        try:
            robot = self.keys.robot
            self._states = self.session.declare_subscriber(robot.state, zenoh.handlers.FifoChannel(100_000))
            self._refusals = self.session.declare_subscriber(robot.refusal, zenoh.handlers.FifoChannel(100_000))
            self._goal = self.session.declare_publisher(robot.goal, **publisher_options(CHANNEL_BY_NAME["goal"]))
            self._command = self.session.declare_publisher(robot.command,
                                                           **publisher_options(CHANNEL_BY_NAME["command"]))
            self._token = self.session.liveliness().declare_token(self.keys.alive) if token else None
        except BaseException:
            self.session.close()
            raise
        self.states: list[ArmState] = []
        self.refusals: list[GoalRefusal] = []
        self._sequence = 0

    def close(self) -> None:
        self.session.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    # --- sending --------------------------------------------------------------------------------------------

    def next_sequence(self) -> int:
        self._sequence += 1
        return self._sequence

    def make_goal(self, position_m, orientation_wxyz, *, sequence: int | None = None, tracker_id: str | None = None,
                  age_s: float = 0.0) -> bytes:
        return encode(GoalPose(sequence=self.next_sequence() if sequence is None else sequence,
                               t_unix_ns=time.time_ns() - int(age_s * 1e9), position_m=position_m,
                               orientation_wxyz=orientation_wxyz, method="gaze_intersection", target_id="gaze",
                               quality=0.9, tracker_id=tracker_id or self.tracker_id))

    def put_goal(self, payload: bytes) -> None:
        _until_matched(self._goal)
        self._goal.put(payload)

    def send_goal(self, position_m, orientation_wxyz, **kwargs) -> bytes:
        payload = self.make_goal(position_m, orientation_wxyz, **kwargs)
        self.put_goal(payload)
        return payload

    def send_command(self, kind, *, sequence: int | None = None) -> None:
        _until_matched(self._command)
        self._command.put(encode(ArmCommand(sequence=self.next_sequence() if sequence is None else sequence,
                                            t_unix_ns=time.time_ns(), kind=kind, tracker_id=self.tracker_id)))

    def put_command(self, payload: bytes) -> None:
        self._command.put(payload)

    # --- receiving ------------------------------------------------------------------------------------------

    def _drain(self) -> None:
        while (sample := self._states.try_recv()) is not None:
            self.states.append(decode(sample.payload.to_bytes(), expected=ArmState))
        while (sample := self._refusals.try_recv()) is not None:
            self.refusals.append(decode(sample.payload.to_bytes(), expected=GoalRefusal))

    def wait_state(self, predicate, timeout_s: float = 10.0, *, after: int = 0) -> ArmState:
        """The first state (from index ``after`` of ``self.states``) satisfying ``predicate``."""
        def found():
            self._drain()
            return next((s for s in self.states[after:] if predicate(s)), None)

        return _wait_for(found, timeout_s, "an ArmState matching the condition")

    def wait_standing(self, timeout_s: float = 10.0, *, after: int | None = None, still_for_s: float = 0.15) -> ArmState:
        """The first state from index ``after`` (default: one arriving after this call) of an arm that has not
        moved (0.5 mm) nor been moving or homing over the ``still_for_s`` before it: the daemon takes a goal only
        from a standing arm."""
        after = len(self.states) if after is None else after

        def standing(state):
            window = [s for s in self.states if state.t_unix_ns - still_for_s * 1e9 <= s.t_unix_ns <= state.t_unix_ns]
            covered = any(s.t_unix_ns <= state.t_unix_ns - still_for_s * 1e9 for s in self.states)
            return covered and all(s.mode not in (ArmMode.MOVING, ArmMode.HOMING) for s in window) and all(
                math.dist(s.position_m, state.position_m) <= 0.0005 for s in window)

        return self.wait_state(standing, timeout_s, after=after)

    def wait_refusals(self, count: int, timeout_s: float = 10.0) -> list[GoalRefusal]:
        def enough():
            self._drain()
            return len(self.refusals) >= count

        _wait_for(enough, timeout_s, f"{count} refusals")
        return self.refusals

    def status(self, timeout_s: float = 5.0) -> tuple[ArmState, dict]:
        replies = list(self.session.get(self.keys.robot.status, timeout=timeout_s))
        assert len(replies) == 1, replies
        reply = replies[0].ok
        return decode(reply.payload.to_bytes(), expected=ArmState), json.loads(reply.attachment.to_bytes())


def _try_open(cfg):
    try:
        return open_session(cfg)
    except SessionOpenError:
        return None


_TRACKER_SCRIPT = """
import sys, time
from shared.transport import TransportConfig, open_session
from shared.keys import TrackerKeys
cfg = TransportConfig.from_dict({"connect": [sys.argv[1]], "lease_ms": 1000}, role="tracker")
with open_session(cfg) as z:
    token = z.liveliness().declare_token(TrackerKeys(sys.argv[2], sys.argv[3]).alive)
    print("alive", flush=True)
    time.sleep(120)
"""


class TrackerProcess:
    """A tracker as its own process (client, lease 1000 ms) with only its liveliness token."""

    def __init__(self, port: int, tracker_id: str):
        self.proc = subprocess.Popen([sys.executable, "-c", _TRACKER_SCRIPT, f"tcp/127.0.0.1:{port}", tracker_id,
                                      ROBOT_ID], cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL,
                                     text=True)
        line = self.proc.stdout.readline()
        if line.strip() != "alive":
            self.close()
            raise RuntimeError(f"the tracker process did not start (exit {self.proc.poll()})")

    def signal(self, signum: int) -> int:
        """Send ``signum``; returns the Unix time in ns just before it was sent."""
        t_ns = time.time_ns()
        os.kill(self.proc.pid, signum)
        return t_ns

    def close(self) -> None:
        if self.proc.poll() is None:
            os.kill(self.proc.pid, signal.SIGCONT)
            self.proc.kill()
        self.proc.wait(timeout=10)
        self.proc.stdout.close()
