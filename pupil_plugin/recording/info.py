"""``info.player.json``: the recording's meta data, format "2.3" as Pupil Capture 3.x writes it.

Pupil Player validates it with ``pupil_recording/info/recording_info_2_3.py``: the three times must be JSON floats
(an integer fails there), the uuid must parse, versions must be version strings. We check the same things, plus
finiteness, and say which key is wrong. The file is JSON with ``indent=4`` and sorted keys.

``duration_s`` may be negative: Capture writes (Pupil time at stop − ``start_time_synced_s``), so a recording
during which Pupil time was set back (Pupil Remote ``T``) has a negative one, and Player opens it. We
read it as it is; :class:`~.writer.RecordingWriter` never writes one below 0.

Clocks: ``start_time_synced_s`` is Pupil time, ``start_time_system_s`` is Unix time of the same instant, so
``t_unix_s = t_pupil_s + (start_time_system_s - start_time_synced_s)``.
"""

from __future__ import annotations

import getpass
import json
import math
import os
import platform
import re
import uuid as uuid_module
from dataclasses import dataclass, field
from pathlib import Path

from .problems import DecodeError

__all__ = [
    "INFO_FILE_NAME",
    "META_VERSION",
    "UNIX_TIME_RANGE_S",
    "MIN_PLAYER_VERSION",
    "RECORDING_SOFTWARE_NAME",
    "InfoFileError",
    "RecordingInfo",
    "read_info",
    "write_info",
    "pupil_system_info",
]

INFO_FILE_NAME = "info.player.json"
META_VERSION = "2.3"
MIN_PLAYER_VERSION = "2.0"
RECORDING_SOFTWARE_NAME = "Pupil Capture"
_REQUIRED_KEYS = ("meta_version", "min_player_version", "recording_uuid", "start_time_system_s",
                  "start_time_synced_s", "duration_s", "recording_software_name", "recording_software_version")
_VERSION_RE = re.compile(r"^\d+(\.\d+)*$")
#: A start time a real clock gives: 1970 up to 2100-01-01 in Unix seconds. Beyond it, the Unix times of the
#: recording's events (nanoseconds in every message) would not fit in 64 bits, or not even in a float.
UNIX_TIME_RANGE_S = (0.0, 4_102_444_800.0)


class InfoFileError(DecodeError):
    """``info.player.json`` is missing a key or has a value Pupil Player would reject."""


def pupil_system_info() -> str:
    """The ``system_info`` string in the format of Pupil's ``methods.get_system_info()``."""
    try:
        user = getpass.getuser()
    except (KeyError, OSError):
        user = "unknown"
    uname = platform.uname()
    return f"User: {user}, Platform: {uname.system}, Machine: {uname.node}, Release: {uname.release}, " \
           f"Version: {uname.version}"


def _check_float(key: str, value) -> float:
    # Pupil's validator is isinstance(value, float): a JSON integer is refused, so we refuse it too.
    if not isinstance(value, float):
        raise InfoFileError(f"{INFO_FILE_NAME}: {key} must be a JSON float, got {type(value).__name__} {value!r}")
    if not math.isfinite(value):
        raise InfoFileError(f"{INFO_FILE_NAME}: {key} must be finite, got {value}")
    return value


def _check_str(key: str, value) -> str:
    if not isinstance(value, str):
        raise InfoFileError(f"{INFO_FILE_NAME}: {key} must be a string, got {type(value).__name__} {value!r}")
    return value


def _check_version(key: str, value) -> str:
    if not _VERSION_RE.match(_check_str(key, value)):
        raise InfoFileError(f"{INFO_FILE_NAME}: {key} must be a version like '2.3', got {value!r}")
    return value


