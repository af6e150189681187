"""Synthetic infrared eye camera: where the pupil images, how much the lid covers it, and the frame itself.

Model (millimetres are Pupil's eye-model unit; everything here is metres, converted where datums are built):

- The eye rotates about its centre; the pupil is a disc of radius ``pupil_radius_m`` whose centre lies
  ``EYE_RADIUS_M`` (pye3d's 10.392 mm) from the eye centre along the gaze normal; the iris is a 6 mm disc
  at the same place.
- The eye camera sits below the eye, in front of it and a little to the temple, and looks at the eye
  centre; it is a distortion-free pinhole. eye0 (the right eye) has its camera mounted upside down, so its
  raw frames — the ones Pupil records and detects on — show the eye rotated by 180°; Pupil only flips the
  display. The frames rendered here are raw frames.
- Lids are curves in the (upright) image between two eye corners. The upper lid follows the gaze
  vertically and comes down to the lower lid as ``closure`` goes from 0 to 1.

Grey levels follow IR eye images: skin bright, sclera brighter, iris mid grey, pupil darkest, glints white.

Frames: ``eye_camera`` = this camera's raw optical frame (OpenCV axes, x right, y down, z forward, in the
raw image); ``camera`` = the world camera. ``T_camera_eyecam`` maps eye-camera points into the world
camera frame. The upright frame differs from the raw one only by a 180° roll for an upside-down camera.

Cost: every per-pixel array is precomputed; a frame is three anti-aliased ellipse fills on small crops and
a few vector operations on (H, W) float32 arrays.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from pupil_plugin.core.camera import CameraIntrinsics
from pupil_plugin.simulator.head_motion import EYE_CENTER_CAMERA_M
from shared.geometry import transform_from

__all__ = [
    "EYE_RADIUS_M",
    "IRIS_RADIUS_M",
    "EyeCamera",
    "EyeProjection",
    "visible_fraction",
    "ellipse_of_disc",
]

#: pye3d's eye radius: eye centre (rotation centre) to pupil centre.
EYE_RADIUS_M = 10.392304845413264e-3
IRIS_RADIUS_M = 6.0e-3

# Focal length as a fraction of the image width: a 192 px frame sees ~36 mm of face at the eye.
_FOCAL_PER_WIDTH = 140.0 / 192.0
_CAMERA_DISTANCE_M = 0.034
# Eye centre → camera direction in the world camera frame: below, in front, to the temple.
_CAMERA_DIRECTION = np.array([0.25, 0.50, 0.85])
# The camera aims at the resting pupil's neighbourhood, this far in front of the eye centre.
_AIM_FORWARD_M = 0.8 * 10.392304845413264e-3

_SKIN, _SCLERA, _IRIS, _PUPIL, _GLINT, _LASH = 168.0, 196.0, 108.0, 28.0, 250.0, 84.0


@dataclass(frozen=True)
class EyeProjection:
    """Image-space eye features for N frames, raw image pixels (x = column, y = row).

    Ellipses use OpenCV's RotatedRect convention: full axis lengths ``(minor, major)``, and the first
    (minor) axis lies along ``angle_deg`` measured from the image x axis towards +y.
    """

    pupil_center_px: np.ndarray  #: (N, 2)
    pupil_axes_px: np.ndarray  #: (N, 2) minor, major
    pupil_angle_deg: np.ndarray  #: (N,)
    iris_center_px: np.ndarray
    iris_axes_px: np.ndarray
    iris_angle_deg: np.ndarray
    glint_px: np.ndarray  #: (N, 2)
    pupil_center_eyecam_m: np.ndarray  #: (N, 3) pupil disc centre in the eye camera frame


def ellipse_of_disc(center_m, normal, radius_m, K):
    """Exact perspective image of discs in one distortion-free pinhole.

    Parameters
    ----------
    center_m : (N, 3) float
        Disc centres in the camera frame (z > 0), metres.
    normal : (N, 3) float
        Unit disc normals.
    radius_m : (N,) float
        Disc radii, metres.
    K : (3, 3) float
        Camera matrix.

    Returns
    -------
    center_px (N, 2), axes_px (N, 2) full lengths (minor, major), angle_deg (N,) of the minor axis.
    """
    c = np.asarray(center_m, dtype=np.float64)
    n = np.asarray(normal, dtype=np.float64)
    r = np.asarray(radius_m, dtype=np.float64).reshape(-1)
    # A ray λx meets the disc plane at λ = (n·c)/(n·x); |λx − c| = r gives the cone (normalised image):
    # (n·c)² xᵀx − (n·c)(xᵀc nᵀx + xᵀn cᵀx) + (|c|² − r²)(n·x)² = 0.
    nc = np.einsum("ij,ij->i", n, c)
    Q = (nc ** 2)[:, None, None] * np.eye(3)
    Q -= nc[:, None, None] * (c[:, :, None] * n[:, None, :] + n[:, :, None] * c[:, None, :])
    Q += (np.einsum("ij,ij->i", c, c) - r * r)[:, None, None] * (n[:, :, None] * n[:, None, :])
    K_inv = np.linalg.inv(np.asarray(K, dtype=np.float64))
    Q = K_inv.T @ Q @ K_inv
    A, B, C = Q[:, 0, 0], Q[:, 0, 1], Q[:, 1, 1]
    D, E, F = Q[:, 0, 2], Q[:, 1, 2], Q[:, 2, 2]
    det = A * C - B * B
    x0 = (B * E - C * D) / det
    y0 = (B * D - A * E) / det
    f0 = F + D * x0 + E * y0
    half_trace, diff = (A + C) / 2.0, np.hypot((A - C) / 2.0, B)
    lam_big, lam_small = half_trace + diff, half_trace - diff
    minor = 2.0 * np.sqrt(np.abs(f0) / np.abs(lam_big))
    major = 2.0 * np.sqrt(np.abs(f0) / np.abs(lam_small))
    # The eigenvector of the eigenvalue largest in magnitude is the minor axis.
    angle = 0.5 * np.degrees(np.arctan2(2.0 * B, A - C))
    flip = np.abs(lam_big) < np.abs(lam_small)
    minor, major = np.where(flip, major, minor), np.where(flip, minor, major)
    angle = np.where(flip, angle + 90.0, angle) % 180.0
    return np.column_stack([x0, y0]), np.column_stack([minor, major]), angle


def _segment_fraction_below(d):
    """Share of a unit disc's area with y > d (image y down), d in [-1, 1]."""
    d = np.clip(d, -1.0, 1.0)
    return (np.arccos(d) - d * np.sqrt(1.0 - d * d)) / np.pi


