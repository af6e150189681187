"""Robust 3D marker corners from aligned depth, on analytic planes with the thesis noise and with faults."""

from __future__ import annotations

import numpy as np
import pytest

from pupil_plugin.core.camera import CameraIntrinsics
from pupil_plugin.core.depth_correction import DepthCorrection
from pupil_plugin.core.marker_depth import (
    MarkerDepthParams,
    check_depth_image,
    checked_marker_corners_3d,
    marker_corners_3d,
)

SIZE_M = 0.056
INTRINSICS = CameraIntrinsics.from_fov(1280, 720, 69.4, D=[0.1, -0.2, 0.0005, -0.0004, 0.09])
PINHOLE = CameraIntrinsics.from_fov(1280, 720, 69.4)


def unit(v):
    v = np.asarray(v, float)
    return v / np.linalg.norm(v)


def marker_on_plane(centre_m, normal, size_m=SIZE_M, spin_deg=0.0):
    """Corners (4, 3), camera frame, ArUco order, of a marker lying on the plane through ``centre_m``."""
    n = unit(normal)  # out of the face, towards the camera
    up = unit(np.cross(n, [1.0, 0.0, 0.0]) if abs(n[0]) < 0.9 else np.cross(n, [0.0, 1.0, 0.0]))
    a = np.radians(spin_deg)
    right = np.cross(up, n)
    x, y = np.cos(a) * right + np.sin(a) * up, -np.sin(a) * right + np.cos(a) * up
    half = size_m / 2
    return np.array([centre_m + half * (-x + y), centre_m + half * (x + y), centre_m + half * (x - y),
                     centre_m + half * (-x - y)])


def plane_depth(intrinsics, point_m, normal, *, depth_px_per_color_px=1.0):
    """Exact z of the plane through ``point_m`` with ``normal`` at every pixel (0 where it is behind).

    With ``depth_px_per_color_px`` < 1 the plane is sampled on a coarser grid and repeated, as depth aligned
    from a lower-resolution sensor is.
    """
    h, w = intrinsics.height, intrinsics.width
    step = 1.0 / depth_px_per_color_px
    cols = np.minimum(np.floor((np.arange(w) + 0.5) / step) * step + step / 2 - 0.5, w - 1)
    rows = np.minimum(np.floor((np.arange(h) + 0.5) / step) * step + step / 2 - 0.5, h - 1)
    u, v = np.meshgrid(cols, rows)
    rays = intrinsics.rays(np.column_stack([u.ravel(), v.ravel()])).reshape(h, w, 3)
    n = unit(normal)
    z = (n @ point_m) / (rays @ n)
    return np.where(z > 0, z, 0.0).astype(np.float32)


def corners_px(intrinsics, corners_m):
    return intrinsics.project(np.asarray(corners_m).reshape(-1, 3)).reshape(-1, 4, 2)


def test_exact_plane_gives_exact_corners():
    normal = unit([0.0, -0.6, -1.0])
    on_plane = np.array([0.2, 0.1, 1.8])
    other = np.array([-0.4, -0.2, 2.3])
    other = other - ((other - on_plane) @ normal) * normal
    corners_m = np.array([marker_on_plane(on_plane, normal, spin_deg=20), marker_on_plane(other, normal)])
    depth = plane_depth(INTRINSICS, on_plane, normal)
    result = marker_corners_3d(depth, corners_px(INTRINSICS, corners_m), INTRINSICS, SIZE_M,
                               correction=DepthCorrection.identity())
    assert result.valid.all() and result.reasons == ("", "")
    np.testing.assert_allclose(result.corners_camera_m, corners_m, atol=2e-5)
    np.testing.assert_allclose(result.normals_camera, [normal, normal], atol=1e-4)
    assert np.all(result.plane_rms_m < 1e-4)


