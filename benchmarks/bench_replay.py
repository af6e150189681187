"""Speed of ``gaze-robot replay`` on the 60 s pick-and-place recording (1280×720 colour + aligned depth at 30 FPS,
192×192 eye video at 120 Hz): the real-time factor (issue 9 asks for ≥ 5×) and where the time goes.

1. Ours: ``run_replay`` as the CLI runs it — video, depth and eye video decoded in a child process a few frames
   ahead (frames through shared memory), the pipeline in this one. Beside it, the same replay with the decoding on
   background threads of this process (``decoding="threads"``, what the replay did before; their GIL is the
   pipeline's), and the naive baseline: every decode inline on one thread (``decoding="inline"``), which is what one
   writes first. All are reported as wall time per world frame (median and p95: one world frame plus the four eye
   frames and gaze samples before it; the 5× target is 6.7 ms per 30 FPS frame) and as the real-time factor.
2. Where the time goes: the per-stage table of ours (each stage timed where it runs, so stages overlap; "waiting for
   decoded frames" is the pipeline waiting on the child), and a cProfile of the baseline (one thread, so every call
   is seen) summed per pipeline stage.

Run: ``python -m benchmarks.bench_replay [--recording DIR] [--duration 60] [--no-profile]``. Without ``--recording``
the recording is simulated first (``gaze-robot simulate --scenario pick-and-place``, about 1–2 min, not timed). Other
processes on the machine slow everything down; the stage tables say which part.
"""

from __future__ import annotations

import argparse
import cProfile
import json
import pstats
import tempfile
import time
from pathlib import Path

import numpy as np

from benchmarks.timing import Timing, compare
from pupil_plugin.replay import run_replay
from pupil_plugin.replay_config import ReplayConfig

#: cProfile functions (file suffix, function name) → the stage they stand for; cumulative time, so nested ones
#: (markers inside localisation) are listed on their own lines and not summed.
_PROFILE_STAGES = (
    ("localisation (whole HeadsetLocalizer.update)", "localization.py", "update"),
    ("  marker detection + tracking", "markers.py", "detect"),
    ("  marker corners from depth (plane fits)", "marker_depth.py", "marker_corners_3d"),
    ("gaze ∩ depth (intersect_gaze_with_depth)", "gaze_intersection.py", "intersect_gaze_with_depth"),
    ("marker-group poses", "marker_groups.py", "estimate_group_poses"),
    ("eye events (openness, blinks, fixation, gate)", "eye_events.py", "add_openness"),
    ("eye events: gaze samples", "eye_events.py", "add_gaze"),
    ("eye openness from eye video (shade)", "eye_openness.py", "update"),
    ("depth frame decode (PNG + metres)", "depth.py", "depth_m"),
    ("video decode to gray, world + eye (PyAV)", "video.py", "gray_frames"),
)


def _simulate(out_dir: Path, duration_s: float) -> Path:
    from pupil_plugin.simulator.record import record_scenario
    from pupil_plugin.simulator.scenarios import build_scenario

    rec = out_dir / "pick-and-place"
    print(f"simulating pick-and-place ({duration_s:g} s, 1280x720 at 30 FPS) into {rec} …", flush=True)
    result = record_scenario(build_scenario("pick-and-place", duration_s=duration_s), rec)
    print(f"  done in {result.elapsed_s:.0f} s")
    return rec


def _replay(rec: Path, *, decoding: str, profile: cProfile.Profile | None = None):
    frame_times: list[float] = []
    config = ReplayConfig.defaults()
    if profile is not None:
        profile.enable()
    result = run_replay(rec, config, decoding=decoding, progress=lambda _done, _total: frame_times.append(
        time.perf_counter()))
    if profile is not None:
        profile.disable()
    per_frame_s = np.diff(frame_times)
    return result, per_frame_s


