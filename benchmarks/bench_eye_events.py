"""Eye-event accuracy on simulated eye video: blinks (ours vs Pupil's detector), false and missed commands.

The streams come from the simulator's own parts (``pupil_plugin.simulator``): blink kinematics and schedules
(``blinks``), the IR eye camera that renders every eye frame (``eye_camera``), and the gaze model with Pupil's 2D /
3D pupil and gaze datums, confidence dips and all (``gaze``). Every eye frame is rendered and goes through the real
path: ``openness_from_eye_frames`` (shade on the frame with Pupil's 2D centre) → ``EyeEventDetector``; gaze datums
go through ``gaze_sample_from_pupil``. Pupil's blink detector gets the same 2D datums, one batch per world frame
(30 Hz) as in Capture. Ground truth: the simulator's closure intervals (lid past half closure).

By default it runs the simulator's own scenarios (``pupil_plugin.simulator.scenarios.build_scenario``: their head
paths, fixations, blinks and gaze noise; the eye side simulated here with the recorder's own parts, minus the video
compression) — ``marker-selection`` (70 commanded double blinks), ``pick-and-place`` (2) and ``natural-blinking``
(30 minutes, no command: every command is a false command) — plus a stress stream of this benchmark's own,
``natural-long-fixations``: natural blinking while the gaze rests on table points for long, still fixations
(gamma, mean 2.5 s), the hard case for the gate.

    python -m benchmarks.bench_eye_events [--scenario NAME ...] [--long-fixation-minutes 10] [--seed 0]

With ``--recording DIR`` (repeatable) it reads simulated recordings instead (``gaze-robot simulate``): the eye video
through ``PupilRecording``, the recorded ``pupil`` and ``gaze`` datums, and the ground truth in
``ground_truth.msgpack``; ``--profile FILE`` uses a fitted blink profile (``gaze-robot calibrate-blinks``).

    python -m benchmarks.bench_eye_events --recording REC [--recording REC2] [--profile PROFILE]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import re
import sys
import time
from collections import Counter
from dataclasses import dataclass

import numpy as np

from pupil_plugin.core.blink_detector import Blink, score_intervals
from pupil_plugin.core.blink_profile import BlinkProfile, load_blink_profile
from pupil_plugin.core.command_gate import GateParams
from pupil_plugin.core.eye_events import (EyeEventDetector, gaze_sample_from_pupil, openness_from_eye_frames,
                                          pupil_sample_from_pupil)
from pupil_plugin.core.eye_openness import EyeOpenness, OpennessParams
from pupil_plugin.core.pupil_blink_baseline import PupilBlinkBaseline, merge_blink_events
from pupil_plugin.simulator.blinks import Blink as SimBlink, closure_at, closure_intervals, natural_blinks
from pupil_plugin.simulator.eye_camera import EyeCamera
from pupil_plugin.simulator.gaze import Fixation, GazeNoise, gaze_datums, gaze_trace, observe_pupil, pupil_datums
from pupil_plugin.simulator.head_motion import TABLE_CENTER_M, StaticHead, default_head_pose
from pupil_plugin.simulator.world_camera import d435

EYE_FPS = 120.0
WORLD_FPS = 30.0
_CHUNK_S = 60.0
_MATCH_TOLERANCE_S = 0.05  # overlap slack for P/R/F1, the same for both detectors


@dataclass(frozen=True)
class Scenario:
    name: str
    duration_s: float
    blinks: list[SimBlink]
    fixations: list[Fixation]
    commanded: list[tuple[SimBlink, SimBlink]]


def _table_point(rng: np.random.Generator) -> np.ndarray:
    return TABLE_CENTER_M + np.array([rng.uniform(-0.6, 0.6), rng.uniform(-0.3, 0.3), 0.0])


def natural_scenario(duration_s: float, rng: np.random.Generator, *, mean_fixation_s: float,
                     name: str = "natural") -> Scenario:
    """Natural blinking only, the gaze on random table points with gamma-distributed fixation lengths."""
    fixations, t = [], 0.0
    while t < duration_s:
        length = max(0.08, rng.gamma(3.0, mean_fixation_s / 3.0))
        fixations.append(Fixation(t, t + length, _table_point(rng), f"p{len(fixations)}"))
        t += length
    return Scenario(name, duration_s, natural_blinks(0.5, duration_s - 0.5, rng=rng), fixations, [])


def _batches(items, t0: float, t1: float):
    """Split time-sorted items into world-frame batches between t0 and t1."""
    times = np.array([item.t_pupil_s for item in items])
    edges = np.arange(t0, t1 + 1.0 / WORLD_FPS, 1.0 / WORLD_FPS)
    cuts = np.searchsorted(times, edges)
    return [items[a:b] for a, b in zip(cuts[:-1], cuts[1:])]


def score_streams(name: str, duration_s: float, openness, gaze, pupil, truth_blinks, commanded_onsets, *,
                  profile: BlinkProfile = BlinkProfile(), eye_frames: int = 0, seconds_to_run: float = 0.0) -> dict:
    """Run ours (gated and ungated) and Pupil's detector on the streams, one batch per world frame; score them.

    Parameters
    ----------
    openness, gaze, pupil : time-sorted OpennessSample / GazeSample / PupilSample lists
    truth_blinks : (N, 2) closure intervals (half-closed, half-open) of every true blink
    commanded_onsets : half-closed times of the first blink of each commanded double blink (empty: no command)
    """
    t0 = min(x[0].t_pupil_s for x in (openness, gaze, pupil) if x)
    t1 = max(x[-1].t_pupil_s for x in (openness, gaze, pupil) if x) + 1.0
    gated = EyeEventDetector(profile)
    ungated = EyeEventDetector(dataclasses.replace(profile, gate=GateParams(enabled=False)))
    baseline = PupilBlinkBaseline()
    our_blinks, baseline_events, decisions, ungated_commands = [], [], [], []
    for o_batch, g_batch, p_batch in zip(_batches(openness, t0, t1), _batches(gaze, t0, t1), _batches(pupil, t0, t1)):
        out = gated.update(o_batch, g_batch)
        our_blinks += [(e.onset_s, e.offset_s) for e in out.blink_events if isinstance(e, Blink)]
        decisions += out.decisions
        ungated_commands += ungated.update(o_batch, g_batch).commands
        baseline_events += baseline.update(p_batch)
    ours = score_intervals(our_blinks, truth_blinks, tolerance_s=_MATCH_TOLERANCE_S)
    pupil_style = score_intervals(merge_blink_events(baseline_events), truth_blinks, tolerance_s=_MATCH_TOLERANCE_S)
    tolerance_s = 1.0 / EYE_FPS + 0.010
    errors = np.abs(np.concatenate([ours.onset_errors_s, ours.offset_errors_s]))
    accepted = [d for d in decisions if d.accepted]
    result = {
        "scenario": name, "duration_min": duration_s / 60.0, "eye_frames": eye_frames,
        "seconds_to_run": seconds_to_run, "true_blinks": len(truth_blinks),
        "blinks_ours": ours.summary(), "blinks_pupil_baseline": pupil_style.summary(),
        "timing_tolerance_ms": tolerance_s * 1e3,
        "ours_onset_offset_within_tolerance": float(np.mean(errors <= tolerance_s)) if errors.size else float("nan"),
        "double_blinks_gated_detector": len(decisions),
        "commands_gated": len(accepted), "commands_ungated": len(ungated_commands),
        "refusals": dict(Counter(_reason_kind(d.reason) for d in decisions if not d.accepted).most_common(8)),
        "target_shift_of_decisions": _quantiles([d.target_shift for d in decisions]),
        "closure_ms_of_double_blinks": _quantiles([1e3 * min(d.double_blink.first.duration_s,
                                                             d.double_blink.second.duration_s) for d in decisions]),
    }
    if len(commanded_onsets):
        starts = np.asarray(commanded_onsets, dtype=np.float64)

        def hits(commands) -> list[bool]:
            return [any(abs(d.double_blink.first.onset_s - t) < 0.1 for d in commands) for t in starts]

        false = [d for d in accepted if np.min(np.abs(starts - d.double_blink.first.onset_s)) >= 0.1]
        result.update(commanded=len(starts), command_recall_gated=float(np.mean(hits(accepted))),
                      command_recall_ungated=float(np.mean(hits(ungated_commands))), false_commands_gated=len(false),
                      missed=[_miss_reason(t, decisions) for t, hit in zip(starts, hits(accepted)) if not hit])
    else:
        per_30 = 30.0 / (duration_s / 60.0)
        result.update(false_commands_gated_per_30min=len(accepted) * per_30,
                      false_commands_ungated_per_30min=len(ungated_commands) * per_30)
    return result


def _quantiles(values) -> dict:
    v = np.asarray([x for x in values if np.isfinite(x)], dtype=np.float64)
    if v.size == 0:
        return {}
    return {f"p{q}": float(np.percentile(v, q)) for q in (0, 5, 50, 95, 100)}


def _miss_reason(t_first_onset: float, decisions) -> str:
    for d in decisions:
        if abs(d.double_blink.first.onset_s - t_first_onset) < 0.1:
            return f"{t_first_onset:.2f} s: {d.reason}"
    return f"{t_first_onset:.2f} s: no double blink detected"


def simulate_and_score(name: str, *, t_start_s: float, duration_s: float, head, fixations, blinks, commanded_onsets,
                       noise: GazeNoise, seed: int, eye_id: int = 0, fps: float = EYE_FPS,
                       resolution: int = 192) -> dict:
    """Simulate the eye side chunk by chunk (every eye frame rendered, as the recorder does) and score it."""
    rng = np.random.default_rng(seed)
    camera = EyeCamera(eye_id, resolution=resolution, seed=seed)
    world = d435().color
    meter = EyeOpenness(OpennessParams(), eye_id=eye_id)  # one meter across chunks: the stream is continuous
    openness, gaze, pupil = [], [], []
    frames_done, started = 0, time.perf_counter()
    for c0 in np.arange(t_start_s, t_start_s + duration_s, _CHUNK_S):
        c1 = min(c0 + _CHUNK_S, t_start_s + duration_s)
        t = np.arange(np.ceil(c0 * fps), np.ceil(c1 * fps)) / fps
        trace = gaze_trace(t, head.T_world_camera(t), fixations, eye_center_camera_m=camera.eye_center_camera_m,
                           noise=noise, rng=rng)
        closure = closure_at(t, blinks)
        observed = observe_pupil(camera, trace, closure, noise=noise, rng=rng)
        datums_2d, datums_3d = pupil_datums(camera, observed, t)
        frames = ((t[i], camera.render(observed.projection, closure, i, noise_index=frames_done + i))
                  for i in range(len(t)))
        openness += [s for s in openness_from_eye_frames(frames, datums_2d, eye_id=eye_id, meter=meter) if s]
        gaze += [g for g in map(gaze_sample_from_pupil, gaze_datums(camera, datums_3d, world)) if g]
        pupil += [p for p in map(pupil_sample_from_pupil, datums_2d) if p]
        frames_done += len(t)
    return score_streams(name, duration_s, openness, gaze, pupil, closure_intervals(blinks), commanded_onsets,
                         eye_frames=frames_done, seconds_to_run=time.perf_counter() - started)


def run_scenario(scenario: Scenario, *, seed: int, noise: GazeNoise = GazeNoise()) -> dict:
    """One of this benchmark's own scenarios (a still head 2 m from the table)."""
    return simulate_and_score(scenario.name, t_start_s=0.0, duration_s=scenario.duration_s,
                              head=StaticHead(default_head_pose(2.0)), fixations=scenario.fixations,
                              blinks=scenario.blinks, commanded_onsets=[p[0].t_half_closed_s for p in scenario.commanded],
                              noise=noise, seed=seed)


