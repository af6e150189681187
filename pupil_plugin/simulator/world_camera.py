"""World-camera presets for the simulator: the colour camera's intrinsics and the depth sensor's sampling.

The renderer produces what the rest of the system receives from the RealSense source: a colour image and
metric depth aligned to it (``rs.align`` to colour), both with the colour intrinsics. The depth sensor's own
intrinsics only set how finely depth is sampled: its focal length relative to the colour camera's is the
number of independent depth samples per colour pixel along each axis.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from pupil_plugin.core.camera import CameraIntrinsics

__all__ = ["WorldCameraModel", "d435", "r200", "PRESETS"]

#: Distortion of the D435 colour camera preset (OpenCV k1, k2, p1, p2, k3): the size of what Intel's factory
#: calibration reports for the OV2740 colour sensor; it moves image points by up to about 5 px at 1280 x 720 (mild).
_D435_COLOR_D = (0.105, -0.235, 0.0006, -0.0004, 0.095)


@dataclass(frozen=True)
class WorldCameraModel:
    """A colour camera and the depth sensor aligned to it.

    Attributes
    ----------
    name : str
    color : CameraIntrinsics
        The colour stream: image size, K, distortion. Depth is delivered aligned to it.
    depth : CameraIntrinsics
        The depth stream as the sensor produces it (before alignment), used for its angular resolution.
    depth_range_m : (float, float)
        Depth outside this range is invalid (thesis §3.2.2: 0.7–3.5 m).
    """

    name: str
    color: CameraIntrinsics
    depth: CameraIntrinsics
    depth_range_m: tuple[float, float] = (0.7, 3.5)

    @property
    def depth_samples_per_color_px(self) -> float:
        """Depth samples per colour pixel along an image axis (≤ 1: depth is coarser than colour)."""
        return min(1.0, self.depth.fx / self.color.fx)


def _intrinsics(size, fx, fy, cx_offset_px, cy_offset_px, D) -> CameraIntrinsics:
    width, height = size
    K = np.array([[fx, 0.0, (width - 1) / 2.0 + cx_offset_px], [0.0, fy, (height - 1) / 2.0 + cy_offset_px],
                  [0.0, 0.0, 1.0]])
    return CameraIntrinsics(width, height, K, np.asarray(D, dtype=np.float64))


def _focal_px(pixels: float, fov_deg: float) -> float:
    return 0.5 * pixels / math.tan(math.radians(fov_deg) / 2.0)


def d435(color_size: tuple[int, int] = (1280, 720), depth_size: tuple[int, int] = (848, 480), *,
         distortion: bool = True) -> WorldCameraModel:
    """Intel RealSense D435: colour 69.4° × 42.5° (16:9), depth about 90° × 59° at 848×480.

    Parameters
    ----------
    color_size : (int, int)
        Colour resolution, a 16:9 mode (1280×720 or 1920×1080).
    depth_size : (int, int)
        Depth resolution (848×480 or 640×480).
    distortion : bool
        Give the colour camera its mild lens distortion (default) or none.
    """
    reference = _intrinsics((1280, 720), _focal_px(1280, 69.4), _focal_px(720, 42.5), 3.2, -3.1,
                            _D435_COLOR_D if distortion else np.zeros(5))
    color = reference if tuple(color_size) == (1280, 720) else reference.scaled_to(*color_size)
    depth_width, depth_height = depth_size
    # Typical factory focal lengths: 423 px at 848x480 (~90° wide); the 4:3 640x480 mode is 383 px (~80°).
    fx_depth = 383.0 * depth_width / 640 if depth_height * 4 == depth_width * 3 else 423.0 * depth_width / 848
    depth = _intrinsics(depth_size, fx_depth, fx_depth, 0.0, 0.0, np.zeros(5))
    return WorldCameraModel("d435", color, depth)


def r200(color_size: tuple[int, int] = (1920, 1080), depth_size: tuple[int, int] = (640, 480)) -> WorldCameraModel:
    """Intel RealSense R200, the thesis' camera: colour 70° × 43°, depth 56° × 43° (thesis Table 2)."""
    color = _intrinsics((1920, 1080), _focal_px(1920, 70.0), _focal_px(1080, 43.0), 0.0, 0.0,
                        (0.08, -0.16, 0.0, 0.0, 0.05))
    if tuple(color_size) != (1920, 1080):
        color = color.scaled_to(*color_size)
    depth = _intrinsics(depth_size, _focal_px(depth_size[0], 56.0), _focal_px(depth_size[1], 43.0), 0.0, 0.0,
                        np.zeros(5))
    return WorldCameraModel("r200", color, depth)


PRESETS = {"d435": d435, "r200": r200}
