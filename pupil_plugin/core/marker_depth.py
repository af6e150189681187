"""Robust 3D marker corners from depth aligned to the colour image.

A corner pixel sits on the marker's outer edge, where aligned depth is at its worst (edge blur, alignment error,
holes). So we do not read depth at the corners: we sample a grid of depth pixels inside each marker, correct them
(thesis Eq. 4.1), fit a plane to them robustly and intersect the corner rays with that plane.

A plane ``n·X = d`` seen through normalised image coordinates ``(x, y)`` (ray ``(x, y, 1)``) has inverse depth
``1/z = (n_x x + n_y y + n_z) / d``: affine in ``(x, y)``. The fit is therefore a small weighted linear least
squares per marker, run for all markers at once and iteratively reweighted (Tukey biweight) so holes, flying
pixels and a patch of background do not drag it. Over a 5.6 cm marker ``z`` is nearly constant, so fitting inverse
depth weighs the samples as fitting depth would.

A marker is rejected, with a reason, when its depth is missing or too sparse, when the plane explains too few
samples or explains them badly, when the plane's normal disagrees with the orientation the marker's image shows,
or when the 3D square it yields is not the size of the marker.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import cv2
import numpy as np

from pupil_plugin.core.camera import CameraIntrinsics
from pupil_plugin.core.depth_correction import DepthCorrection
from pupil_plugin.core.markers import quad_lattice

__all__ = ["MarkerDepthParams", "MarkerCorners3D", "marker_corners_3d", "check_depth_image"]

_TUKEY_C = 4.685
_IRLS_ITERATIONS = 3


@dataclass(frozen=True)
class MarkerDepthParams:
    """Sampling and acceptance of marker depth.

    Attributes
    ----------
    grid : int
        Depth is sampled on a ``grid × grid`` lattice inside each marker.
    sample_scale : float
        The lattice covers the marker's square scaled by this about its centre: 1 = the black square, larger
        includes the white margin (which lies on the same surface), smaller keeps away from the edge.
    min_depth_m, max_depth_m : float
        Corrected depth outside this range counts as missing.
    min_valid_fraction : float
        At least this fraction of the samples must carry depth.
    min_inlier_fraction : float
        At least this fraction of the samples with depth must lie on the plane (within Tukey's cut-off).
    residual_floor_m : float
        Smallest scale the robust fit assumes for the depth noise (keeps perfect synthetic depth well-posed).
    max_plane_rms_m : (float, float)
        ``(a, b)``: the inliers' RMS distance from the plane must stay below ``a + b z²`` (depth noise of active
        stereo grows with the square of the distance).
    max_normal_angle_deg : float
        Largest angle between the depth plane's normal and the nearer of the two marker normals its image allows.
    max_size_error : float
        Largest relative difference between the mean side of the 3D square and the marker's size. A gross check:
        far markers seen obliquely have plane tilts several degrees off, which alone changes the size by 15 %.
    """

    grid: int = 12
    sample_scale: float = 1.0
    min_depth_m: float = 0.2
    max_depth_m: float = 6.0
    min_valid_fraction: float = 0.4
    min_inlier_fraction: float = 0.6
    residual_floor_m: float = 0.0005
    max_plane_rms_m: tuple[float, float] = (0.004, 0.006)
    max_normal_angle_deg: float = 30.0
    max_size_error: float = 0.25

    def __post_init__(self):
        if not isinstance(self.grid, int) or not 3 <= self.grid <= 64:
            raise ValueError(f"grid must be an integer in [3, 64], got {self.grid!r}")
        if not 0.1 <= self.sample_scale <= 2.0:
            raise ValueError(f"sample_scale must be in [0.1, 2], got {self.sample_scale}")
        if not 0 <= self.min_depth_m < self.max_depth_m:
            raise ValueError(f"need 0 <= min_depth_m < max_depth_m, got {self.min_depth_m}, {self.max_depth_m}")
        for name in ("min_valid_fraction", "min_inlier_fraction"):
            if not 0 < getattr(self, name) <= 1:
                raise ValueError(f"{name} must be in (0, 1], got {getattr(self, name)}")
        if len(tuple(self.max_plane_rms_m)) != 2 or min(self.max_plane_rms_m) < 0:
            raise ValueError(f"max_plane_rms_m must be two non-negative numbers, got {self.max_plane_rms_m!r}")
        if self.residual_floor_m <= 0 or self.max_normal_angle_deg <= 0 or self.max_size_error <= 0:
            raise ValueError("residual_floor_m, max_normal_angle_deg and max_size_error must be positive")


@dataclass(frozen=True)
class MarkerCorners3D:
    """3D corners of detected markers in the camera frame, row for row with the detections.

    Attributes
    ----------
    corners_camera_m : (N, 4, 3) float64
        Corner positions, camera frame, metres, ArUco order; NaN for rejected markers.
    valid : (N,) bool
    reasons : tuple of str
        Why each marker was rejected ("" for a valid one).
    corner_depth_sigma_m : (N, 4) float64
        Standard deviation of each corner's depth implied by the plane fit (NaN if rejected).
    plane_rms_m : (N,) float64
        RMS distance of the inlier samples from the plane, along z.
    normals_camera : (N, 3) float64
        Unit normal of the depth plane, towards the camera.
    samples : (N,) int64
        Samples with depth.
    """

    corners_camera_m: np.ndarray
    valid: np.ndarray
    reasons: tuple[str, ...]
    corner_depth_sigma_m: np.ndarray
    plane_rms_m: np.ndarray
    normals_camera: np.ndarray
    samples: np.ndarray

    def __len__(self) -> int:
        return len(self.valid)


def check_depth_image(depth_m, intrinsics: CameraIntrinsics) -> np.ndarray:
    """Return ``depth_m`` as a 2D float array of the intrinsics' size, or raise ``ValueError``."""
    depth = np.asarray(depth_m)
    if depth.ndim != 2:
        raise ValueError(f"depth_m must be a 2D image, got shape {depth.shape}")
    if depth.dtype not in (np.float32, np.float64):
        raise ValueError(f"depth_m must be float metres (float32 or float64), got {depth.dtype}")
    intrinsics.check_image(depth, name="depth_m")
    return depth


