"""The one pipeline every host feeds: Pupil Capture, Pupil Player, ``gaze-robot replay`` and the demo.

Hosts convert their data into three kinds of input and push them in any batching they like:

- ``add_world_frame(WorldFrame)`` — colour image, metric depth aligned to it, the colour intrinsics;
- ``add_gaze(datum)`` — a Pupil gaze datum (dict, as Pupil produces it: 3D gaze in mm, camera frame);
- ``add_eye_openness(OpennessSample)`` — from the eye-process plugin, or computed from eye video in replay.

``process()`` then runs everything that is *settled*: inputs are handled in Pupil-time order up to the
newest world frame (the watermark), so the result does not depend on how a host batched its inputs —
the Capture plugin, which sees a few samples per loop iteration, and the replay, which pushes a whole
recording, produce the same goals from the same data. ``process(flush=True)`` settles everything.

Per world frame: the headset pose (``HeadsetLocalizer``), the marker groups' poses, and one gaze–surface
intersection from the confident gaze samples since the previous frame, fed to the stability window.
Per eye sample: the eye-event detector (openness → blinks → double blink → command gate; gaze → fixation).
Per accepted command: the goal decision.
"""

from __future__ import annotations

import heapq
import math
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass, field, replace

import numpy as np

from pupil_plugin.core.blink_profile import BlinkProfile
from pupil_plugin.core.camera import CameraIntrinsics
from pupil_plugin.core.decision import DecisionParams, GoalDecider, Refusal
from pupil_plugin.core.eye_events import EyeEventDetector, GazeSample, gaze_sample_from_pupil
from pupil_plugin.core.eye_openness import OpennessSample
from pupil_plugin.core.gaze_intersection import (
    Intersection,
    IntersectionParams,
    NoIntersection,
    intersect_gaze_with_depth,
    prepare_camera,
)
from pupil_plugin.core.gaze_ray import gaze_ray_from_samples
from pupil_plugin.core.localization import HeadsetLocalizer, LocalizationResult, LocalizerParams, NoEstimate
from pupil_plugin.core.marker_groups import GroupPose, estimate_group_poses
from pupil_plugin.core.marker_targets import target_boxes
from pupil_plugin.core.markers import MarkerDetections
from pupil_plugin.core.stability_window import StabilityParams, StabilityWindow
from pupil_plugin.core.workspace import Workspace
from shared.geometry import quat_from_matrix
from shared.messages import EyeStatus, GoalMethod, GoalPose, HeadsetPose

__all__ = ["WorldFrame", "PipelineConfig", "PipelineStatus", "PipelineOutput", "Pipeline"]

_WORLD, _OPENNESS, _GAZE = 0, 1, 2  # tie-break at equal timestamps: world first, then eye events
#: Eye inputs wait for the world frame after them, so that everything is handled in time order; beyond this many
#: waiting (about 2 s of Capture's two 200 Hz eyes and gaze, dozens of times what one frame interval brings) the
#: oldest are handled without one. A world camera that stopped (unplugged, or Capture without one) would otherwise
#: make the pipeline keep every eye sample, and then spend seconds on the backlog. A count, not a time: one eye
#: input stamped in the future cannot make the order depend on how the host batched its inputs.
_MAX_WAITING_INPUTS = 1000


@dataclass(frozen=True)
class WorldFrame:
    """One world-camera frame.

    Attributes
    ----------
    t_pupil_s : float
    bgr : (H, W, 3) or (H, W) uint8
        Distorted colour image (BGR), or its gray version: marker detection looks at gray only, so a host that
        has gray for free (the replay decodes the video's luma) saves the conversion.
    depth_m : (H, W) float32 or None
        Depth in metres aligned to the colour image (0 = invalid); None when the camera has no depth.
    intrinsics : CameraIntrinsics
        Of the colour image.
    """

    t_pupil_s: float
    bgr: np.ndarray
    depth_m: np.ndarray | None
    intrinsics: CameraIntrinsics


