"""Goal latency, tracker → daemon over Zenoh on loopback, against a naive receiver measured in the same run.

Run: ``python -m benchmarks.bench_goal_latency`` (about 40 s; ``--quick`` about 15 s). A separate publisher
process plays the tracker (client session, the goal channel's QoS, a liveliness token) and stamps each goal
with ``time.time_ns()`` when it puts it; the receiving side stamps the moment ``arm.move_to`` is entered.

- ``ours``: the real ``robot_daemon.service.Service`` (RingChannel(1) polled by the 100 Hz loop, strict decode,
  gating, safety envelope) with a simulated arm.
- ``naive``: a FIFO callback subscriber with default settings that decodes and calls ``move_to`` in the callback
  (no loop, no checks) — the obvious first implementation.

Scenarios:

1. *idle*: 20 goals/s, an instant arm: one-way put → ``move_to`` latency. The naive receiver wins by up to one
   loop period; that period is the price of latest-wins polling. When two goals land in one loop period (publisher
   or scheduler jitter) only the newer is executed, by design: "executed" counts that.
2. *slow arm*: 200 goals/s while ``move_to`` takes 20 ms: the age of the goal the arm is given. The naive FIFO
   builds a backlog and hands the arm ever older goals; latest-wins hands it the newest.
3. *in the daemon*: from the moment the loop has the payload to ``move_to`` (decode + gates + envelope), in
   process, against decode alone.

Numbers are printed and returned (JSON-able); nothing is asserted.
"""

from __future__ import annotations

import argparse
import json
import logging
import subprocess
import sys
import threading
import time

import numpy as np

from robot_daemon.config import config_from_dict
from robot_daemon.service import Controller, CycleInput, LivelinessEvent, Service
from robot_daemon.sim_arm import SimArm
from shared.codec import decode, encode
from shared.keys import CHANNEL_BY_NAME, RobotKeys, TrackerKeys
from shared.messages import GoalPose

ROBOT_ID = "bench"
TRACKER_ID = "bench-tracker"
A = (0.30, -0.30, 0.40)
B = (0.15, -0.40, 0.45)
_ID_STEP_M = 1e-6  # goal i is offset by i µm in x, so the receiving arm can tell which goal it got
_WARMUP = 20


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _goal_position(i: int) -> tuple[float, float, float]:
    base = A if i % 2 == 0 else B
    return (base[0] + i * _ID_STEP_M, base[1], base[2])


def _goal_index(position_m) -> int:
    base = A if abs(position_m[1] - A[1]) < 1e-9 else B
    return int(round((position_m[0] - base[0]) / _ID_STEP_M))


class _StampingArm:
    """A SimArm that stamps each ``move_to`` (Unix ns at entry) and can be made slow."""

    def __init__(self, *, move_s: float = 0.0):
        self.arm = SimArm()
        self.backend_name = self.arm.backend_name
        self.move_s = move_s
        self.moves: list[tuple[int, int]] = []  # (goal index, t_unix_ns)
        self.t_poll_done_s = 0.0
        self.processing_s: list[float] = []

    def connect(self):
        self.arm.connect()

    def close(self):
        self.arm.close()

    def poll(self, t):
        snapshot = self.arm.poll(t)
        self.t_poll_done_s = time.perf_counter()
        return snapshot

    def move_to(self, position_m, orientation_wxyz, limits):
        t_ns = time.time_ns()
        self.processing_s.append(time.perf_counter() - self.t_poll_done_s)
        self.moves.append((_goal_index(position_m), t_ns))
        if self.move_s:
            time.sleep(self.move_s)
        self.arm.move_to(position_m, orientation_wxyz, limits)

    def stop(self):
        self.arm.stop()

    def home(self):
        self.arm.home()

    def set_fingers(self, fingers):
        self.arm.set_fingers(fingers)


# --- the publisher process ---------------------------------------------------------------------------------


