"""The raw layer against a compiled fake command layer: loading checks, signatures, byte-exact marshalling,
error codes. The fake records the bytes it receives; they are decoded here by the reference offsets."""

from __future__ import annotations

import ctypes
import hashlib
import socket
import struct
from ctypes import byref, c_int

import pytest
from kinova_fake.build import eth_path, usb_path  # noqa: F401 (fixtures)

from robot_daemon.arm import ArmInitError, ArmOperationError, ArmUnavailable
from robot_daemon.kinova import layouts
from robot_daemon.kinova.raw import SIGNATURES, error_from_code, load_library
from robot_daemon.kinova.worker import KinovaSession

OVERRIDE = "kinova-ros-7dof"


class Recorder:
    """Reads the fake's record of calls (name and bytes received)."""

    def __init__(self, path):
        lib = ctypes.CDLL(str(path))  # the same handle the raw layer got
        lib.fake_call_name.restype = ctypes.c_char_p
        lib.fake_call_name.argtypes = [c_int]
        lib.fake_call_bytes.argtypes = [c_int, ctypes.c_char_p, c_int]
        self._lib = lib
        self.mark()

    def mark(self):
        self._start = self._lib.fake_call_count()

    def calls(self) -> list[tuple[str, bytes]]:
        out = []
        for i in range(self._start, self._lib.fake_call_count()):
            buffer = ctypes.create_string_buffer(128)
            n = self._lib.fake_call_bytes(i, buffer, 128)
            out.append((self._lib.fake_call_name(i).decode(), buffer.raw[:n]))
        return out

    def last(self, name: str) -> bytes:
        return [payload for n, payload in self.calls() if n == name][-1]


@pytest.fixture()
def usb(usb_path, monkeypatch):
    monkeypatch.setenv("KINOVA_FAKE_SKIP_COMM_LAYER", "1")
    raw = load_library(usb_path, layout_override=OVERRIDE)
    recorder = Recorder(usb_path)
    raw.InitAPI()
    yield raw, recorder
    raw.CloseAPI()


# --- loading -------------------------------------------------------------------------------------------------


def test_missing_file_is_unavailable(tmp_path):
    with pytest.raises(ArmUnavailable, match="not found"):
        load_library(tmp_path / "USBCommandLayerUbuntu.so")


def test_unknown_library_is_refused_with_its_sha256(usb_path):
    expected = hashlib.sha256(usb_path.read_bytes()).hexdigest()
    with pytest.raises(ArmUnavailable, match=expected):
        load_library(usb_path)


def test_a_file_that_is_not_a_library_is_unavailable(tmp_path):
    path = tmp_path / "garbage.so"
    path.write_bytes(b"\x7fELF not really")
    with pytest.raises(ArmUnavailable, match="cannot load"):
        load_library(path, layout_override=OVERRIDE)


def test_wrong_family_is_refused_for_missing_exports(usb_path):
    with pytest.raises(ArmUnavailable, match="Ethernet_InitEthernetAPI"):
        load_library(usb_path, family="ethernet", layout_override=OVERRIDE)


def test_bad_family_is_a_value_error(usb_path):
    with pytest.raises(ValueError, match="family"):
        load_library(usb_path, family="serial", layout_override=OVERRIDE)


def test_every_bound_function_has_argtypes_restype_and_errcheck(usb_path):
    raw = load_library(usb_path, layout_override=OVERRIDE)
    for name, (argtypes, _) in SIGNATURES.items():
        if name == "InitEthernetAPI":
            continue  # Ethernet only
        function = getattr(raw, name)
        assert function.argtypes == argtypes, name
        assert function.restype is c_int, name
        assert function.errcheck is not None, name
    assert SIGNATURES["SendAdvanceTrajectory"][0] == [layouts.TrajectoryPoint]  # by value
    assert SIGNATURES["SetActiveDevice"][0] == [layouts.KinovaDevice]  # by value
    assert SIGNATURES["GetCartesianPosition"][0] == [ctypes.POINTER(layouts.CartesianPosition)]  # T&


def test_symbols_are_bound_lazily_and_a_missing_one_is_named(usb_path):
    raw = load_library(usb_path, layout_override=OVERRIDE)
    assert "MoveHome" not in vars(raw)
    raw.MoveHome  # noqa: B018 - binding on first use
    assert "MoveHome" in vars(raw)
    with pytest.raises(ArmUnavailable, match="does not export InitEthernetAPI"):
        raw.InitEthernetAPI  # noqa: B018
    with pytest.raises(AttributeError):
        raw.SetTorqueGain  # noqa: B018 - not a function this binding uses


