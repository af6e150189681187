"""The plugin's Zenoh I/O, on its own thread: goals, commands, eye status and headset pose out; the daemon's
liveliness, arm state and refusals in.

Pupil's world loop is the GUI loop, so nothing here ever blocks the caller: ``send_goal`` & co. only put the
message into a queue and wake the link's thread, which owns the one Zenoh session. Queues are latest-wins —
an ``EyeStatus`` or ``HeadsetPose`` superseded before it was sent is dropped (counted), and a goal or command
waits in a short queue (a newer goal does not replace an older one unsent: both are decisions of the user).

The session is a Zenoh *client* of the daemon by default (``shared.transport``: ``TransportConfig`` role
``"tracker"``, lease 1000 ms so the daemon's deadman notices a frozen Capture within a second): opening it fails
at once while no daemon listens, and the thread retries every ``retry_s``. While the link runs it declares the
tracker's liveliness token (``gaze_robot/<robot>/tracker/<tracker>/alive``), which the daemon requires before it
accepts goals; closing the link withdraws it, and the daemon stops the arm.

The lease only catches a frozen *process*: this thread and Zenoh's keep a session alive while the host's own loop
hangs (a deadlock, a blocking call), and then the menu's stop button is dead too. So a host that calls
:meth:`ZenohLink.tick` every iteration of its loop may give ``host_silence_s``: when no tick has come for that
long, the token is withdrawn (the daemon stops the arm) until ticks come again.

Only channel subscribers are used, polled from the thread (no Zenoh callbacks, so interpreter exit never hangs
on a callback thread; see ``zenoh.md`` §6.1).
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import deque
from dataclasses import dataclass, replace

from shared import codec
from shared.keys import CHANNEL_BY_NAME, TrackerKeys
from shared.messages import ArmCommand, ArmState, EyeStatus, GoalPose, GoalRefusal, HeadsetPose
from shared.transport import SessionOpenError, TransportConfig, open_session, publisher_options

__all__ = ["LinkStatus", "ZenohLink"]

log = logging.getLogger(__name__)

_MAX_QUEUED_ORDERS = 16  # goals + commands waiting for the session
_POLL_S = 0.02  # the thread looks at the subscribers at least this often
_STATE_STALE_S = 1.0  # the daemon publishes ArmState at 10-50 Hz


@dataclass(frozen=True)
class LinkStatus:
    """A snapshot of the link (immutable; safe to read from any thread)."""

    running: bool = False
    connected: bool = False  #: the Zenoh session is open
    daemon_alive: bool = False  #: the robot daemon's liveliness token is present
    arm_state: ArmState | None = None
    arm_state_t_s: float = -math.inf  #: ``time.monotonic()`` when it arrived
    last_refusal: GoalRefusal | None = None
    detail: str = "not started"
    goals_sent: int = 0
    commands_sent: int = 0
    superseded: int = 0  #: eye statuses / poses replaced by newer ones before they could be sent
    orders_dropped: int = 0  #: goals / commands dropped because the queue was full
    decode_errors: int = 0

    @property
    def arm_connected(self) -> bool:
        """The daemon is alive and its latest (fresh) state says the arm answers."""
        return (self.daemon_alive and self.arm_state is not None and self.arm_state.connected
                and time.monotonic() - self.arm_state_t_s < _STATE_STALE_S)

    def summary(self) -> str:
        if not self.connected:
            return self.detail
        if not self.daemon_alive:
            return f"connected, but no robot daemon is alive ({self.detail})"
        state = self.arm_state
        if state is None:
            return "daemon alive, no arm state yet"
        age = time.monotonic() - self.arm_state_t_s
        if age >= _STATE_STALE_S:
            return f"daemon alive, last arm state {age:.1f} s old"
        arm = f"arm {state.mode.value}" if state.connected else "arm NOT connected"
        return f"daemon alive ({state.backend}), {arm}" + (f": {state.detail}" if state.detail else "")


class ZenohLink:
    """Owns one Zenoh session on a thread; see the module docstring.

    Parameters
    ----------
    transport : TransportConfig
    keys : TrackerKeys
    retry_s : float
        Wait between attempts to open the session.
    host_silence_s : float or None
        Withdraw the liveliness token while the host has not called :meth:`tick` for this long, counted from its
        first tick (None: never).
    """

    def __init__(self, transport: TransportConfig, keys: TrackerKeys, *, retry_s: float = 2.0,
                 host_silence_s: float | None = None):
        if not isinstance(transport, TransportConfig):
            raise ValueError(f"transport must be a TransportConfig, got {type(transport).__name__}")
        if not isinstance(keys, TrackerKeys):
            raise ValueError(f"keys must be TrackerKeys, got {type(keys).__name__}")
        self.transport = transport
        self.keys = keys
        self.retry_s = float(retry_s)
        if host_silence_s is not None and not (math.isfinite(host_silence_s) and host_silence_s > 0):
            raise ValueError(f"host_silence_s must be a positive number of seconds or None, got {host_silence_s!r}")
        self.host_silence_s = host_silence_s
        self._host_tick_s: float | None = None  # monotonic time of the host's last tick; None before the first
        self._cond = threading.Condition()
        self._status = LinkStatus()
        self._orders: deque = deque()
        self._latest: dict[str, object] = {}
        self._stop = False
        self._thread: threading.Thread | None = None

    # --- caller side (Pupil's world thread) --------------------------------------------------------

    @property
    def status(self) -> LinkStatus:
        return self._status

    def start(self) -> "ZenohLink":
        with self._cond:
            if self._thread is None:
                self._stop = False
                self._set(running=True, detail=f"connecting to {', '.join(self.transport.connect) or 'peers'}")
                self._thread = threading.Thread(target=self._run, name="gaze-robot-zenoh", daemon=True)
                self._thread.start()
        return self

    def close(self, timeout_s: float = 3.0) -> None:
        """Withdraw the liveliness token, close the session, stop the thread (idempotent)."""
        with self._cond:
            self._stop = True
            self._cond.notify_all()
            thread = self._thread
        if thread is not None and thread is not threading.current_thread():
            thread.join(timeout_s)
        with self._cond:
            self._thread = None

    def tick(self) -> None:
        """The host's loop ran (call it every iteration when ``host_silence_s`` is set; cheap, never blocks)."""
        self._host_tick_s = time.monotonic()

    def send_goal(self, goal: GoalPose) -> None:
        self._order("goal", goal, GoalPose)

    def send_command(self, command: ArmCommand) -> None:
        self._order("command", command, ArmCommand)

    def publish_eye_status(self, status: EyeStatus) -> None:
        self._supersede("eye_status", status, EyeStatus)

    def publish_headset_pose(self, pose: HeadsetPose) -> None:
        self._supersede("headset_pose", pose, HeadsetPose)

    def wait_for(self, predicate, timeout_s: float) -> bool:
        """Block until ``predicate(status)`` holds (woken on every status change) or the timeout passes."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while not predicate(self._status):
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return False
                self._cond.wait(remaining)
            return True

    def _order(self, kind: str, message, message_type: type) -> None:
        if not isinstance(message, message_type):
            raise ValueError(f"{kind} must be a {message_type.__name__}, got {type(message).__name__}")
        with self._cond:
            if len(self._orders) >= _MAX_QUEUED_ORDERS:
                self._orders.popleft()
                self._set(orders_dropped=self._status.orders_dropped + 1)
            self._orders.append((kind, message))
            self._cond.notify_all()

    def _supersede(self, kind: str, message, message_type: type) -> None:
        if not isinstance(message, message_type):
            raise ValueError(f"{kind} must be a {message_type.__name__}, got {type(message).__name__}")
        with self._cond:
            if kind in self._latest:
                self._set(superseded=self._status.superseded + 1)
            self._latest[kind] = message
            self._cond.notify_all()

    def _set(self, **changes) -> None:
        # Called with self._cond held (it is reentrant-safe only because every caller holds it).
        self._status = replace(self._status, **changes)
        self._cond.notify_all()

    def _update(self, **changes) -> None:
        with self._cond:
            self._set(**changes)

    # --- the link's thread ---------------------------------------------------------------------------

    def _run(self) -> None:
        session = None
        entities: list = []
        try:
            while not self._stopping():
                if session is None:
                    session, entities = self._open()
                    if session is None:
                        self._sleep(self.retry_s)
                        continue
                try:
                    self._pump(session, entities)
                except Exception as exc:  # a Zenoh error: start over with a fresh session
                    log.warning("gaze robot link: %s: %s; reconnecting", type(exc).__name__, exc)
                    self._update(connected=False, daemon_alive=False,
                                 detail=f"link error {type(exc).__name__}: {exc}"[:300])
                    _close(session, entities)
                    session, entities = None, []
                    self._sleep(self.retry_s)
        finally:
            _close(session, entities)
            self._update(running=False, connected=False, daemon_alive=False, detail="stopped")

    def _stopping(self) -> bool:
        with self._cond:
            return self._stop

    def _sleep(self, seconds: float) -> None:
        with self._cond:
            if not self._stop:
                self._cond.wait(seconds)

    def _open(self):
        import zenoh

        try:
            session = open_session(self.transport)
        except (SessionOpenError, ValueError) as exc:
            self._update(connected=False, daemon_alive=False,
                         detail=f"no robot daemon reachable: {exc}"[:400])
            return None, []
        keys = self.keys
        entities: dict = {}
        try:
            entities["alive"] = session.liveliness().declare_subscriber(
                keys.robot.alive, zenoh.handlers.FifoChannel(64), history=True)
            entities["state"] = session.declare_subscriber(keys.robot.state, zenoh.handlers.RingChannel(1))
            entities["refusal"] = session.declare_subscriber(keys.robot.refusal, zenoh.handlers.RingChannel(8))
            for name, key in (("goal", keys.goal), ("command", keys.command), ("goal_log", keys.goal_log),
                              ("eye_status", keys.eye_status), ("headset_pose", keys.headset_pose)):
                entities[name] = session.declare_publisher(key, **publisher_options(CHANNEL_BY_NAME[name]))
            entities["token"] = session.liveliness().declare_token(keys.alive)
        except Exception as exc:
            _close(session, entities)
            self._update(connected=False, detail=f"declaring Zenoh entities failed: {exc}"[:400])
            return None, []
        self._update(connected=True, detail="connected; waiting for the daemon's liveliness")
        return session, entities

    def _pump(self, session, entities: dict) -> None:
        import zenoh

        self._follow_the_host(session, entities)
        changes = {}
        alive = self._status.daemon_alive
        while (sample := entities["alive"].try_recv()) is not None:
            alive = sample.kind == zenoh.SampleKind.PUT
        if alive != self._status.daemon_alive:
            changes["daemon_alive"] = alive
            changes["detail"] = "daemon alive" if alive else "the robot daemon's liveliness token is gone"
        decode_errors = self._status.decode_errors
        sample = entities["state"].try_recv()
        if sample is not None:
            try:
                changes["arm_state"] = codec.decode(sample.payload.to_bytes(), expected=ArmState)
                changes["arm_state_t_s"] = time.monotonic()
            except codec.DecodeError:
                decode_errors += 1
        while (sample := entities["refusal"].try_recv()) is not None:
            try:
                refusal = codec.decode(sample.payload.to_bytes(), expected=GoalRefusal)
            except codec.DecodeError:
                decode_errors += 1
                continue
            if refusal.tracker_id == self.keys.tracker_id:
                changes["last_refusal"] = refusal
        if decode_errors != self._status.decode_errors:
            changes["decode_errors"] = decode_errors
        with self._cond:
            orders, self._orders = list(self._orders), deque()
            latest, self._latest = self._latest, {}
            if changes:
                self._set(**changes)
        goals = commands = 0
        for kind, message in orders:
            payload = codec.encode(message)
            if kind == "goal":
                entities["goal"].put(payload)
                entities["goal_log"].put(payload)
                goals += 1
            else:
                entities["command"].put(payload)
                commands += 1
        for kind, message in latest.items():
            entities[kind].put(codec.encode(message))
        if goals or commands:
            self._update(goals_sent=self._status.goals_sent + goals,
                         commands_sent=self._status.commands_sent + commands)
        with self._cond:
            if not self._orders and not self._latest and not self._stop:
                self._cond.wait(_POLL_S)


    def _follow_the_host(self, session, entities: dict) -> None:
        """Withdraw the token while the host's loop is silent, declare it again once it runs."""
        if self.host_silence_s is None or self._host_tick_s is None:  # the host's loop has not started yet
            return
        silent_s = time.monotonic() - self._host_tick_s
        if silent_s > self.host_silence_s and entities.get("token") is not None:
            token, entities["token"] = entities["token"], None
            token.undeclare()
            log.error("gaze robot link: Pupil's world loop has not run for %.1f s; liveliness withdrawn (the daemon "
                      "stops the arm)", silent_s)
            self._update(detail=f"the host's loop stalled for {silent_s:.1f} s: liveliness withdrawn")
        elif silent_s <= self.host_silence_s and entities.get("token") is None:
            entities["token"] = session.liveliness().declare_token(self.keys.alive)
            log.info("gaze robot link: the host's loop runs again; liveliness declared")
            self._update(detail="connected; the host's loop runs again")


def _close(session, entities) -> None:
    """Token first (the daemon's deadman sees the tracker leave), then everything else, then the session."""
    if not entities:
        entities = {}
    ordered = [entities.get("token")] + [e for k, e in entities.items() if k != "token"]
    for entity in ordered:
        if entity is None:
            continue
        try:
            entity.undeclare()
        except Exception:
            pass
    if session is not None:
        try:
            session.close()
        except Exception:
            pass
