"""Plugin settings: lenient reading of saved sessions, strict edits, the pipeline and transport they build."""

from __future__ import annotations

from dataclasses import replace

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from pupil_plugin.core.blink_profile import BlinkProfile, save_blink_profile
from pupil_plugin.core.depth_correction import THESIS_DEPTH_COEFFICIENTS, DepthCorrection
from pupil_plugin.core.eye_openness import OpennessParams
from pupil_plugin.core.gaze_intersection import intersect_gaze_with_depth, pixel_rays
from pupil_plugin.core.gaze_ray import GazeRay
from pupil_plugin.core.localization import LocalizerParams
from pupil_plugin.plugin_settings import (
    PluginSettings,
    depth_coefficients_from_text,
    depth_coefficients_text,
    pipeline_config_from_settings,
    settings_from_init_dict,
    transport_from_settings,
)
from pupil_plugin.simulator.head_motion import default_head_pose
from pupil_plugin.simulator.world_camera import d435
from shared.messages import GoalMethod

VALUES = st.one_of(st.none(), st.booleans(), st.integers(-10, 10), st.floats(allow_nan=True), st.text(max_size=8),
                   st.lists(st.integers(), max_size=2))
KEYS = st.sampled_from(list(PluginSettings().to_init_dict()) + ["unknown", "mode2"])


@settings(max_examples=200, deadline=None)
@given(st.dictionaries(KEYS, VALUES, max_size=6))
def test_any_saved_dict_reads_without_raising_and_round_trips(init):
    settings_, problems = settings_from_init_dict(init)
    saved = settings_.to_init_dict()
    assert settings_from_init_dict(saved) == (settings_, ())
    msgpack.packb(saved, use_bin_type=True)  # Pupil saves it with msgpack
    bad = [k for k in init if k not in saved]
    assert all(any(repr(k) in p for p in problems) for k in bad)


def test_defaults_and_problems_name_the_key():
    s, problems = settings_from_init_dict({"mode": "nearest", "radius_m": 9.0, "x": 1, "enabled": 1})
    assert s == PluginSettings()
    assert len(problems) == 4 and any("'x'" in p for p in problems) and any("radius_m" in p for p in problems)
    assert settings_from_init_dict("junk")[0] == PluginSettings()


@pytest.mark.parametrize("change, message", [
    ({"mode": "look"}, "mode"), ({"tracker_id": "a b"}, "tracker_id"), ({"robot_id": "tracker"}, "reserved"),
    ({"zenoh_connect": "127.0.0.1:7447"}, "zenoh_connect"), ({"offset_m": float("nan")}, "offset_m"),
    ({"worker_thread": "yes"}, "worker_thread"), ({"colour": 1}, "unknown"), ({"stability_window_s": 0}, "between"),
])
def test_strict_edits_name_the_bad_setting(change, message):
    with pytest.raises(ValueError, match=message):
        PluginSettings().replace(**change)


def test_pipeline_config_carries_the_settings(tmp_path):
    profile = save_blink_profile(BlinkProfile(openness=OpennessParams(shade_threshold=0.2)), tmp_path / "p.json")
    s = PluginSettings(mode="gaze_intersection", radius_m=0.05, cone_half_angle_deg=2.0, offset_m=0.1,
                       stability_window_s=1.5, intersection_shape="cylinder", blink_profile_path=str(profile))
    config = pipeline_config_from_settings(s)
    assert config.mode is GoalMethod.GAZE_INTERSECTION and config.decision.offset_m == 0.1
    assert config.intersection.mode == "cylinder" and config.intersection.radius_m == 0.05
    assert config.intersection.cone_half_angle_deg == 2.0 and config.stability.window_s == 1.5
    assert config.profile.openness.shade_threshold == 0.2


