"""A Python stand-in for the raw layer (records every vendor call) and an in-process worker handle."""

from __future__ import annotations

import struct

import msgpack

from robot_daemon.arm import ArmUnavailable
from robot_daemon.kinova.layouts import MAX_KINOVA_DEVICE
from robot_daemon.kinova.protocol import error_from_wire, error_to_wire
from robot_daemon.kinova.raw import error_from_code
from robot_daemon.kinova.worker import KinovaSession

HOME_POSE = [0.2123, -0.2572, 0.5096, 1.6377, 1.1132, 0.1341]
READY_STANDBY, NORMAL_STANDBY = 1, 5  # QuickStatus.RetractType: at Home / anywhere else in the workspace


class FakeRaw:
    """Vendor functions by name, with the raw layer's calling conventions and errors.

    ``codes`` maps a function name to the return codes of its successive calls (then 1). ``calls``
    records ``(name, bytes received)``: by-value structs and the content of pointed-to structs.
    The arm does not move by itself: tests set ``pose``. As on the real arm, ``retract_type`` becomes
    NORMAL_STANDBY once a cartesian goal away from Home is sent (it takes the arm away), READY_STANDBY
    after ``MoveHome``.
    """

    def __init__(self, *, serials=("PJ00900006509031-0",), devices_result=1, retract_type=1, control_type=0,
                 codes=None):
        self.calls: list[tuple[str, bytes | None]] = []
        self.serials = list(serials)
        self.devices_result = devices_result
        self.retract_type = retract_type
        self.control_type = control_type
        self.codes = {name: list(values) for name, values in (codes or {}).items()}
        self.pose = list(HOME_POSE)
        self.fingers = [0.0, 0.0, 0.0]
        self.command = list(HOME_POSE)

    def names(self) -> list[str]:
        return [name for name, _ in self.calls]

    def payloads(self, name: str) -> list[bytes]:
        return [payload for n, payload in self.calls if n == name]

    def _enter(self, name: str, payload: bytes | None = None) -> None:
        self.calls.append((name, payload))
        queued = self.codes.get(name)
        code = queued.pop(0) if queued else 1
        if code != 1:
            raise error_from_code(code, name)

    @staticmethod
    def _target(reference):
        return reference._obj  # the object behind ctypes.byref()

    def GetAPIVersion(self, response):
        self._enter("GetAPIVersion")
        response[0], response[1], response[2] = 5, 2, 0

    def InitAPI(self):
        self._enter("InitAPI")

    def InitEthernetAPI(self, config_ref):
        self._enter("InitEthernetAPI", bytes(self._target(config_ref)))

    def CloseAPI(self):
        self._enter("CloseAPI")

    def GetDevices(self, devices, result_ref):
        self.calls.append(("GetDevices", None))
        assert len(devices) == MAX_KINOVA_DEVICE
        for i, serial in enumerate(self.serials):
            devices[i].SerialNumber = serial.encode()
            devices[i].Model = f"JACO2 {i}".encode()
            devices[i].DeviceID = 100 + i
        self._target(result_ref).value = self.devices_result
        return len(self.serials)

    def SetActiveDevice(self, device):
        self._enter("SetActiveDevice", bytes(device))

    def GetClientConfigurations(self, config_ref):
        self._enter("GetClientConfigurations")
        self._target(config_ref).Model = b"Jaco2"

    def StartControlAPI(self):
        self._enter("StartControlAPI")

    def StopControlAPI(self):
        self._enter("StopControlAPI")

    def EraseAllTrajectories(self):
        self._enter("EraseAllTrajectories")

    def SetCartesianControl(self):
        self._enter("SetCartesianControl")
        self.control_type = 0

    def GetControlType(self, response_ref):
        self._enter("GetControlType")
        self._target(response_ref).value = self.control_type

    def SendBasicTrajectory(self, point):
        self._enter("SendBasicTrajectory", bytes(point))
        self._leave_home_for(point)

    def SendAdvanceTrajectory(self, point):
        self._enter("SendAdvanceTrajectory", bytes(point))
        self._leave_home_for(point)

    def _leave_home_for(self, point):
        fields = point_fields(bytes(point))
        if fields["Type"] == 1 and max(abs(a - b) for a, b in zip(fields["Cartesian"], HOME_POSE)) > 1e-3:
            self.retract_type = NORMAL_STANDBY

    def GetCartesianPosition(self, position_ref):
        self._enter("GetCartesianPosition")
        self._fill(self._target(position_ref), self.pose)

    def GetCartesianCommand(self, position_ref):
        self._enter("GetCartesianCommand")
        self._fill(self._target(position_ref), self.command)

    def GetAngularCommand(self, angular_ref):
        self._enter("GetAngularCommand")
        actuators = self._target(angular_ref).Actuators
        for i, value in enumerate((275.3, 167.6, 57.4, 240.8, 82.8, 75.8, 0.0), start=1):
            setattr(actuators, f"Actuator{i}", value)

    def GetQuickStatus(self, status_ref):
        self._enter("GetQuickStatus")
        self._target(status_ref).RetractType = self.retract_type
        self._target(status_ref).RobotType = 3

    def MoveHome(self):
        self._enter("MoveHome")
        self.pose = list(HOME_POSE)
        self.retract_type = READY_STANDBY

    def InitFingers(self):
        self._enter("InitFingers")
        self.control_type = 1

    def _fill(self, position, values):
        c = position.Coordinates
        c.X, c.Y, c.Z, c.ThetaX, c.ThetaY, c.ThetaZ = values
        position.Fingers.Finger1, position.Fingers.Finger2, position.Fingers.Finger3 = self.fingers


