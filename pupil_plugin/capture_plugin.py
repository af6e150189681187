"""Pupil Capture world-process plugin "Gaze Robot Control": Pupil's data in, the one pipeline, goals out.

Per world-loop iteration (``recent_events``, ``order`` 0.85: after the fixation (0.19) and blink (0.8) detectors,
before the Recorder (0.9), so what it adds to ``events`` is both published on the IPC and recorded):

1. eye openness from the eye-process plugin (IPC topic ``gazerobot.eye_openness.<id>``, polled without blocking),
   ``events["gaze"]`` and, with a new ``events["frame"]``, the aligned ``events["depth_frame"]`` and the world
   intrinsics (``g_pool.capture.intrinsics``) go to a :class:`~pupil_plugin.pipeline_runner.PipelineRunner`
   (a worker thread by default, so a slow frame never holds up the world loop);
2. what came out goes into ``events`` as msgpack-only datums (``pupil_plugin.pupil_datums``: ``gazerobot_eye_status``,
   ``gazerobot_headset_pose``, ``gazerobot_goal``, ``gazerobot_refusal``, ``gazerobot_eye_openness``,
   ``gazerobot_command``) and, when robot control is on, to the Zenoh link's thread
   (:class:`~pupil_plugin.zenoh_link.ZenohLink`);
3. the menu's live status is refreshed.

A goal is sent only when robot control is on and the daemon's liveliness token is present; otherwise it is
recorded with ``sent = false`` and the reason, and the menu says why. Goal sequence numbers are the pipeline's
(the goal's Unix time in milliseconds, so the replay numbers a recording's goals alike); command sequence
numbers are the Unix time in milliseconds too. Both keep increasing across restarts of Capture (the daemon
refuses replays).

Pupil has no guard around plugin callbacks: an exception kills the world process. Every callback here catches
everything, logs it once with context and shows it in the menu. Nothing happens at import (the file is imported
by the world and both eye processes).
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import asdict, dataclass, field, replace
from decimal import Decimal

import numpy as np
import zmq_tools
from plugin import Plugin
from pyglui import ui

from pupil_plugin import pupil_datums as datums
from pupil_plugin.core.camera import CameraIntrinsics
from pupil_plugin.core.depth_correction import THESIS_DEPTH_COEFFICIENTS, DepthCorrection
from pupil_plugin.core.marker_targets import select_target, target_boxes
from pupil_plugin.core.pipeline import Pipeline, PipelineConfig, PipelineStatus, WorldFrame
from pupil_plugin.pipeline_runner import PipelineRunner
from pupil_plugin.plugin_settings import (
    INTERSECTION_SHAPES,
    MODES,
    PluginSettings,
    depth_coefficients_from_text,
    depth_coefficients_text,
    is_d400,
    pipeline_config_from_settings,
    settings_from_init_dict,
    transport_from_settings,
)
from shared.messages import ArmCommand, CommandKind, GoalPose, next_sequence

__all__ = ["Gaze_Robot_Control", "OPENNESS_PARAMS_SUBJECT", "Overlay", "world_intrinsics"]

logger = logging.getLogger(__name__)

#: Notification carrying the blink profile's openness parameters to the eye processes' plugin.
OPENNESS_PARAMS_SUBJECT = "gazerobot.openness_params"
_MAX_IPC_MESSAGES = 2000  # per iteration: two eyes at 200 Hz leave a wide margin, and the loop stays bounded
_MENU_PERIOD_S = 0.25
_DUMMY_INTRINSICS_WARNING = ("the world camera has Pupil's dummy intrinsics (f = 1000 px): 3D gaze and goals will "
                             "be wrong; use the RealSense source or calibrate the camera")
_R200_CORRECTION_ON_D400 = ("the depth correction is the thesis's R200 polynomial (Eq. 4.1), but the camera is {camera}: "
                            "it pulls depth in by 1-8 cm; choose none or your own gaze-robot fit-depth under "
                            "Parameters -> Depth correction")
_HOST_SILENCE_S = 1.0  # the world loop silent this long: the daemon is told the tracker is gone
_CLOCK_CHANGE_S = 0.05  # Pupil time moved against Unix time by more than this: T / time sync changed the timebase
_LINK_SETTINGS = {"enabled", "robot_id", "tracker_id", "zenoh_connect", "zenoh_config_path"}
_PIPELINE_SETTINGS = {"mode", "workspace_path", "blink_profile_path", "intersection_shape", "radius_m",
                      "cone_half_angle_deg", "offset_m", "stability_window_s", "worker_thread", "tracker_id",
                      "depth_correction"}
_DEFAULTS = PluginSettings()
#: The menu's sliders: setting, label, lowest, highest, step.
_SLIDERS = (("radius_m", "Radius [m]", 0.005, 0.2, 0.005),
            ("cone_half_angle_deg", "Cone half angle [deg]", 0.1, 10.0, 0.1),
            ("offset_m", "Goal offset [m]", 0.0, 0.5, 0.01),
            ("stability_window_s", "Stability window [s]", 0.1, 5.0, 0.1),
            ("eye_status_rate_hz", "Eye status rate [Hz] (0 = all)", 0.0, 200.0, 5.0))
_FLOAT32_ROUNDING = 1e-6  # relative: float32's 6e-8, grown by pyglui's step arithmetic
_SLIDER_GRIDS = {name: (low, high, step) for name, _label, low, high, step in _SLIDERS}
_MODE_LABELS = {"closest_marker": "closest marker", "gaze_intersection": "gaze intersection"}
#: The depth correction choices: value, label, the setting (None: by the camera; "custom": the text field's).
_DEPTH_PRESETS = (("camera", "by camera (none for a D400, else Eq. 4.1)", None),
                  ("thesis", "thesis R200 (Eq. 4.1)", THESIS_DEPTH_COEFFICIENTS),
                  ("identity", "none (identity, e.g. D400)", DepthCorrection.identity().coefficients),
                  ("custom", "custom (typed below)", "custom"))
# Corner i of a box has the sign bits (x, y, z) of i; an edge joins corners that differ in one bit.
_BOX_EDGES = tuple((i, j) for i in range(8) for j in range(i + 1, 8) if bin(i ^ j).count("1") == 1)


def world_intrinsics(model, frame_size) -> CameraIntrinsics | str:
    """``CameraIntrinsics`` of Pupil's camera model (``g_pool.capture.intrinsics``) at ``frame_size``, or why not."""
    if model is None:
        return "the world source has no intrinsics"
    try:
        entry = {"camera_matrix": np.asarray(model.K, dtype=float).tolist(),
                 "dist_coefs": np.asarray(model.D, dtype=float).tolist(),
                 "resolution": [int(v) for v in model.resolution], "cam_type": model.cam_type}
        intrinsics = CameraIntrinsics.from_pupil(entry)
    except (AttributeError, TypeError, ValueError) as exc:
        return f"world intrinsics unusable: {exc}"
    if intrinsics.size != tuple(frame_size):
        return f"world intrinsics are for {intrinsics.width}x{intrinsics.height}, frames are " \
               f"{frame_size[0]}x{frame_size[1]}"
    return intrinsics


