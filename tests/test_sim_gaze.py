"""Gaze model and Pupil datums: rays hit their targets within the configured noise; datums as Capture writes them."""

from __future__ import annotations

import msgpack
import numpy as np
import pytest

from pupil_plugin.core.camera import CameraIntrinsics
from pupil_plugin.core.eye_events import gaze_sample_from_pupil
from pupil_plugin.simulator.blinks import Blink, closure_at
from pupil_plugin.simulator.eye_camera import EyeCamera
from pupil_plugin.simulator.head_motion import EYE_CENTER_CAMERA_M
from pupil_plugin.simulator.gaze import (
    GAZE_DEPTH_MM,
    Fixation,
    GazeNoise,
    check_fixations,
    gaze_datums,
    gaze_trace,
    observe_pupil,
    pupil_datums,
    rotate_by_offsets,
)
from shared.geometry import matrix_from_rotvec, transform_from

RATE_HZ = 120.0
WORLD = CameraIntrinsics.from_fov(1280, 720, 69.4, D=[0.12, -0.25, 0.001, -0.001, 0.1])


def _static_pose(n, *, position=(0.0, 0.0, 0.0)):
    # Camera looking along world +x from a head 1 m away: a fixed, non-trivial rotation.
    R = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    return np.repeat(transform_from(R, position)[None], n, axis=0)


def _targets(rng, k, *, distance=1.2):
    # Points in front of that camera (world +x), spread over ±20° — the kind of targets a table gives.
    yaw, pitch = rng.uniform(-0.35, 0.35, k), rng.uniform(-0.3, 0.3, k)
    return np.column_stack([distance * np.ones(k), distance * np.tan(yaw), distance * np.tan(pitch)])


def _fixations(rng, *, count=10, seconds=3.0, t0=0.0, calibration_every=None):
    points = _targets(rng, count)
    return [Fixation(t0 + i * seconds, t0 + (i + 1) * seconds, p, f"marker:{i}",
                     calibration=0 if calibration_every is None else i // calibration_every)
            for i, p in enumerate(points)]


def _world_ray(datum, T_world_camera, *, min_confidence=0.6):
    """(origin_m, unit direction) of a gaze datum in the world frame, parsed by the pipeline's own edge parser;
    None for a datum the pipeline would not use."""
    sample = gaze_sample_from_pupil(datum)
    if not sample or sample.gaze_normal is None or sample.confidence < min_confidence:
        return None
    R, t = T_world_camera[:3, :3], T_world_camera[:3, 3]
    return R @ np.array(sample.eye_center_m) + t, R @ np.array(sample.gaze_normal)


def _times(seconds, t0=0.0):
    return t0 + np.arange(int(seconds * RATE_HZ)) / RATE_HZ


def _angle_to_targets(trace, T_world_camera):
    """Angle between each reported normal and the eye→target direction, computed independently (world frame)."""
    targets = np.array([f.target_world_m for f in trace.fixations])[trace.fixation_index]
    eye_world = np.einsum("nij,j->ni", T_world_camera[:, :3, :3], trace.eye_center_camera_m) + T_world_camera[:, :3, 3]
    to_target = targets - eye_world
    to_target /= np.linalg.norm(to_target, axis=1, keepdims=True)
    normal_world = np.einsum("nij,nj->ni", T_world_camera[:, :3, :3], trace.reported_normal_camera)
    cross = np.linalg.norm(np.cross(to_target, normal_world), axis=1)
    return np.arctan2(cross, np.einsum("ij,ij->i", to_target, normal_world))


@pytest.mark.parametrize("jitter_deg", [0.5, 1.0, 2.0])
def test_reported_rays_hit_their_targets_within_the_configured_noise(jitter_deg):
    rng = np.random.default_rng(11)
    t = _times(60.0)
    T = _static_pose(len(t))
    fixations = _fixations(rng, count=20)
    noise = GazeNoise(jitter_deg=jitter_deg, drift_deg=0.0)
    trace = gaze_trace(t, T, fixations, eye_center_camera_m=EYE_CENTER_CAMERA_M[0], noise=noise, rng=rng)
    angle = _angle_to_targets(trace, T)[~trace.in_saccade]
    rms = np.degrees(np.sqrt(np.mean(angle ** 2)))
    assert rms == pytest.approx(jitter_deg, rel=0.05)
    # Isotropic 2D Gaussian: P(angle > 3 RMS) = exp(-9) ≈ 1e-4.
    assert np.mean(np.degrees(angle) > 3 * jitter_deg) < 1e-3
    np.testing.assert_allclose(trace.angular_error_rad[~trace.in_saccade], angle, atol=1e-9)


def test_noise_free_rays_pass_through_their_targets_while_the_head_moves():
    rng = np.random.default_rng(12)
    t = _times(20.0)
    T = _static_pose(len(t))
    # A slow head turn and sway: 10° about world z and 5 cm sideways over the run.
    for k, tk in enumerate(t):
        R = matrix_from_rotvec([0.0, 0.0, np.radians(10.0) * tk / t[-1]]) @ T[k, :3, :3]
        T[k] = transform_from(R, (0.0, 0.05 * tk / t[-1], 0.0))
    fixations = _fixations(rng, count=5, seconds=4.0)
    noise = GazeNoise(jitter_deg=0.0, drift_deg=0.0)
    trace = gaze_trace(t, T, fixations, eye_center_camera_m=EYE_CENTER_CAMERA_M[0], noise=noise, rng=rng)
    angle = _angle_to_targets(trace, T)[~trace.in_saccade]
    assert np.max(angle) < 1e-9


def test_drift_and_calibration_bias_add_up_in_quadrature():
    rng = np.random.default_rng(13)
    t = _times(600.0)
    T = _static_pose(len(t))
    fixations = _fixations(rng, count=200, calibration_every=4)
    noise = GazeNoise(jitter_deg=0.6, drift_deg=0.8, drift_tau_s=2.0, calibration_bias_deg=0.5)
    trace = gaze_trace(t, T, fixations, eye_center_camera_m=EYE_CENTER_CAMERA_M[0], noise=noise, rng=rng)
    rms = np.degrees(np.sqrt(np.mean(trace.angular_error_rad[~trace.in_saccade] ** 2)))
    assert rms == pytest.approx(noise.total_rms_deg, rel=0.12)


def test_drift_is_slow():
    rng = np.random.default_rng(14)
    t = _times(120.0)
    T = _static_pose(len(t))
    fixations = [Fixation(0.0, 120.0, _targets(rng, 1)[0], "marker:0")]
    noise = GazeNoise(jitter_deg=0.0, drift_deg=1.0, drift_tau_s=20.0)
    trace = gaze_trace(t, T, fixations, eye_center_camera_m=EYE_CENTER_CAMERA_M[0], noise=noise, rng=rng)
    step = np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", trace.reported_normal_camera[1:],
                                                  trace.reported_normal_camera[:-1]), -1, 1)))
    # An OU step over dt has std sigma*sqrt(2 dt / tau): ~0.01° here, far below the 1° RMS excursion.
    assert np.percentile(step, 99) < 0.1
    assert np.degrees(trace.angular_error_rad).max() > 0.3


