"""Gaze ray ∩ depth point cloud → surface point and plane normal (thesis §5.1, Eq. 5.1, PCA).

The thesis computes the distance of *every* point of the cloud to the gaze line (Eq. 5.1) and keeps
those within a radius. Only pixels near the ray's image can be near the ray, so we project the ray
into the depth image (aligned to colour: the colour camera's distorted pixel grid) and examine a band
of pixels around the projected segment; the result is the same point set (a test checks it against
the full-cloud computation, which is kept here as the reference and benchmark baseline).

After selection:

1. *first surface* — the inliers are sorted by their distance along the ray and split at gaps larger
   than ``surface_gap_m``; the first cluster with enough points that reaches the ray's axis (points within
   ``core_fraction`` of the radius) is the surface the user looks at, anything behind it (seen past an
   edge) is dropped, and a nearer cluster only at the rim (an object the ray passes beside) is skipped;
2. *PCA* — the plane normal is the eigenvector of the smallest eigenvalue of the points' covariance,
   its sign chosen to face the camera (the thesis's method, ``normal_fit="pca"``). PCA is total least
   squares: it assumes isotropic noise, but depth noise lies along the viewing rays, so on a plane
   slanted by θ it tilts the normal towards the rays by about σ²·sinθ·cosθ / (r²/4) — 2° for a 26°
   slant at 2 m with a 5 cm radius (see the tests). The default ``normal_fit="depth"`` starts from PCA
   and refits the plane ``w·p = 1`` minimising the residuals *in depth* (``z·(w·p − 1)``), which is
   the noise's own direction and removes that bias;
3. *planarity* — the plane's RMS depth residual must be explainable by depth noise at that distance
   (thesis Table 1); the residuals must not follow a curved shape (a quadratic in the plane's
   coordinates that explains more than noise can: an edge or a corner where the user looks); and the
   points must spread in two directions. Otherwise the neighbourhood is not a plane and no normal is
   reported;
4. the point is the ray–plane intersection (unbiased on slanted planes, unlike the centroid).

Radius: the thesis uses a fixed radius (a cylinder around the ray). Gaze error is angular, so a cone
whose radius grows with distance (``cone_half_angle_deg``) keeps the same angular tolerance near and far.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache
from typing import NamedTuple

import cv2
import numpy as np

from pupil_plugin.core.camera import CameraIntrinsics
from pupil_plugin.core.depth_correction import DepthCorrection
from pupil_plugin.core.depth_noise_model import depth_std_m
from pupil_plugin.core.gaze_ray import GazeRay

__all__ = [
    "IntersectionParams",
    "Intersection",
    "NoIntersection",
    "intersect_gaze_with_depth",
    "intersect_gaze_with_full_cloud",
    "pixel_rays",
]


@dataclass(frozen=True)
class IntersectionParams:
    """Parameters of the gaze/point-cloud intersection (defaults chosen on the simulator, see docs/goals.md)."""

    mode: str = "cone"  #: "cone" (radius grows with distance) or "cylinder" (thesis: fixed radius)
    radius_m: float = 0.04  #: cylinder radius; also the cone's lower bound at short range
    cone_half_angle_deg: float = 1.5
    max_radius_m: float = 0.10  #: upper bound of the cone radius
    min_range_m: float = 0.6  #: ignore the cloud closer than this along the ray (below the D4xx's good range,
    #: and nothing an arm should be sent to right in front of the user's face)
    max_range_m: float = 3.5  #: depth camera's useful range
    surface_gap_m: float = 0.04  #: a gap this large along the ray separates surfaces
    min_points: int = 40
    planarity_k: float = 3.0  #: residual RMS must be ≤ k · depth noise(z) + planarity_floor_m
    planarity_floor_m: float = 0.003
    curvature_floor_m: float = 0.003  #: RMS of the quadratic part of the residuals above which it is not a plane
    min_spread_ratio: float = 0.2  #: sqrt(λ1/λ2): reject line-like point sets
    core_fraction: float = 0.25  #: a surface the ray hits has points within this share of the radius of its axis
    min_core_points: int = 3
    normal_fit: str = "depth"  #: "depth" (errors along the viewing rays) or "pca" (thesis)
    require_plane: bool = True  #: False: report non-planar surfaces too (closest-marker mode needs only the point)

    def __post_init__(self):
        if self.mode not in ("cone", "cylinder"):
            raise ValueError(f"mode must be 'cone' or 'cylinder', got {self.mode!r}")
        if self.normal_fit not in ("depth", "pca"):
            raise ValueError(f"normal_fit must be 'depth' or 'pca', got {self.normal_fit!r}")
        for name in ("radius_m", "max_radius_m", "surface_gap_m", "planarity_floor_m"):
            value = getattr(self, name)
            if not np.isfinite(value) or value <= 0:
                raise ValueError(f"{name} must be a positive distance, got {value}")
        if not 0 < self.cone_half_angle_deg < 45:
            raise ValueError(f"cone_half_angle_deg must be in (0, 45), got {self.cone_half_angle_deg}")
        if not 0 <= self.min_range_m < self.max_range_m:
            raise ValueError(f"need 0 <= min_range_m < max_range_m, got {self.min_range_m}, {self.max_range_m}")
        if self.min_points < 3:
            raise ValueError(f"min_points must be >= 3, got {self.min_points}")
        if not 0 < self.core_fraction <= 1:
            raise ValueError(f"core_fraction must be in (0, 1], got {self.core_fraction}")
        if self.min_core_points < 1:
            raise ValueError(f"min_core_points must be >= 1, got {self.min_core_points}")

    def radius_at(self, s_m):
        """Acceptance radius (m) at distance ``s_m`` along the ray."""
        if self.mode == "cylinder":
            return np.full_like(np.asarray(s_m, dtype=np.float64), self.radius_m)
        r = np.asarray(s_m, dtype=np.float64) * np.tan(np.radians(self.cone_half_angle_deg))
        return np.clip(r, self.radius_m, self.max_radius_m)


@dataclass(frozen=True)
class Intersection:
    """Where the gaze meets the first surface, in the ray's frame (camera)."""

    point_m: np.ndarray  #: (3,) ray–plane intersection
    normal: np.ndarray  #: (3,) unit plane normal facing the camera
    centroid_m: np.ndarray  #: (3,) mean of the surface points
    range_m: float  #: distance along the ray to the point
    n_points: int
    residual_rms_m: float  #: RMS residual of the points' depth to the fitted plane
    expected_noise_m: float  #: depth noise at that range (thesis Table 1)
    radius_m: float  #: acceptance radius used at that range
    planar: bool = True  #: False only when IntersectionParams.require_plane is False
    not_planar_reason: str = ""
    points_m: np.ndarray = field(repr=False, default=None)  #: (N, 3) the surface points

    def __bool__(self) -> bool:
        return True


