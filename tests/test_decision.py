"""Decision: goals only from valid, fresh inputs; every refusal names its reason."""

from __future__ import annotations

import numpy as np
import pytest

from pupil_plugin.core.decision import MAX_TTL_MS, DecisionParams, GoalDecider
from pupil_plugin.core.marker_targets import target_boxes
from pupil_plugin.core.stability_window import NotStable, StablePoint
from pupil_plugin.core.workspace import default_workspace_path, load_workspace
from shared.geometry import matrix_from_quat
from shared.messages import GoalMethod, GoalPose


@pytest.fixture(scope="module")
def workspace():
    return load_workspace(default_workspace_path())


def stable_at(point, normal=(0, 0, 1), t_last=10.0):
    return StablePoint(np.asarray(point, float), np.asarray(normal, float), 0.01, 0.01, 50, 55, t_last - 1.9, t_last)


def decide(decider, **overrides):
    kwargs = dict(t_pupil_s=10.0, t_unix_ns=1_700_000_000_000_000_000, fixating=True, pose_t_pupil_s=9.98,
                  stable=stable_at((0.0, -0.6, 0.0)), boxes=None)
    kwargs.update(overrides)
    return decider.decide(**kwargs)


def test_closest_marker_goal_for_marker_7(workspace):
    decider = GoalDecider(DecisionParams(mode="closest_marker"), tracker_id="t1")
    goal = decide(decider, stable=stable_at(workspace.static_marker(7).center_world_m + (0.02, 0, 0.01)),
                  boxes=target_boxes(workspace))
    assert isinstance(goal, GoalPose) and goal.target_id == "marker:7" and goal.tracker_id == "t1"
    assert np.allclose(goal.position_m, (0.0, -0.6, 0.2))
    assert np.allclose(matrix_from_quat(goal.orientation_wxyz)[:, 2], (0, 0, -1), atol=1e-9)
    assert 0 < goal.quality <= 1 and goal.method is GoalMethod.CLOSEST_MARKER


def test_gaze_intersection_goal_and_sequence_numbers():
    decider = GoalDecider(DecisionParams(mode="gaze_intersection", offset_m=0.15))
    first = decide(decider)
    second = decide(decider, stable=stable_at((0.35, 0.0, 0.3), normal=(0, -1, 0)))
    assert np.allclose(first.position_m, (0.0, -0.6, 0.15))
    assert np.allclose(matrix_from_quat(second.orientation_wxyz)[:, 2], (0, 1, 0), atol=1e-9)
    # Sequence numbers are Unix milliseconds, strictly increasing even within one millisecond.
    assert first.sequence == 1_700_000_000_000 and second.sequence == first.sequence + 1


@pytest.mark.parametrize("overrides, reason", [
    (dict(fixating=False), "no fixation"),
    (dict(pose_t_pupil_s=None), "headset pose unknown"),
    (dict(pose_t_pupil_s=9.0), "stale"),
    (dict(stable=NotStable("3 gaze intersections")), "not stable"),
    (dict(stable=stable_at((0, -0.6, 0), t_last=9.0)), "stale"),
])
def test_refusals_name_the_missing_input(overrides, reason):
    decider = GoalDecider(DecisionParams(mode="gaze_intersection"))
    refusal = decide(decider, **overrides)
    assert not refusal and reason in refusal.reason
    assert decide(decider).sequence == 1_700_000_000_000  # refusals consume no sequence number


def test_gaze_outside_every_box_is_refused(workspace):
    decider = GoalDecider(DecisionParams(mode="closest_marker"))
    refusal = decide(decider, stable=stable_at((0.0, -0.6, 0.5)), boxes=target_boxes(workspace))
    assert not refusal and "no target box" in refusal.reason


def test_bad_parameters():
    with pytest.raises(ValueError):
        DecisionParams(mode="teleport")
    with pytest.raises(ValueError):
        DecisionParams(offset_m=-1)


@pytest.mark.parametrize("ttl_ms", [0, -5, MAX_TTL_MS + 1, 2**63, 99999999999999999999])
def test_a_goal_life_outside_1_ms_to_a_minute_is_refused_naming_ttl_ms(ttl_ms):
    # 2**63 and above passed here and crashed GoalPose at the first goal, after the replay had run to it
    with pytest.raises(ValueError, match=f"ttl_ms must be from 1 to {MAX_TTL_MS} ms"):
        DecisionParams(ttl_ms=ttl_ms)


@pytest.mark.parametrize("ttl_ms", [500.0, True, "500"])
def test_a_goal_life_must_be_an_integer(ttl_ms):
    with pytest.raises(ValueError, match="ttl_ms must be an integer"):
        DecisionParams(ttl_ms=ttl_ms)


def test_the_longest_goal_life_reaches_the_goal():
    decider = GoalDecider(DecisionParams(mode="gaze_intersection", ttl_ms=MAX_TTL_MS))
    assert decide(decider).ttl_ms == MAX_TTL_MS == 60_000
