"""The Player plugin over a recording the Capture plugin made in the harness (depth and openness from files)."""

from __future__ import annotations

import shutil

import numpy as np
import pytest

import pupil_host
from pupil_host import Bisector, CaptureHost, EyeHost, SimulatedSession, enclosing_window, link_hosts, player_window

pupil_host.install()

from pupil_plugin import pupil_datums as datums  # noqa: E402
from pupil_plugin.capture_plugin import Gaze_Robot_Control  # noqa: E402
from pupil_plugin.eye_plugin import Gaze_Robot_Eye_Openness  # noqa: E402
from pupil_plugin import pipeline_runner  # noqa: E402
from pupil_plugin.player_plugin import PREROLL_S, SEEK_GAP_S, Gaze_Robot_Player  # noqa: E402
from pupil_plugin.recording import DepthWriter, RecordingInfo, write_info  # noqa: E402
from shared.messages import GoalPose  # noqa: E402


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    """What Capture records with our plugins on: our streams, Pupil's gaze, depth from the source, the info file."""
    session = SimulatedSession(seed=1)
    session.world_t = session.world_t + 0.004  # the world and eye cameras are not in step, as in reality
    root = tmp_path_factory.mktemp("capture")
    world = CaptureHost(root)
    eye = EyeHost(root, 0, backbone=world.backbone, get_timestamp=world.g_pool.get_timestamp)
    link_hosts(world, eye)
    world.set_capture(intrinsics=session.pupil_intrinsics(), frame_size=session.intrinsics.size)
    world.add(Gaze_Robot_Control, {"worker_thread": False})
    eye.add(Gaze_Robot_Eye_Openness)
    assert world.backbone.wait_for_subscription(datums.OPENNESS_IPC_PREFIX)
    rec = root / "rec"
    world.start_recording(rec)
    sent = session.run(world, eye)
    world.stop_recording()
    eye.close()
    world.close()
    with DepthWriter(rec, frame_size=session.intrinsics.size) as depth:
        for t in session.world_t:
            depth.write_m(session.depth_m, float(t))
    write_info(rec, RecordingInfo(start_time_system_s=1.7e9, start_time_synced_s=float(session.t0_s),
                                  duration_s=float(session.world_t[-1] - session.t0_s)))
    return session, rec, sent


def play(host, session, frames):
    """Player's loop over these frame indices: ``events["gaze"]`` is the frame's own window of the recorded gaze
    (the gaze producer's ``by_ts_window(enclosing_window(...))``), again while paused."""
    sent: dict[str, list] = {}
    for i in frames:
        frame, _depth = session.world_frame(i)
        window = host.g_pool.gaze_positions.by_ts_window(enclosing_window(host.g_pool.timestamps, i))
        out = host.step(frame=frame, gaze=window, pupil=player_window([]))
        for key, data in out.items():
            if isinstance(data, list):
                sent.setdefault(key, []).extend(data)
    return sent


@pytest.fixture
def player(recording, tmp_path):
    session, rec, _ = recording
    copy = tmp_path / "rec"
    shutil.copytree(rec, copy)  # Player writes into recordings: work on a copy
    host = CaptureHost(tmp_path, app="player", rec_dir=copy)
    host.set_capture(intrinsics=session.pupil_intrinsics(), frame_size=session.intrinsics.size)
    host.g_pool.timestamps = session.world_t
    host.g_pool.gaze_positions = Bisector(player_window(session.gaze), [g["timestamp"] for g in session.gaze])
    yield host, session, copy
    host.close()


def test_player_reproduces_the_capture_goal_from_the_recording(player, recording):
    host, session, _ = player
    _, _, captured = recording
    plugin = host.add(Gaze_Robot_Player)
    assert plugin._depth is not None and plugin._openness is not None, plugin.status_lines()
    sent = play(host, session, range(len(session.world_t)))
    live = datums.message_from_datum(captured[datums.GOAL_KEY][0], GoalPose)
    goals = [datums.message_from_datum(d, GoalPose) for d in sent[datums.GOAL_KEY]]
    assert len(goals) == 1 and goals[0].target_id == live.target_id and goals[0].position_m == live.position_m
    assert sent[datums.GOAL_KEY][0]["sent"] is False  # publishing only when enabled
    assert plugin._status.pose_valid and plugin._link is None
    # Unix time from info.player.json: start_time_system_s at the first Pupil timestamp
    assert goals[0].t_unix_ns / 1e9 == pytest.approx(1.7e9 + sent[datums.GOAL_KEY][0]["timestamp"] - session.t0_s)


