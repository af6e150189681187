"""ctypes mirrors of the Jaco² SDK structures, the layout they must have, and which libraries have it.

The SDK has shipped several incompatible layouts under the same version number (``GetAPIVersion``
reports 5.2.0 for both a 6-actuator and a 7-actuator build), and a wrong layout does not fail loudly:
it shifts ``HandMode``, ``Fingers`` and ``LimitationsActive`` so a cartesian point carries garbage finger
and speed settings. So a library is only loaded when its sha256 is in ``KNOWN_LIBRARIES`` (or the user
explicitly vouches for its layout), and the Structures below are checked field by field against
``EXPECTED_LAYOUT`` when this module is imported.

Layout: the kinova-ros x86-64 blobs (7-actuator ``AngularInfo``, 120-byte ``TrajectoryPoint``), natural
alignment (no ``_pack_``), enums as 4-byte ``int``.
"""

from __future__ import annotations

import ctypes
import enum
import hashlib
from ctypes import c_char, c_float, c_int, c_short, c_ubyte, c_uint, c_ulong, c_ushort
from dataclasses import dataclass
from pathlib import Path

__all__ = [
    "LAYOUT_KINOVA_ROS_7DOF",
    "LAYOUTS",
    "KnownLibrary",
    "KNOWN_LIBRARIES",
    "EXPECTED_LAYOUT",
    "layout_problems",
    "sha256_of_file",
    "MAX_KINOVA_DEVICE",
    "SERIAL_LENGTH",
    "API_VERSION_COUNT",
    "PositionType",
    "HandMode",
    "ControlType",
    "ControlModule",
    "RetractType",
    "RobotType",
    "CartesianInfo",
    "AngularInfo",
    "FingersPosition",
    "CartesianPosition",
    "AngularPosition",
    "Limitation",
    "UserPosition",
    "TrajectoryPoint",
    "TrajectoryFIFO",
    "KinovaDevice",
    "QuickStatus",
    "SensorsInfo",
    "JoystickCommand",
    "ClientConfigurations",
    "EthernetCommConfig",
]

MAX_KINOVA_DEVICE = 20
SERIAL_LENGTH = 20
STRING_LENGTH = 20
API_VERSION_COUNT = 3
NB_ADVANCE_RETRACT_POSITION = 20
JOYSTICK_BUTTON_COUNT = 16


# --- enums (KinovaTypes.h); the structs store them as plain c_int ------------------------------------


class PositionType(enum.IntEnum):
    NOMOVEMENT_POSITION = 0
    CARTESIAN_POSITION = 1
    ANGULAR_POSITION = 2
    RETRACTED = 3
    PREDEFINED1 = 4
    PREDEFINED2 = 5
    PREDEFINED3 = 6
    CARTESIAN_VELOCITY = 7
    ANGULAR_VELOCITY = 8
    PREDEFINED4 = 9
    PREDEFINED5 = 10
    ANY_TRAJECTORY = 11
    TIME_DELAY = 12


class HandMode(enum.IntEnum):
    HAND_NOMOVEMENT = 0
    POSITION_MODE = 1
    VELOCITY_MODE = 2
    NO_FINGER = 3
    ONE_FINGER = 4
    TWO_FINGERS = 5
    THREE_FINGERS = 6


class ControlType(enum.IntEnum):
    CARTESIAN = 0
    ANGULAR = 1
    UNKNOWN = 9999


class ControlModule(enum.IntEnum):
    NONE = 0
    ANGULAR_VELOCITY = 1
    ANGULAR_POSITION = 2
    CARTESIAN_VELOCITY = 3
    CARTESIAN_POSITION = 4
    RETRACT = 5
    TRAJECTORY = 6
    PREDEFINED = 7
    TIMEDELAY = 8


class RetractType(enum.IntEnum):
    NORMAL_TO_READY = 0
    READY_STANDBY = 1  #: homed (kinova-ros ``isHomed()``)
    READY_TO_RETRACT = 2
    RETRACT_STANDBY = 3
    RETRACT_TO_READY = 4
    NORMAL_STANDBY = 5
    NOT_INITIALIZED = 6
    RETRACT_ERROR = 25000


