"""The Capture world plugin driven through the Pupil host harness on simulator frames, eye video and gaze."""

from __future__ import annotations

import math

import msgpack
import numpy as np
import pytest

import pupil_host
from pupil_host import CaptureHost, EyeHost, SimulatedSession, link_hosts, wait_until

pupil_host.install()

from pupil_plugin import pupil_datums as datums  # noqa: E402
from pupil_plugin.capture_plugin import OPENNESS_PARAMS_SUBJECT, Gaze_Robot_Control, world_intrinsics  # noqa: E402
from pupil_plugin.core.depth_correction import THESIS_DEPTH_COEFFICIENTS, DepthCorrection  # noqa: E402
from pupil_plugin.core.pipeline import Pipeline, PipelineConfig, WorldFrame  # noqa: E402
from pupil_plugin.eye_plugin import Gaze_Robot_Eye_Openness  # noqa: E402
from pupil_plugin.recording import PldataReader  # noqa: E402
from shared.messages import ArmCommand, CommandKind, EyeStatus, GoalPose, HeadsetPose  # noqa: E402

INLINE = {"worker_thread": False}


@pytest.fixture(scope="module")
def session():
    return SimulatedSession(seed=1)


@pytest.fixture
def hosts(tmp_path, session):
    world = CaptureHost(tmp_path)
    eye = EyeHost(tmp_path, 0, backbone=world.backbone, get_timestamp=world.g_pool.get_timestamp)
    link_hosts(world, eye)
    world.set_capture(intrinsics=session.pupil_intrinsics(), frame_size=session.intrinsics.size)
    yield world, eye
    eye.close()
    world.close()


def start(world, eye, settings=None):
    plugin = world.add(Gaze_Robot_Control, settings if settings is not None else dict(INLINE))
    detector = eye.add(Gaze_Robot_Eye_Openness)
    assert world.backbone.wait_for_subscription(datums.OPENNESS_IPC_PREFIX)
    return plugin, detector


def settled_gaze(session, poses) -> int:
    """Gaze samples up to the newest world frame the pipeline has processed (its watermark)."""
    return sum(g["timestamp"] <= poses[-1].t_pupil_s for g in session.gaze)


def by_key(sent, key):
    return sent.get(key, [])


def keep_stepping(world, sent):
    def step():
        for key, data in world.step().items():
            sent.setdefault(key, []).extend(data)
    return step


def test_double_blink_on_marker_gives_a_recorded_goal_that_is_not_sent_while_control_is_off(hosts, session, tmp_path):
    world, eye = hosts
    plugin, _ = start(world, eye)
    world.start_recording(tmp_path / "rec")
    sent = session.run(world, eye)
    world.stop_recording()

    goals = by_key(sent, datums.GOAL_KEY)
    assert len(goals) == 1, plugin.status_lines()
    goal = datums.message_from_datum(goals[0], GoalPose)
    assert goal.target_id == "marker:7" and np.allclose(goal.position_m, session.workspace.goal_world(7)[:3, 3])
    assert goals[0]["sent"] is False and "robot control is off" in goals[0]["not_sent"]
    assert "NOT sent" in plugin.status_lines()["goal"]
    # one eye status per gaze sample settled so far, one headset pose per world frame, openness from the eye
    poses = [datums.message_from_datum(d, HeadsetPose) for d in by_key(sent, datums.HEADSET_POSE_KEY)]
    assert len(by_key(sent, datums.EYE_STATUS_KEY)) == settled_gaze(session, poses)
    assert len(poses) >= len(session.world_t) - 3 and sum(p.valid for p in poses) >= len(poses) - 2
    valid = [p for p in poses if p.valid]
    assert np.allclose(valid[-1].position_m, session.T_world_camera[:3, 3], atol=0.03)
    assert len(by_key(sent, datums.OPENNESS_KEY)) > 0.9 * len(session.eye_t)
    assert all(pupil_host.is_msgpack_native(d) for data in sent.values() for d in data)
    # Capture's Recorder wrote what the IPC carried
    with PldataReader(tmp_path / "rec", datums.GOAL_KEY) as recorded:
        assert datums.message_from_datum(recorded[0], GoalPose) == goal
    status = [datums.message_from_datum(d, EyeStatus) for d in by_key(sent, datums.EYE_STATUS_KEY)]
    assert any(s.double_blink for s in status) and any(s.is_fixating for s in status)


