"""The issue's accuracy targets on simulator scenes (thesis depth noise, camera about 2 m from the table).

All map markers in view: median translation error ≤ 3 mm, rotation ≤ 0.2°; the thesis' four markers #3, #5, #8,
#10 only: ≤ 10 mm and ≤ 0.5°. On fewer frames than ``benchmarks/bench_localization.py`` (which prints the full
table, PnP beside it, and more conditions), at the D435 colour resolution 1920×1080.
"""

from __future__ import annotations

import numpy as np
import pytest

from pupil_plugin.core.localization import HeadsetLocalizer, LocalizerParams, MarkerMap
from pupil_plugin.core.workspace import default_workspace_path, load_workspace
from pupil_plugin.simulator.head_motion import SwayingHead, default_head_pose
from pupil_plugin.simulator.render_world import WorldRenderer
from pupil_plugin.simulator.scene import default_scene_path, load_scene
from pupil_plugin.simulator.world_camera import d435
from shared.geometry import rotation_angle_between

WORKSPACE = load_workspace(default_workspace_path())
FRAMES = 16
TARGETS = {"all": (3.0, 0.2), "four": (10.0, 0.5)}  # median translation mm, median rotation deg


def render(blur_sigma_px=0.0, image_noise_std=2.0, seed=0):
    camera = d435((1920, 1080))
    renderer = WorldRenderer(load_scene(default_scene_path()), camera.color, depth=camera.depth,
                             blur_sigma_px=blur_sigma_px, image_noise_std=image_noise_std,
                             rng=np.random.default_rng(seed))
    head = SwayingHead(default_head_pose(2.0), rng=np.random.default_rng(seed))
    times = np.arange(FRAMES) / 30.0
    return camera.color, times, [renderer.render(head.T_world_camera(t)) for t in times]


@pytest.fixture(scope="module")
def clean():
    return render(seed=4)


@pytest.fixture(scope="module")
def blurred():
    return render(blur_sigma_px=1.0, image_noise_std=6.0, seed=5)


def marker_map(which: str) -> MarkerMap:
    full = MarkerMap.from_workspace(WORKSPACE)
    if which == "all":
        return full
    keep = np.isin(full.ids, (3, 5, 8, 10))
    return MarkerMap(full.ids[keep], full.corners_world_m[keep], full.dictionary)


def median_errors(sequence, which, method):
    intrinsics, times, frames = sequence
    localizer = HeadsetLocalizer(marker_map(which), intrinsics, LocalizerParams(method=method))
    translation_mm, rotation_deg = [], []
    for t, frame in zip(times, frames):
        result = localizer.update(frame.bgr, frame.depth_m, float(t))
        assert result, result.reason
        assert result.method == method
        T = result.T_world_camera
        translation_mm.append(1000 * np.linalg.norm(T[:3, 3] - frame.T_world_camera[:3, 3]))
        rotation_deg.append(np.degrees(rotation_angle_between(T[:3, :3], frame.T_world_camera[:3, :3])))
    return float(np.median(translation_mm)), float(np.median(rotation_deg))


@pytest.mark.parametrize("which", ["all", "four"])
@pytest.mark.parametrize("method", ["fused", "horn", "pnp"])
def test_accuracy_targets_as_rendered(clean, which, method):
    translation_mm, rotation_deg = median_errors(clean, which, method)
    max_translation_mm, max_rotation_deg = TARGETS[which]
    assert translation_mm <= max_translation_mm and rotation_deg <= max_rotation_deg, (translation_mm, rotation_deg)


@pytest.mark.parametrize("which", ["all", "four"])
def test_accuracy_targets_on_a_blurred_noisy_image(blurred, which):
    translation_mm, rotation_deg = median_errors(blurred, which, LocalizerParams().method)
    max_translation_mm, max_rotation_deg = TARGETS[which]
    assert translation_mm <= max_translation_mm and rotation_deg <= max_rotation_deg, (translation_mm, rotation_deg)


def test_most_map_markers_in_view_are_used(clean):
    intrinsics, times, frames = clean
    localizer = HeadsetLocalizer(WORKSPACE, intrinsics)
    for t, frame in zip(times[:5], frames[:5]):
        result = localizer.update(frame.bgr, frame.depth_m, float(t))
        assert len(result.markers_used) >= len(frame.markers.ids) - 1