def test_missing_or_broken_files_are_problems_not_exceptions(tmp_path):
    assert "cannot load workspace" in pipeline_config_from_settings(
        PluginSettings(workspace_path=str(tmp_path / "none.toml"))).reason
    (tmp_path / "bad.json").write_text("{")
    assert "cannot load blink profile" in pipeline_config_from_settings(
        PluginSettings(blink_profile_path=str(tmp_path / "bad.json"))).reason
    (tmp_path / "z.toml").write_text("[other]\n")
    assert "no [zenoh] table" in transport_from_settings(PluginSettings(zenoh_config_path=str(tmp_path / "z.toml"))).reason
    (tmp_path / "z2.toml").write_text('[zenoh]\nmode = "client"\nlisten = ["tcp/127.0.0.1:1"]\nconnect = ["tcp/x:1"]\n')
    assert "does not accept connections" in transport_from_settings(
        PluginSettings(zenoh_config_path=str(tmp_path / "z2.toml"))).reason


def test_transport_is_a_client_with_the_tracker_lease(tmp_path):
    t = transport_from_settings(PluginSettings(zenoh_connect="tcp/127.0.0.1:7500"))
    assert t.mode == "client" and t.connect == ("tcp/127.0.0.1:7500",) and t.listen == () and t.lease_ms == 1000
    (tmp_path / "z.toml").write_text('[zenoh]\nconnect = ["tcp/127.0.0.1:7600"]\n')
    t = transport_from_settings(PluginSettings(zenoh_config_path=str(tmp_path / "z.toml")))
    assert t.connect == ("tcp/127.0.0.1:7600",) and t.mode == "client"


# --- the depth correction polynomial -----------------------------------------------------------------------------

def test_depth_correction_defaults_to_the_camera_and_survives_a_saved_session():
    default = PluginSettings()
    assert default.depth_correction is None
    # By the camera: none for a RealSense D400, thesis Eq. 4.1 (the R200's, and the simulator's bias) otherwise.
    assert default.depth_coefficients("Intel RealSense D435") == (1.0, 0.0)
    assert default.depth_coefficients("Intel RealSense D415") == (1.0, 0.0)
    for other in ("", "Pupil Cam1 ID2", "Intel RealSense R200"):
        assert default.depth_coefficients(other) == (-0.0158, 0.0798, 0.8361, 0.0933) == THESIS_DEPTH_COEFFICIENTS
    saved = msgpack.unpackb(msgpack.packb(default.to_init_dict(), use_bin_type=True), raw=False)
    assert saved["depth_correction"] is None and settings_from_init_dict(saved) == (default, ())
    s = PluginSettings(depth_correction=[0.002, 0.99, 0.01])
    assert s.depth_coefficients("Intel RealSense D435") == (0.002, 0.99, 0.01)  # a chosen one holds on any camera
    # A session saved before "by camera" (no settings_version) holds its default, Eq. 4.1, as a list: by camera now.
    old = {"mode": "closest_marker", "depth_correction": [-0.0158, 0.0798, 0.8361, 0.0933]}
    assert settings_from_init_dict(old) == (PluginSettings(mode="closest_marker"), ())
    chosen = dict(old, settings_version=2)  # this version's session: an explicit choice is kept
    assert settings_from_init_dict(chosen)[0].depth_correction == THESIS_DEPTH_COEFFICIENTS
    custom = {"depth_correction": [0.002, 0.99, 0.01]}  # any other polynomial from an old session is kept
    assert settings_from_init_dict(custom)[0].depth_correction == (0.002, 0.99, 0.01)
    assert s.depth_correction == (0.002, 0.99, 0.01)
    saved = msgpack.unpackb(msgpack.packb(s.to_init_dict(), use_bin_type=True), raw=False)  # as Pupil saves it
    assert saved == s.to_init_dict() and saved["depth_correction"] == [0.002, 0.99, 0.01]
    assert settings_from_init_dict(saved) == (s, ())
    assert s.replace(depth_correction=(1, 0)).depth_correction == (1.0, 0.0)


@pytest.mark.parametrize("value, message", [
    ([], "not empty"), ([1.0, float("nan")], "finite"), ((float("inf"),), "finite"), ([10**400, 0], "finite"),
    ("1, 0", "list of polynomial coefficients"), (1.0, "list"),
    ([True, 0.0], "numbers"), (["1", "0"], "numbers"), ([[1.0], [0.0]], "numbers"),
])
def test_bad_depth_corrections_are_refused_with_a_reason(value, message):
    with pytest.raises(ValueError, match=f"depth_correction.*{message}"):
        PluginSettings().replace(depth_correction=value)
    s, problems = settings_from_init_dict({"depth_correction": value})
    assert s.depth_correction is None
    assert len(problems) == 1 and "'depth_correction'" in problems[0] and "using the default" in problems[0]


