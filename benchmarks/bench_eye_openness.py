"""Per-frame cost of the eye openness (thesis shade) on 400×400 and 192×192 eye frames.

Ours: ``EyeOpenness.update`` — a (2r+1)² crop and a precomputed disc mask (``cv2.mean``), plus the baseline
tracker, the low-pass and the result object. Naive baseline, measured in the same run: the same mean grey done the
obvious way, a full-frame distance image and boolean mask rebuilt every frame (``np.hypot`` over all pixels).

    python -m benchmarks.bench_eye_openness
"""

from __future__ import annotations

import itertools
import json
import sys

import numpy as np

from benchmarks.timing import compare, time_calls
from pupil_plugin.core.eye_openness import EyeOpenness, OpennessParams

_RUNS = 3000


def _naive_mean(image: np.ndarray, centre, radius: int) -> float:
    h, w = image.shape
    yy, xx = np.mgrid[0:h, 0:w]
    mask = np.hypot(xx - round(centre[0]), yy - round(centre[1])) <= radius
    return float(image[mask].mean())


def bench(size: int, *, runs: int = _RUNS, seed: int = 0) -> dict:
    """Time one ``EyeOpenness.update`` per call on a (size, size) frame with a moving pupil centre."""
    rng = np.random.default_rng(seed)
    image = rng.integers(90, 200, (size, size), dtype=np.uint8)
    centres = size / 2 + rng.normal(0, size / 20, (runs + 10, 2))
    params = OpennessParams()
    meter, frame = EyeOpenness(params), itertools.count()

    def ours():
        k = next(frame)
        meter.update(image, centres[k % len(centres)], 0.95, k / 200.0)

    def naive():
        _naive_mean(image, centres[next(frame) % len(centres)], params.shade_window_size_px)

    # Both compute the same mean grey, or the comparison is meaningless.
    shade = EyeOpenness(params).update(image, centres[0], 0.95, 0.0).shade * 255
    if abs(shade - _naive_mean(image, centres[0], params.shade_window_size_px)) > 1e-6:
        raise RuntimeError("EyeOpenness and the naive mean disagree")
    print(f"eye openness per {size}x{size} frame:")
    result = compare(time_calls("EyeOpenness.update", ours, runs=runs, warmup=20),
                     time_calls("naive full-frame disc mean", naive, runs=max(runs // 10, 50), warmup=3))
    result["frame_px"] = f"{size}x{size}"
    result["budget_ms"] = 0.1
    result["within_budget_p95"] = result["ours"]["p95_ms"] <= 0.1
    print(f"  budget 0.1 ms per frame: {'met' if result['within_budget_p95'] else 'MISSED'} at p95")
    return result


def main(argv: list[str] | None = None) -> dict:
    return {"eye_openness": [bench(400), bench(192)]}


if __name__ == "__main__":
    json.dump(main(sys.argv[1:]), sys.stdout, indent=2)
    print()
