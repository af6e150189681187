"""``pupil_plugin.replay``: a recording through the one pipeline — goals against the simulator's ground truth, the
same goals whatever the batching, Pupil-format outputs, and recordings that lack or break a part."""

from __future__ import annotations

import csv
import dataclasses
import math
import shutil

import msgpack
import numpy as np
import pytest

from pupil_plugin.core.pipeline import Pipeline
from pupil_plugin.recording import NotARecordingError, PupilRecording
from pupil_plugin.replay import (GAZE, OPENNESS, OUTPUT_STREAMS, RECORDED_OPENNESS_STREAM, WORLD, feed, open_inputs,
                                 run_replay, write_outputs)
from pupil_plugin.replay_config import ReplayConfig
from pupil_plugin.simulator.ground_truth import read_ground_truth
from pupil_plugin.simulator.record import record_scenario
from pupil_plugin.simulator.scenarios import build_scenario
from shared.geometry import matrix_from_quat

#: Small enough for a test (about 2 s of CPU to simulate and 2 s to replay), long enough for one command: the
#: first gaze-intersection double blink ends about 5.8 s in.
SHORT = dict(duration_s=7.0, world_size=(640, 360), world_fps=10.0)
PUPIL_STREAMS = {"pupil", "gaze", "notify", "fixations", "blinks", "annotation", "surfaces", "head_pose", "depth"}


def simulate(path, name: str = "gaze-intersection", **overrides):
    settings = {**SHORT, **overrides}
    record_scenario(build_scenario(name, seed=0, **settings), path)
    return path


def gaze_config() -> ReplayConfig:
    return ReplayConfig.defaults(mode="gaze_intersection")


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    return simulate(tmp_path_factory.mktemp("rec") / "gaze")


@pytest.fixture(scope="module")
def replayed(recording):
    return run_replay(recording, gaze_config())


def copy_without(recording, tmp_path, *names):
    """A copy of the recording without the named files."""
    out = tmp_path / "copy"
    shutil.copytree(recording, out, ignore=shutil.ignore_patterns(*names))
    return out


# --- goals against ground truth -----------------------------------------------------------------------------------


def test_the_commanded_goal_is_produced_near_the_ground_truth(recording, replayed):
    truth = read_ground_truth(recording)
    (command,) = truth["commands"]
    (goal,) = replayed.goals
    expected = np.asarray(command["expected_goal"]["T_world_goal"])
    assert goal.target_id == "gaze" and goal.method.value == "gaze_intersection"
    assert np.linalg.norm(np.subtract(goal.position_m, expected[:3, 3])) < 0.08  # thesis Table 7: up to 9 cm
    tool_z = matrix_from_quat(goal.orientation_wxyz)[:, 2]
    assert math.degrees(math.acos(np.clip(tool_z @ expected[:3, 2], -1, 1))) < 10.0
    # Decided after the second blink reopened, within the gate's wait.
    assert 0.0 < replayed.goal_t_pupil_s(goal) - command["t_command_s"] < 2.0


def test_every_input_reaches_the_pipeline(recording, replayed):
    rec = PupilRecording(recording)
    assert replayed.notes == ()
    assert replayed.world_frames == len(rec.video("world")) == len(replayed.frames)
    assert replayed.gaze_samples == len(rec.pldata("gaze")) == len(replayed.eye_statuses)
    assert len(replayed.openness) == len(rec.video("eye0"))
    assert len(replayed.headset_poses) == replayed.world_frames
    assert replayed.invalid_inputs == 0
    assert replayed.realtime_factor > 0 and replayed.wall_s > 0
    assert {"pipeline", "world video decode", "depth decode", "eye0 video + openness"} <= set(replayed.timings)


def test_headset_poses_follow_the_simulated_head(recording, replayed):
    truth = read_ground_truth(recording)["world"]
    valid = [p for p in replayed.headset_poses if p.valid]
    assert len(valid) >= 0.9 * len(replayed.headset_poses)
    errors = [np.linalg.norm(np.subtract(p.position_m, truth["T_world_camera"][i, :3, 3]))
              for i, p in enumerate(replayed.headset_poses) if p.valid]
    assert np.median(errors) < 0.02


