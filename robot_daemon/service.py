"""The daemon's control loop (``Controller``), its Zenoh link (``ZenohLink``) and the process around them
(``Service``).

One thread does everything that touches the arm. Each cycle, at ``[robot] control_rate_hz``:

1. liveliness changes of the trackers (a lost tracker stops the arm in this cycle);
2. poll the arm — or, after a fault, try to reconnect with backoff;
3. the newest goal (``RingChannel(1)``: latest wins, nothing queues up), then the commands that arrived, in
   order (a ring of 64: a stop is not lost behind the commands that follow it, a flood drops its oldest),
   each decoded strictly, gated (arm ready, not busy for a goal, sending tracker alive) and checked by the
   safety envelope, then handed to the arm;
4. publish refusals, the state (at ``state_rate_hz`` and whenever it changes), answer status queries.

Zenoh delivers into channels only; no Zenoh callback exists, so nothing on a Zenoh thread can block, drive
the arm or keep the interpreter from exiting. ``Controller`` has no Zenoh in it: tests drive it directly.

Refusal checks added to the envelope's (``robot_daemon.safety_envelope``):

=============  ===================================================================================
decode         the payload is not a valid message of that key's type (``DecodeError``'s text)
not_ready      the arm is not connected, is faulted, or became ready in this very cycle (a sample
               that waited while the daemon could not act is never acted on later)
busy           a goal the envelope accepted while the arm is moving, homing, or still moving after a
               stop or an arrival ("reached" is 1 cm from the goal): the envelope checks the straight
               path from a standing arm, and a moving arm would bend away from it (stop first, or
               wait until it stands); a gripper command while it homes (the Jaco²'s MoveHome holds
               its command channel until home)
tracker_alive  the sending tracker has no liveliness token: no goal, home or gripper command
               without a live tracker (a stop is exempt)
=============  ===================================================================================
"""

from __future__ import annotations

import json
import logging
import math
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field, replace

from robot_daemon.arm import FINGER_CLOSED, FINGER_OPEN, Arm, ArmError, ArmSnapshot, MotionStatus
from robot_daemon.config import DaemonConfig
from robot_daemon.safety_envelope import EnvelopeState, check_command, check_goal
from robot_daemon.systemd_notify import Notifier
from shared.codec import DecodeError, decode, encode
from shared.keys import CHANNEL_BY_NAME, RobotKeys
from shared.messages import ArmCommand, ArmMode, ArmState, CommandKind, GoalPose, GoalRefusal
from shared.transport import ENCODING, SessionOpenError, open_session, publisher_options

__all__ = ["LivelinessEvent", "CycleInput", "CycleOutput", "Controller", "ZenohLink", "Service", "DAEMON_CHECKS",
           "MAX_COMMANDS_PER_CYCLE", "longest_arm_block_s", "watchdog_problem"]

log = logging.getLogger(__name__)

DAEMON_CHECKS = ("decode", "not_ready", "busy", "tracker_alive")
_MAX_TEXT = 1024  # GoalRefusal.reason, ArmState.detail/last_refusal
_MODE_OF_STATUS = {
    MotionStatus.IDLE: ArmMode.IDLE,
    MotionStatus.REACHED: ArmMode.IDLE,
    MotionStatus.MOVING: ArmMode.MOVING,
    MotionStatus.HOMING: ArmMode.HOMING,
    MotionStatus.STALLED: ArmMode.STOPPED,
    MotionStatus.STOPPED: ArmMode.STOPPED,
}
_FINGERS = {CommandKind.GRIPPER_OPEN: (FINGER_OPEN,) * 3, CommandKind.GRIPPER_CLOSE: (FINGER_CLOSED,) * 3}
_MAX_QUERIES_PER_CYCLE = 8
#: WATCHDOG=1 at least this often (sd_watchdog_enabled(3) suggests half the timeout): a cycle that blocks (a Kinova
#: reconnect) then has nearly the whole timeout, not half of it, before systemd restarts the daemon.
WATCHDOG_PING_MAX_S = 1.0
#: Commands are few (a person's blinks and buttons); more than this in one 10 ms cycle waits for the next.
MAX_COMMANDS_PER_CYCLE = 16
#: The arm counts as standing still below this tool speed, measured over at least _STILL_WINDOW_S (a real arm's
#: pose readings jitter by a fraction of a millimetre from one poll to the next).
_STILL_SPEED_M_S = 0.01
_STILL_WINDOW_S = 0.1
_REFUSAL_LOG_INTERVAL_S = 1.0


