"""The world-camera renderer against independent oracles: OpenCV's ArUco detector for the colour image, analytic
ray casting for depth, thesis Table 1 for the depth statistics."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from pupil_plugin.core.camera import CameraIntrinsics
from pupil_plugin.simulator.depth_noise import DepthNoise
from pupil_plugin.simulator.head_motion import default_head_pose, look_at
from pupil_plugin.simulator.render_world import WorldRenderer
from pupil_plugin.simulator.scene import default_scene_path, load_scene
from pupil_plugin.simulator.world_camera import d435, r200

CAMERA = d435()


@pytest.fixture(scope="module")
def scene():
    return load_scene(default_scene_path(), include=["box"])


@pytest.fixture(scope="module")
def renderer(scene):
    return WorldRenderer(scene, CAMERA.color, depth=CAMERA.depth, rng=np.random.default_rng(7))


def _detector(scene):
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    return cv2.aruco.ArucoDetector(scene.workspace.aruco_dictionary(), params)


def _views():
    rng = np.random.default_rng(11)
    views = [default_head_pose(2.0), default_head_pose(1.4), look_at((0.0, -1.0, 0.9), (0.0, -0.45, 0.0)),
             look_at((0.3, -0.9, 0.8), (0.0, -0.4, 0.0)), look_at((1.2, -1.0, 0.5), (0.4, -0.35, 0.1))]
    for _ in range(4):  # seeded random headset poses in front of the table, looking at a random table point
        eye = rng.uniform((0.2, -1.4, 0.5), (1.4, -0.8, 1.1))
        views.append(look_at(eye, rng.uniform((-0.5, -0.6, 0.0), (0.6, -0.1, 0.0))))
    return views


def _size_px(corners):
    """Square root of the marker's area in the image (shoelace): small for far and for oblique markers."""
    x, y = corners[:, 0], corners[:, 1]
    return float(np.sqrt(0.5 * abs(x @ np.roll(y, -1) - y @ np.roll(x, -1))))


def test_detected_markers_match_ground_truth_corners(scene, renderer):
    """OpenCV's detector finds the markers where the camera model projects their corners.

    The detector's own corner refinement is a sub-pixel oracle only for markers of some size: on a 4x
    supersampled reference image its error also exceeds 0.5 px for markers under ~40 px (oblique or far).
    """
    detector = _detector(scene)
    all_ids = set(scene.marker_corners_world()[0].tolist())
    errors, medium_errors, large_checked = [], [], 0
    for T in _views():
        frame = renderer.render(T)
        corners, ids, _ = detector.detectMarkers(frame.bgr)
        found = {} if ids is None else {int(i): c.reshape(4, 2) for c, i in zip(corners, ids.ravel())}
        assert set(found) <= all_ids  # no false ids
        assert set(found) <= set(frame.markers.ids.tolist())  # nothing hidden or out of view is found
        for marker_id, truth in zip(frame.markers.ids, frame.markers.corners_px):
            size = _size_px(truth)
            if size >= 30:
                assert int(marker_id) in found, f"marker {marker_id} ({size:.0f} px) not detected"
            if int(marker_id) not in found:
                continue
            error = np.abs(found[int(marker_id)] - truth).max()
            errors.append(found[int(marker_id)] - truth)
            if size >= 40:
                assert error <= 0.5, f"marker {marker_id} ({size:.0f} px) off by {error:.2f} px"
                large_checked += 1
            elif size >= 30:
                medium_errors.append(error)
    assert large_checked >= 15 and len(medium_errors) >= 10
    assert np.median(medium_errors) <= 0.5
    errors = np.array(errors).reshape(-1, 2)
    # no systematic shift (a half-pixel convention slip would show here), small markers included
    assert np.all(np.abs(errors.mean(axis=0)) < 0.1)


@pytest.mark.parametrize("offset_m", [(0.0, 0.0), (0.30, 0.12), (-0.30, -0.10)])
def test_close_marker_corners_within_0_4_px(scene, offset_m):
    """A marker seen close up (~70 px), at the centre and towards the corners where the distortion is largest.

    (A 4x supersampled render of these views gives the detector errors of 0.19-0.32 px: its own limit.)
    """
    renderer = WorldRenderer(scene, CAMERA.color, rng=np.random.default_rng(2))
    # 0.65 m from marker #7, 45° down, looking past it by the offset so it shows off-centre
    T = look_at((0.0, -1.05, 0.45), (offset_m[0], -0.6 + offset_m[1], 0.0))
    frame = renderer.render(T)
    corners, ids, _ = _detector(scene).detectMarkers(frame.bgr)
    found = {int(i): c.reshape(4, 2) for c, i in zip(corners, ids.ravel())}
    truth = frame.markers.corners_of(7)
    assert _size_px(truth) > 60
    assert np.abs(found[7] - truth).max() <= 0.4