def test_the_gaze_point_track_is_in_the_world_frame(replayed):
    f = replayed.frames
    found = np.all(np.isfinite(f.gaze_point_world_m), axis=1)
    assert found.mean() > 0.5
    assert np.allclose(np.linalg.norm(f.gaze_normal_world[found], axis=1), 1.0)
    assert np.all(np.diff(f.t_pupil_s) > 0)


# --- one pipeline: batching does not change the result --------------------------------------------------------------


def _events(recording):
    inputs = open_inputs(recording)
    try:
        return list(inputs.events())
    finally:
        inputs.close()


def _pipeline(recording) -> Pipeline:
    info = PupilRecording(recording).info
    return Pipeline(gaze_config().pipeline, tracker_id="tracker", unix_minus_pupil_s=info.unix_minus_pupil_s)


def _push(pipeline, kind, item):
    {WORLD: pipeline.add_world_frame, GAZE: pipeline.add_gaze, OPENNESS: pipeline.add_eye_openness}[kind](item)


def _all_at_once(recording, events):
    pipeline = _pipeline(recording)
    for _, kind, item in events:
        _push(pipeline, kind, item)
    out = pipeline.process(flush=True)
    return out.goals, out.headset_poses, out.eye_statuses


def _plugin_like(recording, events, rng):
    """What a Capture plugin does: each loop iteration brings one world frame and the eye data that arrived since,
    in whatever order the host hands them over; process() once per iteration."""
    pipeline = _pipeline(recording)
    goals, poses, statuses = [], [], []
    batch = []

    def flush_batch():
        for i in rng.permutation(len(batch)):
            _push(pipeline, *batch[i])
        batch.clear()
        out = pipeline.process()
        goals.extend(out.goals), poses.extend(out.headset_poses), statuses.extend(out.eye_statuses)

    for _, kind, item in events:
        batch.append((kind, item))
        if kind == WORLD:
            flush_batch()
    for k, item in batch:
        _push(pipeline, k, item)
    out = pipeline.process(flush=True)
    goals.extend(out.goals), poses.extend(out.headset_poses), statuses.extend(out.eye_statuses)
    return tuple(goals), tuple(poses), tuple(statuses)


def test_decoding_inline_changes_nothing(recording, replayed):
    inline = run_replay(recording, gaze_config(), decoding="inline")
    assert inline.goals == replayed.goals and inline.headset_poses == replayed.headset_poses
    assert inline.eye_statuses == replayed.eye_statuses and inline.openness == replayed.openness


def test_the_same_goals_whatever_the_batching(recording, replayed):
    events = _events(recording)
    assert [e[0] for e in events] == sorted(e[0] for e in events)
    at_once = _all_at_once(recording, events)
    plugin = _plugin_like(recording, events, np.random.default_rng(3))
    assert len(replayed.goals) == 1
    assert at_once[0] == plugin[0] == replayed.goals
    assert at_once[1] == plugin[1] == replayed.headset_poses
    assert at_once[2] == plugin[2] == replayed.eye_statuses


# --- outputs ----------------------------------------------------------------------------------------------------


def _read_pldata_as_pupil_does(path):
    """Pupil's file_methods: independent msgpack pairs (topic, payload bytes), the payload a msgpack datum."""
    with path.open("rb") as f:
        pairs = list(msgpack.Unpacker(f, raw=False, use_list=True))
    return [(topic, msgpack.unpackb(payload, raw=False)) for topic, payload in pairs]


@pytest.fixture(scope="module")
def written(replayed, tmp_path_factory):
    out = tmp_path_factory.mktemp("out") / "replay"
    return out, write_outputs(replayed, out)