def test_noisy_coarse_depth_is_averaged_over_the_marker():
    rng = np.random.default_rng(0)
    normal = unit([0.1, -0.7, -1.0])
    errors, normalised = [], []
    for trial in range(20):
        centre = np.array([rng.uniform(-0.5, 0.5), rng.uniform(-0.3, 0.3), rng.uniform(1.7, 2.3)])
        corners_m = marker_on_plane(centre, normal, spin_deg=rng.uniform(0, 90))[None]
        depth = plane_depth(INTRINSICS, centre, normal, depth_px_per_color_px=0.46)
        noisy = depth + rng.normal(0, 0.0116, depth.shape).astype(np.float32)  # thesis Table 1 at 2.25 m
        result = marker_corners_3d(noisy, corners_px(INTRINSICS, corners_m), INTRINSICS, SIZE_M,
                                   correction=DepthCorrection.identity())
        assert result.valid[0], result.reasons
        errors.append(np.linalg.norm(result.corners_camera_m[0] - corners_m[0], axis=1).mean())
        normalised.extend((result.corners_camera_m[0, :, 2] - corners_m[0, :, 2]) / result.corner_depth_sigma_m[0])
    # A single depth pixel is 11.6 mm off on average; a marker's plane puts its corners within a few mm.
    assert np.median(errors) < 0.004
    # The reported uncertainty is the actual error's (samples repeat where depth is coarser: a little optimistic).
    assert 0.5 < np.sqrt(np.mean(np.square(normalised))) < 2.0


def test_the_depth_correction_is_applied():
    normal = unit([0.0, -0.5, -1.0])
    centre = np.array([0.0, 0.0, 2.0])
    corners_m = marker_on_plane(centre, normal)[None]
    true = plane_depth(INTRINSICS, centre, normal)
    grid = np.linspace(0.5, 4.0, 40001)
    raw = np.interp(true, DepthCorrection().apply(grid), grid).astype(np.float32)  # what the thesis camera reads
    pixels = corners_px(INTRINSICS, corners_m)
    corrected = marker_corners_3d(raw, pixels, INTRINSICS, SIZE_M)
    uncorrected = marker_corners_3d(raw, pixels, INTRINSICS, SIZE_M, correction=DepthCorrection.identity())
    np.testing.assert_allclose(corrected.corners_camera_m, corners_m, atol=3e-4)
    assert np.abs(uncorrected.corners_camera_m[0, :, 2] - corners_m[0, :, 2]).mean() > 0.03


