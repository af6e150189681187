"""Pupil Player plugin "Gaze Robot Control (Player)": the Capture plugin's logic over a recording.

The same class body as the Capture plugin (:class:`~pupil_plugin.capture_plugin.Gaze_Robot_Control`) with
Player's inputs:

- the world frame is ``events["frame"]`` (Player's ``File_Source``); Player hands the same frame again while
  paused, so the pipeline is fed only when the frame index changes. Playback faster than 1x (or a slow loop
  iteration) skips frames: that is a gap in the world frames, and the gaze of the skipped frames' windows is read
  from ``g_pool.gaze_positions`` so the fixation and blink state carries on. Only a seek — a jump backwards or
  more than ``SEEK_GAP_S`` of recording time forwards — restarts the pipeline (the replay's pipeline would not
  see time run backwards either), fed ``PREROLL_S`` of openness and gaze before the new frame;
- it runs at ``order`` 0.3, before Player's plugins that draw into the world image (the eye video overlay and
  the offline fixation detector at 0.5, ``vis_*`` at 0.8-0.9), so it sees the recorded image;
- depth is read from the recording's ``depth.pldata`` (``DepthReader.nearest`` the frame's time, within half a
  frame interval) and also put into ``events["depth_frame"]`` for other plugins;
- ``events["gaze"]`` is Player's numpy array of ``Serialized_Dict`` for the frame's window (not a list of dicts),
  made plain before the pipeline sees it;
- eye openness comes from the recorded ``gazerobot_eye_openness.pldata`` (what the eye plugin measured live),
  the samples between the previous frame and this one; without it no blink can be detected, and the menu says so
  (``gaze-robot replay`` can compute openness from the eye videos);
- Unix time of the recording from ``info.player.json`` (``g_pool.get_timestamp()`` is 0.0 in Player);
- the pipeline always runs inside the loop and releases each frame at once (Player's inputs up to the frame
  are complete, nothing arrives late): every frame is processed in its own iteration, a paused one too;
- it publishes over Zenoh only when robot control is switched on, exactly like the Capture plugin.
"""

from __future__ import annotations

import logging
import math

import numpy as np

from pupil_plugin.capture_plugin import Gaze_Robot_Control
from pupil_plugin.pupil_datums import OPENNESS_KEY, openness_from_datum

__all__ = ["Gaze_Robot_Player", "RecordedDepthFrame", "SEEK_GAP_S", "PREROLL_S"]

logger = logging.getLogger(__name__)

SEEK_GAP_S = 1.0  #: a forward jump longer than this (recording time) is a seek, not skipped frames
PREROLL_S = 0.5  #: openness and gaze fed before the first frame after a (re)start: blinks need the history


class RecordedDepthFrame:
    """``events["depth_frame"]`` from the recording: ``timestamp``, ``index``, ``depth_m`` (as the source's)."""

    def __init__(self, timestamp: float, index: int, depth_m: np.ndarray, depth_unit_m: float):
        self.timestamp, self.index, self.depth_m, self.depth_unit_m = timestamp, index, depth_m, depth_unit_m


