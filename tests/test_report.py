"""``pupil_plugin.report``: accuracy numbers against hand-built truth, the figures and the report files."""

from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from pupil_plugin.core.decision import Refusal
from pupil_plugin.goal_publisher import GoalDelivery
from pupil_plugin.replay import FrameTrack, ReplayResult
from pupil_plugin.report import (ArmTrack, arm_accuracy, eye_event_accuracy, gaze_point_accuracy, goal_accuracy,
                                 headset_accuracy, intervals_of, timing_rows, write_report)
from shared.messages import ArmMode, ArmState, EyeStatus, GoalMethod, GoalPose, HeadsetPose

T0 = 100.0
OFFSET = 1_700_000_000.0  # Unix − Pupil
R_BOX = Rotation.from_euler("y", 90, degrees=True).as_matrix()  # tool z = world +x


def quat_wxyz(R) -> tuple:
    x, y, z, w = Rotation.from_matrix(R).as_quat()
    return (w, x, y, z)


def transform(R, p) -> list:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, p
    return T.tolist()


def goal(t_pupil_s: float, position, R, *, target: str = "group:box", sequence: int = 1) -> GoalPose:
    return GoalPose(sequence=sequence, t_unix_ns=round((t_pupil_s + OFFSET) * 1e9), position_m=tuple(position),
                    orientation_wxyz=quat_wxyz(R), method=GoalMethod.CLOSEST_MARKER, target_id=target, quality=0.5)


def status(t: float, **flags) -> EyeStatus:
    values = dict(is_closed=False, blink=False, double_blink=False, is_fixating=False, command=False)
    values.update(flags)
    return EyeStatus(t_pupil_s=t, t_unix_ns=round((t + OFFSET) * 1e9), confidence=0.9, gaze_normal=(0.0, 0.0, 1.0),
                     eye_center_m=(0.0, 0.0, 0.0), dispersion=0.01, openness=0.0 if values["is_closed"] else 1.0,
                     **values)


def result(**parts) -> ReplayResult:
    values = dict(recording=Path("sim"), t_start_pupil_s=T0, duration_s=10.0, unix_minus_pupil_s=OFFSET,
                  eye_statuses=(), headset_poses=(), goals=(), refusals=(), openness=(),
                  frames=FrameTrack.from_rows([]), notes=(), timings={}, wall_s=2.0, world_frames=0, gaze_samples=0)
    values.update(parts)
    return ReplayResult(**values)


def command(t_command: float, position, R, target: str = "group:box", t_first_blink: float | None = None) -> dict:
    return {"t_command_s": t_command, "blinks": [{"t_start_s": t_command - 0.7 if t_first_blink is None
                                                  else t_first_blink}],
            "expected_goal": {"target_id": target, "position_m": list(position), "T_world_goal": transform(R, position)}}


# --- goals ----------------------------------------------------------------------------------------------------


def test_goal_errors_are_the_hand_derived_ones():
    p0 = np.array([0.3, -0.35, 0.21])
    R_tilted = R_BOX @ Rotation.from_euler("x", 10, degrees=True).as_matrix()
    produced = goal(T0 + 3.7, p0 + [0.03, 0.04, 0.0], R_tilted)
    acc = goal_accuracy(result(goals=(produced,)), {"commands": [command(T0 + 3.0, p0, R_BOX)]})
    (row,) = acc["rows"]
    assert row["goal_sequence"] == 1 and row["target_correct"]
    assert row["position_error_m"] == pytest.approx(0.05)
    assert row["tool_z_error_deg"] == pytest.approx(10.0)
    assert row["orientation_error_deg"] == pytest.approx(10.0)
    assert row["delay_s"] == pytest.approx(0.7, abs=1e-6)
    assert (acc["expected"], acc["produced"], acc["matched"], acc["targets_correct"]) == (1, 1, 1, 1)


