"""The safety envelope: may this goal or command reach the arm? A pure function of its inputs.

``check_goal(goal, state, config, now)`` returns a ``Verdict`` and the next ``EnvelopeState``; nothing
else is read or changed, so every decision can be replayed and property-tested. Checks run in a fixed
order and the first failure is the verdict, named by ``check`` and explained by ``reason``:

=============  ===================================================================================
check          refused when
=============  ===================================================================================
tracker        the goal's tracker is not an allowed tracker (when a list is configured)
frame          the pose is not in the robot base frame ``world``
freshness      older than ``max_age_ms`` (default 500 ms) or than its own ``ttl_ms``; or dated in the
               future beyond ``max_clock_skew_ms`` (a wrong clock is no excuse to act on old data); or
               decided before the arm last became ready (``EnvelopeState.not_before_unix_ns``)
sequence       its sequence number is not above the last one seen from that tracker (replays)
rate           it follows the previous accepted goal by less than ``min_goal_interval_s``
workspace      its position is outside the workspace box
reach          it is farther than ``reach_m`` (0.9 m, the Jaco²'s) from the shoulder, or too close
keep_out       its position is inside a keep-out volume (table surface, robot base, …)
path           the straight cartesian path from the arm's current position crosses a keep-out volume
               (the firmware interpolates linearly, so that is the path the tool will take); the segment
               is intersected exactly with every volume (no sampling: a 1 mm pane is as solid as a wall)
arm            the arm's position is unknown (no state yet) or corrupt: nothing moves blind
=============  ===================================================================================

Message-level problems (schema, version, types, non-finite numbers, non-unit quaternions) never get this
far: the codec refuses them while decoding, and the daemon publishes that refusal with check "decode".
Accepted goals carry the motion limits the arm must honour; the speed is capped at 0.2 m/s whatever
the configuration says.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from types import MappingProxyType

import numpy as np

from robot_daemon.arm import MotionLimits
from shared.messages import WORLD_FRAME, ArmCommand, GoalPose

__all__ = [
    "KeepOutBox",
    "KeepOutCylinder",
    "EnvelopeConfig",
    "EnvelopeState",
    "Verdict",
    "check_goal",
    "check_command",
    "HARD_MAX_SPEED_M_S",
    "HARD_MAX_ANGULAR_SPEED_RAD_S",
]

#: Kinova's own limits (kinova-ros issue #84): the firmware refuses anything faster.
HARD_MAX_SPEED_M_S = 0.2
HARD_MAX_ANGULAR_SPEED_RAD_S = 1.07
#: Volumes are closed: a path that touches a face, an edge or a corner enters them. The path check grows every
#: volume by this much so that rounding (~1e-16 m here) never turns such a touch into a miss.
_TOUCH_M = 1e-9
#: No reading of a 0.9 m arm is this far from its base: such a position is corrupt, not a place to start from
#: (and squared in the path geometry it could overflow).
_MAX_ARM_DISTANCE_M = 100.0


def _segment(start_m, end_m) -> tuple[np.ndarray, np.ndarray]:
    start = np.asarray(start_m, dtype=np.float64).reshape(3)
    return start, np.asarray(end_m, dtype=np.float64).reshape(3) - start


def _slab_span(start, direction, lo, hi) -> tuple[float, float] | None:
    """The t in [0, 1] for which ``start + t·direction`` lies between ``lo`` and ``hi`` on every axis."""
    t_in, t_out = 0.0, 1.0
    for s, d, a, b in zip(start.tolist(), direction.tolist(), lo, hi):
        if d == 0.0:
            if not a <= s <= b:
                return None
            continue
        t_a, t_b = (a - s) / d, (b - s) / d
        t_in, t_out = max(t_in, min(t_a, t_b)), min(t_out, max(t_a, t_b))
        if t_in > t_out:
            return None
    return t_in, t_out


def _disc_span(offset_xy, direction_xy, radius) -> tuple[float, float] | None:
    """The t (unbounded) for which ``|offset_xy + t·direction_xy| <= radius``.

    From the closest approach and the half chord rather than the quadratic's roots: the textbook formula
    cancels ``b² − ac`` and loses a nanometre on a long path past a thin cylinder.
    """
    a = float(direction_xy @ direction_xy)
    if a == 0.0:  # vertical or zero-length: inside for all t or for none
        return (-np.inf, np.inf) if float(offset_xy @ offset_xy) <= radius * radius else None
    t_closest = -float(offset_xy @ direction_xy) / a
    closest = offset_xy + t_closest * direction_xy
    half_chord_sq = (radius * radius - float(closest @ closest)) / a
    if half_chord_sq < 0.0:
        return None
    half_chord = np.sqrt(half_chord_sq)
    return t_closest - half_chord, t_closest + half_chord


@dataclass(frozen=True)
class KeepOutBox:
    """An axis-aligned box (world frame) the tool must never enter."""

    name: str
    min_m: tuple[float, float, float]
    max_m: tuple[float, float, float]

    def __post_init__(self):
        lo, hi = np.asarray(self.min_m, float), np.asarray(self.max_m, float)
        if lo.shape != (3,) or hi.shape != (3,) or not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
            raise ValueError(f"keep-out box {self.name!r}: min_m and max_m must be 3 finite numbers")
        if np.any(lo >= hi):
            raise ValueError(f"keep-out box {self.name!r}: min_m must be below max_m on every axis")

    def contains(self, points_m: np.ndarray) -> np.ndarray:
        points = np.atleast_2d(points_m)
        return np.all((points >= self.min_m) & (points <= self.max_m), axis=1)

    def segment_span(self, start_m, end_m, *, grow_m: float = 0.0) -> tuple[float, float] | None:
        """Where the segment ``start_m → end_m`` is inside the box (closed, grown by ``grow_m`` on every side).

        Parameters
        ----------
        start_m, end_m : (3,) float
            Segment ends, world frame, metres (equal ends: a point).

        Returns
        -------
        (t_in, t_out) or None
            ``0 <= t_in <= t_out <= 1``: the points ``start + t (end − start)`` with ``t_in <= t <= t_out`` are
            inside, no others (a box is convex); None if none is. Slab method.
        """
        start, direction = _segment(start_m, end_m)
        lo = [v - grow_m for v in self.min_m]
        hi = [v + grow_m for v in self.max_m]
        return _slab_span(start, direction, lo, hi)


@dataclass(frozen=True)
class KeepOutCylinder:
    """A vertical cylinder (world frame) the tool must never enter — e.g. around the robot base."""

    name: str
    center_xy_m: tuple[float, float]
    radius_m: float
    z_min_m: float
    z_max_m: float

    def __post_init__(self):
        values = [*self.center_xy_m, self.radius_m, self.z_min_m, self.z_max_m]
        if len(self.center_xy_m) != 2 or not np.all(np.isfinite(values)):
            raise ValueError(f"keep-out cylinder {self.name!r}: values must be finite, centre_xy_m 2 numbers")
        if self.radius_m <= 0 or self.z_min_m >= self.z_max_m:
            raise ValueError(f"keep-out cylinder {self.name!r}: need radius_m > 0 and z_min_m < z_max_m")

    def contains(self, points_m: np.ndarray) -> np.ndarray:
        points = np.atleast_2d(points_m)
        radial = np.hypot(points[:, 0] - self.center_xy_m[0], points[:, 1] - self.center_xy_m[1])
        return (radial <= self.radius_m) & (points[:, 2] >= self.z_min_m) & (points[:, 2] <= self.z_max_m)

    def segment_span(self, start_m, end_m, *, grow_m: float = 0.0) -> tuple[float, float] | None:
        """Where the segment ``start_m → end_m`` is inside the cylinder (closed, grown by ``grow_m``).

        The segment against the infinite cylinder in xy, clipped to ``z_min_m … z_max_m``: that covers the
        side, the caps and the rims. Same parameters and result as :meth:`KeepOutBox.segment_span`.
        """
        start, direction = _segment(start_m, end_m)
        z_span = _slab_span(start[2:], direction[2:], (self.z_min_m - grow_m,), (self.z_max_m + grow_m,))
        if z_span is None:
            return None
        radial = _disc_span(start[:2] - np.asarray(self.center_xy_m, dtype=np.float64), direction[:2],
                            self.radius_m + grow_m)
        if radial is None:
            return None
        t_in, t_out = max(z_span[0], radial[0]), min(z_span[1], radial[1])
        return (t_in, t_out) if t_in <= t_out else None


def _default_keep_out():
    return (
        # The table top, with 3 cm clearance, around (not under) the arm: the table is 160 × 80 cm in front
        # of the robot (thesis Figure 11), its surface at z = 0.
        KeepOutBox("table surface", (-0.9, -0.9, -0.5), (0.9, 0.15, 0.03)),
        # The robot's own base and shoulder column.
        KeepOutCylinder("robot base", (0.0, 0.0), 0.14, -0.5, 0.32),
    )


@dataclass(frozen=True)
class EnvelopeConfig:
    """Limits of the envelope; the daemon builds it from the ``[safety]`` section of its TOML config."""

    max_age_ms: int = 500
    max_clock_skew_ms: int = 100
    min_goal_interval_s: float = 0.5
    min_command_interval_s: float = 0.0
    workspace_min_m: tuple[float, float, float] = (-0.9, -0.9, -0.05)
    workspace_max_m: tuple[float, float, float] = (0.9, 0.9, 1.1)
    shoulder_m: tuple[float, float, float] = (0.0, 0.0, 0.2755)  #: Jaco² shoulder (DH D1) in the base frame
    reach_m: float = 0.9
    min_reach_m: float = 0.2
    keep_out: tuple = field(default_factory=_default_keep_out)
    max_speed_m_s: float = 0.1
    max_angular_speed_rad_s: float = 0.6
    allowed_trackers: tuple[str, ...] = ()  #: empty: any tracker id (identity is enforced by Zenoh ACLs)

    def __post_init__(self):
        for name in ("max_age_ms", "max_clock_skew_ms"):
            if getattr(self, name) < 0:
                raise ValueError(f"safety.{name} must be >= 0")
        for name in ("min_goal_interval_s", "min_command_interval_s", "reach_m", "min_reach_m"):
            value = getattr(self, name)
            if not np.isfinite(value) or value < 0:
                raise ValueError(f"safety.{name} must be a finite number >= 0, got {value}")
        lo, hi = np.asarray(self.workspace_min_m, float), np.asarray(self.workspace_max_m, float)
        if lo.shape != (3,) or hi.shape != (3,) or np.any(lo >= hi):
            raise ValueError("safety.workspace_min_m must be below safety.workspace_max_m on every axis")
        if self.min_reach_m >= self.reach_m:
            raise ValueError("safety.min_reach_m must be below safety.reach_m")
        if not 0 < self.max_speed_m_s <= HARD_MAX_SPEED_M_S:
            raise ValueError(f"safety.max_speed_m_s must be in (0, {HARD_MAX_SPEED_M_S}], got {self.max_speed_m_s}")
        if not 0 < self.max_angular_speed_rad_s <= HARD_MAX_ANGULAR_SPEED_RAD_S:
            raise ValueError(f"safety.max_angular_speed_rad_s must be in (0, {HARD_MAX_ANGULAR_SPEED_RAD_S}], "
                             f"got {self.max_angular_speed_rad_s}")
        for volume in self.keep_out:
            if not isinstance(volume, (KeepOutBox, KeepOutCylinder)):
                raise ValueError(f"safety.keep_out entries must be boxes or cylinders, got {volume!r}")

    @property
    def limits(self) -> MotionLimits:
        return MotionLimits(max_speed_m_s=self.max_speed_m_s, max_angular_speed_rad_s=self.max_angular_speed_rad_s)


@dataclass(frozen=True)
class EnvelopeState:
    """What the envelope remembers between calls: the last sequence per tracker, the last acceptances."""

    last_goal_sequence: MappingProxyType = field(default_factory=lambda: MappingProxyType({}))
    last_command_sequence: MappingProxyType = field(default_factory=lambda: MappingProxyType({}))
    last_goal_accepted_s: float = float("-inf")
    last_command_accepted_s: float = float("-inf")
    #: Unix ns when the arm last became ready: anything decided before it was meant for a previous run (a
    #: daemon restarted mid-motion, an arm recovered from a fault) and is refused however young it is.
    not_before_unix_ns: int = 0


@dataclass(frozen=True)
class Verdict:
    accepted: bool
    check: str  #: "ok" or the name of the failed check
    reason: str
    limits: MotionLimits | None = None

    def __bool__(self) -> bool:
        return self.accepted


def _refuse(check: str, reason: str) -> Verdict:
    return Verdict(False, check, reason)


def _with(mapping: MappingProxyType, key: str, value: int) -> MappingProxyType:
    return MappingProxyType({**mapping, key: value})


def _freshness(t_unix_ns: int, ttl_ms: int, now_unix_ns: int, config: EnvelopeConfig) -> str:
    age_ms = (now_unix_ns - t_unix_ns) / 1e6
    if age_ms < -config.max_clock_skew_ms:
        return f"dated {-age_ms:.0f} ms in the future (clock skew above {config.max_clock_skew_ms} ms)"
    limit = min(config.max_age_ms, ttl_ms)
    if age_ms > limit:
        return f"{age_ms:.0f} ms old (limit {limit} ms)"
    return ""


def _inside_keep_out(points_m: np.ndarray, config: EnvelopeConfig) -> str:
    for volume in config.keep_out:
        if np.any(volume.contains(points_m)):
            return volume.name
    return ""


def _path_crossing(start: np.ndarray, end: np.ndarray, config: EnvelopeConfig) -> str:
    """The keep-out volume the straight path start → end enters, '' if none (the first one met along it).

    An arm that starts inside a volume (e.g. resting low over the table) may leave it, and the volumes it
    passes straight into from there (they touch or overlap it): it may not enter one after that.
    """
    left_at, spans = -1.0, []  # left_at: where the path leaves the volumes the arm starts in (-1: starts in none)
    for volume in config.keep_out:
        span = volume.segment_span(start, end, grow_m=_TOUCH_M)
        if volume.contains(start)[0]:
            left_at = max(left_at, span[1])
            continue
        if span is not None and span[0] == 0.0:
            # The arm stands outside the volume but within _TOUCH_M of it: whether it goes in is for the volume
            # itself to say (grown, it would count as entering even when the arm moves away).
            span = volume.segment_span(start, end)
        if span is not None:
            spans.append((*span, volume.name))
    for t_in, t_out, name in sorted(spans, key=lambda span: span[0]):
        if t_in > left_at:
            return name
        left_at = max(left_at, t_out)
    return ""


def check_goal(goal: GoalPose, state: EnvelopeState, config: EnvelopeConfig, *, now_unix_ns: int,
               now_monotonic_s: float, arm_position_m=None) -> tuple[Verdict, EnvelopeState]:
    """Judge one decoded goal. Returns the verdict and the envelope's next state.

    Parameters
    ----------
    goal : GoalPose
        Already validated by its constructor (finite numbers, unit quaternion).
    state : EnvelopeState
    config : EnvelopeConfig
    now_unix_ns : int
        The robot computer's Unix clock (freshness).
    now_monotonic_s : float
        The daemon's monotonic clock (rate limit).
    arm_position_m : (3,) float or None
        Current tool position (base frame), for the path check; None → refused (nothing moves blind).
    """
    if not isinstance(goal, GoalPose):
        return _refuse("schema", f"expected a GoalPose, got {type(goal).__name__}"), state
    if config.allowed_trackers and goal.tracker_id not in config.allowed_trackers:
        return _refuse("tracker", f"tracker {goal.tracker_id!r} is not allowed"), state
    if goal.frame_id != WORLD_FRAME:
        return _refuse("frame", f"frame {goal.frame_id!r} is not {WORLD_FRAME!r}"), state
    stale = _freshness(goal.t_unix_ns, goal.ttl_ms, now_unix_ns, config)
    if stale:
        return _refuse("freshness", f"goal {goal.sequence} is {stale}"), state
    if goal.t_unix_ns < state.not_before_unix_ns:
        return _refuse("freshness", f"goal {goal.sequence} was decided before the arm became ready "
                                    f"(a previous run's goal)"), state
    last = state.last_goal_sequence.get(goal.tracker_id)
    if last is not None and goal.sequence <= last:
        return _refuse("sequence", f"goal {goal.sequence} replays or precedes goal {last}"), state
    state = replace(state, last_goal_sequence=_with(state.last_goal_sequence, goal.tracker_id, goal.sequence))
    since = now_monotonic_s - state.last_goal_accepted_s
    if since < config.min_goal_interval_s:
        return _refuse("rate", f"goal {goal.sequence} comes {since:.2f} s after the previous one "
                               f"(minimum {config.min_goal_interval_s:.2f} s)"), state

    position = np.asarray(goal.position_m, dtype=np.float64)
    lo, hi = np.asarray(config.workspace_min_m), np.asarray(config.workspace_max_m)
    if np.any(position < lo) or np.any(position > hi):
        return _refuse("workspace", f"goal {goal.sequence} at {np.round(position, 3).tolist()} m is outside the "
                                    f"workspace box {lo.tolist()}…{hi.tolist()}"), state
    distance = float(np.linalg.norm(position - np.asarray(config.shoulder_m)))
    if distance > config.reach_m:
        return _refuse("reach", f"goal {goal.sequence} is {distance:.3f} m from the shoulder "
                                f"(reach {config.reach_m:.2f} m)"), state
    if distance < config.min_reach_m:
        return _refuse("reach", f"goal {goal.sequence} is {distance:.3f} m from the shoulder, closer than "
                                f"{config.min_reach_m:.2f} m"), state
    volume = _inside_keep_out(position[None, :], config)
    if volume:
        return _refuse("keep_out", f"goal {goal.sequence} is inside the keep-out volume {volume!r}"), state
    if arm_position_m is None:
        return _refuse("arm", f"goal {goal.sequence}: the arm's position is unknown"), state
    start = np.asarray(arm_position_m, dtype=np.float64).reshape(-1)
    if (start.shape != (3,) or not np.all(np.isfinite(start))
            or np.max(np.abs(start - np.asarray(config.shoulder_m))) > _MAX_ARM_DISTANCE_M):
        return _refuse("arm", f"goal {goal.sequence}: the arm's position {start.tolist()} is not valid"), state
    crossed = _path_crossing(start, position, config)
    if crossed:
        return _refuse("path", f"goal {goal.sequence}: the straight path from the arm crosses {crossed!r}"), state
    state = replace(state, last_goal_accepted_s=now_monotonic_s)
    return Verdict(True, "ok", f"goal {goal.sequence} accepted", config.limits), state


def check_command(command: ArmCommand, state: EnvelopeState, config: EnvelopeConfig, *, now_unix_ns: int,
                  now_monotonic_s: float) -> tuple[Verdict, EnvelopeState]:
    """Judge one decoded command (stop, home, gripper). A fresh STOP is never rate limited."""
    if not isinstance(command, ArmCommand):
        return _refuse("schema", f"expected an ArmCommand, got {type(command).__name__}"), state
    if config.allowed_trackers and command.tracker_id not in config.allowed_trackers:
        return _refuse("tracker", f"tracker {command.tracker_id!r} is not allowed"), state
    stale = _freshness(command.t_unix_ns, command.ttl_ms, now_unix_ns, config)
    if stale:
        return _refuse("freshness", f"command {command.sequence} ({command.kind.value}) is {stale}"), state
    if command.kind.value != "stop" and command.t_unix_ns < state.not_before_unix_ns:
        return _refuse("freshness", f"command {command.sequence} ({command.kind.value}) was decided before the "
                                    f"arm became ready (a previous run's command)"), state
    last = state.last_command_sequence.get(command.tracker_id)
    if last is not None and command.sequence <= last:
        return _refuse("sequence", f"command {command.sequence} replays or precedes command {last}"), state
    state = replace(state, last_command_sequence=_with(state.last_command_sequence, command.tracker_id,
                                                       command.sequence))
    since = now_monotonic_s - state.last_command_accepted_s
    if command.kind.value != "stop" and since < config.min_command_interval_s:
        return _refuse("rate", f"command {command.sequence} comes {since:.2f} s after the previous one"), state
    state = replace(state, last_command_accepted_s=now_monotonic_s)
    return Verdict(True, "ok", f"command {command.sequence} ({command.kind.value}) accepted", config.limits), state