@dataclass(frozen=True)
class NoIntersection:
    reason: str
    n_points: int = 0

    def __bool__(self) -> bool:
        return False


@lru_cache(maxsize=8)
def _pixel_rays_cached(intrinsics: CameraIntrinsics) -> np.ndarray:
    v, u = np.mgrid[0 : intrinsics.height, 0 : intrinsics.width]
    pixels = np.column_stack([u.ravel(), v.ravel()]).astype(np.float64)
    rays = intrinsics.rays(pixels, distorted=True).reshape(intrinsics.height, intrinsics.width, 3)
    rays.setflags(write=False)
    return rays


def pixel_rays(intrinsics: CameraIntrinsics) -> np.ndarray:
    """(H, W, 3) viewing rays with z = 1 for every pixel of the (distorted) image; cached per camera."""
    return _pixel_rays_cached(intrinsics)


class _RayPlanes(NamedTuple):
    """The pixel rays as float32 planes, for the box prefilter."""

    x: np.ndarray  #: (H, W) float32, ray x (z = 1)
    y: np.ndarray  #: (H, W) float32
    norm2: np.ndarray  #: (H, W) float32, |ray|²
    max_norm: float  #: the largest |ray| in the image


@lru_cache(maxsize=8)
def _ray_planes(intrinsics: CameraIntrinsics) -> _RayPlanes:
    rays = pixel_rays(intrinsics)
    norm2 = np.einsum("hwk,hwk->hw", rays, rays)
    planes = _RayPlanes(rays[..., 0].astype(np.float32), rays[..., 1].astype(np.float32), norm2.astype(np.float32),
                        float(np.sqrt(norm2.max())))
    for plane in planes[:3]:
        plane.setflags(write=False)
    return planes


