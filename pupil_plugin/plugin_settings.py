"""The Pupil plugin's settings: what ``get_init_dict()`` persists, and how it becomes a ``PipelineConfig``.

Pupil builds a plugin as ``cls(g_pool, **init_dict)`` from the ``loaded_plugins`` it saved last session, so a
settings dict may come from an older version of this plugin or be edited by hand. Reading it is therefore
lenient — an unknown key or a bad value is reported and replaced by its default, never raised (an exception in
``__init__`` kills Capture's world process) — and the corrected settings are what ``to_init_dict`` returns, so
``cls(g_pool, **p.get_init_dict()).get_init_dict() == p.get_init_dict()``. Changing one setting from the menu is
strict (:meth:`PluginSettings.replace` raises ``ValueError`` naming the setting), so the menu can say why.

Everything here is msgpack-native (str, bool, float, a list of floats) because Pupil saves it with msgpack. Pure
module: file reads only (workspace, blink profile, Zenoh config TOML).
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Mapping
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path

from pupil_plugin.core.blink_profile import BlinkProfile, ProfileError, load_blink_profile
from pupil_plugin.core.decision import DecisionParams
from pupil_plugin.core.depth_correction import THESIS_DEPTH_COEFFICIENTS, DepthCorrection
from pupil_plugin.core.gaze_intersection import IntersectionParams
from pupil_plugin.core.localization import LocalizerParams
from pupil_plugin.core.pipeline import PipelineConfig
from pupil_plugin.core.stability_window import StabilityParams
from pupil_plugin.core.workspace import default_workspace_path, load_workspace, read_toml
from shared.keys import TrackerKeys, check_id
from shared.messages import GoalMethod

__all__ = [
    "MODES",
    "INTERSECTION_SHAPES",
    "PluginSettings",
    "SettingsProblem",
    "settings_from_init_dict",
    "depth_coefficients_from_text",
    "depth_coefficients_text",
    "is_d400",
    "pipeline_config_from_settings",
    "transport_from_settings",
]

MODES = tuple(m.value for m in GoalMethod)
#: Saved with the settings. Version 1 (no key) saved the depth correction's default, Eq. 4.1, as a list: such a
#: list is read as "by camera", the default since version 2, so a D400 user's old session does not keep it.
SETTINGS_VERSION = 2
INTERSECTION_SHAPES = ("cone", "cylinder")
_ENDPOINT_PROTOCOLS = ("tcp/", "tls/", "udp/", "quic/", "ws/", "unixsock-stream/")


def _finite(name: str, value, *, low: float, high: float) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ValueError(f"{name} must be a finite number, got {value!r}")
    if not low <= value <= high:
        raise ValueError(f"{name} must be between {low} and {high}, got {value}")
    return float(value)


def _text(name: str, value) -> str:
    if not isinstance(value, str):
        raise ValueError(f"{name} must be a string, got {type(value).__name__}")
    return value


def is_d400(camera_name) -> bool:
    """Whether a video source's ``device_name`` is a RealSense D400 (librealsense names them "Intel RealSense D4…")."""
    return isinstance(camera_name, str) and camera_name.startswith("Intel RealSense D")


def _depth_coefficients(value) -> tuple[float, ...] | None:
    # A saved session holds a list (msgpack has no tuples); strings and bools are not coefficients even though
    # numpy would read "1.5" and True as numbers. None: chosen by the camera.
    if value is None:
        return None
    if not isinstance(value, (list, tuple)):
        raise ValueError("depth_correction must be a list of polynomial coefficients (highest power first, "
                         f"depth in metres), got {value!r}")
    for item in value:
        if isinstance(item, bool) or not isinstance(item, numbers.Real):
            raise ValueError(f"depth_correction coefficients must be numbers, got {item!r} in {value!r}")
    try:
        coefficients = tuple(float(item) for item in value)
    except OverflowError:  # an integer beyond float range
        raise ValueError(f"depth_correction coefficients must be finite, got {value!r}") from None
    try:
        return DepthCorrection(coefficients).coefficients
    except ValueError as exc:
        raise ValueError(f"depth_correction: {exc}") from None


