"""The angular fixation method (``"fixation": {"method": "angular"}``) through the pipeline and the replay: the
pipeline hands the fixation detector the world intrinsics (``prepare`` or the first world frame), gaze before them
is "not fixating" with a reason, and a simulator recording gives the weighted method's goals."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest
from scipy.spatial.distance import pdist

from pupil_plugin.core.blink_profile import BlinkProfile, load_blink_profile
from pupil_plugin.core.camera import CameraIntrinsics
from pupil_plugin.core.fixation_detector import FixationParams, rays_from_norm_pos
from pupil_plugin.core.pipeline import Pipeline, PipelineConfig, WorldFrame
from pupil_plugin.core.workspace import default_workspace_path, load_workspace
from pupil_plugin.replay import run_replay
from pupil_plugin.replay_config import ReplayConfig
from pupil_plugin.simulator.ground_truth import read_ground_truth
from shared.geometry import matrix_from_quat
from test_replay import simulate

WORLD = CameraIntrinsics(640, 360, np.array([[450.0, 0, 320.0], [0, 450.0, 180.0], [0, 0, 1]]),
                         np.array([0.08, -0.15, 0.0, 0.0, 0.05]))
#: The simulator's gaze has 1° RMS white jitter: a still window's rays span 4–5° (max pairwise angle over
#: 120 samples), so Pupil's 3°, tuned for Pupil Core's far finer sample-to-sample precision, never fixates on it.
SIM_MAX_DISPERSION_DEG = 7.0


def angular_profile(max_dispersion_deg: float = 3.0) -> BlinkProfile:
    return BlinkProfile(fixation=FixationParams(method="angular", max_dispersion_deg=max_dispersion_deg))


def gaze(t: float, norm_pos, confidence: float = 0.95) -> dict:
    return {"topic": "gaze.2d.0.", "timestamp": float(t), "confidence": confidence, "norm_pos": list(norm_pos)}


def frame(t: float) -> WorldFrame:
    return WorldFrame(float(t), np.zeros((WORLD.height, WORLD.width), np.uint8), None, WORLD)


def still_gaze(t0: float, t1: float, rng, *, noise: float = 0.002) -> list[dict]:
    return [gaze(t, 0.5 + rng.normal(0, noise, 2)) for t in np.arange(t0, t1, 1 / 120)]


def pdist_max_angle_deg(datums: list[dict], t: float) -> float:
    """Independent oracle: the largest pairwise angle of the window's rays (the one sample at or before the
    horizon included, as the detector keeps it)."""
    times = np.array([d["timestamp"] for d in datums if d["timestamp"] <= t])
    first = max(0, int(np.searchsorted(times, t - 1.0, side="right")) - 1)
    norm = [d["norm_pos"] for d in datums[first:len(times)]]
    cosine = 1.0 - pdist(rays_from_norm_pos(norm, WORLD), "cosine")
    return float(np.degrees(np.arccos(np.clip(cosine, -1.0, 1.0))).max())


@pytest.fixture(scope="module")
def workspace():
    return load_workspace(default_workspace_path())


# --- the pipeline --------------------------------------------------------------------------------------------------


def test_the_pipeline_builds_with_the_documented_angular_profile(workspace, tmp_path):
    path = tmp_path / "profile.json"
    path.write_text(json.dumps({"format": "gaze-robot-blink-profile", "version": 1, "fixation": {"method": "angular"}}))
    pipeline = Pipeline(PipelineConfig(workspace=workspace, profile=load_blink_profile(path)))
    assert pipeline.eye_events.fixation.params.method == "angular"


def test_gaze_before_the_first_frame_is_not_fixating_with_a_reason_then_the_frame_brings_the_intrinsics(workspace):
    rng = np.random.default_rng(0)
    datums = still_gaze(0.0, 1.6, rng)
    pipeline = Pipeline(PipelineConfig(workspace=workspace, profile=angular_profile()))
    for d in datums[:96]:  # 0.8 s
        pipeline.add_gaze(d)
    out = pipeline.process(flush=True)
    assert len(out.eye_statuses) == 96 and not any(s.is_fixating for s in out.eye_statuses)
    state = pipeline.eye_events.fixation_state
    assert not state and "intrinsics" in state.reason and math.isnan(state.dispersion_deg)
    assert pipeline.status.invalid_inputs == 0

    pipeline.add_world_frame(frame(0.8))
    for d in datums[96:]:
        pipeline.add_gaze(d)
    out = pipeline.process(flush=True)
    state = pipeline.eye_events.fixation_state
    assert state and state.reason == ""
    assert state.dispersion_deg == pytest.approx(pdist_max_angle_deg(datums, state.t_pupil_s), abs=1e-6)
    assert out.eye_statuses[-1].is_fixating and pipeline.status.fixating


def test_prepare_hands_over_the_intrinsics_before_any_frame(workspace):
    rng = np.random.default_rng(1)
    datums = still_gaze(0.0, 1.2, rng)
    pipeline = Pipeline(PipelineConfig(workspace=workspace, profile=angular_profile()))
    pipeline.prepare(WORLD)
    for d in datums:
        pipeline.add_gaze(d)
    out = pipeline.process(flush=True)
    state = pipeline.eye_events.fixation_state
    assert state and out.eye_statuses[-1].is_fixating
    assert state.dispersion_deg == pytest.approx(pdist_max_angle_deg(datums, state.t_pupil_s), abs=1e-6)


def test_the_weighted_method_reports_the_angle_once_the_pipeline_has_intrinsics(workspace):
    rng = np.random.default_rng(2)
    datums = still_gaze(0.0, 1.2, rng)
    pipeline = Pipeline(PipelineConfig(workspace=workspace))
    pipeline.add_world_frame(frame(0.0))
    for d in datums:
        pipeline.add_gaze(d)
    pipeline.process(flush=True)
    state = pipeline.eye_events.fixation_state
    assert state.dispersion_deg == pytest.approx(pdist_max_angle_deg(datums, state.t_pupil_s), abs=1e-6)


# --- a replay of a simulator recording ------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    return simulate(tmp_path_factory.mktemp("rec") / "gaze")  # 7 s of gaze-intersection: one command


def replay(recording, profile: BlinkProfile):
    config = ReplayConfig.defaults(mode="gaze_intersection")
    return run_replay(recording, dataclasses.replace(config, pipeline=dataclasses.replace(config.pipeline,
                                                                                          profile=profile)))


@pytest.fixture(scope="module")
def weighted(recording):
    return replay(recording, BlinkProfile())


@pytest.fixture(scope="module")
def angular(recording):
    return replay(recording, angular_profile(SIM_MAX_DISPERSION_DEG))


def _fixating_against_truth(result, truth):
    """Fixation flags on windows lying inside one true fixation, and on windows spanning a change of target."""
    t = np.array([s.t_pupil_s for s in result.eye_statuses])
    fixating = np.array([s.is_fixating for s in result.eye_statuses])
    inside = np.zeros(len(t), bool)
    spanning = np.zeros(len(t), bool)
    for k, fix in enumerate(truth["fixations"]):
        inside |= (t - 1.0 >= fix["t_start_s"]) & (t <= fix["t_end_s"])
        if k:  # a saccade to this target at t_start_s, at least 0.1 s inside the window on both sides
            spanning |= (t - 1.0 < fix["t_start_s"] - 0.1) & (t > fix["t_start_s"] + 0.1)
    return fixating[inside], fixating[spanning]


def test_an_angular_replay_gives_the_weighted_goal_at_the_ground_truth(recording, weighted, angular):
    assert angular.notes == () and angular.invalid_inputs == 0
    assert len(angular.eye_statuses) == len(weighted.eye_statuses)
    (command,) = read_ground_truth(recording)["commands"]
    (goal,) = angular.goals
    (reference,) = weighted.goals
    assert goal.target_id == reference.target_id == "gaze"
    np.testing.assert_allclose(goal.position_m, reference.position_m, atol=1e-9)
    np.testing.assert_allclose(goal.orientation_wxyz, reference.orientation_wxyz, atol=1e-9)
    expected = np.asarray(command["expected_goal"]["T_world_goal"])
    assert np.linalg.norm(np.subtract(goal.position_m, expected[:3, 3])) < 0.08
    tool_z = matrix_from_quat(goal.orientation_wxyz)[:, 2]
    assert math.degrees(math.acos(np.clip(tool_z @ expected[:3, 2], -1, 1))) < 10.0


def test_angular_fixations_follow_the_true_fixations(recording, weighted, angular):
    truth = read_ground_truth(recording)
    for result in (weighted, angular):
        inside, _ = _fixating_against_truth(result, truth)
        assert len(inside) > 200 and inside.mean() >= 0.95
    # The largest pairwise angle sees a saccade inside the window; the weighted 0.07 mostly does not.
    _, spanning = _fixating_against_truth(angular, truth)
    assert len(spanning) > 50 and spanning.mean() <= 0.05


def test_the_angular_threshold_decides_in_the_replay(recording):
    # Pupil's 3° against the simulator's jitter: never fixating, so the double blink is refused for it.
    tight = replay(recording, angular_profile(3.0))
    assert not any(s.is_fixating for s in tight.eye_statuses)
    assert tight.goals == () and [r.reason for r in tight.refusals] == ["no fixation at the double blink"]
