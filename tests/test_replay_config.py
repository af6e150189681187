"""The replay's TOML config: every pipeline parameter by name, strict about unknown keys and types."""

from __future__ import annotations

import argparse
import tomllib

import numpy as np
import pytest

from pupil_plugin import fit_depth_cli
from pupil_plugin.core.blink_profile import BlinkProfile, save_blink_profile
from pupil_plugin.core.depth_correction import THESIS_DEPTH_COEFFICIENTS
from pupil_plugin.core.localization import LocalizerParams
from pupil_plugin.core.pipeline import Pipeline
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


@pytest.mark.parametrize("text, message", [
    # each of these loaded, then crashed the replay at its first frame or refused every frame (no pose, no goal)
    ("[localizer.detector_parameters]\nadaptiveThreshWinSizeMin = -3\n",
     "localizer.detector_parameters: OpenCV's ArUco detector refuses .*adaptiveThreshWinSizeMin >= 3"),
    ("[localizer.detector_parameters]\nadaptiveThreshWinSizeStep = 0\n",
     "localizer.detector_parameters: .*adaptiveThreshWinSizeStep > 0"),
    ("[localizer.detector_parameters]\nfoo = 3\n", "localizer.detector_parameters: unknown ArUco detector "
                                                    "parameter 'foo'"),
    ("[localizer.detector_parameters]\nadaptiveThreshWinSizeMin = 3.5\n",
     "localizer.detector_parameters: bad value 3.5 for ArUco detector parameter 'adaptiveThreshWinSizeMin'"),
    ("[localizer]\ndictionary = 'DICT_FOO'\n", "localizer.dictionary: 'DICT_FOO' is not an OpenCV ArUco dictionary"),
    ("[localizer]\ndictionary = 'DICT_4X4_50'\n[localizer.detector_parameters]\nmarkerBorderBits = 0\n",
     "localizer.detector_parameters: .*markerBorderBits > 0"),
    ("[decision]\nttl_ms = 99999999999999999999\n", "decision: ttl_ms must be from 1 to 60000 ms"),
    ("[pipeline]\nmax_gaze_gap_s = -1.0\n", "pipeline: max_gaze_gap_s must be a positive number"),
])
def test_values_that_would_crash_or_silently_disable_the_replay_are_refused_at_load(tmp_path, text, message):
    with pytest.raises(ValueError, match=message) as refused:
        load_replay_config(write(tmp_path, text))
    assert str(refused.value).startswith(str(tmp_path / "replay.toml"))


def test_a_dictionary_too_small_for_the_workspaces_markers_is_refused(tmp_path):
    thesis = default_workspace_path().read_text(encoding="utf-8")
    workspace = thesis.replace("\nid = 9\n", "\nid = 45\n")  # DICT_4X4_50 holds it; DICT_APRILTAG_16h5 (30) not
    assert workspace != thesis
    (tmp_path / "lab.toml").write_text(workspace, encoding="utf-8")
    with pytest.raises(ValueError, match="localizer.dictionary: DICT_APRILTAG_16h5 has ids 0..29, but the "
                                         "workspace .* uses marker id 45"):
        load_replay_config(write(tmp_path, "[pipeline]\nworkspace = 'lab.toml'\n"
                                           "[localizer]\ndictionary = 'DICT_APRILTAG_16h5'\n"))
    assert load_replay_config(write(tmp_path, "[pipeline]\nworkspace = 'lab.toml'\n"
                                              "[localizer]\ndictionary = 'DICT_4X4_100'\n"))


def test_valid_detector_settings_are_kept(tmp_path):
    config = load_replay_config(write(tmp_path, "[localizer]\ndictionary = 'DICT_4X4_50'\n"
                                                "[localizer.detector_parameters]\nadaptiveThreshWinSizeMin = 5\n"))
    assert config.pipeline.localizer.detector_parameters == {"adaptiveThreshWinSizeMin": 5}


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


# --- the depth correction gaze-robot fit-depth writes --------------------------------------------------------------

TRUE_M = (0.75, 1.25, 1.75, 2.25, 2.75)


def measured_from_true(true_m):
    """A camera that reads 1.5 % long plus 4 mm (its bias is the oracle the fit must undo)."""
    return 1.015 * np.asarray(true_m) + 0.004


@pytest.fixture
def fitted(tmp_path):
    """``gaze-robot fit-depth --pairs walls.csv --degree 1 --out fit/depth_correction.toml``: (path, snippet)."""
    (tmp_path / "fit").mkdir()
    pairs = tmp_path / "walls.csv"
    pairs.write_text("".join(f"{t},{m}\n" for t, m in zip(TRUE_M, measured_from_true(TRUE_M))))
    out = tmp_path / "fit" / "depth_correction.toml"
    parser = argparse.ArgumentParser()
    fit_depth_cli.add_arguments(parser)
    assert fit_depth_cli.run(parser.parse_args(["--pairs", str(pairs), "--degree", "1", "--out", str(out)])) == 0
    return out, out.read_text(encoding="utf-8")


