"""``SimArm``: a simulated Jaco² behind the ``Arm`` protocol, moving the way the firmware moves.

Each 10 ms firmware cycle takes the next point of a cartesian trajectory (straight line, slerp, speed and
acceleration limits, ``robot_daemon.trajectory``), solves inverse kinematics for it seeded with the present
joints, and checks the result: IK converged, joints inside their limits, not near a singularity, no joint
asked to jump (the blow-up that announces one). If a check fails the arm **stops there**, silently as the
firmware does (Kinova, kinova-ros issue #149); the snapshot then says ``STALLED`` with the reason in
``detail``. The stop is immediate: the firmware checks each next point, it does not look ahead.

Time is simulated: it advances only through ``poll(t_monotonic_s)``, which integrates whole 10 ms cycles up
to ``t``; tests step time themselves and never sleep. With a ``clock`` (a callable returning the same
monotonic seconds), commands first catch the simulation up to ``clock()``, so a goal takes effect when it
was given rather than at the last poll.

A goal is ``REACHED`` once the measured pose is within 1 cm and 2° (geodesic angle) of it, as the Kinova
backend judges it; the arm then settles on the goal exactly. Speed limits outside the firmware's accepted
ranges are clamped into them, as ``KinovaArm`` sends them.

``home()`` is a joint-space move to the model's home angles (as the arm's Home is), ``stop()`` brakes at
the active accelerations, fingers move at about 1.2 s for full travel. ``inject_fault`` makes the arm
misbehave the ways a daemon must survive: ``"usb"`` (link lost: every snapshot reports ``healthy=False``;
the arm's own controller goes on with the motion it has, as the firmware executes its trajectory FIFO without a
host; commands are accepted and ignored, as the vendor setters report success without an arm; ``connect``
raises ``ArmInitError``, no arm being found), ``"timeout"`` (every call raises ``ArmTimeout``, like a hung
worker), ``"init"`` (``connect`` raises ``ArmInitError``). ``connect`` stops whatever motion is left and reports
``IDLE``, as a fresh ``InitAPI`` + ``EraseAllTrajectories`` does on the arm.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from robot_daemon import jaco2_kinematics as kin
from robot_daemon import trajectory as traj
from robot_daemon.arm import (
    FINGER_CLOSED,
    FINGER_OPEN,
    ArmInitError,
    ArmOperationError,
    ArmSnapshot,
    ArmTimeout,
    MotionLimits,
    MotionStatus,
)
from robot_daemon.kinova import firmware
from shared.geometry import check_unit_quat, matrix_from_quat, quat_from_matrix, rotation_angle_between

__all__ = [
    "SimArm",
    "FAULTS",
    "FINGER_SPEED_PER_S",
]

FAULTS = ("usb", "timeout", "init")
#: Full finger travel (0 → 6800) in about 1.2 s.
FINGER_SPEED_PER_S = 5600.0
#: kinova-ros' default joint speed for angular moves, used for Home; the base joint's acceleration.
_HOME_JOINT_SPEED_RAD_S = math.radians(20.0)
_HOME_JOINT_ACCEL_RAD_S2 = math.radians(200.0)
#: A cartesian step asking a joint for more than this is a near-singular blow-up or a jump to another IK
#: branch. It is a blow-up detector, not the actuators' speed: fast orientation changes at the firmware's
#: caps legitimately need 100–200 °/s at the wrist, and how the firmware treats its joint speed limits in
#: cartesian mode is not documented, so it is not modelled.
_MAX_JOINT_SPEED_RAD_S = np.full(6, 2.0 * np.pi)
#: Below this ``singularity_measure`` (m/rad) the arm stops: a stand-in for the firmware's singularity check,
#: whose threshold is not published. The open workspace sits at 10–60 mm/rad.
_MIN_SINGULARITY_M = 2e-3
_IK_ACCEPT_M = 1e-4  # a not-quite-converged cycle still counts within 0.1 mm and 0.05°
_IK_ACCEPT_RAD = math.radians(0.06)
_DT = traj.FIRMWARE_DT_S


def _check_finite_vector(value, size: int, name: str) -> np.ndarray:
    try:
        array = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be {size} numbers, got {value!r}") from None
    if array.shape != (size,) or not np.all(np.isfinite(array)):
        raise ValueError(f"{name} must be {size} finite numbers, got {value!r}")
    return array


def _wrap_rad(angle):
    """Angle(s) wrapped into (−π, π]."""
    return np.pi - np.mod(np.pi - angle, 2.0 * np.pi)


class SimArm:
    """Simulated Jaco² (see the module docstring). Implements ``robot_daemon.arm.Arm``.

    Parameters
    ----------
    model : str
        ``"j2n6s300"`` (default) or ``"j2s6s300"``.
    clock : callable returning float seconds, optional
        The caller's monotonic clock; when given, commands catch the simulation up to ``clock()`` first.
    start_q_rad : (6,) array_like, optional
        Initial joint angles (radians); the model's home angles by default. Must lie inside the joint limits.
    start_fingers : (3,) array_like
        Initial finger positions, 0 (open) … 6800 (closed).
    finger_speed_per_s : float
        Finger speed in finger units per second.
    max_joint_speed_rad_s : (6,) array_like
        Fastest joint rate a cartesian step may ask for before the arm stops (a jump detector; 360 °/s).
    min_singularity_m : float
        Smallest ``jaco2_kinematics.singularity_measure`` a cartesian step may reach before the arm stops.
    """

    backend_name = "sim"

    def __init__(
        self,
        *,
        model: str = "j2n6s300",
        clock: Callable[[], float] | None = None,
        start_q_rad=None,
        start_fingers=(FINGER_OPEN, FINGER_OPEN, FINGER_OPEN),
        finger_speed_per_s: float = FINGER_SPEED_PER_S,
        max_joint_speed_rad_s=_MAX_JOINT_SPEED_RAD_S,
        min_singularity_m: float = _MIN_SINGULARITY_M,
    ):
        self._model = kin.model_by_name(model)
        if clock is not None and not callable(clock):
            raise ValueError(f"clock must be callable, got {type(clock).__name__}")
        self._clock = clock
        q = self._model.home_q_rad.copy() if start_q_rad is None else kin.check_joint_angles(start_q_rad,
                                                                                              name="start_q_rad")
        violation = kin.joint_limit_violation(q, model=self._model)
        if violation:
            raise ValueError(f"start_q_rad is outside the joint limits: {violation}")
        self._fingers = self._check_fingers(start_fingers, "start_fingers")
        self._finger_goal = self._fingers.copy()
        if not (math.isfinite(finger_speed_per_s) and finger_speed_per_s > 0):
            raise ValueError(f"finger_speed_per_s must be positive, got {finger_speed_per_s!r}")
        self._finger_step = finger_speed_per_s * _DT
        self._max_joint_step_rad = _check_finite_vector(max_joint_speed_rad_s, 6, "max_joint_speed_rad_s") * _DT
        if np.any(self._max_joint_step_rad <= 0):
            raise ValueError(f"max_joint_speed_rad_s must be positive, got {max_joint_speed_rad_s!r}")
        if not (math.isfinite(min_singularity_m) and min_singularity_m >= 0):
            raise ValueError(f"min_singularity_m must be >= 0, got {min_singularity_m!r}")
        self._min_singularity_m = float(min_singularity_m)

        self._connected = False
        self._fault: str | None = None
        self._t_sim: float | None = None  # time of the last integrated firmware cycle
        self._status = MotionStatus.IDLE
        self._detail = ""
        self._set_joints_at_rest(q)
        self._mode = "hold"  # "hold" | "goal" | "brake" | "home" | "brake_joints"
        self._goal: traj.CartesianGoal | None = None
        self._brake_limits = MotionLimits()
        self._home_goal = q

    # --- Arm protocol ---------------------------------------------------------------------------------

    def connect(self) -> None:
        self._check_timeout("connect")
        if self._fault == "init":
            raise ArmInitError("simulated initialisation failure", function="connect")
        if self._fault == "usb":
            raise ArmInitError("simulated USB link lost: no arm found", function="connect")
        if self._t_sim is not None:  # a reconnect: the fresh worker erases the FIFO where the arm is
            self._halt()
            self._goal = None
            self._set_status(MotionStatus.IDLE)
        self._connected = True

    def close(self) -> None:
        self._connected = False

    def poll(self, t_monotonic_s: float) -> ArmSnapshot:
        self._check_usable("poll")
        self._advance_to(self._check_time(t_monotonic_s))
        T = self._T_base_tool
        healthy = self._fault != "usb"
        return ArmSnapshot(
            t_monotonic_s=float(t_monotonic_s),
            position_m=tuple(float(x) for x in T[:3, 3]),
            orientation_wxyz=tuple(float(x) for x in quat_from_matrix(T[:3, :3])),
            fingers=tuple(float(f) for f in self._fingers),
            status=self._status,
            healthy=healthy,
            detail=self._detail if healthy else "simulated USB link lost",
            joint_angles_rad=tuple(float(x) for x in self._q),
        )

    def move_to(self, position_m, orientation_wxyz, limits: MotionLimits) -> None:
        self._check_usable("move_to")
        position = _check_finite_vector(position_m, 3, "position_m")
        R_goal = matrix_from_quat(check_unit_quat(orientation_wxyz, name="orientation_wxyz"))
        goal = traj.CartesianGoal.of(position, R_goal, limits)
        too_slow = firmware.slower_than_firmware(limits.max_speed_m_s, limits.max_angular_speed_rad_s)
        if too_slow:  # as KinovaArm: the firmware cannot, and going faster than asked is not an option
            raise ArmOperationError(f"{too_slow}, so the goal is refused")
        if self._ignores_commands():
            return
        if self._mode in ("home", "brake_joints"):
            self._cart = self._cartesian_state_from_joints()
        self._goal = goal
        self._brake_limits = goal.limits
        self._mode = "goal"
        self._set_status(MotionStatus.MOVING)

    def stop(self) -> None:
        self._check_usable("stop")
        if self._ignores_commands():
            return
        self._mode = {"goal": "brake", "brake": "brake", "home": "brake_joints",
                      "brake_joints": "brake_joints"}.get(self._mode, "hold")
        self._goal = None
        self._set_status(MotionStatus.STOPPED)

    def home(self) -> None:
        self._check_usable("home")
        if self._ignores_commands():
            return
        # Continuous joints take the short way round instead of unwinding whole turns.
        delta = self._model.home_q_rad - self._q
        delta = np.where(self._model.limited, delta, _wrap_rad(delta))
        self._home_goal = self._q + delta
        self._goal = None
        self._mode = "home"
        self._set_status(MotionStatus.HOMING)

    def set_fingers(self, fingers) -> None:
        self._check_usable("set_fingers")
        goal = self._check_fingers(fingers, "fingers")
        if self._ignores_commands():
            return
        self._finger_goal = goal

    # --- simulation controls ----------------------------------------------------------------------------

    def inject_fault(self, kind: str | None) -> None:
        """Start misbehaving as ``kind`` (one of ``FAULTS``), or behave again with ``None``."""
        if kind is not None and kind not in FAULTS:
            raise ValueError(f"unknown fault {kind!r}; known: {FAULTS}")
        self._fault = kind

    @property
    def model(self) -> kin.Jaco2Model:
        return self._model

    # --- internals --------------------------------------------------------------------------------------

    @staticmethod
    def _check_fingers(fingers, name: str) -> np.ndarray:
        values = _check_finite_vector(fingers, 3, name)
        if np.any(values < FINGER_OPEN) or np.any(values > FINGER_CLOSED):
            raise ValueError(f"{name} must lie in [{FINGER_OPEN:g}, {FINGER_CLOSED:g}], got {values.tolist()}")
        return values

    def _check_timeout(self, function: str) -> None:
        if self._fault == "timeout":
            raise ArmTimeout("simulated arm did not answer", function=function)

    def _check_usable(self, function: str) -> None:
        self._check_timeout(function)
        if not self._connected:
            raise ArmOperationError("SimArm is not connected", function=function)
        if self._clock is not None and function != "poll":
            self._advance_to(self._check_time(self._clock()))

    def _ignores_commands(self) -> bool:
        return self._fault == "usb"

    def _check_time(self, t_s) -> float:
        if isinstance(t_s, bool) or not isinstance(t_s, (int, float)) or not math.isfinite(t_s):
            raise ValueError(f"t_monotonic_s must be a finite number, got {t_s!r}")
        if self._t_sim is not None and t_s < self._t_sim - 1e-9:
            raise ValueError(f"time went backwards: {t_s} s after {self._t_sim} s")
        return float(t_s)

    def _set_status(self, status: MotionStatus, detail: str = "") -> None:
        self._status = status
        self._detail = detail

    def _set_joints_at_rest(self, q: np.ndarray) -> None:
        self._q = q
        self._qdot = np.zeros(6)
        self._T_base_tool = kin.forward(q, model=self._model)
        self._cart = traj.CartesianState.at_rest(self._T_base_tool[:3, 3], self._T_base_tool[:3, :3])

    def _cartesian_state_from_joints(self) -> traj.CartesianState:
        twist = kin.jacobian(self._q, model=self._model) @ self._qdot
        return traj.CartesianState(self._T_base_tool[:3, 3].copy(), self._T_base_tool[:3, :3].copy(),
                                   twist[:3], twist[3:])

    def _halt(self) -> None:
        """Stop dead where the arm is (the firmware's reaction to a failed check)."""
        self._set_joints_at_rest(self._q)
        self._mode = "hold"

    def _is_still(self) -> bool:
        return self._mode == "hold" and np.array_equal(self._fingers, self._finger_goal)

    def _advance_to(self, t_s: float) -> None:
        if self._t_sim is None or self._is_still():
            self._t_sim = t_s
            return
        while self._t_sim + _DT <= t_s + 1e-9:
            self._t_sim += _DT
            self._step()
            if self._is_still():
                self._t_sim = t_s
                return

    def _step(self) -> None:
        self._fingers += np.clip(self._finger_goal - self._fingers, -self._finger_step, self._finger_step)
        if self._mode == "goal":
            self._cartesian_step(traj.step_toward(self._cart, self._goal))
        elif self._mode == "brake":
            self._cartesian_step(traj.step_stop(self._cart, self._brake_limits))
        elif self._mode == "home":
            self._joint_step(traj.step_joints_toward(traj.JointState(self._q, self._qdot), self._home_goal,
                                                     _HOME_JOINT_SPEED_RAD_S, _HOME_JOINT_ACCEL_RAD_S2))
        elif self._mode == "brake_joints":
            self._joint_step(traj.step_joints_stop(traj.JointState(self._q, self._qdot), _HOME_JOINT_ACCEL_RAD_S2))

    def _joint_step(self, state: traj.JointState) -> None:
        self._q, self._qdot = state.q_rad, state.qdot_rad_s
        self._T_base_tool = kin.forward(self._q, model=self._model)
        if self._mode == "home" and state.is_at_rest and np.array_equal(self._q, self._home_goal):
            self._set_joints_at_rest(self._q)
            self._mode = "hold"
            self._set_status(MotionStatus.IDLE)
        elif self._mode == "brake_joints" and state.is_at_rest:
            self._set_joints_at_rest(self._q)
            self._mode = "hold"

    def _cartesian_step(self, candidate: traj.CartesianState) -> None:
        T_next = np.eye(4)
        T_next[:3, :3] = candidate.R_base_tool
        T_next[:3, 3] = candidate.position_m
        problem = ""
        # Seeded with the joints extrapolated one cycle, the solve usually takes a single step. 10 µm and
        # 0.006° are far inside the arrival tolerance and do not accumulate: every cycle solves for the
        # trajectory's absolute pose.
        result = kin.inverse(T_next, self._q + self._qdot * _DT, model=self._model, tol_m=1e-5, tol_rad=1e-4,
                             max_iterations=20)
        # Where the solve converges slowly (an ill-conditioned wrist) its best configuration can still be
        # far inside the arrival tolerance: a cycle off by 0.03 mm / 0.05° is a pose the firmware reaches,
        # not a reason to stop. Only a real miss stops the arm.
        usable = bool(result) or (result.position_error_m <= _IK_ACCEPT_M and
                                  result.rotation_error_rad <= _IK_ACCEPT_RAD)
        if not usable:
            problem = f"inverse kinematics failed: {result.reason}"
        else:
            q_next = result.q_rad
            too_fast = np.abs(q_next - self._q) > self._max_joint_step_rad
            if np.any(too_fast):
                i = int(np.flatnonzero(too_fast)[0])
                problem = (f"joint {i + 1} would turn at {np.degrees(abs(q_next[i] - self._q[i]) / _DT):.0f}°/s "
                           f"(limit {np.degrees(self._max_joint_step_rad[i] / _DT):.0f}°/s): near a singularity")
            else:
                singularity_m = (result.singularity_m if result
                                 else kin.singularity_measure(q_next, model=self._model))
                if singularity_m < self._min_singularity_m:
                    problem = f"too close to a singularity (measure {singularity_m * 1000:.2f} mm/rad)"
        if problem:
            self._halt()
            self._goal = None
            if self._status == MotionStatus.MOVING:
                self._set_status(MotionStatus.STALLED, f"stopped short of the goal: {problem}")
            elif self._status == MotionStatus.STOPPED:
                self._detail = f"halted while braking: {problem}"
            return

        self._qdot = (q_next - self._q) / _DT
        self._q = q_next
        # An accepted near miss (IKFailure) carries no pose: the arm is where its joints put it.
        self._T_base_tool = result.T_base_tool if result else kin.forward(q_next, model=self._model)
        self._cart = candidate
        if self._mode == "goal":
            goal = self._goal
            if self._status == MotionStatus.MOVING and self._within_tolerance(goal):
                self._set_status(MotionStatus.REACHED)
            if traj.has_arrived(candidate, goal):
                self._settle()
        elif candidate.is_at_rest:
            self._settle()

    def _settle(self) -> None:
        self._qdot = np.zeros(6)
        self._mode = "hold"
        self._goal = None

    def _within_tolerance(self, goal: traj.CartesianGoal) -> bool:
        T = self._T_base_tool
        return (
            float(np.linalg.norm(T[:3, 3] - goal.position_m)) <= firmware.POSITION_TOLERANCE_M
            and rotation_angle_between(T[:3, :3], goal.R_base_tool) <= firmware.ANGLE_TOLERANCE_RAD
        )
