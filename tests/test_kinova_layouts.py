"""The ctypes Structures against the reference layout table, and against what a C compiler makes of it."""

from __future__ import annotations

import ctypes
import hashlib

import pytest
from kinova_fake.build import build_fake_library

from robot_daemon.arm import ArmUnavailable
from robot_daemon.kinova import layouts
from robot_daemon.kinova.raw import layout_for_library

# Hand-copied from the reference table (x86-64 kinova-ros headers): struct → (size, alignment, offsets).
REFERENCE = {
    "CartesianInfo": (24, 4, {"X": 0, "Y": 4, "Z": 8, "ThetaX": 12, "ThetaY": 16, "ThetaZ": 20}),
    "AngularInfo": (28, 4, {"Actuator1": 0, "Actuator2": 4, "Actuator7": 24}),
    "FingersPosition": (12, 4, {"Finger1": 0, "Finger2": 4, "Finger3": 8}),
    "CartesianPosition": (36, 4, {"Coordinates": 0, "Fingers": 24}),
    "AngularPosition": (40, 4, {"Actuators": 0, "Fingers": 28}),
    "Limitation": (36, 4, {"speedParameter1": 0, "speedParameter2": 4, "speedParameter3": 8, "forceParameter1": 12,
                           "forceParameter3": 20, "accelerationParameter1": 24, "accelerationParameter3": 32}),
    "UserPosition": (76, 4, {"Type": 0, "Delay": 4, "CartesianPosition": 8, "CartesianPosition.X": 8,
                             "CartesianPosition.ThetaZ": 28, "Actuators": 32, "Actuators.Actuator7": 56,
                             "HandMode": 60, "Fingers": 64, "Fingers.Finger3": 72}),
    "TrajectoryPoint": (120, 4, {"Position": 0, "LimitationsActive": 76, "SynchroType": 80, "Limitations": 84,
                                 "Limitations.speedParameter1": 84, "Limitations.speedParameter2": 88,
                                 "Limitations.accelerationParameter3": 116}),
    "TrajectoryFIFO": (12, 4, {"TrajectoryCount": 0, "UsedPercentage": 4, "MaxSize": 8}),
    "KinovaDevice": (60, 4, {"SerialNumber": 0, "Model": 20, "VersionMajor": 40, "VersionMinor": 44,
                             "VersionRelease": 48, "DeviceType": 52, "DeviceID": 56}),
    "QuickStatus": (14, 1, {"Finger1Status": 0, "Finger2Status": 1, "Finger3Status": 2, "RetractType": 3,
                            "RetractComplexity": 4, "ControlEnableStatus": 5, "ControlActiveModule": 6,
                            "ControlFrameType": 7, "CartesianFaultState": 8, "ForceControlStatus": 9,
                            "CurrentLimitationStatus": 10, "RobotType": 11, "RobotEdition": 12,
                            "TorqueSensorsStatus": 13}),
    "SensorsInfo": (60, 4, {"Voltage": 0, "Current": 4, "AccelerationX": 8, "AccelerationY": 12, "AccelerationZ": 16,
                            "ActuatorTemp1": 20, "ActuatorTemp7": 44, "FingerTemp1": 48, "FingerTemp3": 56}),
    "JoystickCommand": (56, 4, {"ButtonValue": 0, "InclineLeftRight": 32, "InclineForwardBackward": 36, "Rotate": 40,
                                "MoveLeftRight": 44, "MoveForwardBackward": 48, "PushPull": 52}),
    "ClientConfigurations": (2480, 4, {"ClientID": 0, "Model": 80, "Laterality": 100, "MaxTranslationVelocity": 104,
                                       "MaxOrientationVelocity": 108, "MaxTranslationAcceleration": 112,
                                       "MaxOrientationAcceleration": 116, "RetractPositions": 144,
                                       "FrameType": 1696, "Expansion": 1700}),
    "EthernetCommConfig": (40, 8, {"localIpAddress": 0, "subnetMask": 8, "robotIpAddress": 16, "localCmdport": 24,
                                   "localBcastPort": 26, "robotPort": 28, "rxTimeOutInMs": 32}),
}


def offset_of(struct, path: str) -> int:
    offset = 0
    for name in path.split("."):
        offset += getattr(struct, name).offset
        struct = dict(struct._fields_)[name]
    return offset


@pytest.mark.parametrize("name", sorted(REFERENCE))
def test_structure_matches_reference_table(name):
    struct = getattr(layouts, name)
    size, align, offsets = REFERENCE[name]
    assert ctypes.sizeof(struct) == size
    assert ctypes.alignment(struct) == align
    for path, offset in offsets.items():
        assert offset_of(struct, path) == offset, f"{name}.{path}"


def test_no_structure_is_packed():
    for name in REFERENCE:
        assert not hasattr(getattr(layouts, name), "_pack_"), name


def test_array_of_twenty_devices_is_1200_bytes():
    assert ctypes.sizeof(layouts.KinovaDevice * layouts.MAX_KINOVA_DEVICE) == 1200


