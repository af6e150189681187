"""Replay a Pupil recording through the one pipeline, as fast as the machine allows.

The recording's parts become the pipeline's three inputs, merged into one time-ordered stream:

- world frames: ``world.mp4`` (decoded to gray: the video's luma, all the pipeline looks at) +
  ``world_timestamps.npy``, the camera model from ``world.intrinsics``, and the depth
  frame of ``depth.pldata`` nearest in time (none when it is more than ``max_depth_offset_s`` away, or when the
  recording has no depth);
- gaze datums: ``gaze.pldata``, in time order;
- eye openness: recorded samples (``gazerobot_eye_openness.pldata``, what the eye plugin saw live), or computed from
  the eye videos with the 2D pupil centres of ``pupil.pldata`` (``openness_from_eye_frames``).

They are pushed in time order and ``process()`` runs after every world frame — exactly the batches a Capture
plugin makes — so the goals equal the plugin's for the same data. Decoding (video, depth PNGs, eye video) runs in a
child process (:mod:`pupil_plugin.replay_decoder`, frames through shared memory), so it overlaps with the pipeline on
another core without competing for its GIL; ``decoding="inline"`` decodes on the caller's thread (also what happens
when the process cannot start), and ``"threads"`` on background threads of this process (what the replay did before
the process: now slower than inline, because the decoders and the pipeline share one GIL; kept for comparison). The
result is the same either way.

What a recording lacks or has damaged is said in ``ReplayResult.notes``, naming the file and what could not run
because of it; everything that can run still runs. ``write_outputs`` writes what the pipeline produced as Pupil
``.pldata`` streams in the plugins' formats (``pupil_plugin.pupil_datums``: our files and topics start with
``gazerobot``, so nothing collides with Pupil's own, and the Player plugin reads them as it reads the Capture
plugin's) and as CSV.

No Zenoh here: ``pupil_plugin.goal_publisher`` sends the goals (``on_goal`` hands them over as they appear).
"""

from __future__ import annotations

import csv
import heapq
import json
import logging
import math
import queue
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pupil_plugin import pupil_datums as datums
from pupil_plugin.core.eye_events import openness_from_eye_frames, pupil_sample_from_pupil
from pupil_plugin.core.eye_openness import OpennessParams, OpennessSample
from pupil_plugin.core.pipeline import Pipeline, PipelineOutput, WorldFrame
from pupil_plugin.recording import DecodeError, PldataWriter, PupilRecording, RecordingError
from pupil_plugin.replay_config import ReplayConfig
from pupil_plugin.replay_decoder import DecodeProcess, DecodeSpec
from shared.messages import EyeStatus, GoalPose, HeadsetPose

__all__ = [
    "RECORDED_OPENNESS_STREAM",
    "OUTPUT_STREAMS",
    "WORLD", "OPENNESS", "GAZE",
    "FrameTrack",
    "StageTimes",
    "ReplayResult",
    "ReplayInputs",
    "DECODING",
    "open_inputs",
    "open_for_decoding",
    "run_replay",
    "feed",
    "goal_t_pupil_s",
    "write_outputs",
    "summary_dict",
]

#: Eye openness as the eye plugin computed it live, if a recording holds it (the replay writes it too).
RECORDED_OPENNESS_STREAM = datums.OPENNESS_KEY
#: What the replay writes, in the plugins' formats (``pupil_plugin.pupil_datums``): stream (file stem) → the
#: topic (prefix) of its datums.
OUTPUT_STREAMS = {
    datums.HEADSET_POSE_KEY: datums.TOPICS[datums.HEADSET_POSE_KEY],
    datums.EYE_STATUS_KEY: datums.TOPICS[datums.EYE_STATUS_KEY],
    datums.GOAL_KEY: datums.TOPICS[datums.GOAL_KEY],
    datums.REFUSAL_KEY: datums.TOPICS[datums.REFUSAL_KEY],
    RECORDED_OPENNESS_STREAM: f"{RECORDED_OPENNESS_STREAM}.",
}
WORLD, OPENNESS, GAZE = 0, 1, 2  # the pipeline's own tie-break order at equal timestamps
#: Where decoding runs: a child process, background threads, or the caller's thread.
DECODING = ("process", "threads", "inline")
_PREFETCH_FRAMES = 6
#: While decoding threads run: the pipeline thread is Python-heavy and keeps the GIL for up to the interpreter's
#: switch interval (5 ms) whenever a decoder, back from C, wants it for a few lines of Python; 1 ms measured 4.4× →
#: 4.8× real time on the 60 s pick-and-place replay (0.2 ms: no better). Restored when the replay ends.
_PREFETCH_SWITCH_INTERVAL_S = 0.001
_log = logging.getLogger(__name__)


