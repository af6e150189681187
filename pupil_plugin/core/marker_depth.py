"""Robust 3D marker corners from depth aligned to the colour image.

A corner pixel sits on the marker's outer edge, where aligned depth is at its worst (edge blur, alignment error,
holes). So we do not read depth at the corners: we sample a grid of depth pixels inside each marker, correct them
(thesis Eq. 4.1), fit a plane to them robustly and intersect the corner rays with that plane.

A plane ``n·X = d`` seen through normalised image coordinates ``(x, y)`` (ray ``(x, y, 1)``) has inverse depth
``1/z = (n_x x + n_y y + n_z) / d``: affine in ``(x, y)``. The fit is therefore a small weighted linear least
squares per marker, iteratively reweighted (Tukey biweight) so holes, flying pixels and a patch of background do
not drag it. Over a 5.6 cm marker ``z`` is nearly constant, so fitting inverse depth weighs the samples as fitting
depth would.

All markers are fitted at once, their samples in one (markers, samples) array: a frame's dozen or two markers
cost a few dozen numpy calls, not a few dozen per marker. Every weighted sum of an iteration is one matrix product
(see ``_PlaneFit``), the medians come from one sort, the small systems from one stacked solve.

A marker is rejected, with a reason, when its depth is missing or too sparse, when the plane explains too few
samples or explains them badly, when the plane's normal disagrees with the orientation the marker's image shows,
or when the 3D square it yields is not the size of the marker.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import cv2
import numpy as np

from pupil_plugin.core.camera import CameraIntrinsics
from pupil_plugin.core.depth_correction import DepthCorrection
from pupil_plugin.core.markers import quad_lattice

__all__ = ["MarkerDepthParams", "MarkerCorners3D", "marker_corners_3d", "checked_marker_corners_3d",
           "check_depth_image"]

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
    size = np.asarray(marker_size_m, dtype=np.float64)
    if size.shape != (n,):
        size = np.broadcast_to(size, (n,))
    if n == 0 or not (size.min() > 0 and size.max() < np.inf):
        if not (np.all(np.isfinite(size)) and np.all(size > 0)):
            raise ValueError(f"marker sizes must be positive, got {np.asarray(marker_size_m).tolist()}")
        return _empty()
    if undistorted_px is not None:
        undistorted_px = np.asarray(undistorted_px, dtype=np.float64).reshape(n, 4, 2)
    if expected_normals_camera is not None:
        expected_normals_camera = np.asarray(expected_normals_camera, dtype=np.float64).reshape(n, 3)
    return checked_marker_corners_3d(depth, corners, intrinsics, size, correction=correction, params=params,
                                     undistorted_px=undistorted_px, expected_normals_camera=expected_normals_camera)


def checked_marker_corners_3d(depth_m: np.ndarray, corners_px: np.ndarray, intrinsics: CameraIntrinsics,
                              sizes_m: np.ndarray, *, correction: DepthCorrection, params: MarkerDepthParams,
                              undistorted_px: np.ndarray | None = None,
                              expected_normals_camera: np.ndarray | None = None) -> MarkerCorners3D:
    """:func:`marker_corners_3d` for a caller that has checked its input (the localizer, per frame): nothing is
    checked again.

    ``depth_m`` a 2D float32/float64 image of the intrinsics' size; ``corners_px`` (N, 4, 2) float64 (NaN corners
    are rejected markers, as there); ``sizes_m`` (N,) float64, positive and finite; ``undistorted_px``
    (N, 4, 2) and ``expected_normals_camera`` (N, 3) float64 or None.
    """
    depth, corners, size, n = depth_m, corners_px, sizes_m, len(corners_px)
    if n == 0:
        return _empty()
    finite = None  # all
    if not math.isfinite(np.add.reduce(corners, axis=None)):
        finite = np.isfinite(corners).all(axis=(1, 2))
        corners = np.where(finite[:, None, None], corners, 0.0)
    lattice = _lattice(intrinsics, params.grid, params.sample_scale)
    fit = _PlaneFit(depth, corners, finite, lattice, correction, params)
    plane, squared, cut, weights = fit.run()
    inliers = weights > 0
    n_inliers = np.add.reduce(inliers, axis=1)
    inlier_fraction = n_inliers / (fit.samples if fit.every_sampled else np.maximum(fit.samples, 1))
    plane_rms = np.sqrt(np.add.reduce(np.where(inliers, squared, 0.0), axis=1) / np.maximum(n_inliers, 1))

    # --- corners on the plane -----------------------------------------------------------------------
    if undistorted_px is None:
        corner_rays = intrinsics.rays(corners.reshape(-1, 2)).reshape(n, 4, 3)
    else:
        corner_rays = np.concatenate([(undistorted_px - lattice.principal_px) / lattice.focal_px, _ones(n)], axis=2)
    corner_inv_z = np.matmul(corner_rays, plane[:, :, None])[..., 0]
    facing = corner_inv_z > 0
    corner_z = 1.0 / np.where(facing, corner_inv_z, np.inf)
    points = corner_rays * corner_z[..., None]
    mean_z = corner_z @ _QUARTERS
    rms_limit = params.max_plane_rms_m[0] + params.max_plane_rms_m[1] * mean_z**2
    normals = plane / -np.maximum(np.sqrt(np.einsum("nd,nd->n", plane, plane)), 1e-12)[:, None]
    cosines = _normal_cosines(normals, corners, finite, intrinsics, size, undistorted_px, expected_normals_camera)
    step = np.matmul(_SIDE_STEPS, points)
    sides = np.sqrt(np.einsum("nkd,nkd->nk", step, step)) @ _QUARTERS

    # Passed, in the order of the checks: a marker's reason is the first check it fails.
    passed = np.empty((7, n), bool)
    passed[0] = True if finite is None else finite
    np.greater_equal(fit.samples, params.min_valid_fraction * params.grid**2, out=passed[1])
    np.greater_equal(inlier_fraction, params.min_inlier_fraction, out=passed[2])
    np.logical_and.reduce(facing, axis=1, out=passed[3])
    np.less_equal(plane_rms, rms_limit, out=passed[4])
    # The angle within the limit, as its cosine (NaN, nothing to compare with, fails); the angle itself only for
    # the reason.
    np.greater_equal(cosines, math.cos(math.radians(params.max_normal_angle_deg)), out=passed[5])
    np.less_equal(np.abs(sides / size - 1.0), params.max_size_error, out=passed[6])
    valid = np.logical_and.reduce(passed, axis=0)
    every = valid.all()
    reasons = [""] * n
    if not every:
        for i in np.flatnonzero(~valid).tolist():
            reasons[i] = _reason(int(np.argmin(passed[:, i])), i, fit.samples, params.grid**2, inlier_fraction,
                                 plane_rms, mean_z, rms_limit, cosines, sides, size)
    sigma = _corner_depth_sigma(fit.normal_matrix(weights), cut, corner_rays, corner_z, mean_z)
    return MarkerCorners3D(
        corners_camera_m=points if every else np.where(valid[:, None, None], points, np.nan),
        valid=valid,
        reasons=tuple(reasons),
        corner_depth_sigma_m=sigma if every else np.where(valid[:, None], sigma, np.nan),
        plane_rms_m=plane_rms,
        normals_camera=normals,
        samples=fit.samples.astype(np.int64, copy=False),
    )


_QUARTERS = np.full(4, 0.25)  # the mean of four
# The sides of a quadrilateral from its corners (ArUco order): the next corner minus this one.
_SIDE_STEPS = np.roll(np.eye(4), 1, axis=1) - np.eye(4)
# Rows of the sample features (see ``_PlaneFit``) whose weighted sums make up ``Σ w rayᵢ rayⱼ`` for rays
# ``(x, y, 1)``, row by row, and those of ``Σ w ray / z``.
_NORMAL_ENTRIES = np.array([3, 4, 0, 4, 5, 1, 0, 1, 2])
_RHS_ENTRIES = slice(6, 9)
_TUKEY_C2 = _TUKEY_C**2


@dataclass(frozen=True)
class _Lattice:
    """What sampling markers on one camera's image takes, computed once per camera and sampling grid."""

    weights_t: np.ndarray  # (4, S) bilinear weights of the samples over a marker's corners
    width: int
    height: int
    ray_xy: np.ndarray | None  # (H·W, 2) float32 normalised coordinates of every pixel, if the camera distorts
    x_of_col: np.ndarray  # (W,) float64 normalised x of each column, if it does not
    y_of_row: np.ndarray  # (H,) float64
    principal_px: np.ndarray  # (2,) cx, cy
    focal_px: np.ndarray  # (2,) fx, fy


