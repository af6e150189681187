"""The one interface every arm backend implements, and the errors they raise.

The daemon's control loop owns the arm and calls it from one thread only:

- ``connect()`` once; ``close()`` at the end (idempotent, also after a failed connect).
- ``poll(t_monotonic_s)`` every cycle (10–100 Hz). The backend advances whatever it needs to
  (the simulator integrates its trajectory up to that time; the Kinova backend re-sends the active goal
  every 100 ms and reads the measured pose) and returns an ``ArmSnapshot``.
- ``move_to(...)``, ``stop()``, ``home()``, ``set_fingers(...)`` return at once; motion happens across
  later ``poll`` calls. A new ``move_to`` replaces the active goal (latest wins).

A backend never decides whether a goal is safe: the safety envelope did that before ``move_to``.
What it does decide, as the firmware does, is *whether it can get there*: an unreachable goal ends
with the arm stopped short and ``ArmSnapshot.stalled`` set, not with an exception.

Errors: ``ArmError`` → ``ArmUnavailable`` (no library / no device), ``ArmInitError`` (initialisation
failed), ``ArmOperationError`` (a call returned an error code), ``ArmTimeout`` (a call or the worker
hung). Any of them makes the daemon treat the arm as stopped.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

__all__ = [
    "ArmError",
    "ArmUnavailable",
    "ArmInitError",
    "ArmOperationError",
    "ArmTimeout",
    "MotionStatus",
    "ArmSnapshot",
    "MotionLimits",
    "Arm",
    "FINGER_OPEN",
    "FINGER_CLOSED",
]

FINGER_OPEN = 0.0
FINGER_CLOSED = 6800.0


class ArmError(Exception):
    """Base of every arm failure. ``code`` is the vendor error code when there is one."""

    def __init__(self, message: str, *, code: int | None = None, function: str | None = None):
        self.code = code
        self.function = function
        super().__init__(message)


class ArmUnavailable(ArmError):
    """The backend cannot be used at all: library missing, wrong library, no device connected."""


class ArmInitError(ArmError):
    """The library or device was found but initialisation failed."""


class ArmOperationError(ArmError):
    """A command or query failed (the vendor call returned an error code)."""


class ArmTimeout(ArmError):
    """A call did not return in time, or the worker process hung or died."""


class MotionStatus(str, enum.Enum):
    IDLE = "idle"  #: no goal active, arm holding still
    MOVING = "moving"  #: a goal is active and progressing
    REACHED = "reached"  #: the active goal was reached within tolerance (1 cm, 2°)
    STALLED = "stalled"  #: the goal was abandoned: no progress (unreachable, joint limit, singularity)
    HOMING = "homing"
    STOPPED = "stopped"  #: stopped on request; holding


@dataclass(frozen=True)
class MotionLimits:
    """Per-goal limits handed to the backend (already clamped by the safety envelope)."""

    max_speed_m_s: float = 0.1  #: Kinova accepts 0.04–0.2
    max_angular_speed_rad_s: float = 0.6  #: Kinova accepts 0.16–1.07
    max_accel_m_s2: float = 0.64
    max_angular_accel_rad_s2: float = 2.75


@dataclass(frozen=True)
class ArmSnapshot:
    """Measured state of the arm at ``t_monotonic_s`` (the daemon's monotonic clock)."""

    t_monotonic_s: float
    position_m: tuple[float, float, float]  #: tool point in the robot base frame
    orientation_wxyz: tuple[float, float, float, float]
    fingers: tuple[float, float, float]  #: 0 open … 6800 closed
    status: MotionStatus
    healthy: bool = True  #: False when the backend lost the arm (the daemon then faults)
    detail: str = ""  #: why not healthy, or why stalled
    joint_angles_rad: tuple[float, ...] | None = None


@runtime_checkable
class Arm(Protocol):
    """What the daemon needs from an arm. See the module docstring for the calling contract."""

    #: "sim", "kinova-usb", "kinova-ethernet"
    backend_name: str

    def connect(self) -> None: ...

    def close(self) -> None: ...

    def poll(self, t_monotonic_s: float) -> ArmSnapshot: ...

    def move_to(
        self,
        position_m: tuple[float, float, float],
        orientation_wxyz: tuple[float, float, float, float],
        limits: MotionLimits,
    ) -> None: ...

    def stop(self) -> None: ...

    def home(self) -> None: ...

    def set_fingers(self, fingers: tuple[float, float, float]) -> None: ...
