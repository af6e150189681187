"""Headset localisation: speed against a plain full-frame ArUco detection, and accuracy on simulator scenes.

Run ``python -m benchmarks.bench_localization`` (speed and accuracy, a few minutes) or with ``--speed`` /
``--accuracy`` for one part; ``--frames N`` sets the sequence length (default 120 for speed, 100 for accuracy).
``--method pnp`` (no depth stage) and ``--depth-grid N`` (depth samples per marker side) show what the speed part's
step costs without the depth stage or with fewer samples; ``--no-last-seen-search`` what tracking finds without
searching lost markers where they were last seen.

Speed (``measure_speed``): a simulated head sways in front of the thesis table at 2 m (other scenes: it turns
between targets, 0.8 s each, and faster, 0.6 s each with two targets beyond the table; a noisier image); for every frame, in the same loop, the baseline is one
``ArucoDetector.detectMarkers`` call on the whole colour image (OpenCV's default parameters, the workspace
dictionary) and ours is the whole localisation step, ``HeadsetLocalizer.update(bgr, depth, t)``: detection, depth
planes, the pose. Printed: median, p95 and mean of ours, median and p95 of the baseline, the ratio of medians
(wall clock and CPU time), and the recall: the share of the markers the full-frame call found that ours found too.
Then the step by stage (medians over frames, thread CPU time): detection (``TrackingMarkerDetector.detect``), marker
depth (``marker_corners_3d``) and the rest of ``update`` (the pose: Horn with outlier rejection, the fused
refinement, gates; the prediction and expected markers) — beside the same pose stage written the plain way
(``_naive_pose``: per-marker loops, ``horn_absolute_orientation`` for every refit, ``column_stack`` Jacobians,
``numpy.linalg.solve``), timed on the same frame's detections and depth.

Accuracy (``measure_localization_accuracy``): the same scene with the thesis depth noise (Table 1 bias and spread,
corrected by Eq. 4.1), ground-truth ``T_world_camera`` from the renderer; translation and rotation error of Horn,
PnP and the fused estimate with all map markers, with the thesis' four (#3, #5, #8, #10), with two and with one
(where depth helps the image most), under three conditions: as rendered; a blurred, noisier image; and a colour
calibration 0.5 % off in focal length.
"""

from __future__ import annotations

import argparse
import json
import time
from contextlib import contextmanager

import cv2
import numpy as np

from benchmarks.timing import Timing
from pupil_plugin.core import localization
from pupil_plugin.core.camera import CameraIntrinsics
from pupil_plugin.core.horn import horn_absolute_orientation
from pupil_plugin.core.localization import HeadsetLocalizer, LocalizerParams, MarkerMap
from pupil_plugin.core.marker_depth import MarkerDepthParams
from pupil_plugin.core.markers import TrackingParams, make_aruco_detector
from pupil_plugin.core.workspace import default_workspace_path, load_workspace
from pupil_plugin.simulator.head_motion import LookAroundHead, SwayingHead, default_head_pose
from pupil_plugin.simulator.render_world import WorldRenderer
from pupil_plugin.simulator.scene import default_scene_path, load_scene
from pupil_plugin.simulator.world_camera import d435
from shared.geometry import rotation_angle_between

THESIS_FOUR = (3, 5, 8, 10)
METHODS = ("horn", "fused", "pnp")


