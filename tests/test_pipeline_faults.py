"""Faults and bad input through the one pipeline (``pupil_plugin.core.pipeline``), on simulator data.

The stream: the simulator's thesis scene seen from the default head pose (one rendered RGB-D frame at 848×480,
repeated at 15 FPS), a user fixating marker #7 who double-blinks at 2.5 s and at 5.5 s; eye0 at 120 Hz with the
simulator's eye video, Pupil 2D/3D datums and gaze datums; eye openness computed from the rendered eye frames.
Undisturbed, it gives exactly one goal per double blink (the control test). Each fault is then applied to it:

- the eye-openness stream is absent (the eye-process plugin is not running);
- depth is missing (None, or all zeros) for 2.5 s around the first double blink, then back;
- garbage: wrong dtypes and sizes, NaN depth, non-finite times, out-of-order frames, random bytes in gaze dicts,
  huge arrays, stale eye samples.

What must hold every time: no exception, never a goal that the undisturbed stream would not have given, a reason
for what was dropped, and the commands after the fault work again.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field, replace

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from pupil_plugin.core.eye_events import openness_from_eye_frames
from pupil_plugin.core.pipeline import Pipeline, PipelineConfig, PipelineStatus, WorldFrame
from pupil_plugin.core.workspace import default_workspace_path, load_workspace
from pupil_plugin.simulator.blinks import closure_at, commanded_double_blink
from pupil_plugin.simulator.eye_camera import EyeCamera
from pupil_plugin.simulator.gaze import Fixation, GazeNoise, gaze_datums, gaze_trace, observe_pupil, pupil_datums
from pupil_plugin.simulator.head_motion import EYE_CENTER_CAMERA_M, default_head_pose
from pupil_plugin.simulator.render_world import WorldRenderer
from pupil_plugin.simulator.scene import default_scene_path, load_scene
from pupil_plugin.simulator.world_camera import d435
from shared.messages import GoalMethod, HeadsetPose

T0_S = 1000.0
DURATION_S = 7.5
WORLD_FPS = 15.0
EYE_HZ = 120.0
BLINKS_AT_S = (2.5, 5.5)  # relative to T0_S
TARGET = 7
GAP_S = (2.0, 4.5)  # depth missing: covers the first double blink and its decision


@dataclass(frozen=True, eq=False)
class Stream:
    workspace: object
    bgr: np.ndarray
    depth_m: np.ndarray
    intrinsics: object
    world_t: np.ndarray
    gaze: list
    openness: list
    pupil_2d: list


@pytest.fixture(scope="module")
def stream() -> Stream:
    rng = np.random.default_rng(3)
    workspace = load_workspace(default_workspace_path())
    T_world_camera = default_head_pose()
    rendered = WorldRenderer(load_scene(default_scene_path()), d435((848, 480)).color,
                             rng=np.random.default_rng(3)).render(T_world_camera)
    eye_t = T0_S + np.arange(0.0, DURATION_S, 1.0 / EYE_HZ)
    eye = EyeCamera(0)
    fixations = [Fixation(T0_S, T0_S + DURATION_S + 1.0, workspace.static_marker(TARGET).center_world_m,
                          f"marker:{TARGET}")]
    trace = gaze_trace(eye_t, np.repeat(T_world_camera[None], len(eye_t), 0), fixations,
                       eye_center_camera_m=EYE_CENTER_CAMERA_M[0], noise=GazeNoise(), rng=rng)
    blinks = [b for at in BLINKS_AT_S for b in commanded_double_blink(T0_S + at, rng=rng)]
    closure = closure_at(eye_t, blinks)
    observations = observe_pupil(eye, trace, closure, rng=rng)
    pupil_2d, pupil_3d = pupil_datums(eye, observations, eye_t)
    frames = ((t, eye.render(observations.projection, closure, i, noise_index=i)) for i, t in enumerate(eye_t))
    openness = [s for s in openness_from_eye_frames(frames, pupil_2d, eye_id=0) if s]
    return Stream(workspace, rendered.bgr, rendered.depth_m, rendered.intrinsics,
                  T0_S + np.arange(0.0, DURATION_S, 1.0 / WORLD_FPS),
                  gaze_datums(eye, pupil_3d, rendered.intrinsics), openness, pupil_2d)


@dataclass
class Run:
    pipeline: Pipeline
    goals: list = field(default_factory=list)
    refusals: list = field(default_factory=list)
    poses: list = field(default_factory=list)
    eye_statuses: list = field(default_factory=list)
    status_after: dict = field(default_factory=dict)  #: world frame time -> PipelineStatus after it

    def collect(self, out) -> None:
        self.goals += out.goals
        self.refusals += out.refusals
        self.poses += out.headset_poses
        self.eye_statuses += out.eye_statuses


def run(stream: Stream, *, mode: str = "closest_marker", openness: bool = True, depth_for=None,
        inject=None, prepare: bool = False, lead_s: float = 0.0) -> Run:
    """Feed the stream as a live host does: per world frame, the eye samples up to it (``lead_s`` past it: a host
    whose frames arrive later than the eye data), then the frame.

    ``depth_for(t)`` replaces the frame's depth; ``inject(pipeline, t)`` adds inputs just before frame ``t``;
    ``prepare`` calls ``Pipeline.prepare`` with the camera first.
    """
    pipeline = Pipeline(PipelineConfig(workspace=stream.workspace, mode=mode))
    if prepare:
        pipeline.prepare(stream.intrinsics)
    result = Run(pipeline)
    samples = stream.openness if openness else []
    o = g = 0
    for t in stream.world_t:
        while o < len(samples) and samples[o].t_pupil_s <= t + lead_s:
            pipeline.add_eye_openness(samples[o])
            o += 1
        while g < len(stream.gaze) and stream.gaze[g]["timestamp"] <= t + lead_s:
            pipeline.add_gaze(stream.gaze[g])
            g += 1
        if inject is not None:
            inject(pipeline, float(t))
        depth = stream.depth_m if depth_for is None else depth_for(float(t))
        pipeline.add_world_frame(WorldFrame(float(t), stream.bgr, depth, stream.intrinsics))
        result.collect(pipeline.process())
        result.status_after[float(t)] = pipeline.status
    result.collect(pipeline.process(flush=True))
    return result


@pytest.fixture(scope="module")
def undisturbed(stream) -> Run:
    return run(stream)


def goal_times(goals) -> list[float]:
    return [g.t_unix_ns / 1e9 for g in goals]  # unix_minus_pupil_s = 0: Unix seconds are Pupil seconds here


def same_goals(a, b, *, tol_m: float = 0.0) -> bool:
    """Same targets decided at the same moments, positions within ``tol_m`` (0: identical)."""
    return [(g.target_id, g.t_unix_ns) for g in a] == [(g.target_id, g.t_unix_ns) for g in b] and all(
        math.dist(x.position_m, y.position_m) <= tol_m for x, y in zip(a, b))


# --- the control ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("mode", ["closest_marker", "gaze_intersection"])
def test_the_undisturbed_stream_gives_one_goal_per_double_blink(stream, mode):
    result = run(stream, mode=mode)
    assert len(result.goals) == len(BLINKS_AT_S) and not result.refusals, result.refusals
    for goal, at in zip(result.goals, BLINKS_AT_S):
        assert 0.5 < goal.t_unix_ns / 1e9 - (T0_S + at) < 2.0  # decided after the blinks' post window
        assert goal.method is GoalMethod(mode)
    expected = stream.workspace.goal_world(TARGET)[:3, 3]
    if mode == "gaze_intersection":  # 0.15 m out of the table at marker #7's centre
        expected = stream.workspace.static_marker(TARGET).center_world_m + (0.0, 0.0, 0.15)
    for goal in result.goals:
        assert np.linalg.norm(np.subtract(goal.position_m, expected)) < 0.06  # gaze bias ~1° at 2.3 m
    assert result.pipeline.status.invalid_inputs == 0


# --- eye-openness stream absent ------------------------------------------------------------------------------


def test_preparing_for_the_camera_does_the_first_frames_work_and_changes_no_result(stream, undisturbed):
    from pupil_plugin.core import gaze_intersection

    gaze_intersection._ray_planes.cache_clear()
    prepared = Pipeline(PipelineConfig(workspace=stream.workspace))
    prepared.prepare(stream.intrinsics)
    assert gaze_intersection._ray_planes.cache_info().currsize == 1  # the rays are there before any frame
    again = run(stream, prepare=True)
    assert gaze_intersection._ray_planes.cache_info().misses == 1
    assert (again.goals, again.poses, again.eye_statuses) == (undisturbed.goals, undisturbed.poses,
                                                              undisturbed.eye_statuses)
    with pytest.raises(ValueError, match="CameraIntrinsics"):
        prepared.prepare("not a camera")


def test_without_the_eye_openness_stream_there_is_no_blink_no_command_and_no_goal(stream):
    result = run(stream, openness=False)
    assert result.goals == [] and result.refusals == []
    assert not any(s.blink or s.double_blink or s.command or s.is_closed for s in result.eye_statuses)
    # everything that does not need the eyelids still works: it is the stream's absence, nothing else
    status = result.pipeline.status
    assert status.pose_valid and status.fixating and status.gaze_point_world_m is not None
    assert status.last_goal is None and status.last_refusal == "" and status.invalid_inputs == 0
    assert len(result.eye_statuses) == fed_gaze(stream)


def fed_gaze(stream: Stream) -> int:
    """Gaze samples ``run`` feeds: those up to the last world frame."""
    return sum(g["timestamp"] <= stream.world_t[-1] for g in stream.gaze)


def test_without_world_frames_eye_inputs_are_handled_not_kept():
    # The world camera stopped (unplugged, or Capture without one): beyond 1000 waiting eye inputs the oldest are
    # handled without a frame, and gaze kept for the next frame is only what it could use. Before, every input
    # waited for the next frame: memory grew with the outage and the first frame back paid for all of it at once.
    pipeline = Pipeline(PipelineConfig(workspace=load_workspace(default_workspace_path())))
    statuses, waiting, pending = 0, [], []
    for i in range(3000):  # 15 s of gaze at 200 Hz, no world frame
        t = T0_S + i / 200
        pipeline.add_gaze({"topic": "gaze.3d.0.", "timestamp": t, "confidence": 0.9, "norm_pos": [0.5, 0.5],
                           "gaze_point_3d": [0.0, 0.0, 1000.0], "gaze_normal_3d": [0.0, 0.0, 1.0],
                           "eye_center_3d": [20.0, 0.0, 0.0]})
        out = pipeline.process()
        statuses += len(out.eye_statuses)
        waiting.append(len(pipeline._queue))
        pending.append(len(pipeline._pending_gaze))
    assert max(waiting) == 1000 and max(pending) <= 0.2 * 200 + 1  # max_gaze_gap_s of gaze at most
    assert statuses == 3000 - waiting[-1]  # every handled sample has its status, in order, none is lost
    assert statuses + len(pipeline.process(flush=True).eye_statuses) == 3000


def test_one_eye_input_from_the_future_does_not_reorder_the_rest(stream):
    # Eye data arriving 0.1 s ahead of the frames (more than a frame interval, as Capture's runner and Player's gaze
    # window can deliver it), and one gaze datum stamped an hour ahead (a clock glitch). A time-based backstop let
    # that datum hand every later eye input over before its frame (most frames then met later gaze); the
    # count-based one lets it wait and changes no other output.
    def future(pipeline, t):
        if abs(t - (T0_S + 1.0)) < 1e-9:
            pipeline.add_gaze(dict(stream.gaze[0], timestamp=T0_S + 3600.0))

    reference = run(stream, lead_s=0.1)
    result = run(stream, inject=future, lead_s=0.1)
    assert same_goals(result.goals, reference.goals)
    assert result.eye_statuses[:-1] == reference.eye_statuses
    # Each frame still meets the gaze of its own time (handled before it), not the gaze after it.
    points = {t: s.gaze_point_world_m for t, s in result.status_after.items()}
    assert points == {t: s.gaze_point_world_m for t, s in reference.status_after.items()}


def test_the_capture_plugin_says_the_eye_process_plugin_is_missing(tmp_path):
    """Pupil data arrives but no openness: the world plugin's menu names the missing eye plugin, no goal."""
    import pupil_host

    pupil_host.install()
    from pupil_plugin import pupil_datums as datums
    from pupil_plugin.capture_plugin import Gaze_Robot_Control

    session = pupil_host.SimulatedSession(seed=2)
    world = pupil_host.CaptureHost(tmp_path)
    try:
        world.set_capture(intrinsics=session.pupil_intrinsics(), frame_size=session.intrinsics.size)
        plugin = world.add(Gaze_Robot_Control, {"worker_thread": False})
        sent, g, p = [], 0, 0
        for i, t in enumerate(session.world_t):
            gaze, pupil = [], []
            while g < len(session.gaze) and session.gaze[g]["timestamp"] <= t:
                gaze.append(session.gaze[g])
                g += 1
            while p < len(session.pupil_2d) and session.pupil_2d[p]["timestamp"] <= t:
                pupil.append(session.pupil_2d[p])
                p += 1
            frame, depth = session.world_frame(i)
            sent.append(world.step(frame=frame, depth_frame=depth, gaze=gaze, pupil=pupil))
        lines = plugin.status_lines()
        assert "eye0: pupil data but no openness (is the 'Gaze Robot eye openness' detector on?)" in lines["eyes"]
        assert not any(out.get(datums.GOAL_KEY) for out in sent)
        assert plugin._status.pose_valid and plugin._status.frames == len(session.world_t)
    finally:
        world.close()