def _short(text: str) -> str:
    return text if len(text) <= _MAX_TEXT else text[: _MAX_TEXT - 1] + "…"


@dataclass(frozen=True)
class LivelinessEvent:
    key: str  #: the token's key expression
    alive: bool  #: PUT (token present) or DELETE (gone)


@dataclass(frozen=True)
class CycleInput:
    """What Zenoh delivered since the last cycle: the newest goal payload, every command payload in arrival
    order, every liveliness change."""

    goal: bytes | None = None
    commands: tuple[bytes, ...] = ()
    liveliness: tuple[LivelinessEvent, ...] = ()


@dataclass(frozen=True)
class CycleOutput:
    state: ArmState
    changed: bool  #: mode, goal, tracker presence, refusal or detail differ from the previous cycle
    refusals: tuple[GoalRefusal, ...]
    ready: bool  #: the arm is connected and healthy


@dataclass
class _Counters:
    accepted_goals: int = 0
    accepted_commands: int = 0
    faults: int = 0
    refusals: Counter = field(default_factory=Counter)


class Controller:
    """The daemon's decisions, one ``cycle`` at a time; owns the arm (see the module docstring).

    Parameters
    ----------
    arm : Arm
        Not yet connected; the first cycle connects it.
    config : DaemonConfig
    clock_s : callable
        Monotonic seconds (rate limit, reconnect backoff).
    clock_unix_ns : callable
        Unix time in ns (freshness, message stamps).
    arm_clock_s : callable, optional
        The time handed to ``arm.poll``; defaults to ``clock_s`` (a simulated arm may run faster).
    """

    def __init__(self, arm: Arm, config: DaemonConfig, *, clock_s: Callable[[], float] = time.monotonic,
                 clock_unix_ns: Callable[[], int] = time.time_ns, arm_clock_s: Callable[[], float] | None = None):
        self._arm = arm
        self._config = config
        self._keys = RobotKeys(config.robot.robot_id)
        self._clock_s = clock_s
        self._clock_unix_ns = clock_unix_ns
        self._arm_clock_s = arm_clock_s or clock_s
        self._envelope = EnvelopeState()  # a fresh process starts with no sequence history: see freshness
        self._mode = ArmMode.DISCONNECTED
        self._detail = "connecting"
        self._stop_reason = ""
        self._snapshot: ArmSnapshot | None = None
        self._recent_positions: list[tuple[float, tuple[float, ...]]] = []  # (arm clock s, tool position m)
        self._retry_at_s = float("-inf")
        self._backoff_s = config.robot.reconnect_initial_s
        self._alive: set[str] = set()
        self._goal_sequence = -1
        self._last_refusal = ""
        self._counters = _Counters()
        self._started_s = clock_s()
        self._previous_key: tuple | None = None
        self._refusal_log_s = float("-inf")
        self._refusals_not_logged = 0

    # --- the cycle ---------------------------------------------------------------------------------------

    def cycle(self, inputs: CycleInput) -> CycleOutput:
        now_s = self._clock_s()
        for event in inputs.liveliness:
            self._on_liveliness(event)
        just_ready = self._service_arm(now_s)
        usable = self.ready and not just_ready
        refusals = []
        # Goal before commands: a stop arriving with a goal in the same cycle has the last word.
        if inputs.goal is not None:
            refusals.append(self._on_goal(inputs.goal, now_s, usable=usable))
        for command in inputs.commands:
            refusals.append(self._on_command(command, now_s, usable=usable))
        refusals = tuple(r for r in refusals if r is not None)
        state = self.state()
        key = (state.mode, state.connected, state.goal_sequence, state.goal_reached, state.tracker_alive,
               state.last_refusal, state.detail)
        changed, self._previous_key = key != self._previous_key, key
        return CycleOutput(state, changed, refusals, self.ready)

    def stop_and_close(self, reason: str) -> None:
        """End of service: stop the arm (if it is there) and close it. Never raises for arm failures."""
        if self.ready:
            try:
                self._arm.stop()
            except ArmError as e:
                log.error("stopping the arm at shutdown failed: %s: %s", type(e).__name__, e)
        try:
            self._arm.close()
        except ArmError as e:
            log.error("closing the arm failed: %s: %s", type(e).__name__, e)
        self._mode, self._detail = ArmMode.DISCONNECTED, reason

    # --- views -------------------------------------------------------------------------------------------

    @property
    def ready(self) -> bool:
        return self._mode not in (ArmMode.DISCONNECTED, ArmMode.FAULT)

    def status(self) -> dict:
        """A JSON-able summary for the status queryable and logs."""
        c = self._counters
        return {"robot_id": self._config.robot.robot_id, "backend": self._arm.backend_name,
                "mode": self._mode.value, "detail": self._detail, "ready": self.ready,
                "trackers_alive": sorted(self._alive), "goal_sequence": self._goal_sequence,
                "accepted_goals": c.accepted_goals, "accepted_commands": c.accepted_commands,
                "refusals": dict(sorted(c.refusals.items())), "faults": c.faults,
                "uptime_s": round(self._clock_s() - self._started_s, 3)}

    # --- the arm -----------------------------------------------------------------------------------------

    def _service_arm(self, now_s: float) -> bool:
        """Poll the arm, or try to (re)connect it when due. True when it became ready in this call."""
        if not self.ready:
            return self._try_connect(now_s)
        try:
            snapshot = self._arm.poll(self._arm_clock_s())
        except ArmError as e:
            self._fault(f"arm poll failed: {type(e).__name__}: {e}", now_s)
            return False
        if not snapshot.healthy:
            self._fault(f"arm unhealthy: {snapshot.detail or 'no detail'}", now_s)
            return False
        self._take_snapshot(snapshot)
        return False

    def _try_connect(self, now_s: float) -> bool:
        if now_s < self._retry_at_s:
            return False
        try:
            self._arm.connect()
            snapshot = self._arm.poll(self._arm_clock_s())
            problem = "" if snapshot.healthy else f"arm unhealthy: {snapshot.detail or 'no detail'}"
        except ArmError as e:
            problem = f"{type(e).__name__}: {e}"
        if problem:
            self._detail = _short(f"{'connect' if self._mode is ArmMode.DISCONNECTED else 'recovery'} failed: "
                                  f"{problem}; retrying in {self._backoff_s:.1f} s")
            log.error("%s", self._detail)
            self._schedule_retry(now_s)
            return False
        log.info("arm %s ready (%s)", self._arm.backend_name, "recovered" if self._mode is ArmMode.FAULT
                 else "connected")
        # Nothing decided before this moment executes: not a goal re-sent to a restarted daemon, nor one
        # decided while the arm was faulted, however young (freshness alone would let a 200 ms old one through).
        self._envelope = replace(self._envelope, not_before_unix_ns=int(self._clock_unix_ns()))
        self._backoff_s = self._config.robot.reconnect_initial_s
        self._stop_reason = "recovered from a fault" if self._mode is ArmMode.FAULT else ""
        self._take_snapshot(snapshot)
        return True

    def _schedule_retry(self, now_s: float) -> None:
        self._retry_at_s = now_s + self._backoff_s
        self._backoff_s = min(2.0 * self._backoff_s, self._config.robot.reconnect_max_s)

    def _take_snapshot(self, snapshot: ArmSnapshot) -> None:
        self._snapshot = snapshot
        recent = self._recent_positions
        recent.append((snapshot.t_monotonic_s, snapshot.position_m))
        # Keep the newest reading at least _STILL_WINDOW_S older than this one, and those after it.
        while len(recent) > 2 and snapshot.t_monotonic_s - recent[1][0] >= _STILL_WINDOW_S:
            del recent[0]
        self._mode = _MODE_OF_STATUS[snapshot.status]
        if snapshot.status is MotionStatus.STALLED:
            self._detail = _short(snapshot.detail)
        elif self._mode is ArmMode.STOPPED:
            self._detail = self._stop_reason or snapshot.detail
        else:
            # A reconnect leaves the arm idle (the fresh worker erased its FIFO): the detail says it recovered.
            self._detail = self._stop_reason if self._mode is ArmMode.IDLE else ""

    def _fault(self, problem: str, now_s: float) -> None:
        """Any arm failure: stop it as well as one can, refuse everything until it reconnects."""
        self._counters.faults += 1
        self._recent_positions.clear()  # the arm may move while it is away: no speed across the gap
        try:
            self._arm.stop()
        except ArmError as e:
            problem += f"; stop failed too ({type(e).__name__}: {e})"
        self._mode, self._detail = ArmMode.FAULT, _short(problem)
        log.error("arm fault: %s; the arm is treated as stopped, reconnecting in %.1f s", problem, self._backoff_s)
        self._schedule_retry(now_s)

    def _stop(self, reason: str, now_s: float) -> None:
        self._stop_reason = reason
        if not self.ready:
            return  # faulted or not connected: it was stopped when that happened
        try:
            self._arm.stop()
        except ArmError as e:
            self._fault(f"stop failed: {type(e).__name__}: {e}", now_s)
            return
        self._mode, self._detail = ArmMode.STOPPED, reason

    # --- trackers ------------------------------------------------------------------------------------------

    def _allowed(self, tracker_id: str) -> bool:
        allowed = self._config.tracker.allowed
        return not allowed or tracker_id in allowed

    def _on_liveliness(self, event: LivelinessEvent) -> None:
        tracker_id = self._keys.tracker_id_from_alive(event.key)
        if tracker_id is None or not self._allowed(tracker_id):
            log.warning("ignoring liveliness %s of %s: not an allowed tracker of robot %s",
                        "token" if event.alive else "loss", event.key, self._config.robot.robot_id)
            return
        if event.alive:
            if tracker_id not in self._alive:
                self._alive.add(tracker_id)
                log.info("tracker %s is alive", tracker_id)
            return
        if tracker_id not in self._alive:
            return
        self._alive.discard(tracker_id)
        if self._config.tracker.stop_on_any_loss or not self._alive:
            log.warning("tracker %s lost (process ended or froze past its lease): stopping the arm", tracker_id)
            self._stop(f"tracker {tracker_id} lost", self._clock_s())
        else:
            log.warning("tracker %s lost; still alive: %s", tracker_id, ", ".join(sorted(self._alive)))

    # --- intake --------------------------------------------------------------------------------------------

    def _refuse(self, check: str, reason: str, *, sequence: int = -1, tracker_id: str = "unknown") -> GoalRefusal:
        reason = _short(reason)
        self._counters.refusals[check] += 1
        self._last_refusal = _short(f"{check}: {reason}")
        now_s = self._clock_s()
        if now_s - self._refusal_log_s >= _REFUSAL_LOG_INTERVAL_S:
            more = f" ({self._refusals_not_logged} more refusals since the last one logged)" \
                if self._refusals_not_logged else ""
            log.warning("refused (%s): %s%s", check, reason, more)
            self._refusal_log_s, self._refusals_not_logged = now_s, 0
        else:
            self._refusals_not_logged += 1
        return GoalRefusal(t_unix_ns=self._clock_unix_ns(), robot_id=self._config.robot.robot_id, sequence=sequence,
                           check=check, reason=reason, tracker_id=tracker_id)

    def _gate(self, what: str, tracker_id: str, *, usable: bool) -> tuple[str, str] | None:
        if not usable:
            why = self._detail if not self.ready else "it arrived before the arm was ready"
            return "not_ready", f"{what}: the arm is {self._mode.value} ({why})"
        # A tracker outside [tracker] allowed passes here so that the envelope names the real problem.
        if self._allowed(tracker_id) and tracker_id not in self._alive:
            alive = ", ".join(sorted(self._alive)) or "none"
            return "tracker_alive", f"{what}: tracker {tracker_id!r} has no liveliness token (alive: {alive})"
        return None

    def _busy(self, what: str) -> tuple[str, str] | None:
        """Why the arm cannot take the goal ``what`` now, or None (gripper commands are checked in _on_command)."""
        if self._mode in (ArmMode.MOVING, ArmMode.HOMING):
            return "busy", f"{what}: the arm is {self._mode.value}; stop it first or wait until it arrives"
        # Stopped (on request, after a stall, a lost tracker or a fault) is not standing yet while it brakes, nor is
        # an arm that reports arrival: "reached" means within 1 cm of the goal, and it may still be at full speed.
        speed = self._tool_speed_m_s()
        if speed >= _STILL_SPEED_M_S:
            state = "arrived" if self._mode is ArmMode.IDLE else "stopped"
            return "busy", f"{what}: the arm is still moving ({speed:.3f} m/s) after it {state}"
        return None

    def _tool_speed_m_s(self) -> float:
        """The tool's speed over the recent readings (0 without two readings far enough apart)."""
        recent = self._recent_positions
        if len(recent) < 2:
            return 0.0
        (t0, p0), (t1, p1) = recent[0], recent[-1]
        if t1 - t0 < _STILL_WINDOW_S:
            return 0.0
        return math.dist(p0, p1) / (t1 - t0)

    def _on_goal(self, payload: bytes, now_s: float, *, usable: bool) -> GoalRefusal | None:
        try:
            goal = decode(payload, expected=GoalPose)
        except DecodeError as e:
            return self._refuse("decode", f"goal: {e}")
        ids = {"sequence": goal.sequence, "tracker_id": goal.tracker_id}
        what = f"goal {goal.sequence}"
        gate = self._gate(what, goal.tracker_id, usable=usable)
        if gate:
            return self._refuse(*gate, **ids)
        verdict, envelope = check_goal(goal, self._envelope, self._config.safety, now_unix_ns=self._clock_unix_ns(),
                                       now_monotonic_s=now_s, arm_position_m=self._snapshot.position_m)
        if not verdict:
            self._envelope = envelope
            return self._refuse(verdict.check, verdict.reason, **ids)
        # Judged first, so that a replayed or unsafe goal is refused for that; a good goal the arm cannot take now
        # leaves the envelope as it was (its sequence and the rate interval are not used up).
        busy = self._busy(what)
        if busy:
            return self._refuse(*busy, **ids)
        self._envelope = envelope
        try:
            self._arm.move_to(goal.position_m, goal.orientation_wxyz, verdict.limits)
        except ArmError as e:
            self._fault(f"move_to goal {goal.sequence} failed: {type(e).__name__}: {e}", now_s)
            return None
        self._counters.accepted_goals += 1
        self._goal_sequence = goal.sequence
        self._stop_reason = ""
        self._mode, self._detail = ArmMode.MOVING, ""
        log.info("goal %d from %s accepted: %s m (%s)", goal.sequence, goal.tracker_id,
                 [round(v, 3) for v in goal.position_m], goal.target_id)
        return None

    def _on_command(self, payload: bytes, now_s: float, *, usable: bool) -> GoalRefusal | None:
        try:
            command = decode(payload, expected=ArmCommand)
        except DecodeError as e:
            return self._refuse("decode", f"command: {e}")
        ids = {"sequence": command.sequence, "tracker_id": command.tracker_id}
        what = f"command {command.sequence} ({command.kind.value})"
        if command.kind is not CommandKind.STOP:  # stopping is always allowed: it is what every fault does
            gate = self._gate(what, command.tracker_id, usable=usable)
            # On the Jaco² a finger command replaces the trajectory FIFO with one point where the arm is, so
            # during a goal the arm would halt for the fingers and the goal be re-sent behind them.
            if not gate and command.kind in _FINGERS and self._mode in (ArmMode.HOMING, ArmMode.MOVING):
                gate = "busy", (f"{what}: the arm is homing; the gripper moves once it is home"
                                if self._mode is ArmMode.HOMING else
                                f"{what}: the arm is moving to a goal; the gripper moves once it stands")
            if gate:
                return self._refuse(*gate, **ids)
        verdict, self._envelope = check_command(command, self._envelope, self._config.safety,
                                                now_unix_ns=self._clock_unix_ns(), now_monotonic_s=now_s)
        if not verdict:
            return self._refuse(verdict.check, verdict.reason, **ids)
        self._counters.accepted_commands += 1
        log.info("%s from %s accepted", what, command.tracker_id)
        if command.kind is CommandKind.STOP:
            self._stop(f"stop command {command.sequence} from {command.tracker_id}", now_s)
            return None
        try:
            if command.kind is CommandKind.HOME:
                self._arm.home()
                self._stop_reason = ""
                self._mode, self._detail = ArmMode.HOMING, ""
            else:
                self._arm.set_fingers(_FINGERS[command.kind])
        except ArmError as e:
            self._fault(f"{what} failed: {type(e).__name__}: {e}", now_s)
        return None

    # --- state ---------------------------------------------------------------------------------------------

    def state(self) -> ArmState:
        """The state as of now (stamped now)."""
        snapshot = self._snapshot
        if snapshot is None:
            pose = {"position_m": (0.0, 0.0, 0.0), "orientation_wxyz": (1.0, 0.0, 0.0, 0.0), "fingers": (0.0,) * 3}
        else:
            pose = {"position_m": snapshot.position_m, "orientation_wxyz": snapshot.orientation_wxyz,
                    "fingers": snapshot.fingers}
        # The snapshot predates any command of this cycle: a goal accepted just now is not reached yet.
        reached = self._mode is ArmMode.IDLE and snapshot is not None and snapshot.status is MotionStatus.REACHED
        return ArmState(t_unix_ns=self._clock_unix_ns(), robot_id=self._config.robot.robot_id,
                        backend=self._arm.backend_name, mode=self._mode, connected=self.ready, **pose,
                        goal_sequence=self._goal_sequence, goal_reached=reached, tracker_alive=bool(self._alive),
                        last_refusal=self._last_refusal, detail=_short(self._detail))


