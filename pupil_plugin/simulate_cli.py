"""``gaze-robot simulate``: generate a simulated Pupil recording with ground truth.

    gaze-robot simulate --scenario NAME OUT_DIR [--seed N] [--duration S] [--gaze-noise-deg X] [--scene FILE]

The same seed and options give the same recording. ``docs/simulator.md`` describes the scenarios and the files.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import shutil
import sys
from pathlib import Path

SCENARIO_NAMES = ("gaze-intersection", "marker-selection", "pick-and-place", "natural-blinking", "blink-calibration")


#: Option bounds: what the simulator can render and record (Pupil records the seed as a signed 64-bit int).
DURATION_RANGE_S = (0.1, 86400.0)  # at least a dozen eye frames (120 Hz); at most a day
WORLD_FPS_RANGE = (0.5, 240.0)  # OpenCV's mp4 writer refuses far lower rates
MAX_GAZE_NOISE_DEG = 45.0
MAX_SEED = 2**63 - 1


def bounded_number(low: float, high: float):
    """An argparse type: a finite number in [low, high]."""
    def parse(value: str) -> float:
        try:
            number = float(value)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be a number, got {value!r}") from None
        if not (math.isfinite(number) and low <= number <= high):
            raise argparse.ArgumentTypeError(f"must be in [{low:g}, {high:g}], got {value}")
        return number
    return parse


def seed_number(value: str) -> int:
    try:
        number = int(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be an integer, got {value!r}") from None
    if not 0 <= number <= MAX_SEED:
        raise argparse.ArgumentTypeError(f"must be in [0, 2**63 - 1], got {value}")
    return number


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("out_dir", metavar="OUT_DIR", help="new recording folder (must not exist or be empty)")
    parser.add_argument("--scenario", required=True, choices=SCENARIO_NAMES, help="what the simulated user does")
    parser.add_argument("--seed", type=seed_number, default=0, help="random seed, 0 to 2**63 - 1 (default 0)")
    parser.add_argument("--duration", type=bounded_number(*DURATION_RANGE_S), metavar="S",
                        help="cut the scenario to S seconds, 0.1 to 86400 (natural-blinking: its length, "
                             "default 1800)")
    parser.add_argument("--gaze-noise-deg", type=bounded_number(0.0, MAX_GAZE_NOISE_DEG), metavar="X",
                        help="RMS per-sample angular gaze noise in degrees, 0 to 45 (default 1.0)")
    parser.add_argument("--scene", metavar="FILE", help="scene file (default: the thesis scene)")
    parser.add_argument("--eye-resolution", type=int, choices=(192, 400), default=192,
                        help="eye camera frame size in pixels (default 192)")
    parser.add_argument("--world-fps", type=bounded_number(*WORLD_FPS_RANGE), metavar="FPS",
                        help="world camera rate, 0.5 to 240 (default 30; natural-blinking 1)")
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

        out_dir = Path(args.out_dir)
        existed = out_dir.exists()
        # Only a folder that held nothing may be emptied again: the refusal of a used one comes late (when the
        # writer opens), after set-up steps that can fail too.
        was_empty = not existed or (out_dir.is_dir() and not any(out_dir.iterdir()))
        try:
            result = record_scenario(scenario, out_dir, progress=progress)
        except FileExistsError as exc:
            print(f"gaze-robot simulate: cannot write {out_dir}: {exc}", file=sys.stderr)
            return 2
        except (ValueError, OSError, RuntimeError) as exc:
            # A half-written recording would pass for a short one: take back what this command wrote.
            if was_empty:
                _remove_partial(out_dir, existed)
            print(f"gaze-robot simulate: cannot write {out_dir}: {exc}"
                  f"{' (nothing was kept)' if was_empty else ''}", file=sys.stderr)
            return 1
    print(f"{result.rec_dir}: {scenario.name}, seed {scenario.seed}, {result.duration_s:.1f} s, "
          f"{result.eye_frames} eye frames, {result.world_frames} world frames, {len(scenario.commands)} commands, "
          f"{len(scenario.blinks)} blinks; generated in {result.elapsed_s:.1f} s "
          f"({result.realtime_factor:.2f}x real time)")
    return 0


def _remove_partial(out_dir: Path, existed: bool) -> None:
    """Delete what a failed run wrote: the folder when this command created it, else its contents (the caller
    knows it was empty before)."""
    if not existed:
        shutil.rmtree(out_dir, ignore_errors=True)
        return
    for child in out_dir.iterdir():
        shutil.rmtree(child, ignore_errors=True) if child.is_dir() and not child.is_symlink() else child.unlink()