@dataclass(frozen=True)
class PipelineConfig:
    """Everything that parameterises the pipeline; hosts build it from their settings."""

    workspace: Workspace
    profile: BlinkProfile = field(default_factory=BlinkProfile)
    mode: GoalMethod = GoalMethod.CLOSEST_MARKER
    localizer: LocalizerParams = field(default_factory=LocalizerParams)
    intersection: IntersectionParams = field(default_factory=IntersectionParams)
    stability: StabilityParams = field(default_factory=StabilityParams)
    decision: DecisionParams | None = None  #: None: DecisionParams(mode=mode)
    min_gaze_confidence: float = 0.6  #: Pupil Capture's own threshold
    max_gaze_gap_s: float = 0.2  #: gaze older than this before a frame is not intersected with it

    def __post_init__(self):
        object.__setattr__(self, "mode", GoalMethod(self.mode))
        if self.decision is None:
            object.__setattr__(self, "decision", DecisionParams(mode=self.mode))
        elif self.decision.mode is not self.mode:
            raise ValueError(f"decision.mode {self.decision.mode.value!r} disagrees with mode {self.mode.value!r}")
        if not 0.0 <= self.min_gaze_confidence <= 1.0:
            raise ValueError(f"min_gaze_confidence must be in [0, 1], got {self.min_gaze_confidence}")
        if not (math.isfinite(self.max_gaze_gap_s) and self.max_gaze_gap_s > 0):  # <= 0: no frame ever gets gaze
            raise ValueError(f"max_gaze_gap_s must be a positive number of seconds, got {self.max_gaze_gap_s}")

    @property
    def intersection_params(self) -> IntersectionParams:
        # Closest-marker mode needs only where the user looks, planar or not (markers sit on box edges).
        if self.mode is GoalMethod.CLOSEST_MARKER and self.intersection.require_plane:
            return replace(self.intersection, require_plane=False)
        return self.intersection


@dataclass(frozen=True)
class PipelineStatus:
    """What a host shows the user: what is valid and why the last command was refused."""

    t_pupil_s: float = math.nan
    markers_seen: int = 0
    markers_used: int = 0
    pose_valid: bool = False
    pose_method: str = "none"
    pose_residual_mm: float = math.nan
    pose_reason: str = "no world frame yet"
    fixating: bool = False
    gaze_point_world_m: tuple[float, float, float] | None = None
    gaze_reason: str = "no gaze yet"
    groups_seen: tuple[str, ...] = ()
    last_goal: GoalPose | None = None
    last_refusal: str = ""
    frames: int = 0
    gaze_samples: int = 0
    invalid_inputs: int = 0
    last_invalid_input: str = ""


@dataclass(frozen=True)
class PipelineOutput:
    """What one ``process()`` call produced, each in time order."""

    eye_statuses: tuple[EyeStatus, ...] = ()
    headset_poses: tuple[HeadsetPose, ...] = ()
    goals: tuple[GoalPose, ...] = ()
    refusals: tuple[Refusal, ...] = ()
    detections: MarkerDetections | None = None  #: of the newest frame, for the overlay
    intersection: Intersection | NoIntersection | None = None  #: newest, camera frame
    T_world_camera: np.ndarray | None = None  #: newest valid
    group_poses: Mapping[str, GroupPose] = field(default_factory=dict)