class RobotType(enum.IntEnum):
    JACOV1_ASSISTIVE = 0
    MICO_6DOF = 1
    MICO_4DOF = 2
    JACOV2_6DOF_SERVICE = 3
    JACOV2_4DOF = 4
    MICO_6DOF_ASSISTIVE = 5
    JACOV2_6DOF_ASSISTIVE = 6
    SPHERICAL_6DOF = 7
    SPHERICAL_7DOF = 8
    GENERIC = 254
    ROBOT_ERROR = 255


# --- structures ----------------------------------------------------------------------------------------


class CartesianInfo(ctypes.Structure):
    """Metres and radians (Euler XYZ, ``R = Rx·Ry·Rz``) in a position context."""

    _fields_ = [(name, c_float) for name in ("X", "Y", "Z", "ThetaX", "ThetaY", "ThetaZ")]


class AngularInfo(ctypes.Structure):
    """One value per actuator (degrees in a position context); 7 slots in this layout."""

    _fields_ = [(f"Actuator{i}", c_float) for i in range(1, 8)]


class FingersPosition(ctypes.Structure):
    _fields_ = [("Finger1", c_float), ("Finger2", c_float), ("Finger3", c_float)]


class CartesianPosition(ctypes.Structure):
    _fields_ = [("Coordinates", CartesianInfo), ("Fingers", FingersPosition)]


class AngularPosition(ctypes.Structure):
    _fields_ = [("Actuators", AngularInfo), ("Fingers", FingersPosition)]


class Limitation(ctypes.Structure):
    """speedParameter1/2: translation m/s and orientation rad/s of a cartesian point (only with
    ``SendAdvanceTrajectory`` and ``LimitationsActive = 1``)."""

    _fields_ = [
        ("speedParameter1", c_float),
        ("speedParameter2", c_float),
        ("speedParameter3", c_float),
        ("forceParameter1", c_float),
        ("forceParameter2", c_float),
        ("forceParameter3", c_float),
        ("accelerationParameter1", c_float),
        ("accelerationParameter2", c_float),
        ("accelerationParameter3", c_float),
    ]


class UserPosition(ctypes.Structure):
    _fields_ = [
        ("Type", c_int),  # PositionType
        ("Delay", c_float),
        ("CartesianPosition", CartesianInfo),
        ("Actuators", AngularInfo),
        ("HandMode", c_int),  # HandMode
        ("Fingers", FingersPosition),
    ]


class TrajectoryPoint(ctypes.Structure):
    _fields_ = [
        ("Position", UserPosition),
        ("LimitationsActive", c_int),
        ("SynchroType", c_int),
        ("Limitations", Limitation),
    ]


class TrajectoryFIFO(ctypes.Structure):
    _fields_ = [("TrajectoryCount", c_uint), ("UsedPercentage", c_float), ("MaxSize", c_uint)]


class KinovaDevice(ctypes.Structure):
    _fields_ = [
        ("SerialNumber", c_char * SERIAL_LENGTH),
        ("Model", c_char * SERIAL_LENGTH),
        ("VersionMajor", c_int),
        ("VersionMinor", c_int),
        ("VersionRelease", c_int),
        ("DeviceType", c_int),
        ("DeviceID", c_int),
    ]


class QuickStatus(ctypes.Structure):
    _fields_ = [
        (name, c_ubyte)
        for name in (
            "Finger1Status",
            "Finger2Status",
            "Finger3Status",
            "RetractType",
            "RetractComplexity",
            "ControlEnableStatus",
            "ControlActiveModule",
            "ControlFrameType",
            "CartesianFaultState",
            "ForceControlStatus",
            "CurrentLimitationStatus",
            "RobotType",
            "RobotEdition",
            "TorqueSensorsStatus",
        )
    ]


class SensorsInfo(ctypes.Structure):
    _fields_ = [(name, c_float) for name in ("Voltage", "Current", "AccelerationX", "AccelerationY", "AccelerationZ")] + [
        (f"ActuatorTemp{i}", c_float) for i in range(1, 8)
    ] + [(f"FingerTemp{i}", c_float) for i in range(1, 4)]


class JoystickCommand(ctypes.Structure):
    _fields_ = [("ButtonValue", c_short * JOYSTICK_BUTTON_COUNT)] + [
        (name, c_float)
        for name in ("InclineLeftRight", "InclineForwardBackward", "Rotate", "MoveLeftRight", "MoveForwardBackward", "PushPull")
    ]


