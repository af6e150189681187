"""Timing helpers shared by the benchmarks: repeat a call, report median and p95 in milliseconds."""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Timing:
    name: str
    median_ms: float
    p95_ms: float
    runs: int

    def as_dict(self) -> dict:
        return {"name": self.name, "median_ms": self.median_ms, "p95_ms": self.p95_ms, "runs": self.runs}

    @classmethod
    def from_seconds(cls, name: str, seconds) -> "Timing":
        """Median and p95 of per-call durations measured elsewhere (``seconds``: a non-empty sequence, s)."""
        ms = np.asarray(seconds, dtype=np.float64).reshape(-1) * 1e3
        if ms.size == 0:
            raise ValueError(f"{name}: no durations to summarise")
        return cls(name, float(np.median(ms)), float(np.percentile(ms, 95)), int(ms.size))


def time_calls(name: str, fn, *, runs: int = 50, warmup: int = 3) -> Timing:
    """Call ``fn()`` ``warmup`` then ``runs`` times; wall-clock per call."""
    for _ in range(warmup):
        fn()
    samples = np.empty(runs)
    for i in range(runs):
        t0 = time.perf_counter()
        fn()
        samples[i] = time.perf_counter() - t0
    return Timing.from_seconds(name, samples)


def compare(ours: Timing, baseline: Timing) -> dict:
    """Print ours against the baseline measured in the same run; return a JSON-able dict."""
    ratio = baseline.median_ms / ours.median_ms if ours.median_ms > 0 else float("inf")
    print(f"  {ours.name:<34} median {ours.median_ms:9.3f} ms   p95 {ours.p95_ms:9.3f} ms")
    print(f"  {baseline.name:<34} median {baseline.median_ms:9.3f} ms   p95 {baseline.p95_ms:9.3f} ms")
    print(f"  speed-up (baseline / ours, medians): {ratio:.1f}x")
    return {"ours": ours.as_dict(), "baseline": baseline.as_dict(), "speedup": ratio}


def add_scene_arguments(parser, *, noise_default: float) -> None:
    """The simulated localisation scene's options (``--frames --head --noise --resolution``) shared by the
    localisation stage benchmarks; read them back with :func:`scene_from_arguments`."""
    parser.add_argument("--frames", type=int, default=120)
    parser.add_argument("--head", choices=("sway", "look"), default="sway")
    parser.add_argument("--noise", type=float, default=noise_default, help="image noise, grey levels")
    parser.add_argument("--resolution", default="1920x1080", help="WxH")


def scene_from_arguments(args) -> tuple[tuple[int, int], dict]:
    """``(resolution, keyword arguments of measure())`` from :func:`add_scene_arguments`' options."""
    width, height = (int(v) for v in args.resolution.lower().split("x"))
    return (width, height), {"head": args.head, "image_noise_std": args.noise}

