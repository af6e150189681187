"""The replay's TOML configuration: the pipeline's parameters, where openness comes from, and where goals go.

Every section and key is optional; a missing one takes the pipeline's default (the thesis values and what the
simulator measurements support). Unknown sections or keys and wrong types are refused with a ``ValueError`` naming
the file, the section and the key, and listing the keys that exist — a misspelt threshold must never silently fall
back to its default. ``docs/replay.md`` shows a complete file.

Sections:

``[pipeline]``
    ``mode`` (``"closest_marker"`` or ``"gaze_intersection"``), ``workspace`` and ``blink_profile`` (paths,
    relative to the config file), ``tracker_id``, ``min_gaze_confidence``, ``max_gaze_gap_s``,
    ``depth_correction`` (a path: the file ``gaze-robot fit-depth --out`` wrote).
``[localizer]`` (with ``[localizer.tracking]``, ``[localizer.depth]``, ``[localizer.correction]``),
``[intersection]``, ``[stability]``, ``[decision]``
    The fields of ``LocalizerParams``, ``IntersectionParams``, ``StabilityParams`` and ``DecisionParams`` (whose
    ``mode`` is ``[pipeline] mode``), by name.
``[depth_correction]``
    ``coefficients``: the snippet ``gaze-robot fit-depth`` prints, pasted as it is; the same as
    ``[localizer.correction]``. The depth correction may be given in one of these three places only.
``[replay]``
    ``openness``: ``"auto"`` (the recorded openness stream if there is one, else the eye videos), ``"video"`` or
    ``"recorded"``.
``[publish]``
    ``robot_id`` (whose daemon gets the goals), ``speed`` (1.0 = paced as recorded), ``connect_timeout_s``
    (how long to wait for the daemon's liveliness token).
``[zenoh]``
    The tracker's Zenoh settings, as in the plugin (``shared.transport.TransportConfig``, role ``tracker``).

Pure module: reads and validates, never opens a session.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

from pupil_plugin.core.blink_profile import BlinkProfile, ProfileError, load_blink_profile
from pupil_plugin.core.decision import DecisionParams
from pupil_plugin.core.depth_correction import DepthCorrection
from pupil_plugin.core.gaze_intersection import IntersectionParams
from pupil_plugin.core.localization import LocalizerParams
from pupil_plugin.core.markers import aruco_dictionary, check_detector_parameters
from pupil_plugin.core.pipeline import PipelineConfig
from pupil_plugin.core.stability_window import StabilityParams
from pupil_plugin.core.workspace import Workspace, default_workspace_path, load_workspace, read_toml
from shared.keys import RobotKeys, check_id
from shared.messages import GoalMethod
from shared.transport import TransportConfig

__all__ = ["OPENNESS_SOURCES", "PublishSettings", "ReplayConfig", "load_replay_config", "replay_config_from_dict"]

OPENNESS_SOURCES = ("auto", "video", "recorded")
_SECTIONS = ("pipeline", "localizer", "intersection", "stability", "decision", "depth_correction", "replay",
             "publish", "zenoh")
_PIPELINE_KEYS = ("mode", "workspace", "blink_profile", "tracker_id", "min_gaze_confidence", "max_gaze_gap_s",
                  "depth_correction")
_PARAMS = {"localizer": LocalizerParams, "intersection": IntersectionParams, "stability": StabilityParams,
           "decision": DecisionParams}


@dataclass(frozen=True)
class PublishSettings:
    """Where ``--publish`` sends the goals and how.

    Attributes
    ----------
    robot_id : str
        The daemon's robot id (its keys are ``gaze_robot/<robot_id>/…``).
    speed : float
        Pacing: goals go out at their recorded offsets from the start divided by ``speed`` (1.0 = as recorded).
    connect_timeout_s : float
        How long to wait for the daemon's liveliness token before giving up.
    transport : TransportConfig
        The tracker's Zenoh session (client of the daemon on loopback by default).
    """

    robot_id: str = "arm1"
    speed: float = 1.0
    connect_timeout_s: float = 10.0
    transport: TransportConfig = field(default_factory=lambda: TransportConfig.defaults("tracker"))

    def __post_init__(self):
        RobotKeys(self.robot_id)  # validates the id
        for name in ("speed", "connect_timeout_s"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not (math.isfinite(value)
                                                                                     and value > 0):
                raise ValueError(f"publish.{name} must be a positive number, got {value!r}")


@dataclass(frozen=True)
class ReplayConfig:
    """Everything ``gaze-robot replay`` needs besides the recording.

    Attributes
    ----------
    pipeline : PipelineConfig
    tracker_id : str
    openness : {"auto", "video", "recorded"}
    publish : PublishSettings
    source : str
        The file it came from (``"<defaults>"`` otherwise), for messages.
    """

    pipeline: PipelineConfig
    tracker_id: str = "tracker"
    openness: str = "auto"
    publish: PublishSettings = field(default_factory=PublishSettings)
    source: str = "<defaults>"

    def __post_init__(self):
        check_id(self.tracker_id, name="tracker_id")
        if self.openness not in OPENNESS_SOURCES:
            raise ValueError(f"openness must be one of {', '.join(OPENNESS_SOURCES)}, got {self.openness!r}")

    @classmethod
    def defaults(cls, *, mode: GoalMethod | str = GoalMethod.CLOSEST_MARKER) -> ReplayConfig:
        """The shipped workspace, the thesis blink profile, pipeline defaults, in ``mode``."""
        return cls(PipelineConfig(workspace=load_workspace(default_workspace_path()), mode=GoalMethod(mode)))


def load_replay_config(path) -> ReplayConfig:
    """Read and validate a replay config file.

    Raises
    ------
    ValueError
        Not TOML, an unknown section or key, a wrong type or value (the message names the file and the key), or
        a workspace / blink profile that cannot be loaded.
    OSError
        The file cannot be read.
    """
    path = Path(path)
    return replay_config_from_dict(read_toml(path), source=str(path), base_dir=path.parent)


def replay_config_from_dict(data: Mapping, *, source: str = "<memory>", base_dir=None) -> ReplayConfig:
    """Validate parsed TOML (dicts) into a :class:`ReplayConfig`; relative paths are relative to ``base_dir``."""
    _known(data, source, "", _SECTIONS)
    base = Path(base_dir) if base_dir is not None else Path.cwd()
    pipeline = _table(data.get("pipeline", {}), source, "pipeline")
    _known(pipeline, source, "pipeline", _PIPELINE_KEYS)
    mode = _choice(pipeline.get("mode", GoalMethod.CLOSEST_MARKER.value), source, "pipeline.mode",
                   tuple(m.value for m in GoalMethod))
    workspace_path = _path(pipeline.get("workspace"), source, "pipeline.workspace", base) or default_workspace_path()
    try:
        workspace = load_workspace(workspace_path)
    except (OSError, ValueError) as exc:
        raise ValueError(f"{source}: pipeline.workspace: {exc}") from None
    profile_path = _path(pipeline.get("blink_profile"), source, "pipeline.blink_profile", base)
    try:
        profile = load_blink_profile(profile_path) if profile_path else BlinkProfile()
    except ProfileError as exc:
        raise ValueError(f"{source}: pipeline.blink_profile: {exc}") from None
    params = {}
    for section, cls in _PARAMS.items():
        table = _table(data.get(section, {}), source, section)
        if section == "decision" and "mode" in table:
            _fail(source, "decision.mode", "is [pipeline] mode; set it there")
        values = _dataclass_values(cls, table, source, section)
        if section == "decision":
            values["mode"] = GoalMethod(mode)
        params[section] = _construct(cls, values, source, section)
    _check_detector(params["localizer"], workspace, source)
    correction = _depth_correction(data, pipeline, source, base)
    if correction is not None:
        params["localizer"] = dataclasses.replace(params["localizer"], correction=correction)
    extra = {}
    for key, check in (("min_gaze_confidence", _number), ("max_gaze_gap_s", _number)):
        if key in pipeline:
            extra[key] = check(pipeline[key], source, f"pipeline.{key}")
    try:
        config = PipelineConfig(workspace=workspace, profile=profile, mode=GoalMethod(mode), **params, **extra)
    except ValueError as exc:
        raise ValueError(f"{source}: pipeline: {exc}") from None

    replay = _table(data.get("replay", {}), source, "replay")
    _known(replay, source, "replay", ("openness",))
    openness = _choice(replay.get("openness", "auto"), source, "replay.openness", OPENNESS_SOURCES)
    publish = _publish(data, source, base)
    tracker_id = pipeline.get("tracker_id", "tracker")
    try:
        return ReplayConfig(config, tracker_id=tracker_id, openness=openness, publish=publish, source=source)
    except ValueError as exc:
        raise ValueError(f"{source}: {exc}") from None


# --- helpers ----------------------------------------------------------------------------------------------------


def _fail(source: str, key: str, problem: str):
    raise ValueError(f"{source}: {key}: {problem}" if key else f"{source}: {problem}")


def _table(value, source: str, key: str) -> Mapping:
    if not isinstance(value, Mapping):
        _fail(source, key, f"must be a table, got {type(value).__name__}")
    return value


def _known(table: Mapping, source: str, key: str, known) -> None:
    unknown = sorted(set(table) - set(known))
    if unknown:
        where = f"[{key}]" if key else "top level"
        _fail(source, key, f"unknown key(s) {', '.join(map(repr, unknown))} in {where}; known: {', '.join(known)}")


def _number(value, source: str, key: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        _fail(source, key, f"must be a finite number, got {value!r}")
    return float(value)


def _integer(value, source: str, key: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        _fail(source, key, f"must be an integer, got {value!r}")
    return value


def _choice(value, source: str, key: str, choices) -> str:
    if value not in choices:
        _fail(source, key, f"must be one of {', '.join(map(repr, choices))}, got {value!r}")
    return value


def _path(value, source: str, key: str, base: Path) -> Path | None:
    if value is None:
        return None
    if not isinstance(value, str) or not value:
        _fail(source, key, f"must be a path string, got {value!r}")
    path = Path(value).expanduser()
    return path if path.is_absolute() else base / path


def _value_like(default, value, source: str, key: str):
    """``value`` checked against the type of the field's ``default``."""
    if dataclasses.is_dataclass(default):
        table = _table(value, source, key)
        return _construct(type(default), _dataclass_values(type(default), table, source, key), source, key)
    if isinstance(default, bool):
        if not isinstance(value, bool):
            _fail(source, key, f"must be true or false, got {value!r}")
        return value
    if isinstance(default, int):
        return _integer(value, source, key)
    if isinstance(default, float):
        return _number(value, source, key)
    if isinstance(default, str) or default is None:
        if not isinstance(value, str):
            _fail(source, key, f"must be a string, got {value!r}")
        return value
    if isinstance(default, tuple):
        if not isinstance(value, list):
            _fail(source, key, f"must be an array, got {value!r}")
        if default and all(isinstance(d, int) and not isinstance(d, bool) for d in default):
            return tuple(_integer(v, source, f"{key}[{i}]") for i, v in enumerate(value))
        return tuple(_number(v, source, f"{key}[{i}]") for i, v in enumerate(value))
    if isinstance(default, Mapping):
        table = _table(value, source, key)
        return {k: (v if isinstance(v, (int, float)) and not isinstance(v, bool)
                    else _fail(source, f"{key}.{k}", f"must be a number, got {v!r}")) for k, v in table.items()}
    raise TypeError(f"no TOML reader for {key} (default {default!r})")  # a new params field type: a bug here


