"""Headset motion: where the world camera is over time (``T_world_camera(t_s)``), and where the eyes are.

A seated user keeps the head nearly still while selecting; the paths here are static poses, a slow sway about
one, and smooth turns between look-at targets (a minimum-jerk profile, as head turns are). Everything is a pure
function of time, so a scenario can sample the pose at any frame's timestamp.

The eye centres sit at fixed offsets in the world camera frame (Pupil Core's geometry; millimetres in Pupil's
data, metres here).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from shared.geometry import check_transform, matrix_from_rotvec

__all__ = [
    "EYE_CENTER_CAMERA_M",
    "THESIS_CAMERA_POSITION_M",
    "TABLE_CENTER_M",
    "look_at",
    "default_head_pose",
    "StaticHead",
    "SwayingHead",
    "LookAroundHead",
]

#: Eye-ball centres in the world camera frame, metres: eye0 (right eye) and eye1 (left eye).
EYE_CENTER_CAMERA_M = {0: np.array([0.020, 0.015, -0.020]), 1: np.array([-0.040, 0.015, -0.020])}
#: The headset position the thesis measured in its localisation test (Table 5), world frame.
THESIS_CAMERA_POSITION_M = np.array([1.18, -0.762, 0.76])
#: Centre of the thesis table top (the scene file's table), world frame.
TABLE_CENTER_M = np.array([0.0, -0.30, 0.0])


def look_at(eye_world_m, target_world_m, *, up_world=(0.0, 0.0, 1.0)) -> np.ndarray:
    """``T_world_camera`` (4, 4) of a camera at ``eye_world_m`` whose optical axis passes through the target.

    The camera is upright: its x axis (image right) is horizontal, its y axis (image down) points as far down
    ``-up_world`` as it can. Raises ``ValueError`` if the target is the eye or straight above or below it.
    """
    eye = np.asarray(eye_world_m, dtype=np.float64).reshape(3)
    forward = np.asarray(target_world_m, dtype=np.float64).reshape(3) - eye
    if not np.all(np.isfinite(forward)) or np.linalg.norm(forward) < 1e-9:
        raise ValueError(f"look_at needs a target away from the eye, got eye {eye} target {target_world_m}")
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, np.asarray(up_world, dtype=np.float64))
    if np.linalg.norm(right) < 1e-9:
        raise ValueError("look_at: the target is straight along the up direction")
    right /= np.linalg.norm(right)
    T = np.eye(4)
    T[:3, :3] = np.column_stack([right, np.cross(forward, right), forward])
    T[:3, 3] = eye
    return T


def default_head_pose(distance_m: float = 2.0, *, target_world_m=TABLE_CENTER_M) -> np.ndarray:
    """A user on the thesis side of the table: from the target towards the thesis' headset position, at
    ``distance_m``, looking at the target (default: the table centre)."""
    if not np.isfinite(distance_m) or distance_m <= 0:
        raise ValueError(f"distance_m must be > 0, got {distance_m}")
    target = np.asarray(target_world_m, dtype=np.float64)
    direction = THESIS_CAMERA_POSITION_M - TABLE_CENTER_M
    return look_at(target + distance_m * direction / np.linalg.norm(direction), target)


def _times(t_s) -> tuple[np.ndarray, bool]:
    t = np.asarray(t_s, dtype=np.float64)
    if not np.all(np.isfinite(t)):
        raise ValueError("t_s must be finite")
    return t.reshape(-1), t.ndim == 0


def _moved(poses, translation, rotation) -> np.ndarray:
    """``poses[i] @ T(translation[i], rotation[i])``: offsets (N, 3) in each pose's own (camera) frame."""
    out = np.empty_like(poses)
    for i, T in enumerate(poses):
        T_offset = np.eye(4)
        T_offset[:3, :3] = matrix_from_rotvec(rotation[i])
        T_offset[:3, 3] = translation[i]
        out[i] = T @ T_offset
    return out


@dataclass(frozen=True, eq=False)  # holds arrays: no field-by-field ==
class StaticHead:
    """The head does not move: ``T_world_camera(t_s)`` is ``T`` for every t."""

    T: np.ndarray

    def __post_init__(self):
        object.__setattr__(self, "T", check_transform(self.T, name="T").copy())

    def T_world_camera(self, t_s) -> np.ndarray:
        """(4, 4) for a scalar time, (N, 4, 4) for an array of times (seconds)."""
        t, scalar = _times(t_s)
        poses = np.repeat(self.T[None], len(t), axis=0)
        return poses[0] if scalar else poses


