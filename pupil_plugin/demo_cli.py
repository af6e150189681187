"""``gaze-robot demo``: the whole chain on one machine, no hardware, loopback only.

    gaze-robot demo [--out DIR] [--scenario NAME ...] [--world-size WxH] [--world-fps FPS] [--arm-time-scale X]

1. simulates the recordings (pick-and-place, then gaze-intersection; in parallel processes) into ``OUT/recordings``;
2. meanwhile starts ``gaze-robot-daemon`` with the simulated Jaco² (``SimArm``) as a separate process, listening on
   a free loopback port (config written to ``OUT/daemon.toml``, log in ``OUT/daemon.log``);
3. replays each recording through the pipeline and publishes its goals to the daemon over Zenoh, paced as recorded
   (tracker id ``demo-<scenario>``, which names the scenario in the daemon's log);
4. waits until the arm's ``ArmState`` shows each goal reached;
5. writes the replay outputs (``OUT/replay/<scenario>``) and the reports with the arm's trajectory
   (``OUT/report/<scenario>``, index ``OUT/report/index.md``), prints a summary and stops the daemon.

Exit codes: 0 every expected goal was produced with the right target, sent and reached; 1 the chain broke (the
daemon did not start, a goal was missing, refused or not reached — the summary says which); 2 bad options.
``docs/demo.md`` has the details and the measured time.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, replace
from pathlib import Path

from pupil_plugin.simulate_cli import WORLD_FPS_RANGE, bounded_number, seed_number

EXIT_OK, EXIT_BROKEN, EXIT_BAD_INPUT = 0, 1, 2
ROBOT_ID = "demo"
#: Small enough that simulating, replaying and driving the arm fit in two minutes on two cores (docs/demo.md).
DEFAULT_WORLD_SIZE = (640, 360)
DEFAULT_WORLD_FPS = 15.0
_DAEMON_START_TIMEOUT_S = 30.0
_ARM_TIMEOUT_S = 30.0
_DAEMON_STOP_TIMEOUT_S = 10.0


@dataclass(frozen=True)
class DemoScenario:
    """One simulated recording the demo replays and sends to the arm."""

    name: str  #: simulator scenario
    mode: str  #: goal method of the replay
    duration_s: float | None  #: cut the scenario to this length (None: its full length)
    tracker_id: str
    #: Every goal must be reached. False: a goal the arm stops short of (it reports why) is a finding about
    #: the arm, not a broken chain.
    require_reached: bool = True


#: The two thesis demonstrations (§6.1, §6.2). Pick-and-place is cut after its second command has been reached
#: (the rest of the thesis's 60 s is looking around), which keeps the demo under two minutes on two cores. The
#: simulated scene's third gaze-intersection location (the side wall, tool z pointing back at the robot 0.7 m out)
#: is at the edge of the Jaco²'s workspace: the simulated arm stops short on the way and says why (docs/demo.md).
SCENARIOS = {
    "pick-and-place": DemoScenario("pick-and-place", "closest_marker", 45.0, "demo-pick-and-place"),
    "gaze-intersection": DemoScenario("gaze-intersection", "gaze_intersection", None, "demo-gaze-intersection",
                                      require_reached=False),
}


def _size(value: str) -> tuple[int, int]:
    try:
        width, height = (int(v) for v in value.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be WIDTHxHEIGHT, e.g. 848x480, got {value!r}") from None
    if width < 64 or height < 64 or width % 2 or height % 2:
        raise argparse.ArgumentTypeError(f"must be even and at least 64x64, got {value!r}")
    return width, height


def _arm_time_scale(value: str) -> float:
    """--arm-time-scale as the daemon will judge it: its config loader owns the bound of [sim] time_scale."""
    from robot_daemon.config import ConfigError, config_from_text

    try:
        number = float(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a number, got {value!r}") from None
    try:  # the port does not matter here (7447, Zenoh's own)
        config_from_text(daemon_config_text(7447, time_scale=number), source="the demo daemon")
    except ConfigError as exc:
        raise argparse.ArgumentTypeError(str(exc).removeprefix("the demo daemon: ")) from None
    return number


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", metavar="DIR", help="output folder, new or empty (default: a new temporary folder)")
    parser.add_argument("--scenario", action="append", choices=tuple(SCENARIOS), dest="scenarios",
                        help="run only this scenario (repeatable; default: pick-and-place, then gaze-intersection)")
    parser.add_argument("--world-size", type=_size, default=DEFAULT_WORLD_SIZE, metavar="WxH",
                        help="simulated world camera size (default 640x360)")
    parser.add_argument("--world-fps", type=bounded_number(*WORLD_FPS_RANGE), default=DEFAULT_WORLD_FPS,
                        metavar="FPS", help="simulated world camera rate, 0.5 to 240 (default %(default)s)")
    parser.add_argument("--arm-time-scale", type=_arm_time_scale, default=3.0, metavar="X",
                        help="the simulated arm moves X times faster than a real Jaco2 (default 3, so goals 5 s "
                             "apart are each reached before the next; at most 100, as the daemon allows)")
    parser.add_argument("--seed", type=seed_number, default=0, help="simulation seed, 0 to 2**63 - 1 (default 0)")
    parser.add_argument("--quiet", action="store_true", help="no progress bars")


# --- the daemon -------------------------------------------------------------------------------------------------


def free_loopback_port() -> int:
    """A TCP port that is free on 127.0.0.1 right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def daemon_config_text(port: int, *, time_scale: float) -> str:
    """The demo daemon's config: the shipped defaults except robot id, loopback port and the arm's speed-up."""
    return (
        "# Written by gaze-robot demo: the shipped defaults except these.\n"
        f'[robot]\nrobot_id = "{ROBOT_ID}"\nbackend = "sim"\n\n'
        f'[zenoh]\nmode = "peer"\nlisten = ["tcp/127.0.0.1:{port}"]\nconnect = []\n\n'
        f"[sim]\n# The simulated arm runs this many times faster than a real one (demo only).\ntime_scale = {time_scale}\n"
    )


