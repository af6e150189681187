"""The daemon's TOML configuration: strict reading into frozen settings, with the shipped defaults.

A config file has the sections ``[robot]``, ``[zenoh]``, ``[safety]`` (with ``[[safety.keep_out]]`` volumes),
``[sim]``, ``[kinova]`` (with ``[kinova.ethernet]``) and ``[tracker]``; every section and key is optional and
takes the default of ``default_config.toml`` (shipped in this package, printed by
``gaze-robot-daemon --print-default-config``). Unknown sections or keys and wrong types are refused with a
``ConfigError`` naming the file, the section and the key: a misspelt safety limit must never silently fall
back to its default.

Pure module: it reads and validates; the daemon (``robot_daemon.main``) builds the arm and the session.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping
from dataclasses import dataclass, field, fields
from importlib import resources

from robot_daemon.jaco2_kinematics import MODELS, joint_limit_violation
from robot_daemon.kinova import firmware
from robot_daemon.kinova.kinova_arm import EthernetSettings
from robot_daemon.safety_envelope import EnvelopeConfig, KeepOutBox, KeepOutCylinder
from shared.keys import RobotKeys, check_id
from shared.transport import TransportConfig

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib

__all__ = [
    "BACKENDS",
    "ConfigError",
    "RobotSettings",
    "SimSettings",
    "KinovaSettings",
    "TrackerSettings",
    "DaemonConfig",
    "default_config_text",
    "load_config",
    "config_from_dict",
    "config_from_text",
]

BACKENDS = ("sim", "kinova-usb", "kinova-ethernet")
_SECTIONS = ("robot", "zenoh", "safety", "sim", "kinova", "tracker")
#: The state is published 10–50 times a second (ArmState's contract); the loop runs 10–500 Hz.
_STATE_RATE_HZ = (10.0, 50.0)
_CONTROL_RATE_HZ = (10.0, 500.0)
_MIN_TIME_SCALE = 0.01  # slower than 1/100 of real time the sim arm would seem stalled to every check
_MAX_TIME_SCALE = 100.0


class ConfigError(ValueError):
    """The configuration is invalid; the message names the file, the section and the key."""


# --- typed reading of one table ---------------------------------------------------------------------------


def _type_name(value) -> str:
    return {bool: "boolean", int: "integer", float: "float", str: "string", list: "array", dict: "table"}.get(
        type(value), type(value).__name__)


def _number(value, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ConfigError(f"{where} must be a number, got {_type_name(value)} {value!r}")
    if not math.isfinite(value):
        raise ConfigError(f"{where} must be finite, got {value!r}")
    return float(value)


def _integer(value, where: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise ConfigError(f"{where} must be an integer, got {_type_name(value)} {value!r}")
    return value


def _boolean(value, where: str) -> bool:
    if not isinstance(value, bool):
        raise ConfigError(f"{where} must be true or false, got {_type_name(value)} {value!r}")
    return value


def _string(value, where: str) -> str:
    if not isinstance(value, str) or not value:
        raise ConfigError(f"{where} must be a non-empty string, got {_type_name(value)} {value!r}")
    return value


def _vector(length: int):
    def read(value, where: str) -> tuple[float, ...]:
        if not isinstance(value, list) or len(value) != length:
            raise ConfigError(f"{where} must be an array of {length} numbers, got {value!r}")
        return tuple(_number(v, f"{where}[{i}]") for i, v in enumerate(value))

    return read


def _id_list(value, where: str) -> tuple[str, ...]:
    if not isinstance(value, list):
        raise ConfigError(f"{where} must be an array of ids, got {_type_name(value)} {value!r}")
    ids = []
    for i, item in enumerate(value):
        try:
            ids.append(check_id(item, name=f"{where}[{i}]"))
        except ValueError as e:
            raise ConfigError(str(e)) from None
    return tuple(ids)


def _table(data, where: str) -> Mapping:
    if not isinstance(data, Mapping):
        raise ConfigError(f"{where} must be a table, got {_type_name(data)} {data!r}")
    return data


def _read(data: Mapping, where: str, schema: dict, *, subtables: tuple[str, ...] = ()) -> dict:
    """Validate ``data`` against ``schema`` (key → reader); returns only the keys present."""
    unknown = [k for k in data if k not in schema and k not in subtables]
    if unknown:
        known = ", ".join([*schema, *subtables])
        raise ConfigError(f"{where}: unknown key {unknown[0]!r}; known keys: {known}")
    return {key: schema[key](value, f"{where} {key}") for key, value in data.items() if key in schema}


def _in_range(value: float, lo: float, hi: float, where: str) -> None:
    if not lo <= value <= hi:
        raise ConfigError(f"{where} must be in [{lo:g}, {hi:g}], got {value:g}")


# --- sections ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class RobotSettings:
    """``[robot]``: which arm, how fast the loop runs, how it reconnects."""

    robot_id: str = "arm1"
    backend: str = "sim"
    control_rate_hz: float = 100.0
    state_rate_hz: float = 20.0
    reconnect_initial_s: float = 0.5
    reconnect_max_s: float = 10.0


@dataclass(frozen=True)
class SimSettings:
    """``[sim]``: the simulated Jaco²."""

    model: str = "j2n6s300"
    #: Simulated seconds per real second (>1 makes motions finish sooner: tests, demos).
    time_scale: float = 1.0
    start_q_deg: tuple[float, ...] | None = None  #: None = the model's home pose
    start_fingers: tuple[float, float, float] = (0.0, 0.0, 0.0)


@dataclass(frozen=True)
class KinovaSettings:
    """``[kinova]``: the vendor library and how ``KinovaArm`` drives it."""

    library_path: str | None = None
    serial_prefix: str | None = None
    layout_override: str | None = None
    home_on_connect: bool = True
    init_fingers: bool = False
    call_timeout_s: float = 2.0
    home_timeout_s: float = 60.0
    init_fingers_timeout_s: float = 20.0
    startup_timeout_s: float = 20.0
    ethernet: EthernetSettings | None = None


@dataclass(frozen=True)
class TrackerSettings:
    """``[tracker]``: whose goals count, and what a lost tracker does."""

    #: Tracker ids whose liveliness and goals count; empty = any id (identity is then Zenoh's ACL's job).
    allowed: tuple[str, ...] = ()
    #: Stop when any allowed tracker's token goes, even if another one is still alive.
    stop_on_any_loss: bool = True


@dataclass(frozen=True)
class DaemonConfig:
    robot: RobotSettings = field(default_factory=RobotSettings)
    zenoh: TransportConfig = field(default_factory=lambda: TransportConfig.defaults("daemon"))
    safety: EnvelopeConfig = field(default_factory=EnvelopeConfig)
    sim: SimSettings = field(default_factory=SimSettings)
    kinova: KinovaSettings = field(default_factory=KinovaSettings)
    tracker: TrackerSettings = field(default_factory=TrackerSettings)
    source: str = "<defaults>"  #: the file it was read from, for messages


def _robot(data: Mapping, where: str) -> RobotSettings:
    def backend(value, at):
        if value not in BACKENDS:
            raise ConfigError(f"{at} must be one of {', '.join(BACKENDS)}, got {value!r}")
        return value

    def robot_id(value, at):
        try:
            return RobotKeys(_string(value, at)).robot_id
        except ValueError as e:
            raise ConfigError(f"{at}: {e}") from None

    values = _read(data, where, {"robot_id": robot_id, "backend": backend, "control_rate_hz": _number,
                                 "state_rate_hz": _number, "reconnect_initial_s": _number,
                                 "reconnect_max_s": _number})
    settings = RobotSettings(**values)
    _in_range(settings.control_rate_hz, *_CONTROL_RATE_HZ, f"{where} control_rate_hz")
    _in_range(settings.state_rate_hz, *_STATE_RATE_HZ, f"{where} state_rate_hz")
    if settings.state_rate_hz > settings.control_rate_hz:
        raise ConfigError(f"{where} state_rate_hz ({settings.state_rate_hz:g}) cannot exceed control_rate_hz "
                          f"({settings.control_rate_hz:g}): the state is published from the loop")
    if settings.reconnect_initial_s <= 0 or settings.reconnect_max_s < settings.reconnect_initial_s:
        raise ConfigError(f"{where} needs 0 < reconnect_initial_s <= reconnect_max_s, got "
                          f"{settings.reconnect_initial_s:g} and {settings.reconnect_max_s:g}")
    return settings


def _keep_out(entries, where: str) -> tuple:
    if not isinstance(entries, list):
        raise ConfigError(f"{where} must be an array of tables ([[safety.keep_out]]), got {_type_name(entries)}")
    volumes = []
    for i, entry in enumerate(entries):
        at = f"{where} #{i + 1}"
        entry = _table(entry, at)
        kind = entry.get("kind")
        common = {"kind": _string, "name": _string}
        if kind == "box":
            values = _read(entry, at, {**common, "min_m": _vector(3), "max_m": _vector(3)})
            required, cls = ("name", "min_m", "max_m"), KeepOutBox
        elif kind == "cylinder":
            values = _read(entry, at, {**common, "center_xy_m": _vector(2), "radius_m": _number,
                                       "z_min_m": _number, "z_max_m": _number})
            required, cls = ("name", "center_xy_m", "radius_m", "z_min_m", "z_max_m"), KeepOutCylinder
        else:
            raise ConfigError(f"{at} kind must be \"box\" or \"cylinder\", got {kind!r}")
        missing = [k for k in required if k not in values]
        if missing:
            raise ConfigError(f"{at} ({kind}) is missing {', '.join(missing)}")
        del values["kind"]
        try:
            volumes.append(cls(**values))
        except ValueError as e:
            raise ConfigError(f"{at}: {e}") from None
    return tuple(volumes)


def _safety(data: Mapping, where: str, tracker: TrackerSettings) -> EnvelopeConfig:
    readers = {"max_age_ms": _integer, "max_clock_skew_ms": _integer, "min_goal_interval_s": _number,
               "min_command_interval_s": _number, "workspace_min_m": _vector(3), "workspace_max_m": _vector(3),
               "shoulder_m": _vector(3), "reach_m": _number, "min_reach_m": _number, "max_speed_m_s": _number,
               "max_angular_speed_rad_s": _number}
    if "allowed_trackers" in data:
        raise ConfigError(f"{where} allowed_trackers: set the allowed tracker ids in [tracker] allowed")
    values = _read(data, where, readers, subtables=("keep_out",))
    if "keep_out" in data:
        values["keep_out"] = _keep_out(data["keep_out"], "[[safety.keep_out]]")
    try:
        return EnvelopeConfig(**values, allowed_trackers=tracker.allowed)
    except ValueError as e:
        raise ConfigError(f"{where}: {e}") from None


def _sim(data: Mapping, where: str) -> SimSettings:
    def model(value, at):
        if value not in MODELS:
            raise ConfigError(f"{at} must be one of {', '.join(sorted(MODELS))}, got {value!r}")
        return value

    values = _read(data, where, {"model": model, "time_scale": _number, "start_q_deg": _vector(6),
                                 "start_fingers": _vector(3)})
    settings = SimSettings(**values)
    if not _MIN_TIME_SCALE <= settings.time_scale <= _MAX_TIME_SCALE:
        raise ConfigError(f"{where} time_scale must be in [{_MIN_TIME_SCALE:g}, {_MAX_TIME_SCALE:g}], "
                          f"got {settings.time_scale:g}")
    if any(not 0.0 <= f <= 6800.0 for f in settings.start_fingers):
        raise ConfigError(f"{where} start_fingers must lie in [0, 6800], got {list(settings.start_fingers)}")
    if settings.start_q_deg is not None:
        violation = joint_limit_violation([math.radians(q) for q in settings.start_q_deg],
                                          model=MODELS[settings.model])
        if violation:
            raise ConfigError(f"{where} start_q_deg {list(settings.start_q_deg)} is outside the {settings.model} "
                              f"joint limits: {violation}")
    return settings


def _kinova(data: Mapping, where: str, base_dir: str) -> KinovaSettings:
    readers = {"library_path": _string, "serial_prefix": _string, "layout_override": _string,
               "home_on_connect": _boolean, "init_fingers": _boolean, "call_timeout_s": _number,
               "home_timeout_s": _number, "init_fingers_timeout_s": _number, "startup_timeout_s": _number}
    values = _read(data, where, readers, subtables=("ethernet",))
    for name in ("call_timeout_s", "home_timeout_s", "init_fingers_timeout_s", "startup_timeout_s"):
        if name in values and values[name] <= 0:
            raise ConfigError(f"{where} {name} must be positive, got {values[name]:g}")
    if "library_path" in values:  # relative to the config file, not to wherever the daemon was started
        values["library_path"] = os.path.normpath(os.path.join(base_dir, os.path.expanduser(values["library_path"])))
    if "ethernet" in data:
        at = "[kinova.ethernet]"
        eth = _table(data["ethernet"], at)
        names = [f.name for f in fields(EthernetSettings)]
        readers = {n: (_integer if n.endswith(("_port", "_ms")) else _string) for n in names}
        eth_values = _read(eth, at, readers)
        if "local_ip" not in eth_values:
            raise ConfigError(f"{at} local_ip is required (this computer's address on the arm's network)")
        try:
            values["ethernet"] = EthernetSettings(**eth_values)
        except ValueError as e:
            raise ConfigError(f"{at}: {e}") from None
    return KinovaSettings(**values)


def _check_firmware_speeds(safety: EnvelopeConfig, backend: str) -> None:
    """The Jaco² firmware refuses slower points, and moving faster than the limit is not an option; the
    simulated Jaco² keeps to the same firmware."""
    too_slow = firmware.slower_than_firmware(safety.max_speed_m_s, safety.max_angular_speed_rad_s)
    if too_slow:
        raise ConfigError(f"[safety] {too_slow} (backend {backend!r}); set at least "
                          f"{firmware.TRANSLATION_SPEED_RANGE_M_S[0]:g} m/s and "
                          f"{firmware.ORIENTATION_SPEED_RANGE_RAD_S[0]:g} rad/s")


def _tracker(data: Mapping, where: str) -> TrackerSettings:
    return TrackerSettings(**_read(data, where, {"allowed": _id_list, "stop_on_any_loss": _boolean}))


# --- whole files -------------------------------------------------------------------------------------------


def config_from_dict(data: Mapping, *, source: str = "<dict>", base_dir: str = ".") -> DaemonConfig:
    """Validate a parsed TOML document. ``base_dir`` resolves relative paths ([kinova] library_path, the [zenoh]
    certificate, key and password files).

    Raises
    ------
    ConfigError
        Unknown section or key, wrong type or value; the message starts with ``source``.
    """
    try:
        data = _table(data, "the config")
        unknown = [k for k in data if k not in _SECTIONS]
        if unknown:
            raise ConfigError(f"unknown section [{unknown[0]}]; known sections: {', '.join(_SECTIONS)}")
        section = {name: _table(data.get(name, {}), f"[{name}]") for name in _SECTIONS}
        robot = _robot(section["robot"], "[robot]")
        tracker = _tracker(section["tracker"], "[tracker]")
        try:
            zenoh = TransportConfig.from_dict(section["zenoh"], role="daemon", base_dir=base_dir)
        except ValueError as e:
            text = str(e)
            raise ConfigError(f"[zenoh] {text.removeprefix('zenoh: ')}") from None
        config = DaemonConfig(robot=robot, zenoh=zenoh, safety=_safety(section["safety"], "[safety]", tracker),
                              sim=_sim(section["sim"], "[sim]"),
                              kinova=_kinova(section["kinova"], "[kinova]", base_dir), tracker=tracker,
                              source=source)
        if robot.backend.startswith("kinova") and config.kinova.library_path is None:
            raise ConfigError(f"[kinova] library_path is required for backend {robot.backend!r} (the vendor's "
                              "USBCommandLayerUbuntu.so or EthCommandLayerUbuntu.so; it is never shipped)")
        if robot.backend == "kinova-ethernet" and config.kinova.ethernet is None:
            raise ConfigError("[kinova.ethernet] is required for backend 'kinova-ethernet' (at least local_ip)")
        _check_firmware_speeds(config.safety, robot.backend)
        return config
    except ConfigError as e:
        raise ConfigError(f"{source}: {e}") from None


def config_from_text(text: str, *, source: str = "<text>", base_dir: str = ".") -> DaemonConfig:
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{source}: not valid TOML: {e}") from None
    return config_from_dict(data, source=source, base_dir=base_dir)


def load_config(path: str | os.PathLike) -> DaemonConfig:
    """Read and validate a config file.

    Raises
    ------
    ConfigError
        The file cannot be read, is not TOML, or does not validate.
    """
    path = os.fspath(path)
    try:
        with open(path, encoding="utf-8") as f:
            text = f.read()
    except (OSError, UnicodeDecodeError) as e:
        raise ConfigError(f"{path}: cannot read the config: {e}") from None
    return config_from_text(text, source=path, base_dir=os.path.dirname(os.path.abspath(path)))


def default_config_text() -> str:
    """The commented default config shipped with the package."""
    return resources.files("robot_daemon").joinpath("default_config.toml").read_text(encoding="utf-8")