# --- error codes -----------------------------------------------------------------------------------------------


def test_init_without_resolvable_comm_layer_explains_ld_library_path(usb_path, monkeypatch):
    """The fake, like the real library, dlopens its comm layer by bare name; this process has no
    LD_LIBRARY_PATH pointing at it, so InitAPI fails with 2002."""
    monkeypatch.delenv("KINOVA_FAKE_SKIP_COMM_LAYER", raising=False)
    raw = load_library(usb_path, layout_override=OVERRIDE)
    with pytest.raises(ArmInitError) as info:
        raw.InitAPI()
    assert info.value.code == 2002
    assert info.value.function == "InitAPI"
    assert "LD_LIBRARY_PATH" in str(info.value) and "ldconfig" in str(info.value)
    assert "USBCommLayerUbuntu.so" in str(info.value)
    raw.CloseAPI()


def test_getters_before_init_raise_with_code_and_function(usb_path):
    raw = load_library(usb_path, layout_override=OVERRIDE)
    with pytest.raises(ArmInitError) as info:
        raw.GetCartesianPosition(byref(layouts.CartesianPosition()))
    assert (info.value.code, info.value.function) == (2101, "GetCartesianPosition")


def test_no_arm_setters_lie_and_getters_tell(usb_path, monkeypatch):
    monkeypatch.setenv("KINOVA_FAKE_SKIP_COMM_LAYER", "1")
    monkeypatch.setenv("KINOVA_FAKE_INIT_CODE", "1015")
    raw = load_library(usb_path, layout_override=OVERRIDE)
    with pytest.raises(ArmUnavailable) as info:
        raw.InitAPI()
    assert info.value.code == 1015 and "udev" in str(info.value)
    assert raw.StartControlAPI() == 1  # success with no arm attached
    with pytest.raises(ArmUnavailable, match="1015"):
        raw.GetQuickStatus(byref(layouts.QuickStatus()))
    raw.CloseAPI()


@pytest.mark.parametrize("code, cls", [
    (1015, ArmUnavailable), (1007, ArmUnavailable), (1022, ArmUnavailable), (1010, ArmUnavailable),
    (2001, ArmInitError), (2002, ArmInitError), (2012, ArmInitError), (2101, ArmInitError),
    (2100, ArmOperationError), (9999, ArmOperationError), (1234, ArmOperationError), (666, ArmOperationError),
])
def test_error_codes_map_to_the_error_tree(code, cls):
    error = error_from_code(code, "SendAdvanceTrajectory")
    assert type(error) is cls
    assert (error.code, error.function) == (code, "SendAdvanceTrajectory")
    assert str(code) in str(error) and "SendAdvanceTrajectory" in str(error)


def test_success_is_not_an_error():
    with pytest.raises(ValueError):
        error_from_code(1, "InitAPI")


# --- byte-exact marshalling -----------------------------------------------------------------------------------


def test_trajectory_point_travels_by_value_byte_for_byte(usb):
    raw, recorder = usb
    point = layouts.TrajectoryPoint()
    point.Position.Type = layouts.PositionType.CARTESIAN_POSITION
    point.Position.Delay = 0.5
    c = point.Position.CartesianPosition
    c.X, c.Y, c.Z, c.ThetaX, c.ThetaY, c.ThetaZ = 0.25, -0.5, 0.75, 1.5, -1.25, 3.0
    point.Position.Actuators.Actuator7 = 7.0
    point.Position.HandMode = layouts.HandMode.POSITION_MODE
    point.Position.Fingers.Finger1, point.Position.Fingers.Finger3 = 1000.0, 6800.0
    point.LimitationsActive = 1
    point.SynchroType = 0
    point.Limitations.speedParameter1, point.Limitations.speedParameter2 = 0.125, 0.625
    point.Limitations.accelerationParameter3 = 9.5
    raw.SendAdvanceTrajectory(point)
    received = recorder.last("SendAdvanceTrajectory")
    assert len(received) == 120
    assert received == bytes(point)
    assert struct.unpack_from("<i", received, 0)[0] == 1
    assert struct.unpack_from("<f", received, 4)[0] == 0.5
    assert struct.unpack_from("<6f", received, 8) == (0.25, -0.5, 0.75, 1.5, -1.25, 3.0)
    assert struct.unpack_from("<f", received, 56)[0] == 7.0
    assert struct.unpack_from("<i", received, 60)[0] == 1
    assert struct.unpack_from("<3f", received, 64) == (1000.0, 0.0, 6800.0)
    assert struct.unpack_from("<ii", received, 76) == (1, 0)
    assert struct.unpack_from("<ff", received, 84) == (0.125, 0.625)
    assert struct.unpack_from("<f", received, 116)[0] == 9.5


