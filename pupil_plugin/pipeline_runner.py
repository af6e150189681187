"""Feeding the one pipeline from a live host (Pupil Capture) without blocking it and without reordering data.

Two things differ between Capture and a replay of the same recording:

1. **Arrival order.** Capture's world plugin gets gaze and eye openness from the eye processes tens of
   milliseconds late, so a world frame can arrive before the eye samples that precede it. The pipeline
   settles its inputs up to the newest world frame, so a frame handed over too early would settle ahead of those
   samples and the result would depend on timing. The runner therefore **holds** each world frame until every live
   eye stream (gaze, openness of each eye) has delivered a sample at or after the frame's time, or until a newer
   frame is ``hold_s`` younger (a stream that fell silent is not waited for). Fed in this order the pipeline sees
   what a replay sees.
2. **Cost.** Localisation takes tens of milliseconds per 1280×720 frame. With ``threaded=True`` the pipeline runs
   on a worker thread; when it falls behind, world frames waiting for it are dropped except the newest (eye samples
   are never dropped: blinks and fixations need every one). ``dropped_frame_times_s`` says which, so a replay can
   leave out the same frames; with ``threaded=False`` every frame is processed at once and none is dropped.

A bug inside the pipeline (an exception) is caught, counted and reported in ``RunnerOutput.fault``; the host keeps
running. Pure module: threads and the pipeline.
"""

from __future__ import annotations

import math
import threading
import traceback
from collections import deque
from dataclasses import dataclass

from pupil_plugin.core.eye_openness import OpennessSample
from pupil_plugin.core.pipeline import Pipeline, PipelineOutput, PipelineStatus, WorldFrame

__all__ = ["RunnerOutput", "PipelineRunner"]

_STREAM_SILENT_S = 1.0  # an eye stream without a sample for this long (data time) is no longer waited for
_GAZE, _OPENNESS, _WORLD = "gaze", "openness", "world"


@dataclass(frozen=True)
class RunnerOutput:
    """What :meth:`PipelineRunner.poll` collected since the previous call."""

    outputs: tuple[PipelineOutput, ...]
    status: PipelineStatus
    dropped_frame_times_s: tuple[float, ...] = ()
    faults: int = 0  #: exceptions caught inside the pipeline so far
    fault: str = ""  #: the latest one, "" when none