@dataclass
class Overlay:
    """What ``gl_display`` draws, in image pixels (top-left origin), computed in ``recent_events``."""

    markers: list = field(default_factory=list)  #: closed polygons, one (4, 2) list per detected marker
    gaze_px: tuple | None = None
    target_id: str = ""
    target_segments: list = field(default_factory=list)  #: pairs of pixels, the selected target's box edges


class Gaze_Robot_Control(Plugin):
    """The world-process plugin; see the module docstring. Settings: ``pupil_plugin.plugin_settings``."""

    uniqueness = "by_class"
    order = 0.85
    icon_chr = "R"
    app_name = "capture"
    subscribes_openness = True
    #: Longest a world frame waits (frame time) for eye samples still on their way from the eye processes.
    frame_hold_s = 0.1

    @classmethod
    def parse_pretty_class_name(cls) -> str:
        return "Gaze Robot Control"

    @classmethod
    def is_available_within_context(cls, g_pool) -> bool:
        return getattr(g_pool, "app", None) == cls.app_name and getattr(g_pool, "process", None) in ("world",
                                                                                                  "player")

    def __init__(self, g_pool, **settings):
        super().__init__(g_pool)
        self.settings, problems = settings_from_init_dict(settings)
        self._problems: list[str] = list(problems)
        for problem in problems:
            logger.warning("Gaze Robot Control: %s", problem)
        self._faults: dict[str, str] = {}
        self._fault_count = 0
        self._runner: PipelineRunner | None = None
        self._config: PipelineConfig | None = None
        self._config_error = ""
        self._needs_rebuild = True
        self._link = None
        self._link_error = ""
        self._openness_sub = None
        self._status = PipelineStatus()
        self._dropped_frames = 0
        self._runner_faults = 0
        self._overlay = Overlay()
        self._last_goal: GoalPose | None = None
        self._last_goal_note = ""
        self._last_refusal = ""
        self._frame_note = ""
        self._eyes: dict[int, str] = {}
        self._eye_seen_t: dict[int, float] = {}
        self._pupil_seen_t: dict[int, float] = {}
        self._pending: list[tuple[str, dict]] = []  # datums made outside recent_events (menu buttons)
        self._sequence = 0
        self._frame_t = -math.inf
        self._intrinsics_cache: tuple = (None, None, None)
        self._camera_warning = ""
        self._built_for_camera = ""  # the video source's name when the pipeline was built
        self._menu_t = -math.inf
        self._status_texts: dict[str, object] = {}
        self._last_gaze_norm = None
        self._eye_status_sent_t = -math.inf
        self._guard("starting", self._start)

    # --- Pupil callbacks ---------------------------------------------------------------------------

    def get_init_dict(self):
        return self.settings.to_init_dict()

    def init_ui(self):
        self._guard("building the menu", self._init_ui)

    def deinit_ui(self):
        self._guard("removing the menu", self.remove_menu)

    def recent_events(self, events):
        if self._link is not None:  # the loop runs (Player too, paused or playing): the link keeps the token
            self._link.tick()
        self._guard("processing", self._recent_events, events)

    def on_notify(self, notification):
        self._guard("handling a notification", self._on_notify, notification)

    def gl_display(self):
        self._guard("drawing", self._gl_display)

    def cleanup(self):
        self._guard("shutting down", self._shutdown)

    # --- settings (menu) ----------------------------------------------------------------------------

    def _setting(self, name):
        return lambda: getattr(self.settings, name)

    def _setter(self, name):
        return lambda value: self._guard(f"setting {name}", self.set_setting, name, _menu_value(name, value))

    def set_setting(self, name: str, value) -> bool:
        """Change one setting (what the menu does); a bad value is refused and shown, never raised."""
        try:
            new = self.settings.replace(**{name: value})
        except (ValueError, TypeError) as exc:
            self._problems = [f"{name}: {exc}"]
            return False
        self._problems = []
        old, self.settings = self.settings, new
        if getattr(old, name) == getattr(new, name):
            return True
        if name in _PIPELINE_SETTINGS:
            self._needs_rebuild = True
        if name in _LINK_SETTINGS:
            self._restart_link()
        return True

    def set_depth_correction_text(self, text: str) -> bool:
        """The menu's depth polynomial field: comma-separated coefficients, highest power first (metres)."""
        try:
            coefficients = depth_coefficients_from_text(text)
        except ValueError as exc:
            self._problems = [str(exc)]
            return False
        return self.set_setting("depth_correction", coefficients)

    def depth_correction_preset(self) -> str:
        """Which of the menu's depth correction choices the setting is."""
        if self.settings.depth_correction is None:
            return "camera"
        correction = DepthCorrection(self.settings.depth_correction)
        if correction.is_identity:
            return "identity"
        return "thesis" if correction.coefficients == THESIS_DEPTH_COEFFICIENTS else "custom"

    def set_depth_correction_preset(self, preset: str) -> bool:
        presets = {value: setting for value, _label, setting in _DEPTH_PRESETS}
        if preset not in presets:
            self._problems = [f"depth correction: unknown choice {preset!r}"]
            return False
        if presets[preset] == "custom":  # the text field holds the coefficients: keep those in use
            return self.set_setting("depth_correction", self.depth_coefficients())
        return self.set_setting("depth_correction", presets[preset])

    def depth_coefficients(self) -> tuple[float, ...]:
        """The depth correction in use: the setting's, or the one it leaves to the current camera."""
        return self.settings.depth_coefficients(self._camera_name())

    def _camera_name(self) -> str:
        name = getattr(getattr(self.g_pool, "capture", None), "device_name", "")
        return name if isinstance(name, str) else ""

    # --- start / stop -------------------------------------------------------------------------------

    def _start(self) -> None:
        if self.subscribes_openness:
            self._openness_sub = zmq_tools.Msg_Receiver(self.g_pool.zmq_ctx, self.g_pool.ipc_sub_url,
                                                        topics=(datums.OPENNESS_IPC_PREFIX,))
        self._rebuild()
        self._restart_link()
        self._request_realsense_manager()

    def _request_realsense_manager(self) -> None:
        # Source managers are not listed in the Plugin Manager: start ours so the RealSense camera appears in
        # the Video Source menu (Pupil then keeps it in the saved session).
        by_name = getattr(self.g_pool, "plugin_by_name", {})
        plugins = getattr(self.g_pool, "plugins", ())
        if self.app_name == "capture" and "RealSense_Manager" in by_name and not any(
                type(p).__name__ == "RealSense_Manager" for p in plugins):
            self.notify_all({"subject": "start_plugin", "name": "RealSense_Manager", "args": {}})

    def _shutdown(self) -> None:
        if self._runner is not None:
            self._runner.close()
            self._runner = None
        if self._link is not None:
            self._link.close()
            self._link = None
        if self._openness_sub is not None:
            self._openness_sub.socket.close(linger=0)
            self._openness_sub = None

    def _unix_minus_pupil_s(self) -> float:
        return time.time() - self.g_pool.get_timestamp()

    def _threaded(self) -> bool:
        return self.settings.worker_thread

    def _rebuild(self) -> None:
        """(Re)build the pipeline from the settings; a bad setting leaves no pipeline and says why."""
        self._needs_rebuild = False
        if self._runner is not None:
            self._runner.close()
            self._runner = None
        self._built_for_camera = self._camera_name()
        config = pipeline_config_from_settings(self.settings, camera_name=self._built_for_camera)
        if not config:
            self._config, self._config_error = None, config.reason
            logger.error("Gaze Robot Control: %s", config.reason)
            return
        self._config, self._config_error = config, ""
        pipeline = Pipeline(config, tracker_id=self.settings.tracker_id,
                            unix_minus_pupil_s=self._unix_minus_pupil_s())
        self._runner = PipelineRunner(pipeline, threaded=self._threaded(), hold_s=self.frame_hold_s)
        self._frame_t = -math.inf
        self._broadcast_openness_params()

    def _broadcast_openness_params(self) -> None:
        if self._config is not None and self.app_name == "capture":
            self.notify_all({"subject": OPENNESS_PARAMS_SUBJECT, "params": asdict(self._config.profile.openness)})

    def _restart_link(self) -> None:
        if self._link is not None:
            self._link.close()
            self._link = None
        self._link_error = ""
        if not self.settings.enabled:
            return
        transport = transport_from_settings(self.settings)
        if not transport:
            self._link_error = transport.reason
            return
        from pupil_plugin.zenoh_link import ZenohLink  # zenoh only in the world process, only when enabled

        # Ticked every world-loop iteration: a hung loop withdraws the liveliness token and the daemon stops the arm.
        self._link = ZenohLink(transport, self.settings.keys, host_silence_s=_HOST_SILENCE_S).start()

    # --- the loop -----------------------------------------------------------------------------------

    def _recent_events(self, events) -> None:
        if self._needs_rebuild:
            self._rebuild()
        out: dict[str, list] = {}
        self._read_openness(out)
        self._read_gaze(events.get("gaze"))
        self._note_pupil(events.get("pupil"))
        frame = events.get("frame")
        if frame is not None:
            self._read_frame(frame, events.get("depth_frame"))
        self._collect(out)
        for key, datum in self._pending:
            out.setdefault(key, []).append(datum)
        self._pending.clear()
        for key, data in out.items():
            if data:
                events.setdefault(key, []).extend(data)
        self._refresh_menu()

    def _read_openness(self, out) -> None:
        sub = self._openness_sub
        if sub is None:
            return
        for _ in range(_MAX_IPC_MESSAGES):
            if not sub.new_data:
                break
            _topic, message = sub.recv()
            sample = datums.openness_from_datum(message)
            eye = message.get("eye_id") if isinstance(message, dict) else None
            if not sample:
                if eye in (0, 1):
                    self._eyes[eye] = f"no openness: {sample.reason}"
                continue
            self._eyes[sample.eye_id] = f"openness {sample.openness:.2f}" + (" (closed)" if sample.is_closed else "")
            self._eye_seen_t[sample.eye_id] = time.monotonic()
            out.setdefault(datums.OPENNESS_KEY, []).append(datums.openness_event_datum(sample))
            if self._runner is not None:
                self._runner.add_eye_openness(sample)

    def _read_gaze(self, gaze) -> None:
        if gaze is None or self._runner is None:
            return
        for datum in gaze:
            self._runner.add_gaze(datum if isinstance(datum, dict) else datums.plain_datum(datum))
        if len(gaze):
            last = gaze[-1]
            last = last if isinstance(last, dict) else datums.plain_datum(last)
            # Not a datum (the pipeline counts it as an invalid input): the overlay keeps the last gaze it had.
            if isinstance(last, dict):
                self._last_gaze_norm = last.get("norm_pos")

    def _note_pupil(self, pupil) -> None:
        if pupil is None or len(pupil) == 0:  # Player: a Bisector or numpy array, never truth-tested
            return
        now = time.monotonic()
        for datum in pupil:
            try:
                topic = datum.get("topic", "")  # a dict, or Player's Serialized_Dict (get needs its default)
            except (AttributeError, TypeError):
                continue
            topic = topic if isinstance(topic, str) else ""
            if topic.startswith("pupil.0"):
                self._pupil_seen_t[0] = now
            elif topic.startswith("pupil.1"):
                self._pupil_seen_t[1] = now

    def _read_frame(self, frame, depth_frame) -> None:
        if self._runner is None:
            return
        world = self._world_frame(frame, depth_frame)
        if isinstance(world, str):
            self._frame_note = world
            return
        if world.t_pupil_s < self._frame_t - 0.5 or abs(self._unix_minus_pupil_s() -
                                                         self._runner.pipeline.unix_minus_pupil_s) > _CLOCK_CHANGE_S:
            if self.app_name == "capture":
                logger.info("Gaze Robot Control: Pupil time changed; restarting the pipeline")
                self._rebuild()
                if self._runner is None:
                    return
        self._frame_t = world.t_pupil_s
        self._runner.add_world_frame(world)

    def _world_frame(self, frame, depth_frame) -> WorldFrame | str:
        """The pipeline's frame from Pupil's, or why this frame cannot be used."""
        bgr = getattr(frame, "bgr", None)
        if bgr is None:
            bgr = getattr(frame, "img", None)
        if not isinstance(bgr, np.ndarray) or bgr.dtype != np.uint8 or bgr.ndim != 3 or bgr.shape[2] != 3 \
                or bgr.size == 0:
            shape = getattr(bgr, "shape", None)
            return f"world frame has no BGR uint8 image (got {type(bgr).__name__} {shape})"
        t = getattr(frame, "timestamp", None)
        if isinstance(t, bool) or not isinstance(t, (int, float, np.floating)) or not math.isfinite(t):
            return f"world frame timestamp {t!r} is not a number"
        height, width = bgr.shape[:2]
        intrinsics = self._intrinsics((width, height))
        if isinstance(intrinsics, str):
            return intrinsics
        depth, note = _depth_of(depth_frame, float(t), (height, width))
        self._frame_note = note
        return WorldFrame(float(t), bgr, depth, intrinsics)

    def _intrinsics(self, size) -> CameraIntrinsics | str:
        model = getattr(getattr(self.g_pool, "capture", None), "intrinsics", None)
        self._camera_warning = _DUMMY_INTRINSICS_WARNING if getattr(model, "cam_type", "") == "dummy" else ""
        camera = self._camera_name()
        if self.settings.depth_correction is None and camera != self._built_for_camera:
            self._needs_rebuild = True  # the camera chooses the correction, and it came online or changed
        elif is_d400(camera) and self.settings.depth_correction == THESIS_DEPTH_COEFFICIENTS:
            self._camera_warning = _R200_CORRECTION_ON_D400.format(camera=camera)
        cached_model, cached_size, cached = self._intrinsics_cache
        if cached_model is model and cached_size == size and cached is not None:
            return cached
        result = world_intrinsics(model, size)
        self._intrinsics_cache = (model, size, result)
        return result

    def _standing_warnings(self) -> list[str]:
        """Warnings about the inputs that hold until the input changes (a menu edit does not clear them)."""
        return [self._camera_warning] if self._camera_warning else []

    def _collect(self, out) -> None:
        if self._runner is None:
            return
        result = self._runner.poll()
        self._status = result.status
        self._dropped_frames += len(result.dropped_frame_times_s)
        if result.faults != self._runner_faults:
            self._runner_faults = result.faults
            self._record_fault("pipeline", result.fault, self._runner.fault_trace)
        rate = self.settings.eye_status_rate_hz
        for output in result.outputs:
            for status in output.eye_statuses:
                out.setdefault(datums.EYE_STATUS_KEY, []).append(datums.message_datum(status, status.t_pupil_s))
                if self._link is not None and (rate == 0 or status.t_pupil_s - self._eye_status_sent_t >= 1.0 / rate):
                    self._eye_status_sent_t = status.t_pupil_s
                    self._link.publish_eye_status(status)
            for pose in output.headset_poses:
                out.setdefault(datums.HEADSET_POSE_KEY, []).append(datums.message_datum(pose, pose.t_pupil_s))
                if self._link is not None:
                    self._link.publish_headset_pose(pose)
            for goal in output.goals:
                self._on_goal(goal, out)
            for refusal in output.refusals:
                self._last_refusal = refusal.reason
                out.setdefault(datums.REFUSAL_KEY, []).append(
                    datums.refusal_datum(refusal.reason, refusal.t_pupil_s, source="pipeline"))
            if output.detections is not None:
                self._update_overlay(output)

    def _not_sent_reason(self) -> str:
        if not self.settings.enabled:
            return "robot control is off (switch it on in the Gaze Robot Control menu)"
        if self._link is None:
            return f"no Zenoh link: {self._link_error or 'not started'}"
        status = self._link.status
        if not status.daemon_alive:
            return f"no robot daemon alive: {status.summary()}"
        return ""

    def _on_goal(self, goal: GoalPose, out) -> None:
        t_pupil = goal.t_unix_ns / 1e9 - self._runner.pipeline.unix_minus_pupil_s
        reason = self._not_sent_reason()
        if not reason:
            self._link.send_goal(goal)
        self._last_goal = goal
        self._last_goal_note = "sent" if not reason else f"NOT sent: {reason}"
        out.setdefault(datums.GOAL_KEY, []).append(datums.message_datum(goal, t_pupil, sent=not reason,
                                                                        not_sent=reason))
        if reason:
            self._last_refusal = f"goal {goal.target_id} not sent: {reason}"
            out.setdefault(datums.REFUSAL_KEY, []).append(
                datums.refusal_datum(self._last_refusal, t_pupil, source="plugin"))

    def command(self, kind: str) -> None:
        """A menu button: stop / home / gripper_open / gripper_close."""
        t_unix_ns = time.time_ns()
        self._sequence = next_sequence(self._sequence, t_unix_ns)
        command = ArmCommand(sequence=self._sequence, t_unix_ns=t_unix_ns, kind=CommandKind(kind),
                             tracker_id=self.settings.tracker_id)
        reason = self._not_sent_reason()
        if not reason:
            self._link.send_command(command)
        t_pupil = float(self.g_pool.get_timestamp())
        self._pending.append((datums.COMMAND_KEY, datums.message_datum(command, t_pupil, sent=not reason,
                                                                       not_sent=reason)))
        if reason:
            self._last_refusal = f"{kind} not sent: {reason}"
            self._pending.append((datums.REFUSAL_KEY, datums.refusal_datum(self._last_refusal, t_pupil,
                                                                            source="plugin")))

    def _on_notify(self, notification) -> None:
        if notification.get("subject") == "eye_process.started":
            self._broadcast_openness_params()

    # --- overlay ------------------------------------------------------------------------------------

    def _update_overlay(self, output) -> None:
        overlay = Overlay(markers=[c.tolist() for c in output.detections.corners_px])
        norm = self._last_gaze_norm
        intrinsics = self._intrinsics_cache[2]
        if norm is not None and isinstance(intrinsics, CameraIntrinsics):
            try:
                overlay.gaze_px = (float(norm[0]) * intrinsics.width, (1.0 - float(norm[1])) * intrinsics.height)
            except (TypeError, ValueError, IndexError):
                overlay.gaze_px = None
        point = self._status.gaze_point_world_m
        T = output.T_world_camera
        if point is not None and T is not None and self._config is not None and isinstance(intrinsics,
                                                                                          CameraIntrinsics):
            boxes = target_boxes(self._config.workspace, {n: g.T_world_group for n, g in output.group_poses.items()})
            selection = select_target(point, boxes)
            if selection:
                overlay.target_id = selection.target.target_id
                overlay.target_segments = _box_segments(selection.target, T, intrinsics)
        self._overlay = overlay

    def _gl_display(self) -> None:
        try:
            from pyglui.cygl.utils import RGBA, draw_points, draw_polyline
        except ImportError:
            return
        overlay = self._overlay
        for corners in overlay.markers:
            draw_polyline(corners + corners[:1], thickness=2, color=RGBA(0.1, 0.9, 0.2, 0.8))
        for a, b in overlay.target_segments:
            draw_polyline([a, b], thickness=3, color=RGBA(1.0, 0.6, 0.0, 0.9))
        if overlay.gaze_px is not None:
            draw_points([overlay.gaze_px], size=25, color=RGBA(1.0, 0.2, 0.2, 0.7))

    # --- menu ---------------------------------------------------------------------------------------

    def _init_ui(self) -> None:
        self.add_menu()
        self.menu.label = "Gaze Robot Control"
        m = self.menu
        m.append(ui.Info_Text("Look at a target, hold the gaze, double blink: the arm goes there. Switch robot "
                              "control on to connect to the robot daemon (gaze-robot-daemon) over Zenoh."))
        m.append(ui.Switch("enabled", None, label="Robot control", getter=self._setting("enabled"),
                           setter=self._setter("enabled")))
        m.append(ui.Selector("mode", None, selection=list(MODES), labels=[_MODE_LABELS[v] for v in MODES],
                             label="Goal", getter=self._setting("mode"), setter=self._setter("mode")))
        self._status_texts["settings"] = ui.Info_Text("")
        m.append(self._status_texts["settings"])
        for key, label in (("robot", "Robot"), ("pipeline", "Perception"), ("gaze", "Gaze"), ("goal", "Last goal"),
                           ("refusal", "Last refusal"), ("eyes", "Eyes")):
            self._status_texts[key] = ui.Info_Text(f"{label}: …")
            m.append(self._status_texts[key])
        for label, kind in (("Stop arm", "stop"), ("Home", "home"), ("Open gripper", "gripper_open"),
                            ("Close gripper", "gripper_close")):
            m.append(ui.Button(label, lambda kind=kind: self._guard(f"sending {kind}", self.command, kind)))
        params = ui.Growing_Menu("Parameters")
        params.append(ui.Text_Input("workspace_path", None, label="Workspace file",
                                    getter=self._setting("workspace_path"), setter=self._setter("workspace_path")))
        params.append(ui.Text_Input("blink_profile_path", None, label="Blink profile",
                                    getter=self._setting("blink_profile_path"),
                                    setter=self._setter("blink_profile_path")))
        params.append(ui.Selector("intersection_shape", None, selection=list(INTERSECTION_SHAPES),
                                  label="Gaze ray shape", getter=self._setting("intersection_shape"),
                                  setter=self._setter("intersection_shape")))
        for name, label, low, high, step in _SLIDERS:
            # pyglui floors (max - min) / float32(step) to whole steps: 9.9 / float32(0.1) gives 98, so the cone
            # would stop at 9.9. Half a step more keeps the floor at the intended count.
            params.append(ui.Slider(name, None, label=label, min=low, max=high + step / 2, step=step,
                                    getter=self._setting(name), setter=self._setter(name)))
        for name, label in (("robot_id", "Robot id"), ("tracker_id", "Tracker id"),
                            ("zenoh_connect", "Daemon endpoint"), ("zenoh_config_path", "Zenoh config file")):
            params.append(ui.Text_Input(name, None, label=label, getter=self._setting(name),
                                        setter=self._setter(name)))
        params.append(ui.Selector("depth_correction_preset", None, selection=[v for v, _l, _c in _DEPTH_PRESETS],
                                  labels=[label for _v, label, _c in _DEPTH_PRESETS], label="Depth correction",
                                  getter=self.depth_correction_preset,
                                  setter=lambda preset: self._guard("setting the depth correction",
                                                                    self.set_depth_correction_preset, preset)))
        params.append(ui.Text_Input("depth_correction", None, label="Depth polynomial [m], highest power first",
                                    getter=lambda: depth_coefficients_text(self.depth_coefficients()),
                                    setter=lambda text: self._guard("setting depth_correction",
                                                                    self.set_depth_correction_text, text)))
        params.append(ui.Switch("worker_thread", None, label="Pipeline on a worker thread",
                                getter=self._setting("worker_thread"), setter=self._setter("worker_thread")))
        m.append(params)
        self._menu_t = -math.inf
        self._refresh_menu()

    def status_lines(self) -> dict[str, str]:
        """The live status as the menu shows it (also for tests and logs)."""
        s = self._status
        lines = {}
        problems = [self._config_error] if self._config_error else []
        problems += self._problems + self._standing_warnings() + ([self._link_error] if self._link_error else [])
        problems += [f"fault while {where}: {text}" for where, text in self._faults.items()]
        lines["settings"] = "Problems: " + "; ".join(problems) if problems else "Settings OK"
        if not self.settings.enabled:
            robot = "off (goals are shown and recorded, not sent)"
        elif self._link is None:
            robot = f"no link: {self._link_error}"
        else:
            robot = self._link.status.summary()
        lines["robot"] = f"Robot: {robot}"
        pose = (f"pose {s.pose_method}, {s.markers_used} markers used, residual {s.pose_residual_mm:.1f} mm"
                if s.pose_valid else f"no pose: {s.pose_reason}")
        extra = f"; {self._frame_note}" if self._frame_note else ""
        dropped = f"; {self._dropped_frames} frames skipped (pipeline busy)" if self._dropped_frames else ""
        lines["pipeline"] = f"Perception: {s.markers_seen} markers seen, {pose}{extra}{dropped}"
        gaze = "fixating" if s.fixating else "not fixating"
        where = (f"at {np.round(s.gaze_point_world_m, 3).tolist()} m" if s.gaze_point_world_m is not None
                 else f"no point: {s.gaze_reason}")
        target = f", on {self._overlay.target_id}" if self._overlay.target_id else ""
        lines["gaze"] = f"Gaze: {gaze}, {where}{target}; mode {_MODE_LABELS.get(self.settings.mode)}"
        g = self._last_goal
        lines["goal"] = ("Last goal: none" if g is None else
                         f"Last goal: #{g.sequence} {g.target_id} at {np.round(g.position_m, 3).tolist()} m, "
                         f"{self._last_goal_note}")
        daemon_refusal = self._link.status.last_refusal if self._link is not None else None
        refusal = self._last_refusal or s.last_refusal
        if daemon_refusal is not None:
            refusal = f"{refusal} | daemon: {daemon_refusal.check}: {daemon_refusal.reason}" if refusal else \
                f"daemon: {daemon_refusal.check}: {daemon_refusal.reason}"
        lines["refusal"] = f"Last refusal: {refusal or 'none'}"
        lines["eyes"] = "Eyes: " + "; ".join(self._eye_line(eye) for eye in (0, 1))
        return lines

    def _eye_line(self, eye: int) -> str:
        now = time.monotonic()
        fresh = now - self._eye_seen_t.get(eye, -math.inf) < 2.0
        if fresh or eye in self._eyes and not self._eyes[eye].startswith("openness"):
            return f"eye{eye} {self._eyes.get(eye, '')}"
        if now - self._pupil_seen_t.get(eye, -math.inf) < 2.0:
            return f"eye{eye}: pupil data but no openness (is the 'Gaze Robot eye openness' detector on?)"
        return f"eye{eye}: no data"

    def _refresh_menu(self) -> None:
        if not self._status_texts or time.monotonic() - self._menu_t < _MENU_PERIOD_S:
            return
        self._menu_t = time.monotonic()
        for key, text in self.status_lines().items():
            self._status_texts[key].text = text

    # --- faults -------------------------------------------------------------------------------------

    def _guard(self, where: str, fn, *args):
        try:
            return fn(*args)
        except Exception as exc:
            import traceback

            self._record_fault(where, f"{type(exc).__name__}: {exc}", traceback.format_exc())
            return None

    def _record_fault(self, where: str, text: str, trace: str = "") -> None:
        self._fault_count += 1
        if self._faults.get(where) != text:  # log each distinct fault once
            logger.error("Gaze Robot Control: fault while %s: %s", where, text)
            if trace:
                logger.debug(trace)
        self._faults[where] = text[:300]


