"""One pipeline: the Capture plugin, run live in the Pupil host harness, and ``gaze-robot replay`` of the recording
made from the same session produce the same goal."""

from __future__ import annotations

import dataclasses
import shutil

import numpy as np
import pytest

import pupil_host
from pupil_host import CaptureHost, EyeHost, SimulatedSession, link_hosts

pupil_host.install()

from pupil_plugin import pupil_datums as datums  # noqa: E402
from pupil_plugin.capture_plugin import Gaze_Robot_Control  # noqa: E402
from pupil_plugin.eye_plugin import Gaze_Robot_Eye_Openness  # noqa: E402
from pupil_plugin.recording import RecordingWriter  # noqa: E402
from pupil_plugin.replay import run_replay  # noqa: E402
from pupil_plugin.replay_config import ReplayConfig  # noqa: E402
from shared.messages import GoalPose  # noqa: E402


@pytest.fixture(scope="module")
def live(tmp_path_factory):
    """The plugin's goal, its pipeline, and a full recording of the session (harness events + video, depth, gaze)."""
    root = tmp_path_factory.mktemp("live")
    session = SimulatedSession(seed=1)
    world = CaptureHost(root / "user")
    eye = EyeHost(root / "user", 0, backbone=world.backbone, get_timestamp=world.g_pool.get_timestamp)
    link_hosts(world, eye)
    world.set_capture(intrinsics=session.pupil_intrinsics(), frame_size=session.intrinsics.size)
    try:
        plugin = world.add(Gaze_Robot_Control, {"worker_thread": False})
        eye.add(Gaze_Robot_Eye_Openness)
        assert world.backbone.wait_for_subscription(datums.OPENNESS_IPC_PREFIX)
        world.start_recording(root / "events")
        sent = session.run(world, eye)
        world.stop_recording()
        pipeline = plugin._runner.pipeline
        config, offset = pipeline.config, pipeline.unix_minus_pupil_s
    finally:
        eye.close()
        world.close()
    goals = [datums.message_from_datum(d, GoalPose) for d in sent.get(datums.GOAL_KEY, [])]

    rec = root / "rec"
    t0 = float(session.world_t[0])
    with RecordingWriter(rec, start_time_system_s=t0 + offset, start_time_synced_s=t0) as writer:
        writer.add_video("world", frame_size=session.intrinsics.size, fps=30.0, intrinsics=session.intrinsics)
        writer.add_depth(frame_size=session.intrinsics.size)
        for t in session.world_t:
            writer.write_frame("world", session.bgr, float(t))
            writer.write_depth_m(session.depth_m, float(t))
        for g in session.gaze:
            writer.append("gaze", g)
    for suffix in (".pldata", "_timestamps.npy"):  # what the eye plugin measured live, as Capture recorded it
        shutil.copy(root / "events" / f"{datums.OPENNESS_KEY}{suffix}", rec)
    return goals, config, rec


def test_the_replay_of_the_session_gives_the_plugins_goal(live):
    goals, config, rec = live
    assert len(goals) == 1
    result = run_replay(rec, dataclasses.replace(ReplayConfig.defaults(), pipeline=config, openness="recorded"))
    assert result.notes == ()
    (goal,) = result.goals
    (expected,) = goals
    assert goal.target_id == expected.target_id == "marker:7"
    assert goal.position_m == expected.position_m and goal.orientation_wxyz == expected.orientation_wxyz
    assert goal.sequence == expected.sequence
    # The same decision instant; Unix time only through the recording's start times (float rounding).
    assert abs(goal.t_unix_ns - expected.t_unix_ns) < 1000
    assert np.isclose(goal.quality, expected.quality, atol=0.1)  # gaze spread seen through a lossy world video
