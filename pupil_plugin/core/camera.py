"""Pinhole camera with OpenCV radial-tangential distortion: the world camera's intrinsics.

Frames and units: camera frame = OpenCV optical frame (x right, y down, z forward), metres; image
coordinates in pixels with the origin at the top-left pixel's centre... as OpenCV has it. "Distorted"
pixels are what the sensor delivers; "undistorted" pixels are where an ideal pinhole with the same
``K`` would image the point.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

__all__ = ["CameraIntrinsics", "check_points_2d", "check_points_3d"]

# OpenCV's default runs a fixed 5 iterations, which leaves ~0.2 mm at 3 m in the image corners of a
# D435 lens; iterate to convergence instead.
_UNDISTORT_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 40, 1e-10)


def _undistort_points(pixels, K, D):
    if hasattr(cv2, "undistortPointsIter"):  # OpenCV 4.x (Pupil ships 4.8)
        return cv2.undistortPointsIter(pixels, K, D, None, K, _UNDISTORT_CRITERIA)
    return cv2.undistortPoints(pixels, K, D, R=None, P=K, criteria=_UNDISTORT_CRITERIA)  # OpenCV 5.x


def check_points_2d(points, *, name: str = "points_px") -> np.ndarray:
    points = np.asarray(points, dtype=np.float64)
    if points.ndim == 1:
        points = points[None, :]
    if points.ndim != 2 or points.shape[1] != 2:
        raise ValueError(f"{name} must have shape (N, 2), got {np.shape(points)}")
    return points


def check_points_3d(points, *, name: str = "points_m") -> np.ndarray:
    points = np.asarray(points, dtype=np.float64)
    if points.ndim == 1:
        points = points[None, :]
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"{name} must have shape (N, 3), got {np.shape(points)}")
    return points


@dataclass(frozen=True)
class CameraIntrinsics:
    """Intrinsics of one camera at one resolution.

    Parameters
    ----------
    width, height : int
        Image size in pixels.
    K : (3, 3) float64
        Camera matrix ``[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]`` in pixels.
    D : (N,) float64
        OpenCV distortion coefficients ``(k1, k2, p1, p2[, k3[, k4, k5, k6]])``; empty = none.
    """

    width: int
    height: int
    K: np.ndarray
    D: np.ndarray = field(default_factory=lambda: np.zeros(5))

    def __post_init__(self):
        if not (isinstance(self.width, (int, np.integer)) and isinstance(self.height, (int, np.integer))):
            raise ValueError(f"width and height must be integers, got {self.width!r}, {self.height!r}")
        if self.width <= 0 or self.height <= 0:
            raise ValueError(f"image size must be positive, got {self.width}x{self.height}")
        K = np.asarray(self.K, dtype=np.float64)
        if K.shape != (3, 3) or not np.all(np.isfinite(K)):
            raise ValueError(f"K must be a finite (3, 3) matrix, got shape {K.shape}")
        if K[0, 0] <= 0 or K[1, 1] <= 0 or not np.allclose(K[2], (0, 0, 1)):
            raise ValueError(f"K is not a camera matrix: {K.tolist()}")
        D = np.asarray(self.D, dtype=np.float64).reshape(-1)
        if D.size not in (0, 4, 5, 8) or not np.all(np.isfinite(D)):
            raise ValueError(f"D must hold 0, 4, 5 or 8 finite coefficients, got {D.tolist()}")
        K.setflags(write=False)
        D.setflags(write=False)
        object.__setattr__(self, "width", int(self.width))
        object.__setattr__(self, "height", int(self.height))
        object.__setattr__(self, "K", K)
        object.__setattr__(self, "D", D)

    # --- convenience -------------------------------------------------------------------------------

    @property
    def size(self) -> tuple[int, int]:
        """(width, height) in pixels."""
        return (self.width, self.height)

    @property
    def fx(self) -> float:
        return float(self.K[0, 0])

    @property
    def fy(self) -> float:
        return float(self.K[1, 1])

    @property
    def cx(self) -> float:
        return float(self.K[0, 2])

    @property
    def cy(self) -> float:
        return float(self.K[1, 2])

    @property
    def has_distortion(self) -> bool:
        return bool(self.D.size and np.any(self.D != 0))

    @classmethod
    def from_fov(cls, width: int, height: int, horizontal_fov_deg: float, *, D=None) -> "CameraIntrinsics":
        """Square pixels, principal point at the centre, focal length from the horizontal field of view."""
        fx = 0.5 * width / np.tan(np.radians(horizontal_fov_deg) / 2.0)
        K = np.array([[fx, 0.0, (width - 1) / 2.0], [0.0, fx, (height - 1) / 2.0], [0.0, 0.0, 1.0]])
        return cls(width, height, K, np.zeros(5) if D is None else np.asarray(D, dtype=np.float64))

    def scaled_to(self, width: int, height: int) -> "CameraIntrinsics":
        """The same lens at another resolution (pixel sizes scale; distortion is resolution-free)."""
        sx, sy = width / self.width, height / self.height
        K = self.K.copy()
        K[0, 0] *= sx
        K[0, 2] = (K[0, 2] + 0.5) * sx - 0.5
        K[1, 1] *= sy
        K[1, 2] = (K[1, 2] + 0.5) * sy - 0.5
        return CameraIntrinsics(width, height, K, self.D.copy())

    def check_image(self, image, *, name: str = "image") -> None:
        """Raise ``ValueError`` unless ``image`` is (height, width[, channels])."""
        shape = np.shape(image)
        if len(shape) < 2 or shape[0] != self.height or shape[1] != self.width:
            raise ValueError(f"{name} has shape {shape}, intrinsics are for {self.width}x{self.height}")

    # --- projection --------------------------------------------------------------------------------

    def project(self, points_camera_m, *, distort: bool = True) -> np.ndarray:
        """Pixels (N, 2) of camera-frame points (N, 3). Points at or behind z = 0 give NaN."""
        points = check_points_3d(points_camera_m)
        out = np.full((len(points), 2), np.nan)
        front = points[:, 2] > 1e-9
        if not np.any(front):
            return out
        if distort and self.has_distortion:
            pixels, _ = cv2.projectPoints(points[front].reshape(-1, 1, 3), np.zeros(3), np.zeros(3), self.K, self.D)
            out[front] = pixels.reshape(-1, 2)
        else:
            xy = points[front, :2] / points[front, 2:3]
            out[front] = xy * (self.fx, self.fy) + (self.cx, self.cy)
        return out

    def undistort_pixels(self, pixels_px) -> np.ndarray:
        """Distorted pixels (N, 2) → ideal-pinhole pixels (N, 2) with the same ``K``."""
        pixels = check_points_2d(pixels_px)
        if not self.has_distortion or len(pixels) == 0:
            return pixels.copy()
        return _undistort_points(pixels.reshape(-1, 1, 2), self.K, self.D).reshape(-1, 2)

    def rays(self, pixels_px, *, distorted: bool = True) -> np.ndarray:
        """Viewing rays (N, 3) with z = 1 in the camera frame for pixels (N, 2)."""
        pixels = check_points_2d(pixels_px)
        if distorted:
            pixels = self.undistort_pixels(pixels)
        xy = (pixels - (self.cx, self.cy)) / (self.fx, self.fy)
        return np.column_stack([xy, np.ones(len(xy))])

    def unproject(self, pixels_px, depth_m, *, distorted: bool = True) -> np.ndarray:
        """Camera-frame points (N, 3) at optical-axis depth ``depth_m`` (N,) (z, not range) for pixels (N, 2)."""
        rays = self.rays(pixels_px, distorted=distorted)
        depth = np.asarray(depth_m, dtype=np.float64).reshape(-1)
        if depth.shape != (len(rays),):
            raise ValueError(f"depth_m must have shape ({len(rays)},), got {depth.shape}")
        return rays * depth[:, None]

    # --- Pupil's intrinsics dict -------------------------------------------------------------------

    def to_pupil(self) -> dict:
        """The per-resolution entry of a Pupil ``.intrinsics`` file (``cam_type`` "radial")."""
        return {
            "camera_matrix": self.K.tolist(),
            "dist_coefs": [self.D.tolist()],
            "resolution": [self.width, self.height],
            "cam_type": "radial",
        }

    @classmethod
    def from_pupil(cls, entry: dict) -> "CameraIntrinsics":
        """Build from a Pupil ``.intrinsics`` resolution entry; only "radial" (and "dummy") are supported."""
        try:
            cam_type = entry.get("cam_type", "radial")
            width, height = (int(v) for v in entry["resolution"])
            K = np.asarray(entry["camera_matrix"], dtype=np.float64)
            D = np.asarray(entry.get("dist_coefs", []), dtype=np.float64).reshape(-1)
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"not a Pupil intrinsics entry: {exc}") from exc
        if cam_type == "dummy":
            D = np.zeros(5)
        elif cam_type != "radial":
            raise ValueError(f"camera type {cam_type!r} is not supported (only 'radial')")
        return cls(width, height, K, D)

    def __eq__(self, other) -> bool:
        if not isinstance(other, CameraIntrinsics):
            return NotImplemented
        return (self.size == other.size and np.array_equal(self.K, other.K)
                and np.array_equal(self.D, other.D))

    def __hash__(self) -> int:
        return hash((self.size, self.K.tobytes(), self.D.tobytes()))