class ClientConfigurations(ctypes.Structure):
    _fields_ = [
        ("ClientID", c_char * STRING_LENGTH),
        ("ClientName", c_char * STRING_LENGTH),
        ("Organization", c_char * STRING_LENGTH),
        ("Serial", c_char * STRING_LENGTH),
        ("Model", c_char * STRING_LENGTH),
        ("Laterality", c_int),
        ("MaxTranslationVelocity", c_float),
        ("MaxOrientationVelocity", c_float),
        ("MaxTranslationAcceleration", c_float),
        ("MaxOrientationAcceleration", c_float),
        ("MaxForce", c_float),
        ("Sensibility", c_float),
        ("DrinkingHeight", c_float),
        ("ComplexRetractActive", c_int),
        ("RetractedPositionAngle", c_float),
        ("RetractedPositionCount", c_int),
        ("RetractPositions", UserPosition * NB_ADVANCE_RETRACT_POSITION),
        ("DrinkingDistance", c_float),
        ("Fingers2and3Inverted", c_int),
        ("DrinkingLenght", c_float),  # sic, as in the SDK
        ("DeletePreProgrammedPositionsAtRetract", c_int),
        ("EnableFlashErrorLog", c_int),
        ("EnableFlashPositionLog", c_int),
        ("RobotConfigSelect", c_int),
        ("TorqueSensorsEnable", c_int),
        ("FrameType", c_int),
        ("Expansion", c_int * 195),
    ]


class EthernetCommConfig(ctypes.Structure):
    """Addresses as ``inet_addr`` gives them (network byte order in memory) in an ``unsigned long``."""

    _fields_ = [
        ("localIpAddress", c_ulong),
        ("subnetMask", c_ulong),
        ("robotIpAddress", c_ulong),
        ("localCmdport", c_ushort),
        ("localBcastPort", c_ushort),
        ("robotPort", c_ushort),
        ("rxTimeOutInMs", c_ulong),
    ]


# --- the layout these Structures must have (reference table, x86-64 kinova-ros headers) -------------

#: struct → (sizeof, alignment, {dotted field path: byte offset})
EXPECTED_LAYOUT: dict[type[ctypes.Structure], tuple[int, int, dict[str, int]]] = {
    CartesianInfo: (24, 4, {"X": 0, "Y": 4, "Z": 8, "ThetaX": 12, "ThetaY": 16, "ThetaZ": 20}),
    AngularInfo: (28, 4, {f"Actuator{i}": 4 * (i - 1) for i in range(1, 8)}),
    FingersPosition: (12, 4, {"Finger1": 0, "Finger2": 4, "Finger3": 8}),
    CartesianPosition: (36, 4, {"Coordinates": 0, "Fingers": 24}),
    AngularPosition: (40, 4, {"Actuators": 0, "Fingers": 28}),
    Limitation: (36, 4, {
        "speedParameter1": 0, "speedParameter2": 4, "speedParameter3": 8,
        "forceParameter1": 12, "forceParameter2": 16, "forceParameter3": 20,
        "accelerationParameter1": 24, "accelerationParameter2": 28, "accelerationParameter3": 32,
    }),
    UserPosition: (76, 4, {
        "Type": 0, "Delay": 4, "CartesianPosition": 8, "CartesianPosition.X": 8, "CartesianPosition.ThetaZ": 28,
        "Actuators": 32, "Actuators.Actuator7": 56, "HandMode": 60, "Fingers": 64, "Fingers.Finger3": 72,
    }),
    TrajectoryPoint: (120, 4, {
        "Position": 0, "Position.HandMode": 60, "Position.Fingers.Finger1": 64, "LimitationsActive": 76,
        "SynchroType": 80, "Limitations": 84, "Limitations.speedParameter1": 84, "Limitations.speedParameter2": 88,
        "Limitations.accelerationParameter3": 116,
    }),
    TrajectoryFIFO: (12, 4, {"TrajectoryCount": 0, "UsedPercentage": 4, "MaxSize": 8}),
    KinovaDevice: (60, 4, {
        "SerialNumber": 0, "Model": 20, "VersionMajor": 40, "VersionMinor": 44, "VersionRelease": 48,
        "DeviceType": 52, "DeviceID": 56,
    }),
    QuickStatus: (14, 1, {
        "Finger1Status": 0, "RetractType": 3, "ControlActiveModule": 6, "CartesianFaultState": 8, "RobotType": 11,
        "TorqueSensorsStatus": 13,
    }),
    SensorsInfo: (60, 4, {"Voltage": 0, "Current": 4, "AccelerationX": 8, "ActuatorTemp1": 20, "ActuatorTemp7": 44,
                          "FingerTemp1": 48, "FingerTemp3": 56}),
    JoystickCommand: (56, 4, {"ButtonValue": 0, "InclineLeftRight": 32, "InclineForwardBackward": 36, "Rotate": 40,
                              "MoveLeftRight": 44, "MoveForwardBackward": 48, "PushPull": 52}),
    ClientConfigurations: (2480, 4, {
        "ClientID": 0, "Model": 80, "Laterality": 100, "MaxTranslationVelocity": 104, "MaxOrientationVelocity": 108,
        "MaxTranslationAcceleration": 112, "MaxOrientationAcceleration": 116, "RetractPositions": 144,
        "FrameType": 1696, "Expansion": 1700,
    }),
    EthernetCommConfig: (40, 8, {
        "localIpAddress": 0, "subnetMask": 8, "robotIpAddress": 16, "localCmdport": 24, "localBcastPort": 26,
        "robotPort": 28, "rxTimeOutInMs": 32,
    }),
}