class ZenohLink:
    """Every Zenoh entity of the daemon, declared once on the one session; channels only, no callbacks."""

    def __init__(self, session, keys: RobotKeys):
        import zenoh

        self._zenoh = zenoh
        self._zenoh_error = zenoh.ZError
        self._keys = keys
        self._entities = []
        try:
            self._goal = self._declare(session.declare_subscriber(keys.goal, zenoh.handlers.RingChannel(1)))
            # A ring, not a FIFO: it keeps arrival order, so a stop is not replaced by a command that follows it in
            # the same cycle, and a flood drops its oldest samples instead of blocking Zenoh's thread (a full FIFO
            # holds everything behind it, a stop included, until the loop has drained it).
            self._command = self._declare(session.declare_subscriber(
                keys.command, zenoh.handlers.RingChannel(4 * MAX_COMMANDS_PER_CYCLE)))
            # FIFO: every appearance and loss counts, and there are few. history=True reports trackers that
            # were alive before the daemon started.
            self._liveliness = self._declare(session.liveliness().declare_subscriber(
                keys.trackers_alive, zenoh.handlers.FifoChannel(256), history=True))
            # A ring: a flood of queries drops the oldest instead of blocking Zenoh's network thread.
            self._queries = self._declare(session.declare_queryable(
                keys.status, zenoh.handlers.RingChannel(_MAX_QUERIES_PER_CYCLE), complete=True))
            self._state = self._declare(session.declare_publisher(
                keys.state, **publisher_options(CHANNEL_BY_NAME["state"])))
            self._refusal = self._declare(session.declare_publisher(
                keys.refusal, **publisher_options(CHANNEL_BY_NAME["refusal"])))
            self._declare(session.liveliness().declare_token(keys.alive))
        except BaseException:
            self.close()
            raise
        self._encoding = zenoh.Encoding(ENCODING)

    def _declare(self, entity):
        self._entities.append(entity)
        return entity

    def take(self) -> CycleInput:
        """The newest goal payload, the commands (in order, at most MAX_COMMANDS_PER_CYCLE) and all liveliness
        changes since the last call."""
        goal = self._goal.try_recv()
        commands = []
        while len(commands) < MAX_COMMANDS_PER_CYCLE and (sample := self._command.try_recv()) is not None:
            commands.append(sample.payload.to_bytes())
        events = []
        while (sample := self._liveliness.try_recv()) is not None:
            events.append(LivelinessEvent(str(sample.key_expr), sample.kind == self._zenoh.SampleKind.PUT))
        return CycleInput(goal=None if goal is None else goal.payload.to_bytes(), commands=tuple(commands),
                          liveliness=tuple(events))

    def publish(self, output: CycleOutput, *, state_due: bool) -> None:
        for refusal in output.refusals:
            self._refusal.put(encode(refusal))
        if state_due or output.changed:
            self.publish_state(output.state)

    def publish_state(self, state: ArmState) -> None:
        self._state.put(encode(state))

    def answer_queries(self, state: ArmState, status: Callable[[], dict]) -> int:
        """Reply to waiting status queries with the state (payload) and ``status()`` (JSON attachment)."""
        answered = 0
        reply = None
        while answered < _MAX_QUERIES_PER_CYCLE and (query := self._queries.try_recv()) is not None:
            if reply is None:  # built only when someone asks: the loop runs 100 times a second
                reply = encode(state), json.dumps(status()).encode()
            try:
                query.reply(self._keys.status, reply[0], encoding=self._encoding, attachment=reply[1])
            finally:
                query.drop()  # while the Query lives the caller's get() waits for its full timeout
            answered += 1
        return answered

    def close(self) -> None:
        """Undeclare everything, the liveliness token first (idempotent)."""
        for entity in reversed(self._entities):
            try:
                entity.undeclare()
            except self._zenoh_error:
                pass  # the session is already closed
        self._entities.clear()