class Pipeline:
    """The perception-to-goal pipeline. Not thread-safe: one host thread feeds it.

    Parameters
    ----------
    config : PipelineConfig
    tracker_id : str
        Stamped into every message.
    unix_minus_pupil_s : float
        Unix time − Pupil time (Capture: ``time.time() − g_pool.get_timestamp()``; recordings:
        ``start_time_system_s − start_time_synced_s``). Messages carry Unix time.
    """

    def __init__(self, config: PipelineConfig, *, tracker_id: str = "tracker", unix_minus_pupil_s: float = 0.0):
        self.config = config
        self.tracker_id = tracker_id
        self.unix_minus_pupil_s = float(unix_minus_pupil_s)
        self.eye_events = EyeEventDetector(config.profile, tracker_id=tracker_id,
                                           unix_minus_pupil_s=self.unix_minus_pupil_s)
        self.stability = StabilityWindow(config.stability)
        self.decider = GoalDecider(config.decision, tracker_id=tracker_id)
        self._localizer: HeadsetLocalizer | None = None
        self._queue: list[tuple[float, int, int, object]] = []
        self._counter = 0
        self._newest_world_t = -math.inf
        self._pending_gaze: deque[GazeSample] = deque()
        self._last_pose_t: float | None = None
        self._T_world_camera: np.ndarray | None = None
        self._group_poses: dict[str, GroupPose] = {}
        self._status = PipelineStatus()
        self._reset_output()

    # --- inputs -----------------------------------------------------------------------------------

    def add_world_frame(self, frame: WorldFrame) -> None:
        if not isinstance(frame, WorldFrame):
            self._invalid(f"world frame must be a WorldFrame, got {type(frame).__name__}")
            return
        t = frame.t_pupil_s
        if not _finite(t):
            self._invalid(f"world frame time {t!r} is not a finite number")
            return
        if t <= self._newest_world_t:
            self._invalid(f"world frame at {t:.6f} s is not after the previous one ({self._newest_world_t:.6f} s)")
            return
        problem = _frame_problem(frame)
        if problem:
            self._invalid(f"world frame at {t:.6f} s: {problem}")
            return
        self._newest_world_t = float(t)
        self._push(float(t), _WORLD, frame)

    def add_gaze(self, datum: Mapping) -> None:
        sample = gaze_sample_from_pupil(datum)
        if not sample:
            self._invalid(sample.reason)
            return
        if not _finite(sample.t_pupil_s):
            self._invalid(f"gaze time {sample.t_pupil_s!r} is not a plausible Pupil time")
            return
        self._push(sample.t_pupil_s, _GAZE, sample)

    def add_eye_openness(self, sample: OpennessSample) -> None:
        if not isinstance(sample, OpennessSample) or not _finite(sample.t_pupil_s):
            self._invalid(f"eye openness must be an OpennessSample with a finite time, got {sample!r}"[:200])
            return
        self._push(sample.t_pupil_s, _OPENNESS, sample)

    # --- processing -------------------------------------------------------------------------------

    @property
    def status(self) -> PipelineStatus:
        return self._status

    def process(self, *, flush: bool = False) -> PipelineOutput:
        """Handle every settled input (all of them with ``flush``) and return what came out."""
        watermark = math.inf if flush else self._newest_world_t
        while self._queue and (self._queue[0][0] <= watermark or len(self._queue) > _MAX_WAITING_INPUTS):
            t, kind, _, item = heapq.heappop(self._queue)
            if kind == _WORLD:
                self._on_world(item)
            elif kind == _GAZE:
                self._on_gaze(item)
            else:
                self._on_openness(item)
        return self._take_output()

    def prepare(self, intrinsics: CameraIntrinsics) -> None:
        """Do now what the first frame from this camera would: build its localiser and the per-pixel viewing rays of
        gaze ∩ depth (about 0.5 s at 1280×720 in all), and hand the fixation detector the intrinsics. A host that
        knows the camera before its first frame calls this off the frame loop (the replay: while its decoding
        process starts); otherwise the first frame pays, and gaze before it has no angular dispersion.

        Raises
        ------
        ValueError
            ``intrinsics`` is not a camera model the localiser can use (a frame with it would be refused).
        """
        self._use_camera(intrinsics)
        prepare_camera(intrinsics)

    def reset(self, reason: str = "reset") -> None:
        """Forget all state (a new recording, a seek in Player); pending commands are refused with ``reason``."""
        self._queue.clear()
        self._newest_world_t = -math.inf
        self._pending_gaze.clear()
        self._last_pose_t = None
        self._T_world_camera = None
        self._group_poses = {}
        self.stability.clear()
        if self._localizer is not None:
            self._localizer.reset()
        for decision in self.eye_events.reset(self._status.t_pupil_s if _finite(self._status.t_pupil_s) else 0.0,
                                              reason):
            self._refusals.append(Refusal(decision.reason, decision.t_pupil_s))

    # --- internals --------------------------------------------------------------------------------

    def _push(self, t: float, kind: int, item) -> None:
        self._counter += 1
        heapq.heappush(self._queue, (t, kind, self._counter, item))

    def _invalid(self, reason: str) -> None:
        if len(reason) > _MAX_REASON_CHARS:  # a huge bad value must not be quoted whole
            reason = reason[: _MAX_REASON_CHARS - 1] + "…"
        self._update_status(invalid_inputs=self._status.invalid_inputs + 1, last_invalid_input=reason)

    def _update_status(self, **changes) -> None:
        self._status = replace(self._status, **changes)

    def _reset_output(self) -> None:
        self._statuses: list[EyeStatus] = []
        self._poses: list[HeadsetPose] = []
        self._goals: list[GoalPose] = []
        self._refusals: list[Refusal] = []
        self._detections: MarkerDetections | None = None
        self._intersection: Intersection | NoIntersection | None = None

    def _take_output(self) -> PipelineOutput:
        out = PipelineOutput(tuple(self._statuses), tuple(self._poses), tuple(self._goals), tuple(self._refusals),
                             self._detections, self._intersection, self._T_world_camera, dict(self._group_poses))
        self._reset_output()
        return out

    def _unix_ns(self, t_pupil_s: float) -> int:
        return max(0, round((t_pupil_s + self.unix_minus_pupil_s) * 1e9))

    def _use_camera(self, intrinsics: CameraIntrinsics) -> HeadsetLocalizer:
        """The localiser for this camera; the fixation detector gets its intrinsics (the angular method needs them)."""
        if self._localizer is None or self._localizer.intrinsics != intrinsics:
            self._localizer = HeadsetLocalizer(self.config.workspace, intrinsics, self.config.localizer)
            self.eye_events.set_world_intrinsics(intrinsics)
        return self._localizer

    def _on_world(self, frame: WorldFrame) -> None:
        t = float(frame.t_pupil_s)
        try:
            localizer = self._use_camera(frame.intrinsics)
        except ValueError as exc:
            self._invalid(f"world frame: {exc}")
            return
        result = localizer.update(frame.bgr, frame.depth_m, t)
        self._detections = result.detections
        self._poses.append(self._headset_pose(result, t))
        if result:
            self._last_pose_t = t
            self._T_world_camera = result.T_world_camera
            poses, _problems = estimate_group_poses(self.config.workspace, result.T_world_camera,
                                                    result.detections.ids, result.corners_camera_m)
            self._group_poses = poses
        else:
            self._group_poses = {}
        self._update_status(
            t_pupil_s=t, frames=self._status.frames + 1, markers_seen=len(result.detections),
            markers_used=len(result.markers_used) if result else 0, pose_valid=bool(result),
            pose_method=result.method if result else "none",
            pose_residual_mm=(result.residual_rms_m * 1000 if result else math.nan),
            pose_reason="" if result else result.reason, groups_seen=tuple(sorted(self._group_poses)),
        )
        self._intersect(frame, result, t)

    def _headset_pose(self, result: LocalizationResult | NoEstimate, t: float) -> HeadsetPose:
        if not result:
            return HeadsetPose(t_pupil_s=t, t_unix_ns=self._unix_ns(t), valid=False, reason=result.reason,
                               tracker_id=self.tracker_id)
        T = result.T_world_camera
        residual = result.residual_rms_m if _finite(result.residual_rms_m) else 0.0
        return HeadsetPose(t_pupil_s=t, t_unix_ns=self._unix_ns(t), valid=True, position_m=tuple(T[:3, 3]),
                           orientation_wxyz=tuple(quat_from_matrix(T[:3, :3])), method=result.method,
                           markers_used=len(result.markers_used), residual_rms_m=float(residual),
                           tracker_id=self.tracker_id)

    def _intersect(self, frame: WorldFrame, result, t: float) -> None:
        recent = [g for g in self._pending_gaze if t - g.t_pupil_s <= self.config.max_gaze_gap_s]
        self._pending_gaze.clear()
        if not recent:
            self._update_status(gaze_reason="no gaze since the previous frame")
            return
        ray = gaze_ray_from_samples(recent, min_confidence=self.config.min_gaze_confidence)
        if not ray:
            self._update_status(gaze_reason=ray.reason)
            return
        if frame.depth_m is None:
            self._update_status(gaze_reason="no depth in this frame")
            return
        try:
            hit = intersect_gaze_with_depth(ray, frame.depth_m, frame.intrinsics, self.config.intersection_params,
                                            correction=self.config.localizer.correction)
        except ValueError as exc:
            self._invalid(f"world frame depth: {exc}")
            return
        self._intersection = hit
        if not hit:
            self._update_status(gaze_reason=hit.reason)
            return
        if not result:
            self._update_status(gaze_reason=f"gaze hits a surface but the headset pose is unknown: {result.reason}")
            return
        R, p = result.T_world_camera[:3, :3], result.T_world_camera[:3, 3]
        point_world = R @ hit.point_m + p
        self.stability.add(ray.t_pupil_s, point_world, R @ hit.normal)
        self._update_status(gaze_point_world_m=tuple(point_world), gaze_reason="")

    def _on_gaze(self, sample: GazeSample) -> None:
        pending = self._pending_gaze
        pending.append(sample)
        # Only gaze within max_gaze_gap_s of a frame is intersected with it: without frames nothing older is kept.
        while pending[0].t_pupil_s < sample.t_pupil_s - self.config.max_gaze_gap_s:
            pending.popleft()
        status, decisions = self.eye_events.add_gaze(sample)
        self._statuses.append(status)
        self._update_status(gaze_samples=self._status.gaze_samples + 1, fixating=status.is_fixating)
        self._decide(decisions)

    def _on_openness(self, sample: OpennessSample) -> None:
        _events, decisions = self.eye_events.add_openness(sample)
        self._decide(decisions)

    def _decide(self, decisions) -> None:
        for decision in decisions:
            if not decision.accepted:
                self._refusals.append(Refusal(f"double blink not a command: {decision.reason}", decision.t_pupil_s))
                self._update_status(last_refusal=self._refusals[-1].reason)
                continue
            t = decision.t_pupil_s
            state = self.eye_events.fixation_state
            boxes = target_boxes(self.config.workspace, {n: g.T_world_group for n, g in self._group_poses.items()})
            outcome = self.decider.decide(
                t_pupil_s=t, t_unix_ns=self._unix_ns(t), fixating=bool(state and state.is_fixating),
                pose_t_pupil_s=self._last_pose_t, stable=self.stability.estimate(t), boxes=boxes,
            )
            if isinstance(outcome, GoalPose):
                self._goals.append(outcome)
                self._update_status(last_goal=outcome, last_refusal="")
            else:
                self._refusals.append(outcome)
                self._update_status(last_refusal=outcome.reason)


