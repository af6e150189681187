"""The gaze ray in metres, world-camera frame, from Pupil's 3D gaze — and into the world frame.

Pupil gives ``eye_center_3d`` and ``gaze_normal_3d`` in millimetres in the world-camera frame; the edge
parser (``eye_events.gaze_sample_from_pupil``) turns them into metres and a unit normal, combining the
two eyes of a binocular datum into the cyclopean ray. Vergence depth (``gaze_point_3d``) is ignored on
purpose: it is far noisier than the depth camera the ray is intersected with.

Per world frame the pipeline intersects one ray: the confidence-weighted mean of the confident gaze
samples since the previous frame (several per frame at 120–200 Hz), which also averages their noise.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

__all__ = ["GazeRay", "NoGazeRay", "gaze_ray_from_samples", "ray_in_world"]


@dataclass(frozen=True)
class GazeRay:
    """A ray ``origin_m + s · direction`` (``s ≥ 0``, metres) in the frame named by ``frame``."""

    origin_m: np.ndarray  #: (3,)
    direction: np.ndarray  #: (3,) unit
    t_pupil_s: float
    confidence: float
    frame: str = "camera"

    def __bool__(self) -> bool:
        return True

    def point_at(self, s_m: float) -> np.ndarray:
        return self.origin_m + s_m * self.direction


@dataclass(frozen=True)
class NoGazeRay:
    reason: str
    t_pupil_s: float = float("nan")

    def __bool__(self) -> bool:
        return False


def gaze_ray_from_samples(samples: Sequence, *, min_confidence: float = 0.6) -> GazeRay | NoGazeRay:
    """One camera-frame ray from gaze samples (``eye_events.GazeSample``): the confident ones, averaged.

    The origin is the confidence-weighted mean eye centre, the direction the normalised weighted mean of
    the unit gaze normals, the time the weighted mean time.
    """
    if not samples:
        return NoGazeRay("no gaze samples")
    with_3d = [s for s in samples if s.gaze_normal is not None and s.eye_center_m is not None]
    if not with_3d:
        return NoGazeRay("gaze has no 3D eye centre / gaze normal (2D gaze mapping?)", samples[-1].t_pupil_s)
    confident = [s for s in with_3d if s.confidence >= min_confidence]
    if not confident:
        best = max(s.confidence for s in with_3d)
        return NoGazeRay(f"gaze confidence {best:.2f} below {min_confidence:.2f}", with_3d[-1].t_pupil_s)
    weights = np.array([s.confidence for s in confident])
    normals = np.array([s.gaze_normal for s in confident], dtype=np.float64)
    centres = np.array([s.eye_center_m for s in confident], dtype=np.float64)
    times = np.array([s.t_pupil_s for s in confident], dtype=np.float64)
    direction = weights @ normals
    norm = np.linalg.norm(direction)
    if norm < 1e-6 * weights.sum():
        return NoGazeRay("gaze normals cancel out", float(times[-1]))
    w = weights / weights.sum()
    return GazeRay(origin_m=w @ centres, direction=direction / norm, t_pupil_s=float(w @ times),
                   confidence=float(weights.mean()))


def ray_in_world(ray_camera: GazeRay, T_world_camera: np.ndarray) -> GazeRay:
    """The same ray expressed in the world frame."""
    if ray_camera.frame != "camera":
        raise ValueError(f"ray must be in the camera frame, got {ray_camera.frame!r}")
    T = np.asarray(T_world_camera, dtype=np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"T_world_camera must have shape (4, 4), got {T.shape}")
    R, t = T[:3, :3], T[:3, 3]
    return GazeRay(
        origin_m=R @ ray_camera.origin_m + t,
        direction=R @ ray_camera.direction,
        t_pupil_s=ray_camera.t_pupil_s,
        confidence=ray_camera.confidence,
        frame="world",
    )
