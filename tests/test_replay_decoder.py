"""``pupil_plugin.replay_decoder``: the replay's decoding in a child process — the same events as decoding inline,
frames that stay intact however long a consumer keeps them, and a child that fails, dies or cannot start."""

from __future__ import annotations

import os
import signal

import numpy as np
import pytest

from pupil_plugin import replay_decoder
from pupil_plugin.core.eye_openness import OpennessParams
from pupil_plugin.recording import NotARecordingError, PupilRecording
from pupil_plugin.replay import GAZE, OPENNESS, WORLD, StageTimes, open_inputs, run_replay
from pupil_plugin.replay_decoder import DecodeProcess, DecodeSpec
from pupil_plugin.replay_config import ReplayConfig
from pupil_plugin.simulator.record import record_scenario
from pupil_plugin.simulator.scenarios import build_scenario

CONFIG = ReplayConfig.defaults(mode="gaze_intersection")


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    path = tmp_path_factory.mktemp("rec") / "gaze"
    # Long enough for one command (a double blink ends about 5.8 s in), at a size the test decodes in a second.
    record_scenario(build_scenario("gaze-intersection", seed=0, duration_s=7.0, world_size=(640, 360),
                                   world_fps=10.0), path)
    return path


def _events(recording, decoding):
    inputs = open_inputs(recording, decoding=decoding)
    try:
        return list(inputs.events()), list(inputs.notes), inputs.decoding
    finally:
        inputs.close()


def _same_event(a, b) -> bool:
    (ta, ka, ia), (tb, kb, ib) = a, b
    if (ta, ka) != (tb, kb):
        return False
    if ka != WORLD:
        return ia == ib
    same_depth = (ia.depth_m is None) == (ib.depth_m is None) and (
        ia.depth_m is None or np.array_equal(ia.depth_m, ib.depth_m))
    return np.array_equal(ia.bgr, ib.bgr) and same_depth and ia.intrinsics == ib.intrinsics


@pytest.fixture(scope="module")
def inline_events(recording):
    return _events(recording, "inline")


def test_kept_frames_equal_inline_decoding(recording, inline_events):
    # Keeping all 69 frames outlives the 6 slots: the first frames stay views the child never overwrites, the rest
    # arrive as copies.
    events, notes, decoding = _events(recording, "process")
    assert decoding == "process"
    assert len(events) == len(inline_events[0])
    assert sum(kind == WORLD for _, kind, _ in events) == 69  # 7 s at 10 FPS
    assert sum(kind == OPENNESS for _, kind, _ in events) > 600
    assert all(_same_event(a, b) for a, b in zip(events, inline_events[0]))
    assert notes == inline_events[1]


def test_frames_are_read_only(recording):
    inputs = open_inputs(recording)
    try:
        frame = next(item for _, kind, item in inputs.events() if kind == WORLD)
    finally:
        inputs.close()
    with pytest.raises(ValueError):
        frame.bgr[0, 0] = 1
    with pytest.raises(ValueError):
        frame.depth_m[0, 0] = 1.0


def test_the_replay_gives_the_same_results_wherever_it_decodes(recording):
    results = {mode: run_replay(recording, CONFIG, decoding=mode) for mode in ("process", "threads", "inline")}
    assert {mode: r.decoding for mode, r in results.items()} == {m: m for m in results}
    reference = results["inline"]
    assert len(reference.goals) == 1
    for result in results.values():
        assert result.goals == reference.goals and result.headset_poses == reference.headset_poses
        assert result.eye_statuses == reference.eye_statuses and result.openness == reference.openness
    # The child's stage times reach the parent's timer.
    assert {"world video decode", "depth decode", "eye0 video + openness", "decoding process start",
            "waiting for decoded frames"} <= set(results["process"].timings)


def test_frames_that_do_not_fit_a_slot_come_through_the_pipe(recording, inline_events):
    spec = _spec(recording, frame_size=(64, 48))
    inputs = open_inputs(recording, decoding="inline")
    try:
        process = DecodeProcess(spec, note=inputs.note, timer=inputs.timer, intrinsics_for=inputs.world_intrinsics)
        events = list(process.events())
    finally:
        inputs.close()
    expected = [e for e in inline_events[0] if e[1] != GAZE]  # the child has no gaze: the parent reads it
    assert len(events) == len(expected)
    assert all(_same_event(a, b) for a, b in zip(events, expected))


