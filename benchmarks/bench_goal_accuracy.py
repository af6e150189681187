"""Goal accuracy on the simulator — issue 6's "Done when", with the thesis's numbers beside ours.

Each scenario is simulated with fixed seeds (thesis Table 1 depth noise and bias, the simulator's gaze noise:
1° RMS white jitter + 0.5° RMS slow drift, marker selection adding a 0.5° bias per calibration round), replayed
through the one pipeline as ``gaze-robot replay`` runs it, and scored against the recording's ground truth:

1. **Gaze intersection** (thesis §5.1 Table 7, §6.1), mode ``gaze_intersection``, at the scenario's §6.1 locations
   (the slanted board, the table at marker #7, the side wall) and at the §5.1 ones (#3 there is the back wall,
   normal (0, −1, 0): the degenerate case of Eq. 5.4). Per location, over the seeds: the goal's position error and
   tool-z angle error (the goal is 0.15 m out along the normal), the surface point's error (the goal moved back
   along its normal, what Table 7 measures) and **the gaze-limited error**: where the mean *reported* gaze ray of the
   samples in the stability window meets the target's true surface. That last number is what a perfect pipeline
   would get from this gaze; the difference to it is the pipeline's own error. Baseline in the same run: the same
   recordings through the thesis's intersection (a fixed cylinder, Eq. 5.1, of 4 cm: the thesis gives no radius;
   the PCA normal; the rest of the pipeline ours).
2. **Marker selection** (§5.2 Figure 30): 14 table markers × 5 calibrations = 70 attempts, mode ``closest_marker``:
   correct / wrong marker / none (with the refusal), thesis 74.3 %. The calibration bias sets how far the mean gaze
   of one look lands from the marker (``--calibration-bias-deg``; Pupil's own reported accuracy, thesis §2, is
   0.84° mean). Each decision's stable gaze point is rebuilt from the replay's per-frame gaze points with the
   pipeline's own stability window (checked against the pipeline's outcome), and the misses are scored again with
   the product's selection rule on 25 cm boxes, a what-if that changes nothing in the product.
3. **Pick-and-place** (§6.2): the box goal and marker #7's goal against the ground truth and against the thesis's
   (0.3, −0.35, 0.21) tool z (1, 0, 0) and (0, −0.6, 0.2) tool z (0, 0, −1).

For every scenario, how many commanded double blinks the pipeline answered (a goal or a refusal by the decision)
and how many it did not see as commands.

Colour is rendered at 848×480 by default (``--size``), not 1280×720: the depth is the sensor's own 848×480 grid,
aligned to colour, so the intersection gets the same depth samples at either colour size (the D435 depth's focal
length, 423 px, is below the colour's at 848×480, 611 px); only marker detection sees fewer pixels, and the headset
pose error it leads to is printed (sub-millimetre on the simulator). 1280×720 runs slower than real time here.

Run: ``python -m benchmarks.bench_goal_accuracy [--quick] [--seeds N] [--size 848x480] [--keep DIR] [--white-gaze]
[--calibration-bias-deg X] [--only intersection selection pick-and-place]``.
Full: 5 seeds of each gaze-intersection location set, the 70 attempts, pick-and-place: about 12 min on the shared
machine (``--keep DIR`` keeps the recordings and reuses them on the next run). ``--quick``: one seed per location set,
the first calibration round (14 attempts), about 3 min (a cut scenario draws other gaze noise than the whole one, so
its attempts are not the first 14 of the full run). ``--white-gaze``: 1° white gaze jitter only.
``--calibration-bias-deg X``: marker selection's per-calibration bias (RMS angle; default the scenario's 0.5°);
the same seed draws the same jitter, drift and bias directions, only the bias scales. ``--only``: run only the
named sections (marker selection alone: about 4 min, under a minute with a kept recording).
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import re
import tempfile
import time
from pathlib import Path

import numpy as np

from pupil_plugin.core.marker_targets import select_target, target_boxes
from pupil_plugin.core.stability_window import StabilityParams, StabilityWindow
from pupil_plugin.replay import FrameTrack, run_replay
from pupil_plugin.replay_config import ReplayConfig
from pupil_plugin.report import GOAL_MATCH_WINDOW_S, goal_accuracy, headset_accuracy
from pupil_plugin.simulator.ground_truth import read_ground_truth
from pupil_plugin.simulator.record import record_scenario
from pupil_plugin.simulator.gaze import GazeNoise
from pupil_plugin.simulator.scenarios import build_scenario, default_gaze_noise
from pupil_plugin.simulator.scene import default_scene_path
from shared.geometry import matrix_from_quat

#: Thesis Table 7 (§5.1): expected and observed position (m) and plane normal at locations #1-#3.
TABLE_7 = {
    1: {"expected_m": (-0.584, -0.3, 0.144), "result_m": (-0.566, -0.346, 0.145),
        "expected_normal": (0.584, 0.0, 0.812), "result_normal": (0.506, 0.019, 0.862)},
    2: {"expected_m": (0.0, -0.6, 0.0), "result_m": (0.026, -0.609, 0.031),
        "expected_normal": (0.0, 0.0, 1.0), "result_normal": (-0.018, -0.020, 0.998)},
    3: {"expected_m": (0.35, 0.0, 0.3), "result_m": (0.44, 0.023, 0.287),
        "expected_normal": (0.0, -1.0, 0.0), "result_normal": (-0.026, -0.998, -0.058)},
}
#: Thesis §6.2: the pick-and-place goals (position m, tool z).
SECTION_6_2 = {"group:box": ((0.3, -0.35, 0.21), (1.0, 0.0, 0.0)), "marker:7": ((0.0, -0.6, 0.2), (0.0, 0.0, -1.0))}
THESIS_SELECTION_RATE = 52 / 70  # §5.2: 52 of 70 accepted, 74.3 %
#: Issue 6's targets.
TARGETS = {"position_m": 0.025, "normal_deg": 3.0, "selection_rate": 0.95, "goal_position_m": 0.01, "goal_deg": 2.0}
_REFUSED_BY_GATE = "double blink not a command"
#: The what-if box edge for the misses: the table markers are 35 × 30 cm apart, so 25 cm boxes still do not overlap.
WHAT_IF_BOX_M = 0.25
SECTIONS = ("intersection", "selection", "pick-and-place")


def _angle_deg(a, b) -> float:
    a, b = np.asarray(a, float), np.asarray(b, float)
    return math.degrees(math.acos(float(np.clip(a @ b / (np.linalg.norm(a) * np.linalg.norm(b)), -1.0, 1.0))))


def thesis_table_7() -> dict[int, dict]:
    """Per location of Table 7: the thesis's position error (m) and normal angle error (deg)."""
    return {k: {"position_error_m": float(np.linalg.norm(np.subtract(v["result_m"], v["expected_m"]))),
                "normal_error_deg": _angle_deg(v["result_normal"], v["expected_normal"])} for k, v in TABLE_7.items()}