def test_the_plugin_produces_the_goal_a_replay_of_the_same_data_produces(hosts, session):
    world, eye = hosts
    plugin, _ = start(world, eye)
    sent = session.run(world, eye)
    live = datums.message_from_datum(by_key(sent, datums.GOAL_KEY)[0], GoalPose)
    offset = plugin._runner.pipeline.unix_minus_pupil_s
    live_t = by_key(sent, datums.GOAL_KEY)[0]["timestamp"]

    replay = Pipeline(PipelineConfig(workspace=session.workspace), unix_minus_pupil_s=offset)
    for d in by_key(sent, datums.OPENNESS_KEY):
        replay.add_eye_openness(datums.openness_from_datum(d))
    for g in session.gaze:
        replay.add_gaze(g)
    for t in session.world_t:
        replay.add_world_frame(WorldFrame(float(t), session.bgr, session.depth_m, session.intrinsics))
    goals = replay.process(flush=True).goals
    assert len(goals) == 1
    assert goals[0].target_id == live.target_id and goals[0].position_m == live.position_m
    assert goals[0].orientation_wxyz == live.orientation_wxyz
    assert math.isclose(goals[0].t_unix_ns / 1e9 - offset, live_t, abs_tol=1e-6)


def test_worker_thread_delivers_the_goal_without_blocking_the_loop(hosts, session):
    world, eye = hosts
    plugin, _ = start(world, eye, {"worker_thread": True})
    sent = session.run(world, eye)
    assert wait_until(lambda: by_key(sent, datums.GOAL_KEY), 20, step=keep_stepping(world, sent)), \
        plugin.status_lines()
    assert datums.message_from_datum(by_key(sent, datums.GOAL_KEY)[0], GoalPose).target_id == "marker:7"
    poses = [datums.message_from_datum(d, HeadsetPose) for d in by_key(sent, datums.HEADSET_POSE_KEY)]
    # frames may be skipped when the worker falls behind, eye samples never are
    assert len(by_key(sent, datums.EYE_STATUS_KEY)) == settled_gaze(session, poses)


def test_no_daemon_means_the_goal_is_refused_and_the_menu_says_why(hosts, session):
    world, eye = hosts
    from test_zenoh_link import free_port

    plugin, _ = start(world, eye, {**INLINE, "enabled": True, "zenoh_connect": f"tcp/127.0.0.1:{free_port()}"})
    sent = session.run(world, eye)
    goals = by_key(sent, datums.GOAL_KEY)
    assert len(goals) == 1 and goals[0]["sent"] is False and "no robot daemon" in goals[0]["not_sent"]
    refusals = [d for d in by_key(sent, datums.REFUSAL_KEY) if d["source"] == "plugin"]
    assert refusals and "not sent" in refusals[0]["reason"]
    assert "no robot daemon reachable" in plugin.status_lines()["robot"]


def test_goal_and_buttons_reach_a_live_daemon(hosts, session):
    world, eye = hosts
    from test_zenoh_link import FakeDaemon, free_port

    port = free_port()
    daemon = FakeDaemon(port)
    try:
        plugin, _ = start(world, eye, {**INLINE, "enabled": True, "robot_id": "arm1", "tracker_id": "t1",
                                       "zenoh_connect": f"tcp/127.0.0.1:{port}"})
        assert plugin._link.wait_for(lambda s: s.daemon_alive, 10), plugin.status_lines()
        sent = session.run(world, eye)
        goals = by_key(sent, datums.GOAL_KEY)
        assert len(goals) == 1 and goals[0]["sent"] is True, goals
        got = daemon.recv(daemon.goals, GoalPose)
        assert got is not None and got.target_id == "marker:7" and got.tracker_id == "t1"
        assert got.sequence == goals[0]["sequence"] and got.sequence > 10**12  # ms since the epoch

        home = next(e for e in plugin.menu.walk() if isinstance(e, pupil_host.Button) and e.label == "Home")
        home.press()
        out = world.step()
        command = datums.message_from_datum(out[datums.COMMAND_KEY][0], ArmCommand)
        assert command.kind is CommandKind.HOME and out[datums.COMMAND_KEY][0]["sent"] is True
        received = daemon.recv(daemon.commands, ArmCommand)
        assert received.kind is CommandKind.HOME and received.sequence > 10**12  # its own sequence space, ms
    finally:
        world.close()
        daemon.close()