class Daemon:
    """``python -m robot_daemon.main --config FILE`` as a child process, logging to a file."""

    def __init__(self, config_path: Path, log_path: Path, port: int):
        self.port = port
        self.log_path = log_path
        self._log = log_path.open("wb")
        env = {**os.environ, "PYTHONUNBUFFERED": "1"}
        self.process = subprocess.Popen([sys.executable, "-m", "robot_daemon.main", "--config", str(config_path)],
                                        stdout=self._log, stderr=subprocess.STDOUT, env=env)

    @property
    def running(self) -> bool:
        return self.process.poll() is None

    def log_tail(self, lines: int = 15) -> str:
        try:
            text = self.log_path.read_text(encoding="utf-8", errors="replace")
        except OSError:
            return ""
        return "\n".join(text.splitlines()[-lines:])

    def stop(self) -> int | None:
        """SIGTERM, then SIGKILL after a grace period; the exit code (None if it had to be killed)."""
        code = None
        if self.running:
            self.process.send_signal(signal.SIGTERM)
            try:
                code = self.process.wait(timeout=_DAEMON_STOP_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait()
        else:
            code = self.process.returncode
        self._log.close()
        return code


def connect(publisher, daemon: Daemon, timeout_s: float) -> str:
    """Open ``publisher`` once the daemon listens and reports a ready arm; '' or why it failed."""
    from pupil_plugin.goal_publisher import PublishError

    deadline = time.monotonic() + timeout_s
    last = "no attempt"
    while time.monotonic() < deadline:
        if not daemon.running:
            return f"the daemon exited with code {daemon.process.returncode}:\n{daemon.log_tail()}"
        try:
            publisher.open()
            return ""
        except PublishError as exc:
            last = str(exc)
            time.sleep(0.2)
    return f"the daemon was not ready within {timeout_s:g} s: {last}\n{daemon.log_tail()}"


# --- simulation ---------------------------------------------------------------------------------------------------


def simulate(name: str, out_dir: str, seed: int, duration_s, world_size, world_fps: float) -> dict:
    """Simulate one scenario into ``out_dir`` (runs in a worker process)."""
    from pupil_plugin.simulator.record import record_scenario
    from pupil_plugin.simulator.scenarios import build_scenario

    scenario = build_scenario(name, seed=seed, duration_s=duration_s, world_size=tuple(world_size),
                              world_fps=world_fps)
    result = record_scenario(scenario, out_dir)
    return {"name": name, "path": str(result.rec_dir), "duration_s": result.duration_s,
            "elapsed_s": result.elapsed_s, "commands": len(scenario.commands)}


def simulate_all(scenarios, recordings: Path, args) -> dict[str, dict]:
    """Every scenario at once, one spawned process each (fork is unsafe once Zenoh has run in a process)."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    context = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(max_workers=len(scenarios), mp_context=context) as pool:
        futures = {s.name: pool.submit(simulate, s.name, str(recordings / s.name), args.seed, s.duration_s,
                                       args.world_size, args.world_fps) for s in scenarios}
        return {name: future.result() for name, future in futures.items()}


# --- one scenario through the chain -------------------------------------------------------------------------------


@dataclass
class ScenarioOutcome:
    name: str
    result: object = None  #: ReplayResult
    accuracy: dict | None = None  #: report.goal_accuracy
    deliveries: tuple = ()
    arm_rows: tuple = ()
    report_path: Path | None = None
    problems: tuple[str, ...] = ()
    arm_limits: tuple[str, ...] = ()  #: goals the arm stopped short of where that is not a failure


def run_scenario(scenario: DemoScenario, recording_path: Path, out: Path, daemon: Daemon, args) -> ScenarioOutcome:
    from pupil_plugin.goal_publisher import GoalPublisher
    from pupil_plugin.recording import PupilRecording
    from pupil_plugin.replay import write_outputs
    from pupil_plugin.replay_cli import read_truth, replay
    from pupil_plugin.replay_config import PublishSettings, ReplayConfig
    from pupil_plugin.report import ArmTrack, arm_accuracy, goal_accuracy, write_report
    from shared.transport import TransportConfig

    recording = PupilRecording(recording_path)
    config = ReplayConfig.defaults(mode=scenario.mode)
    transport = replace(TransportConfig.defaults("tracker"), connect=(f"tcp/127.0.0.1:{daemon.port}",))
    config = replace(config, tracker_id=scenario.tracker_id,
                     publish=PublishSettings(robot_id=ROBOT_ID, connect_timeout_s=5.0, transport=transport))
    publisher = GoalPublisher(config.publish, tracker_id=scenario.tracker_id,
                              t_start_pupil_s=recording.info.start_time_synced_s)
    failure = connect(publisher, daemon, _DAEMON_START_TIMEOUT_S)
    if failure:
        return ScenarioOutcome(scenario.name, problems=(failure,))
    try:
        result = replay(recording, config, publisher=publisher, desc=scenario.name, quiet=args.quiet)
        remaining_s = max(0.0, result.duration_s - result.wall_s)
        settled = publisher.wait_until_settled(remaining_s + _ARM_TIMEOUT_S)
    finally:
        publisher.close()
    truth = read_truth(recording)
    write_outputs(result, out / "replay" / scenario.name)
    arm = ArmTrack.from_arm_states(publisher.arm_states, publisher.pupil_s_from_unix_ns)
    report = write_report(result, out / "report" / scenario.name, ground_truth=truth, arm=arm,
                          deliveries=publisher.deliveries, title=f"gaze-robot demo: {scenario.name}")
    accuracy = goal_accuracy(result, truth) if truth is not None else None
    outcome = ScenarioOutcome(scenario.name, result, accuracy, tuple(publisher.deliveries),
                              tuple(arm_accuracy(result, publisher.deliveries)), report.markdown)
    problems, stopped = _problems(outcome, settled)
    if scenario.require_reached:
        problems += stopped
    else:
        outcome.arm_limits = tuple(stopped)
    outcome.problems = tuple(problems)
    return outcome


def _problems(outcome: ScenarioOutcome, settled: bool) -> tuple[list[str], list[str]]:
    """What broke the chain, and the goals the arm stopped short of (a failure only where reaching is required)."""
    problems, stopped = [], []
    if outcome.accuracy is None:
        problems.append("the recording has no ground truth to check the goals against")
    else:
        for row in outcome.accuracy["rows"]:
            if row["goal_sequence"] is None:
                problems.append(f"no goal for the command at {row['t_command_s']:.2f} s ({row['expected_target']})")
            elif not row["target_correct"]:
                problems.append(f"goal {row['goal_sequence']} went to {row['target']}, expected "
                                f"{row['expected_target']}")
    for d in outcome.deliveries:
        if not d.sent:
            problems.append(f"goal {d.sequence} was never sent")
        elif d.refusal:
            problems.append(f"goal {d.sequence} was refused by the daemon: {d.refusal}")
        elif d.superseded:
            problems.append(f"goal {d.sequence} was superseded before the arm reached it")
        elif d.stopped:
            stopped.append(f"goal {d.sequence}: the arm stopped short of it ({d.stopped})")
        elif not d.reached:
            problems.append(f"goal {d.sequence} was not reached by the arm")
    if not settled and not problems:
        problems.append("the arm did not settle in time")
    return problems, stopped


# --- summary --------------------------------------------------------------------------------------------------------


def _vector(values) -> str:
    return "(" + ", ".join(f"{v:.3f}" for v in values) + ")"


def summary_lines(outcome: ScenarioOutcome) -> list[str]:
    if outcome.result is None:
        return [f"{outcome.name}: did not run"] + [f"  PROBLEM: {p}" for p in outcome.problems]
    result, accuracy = outcome.result, outcome.accuracy
    expected = accuracy["expected"] if accuracy else "?"
    sent = sum(d.sent for d in outcome.deliveries)
    reached = sum(d.reached for d in outcome.deliveries)
    lines = [f"{outcome.name}: goals expected {expected}, produced {len(result.goals)}, sent {sent}, reached "
             f"{reached}; replay {result.realtime_factor:.2f}x real time ({result.duration_s:.1f} s in "
             f"{result.wall_s:.1f} s)"]
    goals = {g.sequence: g for g in result.goals}
    arm = {r["sequence"]: r for r in outcome.arm_rows}
    deliveries = {d.sequence: d for d in outcome.deliveries}
    for row in (accuracy["rows"] if accuracy else []):
        seq = row["goal_sequence"]
        if seq is None:
            lines.append(f"  {row['expected_target']}: no goal")
            continue
        goal, d, a = goals[seq], deliveries.get(seq), arm.get(seq, {})
        lines.append(f"  goal {seq} {goal.target_id}: {_vector(goal.position_m)} m, expected "
                     f"{_vector(row['expected_position_m'])}: error {row['position_error_m'] * 1e3:.0f} mm, tool z "
                     f"{row['tool_z_error_deg']:.1f} deg; decided {row['delay_s']:.2f} s after the double blink")
        if d is not None and d.sent:
            fate = (f"reached in {d.reach_time_s:.2f} s, arm off by {a.get('position_error_mm', math.nan):.1f} mm / "
                    f"{a.get('orientation_error_deg', math.nan):.2f} deg" if d.reached else
                    f"refused: {d.refusal}" if d.refusal else
                    f"the arm stopped short ({d.stopped})" if d.stopped else "not reached")
            lines.append(f"    sent {d.lateness_s * 1e3:.0f} ms after its paced time; {fate}")
    for extra in (accuracy["extra_goals"] if accuracy else []):
        lines.append(f"  extra goal {extra['goal_sequence']} ({extra['target']}) at "
                     f"{extra['t_pupil_s'] - result.t_start_pupil_s:.2f} s answers no command")
    lines += [f"  note: {n}" for n in result.notes]
    lines += [f"  arm limit (not a failure of the chain): {p}" for p in outcome.arm_limits]
    lines += [f"  PROBLEM: {p}" for p in outcome.problems]
    return lines


def _write_index(out: Path, outcomes: list[ScenarioOutcome], lines: list[str], timings: dict) -> Path:
    index = out / "report" / "index.md"
    index.parent.mkdir(parents=True, exist_ok=True)
    body = ["# gaze-robot demo", "", "```", *lines, "```", ""]
    body += [f"- [{o.name}]({o.name}/report.md)" for o in outcomes if o.report_path is not None]
    body += ["", "Wall time per phase (s): " + ", ".join(f"{k} {v:.1f}" for k, v in timings.items()), ""]
    index.write_text("\n".join(body), encoding="utf-8")
    (out / "demo_summary.json").write_text(json.dumps({
        "ok": all(not o.problems for o in outcomes), "timings_s": timings,
        "scenarios": {o.name: {"problems": list(o.problems), "arm_limits": list(o.arm_limits),
                               "goals_expected": o.accuracy["expected"] if o.accuracy else None,
                               "goals_produced": len(o.result.goals) if o.result else 0,
                               "goals_sent": sum(d.sent for d in o.deliveries),
                               "goals_reached": sum(d.reached for d in o.deliveries)} for o in outcomes},
    }, indent=2) + "\n", encoding="utf-8")
    return index


# --- the command ------------------------------------------------------------------------------------------------------


def run(args: argparse.Namespace) -> int:
    from pupil_plugin.replay_cli import check_out_dir

    started = time.perf_counter()
    out = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="gaze-robot-demo-"))
    try:
        check_out_dir(out)
    except FileExistsError as exc:
        print(f"gaze-robot demo: --out: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        print(f"gaze-robot demo: --out: cannot create {out}: {exc.strerror or exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    scenarios = [SCENARIOS[n] for n in (args.scenarios or list(SCENARIOS))]
    scenarios = list(dict.fromkeys(scenarios))
    port = free_loopback_port()
    config_path = out / "daemon.toml"
    config_path.write_text(daemon_config_text(port, time_scale=args.arm_time_scale), encoding="utf-8")
    print(f"gaze-robot demo in {out}: daemon on tcp/127.0.0.1:{port}, simulating "
          f"{', '.join(s.name for s in scenarios)} at {args.world_size[0]}x{args.world_size[1]}, "
          f"{args.world_fps:g} FPS", flush=True)
    daemon = Daemon(config_path, out / "daemon.log", port)
    timings: dict[str, float] = {}
    outcomes: list[ScenarioOutcome] = []
    try:
        tick = time.perf_counter()
        try:
            simulated = simulate_all(scenarios, out / "recordings", args)
        except (ValueError, OSError) as exc:
            print(f"gaze-robot demo: simulation failed: {exc}", file=sys.stderr)
            return EXIT_BROKEN
        timings["simulate"] = time.perf_counter() - tick
        for s in scenarios:
            tick = time.perf_counter()
            outcomes.append(run_scenario(s, Path(simulated[s.name]["path"]), out, daemon, args))
            timings[s.name] = time.perf_counter() - tick
            if outcomes[-1].result is None:
                break  # the daemon is gone: the next scenario cannot run either
    finally:
        code = daemon.stop()
    timings["total"] = time.perf_counter() - started
    lines = [line for o in outcomes for line in summary_lines(o)]
    if code not in (0, None):
        lines.append(f"PROBLEM: the daemon exited with code {code} (log: {daemon.log_path})")
    index = _write_index(out, outcomes, lines, timings)
    print("\n".join(lines))
    print(f"report: {index}")
    print(f"total {timings['total']:.1f} s (" + ", ".join(f"{k} {v:.1f} s" for k, v in timings.items()
                                                       if k != "total") + ")")
    broken = any(o.problems for o in outcomes) or len(outcomes) < len(scenarios) or code not in (0, None)
    limits = sum(len(o.arm_limits) for o in outcomes)
    print("demo: " + ("BROKEN — see the problems above" if broken else
                      "every goal was produced and sent, and every required one reached by the simulated arm"
                      + (f" ({limits} stopped short at the arm's limits, see above)" if limits else "")))
    return EXIT_BROKEN if broken else EXIT_OK