def _timing(name: str, per_frame_s: np.ndarray) -> Timing:
    return Timing(name, float(np.median(per_frame_s) * 1e3), float(np.percentile(per_frame_s, 95) * 1e3),
                  len(per_frame_s))


def _profile_table(profile: cProfile.Profile, frames: int) -> list[dict]:
    stats = pstats.Stats(profile).stats  # {(file, line, name): (cc, nc, tottime, cumtime, callers)}
    total = sum(v[2] for v in stats.values())
    rows = []
    for label, suffix, function in _PROFILE_STAGES:
        cumulative = sum(v[3] for (file, _, name), v in stats.items() if file.endswith(suffix) and name == function)
        rows.append({"stage": label, "seconds": cumulative, "ms_per_world_frame": cumulative / frames * 1e3,
                     "share": cumulative / total if total else float("nan")})
    return rows


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--recording", type=Path, help="a pick-and-place recording (default: simulate one)")
    parser.add_argument("--duration", type=float, default=60.0, help="seconds to simulate (default 60)")
    parser.add_argument("--no-profile", action="store_true", help="skip the cProfile of the baseline")
    args = parser.parse_args(argv)

    with tempfile.TemporaryDirectory(prefix="bench-replay-") as tmp:
        rec = args.recording or _simulate(Path(tmp), args.duration)
        ours, ours_frames = _replay(rec, decoding="process")
        threads, threads_frames = _replay(rec, decoding="threads")
        profile = None if args.no_profile else cProfile.Profile()
        naive, naive_frames = _replay(rec, decoding="inline", profile=profile)

    if not ours.goals == threads.goals == naive.goals:
        raise RuntimeError("where the decoding ran changed the goals: a bug in the replay, not a measurement")
    print(f"\nreplay of {rec.name}: {ours.duration_s:.1f} s, {ours.world_frames} world frames, "
          f"{ours.gaze_samples} gaze samples, {len(ours.openness)} eye frames; {len(ours.goals)} goals")
    print("wall time per world frame (the 5x target is 6.7 ms at 30 FPS):")
    comparison = compare(_timing(f"ours (decoding: {ours.decoding})", ours_frames),
                         _timing("naive (one thread)", naive_frames))
    threads_timing = _timing("decoding on threads", threads_frames)
    print(f"  {threads_timing.name}: median {threads_timing.median_ms:.2f} ms, p95 {threads_timing.p95_ms:.2f} ms")
    print(f"  real-time factor: ours {ours.realtime_factor:.2f}x ({ours.wall_s:.1f} s), threads "
          f"{threads.realtime_factor:.2f}x ({threads.wall_s:.1f} s), naive {naive.realtime_factor:.2f}x "
          f"({naive.wall_s:.1f} s)  [issue 9 target: >= 5x]")
    print("\nours, per stage (each where it runs, so stages overlap):")
    for stage, t in sorted(ours.timings.items(), key=lambda kv: -kv[1]["seconds"]):
        print(f"  {stage:<28} {t['seconds']:7.1f} s  {t['items']:6d} items  median {t['median_ms']:7.2f} ms  "
              f"p95 {t['p95_ms']:7.2f} ms")
    out = {"recording": str(rec), "duration_s": ours.duration_s, "world_frames": ours.world_frames,
           "decoding_ours": ours.decoding, "realtime_factor_ours": ours.realtime_factor,
           "realtime_factor_threads": threads.realtime_factor, "realtime_factor_naive": naive.realtime_factor,
           "per_frame": comparison, "stages_ours": ours.timings}
    if profile is not None:
        rows = _profile_table(profile, naive.world_frames)
        print("\nnaive run under cProfile (one thread; cumulative, profiler overhead included):")
        for row in rows:
            print(f"  {row['stage']:<48} {row['ms_per_world_frame']:7.2f} ms per world frame  "
                  f"({row['share'] * 100:4.1f} % of all)")
        out["profile"] = rows
    return out


if __name__ == "__main__":
    print(json.dumps(main(), indent=2, default=float))