def test_unanswered_commands_wrong_targets_and_extra_goals():
    p0 = [0.0, -0.6, 0.2]
    goals = (goal(T0 + 1.0, p0, R_BOX, target="marker:3", sequence=1),  # answers the first command, wrong target
             goal(T0 + 9.0, p0, R_BOX, target="marker:7", sequence=2))  # answers nothing
    truth = {"commands": [command(T0 + 0.8, p0, R_BOX, "marker:7"), command(T0 + 5.0, p0, R_BOX, "marker:7")]}
    acc = goal_accuracy(result(goals=goals), truth)
    first, second = acc["rows"]
    assert first["goal_sequence"] == 1 and not first["target_correct"] and first["target"] == "marker:3"
    assert second["goal_sequence"] is None and math.isnan(second["position_error_m"])
    assert [e["goal_sequence"] for e in acc["extra_goals"]] == [2]
    assert (acc["matched"], acc["targets_correct"]) == (1, 0)


def test_a_goal_is_matched_only_inside_the_window():
    p0 = [0.0, -0.6, 0.2]
    for delay, matched in ((-0.6, False), (-0.4, True), (1.9, True), (2.1, False)):
        acc = goal_accuracy(result(goals=(goal(T0 + 5.0 + delay, p0, R_BOX),)),
                            {"commands": [command(T0 + 5.0, p0, R_BOX)]})
        assert (acc["matched"] == 1) is matched, delay


# --- headset, gaze point, eye events ---------------------------------------------------------------------------


def test_headset_errors_against_the_true_poses():
    t = T0 + np.arange(4) * 0.1
    T_true = np.repeat(np.eye(4)[None], 4, axis=0)
    T_true[:, :3, 3] = [1.0, 0.5, 1.2]
    R_off = Rotation.from_euler("z", 2, degrees=True).as_matrix()
    poses = tuple(HeadsetPose(t_pupil_s=float(ti), t_unix_ns=1, valid=True, position_m=(1.005, 0.5, 1.2),
                              orientation_wxyz=quat_wxyz(R_off)) for ti in t[:3])
    poses += (HeadsetPose(t_pupil_s=float(t[3]), t_unix_ns=1, valid=False, reason="no markers"),)
    acc = headset_accuracy(result(headset_poses=poses), {"world": {"t_pupil_s": t, "T_world_camera": T_true}})
    assert (acc["frames"], acc["valid"]) == (4, 3)
    assert acc["position_error_mm"]["median"] == pytest.approx(5.0)
    assert acc["rotation_error_deg"]["max"] == pytest.approx(2.0)


def test_gaze_point_error_counts_fixation_frames_only():
    t_gaze = T0 + np.arange(0, 1, 0.01)
    target = np.tile([0.0, -0.6, 0.0], (len(t_gaze), 1))
    saccade = t_gaze >= T0 + 0.45  # frames from 0.501 s on are in the saccade
    t_frames = T0 + np.arange(0, 1, 0.1) + 0.001
    rows = [(t, (0.0, -0.58, 0.0), (0, 0, 1), True, 4) for t in t_frames]
    rows[2] = (t_frames[2], (math.nan,) * 3, (math.nan,) * 3, True, 4)  # no gaze point in that frame
    acc = gaze_point_accuracy(result(frames=FrameTrack.from_rows(rows)),
                              {"gaze": {"t_pupil_s": t_gaze, "target_point_world_m": target, "in_saccade": saccade}})
    assert acc["frames_in_fixation"] == 5 and acc["frames_with_point"] == 4
    assert acc["error_mm"]["median"] == pytest.approx(20.0)


def test_intervals_of_runs():
    t = np.arange(8.0)
    assert intervals_of(t, [0, 1, 1, 0, 0, 1, 0, 1]) == [(1.0, 3.0), (5.0, 6.0), (7.0, 7.0)]
    assert intervals_of(t, [0] * 8) == []
    with pytest.raises(ValueError, match="one length"):
        intervals_of(t, [1, 0])


