"""Gaze/point-cloud intersection: the band around the projected ray vs Eq. 5.1 over the whole cloud."""

from __future__ import annotations

import numpy as np

from benchmarks.timing import compare, time_calls
from pupil_plugin.core.camera import CameraIntrinsics
from pupil_plugin.core.depth_noise_model import depth_std_m
from pupil_plugin.core.gaze_intersection import (
    intersect_gaze_with_depth,
    intersect_gaze_with_full_cloud,
    pixel_rays,
)
from pupil_plugin.core.gaze_ray import GazeRay


def _scene(width: int, height: int, rng):
    camera = CameraIntrinsics.from_fov(width, height, 69.4 if width / height > 1.5 else 58.0)
    rays = pixel_rays(camera)
    normal = np.array([0.0, -0.6, -1.0])  # a table seen from above at ~2 m
    t = (normal @ np.array([0.0, 0.0, 2.0])) / (rays @ normal)
    depth = np.where(t > 0, t, 0.0)
    depth = depth + rng.normal(size=depth.shape) * depth_std_m(depth)
    depth[(depth < 0.7) | (depth > 3.5)] = 0.0
    direction = np.array([0.12, 0.05, 1.0])
    ray = GazeRay(np.array([0.02, 0.015, -0.02]), direction / np.linalg.norm(direction), 0.0, 1.0)
    return camera, depth.astype(np.float32), ray


def main(runs: int = 30) -> dict:
    rng = np.random.default_rng(0)
    results = {}
    for width, height in ((640, 480), (848, 480)):
        camera, depth, ray = _scene(width, height, rng)
        fast = intersect_gaze_with_depth(ray, depth, camera)
        full = intersect_gaze_with_full_cloud(ray, depth, camera)
        assert fast.n_points == full.n_points, "band and full cloud must select the same points"
        print(f"gaze ∩ depth at {width}x{height} ({fast.n_points} surface points):")
        results[f"{width}x{height}"] = compare(
            time_calls("band around the projected ray", lambda: intersect_gaze_with_depth(ray, depth, camera), runs=runs),
            time_calls("full cloud (thesis Eq. 5.1)", lambda: intersect_gaze_with_full_cloud(ray, depth, camera), runs=runs),
        )
    return results


if __name__ == "__main__":
    main()