def _check_inputs(ray: GazeRay, depth_m, intrinsics: CameraIntrinsics):
    if not isinstance(ray, GazeRay):
        raise ValueError(f"ray must be a GazeRay, got {type(ray).__name__}")
    if ray.frame != "camera":
        raise ValueError(f"ray must be in the camera frame, got {ray.frame!r}")
    depth = np.asarray(depth_m)
    if depth.ndim != 2:
        raise ValueError(f"depth_m must be a 2D image, got shape {depth.shape}")
    intrinsics.check_image(depth, name="depth_m")
    if depth.dtype not in (np.float32, np.float64):
        raise ValueError(f"depth_m must be float metres, got dtype {depth.dtype}")
    return depth


@lru_cache(maxsize=8)
def _range_samples(min_range_m: float, max_range_m: float) -> np.ndarray:
    # Geometric spacing because the image of the ray shrinks with distance.
    s = np.geomspace(max(min_range_m, 1e-3), max_range_m, 64)
    s.setflags(write=False)
    return s


class _Band(NamedTuple):
    """The band around the ray's image: discs at samples along the ray, joined by thick lines."""

    sample_index: np.ndarray  #: (n,) int, which of ``_range_samples`` each disc is drawn at
    centres: np.ndarray  #: (n, 2) int32 disc centres, pixels relative to the box corner (x0, y0)
    radii: np.ndarray  #: (n,) int32 disc radii, pixels
    box: tuple  #: (x0, y0, x1, y1), the pixels the band can cover: [x0, x1) × [y0, y1)


def _band_discs(ray: GazeRay, intrinsics: CameraIntrinsics, params: IntersectionParams) -> _Band | None:
    """The band's discs, or None when the ray's useful range is not in view."""
    s = _range_samples(params.min_range_m, params.max_range_m)
    points = ray.origin_m + s[:, None] * ray.direction
    in_front = points[:, 2] > 0.05
    if not np.any(in_front):
        return None
    index = np.flatnonzero(in_front)
    s, points = s[in_front], points[in_front]
    pixels = intrinsics.project(points)
    # A point r from the ray images at most ~f·r/z from the ray's image; the margin covers obliquity
    # towards the image corners and lens distortion.
    radius_px = 1.25 * params.radius_at(s) * max(intrinsics.fx, intrinsics.fy) / points[:, 2] + 2.0
    w, h = intrinsics.width, intrinsics.height
    visible = (
        np.isfinite(pixels).all(axis=1)
        & (pixels[:, 0] > -radius_px) & (pixels[:, 0] < w + radius_px)
        & (pixels[:, 1] > -radius_px) & (pixels[:, 1] < h + radius_px)
    )
    if not np.any(visible):
        return None
    index, pixels, radius_px = index[visible], pixels[visible], radius_px[visible]
    pad = int(np.ceil(radius_px.max())) + 2
    x0 = max(int(np.floor(pixels[:, 0].min())) - pad, 0)
    y0 = max(int(np.floor(pixels[:, 1].min())) - pad, 0)
    x1 = min(int(np.ceil(pixels[:, 0].max())) + pad, w)
    y1 = min(int(np.ceil(pixels[:, 1].max())) + pad, h)
    if x1 <= x0 or y1 <= y0:
        return None
    centres = np.round(pixels - (x0, y0)).astype(np.int32)
    radii = np.ceil(radius_px).astype(np.int32) + 1
    return _Band(index, centres, radii, (x0, y0, x1, y1))


