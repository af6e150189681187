"""``gaze-robot replay --publish``: send a replay's goals to a running daemon over Zenoh, paced as recorded.

The tracker side is the plugin's own link (``pupil_plugin.zenoh_link.ZenohLink``): one Zenoh session (client of the
daemon by default, loopback), the tracker's liveliness token ``gaze_robot/<robot>/tracker/<tracker>/alive`` (the
daemon refuses goals from a tracker without one, and stops the arm when it vanishes), goals on
``gaze_robot/<robot>/goal`` (and the goal log) with the channels' QoS, the robot's state and refusals coming back.
This module adds the pacing and follows each goal to its end.

Pacing: :meth:`GoalPublisher.start_clock` marks "now" as the recording's start; a goal the pipeline decided at
recording time ``t`` leaves at ``start + (t − t_start) / speed`` — or at once if the replay produced it later than
that (``GoalDelivery.lateness_s`` says by how much). Each goal is **re-stamped** with the current Unix time when it
is sent (the daemon refuses goals older than their ``ttl_ms``, and a recording's goals are minutes or years old) and
**renumbered**: the pipeline numbers a recording's goals by their recorded Unix time in ms, the same numbers on every
replay, and the daemon refuses a number not above the last one it saw from the tracker. So the publisher numbers
what it sends as the live plugin does, ``max(last sent + 1, Unix time in ms)``: increasing across replays, restarts
and live use under one tracker id. Everything else is sent as the pipeline decided it.

While it runs, the publisher records the ``ArmState`` s (for the report's arm trajectory) and what became of each
goal: refused (with the daemon's reason), superseded by a later goal, stopped short (the arm stalled or was stopped
while executing it: the state's mode and detail), or reached (``ArmState.goal_sequence`` equal to the number it was
sent with and ``goal_reached``), with the reached pose and how long the arm took. States and refusals are matched on
the sent number only, so what the daemon still reports about an earlier run's goal is never taken for a new one's.

Edge module (Zenoh); ``pupil_plugin.replay`` does the rest and never imports it.
"""

from __future__ import annotations

import logging
import math
import queue
import threading
import time
from dataclasses import dataclass, replace

from pupil_plugin.replay_config import PublishSettings
from pupil_plugin.zenoh_link import ZenohLink
from shared.keys import TrackerKeys
from shared.messages import ArmMode, ArmState, GoalPose, GoalRefusal, next_sequence

__all__ = ["PublishError", "GoalDelivery", "GoalPublisher"]

log = logging.getLogger(__name__)

_POLL_S = 0.005  # the link delivers the daemon's 20-50 Hz states; looking 200 times a second misses few
_RETRY_S = 0.2


class PublishError(RuntimeError):
    """The daemon cannot be reached, or is not ready (the message says which and where)."""


@dataclass
class GoalDelivery:
    """One goal's way to the arm. Times: ``lateness_s`` and ``reach_time_s`` are wall-clock seconds."""

    sequence: int  #: the pipeline's number (the result's ``GoalPose.sequence``)
    target_id: str
    t_decided_pupil_s: float  #: when the pipeline decided it, recording time
    sent: bool = False
    sent_sequence: int = -1  #: the number it was sent with (the daemon's ``goal_sequence``), -1 until sent
    lateness_s: float = math.nan  #: how much later than its paced time it left (0 when on time)
    t_sent_unix_ns: int = 0  #: the stamp it was sent with
    t_sent_monotonic_s: float = math.nan
    refusal: str = ""  #: the daemon's reason ("<check>: <reason>"), empty if not refused
    superseded: bool = False  #: a later goal was taken before this one was reached
    stopped: str = ""  #: the arm stopped short of it (stalled, stopped, faulted): the state's detail
    reached: bool = False
    reach_time_s: float = math.nan  #: from sending to the first state showing it reached
    reached_position_m: tuple | None = None
    reached_orientation_wxyz: tuple | None = None

    @property
    def settled(self) -> bool:
        """Nothing more will happen to it: refused, superseded, stopped short or reached."""
        return bool(self.refusal) or self.superseded or bool(self.stopped) or self.reached