def _frames(resolution, n, *, head="sway", blur_sigma_px=0.0, image_noise_std=2.0, seed=0):
    camera = d435(resolution)
    renderer = WorldRenderer(load_scene(default_scene_path()), camera.color, depth=camera.depth,
                             blur_sigma_px=blur_sigma_px, image_noise_std=image_noise_std,
                             rng=np.random.default_rng(seed))
    rest = default_head_pose(2.0)
    if head == "sway":
        motion = SwayingHead(rest, rng=np.random.default_rng(seed))
    elif head == "look-around":  # turns between the table's corners and centre, 0.8 s each
        eye = rest[:3, 3]
        targets = [(-0.6, -0.1, 0.0), (0.6, -0.1, 0.0), (0.6, -0.6, 0.0), (-0.6, -0.6, 0.0), (0.0, -0.3, 0.0)]
        motion = LookAroundHead(eye, tuple((1.0 * i, t) for i, t in enumerate(targets)))
    else:  # "fast look-around": 0.6 s per target, two of them beyond the table, so markers leave and re-enter
        eye = rest[:3, 3]
        targets = [(-0.6, -0.1, 0.0), (0.6, -0.1, 0.0), (0.6, -0.6, 0.0), (-0.6, -0.6, 0.0), (0.0, -0.3, 0.0),
                   (-1.2, 0.3, 0.0), (1.2, -0.9, 0.2)]
        motion = LookAroundHead(eye, tuple((0.6 * i, t) for i, t in enumerate(targets)))
    times = np.arange(n) / 30.0
    return camera.color, times, [renderer.render(motion.T_world_camera(t)) for t in times]


def _timing(name: str, seconds) -> Timing:
    ms = np.asarray(seconds) * 1e3
    return Timing(name, float(np.median(ms)), float(np.percentile(ms, 95)), len(ms))


@contextmanager
def _stage_timer(localizer: HeadsetLocalizer):
    """Thread CPU time inside the localizer's detection and marker-depth calls (``spent``, the caller resets it per
    frame), and the marker-depth call's inputs and result (``depth``) for the naive pose baseline."""
    spent = {"detect": 0.0, "depth": 0.0}
    depth = {}
    detect, corners_3d = localizer.detector.detect, localization.marker_corners_3d

    def timed_detect(*args, **kwargs):
        c0 = time.thread_time()
        try:
            return detect(*args, **kwargs)
        finally:
            spent["detect"] += time.thread_time() - c0

    def timed_corners_3d(*args, **kwargs):
        c0 = time.thread_time()
        try:
            depth["result"] = result = corners_3d(*args, **kwargs)
            depth["undistorted_px"] = kwargs["undistorted_px"]
            return result
        finally:
            spent["depth"] += time.thread_time() - c0

    localizer.detector.detect, localization.marker_corners_3d = timed_detect, timed_corners_3d
    try:
        yield spent, depth
    finally:
        del localizer.detector.detect
        localization.marker_corners_3d = corners_3d


