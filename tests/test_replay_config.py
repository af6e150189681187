"""The replay's TOML config: every pipeline parameter by name, strict about unknown keys and types."""

from __future__ import annotations

import pytest

from pupil_plugin.core.blink_profile import BlinkProfile, save_blink_profile
from pupil_plugin.core.workspace import default_workspace_path
from pupil_plugin.replay_config import ReplayConfig, load_replay_config, replay_config_from_dict
from shared.messages import GoalMethod

FULL = """
[pipeline]
mode = "gaze_intersection"
tracker_id = "alice"
min_gaze_confidence = 0.7
max_gaze_gap_s = 0.1

[localizer]
method = "horn"
min_depth_markers = 3

[localizer.tracking]
memory_frames = 5
discovery_grid = [4, 2]

[localizer.correction]
coefficients = [1, 0]

[intersection]
mode = "cylinder"
radius_m = 0.05

[stability]
window_s = 1.5

[decision]
offset_m = 0.1
ttl_ms = 400

[replay]
openness = "video"

[publish]
robot_id = "arm2"
speed = 2
connect_timeout_s = 3.5

[zenoh]
connect = ["tcp/127.0.0.1:7500"]
"""


def write(tmp_path, text: str, name: str = "replay.toml"):
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return path


def test_defaults_are_the_pipelines():
    config = ReplayConfig.defaults()
    assert config.pipeline.mode is GoalMethod.CLOSEST_MARKER
    assert config.pipeline.profile == BlinkProfile()
    assert config.openness == "auto" and config.tracker_id == "tracker"
    assert config.publish.robot_id == "arm1" and config.publish.speed == 1.0
    assert config.publish.transport.mode == "client"
    assert replay_config_from_dict({}).pipeline.stability == config.pipeline.stability


def test_every_section_lands_where_it_belongs(tmp_path):
    config = load_replay_config(write(tmp_path, FULL))
    p = config.pipeline
    assert p.mode is GoalMethod.GAZE_INTERSECTION and p.decision.mode is GoalMethod.GAZE_INTERSECTION
    assert (p.min_gaze_confidence, p.max_gaze_gap_s) == (0.7, 0.1)
    assert p.localizer.method == "horn" and p.localizer.min_depth_markers == 3
    assert p.localizer.tracking.memory_frames == 5 and p.localizer.tracking.discovery_grid == (4, 2)
    assert p.localizer.correction.coefficients == (1.0, 0.0)
    assert p.intersection.mode == "cylinder" and p.intersection.radius_m == 0.05
    assert p.stability.window_s == 1.5
    assert p.decision.offset_m == 0.1 and p.decision.ttl_ms == 400
    assert config.tracker_id == "alice" and config.openness == "video"
    assert (config.publish.robot_id, config.publish.speed, config.publish.connect_timeout_s) == ("arm2", 2.0, 3.5)
    assert config.publish.transport.connect == ("tcp/127.0.0.1:7500",)
    assert config.source == str(tmp_path / "replay.toml")


def test_relative_paths_are_relative_to_the_config_file(tmp_path):
    (tmp_path / "sub").mkdir()
    save_blink_profile(BlinkProfile(user="bob"), tmp_path / "sub" / "bob.json")
    workspace = default_workspace_path().read_text(encoding="utf-8").replace('name = "thesis"', 'name = "lab"')
    (tmp_path / "sub" / "lab.toml").write_text(workspace, encoding="utf-8")
    config = load_replay_config(write(tmp_path, '[pipeline]\nblink_profile = "sub/bob.json"\n'
                                                'workspace = "sub/lab.toml"\n'))
    assert config.pipeline.profile.user == "bob"
    assert config.pipeline.workspace.name == "lab"