# --- results ----------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class FrameTrack:
    """Per world frame: where the gaze met a surface, in the world frame (NaN where it did not).

    Attributes
    ----------
    t_pupil_s : (N,) float64
    gaze_point_world_m : (N, 3) float64
        The gaze–surface intersection mapped with that frame's headset pose.
    gaze_normal_world : (N, 3) float64
        The surface normal there (unit, facing the camera).
    pose_valid : (N,) bool
    markers_seen : (N,) int64
    """

    t_pupil_s: np.ndarray
    gaze_point_world_m: np.ndarray
    gaze_normal_world: np.ndarray
    pose_valid: np.ndarray
    markers_seen: np.ndarray

    @classmethod
    def from_rows(cls, rows: list[tuple]) -> FrameTrack:
        if not rows:
            return cls(np.zeros(0), np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0, bool), np.zeros(0, np.int64))
        t, point, normal, valid, seen = zip(*rows)
        return cls(np.array(t, np.float64), np.array(point, np.float64).reshape(-1, 3),
                   np.array(normal, np.float64).reshape(-1, 3), np.array(valid, bool), np.array(seen, np.int64))

    def __len__(self) -> int:
        return len(self.t_pupil_s)


class StageTimes:
    """Wall-clock time per stage (each stage is timed on the thread that runs it): total, items, per-item spread."""

    def __init__(self):
        self.seconds: dict[str, float] = {}
        self.items: dict[str, int] = {}
        self.durations: dict[str, list[float]] = {}
        self._lock = threading.Lock()

    def state(self) -> tuple[dict, dict, dict]:
        """Everything measured, picklable (for :meth:`merge` in another process)."""
        with self._lock:
            return dict(self.seconds), dict(self.items), {k: list(v) for k, v in self.durations.items()}

    def merge(self, state: tuple[dict, dict, dict]) -> None:
        """Add another timer's :meth:`state` (the decoding process's) to this one."""
        seconds, items, durations = state
        with self._lock:
            for stage, value in seconds.items():
                self.seconds[stage] = self.seconds.get(stage, 0.0) + value
            for stage, value in items.items():
                self.items[stage] = self.items.get(stage, 0) + value
            for stage, values in durations.items():
                self.durations.setdefault(stage, []).extend(values)

    def add(self, stage: str, since: float, items: int = 1) -> float:
        """Add ``now - since`` to ``stage`` as ``items`` items (0: overhead, not an item); returns now."""
        now = time.perf_counter()
        with self._lock:
            self.seconds[stage] = self.seconds.get(stage, 0.0) + now - since
            self.items[stage] = self.items.get(stage, 0) + items
            if items == 1:
                self.durations.setdefault(stage, []).append(now - since)
        return now

    def as_dict(self) -> dict:
        """Per stage: ``seconds``, ``items``, and ``median_ms`` / ``p95_ms`` per item."""
        out = {}
        for stage, seconds in self.seconds.items():
            d = np.asarray(self.durations.get(stage, []), dtype=np.float64) * 1e3
            out[stage] = {"seconds": seconds, "items": self.items.get(stage, 0),
                          "median_ms": float(np.median(d)) if d.size else math.nan,
                          "p95_ms": float(np.percentile(d, 95)) if d.size else math.nan}
        return out


@dataclass(frozen=True)
class ReplayResult:
    """What the pipeline produced from one recording, and what could not run.

    Attributes
    ----------
    recording : Path
    t_start_pupil_s, duration_s : float
        The recording's start (Pupil time) and length (``info.player.json``).
    unix_minus_pupil_s : float
    eye_statuses, headset_poses, goals : tuples of the messages, in time order
    refusals : tuple of ``pupil_plugin.core.decision.Refusal``
        Double blinks that did not become goals, with the reason.
    openness : tuple of OpennessSample
        The openness the pipeline was fed.
    frames : FrameTrack
    notes : tuple of str
        Each names a file and says what could not run because of it (empty: everything ran).
    timings : dict
        ``StageTimes.as_dict()``; ``wall_s`` the whole replay.
    """

    recording: Path
    t_start_pupil_s: float
    duration_s: float
    unix_minus_pupil_s: float
    eye_statuses: tuple[EyeStatus, ...]
    headset_poses: tuple[HeadsetPose, ...]
    goals: tuple[GoalPose, ...]
    refusals: tuple
    openness: tuple[OpennessSample, ...]
    frames: FrameTrack
    notes: tuple[str, ...]
    timings: dict
    wall_s: float
    world_frames: int = 0
    gaze_samples: int = 0
    invalid_inputs: int = 0
    last_invalid_input: str = ""
    decoding: str = ""  #: where decoding ran: one of DECODING

    @property
    def realtime_factor(self) -> float:
        """Recording seconds replayed per wall-clock second (5 = five times faster than real time)."""
        return max(self.duration_s, 0.0) / self.wall_s if self.wall_s > 0 else math.inf

    def goal_t_pupil_s(self, goal: GoalPose) -> float:
        return goal_t_pupil_s(goal, self.unix_minus_pupil_s)