class PipelineRunner:
    """Feeds a :class:`Pipeline` from a host thread; see the module docstring.

    Parameters
    ----------
    pipeline : Pipeline
        Owned by the runner from now on (only the runner's thread touches it).
    threaded : bool
        Run the pipeline on a worker thread (drops stale world frames) or inside ``poll()``.
    hold_s : float
        Longest a world frame waits for the eye streams, measured in frame time.
    """

    def __init__(self, pipeline: Pipeline, *, threaded: bool, hold_s: float = 0.1):
        if not (isinstance(hold_s, (int, float)) and math.isfinite(hold_s) and hold_s >= 0):
            raise ValueError(f"hold_s must be a non-negative number, got {hold_s!r}")
        self.pipeline = pipeline
        self.threaded = bool(threaded)
        self.hold_s = float(hold_s)
        self._held: deque[WorldFrame] = deque()
        self._stream_t: dict[object, float] = {}
        self._newest_frame_t = -math.inf
        self._lock = threading.Condition()
        self._inbox: list[tuple[str, object]] = []
        self._outbox: list[PipelineOutput] = []
        self._dropped: list[float] = []
        self._status = pipeline.status
        self._faults = 0
        self._fault = ""
        self._fault_trace = ""
        self._closed = False
        self._worker: threading.Thread | None = None
        if self.threaded:
            self._worker = threading.Thread(target=self._work, name="gaze-robot-pipeline", daemon=True)
            self._worker.start()

    # --- host side --------------------------------------------------------------------------------

    def add_gaze(self, datum) -> None:
        t = _time_of(datum, "timestamp")
        if t is not None:
            self._stream_t[_GAZE] = max(self._stream_t.get(_GAZE, -math.inf), t)
        self._send(_GAZE, datum)
        self._release()

    def add_eye_openness(self, sample: OpennessSample) -> None:
        if isinstance(sample, OpennessSample) and math.isfinite(sample.t_pupil_s):
            key = (_OPENNESS, sample.eye_id)
            self._stream_t[key] = max(self._stream_t.get(key, -math.inf), sample.t_pupil_s)
        self._send(_OPENNESS, sample)
        self._release()

    def add_world_frame(self, frame: WorldFrame) -> None:
        t = getattr(frame, "t_pupil_s", None)
        if isinstance(t, (int, float)) and math.isfinite(t):
            self._newest_frame_t = max(self._newest_frame_t, float(t))
            self._held.append(frame)
            self._release()
        else:
            self._send(_WORLD, frame)  # the pipeline says why it is invalid

    def flush(self) -> None:
        """Release every held frame now (end of a recording, a settings change)."""
        while self._held:
            self._send(_WORLD, self._held.popleft())

    def poll(self) -> RunnerOutput:
        """What came out since the last call; inline mode processes everything released first. Never blocks
        longer than a lock hand-over (threaded) or one pipeline step per released frame (inline)."""
        if not self.threaded:
            self._run_batch(self._take_inbox())
        with self._lock:
            outputs, self._outbox = self._outbox, []
            dropped, self._dropped = self._dropped, []
            return RunnerOutput(tuple(outputs), self._status, tuple(dropped), self._faults, self._fault)

    def close(self, timeout_s: float = 2.0) -> None:
        """Stop the worker (idempotent); pending inputs are discarded."""
        with self._lock:
            self._closed = True
            self._inbox.clear()
            self._lock.notify_all()
        if self._worker is not None and self._worker is not threading.current_thread():
            self._worker.join(timeout_s)

    @property
    def held_frames(self) -> int:
        return len(self._held)

    # --- settling -----------------------------------------------------------------------------------

    def _release(self) -> None:
        while self._held:
            frame = self._held[0]
            t = frame.t_pupil_s
            live = [s for s in self._stream_t.values() if s >= t - _STREAM_SILENT_S]
            if not all(s >= t for s in live) and self._newest_frame_t - t < self.hold_s:
                return
            self._send(_WORLD, self._held.popleft())

    def _send(self, kind: str, item) -> None:
        with self._lock:
            if self._closed:
                return
            if kind == _WORLD and self.threaded:
                # The worker is behind: only the newest frame is worth its time, and a waiting frame holds
                # megabytes (colour and depth), so at most one waits. Eye inputs all stay.
                for index, (waiting_kind, waiting) in enumerate(self._inbox):
                    if waiting_kind == _WORLD:
                        self._dropped.append(getattr(waiting, "t_pupil_s", math.nan))
                        del self._inbox[index]
                        break
            self._inbox.append((kind, item))
            self._lock.notify_all()

    def _take_inbox(self) -> list[tuple[str, object]]:
        with self._lock:
            batch, self._inbox = self._inbox, []
            return batch

    # --- pipeline side ------------------------------------------------------------------------------

    def _work(self) -> None:
        while True:
            with self._lock:
                while not self._inbox and not self._closed:
                    self._lock.wait()
                if self._closed:
                    return
                batch, self._inbox = self._inbox, []  # holds one world frame at most (``_send``)
            self._run_batch(batch)

    def _run_batch(self, batch: list[tuple[str, object]]) -> None:
        if not batch:
            return
        # A pipeline bug must not take the host down, nor cost the rest of the batch: count it, say so, go on.
        for kind, item in batch:
            try:
                if kind == _GAZE:
                    self.pipeline.add_gaze(item)
                elif kind == _OPENNESS:
                    self.pipeline.add_eye_openness(item)
                else:
                    self.pipeline.add_world_frame(item)
            except Exception as exc:
                self._record_fault(exc)
        try:
            output = self.pipeline.process()
        except Exception as exc:
            self._record_fault(exc)
            return
        with self._lock:
            self._outbox.append(output)
            self._status = self.pipeline.status

    def _record_fault(self, exc: Exception) -> None:
        with self._lock:
            self._faults += 1
            self._fault = f"{type(exc).__name__}: {exc}"[:500]
            self._fault_trace = traceback.format_exc()

    @property
    def fault_trace(self) -> str:
        """Traceback of the latest caught exception, for the host's log."""
        return self._fault_trace


def _time_of(datum, key: str) -> float | None:
    try:
        value = datum.get(key)
    except (AttributeError, TypeError):
        return None
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        return None
    return float(value)
