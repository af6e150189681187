"""``gaze-robot replay REC``: outputs and report on disk, exit codes for unusable input and a missing daemon."""

from __future__ import annotations

import json

import pytest

from pupil_plugin.cli import main
from pupil_plugin.demo_cli import free_loopback_port
from pupil_plugin.replay_cli import EXIT_BAD_INPUT, EXIT_FAILED, EXIT_OK, EXIT_PUBLISH_FAILED
from test_replay import simulate


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    return simulate(tmp_path_factory.mktemp("rec") / "gaze")


def test_replay_writes_outputs_and_a_report(recording, tmp_path, capsys):
    out = tmp_path / "out"
    assert main(["replay", str(recording), "--out", str(out), "--mode", "gaze_intersection", "--quiet"]) == EXIT_OK
    printed = capsys.readouterr().out
    assert "x real time" in printed and "goal " in printed and "(gaze_intersection)" in printed
    assert (out / "gazerobot_goal.pldata").is_file() and (out / "gazerobot_headset_pose.csv").is_file()
    report = json.loads((out / "report" / "report.json").read_text())
    assert report["goal_accuracy"]["matched"] == 1  # the recording's ground truth was found and used
    assert (out / "report" / "timeline.png").is_file()


def test_the_default_out_folder_is_named_after_the_recording(recording, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert main(["replay", str(recording), "--quiet", "--no-report"]) == EXIT_OK
    assert (tmp_path / "gaze-replay" / "replay_summary.json").is_file()
    assert not (tmp_path / "gaze-replay" / "report").exists()


def test_unusable_input_exits_2(recording, tmp_path, capsys):
    assert main(["replay", str(tmp_path / "nothing"), "--out", str(tmp_path / "o1")]) == EXIT_BAD_INPUT
    assert "does not exist" in capsys.readouterr().err
    (tmp_path / "used").mkdir()
    (tmp_path / "used" / "file").write_text("x")
    assert main(["replay", str(recording), "--out", str(tmp_path / "used")]) == EXIT_BAD_INPUT
    assert "not an empty folder" in capsys.readouterr().err
    config = tmp_path / "bad.toml"
    config.write_text("[stability]\nwindow = 2\n")
    assert main(["replay", str(recording), "--config", str(config), "--out", str(tmp_path / "o2")]) == EXIT_BAD_INPUT
    assert "'window'" in capsys.readouterr().err


def test_publish_without_a_daemon_exits_1(recording, tmp_path, capsys):
    config = tmp_path / "replay.toml"
    config.write_text(f'[publish]\nconnect_timeout_s = 1.0\n[zenoh]\nconnect = ["tcp/127.0.0.1:{free_loopback_port()}"]\n')
    code = main(["replay", str(recording), "--config", str(config), "--publish", "--out", str(tmp_path / "o"),
                 "--quiet"])
    assert code == EXIT_PUBLISH_FAILED
    assert "no ready daemon for robot 'arm1'" in capsys.readouterr().err


def test_a_negative_recorded_duration_gives_an_empty_progress_bar_not_a_crash():
    # Capture writes a negative duration_s when Pupil time was set back during the recording; Player opens it.
    from pupil_plugin.replay_cli import progress_bar

    bar, progress = progress_bar(-4990.0, desc="replay", quiet=False)
    with bar:
        progress(3.0, -4990.0)
        assert bar.total == 0.0 and bar.n == 0.0


@pytest.mark.parametrize("out", ["afile/sub", "afile/sub/deeper", "afile"])
def test_an_out_that_cannot_be_created_is_refused_before_any_work(recording, tmp_path, monkeypatch, capsys, out):
    # a file in --out's path failed with a traceback when writing, after the replay (and after publishing)
    import pupil_plugin.replay as replay

    (tmp_path / "afile").write_text("precious")
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(replay, "run_replay", lambda *a, **k: pytest.fail("the replay ran"))
    assert main(["replay", str(recording), "--out", out, "--quiet"]) == EXIT_BAD_INPUT
    err = capsys.readouterr().err
    assert err.startswith("gaze-robot replay: --out: ") and "Traceback" not in err
    assert ("afile is a file, not a folder" if out != "afile" else "afile exists and is not an empty folder") in err
    assert (tmp_path / "afile").read_text() == "precious" and sorted(p.name for p in tmp_path.iterdir()) == ["afile"]


def test_the_writable_check_leaves_no_folder_behind(tmp_path):
    from pupil_plugin.replay_cli import check_out_writable

    check_out_writable(tmp_path / "new" / "out")
    assert list(tmp_path.iterdir()) == []
    (tmp_path / "empty").mkdir()
    check_out_writable(tmp_path / "empty")
    assert [p.name for p in tmp_path.iterdir()] == ["empty"] and list((tmp_path / "empty").iterdir()) == []


def test_outputs_that_cannot_be_written_after_the_replay_exit_1_with_the_reason(recording, tmp_path, monkeypatch,
                                                                                 capsys):
    import pupil_plugin.replay as replay

    def full_disk(result, out_dir):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(replay, "write_outputs", full_disk)
    out = tmp_path / "out"
    assert main(["replay", str(recording), "--out", str(out), "--quiet", "--no-report"]) == EXIT_FAILED
    captured = capsys.readouterr()
    assert "x real time" in captured.out  # what the replay found is printed all the same
    assert "--out: the outputs could not be written: [Errno 28] No space left on device" in captured.err
