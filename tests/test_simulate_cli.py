"""``gaze-robot simulate``: arguments, outputs, errors."""

from __future__ import annotations

import pytest

from pupil_plugin import simulate_cli
from pupil_plugin.cli import SUBCOMMANDS, main
from pupil_plugin.recording.reader import PupilRecording
from pupil_plugin.simulator.ground_truth import read_ground_truth
from pupil_plugin.simulator.scenarios import SCENARIOS

QUICK = ["--duration", "1.5", "--world-fps", "2", "--no-depth", "--quiet"]


def test_registered_with_the_scenarios_of_the_simulator():
    assert SUBCOMMANDS["simulate"][0] == "pupil_plugin.simulate_cli"
    assert simulate_cli.SCENARIO_NAMES == SCENARIOS


def test_simulate_writes_a_recording(tmp_path, capsys):
    out = tmp_path / "rec"
    assert main(["simulate", "--scenario", "marker-selection", str(out), "--seed", "4", *QUICK]) == 0
    rec = PupilRecording(out)
    assert rec.check() == () and not rec.has_depth
    truth = read_ground_truth(out)
    assert truth["scenario"]["name"] == "marker-selection" and truth["scenario"]["seed"] == 4
    assert truth["scenario"]["duration_s"] == pytest.approx(1.5)
    assert truth["scenario"]["gaze_noise"]["jitter_deg"] == 1.0
    assert truth["scenario"]["gaze_noise"]["calibration_bias_deg"] == 0.5  # the scenario's default kept
    printed = capsys.readouterr().out
    assert str(out) in printed and "real time" in printed


def test_blink_calibration_cues_are_not_robot_commands(tmp_path):
    out = tmp_path / "rec"
    argv = ["simulate", "--scenario", "blink-calibration", str(out), "--duration", "11.5", "--world-fps", "1",
            "--no-depth", "--quiet"]
    assert main(argv) == 0
    truth = read_ground_truth(out)
    assert truth["commands"] == []
    assert [c["action"] for c in truth["cued_blinks"]] == ["blink", "blink"]
    assert all(c["expected_goal"] is None for c in truth["cued_blinks"])


def test_gaze_noise_option_sets_the_jitter(tmp_path):
    out = tmp_path / "rec"
    assert main(["simulate", "--scenario", "pick-and-place", str(out), "--gaze-noise-deg", "2.5", *QUICK]) == 0
    assert read_ground_truth(out)["scenario"]["gaze_noise"]["jitter_deg"] == 2.5


def test_same_seed_same_data(tmp_path):
    for name in ("a", "b"):
        assert main(["simulate", "--scenario", "gaze-intersection", str(tmp_path / name), "--seed", "7", *QUICK]) == 0
    for file in ("pupil.pldata", "gaze.pldata", "ground_truth.msgpack"):
        assert (tmp_path / "a" / file).read_bytes() == (tmp_path / "b" / file).read_bytes()


def test_a_used_folder_is_refused(tmp_path, capsys):
    (tmp_path / "note.txt").write_text("mine")
    assert main(["simulate", "--scenario", "pick-and-place", str(tmp_path), *QUICK]) == 2
    assert "not empty" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["note.txt"]


def test_a_missing_scene_file_is_an_error(tmp_path, capsys):
    code = main(["simulate", "--scenario", "pick-and-place", str(tmp_path / "rec"), "--scene",
                 str(tmp_path / "nope.toml"), *QUICK])
    assert code == 2
    assert "cannot build scenario" in capsys.readouterr().err


@pytest.mark.parametrize("argv", [
    ["--scenario", "juggling", "out"],
    ["out"],
    ["--scenario", "pick-and-place", "out", "--duration", "-1"],
    ["--scenario", "pick-and-place", "out", "--seed", "-2"],
    ["--scenario", "pick-and-place", "out", "--gaze-noise-deg", "-0.5"],
    ["--scenario", "pick-and-place", "out", "--eye-resolution", "300"],
])
def test_bad_arguments_exit_with_usage_error(argv, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["simulate", *argv])
    assert exc.value.code == 2