def test_paused_frames_are_not_fed_twice_and_seeks_restart(player):
    host, session, _ = player
    plugin = host.add(Gaze_Robot_Player)
    first = play(host, session, [0, 1, 2, 3])
    again = play(host, session, [3, 3, 3])  # paused
    assert len(again.get(datums.HEADSET_POSE_KEY, [])) == 0
    runner = plugin._runner
    play(host, session, [1, 2])  # seek back
    assert plugin._runner is not runner and plugin._status.frames >= 1
    assert len(first[datums.HEADSET_POSE_KEY]) >= 3


def test_a_recording_without_depth_or_openness_still_runs_and_says_so(player):
    host, session, rec = player
    for name in ("depth.pldata", "depth_timestamps.npy", "gazerobot_eye_openness.pldata",
                 "gazerobot_eye_openness_timestamps.npy", "info.player.json"):
        (rec / name).unlink()
    plugin = host.add(Gaze_Robot_Player)
    play(host, session, range(5))
    lines = plugin.status_lines()["settings"]
    assert "no depth.pldata" in lines and "blinks cannot be detected" in lines and "info.player.json" in lines
    assert plugin._status.frames >= 3 and "no depth" in plugin._status.gaze_reason + plugin.status_lines()["pipeline"]
    assert plugin.set_setting("offset_m", 0.1)
    play(host, session, range(5, 7))
    assert plugin.status_lines()["settings"] == lines  # a menu change does not hide what the recording lacks


def test_available_only_in_player(tmp_path, player):
    host, _, _ = player
    assert Gaze_Robot_Player.is_available_within_context(host.g_pool)
    assert not Gaze_Robot_Control.is_available_within_context(host.g_pool)
    capture = CaptureHost(tmp_path / "c")
    try:
        assert not Gaze_Robot_Player.is_available_within_context(capture.g_pool)
    finally:
        capture.close()
    assert Gaze_Robot_Player.parse_pretty_class_name() == "Gaze Robot Control (Player)"


def test_player_gaze_arrays_of_serialized_dicts_are_read(player):
    host, session, _ = player
    plugin = host.add(Gaze_Robot_Player)
    play(host, session, range(6))
    assert plugin._status.gaze_samples > 0 and plugin._status.invalid_inputs == 0
    assert np.isfinite(plugin._status.t_pupil_s)


@pytest.mark.parametrize("speed", [2, 4])
def test_faster_playback_skips_frames_without_restarting_and_gives_the_capture_goal(player, recording, speed):
    host, session, _ = player
    _, _, captured = recording
    plugin = host.add(Gaze_Robot_Player)
    runner = plugin._runner
    sent = play(host, session, range(0, len(session.world_t), speed))  # Player at 2x / 4x hands every n-th frame
    assert plugin._runner is runner  # skipped frames are a gap, not a seek
    live = datums.message_from_datum(captured[datums.GOAL_KEY][0], GoalPose)
    goals = [datums.message_from_datum(d, GoalPose) for d in sent.get(datums.GOAL_KEY, [])]
    assert len(goals) == 1, plugin.status_lines()
    assert goals[0].target_id == live.target_id and goals[0].position_m == live.position_m
    # the skipped frames' gaze was read from g_pool.gaze_positions: every recorded sample up to the last frame
    # (the pipeline's watermark) was processed once
    last = range(0, len(session.world_t), speed)[-1]
    assert plugin._status.gaze_samples == sum(g["timestamp"] <= session.world_t[last] for g in session.gaze)