def depth_coefficients_from_text(text: str) -> tuple[float, ...]:
    """Coefficients typed as ``"-0.0158, 0.0798, 0.8361, 0.0933"`` (brackets, as in fit-depth's TOML, allowed).

    Raises ``ValueError`` naming the part that is not a finite number, or saying that there is none.
    """
    if not isinstance(text, str):
        raise ValueError(f"depth_correction text must be a string, got {type(text).__name__}")
    inner = text.strip()
    if inner.startswith("[") and inner.endswith("]"):
        inner = inner[1:-1]
    if not inner.strip():
        raise ValueError("depth_correction: no coefficients given (highest power first, e.g. '1, 0' for none)")
    parts = [part.strip() for part in inner.split(",")]
    if parts[-1] == "" and len(parts) > 1:
        parts.pop()  # a trailing comma, as TOML arrays allow
    coefficients = []
    for part in parts:
        try:
            coefficients.append(float(part))
        except ValueError:
            raise ValueError(f"depth_correction: {part!r} is not a number (give comma-separated coefficients, "
                             "highest power first, e.g. '1, 0' for none)") from None
    return _depth_coefficients(coefficients)


def depth_coefficients_text(coefficients) -> str:
    """The text form :func:`depth_coefficients_from_text` reads back exactly."""
    return ", ".join(repr(float(c)) for c in coefficients)


