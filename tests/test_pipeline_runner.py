"""The pipeline runner: frames held until the eye streams catch up, stale frames dropped by the worker, faults kept."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from pupil_plugin.core.camera import CameraIntrinsics
from pupil_plugin.core.eye_openness import OpennessSample
from pupil_plugin.core.pipeline import PipelineOutput, PipelineStatus, WorldFrame
from pupil_plugin.pipeline_runner import PipelineRunner

INTRINSICS = CameraIntrinsics.from_fov(64, 48, 60.0)


class Recorder:
    """A stand-in pipeline that records the order in which it was fed."""

    def __init__(self, delay_s: float = 0.0, fail: threading.Event | None = None):
        self.calls: list[tuple[str, float]] = []
        self.status = PipelineStatus()
        self.delay_s, self.fail = delay_s, fail or threading.Event()

    def add_gaze(self, datum):
        self.calls.append(("gaze", datum["timestamp"]))

    def add_eye_openness(self, sample):
        self.calls.append(("openness", sample.t_pupil_s))

    def add_world_frame(self, frame):
        self.calls.append(("world", frame.t_pupil_s))

    def process(self):
        if self.fail.is_set():
            raise RuntimeError("boom")
        time.sleep(self.delay_s)
        return PipelineOutput()


def frame(t):
    return WorldFrame(t, np.zeros((48, 64, 3), np.uint8), None, INTRINSICS)


def openness(t, eye=0):
    return OpennessSample(t, eye, 1.0, False, 0.1, 0.0, 0.0, 0.1, (1.0, 1.0), False)


def worlds(pipeline):
    return [t for kind, t in pipeline.calls if kind == "world"]


def test_a_frame_waits_for_every_live_eye_stream():
    p = Recorder()
    runner = PipelineRunner(p, threaded=False, hold_s=0.5)
    runner.add_gaze({"timestamp": 0.9})
    runner.add_eye_openness(openness(0.95))
    runner.add_world_frame(frame(1.0))
    runner.poll()
    assert worlds(p) == [] and runner.held_frames == 1
    runner.add_gaze({"timestamp": 1.01})
    runner.poll()
    assert worlds(p) == []  # the openness stream is still behind
    runner.add_eye_openness(openness(1.02))
    runner.poll()
    assert worlds(p) == [1.0]
    assert p.calls.index(("world", 1.0)) > p.calls.index(("openness", 0.95))


def test_silent_streams_are_not_waited_for_and_hold_s_bounds_the_wait():
    p = Recorder()
    runner = PipelineRunner(p, threaded=False, hold_s=0.1)
    runner.add_eye_openness(openness(0.0, eye=1))  # eye1 fell silent long ago
    runner.add_gaze({"timestamp": 2.05})
    runner.add_world_frame(frame(2.0))
    runner.poll()
    assert worlds(p) == [2.0]
    runner.add_world_frame(frame(2.1))  # gaze stalls at 2.05
    runner.add_world_frame(frame(2.15))
    runner.poll()
    assert worlds(p) == [2.0]
    runner.add_world_frame(frame(2.3))
    runner.poll()
    assert worlds(p) == [2.0, 2.1, 2.15]  # 2.3 is hold_s younger than both
    runner.flush()
    runner.poll()
    assert worlds(p) == [2.0, 2.1, 2.15, 2.3]


def test_the_worker_drops_stale_frames_but_never_eye_samples():
    p = Recorder(delay_s=0.03)
    runner = PipelineRunner(p, threaded=True, hold_s=0.0)
    for i in range(30):
        runner.add_gaze({"timestamp": i / 30 + 0.001})
        runner.add_world_frame(frame(i / 30))
    dropped = []
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline:
        out = runner.poll()
        dropped += out.dropped_frame_times_s
        if worlds(p) and worlds(p)[-1] == pytest.approx(29 / 30):
            break
        time.sleep(0.01)
    runner.close()
    assert len([c for c in p.calls if c[0] == "gaze"]) == 30
    assert dropped and len(worlds(p)) + len(dropped) == 30
    assert worlds(p) == sorted(worlds(p)) and not set(worlds(p)) & set(dropped)


def test_while_the_worker_is_busy_at_most_one_frame_waits():
    # A stalled step must not keep every camera frame (megabytes each) until the worker gets back.
    release = threading.Event()

    class Stalling(Recorder):
        def process(self):
            release.wait(10)
            return PipelineOutput()

    p = Stalling()
    runner = PipelineRunner(p, threaded=True, hold_s=0.0)
    runner.add_world_frame(frame(0.0))
    deadline = time.monotonic() + 10
    while not worlds(p) and time.monotonic() < deadline:  # the worker is inside the first step
        time.sleep(0.005)
    for i in range(1, 40):
        runner.add_gaze({"timestamp": i / 30 + 0.001})
        runner.add_world_frame(frame(i / 30))
        assert sum(kind == "world" for kind, _ in runner._inbox) <= 1
    dropped = list(runner.poll().dropped_frame_times_s)
    release.set()
    while worlds(p)[-1:] != [39 / 30] and time.monotonic() < deadline:
        time.sleep(0.005)
    runner.close()
    assert worlds(p) == [0.0, 39 / 30] and dropped == [i / 30 for i in range(1, 39)]
    assert [t for kind, t in p.calls if kind == "gaze"] == [i / 30 + 0.001 for i in range(1, 40)]  # every one


def test_one_failing_input_costs_only_itself():
    class FailsOnOneFrame(Recorder):
        def add_world_frame(self, frame):
            if frame.t_pupil_s == 1.0:
                raise RuntimeError("bad frame")
            super().add_world_frame(frame)

    p = FailsOnOneFrame()
    runner = PipelineRunner(p, threaded=False, hold_s=0.0)
    runner.add_world_frame(frame(1.0))
    runner.add_gaze({"timestamp": 1.01})
    runner.add_world_frame(frame(1.1))  # one batch: the bad frame, the gaze after it, the next frame
    out = runner.poll()
    assert out.faults == 1 and "bad frame" in out.fault
    assert p.calls == [("gaze", 1.01), ("world", 1.1)] and len(out.outputs) == 1


def test_a_pipeline_exception_is_reported_and_the_next_input_processed():
    fail = threading.Event()
    fail.set()
    p = Recorder(fail=fail)
    runner = PipelineRunner(p, threaded=False, hold_s=0.0)
    runner.add_world_frame(frame(1.0))
    out = runner.poll()
    assert out.faults == 1 and "boom" in out.fault and "RuntimeError" in runner.fault_trace
    fail.clear()
    runner.add_world_frame(frame(1.1))
    out = runner.poll()
    assert len(out.outputs) == 1 and out.faults == 1


def test_invalid_inputs_go_to_the_pipeline_and_closing_is_idempotent():
    p = Recorder()
    runner = PipelineRunner(p, threaded=True)
    runner.close()
    runner.close()
    runner.add_world_frame(frame(1.0))  # after close: ignored
    assert runner.poll().outputs == ()
    with pytest.raises(ValueError, match="hold_s"):
        PipelineRunner(Recorder(), threaded=False, hold_s=-1)