def test_buttons_while_control_is_off_are_refused_not_raised(hosts):
    world, _eye = hosts
    plugin = world.add(Gaze_Robot_Control, dict(INLINE))
    for label in ("Stop arm", "Home", "Open gripper", "Close gripper"):
        next(e for e in plugin.menu.walk() if isinstance(e, pupil_host.Button) and e.label == label).press()
    out = world.step()
    assert [datums.message_from_datum(d, ArmCommand).kind.value for d in out[datums.COMMAND_KEY]] == [
        "stop", "home", "gripper_open", "gripper_close"]
    assert all(d["sent"] is False for d in out[datums.COMMAND_KEY])
    assert "robot control is off" in plugin.status_lines()["refusal"]


def test_exceptions_inside_the_pipeline_never_leave_recent_events(hosts, session, monkeypatch):
    world, eye = hosts
    plugin, _ = start(world, eye)

    def broken(self, *, flush=False):
        raise RuntimeError("injected pipeline bug")

    monkeypatch.setattr(Pipeline, "process", broken)
    for i in range(3):
        frame, depth = session.world_frame(i)
        world.step(frame=frame, depth_frame=depth, gaze=session.gaze[i * 4:(i + 1) * 4])
    assert "injected pipeline bug" in plugin.status_lines()["settings"]
    monkeypatch.undo()
    for i in range(3, 8):
        frame, depth = session.world_frame(i)
        world.step(frame=frame, depth_frame=depth, gaze=session.gaze[i * 4:(i + 1) * 4])
    assert plugin._status.frames >= 1 and plugin._status.pose_valid  # it recovered


@pytest.mark.parametrize("bad", [
    pupil_host.Frame(1000.0, None),
    pupil_host.Frame(1000.0, np.zeros((4, 4), np.uint8)),
    pupil_host.Frame(1000.0, np.zeros((480, 848, 3), np.float32)),
    pupil_host.Frame(float("nan"), np.zeros((480, 848, 3), np.uint8)),
    object(),
])
def test_garbage_frames_are_reported_not_raised(hosts, bad):
    world, _eye = hosts
    plugin = world.add(Gaze_Robot_Control, dict(INLINE))
    world.step(frame=bad)  # the frame alone: its problem must be the one reported
    assert "world frame" in plugin.status_lines()["pipeline"], plugin.status_lines()
    assert plugin._status.frames == 0 and not plugin._faults
    world.step(frame=bad, gaze=[{"topic": "gaze.3d.0.", "timestamp": "x"}, None, 3])
    assert plugin._status.invalid_inputs > 0 and plugin._status.frames == 0 and not plugin._faults


def test_missing_and_mismatched_depth_still_localises_by_pnp(hosts, session):
    world, _eye = hosts
    plugin = world.add(Gaze_Robot_Control, dict(INLINE))
    frame, _ = session.world_frame(0)
    world.step(frame=frame)
    assert "no depth frame" in plugin.status_lines()["pipeline"]
    frame, depth = session.world_frame(1)
    depth.depth_m = depth.depth_m[:100]
    world.step(frame=frame, depth_frame=depth)
    assert "depth frame unusable" in plugin.status_lines()["pipeline"]
    assert plugin._status.frames == 2 and plugin._status.pose_valid, plugin.status_lines()