@dataclass(frozen=True)
class PluginSettings:
    """Every setting of the "Gaze Robot Control" plugin (Capture and Player).

    Attributes
    ----------
    enabled : bool
        Connect to the robot daemon over Zenoh and publish (eye status, headset pose, goals, commands). Off: the
        pipeline still runs and shows what it would do, nothing leaves the process.
    mode : str
        ``"closest_marker"`` (a predefined target's goal) or ``"gaze_intersection"`` (gaze ray ∩ depth).
    workspace_path, blink_profile_path : str
        Files to load; ``""`` = the shipped thesis workspace / the thesis's blink parameters.
    intersection_shape : str
        ``"cone"`` (radius grows with distance) or ``"cylinder"`` (the thesis's fixed radius).
    radius_m : float
        Cylinder radius, and the cone's radius at short range.
    cone_half_angle_deg : float
    offset_m : float
        Gaze-intersection goals stand off this far along the surface normal.
    stability_window_s : float
        The gaze point must be stable over this window before a command becomes a goal.
    robot_id, tracker_id : str
        Zenoh namespaces (``shared.keys``).
    zenoh_connect : str
        The daemon's endpoint (the plugin is a Zenoh client of it).
    zenoh_config_path : str
        Optional TOML file whose ``[zenoh]`` section (``shared.transport.TransportConfig``, role tracker) replaces
        ``zenoh_connect``: TLS, user/password, other endpoints.
    eye_status_rate_hz : float
        Publish at most this many ``EyeStatus`` per second over Zenoh (0 = every gaze sample); recordings get all.
    worker_thread : bool
        Run the pipeline on a worker thread that drops stale world frames (Capture default). Off: every frame is
        processed inside the world loop, which then waits for it.
    depth_correction : tuple of float or None
        The depth correction polynomial ``corrected_m = polyval(depth_correction, measured_m)``, highest power
        first, metres (``DepthCorrection``; applied to marker depth and to gaze intersection). ``(1.0, 0.0)``
        corrects nothing; ``gaze-robot fit-depth`` fits one for a camera. Saved as a list. Default None: by the
        camera (:meth:`depth_coefficients`): none for a RealSense D400, whose depth has no such bias, and the
        thesis's R200 fit, Eq. 4.1, for any other source (the simulator's recordings carry the R200's bias).
    """

    enabled: bool = False
    mode: str = GoalMethod.CLOSEST_MARKER.value
    workspace_path: str = ""
    blink_profile_path: str = ""
    intersection_shape: str = "cone"
    radius_m: float = IntersectionParams.radius_m
    cone_half_angle_deg: float = IntersectionParams.cone_half_angle_deg
    offset_m: float = DecisionParams.offset_m
    stability_window_s: float = StabilityParams.window_s
    robot_id: str = "arm1"
    tracker_id: str = "tracker"
    zenoh_connect: str = "tcp/127.0.0.1:7447"
    zenoh_config_path: str = ""
    eye_status_rate_hz: float = 30.0
    worker_thread: bool = True
    depth_correction: tuple[float, ...] | None = None

    def __post_init__(self):
        for name in ("enabled", "worker_thread"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"{name} must be true or false, got {getattr(self, name)!r}")
        if self.mode not in MODES:
            raise ValueError(f"mode must be one of {', '.join(MODES)}, got {self.mode!r}")
        if self.intersection_shape not in INTERSECTION_SHAPES:
            raise ValueError(f"intersection_shape must be one of {', '.join(INTERSECTION_SHAPES)}, "
                             f"got {self.intersection_shape!r}")
        for name, low, high in (("radius_m", 0.005, 0.5), ("cone_half_angle_deg", 0.1, 20.0), ("offset_m", 0.0, 0.5),
                                ("stability_window_s", 0.1, 10.0), ("eye_status_rate_hz", 0.0, 1000.0)):
            object.__setattr__(self, name, _finite(name, getattr(self, name), low=low, high=high))
        for name in ("workspace_path", "blink_profile_path", "zenoh_config_path", "zenoh_connect"):
            _text(name, getattr(self, name))
        object.__setattr__(self, "depth_correction", _depth_coefficients(self.depth_correction))
        check_id(self.tracker_id, name="tracker_id")
        TrackerKeys(self.tracker_id, self.robot_id)  # also refuses the reserved robot id "tracker"
        if not self.zenoh_connect.startswith(_ENDPOINT_PROTOCOLS) or " " in self.zenoh_connect:
            raise ValueError(f"zenoh_connect must be an endpoint such as 'tcp/127.0.0.1:7447', "
                             f"got {self.zenoh_connect!r}")

    def replace(self, **changes) -> "PluginSettings":
        """A copy with ``changes`` applied; raises ``ValueError`` naming a bad or unknown setting."""
        unknown = set(changes) - {f.name for f in fields(self)}
        if unknown:
            raise ValueError(f"unknown setting(s) {', '.join(sorted(unknown))}")
        return replace(self, **changes)

    def to_init_dict(self) -> dict:
        """msgpack-native dict of every setting (what ``get_init_dict()`` returns)."""
        init = asdict(self)
        # A list is what msgpack gives back: a saved and reloaded session compares equal.
        if self.depth_correction is not None:
            init["depth_correction"] = list(self.depth_correction)
        init["settings_version"] = SETTINGS_VERSION
        return init

    def depth_coefficients(self, camera_name: str = "") -> tuple[float, ...]:
        """The depth correction in use with the camera a video source names (``device_name``; "" unknown)."""
        if self.depth_correction is not None:
            return self.depth_correction
        return DepthCorrection.identity().coefficients if is_d400(camera_name) else THESIS_DEPTH_COEFFICIENTS

    @property
    def keys(self) -> TrackerKeys:
        return TrackerKeys(self.tracker_id, self.robot_id)