def test_holes_and_background_inside_the_marker_do_not_move_the_corners():
    rng = np.random.default_rng(1)
    normal = unit([0.0, -0.6, -1.0])
    centre = np.array([0.1, 0.0, 1.9])
    corners_m = marker_on_plane(centre, normal)[None]
    pixels = corners_px(PINHOLE, corners_m)
    depth = plane_depth(PINHOLE, centre, normal) + rng.normal(0, 0.005, (720, 1280)).astype(np.float32)
    x0, y0 = np.floor(pixels[0].min(axis=0)).astype(int)
    x1, y1 = np.ceil(pixels[0].max(axis=0)).astype(int)
    patch = depth[y0:y1, x0:x1]
    patch[rng.random(patch.shape) < 0.25] = 0.0  # holes
    patch[:, : (x1 - x0) // 4] += 0.3  # a strip of background 30 cm behind (misaligned depth edge)
    result = marker_corners_3d(depth, pixels, PINHOLE, SIZE_M, correction=DepthCorrection.identity())
    assert result.valid[0], result.reasons
    assert np.linalg.norm(result.corners_camera_m[0] - corners_m[0], axis=1).max() < 0.006


@pytest.mark.parametrize(
    ("fault", "reason"),
    [
        ("missing", "depth missing"),
        ("tilted", "tilted"),
        ("scaled", "3D square"),
        ("noisy", "too noisy"),
        ("scattered", "too noisy"),
        ("half off", "depth inconsistent"),
    ],
)
def test_inconsistent_depth_is_rejected_with_a_reason(fault, reason):
    rng = np.random.default_rng(2)
    normal = unit([0.0, -0.6, -1.0])
    centre = np.array([0.0, 0.0, 2.0])
    corners_m = marker_on_plane(centre, normal)[None]
    depth = plane_depth(PINHOLE, centre, normal)
    if fault == "missing":
        depth[rng.random(depth.shape) < 0.7] = 0.0
    elif fault == "tilted":
        depth = plane_depth(PINHOLE, centre, unit([0.9, -0.6, -1.0]))
    elif fault == "scaled":
        depth = depth * np.float32(1.3)
    elif fault == "noisy":
        depth = depth + rng.normal(0, 0.2, depth.shape).astype(np.float32)
    elif fault == "scattered":
        depth = depth + rng.choice([0.0, 0.25, 0.5, 0.75], depth.shape).astype(np.float32)
    elif fault == "half off":
        off = rng.random(depth.shape) < 0.5
        depth = depth + np.where(off, rng.uniform(-1.0, 1.0, depth.shape), 0.0).astype(np.float32)
    result = marker_corners_3d(depth, corners_px(PINHOLE, corners_m), PINHOLE, SIZE_M,
                               correction=DepthCorrection.identity())
    assert not result.valid[0]
    assert reason in result.reasons[0], result.reasons[0]
    assert np.all(np.isnan(result.corners_camera_m[0]))
    if fault == "tilted":  # the reason gives the angle between the depth plane and the marker
        true_deg = np.degrees(np.arccos(normal @ unit([0.9, -0.6, -1.0])))
        assert f"tilted {true_deg:.0f} deg" in result.reasons[0], (true_deg, result.reasons[0])


def test_markers_off_the_image_or_with_bad_corners_are_rejected_alone():
    normal = unit([0.0, -0.6, -1.0])
    good = marker_on_plane(np.array([0.0, 0.0, 2.0]), normal)
    depth = plane_depth(PINHOLE, good.mean(axis=0), normal)
    pixels = np.concatenate([corners_px(PINHOLE, good[None]),
                             np.full((1, 4, 2), np.nan),
                             corners_px(PINHOLE, good[None]) + 2000.0])
    result = marker_corners_3d(depth, pixels, PINHOLE, np.array([SIZE_M, SIZE_M, SIZE_M]),
                               correction=DepthCorrection.identity())
    assert result.valid.tolist() == [True, False, False]
    assert "not finite" in result.reasons[1]
    assert "depth missing" in result.reasons[2]


def test_no_markers():
    result = marker_corners_3d(np.zeros((720, 1280), np.float32), np.zeros((0, 4, 2)), PINHOLE, SIZE_M)
    assert len(result) == 0 and result.corners_camera_m.shape == (0, 4, 3)
    result = checked_marker_corners_3d(np.zeros((720, 1280), np.float32), np.zeros((0, 4, 2)), PINHOLE,
                                       np.zeros(0), correction=DepthCorrection(), params=MarkerDepthParams())
    assert len(result) == 0 and result.corners_camera_m.shape == (0, 4, 3)


def test_bad_arguments_raise():
    depth = np.zeros((720, 1280), np.float32)
    with pytest.raises(ValueError, match="float"):
        check_depth_image(depth.astype(np.uint16), PINHOLE)
    with pytest.raises(ValueError, match="2D"):
        check_depth_image(depth[..., None], PINHOLE)
    with pytest.raises(ValueError):
        check_depth_image(np.zeros((480, 848), np.float32), PINHOLE)
    with pytest.raises(ValueError, match="corners_px"):
        marker_corners_3d(depth, np.zeros((2, 3, 2)), PINHOLE, SIZE_M)
    with pytest.raises(ValueError, match="marker sizes"):
        marker_corners_3d(depth, np.zeros((1, 4, 2)), PINHOLE, -1.0)
    with pytest.raises(ValueError):
        MarkerDepthParams(grid=2)
    with pytest.raises(ValueError):
        MarkerDepthParams(min_depth_m=3.0, max_depth_m=2.0)


def _scene(intrinsics, rng):
    """Depth (float32) of a tilted table with noise, holes and a misaligned strip of background, and the pixel
    corners of markers on it: several sizes, one partly off the image, one with NaN corners."""
    normal = unit([0.05, -0.6, -1.0])
    on_plane = np.array([0.0, 0.0, 1.9])
    sizes = np.array([SIZE_M, SIZE_M, 0.04, 0.08, SIZE_M, SIZE_M, SIZE_M])
    centres = [np.array(c) for c in ([-0.3, -0.15, 1.8], [0.25, 0.1, 2.0], [0.0, 0.2, 2.2], [-0.2, 0.25, 2.1],
                                     [0.35, -0.2, 1.85], [0.0, 0.0, 1.9], [0.1, -0.1, 1.9])]
    centres = [c - ((c - on_plane) @ normal) * normal for c in centres]
    corners_m = np.array([marker_on_plane(c, normal, size_m=s, spin_deg=rng.uniform(0, 90))
                          for c, s in zip(centres, sizes)])
    depth = plane_depth(intrinsics, on_plane, normal, depth_px_per_color_px=0.6)
    depth += rng.normal(0, 0.004, depth.shape).astype(np.float32)
    depth[rng.random(depth.shape) < 0.1] = 0.0
    pixels = corners_px(intrinsics, corners_m)
    x0, y0 = np.floor(pixels[1].min(axis=0)).astype(int)
    x1, y1 = np.ceil(pixels[1].max(axis=0)).astype(int)
    depth[y0:y1, x0:(x0 + x1) // 2] += 0.25  # background seen through the marker's left half
    pixels[4] += [intrinsics.width - pixels[4, :, 0].mean(), 0.0]  # half off the right edge
    pixels[6, 2] = np.nan
    return depth, pixels, sizes, np.repeat(normal[None], len(sizes), axis=0)


@pytest.mark.parametrize("intrinsics", [INTRINSICS, PINHOLE], ids=["distorted", "pinhole"])
@pytest.mark.parametrize("hints", ["none", "undistorted", "normals"])
@pytest.mark.parametrize("entry", ["checking", "checked"])
def test_all_markers_at_once_equal_one_marker_at_a_time(intrinsics, hints, entry):
    # The oracle: the same algorithm written marker by marker (least squares per iteration, medians by sorting,
    # each sample's ray undistorted by OpenCV, image normals by solvePnPGeneric), the benchmark's baseline.
    from benchmarks.bench_marker_depth import per_marker_corners_3d

    depth, pixels, sizes, normals = _scene(intrinsics, np.random.default_rng(3))
    kwargs = {}
    if hints == "undistorted":
        kwargs["undistorted_px"] = np.where(np.isfinite(pixels), intrinsics.undistort_pixels(
            np.nan_to_num(pixels).reshape(-1, 2)).reshape(pixels.shape), np.nan)
    elif hints == "normals":
        normals[3] = np.nan  # unknown: checked against the image's normals
        kwargs["expected_normals_camera"] = normals
    if entry == "checking":
        ours = marker_corners_3d(depth, pixels, intrinsics, sizes, **kwargs)
    else:  # the localizer's entry, for input it has checked
        ours = checked_marker_corners_3d(depth, pixels, intrinsics, sizes, correction=DepthCorrection(),
                                         params=MarkerDepthParams(), **kwargs)
    oracle = per_marker_corners_3d(depth, pixels, intrinsics, sizes, **kwargs)
    assert ours.reasons == oracle.reasons
    assert ours.valid.tolist() == oracle.valid.tolist()
    assert ours.valid.sum() >= 4 and "not finite" in ours.reasons[6] and "inconsistent" in ours.reasons[1]
    np.testing.assert_array_equal(ours.samples, oracle.samples)
    valid = ours.valid
    np.testing.assert_allclose(ours.corners_camera_m[valid], oracle.corners_camera_m[valid], rtol=1e-9, atol=0)
    np.testing.assert_allclose(ours.corner_depth_sigma_m[valid], oracle.corner_depth_sigma_m[valid], rtol=1e-8)
    np.testing.assert_allclose(ours.plane_rms_m[valid], oracle.plane_rms_m[valid], rtol=1e-9)
    np.testing.assert_allclose(ours.normals_camera[valid], oracle.normals_camera[valid], rtol=0, atol=1e-10)
    assert np.all(np.isnan(ours.corners_camera_m[~valid])) and np.all(np.isnan(ours.corner_depth_sigma_m[~valid]))


def test_a_marker_without_area_is_rejected_without_failing_the_others():
    # All samples of a marker shrunk to the principal point have the ray (0, 0, 1): the plane's normal matrix is
    # singular. That marker is rejected; the others get what they get alone.
    intrinsics = CameraIntrinsics.from_fov(1281, 721, 69.4)
    assert (intrinsics.cx, intrinsics.cy) == (640.0, 360.0)
    normal = unit([0.0, -0.6, -1.0])
    good = np.array([marker_on_plane(np.array([x, 0.1, 2.0]), normal) for x in (-0.3, 0.3)])
    depth = plane_depth(intrinsics, np.array([0.0, 0.0, 2.0]), normal)
    pixels = np.concatenate([corners_px(intrinsics, good[:1]), np.full((1, 4, 2), [640.0, 360.0]),
                             corners_px(intrinsics, good[1:])])
    result = marker_corners_3d(depth, pixels, intrinsics, SIZE_M, correction=DepthCorrection.identity())
    alone = marker_corners_3d(depth, pixels[[0, 2]], intrinsics, SIZE_M, correction=DepthCorrection.identity())
    assert result.valid.tolist() == [True, False, True] and result.reasons[1]
    np.testing.assert_allclose(result.corners_camera_m[[0, 2]], alone.corners_camera_m, rtol=1e-12)
    np.testing.assert_allclose(result.corner_depth_sigma_m[[0, 2]], alone.corner_depth_sigma_m, rtol=1e-12)
