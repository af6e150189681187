"""Gaze ray ∩ depth point cloud → surface point and plane normal (thesis §5.1, Eq. 5.1, PCA).

The thesis computes the distance of *every* point of the cloud to the gaze line (Eq. 5.1) and keeps
those within a radius. Only pixels near the ray's image can be near the ray, so we project the ray
into the depth image (aligned to colour: the colour camera's distorted pixel grid) and examine a band
of pixels around the projected segment; the result is the same point set (a test checks it against
the full-cloud computation, which is kept here as the reference and benchmark baseline).

The band is discs at samples along the ray joined by thick lines, as cv2 draws them. Drawing it costs
more than the rest, so the band's points are found without it: a float32 test over the band's bounding
box whose thresholds are widened by bounds on its own rounding (it passes every point the float64
Eq. 5.1 keeps, and a few more), then Eq. 5.1 itself in float64 on those, in the band's row-major order;
a selected pixel must lie in one of the discs (else the band is drawn after all, as when a selection is
empty and the box cannot tell whether the band has valid depth). Same points, same order, same
arithmetic: the results are the drawn band's to the bit (tests compare the two).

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

import math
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
    "prepare_camera",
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


def prepare_camera(intrinsics: CameraIntrinsics) -> None:
    """Compute and cache what the first intersection with this camera would: its pixel rays and their planes (about
    0.4 s at 1280×720), so that a host can do it before the first frame instead of in it."""
    _ray_planes(intrinsics)


class _RayPlanes(NamedTuple):
    """The pixel rays as float32 planes, for the window prefilter."""

    x: np.ndarray  #: (H, W) float32, ray x (z = 1)
    y: np.ndarray  #: (H, W) float32
    max_norm: float  #: the largest |ray| in the image


@lru_cache(maxsize=8)
def _ray_planes(intrinsics: CameraIntrinsics) -> _RayPlanes:
    rays = pixel_rays(intrinsics)
    planes = _RayPlanes(rays[..., 0].astype(np.float32), rays[..., 1].astype(np.float32),
                        float(np.sqrt(np.einsum("hwk,hwk->hw", rays, rays).max())))
    for plane in planes[:2]:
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


class _DiscConstants(NamedTuple):
    """What the band's discs need that does not depend on the ray."""

    s: np.ndarray  #: (64,) the range samples
    radius_px_z: np.ndarray  #: (64,) disc radius (px) times depth (m), before the 2 px margin
    distorted: bool  #: project through the lens model
    K: np.ndarray
    D: np.ndarray


@lru_cache(maxsize=16)
def _disc_constants(intrinsics: CameraIntrinsics, params: IntersectionParams) -> _DiscConstants:
    s = _range_samples(params.min_range_m, params.max_range_m)
    # A point r from the ray images at most ~f·r/z from the ray's image; the margin covers obliquity
    # towards the image corners and lens distortion.
    radius_px_z = 1.25 * params.radius_at(s) * max(intrinsics.fx, intrinsics.fy)
    radius_px_z.setflags(write=False)
    return _DiscConstants(s, radius_px_z, intrinsics.has_distortion, intrinsics.K, intrinsics.D)


_ORIGIN = np.zeros(3)
_ORIGIN.setflags(write=False)


class _Band(NamedTuple):
    """The band around the ray's image: discs at samples along the ray, joined by thick lines."""

    sample_index: np.ndarray  #: (n,) int, which of ``_range_samples`` each disc is drawn at
    centres: np.ndarray  #: (n, 2) int32 disc centres, pixels relative to the box corner (x0, y0)
    radii: np.ndarray  #: (n,) int32 disc radii, pixels
    box: tuple  #: (x0, y0, x1, y1), the pixels the band can cover: [x0, x1) × [y0, y1)