# --- recordings ---------------------------------------------------------------------------------------------------


def section_5_1_scene(folder: Path) -> Path:
    """The thesis scene with the §6.1 locations left out, so that ``gaze-intersection`` uses the §5.1 ones."""
    source = Path(default_scene_path())
    blocks = re.split(r"(?m)^(?=\[\[)", source.read_text())
    kept = [b for b in blocks if not (b.startswith("[[location]]") and re.search(r'name = "gaze_6_1_', b))]
    workspace = re.search(r'(?m)^workspace = "([^"]+)"', blocks[0]).group(1)
    absolute = (source.parent / workspace).as_posix()
    text = "".join(kept).replace(f'workspace = "{workspace}"', f'workspace = "{absolute}"')
    path = folder / "scene_section_5_1.toml"
    path.write_text(text)
    return path


def white_gaze_noise(name: str) -> GazeNoise:
    """The scenario's gaze noise reduced to its 1° RMS white jitter: no drift, no calibration bias."""
    return dataclasses.replace(default_gaze_noise(name), jitter_deg=1.0, drift_deg=0.0, calibration_bias_deg=0.0)


def gaze_noise_for(name: str, *, white_gaze: bool = False, calibration_bias_deg: float | None = None) -> GazeNoise:
    """The scenario's gaze noise: its default, white jitter only, or its default with another calibration bias."""
    if white_gaze:
        return white_gaze_noise(name)
    noise = default_gaze_noise(name)
    if calibration_bias_deg is None:
        return noise
    return dataclasses.replace(noise, calibration_bias_deg=float(calibration_bias_deg))


