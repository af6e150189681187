"""Gaze/point-cloud intersection: ours against drawing the band, and against Eq. 5.1 over the whole cloud.

1. Synthetic plane filling the frame at 640×480, 848×480 and 1280×720: ours against the thesis's computation,
   Eq. 5.1 over every point of the cloud (``intersect_gaze_with_full_cloud``), which must select the same points.
2. The pipeline's own calls on a 1280×720 recording (pick-and-place; without ``--recording`` its first 150 frames
   are simulated first): every call ``Pipeline`` makes over the first ``--frames`` world frames, timed where the
   pipeline makes it (right after localisation, as in a replay), in both goal modes (closest marker:
   ``require_plane=False``, the default; gaze intersection: ``True``). Baseline on the same call: the
   straightforward selection, drawing the band around the ray's image with cv2 (64 discs joined by thick lines)
   and running Eq. 5.1 on its pixels — how this module selected before — then the same fit; and, on every 10th
   call, the full cloud. Ours must give the drawn band's result to the bit and the full cloud's points; the
   differences are counted (0 expected). Ours and the baseline alternate which runs first, so neither always
   finds the caches warm.

Run: ``python -m benchmarks.bench_gaze_intersection [--recording DIR] [--frames N] [--runs 30]``.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

import pupil_plugin.core.pipeline as pipeline_module
from benchmarks.timing import Timing, compare, time_calls
from pupil_plugin.core.camera import CameraIntrinsics
from pupil_plugin.core.depth_noise_model import depth_std_m
from pupil_plugin.core.gaze_intersection import (
    _band_pixels,
    _intersect_in_band,
    intersect_gaze_with_depth,
    intersect_gaze_with_full_cloud,
    pixel_rays,
)
from pupil_plugin.core.gaze_ray import GazeRay
from pupil_plugin.replay import WORLD, feed, open_inputs
from pupil_plugin.replay_config import ReplayConfig

FULL_CLOUD_EVERY = 10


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


def synthetic(runs: int) -> dict:
    rng = np.random.default_rng(0)
    results = {}
    for width, height in ((640, 480), (848, 480), (1280, 720)):
        camera, depth, ray = _scene(width, height, rng)
        fast = intersect_gaze_with_depth(ray, depth, camera)
        full = intersect_gaze_with_full_cloud(ray, depth, camera)
        assert fast.n_points == full.n_points, "band and full cloud must select the same points"
        print(f"gaze ∩ depth at {width}x{height}, synthetic plane ({fast.n_points} surface points):")
        results[f"{width}x{height}"] = compare(
            time_calls("ours", lambda: intersect_gaze_with_depth(ray, depth, camera), runs=runs),
            time_calls("full cloud (thesis Eq. 5.1)", lambda: intersect_gaze_with_full_cloud(ray, depth, camera),
                       runs=runs),
        )
    return results


def _same(a, b) -> bool:
    if type(a) is not type(b):
        return False
    for field in dataclasses.fields(a):
        x, y = getattr(a, field.name), getattr(b, field.name)
        if not (np.array_equal(x, y) if isinstance(x, np.ndarray) else x == y):
            return False
    return True


def _drawn_band(ray, depth_m, intrinsics, params, correction):
    band = _band_pixels(ray, intrinsics, params)
    return _intersect_in_band(np.asarray(depth_m), band, ray, intrinsics, params, correction)


def _timed(fn, *args, **kwargs):
    tick = time.perf_counter()
    result = fn(*args, **kwargs)
    return result, time.perf_counter() - tick


class _CallTimer:
    """Times ours and the baselines on each call the pipeline makes, in both goal modes."""

    def __init__(self):
        self.calls = 0
        self.seconds = {(mode, name): [] for mode in ("closest_marker", "gaze_intersection")
                        for name in ("ours", "drawn band", "full cloud")}
        self.differences = {"drawn band": 0, "full cloud": 0}

    def __call__(self, ray, depth_m, intrinsics, params, correction):
        for mode, require_plane in (("closest_marker", False), ("gaze_intersection", True)):
            mode_params = replace(params, require_plane=require_plane)
            runs = [("ours", intersect_gaze_with_depth, dict(correction=correction)),
                    ("drawn band", _drawn_band, dict(correction=correction))]
            if self.calls % 2:
                runs.reverse()
            results = {}
            for name, fn, kwargs in runs:
                results[name], seconds = _timed(fn, ray, depth_m, intrinsics, mode_params, **kwargs)
                self.seconds[mode, name].append(seconds)
            self.differences["drawn band"] += not _same(results["ours"], results["drawn band"])
            if self.calls % FULL_CLOUD_EVERY == 0:
                full, seconds = _timed(intersect_gaze_with_full_cloud, ray, depth_m, intrinsics, mode_params,
                                       correction=correction)
                self.seconds[mode, "full cloud"].append(seconds)
                self.differences["full cloud"] += bool(full) != bool(results["ours"]) or (
                    full.n_points != results["ours"].n_points)
        self.calls += 1


def _first_frames(events, frames: int):
    seen = 0
    for event in events:
        if event[1] == WORLD:
            seen += 1
            if seen > frames:
                return
        yield event


def recording_calls(recording: Path, frames: int) -> dict:
    """Time every call the pipeline makes over the first ``frames`` world frames of ``recording``."""
    config = ReplayConfig.defaults()
    inputs = open_inputs(recording, decoding="inline", openness_params=config.pipeline.profile.openness)
    pipeline = pipeline_module.Pipeline(config.pipeline, tracker_id="bench",
                                        unix_minus_pupil_s=inputs.recording.info.unix_minus_pupil_s)
    timer = _CallTimer()
    # The pipeline looks the function up in its module on each frame: wrap it there for this run.
    original = pipeline_module.intersect_gaze_with_depth

    def measured(ray, depth_m, intrinsics, params, *, correction=None):
        timer(ray, depth_m, intrinsics, params, correction)
        return original(ray, depth_m, intrinsics, params, correction=correction)

    pipeline_module.intersect_gaze_with_depth = measured
    try:
        feed(pipeline, _first_frames(inputs.events(), frames), on_output=lambda t, out: None)
    finally:
        pipeline_module.intersect_gaze_with_depth = original
        inputs.close()
    print(f"gaze ∩ depth on the pipeline's calls: {timer.calls} calls over {frames} world frames of {recording}")
    results = {"calls": timer.calls, "frames": frames, "differences": dict(timer.differences)}
    for mode in ("closest_marker", "gaze_intersection"):
        print(f" {mode} mode:")
        ours = Timing.from_seconds("ours", timer.seconds[mode, "ours"])
        results[mode] = compare(ours, Timing.from_seconds("drawing the band (cv2)", timer.seconds[mode, "drawn band"]))
        results[mode]["full_cloud"] = compare(
            ours, Timing.from_seconds(f"full cloud (every {FULL_CLOUD_EVERY}th call)",
                                      timer.seconds[mode, "full cloud"]))
    print(f"  results differing from the drawn band: {timer.differences['drawn band']}, "
          f"from the full cloud (hit or points): {timer.differences['full cloud']}")
    return results


def _simulated(out_dir: Path, duration_s: float) -> Path:
    from pupil_plugin.simulator.record import record_scenario
    from pupil_plugin.simulator.scenarios import build_scenario

    recording = out_dir / "pick-and-place"
    print(f"simulating pick-and-place ({duration_s:g} s, 1280x720) into {recording} …", flush=True)
    record_scenario(build_scenario("pick-and-place", duration_s=duration_s), recording)
    return recording


def main(runs: int = 30, *, recording=None, frames: int | None = None) -> dict:
    if recording is None and frames is None and len(sys.argv) > 1:
        parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
        parser.add_argument("--recording", type=Path)
        parser.add_argument("--frames", type=int, help="world frames (300 of a recording, 150 simulated)")
        parser.add_argument("--runs", type=int, default=runs)
        args = parser.parse_args()
        runs, recording, frames = args.runs, args.recording, args.frames
    results = {"synthetic": synthetic(runs)}
    if recording is not None:
        results["recording"] = recording_calls(Path(recording), 300 if frames is None else frames)
    else:
        frames = 150 if frames is None else frames
        with tempfile.TemporaryDirectory() as tmp:
            simulated = _simulated(Path(tmp), duration_s=frames / 30.0 + 1.0)
            results["recording"] = recording_calls(simulated, frames)
    return results


if __name__ == "__main__":
    main()
