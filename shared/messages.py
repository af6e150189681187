"""Messages that cross process boundaries (Zenoh, Pupil IPC, recordings).

Frozen dataclasses with validated fields; the wire format lives in ``shared/codec.py`` and is documented
in ``docs/messages.md``. Constructing a message validates it, so an invalid message cannot exist:
bad values raise ``MessageError`` (a ``ValueError``) naming the field.

Units and frames are in the field names. Positions are metres in the frame named by ``frame_id``
(``"world"`` = robot base); orientations are unit quaternions ``(w, x, y, z)``; clocks are Unix time
in integer nanoseconds (``t_unix_ns``) unless a field says ``t_pupil_s``.
"""

from __future__ import annotations

import enum
import math
import numbers
from dataclasses import dataclass, fields

__all__ = [
    "MessageError",
    "GoalMethod",
    "CommandKind",
    "ArmMode",
    "GoalPose",
    "EyeStatus",
    "HeadsetPose",
    "ArmState",
    "ArmCommand",
    "GoalRefusal",
    "MESSAGE_TYPES",
    "WORLD_FRAME",
    "field_names",
    "next_sequence",
]

WORLD_FRAME = "world"
_UNIT_QUAT_TOL = 1e-6
_MAX_ID_LEN = 128


class MessageError(ValueError):
    """A message field has a wrong type or value. ``field`` names it."""

    def __init__(self, message_type: str, field_name: str, problem: str):
        self.message_type = message_type
        self.field = field_name
        self.problem = problem
        super().__init__(f"{message_type}.{field_name}: {problem}")


class GoalMethod(str, enum.Enum):
    GAZE_INTERSECTION = "gaze_intersection"
    CLOSEST_MARKER = "closest_marker"


class CommandKind(str, enum.Enum):
    STOP = "stop"
    HOME = "home"
    GRIPPER_OPEN = "gripper_open"
    GRIPPER_CLOSE = "gripper_close"


class ArmMode(str, enum.Enum):
    DISCONNECTED = "disconnected"
    IDLE = "idle"
    MOVING = "moving"
    HOMING = "homing"
    STOPPED = "stopped"
    FAULT = "fault"


# --- field validators ---------------------------------------------------------------------------------


def _fail(obj, name: str, problem: str):
    raise MessageError(type(obj).__name__, name, problem)


def _check_int(obj, name: str, *, minimum: int | None = 0) -> None:
    value = getattr(obj, name)
    if isinstance(value, bool) or not isinstance(value, int):
        _fail(obj, name, f"must be an int, got {type(value).__name__}")
    if minimum is not None and value < minimum:
        _fail(obj, name, f"must be >= {minimum}, got {value}")
    if value >= 2**63:
        _fail(obj, name, f"must fit in a signed 64-bit integer, got {value}")


def _check_float(obj, name: str, *, minimum: float | None = None, maximum: float | None = None) -> None:
    value = getattr(obj, name)
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        _fail(obj, name, f"must be a number, got {type(value).__name__}")
    if not math.isfinite(value):
        _fail(obj, name, f"must be finite, got {value}")
    if minimum is not None and value < minimum:
        _fail(obj, name, f"must be >= {minimum}, got {value}")
    if maximum is not None and value > maximum:
        _fail(obj, name, f"must be <= {maximum}, got {value}")
    object.__setattr__(obj, name, float(value))


def _check_vector(obj, name: str, length: int) -> None:
    value = getattr(obj, name)
    if isinstance(value, (str, bytes)) or not hasattr(value, "__len__"):
        _fail(obj, name, f"must be a sequence of {length} numbers, got {type(value).__name__}")
    if len(value) != length:
        _fail(obj, name, f"must have {length} components, got {len(value)}")
    out = []
    for i, component in enumerate(value):
        # numbers.Real admits numpy's numeric scalars but not str ("1") or bool, which float() would accept.
        if isinstance(component, bool) or not isinstance(component, numbers.Real):
            _fail(obj, name, f"component {i} must be a number, got {type(component).__name__}")
        if not math.isfinite(component):
            _fail(obj, name, f"component {i} must be finite, got {component}")
        out.append(float(component))
    object.__setattr__(obj, name, tuple(out))


def _check_unit_quat(obj, name: str) -> None:
    _check_vector(obj, name, 4)
    norm = math.sqrt(sum(c * c for c in getattr(obj, name)))
    if abs(norm - 1.0) > _UNIT_QUAT_TOL:
        _fail(obj, name, f"must be a unit quaternion (w, x, y, z), |q| = {norm:.9g}")