def _band_pixels(ray: GazeRay, intrinsics: CameraIntrinsics, params: IntersectionParams):
    """Linear pixel indices within the acceptance radius of the ray's image, over the useful range."""
    band = _band_discs(ray, intrinsics, params)
    if band is None:
        return np.empty(0, dtype=np.int64)
    x0, y0, x1, y1 = band.box
    # Drawn into a mask cropped to the box (cv2 draws thick discs in C).
    mask = np.zeros((y1 - y0, x1 - x0), np.uint8)
    for (cx, cy), r in zip(band.centres, band.radii):
        cv2.circle(mask, (int(cx), int(cy)), int(r), 255, thickness=-1)
    for i in range(len(band.centres) - 1):  # join consecutive discs so no gap opens between samples
        r = int(min(band.radii[i], band.radii[i + 1]))
        cv2.line(mask, tuple(map(int, band.centres[i])), tuple(map(int, band.centres[i + 1])), 255,
                 thickness=2 * r + 1)
    ys, xs = np.nonzero(mask)
    return (ys + y0).astype(np.int64) * intrinsics.width + (xs + x0)


_U32 = 2.0**-24  # float32 unit roundoff


def _box_candidates(depth: np.ndarray, band: _Band, ray: GazeRay, intrinsics: CameraIntrinsics,
                    params: IntersectionParams, correction: DepthCorrection | None):
    """Pixels of the band's box that may satisfy Eq. 5.1: a superset of those that do, row-major.

    Float32 arithmetic on the box, with every threshold widened by a bound on its rounding error, so a point
    that Eq. 5.1 keeps in float64 is never dropped here (the exact test follows on the few that pass).

    Returns
    -------
    (flat, raw) or None
        ``flat`` (K,) int indices into the box (row-major), ``raw`` the box's depth (h, w), contiguous, in the
        input dtype; None when no error bound can be given (infinite depth in the box).
    """
    x0, y0, x1, y1 = band.box
    raw = np.ascontiguousarray(depth[y0:y1, x0:x1])
    measured = raw if raw.dtype == np.float32 else raw.astype(np.float32)
    identity = correction is None or correction.is_identity
    if identity and raw.dtype == np.float32:
        z, z_error = measured, 0.0  # the float64 depth is exactly the float32 one
    else:
        # |z32 - z64| for every valid depth in the box: Horner's bound, 2n roundings of relative size u on
        # Σ|c_k| z^k, the coefficients' and the input's rounding to float32 (one more u each, the input's
        # scaled by the derivative), all bounded with the box's largest depth m ≥ 1.
        largest = float(np.fmax.reduce(measured, axis=None))
        if not np.isfinite(largest):
            return None
        m = max(largest, 1.0)
        coefficients = (1.0, 0.0) if identity else correction.coefficients
        n = len(coefficients) - 1
        z_error = 4 * (n + 1) * _U32 * sum((n - k + 1) * abs(c) * m ** (n - k) for k, c in enumerate(coefficients))
        if identity:
            z = measured
        else:
            z = np.full(measured.shape, np.float32(coefficients[0]))
            for c in coefficients[1:]:
                z *= measured
                z += np.float32(c)
    planes = _ray_planes(intrinsics)
    x = planes.x[y0:y1, x0:x1]
    y = planes.y[y0:y1, x0:x1]
    o, d = ray.origin_m, ray.direction
    # Error bounds for a point P = z·r that Eq. 5.1 keeps: |P| ≤ |o| + max range + radius =: L and its
    # distance to the axis e ≤ radius. s = z (r·d) − o·d: float32 rounding ≤ ~8u·L·ρ (ρ = max |r|), depth
    # error ≤ ρ·Δz. q = |P − o|² − s² = e²: rounding of terms up to L² ≤ ~30u·L²·ρ², and the depth error
    # moves e² by 2e·(r·Δz) at most (its first-order change along the pixel's ray). Margins: 4x those.
    r_bound = max(params.radius_m, params.max_radius_m)
    rho = planes.max_norm
    length = float(np.sqrt(o @ o)) + params.max_range_m + r_bound
    ds = rho * z_error + 32 * _U32 * length * rho
    dq = 2 * r_bound * rho * z_error + (rho * z_error) ** 2 + 128 * _U32 * (length * rho) ** 2
    f32 = np.float32
    with np.errstate(over="ignore", invalid="ignore"):
        along = x * f32(d[0])
        along += y * f32(d[1])
        along += f32(d[2])
        s = z * along
        s -= f32(o @ d)
        twice = x * f32(2 * o[0])
        twice += y * f32(2 * o[1])
        twice += f32(2 * o[2])
        q = z * planes.norm2[y0:y1, x0:x1]
        q -= twice
        q *= z
        q += f32(o @ o)
        q -= s * s
        if params.mode == "cone":
            limit = s + f32(ds)
            limit *= f32(np.tan(np.radians(params.cone_half_angle_deg)))
            np.minimum(np.maximum(limit, f32(params.radius_m), out=limit), f32(params.max_radius_m), out=limit)
            limit *= limit
            limit += f32(dq)
        else:
            limit = f32(params.radius_m**2 + dq)
        near = q <= limit
        near &= s >= f32(params.min_range_m - ds)
        near &= s <= f32(params.max_range_m + ds)
    return np.flatnonzero(near), raw