def simulate(folder: Path, name: str, seed: int, *, size: tuple[int, int], duration_s: float | None = None,
             scene_path: Path | None = None, tag: str = "", white_gaze: bool = False,
             calibration_bias_deg: float | None = None) -> Path:
    """Simulate a scenario into ``folder`` (reused if that recording is already there)."""
    noise = gaze_noise_for(name, white_gaze=white_gaze, calibration_bias_deg=calibration_bias_deg)
    bias = noise.calibration_bias_deg
    bias_tag = "" if white_gaze or bias == default_gaze_noise(name).calibration_bias_deg else f"-bias{bias:g}"
    rec = folder / (f"{name}{tag}-seed{seed}-{size[0]}x{size[1]}" + (f"-{duration_s:g}s" if duration_s else "")
                    + ("-white" if white_gaze else "") + bias_tag)
    if (rec / "ground_truth.msgpack").is_file():
        return rec
    scenario = build_scenario(name, seed=seed, world_size=size, duration_s=duration_s, scene_path=scene_path,
                              gaze_noise=noise)
    started = time.perf_counter()
    record_scenario(scenario, rec)
    print(f"  simulated {rec.name} ({scenario.duration_s:.0f} s) in {time.perf_counter() - started:.0f} s", flush=True)
    return rec


def replay(rec: Path, config: ReplayConfig, label: str = ""):
    started = time.perf_counter()
    result = run_replay(rec, config)
    print(f"  replayed {rec.name}{label} in {time.perf_counter() - started:.0f} s", flush=True)
    return result


def thesis_method_config() -> ReplayConfig:
    """Our pipeline with the thesis's intersection: a fixed-radius cylinder (Eq. 5.1) and the PCA plane normal."""
    config = ReplayConfig.defaults(mode="gaze_intersection")
    intersection = dataclasses.replace(config.pipeline.intersection, mode="cylinder", normal_fit="pca")
    return dataclasses.replace(config, pipeline=dataclasses.replace(config.pipeline, intersection=intersection))


# --- scoring ------------------------------------------------------------------------------------------------------


def command_outcomes(result, truth: dict) -> list[dict]:
    """Per commanded double blink: ``goal`` (its target), ``refused`` (the decision's reason), ``gate`` (the gate did
    not take it as a command) or ``missed`` (no decision at all), from what the pipeline produced near it."""
    lo, hi = GOAL_MATCH_WINDOW_S
    goals = [(result.goal_t_pupil_s(g), g) for g in result.goals]
    out = []
    for command in truth["commands"]:
        t = float(command["t_command_s"])
        near_goals = [g for tg, g in goals if lo <= tg - t <= hi]
        near_refusals = [r for r in result.refusals if lo <= r.t_pupil_s - t <= hi]
        decided = [r for r in near_refusals if not r.reason.startswith(_REFUSED_BY_GATE)]
        if near_goals:
            goal = near_goals[0]
            out.append({"outcome": "goal", "target": goal.target_id, "t_pupil_s": result.goal_t_pupil_s(goal)})
        elif decided:
            out.append({"outcome": "refused", "reason": decided[0].reason, "t_pupil_s": decided[0].t_pupil_s})
        elif near_refusals:
            out.append({"outcome": "gate", "reason": near_refusals[0].reason, "t_pupil_s": near_refusals[0].t_pupil_s})
        else:
            out.append({"outcome": "missed", "t_pupil_s": t})
    return out


def detection_counts(result, truth: dict) -> dict:
    outcomes = command_outcomes(result, truth)
    counts = {k: sum(o["outcome"] == k for o in outcomes) for k in ("goal", "refused", "gate", "missed")}
    return {"commanded": len(outcomes), "detected": counts["goal"] + counts["refused"], **counts}


def gaze_limited_point(truth: dict, t_goal_s: float, window_s: float, target_m, normal) -> np.ndarray:
    """Where the mean reported gaze ray of the window's open-eye samples meets the target's true plane (world)."""
    gaze = truth["gaze"]
    t = np.asarray(gaze["t_pupil_s"])
    closure = np.asarray(truth["eye"]["closure"])
    use = (t > t_goal_s - window_s) & (t <= t_goal_s) & (closure < 0.2)
    T = np.asarray(gaze["T_world_camera"])[use]
    eye = np.asarray(truth["eye"]["eye_center_camera_m"])
    origin = (np.einsum("nij,j->ni", T[:, :3, :3], eye) + T[:, :3, 3]).mean(axis=0)
    direction = np.einsum("nij,nj->ni", T[:, :3, :3], np.asarray(gaze["reported_normal_camera"])[use]).mean(axis=0)
    normal = np.asarray(normal, float)
    return origin + direction * (normal @ (np.asarray(target_m, float) - origin)) / (normal @ direction)