def visible_fraction(center_y_px, half_height_px, upper_lid_y_px, lower_lid_y_px) -> np.ndarray:
    """Share of the pupil between the lids (upright image rows), treating it as a disc of that half-height."""
    h = np.maximum(np.asarray(half_height_px, dtype=np.float64), 1e-9)
    below_upper = _segment_fraction_below((upper_lid_y_px - center_y_px) / h)
    above_lower = 1.0 - _segment_fraction_below((lower_lid_y_px - center_y_px) / h)
    return np.clip(below_upper + above_lower - 1.0, 0.0, 1.0)


class EyeCamera:
    """One eye and its camera: geometry, lids, projection and rendering.

    Parameters
    ----------
    eye_id : int
        0 (right eye, camera upside down) or 1 (left eye).
    resolution : int
        Square frame size in pixels: 192 (Pupil's default, 120/200 Hz) or 400.
    eye_center_camera_m : (3,) float, optional
        Eye centre in the world camera frame; Pupil's initial translation by default.
    upside_down : bool, optional
        Raw frames rotated by 180°; by default true for eye0 only, as on the Pupil Core headset.
    seed : int
        Seeds the static textures and the sensor-noise bank.
    """

    def __init__(self, eye_id: int = 0, *, resolution: int = 192, eye_center_camera_m=None,
                 upside_down: bool | None = None, seed: int = 0):
        if eye_id not in (0, 1):
            raise ValueError(f"eye_id must be 0 or 1, got {eye_id!r}")
        if isinstance(resolution, bool) or not isinstance(resolution, (int, np.integer)) or not 64 <= resolution <= 1024:
            raise ValueError(f"resolution must be an integer in [64, 1024] px, got {resolution!r}")
        self.eye_id = int(eye_id)
        self.resolution = int(resolution)
        center = EYE_CENTER_CAMERA_M[eye_id] if eye_center_camera_m is None else eye_center_camera_m
        center = np.asarray(center, dtype=np.float64).reshape(-1)
        if center.shape != (3,) or not np.all(np.isfinite(center)):
            raise ValueError(f"eye_center_camera_m must be 3 finite numbers, got {center.tolist()}")
        self.eye_center_camera_m = center
        self.upside_down = (eye_id == 0) if upside_down is None else bool(upside_down)

        f = _FOCAL_PER_WIDTH * resolution
        c = (resolution - 1) / 2.0
        self.intrinsics = CameraIntrinsics(resolution, resolution, np.array([[f, 0, c], [0, f, c], [0, 0, 1.0]]),
                                           np.zeros(5))
        self.T_camera_eyecam = self._mount(center)
        self.R_eyecam_camera = self.T_camera_eyecam[:3, :3].T
        self.eye_center_eyecam_m = self.R_eyecam_camera @ (center - self.T_camera_eyecam[:3, 3])

        self._build_lids()
        self._build_textures(seed)

    # --- geometry -------------------------------------------------------------------------------------

    def _mount(self, eye_center):
        direction = _CAMERA_DIRECTION * (1.0 if self.eye_id == 0 else np.array([-1.0, 1.0, 1.0]))
        direction = direction / np.linalg.norm(direction)
        aim = eye_center + np.array([0.0, 0.0, _AIM_FORWARD_M])
        position = eye_center + _CAMERA_DISTANCE_M * direction
        z = (aim - position) / np.linalg.norm(aim - position)
        down = np.array([0.0, 1.0, 0.0])
        y = down - (down @ z) * z
        y /= np.linalg.norm(y)
        x = np.cross(y, z)
        R = np.column_stack([x, y, z])
        if self.upside_down:
            R = R @ np.diag([-1.0, -1.0, 1.0])
        return transform_from(R, position)

    def _raw_from_upright(self, px):
        """Pixel coordinates (..., 2) in the upright image ↔ raw image (the map is its own inverse)."""
        px = np.asarray(px, dtype=np.float64)
        if not self.upside_down:
            return px.copy()
        return (self.resolution - 1) - px

    def project(self, gaze_normal_camera, pupil_radius_m) -> EyeProjection:
        """Image features of the eye looking along ``gaze_normal_camera`` (N, 3) with pupils (N,) m."""
        normal = np.asarray(gaze_normal_camera, dtype=np.float64)
        if normal.ndim != 2 or normal.shape[1] != 3:
            raise ValueError(f"gaze_normal_camera must have shape (N, 3), got {normal.shape}")
        radius = np.broadcast_to(np.asarray(pupil_radius_m, dtype=np.float64), (len(normal),))
        if not np.all(np.isfinite(normal)) or not np.all(np.isfinite(radius)) or np.any(radius <= 0):
            raise ValueError("gaze normals must be finite and pupil radii finite and > 0")
        norms = np.linalg.norm(normal, axis=1, keepdims=True)
        if np.any(norms < 1e-9):
            raise ValueError("gaze normals must not be zero")
        normal_eyecam = (normal / norms) @ self.R_eyecam_camera.T
        center = self.eye_center_eyecam_m + EYE_RADIUS_M * normal_eyecam
        K = self.intrinsics.K
        pupil_c, pupil_ax, pupil_ang = ellipse_of_disc(center, normal_eyecam, radius, K)
        iris_c, iris_ax, iris_ang = ellipse_of_disc(center, normal_eyecam, np.full(len(radius), IRIS_RADIUS_M), K)
        # The corneal reflection of a fixed LED moves about half as far as the pupil.
        glint = self._glint_rest_px + 0.45 * (pupil_c - self._pupil_rest_px)
        return EyeProjection(pupil_c, pupil_ax, pupil_ang, iris_c, iris_ax, iris_ang, glint, center)

    # --- lids -----------------------------------------------------------------------------------------

    def _build_lids(self):
        n = self.resolution
        rest_normal = self.R_eyecam_camera @ np.array([0.0, 0.0, 1.0])
        rest_center = (self.eye_center_eyecam_m + EYE_RADIUS_M * rest_normal)[None, :]
        self._pupil_rest_px = ellipse_of_disc(rest_center, rest_normal[None, :], np.array([2e-3]),
                                               self.intrinsics.K)[0][0]
        up = self._raw_from_upright(self._pupil_rest_px)  # upright coordinates of the resting pupil
        # The LED's reflection sits below and to the side of the resting pupil in the upright image.
        self._glint_rest_px = self._raw_from_upright(up + np.array([0.06, 0.10]) * n)
        self._rest_upright_px = up
        half_width = 0.40 * n
        self._upper_open_height = 0.17 * n  # above the resting pupil centre, at the middle of the lid
        self._lower_height = 0.15 * n
        x = np.arange(n, dtype=np.float64)
        s = (x - up[0]) / half_width
        shape = np.clip(1.0 - s * s, 0.0, None)
        self._lid_shape = shape
        self._in_fissure = shape > 0
        self._lower_lid_y = up[1] + self._lower_height * shape

    def lid_rows(self, closure, pupil_center_raw_px, columns=None):
        """Upper and lower lid rows in the upright image.

        Parameters
        ----------
        closure : (N,) float
            Lid closure, 0 open … 1 closed.
        pupil_center_raw_px : (N, 2) float
            Pupil centres (raw image): the open upper lid follows the gaze.
        columns : (N,) int, optional
            One upright-image column per frame; default every column.

        Returns
        -------
        upper, lower : (N, W) float, or (N,) with ``columns``.
        """
        closure = np.clip(np.asarray(closure, dtype=np.float64).reshape(-1), 0.0, 1.0)
        center_up = self._raw_from_upright(np.asarray(pupil_center_raw_px, dtype=np.float64).reshape(-1, 2))
        if columns is None:
            shape, lower = self._lid_shape[None, :], self._lower_lid_y[None, :]
            closure, center_y = closure[:, None], center_up[:, 1:2]
        else:
            shape, lower = self._lid_shape[columns], self._lower_lid_y[columns]
            center_y = center_up[:, 1]
        # Lid–eye coordination: the open upper lid rises and falls with the pupil (Becker & Fuchs 1988).
        rest_y = self._rest_upright_px[1]
        upper_open = rest_y + 0.7 * (center_y - rest_y) - self._upper_open_height * shape
        closed = lower - 1.5
        upper = upper_open + closure * (closed - upper_open)
        return upper, np.broadcast_to(lower, upper.shape)

    def pupil_visible_fraction(self, projection: EyeProjection, closure) -> np.ndarray:
        """Share (N,) of each pupil left uncovered by the lids."""
        center_up = self._raw_from_upright(projection.pupil_center_px)
        column = np.clip(np.round(center_up[:, 0]).astype(int), 0, self.resolution - 1)
        upper, lower = self.lid_rows(closure, projection.pupil_center_px, column)
        minor, major = projection.pupil_axes_px[:, 0] / 2, projection.pupil_axes_px[:, 1] / 2
        theta = np.radians(projection.pupil_angle_deg)
        half_height = np.sqrt((minor * np.sin(theta)) ** 2 + (major * np.cos(theta)) ** 2)
        return visible_fraction(center_up[:, 1], half_height, upper, lower)

    # --- rendering ------------------------------------------------------------------------------------

    def _build_textures(self, seed: int):
        n = self.resolution
        rng = np.random.default_rng(seed)
        yy, xx = np.mgrid[0:n, 0:n].astype(np.float32)
        self._rows = yy[:, :1].copy()

        def smooth_noise(sigma_px, amplitude):
            field = rng.standard_normal((n, n)).astype(np.float32)
            field = cv2.GaussianBlur(field, (0, 0), sigma_px)
            return amplitude * field / max(float(field.std()), 1e-6)

        r = np.hypot(xx - n / 2, yy - n / 2) / n
        self._skin = (_SKIN - 25.0 * r + smooth_noise(0.04 * n, 6.0)).astype(np.float32)
        sclera = _SCLERA - 18.0 * r + smooth_noise(0.03 * n, 4.0)
        self._sclera = sclera.astype(np.float32)
        self._columns = xx[:1, :].copy()
        self._noise_bank = [rng.normal(0.0, 2.5, (n, n)).astype(np.float32) for _ in range(8)]
        self._lash_width = max(1.5, 0.012 * n)

    def _fill_ellipse(self, image, center, axes, angle_deg, value):
        """Blend ``value`` into float32 ``image`` inside an ellipse, anti-aliased by its distance to the rim."""
        a, b = max(axes[0] / 2.0, 0.3), max(axes[1] / 2.0, 0.3)
        n = self.resolution
        x0, x1 = int(max(np.floor(center[0] - b - 2), 0)), int(min(np.ceil(center[0] + b + 2), n - 1)) + 1
        y0, y1 = int(max(np.floor(center[1] - b - 2), 0)), int(min(np.ceil(center[1] + b + 2), n - 1)) + 1
        if x0 >= x1 or y0 >= y1:
            return
        dx = self._columns[:, x0:x1] - np.float32(center[0])
        dy = self._rows[y0:y1] - np.float32(center[1])
        c, s = np.float32(np.cos(np.radians(angle_deg))), np.float32(np.sin(np.radians(angle_deg)))
        u, v = dx * c + dy * s, dy * c - dx * s
        ua, vb = u / np.float32(a * a), v / np.float32(b * b)
        f = u * ua + v * vb - 1.0
        distance = f / (2.0 * np.sqrt(ua * ua + vb * vb) + 1e-6)
        coverage = np.clip(0.5 - distance, 0.0, 1.0)
        crop = image[y0:y1, x0:x1]
        crop += coverage * (np.float32(value) - crop)

    def render(self, projection: EyeProjection, closure, index: int, *, noise_index: int = 0) -> np.ndarray:
        """The raw (H, W) uint8 frame ``index`` of ``projection`` with lid closure ``closure[index]``."""
        if not 0 <= index < len(projection.pupil_center_px):
            raise ValueError(f"index {index} outside the {len(projection.pupil_center_px)} projected frames")
        closure_i = float(np.clip(np.asarray(closure).reshape(-1)[index], 0.0, 1.0))
        eye = self._sclera.copy()
        to_up = self._raw_from_upright
        self._fill_ellipse(eye, to_up(projection.iris_center_px[index]), projection.iris_axes_px[index],
                           projection.iris_angle_deg[index], _IRIS)
        self._fill_ellipse(eye, to_up(projection.pupil_center_px[index]), projection.pupil_axes_px[index],
                           projection.pupil_angle_deg[index], _PUPIL)
        glint_diameter = 0.024 * self.resolution
        self._fill_ellipse(eye, to_up(projection.glint_px[index]), (glint_diameter, glint_diameter), 0.0, _GLINT)

        upper, lower = self.lid_rows([closure_i], projection.pupil_center_px[index:index + 1])
        upper, lower = upper[0].astype(np.float32), lower[0].astype(np.float32)
        rows = self._rows
        inside = np.clip(rows - upper + 0.5, 0.0, 1.0) * np.clip(lower - rows + 0.5, 0.0, 1.0)
        inside *= self._in_fissure[None, :]
        lash = np.clip(1.0 - np.abs(upper - rows) / self._lash_width, 0.0, 1.0) * self._in_fissure[None, :]
        skin = self._skin - (self._skin - _LASH) * lash
        frame = skin + inside * (eye - skin)
        frame += self._noise_bank[noise_index % len(self._noise_bank)]
        frame = np.clip(frame, 0.0, 255.0).astype(np.uint8)
        if self.upside_down:
            frame = np.ascontiguousarray(frame[::-1, ::-1])
        return frame