# --- depth missing for a while -------------------------------------------------------------------------------


def in_gap(t: float) -> bool:
    return T0_S + GAP_S[0] <= t < T0_S + GAP_S[1]


@pytest.mark.parametrize("missing, reason", [
    ("none", "no depth in this frame"),
    ("zeros", "no valid depth near the gaze ray"),
])
def test_depth_missing_for_a_while_gives_no_goal_with_a_reason_then_recovers(stream, missing, reason):
    blank = np.zeros_like(stream.depth_m)
    result = run(stream, mode="gaze_intersection",
                 depth_for=lambda t: (None if missing == "none" else blank) if in_gap(t) else stream.depth_m)
    gap = {t: s for t, s in result.status_after.items() if in_gap(t)}
    # every frame in the gap says why there is no gaze point; where the gaze itself was usable, it is the depth
    assert all(s.gaze_reason for s in gap.values())
    assert sum(s.gaze_reason == reason for s in gap.values()) >= 0.8 * len(gap), {s.gaze_reason for s in gap.values()}
    # the double blink inside the gap is refused with the reason, none is executed there
    assert len(result.refusals) == 1 and "gaze point not stable" in result.refusals[0].reason
    assert in_gap(result.refusals[0].t_pupil_s)
    assert all(not in_gap(t) for t in goal_times(result.goals))
    # the headset pose keeps going without depth (PnP), and after the gap everything is as before
    assert all(s.pose_valid for s in gap.values())
    after = [s for t, s in result.status_after.items() if t >= T0_S + GAP_S[1]]
    assert not any(s.gaze_reason == reason for s in after)
    assert sum(s.gaze_reason == "" for s in after) > 0.7 * len(after)
    # the same goal as without the gap, but for a smoothed pose that went through PnP frames: within a millimetre
    assert len(result.goals) == 1
    assert same_goals(result.goals, run(stream, mode="gaze_intersection").goals[1:], tol_m=1e-3)
    assert result.pipeline.status.invalid_inputs == 0