def goal_t_pupil_s(goal: GoalPose, unix_minus_pupil_s: float) -> float:
    """The Pupil time a goal was decided at (goals carry only Unix time)."""
    return goal.t_unix_ns * 1e-9 - unix_minus_pupil_s


# --- inputs -----------------------------------------------------------------------------------------------------


@dataclass
class ReplayInputs:
    """The parts of a recording the pipeline can use, opened, and what is missing (``notes``).

    Build with :func:`open_inputs`; iterate :meth:`events`; :meth:`close` when done.
    """

    recording: PupilRecording
    world: object = None  #: VideoReader or None
    depth: object = None  #: DepthReader or None
    gaze: object = None  #: PldataReader or None
    openness_recorded: object = None  #: PldataReader of RECORDED_OPENNESS_STREAM, or None
    eye_videos: dict = field(default_factory=dict)  #: eye id → VideoReader
    #: eye id → (pupil.pldata reader, the indices of that eye's records), decoded where the eye video is
    pupil_records: dict = field(default_factory=dict)
    openness_params: OpennessParams = field(default_factory=OpennessParams)
    max_depth_offset_s: float = 0.02
    decoding: str = "process"  #: one of DECODING; "process" becomes "inline" if the process cannot start
    #: Let FFmpeg decode large video frames on threads of its own (the decoding process does not: see there).
    video_threads: bool = True
    notes: list[str] = field(default_factory=list)
    timer: StageTimes = field(default_factory=StageTimes)
    _closers: list = field(default_factory=list)
    #: Called with each world frame's time before its depth is decoded: the array to decode into, or None for a new
    #: one (the decoding process decodes straight into its frame slots).
    depth_buffer: Callable[[float], np.ndarray | None] | None = None
    _decoder: DecodeProcess | None = None  #: started by open_inputs, so it starts up while the caller sets up

    def note(self, text: str) -> None:
        if text not in self.notes:
            self.notes.append(text)

    def events(self) -> Iterator[tuple[float, int, object]]:
        """``(t_pupil_s, kind, item)`` in time order: ``WORLD`` → WorldFrame, ``OPENNESS`` → OpennessSample,
        ``GAZE`` → gaze datum (dict)."""
        ahead = self._ahead
        streams = []
        decoder, self._decoder = self._decoder, None
        if decoder is None:
            decoder = self._decoding_process()
        if decoder is not None:  # world frames and eye openness, in time order
            streams.append(decoder.events())
        elif self.world is not None:
            streams.append(ahead(self._world_events, _PREFETCH_FRAMES))
        if self.gaze is not None:
            streams.append(self._gaze_events())
        if self.openness_recorded is not None:
            streams.append(self._recorded_openness_events())
        for eye_id in sorted(self.eye_videos) if decoder is None else ():
            streams.append(ahead(lambda e=eye_id: self._openness_events(e), 64))
        counter = iter(range(1 << 62))
        # heapq.merge compares tuples: (time, kind, sequence) is unique, so items are never compared.
        keyed = ((((t, kind, next(counter)), item) for t, kind, item in stream) for stream in streams)
        for (t, kind, _), item in heapq.merge(*keyed, key=lambda pair: pair[0]):
            yield t, kind, item

    def _decoding_process(self) -> DecodeProcess | None:
        if self.decoding != "process" or (self.world is None and not self.eye_videos):
            return None
        spec = DecodeSpec(str(self.recording.path), world=self.world is not None,
                          frame_size=self.world.frame_size if self.world is not None else (0, 0),
                          eye_ids=tuple(sorted(self.eye_videos)), openness_params=self.openness_params,
                          max_depth_offset_s=self.max_depth_offset_s)
        try:
            return DecodeProcess(spec, note=self.note, timer=self.timer, intrinsics_for=self.world_intrinsics)
        except OSError as exc:  # e.g. no room in /dev/shm: decoding inline gives the same, only slower
            _log.warning("replay of %s: decoding inline, the decoding process could not start: %s",
                         self.recording.path, exc)
            self.decoding = "inline"
            return None

    def _world_events(self):
        world, depth, timer = self.world, self.depth, self.timer
        intrinsics = None
        depth_ok = depth is not None
        depth_frames = None
        tick = time.perf_counter()
        frames_without_depth = 0
        frames_without_time = 0
        try:
            # Gray is all the pipeline looks at (marker detection), and the decoder's luma is a third of a BGR
            # decode.
            for index, t, gray in world.gray_frames(threads=self.video_threads):
                tick = timer.add("world video decode", tick)
                if not np.isfinite(t):  # a damaged timestamps file: such a frame cannot be placed in time
                    frames_without_time += 1
                    continue
                if intrinsics is None:
                    intrinsics = self.world_intrinsics(gray.shape[1], gray.shape[0])
                    if intrinsics is None:
                        return
                    if depth_ok and depth.frame_size != (gray.shape[1], gray.shape[0]):
                        self.note(f"{depth.path.name}: frames of {depth.frame_size[0]}x{depth.frame_size[1]} are "
                                  f"not aligned to the {gray.shape[1]}x{gray.shape[0]} world video (aligning needs "
                                  f"the depth-to-colour extrinsics, which a recording does not hold): depth not used")
                        depth_ok = False
                    if depth_ok:
                        depth_frames = self._ahead(lambda start=index: self._depth_frames(start), _PREFETCH_FRAMES)
                    tick = time.perf_counter()
                depth_m = next(depth_frames, None) if depth_ok else None
                if depth_ok and depth_m is None:
                    frames_without_depth += 1
                yield t, WORLD, WorldFrame(t, gray, depth_m, intrinsics)
                tick = time.perf_counter()
        finally:
            if depth_frames is not None:
                depth_frames.close()
        if frames_without_time:
            self.note(f"world_timestamps.npy: {frames_without_time} world frames have no finite timestamp and were "
                      f"skipped")
        if frames_without_depth:
            self.note(f"{depth.path.name}: {frames_without_depth} world frames had no depth frame within "
                      f"{self.max_depth_offset_s * 1e3:.0f} ms (or it could not be decoded): no pose from depth "
                      f"and no gaze point in those frames")

    def _depth_frames(self, start: int):
        """The depth frame (or None) of every world frame with a finite timestamp from ``start`` on, in order: on a
        thread of its own, the depth PNGs decode while the world video does (both release the GIL)."""
        timer, buffer = self.timer, self.depth_buffer
        for t in self.world.timestamps[start:]:
            if np.isfinite(t):
                tick = time.perf_counter()
                out = None if buffer is None else buffer(float(t))
                if buffer is not None:
                    tick = timer.add("waiting for a free frame slot", tick)
                depth_m = self._depth_for(float(t), out)
                timer.add("depth decode", tick)
                yield depth_m

    def _ahead(self, make_iterator, size):
        return make_iterator() if self.decoding == "inline" else _prefetched(make_iterator, size)

    def world_intrinsics(self, width: int, height: int):
        """The world camera model for frames of ``width`` x ``height``, or None (noted)."""
        try:
            return self.recording.camera_intrinsics("world", width, height)
        except (RecordingError, DecodeError, OSError) as exc:
            self.note(f"world.intrinsics: {exc} — world frames cannot be used without the camera model: no headset "
                      f"pose, no gaze point, no goals")
            return None

    def _depth_for(self, t: float, out: np.ndarray | None = None):
        index = self.depth.nearest(t)
        if index < 0 or abs(float(self.depth.timestamps[index]) - t) > self.max_depth_offset_s:
            return None
        try:
            return self.depth.depth_m(index, out=out)
        except DecodeError as exc:
            self.note(f"{self.depth.path.name}: {exc} (such frames replay without depth)")
            return None

    def _gaze_events(self):
        reader, timer = self.gaze, self.timer
        undecodable = 0
        for i in _time_order(reader.timestamps):
            tick = time.perf_counter()
            try:
                datum = reader[int(i)]
            except DecodeError:
                undecodable += 1
                continue
            timer.add("gaze read", tick)
            yield float(reader.timestamps[i]), GAZE, datum
        if undecodable:
            self.note(f"{reader.path.name}: {undecodable} datums could not be decoded and were skipped")

    def _recorded_openness_events(self):
        reader = self.openness_recorded
        bad = 0
        for i in _time_order(reader.timestamps):
            try:
                sample = datums.openness_from_datum(reader[int(i)])
            except DecodeError:
                sample = None
            if not sample:
                bad += 1
                continue
            yield sample.t_pupil_s, OPENNESS, sample
        if bad:
            self.note(f"{reader.path.name}: {bad} samples were not valid eye-openness samples and were skipped")

    def _openness_events(self, eye_id: int):
        video, timer = self.eye_videos[eye_id], self.timer
        tick = time.perf_counter()
        reader, indices = self.pupil_records[eye_id]
        decoded = _decoded(reader, indices)
        if not decoded:
            self.note(f"pupil.pldata: none of the {len(indices)} pupil datums of eye {eye_id} can be decoded — "
                      f"eye{eye_id}.mp4 cannot be measured, no openness for eye {eye_id}")
            return
        pupil, last_reason = [], "could not be decoded"
        for datum in decoded:
            sample = pupil_sample_from_pupil(datum)
            if sample and sample.eye_id == eye_id:
                pupil.append(datum)
            else:
                last_reason = sample.reason if not sample else f"its id is {sample.eye_id}, its topic eye {eye_id}"
        if len(pupil) < len(indices):
            self.note(f"pupil.pldata: {len(indices) - len(pupil)} of the {len(indices)} pupil datums of eye {eye_id} "
                      f"gave no openness sample (last: {last_reason}); eye{eye_id}.mp4 frames without a usable "
                      f"datum count as 'pupil not detected'")
        frames_without_time = 0

        def frames():
            nonlocal frames_without_time
            for _, t, image in video.gray_frames(threads=self.video_threads):
                if np.isfinite(t):
                    yield t, image
                else:  # a damaged timestamps file: such a frame cannot be placed in time
                    frames_without_time += 1

        for sample in openness_from_eye_frames(frames(), pupil, eye_id=eye_id, params=self.openness_params):
            timer.add(f"eye{eye_id} video + openness", tick)
            if sample:
                yield sample.t_pupil_s, OPENNESS, sample
            tick = time.perf_counter()
        if frames_without_time:
            self.note(f"eye{eye_id}_timestamps.npy: {frames_without_time} eye{eye_id} frames have no finite timestamp "
                      f"and were skipped")

    def close(self) -> None:
        if self._decoder is not None:
            self._decoder.close()
            self._decoder = None
        for closer in self._closers:
            closer()
        self._closers.clear()