def marker_corners_3d(depth_m, corners_px, intrinsics: CameraIntrinsics, marker_size_m, *,
                      correction: DepthCorrection = DepthCorrection(),
                      params: MarkerDepthParams = MarkerDepthParams(),
                      undistorted_px=None, expected_normals_camera=None) -> MarkerCorners3D:
    """Camera-frame 3D corners of markers from depth aligned to the colour image.

    Parameters
    ----------
    depth_m : (H, W) float32 or float64
        Measured depth (optical-axis z) in metres, aligned to the colour image; 0 or NaN = none.
    corners_px : (N, 4, 2) float
        Marker corners on the distorted colour image, ArUco order.
    intrinsics : CameraIntrinsics
        Of the colour image (and so of the aligned depth).
    marker_size_m : float or (N,) float
        Side of each marker's black square.
    correction : DepthCorrection
        Applied to every depth sample before the fit.
    params : MarkerDepthParams
    undistorted_px : (N, 4, 2) float, optional
        The corners undistorted (saves undistorting them again).
    expected_normals_camera : (N, 3) float, optional
        Marker normals (out of the face) expected in the camera frame, e.g. from the marker map and a predicted
        pose; NaN rows unknown. Given, the depth plane is checked against them, otherwise against the two normals
        the marker's image allows.
    """
    depth = check_depth_image(depth_m, intrinsics)
    corners = np.asarray(corners_px, dtype=np.float64)
    if corners.ndim != 3 or corners.shape[1:] != (4, 2):
        raise ValueError(f"corners_px must have shape (N, 4, 2), got {corners.shape}")
    n = len(corners)
    size = np.broadcast_to(np.asarray(marker_size_m, dtype=np.float64), (n,))
    if not (np.all(np.isfinite(size)) and np.all(size > 0)):
        raise ValueError(f"marker sizes must be positive, got {np.asarray(marker_size_m).tolist()}")
    if n == 0:
        return _empty()
    reasons = [""] * n

    def reject(mask, message):
        for i in np.flatnonzero(mask):
            if not reasons[i]:
                reasons[i] = message(i)

    finite = np.all(np.isfinite(corners), axis=(1, 2))
    reject(~finite, lambda i: "corner pixels are not finite")
    corners = np.where(finite[:, None, None], corners, 0.0)

    # --- sample the marker's interior ---------------------------------------------------------------
    g = params.grid
    sample_px = quad_lattice(g, params.sample_scale) @ corners  # (N, S, 2)
    cols = np.rint(sample_px[..., 0]).astype(np.intp)
    rows = np.rint(sample_px[..., 1]).astype(np.intp)
    inside = (cols >= 0) & (cols < intrinsics.width) & (rows >= 0) & (rows < intrinsics.height) & finite[:, None]
    np.clip(cols, 0, intrinsics.width - 1, out=cols)
    np.clip(rows, 0, intrinsics.height - 1, out=rows)
    z = correction.apply(np.where(inside, depth[rows, cols], 0.0))
    has_depth = inside & (z >= params.min_depth_m) & (z <= params.max_depth_m)
    samples = has_depth.sum(axis=1)
    reject(samples < params.min_valid_fraction * g * g,
           lambda i: f"depth missing: {samples[i]} of {g * g} samples inside the marker have depth")

    # --- robust plane in inverse depth --------------------------------------------------------------
    rays = _pixel_rays(intrinsics, cols, rows)
    z = np.where(has_depth, z, 1.0)
    inv_z = 1.0 / z
    # Start from the median depth, a plane facing the camera: least squares would start wherever a patch of
    # background drags it and reweighting would not recover. The marker's own tilt spans a few centimetres,
    # within the first, wide Tukey window.
    plane = np.zeros((n, 3))
    plane[:, 2] = 1.0 / _masked_median(z, has_depth).clip(1e-6)
    for _ in range(_IRLS_ITERATIONS):
        residual_m, scale, weights = _reweight(rays, z, plane, has_depth, params.residual_floor_m)
        plane = _weighted_plane(rays, inv_z, weights)
    residual_m, scale, weights = _reweight(rays, z, plane, has_depth, params.residual_floor_m)
    inliers = weights > 0
    n_inliers = inliers.sum(axis=1)
    inlier_fraction = n_inliers / np.maximum(samples, 1)
    reject(inlier_fraction < params.min_inlier_fraction,
           lambda i: f"depth inconsistent: the plane fits {inlier_fraction[i]:.0%} of the marker's samples")
    plane_rms = np.sqrt(np.sum(np.where(inliers, residual_m, 0.0) ** 2, axis=1) / np.maximum(n_inliers, 1))

    # --- corners on the plane -----------------------------------------------------------------------
    if undistorted_px is None:
        corner_rays = intrinsics.rays(corners.reshape(-1, 2)).reshape(n, 4, 3)
    else:
        undistorted = np.asarray(undistorted_px, dtype=np.float64).reshape(n, 4, 2)
        corner_rays = np.concatenate([(undistorted - (intrinsics.cx, intrinsics.cy)) / (intrinsics.fx, intrinsics.fy),
                                      np.ones((n, 4, 1))], axis=2)
    corner_inv_z = np.matmul(corner_rays, plane[:, :, None])[..., 0]
    reject(np.any(~(corner_inv_z > 0), axis=1), lambda i: "depth plane does not face the camera at the corners")
    corner_z = 1.0 / np.where(corner_inv_z > 0, corner_inv_z, np.inf)
    points = corner_rays * corner_z[..., None]
    mean_z = corner_z.mean(axis=1)
    rms_limit = params.max_plane_rms_m[0] + params.max_plane_rms_m[1] * mean_z**2
    reject(plane_rms > rms_limit,
           lambda i: f"depth too noisy: {plane_rms[i] * 1000:.1f} mm RMS off the plane at "
                     f"{mean_z[i]:.2f} m (limit {rms_limit[i] * 1000:.1f} mm)")

    normals = -plane / np.linalg.norm(plane, axis=1, keepdims=True).clip(1e-12)
    candidates = np.full((n, 2, 3), np.nan)
    if expected_normals_camera is not None:
        candidates[:, 0] = np.asarray(expected_normals_camera, dtype=np.float64).reshape(n, 3)
    unknown = ~np.all(np.isfinite(candidates[:, 0]), axis=1) & finite
    if np.any(unknown):
        undistorted = (intrinsics.undistort_pixels(corners[unknown].reshape(-1, 2)).reshape(-1, 4, 2)
                       if undistorted_px is None else np.asarray(undistorted_px, dtype=np.float64)[unknown])
        candidates[unknown] = _image_normals(undistorted, intrinsics, size[unknown])
    cosines = np.nan_to_num(np.einsum("nd,njd->nj", normals, candidates), nan=-1.0).max(axis=1)
    angle_deg = np.degrees(np.arccos(np.clip(cosines, -1.0, 1.0)))
    reject(angle_deg > params.max_normal_angle_deg,
           lambda i: f"depth plane tilted {angle_deg[i]:.0f} deg from the marker's image")
    sides = np.linalg.norm(points - np.roll(points, -1, axis=1), axis=2).mean(axis=1)
    size_error = sides / size - 1.0
    reject(~(np.abs(size_error) <= params.max_size_error),
           lambda i: f"3D square is {sides[i] * 100:.1f} cm across, the marker {size[i] * 100:.1f} cm")

    sigma = _corner_depth_sigma(rays, weights, scale, corner_rays, corner_z)
    valid = np.array([not r for r in reasons])
    return MarkerCorners3D(
        corners_camera_m=np.where(valid[:, None, None], points, np.nan),
        valid=valid,
        reasons=tuple(reasons),
        corner_depth_sigma_m=np.where(valid[:, None], sigma, np.nan),
        plane_rms_m=plane_rms,
        normals_camera=normals,
        samples=samples.astype(np.int64),
    )


