"""sd_notify without systemd: a test-owned AF_UNIX datagram socket stands in for systemd's NOTIFY_SOCKET.

The daemon in a subprocess must send READY=1 only once the arm and Zenoh are up, WATCHDOG=1 at half of
WATCHDOG_USEC from its loop, and on SIGTERM STOPPING=1, stop the arm, exit 0; under journald its log lines carry
syslog priorities and no timestamps."""

from __future__ import annotations

import os
import re
import signal
import socket
import subprocess
import sys
import time
import uuid

import pytest
from test_daemon_support import REPO, DaemonProcess, TrackerSession, free_port, write_config

from robot_daemon.config import config_from_dict
from robot_daemon.service import WATCHDOG_PING_MAX_S, longest_arm_block_s, watchdog_problem
from robot_daemon.systemd_notify import Notifier, under_journald
from shared.messages import ArmMode

pytestmark = pytest.mark.timeout(120)


@pytest.fixture(params=["path", "abstract"])
def notify_socket(request, tmp_path):
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    if request.param == "path":
        address = str(tmp_path / "notify.sock")
        sock.bind(address)
        name = address
    else:
        name = f"@gaze-robot-test-{uuid.uuid4().hex}"
        sock.bind("\0" + name[1:])
    sock.settimeout(10.0)
    yield sock, name
    sock.close()


def receive(sock) -> list[str]:
    return sock.recv(4096).decode().split("\n")


def test_notifier_sends_datagrams(notify_socket):
    sock, name = notify_socket
    notifier = Notifier(name, watchdog_usec=3_000_000)
    assert notifier.enabled and notifier.watchdog_interval_s == 1.5
    assert notifier.ready("idle")
    assert receive(sock) == ["READY=1", "STATUS=idle"]
    assert notifier.watchdog() and receive(sock) == ["WATCHDOG=1"]
    assert notifier.status("fault: usb") and receive(sock) == ["STATUS=fault: usb"]
    assert notifier.stopping() and receive(sock) == ["STOPPING=1"]
    with pytest.raises(ValueError):
        notifier.notify("STATUS=two\nlines")
    notifier.close()


def test_notifier_without_systemd_does_nothing():
    notifier = Notifier.from_environment({})
    assert not notifier.enabled and notifier.watchdog_interval_s is None
    assert notifier.ready() is False and notifier.watchdog() is False


def test_notifier_environment_parsing(tmp_path, caplog):
    pid = str(os.getpid())
    assert Notifier.from_environment({"NOTIFY_SOCKET": "/run/x", "WATCHDOG_USEC": "20000000"}).watchdog_interval_s == 10
    assert Notifier.from_environment({"WATCHDOG_USEC": "20000000", "WATCHDOG_PID": pid}).watchdog_interval_s == 10
    # A watchdog meant for another process (our parent, say) is not ours to feed.
    assert Notifier.from_environment({"WATCHDOG_USEC": "20000000", "WATCHDOG_PID": "1"}).watchdog_interval_s is None
    assert Notifier.from_environment({"WATCHDOG_USEC": "soon"}).watchdog_interval_s is None
    assert Notifier.from_environment({"WATCHDOG_USEC": "-5"}).watchdog_interval_s is None
    assert not Notifier.from_environment({"NOTIFY_SOCKET": "relative/path"}).enabled
    assert "WATCHDOG_USEC" in caplog.text and "NOTIFY_SOCKET" in caplog.text
    with pytest.raises(ValueError):
        Notifier("relative")


def test_a_vanished_socket_is_logged_once_and_never_raises(tmp_path, caplog):
    notifier = Notifier(str(tmp_path / "gone.sock"))
    assert notifier.ready() is False and notifier.watchdog() is False
    assert caplog.text.count("cannot notify systemd") == 1


def test_under_journald(tmp_path):
    with open(tmp_path / "stream", "w") as stream:
        st = os.fstat(stream.fileno())
        assert under_journald({"JOURNAL_STREAM": f"{st.st_dev}:{st.st_ino}"}, stream_fd=stream.fileno())
        assert not under_journald({"JOURNAL_STREAM": f"{st.st_dev}:{st.st_ino + 1}"}, stream_fd=stream.fileno())
        assert not under_journald({}, stream_fd=stream.fileno())
        assert not under_journald({"JOURNAL_STREAM": "garbage"}, stream_fd=stream.fileno())