# --- garbage -------------------------------------------------------------------------------------------------


def _garbage_frames(stream: Stream):
    """(name, WorldFrame or other object, where its reason shows up, a fragment of the reason)."""
    bgr, depth, K = stream.bgr, stream.depth_m, stream.intrinsics
    rng = np.random.default_rng(7)
    return [
        ("float colour", lambda t: WorldFrame(t, bgr.astype(np.float32), depth, K), "invalid", "must be uint8"),
        ("colour of the wrong size", lambda t: WorldFrame(t, bgr[:240], depth, K), "invalid", "(240, 848, 3)"),
        ("five-channel colour", lambda t: WorldFrame(t, np.zeros((480, 848, 5), np.uint8), depth, K), "invalid",
         "(480, 848, 5)"),
        ("colour not an array", lambda t: WorldFrame(t, bgr[:2].tolist(), depth, K), "invalid", "got list"),
        ("huge colour", lambda t: WorldFrame(t, np.zeros((2160, 3840, 3), np.uint8),
                                             np.zeros((2160, 3840), np.float32), K), "invalid", "(2160, 3840, 3)"),
        ("integer depth", lambda t: WorldFrame(t, bgr, (depth * 1000).astype(np.uint16), K), "invalid",
         "float metres"),
        ("depth of the wrong size", lambda t: WorldFrame(t, bgr, depth[:, :400], K), "invalid", "(480, 400)"),
        ("three-channel depth", lambda t: WorldFrame(t, bgr, np.dstack([depth] * 3), K), "invalid",
         "(480, 848, 3)"),
        ("random image and depth", lambda t: WorldFrame(t, rng.integers(0, 256, bgr.shape, dtype=np.uint8),
                                                        rng.random(depth.shape, dtype=np.float32) * 5, K),
         "pose", "no markers"),
        ("no intrinsics", lambda t: WorldFrame(t, bgr, depth, None), "invalid", "intrinsics"),
        ("not a frame", lambda t: {"t": t, "bgr": b"\x00" * 16}, "invalid", "must be a WorldFrame"),
        ("NaN time", lambda t: WorldFrame(math.nan, bgr, depth, K), "invalid", "not a finite number"),
        ("infinite time", lambda t: WorldFrame(math.inf, bgr, depth, K), "invalid", "not a finite number"),
        ("time as text", lambda t: WorldFrame(str(t), bgr, depth, K), "invalid", "not a finite number"),
        ("frame from the past", lambda t: WorldFrame(t - 1.0, bgr, depth, K), "invalid", "not after the previous"),
    ]