def test_outputs_are_pupil_streams_that_collide_with_nothing(replayed, written):
    out, files = written
    for stream, topic in OUTPUT_STREAMS.items():
        assert stream not in PUPIL_STREAMS and stream.startswith("gazerobot_")
        records = _read_pldata_as_pupil_does(out / f"{stream}.pldata")
        timestamps = np.load(out / f"{stream}_timestamps.npy")
        assert timestamps.dtype == np.float64 and len(timestamps) == len(records)
        for (pair_topic, datum), t in zip(records, timestamps):
            assert pair_topic == datum["topic"] and datum["topic"].startswith(topic)
            assert datum["timestamp"] == t
    assert len(_read_pldata_as_pupil_does(out / "gazerobot_eye_status.pldata")) == len(replayed.eye_statuses)
    assert len(_read_pldata_as_pupil_does(out / "gazerobot_headset_pose.pldata")) == len(replayed.headset_poses)


def test_the_goal_datum_carries_the_goal(replayed, written):
    out, _ = written
    ((topic, datum),) = _read_pldata_as_pupil_does(out / "gazerobot_goal.pldata")
    (goal,) = replayed.goals
    assert topic == "gazerobot.goal"
    assert datum["sequence"] == goal.sequence and datum["target_id"] == goal.target_id
    assert datum["position_m"] == list(goal.position_m) and datum["method"] == "gaze_intersection"
    assert datum["timestamp"] == pytest.approx(goal.t_unix_ns * 1e-9 - replayed.unix_minus_pupil_s, abs=1e-6)