def _in_discs(px: np.ndarray, py: np.ndarray, s: np.ndarray, band: _Band, params: IntersectionParams) -> bool:
    """Whether every pixel (box coordinates) is inside one of the band's discs, hence in the band.

    cv2.circle (filled, 8-connected) fills every pixel within ``radius`` of the centre (midpoint algorithm:
    a row half-width shrinks only once x² + y² exceeds radius²); ``radius − 1`` leaves a pixel of slack.
    Each pixel is tried against the disc drawn nearest its distance along the ray, then against all.
    """
    samples = _range_samples(params.min_range_m, params.max_range_m)
    per_step = (len(samples) - 1) / np.log(samples[-1] / samples[0])
    nearest = np.rint(np.log(np.maximum(s, samples[0]) / samples[0]) * per_step)
    nearest = np.minimum(nearest, len(samples) - 1).astype(np.intp)
    slot = np.full(len(samples), -1, dtype=np.intp)
    slot[band.sample_index] = np.arange(len(band.sample_index))
    disc = slot[nearest]
    drawn = disc >= 0
    disc[~drawn] = 0
    dx = px - band.centres[disc, 0]
    dy = py - band.centres[disc, 1]
    r = band.radii[disc] - 1
    inside = drawn & (dx * dx + dy * dy <= r * r)
    if inside.all():
        return True
    rest = ~inside
    dx = px[rest, None] - band.centres[None, :, 0]
    dy = py[rest, None] - band.centres[None, :, 1]
    r = band.radii - 1
    return bool(np.all(np.any(dx * dx + dy * dy <= r * r, axis=1)))


