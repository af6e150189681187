"""Gaze ray ∩ depth: analytic depth images of planes are the ground truth; the full-cloud Eq. 5.1 is the reference."""

from __future__ import annotations

import numpy as np
import pytest

from pupil_plugin.core.camera import CameraIntrinsics
from pupil_plugin.core.depth_noise_model import depth_std_m
from pupil_plugin.core.gaze_intersection import (
    IntersectionParams,
    intersect_gaze_with_depth,
    intersect_gaze_with_full_cloud,
)
from pupil_plugin.core.eye_events import gaze_sample_from_pupil
from pupil_plugin.core.gaze_ray import GazeRay, NoGazeRay, gaze_ray_from_samples, ray_in_world

CAMERA = CameraIntrinsics.from_fov(848, 480, 69.4, D=[0.05, -0.08, 0.0005, -0.0004, 0.01])


def pixel_rays_by_hand(camera):
    v, u = np.mgrid[0 : camera.height, 0 : camera.width]
    return camera.rays(np.column_stack([u.ravel(), v.ravel()]).astype(float)).reshape(camera.height, camera.width, 3)


RAYS = pixel_rays_by_hand(CAMERA)


def render(planes, *, rng=None):
    """Depth (H, W) of bounded planes: each (point, normal, half_extent_m or None, in-plane axes)."""
    depth = np.full(RAYS.shape[:2], np.inf)
    for point, normal, half_extent in planes:
        point, normal = np.asarray(point, float), np.asarray(normal, float) / np.linalg.norm(normal)
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (normal @ point) / (RAYS @ normal)
        hit = RAYS * t[..., None]
        ok = t > 0
        if half_extent is not None:
            ok &= np.max(np.abs(hit - point), axis=-1) <= half_extent
        depth = np.where(ok & (t < depth), t, depth)
    depth[~np.isfinite(depth)] = 0.0
    if rng is not None:
        depth = np.where(depth > 0, depth + rng.normal(size=depth.shape) * depth_std_m(depth), 0.0)
    return depth.astype(np.float32)


def ray_towards(target, origin=(0.02, 0.015, -0.02)):
    origin = np.asarray(origin, float)
    direction = np.asarray(target, float) - origin
    return GazeRay(origin, direction / np.linalg.norm(direction), t_pupil_s=1.0, confidence=0.9)


def angle_deg(a, b):
    return np.degrees(np.arccos(np.clip(abs(np.dot(a, b)) / np.linalg.norm(a) / np.linalg.norm(b), -1, 1)))


def slanted_wall():
    normal = np.array([0.3, -0.2, -1.0])
    return [((0.0, 0.0, 2.0), normal, None)], normal / np.linalg.norm(normal)


def test_plane_point_and_normal_without_noise():
    planes, normal = slanted_wall()
    target = np.array([0.25, 0.1, 2.0 + 0.3 * 0.25 - 0.2 * 0.1])  # on the plane n·(p - p0) = 0
    result = intersect_gaze_with_depth(ray_towards(target), render(planes), CAMERA)
    assert result, result
    assert np.linalg.norm(result.point_m - target) < 2e-3
    assert angle_deg(result.normal, normal) < 0.2
    assert result.normal @ (np.zeros(3) - result.point_m) > 0  # faces the camera


def test_band_selection_equals_the_full_cloud_equation_5_1():
    rng = np.random.default_rng(11)
    planes, _ = slanted_wall()
    depth = render(planes, rng=rng)
    for target in ([0.25, 0.1, 2.0], [-0.6, -0.4, 1.8], [0.9, 0.5, 2.3]):
        ray = ray_towards(target)
        for params in (IntersectionParams(), IntersectionParams(mode="cylinder", radius_m=0.03)):
            fast = intersect_gaze_with_depth(ray, depth, CAMERA, params)
            full = intersect_gaze_with_full_cloud(ray, depth, CAMERA, params)
            assert bool(fast) == bool(full)
            assert fast.n_points == full.n_points
            if fast:
                assert np.allclose(fast.point_m, full.point_m) and np.allclose(fast.normal, full.normal)


def test_accuracy_with_thesis_depth_noise_at_two_metres():
    rng = np.random.default_rng(5)
    normal = np.array([0.0, -0.5, -1.0])
    planes = [((0.0, 0.0, 2.0), normal, None)]
    normal /= np.linalg.norm(normal)
    errors_deg, errors_m = [], []
    for _ in range(20):
        depth = render(planes, rng=rng)
        target = np.array([rng.uniform(-0.4, 0.4), 0.0, 0.0])
        target[2] = 2.0 + 0.5 * target[1]  # any point on the plane: z = 2 + ... (y = 0 here)
        result = intersect_gaze_with_depth(ray_towards(target), depth, CAMERA)
        assert result, result.reason
        errors_deg.append(angle_deg(result.normal, normal))
        errors_m.append(np.linalg.norm(result.point_m - target))
    # Thesis Fig. 24 reports a few degrees at 2 m; the cone (5 cm at 2 m) does much better.
    assert np.median(errors_deg) < 1.5
    assert np.median(errors_m) < 0.01