def settings_from_init_dict(init: Mapping) -> tuple[PluginSettings, tuple[str, ...]]:
    """Lenient reading of a saved settings dict: ``(settings, problems)``.

    Unknown keys are dropped and bad values replaced by their defaults, each with a problem text naming the key.
    Never raises for any mapping.
    """
    problems: list[str] = []
    if not isinstance(init, Mapping):
        return PluginSettings(), (f"settings must be a mapping, got {type(init).__name__}; using defaults",)
    if "settings_version" not in init and _is_thesis_list(init.get("depth_correction")):
        init = {key: value for key, value in init.items() if key != "depth_correction"}  # version 1's default
    known = {f.name for f in fields(PluginSettings)} | {"settings_version"}
    for key in init:
        if key not in known:
            problems.append(f"unknown setting {key!r} ignored")
    settings = PluginSettings()
    for f in fields(PluginSettings):
        if f.name not in init:
            continue
        try:
            settings = settings.replace(**{f.name: init[f.name]})
        except (ValueError, TypeError) as exc:
            problems.append(f"setting {f.name!r}: {exc}; using the default {getattr(PluginSettings(), f.name)!r}")
    return settings, tuple(problems)


def _is_thesis_list(value) -> bool:
    try:
        return isinstance(value, (list, tuple)) and tuple(float(v) for v in value) == THESIS_DEPTH_COEFFICIENTS
    except (TypeError, ValueError, OverflowError):
        return False


@dataclass(frozen=True)
class SettingsProblem:
    """Settings that cannot be used (falsy), with the reason."""

    reason: str

    def __bool__(self) -> bool:
        return False


def _blink_profile(settings: PluginSettings) -> BlinkProfile:
    if not settings.blink_profile_path:
        return BlinkProfile()
    return load_blink_profile(Path(settings.blink_profile_path).expanduser())


def pipeline_config_from_settings(settings: PluginSettings, *,
                                  camera_name: str = "") -> PipelineConfig | SettingsProblem:
    """Load the workspace and blink profile the settings name and build the pipeline's configuration;
    ``camera_name`` (the video source's ``device_name``) chooses the depth correction the settings leave to it."""
    path = Path(settings.workspace_path).expanduser() if settings.workspace_path else default_workspace_path()
    try:
        workspace = load_workspace(path)
    except (OSError, ValueError) as exc:
        return SettingsProblem(f"cannot load workspace {path}: {exc}")
    try:
        profile = _blink_profile(settings)
    except ProfileError as exc:
        return SettingsProblem(f"cannot load blink profile: {exc}")
    try:
        intersection = replace(IntersectionParams(), mode=settings.intersection_shape, radius_m=settings.radius_m,
                               cone_half_angle_deg=settings.cone_half_angle_deg)
        mode = GoalMethod(settings.mode)
        localizer = replace(LocalizerParams(), correction=DepthCorrection(settings.depth_coefficients(camera_name)))
        return PipelineConfig(
            workspace=workspace, profile=profile, mode=mode, localizer=localizer, intersection=intersection,
            stability=replace(StabilityParams(), window_s=settings.stability_window_s),
            decision=replace(DecisionParams(mode=mode), offset_m=settings.offset_m),
        )
    except ValueError as exc:
        return SettingsProblem(f"pipeline parameters: {exc}")


def transport_from_settings(settings: PluginSettings):
    """The tracker's ``shared.transport.TransportConfig`` (client of ``zenoh_connect`` unless a config file says
    otherwise), or a :class:`SettingsProblem`."""
    from shared.transport import TransportConfig  # validation only; zenoh itself is imported when opening

    if not settings.zenoh_config_path:
        try:
            return TransportConfig.from_dict({"connect": [settings.zenoh_connect]}, role="tracker")
        except ValueError as exc:
            return SettingsProblem(f"zenoh_connect: {exc}")
    path = Path(settings.zenoh_config_path).expanduser()
    try:
        data = read_toml(path)
    except (OSError, ValueError) as exc:
        return SettingsProblem(f"cannot read Zenoh config {path}: {exc}")
    section = data.get("zenoh")
    if not isinstance(section, Mapping):
        return SettingsProblem(f"{path}: no [zenoh] table")
    try:
        return TransportConfig.from_dict(section, role="tracker", base_dir=str(path.parent))
    except ValueError as exc:
        return SettingsProblem(f"{path} [zenoh]: {exc}")