def test_default_view_sees_the_grid(scene, renderer):
    """From 2 m on the thesis side of the table most of the grid is detected."""
    frame = renderer.render(default_head_pose(2.0))
    _, ids, _ = _detector(scene).detectMarkers(frame.bgr)
    detected = set(ids.ravel().tolist())
    assert len(detected & set(range(14))) >= 10
    assert {14, 15} <= set(frame.markers.ids.tolist()) and 16 not in frame.markers.ids  # #16 faces away


def test_box_hides_marker_behind_it(scene):
    """Marker #9 stands behind the box as seen from the default pose: hidden with the box, visible without."""
    T = default_head_pose(2.0)
    with_box = WorldRenderer(scene, CAMERA.color, image_noise_std=0.0).render(T)
    without = WorldRenderer(scene.without("box"), CAMERA.color, image_noise_std=0.0).render(T)
    assert 9 not in with_box.markers.ids and 9 in without.markers.ids
    assert {20, 21, 22, 23} <= set(with_box.markers.ids.tolist())


@pytest.mark.parametrize("extras", [("box",), ("box", "slanted_board", "back_wall", "side_wall")])
def test_depth_and_face_ids_match_ray_casting(extras):
    """Exact depth and the face seen equal an independent per-pixel ray cast (inside faces, so the painting order
    is checked too); measured depth is close to it."""
    scene = load_scene(default_scene_path(), include=extras)
    exact = WorldRenderer(scene, CAMERA.color, depth=CAMERA.depth, depth_noise=DepthNoise.none(), image_noise_std=0.0)
    rng = np.random.default_rng(3)
    for T in _views():
        frame = exact.render(T, truth=True)
        ids = frame.face_id
        same = (cv2.erode(ids, np.ones((7, 7), np.uint8)) == ids) & (cv2.dilate(ids, np.ones((7, 7), np.uint8)) == ids)
        rows, cols = np.nonzero(same & (ids > 0))
        pick = rng.choice(len(rows), 300, replace=False)
        pixels = np.column_stack([cols[pick], rows[pick]]).astype(np.float64)
        rays = CAMERA.color.rays(pixels)  # z = 1, through the distorted pixels
        hits = exact.raycast(T, np.zeros_like(rays), rays)
        assert hits.hit.all()
        np.testing.assert_array_equal(hits.face + 1, ids[rows[pick], cols[pick]])
        points_camera = (hits.point_world_m - T[:3, 3]) @ T[:3, :3]
        np.testing.assert_allclose(frame.depth_true_m[rows[pick], cols[pick]], points_camera[:, 2], rtol=2e-5)
        # measured depth without noise: the nearest depth sample is within ~1 colour pixel of each pixel
        measured = frame.depth_m[rows[pick], cols[pick]]
        in_range = (points_camera[:, 2] > 0.7) & (points_camera[:, 2] < 3.5)
        np.testing.assert_allclose(measured[in_range], points_camera[in_range, 2], rtol=0.01)


def _wall_scene(tmp_path, distance_m):
    """The thesis' Table 1 set-up: a wall orthogonal to the camera's optical axis (camera at the origin looking +x)."""
    path = tmp_path / "wall.toml"
    path.write_text(f"""
format = 1
workspace = "{default_scene_path().with_name('thesis.toml').as_posix()}"
[[plane]]
name = "wall"
center_m = [{distance_m}, 0, 0]
normal = [-1, 0, 0]
size_m = [6, 6]
""")
    return load_scene(path)


@pytest.mark.parametrize("true_m, mean_m, std_m", [(0.75, 0.7406, 0.0020), (1.75, 1.7841, 0.0069),
                                                   (2.75, 2.8389, 0.0293)])
def test_rendered_wall_depth_matches_table_1(tmp_path, true_m, mean_m, std_m):
    scene = _wall_scene(tmp_path, true_m)
    renderer = WorldRenderer(scene, CAMERA.color, rng=np.random.default_rng(1), image_noise_std=0.0)
    T = look_at((0, 0, 0), (1, 0, 0))
    frames = np.stack([renderer.render(T).depth_m for _ in range(8)])
    centre = frames[:, 260:460, 440:840]
    values = centre[centre > 0].astype(np.float64)
    assert values.size > 0.99 * centre.size
    assert abs(values.mean() - mean_m) < 0.0025
    # aligned depth repeats each depth sample over ~2x2 colour pixels, so use one pixel per sample for the spread
    per_sample = frames[:, 300:420:3, 500:780:3]
    assert per_sample[per_sample > 0].std() == pytest.approx(std_m, rel=0.12)