def test_pca_is_biased_by_depth_noise_on_slanted_planes_and_the_depth_fit_is_not():
    rng = np.random.default_rng(8)
    normal = np.array([0.0, -0.5, -1.0])
    normal /= np.linalg.norm(normal)
    planes = [((0.0, 0.0, 2.0), normal, None)]
    pca, depth_fit = [], []
    for _ in range(15):
        depth = render(planes, rng=rng)
        ray = ray_towards([rng.uniform(-0.3, 0.3), 0.0, 2.0])
        pca.append(angle_deg(intersect_gaze_with_depth(ray, depth, CAMERA, IntersectionParams(normal_fit="pca")).normal, normal))
        depth_fit.append(angle_deg(intersect_gaze_with_depth(ray, depth, CAMERA).normal, normal))
    assert np.median(pca) > 1.5  # total least squares tilts towards the viewing rays
    assert np.median(depth_fit) < 0.5 * np.median(pca)


def test_first_surface_wins_over_what_is_behind_it():
    wall = ((0.0, 0.0, 2.0), (0.0, 0.0, -1.0), None)
    plate = ((0.1, 0.0, 1.4), (0.0, 0.0, -1.0), 0.1)  # 20 cm square plate in front of the wall
    depth = render([wall, plate])
    result = intersect_gaze_with_depth(ray_towards([0.1, 0.0, 1.4]), depth, CAMERA)
    assert result and abs(result.point_m[2] - 1.4) < 0.005
    beside = intersect_gaze_with_depth(ray_towards([0.5, 0.0, 2.0]), depth, CAMERA)
    assert beside and abs(beside.point_m[2] - 2.0) < 0.005


def ray_passing(point, *, reach_z=2.0, origin=(0.02, 0.015, -0.02)):
    """The ray from the eye through ``point``, aimed at where it reaches depth ``reach_z``."""
    origin, point = np.asarray(origin, float), np.asarray(point, float)
    k = (reach_z - origin[2]) / (point[2] - origin[2])
    return ray_towards(origin + k * (point - origin), origin=origin)


def test_a_surface_the_ray_passes_beside_is_not_the_one_it_hits():
    # The simulator's marker selection: the ray to a table marker passes 3 cm beside the robot base, whose face is
    # inside the 4 cm acceptance radius and nearer. The ray hits the wall behind, not the plate's rim.
    wall = ((0.0, 0.0, 2.0), (0.0, 0.0, -1.0), None)
    plate = ((0.1, 0.0, 1.4), (0.0, 0.0, -1.0), 0.1)  # x from 0.0 to 0.2
    depth = render([wall, plate])
    ray = ray_passing([0.23, 0.0, 1.4])
    rim_only = IntersectionParams(core_fraction=1.0)  # every inlier counts as reaching the axis: the nearest wins
    assert abs(intersect_gaze_with_depth(ray, depth, CAMERA, rim_only).point_m[2] - 1.4) < 0.005  # the plate is near
    result = intersect_gaze_with_depth(ray, depth, CAMERA)
    assert result and abs(result.point_m[2] - 2.0) < 0.005
    full = intersect_gaze_with_full_cloud(ray, depth, CAMERA)
    assert full.n_points == result.n_points and np.allclose(full.point_m, result.point_m)
    # Nothing behind the rim (the ray overshoots an edge into empty space): the nearest surface is the best guess.
    alone = intersect_gaze_with_depth(ray, render([plate]), CAMERA)
    assert alone and abs(alone.point_m[2] - 1.4) < 0.005


def test_a_corner_is_not_a_plane():
    # Two perpendicular walls meeting along a vertical edge right where the user looks.
    left = ((0.0, 0.0, 2.0), (1.0, 0.0, -1.0), None)
    right = ((0.0, 0.0, 2.0), (-1.0, 0.0, -1.0), None)
    depth = np.minimum(render([left]), render([right]))  # a convex edge pointing at the viewer
    result = intersect_gaze_with_depth(ray_towards([0.0, 0.0, 2.0]), depth, CAMERA,
                                       IntersectionParams(mode="cylinder", radius_m=0.05))
    assert not result and "not a plane" in result.reason
    lenient = intersect_gaze_with_depth(ray_towards([0.0, 0.0, 2.0]), depth, CAMERA,
                                        IntersectionParams(mode="cylinder", radius_m=0.05, require_plane=False))
    assert lenient and not lenient.planar and "not a plane" in lenient.not_planar_reason
    assert np.linalg.norm(lenient.point_m - (0.0, 0.0, 2.0)) < 0.02  # the edge itself
    noisy = np.where(depth > 0, depth + np.random.default_rng(2).normal(size=depth.shape) * depth_std_m(depth), 0)
    result = intersect_gaze_with_depth(ray_towards([0.0, 0.0, 2.0]), noisy.astype(np.float32), CAMERA)
    assert not result and "not a plane" in result.reason


