"""Judging a cartesian goal from measured poses: reached, still moving, or stalled (pure).

The Jaco² firmware stops silently short of a goal it cannot reach, so arrival and stall are decided
here from the measured pose. Orientation is compared by the angle of the rotation between measured and
goal orientation, never by Euler angles element-wise (which misjudges equivalent triplets near
θy = ±π/2).
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

import numpy as np

from robot_daemon.kinova import firmware
from shared.geometry import check_rotation_matrix, rotation_angle_between

__all__ = ["Verdict", "Progress", "GoalMonitor"]


class Verdict(str, enum.Enum):
    MOVING = "moving"
    REACHED = "reached"
    STALLED = "stalled"


@dataclass(frozen=True)
class Progress:
    verdict: Verdict
    distance_m: float  #: tool point to goal
    angle_rad: float  #: rotation from measured to goal orientation
    detail: str = ""


def _check_position(position_m, name: str) -> np.ndarray:
    position_m = np.asarray(position_m, dtype=np.float64)
    if position_m.shape != (3,) or not np.all(np.isfinite(position_m)):
        raise ValueError(f"{name} must be 3 finite numbers (m), got {position_m.tolist()}")
    return position_m


class GoalMonitor:
    """Follows one goal through measured poses.

    Parameters
    ----------
    goal_position_m : (3,) float, robot base frame, metres
    goal_R : (3, 3) rotation matrix, robot base frame
    position_tolerance_m, angle_tolerance_rad
        Arrival: distance ≤ the first and rotation angle ≤ the second.
    stall_interval_s, stall_distance_m, stall_angle_rad
        Stall: for ``stall_interval_s`` the pose moved less than ``stall_distance_m`` and turned less
        than ``stall_angle_rad`` (measured from the last pose that did move).
    """

    def __init__(self, goal_position_m, goal_R, *, position_tolerance_m: float = firmware.POSITION_TOLERANCE_M,
                 angle_tolerance_rad: float = firmware.ANGLE_TOLERANCE_RAD,
                 stall_interval_s: float = firmware.STALL_INTERVAL_S, stall_distance_m: float = firmware.STALL_DISTANCE_M,
                 stall_angle_rad: float = firmware.STALL_ANGLE_RAD):
        self.goal_position_m = _check_position(goal_position_m, "goal_position_m")
        self.goal_R = check_rotation_matrix(goal_R, name="goal_R")
        self._position_tolerance_m = position_tolerance_m
        self._angle_tolerance_rad = angle_tolerance_rad
        self._stall_interval_s = stall_interval_s
        self._stall_distance_m = stall_distance_m
        self._stall_angle_rad = stall_angle_rad
        self._anchor: tuple[float, np.ndarray, np.ndarray] | None = None

    def update(self, t_s: float, position_m, R) -> Progress:
        """Judge the measured pose at time ``t_s`` (s, any monotonic clock)."""
        position_m = _check_position(position_m, "position_m")
        R = check_rotation_matrix(R)
        distance_m = float(np.linalg.norm(position_m - self.goal_position_m))
        angle_rad = rotation_angle_between(R, self.goal_R)
        if distance_m <= self._position_tolerance_m and angle_rad <= self._angle_tolerance_rad:
            return Progress(Verdict.REACHED, distance_m, angle_rad)
        if self._anchor is None or t_s < self._anchor[0]:
            self._anchor = (t_s, position_m, R)
            return Progress(Verdict.MOVING, distance_m, angle_rad)
        t_anchor, p_anchor, R_anchor = self._anchor
        moved_m = float(np.linalg.norm(position_m - p_anchor))
        turned_rad = rotation_angle_between(R_anchor, R)
        if moved_m >= self._stall_distance_m or turned_rad >= self._stall_angle_rad:
            self._anchor = (t_s, position_m, R)
        elif t_s - t_anchor >= self._stall_interval_s:
            return Progress(Verdict.STALLED, distance_m, angle_rad, detail=(
                f"no progress for {t_s - t_anchor:.1f} s, {distance_m * 100:.1f} cm and {np.degrees(angle_rad):.1f}° "
                f"from the goal: unreachable, joint limit or singularity"))
        return Progress(Verdict.MOVING, distance_m, angle_rad)