def _reweight(rays, z, plane, has_depth, floor_m):
    """Residuals (N, S) in metres, their robust scale (N,) and Tukey weights (N, S) for a plane."""
    residual = _depth_residual(rays, z, plane, has_depth)
    scale = np.maximum(1.4826 * _masked_median(np.abs(residual), has_depth), floor_m)
    return residual, scale, _tukey(residual / scale[:, None]) * has_depth


def _empty() -> MarkerCorners3D:
    return MarkerCorners3D(np.zeros((0, 4, 3)), np.zeros(0, bool), (), np.zeros(0), np.zeros(0), np.zeros((0, 3)),
                           np.zeros(0, np.int64))


@functools.lru_cache(maxsize=4)
def _ray_map(intrinsics: CameraIntrinsics) -> np.ndarray:
    """Normalised undistorted coordinates (H, W, 2) float32 of every pixel centre, computed once per camera."""
    cols, rows = np.meshgrid(np.arange(intrinsics.width, dtype=np.float32),
                             np.arange(intrinsics.height, dtype=np.float32))
    pixels = np.stack([cols, rows], axis=-1).reshape(-1, 1, 2)
    xy = cv2.undistortPoints(pixels, intrinsics.K, intrinsics.D)
    return xy.reshape(intrinsics.height, intrinsics.width, 2)