def score_gaze_intersection(result, truth: dict, config: ReplayConfig) -> list[dict]:
    """One row per command: goal and surface-point errors, normal error, the gaze-limited error."""
    offset = config.pipeline.decision.offset_m
    window = config.pipeline.stability.window_s
    goals = {g.sequence: g for g in result.goals}
    rows = []
    for command, row in zip(truth["commands"], goal_accuracy(result, truth)["rows"]):
        fixation = truth["fixations"][command["fixation_index"]]
        target, normal = np.asarray(fixation["target_world_m"]), np.asarray(fixation["target_normal_world"])
        out = {"location": command["target_id"], "goal": row["goal_sequence"] is not None,
               "goal_position_error_m": row["position_error_m"], "tool_z_error_deg": row["tool_z_error_deg"],
               "orientation_error_deg": row["orientation_error_deg"], "point_error_m": math.nan,
               "normal_error_deg": math.nan, "gaze_limited_error_m": math.nan, "beyond_gaze_m": math.nan}
        if out["goal"]:
            goal = goals[row["goal_sequence"]]
            measured_normal = -matrix_from_quat(goal.orientation_wxyz)[:, 2]
            point = np.asarray(goal.position_m) - offset * measured_normal
            floor = gaze_limited_point(truth, result.goal_t_pupil_s(goal), window, target, normal)
            out.update(point_error_m=float(np.linalg.norm(point - target)),
                       normal_error_deg=_angle_deg(measured_normal, normal),
                       gaze_limited_error_m=float(np.linalg.norm(floor - target)),
                       beyond_gaze_m=float(np.linalg.norm(point - floor)))
        rows.append(out)
    return rows


def summarise_locations(rows: list[dict]) -> list[dict]:
    """Per location (in command order), over the seeds: median and max of each error."""
    names = list(dict.fromkeys(r["location"] for r in rows))
    keys = ("goal_position_error_m", "tool_z_error_deg", "orientation_error_deg", "point_error_m", "normal_error_deg",
            "gaze_limited_error_m", "beyond_gaze_m")
    table_7 = thesis_table_7()
    summary = []
    for number, name in enumerate(names, start=1):
        mine = [r for r in rows if r["location"] == name]
        entry = {"location": name, "number": number, "runs": len(mine), "goals": sum(r["goal"] for r in mine)}
        for key in keys:
            v = np.array([r[key] for r in mine], dtype=np.float64)
            v = v[np.isfinite(v)]
            entry[key] = {"median": float(np.median(v)) if v.size else math.nan,
                          "max": float(np.max(v)) if v.size else math.nan}
        entry["thesis"] = table_7.get(number)
        entry["meets_target"] = bool(entry["goals"] == entry["runs"]
                                     and entry["goal_position_error_m"]["median"] <= TARGETS["position_m"]
                                     and entry["tool_z_error_deg"]["median"] <= TARGETS["normal_deg"])
        summary.append(entry)
    return summary


def stable_point_at(frames: FrameTrack, t_pupil_s: float, params: StabilityParams):
    """The stability window's estimate at ``t_pupil_s``, rebuilt from the replay's per-frame gaze points.

    The pipeline stamps each sample with its gaze ray's time, a few ms before the frame time kept here, so a sample
    at either end of the window may differ; :func:`score_marker_selection` counts how often the rebuilt point gives
    the pipeline's own outcome.
    """
    window = StabilityWindow(params)
    t = frames.t_pupil_s
    use = (t >= t_pupil_s - params.window_s) & (t <= t_pupil_s) & np.all(np.isfinite(frames.gaze_point_world_m), 1)
    for ti, point, normal in zip(t[use], frames.gaze_point_world_m[use], frames.gaze_normal_world[use]):
        window.add(float(ti), point, normal)
    return window.estimate(t_pupil_s)


def _outcome_of(selection) -> str | None:
    """The selected target id, or None when the point is in no box."""
    return selection.target.target_id if selection else None


