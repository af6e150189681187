"""Private raw layer over the Jaco² command-layer library: one ctypes binding per vendor function.

``load_library(path, family=...)`` is the only way in; nothing is loaded at import. It checks the file's
sha256 against :data:`layouts.KNOWN_LIBRARIES` and returns a :class:`RawKinova` whose attributes are the
vendor functions by their unprefixed names (``raw.InitAPI()``, ``raw.GetCartesianPosition(byref(pos))``),
each with ``argtypes`` (by-value structs as the Structure, ``T&`` as ``POINTER(T)``), ``restype = c_int``
and an ``errcheck`` that turns a non-success code into an :class:`~robot_daemon.arm.ArmError` carrying the
code and the function name. Symbols are resolved lazily, on first use, through the command layer's own
handle (never ``CDLL(None)``: the comm layer exports ``GetDevices``/``SetActiveDevice`` with other
signatures), with the ``Ethernet_`` prefix for the Ethernet family.

This layer does not make calls safe: several vendor functions segfault when called before a successful
``InitAPI``. That gate is in the worker (``worker.KinovaSession``), which runs this in a child process.
"""

from __future__ import annotations

import ctypes
import os
from ctypes import POINTER, c_int
from pathlib import Path

from robot_daemon.arm import ArmError, ArmInitError, ArmOperationError, ArmUnavailable
from robot_daemon.kinova import layouts
from robot_daemon.kinova.layouts import (
    AngularPosition,
    CartesianPosition,
    ClientConfigurations,
    EthernetCommConfig,
    KinovaDevice,
    QuickStatus,
    TrajectoryPoint,
)

__all__ = [
    "NO_ERROR_KINOVA",
    "ERROR_NAMES",
    "FAMILIES",
    "SIGNATURES",
    "COMM_LAYER_FILE",
    "error_from_code",
    "layout_for_library",
    "RawKinova",
    "load_library",
]

NO_ERROR_KINOVA = 1

ERROR_NAMES = {
    1: "NO_ERROR_KINOVA",
    666: "UNKNOWN_ERROR",
    1001: "ERROR_LOAD_USB_LIBRARY",
    1002: "ERROR_OPEN_METHOD",
    1003: "ERROR_WRITE_METHOD",
    1004: "ERROR_READ_METHOD",
    1005: "ERROR_READ_INT_METHOD",
    1006: "ERROR_FREE_LIBRARY",
    1007: "ERROR_JACO_CONNECTION",
    1008: "ERROR_CLAIM_INTERFACE",
    1009: "ERROR_UNKNOWN_DEVICE",
    1010: "ERROR_NOT_INITIALIZED",
    1011: "ERROR_LIBUSB_NO_DEVICE",
    1012: "ERROR_LIBUSB_BUSY",
    1013: "ERROR_LIBUSB_NOT_SUPPORTED",
    1014: "ERROR_SENDPACKET_UNKNOWN",
    1015: "ERROR_NO_DEVICE_FOUND",
    1016: "ERROR_OPERATION_INCOMPLETED",
    1017: "ERROR_RS485_INVALID_HANDLE",
    1018: "ERROR_RS485_IO_PENDING",
    1019: "ERROR_RS485_NOT_ENOUGH_MEMORY",
    1020: "ERROR_RS485_TIMEOUT",
    1021: "ERROR_FUNCTION_NOT_ACCESSIBLE",
    1022: "ERROR_COMM_TIMEOUT",
    2001: "ERROR_INIT_API",
    2002: "ERROR_LOAD_COMM_DLL",
    2003: "JACO_NACK_FIRST",
    2004: "JACO_COMM_FAILED",
    2005: "JACO_NACK_NORMAL",
    2006: "ERROR_INIT_COMM_METHOD",
    2007: "ERROR_CLOSE_METHOD",
    2008: "ERROR_GET_DEVICE_COUNT_METHOD",
    2009: "ERROR_SEND_PACKET_METHOD",
    2010: "ERROR_SET_ACTIVE_DEVICE_METHOD",
    2011: "ERROR_GET_DEVICES_LIST_METHOD",
    2012: "ERROR_SEMAPHORE_FAILED",
    2013: "ERROR_SCAN_FOR_NEW_DEVICE",
    2014: "ERROR_GET_ACTIVE_DEVICE_METHOD",
    2015: "ERROR_OPEN_RS485_ACTIVATE",
    2100: "ERROR_INVALID_PARAM",
    2101: "ERROR_API_NOT_INITIALIZED",
    2102: "ERROR_INIT_DATA_STRUCTURES_METHOD",
    5001: "ERROR_UNKNOWFILE",
    5002: "ERROR_MEMORY",
    5003: "ERROR_FILEREADING",
    9999: "ERROR_NACK_RECEIVED",
}