def _frame_problem(frame: WorldFrame) -> str:
    """Why a world frame cannot be used at all, or "" (the localiser and the intersection check the rest)."""
    if not isinstance(frame.intrinsics, CameraIntrinsics):
        return f"intrinsics must be CameraIntrinsics, got {type(frame.intrinsics).__name__}"
    width, height = frame.intrinsics.size
    bgr = frame.bgr
    if not isinstance(bgr, np.ndarray) or bgr.dtype != np.uint8 or bgr.shape not in ((height, width, 3),
                                                                                     (height, width)):
        shape = getattr(bgr, "shape", None)
        dtype = getattr(bgr, "dtype", type(bgr).__name__)
        return f"colour image must be uint8 ({height}, {width}[, 3]) for these intrinsics, got {dtype} {shape}"
    depth = frame.depth_m
    if depth is not None and (not isinstance(depth, np.ndarray) or depth.shape != (height, width)
                              or depth.dtype not in (np.float32, np.float64)):
        shape = getattr(depth, "shape", None)
        dtype = getattr(depth, "dtype", type(depth).__name__)
        return f"depth must be float metres ({height}, {width}) aligned to the colour image, got {dtype} {shape}"
    return ""


#: No clock we read is anywhere near this (Pupil time counts from an arbitrary epoch, Unix time is ~1.8e9 s);
#: beyond it a timestamp is garbage, and converting it to integer nanoseconds would overflow.
_MAX_ABS_TIME_S = 1e11
_MAX_REASON_CHARS = 300


def _finite(value) -> bool:
    return (isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
            and abs(value) < _MAX_ABS_TIME_S)