def score_marker_selection(result, truth: dict, config: ReplayConfig, *, what_if_box_m: float = WHAT_IF_BOX_M) -> dict:
    """Correct / wrong / none per attempt; ``gaze_limited_in_box``: how many attempts the mean reported gaze of the
    stability window put inside the right marker's box (what a perfect pipeline could select with this gaze).

    Each decision's stable gaze point is rebuilt (:func:`stable_point_at`) and put through the product's selection
    rule twice: with the workspace's boxes (``rebuilt_agrees``: it gives the pipeline's own outcome) and with every
    static box ``what_if_box_m`` wide (``correct_with_what_if_box``). Group boxes are left out: their poses are not in
    the replay's output.
    """
    boxes = {f"marker:{m.id}": m for m in config.pipeline.workspace.static_markers}
    product_boxes = target_boxes(config.pipeline.workspace)
    what_if_boxes = [dataclasses.replace(b, size_m=np.full(3, float(what_if_box_m))) for b in product_boxes]
    window = config.pipeline.stability.window_s
    attempts = []
    for command, outcome in zip(truth["commands"], command_outcomes(result, truth)):
        expected = command["expected_goal"]["target_id"]
        if outcome["outcome"] == "goal":
            verdict = "correct" if outcome["target"] == expected else "wrong"
        else:
            verdict = "none"
        fixation = truth["fixations"][command["fixation_index"]]
        marker = boxes[expected]
        floor = gaze_limited_point(truth, outcome["t_pupil_s"], window, fixation["target_world_m"],
                                   fixation["target_normal_world"])
        offset = floor - marker.center_world_m
        attempt = {"expected": expected, "verdict": verdict, "selected": outcome.get("target"),
                   "reason": outcome.get("reason", "" if verdict != "none" else "no decision"),
                   "gaze_limited_offset_m": offset.tolist(),
                   "gaze_limited_in_box": bool(np.all(np.abs(offset) <= np.asarray(marker.box_size_m) / 2)),
                   "gaze_limited_in_what_if_box": bool(np.all(np.abs(offset) <= what_if_box_m / 2)),
                   "stable_offset_m": None, "rebuilt_agrees": False, "correct_with_what_if_box": False}
        # Only a goal or a box refusal was decided by the stable point's place; a refusal for another reason (no
        # fixation, a stale pose) came before the box check, and "not stable" the rebuilt window has to repeat.
        reason = outcome.get("reason", "")
        by_point = outcome["outcome"] == "goal" or (outcome["outcome"] == "refused" and "no target box" in reason)
        not_stable = outcome["outcome"] == "refused" and reason.startswith("gaze point not stable")
        stable = stable_point_at(result.frames, outcome["t_pupil_s"], config.pipeline.stability) \
            if by_point or not_stable else None
        if stable:
            product = _outcome_of(select_target(stable.point_m, product_boxes))
            attempt.update(stable_offset_m=(stable.point_m - marker.center_world_m).tolist(),
                           rebuilt_agrees=bool(by_point and product == outcome.get("target")),
                           correct_with_what_if_box=bool(by_point and _outcome_of(
                               select_target(stable.point_m, what_if_boxes)) == expected))
        elif not_stable:
            attempt["rebuilt_agrees"] = True  # the rebuilt window is not stable either
        attempts.append(attempt)
    counts = {k: sum(a["verdict"] == k for a in attempts) for k in ("correct", "wrong", "none")}
    rate = counts["correct"] / len(attempts) if attempts else math.nan
    misses = [a for a in attempts if a["verdict"] != "correct"]
    return {"attempts": len(attempts), **counts, "rate": rate, "thesis_rate": THESIS_SELECTION_RATE,
            "gaze_limited_in_box": sum(a["gaze_limited_in_box"] for a in attempts),
            "meets_target": bool(rate >= TARGETS["selection_rate"] and counts["wrong"] == 0),
            "rebuilt_agrees": sum(a["rebuilt_agrees"] for a in attempts),
            "what_if_box_m": float(what_if_box_m),
            "misses_correct_with_what_if_box": sum(a["correct_with_what_if_box"] for a in misses),
            "misses_gaze_limited_in_what_if_box": sum(a["gaze_limited_in_what_if_box"] for a in misses),
            "misses": misses}


