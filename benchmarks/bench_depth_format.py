"""Depth recording format: size and write / read speed of ours (zstd16 records in ``depth.pldata``: one Zstandard
frame per depth frame) against the candidates it was chosen over, measured in the same run on the same synthetic
D435-like frames.

Run: ``python -m benchmarks.bench_depth_format`` (about 20 s). Baselines:

- ``png16``: 16-bit PNG records, the format before zstd16 (and the one a writer without zstandard still uses);

- ``raw``: uncompressed uint16 appended to one file (the naive recorder: fastest possible write, largest file);
- ``ffv1``: lossless FFV1 16-bit grey video through OpenCV (smaller, but no frame-exact fast seek in OpenCV).
"""

from __future__ import annotations

import json
import os
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from pupil_plugin.recording.depth import DepthReader, DepthWriter


_FFV1_SEEKS = 5


def synthetic_depth_units(n: int, width: int, height: int, *, rng: np.random.Generator) -> list[np.ndarray]:
    """Table plane seen from above at 0.7–1.5 m with a box on it, D435-like noise (σ ≈ 2 mm at 0.75 m, ∝ z²),
    1 % random holes and an invalid band at the left edge (the stereo shadow). Millimetre units."""
    y, x = np.mgrid[0:height, 0:width].astype(np.float64)
    frames = []
    for i in range(n):
        z_mm = 700.0 + 800.0 * y / height + 100.0 * x / width + 15.0 * np.sin(i / 8.0)
        z_mm[height // 3: height // 2, width // 3: width // 2] -= 60.0
        z_mm += rng.normal(0.0, 1.0, z_mm.shape) * 2.0 * (z_mm / 750.0) ** 2
        units = np.rint(z_mm).astype(np.uint16)
        units[:, : width // 20] = 0
        units[rng.random(units.shape) < 0.01] = 0
        frames.append(units)
    return frames


def _stats_ms(seconds: list[float]) -> dict:
    ms = np.asarray(seconds) * 1e3
    return {"median_ms": round(float(np.median(ms)), 3), "p95_ms": round(float(np.percentile(ms, 95)), 3)}


def _timed(fn, items) -> tuple[list[float], list[float]]:
    wall, cpu = [], []
    for item in items:
        w0, c0 = time.perf_counter(), time.process_time()
        fn(item)
        wall.append(time.perf_counter() - w0)
        cpu.append(time.process_time() - c0)
    return wall, cpu


def bench_ours(folder: Path, frames, order, depth_format: str = "zstd16") -> dict:
    height, width = frames[0].shape
    writer = DepthWriter(folder, frame_size=(width, height), depth_format=depth_format)
    stamps = iter(np.arange(len(frames)) / 30.0)
    wall, cpu = _timed(lambda f: writer.write_units(f, next(stamps)), frames)
    writer.close()
    size = os.path.getsize(writer.path)
    with DepthReader(folder) as reader:
        read_wall, _ = _timed(reader.units, order)
        depth_wall, _ = _timed(reader.depth_m, order)
        exact = all(np.array_equal(reader.units(i), frames[i]) for i in range(len(frames)))
    return {"write": _stats_ms(wall), "write_cpu": _stats_ms(cpu), "random_read": _stats_ms(read_wall),
            "random_read_metres": _stats_ms(depth_wall), "bytes_per_frame": size / len(frames), "bit_exact": exact}


def bench_png16(folder: Path, frames, order) -> dict:
    return bench_ours(folder, frames, order, "png16")


def bench_raw(folder: Path, frames, order) -> dict:
    path = folder / "depth.raw"
    with open(path, "wb") as fh:
        wall, cpu = _timed(lambda f: fh.write(f.tobytes()), frames)
    height, width = frames[0].shape
    data = np.memmap(path, dtype=np.uint16, mode="r", shape=(len(frames), height, width))
    read_wall, _ = _timed(lambda i: np.array(data[i]), order)
    return {"write": _stats_ms(wall), "write_cpu": _stats_ms(cpu), "random_read": _stats_ms(read_wall),
            "bytes_per_frame": os.path.getsize(path) / len(frames), "bit_exact": True}


def bench_ffv1(folder: Path, frames, order) -> dict:
    height, width = frames[0].shape
    path = folder / "depth.mkv"
    writer = cv2.VideoWriter(str(path), cv2.CAP_FFMPEG, cv2.VideoWriter_fourcc(*"FFV1"), 30, (width, height),
                             [cv2.VIDEOWRITER_PROP_DEPTH, cv2.CV_16U, cv2.VIDEOWRITER_PROP_IS_COLOR, 0])
    if not writer.isOpened():
        return {"error": "OpenCV has no 16-bit FFV1 writer here"}
    wall, cpu = _timed(writer.write, frames)
    writer.release()
    capture = cv2.VideoCapture(str(path), cv2.CAP_FFMPEG)
    capture.set(cv2.CAP_PROP_CONVERT_RGB, 0)
    decoded = []

    def seek_and_read(i):
        capture.set(cv2.CAP_PROP_POS_FRAMES, i)
        ok, image = capture.read()
        decoded.append(ok and np.array_equal(image, frames[i]))

    # Each OpenCV seek decodes from the start of the file, so a handful of seeks tells the story.
    read_wall, _ = _timed(seek_and_read, order[:_FFV1_SEEKS])
    capture.release()
    return {"write": _stats_ms(wall), "write_cpu": _stats_ms(cpu), "random_read": _stats_ms(read_wall),
            "bytes_per_frame": os.path.getsize(path) / len(frames), "bit_exact": all(decoded)}


def main(argv=None) -> dict:
    rng = np.random.default_rng(0)
    results = {"opencv": cv2.__version__}
    for width, height, n in ((848, 480, 60), (1280, 720, 15)):
        frames = synthetic_depth_units(n, width, height, rng=rng)
        order = rng.permutation(n)
        raw_bytes = width * height * 2
        case = {}
        for name, bench in (("ours_zstd16", bench_ours), ("png16", bench_png16), ("raw", bench_raw),
                            ("ffv1", bench_ffv1)):
            with tempfile.TemporaryDirectory() as folder:
                case[name] = bench(Path(folder), frames, order)
                if "bytes_per_frame" in case[name]:
                    case[name]["size_vs_raw"] = round(case[name]["bytes_per_frame"] / raw_bytes, 3)
        ours = case["ours_zstd16"]
        for base in ("png16", "raw", "ffv1"):
            if "write" in case[base]:
                case[f"ratio_ours_over_{base}"] = {
                    "write_median": round(ours["write"]["median_ms"] / case[base]["write"]["median_ms"], 2),
                    "random_read_median": round(ours["random_read"]["median_ms"]
                                                / case[base]["random_read"]["median_ms"], 2),
                    "size": round(ours["bytes_per_frame"] / case[base]["bytes_per_frame"], 2),
                }
        results[f"{width}x{height}"] = case
    print(json.dumps(results, indent=2))
    budget = results["848x480"]["ours_zstd16"]["write_cpu"]["p95_ms"]
    print(f"ours at 848x480: p95 write CPU {budget:.1f} ms per frame against a 33.3 ms budget at 30 FPS",
          file=sys.stderr)
    return results


if __name__ == "__main__":
    main()