@settings(max_examples=100, deadline=None)
@given(st.lists(st.floats(allow_nan=False, allow_infinity=False), min_size=1, max_size=6))
def test_depth_coefficients_text_reads_back_exactly(coefficients):
    text = depth_coefficients_text(coefficients)
    assert depth_coefficients_from_text(text) == tuple(coefficients)


def test_depth_coefficients_text_takes_what_fit_depth_prints():
    assert depth_coefficients_from_text(" -0.0158,0.0798 , 0.8361, 0.0933 ") == THESIS_DEPTH_COEFFICIENTS
    assert depth_coefficients_from_text("[0.0, 1.0, 0.0]") == (0.0, 1.0, 0.0)  # fit-depth's TOML array
    assert depth_coefficients_from_text("1, 0,") == (1.0, 0.0)


@pytest.mark.parametrize("text, message", [
    ("", "no coefficients"), ("[ ]", "no coefficients"), ("1 0", "'1 0' is not a number"),
    ("1,,0", "'' is not a number"), ("1; 0", "'1; 0' is not a number"), ("nan, 1", "finite"), ("1e999", "finite"),
])
def test_bad_depth_coefficient_text_says_why(text, message):
    with pytest.raises(ValueError, match=message):
        depth_coefficients_from_text(text)


@pytest.mark.parametrize("coefficients", [THESIS_DEPTH_COEFFICIENTS, (1.0, 0.0), (0.001, 0.995, 0.004)])
def test_the_depth_correction_setting_reaches_the_localizer(coefficients):
    config = pipeline_config_from_settings(PluginSettings(depth_correction=coefficients))
    assert config.localizer.correction == DepthCorrection(coefficients)
    assert replace(config.localizer, correction=LocalizerParams().correction) == LocalizerParams()


def test_the_camera_chooses_the_correction_the_settings_leave_to_it():
    d400 = pipeline_config_from_settings(PluginSettings(), camera_name="Intel RealSense D435")
    assert d400.localizer.correction.is_identity
    unknown = pipeline_config_from_settings(PluginSettings())
    assert unknown.localizer.correction == DepthCorrection(THESIS_DEPTH_COEFFICIENTS)
    chosen = pipeline_config_from_settings(PluginSettings(depth_correction=THESIS_DEPTH_COEFFICIENTS),
                                           camera_name="Intel RealSense D435")
    assert chosen.localizer.correction == DepthCorrection(THESIS_DEPTH_COEFFICIENTS)


def test_identity_correction_puts_the_gaze_point_of_an_unbiased_camera_on_the_target():
    """A D400-like camera (exact depth of the table plane): the thesis's R200 polynomial pulls the gaze point at
    marker #7 several cm off; the identity setting leaves it on the target (geometry is the oracle)."""
    camera = d435((848, 480)).color
    T_world_camera = default_head_pose()
    R, t = T_world_camera[:3, :3], T_world_camera[:3, 3]
    rays_world = pixel_rays(camera) @ R.T
    z_camera = -t[2] / rays_world[..., 2]  # the table plane z_world = 0
    depth_m = np.where(z_camera > 0, z_camera, 0.0).astype(np.float32)
    target_world_m = np.array([0.0, -0.6, 0.0])
    direction = R.T @ (target_world_m - t)
    ray = GazeRay(np.zeros(3), direction / np.linalg.norm(direction), 0.0, 1.0)

    def error_m(coefficients):
        config = pipeline_config_from_settings(PluginSettings(depth_correction=coefficients))
        hit = intersect_gaze_with_depth(ray, depth_m, camera, config.intersection_params,
                                        correction=config.localizer.correction)
        return np.linalg.norm(R @ hit.point_m + t - target_world_m)

    assert error_m((1.0, 0.0)) < 0.002
    assert error_m(THESIS_DEPTH_COEFFICIENTS) > 0.02
