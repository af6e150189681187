"""The Kinova worker: a child process that hosts the vendor library and runs vendor call sequences.

The vendor library segfaults on misuse and ``MoveHome`` can block forever, so it never runs in the
daemon's process. ``KinovaArm`` starts ``python -m robot_daemon.kinova.worker`` with ``LD_LIBRARY_PATH``
set (the command layer dlopens its comm layer by bare name) and two pipe descriptors; requests and
replies are length-prefixed msgpack frames (``protocol``). The worker serves one request at a time.

:class:`KinovaSession` holds the call sequences. It takes any raw-layer object whose attributes are the
vendor functions (``raw.RawKinova`` in production, a recording fake in tests), and it refuses every call
but ``start``/``close`` until ``InitAPI`` has succeeded, because the library crashes otherwise.

The worker ignores SIGINT and SIGTERM: its parent decides when it ends (a ``close`` request, or end of
file on the request pipe when the parent died — both stop the arm and call ``CloseAPI``).

Test-only fault injection: ``GAZE_ROBOT_KINOVA_FAULT=segfault:<Function>[:<n>]`` (or ``hang:…``) makes
the worker crash with SIGSEGV (or block forever) on the n-th call (default the first) of that vendor
function.
"""

from __future__ import annotations

import argparse
import ctypes
import math
import os
import signal
import socket
import sys
import threading
import time
from ctypes import byref, c_int
from dataclasses import dataclass
from typing import Any, Callable

from robot_daemon.arm import ArmError, ArmInitError, ArmUnavailable
from robot_daemon.kinova import firmware
from robot_daemon.kinova.layouts import (
    API_VERSION_COUNT,
    MAX_KINOVA_DEVICE,
    AngularPosition,
    CartesianPosition,
    ClientConfigurations,
    ControlType,
    EthernetCommConfig,
    HandMode,
    KinovaDevice,
    PositionType,
    QuickStatus,
    TrajectoryPoint,
)
from robot_daemon.kinova.protocol import FrameDecoder, encode_frame, error_to_wire
from robot_daemon.kinova.raw import error_from_code, load_library

__all__ = ["SEMAPHORE_PATH", "FAULT_ENV", "semaphore_problem", "KinovaSession", "FaultSpec", "main"]

#: Created by ``InitAPI`` (``sem_open("KinovaMutex", O_CREAT, 0666, 1)``, umask applies) and never removed.
SEMAPHORE_PATH = "/dev/shm/sem.KinovaMutex"
FAULT_ENV = "GAZE_ROBOT_KINOVA_FAULT"


def semaphore_problem(path: str = SEMAPHORE_PATH, *, access: Callable[[str, int], bool] = os.access) -> str | None:
    """Why ``InitAPI`` would crash on the vendor semaphore, or None.

    ``InitAPI`` posts the semaphore without checking that ``sem_open`` succeeded, so a semaphore file this
    user cannot open (typically created by root with mode 0644) is a segfault, not an error code.
    """
    if not os.path.exists(path) or access(path, os.R_OK | os.W_OK):
        return None
    st = os.stat(path)
    return (f"{path} exists but this user (uid {os.geteuid()}) cannot read and write it (owner uid {st.st_uid}, mode "
            f"{st.st_mode & 0o777:o}); InitAPI would crash. Delete it or make it mode 666 (docs/kinova.md)")


def _check_numbers(values, count: int, name: str) -> list[float]:
    values = [float(v) for v in values]
    if len(values) != count or not all(math.isfinite(v) for v in values):
        raise ValueError(f"{name} must be {count} finite numbers, got {values}")
    return values


