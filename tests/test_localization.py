"""HeadsetLocalizer on simulator frames: the pose, the fallbacks, the gates, bad input, tracking and smoothing."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from pupil_plugin.core.camera import CameraIntrinsics
from pupil_plugin.core.localization import (
    HeadsetLocalizer,
    LocalizationResult,
    LocalizerParams,
    MarkerMap,
    NoEstimate,
    _matrix_from_rotvec,
    _Pinhole,
    _rotvec_from_matrix,
)
from pupil_plugin.core.markers import detect_markers, make_aruco_detector
from pupil_plugin.core.workspace import default_workspace_path, load_workspace
from pupil_plugin.simulator.depth_noise import DepthNoise
from pupil_plugin.simulator.head_motion import SwayingHead, default_head_pose
from pupil_plugin.simulator.render_world import WorldRenderer
from pupil_plugin.simulator.scene import default_scene_path, load_scene
from pupil_plugin.simulator.world_camera import d435
from shared.geometry import rotation_angle_between

WORKSPACE = load_workspace(default_workspace_path())
CAMERA = d435((1280, 720))
INTRINSICS = CAMERA.color


@pytest.fixture(scope="module")
def renderer():
    return WorldRenderer(load_scene(default_scene_path()), INTRINSICS, depth=CAMERA.depth,
                         rng=np.random.default_rng(11))


@pytest.fixture(scope="module")
def frames(renderer):
    head = SwayingHead(default_head_pose(2.0), rng=np.random.default_rng(3))
    return [renderer.render(head.T_world_camera(i / 30)) for i in range(6)]


def errors(result, T_true):
    translation = np.linalg.norm(result.T_world_camera[:3, 3] - T_true[:3, 3])
    rotation = np.degrees(rotation_angle_between(result.T_world_camera[:3, :3], T_true[:3, :3]))
    return translation, rotation


def run(localizer, frames, depth=True):
    return [localizer.update(f.bgr, f.depth_m if depth else None, i / 30) for i, f in enumerate(frames)]


def subset_map(ids):
    full = MarkerMap.from_workspace(WORKSPACE)
    keep = np.isin(full.ids, ids)
    return MarkerMap(full.ids[keep], full.corners_world_m[keep], full.dictionary, full.other_marker_size_m)


# --- good frames ------------------------------------------------------------------------------------


@pytest.mark.parametrize("method", ["fused", "horn", "pnp"])
def test_every_method_localises_the_camera(frames, method):
    localizer = HeadsetLocalizer(WORKSPACE, INTRINSICS, LocalizerParams(method=method))
    for result, frame in zip(run(localizer, frames), frames):
        assert isinstance(result, LocalizationResult) and result, getattr(result, "reason", "")
        assert result.method == method
        translation, rotation = errors(result, frame.T_world_camera)
        assert translation < 0.005 and rotation < 0.2
        assert len(result.markers_used) >= 12
        assert result.reprojection_rms_px < 1.0
        if method != "pnp":
            assert 0 < result.residual_rms_m < 0.01


def test_tracking_replaces_full_frame_detection_after_the_first_frame(frames):
    results = run(HeadsetLocalizer(WORKSPACE, INTRINSICS), frames)
    assert results[0].detections.full_frame
    assert not any(r.detections.full_frame for r in results[1:])
    detector = make_aruco_detector(WORKSPACE.dictionary)
    for result, frame in zip(results, frames):
        full_frame = set(detect_markers(frame.bgr, detector).ids.tolist())
        assert full_frame <= set(result.detections.ids.tolist()) <= set(frame.markers.ids.tolist())


def test_without_depth_pnp_takes_over(frames):
    localizer = HeadsetLocalizer(WORKSPACE, INTRINSICS)
    for depth in (None, np.zeros_like(frames[0].depth_m), np.full_like(frames[0].depth_m, np.nan)):
        localizer.reset()
        result = localizer.update(frames[0].bgr, depth, 0.0)
        assert result and result.method == "pnp"
        assert errors(result, frames[0].T_world_camera)[0] < 0.005
        assert np.isnan(result.residual_rms_m)


def test_one_marker_with_depth_too_few_for_horn_uses_pnp(frames):
    frame = frames[0]
    depth = np.zeros_like(frame.depth_m)
    corners = frame.markers.corners_of(9)
    x0, y0 = np.floor(corners.min(axis=0)).astype(int) - 5
    x1, y1 = np.ceil(corners.max(axis=0)).astype(int) + 5
    depth[y0:y1, x0:x1] = frame.depth_m[y0:y1, x0:x1]
    localizer = HeadsetLocalizer(WORKSPACE, INTRINSICS, LocalizerParams(method="horn"))
    result = localizer.update(frame.bgr, depth, 0.0)
    assert result.method == "pnp" and errors(result, frame.T_world_camera)[0] < 0.005


def test_markers_outside_the_map_are_measured_for_the_pipeline(frames):
    frame = frames[0]
    result = HeadsetLocalizer(subset_map([3, 5, 8, 10]), INTRINSICS).update(frame.bgr, frame.depth_m, 0.0)
    assert result and sorted(result.markers_used) == [3, 5, 8, 10]
    assert result.rejected[9] == "not in the marker map"
    row = list(result.detections.ids).index(9)
    corners_world = result.corners_camera_m[row] @ result.T_world_camera[:3, :3].T + result.T_world_camera[:3, 3]
    np.testing.assert_allclose(corners_world, WORKSPACE.marker_corners_world(9), atol=0.01)


# --- wrong data does not give a wrong pose ------------------------------------------------------------


def test_a_misplaced_marker_is_rejected_and_the_pose_stays_right(frames):
    full = MarkerMap.from_workspace(WORKSPACE)
    corners = full.corners_world_m.copy()
    corners[full.index_of(8)] += (0.10, 0.0, 0.0)  # the map says 10 cm off
    wrong_map = MarkerMap(full.ids, corners, full.dictionary)
    for method in ("fused", "horn", "pnp"):
        result = HeadsetLocalizer(wrong_map, INTRINSICS, LocalizerParams(method=method)).update(
            frames[0].bgr, frames[0].depth_m, 0.0)
        assert result, result.reason
        assert 8 not in result.markers_used and "outlier" in result.rejected[8]
        translation, rotation = errors(result, frames[0].T_world_camera)
        assert translation < 0.005 and rotation < 0.2


def test_depth_from_the_wrong_scale_is_caught(frames):
    frame = frames[0]
    result = HeadsetLocalizer(WORKSPACE, INTRINSICS).update(frame.bgr, frame.depth_m * np.float32(1.25), 0.0)
    assert result
    translation, rotation = errors(result, frame.T_world_camera)
    assert translation < 0.005 and rotation < 0.2


def test_duplicated_ids_are_not_used(frames):
    frame = frames[0]
    bgr = frame.bgr.copy()
    corners = frame.markers.corners_of(7)
    x0, y0 = np.floor(corners.min(axis=0)).astype(int) - 8
    x1, y1 = np.ceil(corners.max(axis=0)).astype(int) + 8
    patch = bgr[y0:y1, x0:x1].copy()
    bgr[40:40 + patch.shape[0], 40:40 + patch.shape[1]] = patch  # a second marker 7 in the top-left corner
    result = HeadsetLocalizer(WORKSPACE, INTRINSICS).update(bgr, frame.depth_m, 0.0)
    assert result and 7 not in result.markers_used
    assert result.rejected[7] == "id seen more than once in the frame"
    assert np.sum(result.detections.ids == 7) == 2
    assert errors(result, frame.T_world_camera)[0] < 0.005


def test_no_markers_or_none_of_the_map():
    blank = np.full((720, 1280, 3), 90, np.uint8)
    result = HeadsetLocalizer(WORKSPACE, INTRINSICS).update(blank, np.zeros((720, 1280), np.float32), 0.0)
    assert isinstance(result, NoEstimate) and not result and result.reason == "no markers detected"


def test_markers_none_of_which_are_in_the_map(frames):
    result = HeadsetLocalizer(subset_map([30, 31, 32]), INTRINSICS).update(frames[0].bgr, frames[0].depth_m, 0.0)
    assert not result and "no usable map markers" in result.reason
    assert len(result.detections) >= 12 and result.rejected


def test_a_single_marker_needs_a_prior_to_resolve_its_ambiguity(frames):
    single = subset_map([9])
    localizer = HeadsetLocalizer(single, INTRINSICS, LocalizerParams(method="pnp"))
    result = localizer.update(frames[0].bgr, None, 0.0)
    if result:  # unambiguous view: then it must be right
        assert errors(result, frames[0].T_world_camera)[1] < 2.0
    else:
        assert "ambiguous" in result.reason
    # With a recent pose from the full map, the right solution is picked.
    full = HeadsetLocalizer(WORKSPACE, INTRINSICS, LocalizerParams(method="pnp"))
    prior = full.update(frames[0].bgr, None, 0.0)
    single_localizer = HeadsetLocalizer(single, INTRINSICS, LocalizerParams(method="pnp"))
    single_localizer._raw = list(full._raw)  # the same history
    result = single_localizer.update(frames[1].bgr, None, 1 / 30)
    assert prior and result
    translation, rotation = errors(result, frames[1].T_world_camera)
    assert rotation < 2.0 and translation < 0.05


@pytest.mark.parametrize("ids", [[9], [9, 12]])
def test_one_or_two_markers_with_depth_are_resolved_by_fusion(frames, ids):
    for frame in frames[:3]:
        result = HeadsetLocalizer(subset_map(ids), INTRINSICS).update(frame.bgr, frame.depth_m, 0.0)
        assert result and result.method == "fused", getattr(result, "reason", "")
        translation, rotation = errors(result, frame.T_world_camera)
        assert translation < 0.02 and rotation < 1.0


def _with_focal_off(intrinsics, factor):
    K = intrinsics.K.copy()
    K[0, 0] *= factor
    K[1, 1] *= factor
    return CameraIntrinsics(intrinsics.width, intrinsics.height, K, intrinsics.D)


def test_a_colour_calibration_the_image_and_depth_disagree_on_gives_no_pose(frames):
    # Focal length 5 % off: the fused pose fails the image's gate, and so does Horn's on its own. Before, Horn's
    # ungated pose went out (method "horn", 47 mm off, reprojecting 7 px off the image).
    wrong = _with_focal_off(INTRINSICS, 1.05)
    result = HeadsetLocalizer(WORKSPACE, wrong).update(frames[0].bgr, frames[0].depth_m, 0.0)
    assert isinstance(result, NoEstimate)
    assert "fused: reprojection error" in result.reason and "horn: reprojection error" in result.reason


def test_a_few_markers_depth_does_not_outvote_the_image_of_the_others(frames):
    # Depth on one marker only, and 4 cm too long (a reflective patch): its pose puts most of the other markers
    # where they are not seen, so the image decides (PnP on all of them), not that marker's depth.
    frame = frames[0]
    k = frame.markers.ids.tolist().index(6)
    inside = np.zeros(frame.depth_m.shape, np.uint8)
    cv2.fillConvexPoly(inside, np.round(frame.markers.corners_px[k]).astype(np.int32), 1)
    depth = np.where(inside > 0, frame.depth_m + 0.04, 0.0).astype(np.float32)
    result = HeadsetLocalizer(WORKSPACE, INTRINSICS).update(frame.bgr, depth, 0.0)
    assert result and result.method == "pnp" and len(result.markers_used) >= 12
    translation, rotation = errors(result, frame.T_world_camera)
    assert translation < 0.005 and rotation < 0.2


def test_horn_does_not_stand_in_for_a_failed_fused_pose_on_markers_in_a_row(frames, monkeypatch):
    # The fused refinement fails (forced here); Horn's own pose of two markers side by side is not trusted instead.
    from pupil_plugin.core import localization

    monkeypatch.setattr(localization, "_refine", lambda *args, **kwargs: None)
    row = HeadsetLocalizer(subset_map([3, 4]), INTRINSICS).update(frames[0].bgr, frames[0].depth_m, 0.0)
    assert isinstance(row, NoEstimate) and "did not converge" in row.reason and "in a row" in row.reason
    spread = HeadsetLocalizer(subset_map([3, 5, 8, 10]), INTRINSICS).update(frames[0].bgr, frames[0].depth_m, 0.0)
    assert spread and spread.method == "horn"  # spread out: Horn's pose, gated by the image, stands in
    assert errors(spread, frames[0].T_world_camera)[0] < 0.01


def test_horn_leaves_markers_in_a_row_to_pnp(frames):
    # Depth of two markers side by side fixes the rotation about their row only over a 5.6 cm lever arm.
    localizer = HeadsetLocalizer(subset_map([3, 4]), INTRINSICS, LocalizerParams(method="horn"))
    for i, frame in enumerate(frames):
        result = localizer.update(frame.bgr, frame.depth_m, i / 30)
        assert result and result.method == "pnp", getattr(result, "reason", "")
        translation, rotation = errors(result, frame.T_world_camera)
        assert translation < 0.02 and rotation < 0.5
    spread = HeadsetLocalizer(subset_map([3, 5, 8, 10]), INTRINSICS, LocalizerParams(method="horn"))  # the thesis four
    assert spread.update(frames[0].bgr, frames[0].depth_m, 0.0).method == "horn"  # spread out: Horn's own


@pytest.mark.parametrize(
    ("bgr", "depth", "t", "reason"),
    [
        (np.zeros((720, 1280, 3), np.float32), None, 0.0, "uint8"),
        (np.zeros((480, 640, 3), np.uint8), None, 0.0, "intrinsics are for 1280x720"),
        (np.zeros((720, 1280, 2), np.uint8), None, 0.0, "(H, W, 3)"),
        ([[0]], None, 0.0, "numpy array"),
        (np.zeros((720, 1280, 3), np.uint8), np.zeros((720, 1280), np.uint16), 0.0, "float metres"),
        (np.zeros((720, 1280, 3), np.uint8), np.zeros((480, 848), np.float32), 0.0, "aligned"),
        (np.zeros((720, 1280, 3), np.uint8), "depth", 0.0, "numpy array or None"),
        (np.zeros((720, 1280, 3), np.uint8), None, float("nan"), "not a finite number"),
        (np.zeros((720, 1280, 3), np.uint8), None, "0.0", "not a finite number"),
    ],
)
def test_bad_input_is_a_reason_not_an_exception(bgr, depth, t, reason):
    result = HeadsetLocalizer(WORKSPACE, INTRINSICS).update(bgr, depth, t)
    assert isinstance(result, NoEstimate) and reason in result.reason


def test_time_must_not_run_backwards(frames):
    localizer = HeadsetLocalizer(WORKSPACE, INTRINSICS)
    assert localizer.update(frames[0].bgr, frames[0].depth_m, 5.0)
    result = localizer.update(frames[1].bgr, frames[1].depth_m, 4.0)
    assert not result and "before the previous frame" in result.reason


def test_constructor_checks_its_arguments():
    with pytest.raises(ValueError):
        HeadsetLocalizer(WORKSPACE, "intrinsics")
    with pytest.raises(ValueError, match="MarkerMap or a Workspace"):
        HeadsetLocalizer({1: np.zeros((4, 3))}, INTRINSICS)
    with pytest.raises(ValueError):
        LocalizerParams(method="magic")
    with pytest.raises(ValueError):
        LocalizerParams(min_depth_markers=0)
    with pytest.raises(ValueError):
        LocalizerParams(max_reprojection_rms_px=-1)
    with pytest.raises(ValueError):
        MarkerMap([1, 1], np.zeros((2, 4, 3)))
    with pytest.raises(ValueError):
        MarkerMap([1], np.zeros((2, 4, 3)))


# --- smoothing ----------------------------------------------------------------------------------------


def test_smoothing_reduces_jitter_and_restarts_on_a_jump(renderer):
    T_rest = default_head_pose(2.0)
    frames = [renderer.render(T_rest) for _ in range(8)]
    moved = default_head_pose(2.3)
    frames += [renderer.render(moved) for _ in range(2)]
    raw = run(HeadsetLocalizer(WORKSPACE, INTRINSICS, LocalizerParams(method="horn")), frames)
    smooth = run(HeadsetLocalizer(WORKSPACE, INTRINSICS, LocalizerParams(method="horn",
                                                                          smoothing_time_constant_s=0.2)), frames)
    assert all(raw) and all(smooth)
    raw_jitter = np.std([r.T_world_camera[:3, 3] for r in raw[2:8]], axis=0).sum()
    smooth_jitter = np.std([r.T_world_camera[:3, 3] for r in smooth[2:8]], axis=0).sum()
    assert smooth_jitter < 0.7 * raw_jitter
    assert any(r.smoothed for r in smooth[1:8])
    # 30 cm away: not smoothed towards the old pose.
    assert not smooth[8].smoothed
    assert errors(smooth[8], moved)[0] < 0.005


def test_smoothing_follows_a_steady_turn_without_restarting(renderer):
    # The jump test compares raw poses frame to frame: the smoothed pose lags a steady turn by about rate × tau
    # (here 30°/s × 0.2 s = 6°, beyond the 5° jump limit), which before restarted the smoothing every few frames.
    from pupil_plugin.core.markers import MarkerDetections
    localizer = HeadsetLocalizer(WORKSPACE, INTRINSICS, LocalizerParams(smoothing_time_constant_s=0.2))
    T0 = default_head_pose(2.0)
    restarts, lags = 0, []
    for i in range(60):
        t = i / 30
        T = T0.copy()
        T[:3, :3] = T0[:3, :3] @ cv2.Rodrigues(np.array([0.0, np.radians(30.0 * t), 0.0]))[0]
        estimate = LocalizationResult(T, t, "fused", 0.0, 0.0, (), (), MarkerDetections.empty(), np.zeros((0, 4, 3)))
        localizer._remember(estimate)  # what update() does with an estimate, before smoothing it
        out = localizer._smooth(estimate)
        restarts += not out.smoothed
        lags.append(np.degrees(rotation_angle_between(out.T_world_camera[:3, :3], T[:3, :3])))
    assert restarts == 1  # the first pose only
    assert np.median(lags[30:]) == pytest.approx(30.0 * 0.2, rel=0.15)


# --- the per-frame arithmetic against OpenCV ------------------------------------------------------------


@pytest.mark.parametrize("D", [CAMERA.color.D, np.zeros(5), [0.1, -0.2, 0.001, 0.002],
                               [0.1, -0.2, 0.0, 0.0, 0.05, 0.01, 0.0, 0.0]])
def test_projection_matches_opencv(D):
    intrinsics = CameraIntrinsics(INTRINSICS.width, INTRINSICS.height, INTRINSICS.K, np.asarray(D, float))
    rng = np.random.default_rng(12)
    points = np.column_stack([rng.uniform(-1, 1, (200, 2)), rng.uniform(0.3, 4.0, 200)])
    pixels = _Pinhole(intrinsics).project(np.ascontiguousarray(points.T))
    np.testing.assert_allclose(pixels, intrinsics.project(points), rtol=0, atol=1e-9)


def test_rotation_vectors_match_opencv():
    rng = np.random.default_rng(13)
    for angle in (0.0, 1e-9, 2e-5, 1e-3, 0.5, 2.0, 3.1):
        axis = rng.normal(size=3)
        rotvec = axis / np.linalg.norm(axis) * angle
        R = np.array(_matrix_from_rotvec(*rotvec.tolist()))
        np.testing.assert_allclose(R, cv2.Rodrigues(rotvec)[0], rtol=0, atol=1e-15)
        # OpenCV's own threshold: rotations under 1e-5 rad are none
        np.testing.assert_allclose(_rotvec_from_matrix(*R.ravel().tolist()), cv2.Rodrigues(R)[0].ravel(), atol=1e-9)


def test_expected_markers_are_the_map_projected_at_the_predicted_pose(frames):
    localizer = HeadsetLocalizer(WORKSPACE, INTRINSICS)
    for i, frame in enumerate(frames[:3]):
        assert localizer.update(frame.bgr, frame.depth_m, i / 30)
    T_camera_world, position = localizer._predicted_pose(3 / 30)
    np.testing.assert_allclose(position, np.linalg.inv(T_camera_world)[:3, 3], atol=1e-12)
    ids, pixels, normals = localizer._expected_markers((T_camera_world, position))
    corners = localizer.marker_map.corners_world_m @ T_camera_world[:3, :3].T + T_camera_world[:3, 3]
    truth = {int(i): INTRINSICS.project(c) for i, c in zip(localizer.marker_map.ids, corners)
             if np.all(c[:, 2] > 0.1)}
    truth = {i: px for i, px in truth.items() if np.all((px >= 0) & (px <= (1279, 719)))}
    assert set(ids.tolist()) <= set(truth) and len(ids) >= 12
    for marker_id, marker_pixels in zip(ids.tolist(), pixels):
        np.testing.assert_allclose(marker_pixels, truth[marker_id], atol=1e-9)
    np.testing.assert_allclose(normals, localizer.marker_map.normals_world @ T_camera_world[:3, :3].T, atol=1e-15)


def test_the_pose_does_not_depend_on_the_order_of_the_detections(frames):
    # The localizer keeps the map rows of each detection order it has seen: frames whose detections come in
    # another order each time must be solved from their own rows (the same pose to rounding, depth row for row).
    localizer = HeadsetLocalizer(WORKSPACE, INTRINSICS)
    reference = HeadsetLocalizer(WORKSPACE, INTRINSICS)
    detect = localizer.detector.detect
    seed = [0]

    def reordered(*args):
        detections = detect(*args)
        return detections.select(np.random.default_rng(seed[0] % 2).permutation(len(detections)))

    localizer.detector.detect = reordered
    for i, frame in enumerate(frames + frames[::-1]):
        seed[0] = i
        ours = localizer.update(frame.bgr, frame.depth_m, i / 30)
        theirs = reference.update(frame.bgr, frame.depth_m, i / 30)
        assert ours and theirs
        ids, reference_ids = ours.detections.ids.tolist(), theirs.detections.ids.tolist()
        assert ids != reference_ids and sorted(ids) == sorted(reference_ids)
        rows = [reference_ids.index(marker_id) for marker_id in ids]
        np.testing.assert_allclose(ours.corners_camera_m, theirs.corners_camera_m[rows], rtol=0, atol=1e-9)
        assert sorted(ours.markers_used) == sorted(theirs.markers_used)
        np.testing.assert_allclose(ours.T_world_camera, theirs.T_world_camera, rtol=0, atol=1e-9)