def _dataclass_values(cls, table: Mapping, source: str, section: str) -> dict:
    defaults = cls()
    names = [f.name for f in dataclasses.fields(cls) if not (cls is DecisionParams and f.name == "mode")]
    _known(table, source, section, names)
    return {name: _value_like(getattr(defaults, name), table[name], source, f"{section}.{name}")
            for name in names if name in table}


def _construct(cls, values: dict, source: str, section: str):
    try:
        return cls(**values)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{source}: {section}: {exc}") from None


def _check_detector(localizer: LocalizerParams, workspace: Workspace, source: str) -> None:
    """The marker detector the pipeline will build at its first frame, built now: a dictionary OpenCV does not
    know, or one too small for the workspace's marker ids, would refuse every frame; a bad detector parameter
    would refuse every frame or stop the replay there."""
    if localizer.dictionary is not None:
        try:
            size = aruco_dictionary(localizer.dictionary).bytesList.shape[0]
        except ValueError:
            _fail(source, "localizer.dictionary", f"{localizer.dictionary!r} is not an OpenCV ArUco dictionary "
                                                  f"(e.g. 'DICT_4X4_50')")
        ids = sorted({*workspace.static_ids, *(i for group in workspace.groups for i in group.ids)})
        if ids and ids[-1] >= size:
            _fail(source, "localizer.dictionary", f"{localizer.dictionary} has ids 0..{size - 1}, but the workspace "
                                                  f"{workspace.source} uses marker id {ids[-1]}")
    try:
        check_detector_parameters(localizer.dictionary or workspace.dictionary, localizer.detector_parameters)
    except ValueError as exc:
        _fail(source, "localizer.detector_parameters", str(exc))