def _time_order(timestamps) -> np.ndarray:
    """Indices of the finite timestamps in time order (stable: equal stamps keep their recorded order)."""
    timestamps = np.asarray(timestamps, dtype=np.float64)
    order = np.argsort(timestamps, kind="stable")
    return order[np.isfinite(timestamps[order])]


def open_inputs(recording, *, openness: str = "auto", openness_params: OpennessParams = OpennessParams(),
                max_depth_offset_s: float = 0.02, decoding: str = "process") -> ReplayInputs:
    """Open what the pipeline can use from ``recording`` (a path or :class:`PupilRecording`).

    Parameters
    ----------
    openness : {"auto", "video", "recorded"}
        Where eye openness comes from: ``"auto"`` takes the recorded stream if there is one, else the eye videos.
    openness_params : OpennessParams
        For computing openness from eye video (the blink profile's).
    max_depth_offset_s : float
        A world frame takes the nearest depth frame only if it is at most this far away in time.
    decoding : {"process", "threads", "inline"}
        Where video, depth and eye video decode: in a child process a few frames ahead (inline if it cannot start),
        on background threads, or on the caller's thread. The events are the same either way.

    Raises
    ------
    NotARecordingError
        ``recording`` is not a recording folder.
    ValueError
        ``openness`` or ``decoding`` is not one of the above.
    """
    if decoding not in DECODING:
        raise ValueError(f"decoding must be one of {', '.join(map(repr, DECODING))}, got {decoding!r}")
    rec = recording if isinstance(recording, PupilRecording) else PupilRecording(recording)
    inputs = ReplayInputs(rec, openness_params=openness_params, max_depth_offset_s=float(max_depth_offset_s),
                          decoding=decoding)
    for problem in rec.problems:
        if problem.file.split(".")[0].split("_timestamps")[0] in ("world", "gaze", "pupil", "depth", "eye0", "eye1"):
            inputs.note(str(problem))
    _open_world(inputs)
    _open_gaze(inputs)
    _open_openness(inputs, openness)
    inputs._decoder = inputs._decoding_process()
    return inputs