def _publish(endpoint: str, count: int, rate_hz: float, orientation: list[float]) -> None:
    """Child process: the tracker. Prints one JSON line: the Unix ns stamp of every goal it put."""
    from shared.transport import TransportConfig, open_session, publisher_options

    keys = TrackerKeys(TRACKER_ID, ROBOT_ID)
    cfg = TransportConfig.from_dict({"connect": [endpoint]}, role="tracker")
    deadline = time.monotonic() + 20.0
    while True:
        try:
            session = open_session(cfg)
            break
        except Exception:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.05)
    with session:
        token = session.liveliness().declare_token(keys.alive)
        publisher = session.declare_publisher(keys.goal, **publisher_options(CHANNEL_BY_NAME["goal"]))
        while not publisher.matching_status.matching:
            time.sleep(0.01)
        time.sleep(0.3)  # the receiver sees the liveliness token first
        stamps = []
        period_s = 1.0 / rate_hz
        next_s = time.monotonic()
        for i in range(count):
            t_ns = time.time_ns()
            publisher.put(encode(GoalPose(sequence=i + 1, t_unix_ns=t_ns, position_m=_goal_position(i),
                                          orientation_wxyz=tuple(orientation), method="gaze_intersection",
                                          target_id="bench", quality=1.0, tracker_id=TRACKER_ID)))
            stamps.append(t_ns)
            next_s += period_s
            time.sleep(max(0.0, next_s - time.monotonic()))
        time.sleep(0.2)
        token.undeclare()
    print(json.dumps(stamps), flush=True)


def _run_publisher(port: int, count: int, rate_hz: float, orientation) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "benchmarks.bench_goal_latency", "--publish",
                             f"tcp/127.0.0.1:{port}", str(count), str(rate_hz), json.dumps(list(orientation))],
                            stdout=subprocess.PIPE, text=True)


def _stamps(publisher: subprocess.Popen) -> list[int]:
    out, _ = publisher.communicate(timeout=120)
    if publisher.returncode != 0:
        raise RuntimeError(f"the publisher process failed ({publisher.returncode})")
    return json.loads(out.strip().splitlines()[-1])


# --- receivers ---------------------------------------------------------------------------------------------


def _config(port: int):
    return config_from_dict({"robot": {"robot_id": ROBOT_ID}, "zenoh": {"listen": [f"tcp/127.0.0.1:{port}"]},
                             "safety": {"min_goal_interval_s": 0.0}})


def _ours(count: int, rate_hz: float, move_s: float, orientation) -> tuple[list[int], list[tuple[int, int]]]:
    port = _free_port()
    arm = _StampingArm(move_s=move_s)
    service = Service(_config(port), arm)
    thread = threading.Thread(target=service.run, name="daemon-loop")
    thread.start()
    try:
        stamps = _stamps(_run_publisher(port, count, rate_hz, orientation))
    finally:
        service.request_stop()
        thread.join(timeout=30)
    return stamps, arm.moves


def _naive(count: int, rate_hz: float, move_s: float, orientation, *, drain_s: float):
    from shared.transport import open_session

    port = _free_port()
    config = _config(port)
    arm = _StampingArm(move_s=move_s)
    arm.connect()
    arm.poll(0.0)

    def on_sample(sample):
        goal = decode(sample.payload.to_bytes(), expected=GoalPose)
        arm.move_to(goal.position_m, goal.orientation_wxyz, config.safety.limits)

    session = open_session(config.zenoh)
    try:
        subscriber = session.declare_subscriber(RobotKeys(ROBOT_ID).goal, on_sample)
        stamps = _stamps(_run_publisher(port, count, rate_hz, orientation))
        deadline = time.monotonic() + drain_s
        while len(arm.moves) < count and time.monotonic() < deadline:
            time.sleep(0.05)
        subscriber.undeclare()  # a callback subscriber left declared hangs the interpreter at exit
    finally:
        session.close()
    return stamps, list(arm.moves)


def _ages_ms(stamps: list[int], moves: list[tuple[int, int]]) -> np.ndarray:
    return np.array([(t_ns - stamps[i]) / 1e6 for i, t_ns in moves if _WARMUP <= i < len(stamps)])


def _summary(name: str, ages_ms: np.ndarray, sent: int) -> dict:
    if ages_ms.size == 0:
        return {"name": name, "executed": 0, "sent": sent}
    result = {"name": name, "median_ms": float(np.median(ages_ms)), "p95_ms": float(np.percentile(ages_ms, 95)),
              "max_ms": float(ages_ms.max()), "executed": int(ages_ms.size), "sent": sent}
    print(f"  {name:<44} median {result['median_ms']:8.2f} ms   p95 {result['p95_ms']:8.2f} ms   "
          f"max {result['max_ms']:8.1f} ms   executed {result['executed']}/{sent}")
    return result