def run_simulator_scenario(name: str, *, seed: int = 0, duration_s: float | None = None) -> dict:
    """One of the simulator's named scenarios (``build_scenario``: its head path, fixations, blinks, gaze noise)."""
    from pupil_plugin.simulator.scenarios import build_scenario

    s = build_scenario(name, seed=seed, duration_s=duration_s)
    onsets = [c.blinks[0].t_half_closed_s for c in s.commands if c.action == "double_blink"]
    return simulate_and_score(f"{name} (simulator scenario, seed {seed})", t_start_s=s.t_start_s,
                              duration_s=s.duration_s, head=s.head, fixations=s.fixations, blinks=s.blinks,
                              commanded_onsets=onsets, noise=s.gaze_noise, seed=seed + 1000, eye_id=s.eye_id,
                              fps=s.eye_fps, resolution=s.eye_resolution)


def evaluate_recording(rec_dir, *, profile: BlinkProfile = BlinkProfile(), quiet: bool = True) -> dict:
    """Score a simulated recording (eye video + recorded datums) against its ``ground_truth.msgpack``."""
    from tqdm import tqdm

    from pupil_plugin.recording import PupilRecording
    from pupil_plugin.simulator.ground_truth import read_ground_truth

    started = time.perf_counter()
    recording = PupilRecording(rec_dir)
    truth = read_ground_truth(recording.path)
    eye_id = int(truth["eye"]["eye_id"])
    reader = recording.pldata("pupil")
    prefix = f"pupil.{eye_id}."
    datums_2d = [reader[i] for i, topic in enumerate(reader.topics) if topic.startswith(prefix) and "2d" in topic]
    pupil = [p for p in map(pupil_sample_from_pupil, datums_2d) if p]
    gaze_reader = recording.pldata("gaze")
    gaze = sorted((g for g in map(gaze_sample_from_pupil, gaze_reader) if g), key=lambda g: g.t_pupil_s)
    video = recording.video(f"eye{eye_id}")
    frames = ((t, image) for _, t, image in tqdm(video.frames(), total=len(video), disable=quiet, unit="frame"))
    openness = [s for s in openness_from_eye_frames(frames, datums_2d, eye_id=eye_id, params=profile.openness) if s]
    blinks = np.array([(b["t_half_closed_s"], b["t_half_open_s"]) for b in truth["blinks"]]).reshape(-1, 2)
    # Commanded double blinks by their ground-truth kind: blink-calibration cues them without a command.
    firsts: dict[int, float] = {}
    for b in truth["blinks"]:
        if b["kind"] == "commanded_double":
            firsts[b["group"]] = min(firsts.get(b["group"], np.inf), b["t_half_closed_s"])
    onsets = sorted(firsts.values())
    scenario = truth["scenario"]
    return score_streams(f"{scenario['name']} (recording {recording.path.name})", float(scenario["duration_s"]),
                         openness, gaze, pupil, blinks, onsets, profile=profile, eye_frames=len(video),
                         seconds_to_run=time.perf_counter() - started)


