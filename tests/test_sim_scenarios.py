"""Scenarios against the thesis (§5.1, §5.2, §6.1, §6.2), and the recordings they produce."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from pupil_plugin.core.eye_events import gaze_sample_from_pupil
from pupil_plugin.recording.depth import DepthReader
from pupil_plugin.recording.reader import PupilRecording
from pupil_plugin.simulator.blinks import BlinkKind
from pupil_plugin.simulator.gaze import GazeNoise
from pupil_plugin.simulator.ground_truth import read_ground_truth, write_ground_truth
from pupil_plugin.simulator.record import frame_times, record_scenario
from pupil_plugin.simulator.scenarios import CUE_SUBJECT, SCENARIOS, build_scenario, default_gaze_noise

COMMANDED = (BlinkKind.COMMANDED_DOUBLE, BlinkKind.COMMANDED_SINGLE)


def _goal(command):
    return command.expected_goal.position_m, command.expected_goal.tool_z_world


def test_gaze_intersection_goals_are_the_thesis_section_6_1_goals():
    s = build_scenario("gaze-intersection", seed=0)
    assert [c.target_id for c in s.commands] == ["gaze_6_1_1", "gaze_6_1_2", "gaze_6_1_3"]
    # §6.1: goals 15 cm off the surface, tool z = -normal. (#2 is listed as (0, -0.6, 0) in the thesis, without
    # the offset it states; 15 cm above the table is what the rule gives.)
    expected = [((-0.496, -0.3, 0.266), (-0.584, 0.0, -0.812)), ((0.0, -0.6, 0.15), (0.0, 0.0, -1.0)),
                ((0.70, -0.3, 0.3), (-1.0, 0.0, 0.0))]
    for command, (position, tool_z) in zip(s.commands, expected):
        p, z = _goal(command)
        np.testing.assert_allclose(p, position, atol=1.5e-3)
        np.testing.assert_allclose(z, np.array(tool_z) / np.linalg.norm(tool_z), atol=1e-3)
        assert command.expected_goal.method == "gaze_intersection"
    # Eq. 5.4: the goal's x axis lies in the world X-Z plane.
    for command in s.commands:
        assert abs(command.expected_goal.T_world_goal[1, 0]) < 1e-9
    # A beep every 5 s, a double blink after each.
    cues = [c["timestamp"] for c in s.cues]
    np.testing.assert_allclose(np.diff(cues), 5.0)
    assert all(c.t_cue_s < c.blinks[0].t_start_s < c.t_cue_s + 5.0 for c in s.commands)


def test_marker_selection_is_70_attempts_over_the_14_table_markers():
    s = build_scenario("marker-selection", seed=0)
    ids = [c.target_id for c in s.commands]
    assert len(ids) == 70
    assert sorted(set(ids)) == sorted(f"marker:{i}" for i in range(14))
    assert all(ids.count(i) == 5 for i in set(ids))
    seven = next(c for c in s.commands if c.target_id == "marker:7")
    p, z = _goal(seven)
    np.testing.assert_allclose(p, (0.0, -0.6, 0.2), atol=1e-12)  # thesis §6.2
    np.testing.assert_allclose(z, (0.0, 0.0, -1.0), atol=1e-12)
    calibrations = {s.fixations[c.fixation_index].calibration for c in s.commands}
    assert calibrations == set(range(5))
    assert s.gaze_noise.calibration_bias_deg > 0


def test_pick_and_place_selects_the_box_then_marker_7():
    s = build_scenario("pick-and-place", seed=0)
    assert s.duration_s == pytest.approx(60.0)
    assert s.world_size == (1280, 720) and s.world_fps == 30.0
    box, place = s.commands
    assert (box.target_id, place.target_id) == ("group:box", "marker:7")
    p, z = _goal(box)
    np.testing.assert_allclose(p, (0.3, -0.35, 0.21), atol=1e-9)  # thesis §6.2
    np.testing.assert_allclose(z, (1.0, 0.0, 0.0), atol=1e-9)
    p, z = _goal(place)
    np.testing.assert_allclose(p, (0.0, -0.6, 0.2), atol=1e-9)
    np.testing.assert_allclose(z, (0.0, 0.0, -1.0), atol=1e-9)
    assert "box" in s.scene.group_poses


def test_blink_calibration_is_the_thesis_4_3_experiment():
    s = build_scenario("blink-calibration", seed=0)
    assert [c["action"] for c in s.cues] == ["blink"] * 10 + ["double_blink"] * 10
    np.testing.assert_allclose(np.diff([c["timestamp"] for c in s.cues]), 5.0)  # a beep every 5 s
    for command in s.commands:
        assert command.expected_goal is None and command.to_dict()["expected_goal"] is None
        # calibrate-blinks looks for the answer within 3.5 s of the cue
        assert command.t_cue_s < command.blinks[0].t_start_s and command.blinks[-1].t_end_s < command.t_cue_s + 3.5
    kinds = [b.kind for b in s.blinks if b.kind in COMMANDED]
    assert kinds.count(BlinkKind.COMMANDED_SINGLE) == 10 and kinds.count(BlinkKind.COMMANDED_DOUBLE) == 20


def test_natural_blinking_has_no_command_and_a_natural_rate():
    s = build_scenario("natural-blinking", seed=1, duration_s=600.0)
    assert s.commands == () and s.cues == ()
    assert all(b.kind not in COMMANDED for b in s.blinks)
    rate = len(s.blinks) / (s.duration_s / 60.0)
    assert 13.0 <= rate <= 21.0
    assert s.world_fps == 1.0 and not s.record_depth
    gaps = np.array([b.t_half_closed_s for b in s.blinks[1:]]) - np.array([b.t_half_open_s for b in s.blinks[:-1]])
    assert np.any(gaps < 0.5)  # close natural pairs, the double-blink look-alikes


def test_default_natural_blinking_lasts_30_minutes():
    assert build_scenario("natural-blinking", seed=2).duration_s == pytest.approx(1800.0)


@pytest.mark.parametrize("name", SCENARIOS)
def test_blinks_fixations_and_commands_are_consistent(name):
    s = build_scenario(name, seed=3, duration_s=120.0)
    starts = [b.t_start_s for b in s.blinks]
    assert starts == sorted(starts)
    assert all(a.t_end_s <= b.t_start_s for a, b in zip(s.blinks, s.blinks[1:]))
    assert s.fixations[0].t_start_s >= s.t_start_s and s.fixations[-1].t_end_s <= s.t_end_s + 1e-9
    commanded = [b for b in s.blinks if b.kind in COMMANDED]
    assert len(commanded) == sum(len(c.blinks) for c in s.commands)
    for command in s.commands:
        fixation = s.fixations[command.fixation_index]
        assert fixation.t_start_s < command.blinks[0].t_start_s and command.blinks[-1].t_end_s <= fixation.t_end_s
        assert fixation.target_id == command.target_id
        assert len(command.blinks) == {"double_blink": 2, "blink": 1}[command.action]
        if command.action == "double_blink":
            gap = command.blinks[1].t_half_closed_s - command.blinks[0].t_half_open_s
            assert 0.15 - 1e-9 <= gap <= 0.40 + 1e-9
    for natural in (b for b in s.blinks if b.kind not in COMMANDED):
        assert all(natural.t_end_s <= c.t_start_s - 0.8 + 1e-9 or natural.t_start_s >= c.t_end_s + 0.8 - 1e-9
                   for c in commanded)
    assert [c["timestamp"] for c in s.cues] == [c.t_cue_s for c in s.commands]
    assert all(c["subject"] == CUE_SUBJECT and c["record"] is True for c in s.cues)


@pytest.mark.parametrize("name", ["gaze-intersection", "marker-selection", "pick-and-place"])
def test_command_targets_are_visible_from_the_eye(name):
    s = build_scenario(name, seed=4)
    for command in s.commands:
        fixation = s.fixations[command.fixation_index]
        t = 0.5 * (fixation.t_start_s + fixation.t_end_s)
        T = s.head.T_world_camera(np.array([t]))[0]
        eye = T[:3, :3] @ np.array([0.020, 0.015, -0.020]) + T[:3, 3]
        hits = s.scene.raycast(eye, fixation.target_world_m - eye)
        assert hits.hit[0]
        np.testing.assert_allclose(hits.point_world_m[0], fixation.target_world_m, atol=1e-6)
        np.testing.assert_allclose(fixation.target_normal_world, hits.normal_world[0])


def test_same_seed_same_scenario_other_seed_other_scenario():
    a = build_scenario("marker-selection", seed=9, duration_s=40.0)
    b = build_scenario("marker-selection", seed=9, duration_s=40.0)
    c = build_scenario("marker-selection", seed=10, duration_s=40.0)
    assert a.blinks == b.blinks and [f.t_end_s for f in a.fixations] == [f.t_end_s for f in b.fixations]
    assert a.blinks != c.blinks


def test_duration_cut_drops_unfinished_commands():
    s = build_scenario("gaze-intersection", seed=0, duration_s=9.0)
    assert s.duration_s == 9.0
    assert all(c.blinks[-1].t_end_s <= s.t_end_s for c in s.commands)
    assert len(s.commands) == 1


def test_bad_arguments_raise(tmp_path):
    with pytest.raises(ValueError, match="unknown scenario"):
        build_scenario("juggling")
    with pytest.raises(ValueError, match="unknown scenario"):
        default_gaze_noise("juggling")
    for seed in (-1, 1.5, True):
        with pytest.raises(ValueError):
            build_scenario("pick-and-place", seed=seed)
    for duration in (0.0, -3.0, float("nan")):
        with pytest.raises(ValueError):
            build_scenario("pick-and-place", duration_s=duration)
    with pytest.raises(ValueError):
        build_scenario("pick-and-place", gaze_noise=1.0)
    with pytest.raises((ValueError, OSError)):
        build_scenario("pick-and-place", scene_path=tmp_path / "missing.toml")


# --- recordings --------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    """A 7 s gaze-intersection run (one command), world at 6 FPS to keep the test short."""
    scenario = build_scenario("gaze-intersection", seed=5, duration_s=7.0, world_fps=6.0,
                              gaze_noise=GazeNoise(jitter_deg=1.0, drift_deg=0.0))
    out = tmp_path_factory.mktemp("sim") / "rec"
    done = []
    result = record_scenario(scenario, out, progress=lambda d, t: done.append((d, t)))
    return scenario, result, out, done


def test_recording_opens_with_the_reader_and_has_no_problems(recording):
    scenario, result, out, done = recording
    rec = PupilRecording(out)
    assert rec.check() == ()
    assert set(rec.videos) == {"world", "eye0"}
    assert {"pupil", "gaze", "notify"} <= set(rec.streams) and rec.has_depth
    assert rec.info.duration_s == pytest.approx(7.0)
    assert len(rec.video("eye0")) == result.eye_frames == len(rec.pldata("gaze"))
    assert len(rec.pldata("pupil")) == 2 * result.eye_frames
    assert len(rec.video("world")) == result.world_frames == len(DepthReader(out))
    assert result.eye_frames == pytest.approx(7.0 * 120, abs=2) and result.world_frames == pytest.approx(7 * 6, abs=2)
    topics = set(rec.pldata("pupil").unique_topics) | set(rec.pldata("gaze").unique_topics)
    assert topics == {"pupil.0.2d", "pupil.0.3d", "gaze.3d.0."}
    notes = [n for n in rec.pldata("notify") if n["subject"] == CUE_SUBJECT]
    assert [n["timestamp"] for n in notes] == [c["timestamp"] for c in scenario.cues]
    assert rec.intrinsics("world").get(1280, 720) is not None and rec.intrinsics("eye0").get(192, 192) is not None
    assert done[-1] == (scenario.duration_s, scenario.duration_s)


def test_recorded_gaze_rays_hit_the_ground_truth_targets(recording):
    scenario, result, out, _ = recording
    truth = read_ground_truth(out)
    gaze = truth["gaze"]
    angles = []
    for i, datum in enumerate(PupilRecording(out).pldata("gaze")):
        if i % 5 or gaze["in_saccade"][i] or gaze["fixation_index"][i] < 0:
            continue
        sample = gaze_sample_from_pupil(datum)
        if not sample or sample.gaze_normal is None or sample.confidence < 0.6:  # blinks and confidence dips
            continue
        T = gaze["T_world_camera"][i]
        origin = T[:3, :3] @ np.array(sample.eye_center_m) + T[:3, 3]
        direction = T[:3, :3] @ np.array(sample.gaze_normal)
        to_target = gaze["target_point_world_m"][i] - origin
        cos = to_target @ direction / np.linalg.norm(to_target)
        angles.append(np.arccos(np.clip(cos, -1, 1)))
    assert len(angles) > 100
    assert np.degrees(np.sqrt(np.mean(np.square(angles)))) == pytest.approx(1.0, rel=0.2)


def test_ground_truth_content(recording):
    scenario, result, out, _ = recording
    truth = read_ground_truth(out)
    assert truth["scenario"]["name"] == "gaze-intersection" and truth["scenario"]["seed"] == 5
    assert truth["world"]["T_world_camera"].shape == (result.world_frames, 4, 4)
    np.testing.assert_allclose(truth["world"]["t_pupil_s"], PupilRecording(out).video("world").timestamps)
    assert truth["gaze"]["target_point_world_m"].shape == (result.eye_frames, 3)
    assert len(truth["commands"]) == len(scenario.commands) == 1
    goal = truth["commands"][0]["expected_goal"]
    np.testing.assert_allclose(goal["position_m"], (-0.496, -0.3, 0.266), atol=1.5e-3)
    assert len(truth["blinks"]) == len(scenario.blinks)
    markers = truth["world"]["markers"]
    assert markers["corners_px"].shape == (len(markers["id"]), 4, 2) and len(markers["id"]) > 0
    # The closure the video shows is the blink schedule's.
    closed = truth["eye"]["closure"] > 0.99
    assert closed.any() and truth["eye"]["pupil_visible_fraction"][closed].max() == 0.0


def test_eye_video_shows_the_pupil_where_the_ground_truth_says(recording):
    _, _, out, _ = recording
    truth = read_ground_truth(out)
    centres, visible = truth["eye"]["pupil_center_px"], truth["eye"]["pupil_visible_fraction"]
    checked = 0
    for index, _, image in PupilRecording(out).video("eye0").frames(0, 200):
        if visible[index] < 1.0 or index % 10:
            continue
        grey = image[..., 0]
        ys, xs = np.nonzero(grey < 60)
        np.testing.assert_allclose((xs.mean(), ys.mean()), centres[index], atol=1.0)  # through mp4v compression
        checked += 1
    assert checked >= 10


def test_recording_is_deterministic(recording, tmp_path):
    scenario, _, out, _ = recording
    again = tmp_path / "again"
    record_scenario(scenario, again)
    for name in ("pupil.pldata", "gaze.pldata", "notify.pldata", "eye0_timestamps.npy", "world_timestamps.npy",
                 "depth.pldata", "ground_truth.msgpack", "info.player.json"):
        assert (out / name).read_bytes() == (again / name).read_bytes(), name


def test_recording_refuses_a_non_empty_folder(recording, tmp_path):
    scenario = recording[0]
    (tmp_path / "x").write_text("something")
    with pytest.raises(FileExistsError):
        record_scenario(scenario, tmp_path)
    with pytest.raises(ValueError):
        record_scenario("gaze-intersection", tmp_path / "new")


def test_ground_truth_file_round_trip_and_errors(tmp_path):
    truth = {"a": np.arange(6, dtype=np.int16).reshape(2, 3), "b": [{"c": np.float32(1.5)}], "d": "text"}
    write_ground_truth(tmp_path, truth)
    back = read_ground_truth(tmp_path)
    np.testing.assert_array_equal(back["a"], truth["a"])
    assert back["a"].dtype == np.int16 and back["b"][0]["c"] == 1.5 and back["d"] == "text"
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "ground_truth.msgpack").write_bytes(b"\xc1not msgpack")
    with pytest.raises(ValueError):
        read_ground_truth(tmp_path / "bad")
    with pytest.raises(ValueError):
        write_ground_truth(tmp_path, ["not", "a", "dict"])
    with pytest.raises(ValueError):
        write_ground_truth(tmp_path / "bad", {"strings": np.array(["x"])})


def test_frame_times_are_increasing_at_the_rate():
    t = frame_times(10.0, 2.0, 120.0, rng=np.random.default_rng(0))
    assert len(t) == 240 and np.all(np.diff(t) > 0)
    assert np.median(np.diff(t)) == pytest.approx(1 / 120, rel=0.05)
    with pytest.raises(ValueError):
        frame_times(0.0, 1.0, 0.0, rng=np.random.default_rng(0))


def test_scenario_summary_is_msgpack_friendly():
    import msgpack

    s = build_scenario("pick-and-place", seed=1, duration_s=5.0)
    summary = s.summary()
    assert msgpack.unpackb(msgpack.packb(summary), raw=False)["gaze_noise"] == dataclasses.asdict(s.gaze_noise)