def _menu_value(name: str, value):
    """The value a pyglui element hands its setter, as the setting's type.

    A Switch passes its C ``int`` on/off value (1/0), never a bool. A Slider keeps its limits and step as C
    floats and snaps values onto its step grid from those: its lowest value is float32(0.005) = 0.004999999888
    < 0.005, its highest 0.19999999552, a typed 1.5 becomes 1.5000000224. pyglui only ever hands a point of its
    grid, so a value within float32 rounding of the slider's range is put back on the decimal grid
    ``low + k * step`` inside it; anything else is left for ``PluginSettings`` to judge.
    ``PluginSettings`` stays strict for saved sessions and hand-edited input, so these conversions belong to
    the menu.
    """
    if isinstance(getattr(_DEFAULTS, name, None), bool) and isinstance(value, int):
        return bool(value)
    if name in _SLIDER_GRIDS and isinstance(value, float) and math.isfinite(value):
        low, high, step = _SLIDER_GRIDS[name]
        tolerance = _FLOAT32_ROUNDING * max(abs(low), abs(high), step)
        if low - tolerance <= value <= high + tolerance:
            on_grid = round(low + round((value - low) / step) * step, max(_decimals(low), _decimals(step)))
            return min(max(on_grid, low), high)
    return value


def _decimals(x: float) -> int:
    return max(0, -Decimal(str(x)).normalize().as_tuple().exponent)