def _select_in_box(depth, band: _Band, ray: GazeRay, intrinsics: CameraIntrinsics, params: IntersectionParams,
                   correction: DepthCorrection | None):
    """Eq. 5.1 on the band's pixels without drawing the band: (points, s, distance, keep) as the band gives them.

    The prefilter's pixels keep their row-major order, the band's order, and go through the same float64
    arithmetic as the band's, so the selected points and every number computed from them are the band's own.
    Pixels outside the band must not be selected: each selected pixel is checked to lie in one of its discs.
    Returns a NoIntersection when the band has no valid depth, or None when the band must be drawn to decide.
    """
    candidates = _box_candidates(depth, band, ray, intrinsics, params, correction)
    if candidates is None:
        return None
    flat, raw = candidates
    x0, y0, x1, y1 = band.box
    z = raw.reshape(-1)[flat].astype(np.float64)
    valid = np.isfinite(z) & (z > 0)
    if not valid.all():
        flat, z = flat[valid], z[valid]
    py, px = np.divmod(flat, x1 - x0)
    if correction is not None:
        z = correction.apply(z)
    linear = (py + y0) * intrinsics.width + (px + x0)
    points = pixel_rays(intrinsics).reshape(-1, 3)[linear] * z[:, None]
    s, distance, keep = _equation_5_1(ray, points, params)
    kept = np.flatnonzero(keep)
    if kept.size:
        if not _in_discs(px[kept], py[kept], s[kept], band, params):
            return None
        return points, s, distance, keep
    # Nothing selected: is there valid depth in the band at all (the reasons differ)? A disc's centre is in it.
    cx, cy = band.centres[:, 0], band.centres[:, 1]
    in_box = (cx >= 0) & (cx < x1 - x0) & (cy >= 0) & (cy < y1 - y0)
    if not np.any(in_box):
        return None
    at_centres = raw[cy[in_box], cx[in_box]]
    if np.any(np.isfinite(at_centres) & (at_centres > 0)):
        return points, s, distance, keep
    if not np.any(np.isfinite(raw) & (raw > 0)):
        return NoIntersection("no valid depth near the gaze ray")
    return None


def _fit_plane_in_depth(points: np.ndarray):
    """Plane ``w·p = 1`` by least squares on depth residuals; → (unit normal, RMS depth residual) or None.

    A point ``p = z·r`` (``r`` its pixel's ray, z = 1) lies on the plane when ``z (w·r) = 1``. With depth
    noise ``δz``, ``z·(w·p − 1) ≈ δz`` to first order, so weighting the rows ``p`` by ``z`` makes the
    residuals the depth errors themselves: a linear problem, unbiased for noise along the rays.
    """
    z = points[:, 2]
    if np.any(z <= 0):
        return None
    A = points * z[:, None]
    # Normal equations of the 3-parameter problem: as exact here as an SVD (A is well conditioned: points a
    # metre or two away, spread over centimetres) and ~50x cheaper for the thousands of points of a patch.
    try:
        w = np.linalg.solve(A.T @ A, A.T @ z)
    except np.linalg.LinAlgError:
        return None
    norm = np.linalg.norm(w)
    if not np.isfinite(norm) or norm < 1e-9:  # plane through the camera centre: seen edge-on
        return None
    residual = float(np.sqrt(np.mean((A @ w - z) ** 2)))
    return w / norm, residual


def _curvature_rms(points, centroid, eigenvectors, normal) -> float:
    """RMS of the quadratic part of the points' offsets from their plane (u, v = in-plane axes)."""
    rel = points - centroid
    u, v = rel @ eigenvectors[:, 2], rel @ eigenvectors[:, 1]
    h = rel @ normal
    scale = max(float(np.max(np.abs(u))), float(np.max(np.abs(v))), 1e-6)  # condition the 6x6 normal equations
    u, v = u / scale, v / scale
    Q = np.column_stack([np.ones_like(u), u, v, u * u, u * v, v * v])
    try:
        coefficients = np.linalg.solve(Q.T @ Q, Q.T @ h)
    except np.linalg.LinAlgError:  # degenerate spread: the spread check reports it
        return 0.0
    quadratic = Q[:, 3:] @ coefficients[3:]
    return float(np.sqrt(np.mean((quadratic - quadratic.mean()) ** 2)))


def _equation_5_1(ray: GazeRay, points: np.ndarray, params: IntersectionParams):
    """(s, distance, keep) of candidate points (N, 3): distance along the ray, to it, and Eq. 5.1's selection."""
    rel = points - ray.origin_m
    s = rel @ ray.direction
    # |p × g| / |g| with |g| = 1 (Eq. 5.1): distance of each point to the gaze line.
    distance = np.linalg.norm(rel - s[:, None] * ray.direction, axis=1)
    keep = (s >= params.min_range_m) & (s <= params.max_range_m) & (distance <= params.radius_at(s))
    return s, distance, keep


def _select_and_fit(ray: GazeRay, points: np.ndarray, params: IntersectionParams) -> Intersection | NoIntersection:
    """Eq. 5.1 selection, first surface, PCA normal and planarity for candidate points (N, 3)."""
    return _fit_first_surface(ray, points, *_equation_5_1(ray, points, params), params)


