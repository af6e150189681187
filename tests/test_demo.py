"""``gaze-robot demo``: the whole chain on loopback, and a non-zero exit when a link of it breaks."""

from __future__ import annotations

import argparse
import json
import math

import pytest

from pupil_plugin import demo_cli
from pupil_plugin.cli import main
from pupil_plugin.demo_cli import ScenarioOutcome, _problems, _size, summary_lines
from pupil_plugin.goal_publisher import GoalDelivery


def accuracy(*targets_found) -> dict:
    rows = [{"t_command_s": 110.0 + i, "expected_target": target, "expected_position_m": [0.0, -0.6, 0.2],
             "goal_sequence": (i + 1) if found else None, "target": target if found else None,
             "target_correct": bool(found), "position_error_m": 0.001 if found else math.nan,
             "tool_z_error_deg": 0.2 if found else math.nan, "delay_s": 0.5 if found else math.nan}
            for i, (target, found) in enumerate(targets_found)]
    return {"rows": rows, "extra_goals": [], "expected": len(rows),
            "matched": sum(r["goal_sequence"] is not None for r in rows)}


def test_a_clean_run_has_no_problems():
    outcome = ScenarioOutcome("pick-and-place", accuracy=accuracy(("group:box", True), ("marker:7", True)),
                              deliveries=(GoalDelivery(1, "group:box", 110.5, sent=True, reached=True),
                                          GoalDelivery(2, "marker:7", 141.5, sent=True, reached=True)))
    assert _problems(outcome, True) == ([], [])


def test_every_broken_link_is_named():
    outcome = ScenarioOutcome("pick-and-place", accuracy=accuracy(("group:box", False), ("marker:7", True)),
                              deliveries=(GoalDelivery(2, "marker:7", 141.5, sent=True, refusal="workspace: out"),
                                          GoalDelivery(3, "marker:7", 142.0),
                                          GoalDelivery(4, "marker:7", 143.0, sent=True, superseded=True),
                                          GoalDelivery(5, "marker:7", 144.0, sent=True)))
    problems, stopped = _problems(outcome, False)
    assert stopped == []
    assert any("no goal for the command" in p and "group:box" in p for p in problems)
    assert any("goal 2 was refused by the daemon: workspace: out" == p for p in problems)
    assert "goal 3 was never sent" in problems and "goal 4 was superseded before the arm reached it" in problems
    assert "goal 5 was not reached by the arm" in problems


def test_a_goal_the_arm_stops_short_of_is_told_apart():
    outcome = ScenarioOutcome("gaze-intersection", accuracy=accuracy(("gaze", True)),
                              deliveries=(GoalDelivery(1, "gaze", 106.0, sent=True, stopped="stopped: IK failed"),))
    problems, stopped = _problems(outcome, True)
    assert problems == [] and stopped == ["goal 1: the arm stopped short of it (stopped: IK failed)"]
    assert _problems(ScenarioOutcome("x"), True)[0] == ["the recording has no ground truth to check the goals against"]


def test_summary_lines_of_a_scenario_that_did_not_run():
    lines = summary_lines(ScenarioOutcome("pick-and-place", problems=("the daemon exited with code 2",)))
    assert lines == ["pick-and-place: did not run", "  PROBLEM: the daemon exited with code 2"]


def test_world_size_option():
    assert _size("640x360") == (640, 360)
    for bad in ("640", "641x360", "32x32", "axb"):
        with pytest.raises(argparse.ArgumentTypeError):
            _size(bad)


def test_a_non_empty_out_folder_is_refused(tmp_path, capsys):
    (tmp_path / "something").write_text("x")
    assert main(["demo", "--out", str(tmp_path)]) == demo_cli.EXIT_BAD_INPUT
    assert "not an empty folder" in capsys.readouterr().err


def test_a_daemon_that_does_not_start_breaks_the_chain(tmp_path, monkeypatch, capsys):
    # A config the daemon refuses: it exits with status 2 before it ever listens.
    monkeypatch.setattr(demo_cli, "daemon_config_text", lambda port, time_scale: '[robot]\nbackend = "nonsense"\n')
    code = main(["demo", "--out", str(tmp_path / "demo"), "--scenario", "gaze-intersection", "--world-size",
                 "320x180", "--world-fps", "10", "--quiet"])
    out = capsys.readouterr().out
    assert code == demo_cli.EXIT_BROKEN
    assert "did not run" in out and "the daemon exited with code 2" in out and "BROKEN" in out
    summary = json.loads((tmp_path / "demo" / "demo_summary.json").read_text())
    assert summary["ok"] is False


@pytest.mark.slow
def test_the_demo_sends_both_pick_and_place_goals_and_the_arm_reaches_them(tmp_path, capsys):
    out_dir = tmp_path / "demo"
    code = main(["demo", "--out", str(out_dir), "--scenario", "pick-and-place", "--quiet"])
    out = capsys.readouterr().out
    assert code == demo_cli.EXIT_OK, out
    assert "pick-and-place: goals expected 2, produced 2, sent 2, reached 2" in out
    summary = json.loads((out_dir / "demo_summary.json").read_text())
    assert summary["ok"] is True
    assert summary["scenarios"]["pick-and-place"]["goals_reached"] == 2
    report = out_dir / "report" / "pick-and-place"
    assert (report / "timeline.png").is_file() and (report / "report.md").is_file()
    tables = json.loads((report / "report.json").read_text())
    assert [r["reached"] for r in tables["arm"]] == [True, True]
    assert all(r["position_error_m"] < 0.02 for r in tables["goal_accuracy"]["rows"])
    assert (out_dir / "replay" / "pick-and-place" / "gazerobot_goal.pldata").is_file()
    assert "tracker demo-pick-and-place is alive" in (out_dir / "daemon.log").read_text()


@pytest.mark.parametrize("option, value, says", [
    ("--arm-time-scale", "1000", "time_scale must be in [0.01, 100]"), ("--arm-time-scale", "nan", "finite"),
    ("--arm-time-scale", "0", "time_scale must be in"), ("--seed", "-1", "must be in [0, 2**63 - 1]"),
    ("--world-fps", "1e-6", "must be in"),
])
def test_options_the_chain_cannot_run_with_are_refused_at_parse_time(tmp_path, capsys, option, value, says):
    with pytest.raises(SystemExit) as exc:
        main(["demo", "--out", str(tmp_path / "demo"), option, value])
    assert exc.value.code == 2
    assert f"argument {option}: " in (err := capsys.readouterr().err) and says in err
    assert not (tmp_path / "demo").exists()


def test_an_out_folder_that_cannot_be_created_is_refused(tmp_path, capsys):
    (tmp_path / "afile").write_text("x")
    assert main(["demo", "--out", str(tmp_path / "afile" / "sub")]) == demo_cli.EXIT_BAD_INPUT
    assert "--out: cannot create" in capsys.readouterr().err
