"""How the two heaviest per-frame stages scale: localisation with the number of markers, gaze ∩ depth with the
depth resolution. Each against its naive baseline, measured in the same run on the same frames.

1. **Markers** (4, 10, 17, 50). Scenes built for the purpose: N markers of the thesis size (5.6 cm, DICT_4X4_50)
   spread over a 10 × 5 grid on the thesis table (``workspace_from_dict`` → ``load_scene(..., workspace=)`` →
   ``WorldRenderer``, D435 colour at 1280×720 with aligned depth and the thesis depth noise), a swaying head 2 m
   away, 30 FPS. Ours: ``HeadsetLocalizer.update`` (tracking, depth planes, Horn + rejection, fused refinement,
   smoothing). Naive, interleaved frame by frame: what the thesis pipeline does — ``detectMarkers`` on the whole
   frame, each corner's depth read at its pixel, Horn's absolute orientation on every corner with depth. Both
   camera positions are also compared with the renderer's ground truth (median error).
2. **Depth resolution** (640×480, 848×480, 1280×720 aligned depth). A rendered RGB-D frame of the thesis scene and a
   gaze ray from the eye to marker #7. Ours: ``intersect_gaze_with_depth`` (the band around the projected ray).
   Naive: ``intersect_gaze_with_full_cloud`` (thesis Eq. 5.1 over every depth pixel). Both must select the same
   surface points; the benchmark says so.

Printed: median and p95 of both and the ratio, per row; for the markers, also the least-squares cost per extra
marker of each. Returned as a JSON-able dict. Run ``python -m benchmarks.bench_scaling [--quick]``.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from benchmarks.timing import Timing, compare, time_calls
from pupil_plugin.core.camera import CameraIntrinsics
from pupil_plugin.core.gaze_intersection import intersect_gaze_with_depth, intersect_gaze_with_full_cloud
from pupil_plugin.core.gaze_ray import GazeRay
from pupil_plugin.core.horn import horn_absolute_orientation
from pupil_plugin.core.localization import HeadsetLocalizer, MarkerMap
from pupil_plugin.core.markers import make_aruco_detector
from pupil_plugin.core.workspace import default_workspace_path, load_workspace, workspace_from_dict
from pupil_plugin.simulator.head_motion import EYE_CENTER_CAMERA_M, SwayingHead, default_head_pose
from pupil_plugin.simulator.render_world import WorldRenderer
from pupil_plugin.simulator.scene import default_scene_path, load_scene
from pupil_plugin.simulator.world_camera import d435

MARKER_COUNTS = (4, 10, 17, 50)
DEPTH_RESOLUTIONS = ((640, 480), (848, 480), (1280, 720))
FPS = 30.0
_GRID_X_M = -0.72 + 0.16 * np.arange(10)  # the thesis table: x -0.8 … 0.8, y 0.1 … -0.7
_GRID_Y_M = 0.04 - 0.17 * np.arange(5)
_MARKER_SIZE_M = 0.056


# --- localisation against the number of markers ----------------------------------------------------------------


def grid_workspace(n: int):
    """A workspace of ``n`` (≤ 50) table markers, ids 0…n−1, spread evenly over the 10 × 5 grid."""
    cells = [(x, y) for y in _GRID_Y_M for x in _GRID_X_M]
    chosen = np.unique(np.round(np.linspace(0, len(cells) - 1, n)).astype(int))
    markers = [{"id": i, "position_m": [float(cells[k][0]), float(cells[k][1]), 0.0], "normal": [0, 0, 1]}
               for i, k in enumerate(chosen)]
    return workspace_from_dict({"format": 1, "name": f"grid-{n}", "dictionary": "DICT_4X4_50",
                                "marker_size_m": _MARKER_SIZE_M, "marker": markers})


#: The thesis table and floor (as in ``thesis_scene.toml``), nothing else: no robot base, no box group.
_TABLE_SCENE = """
format = 1
workspace = "given by the caller"
[[box]]
name = "table"
center_m = [0.0, -0.30, -0.015]
size_m = [1.60, 0.80, 0.03]
color_bgr = [105, 135, 160]
[[plane]]
name = "floor"
center_m = [0.0, -0.30, -0.75]
normal = [0, 0, 1]
size_m = [8.0, 8.0]
color_bgr = [70, 75, 80]
"""


def render_sequence(workspace, frames: int, *, size=(1280, 720), seed: int = 0):
    """The table with these markers, seen by a swaying head: (intrinsics, times, rendered frames)."""
    camera = d435(size)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "table_scene.toml"
        path.write_text(_TABLE_SCENE)
        scene = load_scene(path, workspace=workspace)
    renderer = WorldRenderer(scene, camera.color, depth=camera.depth, rng=np.random.default_rng(seed))
    motion = SwayingHead(default_head_pose(2.0), rng=np.random.default_rng(seed))
    times = np.arange(frames) / FPS
    return camera.color, times, [renderer.render(motion.T_world_camera(t)) for t in times]


def naive_pose(detector, marker_map: MarkerMap, intrinsics: CameraIntrinsics, bgr, depth_m):
    """Full-frame ``detectMarkers``, the depth at each corner pixel, Horn on all of them: ``(T_world_camera or
    None, ids found)``."""
    corners, ids, _ = detector.detectMarkers(bgr)
    if ids is None:
        return None, set()
    ids = ids.reshape(-1)
    quads = np.asarray(corners, dtype=np.float64).reshape(-1, 4, 2)
    world, camera = [], []
    h, w = depth_m.shape
    for marker_id, quad in zip(ids.tolist(), quads):
        k = marker_map.index_of(marker_id)
        if k is None:
            continue
        u = np.clip(np.round(quad[:, 0]).astype(int), 0, w - 1)
        v = np.clip(np.round(quad[:, 1]).astype(int), 0, h - 1)
        z = depth_m[v, u].astype(np.float64)
        ok = np.isfinite(z) & (z > 0)
        if ok.any():
            camera.append(intrinsics.unproject(quad[ok], z[ok]))
            world.append(marker_map.corners_world_m[k][ok])
    if not world:
        return None, set(ids.tolist())
    fit = horn_absolute_orientation(np.concatenate(world), np.concatenate(camera))
    return (fit.T_a_b if fit else None), set(ids.tolist())


def measure_markers(n: int, frames: int) -> dict:
    """One row: ours and the naive pipeline on the same ``frames`` frames of an ``n``-marker table."""
    workspace = grid_workspace(n)
    intrinsics, times, rendered = render_sequence(workspace, frames)
    marker_map = MarkerMap.from_workspace(workspace)
    detector = make_aruco_detector(workspace.dictionary)
    localizer = HeadsetLocalizer(workspace, intrinsics)
    ours_s, naive_s, seen, used, error_mm, naive_error_mm = [], [], [], [], [], []
    for t, frame in zip(times, rendered):
        t0 = time.perf_counter()
        T_naive, _ = naive_pose(detector, marker_map, intrinsics, frame.bgr, frame.depth_m)
        naive_s.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        result = localizer.update(frame.bgr, frame.depth_m, float(t))
        ours_s.append(time.perf_counter() - t0)
        seen.append(len(result.detections))
        used.append(len(result.markers_used) if result else 0)
        truth = frame.T_world_camera[:3, 3]
        if result:
            error_mm.append(np.linalg.norm(result.T_world_camera[:3, 3] - truth) * 1e3)
        if T_naive is not None:
            naive_error_mm.append(np.linalg.norm(T_naive[:3, 3] - truth) * 1e3)
    print(f"{n} markers on the table, 1280x720, {frames} frames (median {np.median(seen):.0f} detected, "
          f"{np.median(used):.0f} used by ours):")
    row = compare(Timing.from_seconds("ours: HeadsetLocalizer.update", ours_s),
                  Timing.from_seconds("naive: detectMarkers+depth+Horn", naive_s))
    row.update({"markers": n, "markers_detected_median": float(np.median(seen)),
                "markers_used_median": float(np.median(used)), "frames": frames,
                "poses": len(error_mm), "naive_poses": len(naive_error_mm),
                "position_error_mm_median": _median(error_mm),
                "naive_position_error_mm_median": _median(naive_error_mm)})
    print(f"  camera position error, median: ours {row['position_error_mm_median']:.1f} mm "
          f"({len(error_mm)} poses), naive {row['naive_position_error_mm_median']:.1f} mm ({len(naive_error_mm)})")
    return row


def _median(values) -> float:
    return float(np.median(values)) if len(values) else float("nan")


def _slope_ms_per_marker(rows: list[dict], which: str) -> float:
    x = np.array([r["markers_detected_median"] for r in rows])
    y = np.array([r[which]["median_ms"] for r in rows])
    return float(np.polyfit(x, y, 1)[0]) if len(set(x.tolist())) > 1 else float("nan")


# --- gaze ∩ depth against the depth resolution -----------------------------------------------------------------


def gaze_scene(width: int, height: int):
    """A rendered depth frame of the thesis scene at ``width``×``height`` (aligned, noisy) and the gaze ray from
    eye0 to marker #7, camera frame."""
    workspace = load_workspace(default_workspace_path())
    fov = 69.4 if width / height > 1.5 else 58.0  # the D435 colour 16:9 modes; the 4:3 mode is narrower
    intrinsics = CameraIntrinsics.from_fov(width, height, fov)
    renderer = WorldRenderer(load_scene(default_scene_path()), intrinsics, depth=d435().depth,
                             rng=np.random.default_rng(1))
    T_world_camera = default_head_pose(2.0)
    frame = renderer.render(T_world_camera)
    target_camera = np.linalg.inv(T_world_camera) @ np.append(workspace.static_marker(7).center_world_m, 1.0)
    origin = np.asarray(EYE_CENTER_CAMERA_M[0], dtype=np.float64)
    direction = target_camera[:3] - origin
    ray = GazeRay(origin, direction / np.linalg.norm(direction), 0.0, 1.0)
    return intrinsics, frame.depth_m, ray