def test_garbage_world_frames_are_refused_with_a_reason_and_change_no_goal(stream, undisturbed):
    cases = _garbage_frames(stream)
    period = 1.0 / WORLD_FPS
    # one case per frame interval from 0.3 s on, just before a valid frame: every phase of a command is hit
    slots = {round(float(stream.world_t[4 + 6 * k]), 6): case for k, case in enumerate(cases)}
    seen = {}

    def inject(pipeline, t):
        case = slots.get(round(t, 6))
        if case is None:
            return
        name, make, where, fragment = case
        before_invalid, before_frames = pipeline.status.invalid_inputs, pipeline.status.frames
        pipeline.add_world_frame(make(t - period / 2))
        out = pipeline.process()
        status: PipelineStatus = pipeline.status
        seen[name] = (where, fragment, status, out, before_invalid, before_frames)

    result = run(stream, inject=inject)
    assert len(seen) == len(cases)
    for name, (where, fragment, status, out, before_invalid, before_frames) in seen.items():
        assert out.goals == (), name
        if where == "invalid":
            assert status.invalid_inputs == before_invalid + 1 and fragment in status.last_invalid_input, name
        else:  # the frame was taken, localisation said why it gave no pose
            pose = out.headset_poses[-1]
            assert isinstance(pose, HeadsetPose) and not pose.valid and fragment in pose.reason, (name, pose.reason)
            assert fragment in status.pose_reason and status.frames == before_frames + 1, name
    assert same_goals(result.goals, undisturbed.goals)


