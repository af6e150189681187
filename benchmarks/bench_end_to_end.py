"""End to end: from the eye frame that completes a double blink to the arm command leaving the daemon, and the
peak memory of the plugin pipeline.

Setup, all on this machine: the real daemon (``python -m robot_daemon.main --config <tmp>.toml``, simulated arm,
a free loopback port); on the tracker side this process plays Pupil Capture in real time — a simulated recording
(``marker-selection``: a cue every 4 s, the user fixates the next table marker and double-blinks; 1280×720 colour +
aligned depth at 30 FPS, eye0 at 120 Hz) is read with the replay's readers (decoded ahead on background threads,
as a camera delivers decoded frames) and every world frame, gaze datum and eye-openness sample is fed to the one
``Pipeline`` at the wall-clock moment its timestamp says, the way the Capture plugin feeds it; each goal is
encoded (``shared.codec``) and put on the goal key at once (``shared.transport`` client session, ``shared.keys``,
with the tracker's liveliness token).

Per command, from clocks on the same machine (``time.time_ns``):

- *double blink → decision* (by design): data time from the eye frame that completed the double blink (the gaze
  sample right after it, whose ``EyeStatus.double_blink`` is set, within 1/120 s) to the decision; the command
  gate waits for the post-blink window (``GateParams.post_lag_s + post_window_s``) to see the gaze stay;
- *pipeline*: from the moment the input that settled the decision was fed to the moment ``process()`` returned
  the ``GoalPose``; split into *waiting for the world frame* (the pipeline settles eye samples up to the newest
  world frame, so the next frame releases the decision; data time) and *world frame processing* (from that
  frame's arrival to the goal: its localisation, intersection, and the decision);
- *transport + daemon*: from ``put`` to the daemon's ``ArmState`` showing the goal. The daemon does not expose
  the moment it calls ``move_to``; its ``ArmState`` is stamped in the same control cycle right after
  ``move_to`` returned, so this is an upper bound of put → command leaving the daemon;
- *transport* (estimate): that ``ArmState``'s one-way trip back over the same link (arrival − its stamp);
  *daemon* ≈ transport + daemon − transport (the wait for the next 100 Hz cycle, decode, checks, ``move_to``);
- *end to end*: from the eye frame completing the double blink to the ``ArmState`` stamp.

Naive baseline, same recording, same run: the command gate disabled (a double blink acts the moment it is seen —
what a plain double-blink detector does, and why it fires on natural blink pairs). Its end to end is shorter by the
gate's deliberate wait; the ratio shows what that wait costs.

Memory: a fresh child process feeds the same recording through the pipeline as fast as it can (the replay's
readers, ``replay.feed``) under ``tracemalloc``; reported: the peak of traced (Python and numpy) allocations, what
is still allocated at the end, and the process's resident memory at the start and its peak (``VmHWM``; the
child's ``ru_maxrss`` would include the parent's memory at fork time).

Run ``python -m benchmarks.bench_end_to_end [--quick] [--duration S] [--recording DIR]``; ``--quick`` simulates
20 s (4 commands), the default 44 s (10 commands). Other processes on the machine add to every number.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import signal
import socket
import subprocess
import sys
import tempfile
import textwrap
import threading
import time
import bisect
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from benchmarks.timing import Timing
from pupil_plugin.core.blink_profile import BlinkProfile
from pupil_plugin.core.command_gate import GateParams
from pupil_plugin.core.pipeline import Pipeline, PipelineConfig
from pupil_plugin.core.workspace import default_workspace_path, load_workspace
from pupil_plugin.recording import PupilRecording
from pupil_plugin.replay import WORLD, feed, open_inputs
from shared.codec import decode, encode
from shared.keys import CHANNEL_BY_NAME, TrackerKeys
from shared.messages import ArmState, GoalRefusal
from shared.transport import TransportConfig, open_session, publisher_options

ROBOT_ID = "arm1"
TRACKER_ID = "bench"
SCENARIO = "marker-selection"
_REPO = Path(__file__).resolve().parents[1]
_DAEMON_START_S = 30.0
_ANSWER_WAIT_S = 3.0


def simulate(out_dir: Path, duration_s: float) -> Path:
    from pupil_plugin.simulator.record import record_scenario
    from pupil_plugin.simulator.scenarios import build_scenario

    rec = out_dir / SCENARIO
    print(f"simulating {SCENARIO} ({duration_s:g} s, 1280x720 at 30 FPS, eye0 at 120 Hz) …", flush=True)
    result = record_scenario(build_scenario(SCENARIO, seed=0, duration_s=duration_s), rec)
    print(f"  done in {result.elapsed_s:.0f} s (not timed)", flush=True)
    return rec


# --- the daemon and the tracker's link ---------------------------------------------------------------------------


class Daemon:
    """``python -m robot_daemon.main`` on a free loopback port with the simulated arm (4x time, no rate limit)."""

    def __init__(self, directory: Path):
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            self.port = s.getsockname()[1]
        self.config = directory / "daemon.toml"
        self.config.write_text(textwrap.dedent(f"""\
            [robot]
            robot_id = "{ROBOT_ID}"
            backend = "sim"
            [sim]
            time_scale = 4.0
            [safety]
            min_goal_interval_s = 0.0
            [zenoh]
            listen = ["tcp/127.0.0.1:{self.port}"]
            """))
        self.log_path = directory / "daemon.log"
        self.proc: subprocess.Popen | None = None

    def __enter__(self) -> Daemon:
        env = {k: v for k, v in os.environ.items() if k not in ("NOTIFY_SOCKET", "WATCHDOG_USEC", "WATCHDOG_PID")}
        with self.log_path.open("wb") as log:
            self.proc = subprocess.Popen([sys.executable, "-m", "robot_daemon.main", "--config", str(self.config)],
                                         cwd=_REPO, env=env, stdout=subprocess.DEVNULL, stderr=log)
        deadline = time.monotonic() + _DAEMON_START_S
        while "serving robot" not in self.log() and self.proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.05)
        if "serving robot" not in self.log():
            self.__exit__()
            raise RuntimeError(f"the daemon did not start:\n{self.log()}")
        return self

    def log(self) -> str:
        return self.log_path.read_text(errors="replace")

    def __exit__(self, *exc) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()


class TrackerLink:
    """The tracker's Zenoh client: goal publisher, liveliness token, arm states and refusals stamped on arrival."""

    def __init__(self, port: int):
        cfg = TransportConfig.from_dict({"connect": [f"tcp/127.0.0.1:{port}"]}, role="tracker")
        self.session = open_session(cfg)
        keys = TrackerKeys(TRACKER_ID, ROBOT_ID)
        self._lock = threading.Lock()
        self.states: list[tuple[int, ArmState]] = []
        self.refusals: list[tuple[int, GoalRefusal]] = []
        self.publisher = self.session.declare_publisher(keys.goal, **publisher_options(CHANNEL_BY_NAME["goal"]))
        self.token = self.session.liveliness().declare_token(keys.alive)
        # Callbacks only stamp and store: the arrival time is the point, a polling loop would add its period.
        self.session.declare_subscriber(keys.robot.state, lambda s: self._arrived(self.states, s, ArmState))
        self.session.declare_subscriber(keys.robot.refusal, lambda s: self._arrived(self.refusals, s, GoalRefusal))

    def _arrived(self, into: list, sample, message_type) -> None:
        t_ns = time.time_ns()
        message = decode(sample.payload.to_bytes(), expected=message_type)
        with self._lock:
            into.append((t_ns, message))

    def wait(self, predicate, timeout_s: float):
        """The first (arrival_ns, ArmState) with ``predicate(state)``, or None after the timeout."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            with self._lock:
                found = next(((t, s) for t, s in self.states if predicate(s)), None)
            if found:
                return found
            time.sleep(0.005)
        return None

    def refusal_of(self, sequence: int):
        with self._lock:
            return next(((t, r) for t, r in self.refusals if r.sequence == sequence), None)

    def close(self) -> None:
        self.token.undeclare()
        self.session.close()


# --- the paced tracker-side run ----------------------------------------------------------------------------------


@dataclass
class Sent:
    sequence: int
    target_id: str
    decision_t_s: float  #: data time the pipeline decided at
    world_t_s: float  #: data time of the world frame whose process() call gave it out (None: the final flush)
    goal_out_ns: int  #: process() returned it
    put_ns: int


def _first_world_frames(events, n: int):
    for event in events:
        yield event
        if event[1] == WORLD:
            n -= 1
            if n <= 0:
                return


def warm_up(rec: Path, config: PipelineConfig, world_frames: int = 10) -> None:
    """A throwaway pipeline over the first frames: the first frame's one-off costs (OpenCV's detector set-up, the
    per-pixel ray maps cached per camera, a full-frame search) would otherwise make the paced run start ~1 s behind."""
    inputs = open_inputs(rec, openness="video", decoding="inline")
    try:
        feed(Pipeline(config, tracker_id=TRACKER_ID), _first_world_frames(inputs.events(), world_frames),
             on_output=lambda t, out: None)
    finally:
        inputs.close()


def run_paced(rec: Path, config: PipelineConfig, link: TrackerLink) -> tuple[list[dict], dict]:
    """Feed the recording in real time, publish each goal at once; per-command timings and the pacing lag."""
    warm_up(rec, config)
    info = PupilRecording(rec).info
    inputs = open_inputs(rec, openness="video", decoding="threads")
    t_first = info.start_time_synced_s
    wall0 = time.time() + 1.0  # a second of read-ahead before the first sample is due
    unix_minus_pupil_s = wall0 - t_first
    pipeline = Pipeline(config, tracker_id=TRACKER_ID, unix_minus_pupil_s=unix_minus_pupil_s)
    sent: list[Sent] = []
    lag_s: list[float] = []
    double_blinks: list[float] = []  # data times of the gaze samples flagging a double blink

    def paced(events):
        for event in events:
            delay = wall0 + (event[0] - t_first) - time.time()
            if delay > 0:
                time.sleep(delay)
            lag_s.append(max(0.0, -delay))
            yield event

    def on_output(t_world, out) -> None:  # right after process(), as the Capture plugin hands goals to its link
        out_ns = time.time_ns()
        for goal in out.goals:
            payload = encode(goal)
            put_ns = time.time_ns()
            link.publisher.put(payload)
            sent.append(Sent(goal.sequence, goal.target_id, goal.t_unix_ns / 1e9 - unix_minus_pupil_s,
                             float("nan") if t_world is None else t_world, out_ns, put_ns))
        double_blinks.extend(s.t_pupil_s for s in out.eye_statuses if s.double_blink)

    try:
        feed(pipeline, paced(inputs.events()), on_output=on_output)
    finally:
        inputs.close()
    rows = [_row(s, _double_blink_before(double_blinks, s.decision_t_s), link, wall0 - t_first) for s in sent]
    lag_ms = np.asarray(lag_s) * 1e3
    pacing = {"inputs": len(lag_s), "lag_median_ms": float(np.median(lag_ms)),
              "lag_p95_ms": float(np.percentile(lag_ms, 95)), "lag_max_ms": float(lag_ms.max()),
              "inputs_late_over_50_ms": int(np.count_nonzero(lag_ms > 50))}
    return rows, pacing


def _double_blink_before(flags: list[float], decision_t_s: float) -> float:
    """When the double blink a decision is about completed: the newest flag up to the decision. The flag sits on
    the gaze sample after the eye frame that completed the blink (≤ 1/120 s later); an ungated decision is taken at
    that eye frame itself, so it may precede the flag and then marks the moment."""
    k = bisect.bisect_right(flags, decision_t_s + 0.02)
    return min(flags[k - 1], decision_t_s) if k else float("nan")


def _row(s: Sent, double_blink_t_s: float, link: TrackerLink, wall_minus_data_s: float) -> dict:
    def wall_ns(t_data_s: float) -> float:
        return (t_data_s + wall_minus_data_s) * 1e9

    row = {"sequence": s.sequence, "target_id": s.target_id,
           "double_blink_to_decision_ms": (s.decision_t_s - double_blink_t_s) * 1e3,
           "pipeline_ms": (s.goal_out_ns - wall_ns(s.decision_t_s)) / 1e6,
           "waiting_for_world_frame_ms": (s.world_t_s - s.decision_t_s) * 1e3,
           "world_frame_processing_ms": (s.goal_out_ns - wall_ns(s.world_t_s)) / 1e6,
           "put_after_goal_ms": (s.put_ns - s.goal_out_ns) / 1e6}
    answer = link.wait(lambda st: st.goal_sequence == s.sequence, _ANSWER_WAIT_S)
    if answer is None:
        refusal = link.refusal_of(s.sequence)
        row["outcome"] = f"refused ({refusal[1].check}: {refusal[1].reason})" if refusal else "no answer"
        return row
    arrived_ns, state = answer
    back_ms = (arrived_ns - state.t_unix_ns) / 1e6
    to_daemon_ms = (state.t_unix_ns - s.put_ns) / 1e6
    row.update({"outcome": "executed", "transport_and_daemon_ms": to_daemon_ms, "transport_back_ms": back_ms,
                "daemon_ms_estimate": to_daemon_ms - back_ms,
                "end_to_end_ms": (state.t_unix_ns - wall_ns(double_blink_t_s)) / 1e6})
    return row


_PARTS = ("end_to_end_ms", "double_blink_to_decision_ms", "pipeline_ms", "waiting_for_world_frame_ms",
          "world_frame_processing_ms", "transport_and_daemon_ms", "transport_back_ms", "daemon_ms_estimate")


def summarise(rows: list[dict]) -> dict:
    executed = [r for r in rows if r["outcome"] == "executed" and np.isfinite(r["end_to_end_ms"])]
    out = {"goals": len(rows), "executed": len(executed), "refused_or_lost": [r["outcome"] for r in rows
                                                                              if r["outcome"] != "executed"]}
    for part in _PARTS:
        values = [r[part] / 1e3 for r in executed]
        out[part] = Timing.from_seconds(part, values).as_dict() if values else None
    return out


def _print_summary(label: str, summary: dict, pacing: dict) -> None:
    print(f"{label}: {summary['executed']} of {summary['goals']} goals executed"
          + (f"; not executed: {summary['refused_or_lost']}" if summary["refused_or_lost"] else "")
          + f"; inputs fed late by median {pacing['lag_median_ms']:.1f} ms, p95 {pacing['lag_p95_ms']:.1f} ms")
    for part in _PARTS:
        t = summary[part]
        if t is not None:
            print(f"  {part:<30} median {t['median_ms']:9.2f} ms   p95 {t['p95_ms']:9.2f} ms")


# --- memory ----------------------------------------------------------------------------------------------------


def _rss_mb() -> tuple[float, float]:
    """(current RSS, peak RSS) of this process in MB, from ``/proc/self/status``; the peak falls back to
    ``ru_maxrss``, which on Linux also counts the parent's memory at fork time."""
    try:
        fields = dict(line.split(":", 1) for line in Path("/proc/self/status").read_text().splitlines() if ":" in line)
        return int(fields["VmRSS"].split()[0]) / 1024, int(fields["VmHWM"].split()[0]) / 1024
    except (OSError, KeyError, ValueError):
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        return float("nan"), peak


