"""``GoalPublisher``'s numbering and bookkeeping against a scripted link (no Zenoh, no daemon): what it sends is
numbered ``max(last sent + 1, Unix ms)`` whatever the pipeline numbered it, and only a state or refusal about the
number it sent settles a goal — never what the daemon still reports about an earlier run's goal."""

from __future__ import annotations

import threading
import time
from dataclasses import replace

import pytest

import pupil_plugin.goal_publisher as goal_publisher
from pupil_plugin.goal_publisher import GoalPublisher
from pupil_plugin.zenoh_link import LinkStatus
from shared.messages import ArmMode, ArmState, GoalRefusal
from test_replay_publish import T_START, goal, settings

RECORDED = 1_600_000_000_000  # the pipeline's number for a recording's goal: its recorded Unix ms, every replay


def arm_state(goal_sequence: int, *, reached: bool, mode: ArmMode = ArmMode.IDLE, detail: str = "") -> ArmState:
    return ArmState(t_unix_ns=time.time_ns(), robot_id="demo", backend="sim", mode=mode, connected=True,
                    position_m=(0.3, -0.35, 0.21), orientation_wxyz=(1.0, 0.0, 0.0, 0.0), fingers=(0.0, 0.0, 0.0),
                    goal_sequence=goal_sequence, goal_reached=reached, tracker_alive=True, detail=detail)


def refusal(sequence: int, check: str, reason: str) -> GoalRefusal:
    return GoalRefusal(t_unix_ns=time.time_ns(), robot_id="demo", sequence=sequence, check=check, reason=reason,
                       tracker_id="t1")


class ScriptedLink:
    """Stands in for ``ZenohLink``: a ready daemon whose answer to each goal the test scripts.

    ``answers(goal)`` gives what the daemon reports after ``goal`` arrived, as (ArmState or None, GoalRefusal or
    None) pairs; each read of ``status`` shows the next one (the last one stays).
    """

    answers = staticmethod(lambda goal: [])
    before = arm_state(-1, reached=False)  # what the daemon reports before the first goal

    def __init__(self, transport, keys, *, retry_s):
        self.sent = []
        self._lock = threading.Lock()
        self._script: list[LinkStatus] = []
        self._status = self._snapshot(self.before, None)
        type(self).last = self

    def _snapshot(self, state, refused) -> LinkStatus:
        return LinkStatus(running=True, connected=True, daemon_alive=True, arm_state=state,
                          arm_state_t_s=time.monotonic(), last_refusal=refused)

    def start(self):
        return self

    def wait_for(self, predicate, timeout_s):
        return predicate(self.status)

    @property
    def status(self) -> LinkStatus:
        with self._lock:
            if self._script:
                self._status = self._script.pop(0)
            return self._status

    def send_goal(self, sent) -> None:
        with self._lock:
            self.sent.append(sent)
            refused = self._status.last_refusal
            for state, new_refusal in self.answers(sent):
                refused = new_refusal or refused
                self._script.append(self._snapshot(state or self._status.arm_state, refused))

    def close(self) -> None:
        pass


@pytest.fixture
def link(monkeypatch):
    class Link(ScriptedLink):  # each test scripts its own daemon
        pass

    monkeypatch.setattr(goal_publisher, "ZenohLink", Link)
    return Link


def publish(link, *goals):
    """One run of the publisher: ``goals`` all due at once; what became of them and what went out."""
    with GoalPublisher(settings(7447), tracker_id="t1", t_start_pupil_s=T_START) as publisher:
        publisher.start_clock()
        for g in goals:
            publisher.submit(g, T_START)
        assert publisher.wait_until_settled(5.0), publisher.deliveries
    return publisher.deliveries, link.last.sent


def test_goals_are_numbered_by_the_send_time_and_strictly_increasing(link):
    link.answers = staticmethod(lambda sent: [(arm_state(sent.sequence, reached=True), None)])
    before_ms = time.time_ns() // 1_000_000
    # The pipeline's numbers: a recording's (old and repeated), as the replay produces them.
    deliveries, sent = publish(link, goal(RECORDED), goal(RECORDED), goal(RECORDED + 1))
    after_ms = time.time_ns() // 1_000_000
    numbers = [g.sequence for g in sent]
    assert numbers == [d.sent_sequence for d in deliveries]
    assert all(b > a for a, b in zip(numbers, numbers[1:]))
    assert before_ms <= numbers[0] and numbers[-1] <= after_ms + len(numbers)
    assert [d.sequence for d in deliveries] == [RECORDED, RECORDED, RECORDED + 1]  # joins the replay's result
    assert all(d.reached for d in deliveries)


def test_a_later_run_numbers_above_an_earlier_one(link):
    # Two runs of the same tracker id and recording: the second's numbers start above the first's (Unix time).
    link.answers = staticmethod(lambda sent: [(arm_state(sent.sequence, reached=True), None)])
    (first,), _ = publish(link, goal(RECORDED))
    (second,), _ = publish(link, goal(RECORDED))
    assert first.reached and second.reached
    assert second.sent_sequence > first.sent_sequence > RECORDED


def test_a_state_about_an_earlier_runs_goal_is_not_credited(link):
    # The daemon still reports the previous run's goal (the recording's number) as reached, stamped after our goal
    # left, until it answers ours: here it refuses ours.
    link.before = arm_state(RECORDED, reached=True)
    link.answers = staticmethod(lambda sent: [
        (arm_state(RECORDED, reached=True), None),
        (arm_state(RECORDED, mode=ArmMode.STOPPED, detail="tracker t1 lost", reached=False), None),
        (None, refusal(sent.sequence, "workspace", "outside")),
    ])
    (delivery,), _ = publish(link, goal(RECORDED))
    assert delivery.refusal == "workspace: outside"
    assert not delivery.reached and not delivery.stopped and not delivery.superseded


def test_a_refusal_of_an_earlier_number_is_not_credited(link):
    # A refusal of the recording's number (an earlier run replaying it), then ours is reached.
    link.answers = staticmethod(lambda sent: [
        (None, refusal(RECORDED, "sequence", f"goal {RECORDED} replays or precedes goal {RECORDED}")),
        (arm_state(sent.sequence, reached=True), None),
    ])
    (delivery,), _ = publish(link, goal(RECORDED))
    assert delivery.reached and not delivery.refusal


def test_a_later_goal_taken_supersedes_the_earlier_one(link):
    # The daemon takes the second goal before the first was reached: the first is superseded, the second reached.
    link.answers = staticmethod(lambda sent: [(arm_state(sent.sequence, reached=sent.target_id == "second",
                                                         mode=ArmMode.MOVING), None)])
    deliveries, _ = publish(link, goal(RECORDED), replace(goal(RECORDED), target_id="second"))
    assert deliveries[0].superseded and not deliveries[0].reached
    assert deliveries[1].reached
