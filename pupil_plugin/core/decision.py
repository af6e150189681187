"""The decision: a gated double blink during a valid fixation becomes one ``GoalPose`` — or a reason.

Everything the goal depends on must be valid *and fresh* at the moment of the command: the headset pose
(the goal inherits its error), the gaze–surface estimate of the stability window, and the fixation.
A refusal names the first thing that was missing, so the user sees why nothing moved.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pupil_plugin.core.goal_orientation import goal_from_surface
from pupil_plugin.core.marker_targets import TargetBox, select_target
from pupil_plugin.core.stability_window import NotStable, StablePoint
from shared.geometry import quat_from_matrix
from shared.messages import GoalMethod, GoalPose, next_sequence

__all__ = ["MAX_TTL_MS", "DecisionParams", "Refusal", "GoalDecider"]

#: The longest goal life a config may ask for. The daemon refuses goals older than its own max_age_ms (500 ms by
#: default) whatever ttl_ms says; a goal decided a minute ago is no longer what the user is looking at.
MAX_TTL_MS = 60_000


@dataclass(frozen=True)
class DecisionParams:
    mode: GoalMethod = GoalMethod.CLOSEST_MARKER
    offset_m: float = 0.15  #: gaze-intersection stand-off along the normal (thesis §6.1)
    max_pose_age_s: float = 0.5  #: the headset pose must be at most this old at the command
    max_estimate_age_s: float = 0.5  #: the last gaze-surface sample must be at most this old
    ttl_ms: int = 500  #: goal time to live, checked by the daemon
    position_scale_m: float = 0.05  #: spread at which quality falls to 1/2
    angle_scale_rad: float = np.radians(5.0)

    def __post_init__(self):
        object.__setattr__(self, "mode", GoalMethod(self.mode))
        for name in ("offset_m", "max_pose_age_s", "max_estimate_age_s", "position_scale_m", "angle_scale_rad"):
            value = getattr(self, name)
            if not np.isfinite(value) or value < 0:
                raise ValueError(f"{name} must be a finite non-negative number, got {value}")
        if isinstance(self.ttl_ms, bool) or not isinstance(self.ttl_ms, (int, np.integer)):
            raise ValueError(f"ttl_ms must be an integer number of milliseconds, got {self.ttl_ms!r}")
        if not 1 <= self.ttl_ms <= MAX_TTL_MS:
            raise ValueError(f"ttl_ms must be from 1 to {MAX_TTL_MS} ms, got {self.ttl_ms}")
        object.__setattr__(self, "ttl_ms", int(self.ttl_ms))


@dataclass(frozen=True)
class Refusal:
    """Why a command did not become a goal."""

    reason: str
    t_pupil_s: float

    def __bool__(self) -> bool:
        return False


class GoalDecider:
    """Turns accepted commands into numbered ``GoalPose`` messages.

    Sequence numbers are the goal's Unix time in milliseconds (kept strictly increasing): the daemon refuses
    any goal not numbered above the last one it saw from this tracker, so numbering from 1 would lock a
    restarted tracker out until the daemon restarts too. Time-based numbers survive restarts and stay
    deterministic for a recording (replay and plugin number its goals alike).
    """

    def __init__(self, params: DecisionParams = DecisionParams(), *, tracker_id: str = "tracker"):
        self.params = params
        self.tracker_id = tracker_id
        self._last_sequence = 0

    def decide(
        self,
        *,
        t_pupil_s: float,
        t_unix_ns: int,
        fixating: bool,
        pose_t_pupil_s: float | None,
        stable: StablePoint | NotStable,
        boxes: list[TargetBox] | None = None,
    ) -> GoalPose | Refusal:
        """Decide on a command at ``t_pupil_s``.

        Parameters
        ----------
        fixating : bool
            Whether the fixation detector holds a fixation at the command.
        pose_t_pupil_s : float or None
            Time of the newest valid headset pose, None if there has been none.
        stable : StablePoint or NotStable
            The stability window's estimate (world frame) at the command.
        boxes : list of TargetBox
            Selectable targets (closest-marker mode).
        """
        p = self.params
        if not fixating:
            return Refusal("no fixation at the double blink", t_pupil_s)
        if pose_t_pupil_s is None:
            return Refusal("headset pose unknown (no markers localised yet)", t_pupil_s)
        if t_pupil_s - pose_t_pupil_s > p.max_pose_age_s:
            return Refusal(f"headset pose is stale ({t_pupil_s - pose_t_pupil_s:.2f} s old, "
                           f"limit {p.max_pose_age_s:.2f} s)", t_pupil_s)
        if not stable:
            return Refusal(f"gaze point not stable: {stable.reason}", t_pupil_s)
        if t_pupil_s - stable.t_last_s > p.max_estimate_age_s:
            return Refusal(f"gaze point is stale ({t_pupil_s - stable.t_last_s:.2f} s old)", t_pupil_s)

        if p.mode is GoalMethod.GAZE_INTERSECTION:
            T_world_goal = goal_from_surface(stable.point_m, stable.normal, offset_m=p.offset_m)
            target_id = "gaze"
            quality = self._quality(stable.spread_m, stable.normal_spread_rad)
        else:
            selection = select_target(stable.point_m, boxes or [])
            if not selection:
                return Refusal(selection.reason, t_pupil_s)
            T_world_goal = selection.target.T_world_goal
            target_id = selection.target.target_id
            # Distance from the box centre relative to the box size: 1 at the centre, 0 at its faces.
            margin = 1.0 - np.max(np.abs(selection.target.to_box(stable.point_m)) / (selection.target.size_m / 2))
            quality = float(np.clip(margin, 0.0, 1.0)) * self._quality(stable.spread_m, 0.0)

        sequence = next_sequence(self._last_sequence, t_unix_ns)
        goal = GoalPose(
            sequence=sequence,
            t_unix_ns=int(t_unix_ns),
            position_m=tuple(T_world_goal[:3, 3]),
            orientation_wxyz=tuple(quat_from_matrix(T_world_goal[:3, :3])),
            method=p.mode,
            target_id=target_id,
            quality=float(np.clip(quality, 0.0, 1.0)),
            ttl_ms=p.ttl_ms,
            tracker_id=self.tracker_id,
        )
        self._last_sequence = sequence
        return goal

    def _quality(self, spread_m: float, angle_rad: float) -> float:
        p = self.params
        return float(1.0 / (1.0 + spread_m / p.position_scale_m + angle_rad / p.angle_scale_rad))