@dataclass(frozen=True)
class RecordingInfo:
    """The content of ``info.player.json`` (meta version 2.3).

    Parameters
    ----------
    start_time_system_s : float
        Unix time (s) when the recording started, within :data:`UNIX_TIME_RANGE_S` (1970 to 2100).
    start_time_synced_s : float
        Pupil time (s) of the same instant.
    duration_s : float
        Pupil time at the end minus ``start_time_synced_s`` (s); negative when Pupil time was set back during the
        recording (module docstring).
    recording_uuid : str
        A UUID string; a fresh uuid4 by default.
    recording_software_version : str
        Version of the recording software (Pupil Capture's own version inside Capture).
    recording_name : str
        Free text; Pupil uses the session name (the date folder).
    system_info : str
        Free text; Pupil writes user, platform, machine, release and kernel version.
    """

    start_time_system_s: float
    start_time_synced_s: float
    duration_s: float = 0.0
    recording_uuid: str = field(default_factory=lambda: str(uuid_module.uuid4()))
    recording_software_version: str = "3.6.0"
    recording_name: str = ""
    system_info: str = ""
    recording_software_name: str = RECORDING_SOFTWARE_NAME
    meta_version: str = META_VERSION
    min_player_version: str = MIN_PLAYER_VERSION

    def __post_init__(self):
        for key in ("start_time_system_s", "start_time_synced_s", "duration_s"):
            value = getattr(self, key)
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise ValueError(f"{key} must be a number of seconds, got {value!r}")
            object.__setattr__(self, key, float(value))
            _check_float(key, getattr(self, key))
        low, high = UNIX_TIME_RANGE_S
        if not low <= self.start_time_system_s < high:
            raise InfoFileError(f"{INFO_FILE_NAME}: start_time_system_s must be a Unix time from 1970 to 2100 "
                                f"({low:.0f} to {high:.0f} s), got {self.start_time_system_s!r}")
        try:
            uuid_module.UUID(_check_str("recording_uuid", self.recording_uuid))
        except ValueError as exc:
            raise InfoFileError(f"{INFO_FILE_NAME}: recording_uuid {self.recording_uuid!r} is not a UUID") from exc
        for key in ("recording_software_version", "recording_name", "system_info", "recording_software_name"):
            _check_str(key, getattr(self, key))
        _check_version("meta_version", self.meta_version)
        _check_version("min_player_version", self.min_player_version)
        if not self.meta_version.startswith("2."):
            raise InfoFileError(f"{INFO_FILE_NAME}: meta_version {self.meta_version!r} is not a 2.x format")

    # --- clocks -------------------------------------------------------------------------------------------------

    @property
    def unix_minus_pupil_s(self) -> float:
        """Offset to add to Pupil time to get Unix time, in seconds."""
        return self.start_time_system_s - self.start_time_synced_s

    def unix_s_from_pupil_s(self, t_pupil_s):
        """Unix time (s) of Pupil time ``t_pupil_s`` (scalar or array)."""
        return t_pupil_s + self.unix_minus_pupil_s

    def pupil_s_from_unix_s(self, t_unix_s):
        """Pupil time (s) of Unix time ``t_unix_s`` (scalar or array)."""
        return t_unix_s - self.unix_minus_pupil_s

    # --- JSON ---------------------------------------------------------------------------------------------------

    def to_json_dict(self) -> dict:
        return {key: getattr(self, key) for key in (*_REQUIRED_KEYS, "recording_name", "system_info")}

    @classmethod
    def from_json_dict(cls, data, *, rec_dir_name: str = "") -> "RecordingInfo":
        """Validate a decoded ``info.player.json``; optional keys default as Pupil defaults them."""
        if not isinstance(data, dict):
            raise InfoFileError(f"{INFO_FILE_NAME} must hold a JSON object, got {type(data).__name__}")
        missing = [key for key in _REQUIRED_KEYS if key not in data]
        if missing:
            raise InfoFileError(f"{INFO_FILE_NAME} is missing {', '.join(missing)}")
        for key in ("start_time_system_s", "start_time_synced_s", "duration_s"):
            _check_float(key, data[key])
        try:
            return cls(
                start_time_system_s=data["start_time_system_s"],
                start_time_synced_s=data["start_time_synced_s"],
                duration_s=data["duration_s"],
                recording_uuid=data["recording_uuid"],
                recording_software_version=data["recording_software_version"],
                recording_name=data.get("recording_name", rec_dir_name),
                system_info=data.get("system_info", ""),
                recording_software_name=data["recording_software_name"],
                meta_version=data["meta_version"],
                min_player_version=data["min_player_version"],
            )
        except InfoFileError:
            raise
        except ValueError as exc:
            raise InfoFileError(f"{INFO_FILE_NAME}: {exc}") from None


def read_info(rec_dir) -> RecordingInfo:
    """Read and validate ``<rec_dir>/info.player.json``.

    Raises
    ------
    FileNotFoundError
        When the file does not exist.
    InfoFileError
        When it is not JSON or a key is missing or invalid (the message names it).
    """
    path = Path(rec_dir) / INFO_FILE_NAME
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InfoFileError(f"{INFO_FILE_NAME} is not valid JSON: {exc}") from None
    return RecordingInfo.from_json_dict(data, rec_dir_name=Path(os.path.abspath(rec_dir)).name)


def write_info(rec_dir, info: RecordingInfo) -> Path:
    """Write ``info`` as ``<rec_dir>/info.player.json`` (replacing it atomically); returns the path."""
    path = Path(rec_dir) / INFO_FILE_NAME
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w", encoding="utf-8") as fh:
        json.dump(info.to_json_dict(), fh, indent=4, sort_keys=True)
    os.replace(tmp, path)
    return path
