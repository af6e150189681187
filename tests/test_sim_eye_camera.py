"""Synthetic eye camera: projection against OpenCV, rendered pupil against its projection, lids, eye0 flip."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from pupil_plugin.simulator.eye_camera import EYE_RADIUS_M, EyeCamera, ellipse_of_disc, visible_fraction

GAZES = np.array([[0.0, 0.0, 1.0], [0.3, 0.0, 1.0], [-0.3, 0.1, 1.0], [0.0, 0.25, 1.0], [0.1, -0.3, 1.0]])
GAZES = GAZES / np.linalg.norm(GAZES, axis=1, keepdims=True)


def _dark_centroid(frame, threshold=60):
    ys, xs = np.nonzero(frame < threshold)
    if len(xs) == 0:
        return np.full(2, np.nan), 0
    return np.array([xs.mean(), ys.mean()]), len(xs)


@pytest.mark.parametrize("resolution", [192, 400])
def test_projected_pupil_matches_opencv_projection_of_the_disc(resolution):
    cam = EyeCamera(0, resolution=resolution)
    radius = 2.0e-3
    proj = cam.project(GAZES, np.full(len(GAZES), radius))
    for i, g in enumerate(GAZES):
        normal = cam.R_eyecam_camera @ g
        center = cam.eye_center_eyecam_m + EYE_RADIUS_M * normal
        a = np.cross(normal, [1.0, 0.0, 0.0])
        a /= np.linalg.norm(a)
        b = np.cross(normal, a)
        phase = np.linspace(0, 2 * np.pi, 90, endpoint=False)
        rim = center + radius * (np.cos(phase)[:, None] * a + np.sin(phase)[:, None] * b)
        px, _ = cv2.projectPoints(rim.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), cam.intrinsics.K, None)
        (cx, cy), (w, h), angle = cv2.fitEllipse(px.reshape(-1, 2).astype(np.float32))
        scale = resolution / 192
        np.testing.assert_allclose(proj.pupil_center_px[i], (cx, cy), atol=0.35 * scale)
        minor, major = sorted((w, h))
        np.testing.assert_allclose(proj.pupil_axes_px[i], (minor, major), rtol=0.04)
        # Angle of the minor axis, compared modulo 180°.
        minor_angle = angle if w <= h else angle + 90.0
        diff = (proj.pupil_angle_deg[i] - minor_angle + 90.0) % 180.0 - 90.0
        if major - minor > 1.0:
            assert abs(diff) < 3.0


@pytest.mark.parametrize("eye_id", [0, 1])
def test_rendered_pupil_is_where_it_is_projected(eye_id):
    cam = EyeCamera(eye_id)
    proj = cam.project(GAZES, np.full(len(GAZES), 2.2e-3))
    for i in range(len(GAZES)):
        frame = cam.render(proj, np.zeros(len(GAZES)), i, noise_index=i)
        assert frame.shape == (192, 192) and frame.dtype == np.uint8
        centroid, count = _dark_centroid(frame)
        np.testing.assert_allclose(centroid, proj.pupil_center_px[i], atol=0.5)
        area = np.pi * proj.pupil_axes_px[i, 0] * proj.pupil_axes_px[i, 1] / 4
        assert count == pytest.approx(area, rel=0.15)


def test_eye0_raw_frames_are_the_upright_frames_rotated_by_180_degrees():
    raw = EyeCamera(0)
    upright = EyeCamera(0, upside_down=False)
    assert raw.upside_down and not EyeCamera(1).upside_down
    closure = np.array([0.0, 0.4])
    p_raw = raw.project(GAZES[:2], np.full(2, 2e-3))
    p_up = upright.project(GAZES[:2], np.full(2, 2e-3))
    np.testing.assert_allclose(p_raw.pupil_center_px, 191 - p_up.pupil_center_px, atol=1e-9)
    for i in range(2):
        np.testing.assert_array_equal(raw.render(p_raw, closure, i), np.rot90(upright.render(p_up, closure, i), 2))
    # The eye camera frames differ by a 180° roll about the optical axis; the eye centre is the same point.
    roll = upright.T_camera_eyecam[:3, :3].T @ raw.T_camera_eyecam[:3, :3]
    np.testing.assert_allclose(roll, np.diag([-1.0, -1.0, 1.0]), atol=1e-12)


@pytest.mark.parametrize("eye_id, direction", [(0, -1), (1, +1)])
def test_closing_lid_covers_the_pupil_from_the_upper_lid_side(eye_id, direction):
    cam = EyeCamera(eye_id)
    proj = cam.project(np.repeat(GAZES[:1], 2, axis=0), np.full(2, 2.5e-3))
    closure = np.array([0.0, 0.5])
    open_centroid, open_count = _dark_centroid(cam.render(proj, closure, 0))
    half_centroid, half_count = _dark_centroid(cam.render(proj, closure, 1))
    assert half_count < open_count
    # eye0's raw image is upside down: the upper lid comes from the bottom of the frame, so what is left
    # of the pupil is its raw top part (smaller rows); eye1 the other way round.
    assert np.sign(half_centroid[1] - open_centroid[1]) == direction


def test_closed_eye_shows_skin_brighter_than_the_pupil():
    cam = EyeCamera(0)
    proj = cam.project(np.repeat(GAZES[:1], 2, axis=0), np.full(2, 2.5e-3))
    closure = np.array([0.0, 1.0])
    open_frame, closed_frame = cam.render(proj, closure, 0), cam.render(proj, closure, 1)
    assert (closed_frame < 60).sum() == 0
    cx, cy = proj.pupil_center_px[0]
    yy, xx = np.mgrid[0:192, 0:192]
    disc = (xx - cx) ** 2 + (yy - cy) ** 2 <= 10 ** 2  # the thesis shade window
    shade_open = open_frame[disc].mean() / 255
    shade_closed = closed_frame[disc].mean() / 255
    assert shade_closed - shade_open > 0.3


def test_visible_fraction_follows_the_rendered_dark_area():
    cam = EyeCamera(1)
    closure = np.linspace(0.0, 1.0, 11)
    proj = cam.project(np.repeat(GAZES[:1], len(closure), axis=0), np.full(len(closure), 2.5e-3))
    visible = cam.pupil_visible_fraction(proj, closure)
    assert visible[0] == pytest.approx(1.0) and visible[-1] == pytest.approx(0.0)
    assert np.all(np.diff(visible) <= 1e-12)
    _, open_count = _dark_centroid(cam.render(proj, closure, 0))
    for i in range(len(closure)):
        _, count = _dark_centroid(cam.render(proj, closure, i))
        assert count / open_count == pytest.approx(visible[i], abs=0.12)


def test_visible_fraction_of_a_disc_cut_by_lines():
    assert visible_fraction(0.0, 1.0, -2.0, 2.0) == pytest.approx(1.0)
    assert visible_fraction(0.0, 1.0, 0.0, 2.0) == pytest.approx(0.5)
    assert visible_fraction(0.0, 1.0, 1.5, 2.0) == pytest.approx(0.0)
    # d = 0.5: circular segment area (acos(d) - d sqrt(1-d^2)) / pi, by hand ≈ 0.1955
    assert visible_fraction(0.0, 1.0, 0.5, 2.0) == pytest.approx(0.19550110, abs=1e-6)


def test_ellipse_of_a_disc_facing_the_camera_is_a_circle():
    K = np.array([[100.0, 0, 50], [0, 100.0, 50], [0, 0, 1]])
    c, axes, _ = ellipse_of_disc(np.array([[0.0, 0.0, 0.1]]), np.array([[0.0, 0.0, -1.0]]), np.array([0.01]), K)
    np.testing.assert_allclose(c[0], (50, 50))
    np.testing.assert_allclose(axes[0], (20, 20))


def test_rendering_is_deterministic_and_noise_varies_by_index():
    a, b = EyeCamera(0, seed=3), EyeCamera(0, seed=3)
    pa, pb = a.project(GAZES, np.full(5, 2e-3)), b.project(GAZES, np.full(5, 2e-3))
    np.testing.assert_array_equal(a.render(pa, np.zeros(5), 2, noise_index=7), b.render(pb, np.zeros(5), 2, noise_index=7))
    assert not np.array_equal(a.render(pa, np.zeros(5), 2, noise_index=1), a.render(pa, np.zeros(5), 2, noise_index=2))


def test_intrinsics_entry_for_pupil():
    entry = EyeCamera(0, resolution=400).intrinsics.to_pupil()
    assert entry["resolution"] == [400, 400] and entry["cam_type"] == "radial"


@pytest.mark.parametrize("kwargs", [dict(eye_id=2), dict(eye_id=0, resolution=10), dict(eye_id=0, resolution=192.0),
                                    dict(eye_id=0, eye_center_camera_m=(0.0, np.nan, 0.0))])
def test_bad_camera_arguments_raise(kwargs):
    with pytest.raises(ValueError):
        EyeCamera(**kwargs)


def test_bad_projection_and_render_arguments_raise():
    cam = EyeCamera(0)
    with pytest.raises(ValueError):
        cam.project(np.zeros((2, 3)), np.full(2, 2e-3))
    with pytest.raises(ValueError):
        cam.project(np.ones(3), 2e-3)
    with pytest.raises(ValueError):
        cam.project(GAZES, np.full(5, -1e-3))
    with pytest.raises(ValueError):
        cam.project(np.full((1, 3), np.nan), 2e-3)
    proj = cam.project(GAZES, np.full(5, 2e-3))
    with pytest.raises(ValueError):
        cam.render(proj, np.zeros(5), 5)