def longest_arm_block_s(config: DaemonConfig) -> float:
    """The longest a cycle can block in arm calls: a Kinova reconnect (worker start-up and ``InitAPI``, fingers
    if configured, closing a failed worker). The simulated arm never blocks."""
    if not config.robot.backend.startswith("kinova"):
        return 0.0
    kinova = config.kinova
    return kinova.startup_timeout_s + (kinova.init_fingers_timeout_s if kinova.init_fingers else 0.0) \
        + kinova.call_timeout_s


def watchdog_problem(config: DaemonConfig, watchdog_timeout_s: float | None) -> str:
    """Why systemd's watchdog would restart a healthy daemon during a reconnect ("" if it would not)."""
    if watchdog_timeout_s is None:
        return ""
    needed_s = longest_arm_block_s(config) + WATCHDOG_PING_MAX_S
    if watchdog_timeout_s > needed_s:
        return ""
    return (f"WatchdogSec={watchdog_timeout_s:g}s is not above the longest arm reconnect ({needed_s:g} s: [kinova] "
            f"startup_timeout_s, init_fingers_timeout_s if init_fingers, call_timeout_s, and {WATCHDOG_PING_MAX_S:g} s "
            "between pings): systemd would restart the daemon while it reconnects; raise WatchdogSec")


