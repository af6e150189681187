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


@pytest.mark.parametrize("axis", [0, 1, 2])
@pytest.mark.parametrize("side", [-1.0, 1.0])
def test_a_static_box_reaches_half_its_size_from_the_centre(workspace, axis, side):
    boxes = target_boxes(workspace)
    for marker_id in workspace.target_ids:
        marker = workspace.static_marker(marker_id)
        for fraction, inside in ((0.49, True), (0.51, False)):
            offset = np.zeros(3)
            offset[axis] = side * fraction * marker.box_size_m[axis]
            selection = select_target(marker.center_world_m + offset, boxes)
            # Target markers stand 30 cm apart with 15 cm boxes: 0.51 of the size out is in no box at all.
            if inside:
                assert selection and selection.target.target_id == f"marker:{marker_id}"
            else:
                assert not selection and selection.nearest_target_id == f"marker:{marker_id}"


def test_a_group_box_turns_with_the_group(workspace):
    group = workspace.groups[0]
    c = s = np.sqrt(0.5)  # 45 degrees about the world z axis, written out
    T_world_group = np.array([[c, -s, 0.0, 0.175], [s, c, 0.0, -0.15], [0.0, 0.0, 1.0, 0.3], [0, 0, 0, 1.0]])
    boxes = target_boxes(workspace, {group.name: T_world_group})
    centre = T_world_group[:3, :3] @ group.box_center_group_m + T_world_group[:3, 3]
    size = np.asarray(group.box_size_m)
    # Near a corner, in the group's axes: inside the turned box, outside it once the turn is applied twice or not
    # at all (the group box is 32 x 29 cm, so the axes are not interchangeable).
    local = np.array([0.47, 0.40, 0.40]) * size
    near_corner = centre + np.array([c * local[0] - s * local[1], s * local[0] + c * local[1], local[2]])
    selection = select_target(near_corner, boxes)
    assert selection and selection.target.target_id == f"group:{group.name}"
    # The same offset along the world axes is 0.45 * (0.32 + 0.29) / sqrt(2) = 0.194 m along the group's x axis,
    # beyond its half-size of 0.16 m: outside the turned box although inside an unturned one.
    world_offset = np.array([0.45 * size[0], 0.45 * size[1], 0.0])
    assert not select_target(centre + world_offset, boxes)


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