def score_pick_and_place(result, truth: dict) -> list[dict]:
    goals = {g.sequence: g for g in result.goals}
    rows = []
    for row in goal_accuracy(result, truth)["rows"]:
        expected = row["expected_target"]
        out = {"expected": expected, "target": row["target"], "position_error_m": row["position_error_m"],
               "tool_z_error_deg": row["tool_z_error_deg"], "orientation_error_deg": row["orientation_error_deg"],
               "vs_thesis_position_m": math.nan, "vs_thesis_tool_z_deg": math.nan}
        if row["goal_sequence"] is not None and expected in SECTION_6_2:
            goal = goals[row["goal_sequence"]]
            position, tool_z = SECTION_6_2[expected]
            out.update(vs_thesis_position_m=float(np.linalg.norm(np.subtract(goal.position_m, position))),
                       vs_thesis_tool_z_deg=_angle_deg(matrix_from_quat(goal.orientation_wxyz)[:, 2], tool_z))
        out["meets_target"] = bool(row["target_correct"] and out["position_error_m"] <= TARGETS["goal_position_m"]
                                   and out["tool_z_error_deg"] <= TARGETS["goal_deg"])
        rows.append(out)
    return rows


# --- printing -----------------------------------------------------------------------------------------------------


def _pair(stats: dict, scale: float, unit: str) -> str:
    """``median / max`` of a summary entry."""
    m, x = stats["median"] * scale, stats["max"] * scale
    return "—" if not np.isfinite(m) else f"{m:.1f} / {x:.1f}{unit}" if unit == " cm" else f"{m:.2f} / {x:.2f}{unit}"


def print_locations(title: str, summary: list[dict]) -> None:
    """One line per location; every column is median / max over the seeds."""
    print(f"\n{title}")
    header = ("location", "goals", "goal position", "tool z", "whole rotation", "surface point", "gaze-limited",
              "beyond gaze", "thesis Table 7", "")
    lines = [header]
    for e in summary:
        thesis = e["thesis"]
        beside = "" if thesis is None else (f"#{e['number']}: {thesis['position_error_m'] * 100:.1f} cm, "
                                            f"{thesis['normal_error_deg']:.1f}°")
        lines.append((f"#{e['number']} {e['location']}", f"{e['goals']}/{e['runs']}",
                      _pair(e["goal_position_error_m"], 100, " cm"), _pair(e["tool_z_error_deg"], 1, "°"),
                      _pair(e["orientation_error_deg"], 1, "°"), _pair(e["point_error_m"], 100, " cm"),
                      _pair(e["gaze_limited_error_m"], 100, " cm"), _pair(e["beyond_gaze_m"], 100, " cm"), beside,
                      "ok" if e["meets_target"] else "MISSES the target"))
    widths = [max(len(line[i]) for line in lines) for i in range(len(header))]
    for line in lines:
        print("  " + "  ".join(cell.ljust(w) for cell, w in zip(line, widths)).rstrip())


def print_detection(name: str, counts: dict) -> None:
    print(f"  {name}: {counts['commanded']} commanded, {counts['detected']} detected as commands "
          f"({counts['goal']} goals, {counts['refused']} refused by the decision), {counts['gate']} refused by the "
          f"command gate, {counts['missed']} not seen")


# --- main ---------------------------------------------------------------------------------------------------------


def _size(text: str) -> tuple[int, int]:
    match = re.fullmatch(r"(\d+)x(\d+)", text)
    if not match:
        raise argparse.ArgumentTypeError(f"size must be WIDTHxHEIGHT, got {text!r}")
    return int(match.group(1)), int(match.group(2))


def _bias_deg(value: str) -> float:
    try:
        bias = float(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"calibration bias must be a number of degrees, got {value!r}") from None
    if not (math.isfinite(bias) and bias >= 0):
        raise argparse.ArgumentTypeError(f"calibration bias must be a finite angle >= 0 degrees, got {value!r}")
    return bias