def open_for_decoding(recording, *, world: bool, eye_ids, openness_params: OpennessParams,
                      max_depth_offset_s: float) -> ReplayInputs:
    """The parts a decoding process decodes, opened for decoding on its one thread: the world video and depth
    (``world``) and the eye videos ``eye_ids`` with their pupil datums. The child of
    :class:`~pupil_plugin.replay_decoder.DecodeProcess` runs this; its ``events()`` are the world frames and eye
    openness of :func:`open_inputs`'s."""
    inputs = ReplayInputs(PupilRecording(recording), openness_params=openness_params,
                          max_depth_offset_s=float(max_depth_offset_s), decoding="inline", video_threads=False)
    if world:
        _open_world(inputs)
    if eye_ids:
        _open_openness(inputs, "video")
        for eye_id in set(inputs.eye_videos) - set(eye_ids):
            del inputs.eye_videos[eye_id]
    return inputs


def _open_part(inputs: ReplayInputs, file_name: str, opener, consequence: str):
    try:
        part = opener()
    except (RecordingError, DecodeError, OSError, RuntimeError) as exc:
        inputs.note(f"{file_name}: cannot be read ({exc}) — {consequence}")
        return None
    if hasattr(part, "close"):
        inputs._closers.append(part.close)
    for damage in part.damage:  # a byte offset: the file is cut off or garbled from there on
        inputs.note(f"{damage} (what it holds up to there is used)" if damage.byte_offset is not None else str(damage))
    return part


def _open_world(inputs: ReplayInputs) -> None:
    rec = inputs.recording
    no_world = "no world frames: no headset pose, no gaze point, no goals (eye events still run)"
    if "world" not in rec.videos:
        inputs.note(f"world.mp4: missing — {no_world}")
    else:
        inputs.world = _open_part(inputs, rec.videos["world"].name, lambda: rec.video("world"), no_world)
    no_depth = ("no depth: the headset pose comes from the marker corners alone (PnP), and with no gaze point on a "
                "surface there are no goals in either mode (closest-marker selection needs the 3D gaze point too)")
    if not rec.has_depth:
        inputs.note(f"depth.pldata: missing — {no_depth}")
    else:
        inputs.depth = _open_part(inputs, "depth.pldata", rec.depth, no_depth)
        if inputs.depth is not None and inputs.depth.frame_size is None:  # 0 bytes, or garbage from the start
            inputs.note(f"depth.pldata: holds no readable depth frame — {no_depth}")
            inputs.depth = None