def _pixel_rays(intrinsics: CameraIntrinsics, cols, rows) -> np.ndarray:
    """Rays ``(x, y, 1)`` (…, 3) through the centres of integer pixels (distorted image)."""
    if intrinsics.has_distortion:
        xy = _ray_map(intrinsics)[rows, cols].astype(np.float64)
    else:
        xy = np.stack([(cols - intrinsics.cx) / intrinsics.fx, (rows - intrinsics.cy) / intrinsics.fy], axis=-1)
    return np.concatenate([xy, np.ones(xy.shape[:-1] + (1,))], axis=-1)


def _normal_matrix(rays, weights) -> np.ndarray:
    """``Σ w rayᵢ rayᵢᵀ`` per marker (N, 3, 3); an empty marker gets the identity, so it stays solvable."""
    normal = np.matmul(rays.transpose(0, 2, 1) * weights[:, None, :], rays)
    empty = np.trace(normal, axis1=1, axis2=2) <= 0
    normal[empty] = np.eye(3)
    return normal


def _weighted_plane(rays, inv_z, weights) -> np.ndarray:
    """Per marker, ``p`` minimising ``Σ w (rays·p − 1/z)²``; (N, 3)."""
    rhs = np.matmul(rays.transpose(0, 2, 1), (weights * inv_z)[..., None])
    return np.linalg.solve(_normal_matrix(rays, weights), rhs)[..., 0]