class Service:
    """The daemon process: one session, one link, one controller, the loop, systemd notifications.

    ``request_stop()`` may be called from a signal handler: it only sets a flag the loop reads.
    """

    def __init__(self, config: DaemonConfig, arm: Arm, *, notifier: Notifier | None = None,
                 arm_clock_s: Callable[[], float] | None = None):
        self._config = config
        self._arm = arm
        self._notifier = notifier or Notifier()
        self._arm_clock_s = arm_clock_s
        self._stop_requested = False

    def request_stop(self) -> None:
        self._stop_requested = True

    def run(self) -> int:
        """Serve until ``request_stop()``; 0 after a requested stop, 1 when Zenoh cannot be opened.

        An exception from the loop (a bug) still stops and closes the arm, then propagates.
        """
        robot = self._config.robot
        controller = Controller(self._arm, self._config, arm_clock_s=self._arm_clock_s)
        try:
            session = open_session(self._config.zenoh)
        except (SessionOpenError, ValueError) as e:
            log.error("%s", e)
            self._notifier.status(f"cannot open Zenoh: {e}")
            controller.stop_and_close("zenoh unavailable")
            return 1
        link = None
        reason = "daemon failed"
        try:
            link = ZenohLink(session, RobotKeys(robot.robot_id))
            log.info("serving robot %s (%s backend) on %s", robot.robot_id, self._arm.backend_name,
                     ", ".join(self._config.zenoh.listen or self._config.zenoh.connect))
            self._loop(controller, link)
            reason = "daemon stopped"
            log.info("stop requested: stopping the arm")
        finally:
            self._notifier.stopping(reason)
            controller.stop_and_close(reason)
            if link is not None:
                try:
                    link.publish_state(controller.state())
                finally:
                    link.close()
            session.close()
            self._notifier.close()
        log.info("stopped")
        return 0

    def _loop(self, controller: Controller, link: ZenohLink) -> None:
        period_s = 1.0 / self._config.robot.control_rate_hz
        state_period_s = 1.0 / self._config.robot.state_rate_hz
        watchdog_s = self._notifier.watchdog_interval_s
        if watchdog_s is not None:
            problem = watchdog_problem(self._config, 2.0 * watchdog_s)
            if problem:
                log.warning("%s", problem)
            watchdog_s = min(watchdog_s, WATCHDOG_PING_MAX_S)
        ready_sent = announced = False
        next_state_s = next_watchdog_s = next_cycle_s = time.monotonic()
        last_mode = None
        while not self._stop_requested:
            output = controller.cycle(link.take())
            now_s = time.monotonic()
            state_due = now_s >= next_state_s
            if state_due:
                next_state_s = now_s + state_period_s
            link.publish(output, state_due=state_due)
            link.answer_queries(output.state, controller.status)
            if output.ready and not ready_sent:
                if not announced:
                    log.info("ready: arm %s and Zenoh are up", output.state.backend)
                    announced = True
                ready_sent = self._notifier.ready(f"{output.state.mode.value}, robot {output.state.robot_id}") \
                    or not self._notifier.enabled
            if output.state.mode is not last_mode:
                last_mode = output.state.mode
                self._notifier.status(f"{last_mode.value}" + (f": {output.state.detail}" if output.state.detail
                                                              else ""))
            # The loop itself pings, after a cycle that completed: a hung loop stops the pings and systemd
            # restarts the daemon. Arm faults do not: the loop handles them (stop, refuse, reconnect).
            if watchdog_s is not None and ready_sent and now_s >= next_watchdog_s:
                self._notifier.watchdog()
                next_watchdog_s = now_s + watchdog_s
            next_cycle_s += period_s
            delay_s = next_cycle_s - time.monotonic()
            if delay_s > 0:
                time.sleep(delay_s)
            else:
                next_cycle_s = time.monotonic()  # late (a slow arm call): start afresh rather than burst