def _open_gaze(inputs: ReplayInputs) -> None:
    rec = inputs.recording
    no_gaze = "no gaze: no eye status, no fixation, no gaze point, no goals"
    if "gaze" not in rec.streams:
        inputs.note(f"gaze.pldata: missing — {no_gaze}")
        return
    inputs.gaze = _open_part(inputs, "gaze.pldata", lambda: rec.pldata("gaze"), no_gaze)


def _open_openness(inputs: ReplayInputs, source: str) -> None:
    rec = inputs.recording
    if source not in ("auto", "video", "recorded"):
        raise ValueError(f"openness must be 'auto', 'video' or 'recorded', got {source!r}")
    no_blinks = "no blinks, so no commands and no goals"
    recorded = f"{RECORDED_OPENNESS_STREAM}.pldata"
    if source in ("auto", "recorded") and RECORDED_OPENNESS_STREAM in rec.streams:
        inputs.openness_recorded = _open_part(inputs, recorded, lambda: rec.pldata(RECORDED_OPENNESS_STREAM),
                                              no_blinks)
        if inputs.openness_recorded is not None or source == "recorded":
            return
    elif source == "recorded":
        inputs.note(f"{recorded}: missing — {no_blinks} (openness = 'recorded' was asked for)")
        return
    eyes = [e for e in (0, 1) if f"eye{e}" in rec.videos]
    if not eyes:
        inputs.note(f"eye0.mp4 / eye1.mp4: missing, and no recorded eye openness ({recorded}) — {no_blinks}")
        return
    if "pupil" not in rec.streams:
        inputs.note(f"pupil.pldata: missing — the eye videos cannot be measured without the 2D pupil centres: "
                    f"{no_blinks}")
        return
    pupil = _open_part(inputs, "pupil.pldata", lambda: rec.pldata("pupil"), no_blinks)
    if pupil is None:
        return
    for eye_id in eyes:
        video = _open_part(inputs, rec.videos[f"eye{eye_id}"].name, lambda e=eye_id: rec.video(f"eye{e}"),
                           f"no openness for eye {eye_id}")
        if video is None:
            continue
        indices = _pupil_indices(pupil, eye_id)
        if not indices:
            inputs.note(f"pupil.pldata: no pupil datum of eye {eye_id} — eye{eye_id}.mp4 cannot be measured, no "
                        f"openness for eye {eye_id}")
            continue
        inputs.eye_videos[eye_id] = video
        inputs.pupil_records[eye_id] = (pupil, indices)
    if not inputs.eye_videos:
        inputs.note(f"no eye video could be measured — {no_blinks}")


def _pupil_indices(reader, eye_id: int) -> list[int]:
    """The records of the eye's 2D pupil datums (its 3D ones if it has no 2D), by their topics: decoding them is
    left to where the eye video is decoded (7200 datums a minute, 0.15 s: not on the way to the first frame)."""
    prefix = f"pupil.{eye_id}."
    indices = [i for i, topic in enumerate(reader.topics) if topic.startswith(prefix)]
    return [i for i in indices if "2d" in reader.topics[i]] or indices


def _decoded(reader, indices) -> list[dict]:
    """The records ``indices`` of ``reader``, decoded; undecodable ones are skipped."""
    datums = []
    for i in indices:
        try:
            datums.append(reader[i])
        except DecodeError:
            continue
    return datums