def _band_discs(ray: GazeRay, intrinsics: CameraIntrinsics, params: IntersectionParams) -> _Band | None:
    """The band's discs, or None when the ray's useful range is not in view."""
    constants = _disc_constants(intrinsics, params)
    points = ray.origin_m + constants.s[:, None] * ray.direction
    index = np.flatnonzero(points[:, 2] > 0.05)
    if len(index) == 0:
        return None
    radius_px_z = constants.radius_px_z
    if len(index) < len(points):
        points, radius_px_z = points[index], radius_px_z[index]
    if constants.distorted:  # CameraIntrinsics.project's call for points in front, as all these are
        pixels = cv2.projectPoints(points.reshape(-1, 1, 3), _ORIGIN, _ORIGIN, constants.K, constants.D)[0]
        pixels = pixels.reshape(-1, 2)
    else:
        pixels = intrinsics.project(points)
    radius_px = radius_px_z / points[:, 2] + 2.0
    w, h = intrinsics.width, intrinsics.height
    visible = (
        np.isfinite(pixels).all(axis=1)
        & (pixels[:, 0] > -radius_px) & (pixels[:, 0] < w + radius_px)
        & (pixels[:, 1] > -radius_px) & (pixels[:, 1] < h + radius_px)
    )
    if not visible.all():
        if not visible.any():
            return None
        index, pixels, radius_px = index[visible], pixels[visible], radius_px[visible]
    pad = math.ceil(radius_px.max()) + 2
    (low_x, low_y), (high_x, high_y) = pixels.min(axis=0), pixels.max(axis=0)
    x0, y0 = max(math.floor(low_x) - pad, 0), max(math.floor(low_y) - pad, 0)
    x1, y1 = min(math.ceil(high_x) + pad, w), min(math.ceil(high_y) + pad, h)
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
_GRAZING_COS = np.cos(np.radians(85.0))


def _scan_window(band: _Band) -> tuple:
    """(x0, y0, x1, y1): the pixels the drawn band can cover, a sub-box of ``band.box``.

    cv2 draws the joining lines with round caps of radius ``r + 1`` at the two centres (``r`` the smaller disc
    radius, thickness ``2r + 1``) and a polygon ``r + ½`` from the segment: nothing lies more than a pixel
    outside the discs' bounding box; two more pixels of slack.
    """
    bx0, by0, bx1, by1 = band.box
    low_x, low_y = (band.centres - band.radii[:, None]).min(axis=0)
    high_x, high_y = (band.centres + band.radii[:, None]).max(axis=0)
    return (max(bx0 + int(low_x) - 3, bx0), max(by0 + int(low_y) - 3, by0),
            min(bx0 + int(high_x) + 4, bx1), min(by0 + int(high_y) + 4, by1))


def _perpendicular_axes(d) -> tuple:
    """Two unit vectors (3,) completing the unit vector ``d`` to an orthonormal frame: d × a, d × (d × a)."""
    dx, dy, dz = (float(c) for c in d)
    ax, ay, az = abs(dx), abs(dy), abs(dz)
    # a: the axis least aligned with d, so the cross product is far from zero.
    if ax <= ay and ax <= az:
        e = (0.0, dz, -dy)
    elif ay <= az:
        e = (-dz, 0.0, dx)
    else:
        e = (dy, -dx, 0.0)
    norm = math.sqrt(e[0] * e[0] + e[1] * e[1] + e[2] * e[2])
    ex, ey, ez = e[0] / norm, e[1] / norm, e[2] / norm
    return (ex, ey, ez), (dy * ez - dz * ey, dz * ex - dx * ez, dx * ey - dy * ex)


def _window_candidates(depth: np.ndarray, window: tuple, ray: GazeRay, intrinsics: CameraIntrinsics,
                       params: IntersectionParams, correction: DepthCorrection | None):
    """Pixels of ``window`` that may satisfy Eq. 5.1: a superset of those that do, row-major.

    Every pixel of the window goes through :func:`_maybe_near_the_ray`: a few float32 passes over it cost less
    than narrowing it down first (at these sizes each numpy call's overhead is most of its cost).

    Returns
    -------
    (flat, raw) or None
        ``flat`` (K,) int indices into the window (row-major); ``raw`` the window's depth (h, w), contiguous,
        in the input dtype; None when no error bound can be given (infinite depth in the window).
    """
    x0, y0, x1, y1 = window
    raw = np.ascontiguousarray(depth[y0:y1, x0:x1])
    with np.errstate(over="ignore"):  # float64 depth beyond float32's range: infinite, no bound, drawn band
        measured = raw if raw.dtype == np.float32 else raw.astype(np.float32)
    planes = _ray_planes(intrinsics)
    maybe = _maybe_near_the_ray(measured, planes.x[y0:y1, x0:x1], planes.y[y0:y1, x0:x1], ray, planes.max_norm,
                                params, correction)
    return None if maybe is None else (np.flatnonzero(maybe), raw)