def _reason_kind(reason: str) -> str:
    """Group refusal reasons by their wording: numbers become ``#``, the parenthesised detail is dropped."""
    return re.sub(r"\d+(\.\d+)?", "#", reason.split(" (")[0])


def _print(result: dict) -> None:
    print(f"\n== {result['scenario']}: {result['duration_min']:.1f} min, {result['eye_frames']} eye frames "
          f"({result['seconds_to_run']:.0f} s to run), {result['true_blinks']} true blinks")
    print(f"  {'blinks':<22}{'precision':>10}{'recall':>8}{'F1':>7}{'onset |err| med/p95/max ms':>30}"
          f"{'offset |err| med/p95/max ms':>30}")
    for label, key in (("ours (shade)", "blinks_ours"), ("Pupil baseline", "blinks_pupil_baseline")):
        s = result[key]
        print(f"  {label:<22}{s['precision']:>10.3f}{s['recall']:>8.3f}{s['f1']:>7.3f}"
              f"{s['onset_abs_error_ms_median']:>12.1f}/{s['onset_abs_error_ms_p95']:.1f}/{s['onset_abs_error_ms_max']:.1f}"
              f"{s['offset_abs_error_ms_median']:>16.1f}/{s['offset_abs_error_ms_p95']:.1f}/"
              f"{s['offset_abs_error_ms_max']:.1f}")
    print(f"  ours: onset/offset within one eye frame + 10 ms ({result['timing_tolerance_ms']:.1f} ms): "
          f"{result['ours_onset_offset_within_tolerance']:.1%}")
    if "commanded" in result:
        print(f"  commanded double blinks: {result['commanded']}; recall gated {result['command_recall_gated']:.3f}, "
              f"ungated {result['command_recall_ungated']:.3f}; false commands gated {result['false_commands_gated']}")
        for miss in result["missed"]:
            print(f"    missed {miss}")
    else:
        print(f"  false commands per 30 min: gated {result['false_commands_gated_per_30min']:.1f}, "
              f"ungated {result['false_commands_ungated_per_30min']:.1f}")
    print(f"  refusals by the gate: {result['refusals']}")


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(prog="bench_eye_events", description=__doc__.split("\n")[0])
    parser.add_argument("--scenario", action="append", default=[], metavar="NAME",
                        help="the simulator's scenario(s) to run (default: marker-selection, pick-and-place, "
                             "natural-blinking)")
    parser.add_argument("--long-fixation-minutes", type=float, default=10.0,
                        help="length of the natural-long-fixations stress stream (0: skip)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--recording", action="append", default=[], metavar="DIR",
                        help="score this simulated recording instead (repeatable)")
    parser.add_argument("--profile", metavar="FILE", help="blink profile for --recording (default: thesis defaults)")
    args = parser.parse_args(argv)
    results = []
    if args.recording:
        profile = load_blink_profile(args.profile) if args.profile else BlinkProfile()
        for rec_dir in args.recording:
            results.append(evaluate_recording(rec_dir, profile=profile))
            _print(results[-1])
        return {"eye_events": results}
    for name in args.scenario or ["marker-selection", "pick-and-place", "natural-blinking"]:
        results.append(run_simulator_scenario(name, seed=args.seed))
        _print(results[-1])
    if args.long_fixation_minutes > 0 and not args.scenario:
        stress = natural_scenario(args.long_fixation_minutes * 60.0, np.random.default_rng(args.seed),
                                  mean_fixation_s=2.5, name="natural-long-fixations")
        results.append(run_scenario(stress, seed=args.seed + 1))
        _print(results[-1])
    return {"eye_events": results}


if __name__ == "__main__":
    json.dump(main(sys.argv[1:]), sys.stdout, indent=2)
    print()