def test_csv_files_have_one_row_per_datum(replayed, written):
    out, files = written
    with (out / "gazerobot_goal.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 1 and float(rows[0]["position_m"].split(";")[0]) == pytest.approx(replayed.goals[0].position_m[0])
    with (out / "gazerobot_gaze_point.csv").open() as f:
        assert sum(1 for _ in csv.DictReader(f)) == len(replayed.frames)
    assert (out / "replay_summary.json").is_file() and "replay_summary.json" in files


def test_outputs_are_never_written_over(replayed, written):
    out, _ = written
    with pytest.raises(FileExistsError):
        write_outputs(replayed, out)


def test_recorded_openness_replaces_the_eye_video(recording, replayed, written, tmp_path):
    out, _ = written
    copy = copy_without(recording, tmp_path, "eye0.mp4", "eye0_timestamps.npy")
    for suffix in (".pldata", "_timestamps.npy"):
        shutil.copy(out / f"{RECORDED_OPENNESS_STREAM}{suffix}", copy)
    again = run_replay(copy, gaze_config())
    assert again.notes == ()
    assert again.goals == replayed.goals
    assert [s.openness for s in again.openness] == [s.openness for s in replayed.openness]


# --- what a recording lacks ------------------------------------------------------------------------------------------


def test_without_depth_poses_come_from_pnp_and_there_is_no_goal(recording, tmp_path):
    result = run_replay(copy_without(recording, tmp_path, "depth.pldata", "depth_timestamps.npy"), gaze_config())
    assert any(n.startswith("depth.pldata: missing") and "no goals" in n for n in result.notes)
    assert result.goals == ()
    assert sum(p.valid for p in result.headset_poses) > 0
    assert {p.method for p in result.headset_poses if p.valid} == {"pnp"}
    assert not np.any(np.isfinite(result.frames.gaze_point_world_m))


def test_without_eye_video_there_are_no_blinks(recording, tmp_path):
    result = run_replay(copy_without(recording, tmp_path, "eye0.mp4", "eye0_timestamps.npy"), gaze_config())
    assert any("eye0.mp4" in n and "no blinks" in n for n in result.notes)
    assert result.goals == () and result.openness == ()
    assert len(result.eye_statuses) > 0 and not any(s.blink for s in result.eye_statuses)


def test_without_pupil_data_the_eye_video_cannot_be_measured(recording, tmp_path):
    result = run_replay(copy_without(recording, tmp_path, "pupil.pldata", "pupil_timestamps.npy"), gaze_config())
    assert any(n.startswith("pupil.pldata: missing") for n in result.notes)
    assert result.goals == () and result.openness == ()


def test_undecodable_pupil_data_is_named_and_stops_only_the_blinks(recording, tmp_path):
    copy = copy_without(recording, tmp_path)
    with open(recording / "pupil.pldata", "rb") as fh:
        records = list(msgpack.Unpacker(fh, raw=False))
    with open(copy / "pupil.pldata", "wb") as fh:  # the framing and topics intact, every payload not msgpack
        for topic, _payload in records:
            fh.write(msgpack.packb((topic, b"\xc1 not msgpack"), use_bin_type=True))
    result = run_replay(copy, gaze_config())
    eye0 = sum(topic.startswith("pupil.0.") and "2d" in topic for topic, _ in records)
    assert (f"pupil.pldata: none of the {eye0} pupil datums of eye 0 can be decoded — eye0.mp4 cannot be measured, "
            f"no openness for eye 0") in result.notes
    assert result.goals == () and result.openness == ()
    assert sum(p.valid for p in result.headset_poses) > 0


def test_without_gaze_there_is_no_eye_status(recording, tmp_path):
    result = run_replay(copy_without(recording, tmp_path, "gaze.pldata", "gaze_timestamps.npy"), gaze_config())
    assert any(n.startswith("gaze.pldata: missing") for n in result.notes)
    assert result.eye_statuses == () and result.goals == ()
    assert len(result.headset_poses) == result.world_frames > 0


def test_without_world_video_only_eye_events_run(recording, tmp_path):
    result = run_replay(copy_without(recording, tmp_path, "world.mp4", "world_timestamps.npy"), gaze_config())
    assert any(n.startswith("world.mp4: missing") for n in result.notes)
    assert result.headset_poses == () and result.goals == ()
    assert len(result.eye_statuses) > 0 and any(s.blink for s in result.eye_statuses)
    assert result.refusals  # the double blink came, but without a pose or gaze point it is no goal


def test_without_world_intrinsics_world_frames_are_not_used(recording, tmp_path):
    result = run_replay(copy_without(recording, tmp_path, "world.intrinsics"), gaze_config())
    assert any(n.startswith("world.intrinsics:") for n in result.notes)
    assert result.headset_poses == () and result.goals == ()


def test_a_cut_off_gaze_file_replays_what_it_holds(recording, tmp_path):
    copy = copy_without(recording, tmp_path)
    data = (copy / "gaze.pldata").read_bytes()
    (copy / "gaze.pldata").write_bytes(data[: len(data) // 2 + 7])
    result = run_replay(copy, gaze_config())
    assert any("gaze.pldata" in n for n in result.notes)
    full = len(PupilRecording(recording).pldata("gaze"))
    assert 0.4 * full < result.gaze_samples < 0.6 * full


def test_a_broken_depth_frame_replays_without_depth(recording, tmp_path):
    copy = copy_without(recording, tmp_path)
    data = bytearray((copy / "depth.pldata").read_bytes())
    marker = data.find(b"\x89PNG", len(data) // 2)  # a PNG signature in the middle of the stream
    data[marker:marker + 64] = bytes(64)
    (copy / "depth.pldata").write_bytes(bytes(data))
    result = run_replay(copy, gaze_config())
    assert any(n.startswith("depth.pldata:") for n in result.notes)
    assert result.world_frames == len(PupilRecording(recording).video("world"))


@pytest.mark.parametrize("content", [b"", b"\x00" * 1000], ids=["empty", "garbage"])
def test_a_depth_file_without_one_readable_frame_replays_without_depth(recording, tmp_path, content):
    copy = copy_without(recording, tmp_path)
    (copy / "depth.pldata").write_bytes(content)  # was a TypeError on the missing frame size
    result = run_replay(copy, gaze_config())
    assert any(n.startswith("depth.pldata: holds no readable depth frame — no depth") for n in result.notes)
    assert result.world_frames == len(PupilRecording(recording).video("world")) and result.goals == ()
    assert {p.method for p in result.headset_poses if p.valid} == {"pnp"}
    assert result.refusals  # the double blink came and was refused, for want of a gaze point


@pytest.mark.parametrize("decoding", ["process", "inline"])
def test_a_non_finite_eye_timestamp_skips_that_eye_frame_with_a_note(recording, replayed, tmp_path, decoding):
    copy = copy_without(recording, tmp_path)
    timestamps = np.load(copy / "eye0_timestamps.npy")
    timestamps[[10, 11]] = [np.nan, np.inf]  # one NaN stopped the replay (EyeOpenness.update refuses it)
    np.save(copy / "eye0_timestamps.npy", timestamps)
    result = run_replay(copy, gaze_config(), decoding=decoding)
    assert "eye0_timestamps.npy: 2 eye0 frames have no finite timestamp and were skipped" in result.notes
    assert len(result.openness) == len(replayed.openness) - 2
    assert [g.target_id for g in result.goals] == [g.target_id for g in replayed.goals]


def test_pupil_datums_that_give_no_openness_are_counted_in_a_note(recording, replayed, tmp_path):
    copy = copy_without(recording, tmp_path)
    with open(recording / "pupil.pldata", "rb") as fh:
        records = list(msgpack.Unpacker(fh, raw=False))
    eye0 = spoiled = 0
    with open(copy / "pupil.pldata", "wb") as fh:  # every 20th 2D datum of eye 0 without a usable time
        for topic, payload in records:
            datum = msgpack.unpackb(payload, raw=False)
            if topic.startswith("pupil.0.") and "2d" in topic:
                if eye0 % 20 == 10:  # not the first: before any centre a frame has no openness
                    datum["timestamp"], spoiled = math.nan, spoiled + 1
                eye0 += 1
            fh.write(msgpack.packb((topic, msgpack.packb(datum, use_bin_type=True)), use_bin_type=True))
    result = run_replay(copy, gaze_config())
    (note,) = [n for n in result.notes if n.startswith("pupil.pldata:")]
    assert note.startswith(f"pupil.pldata: {spoiled} of the {eye0} pupil datums of eye 0 gave no openness sample "
                           f"(last: pupil datum: 'timestamp' must be a finite number, got nan)")
    assert 0 < spoiled < eye0 and len(result.openness) == len(replayed.openness)  # their frames hold the centre


def test_recorded_openness_asked_for_but_missing_is_said(recording):
    result = run_replay(recording, dataclasses.replace(gaze_config(), openness="recorded"))
    assert any(n.startswith(f"{RECORDED_OPENNESS_STREAM}.pldata: missing") for n in result.notes)
    assert result.goals == ()


def test_not_a_recording_raises(tmp_path):
    with pytest.raises(NotARecordingError):
        run_replay(tmp_path, gaze_config())


def test_an_unknown_openness_source_is_refused(recording):
    with pytest.raises(ValueError, match="openness"):
        open_inputs(recording, openness="sometimes")


def test_feed_flushes_at_the_end(recording):
    pipeline = _pipeline(recording)
    seen = []
    feed(pipeline, iter(()), on_output=lambda t, out: seen.append(t))
    assert seen == [None]


def test_the_replay_restores_the_interpreters_switch_interval(recording):
    import sys

    before = sys.getswitchinterval()
    seen = []
    run_replay(recording, gaze_config(), decoding="threads",
               progress=lambda *_: seen.append(sys.getswitchinterval()))
    assert sys.getswitchinterval() == before
    assert seen and all(interval == pytest.approx(0.001) for interval in seen)  # short while decoder threads run
    seen.clear()
    run_replay(recording, gaze_config(), progress=lambda *_: seen.append(sys.getswitchinterval()))
    assert seen and all(interval == before for interval in seen)  # no decoder threads here: left alone