def _roundtrip(value):
    return msgpack.unpackb(msgpack.packb(value, use_bin_type=True), raw=False)


class LocalWorker:
    """The ``WorkerProcess`` interface over an in-process ``KinovaSession``: requests and replies go
    through msgpack and the error wire format, but no process is started. A submitted op (MoveHome)
    stays pending until ``release()``; ``die()`` makes it behave like a crashed worker."""

    def __init__(self, raw: FakeRaw, *, family: str = "usb", semaphore_path: str = "/nonexistent/sem.KinovaMutex"):
        self.raw = raw
        self.session = KinovaSession(raw, family=family, semaphore_path=semaphore_path)
        self.alive = False
        self.pending = None
        self.timeouts: list[tuple[str, float]] = []
        self._pending_args = None
        self._released = False
        self._dead = False

    def start(self):
        self.alive = True
        return {"pid": 0, "sha256": "fake", "layout": "kinova-ros-7dof", "family": "usb"}

    def call(self, op, args=None, *, timeout_s):
        if self._dead or not self.alive:
            raise ArmUnavailable(f"Kinova worker died during {op}: killed by SIGSEGV (exit code -11)")
        self.timeouts.append((op, timeout_s))
        try:
            return _roundtrip(self.session.handle(op, _roundtrip(args or {})))
        except Exception as exc:
            raise error_from_wire(_roundtrip(error_to_wire(exc)), op=op) from None

    def submit(self, op, args=None, *, timeout_s):
        self.timeouts.append((op, timeout_s))
        self.pending, self._pending_args, self._released = op, args, False

    def release(self):
        self._released = True

    def poll_pending(self):
        if not self._released:
            return False, None
        op, self.pending = self.pending, None
        return True, self.call(op, self._pending_args, timeout_s=0)

    def die(self):
        self._dead = True
        self.alive = False

    def close(self, *, timeout_s):
        failures = self.session.handle("close") if self.alive and not self._dead else []
        self.alive = False
        return failures

    def kill(self):
        self.alive = False
        self.pending = None


def point_fields(payload: bytes) -> dict:
    """Decode a 120-byte TrajectoryPoint by the reference offsets (independent of the ctypes classes)."""
    assert len(payload) == 120, len(payload)
    unpack = lambda fmt, offset: struct.unpack_from("<" + fmt, payload, offset)  # noqa: E731
    return {
        "Type": unpack("i", 0)[0],
        "Delay": unpack("f", 4)[0],
        "Cartesian": unpack("6f", 8),
        "Actuators": unpack("7f", 32),
        "HandMode": unpack("i", 60)[0],
        "Fingers": unpack("3f", 64),
        "LimitationsActive": unpack("i", 76)[0],
        "SynchroType": unpack("i", 80)[0],
        "Limitations": unpack("9f", 84),
    }