def _depth_residual(rays, z, plane, mask) -> np.ndarray:
    """Sample depth minus the plane's depth along the same ray, metres; 0 where ``mask`` is False."""
    inv = np.matmul(rays, plane[..., None])[..., 0]
    with np.errstate(divide="ignore", invalid="ignore"):
        residual = z - 1.0 / inv
    return np.where(mask & np.isfinite(residual), residual, 0.0)


def _masked_median(values, mask) -> np.ndarray:
    """Median per row of ``values`` over ``mask`` (N,); 0 for a row without any."""
    ordered = np.sort(np.where(mask, values, np.inf), axis=1)
    count = mask.sum(axis=1)
    middle = ordered[np.arange(len(ordered)), np.maximum(count - 1, 0) // 2]
    return np.where(count > 0, middle, 0.0)


def _tukey(r) -> np.ndarray:
    x = np.clip(np.abs(r) / _TUKEY_C, 0.0, 1.0)
    return (1.0 - x**2) ** 2


def _corner_depth_sigma(rays, weights, scale, corner_rays, corner_z) -> np.ndarray:
    """Standard deviation (N, 4) of each corner's depth from the plane parameters' covariance.

    Corners lie at the edge of the sampled square, so the plane's tilt uncertainty counts: a corner is about
    2.6 times as uncertain as the plane's centre.
    """
    normal = _normal_matrix(rays, weights)
    corner_z = np.where(np.isfinite(corner_z), corner_z, 0.0)  # rejected markers: any finite number will do
    # Residual scale in inverse depth at this distance: δ(1/z) = δz / z².
    sigma_inv = scale / np.maximum(corner_z.mean(axis=1), 1e-3) ** 2
    covariance = np.linalg.inv(normal) * (sigma_inv**2)[:, None, None]
    var_inv = np.einsum("nki,nij,nkj->nk", corner_rays, covariance, corner_rays)
    return np.sqrt(np.clip(var_inv, 0.0, None)) * corner_z**2


def _image_normals(undistorted_px: np.ndarray, intrinsics: CameraIntrinsics, size_m: np.ndarray) -> np.ndarray:
    """Both marker normals (N, 2, 3) a marker's image allows, camera frame, out of the face.

    One small square's image fixes its tilt but not the tilt's sign (the IPPE ambiguity), so a depth plane is
    consistent with the image if it matches either solution.
    """
    normals = np.full((len(undistorted_px), 2, 3), np.nan)
    for k, (pixels, side) in enumerate(zip(undistorted_px, size_m)):
        half = side / 2
        square = np.array([[-half, half, 0.0], [half, half, 0.0], [half, -half, 0.0], [-half, -half, 0.0]])
        try:
            count, rvecs, _, _ = cv2.solvePnPGeneric(square, pixels.reshape(4, 1, 2), intrinsics.K, None,
                                                     flags=cv2.SOLVEPNP_IPPE_SQUARE)
        except cv2.error:
            continue  # a degenerate quadrilateral: no normal, the marker fails the check
        for j, rvec in enumerate(rvecs[:2]):
            normals[k, j] = cv2.Rodrigues(rvec)[0][:, 2]
    return normals