_LATTICES: dict = {}


def _lattice(intrinsics: CameraIntrinsics, grid: int, scale: float) -> _Lattice:
    # By identity: a caller keeps its intrinsics, and hashing them (their arrays) takes longer than the rest.
    key = (id(intrinsics), grid, scale)
    known = _LATTICES.get(key)
    if known is not None and known[0] is intrinsics:
        return known[1]
    if len(_LATTICES) >= 8:
        _LATTICES.clear()
    lattice = _Lattice(
        weights_t=np.ascontiguousarray(quad_lattice(grid, scale).T),
        width=intrinsics.width,
        height=intrinsics.height,
        ray_xy=_ray_map(intrinsics).reshape(-1, 2) if intrinsics.has_distortion else None,
        x_of_col=(np.arange(intrinsics.width) - intrinsics.cx) / intrinsics.fx,
        y_of_row=(np.arange(intrinsics.height) - intrinsics.cy) / intrinsics.fy,
        principal_px=np.array([intrinsics.cx, intrinsics.cy]),
        focal_px=np.array([intrinsics.fx, intrinsics.fy]),
    )
    _LATTICES[key] = (intrinsics, lattice)
    return lattice


@functools.lru_cache(maxsize=4)
def _ray_map(intrinsics: CameraIntrinsics) -> np.ndarray:
    """Normalised undistorted coordinates (H, W, 2) float32 of every pixel centre, computed once per camera."""
    cols, rows = np.meshgrid(np.arange(intrinsics.width, dtype=np.float32),
                             np.arange(intrinsics.height, dtype=np.float32))
    pixels = np.stack([cols, rows], axis=-1).reshape(-1, 1, 2)
    xy = cv2.undistortPoints(pixels, intrinsics.K, intrinsics.D)
    return xy.reshape(intrinsics.height, intrinsics.width, 2)