@pytest.mark.parametrize("text, named", [
    ("[pipelin]\nmode = 'closest_marker'\n", "'pipelin'"),
    ("[pipeline]\nmod = 'closest_marker'\n", "'mod'"),
    ("[stability]\nwindow = 2.0\n", "'window'"),
    ("[localizer.tracking]\nmemory = 3\n", "'memory'"),
    ("[publish]\nrobot = 'arm'\n", "'robot'"),
    ("[replay]\nsource = 'video'\n", "'source'"),
    ("[zenoh]\nmulticast = true\n", "multicast"),
])
def test_unknown_keys_are_named(tmp_path, text, named):
    with pytest.raises(ValueError, match=named) as info:
        load_replay_config(write(tmp_path, text))
    assert "replay.toml" in str(info.value)


def test_unknown_keys_list_the_known_ones(tmp_path):
    with pytest.raises(ValueError, match="known: .*window_s"):
        load_replay_config(write(tmp_path, "[stability]\nwindow = 2.0\n"))


@pytest.mark.parametrize("text, key", [
    ("[stability]\nwindow_s = 'two'\n", "stability.window_s"),
    ("[stability]\nmin_samples = 5.5\n", "stability.min_samples"),
    ("[stability]\nmin_samples = true\n", "stability.min_samples"),
    ("[intersection]\nrequire_plane = 1\n", "intersection.require_plane"),
    ("[localizer.tracking]\ndiscovery_grid = 4\n", "localizer.tracking.discovery_grid"),
    ("[localizer.tracking]\ndiscovery_grid = [4.5, 2]\n", r"localizer.tracking.discovery_grid\[0\]"),
    ("[localizer]\ntracking = 3\n", "localizer.tracking"),
    ("[localizer]\ndetector_parameters = {adaptiveThreshConstant = 'x'}\n",
     "localizer.detector_parameters.adaptiveThreshConstant"),
    ("[pipeline]\nmode = 'closest'\n", "pipeline.mode"),
    ("[pipeline]\nmin_gaze_confidence = 'high'\n", "pipeline.min_gaze_confidence"),
    ("[pipeline]\nworkspace = 3\n", "pipeline.workspace"),
    ("[replay]\nopenness = 'sometimes'\n", "replay.openness"),
    ("[publish]\nspeed = 0\n", "publish.speed"),
    ("[publish]\nspeed = nan\n", "publish.speed"),
    ("pipeline = 3\n", "pipeline"),
])
def test_wrong_types_and_values_name_the_key(tmp_path, text, key):
    with pytest.raises(ValueError, match=key):
        load_replay_config(write(tmp_path, text))


@pytest.mark.parametrize("text, what", [
    ("[intersection]\nmode = 'sphere'\n", "intersection"),  # refused by IntersectionParams itself
    ("[stability]\nwindow_s = -1.0\n", "stability"),
    ("[pipeline]\nmin_gaze_confidence = 1.5\n", "min_gaze_confidence"),
    ("[pipeline]\ntracker_id = 'a/b'\n", "tracker_id"),
    ("[publish]\nrobot_id = 'tracker'\n", "robot_id"),
    ("[decision]\nmode = 'closest_marker'\n", "decision.mode"),
    ("[zenoh]\nmode = 'client'\nconnect = []\n", "connect"),
])
def test_values_the_parameters_refuse_are_reported_with_their_section(tmp_path, text, what):
    with pytest.raises(ValueError, match=what):
        load_replay_config(write(tmp_path, text))


def test_missing_workspace_and_bad_profile_name_the_key(tmp_path):
    with pytest.raises(ValueError, match="pipeline.workspace"):
        load_replay_config(write(tmp_path, '[pipeline]\nworkspace = "nowhere.toml"\n'))
    (tmp_path / "bad.json").write_text("{not json", encoding="utf-8")
    with pytest.raises(ValueError, match="pipeline.blink_profile"):
        load_replay_config(write(tmp_path, '[pipeline]\nblink_profile = "bad.json"\n'))


def test_not_toml_is_refused(tmp_path):
    with pytest.raises(ValueError, match="not valid TOML"):
        load_replay_config(write(tmp_path, "[pipeline\n"))


def test_a_missing_file_raises_oserror(tmp_path):
    with pytest.raises(OSError):
        load_replay_config(tmp_path / "absent.toml")
