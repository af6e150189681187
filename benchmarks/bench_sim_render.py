"""Speed of the simulated world camera: one RGB-D frame (colour + aligned depth + marker ground truth).

Ours: ``WorldRenderer.render`` on the thesis scene with the box, a swaying head 2 m from the table, D435 colour
at 1280x720 and 1920x1080 with lens distortion, 848x480-equivalent depth with the full noise model.
Naive baseline, measured in the same run: what the obvious approach costs — cast one ray per colour pixel against
every face (vectorised numpy, ``Scene.raycast`` in chunks) to get depth and the visible face, then look the colour
up per pixel; no textures, no noise. It is timed on a few frames only (it is slow).

Run: ``python -m benchmarks.bench_sim_render`` (single-threaded OpenCV, as one core of the simulator would be).
Both wall-clock and thread CPU time are reported: on a shared machine the CPU time is what one core costs.
"""

from __future__ import annotations

import json
import time

import cv2
import numpy as np

from pupil_plugin.simulator.head_motion import SwayingHead, default_head_pose
from pupil_plugin.simulator.render_world import WorldRenderer
from pupil_plugin.simulator.scene import default_scene_path, load_scene
from pupil_plugin.simulator.world_camera import d435

FPS = 30


def _stats(wall_s, cpu_s) -> dict:
    wall, cpu = np.asarray(wall_s) * 1e3, np.asarray(cpu_s) * 1e3
    return {"median_ms": float(np.median(wall)), "p95_ms": float(np.percentile(wall, 95)),
            "cpu_median_ms": float(np.median(cpu)), "cpu_p95_ms": float(np.percentile(cpu, 95)), "frames": int(wall.size)}


def _timed(function, items):
    wall, cpu = [], []
    for item in items:
        start_wall, start_cpu = time.perf_counter(), time.thread_time()
        function(item)
        cpu.append(time.thread_time() - start_cpu)
        wall.append(time.perf_counter() - start_wall)
    return _stats(wall, cpu)


def _naive_frame(scene, color, T_world_camera, chunk: int = 20000):
    W, H = color.size
    pixels = np.stack(np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64)), -1).reshape(-1, 2)
    directions = color.rays(pixels) @ T_world_camera[:3, :3].T
    depth = np.zeros(len(pixels), np.float32)
    bgr = np.zeros((len(pixels), 3), np.uint8)
    origin = T_world_camera[:3, 3]
    for start in range(0, len(pixels), chunk):
        d = directions[start:start + chunk]
        hits = scene.raycast(np.broadcast_to(origin, d.shape), d)
        points_camera = (hits.point_world_m - origin) @ T_world_camera[:3, :3]
        depth[start:start + chunk] = np.where(hits.hit, points_camera[:, 2], 0)
        bgr[start:start + chunk] = np.where(hits.hit[:, None], scene.face_colors_bgr[np.maximum(hits.face, 0)], 0)
    return bgr.reshape(H, W, 3), depth.reshape(H, W)


def main(frames: int = 90, naive_frames: int = 1) -> dict:
    cv2.setNumThreads(1)
    scene = load_scene(default_scene_path(), include=["box"])
    head = SwayingHead(default_head_pose(2.0), rng=np.random.default_rng(1))
    poses = head.T_world_camera(np.arange(frames) / FPS)
    results = {}
    for label, size in (("1280x720", (1280, 720)), ("1920x1080", (1920, 1080))):
        camera = d435(size)
        renderer = WorldRenderer(scene, camera.color, depth=camera.depth, rng=np.random.default_rng(0))
        renderer.render(poses[0])  # warm-up: textures, LUTs
        ours = _timed(renderer.render, poses)
        naive = _timed(lambda T: _naive_frame(scene, camera.color, T), poses[:naive_frames])
        results[label] = {"ours": ours, "naive_raycast": naive,
                          "speedup_cpu_median": naive["cpu_median_ms"] / ours["cpu_median_ms"],
                          "realtime_factor_at_30fps_cpu": (1000 / FPS) / ours["cpu_median_ms"]}
        print(f"{label}: ours CPU median {ours['cpu_median_ms']:.1f} ms, p95 {ours['cpu_p95_ms']:.1f} ms "
              f"(wall median {ours['median_ms']:.1f}, p95 {ours['p95_ms']:.1f}) over {ours['frames']} frames | "
              f"naive ray cast CPU {naive['cpu_median_ms']:.0f} ms ({naive['frames']} frame) | "
              f"{results[label]['speedup_cpu_median']:.0f}x | "
              f"{results[label]['realtime_factor_at_30fps_cpu']:.2f}x real time at {FPS} FPS")
    return results


if __name__ == "__main__":
    print(json.dumps(main(), indent=2))
