"""EyeEventDetector: Pupil datums at the edge, EyeStatus per gaze sample, latched flags, commands."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from shared.messages import EyeStatus
from pupil_plugin.core.blink_detector import Blink, DoubleBlink
from pupil_plugin.core.blink_profile import BlinkProfile
from pupil_plugin.core.camera import CameraIntrinsics
from pupil_plugin.core.command_gate import GateParams
from pupil_plugin.core.eye_events import (EyeEventDetector, GazeSample, InvalidDatum, PupilSample,
                                          gaze_sample_from_pupil, pupil_sample_from_pupil)
from pupil_plugin.core.fixation_detector import FixationParams, GazePoint
from pupil_plugin.core.pupil_blink_baseline import PupilConfidence
from test_eye_synthetic import BlinkSpec, GazeTrack, deliberate_double_blink, gaze_samples, openness_stream

MONO = {"topic": "gaze.3d.0.", "timestamp": 12.5, "confidence": 0.93, "norm_pos": [0.4, 0.6],
        "eye_center_3d": [20.0, 15.0, -20.0], "gaze_normal_3d": [0.0, 0.6, 0.8],
        "gaze_point_3d": [20.0, 315.0, 380.0], "base_data": []}
BINO = {"topic": "gaze.3d.01.", "timestamp": 3.0, "confidence": 0.9, "norm_pos": [0.5, 0.5],
        "eye_centers_3d": {"0": [20.0, 15.0, -20.0], "1": [-40.0, 15.0, -20.0]},
        "gaze_normals_3d": {"0": [0.1, 0.0, 0.995], "1": [-0.1, 0.0, 0.995]}}
PUPIL_2D = {"topic": "pupil.1.2d", "id": 1, "timestamp": 4.0, "confidence": 0.8, "method": "2d c++",
            "norm_pos": [0.5, 0.5], "diameter": 30.0,
            "ellipse": {"center": [96.5, 80.25], "axes": [30.0, 32.0], "angle": 10.0}}


def test_monocular_gaze_is_converted_to_metres_and_a_unit_normal():
    g = gaze_sample_from_pupil(MONO)
    assert isinstance(g, GazeSample) and isinstance(g, GazePoint)
    assert g.t_pupil_s == 12.5 and g.confidence == 0.93 and g.norm_pos == (0.4, 0.6)
    assert g.eye_center_m == pytest.approx((0.020, 0.015, -0.020))
    assert g.gaze_normal == pytest.approx((0.0, 0.6, 0.8))


def test_binocular_gaze_uses_the_cyclopean_ray():
    g = gaze_sample_from_pupil(BINO)
    assert g.eye_center_m == pytest.approx((-0.010, 0.015, -0.020))
    assert g.gaze_normal == pytest.approx((0.0, 0.0, 1.0))


def test_2d_gaze_has_no_ray():
    g = gaze_sample_from_pupil({"topic": "gaze.2d.0.", "timestamp": 1.0, "confidence": 0.7, "norm_pos": [0.1, 0.2]})
    assert g and g.gaze_normal is None and g.eye_center_m is None


@pytest.mark.parametrize("change, word", [({"timestamp": math.nan}, "timestamp"), ({"confidence": 1.5}, "confidence"),
                                          ({"norm_pos": [0.1]}, "norm_pos"), ({"norm_pos": "ab"}, "norm_pos"),
                                          ({"gaze_normal_3d": [0, 0, math.inf]}, "gaze_normal_3d"),
                                          ({"confidence": True}, "confidence")])
def test_bad_gaze_datums_are_values_not_exceptions(change, word):
    bad = gaze_sample_from_pupil({**MONO, **change})
    assert isinstance(bad, InvalidDatum) and not bad and word in bad.reason
    assert not gaze_sample_from_pupil(["not", "a", "dict"])


def test_zero_gaze_normal_means_no_ray():
    g = gaze_sample_from_pupil({**MONO, "gaze_normal_3d": [0.0, 0.0, 0.0]})
    assert g and g.gaze_normal is None


def test_pupil_datum_conversion():
    p = pupil_sample_from_pupil(PUPIL_2D)
    assert isinstance(p, PupilSample) and isinstance(p, PupilConfidence)
    assert (p.topic, p.eye_id, p.t_pupil_s, p.confidence, p.centre_px) == ("pupil.1.2d", 1, 4.0, 0.8, (96.5, 80.25))
    no_id = {k: v for k, v in PUPIL_2D.items() if k != "id"}
    assert pupil_sample_from_pupil(no_id).eye_id == 1
    for bad in ({**PUPIL_2D, "topic": "gaze.3d.0."}, {**PUPIL_2D, "id": 3}, {**PUPIL_2D, "ellipse": None},
                {**PUPIL_2D, "timestamp": "x"}, 42):
        result = pupil_sample_from_pupil(bad)
        assert isinstance(result, InvalidDatum) and result.reason


def _command_stream(rng, n=3):
    starts, targets, blinks, t = [0.0], [rng.uniform(0.3, 0.7, 2)], [], 0.0
    for _ in range(n):
        pair = deliberate_double_blink(t + 1.5, rng)
        blinks += pair
        t = pair[1].end_s + 1.0
        starts.append(t)
        targets.append(rng.uniform(0.3, 0.7, 2))
    times = np.arange(0.0, t + 0.5, 1 / 120)
    track = GazeTrack(np.array(starts), np.array(targets))
    return openness_stream(times, blinks, rng), gaze_samples(times, track, blinks, rng), blinks


def test_statuses_one_per_gaze_sample_with_flags_latched_once():
    rng = np.random.default_rng(0)
    openness, gazes, blinks = _command_stream(rng)
    out = EyeEventDetector(tracker_id="alice", unix_minus_pupil_s=1.7e9).update(openness, gazes)
    assert len(out.statuses) == len(gazes)
    assert all(isinstance(s, EyeStatus) and s.tracker_id == "alice" for s in out.statuses)
    assert sum(s.blink for s in out.statuses) == len(blinks)
    assert sum(s.double_blink for s in out.statuses) == 3
    assert sum(s.command for s in out.statuses) == 3 == len(out.commands)
    assert [type(e) for e in out.blink_events].count(DoubleBlink) == 3
    assert out.statuses[0].t_unix_ns == round((gazes[0].t_pupil_s + 1.7e9) * 1e9)
    # a command flag comes after its double blink flag
    first_double = next(i for i, s in enumerate(out.statuses) if s.double_blink)
    first_command = next(i for i, s in enumerate(out.statuses) if s.command)
    assert first_command > first_double
    closed = [s for s in out.statuses if s.is_closed]
    assert closed and all(s.openness < 0.5 for s in closed)
    assert any(s.is_fixating for s in out.statuses) and all(s.dispersion >= 0 for s in out.statuses)


def test_batched_and_one_by_one_feeding_agree():
    rng = np.random.default_rng(1)
    openness, gazes, _ = _command_stream(rng, n=2)
    whole = EyeEventDetector().update(openness, gazes)
    parts = EyeEventDetector()
    statuses = []
    for k in range(0, len(gazes), 4):  # world frames of 4 gaze samples, openness for the same span
        t0, t1 = gazes[k].t_pupil_s, gazes[min(k + 4, len(gazes) - 1)].t_pupil_s
        batch_o = [s for s in openness if t0 <= s.t_pupil_s < t1 or (k + 4 >= len(gazes) and s.t_pupil_s >= t0)]
        statuses += parts.update(batch_o, gazes[k:k + 4]).statuses
    assert [s.command for s in statuses] == [s.command for s in whole.statuses]


def test_without_3d_gaze_the_last_ray_is_repeated():
    d = EyeEventDetector()
    first, _ = d.add_gaze(GazeSample(0.0, (0.5, 0.5), 0.9))
    assert first.gaze_normal == (0.0, 0.0, 1.0) and first.eye_center_m == (0.0, 0.0, 0.0)
    d.add_gaze(GazeSample(0.01, (0.5, 0.5), 0.9, (0.0, 0.6, 0.8), (0.02, 0.015, -0.02)))
    later, _ = d.add_gaze(GazeSample(0.02, (0.5, 0.5), 0.9))
    assert later.gaze_normal == pytest.approx((0.0, 0.6, 0.8)) and later.eye_center_m == (0.02, 0.015, -0.02)


def test_openness_is_the_more_open_eye():
    rng = np.random.default_rng(2)
    times = np.arange(0.0, 0.5, 1 / 120)
    left = openness_stream(times, [], rng, eye_id=0)
    d = EyeEventDetector()
    d.update(left)
    status, _ = d.add_gaze(GazeSample(0.5, (0.5, 0.5), 0.9))
    assert status.openness > 0.9


def test_gate_disabled_profile_commands_on_every_double_blink():
    rng = np.random.default_rng(3)
    openness, gazes, _ = _command_stream(rng, n=2)
    out = EyeEventDetector(BlinkProfile(gate=GateParams(enabled=False))).update(openness, gazes)
    assert len(out.commands) == 2 and all("gate disabled" in c.reason for c in out.commands)


def test_reset_refuses_pending_double_blinks():
    d = EyeEventDetector()
    d.gate.add_blink_events([DoubleBlink(Blink(1.0, 1.1), Blink(1.3, 1.4))], 1.4)
    refused = d.reset(1.5, "recording changed")
    assert len(refused) == 1 and not refused[0] and refused[0].reason == "recording changed"


def _triple_blink_stream(rng):
    """Fixating one target; a commanded double blink at 1.5 s and a third closure right after it."""
    pair = deliberate_double_blink(1.5, rng)
    third = BlinkSpec(pair[1].end_s + 0.15, 0.08, 0.1, 0.1)
    times = np.arange(0.0, third.end_s + 1.5, 1 / 120)
    track = GazeTrack(np.array([0.0]), np.array([[0.5, 0.5]]))
    blinks = [*pair, third]
    return openness_stream(times, blinks, rng), gaze_samples(times, track, blinks, rng), third


def test_a_triple_blink_is_no_command_even_when_the_third_closure_falls_in_a_data_gap():
    rng = np.random.default_rng(8)
    openness, gazes, third = _triple_blink_stream(rng)
    seen = EyeEventDetector().update(openness, gazes)
    assert seen.commands == ()  # the third closure seen: not a command
    # The eye stream drops out over the third closure (the eye process stalled), gaze goes on: still no command.
    gap = [s for s in openness if not third.start_s - 0.05 <= s.t_pupil_s <= third.end_s + 0.2]
    out = EyeEventDetector().update(gap, gazes)
    assert out.commands == () and any("reset" in d.reason for d in out.decisions)


def test_commands_work_again_after_pupil_time_is_set_back():
    rng = np.random.default_rng(3)
    openness, gazes, _ = _command_stream(rng, n=1)
    detector = EyeEventDetector()
    first = detector.update([dataclasses.replace(s, t_pupil_s=s.t_pupil_s + 1000.0) for s in openness],
                            [dataclasses.replace(g, t_pupil_s=g.t_pupil_s + 1000.0) for g in gazes])
    assert len(first.commands) == 1
    again = detector.update(openness, gazes)  # the same detector, Pupil time now 1000 s earlier
    assert len(again.commands) == 1 and again.commands[0].t_pupil_s < 100


def test_add_gaze_rejects_wrong_types():
    with pytest.raises(ValueError, match="GazeSample"):
        EyeEventDetector().add_gaze(MONO)


def test_openness_from_recorded_frames_matches_datums_by_time():
    from pupil_plugin.core.eye_events import openness_from_eye_frames
    from test_eye_synthetic import EyeGeometry, render_eye

    g, rng = EyeGeometry(), np.random.default_rng(4)
    image = render_eye(g, g.lid_row(1.0), rng)
    bgr = np.repeat(image[:, :, None], 3, axis=2)
    frames = [(1.0, image), (1.01, bgr), (1.02, image), (1.03, image)]
    datum = lambda t, eye, topic, centre, conf: {"topic": topic, "id": eye, "timestamp": t, "confidence": conf,
                                                 "ellipse": {"center": centre, "axes": [60, 60], "angle": 0}}
    datums = [datum(1.0, 0, "pupil.0.2d", [200, 210], 0.95), datum(1.0, 0, "pupil.0.3d", [5, 5], 0.95),
              datum(1.0101, 0, "pupil.0.2d", [201, 211], 0.9), datum(1.02, 1, "pupil.1.2d", [9, 9], 0.9),
              {"topic": "pupil.0.2d", "broken": True}]
    out = list(openness_from_eye_frames(frames, datums, eye_id=0))
    assert [s.centre_px for s in out] == [(200, 210), (201, 211), (201, 211), (201, 211)]
    assert [s.centre_held for s in out] == [False, False, True, True]  # no eye0 datum near 1.02 and 1.03
    assert all(not s.is_closed for s in out)
    only_3d = [d for d in datums[:2] if "3d" in d["topic"]]
    assert list(openness_from_eye_frames(frames[:1], only_3d, eye_id=0))[0].centre_px == (5, 5)


def test_on_the_simulators_eye_video_commanded_double_blinks_become_commands():
    # The simulator's eye camera, blink kinematics and Pupil datums; its closure intervals are the oracle.
    from pupil_plugin.core.blink_detector import score_intervals
    from pupil_plugin.simulator.blinks import closure_at, closure_intervals, commanded_double_blink
    from pupil_plugin.simulator.eye_camera import EyeCamera
    from pupil_plugin.simulator.gaze import Fixation, GazeNoise, gaze_datums, gaze_trace, observe_pupil, pupil_datums
    from pupil_plugin.simulator.head_motion import TABLE_CENTER_M, StaticHead, default_head_pose
    from pupil_plugin.simulator.world_camera import d435
    from pupil_plugin.core.eye_events import openness_from_eye_frames

    rng = np.random.default_rng(7)
    t = np.arange(0.0, 16.0, 1 / 120)
    fixations = [Fixation(4.0 * k, 4.0 * (k + 1), TABLE_CENTER_M + [0.3 * k - 0.45, 0.1 * (k % 2), 0.0], f"t{k}")
                 for k in range(4)]
    blinks = [b for k in range(4) for b in commanded_double_blink(4.0 * k + 1.8, rng=rng, group=k)]
    camera, noise = EyeCamera(0, resolution=192, seed=7), GazeNoise()
    trace = gaze_trace(t, StaticHead(default_head_pose(2.0)).T_world_camera(t), fixations,
                       eye_center_camera_m=camera.eye_center_camera_m, noise=noise, rng=rng)
    closure = closure_at(t, blinks)
    observed = observe_pupil(camera, trace, closure, noise=noise, rng=rng)
    datums_2d, datums_3d = pupil_datums(camera, observed, t)
    frames = ((t[i], camera.render(observed.projection, closure, i, noise_index=i)) for i in range(len(t)))
    openness = [s for s in openness_from_eye_frames(frames, datums_2d, eye_id=0) if s]
    gaze = [g for g in map(gaze_sample_from_pupil, gaze_datums(camera, datums_3d, d435().color)) if g]
    out = EyeEventDetector().update(openness, gaze)
    detected = [(e.onset_s, e.offset_s) for e in out.blink_events if isinstance(e, Blink)]
    score = score_intervals(detected, closure_intervals(blinks))
    assert score.recall == 1.0 and score.precision == 1.0
    tolerance = 1 / 120 + 0.010  # one eye frame + 10 ms
    assert np.max(np.abs(score.onset_errors_s)) <= tolerance and np.max(np.abs(score.offset_errors_s)) <= tolerance
    assert len(out.commands) == 4
    for command, k in zip(out.commands, range(4)):
        assert abs(command.double_blink.first.onset_s - blinks[2 * k].t_half_closed_s) < 0.02


def test_angular_fixation_waits_for_the_world_intrinsics_then_decides():
    world = CameraIntrinsics(640, 360, np.array([[450.0, 0, 320.0], [0, 450.0, 180.0], [0, 0, 1]]), np.zeros(5))
    detector = EyeEventDetector(BlinkProfile(fixation=FixationParams(method="angular")))
    rng = np.random.default_rng(11)
    still = [GazeSample(float(t), tuple(0.5 + rng.normal(0, 0.002, 2)), 0.95) for t in np.arange(0.0, 1.5, 1 / 120)]
    before = [detector.add_gaze(g)[0] for g in still[:150]]
    assert not any(s.is_fixating for s in before)
    assert "intrinsics" in detector.fixation_state.reason and math.isnan(detector.fixation_state.dispersion_deg)
    detector.set_world_intrinsics(world)
    after = [detector.add_gaze(g)[0] for g in still[150:]]
    assert all(s.is_fixating for s in after)
    assert 0.0 < detector.fixation_state.dispersion_deg < 3.0
    with pytest.raises(ValueError, match="CameraIntrinsics"):
        detector.set_world_intrinsics(None)
