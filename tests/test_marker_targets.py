"""Closest-marker selection against the shipped thesis workspace."""

from __future__ import annotations

import numpy as np
import pytest

from pupil_plugin.core.marker_targets import select_target, target_boxes
from pupil_plugin.core.workspace import default_workspace_path, load_workspace
from shared.geometry import matrix_from_euler_xyz, transform_from


@pytest.fixture(scope="module")
def workspace():
    return load_workspace(default_workspace_path())


def test_every_target_marker_selects_itself(workspace):
    boxes = target_boxes(workspace)
    assert {b.target_id for b in boxes} == {f"marker:{i}" for i in workspace.target_ids}
    for marker_id in workspace.target_ids:
        centre = workspace.static_marker(marker_id).center_world_m
        selection = select_target(centre + (0.03, -0.02, 0.05), boxes)
        assert selection and selection.target.target_id == f"marker:{marker_id}"
        assert np.allclose(selection.target.T_world_goal, workspace.goal_world(marker_id))


def test_marker_7_goal_matches_the_thesis(workspace):
    selection = select_target(workspace.static_marker(7).center_world_m, target_boxes(workspace))
    goal = selection.target.T_world_goal
    assert np.allclose(goal[:3, 3], (0.0, -0.6, 0.2), atol=1e-9)
    assert np.allclose(goal[:3, 2], (0.0, 0.0, -1.0), atol=1e-9)


def test_outside_every_box_says_which_was_nearest(workspace):
    centre = workspace.static_marker(7).center_world_m
    miss = select_target(centre + (0.0, 0.0, 0.2), target_boxes(workspace))  # 20 cm above a 15 cm box
    assert not miss and miss.nearest_target_id == "marker:7" and "no target box" in miss.reason
    assert np.isclose(miss.nearest_distance_m, 0.2)


def test_groups_move_with_their_pose(workspace):
    group = workspace.groups[0]
    T_world_group = transform_from(matrix_from_euler_xyz(0.0, 0.0, 0.5), (0.4, -0.3, 0.0))
    boxes = target_boxes(workspace, {group.name: T_world_group})
    box_centre = T_world_group[:3, :3] @ group.box_center_group_m + T_world_group[:3, 3]
    selection = select_target(box_centre, boxes)
    assert selection and selection.target.target_id == f"group:{group.name}"
    assert np.allclose(selection.target.T_world_goal, T_world_group @ group.T_group_goal)
    # Without a pose the group is not selectable.
    assert all(not b.target_id.startswith("group:") for b in target_boxes(workspace))


def test_overlap_goes_to_the_nearest_centre(workspace):
    a, b = workspace.target_ids[:2]
    ca, cb = workspace.static_marker(a).center_world_m, workspace.static_marker(b).center_world_m
    boxes = target_boxes(workspace)
    for box in boxes:  # widen every box so that a and b overlap
        object.__setattr__(box, "size_m", np.full(3, 2.0 * np.linalg.norm(ca - cb)))
    point = ca + 0.3 * (cb - ca)
    selection = select_target(point, boxes)
    assert selection.target.target_id == f"marker:{a}" and len(selection.candidates) >= 2


@pytest.mark.parametrize("point", [(np.nan, 0, 0), (0, 0), (np.inf, 1, 1)])
def test_invalid_points(workspace, point):
    assert not select_target(point, target_boxes(workspace))


def test_no_targets():
    assert "no selectable targets" in select_target((0, 0, 0), []).reason