def _offset_of(struct: type[ctypes.Structure], path: str) -> int:
    offset = 0
    for name in path.split("."):
        field = getattr(struct, name)
        offset += field.offset
        struct = dict(struct._fields_)[name]
    return offset


def layout_problems() -> list[str]:
    """Every difference between the Structures above and ``EXPECTED_LAYOUT`` (empty when they agree)."""
    problems = []
    for struct, (size, align, offsets) in EXPECTED_LAYOUT.items():
        if ctypes.sizeof(struct) != size:
            problems.append(f"sizeof({struct.__name__}) = {ctypes.sizeof(struct)}, expected {size}")
        if ctypes.alignment(struct) != align:
            problems.append(f"alignof({struct.__name__}) = {ctypes.alignment(struct)}, expected {align}")
        for path, expected in offsets.items():
            actual = _offset_of(struct, path)
            if actual != expected:
                problems.append(f"offsetof({struct.__name__}.{path}) = {actual}, expected {expected}")
    return problems


_problems = layout_problems()
if _problems:
    # A wrong layout would send garbage to the arm; refuse to be imported at all.
    raise ImportError("Kinova struct layout does not match the reference: " + "; ".join(_problems))


# --- which library has which layout --------------------------------------------------------------------

#: The layout the Structures above implement.
LAYOUT_KINOVA_ROS_7DOF = "kinova-ros-7dof"
LAYOUTS = (LAYOUT_KINOVA_ROS_7DOF,)


@dataclass(frozen=True)
class KnownLibrary:
    file_name: str  #: as shipped in kinova-ros ``kinova_driver/lib/x86_64-linux-gnu/``
    family: str  #: "usb" or "ethernet"
    role: str  #: "command" (the API we load) or "comm" (dlopened by the command layer itself)
    layout: str | None  #: struct layout of a command layer; None for a comm layer


KNOWN_LIBRARIES: dict[str, KnownLibrary] = {
    "26ca2a44eec9371441d52ed7b703a0db965447e467cdee66c9d81ce399677187": KnownLibrary(
        "USBCommandLayerUbuntu.so", "usb", "command", LAYOUT_KINOVA_ROS_7DOF),
    "23850620ef2124fbe98832e8c190dc391998072b88705d474fdaba392d4c3fd0": KnownLibrary(
        "USBCommLayerUbuntu.so", "usb", "comm", None),
    "8b4367088737d234cf48b92b77987eb392cef1994885470ead49feb4a7b7f70a": KnownLibrary(
        "EthCommandLayerUbuntu.so", "ethernet", "command", LAYOUT_KINOVA_ROS_7DOF),
    "ab590abf2d39f3ac915ee4b830458268f49f7ae5d8d8763535f56bbf0d3f7f3a": KnownLibrary(
        "EthCommLayerUbuntu.so", "ethernet", "comm", None),
}


def sha256_of_file(path: str | Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()