def test_unusable_colour_images_are_counted_as_invalid_inputs(stream):
    pipeline = Pipeline(PipelineConfig(workspace=stream.workspace))
    pipeline.add_world_frame(WorldFrame(T0_S, stream.bgr.astype(np.float32), stream.depth_m, stream.intrinsics))
    pipeline.process()
    assert pipeline.status.invalid_inputs == 1


def _garbage_gaze(base: dict):
    def with_(**changes):
        datum = dict(base)
        datum.update(changes)
        return datum

    rnd = np.random.default_rng(11)
    noise = lambda n: bytes(rnd.integers(0, 256, n, dtype=np.uint8))  # noqa: E731
    return [
        (noise(64), "must be a mapping"),
        (None, "must be a mapping"),
        ([base], "must be a mapping"),
        ({noise(4): noise(8) for _ in range(6)}, "'timestamp'"),
        (with_(timestamp=noise(8)), "'timestamp'"),
        (with_(timestamp=math.nan), "'timestamp'"),
        (with_(timestamp=-math.inf), "'timestamp'"),
        (with_(timestamp=True), "'timestamp'"),
        (with_(confidence=noise(8)), "'confidence'"),
        (with_(confidence=math.nan), "'confidence'"),
        (with_(confidence=7.0), "'confidence' must be in [0, 1]"),
        (with_(norm_pos=noise(16)), "'norm_pos'"),
        (with_(norm_pos=list(range(1_000_000))), "'norm_pos'"),
        (with_(gaze_normal_3d=[math.nan, 0.0, 1.0]), "'gaze_normal_3d'"),
        (with_(gaze_normal_3d=np.zeros((1000, 1000))), "'gaze_normal_3d'"),
        (with_(eye_center_3d=[math.inf, 0.0, 0.0]), "'eye_center_3d'"),
        (with_(eye_center_3d=noise(3).decode("latin-1")), "'eye_center_3d'"),
    ]


