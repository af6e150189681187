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


def _band_pixels(ray: GazeRay, intrinsics: CameraIntrinsics, params: IntersectionParams):
    """Linear pixel indices within the acceptance radius of the ray's image, over the useful range."""
    # Discs at samples along the ray, joined by thick lines; geometric spacing because the image of
    # the ray shrinks with distance.
    s = np.geomspace(max(params.min_range_m, 1e-3), params.max_range_m, 64)
    points = ray.origin_m + s[:, None] * ray.direction
    in_front = points[:, 2] > 0.05
    if not np.any(in_front):
        return np.empty(0, dtype=np.int64)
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
        return np.empty(0, dtype=np.int64)
    pixels, radius_px = pixels[visible], radius_px[visible]
    # Draw the band into a mask cropped to its bounding box (cv2 draws thick discs in C).
    pad = int(np.ceil(radius_px.max())) + 2
    x0 = max(int(np.floor(pixels[:, 0].min())) - pad, 0)
    y0 = max(int(np.floor(pixels[:, 1].min())) - pad, 0)
    x1 = min(int(np.ceil(pixels[:, 0].max())) + pad, w)
    y1 = min(int(np.ceil(pixels[:, 1].max())) + pad, h)
    if x1 <= x0 or y1 <= y0:
        return np.empty(0, dtype=np.int64)
    mask = np.zeros((y1 - y0, x1 - x0), np.uint8)
    centres = np.round(pixels - (x0, y0)).astype(np.int32)
    radii = np.ceil(radius_px).astype(np.int32) + 1
    for (cx, cy), r in zip(centres, radii):
        cv2.circle(mask, (int(cx), int(cy)), int(r), 255, thickness=-1)
    for i in range(len(centres) - 1):  # join consecutive discs so no gap opens between samples
        r = int(min(radii[i], radii[i + 1]))
        cv2.line(mask, tuple(map(int, centres[i])), tuple(map(int, centres[i + 1])), 255, thickness=2 * r + 1)
    ys, xs = np.nonzero(mask)
    return (ys + y0).astype(np.int64) * w + (xs + x0)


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


def _select_and_fit(ray: GazeRay, points: np.ndarray, params: IntersectionParams) -> Intersection | NoIntersection:
    """Eq. 5.1 selection, first surface, PCA normal and planarity for candidate points (N, 3)."""
    rel = points - ray.origin_m
    s = rel @ ray.direction
    # |p × g| / |g| with |g| = 1 (Eq. 5.1): distance of each point to the gaze line.
    distance = np.linalg.norm(rel - s[:, None] * ray.direction, axis=1)
    keep = (s >= params.min_range_m) & (s <= params.max_range_m) & (distance <= params.radius_at(s))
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
    band = _band_pixels(ray, intrinsics, params)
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