#: The arm is not reachable: nothing plugged in, USB link lost, device busy elsewhere.
_UNAVAILABLE = {1001, 1007, 1008, 1009, 1010, 1011, 1012, 1013, 1015, 1022, 2004}
#: The library could not bring the API up.
_INIT = {2001, 2002, 2006, 2012, 2101, 2102}

#: family → (symbol prefix, comm-layer file the command layer dlopens by bare name)
FAMILIES = {"usb": ("", "USBCommLayerUbuntu.so"), "ethernet": ("Ethernet_", "EthCommLayerUbuntu.so")}
COMM_LAYER_FILE = {family: comm for family, (_, comm) in FAMILIES.items()}

_HINTS = {
    1015: "no arm found: check power and cable, install the udev rule and re-plug, close Kinova Development Center "
          "and Torque Console (docs/kinova.md)",
    2012: "the KinovaMutex semaphore failed: check owner and mode of /dev/shm/sem.KinovaMutex (docs/kinova.md)",
    2101: "the API is not initialised (InitAPI did not succeed)",
}


def _hint(code: int, family: str) -> str:
    if code == 2002:
        comm = COMM_LAYER_FILE.get(family, COMM_LAYER_FILE["usb"])
        return (f"the command layer could not load {comm}: it dlopens it by bare name, so its directory must be in "
                f"LD_LIBRARY_PATH when the process starts, or installed in a directory known to ldconfig (e.g. copy "
                f"it to /usr/local/lib and run ldconfig); see docs/kinova.md")
    return _HINTS.get(code, "")


def error_from_code(code: int, function: str, *, family: str = "usb") -> ArmError:
    """The typed error for vendor return ``code`` from ``function`` (1 = success is not an error).

    ``ArmUnavailable`` for "no arm / link lost" codes (1015, 1007, …), ``ArmInitError`` for API start-up
    codes (2001, 2002, 2012, 2101, …), ``ArmOperationError`` for everything else.
    """
    if code == NO_ERROR_KINOVA:
        raise ValueError(f"code 1 from {function} is success, not an error")
    name = ERROR_NAMES.get(code, "unknown code")
    hint = _hint(code, family)
    message = f"{function} returned {code} ({name})" + (f": {hint}" if hint else "")
    cls = ArmUnavailable if code in _UNAVAILABLE else ArmInitError if code in _INIT else ArmOperationError
    return cls(message, code=code, function=function)


# --- signatures ----------------------------------------------------------------------------------------------

_CODE = "code"  # errcheck: the return value is an error code, 1 = success
_COUNT = "count"  # errcheck: the return value is a device count (GetDevices reports its code through result)

#: unprefixed name → (argtypes, kind of return value). Only functions the worker uses are bound.
SIGNATURES: dict[str, tuple[list, str]] = {
    "GetAPIVersion": ([POINTER(c_int)], _CODE),  # int Response[API_VERSION_COUNT]
    "InitAPI": ([], _CODE),
    "InitEthernetAPI": ([POINTER(EthernetCommConfig)], _CODE),  # Ethernet family only
    "CloseAPI": ([], _CODE),
    "GetDevices": ([POINTER(KinovaDevice), POINTER(c_int)], _COUNT),  # KinovaDevice devices[20], int &result
    "SetActiveDevice": ([KinovaDevice], _CODE),  # by value
    "GetClientConfigurations": ([POINTER(ClientConfigurations)], _CODE),
    "StartControlAPI": ([], _CODE),
    "StopControlAPI": ([], _CODE),
    "EraseAllTrajectories": ([], _CODE),
    "SetCartesianControl": ([], _CODE),
    "GetControlType": ([POINTER(c_int)], _CODE),
    "SendBasicTrajectory": ([TrajectoryPoint], _CODE),  # by value; ignores Limitations
    "SendAdvanceTrajectory": ([TrajectoryPoint], _CODE),  # by value; honours LimitationsActive
    "GetCartesianPosition": ([POINTER(CartesianPosition)], _CODE),
    "GetCartesianCommand": ([POINTER(CartesianPosition)], _CODE),
    "GetAngularCommand": ([POINTER(AngularPosition)], _CODE),
    "GetQuickStatus": ([POINTER(QuickStatus)], _CODE),
    "MoveHome": ([], _CODE),  # blocks until home; never returns on a comm failure
    "InitFingers": ([], _CODE),  # blocks seconds; leaves angular control
}

#: What each family needs exported before anything is called (the rest of ``SIGNATURES`` is bound on use).
_REQUIRED = {
    "usb": ("GetAPIVersion", "InitAPI", "CloseAPI", "GetDevices", "SetActiveDevice"),
    "ethernet": ("GetAPIVersion", "InitEthernetAPI", "CloseAPI", "GetDevices", "SetActiveDevice"),
}