@functools.lru_cache(maxsize=64)
def _row_starts(n: int, s: int) -> np.ndarray:
    """Flat index (2n,) of the first element of each row of an (n, s) array, twice."""
    return np.tile(np.arange(n) * s, 2)


@functools.lru_cache(maxsize=64)
def _ones(n: int) -> np.ndarray:
    ones = np.ones((n, 4, 1))
    ones.setflags(write=False)
    return ones


class _PlaneFit:
    """The robust plane fit of all markers at once, on their samples padded to one (N, S) array.

    Every weighted sum the fit takes (normal matrix, right-hand side) is one product of the weights with a stack
    of per-sample features ``x, y, 1, x², xy, y², x/z, y/z, 1/z`` of the rays ``(x, y, 1)``. Samples without depth
    have depth +inf: their squared residual is +inf (or NaN), which sorts last and weighs 0.
    """

    def __init__(self, depth, corners, finite, lattice: _Lattice, correction: DepthCorrection,
                 params: MarkerDepthParams):
        self._floor_m = params.residual_floor_m
        # --- sample the marker's interior
        n, s = len(corners), lattice.weights_t.shape[1]
        # One product for all markers' columns and rows (N·2, 4) @ (4, S): the same sums as weights @ corners.
        by_axis = np.ascontiguousarray(corners.transpose(0, 2, 1)).reshape(-1, 4) @ lattice.weights_t
        pixel = np.rint(by_axis, out=by_axis).astype(np.intp).reshape(n, 2, s)
        cols, rows = pixel[:, 0], pixel[:, 1]
        unsigned = pixel.view(np.uintp)  # a negative index wraps round to a huge one
        everywhere = (finite is None and np.maximum.reduce(unsigned[:, 0], axis=None) < lattice.width
                      and np.maximum.reduce(unsigned[:, 1], axis=None) < lattice.height)
        if not everywhere:
            inside = (cols >= 0) & (cols < lattice.width) & (rows >= 0) & (rows < lattice.height)
            if finite is not None:
                inside &= finite[:, None]
            np.clip(cols, 0, lattice.width - 1, out=cols)
            np.clip(rows, 0, lattice.height - 1, out=rows)
        flat = rows * lattice.width
        flat += cols
        raw = depth.reshape(-1).take(flat) if depth.flags.c_contiguous else depth[rows, cols]
        z = correction.apply(raw if everywhere else np.where(inside, raw, 0.0))
        has_depth = z >= params.min_depth_m
        has_depth &= z <= params.max_depth_m
        if not everywhere:
            has_depth &= inside
        self.samples = samples = np.add.reduce(has_depth, axis=1)
        self._has_depth = has_depth
        z = np.where(has_depth, z, np.inf)  # in the depth's precision, as is 1/z
        self._z_native = z
        self._z = z.astype(np.float64)

        by_feature = np.empty((9, n, s))  # built feature by feature, then laid out marker by marker
        if lattice.ray_xy is None:
            lattice.x_of_col.take(cols, out=by_feature[0])
            lattice.y_of_row.take(rows, out=by_feature[1])
        else:
            by_feature[:2] = lattice.ray_xy.take(flat, axis=0).transpose(2, 0, 1)
        x, y = by_feature[0], by_feature[1]
        by_feature[2] = 1.0
        np.multiply(x, x, out=by_feature[3])
        np.multiply(x, y, out=by_feature[4])
        np.multiply(y, y, out=by_feature[5])
        by_feature[8] = 1.0 / z
        np.multiply(x, by_feature[8], out=by_feature[6])
        np.multiply(y, by_feature[8], out=by_feature[7])
        self._features = np.ascontiguousarray(by_feature.transpose(1, 0, 2))

        # Sorted, a row's median sample is at a fixed index, and its last sample with depth must be finite.
        last = samples - 1
        self._none = None if last.min() >= 0 else samples == 0
        self.every_sampled = self._none is None  # every marker has samples with depth
        if self._none is not None:
            last[self._none] = 0
        self._picks = _row_starts(n, s) + np.concatenate([last // 2, last])

    def run(self):
        """The plane (N, 3) ``p`` with ``1/z = p·(x, y, 1)``, the squared residuals (N, S) in m² (+inf or NaN
        without depth), Tukey's cut-off (c s)² (N,) with c its constant and s = max(1.4826 median |r|, floor)
        the residuals' scale, and the Tukey weights (N, S) times (c s)⁴. A marker whose plane is undetermined
        (its samples do not span one) gets a NaN plane."""
        # Start from the median depth, a plane facing the camera: least squares would start wherever a patch of
        # background drags it and reweighting would not recover. The marker's own tilt spans a few centimetres,
        # within the first, wide Tukey window.
        plane = np.zeros((len(self.samples), 3))
        plane[:, 2] = 1.0 / np.maximum(self._median(np.sort(self._z_native, axis=1), check=False)[0], 1e-6)
        # That plane's depth along every ray is 1 / plane[:, 2] (its x and y terms are 0).
        start_z = 1.0 / plane[:, 2:]
        with np.errstate(divide="ignore", invalid="ignore"):  # rays parallel to a plane never reach it
            for iteration in range(_IRLS_ITERATIONS):
                weights = self._reweight(plane, start_z if iteration == 0 else None)[2]
                sums = np.matmul(self._features, weights[:, :, None])
                plane = _each_or_nan(np.linalg.solve, self._normal_matrix(sums), sums[:, _RHS_ENTRIES])[..., 0]
            return (plane,) + self._reweight(plane)

    def normal_matrix(self, weights) -> np.ndarray:
        """``Σ w rayᵢ rayᵢᵀ`` per marker (N, 3, 3); an empty marker gets the identity, so it stays solvable."""
        return self._normal_matrix(np.matmul(self._features[:, :6], weights[:, :, None]))

    def _normal_matrix(self, sums) -> np.ndarray:
        normal = sums.take(_NORMAL_ENTRIES, axis=1).reshape(-1, 3, 3)
        # A marker with samples always has weight (its median sample's is 0.96), so only one without can be empty.
        if self._none is not None:
            empty = sums[:, 3, 0] + sums[:, 5, 0] + sums[:, 2, 0] <= 0  # the trace
            normal[empty] = np.eye(3)
        return normal

    def _median(self, ordered, *, check=True):
        """Median (N,) of each row of ``ordered`` (N, S), sorted, over the samples with depth (0 for a row without
        any), and whether every sample with depth is finite (if ``check``)."""
        picks = ordered.reshape(-1).take(self._picks)
        n = len(ordered)
        if self._none is not None:
            picks[:n][self._none] = 0.0
        if not check:
            return picks[:n], None
        return picks[:n], math.isfinite(np.add.reduce(picks if self._none is None else picks[n:][~self._none]))

    def _residuals(self, plane, plane_z=None):
        """(N, S) sample depth minus the plane's along the same ray, metres; ``plane_z`` (N, 1): the plane's depth,
        where it is the same along every ray."""
        if plane_z is not None:
            return np.subtract(self._z, plane_z)
        residual = np.matmul(plane[:, None, :], self._features[:, :3])[:, 0]
        np.divide(1.0, residual, out=residual)
        np.subtract(self._z, residual, out=residual)
        return residual

    def _reweight(self, plane, plane_z=None):
        """Squared residuals, Tukey's cut-off and weights (see ``run``) for a plane (``plane_z``: see
        ``_residuals``)."""
        squared = np.square(self._residuals(plane, plane_z))
        middle, finite = self._median(np.sort(squared, axis=1))
        if not finite:  # a sample with depth the plane does not reach counts as lying on it
            residual = self._residuals(plane)
            residual[~np.isfinite(residual)] = 0.0
            squared = np.where(self._has_depth, np.square(residual), np.inf)
            middle = self._median(np.sort(squared, axis=1))[0]
        # Tukey's biweight (1 - min(|r| / (c s), 1)²)² of the residuals r, with the scale s = 1.4826 median |r| but
        # at least the floor, times (c s)⁴, which changes no fit: (max((c s)² - r², 0))². fmax turns NaN into 0.
        cut = np.maximum((_TUKEY_C2 * 1.4826**2) * middle, _TUKEY_C2 * self._floor_m**2)  # (c s)²
        weights = np.subtract(cut[:, None], squared)
        np.fmax(weights, 0.0, out=weights)
        np.square(weights, out=weights)
        return squared, cut, weights


def _each_or_nan(solver, matrices, *rhs):
    """``solver`` (np.linalg.solve or inv) on a stack of matrices, NaN for each singular one (a degenerate
    quadrilateral: its samples at one point or on a line) rather than an error for all."""
    try:
        return solver(matrices, *rhs)
    except np.linalg.LinAlgError:
        out = np.full((rhs[0] if rhs else matrices).shape, np.nan)
        for k, matrix in enumerate(matrices):
            try:
                out[k] = solver(matrix, *(r[k] for r in rhs))
            except np.linalg.LinAlgError:
                pass  # stays NaN
        return out


def _normal_cosines(normals, corners, finite, intrinsics, size, undistorted_px, expected_normals_camera):
    """(N,) cosine between each depth plane's normal and the nearest normal expected of the marker, NaN if there
    is none. ``finite``: which markers' corners are, None for all."""
    n = len(normals)
    if expected_normals_camera is None:
        cosines = np.full(n, np.nan)
        unknown = np.ones(n, bool) if finite is None else finite
    else:
        expected = expected_normals_camera
        cosines = np.einsum("nd,nd->n", normals, expected)
        unknown = None
        if not math.isfinite(np.add.reduce(cosines)):
            unknown = ~np.isfinite(expected).all(axis=1)
            if finite is not None:
                unknown &= finite
    if unknown is not None and unknown.any():
        undistorted = (intrinsics.undistort_pixels(corners[unknown].reshape(-1, 2)).reshape(-1, 4, 2)
                       if undistorted_px is None else undistorted_px[unknown])
        dots = np.einsum("nd,njd->nj", normals[unknown], _image_normals(undistorted, intrinsics, size[unknown]))
        cosines[unknown] = np.fmax(dots[:, 0], dots[:, 1])  # fmax: a NaN (no normal) beside a number loses
    return cosines


def _reason(check, i, samples, grid_samples, inlier_fraction, plane_rms, mean_z, rms_limit, cosines, sides, size):
    """Why marker ``i`` failed check number ``check`` (in the order of ``marker_corners_3d``'s checks)."""
    if check == 0:
        return "corner pixels are not finite"
    if check == 1:
        return f"depth missing: {samples[i]} of {grid_samples} samples inside the marker have depth"
    if check == 2:
        return f"depth inconsistent: the plane fits {inlier_fraction[i]:.0%} of the marker's samples"
    if check == 3:
        return "depth plane does not face the camera at the corners"
    if check == 4:
        return (f"depth too noisy: {plane_rms[i] * 1000:.1f} mm RMS off the plane at "
                f"{mean_z[i]:.2f} m (limit {rms_limit[i] * 1000:.1f} mm)")
    if check == 5:
        cosine = float(cosines[i])
        angle_deg = 180.0 if math.isnan(cosine) else math.degrees(math.acos(min(max(cosine, -1.0), 1.0)))
        return f"depth plane tilted {angle_deg:.0f} deg from the marker's image"
    return f"3D square is {sides[i] * 100:.1f} cm across, the marker {size[i] * 100:.1f} cm"


def _empty() -> MarkerCorners3D:
    return MarkerCorners3D(np.zeros((0, 4, 3)), np.zeros(0, bool), (), np.zeros(0), np.zeros(0), np.zeros((0, 3)),
                           np.zeros(0, np.int64))


def _corner_depth_sigma(normal, cut, corner_rays, corner_z, mean_z) -> np.ndarray:
    """Standard deviation (N, 4) of each corner's depth from the plane parameters' covariance.

    ``normal`` (N, 3, 3) and ``cut`` (N,) as the fit gives them: its weights times (c s)⁴ and (c s)². Corners lie
    at the edge of the sampled square, so the plane's tilt uncertainty counts: a corner is about 2.6 times as
    uncertain as the plane's centre.
    """
    if not math.isfinite(np.add.reduce(mean_z)):  # rejected markers: any finite number will do
        corner_z = np.where(np.isfinite(corner_z), corner_z, 0.0)
        mean_z = corner_z @ _QUARTERS
    # The plane's covariance: (s / z̄²)² (c s)⁴ normal⁻¹, with s / z̄² the residual scale in inverse depth at the
    # marker's distance (δ(1/z) = δz / z²) and (c s)⁴ the weights' factor; that is cut³ / (c² z̄⁴) normal⁻¹.
    var_inv = np.einsum("nki,nij,nkj->nk", corner_rays, _each_or_nan(np.linalg.inv, normal), corner_rays)
    np.maximum(var_inv, 0.0, out=var_inv)
    var_inv *= (cut**3 / _TUKEY_C2 / np.maximum(mean_z, 1e-3) ** 4)[:, None]
    return np.sqrt(var_inv) * corner_z**2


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