def _check_speeds(speeds) -> tuple[float, float]:
    translation, orientation = _check_numbers(speeds, 2, "speeds")
    (t_lo, t_hi), (o_lo, o_hi) = firmware.TRANSLATION_SPEED_RANGE_M_S, firmware.ORIENTATION_SPEED_RANGE_RAD_S
    if not (t_lo <= translation <= t_hi and o_lo <= orientation <= o_hi):
        raise ValueError(f"speeds {translation} m/s, {orientation} rad/s outside the firmware's ranges "
                         f"{t_lo}–{t_hi} m/s, {o_lo}–{o_hi} rad/s")
    return translation, orientation


def _cartesian_point(pose, *, speeds=None, hand_mode=HandMode.HAND_NOMOVEMENT, fingers=(0.0, 0.0, 0.0),
                     position_type=PositionType.CARTESIAN_POSITION) -> TrajectoryPoint:
    """A zeroed ``TrajectoryPoint`` carrying ``pose`` (X, Y, Z m; ThetaX/Y/Z rad, Euler XYZ)."""
    point = TrajectoryPoint()
    point.Position.Type = position_type
    point.Position.Delay = 0.0
    c = point.Position.CartesianPosition
    c.X, c.Y, c.Z, c.ThetaX, c.ThetaY, c.ThetaZ = pose
    point.Position.HandMode = hand_mode
    f = point.Position.Fingers
    f.Finger1, f.Finger2, f.Finger3 = fingers
    if speeds is not None:
        point.LimitationsActive = 1
        point.Limitations.speedParameter1, point.Limitations.speedParameter2 = speeds
    return point


def _ipv4_as_in_addr(address: str) -> int:
    """What C's ``inet_addr`` returns: the address bytes in network order, read as a native integer."""
    return int.from_bytes(socket.inet_aton(address), sys.byteorder)


def _ethernet_config(settings: dict) -> EthernetCommConfig:
    config = EthernetCommConfig()
    config.localIpAddress = _ipv4_as_in_addr(settings["local_ip"])
    config.subnetMask = _ipv4_as_in_addr(settings["subnet_mask"])
    config.robotIpAddress = _ipv4_as_in_addr(settings["robot_ip"])
    config.localCmdport = int(settings["local_cmd_port"])
    config.localBcastPort = int(settings["local_broadcast_port"])
    config.robotPort = int(settings["robot_port"])
    config.rxTimeOutInMs = int(settings["rx_timeout_ms"])
    return config


def _text(raw_bytes: bytes) -> str:
    return raw_bytes.decode("ascii", "replace").strip()


