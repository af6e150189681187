"""Speed of ``gaze-robot simulate``: a 60 s scenario with a 30 FPS world camera and a 120 Hz eye camera, one core.

1. The eye camera alone. Ours: ``EyeCamera.render`` (anti-aliased ellipses on small crops, precomputed grids).
   Naive baseline, same run: the same picture with every ellipse's implicit function evaluated over the whole
   frame (what one writes first).
2. The whole simulator: ``record_scenario`` on ``pick-and-place`` (1280×720 colour + aligned depth at 30 FPS,
   192×192 eye at 120 Hz, all datums, the recording written). Reported: the real-time factor (simulated seconds
   per wall-clock second, ≥ 1 is faster than real time), the wall time per world-frame step (one world frame
   and the four eye frames before it; the budget at 30 FPS is 33.3 ms) and where the time goes by stage.

Run: ``python -m benchmarks.bench_simulate [--duration 60] [--scenario pick-and-place]``. The process pins itself to
one CPU and OpenCV to one thread. Other processes on the machine slow it down; the stage table shows which part.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from benchmarks.timing import Timing, compare, time_calls
from pupil_plugin.simulator.eye_camera import EyeCamera
from pupil_plugin.simulator.record import record_scenario
from pupil_plugin.simulator.scenarios import build_scenario


def _one_core() -> int:
    cv2.setNumThreads(1)
    cpu = min(os.sched_getaffinity(0))
    os.sched_setaffinity(0, {cpu})
    return cpu


def _naive_eye_frame(camera: EyeCamera, projection, closure, index: int) -> np.ndarray:
    """The eye frame with full-frame ellipse evaluation (no crops), same look."""
    n = camera.resolution
    yy, xx = np.mgrid[0:n, 0:n].astype(np.float64)
    image = camera._sclera.astype(np.float64).copy()
    to_up = camera._raw_from_upright
    for center, axes, angle, value in (
        (projection.iris_center_px[index], projection.iris_axes_px[index], projection.iris_angle_deg[index], 108.0),
        (projection.pupil_center_px[index], projection.pupil_axes_px[index], projection.pupil_angle_deg[index], 28.0),
    ):
        cx, cy = to_up(center)
        c, s = np.cos(np.radians(angle)), np.sin(np.radians(angle))
        u, v = (xx - cx) * c + (yy - cy) * s, (yy - cy) * c - (xx - cx) * s
        f = (u / (axes[0] / 2)) ** 2 + (v / (axes[1] / 2)) ** 2
        image = np.where(f <= 1.0, value, image)
    upper, lower = camera.lid_rows([closure[index]], projection.pupil_center_px[index:index + 1])
    inside = (yy > upper[0][None, :]) & (yy < lower[0][None, :]) & camera._in_fissure[None, :]
    frame = np.where(inside, image, camera._skin).astype(np.uint8)
    return frame[::-1, ::-1].copy() if camera.upside_down else frame


def bench_eye(frames: int = 400) -> dict:
    camera = EyeCamera(0)
    rng = np.random.default_rng(0)
    normals = np.column_stack([rng.normal(0, 0.2, frames), rng.normal(0, 0.15, frames), np.ones(frames)])
    projection = camera.project(normals, np.full(frames, 2.2e-3))
    closure = np.clip(rng.uniform(-0.5, 1.2, frames), 0, 1)
    counter = iter(range(10 ** 9))
    ours = time_calls("eye frame, ours (crops)",
                      lambda: camera.render(projection, closure, next(counter) % frames), runs=frames)
    naive = time_calls("eye frame, naive (full-frame)",
                       lambda: _naive_eye_frame(camera, projection, closure, next(counter) % frames), runs=frames // 4)
    return compare(ours, naive)


def bench_scenario(name: str, duration_s: float, seed: int = 0) -> dict:
    scenario = build_scenario(name, seed=seed, duration_s=duration_s)
    steps: list[float] = []
    last = [time.perf_counter()]

    def progress(done_s: float, total_s: float) -> None:
        now = time.perf_counter()
        steps.append(now - last[0])
        last[0] = now

    with tempfile.TemporaryDirectory() as tmp:
        result = record_scenario(scenario, Path(tmp) / "rec", progress=progress)
    per_step = np.asarray(steps[:-1])  # the last call is the close, not a frame
    budget_ms = 1e3 / scenario.world_fps
    step = Timing("world-frame step (1 world + 4 eye frames)", float(np.median(per_step) * 1e3),
                  float(np.percentile(per_step, 95) * 1e3), int(per_step.size))
    print(f"  {scenario.name}: {result.duration_s:.1f} s simulated in {result.elapsed_s:.1f} s "
          f"-> {result.realtime_factor:.2f}x real time ({result.world_frames} world frames "
          f"{scenario.world_size[0]}x{scenario.world_size[1]} at {scenario.world_fps:g} FPS with depth, "
          f"{result.eye_frames} eye frames at {scenario.eye_fps:g} Hz)")
    print(f"  {step.name:<34} median {step.median_ms:9.3f} ms   p95 {step.p95_ms:9.3f} ms   "
          f"(budget {budget_ms:.1f} ms)")
    total = sum(result.timings_s.values())
    print("  where the time goes (s per simulated s):")
    for stage, seconds in sorted(result.timings_s.items(), key=lambda kv: -kv[1]):
        print(f"    {stage:<14} {seconds / result.duration_s:6.3f}   ({100 * seconds / total:4.1f} %)")
    return {
        "scenario": scenario.name, "duration_s": result.duration_s, "elapsed_s": result.elapsed_s,
        "realtime_factor": result.realtime_factor, "world_frames": result.world_frames,
        "eye_frames": result.eye_frames, "step": step.as_dict(), "budget_ms": budget_ms,
        "stage_s_per_simulated_s": {k: v / result.duration_s for k, v in result.timings_s.items()},
    }


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=60.0)
    parser.add_argument("--scenario", default="pick-and-place")
    args = parser.parse_args(argv)
    cpu = _one_core()
    print(f"bench_simulate (pinned to CPU {cpu}, OpenCV single-threaded)")
    print("eye camera, one 192x192 frame:")
    eye = bench_eye()
    print("whole simulator:")
    whole = bench_scenario(args.scenario, args.duration)
    return {"cpu": cpu, "eye_frame": eye, "simulate": whole}


if __name__ == "__main__":
    print(json.dumps(main(), indent=2))
