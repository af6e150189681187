"""Gaze ray ∩ depth: analytic depth images of planes are the ground truth; the full-cloud Eq. 5.1 is the reference."""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np
import pytest

from pupil_plugin.core.camera import CameraIntrinsics
from pupil_plugin.core.depth_correction import DepthCorrection
from pupil_plugin.core.depth_noise_model import depth_std_m
from pupil_plugin.core.gaze_intersection import (
    IntersectionParams,
    _band_discs,
    _band_pixels,
    _clear_of_band,
    _equation_5_1,
    _intersect_in_band,
    _scan_window,
    _window_candidates,
    intersect_gaze_with_depth,
    intersect_gaze_with_full_cloud,
    pixel_rays,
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


# --- the band's points without drawing the band ---------------------------------------------------------
# intersect_gaze_with_depth finds the band's points by a float32 prefilter over the band's bounding box and the
# exact float64 test, without drawing the band; drawing it (_band_pixels) and running Eq. 5.1 on its pixels is
# the definition. The two must agree to the bit: same points, same order, same numbers.

PARAMS = [
    IntersectionParams(),
    IntersectionParams(require_plane=False),
    IntersectionParams(mode="cylinder", radius_m=0.03),
    IntersectionParams(min_range_m=0.0, max_range_m=2.2, normal_fit="pca"),
    IntersectionParams(radius_m=0.01, cone_half_angle_deg=0.5, max_radius_m=0.02, min_points=5),
]
CORRECTIONS = [None, DepthCorrection(), DepthCorrection.identity(), DepthCorrection((0.02, 0.97, 0.01))]


def drawn_band_result(ray, depth, camera, params, correction):
    depth = np.asarray(depth)
    return _intersect_in_band(depth, _band_pixels(ray, camera, params), ray, camera, params, correction)


def assert_same_result(fast, drawn):
    assert type(fast) is type(drawn), (fast, drawn)
    for field in dataclasses.fields(drawn):
        a, b = getattr(fast, field.name), getattr(drawn, field.name)
        if isinstance(b, np.ndarray):
            assert a.shape == b.shape and np.array_equal(a, b), field.name
        else:
            assert a == b, (field.name, a, b)


def random_scene(rng):
    """A slanted wall, plates in front of it, depth noise, holes (0) and a few NaNs."""
    wall_normal = np.array([rng.uniform(-0.5, 0.5), rng.uniform(-0.8, 0.2), -1.0])
    planes = [((0.0, 0.0, rng.uniform(1.4, 3.2)), wall_normal, None)]
    for _ in range(rng.integers(0, 3)):
        z = rng.uniform(0.5, 2.0)
        planes.append(((rng.uniform(-0.4, 0.4) * z, rng.uniform(-0.3, 0.3) * z, z),
                       (rng.uniform(-0.3, 0.3), rng.uniform(-0.3, 0.3), -1.0), rng.uniform(0.03, 0.3)))
    depth = render(planes, rng=rng if rng.random() < 0.7 else None)
    holes = rng.random(depth.shape) < rng.uniform(0.0, 0.3)
    depth[holes] = 0.0
    depth[rng.random(depth.shape) < 0.001] = np.nan
    return depth


def random_ray(rng, depth):
    """Towards a random pixel (some outside the image), through the surface there or short of it."""
    u, v = rng.uniform(-60, CAMERA.width + 60), rng.uniform(-60, CAMERA.height + 60)
    ray = CAMERA.rays(np.array([[u, v]]))[0]
    z = depth[int(np.clip(v, 0, CAMERA.height - 1)), int(np.clip(u, 0, CAMERA.width - 1))]
    z = z if np.isfinite(z) and z > 0 else rng.uniform(0.7, 3.0)
    return ray_towards(ray * z * rng.uniform(0.9, 1.1),
                       origin=(0.02, 0.015, -0.02) + rng.normal(scale=0.01, size=3))


def test_fast_selection_is_the_drawn_band_to_the_bit_on_random_scenes():
    rng = np.random.default_rng(21)
    left, right = ((0.0, 0.0, 2.0), (1.0, 0.0, -1.0), None), ((0.0, 0.0, 2.0), (-1.0, 0.0, -1.0), None)
    plate_on_wall = [((0.0, 0.0, 2.0), (0.0, 0.0, -1.0), None), ((0.1, 0.0, 1.4), (0.0, 0.0, -1.0), 0.1)]
    corner = np.minimum(render([left]), render([right]))
    scenes = [(random_scene(rng), []) for _ in range(6)] + [
        (corner, [(ray_towards([0.0, 0.0, 2.0]), IntersectionParams(mode="cylinder", radius_m=0.05)),
                  (ray_towards([0.0, 0.0, 2.0]), IntersectionParams(require_plane=False))]),
        (render(plate_on_wall, rng=rng), [(ray_passing([0.23, 0.0, 1.4]), IntersectionParams()),
                                          (ray_passing([0.23, 0.0, 1.4]), IntersectionParams(core_fraction=1.0))])]
    seen = set()
    for depth, chosen in scenes:
        for k in range(18):
            ray, params = chosen[k] if k < len(chosen) else (random_ray(rng, depth), PARAMS[rng.integers(len(PARAMS))])
            correction = CORRECTIONS[rng.integers(len(CORRECTIONS))]
            image = [depth, depth.astype(np.float64), np.asfortranarray(depth)][rng.integers(3)]
            fast = intersect_gaze_with_depth(ray, image, CAMERA, params, correction=correction)
            assert_same_result(fast, drawn_band_result(ray, image, CAMERA, params, correction))
            seen.add(("planar" if fast.planar else "not planar") if fast else fast.reason.split(" ")[0])
    assert {"planar", "not planar", "not", "only", "the"} <= seen  # hits, refusals, empty selections, misses


def boundary_depth(camera, ray, params, window, *, relative, correction, dtype, rng):
    """Depth putting each window pixel's point at distance (1 + relative) x the acceptance radius from the ray
    once corrected: for the cylinder, and for the cone where its radius grows linearly (on the pixel's ray)."""
    x0, y0, x1, y1 = window
    r = pixel_rays(camera)[y0:y1, x0:x1].reshape(-1, 3)
    o, d = ray.origin_m, ray.direction
    rd, ro, od, oo = r @ d, r @ o, o @ d, o @ o
    if params.mode == "cylinder":  # |z r - o|² - ((z r - o)·d)² = R²
        k2 = (params.radius_m * (1 + relative)) ** 2
        a, b, c = np.einsum("ij,ij->i", r, r) - rd**2, -2 * (ro - rd * od), oo - od**2 - k2
    else:  # ... = (s tan)², s = z r·d - o·d
        t2 = (np.tan(np.radians(params.cone_half_angle_deg)) * (1 + relative)) ** 2
        a = np.einsum("ij,ij->i", r, r) - rd**2 - t2 * rd**2
        b = -2 * (ro - rd * od) + 2 * t2 * rd * od
        c = oo - od**2 - t2 * od**2
    with np.errstate(invalid="ignore", divide="ignore"):
        root = np.sqrt(b * b - 4 * a * c)
        z = np.where(rng.random(len(a)) < 0.5, (-b + root) / (2 * a), (-b - root) / (2 * a))
    z = np.where(np.isfinite(z) & (z > 0), z, 0.0)
    if correction is not None:  # the measured depth the correction turns into z (Newton on the polynomial)
        polynomial = np.poly1d(correction.coefficients)
        measured = z.copy()
        for _ in range(30):
            measured -= (polynomial(measured) - z) / polynomial.deriv()(measured)
        z = np.where(z > 0, measured, 0.0)
    depth = np.zeros((camera.height, camera.width), dtype)
    depth[y0:y1, x0:x1] = z.reshape(y1 - y0, x1 - x0)
    return depth


@pytest.mark.parametrize("mode", ["cylinder", "cone"])
def test_points_at_the_acceptance_radius_pass_the_prefilter_whatever_their_rounding(mode):
    # Depths put points within float32 rounding of the acceptance radius, inside and outside: whatever the
    # float64 test keeps, the float32 prefilter must pass (its margins bound its rounding errors).
    rng = np.random.default_rng(4)
    params = (IntersectionParams(mode="cylinder", radius_m=0.04, min_points=3) if mode == "cylinder"
              else IntersectionParams(cone_half_angle_deg=3.0, radius_m=0.005, max_radius_m=0.5, min_points=3))
    kept_total = 0
    variants = [(None, np.float32), (DepthCorrection.identity(), np.float64), (DepthCorrection(), np.float32),
                (DepthCorrection(), np.float64)]
    for relative in (-1e-6, -1e-8, 0.0, 1e-8):
        for correction, dtype in variants:
            ray = ray_towards([rng.uniform(-0.5, 0.5), rng.uniform(-0.3, 0.3), 2.0])
            window = _scan_window(_band_discs(ray, CAMERA, params))
            depth = boundary_depth(CAMERA, ray, params, window, relative=relative, correction=correction,
                                   dtype=dtype, rng=rng)
            flat, _ = _window_candidates(depth, window, ray, CAMERA, params, correction)
            x0, y0, x1, y1 = window
            z = depth[y0:y1, x0:x1].reshape(-1).astype(np.float64)
            z = z if correction is None else correction.apply(z)
            points = pixel_rays(CAMERA)[y0:y1, x0:x1].reshape(-1, 3) * z[:, None]
            kept = np.flatnonzero(_equation_5_1(ray, points, params)[3] & (z > 0))
            assert np.isin(kept, flat).all()
            kept_total += len(kept)
            fast = intersect_gaze_with_depth(ray, depth, CAMERA, params, correction=correction)
            assert_same_result(fast, drawn_band_result(ray, depth, CAMERA, params, correction))
    assert kept_total > 1000  # the boundary was populated


def test_disc_interiors_are_in_the_drawn_band_and_clear_pixels_are_not():
    # What the fast path assumes of cv2's drawing: every pixel within radius − 1 of a disc's centre is drawn, the
    # band stays in its scan window, and a pixel _clear_of_band calls clear is not drawn.
    rng = np.random.default_rng(9)
    for camera in (CAMERA, CameraIntrinsics.from_fov(1280, 720, 69.4, D=[0.105, -0.235, 0.0006, -0.0004, 0.095])):
        for _ in range(12):
            ray = ray_towards([rng.uniform(-1.5, 1.5), rng.uniform(-1.0, 1.0), rng.uniform(0.5, 3.0)],
                              origin=rng.normal(scale=0.03, size=3))
            params = PARAMS[rng.integers(len(PARAMS))]
            band = _band_discs(ray, camera, params)
            if band is None:
                continue
            mask = np.zeros(camera.height * camera.width, bool)
            mask[_band_pixels(ray, camera, params)] = True
            mask = mask.reshape(camera.height, camera.width)
            x0, y0, x1, y1 = _scan_window(band)
            assert mask.sum() == mask[y0:y1, x0:x1].sum()
            bx0, by0, bx1, by1 = band.box
            ys, xs = np.mgrid[by0:by1, bx0:bx1]
            px, py = xs.ravel() - bx0, ys.ravel() - by0
            inside = np.zeros(px.shape, bool)
            for (cx, cy), r in zip(band.centres, band.radii):
                inside |= (px - cx) ** 2 + (py - cy) ** 2 <= (r - 1) ** 2
            assert mask[by0:by1, bx0:bx1].ravel()[inside].all()
            # Pixels next to the band (a ring 2-8 px out) and in it: none called clear is drawn.
            near = cv2.dilate(mask.astype(np.uint8), np.ones((17, 17), np.uint8)).astype(bool)
            ring_y, ring_x = np.nonzero(near[by0:by1, bx0:bx1])
            pick = rng.choice(len(ring_x), size=min(300, len(ring_x)), replace=False)
            for qx, qy in zip(ring_x[pick], ring_y[pick]):
                if _clear_of_band(np.array([qx]), np.array([qy]), band):
                    assert not mask[qy + by0, qx + bx0]


def test_undecided_selections_fall_back_to_the_drawn_band():
    wall = [((0.0, 0.0, 2.0), (0.0, 0.0, -1.0), None)]
    depth = render(wall)
    ray = ray_towards([0.1, 0.05, 2.0])
    # Infinite depth: no bound on the float32 rounding, the band is drawn.
    with_inf = depth.copy()
    with_inf[240, 400] = np.inf
    assert_same_result(intersect_gaze_with_depth(ray, with_inf, CAMERA, correction=DepthCorrection()),
                       drawn_band_result(ray, with_inf, CAMERA, IntersectionParams(), DepthCorrection()))
    # Valid depth only in a thin ring around the band's rim, nothing near the ray: "only 0 points" or "no valid
    # depth", whichever the drawn band says.
    band = _band_discs(ray, CAMERA, IntersectionParams())
    drawn = np.zeros(CAMERA.height * CAMERA.width, bool)
    drawn[_band_pixels(ray, CAMERA, IntersectionParams())] = True
    drawn = drawn.reshape(CAMERA.height, CAMERA.width).astype(np.uint8)
    for grow, shrink in ((3, 0), (0, 2), (1, 1)):
        outer = cv2.dilate(drawn, np.ones((2 * grow + 1,) * 2, np.uint8)) if grow else drawn
        inner = cv2.erode(drawn, np.ones((2 * shrink + 1,) * 2, np.uint8)) if shrink else drawn
        rim = np.where((outer > 0) & ~(inner > 0) if shrink else (outer > 0) & ~(drawn > 0), 5.0, 0.0)
        rim = rim.astype(np.float32)  # 5 m: beyond the useful range, valid depth but never selected
        assert band is not None
        fast = intersect_gaze_with_depth(ray, rim, CAMERA)
        assert not fast and fast.n_points == 0
        assert_same_result(fast, drawn_band_result(ray, rim, CAMERA, IntersectionParams(), None))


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