def test_no_intrinsics_and_wrong_size_intrinsics_are_reported(hosts, session):
    world, _eye = hosts
    plugin = world.add(Gaze_Robot_Control, dict(INLINE))
    world.g_pool.capture.intrinsics = None
    frame, depth = session.world_frame(0)
    world.step(frame=frame, depth_frame=depth)
    assert "no intrinsics" in plugin.status_lines()["pipeline"]
    world.g_pool.capture.intrinsics = pupil_host.Dummy_Camera("x", (1280, 720))
    world.step(frame=frame, depth_frame=depth)
    assert "1280x720" in plugin.status_lines()["pipeline"]
    assert plugin._status.frames == 0
    assert isinstance(world_intrinsics(session.pupil_intrinsics(), session.intrinsics.size), type(session.intrinsics))


def test_bad_openness_messages_on_the_ipc_are_ignored(hosts):
    world, _eye = hosts
    plugin = world.add(Gaze_Robot_Control, dict(INLINE))
    assert world.backbone.wait_for_subscription(datums.OPENNESS_IPC_PREFIX)
    world.backbone.publish({"topic": "gazerobot.eye_openness.0", "eye_id": 0, "valid": True, "openness": "wide"})
    world.backbone.publish({"topic": "gazerobot.eye_openness.1", "eye_id": 1, "valid": False, "reason": "lid"})
    assert wait_until(lambda: "lid" in plugin.status_lines()["eyes"], 5, step=world.step)
    assert "eye0 no openness" in plugin.status_lines()["eyes"]


def test_settings_round_trip_and_bad_settings_do_not_crash(hosts, tmp_path):
    world, _eye = hosts
    plugin = world.add(Gaze_Robot_Control, {"mode": "bogus", "radius_m": "big", "no_such_key": 1,
                                            "blink_profile_path": str(tmp_path / "missing.json"), **INLINE})
    saved = plugin.get_init_dict()
    assert saved["mode"] == "closest_marker" and "no_such_key" not in saved
    assert Gaze_Robot_Control(world.g_pool, **saved).get_init_dict() == saved
    lines = plugin.status_lines()["settings"]
    assert "cannot load blink profile" in lines and "'mode'" in lines and "no_such_key" in lines
    world.step()  # no pipeline, no crash
    assert plugin._runner is None
    assert plugin.set_setting("blink_profile_path", "")
    world.step()
    assert plugin._runner is not None and "Settings OK" in plugin.status_lines()["settings"]
    session = world.close()
    assert session[0][0] == "Gaze_Robot_Control" and session[0][1] == plugin.get_init_dict()


def test_menu_edits_change_settings_and_refuse_bad_values(hosts):
    world, _eye = hosts
    plugin = world.add(Gaze_Robot_Control, dict(INLINE))
    elements = {getattr(e, "attribute_name", getattr(e, "label", None)): e for e in plugin.menu.walk()}
    elements["stability_window_s"].set(1.5)
    elements["mode"].set("gaze_intersection")
    assert plugin.settings.stability_window_s == 1.5 and plugin.settings.mode == "gaze_intersection"
    world.step()
    assert plugin._config.stability.window_s == 1.5 and plugin._config.mode.value == "gaze_intersection"
    elements["tracker_id"].set("bad id!")
    assert plugin.settings.tracker_id == "tracker" and "tracker_id" in plugin.status_lines()["settings"]
    assert Gaze_Robot_Control(world.g_pool, **plugin.get_init_dict()).get_init_dict() == plugin.get_init_dict()