class KinovaSession:
    """Vendor call sequences over one raw layer, one request at a time.

    Parameters
    ----------
    raw
        Object whose attributes are the vendor functions with ctypes calling conventions, raising an
        ``ArmError`` for a non-success code (``raw.RawKinova``).
    family
        ``"usb"`` or ``"ethernet"`` (decides ``InitAPI`` versus ``InitEthernetAPI``).
    semaphore_path
        Where the vendor semaphore lives (checked before ``InitAPI``).
    """

    def __init__(self, raw, *, family: str = "usb", semaphore_path: str = SEMAPHORE_PATH):
        self._raw = raw
        self._family = family
        self._semaphore_path = semaphore_path
        self._initialised = False
        self._api_open = False  # InitAPI was called and CloseAPI not yet
        self._ops: dict[str, Callable[..., Any]] = {
            "start": self.start,
            "quick_status": self.quick_status,
            "move_home": self.move_home,
            "init_fingers": self.init_fingers,
            "read_pose": self.read_pose,
            "send_goal": self.send_goal,
            "resend_goal": self.resend_goal,
            "set_fingers": self.set_fingers,
            "halt": self.halt,
            "close": self.close,
        }

    def handle(self, op: str, args: dict | None = None) -> Any:
        """Run request ``op`` with keyword ``args``; errors propagate (``ArmError`` or a bug)."""
        if op not in self._ops:
            raise ValueError(f"unknown worker op {op!r}")
        if op not in ("start", "close") and not self._initialised:
            raise ArmInitError(f"{op} refused: the Kinova API is not initialised (connect first)")
        return self._ops[op](**(args or {}))

    # --- start-up and shut-down ------------------------------------------------------------------------

    def start(self, serial_prefix: str | None = None, ethernet: dict | None = None) -> dict:
        """GetAPIVersion → InitAPI → GetDevices → SetActiveDevice → GetClientConfigurations →
        StartControlAPI → StopControlAPI → EraseAllTrajectories → StartControlAPI → GetQuickStatus."""
        raw = self._raw
        if self._initialised:
            self.close()
        version = (c_int * API_VERSION_COUNT)()
        raw.GetAPIVersion(version)
        problem = semaphore_problem(self._semaphore_path)
        if problem:
            raise ArmInitError(problem)
        self._api_open = True
        try:
            if self._family == "ethernet":
                if ethernet is None:
                    raise ValueError("the Ethernet family needs ethernet settings")
                raw.InitEthernetAPI(byref(_ethernet_config(ethernet)))
            else:
                raw.InitAPI()
        except BaseException:
            # After a failed InitAPI anything but CloseAPI may segfault.
            self._close_api_quietly()
            raise
        self._initialised = True
        try:
            return self._select_device_and_take_control(serial_prefix, list(version))
        except BaseException:
            self.close()
            raise

    def _select_device_and_take_control(self, serial_prefix: str | None, api_version: list[int]) -> dict:
        raw = self._raw
        devices = (KinovaDevice * MAX_KINOVA_DEVICE)()
        result = c_int(0)
        count = raw.GetDevices(devices, byref(result))
        if result.value != 1:
            raise error_from_code(result.value, "GetDevices", family=self._family)
        if count <= 0:
            raise ArmUnavailable("no Kinova device found (GetDevices returned 0 devices)", function="GetDevices")
        serials = [_text(devices[i].SerialNumber) for i in range(count)]
        index = next((i for i, s in enumerate(serials) if not serial_prefix or s.startswith(serial_prefix)), None)
        if index is None:
            raise ArmUnavailable(f"no Kinova device with serial number prefix {serial_prefix!r} (found {serials})")
        device = devices[index]
        raw.SetActiveDevice(device)
        config = ClientConfigurations()
        raw.GetClientConfigurations(byref(config))
        # On a cold boot the arm may ignore the API right after start-up (kinova-ros); this kick-starts it.
        raw.StartControlAPI()
        raw.StopControlAPI()
        raw.EraseAllTrajectories()
        raw.StartControlAPI()
        return {
            "api_version": api_version,
            "serials": serials,
            "serial": serials[index],
            "model": _text(device.Model),
            "firmware": [device.VersionMajor, device.VersionMinor, device.VersionRelease],
            "client_model": _text(config.Model),
            "max_translation_velocity_m_s": config.MaxTranslationVelocity,
            "max_orientation_velocity_rad_s": config.MaxOrientationVelocity,
            "quick_status": self.quick_status(),
        }

    def close(self) -> list[str]:
        """Erase the trajectory FIFO, leave API control, CloseAPI. Best effort: returns what failed."""
        failures = []
        if self._initialised:
            for name in ("EraseAllTrajectories", "StopControlAPI"):
                try:
                    getattr(self._raw, name)()
                except ArmError as exc:
                    failures.append(str(exc))
        self._initialised = False
        failure = self._close_api_quietly()
        return failures + ([failure] if failure else [])

    def _close_api_quietly(self) -> str | None:
        if not self._api_open:
            return None
        self._api_open = False
        try:
            self._raw.CloseAPI()
        except ArmError as exc:
            return str(exc)
        return None

    # --- queries --------------------------------------------------------------------------------------------

    def quick_status(self) -> dict:
        status = QuickStatus()
        self._raw.GetQuickStatus(byref(status))
        return {name: int(getattr(status, name)) for name, _ in QuickStatus._fields_}

    def read_pose(self) -> dict:
        """Measured pose: ``pose`` = X, Y, Z (m), ThetaX/Y/Z (rad, Euler XYZ); ``fingers`` 0…6800."""
        position = CartesianPosition()
        self._raw.GetCartesianPosition(byref(position))
        c, f = position.Coordinates, position.Fingers
        return {"pose": [c.X, c.Y, c.Z, c.ThetaX, c.ThetaY, c.ThetaZ], "fingers": [f.Finger1, f.Finger2, f.Finger3]}

    # --- commands -------------------------------------------------------------------------------------------

    def move_home(self, settle_s: float = 1.0) -> None:
        """GetQuickStatus → StopControlAPI → EraseAllTrajectories → (pause) → StartControlAPI → MoveHome.

        The getter first, because with the arm gone the setters still succeed and ``MoveHome`` never
        returns. Then kinova-ros ``homeArm()``: stop, let the arm settle, take control, home. Blocks until
        the arm is home (the client gives it a long timeout); leaves cartesian control.
        """
        if not (math.isfinite(settle_s) and 0.0 <= settle_s <= 10.0):
            raise ValueError(f"settle_s must be within 0–10 s, got {settle_s}")
        self.quick_status()
        self._raw.StopControlAPI()
        self._raw.EraseAllTrajectories()
        time.sleep(settle_s)
        self._raw.StartControlAPI()
        self._raw.MoveHome()

    def init_fingers(self) -> None:
        """Open the fingers fully; InitFingers leaves angular control, so switch back to cartesian."""
        self._raw.InitFingers()
        self._raw.SetCartesianControl()

    def send_goal(self, pose, speeds, replace: bool) -> None:
        """[EraseAllTrajectories] → SetCartesianControl → SendAdvanceTrajectory with speed limitations."""
        point = _cartesian_point(_check_numbers(pose, 6, "pose"), speeds=_check_speeds(speeds))
        if replace:
            self._raw.EraseAllTrajectories()
        self._raw.SetCartesianControl()
        self._raw.SendAdvanceTrajectory(point)

    def resend_goal(self, pose, speeds) -> None:
        self._raw.SendAdvanceTrajectory(_cartesian_point(_check_numbers(pose, 6, "pose"), speeds=_check_speeds(speeds)))

    def set_fingers(self, fingers) -> None:
        """Move the fingers while the arm holds its commanded pose (kinova-ros ``setFingerPositions``).

        The arm part of the point is the current *command*, not the measured pose: building it from the
        measured pose makes the arm sag (kinova-ros #67).
        """
        fingers = _check_numbers(fingers, 3, "fingers")
        lo, hi = firmware.FINGER_RANGE
        if not all(lo <= f <= hi for f in fingers):
            raise ValueError(f"fingers {fingers} outside {lo}–{hi}")
        raw = self._raw
        control_type = c_int(-1)
        raw.GetControlType(byref(control_type))
        raw.EraseAllTrajectories()
        if control_type.value == ControlType.ANGULAR:
            command = AngularPosition()
            raw.GetAngularCommand(byref(command))
            point = _cartesian_point((0.0,) * 6, hand_mode=HandMode.POSITION_MODE, fingers=fingers,
                                     position_type=PositionType.ANGULAR_POSITION)
            point.Position.Actuators = command.Actuators
        else:
            command = CartesianPosition()
            raw.GetCartesianCommand(byref(command))
            c = command.Coordinates
            point = _cartesian_point((c.X, c.Y, c.Z, c.ThetaX, c.ThetaY, c.ThetaZ), hand_mode=HandMode.POSITION_MODE,
                                     fingers=fingers)
        raw.SendBasicTrajectory(point)

    def halt(self) -> None:
        """Stop and abandon every queued point, then take control again (kinova-ros stall/preempt)."""
        self._raw.StopControlAPI()
        self._raw.EraseAllTrajectories()
        self._raw.StartControlAPI()


