"""The replay's report: figures like the thesis's Figures 26, 32 and 34, accuracy against ground truth, timing.

``write_report(result, out_dir, ...)`` writes into ``out_dir``:

- ``timeline.png`` — (a)(b)(c) position x, y, z in the world frame and (d)(e)(f) the x, y, z components of the tool z
  axis over time, for the gaze point (the gaze–surface intersection and its surface normal, per world frame), the goals
  decided (held from their decision time on), the expected goals (ground truth, when the recording has it) and the arm
  (``ArmState``, when an arm ran); valid fixations shaded green, double blinks as solid red vertical lines (dashed when
  the command gate refused them), as in the thesis;
- ``eye_events.png`` — eye openness with the detected closures, blinks, double blinks and commands, and the true
  blinks when known; the fixation detector's dispersion with its fixations;
- ``report.md`` (the tables, the figures, the notes) and ``report.json`` (the same numbers).

Accuracy (simulated recordings, ``ground_truth.msgpack``): expected goals against the goals produced — position
error, tool-z angle error, whole-orientation angle error, target id, decision delay; headset pose error per world
frame; gaze-point error during fixations; blink detection (closure intervals, precision / recall) and command
detection. Timing: wall time per stage, per item, the real-time factor, and — when goals were published — how late
each left and how long the arm took to reach it.

Pure numbers here; matplotlib (Agg, no display) is imported only when a figure is drawn.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pupil_plugin.core.blink_detector import score_intervals
from shared.geometry import matrix_from_quat, rotation_angle_between

__all__ = [
    "ArmTrack",
    "GOAL_MATCH_WINDOW_S",
    "goal_accuracy",
    "headset_accuracy",
    "gaze_point_accuracy",
    "eye_event_accuracy",
    "arm_accuracy",
    "timing_rows",
    "intervals_of",
    "draw_timeline",
    "draw_eye_events",
    "write_report",
]

#: A goal decided from ``t_command - 0.5 s`` to ``t_command + 2 s`` answers that command (the decision waits for
#: the second blink to end and for the gate; a detector a little early still counts).
GOAL_MATCH_WINDOW_S = (-0.5, 2.0)
_BLINK_TOLERANCE_S = 0.05  # as the eye-event benchmark scores blinks
_ARM_TAIL_S = 3.0
_COMMAND_WINDOW_S = 2.0  # a double blink's two closures and the gate's wait fit in it


@dataclass(frozen=True)
class ArmTrack:
    """Where the arm's tool was over recording time.

    Attributes
    ----------
    t_pupil_s : (N,) float64
        On the recording's clock (the publisher maps each ``ArmState`` there).
    position_m : (N, 3) float64
        Tool position, world frame.
    tool_z_world : (N, 3) float64
        Tool z axis (approach direction), world frame.
    """

    t_pupil_s: np.ndarray
    position_m: np.ndarray
    tool_z_world: np.ndarray

    @classmethod
    def from_arm_states(cls, states: Sequence, t_pupil_s_from_unix_ns: Callable[[int], float]) -> ArmTrack:
        """From ``ArmState`` messages (connected ones only), mapped to recording time."""
        rows = [(t_pupil_s_from_unix_ns(s.t_unix_ns), s.position_m, matrix_from_quat(s.orientation_wxyz)[:, 2])
                for s in states if s.connected]
        rows.sort(key=lambda r: r[0])
        if not rows:
            return cls(np.zeros(0), np.zeros((0, 3)), np.zeros((0, 3)))
        t, p, z = zip(*rows)
        return cls(np.array(t, np.float64), np.array(p, np.float64), np.array(z, np.float64))

    def __len__(self) -> int:
        return len(self.t_pupil_s)


# --- accuracy ---------------------------------------------------------------------------------------------------


def _tool_z(orientation_wxyz) -> np.ndarray:
    return matrix_from_quat(orientation_wxyz)[:, 2]


def _angle_deg(a, b) -> float:
    a, b = np.asarray(a, float), np.asarray(b, float)
    cos = float(np.dot(a, b) / (np.linalg.norm(a) * np.linalg.norm(b)))
    return math.degrees(math.acos(min(1.0, max(-1.0, cos))))


def goal_accuracy(result, ground_truth: dict) -> dict:
    """Expected goals (one per commanded double blink) against the goals the replay produced.

    Each command takes the nearest unused goal decided within ``GOAL_MATCH_WINDOW_S`` of its ``t_command_s``.

    Returns
    -------
    dict
        ``rows``: one per command (``expected_target``, ``goal_sequence`` or None, ``target``, ``target_correct``,
        ``position_error_m``, ``tool_z_error_deg``, ``orientation_error_deg``, ``delay_s``);
        ``extra_goals``: goals that answer no command; ``expected``, ``produced``, ``matched``, ``targets_correct``.
    """
    goals = list(result.goals)
    times = np.array([result.goal_t_pupil_s(g) for g in goals])
    used = np.zeros(len(goals), dtype=bool)
    rows = []
    for command in ground_truth.get("commands", []):
        expected = command["expected_goal"]
        t_command = float(command["t_command_s"])
        row = {"t_command_s": t_command, "expected_target": expected["target_id"],
               "expected_position_m": list(expected["position_m"]), "goal_sequence": None, "target": None,
               "target_correct": False, "position_error_m": math.nan, "tool_z_error_deg": math.nan,
               "orientation_error_deg": math.nan, "delay_s": math.nan}
        if len(goals):
            delay = times - t_command
            candidates = np.flatnonzero(~used & (delay >= GOAL_MATCH_WINDOW_S[0]) & (delay <= GOAL_MATCH_WINDOW_S[1]))
            if candidates.size:
                k = int(candidates[np.argmin(np.abs(delay[candidates]))])
                used[k] = True
                goal = goals[k]
                T_expected = np.asarray(expected["T_world_goal"], dtype=np.float64)
                R_goal = matrix_from_quat(goal.orientation_wxyz)
                row.update(goal_sequence=goal.sequence, target=goal.target_id,
                           target_correct=goal.target_id == expected["target_id"],
                           position_error_m=float(np.linalg.norm(np.subtract(goal.position_m, T_expected[:3, 3]))),
                           tool_z_error_deg=_angle_deg(R_goal[:, 2], T_expected[:3, 2]),
                           orientation_error_deg=math.degrees(rotation_angle_between(R_goal, T_expected[:3, :3])),
                           delay_s=float(delay[k]))
        rows.append(row)
    extra = [{"goal_sequence": g.sequence, "t_pupil_s": float(times[i]), "target": g.target_id}
             for i, g in enumerate(goals) if not used[i]]
    return {"rows": rows, "extra_goals": extra, "expected": len(rows), "produced": len(goals),
            "matched": int(sum(r["goal_sequence"] is not None for r in rows)),
            "targets_correct": int(sum(r["target_correct"] for r in rows))}


def _stats(values, scale: float = 1.0) -> dict:
    v = np.asarray(values, dtype=np.float64) * scale
    v = v[np.isfinite(v)]
    if not v.size:
        return {"n": 0, "median": math.nan, "p95": math.nan, "max": math.nan}
    return {"n": int(v.size), "median": float(np.median(v)), "p95": float(np.percentile(v, 95)),
            "max": float(np.max(v))}


def headset_accuracy(result, ground_truth: dict) -> dict:
    """Headset pose (``T_world_camera``) against the simulator's, per world frame.

    Returns ``frames``, ``valid`` (count), ``position_error_mm`` and ``rotation_error_deg`` (``_stats`` dicts).
    """
    world = ground_truth.get("world", {})
    t_true = np.asarray(world.get("t_pupil_s", np.zeros(0)), dtype=np.float64)
    T_true = np.asarray(world.get("T_world_camera", np.zeros((0, 4, 4))), dtype=np.float64)
    position, rotation = [], []
    for pose in result.headset_poses:
        if not pose.valid or not len(t_true):
            continue
        k = int(np.argmin(np.abs(t_true - pose.t_pupil_s)))
        if abs(t_true[k] - pose.t_pupil_s) > 1e-6:
            continue
        position.append(np.linalg.norm(np.subtract(pose.position_m, T_true[k, :3, 3])))
        rotation.append(math.degrees(rotation_angle_between(matrix_from_quat(pose.orientation_wxyz),
                                                            T_true[k, :3, :3])))
    return {"frames": len(result.headset_poses), "valid": sum(p.valid for p in result.headset_poses),
            "position_error_mm": _stats(position, 1e3), "rotation_error_deg": _stats(rotation)}


def gaze_point_accuracy(result, ground_truth: dict) -> dict:
    """The per-frame gaze point against the fixated target point, in frames during a fixation (not a saccade).

    Returns ``frames_in_fixation``, ``frames_with_point`` and ``error_mm`` (``_stats``).
    """
    gaze = ground_truth.get("gaze", {})
    t_true = np.asarray(gaze.get("t_pupil_s", np.zeros(0)), dtype=np.float64)
    if not len(t_true) or not len(result.frames):
        return {"frames_in_fixation": 0, "frames_with_point": 0, "error_mm": _stats([])}
    target = np.asarray(gaze["target_point_world_m"], dtype=np.float64)
    saccade = np.asarray(gaze["in_saccade"], dtype=bool)
    f = result.frames
    k = np.clip(np.searchsorted(t_true, f.t_pupil_s), 1, len(t_true) - 1)
    k = np.where(np.abs(t_true[k - 1] - f.t_pupil_s) < np.abs(t_true[k] - f.t_pupil_s), k - 1, k)
    fixating = np.all(np.isfinite(target[k]), axis=1) & ~saccade[k]
    has_point = np.all(np.isfinite(f.gaze_point_world_m), axis=1)
    both = fixating & has_point
    errors = np.linalg.norm(f.gaze_point_world_m[both] - target[k[both]], axis=1)
    return {"frames_in_fixation": int(fixating.sum()), "frames_with_point": int(both.sum()),
            "error_mm": _stats(errors, 1e3)}


def intervals_of(times, flags) -> list[tuple[float, float]]:
    """``(start, end)`` of each run of True in ``flags`` (sampled at ``times``): from its first sample to the first
    sample after it (or its last sample)."""
    times = np.asarray(times, dtype=np.float64)
    flags = np.asarray(flags, dtype=bool)
    if times.shape != flags.shape or times.ndim != 1:
        raise ValueError(f"times and flags must be 1-D of one length, got {times.shape} and {flags.shape}")
    out = []
    edges = np.diff(np.concatenate([[0], flags.astype(np.int8), [0]]))
    for start, stop in zip(np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)):
        out.append((float(times[start]), float(times[min(stop, len(times) - 1)])))
    return out


def _event_times(statuses, name: str) -> np.ndarray:
    return np.array([s.t_pupil_s for s in statuses if getattr(s, name)], dtype=np.float64)


def eye_event_accuracy(result, ground_truth: dict) -> dict:
    """Blink closures and commands detected against the simulator's blinks and commands.

    Closures are the runs of ``EyeStatus.is_closed`` scored against ``[t_half_closed_s, t_half_open_s]`` of every
    true blink (``score_intervals``, 50 ms slack). A command is detected when an ``EyeStatus`` flags a double blink
    (``double_blink``) or an accepted command (``command``) within 2 s after the true command's first blink began.
    """
    statuses = list(result.eye_statuses)
    t = np.array([s.t_pupil_s for s in statuses], dtype=np.float64)
    closed = np.array([s.is_closed for s in statuses], dtype=bool)
    detected = intervals_of(t, closed) if len(t) else []
    truth = [(b["t_half_closed_s"], b["t_half_open_s"]) for b in ground_truth.get("blinks", [])]
    score = score_intervals(detected, truth, tolerance_s=_BLINK_TOLERANCE_S)
    doubles, commands = _event_times(statuses, "double_blink"), _event_times(statuses, "command")
    starts = [c["blinks"][0]["t_start_s"] for c in ground_truth.get("commands", [])]

    def matched(times: np.ndarray) -> tuple[int, int]:
        hit = [bool(np.any((times >= s) & (times <= s + _COMMAND_WINDOW_S))) for s in starts]
        near = [any(s <= x <= s + _COMMAND_WINDOW_S for s in starts) for x in times]
        return sum(hit), int(len(times) - sum(near))

    double_hits, double_extra = matched(doubles)
    command_hits, command_extra = matched(commands)
    return {"blinks": score.summary(), "true_blinks": len(truth), "commanded": len(starts),
            "double_blinks_detected": len(doubles), "commanded_double_blinks_found": double_hits,
            "other_double_blinks": double_extra, "commands_detected": len(commands),
            "commanded_commands_found": command_hits, "false_commands": command_extra}


def arm_accuracy(result, deliveries: Sequence) -> list[dict]:
    """Per published goal: did the daemon accept it, did the arm reach it, how far off it stopped, how long it took.

    ``deliveries`` are ``pupil_plugin.goal_publisher.GoalDelivery`` records.
    """
    goals = {g.sequence: g for g in result.goals}
    rows = []
    for d in deliveries:
        goal = goals.get(d.sequence)
        row = {"sequence": d.sequence, "target": d.target_id, "sent": d.sent, "refusal": d.refusal,
               "stopped": d.stopped, "superseded": d.superseded, "reached": d.reached, "lateness_s": d.lateness_s, "reach_time_s": d.reach_time_s,
               "position_error_mm": math.nan, "orientation_error_deg": math.nan}
        if goal is not None and d.reached and d.reached_position_m is not None:
            row["position_error_mm"] = float(np.linalg.norm(np.subtract(d.reached_position_m, goal.position_m))) * 1e3
            row["orientation_error_deg"] = math.degrees(rotation_angle_between(
                matrix_from_quat(d.reached_orientation_wxyz), matrix_from_quat(goal.orientation_wxyz)))
        rows.append(row)
    return rows


def timing_rows(result) -> list[dict]:
    """Per stage: wall seconds, items, mean / median / p95 ms per item, and the share of the replay's wall time.

    Stages run on several threads (decoding overlaps with the pipeline), so the shares may add up to more than 1.
    """
    rows = []
    for stage, t in sorted(result.timings.items(), key=lambda kv: -kv[1]["seconds"]):
        items = t["items"]
        rows.append({"stage": stage, "seconds": t["seconds"], "items": items,
                     "ms_per_item": t["seconds"] / items * 1e3 if items else math.nan,
                     "median_ms": t.get("median_ms", math.nan), "p95_ms": t.get("p95_ms", math.nan),
                     "share_of_wall": t["seconds"] / result.wall_s if result.wall_s > 0 else math.nan})
    return rows


# --- figures ----------------------------------------------------------------------------------------------------

_COLOURS = {"gaze": "#1f77b4", "goal": "#ff7f0e", "expected": "black", "arm": "#2ca02c", "fixation": "#2ca02c",
            "double": "#d62728"}


def _figure(width_in: float, height_in: float):
    from matplotlib.figure import Figure  # lazily: matplotlib is needed only for the figures

    return Figure(figsize=(width_in, height_in), dpi=100, layout="constrained")


def _shade_and_mark(ax, result, t0: float) -> None:
    statuses = result.eye_statuses
    if statuses:
        t = np.array([s.t_pupil_s for s in statuses]) - t0
        for start, end in intervals_of(t, [s.is_fixating for s in statuses]):
            ax.axvspan(start, end, color=_COLOURS["fixation"], alpha=0.12, lw=0)
        commands = {round(s.t_pupil_s, 6) for s in statuses if s.command}
        for s in statuses:
            if s.double_blink:
                gated = any(abs(s.t_pupil_s - c) < 0.6 for c in commands)
                ax.axvline(s.t_pupil_s - t0, color=_COLOURS["double"], lw=1.4, ls="-" if gated else "--")


def _goal_steps(result, t0: float, t_end: float):
    goals = sorted(result.goals, key=result.goal_t_pupil_s)
    if not goals:
        return None
    t = np.array([result.goal_t_pupil_s(g) - t0 for g in goals] + [t_end])
    position = np.array([g.position_m for g in goals] + [goals[-1].position_m])
    tool_z = np.array([_tool_z(g.orientation_wxyz) for g in goals] + [_tool_z(goals[-1].orientation_wxyz)])
    return t, position, tool_z


def draw_timeline(path, result, *, ground_truth: dict | None = None, arm: ArmTrack | None = None,
                  title: str = "") -> Path:
    """The thesis-style figure (Figures 26, 32, 34): position and tool z axis over time; see the module docstring."""
    t0 = result.t_start_pupil_s
    t_end = max(result.duration_s, float(result.frames.t_pupil_s[-1] - t0) if len(result.frames) else 0.0)
    fig = _figure(15, 8)
    axes = fig.subplots(2, 3, sharex=True)
    f = result.frames
    steps = _goal_steps(result, t0, t_end)
    expected = [(c["t_command_s"] - t0, np.asarray(c["expected_goal"]["T_world_goal"], float))
                for c in (ground_truth or {}).get("commands", [])]
    letters = "abcdef"
    for row, (label, unit) in enumerate((("position", "m"), ("tool z axis", ""))):
        for col, axis in enumerate("xyz"):
            ax = axes[row, col]
            _shade_and_mark(ax, result, t0)
            gaze = f.gaze_point_world_m if row == 0 else f.gaze_normal_world
            ax.plot(f.t_pupil_s - t0, gaze[:, col], color=_COLOURS["gaze"], lw=0.9,
                    label="gaze point" if row == 0 else "gaze point: surface normal")
            if arm is not None and len(arm):
                shown = arm.t_pupil_s - t0 <= t_end + _ARM_TAIL_S  # the arm idling long after the end is no news
                values = (arm.position_m if row == 0 else arm.tool_z_world)[shown]
                ax.plot(arm.t_pupil_s[shown] - t0, values[:, col], color=_COLOURS["arm"], lw=1.6, label="arm (tool)")
            if steps is not None:
                ax.plot(steps[0], steps[1 + row][:, col], color=_COLOURS["goal"], lw=2.0, drawstyle="steps-post",
                        label="goal sent")
            for i, (t_command, T) in enumerate(expected):
                value = T[col, 3] if row == 0 else T[col, 2]
                ax.plot([t_command], [value], marker="x", ms=9, mew=2, color=_COLOURS["expected"], ls="none",
                        label="expected goal" if i == 0 else None)
            ax.set_title(f"({letters[3 * row + col]}) {label} {axis}", fontsize=11)
            ax.set_ylabel(f"{axis} ({unit})" if unit else f"{axis} component")
            if row == 1:
                ax.set_ylim(-1.1, 1.1)
                ax.set_xlabel("time since recording start (s)")
            ax.grid(True, alpha=0.3)
    handles, labels = axes[0, 0].get_legend_handles_labels()
    handles2, labels2 = axes[1, 0].get_legend_handles_labels()
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    extra = [Patch(color=_COLOURS["fixation"], alpha=0.25, label="fixation"),
             Line2D([], [], color=_COLOURS["double"], lw=1.4, label="double blink (command)"),
             Line2D([], [], color=_COLOURS["double"], lw=1.4, ls="--", label="double blink (refused)")]
    seen, merged = set(), []
    for h, lab in zip(handles + handles2 + extra, labels + labels2 + [e.get_label() for e in extra]):
        if lab not in seen:
            seen.add(lab)
            merged.append((h, lab))
    fig.legend([h for h, _ in merged], [lab for _, lab in merged], loc="outside lower center",
               ncol=min(len(merged), 8), fontsize=10, frameon=False)
    if title:
        fig.suptitle(title, fontsize=13)
    path = Path(path)
    fig.savefig(path)
    return path


def draw_eye_events(path, result, *, ground_truth: dict | None = None, title: str = "") -> Path:
    """Eye openness with closures, blinks, double blinks and commands; fixation dispersion with fixations."""
    t0 = result.t_start_pupil_s
    statuses = result.eye_statuses
    fig = _figure(15, 6)
    top, bottom = fig.subplots(2, 1, sharex=True)
    t = np.array([s.t_pupil_s for s in statuses]) - t0
    for b in (ground_truth or {}).get("blinks", []):
        top.axvspan(b["t_half_closed_s"] - t0, b["t_half_open_s"] - t0, color="0.6", alpha=0.35, lw=0)
    if len(t):
        top.plot(t, [s.openness for s in statuses], color=_COLOURS["gaze"], lw=0.9, label="openness (EyeStatus)")
        for start, end in intervals_of(t, [s.is_closed for s in statuses]):
            top.axvspan(start, end, ymin=0.0, ymax=0.08, color="black", lw=0)
        blink_t = t[[s.blink for s in statuses]]
        top.plot(blink_t, np.full(len(blink_t), 1.05), "v", color="0.2", ms=6, label="blink")
        _shade_and_mark(bottom, result, t0)
        for s in statuses:
            if s.double_blink:
                top.axvline(s.t_pupil_s - t0, color=_COLOURS["double"], lw=1.4)
        command_t = t[[s.command for s in statuses]]
        top.plot(command_t, np.full(len(command_t), 1.12), "*", color=_COLOURS["double"], ms=11, label="command")
        bottom.plot(t, [s.dispersion for s in statuses], color="0.3", lw=0.8, label="dispersion (Eq. 4.4)")
    top.set_ylim(-0.05, 1.2)
    top.set_ylabel("openness (0 closed, 1 open)")
    top.set_title("eye openness: grey = true blinks, black bars = detected closure, red = double blink", fontsize=11)
    if len(t):
        top.legend(loc="lower left", fontsize=9)
    bottom.set_ylabel("dispersion (normalised)")
    bottom.set_xlabel("time since recording start (s)")
    bottom.set_title("fixation detector: green = fixation", fontsize=11)
    for ax in (top, bottom):
        ax.grid(True, alpha=0.3)
    if title:
        fig.suptitle(title, fontsize=13)
    path = Path(path)
    fig.savefig(path)
    return path


# --- the report ---------------------------------------------------------------------------------------------------


def _fmt(value, digits: int = 3) -> str:
    if value is None:
        return "–"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, float):
        return "–" if not math.isfinite(value) else f"{value:.{digits}f}"
    return str(value)


def _md_table(header: list[str], rows: list[list]) -> list[str]:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(_fmt(v) for v in row) + " |" for row in rows]
    return lines


def _json_safe(value):
    if isinstance(value, dict):
        return {k: _json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_safe(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, np.generic):
        return _json_safe(value.item())
    return value


def build_tables(result, *, ground_truth: dict | None = None, deliveries: Sequence | None = None) -> dict:
    """Every number of the report (JSON-able)."""
    tables = {"recording": str(result.recording), "duration_s": result.duration_s, "wall_s": result.wall_s,
              "realtime_factor": result.realtime_factor, "world_frames": result.world_frames,
              "gaze_samples": result.gaze_samples, "timing": timing_rows(result), "notes": list(result.notes),
              "goals": [{"sequence": g.sequence, "t_s": result.goal_t_pupil_s(g) - result.t_start_pupil_s,
                         "target": g.target_id, "method": g.method.value, "position_m": list(g.position_m),
                         "tool_z": _tool_z(g.orientation_wxyz).tolist(), "quality": g.quality}
                        for g in result.goals],
              "refusals": [{"t_s": r.t_pupil_s - result.t_start_pupil_s, "reason": r.reason}
                           for r in result.refusals]}
    if ground_truth is not None:
        tables["goal_accuracy"] = goal_accuracy(result, ground_truth)
        tables["headset_accuracy"] = headset_accuracy(result, ground_truth)
        tables["gaze_point_accuracy"] = gaze_point_accuracy(result, ground_truth)
        tables["eye_event_accuracy"] = eye_event_accuracy(result, ground_truth)
    if deliveries is not None:
        tables["arm"] = arm_accuracy(result, deliveries)
    return tables


def _markdown(tables: dict, title: str, figures: dict[str, Path]) -> str:
    lines = [f"# {title}", "", f"Recording `{tables['recording']}`: {tables['duration_s']:.1f} s, "
             f"{tables['world_frames']} world frames, {tables['gaze_samples']} gaze samples; replayed in "
             f"{tables['wall_s']:.1f} s = **{tables['realtime_factor']:.2f}× real time**.", ""]
    if tables["notes"]:
        lines += ["## What could not run", ""] + [f"- {n}" for n in tables["notes"]] + [""]
    lines += ["## Figures", ""] + [f"![{name}]({p.name})" for name, p in figures.items()] + [""]
    lines += ["## Goals produced", ""]
    lines += _md_table(["seq", "t (s)", "target", "method", "position (m)", "tool z", "quality"],
                       [[g["sequence"], g["t_s"], g["target"], g["method"],
                         "(" + ", ".join(f"{v:.3f}" for v in g["position_m"]) + ")",
                         "(" + ", ".join(f"{v:.3f}" for v in g["tool_z"]) + ")", g["quality"]]
                        for g in tables["goals"]]) + [""]
    if tables["refusals"]:
        lines += ["Double blinks that did not become goals:", ""]
        lines += [f"- {r['t_s']:.2f} s: {r['reason']}" for r in tables["refusals"]] + [""]
    if "goal_accuracy" in tables:
        g = tables["goal_accuracy"]
        lines += ["## Accuracy against ground truth", "",
                  f"Goals: {g['expected']} expected, {g['produced']} produced, {g['matched']} matched, "
                  f"{g['targets_correct']} with the right target, {len(g['extra_goals'])} extra.", ""]
        lines += _md_table(["expected target", "goal seq", "target", "right", "position error (m)",
                            "tool-z error (°)", "orientation error (°)", "delay after command (s)"],
                           [[r["expected_target"], r["goal_sequence"], r["target"], r["target_correct"],
                             r["position_error_m"], r["tool_z_error_deg"], r["orientation_error_deg"], r["delay_s"]]
                            for r in g["rows"]]) + [""]
        h, gp, e = tables["headset_accuracy"], tables["gaze_point_accuracy"], tables["eye_event_accuracy"]
        lines += _md_table(["measure", "n", "median", "p95", "max"], [
            ["headset position error (mm)", *[h["position_error_mm"][k] for k in ("n", "median", "p95", "max")]],
            ["headset rotation error (°)", *[h["rotation_error_deg"][k] for k in ("n", "median", "p95", "max")]],
            ["gaze point error in fixations (mm)", *[gp["error_mm"][k] for k in ("n", "median", "p95", "max")]],
        ]) + [""]
        lines += [f"Headset pose valid in {h['valid']} of {h['frames']} frames; gaze point found in "
                  f"{gp['frames_with_point']} of {gp['frames_in_fixation']} frames during fixations.", ""]
        b = e["blinks"]
        lines += [f"Blinks (closure intervals, {e['true_blinks']} true): precision {_fmt(b['precision'])}, "
                  f"recall {_fmt(b['recall'])}, F1 {_fmt(b['f1'])}. Commands: {e['commanded']} commanded; double "
                  f"blinks found for {e['commanded_double_blinks_found']} (plus {e['other_double_blinks']} others), "
                  f"accepted commands for {e['commanded_commands_found']} (plus {e['false_commands']} false).", ""]
    if "arm" in tables:
        lines += ["## The arm", ""]
        lines += _md_table(["seq", "target", "sent", "sent late by (s)", "refused", "reached", "reach time (s)",
                            "position error (mm)", "orientation error (°)"],
                           [[r["sequence"], r["target"], r["sent"], r["lateness_s"], r["refusal"] or "–",
                             r["reached"] or ("superseded" if r["superseded"] else r["stopped"] or False),
                             r["reach_time_s"], r["position_error_mm"], r["orientation_error_deg"]]
                            for r in tables["arm"]]) + [""]
    lines += ["## Timing", "", "Stages run on several threads (decoding overlaps with the pipeline).", ""]
    lines += _md_table(["stage", "seconds", "items", "mean ms per item", "median ms", "p95 ms", "share of wall time"],
                       [[r["stage"], r["seconds"], r["items"], r["ms_per_item"], r["median_ms"], r["p95_ms"],
                         r["share_of_wall"]] for r in tables["timing"]])
    lines += ["", f"Real-time factor: {tables['realtime_factor']:.2f} (recording seconds per wall-clock second).", ""]
    return "\n".join(lines)


@dataclass(frozen=True)
class Report:
    """What :func:`write_report` wrote, and its numbers."""

    directory: Path
    markdown: Path
    json: Path
    figures: dict
    tables: dict


def write_report(result, out_dir, *, ground_truth: dict | None = None, arm: ArmTrack | None = None,
                 deliveries: Sequence | None = None, title: str = "") -> Report:
    """Write the figures, ``report.md`` and ``report.json`` into ``out_dir`` (created if needed).

    Parameters
    ----------
    result : pupil_plugin.replay.ReplayResult
    ground_truth : dict, optional
        ``read_ground_truth(recording)`` of a simulated recording: adds the accuracy tables and expected goals.
    arm : ArmTrack, optional
        The arm's trajectory, drawn in the timeline.
    deliveries : sequence of GoalDelivery, optional
        What the publisher sent and what became of it (adds the arm table and latencies).
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    title = title or f"gaze-robot replay of {Path(result.recording).name}"
    figures = {"timeline": draw_timeline(out / "timeline.png", result, ground_truth=ground_truth, arm=arm,
                                         title=title),
               "eye events": draw_eye_events(out / "eye_events.png", result, ground_truth=ground_truth, title=title)}
    tables = build_tables(result, ground_truth=ground_truth, deliveries=deliveries)
    markdown = out / "report.md"
    markdown.write_text(_markdown(tables, title, figures), encoding="utf-8")
    json_path = out / "report.json"
    json_path.write_text(json.dumps(_json_safe(tables), indent=2) + "\n", encoding="utf-8")
    return Report(out, markdown, json_path, figures, tables)
