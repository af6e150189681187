"""Eye events: openness + gaze → ``EyeStatus`` stream and gated commands. The one object the pipeline owns.

``EyeEventDetector`` combines the blink state machine (eye-openness samples, one or two eyes), the fixation detector
and the command gate (gaze samples). Pupil's dicts are turned into small typed samples at the edge by
:func:`gaze_sample_from_pupil` and :func:`pupil_sample_from_pupil`; nothing past them sees a dict.

One ``EyeStatus`` comes out per gaze sample (thesis Figure 12). ``blink``, ``double_blink`` and ``command`` are
true on the first status after the event (the openness stream and the gaze stream are separate, so an event is
reported on the next gaze sample). Without 3D gaze the last valid ``gaze_normal`` / ``eye_center_m`` are repeated
(straight ahead and the origin before the first one).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Iterable, Iterator, Mapping

import cv2
import numpy as np

from shared.messages import EyeStatus
from pupil_plugin.core.blink_detector import Blink, BlinkDetector, BlinkEvent, DetectorReset, DoubleBlink
from pupil_plugin.core.blink_profile import BlinkProfile
from pupil_plugin.core.camera import CameraIntrinsics
from pupil_plugin.core.command_gate import CommandDecision, CommandGate
from pupil_plugin.core.eye_openness import EyeOpenness, NoOpenness, OpennessParams, OpennessSample
from pupil_plugin.core.fixation_detector import FixationDetector, FixationState, GazePoint
from pupil_plugin.core.pupil_blink_baseline import PupilConfidence

__all__ = [
    "GazeSample",
    "PupilSample",
    "InvalidDatum",
    "gaze_sample_from_pupil",
    "pupil_sample_from_pupil",
    "openness_from_eye_frames",
    "EyeEventsOutput",
    "EyeEventDetector",
]

_MM_PER_M = 1000.0


@dataclass(frozen=True)
class GazeSample(GazePoint):
    """A gaze datum, typed: ``norm_pos`` (bottom-left origin), confidence, and the 3D ray when Pupil gave one.

    ``gaze_normal`` is a unit vector and ``eye_center_m`` metres, both in the world-camera frame (OpenCV axes);
    ``None`` for 2D-only gaze.
    """

    gaze_normal: tuple[float, float, float] | None = None
    eye_center_m: tuple[float, float, float] | None = None


@dataclass(frozen=True)
class PupilSample(PupilConfidence):
    """A 2D (or 3D) pupil datum, typed: eye id, ``ellipse.center`` (column, row) px and ``ellipse.axes`` (full
    lengths, px; NaN when absent) besides topic / time / confidence."""

    eye_id: int = 0
    centre_px: tuple[float, float] = (math.nan, math.nan)
    axes_px: tuple[float, float] = (math.nan, math.nan)


@dataclass(frozen=True)
class InvalidDatum:
    """A Pupil datum that could not be read (falsy), with the reason."""

    reason: str

    def __bool__(self) -> bool:
        return False


def _number(datum: Mapping, key: str) -> float:
    value = datum.get(key)
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ValueError(f"{key!r} must be a finite number, got {value!r}")
    return float(value)


def _vector(value, length: int, key: str) -> tuple[float, ...]:
    if isinstance(value, (str, bytes)) or not hasattr(value, "__len__") or len(value) != length:
        raise ValueError(f"{key!r} must hold {length} numbers, got {value!r}")
    out = []
    for component in value:
        if isinstance(component, bool) or not isinstance(component, (int, float)) or not math.isfinite(component):
            raise ValueError(f"{key!r} must hold {length} finite numbers, got {value!r}")
        out.append(float(component))
    return tuple(out)


def _unit(vector: tuple[float, float, float]) -> tuple[float, float, float] | None:
    norm = math.sqrt(sum(c * c for c in vector))
    return tuple(c / norm for c in vector) if norm > 1e-9 else None


def _gaze_3d(datum: Mapping):
    if "gaze_normal_3d" in datum and "eye_center_3d" in datum:
        normal = _vector(datum["gaze_normal_3d"], 3, "gaze_normal_3d")
        centre_mm = _vector(datum["eye_center_3d"], 3, "eye_center_3d")
    elif isinstance(datum.get("gaze_normals_3d"), Mapping) and isinstance(datum.get("eye_centers_3d"), Mapping):
        normals = [_vector(v, 3, "gaze_normals_3d") for v in datum["gaze_normals_3d"].values()]
        centres = [_vector(v, 3, "eye_centers_3d") for v in datum["eye_centers_3d"].values()]
        if not normals or not centres:
            return None, None
        # Binocular: the cyclopean ray — mean of the two unit normals from the mean of the two eye centres.
        units = [u for u in map(_unit, normals) if u is not None]
        normal = tuple(sum(c) for c in zip(*units)) if units else (0.0, 0.0, 0.0)
        centre_mm = tuple(sum(c) / len(centres) for c in zip(*centres))
    else:
        return None, None
    unit = _unit(normal)
    if unit is None:
        return None, None
    return unit, tuple(c / _MM_PER_M for c in centre_mm)


def gaze_sample_from_pupil(datum) -> GazeSample | InvalidDatum:
    """A Pupil gaze datum (``gaze.3d.0.``, ``gaze.3d.01.``, ``gaze.2d.…``) as a :class:`GazeSample`."""
    if not isinstance(datum, Mapping):
        return InvalidDatum(f"gaze datum must be a mapping, got {type(datum).__name__}")
    try:
        t = _number(datum, "timestamp")
        confidence = _number(datum, "confidence")
        if not 0.0 <= confidence <= 1.0:
            raise ValueError(f"'confidence' must be in [0, 1], got {confidence}")
        norm_pos = _vector(datum.get("norm_pos"), 2, "norm_pos")
        normal, centre = _gaze_3d(datum)
    except ValueError as exc:
        return InvalidDatum(f"gaze datum: {exc}")
    return GazeSample(t, norm_pos, confidence, normal, centre)


def pupil_sample_from_pupil(datum) -> PupilSample | InvalidDatum:
    """A Pupil pupil datum (``pupil.0.2d`` …) as a :class:`PupilSample`; the centre is ``ellipse.center``."""
    if not isinstance(datum, Mapping):
        return InvalidDatum(f"pupil datum must be a mapping, got {type(datum).__name__}")
    topic = datum.get("topic")
    if not isinstance(topic, str) or not topic.startswith("pupil."):
        return InvalidDatum(f"pupil datum topic must start with 'pupil.', got {topic!r}")
    try:
        t = _number(datum, "timestamp")
        confidence = _number(datum, "confidence")
        eye_id = datum["id"] if "id" in datum else topic.split(".")[1]
        if eye_id not in (0, 1, "0", "1") or isinstance(eye_id, bool):
            raise ValueError(f"eye id must be 0 or 1, got {eye_id!r}")
        eye_id = int(eye_id)
        ellipse = datum.get("ellipse")
        if not isinstance(ellipse, Mapping):
            return InvalidDatum("pupil datum has no ellipse")
        centre = _vector(ellipse.get("center"), 2, "ellipse.center")
        axes = _vector(ellipse["axes"], 2, "ellipse.axes") if "axes" in ellipse else (math.nan, math.nan)
    except (ValueError, TypeError) as exc:
        return InvalidDatum(f"pupil datum: {exc}")
    return PupilSample(topic, t, confidence, eye_id, centre, axes)


def openness_from_eye_frames(frames: Iterable[tuple[float, np.ndarray]], pupil_datums: Iterable, *, eye_id: int,
                             params: OpennessParams = OpennessParams(), meter: EyeOpenness | None = None,
                             max_time_offset_s: float = 0.002) -> Iterator[OpennessSample | NoOpenness]:
    """Openness of recorded eye frames, with the 2D pupil centres Pupil recorded for them (replay, calibration).

    Parameters
    ----------
    frames : iterable of (t_pupil_s, image)
        Eye frames in time order; images gray (h, w) or BGR (h, w, 3) uint8, raw orientation.
    pupil_datums : iterable of dict
        ``pupil.pldata`` datums; those of ``eye_id`` with "2d" in the topic are used (the 3D ones when there is
        no 2D datum at all). A frame takes the datum whose timestamp is within ``max_time_offset_s`` of its own
        (Pupil stamps the datum with the frame's time); a frame without one counts as "pupil not detected".
    meter : EyeOpenness, optional
        Carry on with this meter's state (a stream read in pieces); a new one from ``params`` otherwise.
    """
    by_kind: dict[bool, list[PupilSample]] = {True: [], False: []}
    for datum in pupil_datums:
        sample = pupil_sample_from_pupil(datum)
        if sample and sample.eye_id == eye_id:
            by_kind["2d" in sample.topic].append(sample)
    detections = sorted(by_kind[True] or by_kind[False], key=lambda p: p.t_pupil_s)
    times = np.array([p.t_pupil_s for p in detections])
    if meter is None:
        meter = EyeOpenness(params, eye_id=eye_id)
    elif meter.eye_id != eye_id:
        raise ValueError(f"meter is for eye{meter.eye_id}, frames are eye{eye_id}")
    for t, image in frames:
        if image.ndim == 3:
            image = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
        k = int(np.searchsorted(times, t))
        near = [j for j in (k - 1, k) if 0 <= j < len(times) and abs(times[j] - t) <= max_time_offset_s]
        if near:
            best = detections[min(near, key=lambda j: abs(times[j] - t))]
            yield meter.update(image, best.centre_px, best.confidence, t, axes_px=best.axes_px)
        else:
            yield meter.update(image, (math.nan, math.nan), 0.0, t)


@dataclass(frozen=True)
class EyeEventsOutput:
    """What one :meth:`EyeEventDetector.update` call produced, each in time order."""

    statuses: tuple[EyeStatus, ...]
    decisions: tuple[CommandDecision, ...]
    blink_events: tuple[BlinkEvent, ...]

    @property
    def commands(self) -> tuple[CommandDecision, ...]:
        return tuple(d for d in self.decisions if d.accepted)


class EyeEventDetector:
    """Openness samples + gaze samples → ``EyeStatus`` per gaze sample, blink events and command decisions.

    Parameters
    ----------
    profile : BlinkProfile
        All parameters (shade, blink timing, fixation, gate); the thesis defaults unless a user profile is loaded.
    world_intrinsics : CameraIntrinsics, optional
        For the angular fixation variant (and ``FixationState.dispersion_deg``); a host that learns them later
        hands them over with :meth:`set_world_intrinsics`.
    tracker_id : str
        Copied into every ``EyeStatus``.
    unix_minus_pupil_s : float
        Unix time − Pupil time, for ``EyeStatus.t_unix_ns`` (recordings: ``start_time_system_s −
        start_time_synced_s``; Capture: ``time.time() − g_pool.get_timestamp()``).
    """

    def __init__(self, profile: BlinkProfile = BlinkProfile(), *, world_intrinsics: CameraIntrinsics | None = None,
                 tracker_id: str = "tracker", unix_minus_pupil_s: float = 0.0):
        self.profile = profile
        self.tracker_id = tracker_id
        self.unix_minus_pupil_s = float(unix_minus_pupil_s)
        self.blinks = BlinkDetector(profile.blink)
        self.fixation = FixationDetector(profile.fixation, intrinsics=world_intrinsics)
        self.gate = CommandGate(profile.gate)
        self._openness: dict[int, OpennessSample] = {}
        self._eye_t = -math.inf
        self._fixation_state: FixationState | None = None
        self._normal: tuple[float, float, float] = (0.0, 0.0, 1.0)
        self._centre: tuple[float, float, float] = (0.0, 0.0, 0.0)
        self._latched_blink = self._latched_double = self._latched_command = False

    @property
    def fixation_state(self) -> FixationState | None:
        """The fixation detector's state after the latest gaze sample."""
        return self._fixation_state

    def set_world_intrinsics(self, intrinsics: CameraIntrinsics) -> None:
        """The world camera's intrinsics from now on (the first world frame's, or a new camera's)."""
        self.fixation.set_intrinsics(intrinsics)

    def add_openness(self, sample: OpennessSample) -> tuple[list[BlinkEvent], list[CommandDecision]]:
        """Feed one eye-openness sample; returns the blink events and any decisions they settled."""
        events = self.blinks.update(sample)
        self._openness[sample.eye_id] = sample
        if sample.t_pupil_s < self._eye_t and any(isinstance(e, DetectorReset) for e in events):
            self._eye_t = sample.t_pupil_s  # this eye's clock went back (Pupil time set): the stream starts again
        else:
            self._eye_t = max(self._eye_t, sample.t_pupil_s)
        for event in events:
            if isinstance(event, Blink):
                self._latched_blink = True
            elif isinstance(event, DoubleBlink):
                self._latched_double = True
        decisions = self.gate.add_blink_events(events, self._eye_t) + self.gate.poll()
        self._latch(decisions)
        return events, decisions

    def add_gaze(self, sample: GazeSample) -> tuple[EyeStatus, list[CommandDecision]]:
        """Feed one gaze sample; returns its ``EyeStatus`` and any decisions it settled."""
        if not isinstance(sample, GazeSample):
            raise ValueError(f"add_gaze needs a GazeSample, got {type(sample).__name__}")
        self._fixation_state = state = self.fixation.update(sample)
        self.gate.add_gaze(sample)
        decisions = self.gate.poll()
        self._latch(decisions)
        if sample.gaze_normal is not None and sample.eye_center_m is not None:
            self._normal, self._centre = sample.gaze_normal, sample.eye_center_m
        t_unix_ns = max(0, round((sample.t_pupil_s + self.unix_minus_pupil_s) * 1e9))
        status = EyeStatus(
            t_pupil_s=sample.t_pupil_s, t_unix_ns=t_unix_ns, confidence=sample.confidence,
            gaze_normal=self._normal, eye_center_m=self._centre, is_closed=self.blinks.is_closed,
            blink=self._latched_blink, double_blink=self._latched_double, is_fixating=state.is_fixating,
            dispersion=state.dispersion, openness=self._combined_openness(), command=self._latched_command,
            tracker_id=self.tracker_id,
        )
        self._latched_blink = self._latched_double = self._latched_command = False
        return status, decisions

    def update(self, openness: Iterable[OpennessSample] = (), gaze: Iterable[GazeSample] = ()) -> EyeEventsOutput:
        """Feed a batch (e.g. everything since the last world frame), processed in time order across streams."""
        items = [(s.t_pupil_s, 0, i, s) for i, s in enumerate(openness)]
        items += [(g.t_pupil_s, 1, i, g) for i, g in enumerate(gaze)]
        items.sort(key=lambda item: item[:3])
        statuses, decisions, events = [], [], []
        for _, stream, _, item in items:
            if stream == 0:
                new_events, new_decisions = self.add_openness(item)
                events.extend(new_events)
            else:
                status, new_decisions = self.add_gaze(item)
                statuses.append(status)
            decisions.extend(new_decisions)
        return EyeEventsOutput(tuple(statuses), tuple(decisions), tuple(events))

    def _latch(self, decisions: list[CommandDecision]) -> None:
        if any(d.accepted for d in decisions):
            self._latched_command = True

    def _combined_openness(self) -> float:
        # The eye counts as closed only while every fresh eye is closed, so the combined openness is the largest.
        gap = self.profile.blink.max_sample_gap_s
        fresh = [s.openness for s in self._openness.values() if self._eye_t - s.t_pupil_s <= gap]
        return max(fresh) if fresh else 1.0

    def reset(self, t_pupil_s: float, reason: str) -> list[CommandDecision]:
        """Drop all state (e.g. the host switched recordings); pending double blinks are refused with ``reason``."""
        self.blinks = BlinkDetector(self.profile.blink)
        self.fixation.reset()
        self._openness.clear()
        self._eye_t = -math.inf
        return self.gate.reset(t_pupil_s, reason)