def run(folder: Path, *, seeds: int, size: tuple[int, int], marker_rounds: int | None, white_gaze: bool,
        calibration_bias_deg: float | None = None, sections: tuple[str, ...] = SECTIONS) -> dict:
    started = time.perf_counter()
    gaze_config, thesis_config = ReplayConfig.defaults(mode="gaze_intersection"), thesis_method_config()
    headset = []
    bias = gaze_noise_for("marker-selection", white_gaze=white_gaze,
                          calibration_bias_deg=calibration_bias_deg).calibration_bias_deg
    out: dict = {"size": list(size), "seeds": seeds, "targets": TARGETS, "white_gaze": white_gaze,
                 "calibration_bias_deg": bias, "sections": [s for s in SECTIONS if s in sections]}

    location_sets = (("gaze_intersection_6_1", "§6.1 locations (the scenario's)", None, ""),
                     ("gaze_intersection_5_1", "§5.1 locations (Table 7's; #3 the back wall)", "5.1", "-5.1"))
    for key, title, scene, tag in location_sets if "intersection" in sections else ():
        scene = section_5_1_scene(folder) if scene == "5.1" else None
        print(f"gaze intersection, {title}:", flush=True)
        rows, thesis_rows, detection = [], [], []
        for seed in range(seeds):
            rec = simulate(folder, "gaze-intersection", seed, size=size, scene_path=scene, tag=tag,
                           white_gaze=white_gaze)
            result, truth = replay(rec, gaze_config), read_ground_truth(rec)
            rows += score_gaze_intersection(result, truth, gaze_config)
            detection.append(detection_counts(result, truth))
            headset.append(headset_accuracy(result, truth)["position_error_mm"]["median"])
            thesis_rows += score_gaze_intersection(replay(rec, thesis_config, " (thesis method)"), truth, thesis_config)
        out[key] = {"title": title, "rows": rows, "locations": summarise_locations(rows),
                    "detection": _sum_counts(detection), "thesis_method": summarise_locations(thesis_rows)}

    if "selection" in sections:
        print("marker selection:", flush=True)
        duration = None if marker_rounds is None else 2.25 + 4.0 * 14 * marker_rounds
        rec = simulate(folder, "marker-selection", 0, size=size, duration_s=duration, white_gaze=white_gaze,
                       calibration_bias_deg=calibration_bias_deg)
        result, truth = replay(rec, ReplayConfig.defaults()), read_ground_truth(rec)
        out["marker_selection"] = {**score_marker_selection(result, truth, ReplayConfig.defaults()),
                                   "detection": detection_counts(result, truth)}
        headset.append(headset_accuracy(result, truth)["position_error_mm"]["median"])

    if "pick-and-place" in sections:
        print("pick-and-place:", flush=True)
        rec = simulate(folder, "pick-and-place", 0, size=size, white_gaze=white_gaze)
        result, truth = replay(rec, ReplayConfig.defaults()), read_ground_truth(rec)
        out["pick_and_place"] = {"goals": score_pick_and_place(result, truth),
                                 "detection": detection_counts(result, truth)}
        headset.append(headset_accuracy(result, truth)["position_error_mm"]["median"])
    out["headset_position_error_mm_median"] = float(np.max(headset))
    out["elapsed_s"] = time.perf_counter() - started
    return out


def _sum_counts(counts: list[dict]) -> dict:
    return {k: sum(c[k] for c in counts) for k in counts[0]}


def report(out: dict) -> None:
    w, h = out["size"]
    gaze = "gaze 1° white jitter only" if out["white_gaze"] else \
        f"gaze 1° jitter + 0.5° drift (+ {out['calibration_bias_deg']:g}° bias per marker-selection round)"
    print(f"\n=== goal accuracy on the simulator ({w}x{h} colour, thesis depth noise, {gaze}; "
          f"headset pose error median ≤ {out['headset_position_error_mm_median']:.2f} mm; "
          f"{', '.join(out['sections'])} in {out['elapsed_s']:.0f} s) ===")
    for key in ("gaze_intersection_6_1", "gaze_intersection_5_1") if "intersection" in out["sections"] else ():
        section = out[key]
        print_locations(f"gaze intersection, {section['title']}, {out['seeds']} seed(s); target: goal position "
                        f"median ≤ {TARGETS['position_m'] * 100:.1f} cm, tool z ≤ {TARGETS['normal_deg']:.0f}°",
                        section["locations"])
        print_locations("  … the same recordings through the thesis's intersection (fixed 4 cm cylinder, PCA normal), "
                        "the rest of the pipeline ours", section["thesis_method"])
        print_detection("commands", section["detection"])
    if "selection" in out["sections"]:
        report_marker_selection(out["marker_selection"])
    if "pick-and-place" in out["sections"]:
        report_pick_and_place(out["pick_and_place"])