def test_eye_events_against_true_blinks_and_commands():
    t = T0 + np.arange(0, 6, 0.01)
    closed = ((t >= T0 + 1.0) & (t < T0 + 1.1)) | ((t >= T0 + 3.0) & (t < T0 + 3.1))
    statuses = [status(float(ti), is_closed=bool(c)) for ti, c in zip(t, closed)]
    index = {round(float(ti) - T0, 2): i for i, ti in enumerate(t)}
    statuses[index[3.5]] = status(float(t[index[3.5]]), double_blink=True, command=True)  # the commanded one
    statuses[index[5.5]] = status(float(t[index[5.5]]), double_blink=True, command=True)  # a false command
    truth = {"blinks": [{"t_half_closed_s": T0 + 1.0, "t_half_open_s": T0 + 1.1},
                        {"t_half_closed_s": T0 + 3.0, "t_half_open_s": T0 + 3.1},
                        {"t_half_closed_s": T0 + 4.5, "t_half_open_s": T0 + 4.6}],  # missed
             "commands": [command(T0 + 3.2, [0, 0, 0], np.eye(3), t_first_blink=T0 + 2.9)]}
    acc = eye_event_accuracy(result(eye_statuses=tuple(statuses)), truth)
    assert acc["blinks"]["tp"] == 2 and acc["blinks"]["fn"] == 1 and acc["blinks"]["fp"] == 0
    assert acc["commanded_double_blinks_found"] == 1 and acc["other_double_blinks"] == 1
    assert acc["commanded_commands_found"] == 1 and acc["false_commands"] == 1


# --- arm, timing ---------------------------------------------------------------------------------------------


def arm_state(t_unix_ns: int, position, R, *, connected: bool = True) -> ArmState:
    return ArmState(t_unix_ns=t_unix_ns, robot_id="demo", backend="sim", mode=ArmMode.IDLE, connected=connected,
                    position_m=tuple(position), orientation_wxyz=quat_wxyz(R), fingers=(0.0, 0.0, 0.0))


def test_arm_track_maps_states_onto_recording_time():
    states = [arm_state(2_000_000_000, (0, 0, 0.5), np.eye(3)), arm_state(1_000_000_000, (0, 0, 0.4), R_BOX),
              arm_state(3_000_000_000, (9, 9, 9), np.eye(3), connected=False)]
    track = ArmTrack.from_arm_states(states, lambda ns: T0 + ns * 1e-9)
    assert len(track) == 2
    assert track.t_pupil_s.tolist() == [T0 + 1.0, T0 + 2.0]  # sorted, the disconnected one dropped
    assert np.allclose(track.tool_z_world[0], [1, 0, 0]) and np.allclose(track.tool_z_world[1], [0, 0, 1])


def test_arm_errors_from_the_reached_pose():
    g = goal(T0 + 2.0, (0.3, -0.35, 0.21), R_BOX, sequence=7)
    R_reached = R_BOX @ Rotation.from_euler("z", 1, degrees=True).as_matrix()
    reached = GoalDelivery(7, "group:box", T0 + 2.0, sent=True, lateness_s=0.01, reached=True, reach_time_s=1.5,
                           reached_position_m=(0.303, -0.346, 0.21), reached_orientation_wxyz=quat_wxyz(R_reached))
    refused = GoalDelivery(8, "marker:7", T0 + 5.0, sent=True, lateness_s=0.0, refusal="workspace: outside")
    first, second = arm_accuracy(result(goals=(g,)), [reached, refused])
    assert first["position_error_mm"] == pytest.approx(5.0) and first["orientation_error_deg"] == pytest.approx(1.0)
    assert second["refusal"] == "workspace: outside" and math.isnan(second["position_error_mm"])


def test_timing_rows_sorted_with_shares():
    timings = {"pipeline": {"seconds": 1.5, "items": 30, "median_ms": 49.0, "p95_ms": 60.0},
               "gaze read": {"seconds": 0.1, "items": 0}}
    rows = timing_rows(result(timings=timings, wall_s=2.0))
    assert [r["stage"] for r in rows] == ["pipeline", "gaze read"]
    assert rows[0]["ms_per_item"] == pytest.approx(50.0) and rows[0]["share_of_wall"] == pytest.approx(0.75)
    assert math.isnan(rows[1]["ms_per_item"]) and math.isnan(rows[1]["median_ms"])


