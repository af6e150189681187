"""Plugin settings: lenient reading of saved sessions, strict edits, the pipeline and transport they build."""

from __future__ import annotations

import msgpack
import pytest
from hypothesis import given, settings, strategies as st

from pupil_plugin.core.blink_profile import BlinkProfile, save_blink_profile
from pupil_plugin.core.eye_openness import OpennessParams
from pupil_plugin.plugin_settings import (
    PluginSettings,
    pipeline_config_from_settings,
    settings_from_init_dict,
    transport_from_settings,
)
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