def test_saccades_follow_the_main_sequence():
    rng = np.random.default_rng(15)
    t = _times(4.0)
    T = _static_pose(len(t))
    a, b = np.array([1.2, -0.2, 0.0]), np.array([1.2, 0.2, 0.0])  # ~19° apart
    fixations = [Fixation(0.0, 2.0, a, "a"), Fixation(2.0, 4.0, b, "b")]
    trace = gaze_trace(t, T, fixations, eye_center_camera_m=(0.0, 0.0, 0.0),
                       noise=GazeNoise(jitter_deg=0.0, drift_deg=0.0), rng=rng)
    amplitude_deg = np.degrees(np.arccos(a @ b / (np.linalg.norm(a) * np.linalg.norm(b))))
    expected_s = 0.021 + 0.0022 * amplitude_deg
    assert trace.in_saccade.sum() / RATE_HZ == pytest.approx(expected_s, abs=1.5 / RATE_HZ)
    assert np.all(trace.fixation_index[t >= 2.0] == 1) and np.all(trace.fixation_index[t < 2.0] == 0)
    # The eye moves monotonically from a to b.
    to_b = trace.true_normal_camera @ (trace.true_normal_camera[-1])
    assert np.all(np.diff(to_b[trace.in_saccade]) > 0)


def _simulate(seconds=10.0, *, blinks=(), noise=GazeNoise(), eye_id=0, seed=21):
    rng = np.random.default_rng(seed)
    t = _times(seconds, t0=500.0)
    T = _static_pose(len(t))
    fixations = _fixations(rng, count=int(seconds // 2), seconds=2.0, t0=500.0)
    cam = EyeCamera(eye_id)
    trace = gaze_trace(t, T, fixations, eye_center_camera_m=cam.eye_center_camera_m, noise=noise, rng=rng)
    closure = closure_at(t, list(blinks))
    obs = observe_pupil(cam, trace, closure, noise=noise, rng=rng)
    d2, d3 = pupil_datums(cam, obs, t)
    gaze = gaze_datums(cam, d3, WORLD)
    return cam, trace, obs, d2, d3, gaze, T


def test_datums_have_capture_topics_fields_and_msgpack_native_values():
    cam, trace, obs, d2, d3, gaze, _ = _simulate(4.0)
    assert len(d2) == len(d3) == len(gaze) == len(trace)
    assert {d["topic"] for d in d2} == {"pupil.0.2d"} and {d["method"] for d in d2} == {"2d c++"}
    assert {d["topic"] for d in d3} == {"pupil.0.3d"} and all("3d" in d["method"] for d in d3)
    assert {g["topic"] for g in gaze} == {"gaze.3d.0."}
    for key in ("id", "topic", "method", "timestamp", "confidence", "diameter", "norm_pos", "ellipse"):
        assert key in d2[0]
    for key in ("sphere", "projected_sphere", "circle_3d", "diameter_3d", "model_confidence", "theta", "phi",
                "location", "norm_pos"):
        assert key in d3[0]
    for key in ("eye_center_3d", "gaze_normal_3d", "gaze_point_3d", "norm_pos", "confidence", "timestamp",
                "base_data"):
        assert key in gaze[0]
    assert gaze[0]["base_data"][0] is d3[0]
    assert d3[0]["sphere"]["radius"] == pytest.approx(10.392304845413264)
    for datum in (d2[5], d3[5], gaze[5]):
        assert msgpack.unpackb(msgpack.packb(datum, use_bin_type=True), raw=False) == datum
    np.testing.assert_allclose([d["timestamp"] for d in gaze], trace.t_pupil_s)


def test_gaze_point_is_500_mm_along_the_normal_and_norm_pos_has_a_bottom_left_origin():
    _, trace, _, _, _, gaze, _ = _simulate(4.0)
    for g in gaze[::37]:
        centre, normal, point = (np.array(g[k]) for k in ("eye_center_3d", "gaze_normal_3d", "gaze_point_3d"))
        np.testing.assert_allclose(point, centre + GAZE_DEPTH_MM * normal, atol=1e-9)
        np.testing.assert_allclose(centre, np.array(EYE_CENTER_CAMERA_M[0]) * 1000, atol=1e-9)
        px = WORLD.project(point[None] / 1000.0)[0]  # independent projection (metres, distorted)
        np.testing.assert_allclose(g["norm_pos"], (px[0] / 1280, 1 - px[1] / 720), atol=1e-9)
    # A gaze above the image centre (camera y < 0) has norm_pos y above 0.5.
    up = [g for g in gaze if g["gaze_normal_3d"][1] < -0.1]
    assert up and all(g["norm_pos"][1] > 0.5 for g in up)


def test_gaze_datums_read_back_as_rays_that_hit_the_targets():
    noise = GazeNoise(jitter_deg=1.0, drift_deg=0.0)
    _, trace, _, _, _, gaze, T = _simulate(10.0, noise=noise)
    errors, refused = [], 0
    for i in range(0, len(gaze), 7):
        if trace.in_saccade[i]:
            continue
        ray = _world_ray(gaze[i], T[i])
        if ray is None:  # a glare-like confidence dip
            refused += 1
            continue
        origin, direction = ray
        target = trace.fixations[trace.fixation_index[i]].target_world_m
        along = (target - origin) @ direction
        miss = np.linalg.norm(target - (origin + along * direction))
        errors.append(miss / along)
    assert refused < 0.02 * len(errors)
    rms_deg = np.degrees(np.sqrt(np.mean(np.square(np.arcsin(errors)))))
    assert rms_deg == pytest.approx(1.0, rel=0.15)


def test_confidence_falls_to_zero_while_the_lid_is_closed():
    blink = Blink(503.0, 0.1, 0.2, 0.1)
    _, trace, obs, d2, d3, gaze, _ = _simulate(8.0, blinks=[blink], noise=GazeNoise(confidence_dips_per_s=0.0))
    t = trace.t_pupil_s
    closed = (t >= blink.t_closed_s) & (t < blink.t_reopening_s)
    open_ = (t < blink.t_start_s - 0.05) | (t > blink.t_end_s + 0.05)
    conf = obs.confidence_2d
    assert np.median(conf[open_]) > 0.9 and conf[open_].min() > 0.85
    assert np.all(conf[closed] <= 0.3) and np.mean(conf[closed] == 0.0) > 0.8
    lost = [i for i in np.flatnonzero(closed) if conf[i] == 0.0]
    for i in lost:
        assert d2[i]["ellipse"]["center"] == [0.0, 0.0] and d2[i]["norm_pos"] == [0.0, 1.0]
        assert d3[i]["theta"] == 0.0 and d3[i]["phi"] == 0.0 and d3[i]["model_confidence"] == 0.0
        assert d3[i]["circle_3d"]["normal"] == [0.0, 0.0, 0.0]
        assert gaze[i]["confidence"] == 0.0 and gaze[i]["gaze_normal_3d"] == [0.0, 0.0, 0.0]
        assert _world_ray(gaze[i], np.eye(4), min_confidence=0.0) is None
    # Confidence comes down while the lid moves, not only once it is shut.
    closing = (t > blink.t_start_s) & (t < blink.t_closed_s)
    assert conf[closing].min() < 0.5 < conf[closing].max()


def test_open_eye_2d_centre_is_the_rendered_pupil_and_3d_angles_match_the_normal():
    _, trace, obs, d2, d3, _, _ = _simulate(4.0)
    np.testing.assert_allclose([d["ellipse"]["center"] for d in d2], obs.projection.pupil_center_px, atol=1.0)
    for d in d3[::50]:
        n = np.array(d["circle_3d"]["normal"])
        # pye3d's cart2sph on its y-up internal normal (x, -y, z).
        assert d["phi"] == pytest.approx(np.arctan2(n[2], n[0]))
        assert d["theta"] == pytest.approx(np.arccos(-n[1]))
        assert n[2] < 0  # the pupil faces the eye camera


def test_eye1_has_its_own_topics_and_centre():
    _, _, _, d2, d3, gaze, _ = _simulate(2.0, eye_id=1)
    assert d2[0]["topic"] == "pupil.1.2d" and d3[0]["id"] == 1 and gaze[0]["topic"] == "gaze.3d.1."
    np.testing.assert_allclose(gaze[0]["eye_center_3d"], (-40.0, 15.0, -20.0), atol=1e-9)


def test_deterministic_for_a_seed():
    a = _simulate(2.0, seed=3)[5]
    b = _simulate(2.0, seed=3)[5]
    assert a == b


def test_rotate_by_offsets_rotates_by_the_offset_norm():
    rng = np.random.default_rng(0)
    d = rng.normal(size=(100, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    offsets = rng.normal(0, 0.05, (100, 2))
    out = rotate_by_offsets(d, offsets)
    np.testing.assert_allclose(np.linalg.norm(out, axis=1), 1.0)
    np.testing.assert_allclose(np.arccos(np.clip(np.einsum("ij,ij->i", d, out), -1, 1)),
                               np.linalg.norm(offsets, axis=1), atol=1e-9)


def test_bad_inputs_raise():
    rng = np.random.default_rng(0)
    t = _times(1.0)
    T = _static_pose(len(t))
    fix = [Fixation(0.0, 1.0, (1.0, 0.0, 0.0), "a")]
    with pytest.raises(ValueError):
        gaze_trace(t, T[:-1], fix, eye_center_camera_m=(0, 0, 0), rng=rng)
    with pytest.raises(ValueError):
        gaze_trace(t[::-1], T, fix, eye_center_camera_m=(0, 0, 0), rng=rng)
    with pytest.raises(ValueError):
        gaze_trace(t, T, fix, eye_center_camera_m=(0, np.nan, 0), rng=rng)
    with pytest.raises(ValueError):
        check_fixations([])
    with pytest.raises(ValueError, match="overlap"):
        check_fixations([Fixation(0.0, 2.0, (1, 0, 0), "a"), Fixation(1.0, 3.0, (1, 0, 0), "b")])
    with pytest.raises(ValueError):
        Fixation(1.0, 1.0, (1, 0, 0), "a")
    with pytest.raises(ValueError):
        Fixation(0.0, 1.0, (1, np.inf, 0), "a")
    with pytest.raises(ValueError):
        Fixation(0.0, 1.0, (1, 0, 0), 7)
    with pytest.raises(ValueError):
        GazeNoise(jitter_deg=-1.0)
    with pytest.raises(ValueError):
        GazeNoise(drift_tau_s=0.0)
    cam = EyeCamera(0)
    trace = gaze_trace(t, T, fix, eye_center_camera_m=cam.eye_center_camera_m, rng=rng)
    with pytest.raises(ValueError):
        observe_pupil(cam, trace, np.zeros(3), rng=rng)
    with pytest.raises(ValueError):
        gaze_datums(cam, [{}], world_intrinsics="intrinsics")
    assert gaze_datums(cam, [], WORLD) == []


def test_datums_built_in_chunks_equal_the_datums_built_at_once():
    cam, trace, obs, d2, d3, gaze, _ = _simulate(3.0)
    t = trace.t_pupil_s
    parts_2d, parts_3d = [], []
    for start in range(0, len(t), 97):
        a, b = pupil_datums(cam, obs.take(slice(start, start + 97)), t[start:start + 97])
        parts_2d += a
        parts_3d += b
    assert parts_2d == d2 and parts_3d == d3
    assert len(obs.take(np.array([0, 5, 9]))) == 3