def _maybe_near_the_ray(measured: np.ndarray, x: np.ndarray, y: np.ndarray, ray: GazeRay, rho: float,
                        params: IntersectionParams, correction: DepthCorrection | None):
    """Which pixels (2D arrays alike: float32 measured depth, float32 ray planes x, y; ``rho`` ≥ |ray|) may hold a
    point Eq. 5.1 keeps, or None when no error bound can be given (infinite depth).

    Float32 arithmetic with every threshold widened by a bound on its rounding error, so a point that Eq. 5.1
    keeps in float64 is never dropped here (the exact test follows on the few that pass).
    """
    identity = correction is None or correction.is_identity
    with np.errstate(over="ignore", invalid="ignore"):
        if identity:
            z, z_error = measured, 0.0  # the float64 depth is the float32 one (a float64 input: see below)
        else:
            # |z32 - z64| for every valid depth: Horner's bound, 2n roundings of relative size u on Σ|c_k| z^k,
            # the coefficients' and the input's rounding to float32 (one more u each, the input's scaled by the
            # derivative), all bounded with the largest depth m ≥ 1.
            largest = float(np.fmax.reduce(measured, axis=None))
            if not np.isfinite(largest):
                return None
            m = max(largest, 1.0)
            coefficients = correction.coefficients
            n = len(coefficients) - 1
            z_error = 4 * (n + 1) * _U32 * sum((n - k + 1) * abs(c) * m ** (n - k)
                                                for k, c in enumerate(coefficients))
            z = np.full(measured.shape, np.float32(coefficients[0]))
            for c in coefficients[1:]:
                z *= measured
                z += np.float32(c)
        o, d = ray.origin_m, ray.direction
        # In the ray's frame (d, e1, e2): P − o = s·d + u1·e1 + u2·e2 for P = z·r, with s = z (r·d) − o·d and
        # u_k = z (r·e_k) − o·e_k, so Eq. 5.1's distance is |(u1, u2)|. For a point Eq. 5.1 keeps,
        # |P| ≤ |o| + max range + radius =: L; each of s, u_k is off by ≤ ρ·Δz (ρ = max |r|) from the depth
        # error and ≤ 12u·L from rounding the rays, the frame, the depth (float64 input) and three float32
        # operations: margins with 16u·L·ρ, |(u1, u2)| off by √2 times that plus its own rounding.
        e1, e2 = _perpendicular_axes(d)
        r_bound = max(params.radius_m, params.max_radius_m)
        length = float(np.sqrt(o @ o)) + params.max_range_m + r_bound
        ds = rho * z_error + 16 * _U32 * length * rho
        d_distance = 2 * ds + 4 * _U32 * (length * rho + r_bound)
        along = cv2.addWeighted(x, float(d[0]), y, float(d[1]), float(d[2]))  # r·d (strided planes: cv2)
        along *= z  # s + o·d
        u1 = cv2.addWeighted(x, e1[0], y, e1[1], e1[2])
        u1 *= z
        u1 -= np.float32(o @ e1)
        u2 = cv2.addWeighted(x, e2[0], y, e2[1], e2[2])
        u2 *= z
        u2 -= np.float32(o @ e2)
        distance = cv2.magnitude(u1, u2)
        od = float(o @ d)
        if params.mode == "cone":  # radius_at(s + ds) + d_distance: the radius never shrinks with s
            t = np.tan(np.radians(params.cone_half_angle_deg))
            limit = along * np.float32(t)
            limit += np.float32((ds - od) * t + d_distance)
            np.clip(limit, np.float32(params.radius_m + d_distance), np.float32(params.max_radius_m + d_distance),
                    out=limit)
        else:
            limit = np.float32(params.radius_m + d_distance)
        near = distance <= limit
        near &= along >= np.float32(params.min_range_m - ds + od)
        near &= along <= np.float32(params.max_range_m + ds + od)
    return near