def _spec(recording, **overrides) -> DecodeSpec:
    settings = dict(world=True, frame_size=(640, 360), eye_ids=(0,), openness_params=CONFIG.pipeline.profile.openness,
                    max_depth_offset_s=0.02)
    return DecodeSpec(str(recording), **{**settings, **overrides})


@pytest.mark.parametrize("iterate", [True, False])
def test_the_frame_file_is_removed(recording, iterate):
    process = DecodeProcess(_spec(recording), note=lambda text: None, timer=StageTimes(),
                            intrinsics_for=lambda w, h: None)
    assert os.path.exists(process.frame_file)
    if iterate:
        frames = [item for _, kind, item in process.events() if kind == WORLD]
        assert len(frames) == 69 and frames[-1].bgr.any()  # still readable after the file is gone
    else:
        process.close()
    assert not os.path.exists(process.frame_file)


def test_an_error_in_the_child_is_raised_in_the_parent(tmp_path):
    spec = DecodeSpec(str(tmp_path / "nothing here"), world=True, frame_size=(64, 48), eye_ids=(),
                      openness_params=OpennessParams(), max_depth_offset_s=0.02)
    process = DecodeProcess(spec, note=lambda text: None, timer=StageTimes(), intrinsics_for=lambda w, h: None)
    with pytest.raises(NotARecordingError, match="nothing here"):
        list(process.events())


def test_a_child_that_dies_ends_the_stream_with_a_note(recording):
    notes = []
    process = DecodeProcess(_spec(recording), note=notes.append, timer=StageTimes(), intrinsics_for=lambda w, h: None)
    world = 0
    for _, kind, _ in process.events():
        if kind == WORLD:
            world += 1
            if world == 5:
                os.kill(process.pid, signal.SIGKILL)
    assert 5 <= world < 69  # what was sent before it died still arrives
    assert notes == [f"the decoding process stopped unexpectedly (killed by SIGKILL) after {world} world frames: "
                     f"world.mp4, the depth and the eye videos were not decoded past that point, and the replay "
                     f"ends there"]


def test_a_child_that_finished_before_its_last_messages_are_read_is_not_taken_for_dead(tmp_path):
    # Its five or six frames fit the six slots: the child sends everything and exits while the parent holds four
    # frames. Dropping them frees a batch of slots, and handing it back finds the child's end closed, with its last
    # frames and its "end" still unread.
    short = tmp_path / "short"
    record_scenario(build_scenario("gaze-intersection", seed=0, duration_s=0.6, world_size=(640, 360),
                                   world_fps=10.0), short)
    n_world = len(PupilRecording(short).video("world"))
    assert 5 <= n_world <= replay_decoder.SLOTS
    notes = []
    process = DecodeProcess(_spec(short), note=notes.append, timer=StageTimes(), intrinsics_for=lambda w, h: None)
    events = process.events()
    held = []
    while len(held) < 4:
        event = next(events)
        if event[1] == WORLD:
            held.append(event[2])
    del event
    process._process.wait(timeout=60)  # the child has sent everything and gone
    held.clear()  # frees at least three slots (the generator still holds the last frame's arrays)
    rest = list(events)
    assert sum(kind == WORLD for _, kind, _ in rest) == n_world - 4
    assert notes == []
    assert "world video decode" in process._timer.seconds  # the "end" message arrived


def test_no_room_for_the_frames_falls_back_to_decoding_inline(recording, monkeypatch):
    def full(size):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(replay_decoder, "_ring_file", full)
    result = run_replay(recording, CONFIG)
    assert result.decoding == "inline"
    assert len(result.goals) == 1


def test_decoding_must_be_known(recording):
    with pytest.raises(ValueError, match="decoding must be one of"):
        open_inputs(recording, decoding="gpu")