# --- files -------------------------------------------------------------------------------------------------------


def full_result() -> tuple[ReplayResult, dict]:
    t = T0 + np.arange(0, 10, 1 / 30)
    point = np.where((t < T0 + 5)[:, None], [0.3, -0.35, 0.1], [0.0, -0.6, 0.0])
    rows = [(float(ti), tuple(p), (0.0, 0.0, 1.0), True, 5) for ti, p in zip(t, point)]
    statuses = tuple(status(float(ti), is_fixating=bool(1 < ti - T0 < 4 or 6 < ti - T0 < 9),
                            double_blink=bool(abs(ti - T0 - 3.0) < 0.01), command=bool(abs(ti - T0 - 3.0) < 0.01),
                            is_closed=bool(2.5 < ti - T0 < 2.6)) for ti in t)
    g = goal(T0 + 3.5, (0.3, -0.35, 0.21), R_BOX)
    res = result(frames=FrameTrack.from_rows(rows), eye_statuses=statuses, goals=(g,),
                 refusals=(Refusal("double blink not a command: too fast", T0 + 7.0),),
                 timings={"pipeline": {"seconds": 1.0, "items": 300}}, world_frames=300, gaze_samples=300,
                 notes=("depth.pldata: cut off at record 10 (what it holds up to there is used)",))
    truth = {"commands": [command(T0 + 3.0, (0.3, -0.35, 0.21), R_BOX)],
             "blinks": [{"t_half_closed_s": T0 + 2.5, "t_half_open_s": T0 + 2.6}],
             "world": {"t_pupil_s": t, "T_world_camera": np.repeat(np.eye(4)[None], len(t), axis=0)},
             "gaze": {"t_pupil_s": t, "target_point_world_m": point, "in_saccade": np.zeros(len(t), bool)}}
    return res, truth


def test_write_report_writes_figures_tables_and_json(tmp_path):
    res, truth = full_result()
    arm = ArmTrack(T0 + np.array([0.0, 4.0, 30.0]), np.array([[0.2, -0.3, 0.5], [0.3, -0.35, 0.21],
                                                                [0.3, -0.35, 0.21]]), np.tile([1.0, 0, 0], (3, 1)))
    delivery = GoalDelivery(1, "group:box", T0 + 3.5, sent=True, lateness_s=0.002, reached=True, reach_time_s=1.2,
                            reached_position_m=(0.3, -0.35, 0.21), reached_orientation_wxyz=quat_wxyz(R_BOX))
    report = write_report(res, tmp_path / "report", ground_truth=truth, arm=arm, deliveries=[delivery], title="t")
    for name in ("timeline", "eye events"):
        image = cv2.imread(str(report.figures[name]))
        assert image is not None and image.shape[1] >= 1200 and image.shape[0] >= 500
    text = report.markdown.read_text(encoding="utf-8")
    assert "Accuracy against ground truth" in text and "The arm" in text and "Timing" in text
    assert "depth.pldata: cut off" in text and "too fast" in text
    assert "![timeline](timeline.png)" in text
    tables = json.loads(report.json.read_text(encoding="utf-8"))
    assert tables["goal_accuracy"]["rows"][0]["position_error_m"] == pytest.approx(0.0, abs=1e-9)
    assert tables["arm"][0]["reached"] is True
    assert tables["eye_event_accuracy"]["commanded_commands_found"] == 1


def test_a_report_without_truth_or_data_still_draws(tmp_path):
    report = write_report(result(), tmp_path / "report")
    assert report.figures["timeline"].is_file() and report.figures["eye events"].is_file()
    text = report.markdown.read_text(encoding="utf-8")
    assert "Accuracy against ground truth" not in text and "The arm" not in text
    assert json.loads(report.json.read_text(encoding="utf-8"))["goals"] == []
