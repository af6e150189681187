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


@pytest.mark.parametrize("option, value", [
    ("--gaze-noise-deg", "inf"), ("--gaze-noise-deg", "nan"), ("--gaze-noise-deg", "90"),
    ("--world-fps", "1e-6"), ("--world-fps", "inf"), ("--seed", str(2**63)), ("--seed", "1.5"),
    ("--duration", "1e-9"), ("--duration", "nan"), ("--duration", "1e9"),
])
def test_out_of_range_options_are_refused_naming_the_option(tmp_path, capsys, option, value):
    out = tmp_path / "rec"
    with pytest.raises(SystemExit) as exc:
        main(["simulate", "--scenario", "pick-and-place", str(out), *QUICK, option, value])
    assert exc.value.code == 2 and f"argument {option}: must be" in capsys.readouterr().err
    assert not out.exists()


def test_the_bounds_themselves_are_accepted():
    assert simulate_cli.seed_number(str(2**63 - 1)) == 2**63 - 1
    assert simulate_cli.bounded_number(*simulate_cli.WORLD_FPS_RANGE)("0.5") == 0.5


@pytest.mark.parametrize("existed", [False, True])
def test_a_failed_recording_leaves_nothing_behind(tmp_path, capsys, monkeypatch, existed):
    from pupil_plugin.recording import video

    def refuse(self, *args, **kwargs):  # what OpenCV does when it cannot open a writer
        raise RuntimeError(f"OpenCV could not open an mp4v writer for {self.path}")

    monkeypatch.setattr(video.VideoWriter, "write", refuse)
    out = tmp_path / "rec"
    if existed:
        out.mkdir()
    assert main(["simulate", "--scenario", "pick-and-place", str(out), *QUICK]) == 1
    assert "could not open an mp4v writer" in capsys.readouterr().err
    assert (out.exists() and list(out.iterdir()) == []) if existed else not out.exists()


def test_a_failure_before_the_writer_opens_never_touches_a_used_folder(tmp_path, capsys, monkeypatch):
    # The used folder is refused only when the writer opens; a set-up step failing before must not empty it.
    from pupil_plugin.simulator import record

    def fail_early(*args, **kwargs):
        raise ValueError("a set-up check failed")

    monkeypatch.setattr(record, "record_scenario", fail_early)
    out = tmp_path / "rec"
    out.mkdir()
    (out / "thesis_data.txt").write_text("keep me")
    assert main(["simulate", "--scenario", "pick-and-place", str(out), *QUICK]) == 1
    assert "set-up check failed" in capsys.readouterr().err
    assert (out / "thesis_data.txt").read_text() == "keep me"