def _box_in_a_disc(x0: int, y0: int, x1: int, y1: int, band: _Band) -> bool:
    """Whether one of the band's discs holds the pixels [x0, x1] × [y0, y1] (``band.box`` coordinates).

    cv2.circle (filled, 8-connected) fills every pixel within ``radius`` of the centre (midpoint algorithm:
    a row's half-width shrinks only once x² + y² exceeds radius²); ``radius − 1`` leaves a pixel of slack.
    A disc holds a box when it holds the box's corner farthest from its centre.
    """
    def holds(cx, cy, inner):
        far_x, far_y = max(abs(x0 - cx), abs(x1 - cx)), max(abs(y0 - cy), abs(y1 - cy))
        return far_x * far_x + far_y * far_y <= inner * inner

    largest = int(np.argmax(band.radii))  # usually the nearest disc, holding all the others' pixels
    if holds(int(band.centres[largest, 0]), int(band.centres[largest, 1]), int(band.radii[largest]) - 1):
        return True
    cx, cy, inner = band.centres[:, 0], band.centres[:, 1], band.radii - 1
    far_x = np.maximum(np.abs(x0 - cx), np.abs(x1 - cx))
    far_y = np.maximum(np.abs(y0 - cy), np.abs(y1 - cy))
    return bool(np.any(far_x * far_x + far_y * far_y <= inner * inner))


def _in_discs(px: np.ndarray, py: np.ndarray, s: np.ndarray, band: _Band, params: IntersectionParams) -> bool:
    """Whether every pixel (``band.box`` coordinates) is inside one of the band's discs, hence in the band.

    Each pixel is tried against the disc drawn nearest its distance ``s`` along the ray, then against all
    (see :func:`_box_in_a_disc` for why a disc's pixels are in the band).
    """
    cx, cy, inner = band.centres[:, 0], band.centres[:, 1], band.radii - 1
    samples = _range_samples(params.min_range_m, params.max_range_m)
    per_step = (len(samples) - 1) / np.log(samples[-1] / samples[0])
    nearest = np.rint(np.log(np.maximum(s, samples[0]) / samples[0]) * per_step)
    nearest = np.minimum(nearest, len(samples) - 1).astype(np.intp)
    slot = np.full(len(samples), -1, dtype=np.intp)
    slot[band.sample_index] = np.arange(len(band.sample_index))
    disc = slot[nearest]
    drawn = disc >= 0
    disc[~drawn] = 0
    dx, dy = px - cx[disc], py - cy[disc]
    inside = drawn & (dx * dx + dy * dy <= inner[disc] ** 2)
    if inside.all():
        return True
    dx, dy = px[~inside, None] - cx, py[~inside, None] - cy
    return bool(np.all(np.any(dx * dx + dy * dy <= inner * inner, axis=1)))


