"""``gaze-robot simulate``: generate a simulated Pupil recording with ground truth.

    gaze-robot simulate --scenario NAME OUT_DIR [--seed N] [--duration S] [--gaze-noise-deg X] [--scene FILE]

The same seed and options give the same recording. ``docs/simulator.md`` describes the scenarios and the files.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys

SCENARIO_NAMES = ("gaze-intersection", "marker-selection", "pick-and-place", "natural-blinking", "blink-calibration")


def _positive(value: str) -> float:
    number = float(value)
    if not number > 0:
        raise argparse.ArgumentTypeError(f"must be > 0, got {value}")
    return number


def _non_negative(value: str) -> float:
    number = float(value)
    if not number >= 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {value}")
    return number


def _seed(value: str) -> int:
    number = int(value)
    if number < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {value}")
    return number


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("out_dir", metavar="OUT_DIR", help="new recording folder (must not exist or be empty)")
    parser.add_argument("--scenario", required=True, choices=SCENARIO_NAMES, help="what the simulated user does")
    parser.add_argument("--seed", type=_seed, default=0, help="random seed (default 0)")
    parser.add_argument("--duration", type=_positive, metavar="S",
                        help="cut the scenario to S seconds (natural-blinking: its length, default 1800)")
    parser.add_argument("--gaze-noise-deg", type=_non_negative, metavar="X",
                        help="RMS per-sample angular gaze noise in degrees (default 1.0)")
    parser.add_argument("--scene", metavar="FILE", help="scene file (default: the thesis scene)")
    parser.add_argument("--eye-resolution", type=int, choices=(192, 400), default=192,
                        help="eye camera frame size in pixels (default 192)")
    parser.add_argument("--world-fps", type=_positive, metavar="FPS",
                        help="world camera rate (default 30; natural-blinking 1)")
    parser.add_argument("--no-depth", action="store_true",
                        help="do not record the depth stream (natural-blinking never does)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from pupil_plugin.simulator.record import record_scenario
    from pupil_plugin.simulator.scenarios import build_scenario, default_gaze_noise

    noise = None
    if args.gaze_noise_deg is not None:
        noise = dataclasses.replace(default_gaze_noise(args.scenario), jitter_deg=args.gaze_noise_deg)
    try:
        scenario = build_scenario(args.scenario, seed=args.seed, duration_s=args.duration, gaze_noise=noise,
                                  scene_path=args.scene, eye_resolution=args.eye_resolution,
                                  world_fps=args.world_fps, record_depth=False if args.no_depth else None)
    except (ValueError, KeyError, OSError) as exc:
        print(f"gaze-robot simulate: cannot build scenario {args.scenario!r}: {exc}", file=sys.stderr)
        return 2
    total = round(scenario.duration_s, 1)
    bar_format = "{desc}: {percentage:3.0f}%|{bar}| {n:.1f}/{total:.1f} s simulated [{elapsed}<{remaining}]"
    with tqdm(total=total, desc=scenario.name, disable=args.quiet, file=sys.stderr, bar_format=bar_format) as bar:
        def progress(done_s: float, _total_s: float) -> None:
            bar.n = min(max(done_s, 0.0), total)  # set, not added up: no float drift past 100 %
            bar.refresh()

        try:
            result = record_scenario(scenario, args.out_dir, progress=progress)
        except (FileExistsError, ValueError, OSError) as exc:
            print(f"gaze-robot simulate: cannot write {args.out_dir}: {exc}", file=sys.stderr)
            return 2
    print(f"{result.rec_dir}: {scenario.name}, seed {scenario.seed}, {result.duration_s:.1f} s, "
          f"{result.eye_frames} eye frames, {result.world_frames} world frames, {len(scenario.commands)} commands, "
          f"{len(scenario.blinks)} blinks; generated in {result.elapsed_s:.1f} s "
          f"({result.realtime_factor:.2f}x real time)")
    return 0
