"""Marker planes from depth: ``marker_corners_3d`` as ``HeadsetLocalizer.update`` calls it, against the same
computation written marker by marker.

Run ``python -m benchmarks.bench_marker_depth`` (a minute or two); ``--frames N`` (default 120), ``--head
sway|look``, ``--noise STD`` (image noise, grey levels, default 6), ``--resolution WxH`` (default 1920x1080).

The frames are bench_localization's: a simulated head swaying 2 m from the thesis table (16 markers in view at
1920x1080). For every frame, in the same loop:

- ours: ``marker_corners_3d`` inside ``HeadsetLocalizer.update``, timed there, on the markers the localiser
  measures (with their expected normals and undistorted corners);
- naive: :func:`per_marker_corners_3d` on the same arguments right after — the documented algorithm (interior
  samples, corrected depth, a Tukey-reweighted plane in inverse depth, the corners on it, the checks in order) one
  marker at a time: a least-squares solve per iteration, medians by sorting, each sample's ray undistorted by
  OpenCV, the image normals by ``solvePnPGeneric``. It finds the frame's depth in cache, which favours it.

Printed: median and p95 of both, the ratio of the medians, and how far they agree: the same accepted markers and
reasons in every frame, and the largest difference of a 3D corner (it is rounding: the two solve the same
equations differently).
"""

from __future__ import annotations

import argparse
import json
import time

import cv2
import numpy as np

from benchmarks.bench_localization import _frames
from benchmarks.timing import Timing, add_scene_arguments, scene_from_arguments
from pupil_plugin.core import localization
from pupil_plugin.core.camera import CameraIntrinsics
from pupil_plugin.core.depth_correction import DepthCorrection
from pupil_plugin.core.localization import HeadsetLocalizer, LocalizerParams
from pupil_plugin.core.marker_depth import MarkerCorners3D, MarkerDepthParams
from pupil_plugin.core.markers import quad_lattice
from pupil_plugin.core.workspace import default_workspace_path, load_workspace

_TUKEY_C = 4.685
_IRLS_ITERATIONS = 3