def _select_in_box(depth, band: _Band, ray: GazeRay, intrinsics: CameraIntrinsics, params: IntersectionParams,
                   correction: DepthCorrection | None):
    """Eq. 5.1 on the band's pixels without drawing the band: :func:`_equation_5_1` of the band's points.

    The prefilter's pixels keep their row-major order, the band's order, and go through the same float64
    arithmetic as the band's, so the selected points and every number computed from them are the band's own.
    Pixels outside the band must not be selected: each selected pixel is checked to lie in one of its discs.
    Returns a NoIntersection when the band has no valid depth, or None when the band must be drawn to decide.
    """
    window = _scan_window(band)
    candidates = _window_candidates(depth, window, ray, intrinsics, params, correction)
    if candidates is None:
        return None
    flat, raw = candidates
    wx0, wy0, wx1, _ = window
    z = raw.reshape(-1).take(flat).astype(np.float64)
    valid = np.isfinite(z) & (z > 0)
    if not valid.all():
        flat, z = flat[valid], z[valid]
    py, px = np.divmod(flat, wx1 - wx0)
    if correction is not None:
        z = correction.apply(z)
    linear = (py + wy0) * intrinsics.width + (px + wx0)
    points = np.take(pixel_rays(intrinsics).reshape(-1, 3), linear, axis=0) * z[:, None]
    s, distance, radius, keep = _equation_5_1(ray, points, params)
    bx0, by0 = band.box[:2]
    if len(flat) and _box_in_a_disc(int(px.min()) + wx0 - bx0, int(py[0]) + wy0 - by0,
                                    int(px.max()) + wx0 - bx0, int(py[-1]) + wy0 - by0, band):
        return points, s, distance, radius, keep  # every candidate is in the band (flat is row-major: py sorted)
    kept = np.flatnonzero(keep)
    if kept.size:
        if not _in_discs(px[kept] + (wx0 - bx0), py[kept] + (wy0 - by0), s[kept], band, params):
            return None
        return points, s, distance, radius, keep
    # Nothing selected: is there valid depth in the band at all (the reasons differ)? The square inscribed in a
    # disc (corners within radius − 1 of its centre) is in the band; larger discs first.
    crossed = False  # the band has a pixel in the image
    for i in np.argsort(-band.radii):
        cx, cy = int(band.centres[i, 0]) + bx0 - wx0, int(band.centres[i, 1]) + by0 - wy0
        half = int((band.radii[i] - 1) / math.sqrt(2))
        square = raw[max(cy - half, 0):max(cy + half + 1, 0), max(cx - half, 0):max(cx + half + 1, 0)]
        if square.size == 0:
            continue
        crossed = True
        if np.any(np.isfinite(square) & (square > 0)):
            return points, s, distance, radius, keep
    if not crossed:
        return None
    # The few valid pixels elsewhere in the window: one in a disc, or all clear of the band?
    valid = np.flatnonzero(np.isfinite(raw) & (raw > 0))
    if len(valid) > 4096:
        return None
    vy, vx = np.divmod(valid, raw.shape[1])
    vx, vy = vx + (wx0 - bx0), vy + (wy0 - by0)
    dx, dy = vx[:, None] - band.centres[:, 0], vy[:, None] - band.centres[:, 1]
    if np.any(dx * dx + dy * dy <= (band.radii - 1) ** 2):
        return points, s, distance, radius, keep
    if _clear_of_band(vx, vy, band):
        return NoIntersection("no valid depth near the gaze ray")
    return None


def _clear_of_band(px: np.ndarray, py: np.ndarray, band: _Band) -> bool:
    """Whether no pixel (``band.box`` coordinates) can be in the drawn band.

    A disc of radius R covers nothing beyond R from its centre; a joining line of thickness 2r + 1 nothing
    beyond r + 1 from its segment (round caps of radius r + 1, sides r + ½ away): clear by two more pixels.
    """
    cx, cy, radii = band.centres[:, 0].astype(np.float64), band.centres[:, 1].astype(np.float64), band.radii
    dx, dy = px[:, None] - cx, py[:, None] - cy
    if np.any(dx * dx + dy * dy <= (radii + 2.0) ** 2):
        return False
    if len(cx) < 2:
        return True
    ax, ay = cx[:-1], cy[:-1]
    ux, uy = cx[1:] - ax, cy[1:] - ay
    length2 = np.maximum(ux * ux + uy * uy, 1e-12)
    t = np.clip(((px[:, None] - ax) * ux + (py[:, None] - ay) * uy) / length2, 0.0, 1.0)
    ex, ey = px[:, None] - ax - t * ux, py[:, None] - ay - t * uy
    r = np.minimum(radii[:-1], radii[1:]) + 3.0
    return not np.any(ex * ex + ey * ey <= r * r)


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