def _read_toml(path: Path, source: str, key: str) -> Mapping:
    try:
        return read_toml(path)
    except OSError as exc:
        raise ValueError(f"{source}: {key}: cannot read {path}: {exc}") from None
    except ValueError as exc:  # read_toml's syntax error, naming the file
        raise ValueError(f"{source}: {key}: {exc}") from None


def _depth_correction(data: Mapping, pipeline: Mapping, source: str, base: Path) -> DepthCorrection | None:
    """The correction of ``[depth_correction]`` or of the file ``[pipeline] depth_correction`` names (fit-depth's
    snippet either way), or None; ``[localizer.correction]`` is read with the other localizer fields."""
    given = [key for key, present in (("[depth_correction]", "depth_correction" in data),
                                      ("[pipeline] depth_correction", "depth_correction" in pipeline),
                                      ("[localizer.correction]", "correction" in data.get("localizer", {})))
             if present]
    if len(given) > 1:
        _fail(source, "", f"the depth correction is given twice ({' and '.join(given)}); keep one")
    if "depth_correction" in data:
        table, where = data["depth_correction"], source
    elif "depth_correction" in pipeline:
        path = _path(pipeline["depth_correction"], source, "pipeline.depth_correction", base)
        included = _read_toml(path, source, "pipeline.depth_correction")
        where = f"{source}: pipeline.depth_correction: {path}"
        _known(included, where, "", ("depth_correction",))
        if "depth_correction" not in included:
            _fail(where, "", "no [depth_correction] table (what gaze-robot fit-depth --out writes)")
        table = included["depth_correction"]
    else:
        return None
    table = _table(table, where, "depth_correction")
    values = _dataclass_values(DepthCorrection, table, where, "depth_correction")
    if "coefficients" not in values:
        _fail(where, "depth_correction", "no coefficients")
    return _construct(DepthCorrection, values, where, "depth_correction")


def _publish(data: Mapping, source: str, base: Path) -> PublishSettings:
    publish = _table(data.get("publish", {}), source, "publish")
    _known(publish, source, "publish", ("robot_id", "speed", "connect_timeout_s"))
    values = {}
    if "robot_id" in publish:
        values["robot_id"] = publish["robot_id"]
    for key in ("speed", "connect_timeout_s"):
        if key in publish:
            values[key] = _number(publish[key], source, f"publish.{key}")
    try:
        values["transport"] = TransportConfig.from_dict(_table(data.get("zenoh", {}), source, "zenoh"),
                                                        role="tracker", base_dir=str(base))
        return PublishSettings(**values)
    except ValueError as exc:
        raise ValueError(f"{source}: {exc}") from None