def _fit_first_surface(ray: GazeRay, points, s, distance, keep, params: IntersectionParams
                       ) -> Intersection | NoIntersection:
    """First surface, PCA normal and planarity of the points Eq. 5.1 keeps."""
    if np.count_nonzero(keep) < params.min_points:
        return NoIntersection(f"only {np.count_nonzero(keep)} depth points near the gaze ray "
                              f"(need {params.min_points})", int(np.count_nonzero(keep)))
    s_in, points_in = s[keep], points[keep]
    order = np.argsort(s_in)
    s_sorted = s_in[order]
    gaps = np.flatnonzero(np.diff(s_sorted) > params.surface_gap_m)
    starts = np.concatenate([[0], gaps + 1])
    ends = np.concatenate([gaps + 1, [len(s_sorted)]])
    large = [(start, end) for start, end in zip(starts, ends) if end - start >= params.min_points]
    if not large:
        return NoIntersection("no surface along the gaze ray has enough depth points "
                              f"(largest cluster {int(np.max(ends - starts))})", int(len(s_in)))
    # The ray meets the first surface that reaches its axis. A nearer one only at the rim of the acceptance
    # radius is something the ray passes beside (the robot base next to a table marker), not what it hits.
    # When no surface reaches the axis (the ray overshoots an edge with nothing in range behind it), the
    # nearest one stays the best guess.
    core = (distance[keep] <= params.core_fraction * params.radius_at(s_in))[order]
    start, end = next(((a, b) for a, b in large if np.count_nonzero(core[a:b]) >= params.min_core_points), large[0])
    surface = order[start:end]
    surface_points = points_in[surface]
    centroid = surface_points.mean(axis=0)
    centred = surface_points - centroid
    eigenvalues, eigenvectors = np.linalg.eigh(centred.T @ centred / len(centred))
    normal = eigenvectors[:, 0]
    depth_residual = None
    if params.normal_fit == "depth":
        refined = _fit_plane_in_depth(surface_points)
        if refined is not None:
            normal, depth_residual = refined
    if normal @ (ray.origin_m - centroid) < 0:  # face the viewer (thesis: negative camera-z component)
        normal = -normal
    if depth_residual is None:  # PCA: perpendicular residual, seen along the rays it is at least as large
        depth_residual = float(np.sqrt(max(eigenvalues[0], 0.0)))
    expected = float(depth_std_m(centroid[2]))
    problem = _planarity_problem(surface_points, centroid, eigenvalues, eigenvectors, normal, ray,
                                 depth_residual, expected, params)
    if problem and params.require_plane:
        return NoIntersection(problem, len(surface))
    if problem:
        # Not a plane, but still *where* the user looks (closest-marker mode needs only the point):
        # the median range of the surface points nearest the ray's axis.
        rel = surface_points - ray.origin_m
        s_surface = rel @ ray.direction
        lateral = np.linalg.norm(rel - s_surface[:, None] * ray.direction, axis=1)
        core = lateral <= 0.5 * params.radius_at(s_surface)
        range_m = float(np.median(s_surface[core] if np.count_nonzero(core) >= 3 else s_surface))
    else:
        range_m = float(normal @ (centroid - ray.origin_m) / (normal @ ray.direction))
    return Intersection(
        point_m=ray.point_at(range_m),
        normal=normal,
        centroid_m=centroid,
        range_m=range_m,
        n_points=int(len(surface)),
        residual_rms_m=depth_residual,
        expected_noise_m=expected,
        radius_m=float(params.radius_at(range_m)),
        planar=not problem,
        not_planar_reason=problem,
        points_m=surface_points,
    )