def test_menu_depth_correction_choice_and_polynomial_reach_the_pipeline_and_the_session(hosts):
    world, _eye = hosts
    plugin = world.add(Gaze_Robot_Control, dict(INLINE))
    elements = {getattr(e, "attribute_name", None): e for e in plugin.menu.walk()}
    choice, text = elements["depth_correction_preset"], elements["depth_correction"]
    assert isinstance(choice, pupil_host.Selector) and isinstance(text, pupil_host.Text_Input)
    # By the camera: the host's test source is no D400, so the thesis polynomial is in use and shown.
    assert choice.value == "camera" and text.value == "-0.0158, 0.0798, 0.8361, 0.0933"
    world.step()
    assert plugin._runner.pipeline.config.localizer.correction == DepthCorrection()

    choice.set("identity")  # a D400: no R200 bias to correct
    assert plugin.settings.depth_correction == (1.0, 0.0) and text.value == "1.0, 0.0"
    world.step()
    assert plugin._runner.pipeline.config.localizer.correction.is_identity
    choice.set("thesis")
    assert plugin.settings.depth_correction == THESIS_DEPTH_COEFFICIENTS and choice.value == "thesis"
    choice.set("identity")

    text.set("[0.004, 0.99, 0.012]")  # typed, or pasted from fit-depth's TOML
    assert plugin.settings.depth_correction == (0.004, 0.99, 0.012) and choice.value == "custom"
    choice.set("custom")  # nothing to choose: the field holds it
    assert plugin.settings.depth_correction == (0.004, 0.99, 0.012)
    world.step()
    assert plugin._runner.pipeline.config.localizer.correction.coefficients == (0.004, 0.99, 0.012)
    assert plugin.status_lines()["settings"] == "Settings OK"

    for bad in ("0.004 0.99", "", "1, nan"):
        text.set(bad)
        assert plugin.settings.depth_correction == (0.004, 0.99, 0.012)
        assert "depth_correction" in plugin.status_lines()["settings"], bad
    assert not plugin.set_depth_correction_preset("r300") and "r300" in plugin.status_lines()["settings"]
    assert not plugin._faults
    choice.set("camera")
    assert plugin.settings.depth_correction is None and choice.value == "camera"
    choice.set("custom")  # from "by camera": the coefficients in use become the typed ones
    assert plugin.settings.depth_correction == THESIS_DEPTH_COEFFICIENTS and choice.value == "thesis"
    text.set("[0.004, 0.99, 0.012]")

    session = world.close()  # saved through msgpack, as Pupil does
    assert session[0][1]["depth_correction"] == [0.004, 0.99, 0.012]
    reloaded = Gaze_Robot_Control(world.g_pool, **session[0][1])
    assert reloaded.settings.depth_correction == (0.004, 0.99, 0.012) and reloaded.get_init_dict() == session[0][1]
    reloaded.cleanup()


def test_overlay_draws_markers_gaze_and_the_selected_box(hosts, session):
    world, eye = hosts
    plugin, _ = start(world, eye)
    pupil_host.DRAWN.clear()
    session.run(world, eye)
    assert plugin._overlay.target_id == "marker:7"
    assert len(plugin._overlay.target_segments) == 12
    assert len(plugin._overlay.markers) >= 10
    names = [name for name, _, _ in pupil_host.DRAWN]
    assert "draw_points" in names and names.count("draw_polyline") >= 22
    x, y = plugin._overlay.gaze_px
    assert 0 <= x < session.intrinsics.width and 0 <= y < session.intrinsics.height


def test_openness_parameters_follow_the_blink_profile(hosts, tmp_path):
    world, eye = hosts
    from pupil_plugin.core.blink_profile import BlinkProfile, save_blink_profile
    from pupil_plugin.core.eye_openness import OpennessParams

    _plugin, detector = start(world, eye)
    eye.step()
    assert detector.params == OpennessParams()
    path = save_blink_profile(BlinkProfile(openness=OpennessParams(shade_threshold=0.22)), tmp_path / "p.json")
    _plugin.set_setting("blink_profile_path", str(path))
    world.step()
    assert any(n["subject"] == OPENNESS_PARAMS_SUBJECT for n in world.notifications)
    eye.step()
    assert detector.params.shade_threshold == 0.22
    assert Gaze_Robot_Eye_Openness(eye.g_pool, **detector.get_init_dict()).params.shade_threshold == 0.22