def _curvature_rms(centred: np.ndarray, eigenvectors, normal) -> float:
    """RMS of the quadratic part of the points' offsets (N, 3) from their centroid (u, v = in-plane axes)."""
    # Rows u, v, 1, u², uv, v², h: one Gram matrix holds the normal equations of h ≈ c·(u, v, 1, u², uv, v²)
    # and the moments of the fitted quadratic part q = c[3:]·(u², uv, v²), its mean and mean square.
    rows = np.empty((7, len(centred)))
    np.matmul(eigenvectors.T[2:0:-1], centred.T, out=rows[:2])  # the two in-plane axes
    np.matmul(normal, centred.T, out=rows[6])
    scale = max(-float(rows[:2].min()), float(rows[:2].max()), 1e-6)  # condition the 6x6 normal equations
    rows[:2] /= scale
    u, v = rows[0], rows[1]
    rows[2] = 1.0
    np.multiply(u, u, out=rows[3])
    np.multiply(u, v, out=rows[4])
    np.multiply(v, v, out=rows[5])
    gram = cv2.mulTransposed(rows, False) / len(centred)  # rows·rowsᵀ, ~2x faster than BLAS for 7 rows
    try:
        coefficients = np.linalg.solve(gram[:6, :6], gram[:6, 6])
    except np.linalg.LinAlgError:  # degenerate spread: the spread check reports it
        return 0.0
    quadratic = coefficients[3:]
    mean = quadratic @ gram[2, 3:6]
    return float(np.sqrt(max(quadratic @ gram[3:6, 3:6] @ quadratic - mean * mean, 0.0)))


def _equation_5_1(ray: GazeRay, points: np.ndarray, params: IntersectionParams):
    """(s, distance, radius, keep) of candidate points (N, 3): distance along the ray, to it, the acceptance
    radius there, and Eq. 5.1's selection."""
    o, d = ray.origin_m, ray.direction
    # points − o (the same subtraction, in C: numpy loops over rows of 3 one at a time).
    rel = cv2.subtract(points.reshape(-1, 1, 3), (o[0], o[1], o[2], 0.0)).reshape(-1, 3) if len(points) else points - o
    s = rel @ d
    # |p × g| / |g| with |g| = 1 (Eq. 5.1): distance of each point to the gaze line. Component by component:
    # the same sums as np.linalg.norm(rel - s[:, None] * d, axis=1), in the same order, without its (N, 3)
    # temporaries.
    ex, ey, ez = rel[:, 0] - s * d[0], rel[:, 1] - s * d[1], rel[:, 2] - s * d[2]
    distance = np.sqrt(ex * ex + ey * ey + ez * ez)
    radius = params.radius_at(s)
    keep = (s >= params.min_range_m) & (s <= params.max_range_m) & (distance <= radius)
    return s, distance, radius, keep


def _select_and_fit(ray: GazeRay, points: np.ndarray, params: IntersectionParams) -> Intersection | NoIntersection:
    """Eq. 5.1 selection, first surface, PCA normal and planarity for candidate points (N, 3)."""
    return _fit_first_surface(ray, points, *_equation_5_1(ray, points, params), params)


def _fit_first_surface(ray: GazeRay, points, s, distance, radius, keep, params: IntersectionParams
                       ) -> Intersection | NoIntersection:
    """First surface, PCA normal and planarity of the points (N, 3) Eq. 5.1 keeps (see :func:`_equation_5_1`)."""
    inliers = np.flatnonzero(keep)
    if len(inliers) < params.min_points:
        return NoIntersection(f"only {len(inliers)} depth points near the gaze ray (need {params.min_points})",
                              len(inliers))
    s_in = s[inliers]
    order = np.argsort(s_in)
    s_sorted = s_in[order]
    gaps = np.flatnonzero(np.diff(s_sorted) > params.surface_gap_m)
    if len(gaps) == 0:  # one surface, large enough (counted above): it is the one whether or not it reaches the axis
        return _fit_surface(ray, points, s_sorted, distance, radius, inliers[order], params)
    starts = np.concatenate([[0], gaps + 1])
    ends = np.concatenate([gaps + 1, [len(s_sorted)]])
    large = ends - starts >= params.min_points
    if not large.any():
        return NoIntersection("no surface along the gaze ray has enough depth points "
                              f"(largest cluster {int(np.max(ends - starts))})", len(inliers))
    # The ray meets the first surface that reaches its axis. A nearer one only at the rim of the acceptance
    # radius is something the ray passes beside (the robot base next to a table marker), not what it hits.
    # When no surface reaches the axis (the ray overshoots an edge with nothing in range behind it), the
    # nearest one stays the best guess.
    core = (distance[inliers] <= params.core_fraction * radius[inliers])[order]
    reaching = large & (np.add.reduceat(core.view(np.uint8), starts, dtype=np.intp) >= params.min_core_points)
    first = int(np.argmax(reaching)) if reaching.any() else int(np.argmax(large))
    start, end = int(starts[first]), int(ends[first])
    return _fit_surface(ray, points, s_sorted[start:end], distance, radius, inliers[order[start:end]], params)