def _lower_median(values: np.ndarray):
    """The middle value of the sorted values, the lower one of the two middles for an even count."""
    return np.sort(values)[(len(values) - 1) // 2]


def _image_normals(undistorted_px: np.ndarray, intrinsics: CameraIntrinsics, side_m: float) -> list[np.ndarray]:
    """The (up to) two marker normals IPPE finds for one marker's undistorted corners (4, 2)."""
    half = side_m / 2
    square = np.array([[-half, half, 0.0], [half, half, 0.0], [half, -half, 0.0], [-half, -half, 0.0]])
    try:
        _, rvecs, _, _ = cv2.solvePnPGeneric(square, undistorted_px.reshape(4, 1, 2), intrinsics.K, None,
                                             flags=cv2.SOLVEPNP_IPPE_SQUARE)
    except cv2.error:
        return []
    return [cv2.Rodrigues(rvec)[0][:, 2] for rvec in rvecs[:2]]


def _one_marker(depth, quad, intrinsics, side_m, correction, params, undistorted, expected_normal):
    """(reason, corners (4, 3), corner depth sigma (4,), plane RMS, normal (3,), samples) of one marker."""
    nothing = (np.full((4, 3), np.nan), np.full(4, np.nan), 0.0, np.zeros(3))
    if not np.all(np.isfinite(quad)):
        return ("corner pixels are not finite",) + nothing + (0,)
    count = params.grid**2
    pixels = np.rint(quad_lattice(params.grid, params.sample_scale) @ quad).astype(int)
    inside = ((pixels[:, 0] >= 0) & (pixels[:, 0] < intrinsics.width)
              & (pixels[:, 1] >= 0) & (pixels[:, 1] < intrinsics.height))
    raw = np.zeros(count, depth.dtype)
    raw[inside] = depth[pixels[inside, 1], pixels[inside, 0]]
    z_all = correction.apply(raw)
    has_depth = inside & (z_all >= params.min_depth_m) & (z_all <= params.max_depth_m)
    samples = int(has_depth.sum())
    if samples < params.min_valid_fraction * count:
        return (f"depth missing: {samples} of {count} samples inside the marker have depth",) + nothing + (samples,)
    z = z_all[has_depth]  # the depth's precision
    used = pixels[has_depth]
    if intrinsics.has_distortion:
        xy = cv2.undistortPoints(used.astype(np.float32).reshape(-1, 1, 2), intrinsics.K, intrinsics.D)
        xy = xy.reshape(-1, 2).astype(np.float64)
    else:
        xy = (used - (intrinsics.cx, intrinsics.cy)) / (intrinsics.fx, intrinsics.fy)
    rays = np.column_stack([xy, np.ones(samples)])
    inv_z = (1 / z).astype(np.float64)
    start = 1.0 / np.maximum(_lower_median(z)[None], 1e-6)  # an array, so in the depth's precision
    plane = np.array([0.0, 0.0, start[0]])

    def reweight(plane):
        with np.errstate(divide="ignore", invalid="ignore"):
            residual = z - 1.0 / (rays @ plane)
        residual[~np.isfinite(residual)] = 0.0
        scale = max(1.4826 * _lower_median(np.abs(residual)), params.residual_floor_m)
        return residual, scale, (1 - np.minimum(np.abs(residual) / scale / _TUKEY_C, 1) ** 2) ** 2

    for _ in range(_IRLS_ITERATIONS):
        _, _, weights = reweight(plane)
        root = np.sqrt(weights)
        plane = np.linalg.lstsq(rays * root[:, None], inv_z * root, rcond=None)[0]
    residual, scale, weights = reweight(plane)
    inliers = weights > 0
    plane_rms = float(np.sqrt(np.mean(residual[inliers] ** 2))) if inliers.any() else 0.0
    normal = -plane / np.linalg.norm(plane)
    fits = (nothing[0], nothing[1], plane_rms, normal, samples)
    if inliers.sum() / samples < params.min_inlier_fraction:
        return (f"depth inconsistent: the plane fits {inliers.sum() / samples:.0%} of the marker's samples",) + fits

    corner_rays = (np.column_stack([(undistorted - (intrinsics.cx, intrinsics.cy)) / (intrinsics.fx, intrinsics.fy),
                                    np.ones(4)])
                   if undistorted is not None else intrinsics.rays(quad))
    corner_inv_z = corner_rays @ plane
    if not np.all(corner_inv_z > 0):
        return ("depth plane does not face the camera at the corners",) + fits
    corner_z = 1 / corner_inv_z
    points = corner_rays * corner_z[:, None]
    mean_z = corner_z.mean()
    limit = params.max_plane_rms_m[0] + params.max_plane_rms_m[1] * mean_z**2
    if plane_rms > limit:
        return (f"depth too noisy: {plane_rms * 1000:.1f} mm RMS off the plane at {mean_z:.2f} m "
                f"(limit {limit * 1000:.1f} mm)",) + fits
    if expected_normal is not None and np.all(np.isfinite(expected_normal)):
        candidates = [expected_normal]
    else:
        candidates = _image_normals(intrinsics.undistort_pixels(quad) if undistorted is None else undistorted,
                                    intrinsics, side_m)
    cosine = max((np.nan_to_num(normal @ c, nan=-1.0) for c in candidates), default=-1.0)
    angle = np.degrees(np.arccos(np.clip(cosine, -1.0, 1.0)))
    if angle > params.max_normal_angle_deg:
        return (f"depth plane tilted {angle:.0f} deg from the marker's image",) + fits
    side = np.mean([np.linalg.norm(points[(k + 1) % 4] - points[k]) for k in range(4)])
    if not abs(side / side_m - 1) <= params.max_size_error:
        return (f"3D square is {side * 100:.1f} cm across, the marker {side_m * 100:.1f} cm",) + fits

    # The plane's covariance, the residual scale taken to inverse depth at the marker's distance.
    covariance = np.linalg.inv((rays * weights[:, None]).T @ rays) * (scale / max(mean_z, 1e-3) ** 2) ** 2
    sigma = np.sqrt([max(r @ covariance @ r, 0.0) for r in corner_rays]) * corner_z**2
    return ("", points, sigma, plane_rms, normal, samples)


def per_marker_corners_3d(depth_m, corners_px, intrinsics: CameraIntrinsics, marker_size_m, *,
                          correction: DepthCorrection = DepthCorrection(),
                          params: MarkerDepthParams = MarkerDepthParams(),
                          undistorted_px=None, expected_normals_camera=None) -> MarkerCorners3D:
    """``marker_corners_3d`` written the straightforward way, marker by marker (the baseline; see the module).

    For a rejected marker only the reason and the sample count are meant to agree (the rest is what the check
    that failed had computed).
    """
    depth = np.asarray(depth_m)
    corners = np.asarray(corners_px, dtype=np.float64).reshape(-1, 4, 2)
    n = len(corners)
    sides = np.broadcast_to(np.asarray(marker_size_m, dtype=np.float64), (n,))
    undistorted = None if undistorted_px is None else np.asarray(undistorted_px, dtype=np.float64).reshape(n, 4, 2)
    expected = (None if expected_normals_camera is None
                else np.asarray(expected_normals_camera, dtype=np.float64).reshape(n, 3))
    rows = [_one_marker(depth, corners[i], intrinsics, float(sides[i]), correction, params,
                        None if undistorted is None else undistorted[i], None if expected is None else expected[i])
            for i in range(n)]
    return MarkerCorners3D(
        corners_camera_m=np.array([r[1] for r in rows]).reshape(n, 4, 3),
        valid=np.array([not r[0] for r in rows], dtype=bool),
        reasons=tuple(r[0] for r in rows),
        corner_depth_sigma_m=np.array([r[2] for r in rows]).reshape(n, 4),
        plane_rms_m=np.array([r[3] for r in rows], dtype=np.float64),
        normals_camera=np.array([r[4] for r in rows]).reshape(n, 3),
        samples=np.array([r[5] for r in rows], dtype=np.int64),
    )


def measure(resolution=(1920, 1080), n: int = 120, *, head: str = "sway", image_noise_std: float = 6.0) -> dict:
    """Median / p95 of ours inside ``HeadsetLocalizer.update`` and of the per-marker baseline, frame by frame."""
    workspace = load_workspace(default_workspace_path())
    intrinsics, times, frames = _frames(resolution, n, head=head, image_noise_std=image_noise_std)
    localizer = HeadsetLocalizer(workspace, intrinsics, LocalizerParams())
    ours_s, naive_s, markers = [], [], []
    agreed_frames = 0
    worst_corner_m = 0.0
    ours_fn = localization.marker_corners_3d

    def timed(*args, **kwargs):
        nonlocal agreed_frames, worst_corner_m
        t0 = time.perf_counter()
        result = ours_fn(*args, **kwargs)
        ours_s.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        naive = per_marker_corners_3d(*args, **kwargs)
        naive_s.append(time.perf_counter() - t0)
        markers.append(len(result))
        if result.reasons == naive.reasons:
            agreed_frames += 1
            if result.valid.any():
                worst_corner_m = max(worst_corner_m, float(np.abs(result.corners_camera_m[result.valid]
                                                                  - naive.corners_camera_m[result.valid]).max()))
        return result

    localization.marker_corners_3d = timed
    try:
        for t, frame in zip(times, frames):
            localizer.update(frame.bgr, frame.depth_m, float(t))
    finally:
        localization.marker_corners_3d = ours_fn
    ours = Timing.from_seconds("marker_corners_3d in update (ours)", ours_s)
    naive = Timing.from_seconds("per-marker loop", naive_s)
    return {
        "resolution": f"{resolution[0]}x{resolution[1]}", "head": head, "image_noise_std": image_noise_std,
        "frames": n, "calls": len(ours_s), "markers_per_call_median": float(np.median(markers)),
        "ours": ours.as_dict(), "naive": naive.as_dict(), "naive_over_ours": naive.median_ms / ours.median_ms,
        "same_reasons_as_naive": {"calls": len(ours_s), "agreed": agreed_frames},
        "largest_corner_difference_m": worst_corner_m,
    }


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_scene_arguments(parser, noise_default=6.0)
    args = parser.parse_args(argv)
    resolution, scene = scene_from_arguments(args)
    row = measure(resolution, args.frames, **scene)
    print(f"{row['resolution']} {row['head']}, image noise {row['image_noise_std']:g}, {row['calls']} calls of "
          f"{row['markers_per_call_median']:g} markers (median):")
    for key in ("ours", "naive"):
        timing = row[key]
        print(f"  {timing['name']:<36} median {timing['median_ms']:7.3f} ms   p95 {timing['p95_ms']:7.3f} ms")
    print(f"  per-marker loop / ours {row['naive_over_ours']:.1f}x (medians); same reasons in "
          f"{row['same_reasons_as_naive']['agreed']} of {row['calls']} calls, largest corner difference "
          f"{row['largest_corner_difference_m']:.1e} m")
    return json.loads(json.dumps(row))


if __name__ == "__main__":
    main()