def _naive_pose(marker_map: MarkerMap, K: np.ndarray, detection_ids, depth: dict, params: LocalizerParams):
    """The pose stage written the plain way, on one frame's marker depth: Horn over the markers with depth, refitted
    without the worst while it is an outlier (``horn_absolute_orientation`` for every fit, per-marker loops), two
    Gauss–Newton steps on reprojection and depth with ``column_stack`` Jacobians and ``numpy.linalg.solve``, then a
    per-marker reprojection gate. A timing baseline, not a second implementation to trust: it skips the
    refinement's noise estimation and the PnP fallback. None unless every detection is a map marker (the usual
    frame, where the marker-depth rows are the detections')."""
    index = [marker_map.index_of(i) for i in detection_ids]
    corners = depth["result"]
    if None in index or len(index) != len(corners.valid):
        return None
    world, camera, pixels = marker_map.corners_world_m[index], corners.corners_camera_m, depth["undistorted_px"]
    sigma = np.maximum(np.nan_to_num(corners.corner_depth_sigma_m, nan=1.0), params.depth_sigma_floor_m)
    markers = [k for k in range(len(index)) if corners.valid[k]]
    if len(markers) < 2:
        return None

    def fit(markers):
        return horn_absolute_orientation(world[markers].reshape(-1, 3), camera[markers].reshape(-1, 3),
                                         weights=(1.0 / sigma[markers] ** 2).reshape(-1)).T_a_b

    def marker_rms(T, markers):
        return [float(np.sqrt(np.mean(np.sum(((world[k] - T[:3, 3]) @ T[:3, :3] - camera[k]) ** 2, axis=1))))
                for k in markers]

    T = fit(markers)
    while len(markers) > 2:
        rms = marker_rms(T, markers)
        worst = int(np.argmax(rms))
        if rms[worst] < params.marker_gate_m:
            break
        rest = markers[:worst] + markers[worst + 1:]
        T_rest = fit(rest)
        loo = marker_rms(T_rest, markers)
        if loo[worst] <= max(params.marker_gate_m, params.marker_gate_factor * float(np.median(np.delete(loo, worst)))):
            break
        markers, T = rest, T_rest
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    R, t = T[:3, :3].T, -T[:3, :3].T @ T[:3, 3]
    X_world, uv = world[markers].reshape(-1, 3), pixels[markers].reshape(-1, 2)
    z_obs, sigma_z = camera[markers][..., 2].reshape(-1), sigma[markers].reshape(-1)
    sigma_px = params.pixel_sigma_px
    for _ in range(2):
        x, y, z = (X_world @ R.T + t).T
        a, b = x / z, y / z
        zeros, ones = np.zeros(len(z)), np.ones(len(z))
        J = np.concatenate([
            np.column_stack([-fx * a * b, fx * (1 + a * a), -fx * b, fx / z, zeros, -fx * a / z]) / sigma_px,
            np.column_stack([-fy * (1 + b * b), fy * a * b, fy * a, zeros, fy / z, -fy * b / z]) / sigma_px,
            np.column_stack([y, -x, zeros, zeros, zeros, ones]) / sigma_z[:, None],
        ])
        r = np.concatenate([(fx * a + cx - uv[:, 0]) / sigma_px, (fy * b + cy - uv[:, 1]) / sigma_px,
                            (z - z_obs) / sigma_z])
        delta = -np.linalg.solve(J.T @ J, J.T @ r)
        dR = cv2.Rodrigues(delta[:3])[0]
        R, t = dR @ R, dR @ t + delta[3:]
    errors = []
    for k in markers:
        X = world[k] @ R.T + t
        errors.append(float(np.sqrt(np.mean(np.sum((X[:, :2] / X[:, 2:] * (fx, fy) + (cx, cy) - pixels[k]) ** 2,
                                                    axis=1)))))
    return R, t, markers, float(np.sqrt(np.mean(np.square(errors))))


def measure_speed(resolution=(1920, 1080), n: int = 120, *, head: str = "sway", image_noise_std: float = 2.0,
                  params: LocalizerParams = LocalizerParams()) -> dict:
    """Median / p95 of the localisation step and of a full-frame ``detectMarkers``, interleaved frame by frame;
    the step by stage, and the naive pose stage on the same inputs."""
    workspace = load_workspace(default_workspace_path())
    intrinsics, times, frames = _frames(resolution, n, head=head, image_noise_std=image_noise_std)
    baseline = make_aruco_detector(workspace.dictionary)
    localizer = HeadsetLocalizer(workspace, intrinsics, params)
    base_s, ours_s, base_cpu, ours_cpu = [], [], [], []
    stage_s = {"detect": [], "depth": [], "pose": [], "naive pose": []}
    found_base = found_both = poses = full_frames = 0
    with _stage_timer(localizer) as (spent, depth):
        for t, frame in zip(times, frames):
            t0, c0 = time.perf_counter(), time.process_time()
            _, ids, _ = baseline.detectMarkers(frame.bgr)
            base_s.append(time.perf_counter() - t0)
            base_cpu.append(time.process_time() - c0)
            spent["detect"] = spent["depth"] = 0.0
            depth.clear()
            t0, c0, thread0 = time.perf_counter(), time.process_time(), time.thread_time()
            result = localizer.update(frame.bgr, frame.depth_m, float(t))
            thread_s = time.thread_time() - thread0
            ours_s.append(time.perf_counter() - t0)
            ours_cpu.append(time.process_time() - c0)
            stage_s["detect"].append(spent["detect"])
            stage_s["depth"].append(spent["depth"])
            stage_s["pose"].append(thread_s - spent["detect"] - spent["depth"])
            if result and depth:
                thread0 = time.thread_time()
                if _naive_pose(localizer.marker_map, intrinsics.K, result.detections.ids, depth, params) is not None:
                    stage_s["naive pose"].append(time.thread_time() - thread0)
            base_ids = set() if ids is None else set(ids.reshape(-1).tolist())
            found_base += len(base_ids)
            found_both += len(base_ids & set(result.detections.ids.tolist()))
            poses += bool(result)
            full_frames += result.detections.full_frame
    ours, base = _timing("localisation step (ours)", ours_s), _timing("full-frame detectMarkers", base_s)
    # CPU time of this process too: on a shared machine wall-clock medians move with other people's load.
    ours_c, base_c = _timing("ours (CPU)", ours_cpu), _timing("baseline (CPU)", base_cpu)
    return {
        "resolution": f"{resolution[0]}x{resolution[1]}", "head": head, "image_noise_std": image_noise_std,
        "frames": n, "ours": ours.as_dict(), "baseline": base.as_dict(),
        "ratio_median": ours.median_ms / base.median_ms, "ours_mean_ms": float(np.mean(ours_s) * 1e3),
        "ratio_median_cpu": ours_c.median_ms / base_c.median_ms,
        "recall_vs_full_frame": found_both / max(found_base, 1), "markers_full_frame": found_base,
        "poses": poses, "full_frame_scans": full_frames, "cv2_threads": cv2.getNumThreads(),
        "stages_thread_cpu": {name: _timing(name, seconds).as_dict() for name, seconds in stage_s.items() if seconds},
    }