# --- supervision hooks ---------------------------------------------------------------------------------------


@dataclass(frozen=True)
class FaultSpec:
    """Test-only: misbehave on the ``nth`` call of vendor function ``function``."""

    mode: str  #: "segfault" or "hang"
    function: str
    nth: int = 1

    @classmethod
    def parse(cls, text: str) -> "FaultSpec":
        parts = text.split(":")
        if len(parts) not in (2, 3) or parts[0] not in ("segfault", "hang") or not parts[1]:
            raise ValueError(f"{FAULT_ENV} must be 'segfault|hang:<Function>[:<n>]', got {text!r}")
        nth = int(parts[2]) if len(parts) == 3 else 1
        if nth < 1:
            raise ValueError(f"{FAULT_ENV} call number must be >= 1, got {nth}")
        return cls(parts[0], parts[1], nth)


class _SupervisedRaw:
    """Wraps the raw layer: reports each vendor call before making it, and injects a requested fault."""

    def __init__(self, raw, notify: Callable[[str], None], fault: FaultSpec | None):
        self._raw = raw
        self._notify = notify
        self._fault = fault
        self._counts: dict[str, int] = {}

    def __getattr__(self, name: str):
        function = getattr(self._raw, name)

        def call(*args):
            self._notify(name)
            self._counts[name] = self._counts.get(name, 0) + 1
            fault = self._fault
            if fault is not None and fault.function == name and self._counts[name] == fault.nth:
                if fault.mode == "segfault":
                    ctypes.string_at(0)  # a real SIGSEGV, as the vendor library produces
                threading.Event().wait()
            return function(*args)

        return call