def test_daemon_notifies_ready_watchdog_and_stopping_in_order(notify_socket, tmp_path):
    sock, name = notify_socket
    port = free_port()
    env = {k: v for k, v in os.environ.items() if k not in ("WATCHDOG_PID", "JOURNAL_STREAM")}
    env.update(NOTIFY_SOCKET=name, WATCHDOG_USEC="200000")  # a ping every 100 ms
    daemon = DaemonProcess(write_config(tmp_path / "daemon.toml", port), tmp_path / "daemon.log", env=env)
    messages: list[str] = []
    with daemon, TrackerSession(port, "t1") as tracker:
        while messages.count("WATCHDOG=1") < 3:
            messages += receive(sock)
        assert "READY=1" in messages and messages.index("READY=1") < messages.index("WATCHDOG=1")
        tracker.wait_state(lambda s: s.connected)
        daemon.proc.send_signal(signal.SIGTERM)
        while "STOPPING=1" not in messages:
            messages += receive(sock)
        last = tracker.wait_state(lambda s: s.mode is ArmMode.DISCONNECTED and s.detail == "daemon stopped")
        assert daemon.proc.wait(timeout=10) == 0
    assert not last.connected
    assert messages.count("READY=1") == 1
    assert all(m.startswith(("READY=1", "WATCHDOG=1", "STOPPING=1", "STATUS=")) for m in messages if m)
    # Nothing but status lines after STOPPING: no watchdog from a loop that has ended.
    assert all(m.startswith("STATUS=") or m == "STOPPING=1" for m in messages[messages.index("STOPPING=1"):])
    log = daemon.log()
    assert log.index("stop requested: stopping the arm") < log.index("stopped")


def test_no_ready_while_the_arm_cannot_connect(notify_socket, tmp_path):
    sock, name = notify_socket
    config = write_config(tmp_path / "daemon.toml", free_port(), """
        [kinova]
        library_path = "no-such-library.so"
    """, backend="kinova-usb")
    env = {k: v for k, v in os.environ.items() if k not in ("WATCHDOG_PID", "JOURNAL_STREAM")}
    env.update(NOTIFY_SOCKET=name, WATCHDOG_USEC="200000")
    with DaemonProcess(config, tmp_path / "daemon.log", env=env) as daemon:
        messages = receive(sock)
        while not any("connect failed" in m for m in messages):
            messages += receive(sock)
        daemon.proc.send_signal(signal.SIGTERM)
        while "STOPPING=1" not in messages:
            messages += receive(sock)
        assert daemon.proc.wait(timeout=10) == 0
    assert "READY=1" not in messages and "WATCHDOG=1" not in messages


def test_journald_log_lines_have_priorities_and_no_timestamps(tmp_path):
    log_path = tmp_path / "journal.log"
    with open(log_path, "wb") as stream:
        st = os.fstat(stream.fileno())
        env = {k: v for k, v in os.environ.items() if k != "NOTIFY_SOCKET"}
        env["JOURNAL_STREAM"] = f"{st.st_dev}:{st.st_ino}"
        result = subprocess.run([sys.executable, "-m", "robot_daemon.main", "--config", str(tmp_path / "missing.toml")],
                                cwd=REPO, env=env, stderr=stream, timeout=60)
    assert result.returncode == 2
    line = log_path.read_text().strip()
    assert re.fullmatch(r"<3>robot_daemon: invalid configuration: .*missing\.toml: cannot read the config: .*", line)


def test_daemon_log_under_journald(tmp_path):
    log_path = tmp_path / "daemon.log"
    log_path.touch()
    st = os.stat(log_path)
    env = {k: v for k, v in os.environ.items() if k != "NOTIFY_SOCKET"}
    env["JOURNAL_STREAM"] = f"{st.st_dev}:{st.st_ino}"
    with DaemonProcess(write_config(tmp_path / "daemon.toml", free_port()), log_path, env=env) as daemon:
        pass
    assert daemon.proc.returncode == 0
    lines = daemon.log().splitlines()
    assert "<6>robot_daemon.service: serving robot arm1 (sim backend) on tcp/127.0.0.1:" in lines[0]
    assert all(re.fullmatch(r"<[2-7]>[\w.]+: \S.*", line) for line in lines), lines


def test_watchdog_must_outlast_the_longest_kinova_reconnect():
    sim = config_from_dict({})
    assert longest_arm_block_s(sim) == 0.0 and watchdog_problem(sim, 2.0) == ""
    kinova = config_from_dict({"robot": {"backend": "kinova-usb"}, "kinova": {"library_path": "lib.so"}})
    assert longest_arm_block_s(kinova) == 20.0 + 2.0  # start-up + closing a failed worker, no fingers
    assert watchdog_problem(kinova, 30.0) == ""  # the shipped unit's WatchdogSec
    assert watchdog_problem(kinova, None) == ""  # no watchdog: nothing to outlast
    fingers = config_from_dict({"robot": {"backend": "kinova-usb"},
                                "kinova": {"library_path": "lib.so", "init_fingers": True}})
    assert longest_arm_block_s(fingers) == 20.0 + 20.0 + 2.0
    problem = watchdog_problem(fingers, 30.0)
    assert "WatchdogSec=30s" in problem and f"{42.0 + WATCHDOG_PING_MAX_S:g} s" in problem