def _prefetched(make_iterator: Callable[[], Iterator], size: int) -> Iterator:
    """Run ``make_iterator()`` on a daemon thread ``size`` items ahead; its exceptions re-raise here."""
    items: queue.Queue = queue.Queue(maxsize=size)
    stop = threading.Event()
    done = object()

    def put(item) -> bool:
        while not stop.is_set():
            try:
                items.put(item, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def work():
        try:
            for item in make_iterator():
                if not put((None, item)):
                    return
        except BaseException as exc:  # handed to the consumer, which raises it
            put((exc, None))
            return
        put((None, done))

    thread = threading.Thread(target=work, name="replay-prefetch", daemon=True)
    thread.start()
    try:
        while True:
            error, item = items.get()
            if error is not None:
                raise error
            if item is done:
                return
            yield item
    finally:
        stop.set()
        thread.join(timeout=5.0)


# --- running ----------------------------------------------------------------------------------------------------


class _Collector:
    """Gathers the pipeline's outputs, and the per-frame gaze point, in order."""

    def __init__(self, on_goal: Callable[[GoalPose], None] | None):
        self.on_goal = on_goal
        self.eye_statuses: list[EyeStatus] = []
        self.headset_poses: list[HeadsetPose] = []
        self.goals: list[GoalPose] = []
        self.refusals: list = []
        self.openness: list[OpennessSample] = []
        self.frames: list[tuple] = []

    def take(self, out: PipelineOutput) -> None:
        self.eye_statuses.extend(out.eye_statuses)
        self.headset_poses.extend(out.headset_poses)
        self.refusals.extend(out.refusals)
        for goal in out.goals:
            self.goals.append(goal)
            if self.on_goal is not None:
                self.on_goal(goal)

    def frame(self, t: float, out: PipelineOutput, status) -> None:
        point = normal = (math.nan,) * 3
        # gaze_reason is empty only when this very frame's gaze met a surface and its pose was valid.
        if status.gaze_reason == "" and status.gaze_point_world_m is not None and out.intersection:
            point = tuple(float(v) for v in status.gaze_point_world_m)
            normal = tuple(float(v) for v in out.T_world_camera[:3, :3] @ out.intersection.normal)
        self.frames.append((t, point, normal, status.pose_valid, status.markers_seen))


def feed(pipeline: Pipeline, events, *, on_output: Callable[[float | None, PipelineOutput], None],
         timer: StageTimes | None = None, progress: Callable[[float], None] | None = None) -> None:
    """Push time-ordered ``events`` into ``pipeline`` the way a Capture plugin does: ``process()`` after every
    world frame, ``process(flush=True)`` at the end.

    ``on_output(t_world_s, output)`` gets each output (``t_world_s`` is None for the final flush).
    """
    timer = timer or StageTimes()
    for t, kind, item in events:
        tick = time.perf_counter()
        if kind == WORLD:
            pipeline.add_world_frame(item)
            out = pipeline.process()
            timer.add("pipeline", tick)
            on_output(t, out)
            if progress is not None:
                progress(t)
        elif kind == GAZE:
            pipeline.add_gaze(item)
        else:
            pipeline.add_eye_openness(item)
    tick = time.perf_counter()
    out = pipeline.process(flush=True)
    timer.add("pipeline", tick, 0)
    on_output(None, out)


def run_replay(recording, config: ReplayConfig, *, on_goal: Callable[[GoalPose], None] | None = None,
               progress: Callable[[float, float], None] | None = None, decoding: str = "process") -> ReplayResult:
    """Replay ``recording`` (path or :class:`PupilRecording`) through a fresh pipeline.

    Parameters
    ----------
    config : ReplayConfig
    on_goal : callable(GoalPose), optional
        Called with every goal as soon as the pipeline decides it (e.g. ``GoalPublisher.submit``).
    progress : callable(done_s, total_s), optional
        Called after every world frame with the recording time replayed so far.
    decoding : {"process", "threads", "inline"}
        Where decoding runs (see :func:`open_inputs`); ``ReplayResult.decoding`` says where it ran.

    Raises
    ------
    NotARecordingError
        ``recording`` is not a recording folder. Everything else a recording can lack is a note in the result.
    """
    started = time.perf_counter()
    inputs = open_inputs(recording, openness=config.openness, openness_params=config.pipeline.profile.openness,
                         decoding=decoding)
    rec = inputs.recording
    info = rec.info
    pipeline = Pipeline(config.pipeline, tracker_id=config.tracker_id, unix_minus_pupil_s=info.unix_minus_pupil_s)
    _prepare(pipeline, inputs)
    collector = _Collector(on_goal)
    openness_seen: list[OpennessSample] = []

    def events():
        for event in inputs.events():
            if event[1] == OPENNESS:
                openness_seen.append(event[2])
            yield event

    def on_output(t_world, out):
        collector.take(out)
        if t_world is not None:
            collector.frame(t_world, out, pipeline.status)

    report = None if progress is None else (lambda t: progress(max(0.0, t - info.start_time_synced_s),
                                                              info.duration_s))
    switch_interval_s = sys.getswitchinterval()
    if inputs.decoding == "threads":  # the only mode with decoder threads in this process
        sys.setswitchinterval(_PREFETCH_SWITCH_INTERVAL_S)
    try:
        feed(pipeline, events(), on_output=on_output, timer=inputs.timer, progress=report)
    finally:
        sys.setswitchinterval(switch_interval_s)
        inputs.close()
    status = pipeline.status
    return ReplayResult(
        recording=rec.path, t_start_pupil_s=info.start_time_synced_s, duration_s=info.duration_s,
        unix_minus_pupil_s=info.unix_minus_pupil_s, eye_statuses=tuple(collector.eye_statuses),
        headset_poses=tuple(collector.headset_poses), goals=tuple(collector.goals),
        refusals=tuple(collector.refusals), openness=tuple(openness_seen),
        frames=FrameTrack.from_rows(collector.frames), notes=tuple(inputs.notes), timings=inputs.timer.as_dict(),
        wall_s=time.perf_counter() - started, world_frames=status.frames, gaze_samples=status.gaze_samples,
        invalid_inputs=status.invalid_inputs, last_invalid_input=status.last_invalid_input,
        decoding=inputs.decoding,
    )


def _prepare(pipeline: Pipeline, inputs: ReplayInputs) -> None:
    """The pipeline's first-frame work for the world camera, done while the decoders start (the video's header
    gives the frame size; a recording whose frames differ from it only loses the head start)."""
    if inputs.world is None or min(inputs.world.frame_size) <= 0:
        return
    tick = time.perf_counter()
    intrinsics = inputs.world_intrinsics(*inputs.world.frame_size)
    if intrinsics is not None:
        try:
            pipeline.prepare(intrinsics)
        except ValueError:  # the first frame reports it, as an invalid input
            pass
    inputs.timer.add("pipeline set-up for the camera", tick)


# --- outputs ----------------------------------------------------------------------------------------------------


def _datums(result: ReplayResult) -> dict[str, list[dict]]:
    return {
        datums.HEADSET_POSE_KEY: [datums.message_datum(p, p.t_pupil_s) for p in result.headset_poses],
        datums.EYE_STATUS_KEY: [datums.message_datum(s, s.t_pupil_s) for s in result.eye_statuses],
        datums.GOAL_KEY: [datums.message_datum(g, result.goal_t_pupil_s(g)) for g in result.goals],
        datums.REFUSAL_KEY: [datums.refusal_datum(r.reason, r.t_pupil_s, source="pipeline") for r in result.refusals],
        RECORDED_OPENNESS_STREAM: [datums.openness_event_datum(s) for s in result.openness],
    }


def _write_csv(path: Path, rows: list[dict]) -> Path:
    columns: list[str] = []
    for row in rows:
        columns += [k for k in row if k not in columns]
    with path.open("w", newline="", encoding="utf-8") as f:
        writer = csv.DictWriter(f, fieldnames=columns or ["timestamp"])
        writer.writeheader()
        for row in rows:
            writer.writerow({k: (";".join(map(repr, v)) if isinstance(v, list) else v) for k, v in row.items()})
    return path


def write_outputs(result: ReplayResult, out_dir) -> dict[str, Path]:
    """Write the replay's outputs into ``out_dir`` (created; our files must not exist there yet).

    Per stream of :data:`OUTPUT_STREAMS`: ``<stream>.pldata`` + ``<stream>_timestamps.npy`` in Pupil's exact format
    (copy them into the recording folder for a Player plugin to load), and ``<stream>.csv``. Also
    ``gazerobot_gaze_point.csv`` (the per-frame gaze point, world frame) and ``replay_summary.json`` (notes,
    counts, timings).

    Returns
    -------
    dict
        File name → path of everything written.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written: dict[str, Path] = {}
    for stream, datums in _datums(result).items():
        with PldataWriter(out, stream) as writer:
            writer.extend(datums)
        written[writer.path.name] = writer.path
        written[writer.timestamps_path.name] = writer.timestamps_path
        csv_path = _write_csv(out / f"{stream}.csv", [{k: v for k, v in d.items() if k != "topic"} for d in datums])
        written[csv_path.name] = csv_path
    f = result.frames
    rows = [{"timestamp": float(t), "pose_valid": bool(v), "markers_seen": int(n),
             "x_m": p[0], "y_m": p[1], "z_m": p[2], "normal_x": q[0], "normal_y": q[1], "normal_z": q[2]}
            for t, p, q, v, n in zip(f.t_pupil_s, f.gaze_point_world_m.tolist(), f.gaze_normal_world.tolist(),
                                     f.pose_valid, f.markers_seen)]
    path = _write_csv(out / "gazerobot_gaze_point.csv", rows)
    written[path.name] = path
    path = out / "replay_summary.json"
    path.write_text(json.dumps(summary_dict(result), indent=2) + "\n", encoding="utf-8")
    written[path.name] = path
    return written


def summary_dict(result: ReplayResult) -> dict:
    """JSON-able counts, notes and timings of a replay."""
    return {
        "recording": str(result.recording), "duration_s": result.duration_s, "wall_s": result.wall_s,
        "realtime_factor": result.realtime_factor, "world_frames": result.world_frames,
        "gaze_samples": result.gaze_samples, "openness_samples": len(result.openness),
        "headset_poses": len(result.headset_poses),
        "valid_headset_poses": sum(p.valid for p in result.headset_poses),
        "goals": [{"sequence": g.sequence, "t_pupil_s": result.goal_t_pupil_s(g), "target_id": g.target_id,
                   "method": g.method.value, "position_m": list(g.position_m),
                   "orientation_wxyz": list(g.orientation_wxyz), "quality": g.quality} for g in result.goals],
        "refusals": [{"t_pupil_s": r.t_pupil_s, "reason": r.reason} for r in result.refusals],
        "invalid_inputs": result.invalid_inputs, "last_invalid_input": result.last_invalid_input,
        "decoding": result.decoding, "notes": list(result.notes), "timings": result.timings,
    }