def _write_all(fd: int, data: bytes) -> None:
    view = memoryview(data)
    while view:
        view = view[os.write(fd, view):]


def _serve(session: KinovaSession, fd_in: int, fd_out: int, request_id: list[int]) -> int:
    decoder = FrameDecoder()
    while True:
        data = os.read(fd_in, 1 << 16)
        if not data:
            session.close()  # the parent is gone: leave the arm stopped
            return 0
        for request in decoder.feed(data):
            request_id[0] = request.get("id", -1)
            op = request.get("op")
            try:
                reply = {"id": request_id[0], "ok": True, "result": session.handle(op, request.get("args"))}
            except Exception as exc:  # every failure goes back to the parent, which decides
                reply = {"id": request_id[0], "ok": False, "error": error_to_wire(exc)}
            _write_all(fd_out, encode_frame(reply))
            if op == "close":
                return 0


def main(argv: list[str] | None = None) -> int:
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    parser = argparse.ArgumentParser(description="Kinova worker (started by KinovaArm, not by hand)")
    parser.add_argument("--library", required=True)
    parser.add_argument("--family", choices=("usb", "ethernet"), default="usb")
    parser.add_argument("--layout-override", default=None)
    parser.add_argument("--fd-in", type=int, required=True)
    parser.add_argument("--fd-out", type=int, required=True)
    args = parser.parse_args(argv)
    request_id = [0]

    def notify(function: str) -> None:
        _write_all(args.fd_out, encode_frame({"id": request_id[0], "calling": function}))

    try:
        fault_text = os.environ.get(FAULT_ENV)
        fault = FaultSpec.parse(fault_text) if fault_text else None
        raw = load_library(args.library, family=args.family, layout_override=args.layout_override)
    except Exception as exc:
        _write_all(args.fd_out, encode_frame({"id": 0, "ok": False, "error": error_to_wire(exc)}))
        return 1
    hello = {"pid": os.getpid(), "sha256": raw.sha256, "layout": raw.layout, "family": raw.family}
    _write_all(args.fd_out, encode_frame({"id": 0, "ok": True, "result": hello}))
    session = KinovaSession(_SupervisedRaw(raw, notify, fault), family=args.family)
    return _serve(session, args.fd_in, args.fd_out, request_id)


if __name__ == "__main__":
    sys.exit(main())