def test_pupil_time_jump_restarts_the_pipeline(hosts, session):
    world, _eye = hosts
    plugin = world.add(Gaze_Robot_Control, dict(INLINE))
    for i in range(2):
        frame, depth = session.world_frame(i)
        world.step(frame=frame, depth_frame=depth)
    first = plugin._runner
    frame, depth = session.world_frame(2)
    frame.timestamp = depth.timestamp = 5.0  # Pupil Remote "T 5": the timebase moved
    world.step(frame=frame, depth_frame=depth)
    assert plugin._runner is not first and plugin._status.frames == 1


def test_available_only_in_captures_world_process(tmp_path):
    host = CaptureHost(tmp_path)
    try:
        assert Gaze_Robot_Control.is_available_within_context(host.g_pool)
        host.g_pool.app = "player"
        assert not Gaze_Robot_Control.is_available_within_context(host.g_pool)
        host.g_pool.app, host.g_pool.process = "capture", "eye0"
        assert not Gaze_Robot_Control.is_available_within_context(host.g_pool)
        assert Gaze_Robot_Control.parse_pretty_class_name() == "Gaze Robot Control"
        assert 0.8 < Gaze_Robot_Control.order < 0.9
    finally:
        host.g_pool.app, host.g_pool.process = "capture", "world"
        host.close()


def test_events_written_by_the_plugin_are_lists_of_packable_dicts(hosts, session):
    world, eye = hosts
    start(world, eye)
    for key, data in {k: v for k, v in world.sent.items()}.items():
        assert isinstance(data, list)
    session_sent = session.run(world, eye)
    assert set(session_sent) <= set(datums.EVENT_KEYS)
    for key, data in session_sent.items():
        for d in data:
            assert isinstance(d["timestamp"], float) and d["topic"].startswith(("gazerobot.", "gazerobot_"))
            assert not d["topic"].startswith(datums.OPENNESS_IPC_PREFIX)  # Capture republishes it: no loop
            msgpack.packb(d, use_bin_type=True)
    assert not any(k in world.sent for k in ("depth", "frame", "pupil", "gaze"))


def test_menu_switches_turn_robot_control_on_and_the_worker_off(hosts):
    world, _eye = hosts
    from test_zenoh_link import free_port

    plugin = world.add(Gaze_Robot_Control, {"zenoh_connect": f"tcp/127.0.0.1:{free_port()}"})
    switches = {e.attribute_name: e for e in plugin.menu.walk() if isinstance(e, pupil_host.Switch)}
    switches["enabled"].click()  # pyglui calls the setter with the int 1
    assert plugin.settings.enabled is True and plugin._link is not None, plugin.status_lines()
    assert plugin.status_lines()["settings"] == "Settings OK"
    switches["worker_thread"].click()  # and with 0
    assert plugin.settings.worker_thread is False
    world.step()
    assert plugin._runner is not None and not plugin._runner.threaded
    switches["enabled"].click()
    assert plugin.settings.enabled is False and plugin._link is None
    assert plugin.get_init_dict()["enabled"] is False  # saved as a bool, as msgpack and the strict reader want


@pytest.mark.parametrize("name, fraction, expected", [
    ("radius_m", 0.0, 0.005), ("radius_m", 1.0, 0.2), ("stability_window_s", 0.0, 0.1),
    ("cone_half_angle_deg", 1.0, 10.0), ("offset_m", 0.02, 0.01), ("stability_window_s", 1.0, 5.0),
    ("eye_status_rate_hz", 1.0, 200.0),
])
def test_every_slider_position_is_accepted_as_the_value_it_shows(hosts, name, fraction, expected):
    world, _eye = hosts
    plugin = world.add(Gaze_Robot_Control, dict(INLINE))
    slider = next(e for e in plugin.menu.walk() if isinstance(e, pupil_host.Slider) and e.attribute_name == name)
    slider.drag_to(fraction)  # pyglui hands float32-limited values: float32(0.005) = 0.004999999888
    assert getattr(plugin.settings, name) == expected, plugin.status_lines()
    assert plugin.status_lines()["settings"] == "Settings OK"
    slider.set(expected)  # typed into the field: pyglui snaps it from the float32 minimum too
    assert getattr(plugin.settings, name) == expected, plugin.status_lines()