def _depth_of(depth_frame, t: float, shape) -> tuple[np.ndarray | None, str]:
    """The aligned depth of this frame, or None and why."""
    if depth_frame is None:
        return None, "no depth frame"
    depth = getattr(depth_frame, "depth_m", None)
    if not isinstance(depth, np.ndarray) or depth.shape != tuple(shape) or depth.dtype != np.float32:
        return None, (f"depth frame unusable: need float32 {tuple(shape)} metres aligned to colour, got "
                      f"{getattr(depth, 'dtype', type(depth).__name__)} {getattr(depth, 'shape', '')}")
    depth_t = getattr(depth_frame, "timestamp", None)
    if not isinstance(depth_t, (int, float, np.floating)) or abs(float(depth_t) - t) > 1e-3:
        return None, f"depth frame time {depth_t!r} does not match the world frame's {t:.4f}"
    return depth, ""


def _box_segments(box, T_world_camera, intrinsics: CameraIntrinsics) -> list:
    half = np.asarray(box.size_m, dtype=float) / 2.0
    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=float)
    corners_world = (box.T_world_box[:3, :3] @ (signs * half).T).T + box.T_world_box[:3, 3]
    R, p = T_world_camera[:3, :3], T_world_camera[:3, 3]
    corners_camera = (R.T @ (corners_world - p).T).T
    pixels = intrinsics.project(corners_camera)
    if not np.all(np.isfinite(pixels)):
        return []  # part of the box is behind the camera
    return [[pixels[a].tolist(), pixels[b].tolist()] for a, b in _BOX_EDGES]