def measure_memory(rec: Path, config: PipelineConfig) -> dict:
    """The pipeline fed the whole recording as fast as possible (the replay's readers, no threads), traced."""
    import tracemalloc

    rss_start_mb, _ = _rss_mb()
    tracemalloc.start()
    inputs = open_inputs(rec, openness="video", decoding="inline")
    info = inputs.recording.info
    pipeline = Pipeline(config, tracker_id=TRACKER_ID, unix_minus_pupil_s=info.unix_minus_pupil_s)
    counts = {"world_frames": 0, "goals": 0}

    def on_output(t, out) -> None:
        counts["world_frames"] += t is not None
        counts["goals"] += len(out.goals)

    t0 = time.perf_counter()
    try:
        feed(pipeline, inputs.events(), on_output=on_output)
    finally:
        inputs.close()
    current, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    rss_end_mb, rss_peak_mb = _rss_mb()
    return {"recording_s": info.duration_s, "wall_s_traced": time.perf_counter() - t0, **counts,
            "traced_peak_mb": peak / 2**20, "traced_at_end_mb": current / 2**20,
            "rss_at_start_mb": rss_start_mb, "rss_peak_mb": rss_peak_mb, "rss_at_end_mb": rss_end_mb}


def _memory_in_fresh_process(rec: Path) -> dict:
    done = subprocess.run([sys.executable, "-m", "benchmarks.bench_end_to_end", "--memory-only", str(rec)],
                          cwd=_REPO, capture_output=True, text=True, timeout=1800)
    if done.returncode != 0:
        raise RuntimeError(f"the memory run failed:\n{done.stderr[-2000:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


# --- entry point -------------------------------------------------------------------------------------------------


def pipeline_config(*, gated: bool) -> PipelineConfig:
    profile = BlinkProfile() if gated else BlinkProfile(gate=GateParams(enabled=False))
    return PipelineConfig(workspace=load_workspace(default_workspace_path()), profile=profile)


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="a 20 s recording (4 commands)")
    parser.add_argument("--duration", type=float, default=None, help="seconds to simulate (default 44)")
    parser.add_argument("--recording", type=Path, help=f"a {SCENARIO} recording (default: simulate one)")
    parser.add_argument("--memory-only", type=Path, metavar="DIR",
                        help="only the memory measurement on DIR, printed as JSON (the benchmark runs it in a "
                             "fresh process)")
    args = parser.parse_args(argv)
    if args.memory_only:
        result = measure_memory(args.memory_only, pipeline_config(gated=True))
        print(json.dumps(result))
        return result
    duration_s = args.duration or (20.0 if args.quick else 44.0)
    with tempfile.TemporaryDirectory(prefix="bench-e2e-") as tmp:
        rec = args.recording or simulate(Path(tmp), duration_s)
        results = {"scenario": SCENARIO, "recording_s": PupilRecording(rec).info.duration_s}
        with Daemon(Path(tmp)) as daemon:
            link = TrackerLink(daemon.port)
            try:
                if link.wait(lambda s: s.connected and s.tracker_alive, 10) is None:
                    raise RuntimeError(f"the daemon never saw the tracker:\n{daemon.log()}")
                for label, gated in (("ours (command gate on)", True), ("naive (gate off)", False)):
                    rows, pacing = run_paced(rec, pipeline_config(gated=gated), link)
                    summary = summarise(rows)
                    _print_summary(label, summary, pacing)
                    results["ours" if gated else "baseline"] = {**summary, "pacing": pacing, "commands": rows}
            finally:
                link.close()
        ours, base = results["ours"]["end_to_end_ms"], results["baseline"]["end_to_end_ms"]
        if ours and base:
            results["ratio_end_to_end_median"] = ours["median_ms"] / base["median_ms"]
            print(f"end to end, median: ours {ours['median_ms']:.1f} ms vs naive {base['median_ms']:.1f} ms "
                  f"(ours / naive {results['ratio_end_to_end_median']:.1f}x: the gate's post-blink wait)")
        memory = _memory_in_fresh_process(rec)
    print(f"pipeline memory over {memory['recording_s']:.0f} s of recording ({memory['world_frames']} world frames): "
          f"traced peak {memory['traced_peak_mb']:.1f} MB, {memory['traced_at_end_mb']:.1f} MB still allocated at "
          f"the end; process RSS {memory['rss_at_start_mb']:.0f} MB at the start (interpreter, numpy, OpenCV), "
          f"peak {memory['rss_peak_mb']:.0f} MB")
    results["memory"] = memory
    return results


if __name__ == "__main__":
    main()