def test_import_time_check_agrees_and_catches_a_wrong_table(monkeypatch):
    assert layouts.layout_problems() == []
    wrong = dict(layouts.EXPECTED_LAYOUT)
    size, align, offsets = wrong[layouts.TrajectoryPoint]
    wrong[layouts.TrajectoryPoint] = (116, align, {**offsets, "Limitations": 80})  # the SDK 5.02.00 layout
    monkeypatch.setattr(layouts, "EXPECTED_LAYOUT", wrong)
    problems = layouts.layout_problems()
    assert any("sizeof(TrajectoryPoint) = 120, expected 116" in p for p in problems)
    assert any("TrajectoryPoint.Limitations) = 84, expected 80" in p for p in problems)


@pytest.fixture(scope="module")
def compiled(tmp_path_factory):
    library = build_fake_library(tmp_path_factory.mktemp("kinova_layout"), "usb", with_comm_layer=False)
    lib = ctypes.CDLL(str(library))
    lib.fake_layout_key.restype = ctypes.c_char_p
    lib.fake_layout_key.argtypes = [ctypes.c_int]
    lib.fake_layout_value.restype = ctypes.c_long
    lib.fake_layout_value.argtypes = [ctypes.c_int]
    return {lib.fake_layout_key(i).decode(): lib.fake_layout_value(i) for i in range(lib.fake_layout_count())}


def test_c_compiler_lays_out_the_reference_table_like_ctypes(compiled):
    """gcc, given C structs written from the reference table, must agree with ctypes on every entry."""
    assert len(compiled) > 90
    for key, value in compiled.items():
        kind, what = key.split(" ")
        struct_name, _, path = what.partition(".")
        struct = getattr(layouts, struct_name)
        actual = {"sizeof": lambda: ctypes.sizeof(struct), "alignof": lambda: ctypes.alignment(struct),
                  "offsetof": lambda: offset_of(struct, path)}[kind]()
        assert actual == value, key


def test_enums_have_the_reference_values():
    assert layouts.PositionType.CARTESIAN_POSITION == 1
    assert layouts.PositionType.ANGULAR_POSITION == 2
    assert layouts.PositionType.CARTESIAN_VELOCITY == 7
    assert layouts.PositionType.TIME_DELAY == 12
    assert [m.value for m in layouts.HandMode] == [0, 1, 2, 3, 4, 5, 6]
    assert layouts.HandMode.POSITION_MODE == 1
    assert (layouts.ControlType.CARTESIAN, layouts.ControlType.ANGULAR, layouts.ControlType.UNKNOWN) == (0, 1, 9999)
    assert layouts.ControlModule.CARTESIAN_POSITION == 4
    assert layouts.RetractType.READY_STANDBY == 1
    assert layouts.RetractType.RETRACT_ERROR == 25000
    assert layouts.RobotType.JACOV2_6DOF_SERVICE == 3
    assert layouts.RobotType.ROBOT_ERROR == 255


# --- which library has which layout ---------------------------------------------------------------------

USB_COMMAND = "26ca2a44eec9371441d52ed7b703a0db965447e467cdee66c9d81ce399677187"
USB_COMM = "23850620ef2124fbe98832e8c190dc391998072b88705d474fdaba392d4c3fd0"
ETH_COMMAND = "8b4367088737d234cf48b92b77987eb392cef1994885470ead49feb4a7b7f70a"
ETH_COMM = "ab590abf2d39f3ac915ee4b830458268f49f7ae5d8d8763535f56bbf0d3f7f3a"


def test_the_four_kinova_ros_libraries_are_known():
    assert set(layouts.KNOWN_LIBRARIES) == {USB_COMMAND, USB_COMM, ETH_COMMAND, ETH_COMM}
    assert layout_for_library(USB_COMMAND, family="usb") == layouts.LAYOUT_KINOVA_ROS_7DOF
    assert layout_for_library(ETH_COMMAND, family="ethernet") == layouts.LAYOUT_KINOVA_ROS_7DOF


def test_unknown_library_is_refused_naming_its_hash_unless_overridden():
    unknown = hashlib.sha256(b"some other build").hexdigest()
    with pytest.raises(ArmUnavailable, match=unknown):
        layout_for_library(unknown, family="usb")
    assert layout_for_library(unknown, family="usb", layout_override="kinova-ros-7dof") == "kinova-ros-7dof"


@pytest.mark.parametrize("sha, family, override, message", [
    (USB_COMM, "usb", None, "comm layer"),
    (ETH_COMM, "ethernet", None, "comm layer"),
    (USB_COMMAND, "ethernet", None, "family"),
    (ETH_COMMAND, "usb", None, "family"),
    (USB_COMMAND, "usb", "sdk-5.01.04", "not a known layout"),
    ("0" * 64, "usb", "six-actuators", "not a known layout"),
])
def test_wrong_role_family_or_layout_name_is_refused(sha, family, override, message):
    with pytest.raises(ArmUnavailable, match=message):
        layout_for_library(sha, family=family, layout_override=override)


def test_sha256_of_file_matches_hashlib(tmp_path):
    path = tmp_path / "blob.so"
    data = bytes(range(256)) * 5000
    path.write_bytes(data)
    assert layouts.sha256_of_file(path) == hashlib.sha256(data).hexdigest()