class RawKinova:
    """The vendor functions of one loaded command layer, bound on first attribute access.

    ``raw.<Name>(...)`` calls ``<prefix><Name>`` with the C signature in :data:`SIGNATURES`; a non-success
    code raises the :func:`error_from_code` error. Not thread-safe (neither is the vendor library): the
    worker calls it from one thread.
    """

    def __init__(self, lib: ctypes.CDLL, *, family: str, path: str, sha256: str, layout: str):
        if family not in FAMILIES:
            raise ValueError(f"family must be one of {sorted(FAMILIES)}, got {family!r}")
        self._lib = lib
        self.family = family
        self.prefix = FAMILIES[family][0]
        self.path = path
        self.sha256 = sha256
        self.layout = layout

    def __getattr__(self, name: str):
        if name.startswith("_") or name not in SIGNATURES:
            raise AttributeError(name)
        argtypes, kind = SIGNATURES[name]
        symbol = self.prefix + name
        try:
            function = getattr(self._lib, symbol)
        except AttributeError:
            raise ArmUnavailable(f"{self.path} does not export {symbol}", function=symbol) from None
        function.argtypes = argtypes
        function.restype = c_int
        function.errcheck = self._check_count if kind == _COUNT else self._check_code
        setattr(self, name, function)  # later lookups skip __getattr__
        return function

    def missing_symbols(self) -> list[str]:
        """Required symbols of this family that the library does not export."""
        return [self.prefix + name for name in _REQUIRED[self.family] if not hasattr(self._lib, self.prefix + name)]

    def _check_code(self, result, function, args):
        if result != NO_ERROR_KINOVA:
            raise error_from_code(result, function.__name__, family=self.family)
        return result

    @staticmethod
    def _check_count(result, function, args):
        if not 0 <= result <= layouts.MAX_KINOVA_DEVICE:
            raise ArmOperationError(f"{function.__name__} returned an impossible device count {result}",
                                    code=result, function=function.__name__)
        return result


def layout_for_library(sha256: str, *, family: str, layout_override: str | None = None) -> str:
    """The struct layout of the command layer with this sha256, or raise ``ArmUnavailable``.

    An unknown hash is refused unless ``layout_override`` names a layout in :data:`layouts.LAYOUTS`: the
    user vouches that their build has that layout (for a library rebuilt from the same headers).
    """
    if layout_override is not None and layout_override not in layouts.LAYOUTS:
        raise ArmUnavailable(f"layout_override {layout_override!r} is not a known layout (known: {list(layouts.LAYOUTS)})")
    known = layouts.KNOWN_LIBRARIES.get(sha256)
    if known is None:
        if layout_override is None:
            raise ArmUnavailable(
                f"unknown Kinova library (sha256 {sha256}): its struct layout cannot be verified. Use the kinova-ros "
                f"command layer, or set layout_override={layouts.LAYOUT_KINOVA_ROS_7DOF!r} if you know this build "
                f"has the 7-actuator kinova-ros layout (docs/kinova.md)")
        return layout_override
    if known.role != "command":
        raise ArmUnavailable(f"sha256 {sha256} is {known.file_name}, a comm layer; give the path of the command layer "
                             f"(the command layer loads the comm layer itself)")
    if known.family != family:
        raise ArmUnavailable(f"sha256 {sha256} is {known.file_name} (family {known.family!r}), but family={family!r}")
    return known.layout


def load_library(path: str | os.PathLike, *, family: str = "usb", layout_override: str | None = None) -> RawKinova:
    """Load the command layer at ``path`` after checking its sha256 against the known layouts.

    Raises ``ArmUnavailable`` if the file is missing, unknown (without ``layout_override``), of the wrong
    family or role, not loadable (e.g. ``libusb-1.0.so.0`` missing), or lacks a required export.
    Nothing is called: ``InitAPI`` is the caller's decision.
    """
    if family not in FAMILIES:
        raise ValueError(f"family must be one of {sorted(FAMILIES)}, got {family!r}")
    path = Path(path)
    if not path.is_file():
        raise ArmUnavailable(f"Kinova library not found: {path}")
    sha256 = layouts.sha256_of_file(path)
    layout = layout_for_library(sha256, family=family, layout_override=layout_override)
    try:
        lib = ctypes.CDLL(str(path.resolve()))
    except OSError as exc:
        raise ArmUnavailable(f"cannot load {path}: {exc}") from exc
    raw = RawKinova(lib, family=family, path=str(path), sha256=sha256, layout=layout)
    missing = raw.missing_symbols()
    if missing:
        raise ArmUnavailable(f"{path} does not export {', '.join(missing)}: not a {family} command layer")
    return raw
