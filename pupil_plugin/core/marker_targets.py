"""Closest-marker targets (thesis §5.2): which predefined goal the 3D gaze point selects.

Every target is a box: static markers own a world-axis-aligned box centred on the marker (default
15 × 15 × 15 cm); a marker group (e.g. the box of the pick-and-place demo) owns a box in its own frame,
placed in the world by the group's current pose (Horn over the group's markers, computed by the
localiser). The gaze point selects the box that contains it; where boxes overlap the one whose centre
is nearest wins. A point in no box selects nothing, and says which target was nearest and how far.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from pupil_plugin.core.workspace import Workspace

__all__ = ["TargetBox", "Selection", "NoSelection", "target_boxes", "select_target"]


@dataclass(frozen=True)
class TargetBox:
    """A selectable box and the tool pose its selection commands."""

    target_id: str  #: "marker:<id>" or "group:<name>"
    T_world_box: np.ndarray  #: (4, 4) box frame (centre, axes) in the world
    size_m: np.ndarray  #: (3,) edge lengths along the box axes
    T_world_goal: np.ndarray  #: (4, 4)

    def contains(self, point_world_m) -> bool:
        local = self.to_box(point_world_m)
        return bool(np.all(np.abs(local) <= self.size_m / 2.0))

    def to_box(self, point_world_m) -> np.ndarray:
        R, t = self.T_world_box[:3, :3], self.T_world_box[:3, 3]
        return R.T @ (np.asarray(point_world_m, dtype=np.float64) - t)

    @property
    def center_world_m(self) -> np.ndarray:
        return self.T_world_box[:3, 3].copy()


@dataclass(frozen=True)
class Selection:
    target: TargetBox
    distance_to_center_m: float
    candidates: tuple[str, ...]  #: every box that contained the point

    def __bool__(self) -> bool:
        return True


@dataclass(frozen=True)
class NoSelection:
    reason: str
    nearest_target_id: str = ""
    nearest_distance_m: float = float("nan")

    def __bool__(self) -> bool:
        return False


def target_boxes(workspace: Workspace, group_poses: Mapping[str, np.ndarray] | None = None) -> list[TargetBox]:
    """All selectable boxes: target static markers, and the groups whose pose is known.

    Parameters
    ----------
    workspace : Workspace
    group_poses : mapping name → ``T_world_group`` (4, 4)
        Current poses of the marker groups seen in this frame; groups without a pose cannot be selected.
    """
    boxes = []
    for marker in workspace.static_markers:
        if not marker.target:
            continue
        T_world_box = np.eye(4)
        T_world_box[:3, 3] = marker.center_world_m
        boxes.append(TargetBox(f"marker:{marker.id}", T_world_box, np.asarray(marker.box_size_m, float),
                               np.asarray(marker.T_world_goal, float)))
    for name, T_world_group in (group_poses or {}).items():
        group = workspace.group(name)
        T_world_group = np.asarray(T_world_group, dtype=np.float64)
        T_group_box = np.eye(4)
        T_group_box[:3, 3] = group.box_center_group_m
        boxes.append(TargetBox(f"group:{name}", T_world_group @ T_group_box, np.asarray(group.box_size_m, float),
                               T_world_group @ group.T_group_goal))
    return boxes


def select_target(point_world_m, boxes: list[TargetBox]) -> Selection | NoSelection:
    """The box containing the gaze point (world frame, metres); ties by distance to the box centre."""
    point = np.asarray(point_world_m, dtype=np.float64).reshape(-1)
    if point.shape != (3,) or not np.all(np.isfinite(point)):
        return NoSelection(f"no valid 3D gaze point ({point.tolist()})")
    if not boxes:
        return NoSelection("no selectable targets (no target markers, no group in view)")
    distances = np.array([np.linalg.norm(point - box.center_world_m) for box in boxes])
    inside = [i for i, box in enumerate(boxes) if box.contains(point)]
    if not inside:
        nearest = int(np.argmin(distances))
        return NoSelection(
            f"gaze point is in no target box; nearest is {boxes[nearest].target_id} at "
            f"{distances[nearest] * 100:.1f} cm from its centre",
            boxes[nearest].target_id,
            float(distances[nearest]),
        )
    best = min(inside, key=lambda i: distances[i])
    return Selection(boxes[best], float(distances[best]), tuple(boxes[i].target_id for i in inside))