def test_depth_is_aligned_to_colour_and_zero_where_invalid(scene, renderer):
    frame = renderer.render(default_head_pose(2.0))
    assert frame.depth_m.shape == (720, 1280) and frame.depth_m.dtype == np.float32
    assert frame.bgr.shape == (720, 1280, 3) and frame.bgr.dtype == np.uint8
    assert frame.intrinsics == CAMERA.color
    valid = frame.depth_m[frame.depth_m > 0]
    assert valid.size > 0.3 * frame.depth_m.size and valid.min() >= 0.7 and valid.max() <= 3.5
    assert np.all(np.isfinite(frame.depth_m))


def test_no_distortion_and_1080p(scene):
    for camera in (d435(distortion=False).color, d435((1920, 1080)).color):
        frame = WorldRenderer(scene, camera, image_noise_std=0.0).render(default_head_pose(1.6))
        _, ids, _ = _detector(scene).detectMarkers(frame.bgr)
        assert frame.bgr.shape == (camera.height, camera.width, 3)
        assert len(set(ids.ravel().tolist()) & set(frame.markers.ids.tolist())) >= 10


def test_d435_preset_has_the_datasheet_field_of_view():
    for size in ((1280, 720), (1920, 1080)):
        color = d435(size).color
        assert np.degrees(2 * np.arctan(color.width / 2 / color.fx)) == pytest.approx(69.4, abs=0.1)
        assert np.degrees(2 * np.arctan(color.height / 2 / color.fy)) == pytest.approx(42.5, abs=0.1)
    camera = d435()
    assert camera.depth.size == (848, 480) and d435(depth_size=(640, 480)).depth.size == (640, 480)
    assert 0.4 < camera.depth_samples_per_color_px < 0.5
    # mild distortion: a few pixels at the edges
    W, H = camera.color.size
    edge = np.array([[0, 0], [W - 1, 0], [0, (H - 1) / 2], [W - 1, H - 1]], dtype=float)
    shift = np.linalg.norm(camera.color.undistort_pixels(edge) - edge, axis=1)
    assert 1 < shift.max() < 8


def test_r200_preset_has_the_thesis_table_2_fields_of_view():
    camera = r200()
    for intrinsics, (h_deg, v_deg) in ((camera.color, (70.0, 43.0)), (camera.depth, (56.0, 43.0))):
        assert np.degrees(2 * np.arctan(intrinsics.width / 2 / intrinsics.fx)) == pytest.approx(h_deg, abs=0.1)
        assert np.degrees(2 * np.arctan(intrinsics.height / 2 / intrinsics.fy)) == pytest.approx(v_deg, abs=0.1)


def test_seeded_renders_are_deterministic(scene):
    T = default_head_pose(1.8)
    a = WorldRenderer(scene, CAMERA.color, rng=np.random.default_rng(5)).render(T)
    b = WorldRenderer(scene, CAMERA.color, rng=np.random.default_rng(5)).render(T)
    c = WorldRenderer(scene, CAMERA.color, rng=np.random.default_rng(6)).render(T)
    np.testing.assert_array_equal(a.bgr, b.bgr)
    np.testing.assert_array_equal(a.depth_m, b.depth_m)
    assert not np.array_equal(a.depth_m, c.depth_m)


def test_moving_the_box_moves_its_markers(scene):
    T = default_head_pose(2.0)
    renderer = WorldRenderer(scene, CAMERA.color, image_noise_std=0.0)
    before = renderer.render(T).markers.corners_of(20)
    T_world_group = scene.group_poses["box"].copy()
    T_world_group[1, 3] += 0.10
    renderer.set_scene(scene.with_group_pose("box", T_world_group))
    after = renderer.render(T).markers.corners_of(20)
    assert np.linalg.norm(after.mean(axis=0) - before.mean(axis=0)) > 20


def test_camera_looking_away_or_inside_sees_nothing_and_does_not_crash(scene, renderer):
    frame = renderer.render(look_at((0, -0.3, 1.0), (0, -0.3, 3.0), up_world=(0, 1, 0)))
    assert frame.markers.ids.size == 0 and np.all(frame.depth_m == 0)
    inside_table = renderer.render(look_at((0.0, -0.3, -0.01), (0.5, -0.3, -0.01)))
    assert inside_table.bgr.shape == (720, 1280, 3)


def test_bad_arguments_raise(scene, renderer):
    with pytest.raises(ValueError):
        renderer.render(np.eye(3))
    bad = np.eye(4)
    bad[0, 0] = 2.0
    with pytest.raises(ValueError):
        renderer.render(bad)
    with pytest.raises(ValueError):
        WorldRenderer(scene, "d435")
    with pytest.raises(ValueError):
        WorldRenderer(scene, CAMERA.color, image_noise_std=-1)
    with pytest.raises(ValueError):
        WorldRenderer("scene", CAMERA.color)
    with pytest.raises(ValueError):
        renderer.raycast(np.eye(4), np.zeros((2, 3)), np.zeros((2, 2)))
    with pytest.raises(ValueError):
        renderer.raycast(np.eye(4), np.zeros((1, 3)), np.zeros((1, 3)))  # zero direction


