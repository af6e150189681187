"""Poses of marker groups (thesis §5.2: the box) from the markers seen in one frame.

The localiser already measured every detected marker's corners in 3D (camera frame, from depth). A
group's corners are known in the group's own frame, so Horn's method gives ``T_camera_group`` exactly
as it gives the headset pose, and ``T_world_group = T_world_camera @ T_camera_group``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pupil_plugin.core.horn import horn_absolute_orientation
from pupil_plugin.core.workspace import Workspace

__all__ = ["GroupPose", "estimate_group_poses"]


@dataclass(frozen=True)
class GroupPose:
    name: str
    T_world_group: np.ndarray  #: (4, 4)
    markers_used: tuple[int, ...]
    residual_rms_m: float


def estimate_group_poses(workspace: Workspace, T_world_camera, ids, corners_camera_m, *, min_markers: int = 2,
                         max_residual_rms_m: float = 0.02) -> tuple[dict[str, GroupPose], dict[str, str]]:
    """Poses of the groups with enough markers in view.

    Parameters
    ----------
    workspace : Workspace
    T_world_camera : (4, 4) float
    ids : (N,) int
        Detected marker ids.
    corners_camera_m : (N, 4, 3) float
        Their corners in the camera frame from depth; NaN rows where depth failed.
    min_markers : int
        Markers of a group needed (one 5.6 cm marker gives a poor rotation at 2 m).

    Returns
    -------
    poses : dict name → GroupPose
    problems : dict name → reason, for groups seen but not posed
    """
    ids = np.asarray(ids, dtype=np.int64).reshape(-1)
    corners = np.asarray(corners_camera_m, dtype=np.float64).reshape(len(ids), 4, 3)
    T_world_camera = np.asarray(T_world_camera, dtype=np.float64)
    poses: dict[str, GroupPose] = {}
    problems: dict[str, str] = {}
    for group in workspace.groups:
        group_ids, group_corners = workspace.group_corners(group.name)
        camera_points, group_points, used = [], [], []
        for marker_id, marker_corners in zip(group_ids, group_corners):
            rows = np.flatnonzero(ids == marker_id)
            if len(rows) != 1:  # absent, or a duplicate id we cannot attribute
                continue
            observed = corners[rows[0]]
            if not np.all(np.isfinite(observed)):
                continue
            camera_points.append(observed)
            group_points.append(marker_corners)
            used.append(int(marker_id))
        if not used:
            continue
        if len(used) < min_markers:
            problems[group.name] = f"{len(used)} marker(s) of group {group.name!r} with depth, need {min_markers}"
            continue
        fit = horn_absolute_orientation(np.concatenate(camera_points), np.concatenate(group_points))
        if not fit:
            problems[group.name] = f"group {group.name!r}: {fit.reason}"
            continue
        if fit.rms_m > max_residual_rms_m:
            problems[group.name] = (f"group {group.name!r}: markers disagree ({fit.rms_m * 1000:.1f} mm RMS, "
                                    f"limit {max_residual_rms_m * 1000:.1f} mm)")
            continue
        poses[group.name] = GroupPose(group.name, T_world_camera @ fit.T_a_b, tuple(used), float(fit.rms_m))
    return poses, problems