def report_marker_selection(m: dict) -> None:
    print(f"\nmarker selection, {m['attempts']} attempts: {m['correct']} correct ({m['rate']:.1%}), {m['wrong']} wrong "
          f"marker, {m['none']} none — thesis {m['thesis_rate']:.1%}; target ≥ {TARGETS['selection_rate']:.0%} and no "
          f"wrong marker: {'ok' if m['meets_target'] else 'MISSED'}")
    print(f"  gaze-limited: the window's mean reported gaze falls in the right box in {m['gaze_limited_in_box']} of "
          f"{m['attempts']} attempts")
    for miss in m["misses"]:
        offset = ", ".join(f"{v * 100:.1f}" for v in miss["gaze_limited_offset_m"])
        stable = "no stable point" if miss["stable_offset_m"] is None else \
            "stable point (" + ", ".join(f"{v * 100:.1f}" for v in miss["stable_offset_m"]) + ") cm"
        print(f"  {miss['expected']}: {miss['verdict']} {miss['selected'] or ''} {miss['reason']}; mean reported gaze "
              f"({offset}) cm from the marker, {'inside' if miss['gaze_limited_in_box'] else 'outside'} its box; "
              f"{stable}{', correct' if miss['correct_with_what_if_box'] else ''} with the what-if box")
    what_if = f"{m['what_if_box_m'] * 100:.0f} cm"
    print(f"  with {what_if} boxes (what-if, same rule): {m['misses_correct_with_what_if_box']} of the {len(m['misses'])} "
          f"misses would be correct by the rebuilt stable gaze point, {m['misses_gaze_limited_in_what_if_box']} by the "
          f"window's mean reported gaze; the rebuilt point gives the pipeline's own outcome in {m['rebuilt_agrees']} "
          f"of {m['attempts']} attempts")
    print_detection("commands", m["detection"])


def report_pick_and_place(section: dict) -> None:
    print(f"\npick-and-place (target: within {TARGETS['goal_position_m'] * 100:.0f} cm and "
          f"{TARGETS['goal_deg']:.0f}°):")
    for g in section["goals"]:
        print(f"  {g['expected']}: got {g['target']}, position {g['position_error_m'] * 1000:.1f} mm, tool z "
              f"{g['tool_z_error_deg']:.2f}° (whole orientation {g['orientation_error_deg']:.2f}°) from the ground "
              f"truth; from the thesis §6.2 goal {g['vs_thesis_position_m'] * 1000:.1f} mm, "
              f"{g['vs_thesis_tool_z_deg']:.2f}° — {'ok' if g['meets_target'] else 'MISSED'}")
    print_detection("commands", section["detection"])


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.bench_goal_accuracy",
                                     description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="one seed per location set, 14 marker attempts")
    parser.add_argument("--seeds", type=int, help="gaze-intersection seeds per location set (default 5, quick 1)")
    parser.add_argument("--size", type=_size, default=(848, 480), help="colour size (default 848x480)")
    parser.add_argument("--keep", type=Path, metavar="DIR", help="keep the recordings here (and reuse them)")
    parser.add_argument("--white-gaze", action="store_true",
                        help="gaze noise 1° white jitter only (no drift, no calibration bias)")
    parser.add_argument("--calibration-bias-deg", type=_bias_deg, metavar="X",
                        help="marker selection's per-calibration gaze bias, RMS angle (default the scenario's 0.5°)")
    parser.add_argument("--only", nargs="+", choices=SECTIONS, default=list(SECTIONS), metavar="SECTION",
                        help=f"run only these sections ({', '.join(SECTIONS)}; default all)")
    args = parser.parse_args(argv)
    if args.white_gaze and args.calibration_bias_deg is not None:
        parser.error("--white-gaze has no calibration bias; give --calibration-bias-deg without it")
    settings = dict(seeds=args.seeds or (1 if args.quick else 5), size=args.size,
                    marker_rounds=1 if args.quick else None, white_gaze=args.white_gaze,
                    calibration_bias_deg=args.calibration_bias_deg, sections=tuple(args.only))
    if args.keep is not None:
        args.keep.mkdir(parents=True, exist_ok=True)
        out = run(args.keep, **settings)
    else:
        with tempfile.TemporaryDirectory(prefix="bench-goal-accuracy-") as tmp:
            out = run(Path(tmp), **settings)
    report(out)
    return out


if __name__ == "__main__":
    main()