def test_small_camera_without_distortion_is_supported(scene):
    small = CameraIntrinsics.from_fov(320, 240, 70.0)
    frame = WorldRenderer(scene, small, depth=small).render(default_head_pose(1.5), truth=True)
    assert frame.bgr.shape == (240, 320, 3) and frame.depth_true_m.shape == (240, 320)


def test_marker_crossing_the_image_border_keeps_its_texture(scene):
    """A marker only partly in view is painted as a marker (its black square shows), not as a blank quad."""
    renderer = WorldRenderer(scene, CAMERA.color, image_noise_std=0.0)
    T = look_at((0.0, -0.85, 0.25), (0.12, -0.6, 0.0))
    frame = renderer.render(T)
    ids, corners = scene.marker_corners_world()
    camera = np.linalg.inv(T)
    W, H = CAMERA.color.size
    checked = 0
    for marker_id, square in zip(ids, corners):
        pixels = CAMERA.color.project(square @ camera[:3, :3].T + camera[:3, 3])
        if np.isnan(pixels).any():
            continue
        inside = (pixels[:, 0] >= 0) & (pixels[:, 0] < W) & (pixels[:, 1] >= 0) & (pixels[:, 1] < H)
        if inside.any() and not inside.all():
            mask = np.zeros((H, W), np.uint8)
            cv2.fillConvexPoly(mask, np.round(pixels).astype(np.int32), 1)
            grey = cv2.cvtColor(frame.bgr, cv2.COLOR_BGR2GRAY)[mask > 0]
            assert np.mean(grey < 80) > 0.3, f"marker {marker_id} lost its texture"
            assert marker_id not in frame.markers.ids
            checked += 1
    assert checked >= 1


def test_random_poses_anywhere_never_break_the_contract():
    """Seeded fuzz: poses all around and inside the scene (under the table, in walls, grazing, upside down)."""
    scene = load_scene(default_scene_path(), include=["box", "slanted_board", "back_wall", "side_wall"])
    color = d435().color.scaled_to(320, 180)
    renderer = WorldRenderer(scene, color, depth=d435().depth, rng=np.random.default_rng(0))
    rng = np.random.default_rng(99)
    for _ in range(60):
        eye = rng.uniform((-1.5, -1.8, -0.8), (1.5, 0.5, 1.5))
        R = cv2.Rodrigues(rng.normal(size=3) * 2)[0]
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R, eye
        frame = renderer.render(T, truth=True)
        assert frame.bgr.shape == (180, 320, 3) and frame.depth_m.shape == (180, 320)
        assert np.all(np.isfinite(frame.depth_m)) and np.all(frame.depth_m >= 0)
        assert np.all(np.isfinite(frame.depth_true_m)) and np.all(frame.depth_true_m >= 0)
        assert frame.face_id.max() <= len(scene.face_surfaces)
        corners = frame.markers.corners_px
        assert np.all((corners >= 0) & (corners <= (319, 179)))


def test_every_detected_marker_is_within_half_a_pixel_with_edge_refinement(scene, renderer):
    """All sizes, small and oblique included: OpenCV's detector finds the markers and the localiser's
    edge-line corner refinement (``markers.refine_corners``, which the product uses) puts every corner within
    0.5 px of the projected ground truth — the renderer is right even where OpenCV's own sub-pixel step is not."""
    from pupil_plugin.core.markers import refine_corners

    detector = cv2.aruco.ArucoDetector(scene.workspace.aruco_dictionary(), cv2.aruco.DetectorParameters())
    checked = 0
    for T in _views():
        frame = renderer.render(T)
        corners, ids, _ = detector.detectMarkers(frame.bgr)
        found = {} if ids is None else {int(i): c.reshape(4, 2) for c, i in zip(corners, ids.ravel())}
        gray = cv2.cvtColor(frame.bgr, cv2.COLOR_BGR2GRAY)
        for marker_id, truth in zip(frame.markers.ids, frame.markers.corners_px):
            if int(marker_id) not in found:
                continue
            refined, ok = refine_corners(gray, found[int(marker_id)][None])
            assert np.all(ok), f"marker {marker_id}: edges not found"
            error = np.abs(refined[0] - truth).max()
            assert error <= 0.5, f"marker {marker_id} ({_size_px(truth):.0f} px) off by {error:.2f} px"
            checked += 1
    assert checked >= 60
