"""Firmware-like motion profiles, one 10 ms control cycle at a time (the Jaco² DSP loop runs at 100 Hz).

A cartesian goal is approached from rest along a straight line in position and the geodesic (slerp) in
orientation, with one synchronised profile: both parts start, cruise and finish together, the speed and
acceleration caps of whichever part is slower shaping the shared profile (trapezoidal, or triangular on
short moves). A new goal simply replaces the old one: the next step starts from the present state,
velocity included, so the velocity never jumps; the path then bends smoothly towards the new goal.

Every step is a bounded velocity change: ``|Δv| ≤ a_max · dt`` and ``|Δω| ≤ α_max · dt`` hold exactly
between consecutive samples, and the commanded speed never rises above the caps (a lower cap than the
present speed is reached by decelerating). Braking follows the discrete-time stopping curve, so the motion
lands on the goal and comes to rest without overshoot.

Angular velocities are in the base frame: ``R_next = Exp(ω · dt) · R``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from robot_daemon.arm import MotionLimits
from robot_daemon.kinova import firmware
from shared.geometry import check_rotation_matrix, matrix_from_rotvec, rotvec_from_matrix

__all__ = [
    "FIRMWARE_DT_S",
    "MAX_ACCEL_M_S2",
    "MAX_ANGULAR_ACCEL_RAD_S2",
    "firmware_limits",
    "CartesianState",
    "CartesianGoal",
    "step_toward",
    "step_stop",
    "has_arrived",
    "JointState",
    "step_joints_toward",
    "step_joints_stop",
]

FIRMWARE_DT_S = 0.01
#: The firmware's cartesian accelerations (Kinova, kinova-ros issue #380).
MAX_ACCEL_M_S2 = 0.64
MAX_ANGULAR_ACCEL_RAD_S2 = 2.75

#: Below this a remaining distance (m or rad) counts as none: it no longer constrains the shared profile.
_NEGLIGIBLE = 1e-12


def firmware_limits(limits: MotionLimits) -> MotionLimits:
    """``limits`` as the firmware applies them: speeds clamped into the ranges it accepts (0.04–0.2 m/s,
    0.16–1.07 rad/s), accelerations capped at its own. ``SimArm.move_to``, like ``KinovaArm``, refuses speeds below
    the minimum before they get here: raising a limit would move the arm faster than asked.

    Raises ``ValueError`` naming the field for anything but a positive finite number.
    """
    if not isinstance(limits, MotionLimits):
        raise ValueError(f"limits must be a MotionLimits, got {type(limits).__name__}")
    for name in ("max_speed_m_s", "max_angular_speed_rad_s", "max_accel_m_s2", "max_angular_accel_rad_s2"):
        value = getattr(limits, name)
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
            raise ValueError(f"limits.{name} must be a positive finite number, got {value!r}")
    (speed_low, speed_high) = firmware.TRANSLATION_SPEED_RANGE_M_S
    (angular_low, angular_high) = firmware.ORIENTATION_SPEED_RANGE_RAD_S
    return MotionLimits(
        max_speed_m_s=min(max(float(limits.max_speed_m_s), speed_low), speed_high),
        max_angular_speed_rad_s=min(max(float(limits.max_angular_speed_rad_s), angular_low), angular_high),
        max_accel_m_s2=min(float(limits.max_accel_m_s2), MAX_ACCEL_M_S2),
        max_angular_accel_rad_s2=min(float(limits.max_angular_accel_rad_s2), MAX_ANGULAR_ACCEL_RAD_S2),
    )


def _check_vector(value, size: int, name: str) -> np.ndarray:
    array = np.asarray(value, dtype=np.float64)
    if array.shape != (size,):
        raise ValueError(f"{name} must have shape ({size},), got {array.shape}")
    if not np.all(np.isfinite(array)):
        raise ValueError(f"{name} contains non-finite values: {array.tolist()}")
    return array


def _check_dt(dt_s: float) -> float:
    if not (isinstance(dt_s, (int, float)) and np.isfinite(dt_s) and dt_s > 0):
        raise ValueError(f"dt_s must be a positive finite number, got {dt_s!r}")
    return float(dt_s)


@dataclass(frozen=True)
class CartesianState:
    """The tool's commanded state at one control cycle.

    Attributes
    ----------
    position_m : (3,) float64
        Tool point in the base frame, metres.
    R_base_tool : (3, 3) float64
        Tool orientation in the base frame.
    velocity_m_s : (3,) float64
        Tool-point velocity in the base frame.
    angular_velocity_rad_s : (3,) float64
        Angular velocity in the base frame.
    """

    position_m: np.ndarray
    R_base_tool: np.ndarray
    velocity_m_s: np.ndarray
    angular_velocity_rad_s: np.ndarray

    @classmethod
    def at_rest(cls, position_m, R_base_tool) -> "CartesianState":
        """A state holding still at ``position_m`` (3,) with orientation ``R_base_tool`` (3, 3)."""
        return cls(
            position_m=_check_vector(position_m, 3, "position_m"),
            R_base_tool=check_rotation_matrix(R_base_tool, name="R_base_tool"),
            velocity_m_s=np.zeros(3),
            angular_velocity_rad_s=np.zeros(3),
        )

    @property
    def is_at_rest(self) -> bool:
        return not (np.any(self.velocity_m_s) or np.any(self.angular_velocity_rad_s))


@dataclass(frozen=True)
class CartesianGoal:
    """Where to go and under which limits. Build with ``CartesianGoal.of``: it validates, and holds the limits
    as the firmware applies them (``firmware_limits``)."""

    position_m: np.ndarray
    R_base_tool: np.ndarray
    limits: MotionLimits

    @classmethod
    def of(cls, position_m, R_base_tool, limits: MotionLimits) -> "CartesianGoal":
        return cls(
            position_m=_check_vector(position_m, 3, "position_m"),
            R_base_tool=check_rotation_matrix(R_base_tool, name="R_base_tool"),
            limits=firmware_limits(limits),
        )


def _norm(vector: np.ndarray) -> float:
    return math.sqrt(float(vector @ vector))


def _braking_rate(accel_rate: float, dt: float) -> float:
    """Fastest rate (fraction of the remaining distance per second) that can still stop exactly on the goal.

    In units of ``a·dt`` for speed and ``a·dt²`` for distance, braking one step at a time from speed ``k``
    covers the triangular number ``T_k = k(k+1)/2``. Between triangular numbers the speed is interpolated
    linearly, which keeps the curve self-consistent: from any point on it, the next step (one unit slower)
    lands on it again, and below ``T_1 = 1`` the step is the remaining distance itself, so the motion lands
    on the goal with no overshoot.
    """
    x = 1.0 / (accel_rate * dt * dt)  # the remaining fraction, 1, in units of a·dt²
    k = math.floor((math.sqrt(1.0 + 8.0 * x) - 1.0) / 2.0)
    if k == 0:
        return 1.0 / dt
    speed = k + (x - k * (k + 1) / 2.0) / (k + 1)
    return accel_rate * dt * speed


def _synchronised_velocities(errors, velocities, max_speeds, max_accels, dt: float):
    """One step of the shared profile for several parts (each a vector error and velocity).

    Every part moves along its own error at the same fraction of its remaining distance per second, so the
    parts arrive together; that fraction is capped by each part's speed limit, and by the discrete stopping
    curve of the part whose acceleration is most constraining. The velocity change is scaled by one common
    factor so that no part exceeds its acceleration. Returns the new velocities and whether the step lands
    exactly on the goal.
    """
    distances = [_norm(e) for e in errors]
    active = [i for i, d in enumerate(distances) if d > _NEGLIGIBLE]
    if active:
        rate_cap = min(max_speeds[i] / distances[i] for i in active)
        accel_rate = min(max_accels[i] / distances[i] for i in active)
        rate = min(rate_cap, _braking_rate(accel_rate, dt))
        desired = [rate * e for e in errors]
    else:
        rate = 0.0
        desired = [np.zeros_like(e) for e in errors]
    changes = [d - v for d, v in zip(desired, velocities)]
    scale = 1.0
    for change, accel in zip(changes, max_accels):
        norm = _norm(change)
        if norm > accel * dt:
            scale = min(scale, accel * dt / norm)
    new_velocities = [v + scale * c for v, c in zip(velocities, changes)]
    if active:
        lands = scale == 1.0 and rate * dt >= 1.0 - 1e-9
    else:  # within rounding of the goal: it has landed once it is at rest
        lands = not any(np.any(v) for v in new_velocities)
    return new_velocities, lands


def step_toward(state: CartesianState, goal: CartesianGoal, *, dt_s: float = FIRMWARE_DT_S) -> CartesianState:
    """The state one control cycle later, moving towards ``goal`` under ``goal.limits``."""
    dt = _check_dt(dt_s)
    limits = goal.limits
    position_error = goal.position_m - state.position_m
    rotation_error = rotvec_from_matrix(goal.R_base_tool @ state.R_base_tool.T)
    (velocity, angular_velocity), lands = _synchronised_velocities(
        [position_error, rotation_error],
        [state.velocity_m_s, state.angular_velocity_rad_s],
        [limits.max_speed_m_s, limits.max_angular_speed_rad_s],
        [limits.max_accel_m_s2, limits.max_angular_accel_rad_s2],
        dt,
    )
    if lands:
        # The step is exactly the remaining error: land on the goal without rounding residue.
        return CartesianState(goal.position_m.copy(), goal.R_base_tool.copy(), velocity, angular_velocity)
    return _integrate(state, velocity, angular_velocity, dt)


def step_stop(state: CartesianState, limits: MotionLimits, *, dt_s: float = FIRMWARE_DT_S) -> CartesianState:
    """The state one control cycle later, braking to rest in a straight line at the full accelerations."""
    dt = _check_dt(dt_s)
    velocity = _brake(state.velocity_m_s, limits.max_accel_m_s2 * dt)
    angular_velocity = _brake(state.angular_velocity_rad_s, limits.max_angular_accel_rad_s2 * dt)
    return _integrate(state, velocity, angular_velocity, dt)


def has_arrived(state: CartesianState, goal: CartesianGoal) -> bool:
    """True once ``state`` rests exactly on ``goal`` (the profile's end, not a tolerance)."""
    return (
        state.is_at_rest
        and np.array_equal(state.position_m, goal.position_m)
        and np.array_equal(state.R_base_tool, goal.R_base_tool)
    )


def _brake(velocity: np.ndarray, max_change: float) -> np.ndarray:
    speed = _norm(velocity)
    if speed <= max_change:
        return np.zeros_like(velocity)
    return velocity * (1.0 - max_change / speed)


def _integrate(state: CartesianState, velocity, angular_velocity, dt: float) -> CartesianState:
    return CartesianState(
        position_m=state.position_m + velocity * dt,
        R_base_tool=matrix_from_rotvec(angular_velocity * dt) @ state.R_base_tool,
        velocity_m_s=velocity,
        angular_velocity_rad_s=angular_velocity,
    )


# --- joint space (the Home move) ------------------------------------------------------------------------


@dataclass(frozen=True)
class JointState:
    """Joint angles ``q_rad`` (N,) and rates ``qdot_rad_s`` (N,)."""

    q_rad: np.ndarray
    qdot_rad_s: np.ndarray

    @property
    def is_at_rest(self) -> bool:
        return not np.any(self.qdot_rad_s)


def step_joints_toward(state: JointState, q_goal_rad, max_speed_rad_s, max_accel_rad_s2, *,
                       dt_s: float = FIRMWARE_DT_S) -> JointState:
    """One control cycle of a synchronised joint-space move (all joints start and finish together).

    ``max_speed_rad_s`` and ``max_accel_rad_s2`` are per joint, shape (N,) or scalars.
    """
    dt = _check_dt(dt_s)
    n = state.q_rad.shape[0]
    q_goal = _check_vector(q_goal_rad, n, "q_goal_rad")
    speeds = np.broadcast_to(np.asarray(max_speed_rad_s, dtype=np.float64), (n,))
    accels = np.broadcast_to(np.asarray(max_accel_rad_s2, dtype=np.float64), (n,))
    if not (np.all(speeds > 0) and np.all(accels > 0) and np.all(np.isfinite(speeds)) and np.all(np.isfinite(accels))):
        raise ValueError(f"joint speed and acceleration limits must be positive, got {speeds}, {accels}")
    errors = [np.array([e]) for e in q_goal - state.q_rad]
    velocities = [np.array([v]) for v in state.qdot_rad_s]
    new, lands = _synchronised_velocities(errors, velocities, list(speeds), list(accels), dt)
    qdot = np.concatenate(new)
    if lands:
        return JointState(q_goal.copy(), qdot)
    return JointState(state.q_rad + qdot * dt, qdot)


def step_joints_stop(state: JointState, max_accel_rad_s2, *, dt_s: float = FIRMWARE_DT_S) -> JointState:
    """One control cycle braking every joint to rest at its own acceleration (N,) or scalar."""
    dt = _check_dt(dt_s)
    accels = np.broadcast_to(np.asarray(max_accel_rad_s2, dtype=np.float64), state.qdot_rad_s.shape)
    change = np.clip(state.qdot_rad_s, -accels * dt, accels * dt)
    qdot = state.qdot_rad_s - change
    return JointState(state.q_rad + qdot * dt, qdot)
