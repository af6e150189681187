"""Headset motion paths and the eye offsets."""

from __future__ import annotations

import numpy as np
import pytest

from pupil_plugin.simulator.head_motion import (
    EYE_CENTER_CAMERA_M,
    TABLE_CENTER_M,
    LookAroundHead,
    StaticHead,
    SwayingHead,
    default_head_pose,
    look_at,
)
from shared.geometry import check_transform, invert_transform, rotation_angle_between


def test_eye_centres_are_pupils_offsets_in_metres():
    np.testing.assert_allclose(EYE_CENTER_CAMERA_M[0], (0.020, 0.015, -0.020))
    np.testing.assert_allclose(EYE_CENTER_CAMERA_M[1], (-0.040, 0.015, -0.020))


def test_look_at_points_the_optical_axis_at_the_target_upright():
    eye, target = np.array([1.5, -0.9, 1.0]), np.array([0.0, -0.3, 0.0])
    T = look_at(eye, target)
    check_transform(T)
    target_camera = invert_transform(T) @ np.append(target, 1.0)
    np.testing.assert_allclose(target_camera[:2], 0, atol=1e-12)
    assert target_camera[2] == pytest.approx(np.linalg.norm(target - eye))
    assert abs(T[2, 0]) < 1e-12  # image x is horizontal
    assert T[2, 1] < 0  # image y (down) points down in the world


def test_look_at_rejects_degenerate_targets():
    with pytest.raises(ValueError):
        look_at((0, 0, 1), (0, 0, 1))
    with pytest.raises(ValueError):
        look_at((0, 0, 1), (0, 0, 0))  # straight down: no horizontal image x


def test_default_head_pose_is_at_the_distance_on_the_thesis_side():
    T = default_head_pose(2.0)
    assert np.linalg.norm(T[:3, 3] - TABLE_CENTER_M) == pytest.approx(2.0)
    assert T[0, 3] > 0 and T[1, 3] < TABLE_CENTER_M[1] and T[2, 3] > 0.5  # +x, -y, above the table
    with pytest.raises(ValueError):
        default_head_pose(0.0)


def test_static_head_is_static():
    T = default_head_pose(1.5)
    head = StaticHead(T)
    np.testing.assert_array_equal(head.T_world_camera(3.0), T)
    assert head.T_world_camera(np.arange(5)).shape == (5, 4, 4)


def test_sway_is_small_smooth_and_seeded():
    rest = default_head_pose(2.0)
    head = SwayingHead(rest, rng=np.random.default_rng(4))
    t = np.arange(0, 60, 1 / 30)
    poses = head.T_world_camera(t)
    offsets = np.linalg.norm(poses[:, :3, 3] - rest[:3, 3], axis=1)
    assert offsets.max() < 0.02 and offsets.max() > 0.003
    angles = [rotation_angle_between(rest[:3, :3], T[:3, :3]) for T in poses]
    assert np.degrees(max(angles)) < 3.0
    step = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)
    assert step.max() < 0.002  # < 6 cm/s: slow
    again = SwayingHead(rest, rng=np.random.default_rng(4)).T_world_camera(t)
    np.testing.assert_array_equal(poses, again)


def test_look_around_turns_to_each_target_smoothly():
    eye = np.array([1.4, -0.9, 0.9])
    targets = [(0.0, -0.6, 0.0), (0.35, 0.0, 0.3), (-0.58, -0.3, 0.14)]
    head = LookAroundHead(eye, tuple(zip((0.0, 5.0, 10.0), targets)), turn_s=0.8)
    for t_s, target in ((4.9, targets[0]), (5.9, targets[1]), (14.0, targets[2])):
        T = head.T_world_camera(t_s)
        direction = np.asarray(target) - eye
        np.testing.assert_allclose(T[:3, 2], direction / np.linalg.norm(direction), atol=1e-9)
    # the turn is continuous: no jump larger than the turn's peak angular speed allows
    poses = head.T_world_camera(np.arange(4.5, 6.5, 1 / 120))
    steps = [rotation_angle_between(a[:3, :3], b[:3, :3]) for a, b in zip(poses[:-1], poses[1:])]
    assert max(steps) < np.radians(1.0) and sum(steps) > np.radians(10)


def test_look_around_with_sway_and_bad_keyframes():
    eye = np.array([1.4, -0.9, 0.9])
    sway = SwayingHead(np.eye(4), rng=np.random.default_rng(0))
    head = LookAroundHead(eye, ((0.0, (0, -0.3, 0)),), sway=sway)
    assert np.linalg.norm(head.T_world_camera(2.0)[:3, 3] - eye) < 0.02
    with pytest.raises(ValueError):
        LookAroundHead(eye, ())
    with pytest.raises(ValueError):
        LookAroundHead(eye, ((1.0, (0, 0, 0)), (0.5, (0, -0.3, 0))))
    with pytest.raises(ValueError):
        StaticHead(np.zeros((4, 4)))
    with pytest.raises(ValueError):
        head.T_world_camera(np.nan)