def test_garbage_gaze_datums_are_counted_with_reasons_and_change_no_goal(stream, undisturbed):
    cases = _garbage_gaze(stream.gaze[0])
    reasons = []

    def inject(pipeline, t):
        if cases and t >= T0_S + 0.5:
            datum, fragment = cases.pop()
            before = pipeline.status.invalid_inputs
            pipeline.add_gaze(datum)
            reasons.append((fragment, pipeline.status.last_invalid_input, pipeline.status.invalid_inputs - before))

    result = run(stream, inject=inject)
    assert len(reasons) == len(_garbage_gaze(stream.gaze[0]))
    for fragment, reason, counted in reasons:
        assert counted == 1 and fragment in reason[:300], (fragment, reason[:300])
    assert same_goals(result.goals, undisturbed.goals)
    assert len(result.eye_statuses) == fed_gaze(stream)  # none of the garbage became a sample


def test_a_huge_gaze_datum_is_named_not_dumped(stream):
    pipeline = Pipeline(PipelineConfig(workspace=stream.workspace))
    pipeline.add_gaze({**stream.gaze[0], "norm_pos": list(range(1_000_000))})
    assert pipeline.status.invalid_inputs == 1 and len(pipeline.status.last_invalid_input) < 1000


_GAZE_KEYS = ("timestamp", "confidence", "norm_pos", "gaze_normal_3d", "eye_center_3d", "gaze_normals_3d",
              "eye_centers_3d", "topic")
_ANY = st.one_of(st.none(), st.booleans(), st.integers(), st.floats(), st.binary(max_size=32), st.text(max_size=8),
                 st.lists(st.floats(), max_size=5), st.dictionaries(st.integers(0, 2), st.lists(st.floats(),
                                                                                                max_size=4)))


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(datum=st.dictionaries(st.one_of(st.sampled_from(_GAZE_KEYS), st.text(max_size=6)), _ANY, max_size=8))
def test_any_gaze_dict_is_either_a_sample_or_a_counted_refusal(stream, datum):
    pipeline = Pipeline(PipelineConfig(workspace=stream.workspace))
    pipeline.add_gaze(datum)
    status = pipeline.status
    assert (status.invalid_inputs, bool(status.last_invalid_input)) in ((0, False), (1, True))