def test_missing_depth_and_rays_outside_the_image():
    empty = np.zeros((480, 848), np.float32)
    result = intersect_gaze_with_depth(ray_towards([0.0, 0.0, 2.0]), empty, CAMERA)
    assert not result and "depth" in result.reason
    behind = GazeRay(np.zeros(3), np.array([0.0, 0.0, -1.0]), 0.0, 1.0)
    result = intersect_gaze_with_depth(behind, render(slanted_wall()[0]), CAMERA)
    assert not result and "does not cross" in result.reason
    nan_depth = np.full((480, 848), np.nan, np.float32)
    assert not intersect_gaze_with_depth(ray_towards([0.0, 0.0, 2.0]), nan_depth, CAMERA)


def test_bad_arguments_raise():
    ray = ray_towards([0.0, 0.0, 2.0])
    with pytest.raises(ValueError, match="848x480"):
        intersect_gaze_with_depth(ray, np.zeros((480, 640), np.float32), CAMERA)
    with pytest.raises(ValueError, match="float metres"):
        intersect_gaze_with_depth(ray, np.zeros((480, 848), np.uint16), CAMERA)
    with pytest.raises(ValueError, match="camera frame"):
        intersect_gaze_with_depth(ray_in_world(ray, np.eye(4)), np.zeros((480, 848), np.float32), CAMERA)
    with pytest.raises(ValueError, match="mode"):
        IntersectionParams(mode="sphere")
    with pytest.raises(ValueError, match="core_fraction"):
        IntersectionParams(core_fraction=0.0)
    with pytest.raises(ValueError, match="min_core_points"):
        IntersectionParams(min_core_points=0)


# --- gaze rays from Pupil datums --------------------------------------------------------------------


def ray_from(*datums, **kwargs):
    return gaze_ray_from_samples([gaze_sample_from_pupil(d) for d in datums], **kwargs)


def test_monocular_datum_in_millimetres_becomes_metres():
    datum = {"topic": "gaze.3d.0.", "timestamp": 12.5, "confidence": 0.95, "norm_pos": [0.5, 0.5],
             "eye_center_3d": [20.0, 15.0, -20.0], "gaze_normal_3d": [0.0, 0.0, 2.0]}
    ray = ray_from(datum)
    assert ray and np.allclose(ray.origin_m, (0.02, 0.015, -0.02)) and np.allclose(ray.direction, (0, 0, 1))


def test_binocular_datum_is_combined():
    datum = {"topic": "gaze.3d.01.", "timestamp": 1.0, "confidence": 0.9, "norm_pos": [0.5, 0.5],
             "eye_centers_3d": {"0": [20.0, 15.0, -20.0], "1": [-40.0, 15.0, -20.0]},
             "gaze_normals_3d": {"0": [-0.01, 0.0, 1.0], "1": [0.02, 0.0, 1.0]}}
    ray = ray_from(datum)
    assert ray and np.allclose(ray.origin_m, (-0.01, 0.015, -0.02))
    assert np.isclose(np.linalg.norm(ray.direction), 1.0) and ray.direction[0] > 0


def test_samples_are_confidence_weighted_and_low_confidence_dropped():
    base = {"topic": "gaze.3d.0.", "norm_pos": [0.5, 0.5], "eye_center_3d": [0.0, 0.0, 0.0]}
    a = {**base, "timestamp": 1.0, "confidence": 0.9, "gaze_normal_3d": [0.1, 0.0, 1.0]}
    b = {**base, "timestamp": 1.01, "confidence": 0.9, "gaze_normal_3d": [-0.1, 0.0, 1.0]}
    blink = {**base, "timestamp": 1.02, "confidence": 0.1, "gaze_normal_3d": [1.0, 0.0, 0.0]}
    ray = ray_from(a, b, blink)
    assert ray and np.allclose(ray.direction, (0, 0, 1)) and np.isclose(ray.t_pupil_s, 1.005)
    refused = ray_from(blink)
    assert not refused and "confidence" in refused.reason


def test_rays_need_3d_gaze():
    two_d = {"topic": "gaze.2d.0.", "timestamp": 1.0, "confidence": 0.9, "norm_pos": [0.5, 0.5]}
    ray = ray_from(two_d)
    assert isinstance(ray, NoGazeRay) and "2D" in ray.reason
    assert not gaze_ray_from_samples([])


def test_ray_in_world_applies_the_headset_pose():
    ray = ray_towards([0.0, 0.0, 2.0], origin=(0.0, 0.0, 0.0))
    T = np.eye(4)
    T[:3, :3] = [[1, 0, 0], [0, 0, 1], [0, -1, 0]]  # camera z (forward) = world +y
    T[:3, 3] = (0.1, 0.2, 0.3)
    world = ray_in_world(ray, T)
    assert world.frame == "world" and np.allclose(world.origin_m, (0.1, 0.2, 0.3))
    assert np.allclose(world.direction, (0, 1, 0))
