"""The gaze ray in metres from Pupil's 3D gaze datums (world-camera frame), and into the world frame.

Pupil gives ``eye_center_3d`` and ``gaze_normal_3d`` in **millimetres** in the world-camera frame
(monocular topics ``gaze.3d.0.`` / ``gaze.3d.1.``), or per-eye dicts keyed ``"0"`` / ``"1"`` for binocular
``gaze.3d.01.`` datums. Binocular rays are combined into one cyclopean ray: origin at the mean eye
centre, direction the mean of the two unit normals. Vergence depth (``gaze_point_3d``) is ignored on
purpose — it is far noisier than the depth camera the ray is intersected with.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["GazeRay", "NoGazeRay", "gaze_ray_from_datum", "ray_in_world"]

_MM_PER_M = 1000.0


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


def _vector(datum: dict, key: str, sub: str | None = None):
    value = datum.get(key)
    if sub is not None:
        if not isinstance(value, dict) or sub not in value:
            return None
        value = value[sub]
    try:
        v = np.asarray(value, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        return None
    if v.shape != (3,) or not np.all(np.isfinite(v)):
        return None
    return v


def gaze_ray_from_datum(datum: dict, *, min_confidence: float = 0.6) -> GazeRay | NoGazeRay:
    """The gaze ray (camera frame, metres) of one Pupil 3D gaze datum, or why there is none.

    Parameters
    ----------
    datum : dict
        A Pupil gaze datum (as decoded from msgpack or from ``events["gaze"]``).
    min_confidence : float
        Datums below this confidence give ``NoGazeRay`` (Pupil Capture's own default is 0.6).
    """
    if not isinstance(datum, dict):
        return NoGazeRay(f"gaze datum must be a dict, got {type(datum).__name__}")
    t = datum.get("timestamp")
    if isinstance(t, bool) or not isinstance(t, (int, float)) or not np.isfinite(t):
        return NoGazeRay(f"gaze datum has no valid timestamp ({t!r})")
    confidence = datum.get("confidence")
    if isinstance(confidence, bool) or not isinstance(confidence, (int, float)) or not np.isfinite(confidence):
        return NoGazeRay(f"gaze datum has no valid confidence ({confidence!r})", float(t))
    if confidence < min_confidence:
        return NoGazeRay(f"gaze confidence {confidence:.2f} below {min_confidence:.2f}", float(t))

    if "eye_center_3d" in datum or "gaze_normal_3d" in datum:
        centers = [_vector(datum, "eye_center_3d")]
        normals = [_vector(datum, "gaze_normal_3d")]
    elif "eye_centers_3d" in datum or "gaze_normals_3d" in datum:
        centers = [_vector(datum, "eye_centers_3d", eye) for eye in ("0", "1")]
        normals = [_vector(datum, "gaze_normals_3d", eye) for eye in ("0", "1")]
    else:
        return NoGazeRay("gaze datum carries no 3D eye centre / gaze normal (2D gaze mapping?)", float(t))
    if any(c is None for c in centers) or any(n is None for n in normals):
        return NoGazeRay("gaze datum has a missing or non-finite eye centre or gaze normal", float(t))
    unit_normals = []
    for n in normals:
        norm = np.linalg.norm(n)
        if norm < 1e-9:
            return NoGazeRay("gaze normal is zero", float(t))
        unit_normals.append(n / norm)
    direction = np.mean(unit_normals, axis=0)
    norm = np.linalg.norm(direction)
    if norm < 1e-6:
        return NoGazeRay("binocular gaze normals point in opposite directions", float(t))
    origin_m = np.mean(centers, axis=0) / _MM_PER_M
    return GazeRay(origin_m=origin_m, direction=direction / norm, t_pupil_s=float(t), confidence=float(confidence))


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