def test_kinova_device_travels_by_value_and_the_device_array_comes_back(usb, monkeypatch):
    raw, recorder = usb
    monkeypatch.setenv("KINOVA_FAKE_SERIALS", "PJ001,PJ002,PJ003")
    devices = (layouts.KinovaDevice * layouts.MAX_KINOVA_DEVICE)()
    result = c_int(0)
    count = raw.GetDevices(devices, byref(result))
    assert (count, result.value) == (3, 1)
    assert [devices[i].SerialNumber for i in range(3)] == [b"PJ001", b"PJ002", b"PJ003"]
    assert [devices[i].DeviceID for i in range(3)] == [100, 101, 102]
    assert devices[2].Model == b"JACO2 fake 2"
    raw.SetActiveDevice(devices[1])
    received = recorder.last("SetActiveDevice")
    assert len(received) == 60
    assert received[0:20].rstrip(b"\0") == b"PJ002"
    assert received[20:40].rstrip(b"\0") == b"JACO2 fake 1"
    assert struct.unpack_from("<5i", received, 40) == (6, 2, 5, 3, 101)


def test_cartesian_position_is_passed_by_pointer_and_filled(usb):
    raw, recorder = usb
    position = layouts.CartesianPosition()
    position.Coordinates.X, position.Fingers.Finger3 = -9.0, 42.0  # sentinels the fake must see
    raw.GetCartesianPosition(byref(position))
    seen = recorder.last("GetCartesianPosition")
    assert struct.unpack_from("<f", seen, 0)[0] == -9.0 and struct.unpack_from("<f", seen, 32)[0] == 42.0
    home = struct.unpack("<6f", struct.pack("<6f", 0.2123, -0.2572, 0.5096, 1.6377, 1.1132, 0.1341))
    c = position.Coordinates
    assert (c.X, c.Y, c.Z, c.ThetaX, c.ThetaY, c.ThetaZ) == home


def test_quick_status_bytes_land_on_their_fields(usb_path, monkeypatch):
    monkeypatch.setenv("KINOVA_FAKE_SKIP_COMM_LAYER", "1")
    monkeypatch.setenv("KINOVA_FAKE_RETRACT_TYPE", "5")
    raw = load_library(usb_path, layout_override=OVERRIDE)
    raw.InitAPI()
    status = layouts.QuickStatus()
    raw.GetQuickStatus(byref(status))
    assert (status.RetractType, status.ControlActiveModule, status.RobotType) == (5, 4, 3)
    assert bytes(status)[3] == 5 and bytes(status)[11] == 3
    raw.CloseAPI()


def test_ethernet_family_uses_the_prefix_and_sends_an_inet_addr_config(eth_path, monkeypatch):
    monkeypatch.setenv("KINOVA_FAKE_SKIP_COMM_LAYER", "1")
    raw = load_library(eth_path, family="ethernet", layout_override=OVERRIDE)
    recorder = Recorder(eth_path)
    session = KinovaSession(raw, family="ethernet", semaphore_path="/nonexistent")
    settings = {"local_ip": "192.168.100.2", "subnet_mask": "255.255.255.0", "robot_ip": "192.168.100.11",
                "local_cmd_port": 25000, "local_broadcast_port": 25025, "robot_port": 55000, "rx_timeout_ms": 1000}
    info = session.start(ethernet=settings)
    assert info["serial"] == "PJ00900006509031-0"
    names = [name for name, _ in recorder.calls()]
    assert names[:3] == ["Ethernet_GetAPIVersion", "Ethernet_InitEthernetAPI", "Ethernet_GetDevices"]
    config = recorder.last("Ethernet_InitEthernetAPI")
    assert len(config) == 40
    assert config[0:4] == socket.inet_aton("192.168.100.2") and config[4:8] == b"\0\0\0\0"
    assert config[8:12] == socket.inet_aton("255.255.255.0")
    assert config[16:20] == socket.inet_aton("192.168.100.11")
    assert struct.unpack_from("<HHH", config, 24) == (25000, 25025, 55000)
    assert struct.unpack_from("<Q", config, 32)[0] == 1000
    with pytest.raises(ArmInitError) as info:
        session.close()
        raw.GetCartesianPosition(byref(layouts.CartesianPosition()))
    assert info.value.function == "Ethernet_GetCartesianPosition"