class Gaze_Robot_Player(Gaze_Robot_Control):
    """The Player variant (module docstring)."""

    app_name = "player"
    subscribes_openness = False
    frame_hold_s = 0.0
    # After the sources and producers (File_Source 0.0, pupil 0.01, gaze 0.02) and before the plugins that draw
    # into frame.img (eye and video overlays, offline fixations: 0.5; vis_*: 0.8-0.9), which would hide markers.
    order = 0.3

    @classmethod
    def parse_pretty_class_name(cls) -> str:
        return "Gaze Robot Control (Player)"

    def __init__(self, g_pool, **settings):
        self._depth = self._openness = None
        self._offset_s = 0.0
        self._recording_notes: list[str] = []
        self._last_index: int | None = None
        self._last_t = -math.inf
        self._gaze_fed_until = -math.inf  # end of the recording-time window whose gaze the pipeline has
        self._open_recording(g_pool)
        super().__init__(g_pool, **settings)

    def _open_recording(self, g_pool) -> None:
        from pupil_plugin.recording import DepthReader, PldataReader, read_info

        rec_dir = getattr(g_pool, "rec_dir", None)
        try:
            info = read_info(rec_dir)
            self._offset_s = info.start_time_system_s - info.start_time_synced_s
        except Exception as exc:
            self._recording_notes.append(f"info.player.json unreadable ({exc}): Unix times are Pupil times")
        try:
            self._depth = DepthReader(rec_dir)
        except FileNotFoundError:
            self._recording_notes.append("no depth.pldata in this recording: PnP only, no gaze intersection")
        except Exception as exc:
            self._recording_notes.append(f"depth.pldata unusable: {exc}")
        try:
            self._openness = PldataReader(rec_dir, OPENNESS_KEY)
        except FileNotFoundError:
            self._recording_notes.append(f"no {OPENNESS_KEY}.pldata: blinks cannot be detected in Player "
                                         "(gaze-robot replay measures them from the eye videos)")
        except Exception as exc:
            self._recording_notes.append(f"{OPENNESS_KEY}.pldata unusable: {exc}")

    def _unix_minus_pupil_s(self) -> float:
        return self._offset_s

    def _standing_warnings(self) -> list[str]:
        return super()._standing_warnings() + self._recording_notes

    def _threaded(self) -> bool:
        return False

    def _recent_events(self, events) -> None:
        frame = events.get("frame")
        index = getattr(frame, "index", None)
        if frame is not None and self._needs_rebuild:
            self._last_index = None  # a settings change: start over at this frame, paused or not
        if frame is None or index == self._last_index:
            self._collect_only(events)  # paused: the same frame again
            return
        t = getattr(frame, "timestamp", math.nan)
        if self._needs_rebuild or self._is_seek(index, t):
            # Rebuilt before anything is fed: the pre-roll must reach the pipeline that processes this frame.
            self._rebuild()
            self._last_t = self._gaze_fed_until = -math.inf
        depth = self._recorded_depth(t, index)
        if depth is not None:
            events["depth_frame"] = depth
        self._feed_skipped_gaze(t, index)
        self._feed_openness(t)
        self._last_index, self._last_t = index, t
        super()._recent_events(events)

    def _is_seek(self, index, t) -> bool:
        if self._last_index is None:
            return False
        if index < self._last_index or t < self._last_t:
            return True
        return t - self._last_t > SEEK_GAP_S

    def _feed_skipped_gaze(self, t, index) -> None:
        """Gaze recorded between what was fed and this frame's window (Player's ``events["gaze"]`` holds only the
        frame's own window): the skipped frames' windows, or the pre-roll after a (re)start."""
        window = _enclosing_window(getattr(self.g_pool, "timestamps", None), index)
        if window is not None:
            start = self._gaze_fed_until if math.isfinite(self._gaze_fed_until) else t - PREROLL_S
            gaze_positions = getattr(self.g_pool, "gaze_positions", None)
            if gaze_positions is not None and window[0] > start:
                self._read_gaze(gaze_positions.by_ts_window((start, window[0])))
            self._gaze_fed_until = window[1]

    def _collect_only(self, events) -> None:
        reduced = {k: v for k, v in events.items() if k not in ("frame", "gaze", "pupil")}
        super()._recent_events(reduced)
        for key, value in reduced.items():
            if key not in events:
                events[key] = value

    def _recorded_depth(self, t, index):
        if self._depth is None or not isinstance(t, (int, float)) or not math.isfinite(t):
            return None
        i = self._depth.nearest(float(t))
        if i < 0:
            return None
        timestamps = self._depth.timestamps
        interval = float(np.median(np.diff(timestamps))) if len(timestamps) > 1 else math.inf
        if abs(float(timestamps[i]) - t) > 0.5 * interval:
            self._frame_note = f"no depth frame within half a frame of {t:.3f} s"
            return None
        try:
            # The pipeline pairs depth with the frame by time: stamp it with the frame's own time.
            return RecordedDepthFrame(float(t), index, self._depth.depth_m(i), self._depth.depth_unit_m)
        except Exception as exc:
            self._frame_note = f"depth frame {i} unreadable: {exc}"
            return None

    def _feed_openness(self, t) -> None:
        if self._openness is None or self._runner is None or not isinstance(t, (int, float)):
            return
        start = self._last_t if math.isfinite(self._last_t) else t - PREROLL_S
        for datum in self._openness.between(start + 1e-9, t + 1e-9):  # (previous frame, this frame]
            sample = openness_from_datum(datum)
            if sample:
                self._runner.add_eye_openness(sample)

    def _shutdown(self) -> None:
        super()._shutdown()
        for reader in (self._depth, self._openness):
            if reader is not None:
                reader.close()


def _enclosing_window(timestamps, index) -> tuple[float, float] | None:
    """Player's window of frame ``index`` (``player_methods.enclosing_window``: half-way to each neighbour), or
    None when the world timestamps do not cover it."""
    try:
        if timestamps is None or not 0 <= index < len(timestamps):
            return None
        now = float(timestamps[index])
        before = float(timestamps[index - 1]) if index > 0 else -math.inf
        after = float(timestamps[index + 1]) if index < len(timestamps) - 1 else math.inf
    except (TypeError, ValueError, IndexError):
        return None
    return (now + before) / 2.0, (after + now) / 2.0
