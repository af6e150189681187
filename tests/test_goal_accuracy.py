"""Issue 6's goal-accuracy targets on a reduced simulator run (the full measurement, with seeds, the 70 attempts
and the thesis's numbers beside ours: ``python -m benchmarks.bench_goal_accuracy``).

Reduced: colour at 640×360 and 10 FPS (the depth is the sensor's 848×480 grid either way, see the benchmark's
docstring), marker selection cut to its first seven attempts (markers #0–#6, the far half of the table), pick-and-place
cut after the second command. Thesis depth noise throughout.

Gaze: the issue's "1° gaze noise" as 1° RMS white jitter per sample, without the simulator's slow drift (0.5° RMS,
τ 20 s) and calibration bias. Drift and bias move the gaze itself, so no pipeline can remove them from one look; with
them the absolute errors depend on the seed's drift (the benchmark reports them, and how much of each error the
reported gaze alone accounts for). Here the pipeline's own error is measured twice: against the truth with white gaze
noise, and — with the simulator's full gaze noise — against the point the mean reported gaze ray itself gives.
"""

from __future__ import annotations

import numpy as np
import pytest

from benchmarks.bench_goal_accuracy import (
    SECTION_6_2,
    TARGETS,
    detection_counts,
    score_gaze_intersection,
    score_marker_selection,
    score_pick_and_place,
    white_gaze_noise,
)
from pupil_plugin.replay import run_replay
from pupil_plugin.replay_config import ReplayConfig
from pupil_plugin.simulator.ground_truth import read_ground_truth
from pupil_plugin.simulator.record import record_scenario
from pupil_plugin.simulator.scenarios import build_scenario

pytestmark = pytest.mark.slow

SMALL = dict(world_size=(640, 360), world_fps=10.0)


def simulate_and_replay(tmp_path_factory, name: str, mode: str, *, white_noise: bool, seed: int = 0, **settings):
    noise = white_gaze_noise(name) if white_noise else None  # None: the scenario's own
    rec = tmp_path_factory.mktemp(name) / "rec"
    record_scenario(build_scenario(name, seed=seed, gaze_noise=noise, **SMALL, **settings), rec)
    return run_replay(rec, ReplayConfig.defaults(mode=mode)), read_ground_truth(rec)


@pytest.fixture(scope="module")
def gaze_intersection(tmp_path_factory):
    return simulate_and_replay(tmp_path_factory, "gaze-intersection", "gaze_intersection", white_noise=True)


@pytest.fixture(scope="module")
def gaze_intersection_drifting(tmp_path_factory):
    return simulate_and_replay(tmp_path_factory, "gaze-intersection", "gaze_intersection", white_noise=False)


@pytest.fixture(scope="module")
def marker_selection(tmp_path_factory):
    # Cues every 4 s from 2 s in: seven commands (#0-#6) end before 30 s.
    return simulate_and_replay(tmp_path_factory, "marker-selection", "closest_marker", white_noise=True,
                               duration_s=30.0)


@pytest.fixture(scope="module")
def pick_and_place(tmp_path_factory):
    # The #7 command's blinks end about 41 s in.
    return simulate_and_replay(tmp_path_factory, "pick-and-place", "closest_marker", white_noise=False, duration_s=43.0)


def test_gaze_intersection_locations_within_2_5_cm_and_3_degrees(gaze_intersection):
    result, truth = gaze_intersection
    rows = score_gaze_intersection(result, truth, ReplayConfig.defaults(mode="gaze_intersection"))
    assert [r["location"] for r in rows] == ["gaze_6_1_1", "gaze_6_1_2", "gaze_6_1_3"]
    for row in rows:
        assert row["goal"], f"{row['location']}: no goal"
        assert row["goal_position_error_m"] <= TARGETS["position_m"], row
        assert row["point_error_m"] <= TARGETS["position_m"], row
        assert row["tool_z_error_deg"] <= TARGETS["normal_deg"], row
        # Without drift the pipeline gets within 0.4 cm and 0.25° here: a regression shows long before the target.
        assert row["goal_position_error_m"] <= 0.01 and row["tool_z_error_deg"] <= 1.0, row
    assert detection_counts(result, truth)["goal"] == 3 and len(result.goals) == 3


def test_with_drifting_gaze_the_pipeline_adds_little_to_the_gaze_error(gaze_intersection_drifting):
    # The simulator's full gaze noise: whatever its drift, the goal must sit where the reported gaze points.
    result, truth = gaze_intersection_drifting
    for row in score_gaze_intersection(result, truth, ReplayConfig.defaults(mode="gaze_intersection")):
        assert row["goal"], f"{row['location']}: no goal"
        assert row["beyond_gaze_m"] <= 0.01, row
        assert row["tool_z_error_deg"] <= TARGETS["normal_deg"], row


def test_marker_selection_every_attempt_right_no_wrong_marker(marker_selection):
    result, truth = marker_selection
    scores = score_marker_selection(result, truth, ReplayConfig.defaults())
    assert scores["attempts"] == 7
    assert scores["wrong"] == 0, scores["misses"]
    assert scores["rate"] >= TARGETS["selection_rate"], scores["misses"]  # 7 of 7 (6 would be 86 %)
    assert detection_counts(result, truth)["detected"] == 7


def test_pick_and_place_goals_match_section_6_2(pick_and_place):
    result, truth = pick_and_place
    goals = score_pick_and_place(result, truth)
    assert [g["expected"] for g in goals] == ["group:box", "marker:7"]
    for goal in goals:
        assert goal["target"] == goal["expected"]
        assert goal["position_error_m"] <= TARGETS["goal_position_m"], goal
        assert goal["tool_z_error_deg"] <= TARGETS["goal_deg"], goal
        # The scene puts the box where the thesis's box goal is: the same numbers against §6.2 itself.
        assert goal["vs_thesis_position_m"] <= TARGETS["goal_position_m"], goal
        assert goal["vs_thesis_tool_z_deg"] <= TARGETS["goal_deg"], goal
    assert set(SECTION_6_2) == {g["expected"] for g in goals}
    assert len(result.goals) == 2  # nothing else was sent to the arm during the manipulation
    assert np.isfinite([g["position_error_m"] for g in goals]).all()