class GoalPublisher:
    """Paced goal publishing to one robot's daemon, and what the daemon reports back (see the module docstring).

    Parameters
    ----------
    settings : PublishSettings
        Robot id, pacing speed, connect timeout and the Zenoh session's settings.
    tracker_id : str
        Whose goals these are (the liveliness token and every goal carry it).
    t_start_pupil_s : float
        The recording's start (Pupil time): goals are paced from it.

    Use as a context manager, or ``open()`` … ``close()``. Thread-safe: ``submit`` may be called from the replay's
    thread while the publisher's own thread sends and listens.
    """

    def __init__(self, settings: PublishSettings, *, tracker_id: str, t_start_pupil_s: float):
        self.settings = settings
        self.keys = TrackerKeys(tracker_id, settings.robot_id)
        self.t_start_pupil_s = float(t_start_pupil_s)
        self.arm_states: list[ArmState] = []
        self.deliveries: list[GoalDelivery] = []
        self._link: ZenohLink | None = None
        self._pending: queue.Queue = queue.Queue()
        self._changed = threading.Condition()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._t0_monotonic_s: float | None = None
        self._t0_unix_ns: int | None = None
        self._by_sent_sequence: dict[int, GoalDelivery] = {}
        self._last_sent_sequence = 0
        self._last_state_t_s = -math.inf
        self._last_refusal: GoalRefusal | None = None
        self._error: BaseException | None = None

    # --- lifetime ---------------------------------------------------------------------------------------------

    def open(self) -> None:
        """Start the link and wait until the daemon is alive, its arm connected and our token seen.

        Raises
        ------
        PublishError
            No ready daemon within ``connect_timeout_s`` (the message says what the link saw).
        """
        self._link = ZenohLink(self.settings.transport, self.keys, retry_s=_RETRY_S).start()

        def ready(status) -> bool:
            state = status.arm_state
            return status.arm_connected and state.mode is not ArmMode.FAULT and state.tracker_alive

        if not self._link.wait_for(ready, self.settings.connect_timeout_s):
            status = self._link.status
            self.close()
            raise PublishError(f"no ready daemon for robot {self.settings.robot_id!r} at "
                               f"{', '.join(self.settings.transport.connect)} within "
                               f"{self.settings.connect_timeout_s:g} s: {status.summary()}")
        self._poll()
        self._thread = threading.Thread(target=self._run, name="goal-publisher", daemon=True)
        self._thread.start()

    def close(self) -> None:
        """Stop the thread (unsent goals are dropped), withdraw the token, close the session. Idempotent."""
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=5.0)
        if self._link is not None:
            self._link.close()

    def __enter__(self) -> GoalPublisher:
        self.open()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # --- pacing and sending -----------------------------------------------------------------------------------

    def start_clock(self) -> None:
        """From now on, recording time ``t_start_pupil_s`` is "now" for the pacing."""
        self._t0_monotonic_s = time.monotonic()
        self._t0_unix_ns = time.time_ns()

    def pupil_s_from_unix_ns(self, t_unix_ns: int) -> float:
        """Recording time of a Unix time after :meth:`start_clock` (for drawing arm states on the recording's axis)."""
        if self._t0_unix_ns is None:
            raise ValueError("start_clock() has not been called")
        return self.t_start_pupil_s + (t_unix_ns - self._t0_unix_ns) * 1e-9 * self.settings.speed

    def submit(self, goal: GoalPose, t_decided_pupil_s: float) -> None:
        """Queue ``goal`` (decided at recording time ``t_decided_pupil_s``) to go out at its paced time."""
        if not isinstance(goal, GoalPose):
            raise ValueError(f"goal must be a GoalPose, got {type(goal).__name__}")
        if self._t0_monotonic_s is None:
            self.start_clock()
        delivery = GoalDelivery(goal.sequence, goal.target_id, float(t_decided_pupil_s))
        with self._changed:
            self.deliveries.append(delivery)
        self._pending.put((goal, delivery))

    def _run(self) -> None:
        waiting: list[tuple[GoalPose, GoalDelivery]] = []
        try:
            while not self._stop.is_set():
                while True:
                    try:
                        waiting.append(self._pending.get_nowait())
                    except queue.Empty:
                        break
                now = time.monotonic()
                while waiting and self._due_s(waiting[0][1]) <= now:
                    self._send(*waiting.pop(0), now)
                self._poll()
                time.sleep(_POLL_S)
        except BaseException as exc:  # the main thread sees it in wait_until_settled
            self._error = exc
            log.error("goal publisher stopped: %s: %s", type(exc).__name__, exc)
            with self._changed:
                self._changed.notify_all()

    def _due_s(self, delivery: GoalDelivery) -> float:
        return self._t0_monotonic_s + (delivery.t_decided_pupil_s - self.t_start_pupil_s) / self.settings.speed

    def _send(self, goal: GoalPose, delivery: GoalDelivery, now: float) -> None:
        t_unix_ns = time.time_ns()
        self._last_sent_sequence = next_sequence(self._last_sent_sequence, t_unix_ns)
        stamped = replace(goal, sequence=self._last_sent_sequence, t_unix_ns=t_unix_ns)
        self._link.send_goal(stamped)
        with self._changed:
            self._by_sent_sequence[stamped.sequence] = delivery
            delivery.sent_sequence = stamped.sequence
            delivery.sent = True
            delivery.t_sent_unix_ns = stamped.t_unix_ns
            delivery.lateness_s = max(0.0, now - self._due_s(delivery))
            delivery.t_sent_monotonic_s = time.monotonic()
            self._changed.notify_all()

    def _poll(self) -> None:
        """Take the link's newest state and refusal if they are new; settle the deliveries they decide."""
        status = self._link.status
        changed = False
        if status.arm_state is not None and status.arm_state_t_s != self._last_state_t_s:
            self._last_state_t_s = status.arm_state_t_s
            self.arm_states.append(status.arm_state)
            changed |= self._on_state(status.arm_state)
        if status.last_refusal is not None and status.last_refusal is not self._last_refusal:
            self._last_refusal = status.last_refusal
            changed |= self._on_refusal(status.last_refusal)
        if changed:
            with self._changed:
                self._changed.notify_all()

    def _on_state(self, state: ArmState) -> bool:
        # ArmState does not say whose goal it executes: only states stamped after our goal left count, so another
        # tracker's goal with the same number is never taken for ours.
        changed = False
        with self._changed:
            for delivery in self.deliveries:
                sequence = delivery.sent_sequence
                if not delivery.sent or delivery.settled or state.t_unix_ns < delivery.t_sent_unix_ns:
                    continue
                later = self._by_sent_sequence.get(state.goal_sequence)
                if later is not None and later.sent_sequence > sequence and state.t_unix_ns >= later.t_sent_unix_ns:
                    delivery.superseded = changed = True
                elif state.goal_sequence == sequence and state.goal_reached:
                    delivery.reached = changed = True
                    delivery.reach_time_s = time.monotonic() - delivery.t_sent_monotonic_s
                    delivery.reached_position_m = state.position_m
                    delivery.reached_orientation_wxyz = state.orientation_wxyz
                elif state.goal_sequence == sequence and state.mode in (ArmMode.STOPPED, ArmMode.FAULT):
                    delivery.stopped = f"{state.mode.value}: {state.detail or 'no detail'}"
                    changed = True
        return changed

    def _on_refusal(self, refusal: GoalRefusal) -> bool:
        if refusal.tracker_id != self.keys.tracker_id:
            return False
        with self._changed:
            delivery = self._by_sent_sequence.get(refusal.sequence)
            if delivery is None or delivery.settled or refusal.t_unix_ns < delivery.t_sent_unix_ns:
                return False
            delivery.refusal = f"{refusal.check}: {refusal.reason}"
        return True

    # --- waiting ----------------------------------------------------------------------------------------------

    def wait_until_settled(self, timeout_s: float) -> bool:
        """Wait until every submitted goal was sent and then refused, superseded, stopped short or reached; False on
        timeout.

        Raises
        ------
        PublishError
            The publisher's thread failed (the session broke).
        """
        deadline = time.monotonic() + timeout_s
        with self._changed:
            while True:
                if self._error is not None:
                    raise PublishError(f"the goal publisher failed: {self._error}")
                if all(d.sent and d.settled for d in self.deliveries):
                    return True
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return False
                self._changed.wait(min(remaining, 0.1))