@dataclass(frozen=True, eq=False)  # holds arrays: no field-by-field ==
class SwayingHead:
    """Slow involuntary sway about a rest pose: a sum of sinusoids per axis, camera frame.

    Parameters
    ----------
    T_rest : (4, 4) float
        ``T_world_camera`` at rest.
    translation_amplitude_m : (3,) float
        Peak displacement along the camera's x, y, z.
    rotation_amplitude_deg : (3,) float
        Peak rotation about the camera's x (nodding), y (turning), z (tilting).
    period_s : (float, float)
        Sway periods are drawn from this range, one per axis and component.
    rng : numpy.random.Generator, optional
        Draws the periods and phases (default: seeded with 0).
    """

    T_rest: np.ndarray
    translation_amplitude_m: tuple = (0.01, 0.008, 0.01)
    rotation_amplitude_deg: tuple = (1.0, 1.5, 0.5)
    period_s: tuple = (4.0, 12.0)
    rng: np.random.Generator | None = field(default=None, repr=False, compare=False)
    _periods: np.ndarray = field(init=False, repr=False, compare=False)
    _phases: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self):
        object.__setattr__(self, "T_rest", check_transform(self.T_rest, name="T_rest").copy())
        lo, hi = self.period_s
        if not 0 < lo <= hi:
            raise ValueError(f"period_s must be 0 < low <= high, got {self.period_s}")
        rng = np.random.default_rng(0) if self.rng is None else self.rng
        object.__setattr__(self, "_periods", rng.uniform(lo, hi, size=6))
        object.__setattr__(self, "_phases", rng.uniform(0, 2 * np.pi, size=6))

    def offsets(self, t_s):
        """Camera-frame translation (N, 3) and rotation vector (N, 3) at times t (seconds)."""
        t, _ = _times(t_s)
        wave = np.sin(2 * np.pi * t[:, None] / self._periods + self._phases)
        amplitude = np.concatenate([self.translation_amplitude_m, np.radians(self.rotation_amplitude_deg)])
        sway = wave * amplitude
        return sway[:, :3], sway[:, 3:]

    def T_world_camera(self, t_s) -> np.ndarray:
        """(4, 4) for a scalar time, (N, 4, 4) for an array of times (seconds)."""
        t, scalar = _times(t_s)
        poses = _moved(np.repeat(self.T_rest[None], len(t), axis=0), *self.offsets(t))
        return poses[0] if scalar else poses


@dataclass(frozen=True, eq=False)  # holds arrays: no field-by-field ==
class LookAroundHead:
    """The head stays at ``eye_world_m`` and turns smoothly to look at a sequence of targets.

    Parameters
    ----------
    eye_world_m : (3,) float
        Camera position, world frame.
    keyframes : sequence of (t_s, target_world_m)
        From each ``t_s`` (increasing) the head turns towards its target, taking ``turn_s``; before the first
        keyframe it looks at the first target.
    turn_s : float
        Duration of each turn (minimum-jerk profile).
    sway : SwayingHead, optional
        Sway added on top (its ``T_rest`` is ignored; only its offsets are used).
    """

    eye_world_m: np.ndarray
    keyframes: tuple
    turn_s: float = 0.8
    sway: SwayingHead | None = None

    def __post_init__(self):
        if not self.keyframes:
            raise ValueError("keyframes must not be empty")
        times = np.array([k[0] for k in self.keyframes], dtype=np.float64)
        if not np.all(np.isfinite(times)) or np.any(np.diff(times) <= 0):
            raise ValueError(f"keyframe times must be finite and increasing, got {times.tolist()}")
        if not np.isfinite(self.turn_s) or self.turn_s <= 0:
            raise ValueError(f"turn_s must be > 0, got {self.turn_s}")
        eye = np.asarray(self.eye_world_m, dtype=np.float64).reshape(3)
        targets = np.array([np.asarray(k[1], dtype=np.float64).reshape(3) for k in self.keyframes])
        for target in targets:
            look_at(eye, target)  # raises for a degenerate target
        object.__setattr__(self, "eye_world_m", eye)
        object.__setattr__(self, "keyframes", tuple((float(t), tuple(p)) for t, p in zip(times, targets)))

    def target_world_m(self, t_s) -> np.ndarray:
        """Where the optical axis points at each time: (N, 3), or (3,) for a scalar time."""
        t, scalar = _times(t_s)
        times = np.array([k[0] for k in self.keyframes])
        targets = np.array([k[1] for k in self.keyframes])
        # direction-space blend between consecutive targets, minimum-jerk in time
        directions = targets - self.eye_world_m
        directions /= np.linalg.norm(directions, axis=1, keepdims=True)
        out = np.empty((len(t), 3))
        for i, ti in enumerate(t):
            k = int(np.searchsorted(times, ti, side="right")) - 1
            if k < 1:
                out[i] = directions[0]
                continue
            x = np.clip((ti - times[k]) / self.turn_s, 0.0, 1.0)
            w = x ** 3 * (10 - 15 * x + 6 * x * x)
            out[i] = (1 - w) * directions[k - 1] + w * directions[k]
        points = self.eye_world_m + out
        return points[0] if scalar else points

    def T_world_camera(self, t_s) -> np.ndarray:
        """(4, 4) for a scalar time, (N, 4, 4) for an array of times (seconds)."""
        t, scalar = _times(t_s)
        targets = self.target_world_m(t).reshape(-1, 3)
        poses = np.array([look_at(self.eye_world_m, target) for target in targets])
        if self.sway is not None:
            poses = _moved(poses, *self.sway.offsets(t))
        return poses[0] if scalar else poses
