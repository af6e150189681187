"""CameraIntrinsics: the Brown–Conrady model written out by hand in the test is the oracle."""

from __future__ import annotations

import numpy as np
import pytest

from pupil_plugin.core.camera import CameraIntrinsics

K = np.array([[910.0, 0.0, 641.5], [0.0, 905.0, 362.0], [0.0, 0.0, 1.0]])
D = np.array([0.08, -0.15, 0.0012, -0.0008, 0.04])


def brown_conrady(points, K, D):
    k1, k2, p1, p2, k3 = D
    x, y = points[:, 0] / points[:, 2], points[:, 1] / points[:, 2]
    r2 = x * x + y * y
    radial = 1 + k1 * r2 + k2 * r2**2 + k3 * r2**3
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    return np.column_stack([K[0, 0] * xd + K[0, 2], K[1, 1] * yd + K[1, 2]])


@pytest.fixture
def camera():
    return CameraIntrinsics(1280, 720, K, D)


def test_project_matches_the_distortion_model(camera):
    rng = np.random.default_rng(3)
    points = np.column_stack([rng.uniform(-0.6, 0.6, 50), rng.uniform(-0.35, 0.35, 50), rng.uniform(0.5, 3.0, 50)])
    assert np.allclose(camera.project(points), brown_conrady(points, K, D), atol=1e-6)
    ideal = camera.project(points, distort=False)
    assert np.allclose(ideal, brown_conrady(points, K, np.zeros(5)), atol=1e-9)


def test_unproject_inverts_project(camera):
    rng = np.random.default_rng(4)
    points = np.column_stack([rng.uniform(-0.6, 0.6, 50), rng.uniform(-0.35, 0.35, 50), rng.uniform(0.5, 3.0, 50)])
    pixels = camera.project(points)
    assert np.allclose(camera.unproject(pixels, points[:, 2]), points, atol=1e-6)
    assert np.allclose(camera.undistort_pixels(pixels), camera.project(points, distort=False), atol=1e-4)


def test_points_behind_the_camera_project_to_nan(camera):
    pixels = camera.project([[0.0, 0.0, -1.0], [0.0, 0.0, 1.0]])
    assert np.all(np.isnan(pixels[0])) and np.allclose(pixels[1], (641.5, 362.0))


def test_scaling_keeps_the_field_of_view(camera):
    half = camera.scaled_to(640, 360)
    point = np.array([[0.3, -0.2, 2.0]])
    assert np.allclose((camera.project(point) + 0.5) / 2, half.project(point) + 0.5, atol=1e-9)


def test_pupil_intrinsics_round_trip(camera):
    entry = camera.to_pupil()
    assert entry["cam_type"] == "radial" and entry["resolution"] == [1280, 720]
    assert CameraIntrinsics.from_pupil(entry) == camera
    with pytest.raises(ValueError, match="fisheye"):
        CameraIntrinsics.from_pupil({**entry, "cam_type": "fisheye"})
    with pytest.raises(ValueError, match="not a Pupil intrinsics entry"):
        CameraIntrinsics.from_pupil({"cam_type": "radial"})


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(width=0, height=720, K=K), "positive"),
        (dict(width=1280.0, height=720, K=K), "integers"),
        (dict(width=1280, height=720, K=np.eye(2)), "K must"),
        (dict(width=1280, height=720, K=np.diag([-1.0, 1.0, 1.0])), "not a camera matrix"),
        (dict(width=1280, height=720, K=K, D=[0.1, 0.2, 0.3]), "D must"),
        (dict(width=1280, height=720, K=K, D=[np.nan] * 5), "D must"),
    ],
)
def test_invalid_intrinsics_are_refused(kwargs, message):
    with pytest.raises(ValueError, match=message):
        CameraIntrinsics(**kwargs)


def test_image_and_point_checks(camera):
    camera.check_image(np.zeros((720, 1280, 3), np.uint8))
    with pytest.raises(ValueError, match="1280x720"):
        camera.check_image(np.zeros((480, 640), np.uint8))
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        camera.project(np.zeros((4, 2)))
    with pytest.raises(ValueError, match="depth_m"):
        camera.unproject(np.zeros((3, 2)), [1.0, 2.0])