def test_only_a_jump_back_or_beyond_the_seek_gap_restarts(player):
    host, session, _ = player
    plugin = host.add(Gaze_Robot_Player)
    play(host, session, [0, 1, 5])
    runner = plugin._runner
    jump = int(np.ceil(SEEK_GAP_S * 30)) + 2
    play(host, session, [5 + jump])
    assert plugin._runner is not runner
    runner = plugin._runner
    play(host, session, [5 + jump + 20])  # 0.67 s forwards: frames skipped, state kept
    assert plugin._runner is runner


def test_a_seek_feeds_the_openness_and_gaze_preroll_to_the_pipeline_that_runs_on(player, monkeypatch):
    host, session, _ = player
    fed: dict[int, list[float]] = {}
    original = pipeline_runner.PipelineRunner.add_eye_openness

    def spy(self, sample):
        fed.setdefault(id(self), []).append(sample.t_pupil_s)
        return original(self, sample)

    monkeypatch.setattr(pipeline_runner.PipelineRunner, "add_eye_openness", spy)
    plugin = host.add(Gaze_Robot_Player)
    play(host, session, list(range(10)) + [90])  # play, then seek to frame 90
    t = session.world_t[90]
    preroll = [x for x in fed.get(id(plugin._runner), []) if t - PREROLL_S < x <= t]
    assert len(preroll) >= 0.9 * PREROLL_S * 120  # eye0 at 120 Hz
    # gaze from PREROLL_S before the frame up to it (the watermark) was processed by the new pipeline
    assert plugin._status.gaze_samples == sum(t - PREROLL_S <= g["timestamp"] <= t for g in session.gaze)


def test_each_frame_is_processed_in_its_own_iteration_the_paused_first_one_too(player):
    host, session, _ = player
    plugin = host.add(Gaze_Robot_Player)
    play(host, session, [0, 0, 0])  # Player opens paused on the first frame
    assert plugin._status.frames == 1 and plugin._status.t_pupil_s == session.world_t[0]
    for i in range(1, 6):
        play(host, session, [i])
        assert plugin._status.frames == i + 1 and plugin._status.t_pupil_s == session.world_t[i]
    assert plugin._runner.held_frames == 0


def test_a_settings_change_while_paused_reprocesses_the_frame_with_the_preroll(player):
    host, session, _ = player
    plugin = host.add(Gaze_Robot_Player)
    play(host, session, [40, 41])
    runner = plugin._runner
    assert plugin.set_setting("offset_m", 0.1)
    play(host, session, [41])  # still paused on frame 41
    assert plugin._runner is not runner and plugin._status.frames == 1
    assert plugin._status.t_pupil_s == session.world_t[41]


class Gaze_Producer_Stand_In(pupil_host.Plugin):
    """Player's gaze producer (order 0.02): the frame's window of g_pool.gaze_positions into events["gaze"]."""

    order = 0.02

    def recent_events(self, events):
        if "frame" in events:
            window = enclosing_window(self.g_pool.timestamps, events["frame"].index)
            events["gaze"] = self.g_pool.gaze_positions.by_ts_window(window)


class Eye_Overlay_Stand_In(pupil_host.Plugin):
    """Player's Eye_Overlay (order 0.5 by default): draws the eye videos into frame.img — here over all of it."""

    def recent_events(self, events):
        if "frame" in events:
            events["frame"].img[:] = 0


def test_the_player_plugin_reads_the_world_image_before_overlays_draw_into_it(player):
    host, session, _ = player
    host.add(Eye_Overlay_Stand_In)
    host.add(Gaze_Producer_Stand_In)
    plugin = host.add(Gaze_Robot_Player)
    for i in range(3):
        frame, _ = session.world_frame(i)
        frame.img = frame.bgr = session.bgr.copy()  # the overlay paints in place
        host.step(frame=frame, pupil=player_window([]))
        assert not frame.img.any()  # the overlay did run, after us
    assert plugin._status.frames == 3 and plugin._status.markers_seen >= 10, plugin.status_lines()
    assert plugin._status.gaze_samples > 0  # ... and after the gaze producer