def _scenario(title: str, count: int, rate_hz: float, move_s: float, orientation, *, drain_s: float) -> dict:
    print(f"{title}: {count} goals at {rate_hz:g}/s, move_to takes {move_s * 1e3:g} ms")
    sent = count - _WARMUP
    ours = _summary("ours (RingChannel(1) + 100 Hz loop + checks)", _ages_ms(*_ours(count, rate_hz, move_s,
                                                                                       orientation)), sent)
    naive = _summary("naive (FIFO callback, default settings)", _ages_ms(*_naive(count, rate_hz, move_s, orientation,
                                                                                  drain_s=drain_s)), sent)
    if "median_ms" in ours and "median_ms" in naive:
        print(f"  ratio naive/ours, median {naive['median_ms'] / ours['median_ms']:.2f}x, "
              f"p95 {naive['p95_ms'] / ours['p95_ms']:.2f}x")
    return {"ours": ours, "baseline": naive}


def _in_daemon(runs: int) -> dict:
    """Payload in hand → ``move_to``: the loop's decode, gates and envelope (SimArm poll excluded)."""
    clock = [100.0]
    config = config_from_dict({"safety": {"min_goal_interval_s": 0.0}})
    arm = _StampingArm()
    controller = Controller(arm, config, clock_s=lambda: clock[0], arm_clock_s=lambda: clock[0])
    controller.cycle(CycleInput(liveliness=(LivelinessEvent(RobotKeys(config.robot.robot_id).tracker_alive("t1"),
                                                            True),)))
    orientation = arm.arm.poll(clock[0]).orientation_wxyz
    for i in range(runs + _WARMUP):
        clock[0] += 0.01
        payload = encode(GoalPose(sequence=i + 1, t_unix_ns=time.time_ns(), position_m=_goal_position(i),
                                  orientation_wxyz=orientation, method="gaze_intersection", target_id="bench",
                                  quality=1.0, tracker_id="t1"))
        controller.cycle(CycleInput(goal=payload))
    ours_ms = np.array(arm.processing_s[_WARMUP:]) * 1e3

    naive_ms = []
    for i in range(runs):
        payload = encode(GoalPose(sequence=i + 1, t_unix_ns=time.time_ns(), position_m=_goal_position(i),
                                  orientation_wxyz=orientation, method="gaze_intersection", target_id="bench",
                                  quality=1.0, tracker_id="t1"))
        t0 = time.perf_counter()
        goal = decode(payload, expected=GoalPose)
        naive_ms.append((time.perf_counter() - t0) * 1e3)
        del goal
    naive_ms = np.array(naive_ms)
    print(f"in the daemon: payload in hand -> move_to, {runs} goals")
    result = {}
    for name, samples in (("ours (decode + gates + envelope)", ours_ms), ("naive (decode only)", naive_ms)):
        entry = {"name": name, "median_ms": float(np.median(samples)), "p95_ms": float(np.percentile(samples, 95)),
                 "runs": int(samples.size)}
        print(f"  {name:<44} median {entry['median_ms']:8.3f} ms   p95 {entry['p95_ms']:8.3f} ms")
        result["ours" if name.startswith("ours") else "baseline"] = entry
    print(f"  ratio ours/naive (the cost of the checks), median "
          f"{result['ours']['median_ms'] / result['baseline']['median_ms']:.1f}x")
    return result


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="fewer goals (about 15 s)")
    parser.add_argument("--publish", nargs=4, metavar=("ENDPOINT", "COUNT", "RATE_HZ", "ORIENTATION"),
                        help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.publish:
        endpoint, count, rate_hz, orientation = args.publish
        _publish(endpoint, int(count), float(rate_hz), json.loads(orientation))
        return {}
    logging.getLogger("robot_daemon").setLevel(logging.ERROR)  # each run ends with "tracker lost": expected
    arm = SimArm()
    arm.connect()
    orientation = arm.poll(0.0).orientation_wxyz  # the home orientation: reachable at A and B
    idle_count, slow_s = (100, 1.0) if args.quick else (300, 2.0)
    results = {
        "idle": _scenario("idle arm", idle_count, 20.0, 0.0, orientation, drain_s=2.0),
        "slow_arm": _scenario("slow arm", int(200 * slow_s) + _WARMUP, 200.0, 0.02, orientation,
                              drain_s=4.0 if args.quick else 10.0),
        "in_daemon": _in_daemon(500 if args.quick else 2000),
    }
    print(json.dumps(results, indent=1))
    return results


if __name__ == "__main__":
    main()
