"""Marker tracking: ``TrackingMarkerDetector.detect`` as ``HeadsetLocalizer.update`` calls it, against a per-marker
loop doing the same tracking step and against one full-frame ``ArucoDetector.detectMarkers``.

Run ``python -m benchmarks.bench_marker_tracking`` (a minute or two); ``--frames N`` (default 120), ``--head
sway|look``, ``--noise STD`` (image noise, grey levels, default 2), ``--resolution WxH`` (default 1920x1080).

The frames are bench_localization's: a simulated head swaying 2 m from the thesis table (or turning between its
corners), rendered before anything is timed. Measured in the same run, one pass each over the same frames:

- ours: the detector's ``detect`` inside ``HeadsetLocalizer.update``, timed there, with the markers the
  localiser expects (the map projected with its predicted pose);
- naive: on the frames ours tracked, the same expected markers tracked one at a time with the public
  ``refine_corners`` and ``verify_markers`` — the per-marker loop a first implementation would write, and only
  the tracking step (no regions, no discovery, no memory), so it does less than ours;
- full frame: ``detectMarkers`` on the whole colour image, what tracking replaces.

Printed: median and p95 of each, the ratios of the medians, and in how many frames the per-marker loop confirmed
exactly the expected markers ours found, and none that ours missed (ours also re-detects lost markers in
regions; the loop's corners differ slightly: each marker's profiles are sampled at its own steps, not at the
longest search of the frame).
"""

from __future__ import annotations

import argparse
import json
import time

import cv2
import numpy as np

from benchmarks.bench_localization import _frames
from benchmarks.timing import Timing, add_scene_arguments, scene_from_arguments
from pupil_plugin.core.localization import HeadsetLocalizer, LocalizerParams
from pupil_plugin.core.markers import make_aruco_detector, refine_corners, verify_markers
from pupil_plugin.core.workspace import default_workspace_path, load_workspace


def _track_one_by_one(image, ids, corners, codes: np.ndarray, track_search_px: float) -> set[int]:
    """Ids of the expected markers confirmed by the tracking step, one marker per call."""
    cells = codes.shape[1]
    confirmed = set()
    for marker_id, quad in zip(np.asarray(ids).tolist(), np.asarray(corners, dtype=np.float64)):
        if not np.all(np.isfinite(quad)):
            continue
        cell_px = np.linalg.norm(quad - np.roll(quad, -1, axis=0), axis=1).min() / cells
        refined, ok = refine_corners(image, quad[None], search_px=float(np.clip(0.9 * cell_px, 1.5, track_search_px)))
        if ok[0] and np.linalg.norm(refined[0] - quad, axis=1).max() > 1.0:
            refined, ok = refine_corners(image, refined)
        if ok[0] and verify_markers(image, [marker_id], refined, codes)[0]:
            confirmed.add(marker_id)
    return confirmed


def measure(resolution=(1920, 1080), n: int = 120, *, head: str = "sway", image_noise_std: float = 2.0) -> dict:
    """Median / p95 of ours, the per-marker loop and a full-frame detection over the same frames."""
    workspace = load_workspace(default_workspace_path())
    intrinsics, times, frames = _frames(resolution, n, head=head, image_noise_std=image_noise_std)
    params = LocalizerParams()
    localizer = HeadsetLocalizer(workspace, intrinsics, params)
    detector = localizer.detector
    calls = []  # (seconds, image, expected ids, expected corners, detections) of the detector's calls
    detect = detector.detect

    def timed_detect(image, expected_ids=None, expected_corners_px=None):
        t0 = time.perf_counter()
        detections = detect(image, expected_ids, expected_corners_px)
        calls.append((time.perf_counter() - t0, image, expected_ids, expected_corners_px, detections))
        return detections

    detector.detect = timed_detect
    for t, frame in zip(times, frames):
        localizer.update(frame.bgr, frame.depth_m, float(t))
    # The baselines in passes of their own: each finds the frames as cold as ours did, and neither pushes the other
    # out of the caches ours runs in.
    naive_s, equal, subset = [], 0, 0
    tracked = [call for call in calls if not call[4].full_frame and call[2] is not None and len(call[2])]
    for _, image, expected_ids, expected_corners, detections in tracked:
        t0 = time.perf_counter()
        confirmed = _track_one_by_one(image, expected_ids, expected_corners, detector.codes,
                                      params.tracking.track_search_px)
        naive_s.append(time.perf_counter() - t0)
        found = set(detections.ids.tolist()) & set(np.asarray(expected_ids).tolist())
        equal += confirmed == found
        subset += confirmed <= found
    full_frame = make_aruco_detector(workspace.dictionary)
    full_s = []
    for frame in frames:
        t0 = time.perf_counter()
        full_frame.detectMarkers(frame.bgr)
        full_s.append(time.perf_counter() - t0)
    ours = Timing.from_seconds("detect in HeadsetLocalizer.update (ours)", [call[0] for call in calls])
    naive = Timing.from_seconds("per-marker tracking loop", naive_s)
    full = Timing.from_seconds("full-frame detectMarkers", full_s)
    return {
        "resolution": f"{resolution[0]}x{resolution[1]}", "head": head, "image_noise_std": image_noise_std,
        "frames": n, "tracked_frames": len(tracked), "ours": ours.as_dict(), "naive": naive.as_dict(),
        "full_frame": full.as_dict(), "naive_over_ours": naive.median_ms / ours.median_ms,
        "full_frame_over_ours": full.median_ms / ours.median_ms,
        "naive_confirmed": {"frames": len(tracked), "same_as_ours": equal, "all_found_by_ours": subset},
        "cv2_threads": cv2.getNumThreads(),
    }


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_scene_arguments(parser, noise_default=2.0)
    args = parser.parse_args(argv)
    resolution, scene = scene_from_arguments(args)
    row = measure(resolution, args.frames, **scene)
    print(f"{row['resolution']} {row['head']}, image noise {row['image_noise_std']:g}, {row['frames']} frames "
          f"({row['tracked_frames']} tracked, the others scanned in full):")
    for key in ("ours", "naive", "full_frame"):
        timing = row[key]
        print(f"  {timing['name']:<42} median {timing['median_ms']:7.3f} ms   p95 {timing['p95_ms']:7.3f} ms")
    confirmed = row["naive_confirmed"]
    print(f"  per-marker loop / ours {row['naive_over_ours']:.2f}x, full frame / ours {row['full_frame_over_ours']:.2f}x "
          f"(medians); of {confirmed['frames']} tracked frames, the per-marker loop confirmed exactly the expected "
          f"markers ours found in {confirmed['same_as_ours']}, none that ours missed in {confirmed['all_found_by_ours']}")
    return json.loads(json.dumps(row))


if __name__ == "__main__":
    main()