def _errors(localizer, times, frames):
    translation, rotation, methods, used = [], [], {}, []
    for t, frame in zip(times, frames):
        result = localizer.update(frame.bgr, frame.depth_m, float(t))
        if not result:
            continue
        T, truth = result.T_world_camera, frame.T_world_camera
        translation.append(np.linalg.norm(T[:3, 3] - truth[:3, 3]) * 1000)
        rotation.append(np.degrees(rotation_angle_between(T[:3, :3], truth[:3, :3])))
        methods[result.method] = methods.get(result.method, 0) + 1
        used.append(len(result.markers_used))
    if not translation:
        return {"poses": 0}
    return {
        "poses": len(translation),
        "translation_mm": {"median": float(np.median(translation)), "p95": float(np.percentile(translation, 95))},
        "rotation_deg": {"median": float(np.median(rotation)), "p95": float(np.percentile(rotation, 95))},
        "markers_used": float(np.mean(used)),
        "methods": methods,
    }


def _subset(marker_map: MarkerMap, ids) -> MarkerMap:
    keep = np.isin(marker_map.ids, ids)
    return MarkerMap(marker_map.ids[keep], marker_map.corners_world_m[keep], marker_map.dictionary)


def measure_localization_accuracy(n: int = 100, resolution=(1920, 1080)) -> dict:
    """Pose errors of Horn, fused and PnP against the simulator's ground truth; prints the table."""
    workspace = load_workspace(default_workspace_path())
    full = MarkerMap.from_workspace(workspace)
    maps = {"all map markers": full, "#3 #5 #8 #10": _subset(full, THESIS_FOUR), "#3 #10": _subset(full, (3, 10)),
            "#9 only": _subset(full, (9,))}
    rendered = {
        "as rendered": _frames(resolution, n, seed=1),
        "blurred 1 px, noise 6": _frames(resolution, n, blur_sigma_px=1.0, image_noise_std=6.0, seed=2),
    }
    conditions = {name: (frames, None) for name, frames in rendered.items()}
    conditions["focal length 0.5 % off"] = (rendered["as rendered"], 1.005)
    results = {}
    print(f"{'condition':<24}{'markers':<16}{'method':<7}{'poses':>6}{'t median':>10}{'t p95':>8}"
          f"{'R median':>10}{'R p95':>8}{'used':>6}")
    for condition, ((intrinsics, times, frames), focal_factor) in conditions.items():
        if focal_factor is not None:
            K = intrinsics.K.copy()
            K[0, 0] *= focal_factor
            K[1, 1] *= focal_factor
            intrinsics = CameraIntrinsics(intrinsics.width, intrinsics.height, K, intrinsics.D)
        for map_name, marker_map in maps.items():
            for method in METHODS:
                row = _errors(HeadsetLocalizer(marker_map, intrinsics, LocalizerParams(method=method)), times, frames)
                results[f"{condition} | {map_name} | {method}"] = row
                if row["poses"]:
                    print(f"{condition:<24}{map_name:<16}{method:<7}{row['poses']:>6}"
                          f"{row['translation_mm']['median']:>8.2f}mm{row['translation_mm']['p95']:>6.1f}mm"
                          f"{row['rotation_deg']['median']:>9.3f}°{row['rotation_deg']['p95']:>7.3f}°"
                          f"{row['markers_used']:>6.1f}")
                else:
                    print(f"{condition:<24}{map_name:<16}{method:<7}{0:>6}")
    return results


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--speed", action="store_true", help="only the speed part")
    parser.add_argument("--accuracy", action="store_true", help="only the accuracy part")
    parser.add_argument("--frames", type=int, default=None, help="frames per sequence")
    parser.add_argument("--threads", type=int, default=None, help="cv2.setNumThreads for both (default: OpenCV's)")
    parser.add_argument("--method", choices=("fused", "horn", "pnp"), default="fused",
                        help="the step's pose method for the speed part (pnp: no depth stage at all)")
    parser.add_argument("--no-last-seen-search", action="store_true",
                        help="tracking does not search a lost marker where it was last seen (TrackingParams)")
    parser.add_argument("--depth-grid", type=int, default=MarkerDepthParams().grid,
                        help="depth samples per marker side for the speed part (default %(default)s)")
    args = parser.parse_args(argv)
    if args.threads is not None:
        cv2.setNumThreads(args.threads)
    results = {"opencv": cv2.__version__, "method": args.method, "depth_grid": args.depth_grid}
    params = LocalizerParams(method=args.method, depth=MarkerDepthParams(grid=args.depth_grid),
                             tracking=TrackingParams(search_last_seen=not args.no_last_seen_search))
    if not args.accuracy:
        speed = []
        for resolution, head, noise in (((1280, 720), "sway", 2.0), ((1920, 1080), "sway", 2.0),
                                        ((1920, 1080), "look-around", 2.0), ((1920, 1080), "fast look-around", 2.0),
                                        ((1920, 1080), "sway", 6.0)):
            row = measure_speed(resolution, args.frames or 120, head=head, image_noise_std=noise, params=params)
            speed.append(row)
            print(f"{row['resolution']} {head}, image noise {noise:g}: ours median {row['ours']['median_ms']:.2f} ms "
                  f"p95 {row['ours']['p95_ms']:.2f} ms mean {row['ours_mean_ms']:.2f} ms | full-frame detectMarkers "
                  f"median {row['baseline']['median_ms']:.2f} ms p95 {row['baseline']['p95_ms']:.2f} ms | ratio "
                  f"{row['ratio_median']:.3f} (CPU {row['ratio_median_cpu']:.3f}) | recall "
                  f"{row['recall_vs_full_frame']:.4f} of {row['markers_full_frame']} | poses {row['poses']}/"
                  f"{row['frames']} | full-frame scans {row['full_frame_scans']} | cv2 threads {row['cv2_threads']}")
            stages = row["stages_thread_cpu"]
            naive = stages.get("naive pose", {}).get("median_ms", float("nan"))
            print(f"  by stage (thread CPU medians): detection {stages['detect']['median_ms']:.3f} ms | marker depth "
                  f"{stages['depth']['median_ms']:.3f} ms | pose and the rest {stages['pose']['median_ms']:.3f} ms "
                  f"(p95 {stages['pose']['p95_ms']:.3f}) | naive per-marker pose {naive:.3f} ms, "
                  f"{naive / stages['pose']['median_ms']:.1f}x ours")
        results["speed"] = speed
    if not args.speed:
        results["accuracy"] = measure_localization_accuracy(args.frames or 100)
    return json.loads(json.dumps(results))


if __name__ == "__main__":
    main()