def measure_depth_resolution(width: int, height: int, runs: int) -> dict:
    intrinsics, depth, ray = gaze_scene(width, height)
    fast = intersect_gaze_with_depth(ray, depth, intrinsics)
    full = intersect_gaze_with_full_cloud(ray, depth, intrinsics)
    same = bool(fast) and bool(full) and fast.n_points == full.n_points
    print(f"gaze ∩ depth at {width}x{height} ({width * height} depth pixels, "
          f"{fast.n_points if fast else 0} surface points; same points as the full cloud: {same}):")
    row = compare(
        time_calls("ours: band around the ray", lambda: intersect_gaze_with_depth(ray, depth, intrinsics),
                   runs=runs),
        time_calls("naive: full cloud (Eq. 5.1)", lambda: intersect_gaze_with_full_cloud(ray, depth,
                                                                                             intrinsics),
                   runs=max(3, runs // 3)),
    )
    row.update({"depth_pixels": width * height, "surface_points": fast.n_points if fast else 0,
                "same_points_as_full_cloud": same})
    return row


# --- entry point -------------------------------------------------------------------------------------------------


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="30 frames per marker count, 10 runs per resolution")
    parser.add_argument("--frames", type=int, default=None, help="frames per marker count (default 90)")
    parser.add_argument("--runs", type=int, default=None, help="timed calls per depth resolution (default 30)")
    args = parser.parse_args(argv)
    frames = args.frames or (30 if args.quick else 90)
    runs = args.runs or (10 if args.quick else 30)
    rows = [measure_markers(n, frames) for n in MARKER_COUNTS]
    slopes = {which: _slope_ms_per_marker(rows, which) for which in ("ours", "baseline")}
    print(f"cost per extra detected marker (least squares over the rows): ours {slopes['ours']:.3f} ms, "
          f"naive {slopes['baseline']:.3f} ms")
    depth = {f"{w}x{h}": measure_depth_resolution(w, h, runs) for w, h in DEPTH_RESOLUTIONS}
    return {"markers": {"resolution": "1280x720", "rows": rows, "ms_per_marker": slopes},
            "depth_resolution": depth}


if __name__ == "__main__":
    main()