def _check_unit_vector(obj, name: str, *, tol: float = 1e-3) -> None:
    _check_vector(obj, name, 3)
    norm = math.sqrt(sum(c * c for c in getattr(obj, name)))
    if abs(norm - 1.0) > tol:
        _fail(obj, name, f"must be a unit vector, |v| = {norm:.6g}")


def _check_str(obj, name: str, *, allow_empty: bool = False) -> None:
    value = getattr(obj, name)
    if not isinstance(value, str):
        _fail(obj, name, f"must be a str, got {type(value).__name__}")
    if not allow_empty and not value:
        _fail(obj, name, "must not be empty")
    if len(value) > _MAX_ID_LEN and name not in ("reason", "detail", "last_refusal"):
        _fail(obj, name, f"must be at most {_MAX_ID_LEN} characters, got {len(value)}")
    if len(value) > 1024:
        _fail(obj, name, f"must be at most 1024 characters, got {len(value)}")


def _check_bool(obj, name: str) -> None:
    if not isinstance(getattr(obj, name), bool):
        _fail(obj, name, f"must be a bool, got {type(getattr(obj, name)).__name__}")


def _check_enum(obj, name: str, enum_type: type[enum.Enum]) -> None:
    value = getattr(obj, name)
    try:
        object.__setattr__(obj, name, enum_type(value))
    except ValueError:
        allowed = ", ".join(m.value for m in enum_type)
        _fail(obj, name, f"must be one of {allowed}; got {value!r}")


def _check_frame(obj, name: str = "frame_id") -> None:
    _check_str(obj, name)
    if getattr(obj, name) != WORLD_FRAME:
        _fail(obj, name, f"must be {WORLD_FRAME!r} (robot base), got {getattr(obj, name)!r}")


# --- messages -----------------------------------------------------------------------------------------


@dataclass(frozen=True)
class GoalPose:
    """A goal for the tool (end effector) in the robot base frame, produced by a gated double blink."""

    sequence: int  #: strictly increasing per tracker; the daemon refuses replays
    t_unix_ns: int  #: when the goal was decided (tracker clock)
    position_m: tuple[float, float, float]
    orientation_wxyz: tuple[float, float, float, float]  #: tool z axis = approach direction
    method: GoalMethod
    target_id: str  #: "marker:7", "group:box", "gaze" …
    quality: float  #: 0 (worst) … 1 (best); a summary, not a probability
    ttl_ms: int = 500  #: the daemon refuses the goal once older than this
    tracker_id: str = "tracker"
    frame_id: str = WORLD_FRAME

    def __post_init__(self):
        _check_int(self, "sequence")
        _check_int(self, "t_unix_ns")
        _check_vector(self, "position_m", 3)
        _check_unit_quat(self, "orientation_wxyz")
        _check_enum(self, "method", GoalMethod)
        _check_str(self, "target_id")
        _check_float(self, "quality", minimum=0.0, maximum=1.0)
        _check_int(self, "ttl_ms", minimum=1)
        _check_str(self, "tracker_id")
        _check_frame(self)


@dataclass(frozen=True)
class EyeStatus:
    """The thesis's eye_status message (Figure 12), one per gaze sample."""

    t_pupil_s: float
    t_unix_ns: int
    confidence: float
    gaze_normal: tuple[float, float, float]  #: unit vector, world-camera frame
    eye_center_m: tuple[float, float, float]  #: world-camera frame
    is_closed: bool
    blink: bool  #: true on the sample that completes a valid blink
    double_blink: bool  #: true on the sample that completes a double blink
    is_fixating: bool
    dispersion: float  #: Eq. 4.4, normalised image units
    openness: float = 1.0  #: 0 closed … 1 open (filtered shade, normalised)
    command: bool = False  #: the double blink passed the command gate
    tracker_id: str = "tracker"

    def __post_init__(self):
        _check_float(self, "t_pupil_s")
        _check_int(self, "t_unix_ns")
        _check_float(self, "confidence", minimum=0.0, maximum=1.0)
        _check_unit_vector(self, "gaze_normal")
        _check_vector(self, "eye_center_m", 3)
        for name in ("is_closed", "blink", "double_blink", "is_fixating", "command"):
            _check_bool(self, name)
        _check_float(self, "dispersion", minimum=0.0)
        _check_float(self, "openness", minimum=0.0, maximum=1.0)
        _check_str(self, "tracker_id")