def test_garbage_eye_openness_is_counted_with_a_reason(stream, undisturbed):
    good = stream.openness[0]
    cases = [None, {"t_pupil_s": T0_S, "openness": 0.0}, b"\x00\x01", replace(good, t_pupil_s=math.nan),
             replace(good, t_pupil_s=math.inf), "closed"]
    counted = []

    def inject(pipeline, t):
        if cases and t >= T0_S + 1.0:
            before = pipeline.status.invalid_inputs
            pipeline.add_eye_openness(cases.pop())
            counted.append((pipeline.status.invalid_inputs - before, pipeline.status.last_invalid_input))

    result = run(stream, inject=inject)
    assert len(counted) == 6 and all(n == 1 and "eye openness must be" in reason for n, reason in counted)
    assert same_goals(result.goals, undisturbed.goals)


def test_a_stale_gaze_sample_costs_at_most_the_command_in_progress_and_says_why(stream, undisturbed):
    def inject(pipeline, t):
        if abs(t - (T0_S + 2.6)) < 0.5 / WORLD_FPS:  # during the first double blink, a sample from 2.5 s ago
            pipeline.add_gaze(stream.gaze[12])

    result = run(stream, inject=inject)
    assert same_goals(result.goals, undisturbed.goals[1:])
    assert len(result.refusals) == 1 and "confident gaze samples before the first blink" in result.refusals[0].reason


def test_a_stale_eye_openness_sample_never_makes_a_command_and_the_next_one_works(stream, undisturbed):
    def inject(pipeline, t):
        if abs(t - (T0_S + 2.6)) < 0.5 / WORLD_FPS:
            pipeline.add_eye_openness(stream.openness[10])

    result = run(stream, inject=inject)
    assert len(result.goals) >= 1 and same_goals(result.goals, undisturbed.goals[-len(result.goals):])


def test_a_stream_of_nothing_but_garbage_never_gives_a_goal(stream):
    pipeline = Pipeline(PipelineConfig(workspace=stream.workspace))
    rng = np.random.default_rng(5)
    frames = _garbage_frames(stream)
    gaze = _garbage_gaze(stream.gaze[0])
    counted = 0
    for k in range(2 * len(frames)):
        pipeline.add_world_frame(frames[k % len(frames)][1](T0_S + k / 30))
        for datum, _ in gaze:
            pipeline.add_gaze(datum)
            counted += 1
        pipeline.add_eye_openness(replace(stream.openness[k], t_pupil_s=math.nan))
        pipeline.add_eye_openness(stream.openness[k] if rng.random() < 0.5 else os.urandom(8))
        out = pipeline.process()
        assert out.goals == ()
    out = pipeline.process(flush=True)
    assert out.goals == () and pipeline.status.last_goal is None
    assert pipeline.status.invalid_inputs > counted  # every gaze datum above, plus the bad frames and openness


@pytest.mark.parametrize("kind", ["gaze", "world"])
def test_an_absurd_but_finite_time_is_refused_not_a_crash(stream, kind):
    pipeline = Pipeline(PipelineConfig(workspace=stream.workspace))
    if kind == "gaze":
        pipeline.add_gaze({**stream.gaze[0], "timestamp": 1e300})
    else:
        pipeline.add_world_frame(WorldFrame(1e300, stream.bgr, stream.depth_m, stream.intrinsics))
    pipeline.process(flush=True)
    assert pipeline.status.invalid_inputs == 1



@pytest.mark.parametrize("gap_s", [-1.0, 0.0, math.nan, math.inf])
def test_a_gaze_gap_that_no_gaze_fits_in_is_refused_naming_max_gaze_gap_s(gap_s):
    # -1 was accepted: every frame then had no recent gaze, so there was never a gaze point and never a goal
    workspace = load_workspace(default_workspace_path())
    with pytest.raises(ValueError, match="max_gaze_gap_s must be a positive number of seconds"):
        PipelineConfig(workspace=workspace, max_gaze_gap_s=gap_s)