def corrects_the_camera(correction) -> None:
    measured = measured_from_true(np.linspace(0.8, 2.7, 9))
    np.testing.assert_allclose(correction.apply(measured), np.linspace(0.8, 2.7, 9), atol=1e-9)


def test_fit_depths_snippet_pasted_as_is_becomes_the_pipelines_correction(tmp_path, fitted):
    _path, snippet = fitted
    config = load_replay_config(write(tmp_path, '[pipeline]\nmode = "gaze_intersection"\n\n' + snippet))
    coefficients = tomllib.loads(snippet)["depth_correction"]["coefficients"]
    assert config.pipeline.localizer.correction.coefficients == tuple(coefficients)
    corrects_the_camera(config.pipeline.localizer.correction)
    # what the replay builds from it (gaze intersection reads the same field)
    assert Pipeline(config.pipeline, tracker_id=config.tracker_id).config.localizer.correction == \
        config.pipeline.localizer.correction
    assert config.pipeline.localizer.method == LocalizerParams().method  # the rest of [localizer] untouched


def test_fit_depths_file_named_in_the_pipeline_section_is_read(tmp_path, fitted):
    path, snippet = fitted
    config = load_replay_config(write(tmp_path, '[pipeline]\ndepth_correction = "fit/depth_correction.toml"\n'))
    assert config.pipeline.localizer.correction.coefficients == tuple(
        tomllib.loads(snippet)["depth_correction"]["coefficients"])
    corrects_the_camera(config.pipeline.localizer.correction)
    absolute = load_replay_config(write(tmp_path, f"[pipeline]\ndepth_correction = '{path}'\n"))
    assert absolute.pipeline.localizer == config.pipeline.localizer


def test_without_a_depth_correction_the_thesis_polynomial_stays():
    assert replay_config_from_dict({}).pipeline.localizer.correction.coefficients == THESIS_DEPTH_COEFFICIENTS


@pytest.mark.parametrize("text, message", [
    ("[depth_correction]\ncoefficients = [1, 0]\n[localizer.correction]\ncoefficients = [1, 0]\n",
     r"given twice \(\[depth_correction\] and \[localizer.correction\]\)"),
    ("[pipeline]\ndepth_correction = 'fit/depth_correction.toml'\n[depth_correction]\ncoefficients = [1, 0]\n",
     "given twice"),
    ("[depth_correction]\ncoefficients = [1, 0]\ndegree = 1\n", "unknown key.*'degree'.*known: coefficients"),
    ("[depth_correction]\n", "depth_correction: no coefficients"),
    ("[depth_correction]\ncoefficients = []\n", "depth_correction.*not empty"),
    ("[depth_correction]\ncoefficients = '1, 0'\n", "depth_correction.coefficients: must be an array"),
    ("[depth_correction]\ncoefficients = [1, 'x']\n", r"depth_correction.coefficients\[1\]"),
    ("[depth_correction]\ncoefficients = [nan]\n", "finite"),
    ("depth_correction = [1, 0]\n", "depth_correction: must be a table"),
    ("[pipeline]\ndepth_correction = 'absent.toml'\n", "pipeline.depth_correction: cannot read"),
    ("[pipeline]\ndepth_correction = 3\n", "pipeline.depth_correction: must be a path"),
])
def test_bad_depth_corrections_name_the_key(tmp_path, fitted, text, message):
    with pytest.raises(ValueError, match=message):
        load_replay_config(write(tmp_path, text))


@pytest.mark.parametrize("included, message", [
    ("[depth_correction]\ncoefficients = [1, 0]\n[pipeline]\nmode = 'gaze_intersection'\n",
     "unknown key.*'pipeline'.*in top level"),
    ("[localizer.correction]\ncoefficients = [1, 0]\n", "unknown key"),
    ("# nothing\n", r"no \[depth_correction\] table"),
    ("[depth_correction\n", "not valid TOML"),
    ("[depth_correction]\ncoefficients = [1, 0]\nx = 1\n", "'x'"),
])
def test_a_named_depth_correction_file_holds_only_the_snippet(tmp_path, included, message):
    write(tmp_path, included, "dc.toml")
    with pytest.raises(ValueError, match=message) as info:
        load_replay_config(write(tmp_path, "[pipeline]\ndepth_correction = 'dc.toml'\n"))
    assert "pipeline.depth_correction" in str(info.value) and "dc.toml" in str(info.value)