@dataclass(frozen=True)
class HeadsetPose:
    """``T_world_camera`` of the world camera, or why there is none."""

    t_pupil_s: float
    t_unix_ns: int
    valid: bool
    position_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    orientation_wxyz: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)
    method: str = "none"  #: "horn", "pnp", "fused", "none"
    markers_used: int = 0
    residual_rms_m: float = 0.0
    reason: str = ""  #: why invalid (empty when valid)
    tracker_id: str = "tracker"
    frame_id: str = WORLD_FRAME

    def __post_init__(self):
        _check_float(self, "t_pupil_s")
        _check_int(self, "t_unix_ns")
        _check_bool(self, "valid")
        _check_vector(self, "position_m", 3)
        _check_unit_quat(self, "orientation_wxyz")
        _check_str(self, "method")
        _check_int(self, "markers_used")
        _check_float(self, "residual_rms_m", minimum=0.0)
        _check_str(self, "reason", allow_empty=True)
        _check_str(self, "tracker_id")
        _check_frame(self)
        if not self.valid and not self.reason:
            _fail(self, "reason", "an invalid pose must say why")


@dataclass(frozen=True)
class ArmState:
    """What the daemon reports about the arm, 10–50 times a second."""

    t_unix_ns: int
    robot_id: str
    backend: str  #: "sim", "kinova-usb", "kinova-ethernet"
    mode: ArmMode
    connected: bool
    position_m: tuple[float, float, float]
    orientation_wxyz: tuple[float, float, float, float]
    fingers: tuple[float, float, float]  #: 0 open … 6800 closed
    goal_sequence: int = -1  #: sequence of the goal being executed or last executed, -1 = none
    goal_reached: bool = False
    tracker_alive: bool = False
    last_refusal: str = ""  #: reason of the latest refused goal or command
    detail: str = ""  #: fault text when mode is FAULT
    frame_id: str = WORLD_FRAME

    def __post_init__(self):
        _check_int(self, "t_unix_ns")
        _check_str(self, "robot_id")
        _check_str(self, "backend")
        _check_enum(self, "mode", ArmMode)
        _check_bool(self, "connected")
        _check_vector(self, "position_m", 3)
        _check_unit_quat(self, "orientation_wxyz")
        _check_vector(self, "fingers", 3)
        _check_int(self, "goal_sequence", minimum=-1)
        _check_bool(self, "goal_reached")
        _check_bool(self, "tracker_alive")
        _check_str(self, "last_refusal", allow_empty=True)
        _check_str(self, "detail", allow_empty=True)
        _check_frame(self)


@dataclass(frozen=True)
class ArmCommand:
    """A discrete command from the user: stop, home, open or close the gripper."""

    sequence: int
    t_unix_ns: int
    kind: CommandKind
    ttl_ms: int = 1000
    tracker_id: str = "tracker"

    def __post_init__(self):
        _check_int(self, "sequence")
        _check_int(self, "t_unix_ns")
        _check_enum(self, "kind", CommandKind)
        _check_int(self, "ttl_ms", minimum=1)
        _check_str(self, "tracker_id")


@dataclass(frozen=True)
class GoalRefusal:
    """Published by the daemon for every goal or command it refuses, with the reason."""

    t_unix_ns: int
    robot_id: str
    sequence: int  #: of the refused goal/command, -1 when it could not be decoded
    check: str  #: the envelope check that failed: "decode", "freshness", "workspace", …
    reason: str
    tracker_id: str = "unknown"

    def __post_init__(self):
        _check_int(self, "t_unix_ns")
        _check_str(self, "robot_id")
        _check_int(self, "sequence", minimum=-1)
        _check_str(self, "check")
        _check_str(self, "reason")
        _check_str(self, "tracker_id")


MESSAGE_TYPES: dict[str, type] = {
    "goal_pose": GoalPose,
    "eye_status": EyeStatus,
    "headset_pose": HeadsetPose,
    "arm_state": ArmState,
    "arm_command": ArmCommand,
    "goal_refusal": GoalRefusal,
}


def field_names(message_type: type) -> tuple[str, ...]:
    return tuple(f.name for f in fields(message_type))


def next_sequence(last_sequence: int, t_unix_ns: int) -> int:
    """The sequence number of a tracker's next goal or command sent at ``t_unix_ns``: the Unix time in
    milliseconds, and always above the last one. The daemon refuses a number it has seen from a tracker, and
    remembers them for as long as it runs: numbers from the clock keep increasing across the tracker's own
    restarts (and replays of old recordings)."""
    return max(int(last_sequence) + 1, int(t_unix_ns) // 1_000_000)