def _planarity_problem(points, centroid, eigenvalues, eigenvectors, normal, ray, depth_residual, expected,
                       params: IntersectionParams) -> str:
    """Why the surface points are not a usable plane, or "" when they are."""
    if abs(normal @ ray.direction) < np.cos(np.radians(85.0)):
        return "gaze ray grazes the surface (more than 85° from its normal)"
    tolerance = params.planarity_k * expected + params.planarity_floor_m
    if depth_residual > tolerance:
        return (f"not a plane: residual {depth_residual * 1000:.1f} mm > {tolerance * 1000:.1f} mm "
                f"allowed at {centroid[2]:.2f} m")
    if np.sqrt(max(eigenvalues[1], 0.0) / max(eigenvalues[2], 1e-18)) < params.min_spread_ratio:
        return "surface points lie along a line, the plane is undetermined"
    curvature = _curvature_rms(points, centroid, eigenvectors, normal)
    # Pure noise leaves a quadratic fit of ~σ·sqrt(6/N); demand three times that, and a physical floor.
    curvature_limit = max(params.curvature_floor_m, 3.0 * expected * np.sqrt(6.0 / len(points)))
    if curvature > curvature_limit:
        return (f"not a plane: the surface bends by {curvature * 1000:.1f} mm RMS "
                f"(> {curvature_limit * 1000:.1f} mm) around the gaze point — an edge or a corner?")
    return ""


def intersect_gaze_with_depth(ray: GazeRay, depth_m, intrinsics: CameraIntrinsics,
                              params: IntersectionParams = IntersectionParams(), *,
                              correction: DepthCorrection | None = None) -> Intersection | NoIntersection:
    """Intersect a camera-frame gaze ray with a metric depth image aligned to ``intrinsics``' image.

    Parameters
    ----------
    ray : GazeRay
        Camera frame, metres.
    depth_m : (H, W) float32 or float64
        Depth along the optical axis in metres; 0 or NaN where invalid.
    intrinsics : CameraIntrinsics
        Of the image the depth is aligned to (H, W must match).
    correction : DepthCorrection, optional
        Depth bias correction (thesis Eq. 4.1) applied to the depth values used; None = depth is already correct.
    """
    depth = _check_inputs(ray, depth_m, intrinsics)
    band = _band_discs(ray, intrinsics, params)
    if band is None:
        return NoIntersection("the gaze ray does not cross the depth image")
    selected = _select_in_box(depth, band, ray, intrinsics, params, correction)
    if isinstance(selected, NoIntersection):
        return selected
    if selected is not None:
        return _fit_first_surface(ray, *selected, params)
    return _intersect_in_band(depth, _band_pixels(ray, intrinsics, params), ray, intrinsics, params, correction)


def _intersect_in_band(depth, band, ray, intrinsics, params, correction) -> Intersection | NoIntersection:
    """Eq. 5.1 and the fit on the band's pixels (linear indices), drawn: the cases the box cannot decide."""
    if band.size == 0:
        return NoIntersection("the gaze ray does not cross the depth image")
    z = depth.reshape(-1)[band].astype(np.float64)
    valid = np.isfinite(z) & (z > 0)
    if not np.any(valid):
        return NoIntersection("no valid depth near the gaze ray")
    band, z = band[valid], z[valid]
    if correction is not None:
        z = correction.apply(z)
    points = pixel_rays(intrinsics).reshape(-1, 3)[band] * z[:, None]
    return _select_and_fit(ray, points, params)


def intersect_gaze_with_full_cloud(ray: GazeRay, depth_m, intrinsics: CameraIntrinsics,
                                   params: IntersectionParams = IntersectionParams(), *,
                                   correction: DepthCorrection | None = None) -> Intersection | NoIntersection:
    """The thesis's computation: Eq. 5.1 over every point of the cloud. Reference and benchmark baseline."""
    depth = _check_inputs(ray, depth_m, intrinsics).reshape(-1).astype(np.float64)
    if correction is not None:
        depth = correction.apply(depth)
    valid = np.isfinite(depth) & (depth > 0)
    if not np.any(valid):
        return NoIntersection("no valid depth in the image")
    points = pixel_rays(intrinsics).reshape(-1, 3)[valid] * depth[valid, None]
    return _select_and_fit(ray, points, params)