def test_the_dummy_intrinsics_warning_stays_until_the_camera_changes(hosts, session):
    world, _eye = hosts
    world.g_pool.capture.intrinsics = pupil_host.Dummy_Camera("cam", session.intrinsics.size)
    plugin = world.add(Gaze_Robot_Control, dict(INLINE))
    frame, depth = session.world_frame(0)
    world.step(frame=frame, depth_frame=depth)
    assert "dummy intrinsics" in plugin.status_lines()["settings"]
    assert plugin.set_setting("offset_m", 0.1)  # a menu change, then more frames (intrinsics cached)
    assert not plugin.set_setting("offset_m", -1.0) and "offset_m" in plugin.status_lines()["settings"]
    for i in range(1, 4):
        frame, depth = session.world_frame(i)
        world.step(frame=frame, depth_frame=depth)
    assert "dummy intrinsics" in plugin.status_lines()["settings"]
    world.g_pool.capture.intrinsics = session.pupil_intrinsics()  # calibrated camera: the warning goes
    frame, depth = session.world_frame(4)
    world.step(frame=frame, depth_frame=depth)
    assert "dummy intrinsics" not in plugin.status_lines()["settings"]


def test_by_default_a_d400_gets_no_correction_once_its_name_is_known(hosts, session):
    world, _eye = hosts
    plugin = world.add(Gaze_Robot_Control, dict(INLINE))
    frame, depth = session.world_frame(0)
    world.step(frame=frame, depth_frame=depth)
    assert plugin._runner.pipeline.config.localizer.correction == DepthCorrection(THESIS_DEPTH_COEFFICIENTS)
    world.g_pool.capture.device_name = "Intel RealSense D435"  # the RealSense source came online
    for i in (1, 2):
        frame, depth = session.world_frame(i)
        world.step(frame=frame, depth_frame=depth)
    assert plugin._runner.pipeline.config.localizer.correction.is_identity
    elements = {getattr(e, "attribute_name", None): e for e in plugin.menu.walk()}
    assert elements["depth_correction_preset"].value == "camera" and elements["depth_correction"].value == "1.0, 0.0"
    assert "R200" not in plugin.status_lines()["settings"]
    assert plugin.settings.depth_correction is None and plugin.get_init_dict()["depth_correction"] is None


def test_a_d400_with_the_thesis_r200_correction_is_warned_about_until_it_is_changed(hosts, session):
    world, _eye = hosts
    world.g_pool.capture.device_name = "Intel RealSense D435"
    # Chosen explicitly (a session of this version: one of version 1 held Eq. 4.1 as its default).
    plugin = world.add(Gaze_Robot_Control, dict(INLINE, depth_correction=list(THESIS_DEPTH_COEFFICIENTS),
                                                settings_version=2))
    frame, depth = session.world_frame(0)
    world.step(frame=frame, depth_frame=depth)
    assert "R200 polynomial" in plugin.status_lines()["settings"]
    assert "Intel RealSense D435" in plugin.status_lines()["settings"]
    assert plugin.set_setting("depth_correction", (1.0, 0.0))  # none: the camera's own depth
    frame, depth = session.world_frame(1)
    world.step(frame=frame, depth_frame=depth)
    assert "R200" not in plugin.status_lines()["settings"]


def test_set_properties_without_the_detector_class_name_is_ignored_as_in_pupil(hosts, caplog):
    world, eye = hosts
    _plugin, detector = start(world, eye)
    shade = detector.params.shade_threshold
    eye.g_pool.ipc_pub.notify({"subject": "pupil_detector.set_properties", "values": {"shade_threshold": 0.3}})
    with caplog.at_level("ERROR", logger="pupil_host"):
        eye.step()
    assert detector.params.shade_threshold == shade
    assert "Malformed notification" in caplog.text
    eye.g_pool.ipc_pub.notify({"subject": "pupil_detector.set_properties", "values": {"shade_threshold": 0.3},
                               "detector_plugin_class_name": type(detector).__name__})
    eye.step()
    assert detector.params.shade_threshold == 0.3