def _fit_surface(ray: GazeRay, points, s_surface, distance, radius, surface, params: IntersectionParams
                 ) -> Intersection | NoIntersection:
    """PCA normal, depth fit and planarity of one surface: ``points[surface]``, ``s_surface`` their ranges (sorted)."""
    surface_points = np.take(points, surface, axis=0)
    n = len(surface)
    # The mean and the offsets as surface_points.mean(axis=0) and surface_points − centroid compute them (the
    # same column sums in the same order, the same subtractions), in C: numpy loops over rows of 3 one by one.
    # The same numbers then go into the same BLAS and LAPACK calls: the fit is the band's, to the bit.
    centroid = cv2.reduce(surface_points, 0, cv2.REDUCE_SUM, dtype=cv2.CV_64F)[0] / n
    centred = cv2.subtract(surface_points.reshape(n, 1, 3), (*centroid, 0.0)).reshape(n, 3)
    eigenvalues, eigenvectors = np.linalg.eigh(centred.T @ centred / n)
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
    problem = _planarity_problem(centred, centroid, eigenvalues, eigenvectors, normal, ray, depth_residual,
                                 expected, params)
    if problem and params.require_plane:
        return NoIntersection(problem, n)
    if problem:
        # Not a plane, but still *where* the user looks (closest-marker mode needs only the point):
        # the median range of the surface points nearest the ray's axis.
        core = distance[surface] <= 0.5 * radius[surface]
        range_m = _median_of_sorted(s_surface[core] if np.count_nonzero(core) >= 3 else s_surface)
    else:
        range_m = float(normal @ (centroid - ray.origin_m) / (normal @ ray.direction))
    return Intersection(
        point_m=ray.point_at(range_m),
        normal=normal,
        centroid_m=centroid,
        range_m=range_m,
        n_points=n,
        residual_rms_m=depth_residual,
        expected_noise_m=expected,
        radius_m=float(params.radius_at(range_m)),
        planar=not problem,
        not_planar_reason=problem,
        points_m=surface_points,
    )


def _median_of_sorted(values: np.ndarray) -> float:
    """np.median of ascending ``values`` (N,), N ≥ 1, without sorting them again."""
    half = len(values) // 2
    return float(values[half] if len(values) % 2 else (values[half - 1] + values[half]) / 2.0)


def _planarity_problem(centred, centroid, eigenvalues, eigenvectors, normal, ray, depth_residual, expected,
                       params: IntersectionParams) -> str:
    """Why the surface points (``centred``: (N, 3) offsets from ``centroid``) are not a usable plane, or ""."""
    if abs(normal @ ray.direction) < _GRAZING_COS:
        return "gaze ray grazes the surface (more than 85° from its normal)"
    tolerance = params.planarity_k * expected + params.planarity_floor_m
    if depth_residual > tolerance:
        return (f"not a plane: residual {depth_residual * 1000:.1f} mm > {tolerance * 1000:.1f} mm "
                f"allowed at {centroid[2]:.2f} m")
    if np.sqrt(max(eigenvalues[1], 0.0) / max(eigenvalues[2], 1e-18)) < params.min_spread_ratio:
        return "surface points lie along a line, the plane is undetermined"
    curvature = _curvature_rms(centred, eigenvectors, normal)
    # Pure noise leaves a quadratic fit of ~σ·sqrt(6/N); demand three times that, and a physical floor.
    curvature_limit = max(params.curvature_floor_m, 3.0 * expected * np.sqrt(6.0 / len(centred)))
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
