"""The daemon's Zenoh link on loopback: what one ``take()`` hands the control loop."""

from __future__ import annotations

import socket
import time

import pytest

zenoh = pytest.importorskip("zenoh")

from robot_daemon.service import MAX_COMMANDS_PER_CYCLE, ZenohLink  # noqa: E402
from shared.codec import decode, encode  # noqa: E402
from shared.keys import CHANNEL_BY_NAME, RobotKeys  # noqa: E402
from shared.messages import ArmCommand, CommandKind  # noqa: E402
from shared.transport import TransportConfig, open_session, publisher_options  # noqa: E402

KEYS = RobotKeys("arm1")


@pytest.fixture()
def link_and_publisher():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    daemon = open_session(TransportConfig.from_dict({"listen": [f"tcp/127.0.0.1:{port}"]}))
    tracker = open_session(TransportConfig.from_dict({"connect": [f"tcp/127.0.0.1:{port}"]}, role="tracker"))
    link = ZenohLink(daemon, KEYS)
    publisher = tracker.declare_publisher(KEYS.command, **publisher_options(CHANNEL_BY_NAME["command"]))
    deadline = time.monotonic() + 10
    while not publisher.matching_status.matching and time.monotonic() < deadline:
        time.sleep(0.01)
    assert publisher.matching_status.matching
    yield link, publisher, daemon
    publisher.undeclare()
    link.close()
    tracker.close()
    daemon.close()


def _take_commands(link, count, timeout_s=5.0):
    """Commands from successive ``take()`` calls (one per call's worth) until ``count`` arrived."""
    batches = []
    deadline = time.monotonic() + timeout_s
    while sum(map(len, batches)) < count and time.monotonic() < deadline:
        commands = link.take().commands
        if commands:
            batches.append([decode(c, expected=ArmCommand) for c in commands])
        time.sleep(0.01)
    return batches


def test_commands_of_one_cycle_all_arrive_in_order(link_and_publisher):
    link, publisher, _ = link_and_publisher
    now = time.time_ns()
    for sequence, kind in ((1, CommandKind.STOP), (2, CommandKind.GRIPPER_OPEN)):
        publisher.put(encode(ArmCommand(sequence=sequence, t_unix_ns=now, kind=kind, tracker_id="t1")))
    batches = _take_commands(link, 2)
    assert [(c.sequence, c.kind) for batch in batches for c in batch] == [(1, CommandKind.STOP),
                                                                          (2, CommandKind.GRIPPER_OPEN)]


def test_a_burst_is_handed_over_a_bounded_number_per_cycle(link_and_publisher):
    link, publisher, daemon = link_and_publisher
    # A second subscriber on the daemon's session: Zenoh hands each sample to both in one go, so once this one has
    # the whole burst, the link's channel holds it too (less the last sample at most) before the first take.
    probe = daemon.declare_subscriber(KEYS.command, zenoh.handlers.FifoChannel(256))
    now = time.time_ns()
    total = MAX_COMMANDS_PER_CYCLE + 5
    for sequence in range(1, total + 1):
        publisher.put(encode(ArmCommand(sequence=sequence, t_unix_ns=now, kind=CommandKind.STOP, tracker_id="t1")))
    received, deadline = 0, time.monotonic() + 5.0
    while received < total:
        assert time.monotonic() < deadline, f"only {received} of {total} commands arrived"
        while probe.try_recv() is not None:
            received += 1
        time.sleep(0.005)
    probe.undeclare()
    batches = _take_commands(link, total)
    assert max(map(len, batches)) == MAX_COMMANDS_PER_CYCLE  # the cap was reached, and held
    assert [c.sequence for batch in batches for c in batch] == list(range(1, total + 1))
