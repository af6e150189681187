"""Turn a :class:`~pupil_plugin.simulator.scenarios.Scenario` into a Pupil recording with ground truth.

Order of work: the whole eye side is computed first as arrays (head poses at the eye samples, the gaze trace,
lid closure, detector outputs — cheap and vectorised); then time runs forward world frame by world frame: every
eye frame before the next world frame is rendered and written with its ``pupil.0.2d``, ``pupil.0.3d`` and
``gaze.3d.0.`` datums, then the world frame is rendered (colour + aligned depth) and written. Datums are built
per chunk of eye frames, so a 30-minute run never holds its whole ``pupil.pldata`` in memory.

The folder holds what Pupil Capture writes (``info.player.json``, ``world.mp4`` + ``world_timestamps.npy`` +
``world.intrinsics``, ``eye0.mp4`` + timestamps + intrinsics, ``pupil.pldata``, ``gaze.pldata``,
``notify.pldata``), the project's depth stream (``depth.pldata``, :mod:`pupil_plugin.recording.depth`) and
``ground_truth.msgpack`` (:mod:`.ground_truth`). ``docs/simulator.md`` describes every file.
"""

from __future__ import annotations

import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pupil_plugin.recording.writer import RecordingWriter
from pupil_plugin.simulator.blinks import closure_at
from pupil_plugin.simulator.eye_camera import EyeCamera
from pupil_plugin.simulator.gaze import gaze_datums, gaze_trace, observe_pupil, pupil_datums
from pupil_plugin.simulator.ground_truth import write_ground_truth
from pupil_plugin.simulator.render_world import WorldRenderer
from pupil_plugin.simulator.scenarios import Scenario
from pupil_plugin.simulator.world_camera import d435

__all__ = ["SimulationResult", "frame_times", "record_scenario", "SIMULATED_START_UNIX_S"]

#: Unix time given to every simulated recording's start, so the output is byte-for-byte reproducible.
SIMULATED_START_UNIX_S = 1_700_000_000.0
_SOFTWARE_VERSION = "3.6.0"
_CHUNK_S = 2.0
_UUID_NAMESPACE = uuid.UUID("6f0b3c2e-9a57-4d8e-9f2a-1c2d3e4f5a6b")


@dataclass(frozen=True)
class SimulationResult:
    """What was written and how long each part took (wall-clock seconds, this process)."""

    rec_dir: Path
    scenario: str
    duration_s: float
    eye_frames: int
    world_frames: int
    elapsed_s: float
    timings_s: dict = field(default_factory=dict)

    @property
    def realtime_factor(self) -> float:
        """Recording seconds generated per wall-clock second (≥ 1 is faster than real time)."""
        return self.duration_s / self.elapsed_s if self.elapsed_s > 0 else float("inf")


def frame_times(t_start_s: float, duration_s: float, fps: float, *, rng: np.random.Generator,
                offset_s: float = 0.0, jitter_frames: float = 0.02) -> np.ndarray:
    """Strictly increasing frame timestamps at ``fps`` over ``[t_start_s, t_start_s + duration_s)``.

    Each frame is displaced by a Gaussian ``jitter_frames`` of a frame period (clipped to ±0.2 periods),
    as cameras timestamped by the host are.
    """
    if not (np.isfinite(fps) and fps > 0):
        raise ValueError(f"fps must be > 0, got {fps!r}")
    count = int(np.floor((duration_s - offset_s) * fps))
    k = np.arange(max(count, 0), dtype=np.float64)
    jitter = np.clip(rng.normal(0.0, jitter_frames, len(k)), -0.2, 0.2)
    return t_start_s + offset_s + (k + jitter) / fps


class _Clock:
    """Adds up wall-clock time per stage."""

    def __init__(self):
        self.totals: dict[str, float] = {}

    def add(self, stage: str, since: float) -> float:
        now = time.perf_counter()
        self.totals[stage] = self.totals.get(stage, 0.0) + now - since
        return now


def record_scenario(scenario: Scenario, out_dir, *, progress=None) -> SimulationResult:
    """Generate ``scenario`` into the new recording folder ``out_dir`` (must not exist or be empty).

    Parameters
    ----------
    scenario : Scenario
    out_dir : path
    progress : callable(done_s: float, total_s: float), optional
        Called as simulated time advances (once per world frame).
    """
    if not isinstance(scenario, Scenario):
        raise ValueError(f"scenario must be a Scenario, got {type(scenario).__name__}")
    started = time.perf_counter()
    clock = _Clock()
    tick = started
    s = scenario
    gaze_seed, pupil_seed, render_seed, time_seed = np.random.SeedSequence(s.seed, spawn_key=(7,)).spawn(4)
    time_rng = np.random.default_rng(time_seed)

    eye_t = frame_times(s.t_start_s, s.duration_s, s.eye_fps, rng=time_rng)
    world_t = frame_times(s.t_start_s, s.duration_s, s.world_fps, rng=time_rng, offset_s=0.004)
    camera = d435(color_size=s.world_size)
    intrinsics = camera.color
    eye_camera = EyeCamera(s.eye_id, resolution=s.eye_resolution, seed=s.seed)

    T_eye = s.head.T_world_camera(eye_t)
    T_world = s.head.T_world_camera(world_t)
    trace = gaze_trace(eye_t, T_eye, s.fixations, eye_center_camera_m=eye_camera.eye_center_camera_m,
                       noise=s.gaze_noise, rng=np.random.default_rng(gaze_seed))
    closure = closure_at(eye_t, s.blinks)
    observations = observe_pupil(eye_camera, trace, closure, noise=s.gaze_noise, rng=np.random.default_rng(pupil_seed))
    tick = clock.add("eye_model", tick)

    renderer = WorldRenderer(s.scene, intrinsics, depth=camera.depth, rng=np.random.default_rng(render_seed))
    noise_offset = int(np.random.default_rng(render_seed).integers(0, 1 << 16))
    rec_dir = Path(out_dir)
    writer = RecordingWriter(rec_dir, start_time_system_s=SIMULATED_START_UNIX_S, start_time_synced_s=s.t_start_s,
                             software_version=_SOFTWARE_VERSION, recording_name=f"simulated {s.name}",
                             system_info="gaze-robot simulator",
                             recording_uuid=str(uuid.uuid5(_UUID_NAMESPACE, f"{s.name}:{s.seed}:{s.duration_s}")))
    eye_name = f"eye{s.eye_id}"
    marker_rows = []
    with writer:
        writer.add_video("world", frame_size=intrinsics.size, fps=s.world_fps, intrinsics=intrinsics)
        writer.add_video(eye_name, frame_size=(s.eye_resolution, s.eye_resolution), fps=s.eye_fps,
                         intrinsics=eye_camera.intrinsics)
        if s.record_depth:
            writer.add_depth(frame_size=intrinsics.size)
        notifications = sorted([{"subject": "gazerobot.simulation", "scenario": s.name, "seed": s.seed,
                                 "timestamp": s.t_start_s, "record": True}, *s.cues],
                               key=lambda n: n["timestamp"])
        next_note = 0
        eye_done = 0
        chunk = max(1, int(_CHUNK_S * s.eye_fps))
        pending: list[tuple[dict, dict, dict]] = []

        def write_eye_until(t_limit: float, tick: float) -> float:
            nonlocal eye_done, pending, next_note
            while eye_done < len(eye_t) and eye_t[eye_done] < t_limit:
                while next_note < len(notifications) and notifications[next_note]["timestamp"] <= eye_t[eye_done]:
                    writer.notify(notifications[next_note])
                    next_note += 1
                if not pending:
                    stop = min(eye_done + chunk, len(eye_t))
                    part = observations.take(slice(eye_done, stop))
                    d2, d3 = pupil_datums(eye_camera, part, eye_t[eye_done:stop])
                    pending = list(zip(d2, d3, gaze_datums(eye_camera, d3, intrinsics)))
                    pending.reverse()
                    tick = clock.add("datums", tick)
                frame = eye_camera.render(observations.projection, closure, eye_done,
                                          noise_index=noise_offset + eye_done)
                tick = clock.add("render_eye", tick)
                writer.write_frame(eye_name, frame, float(eye_t[eye_done]))
                d2, d3, g = pending.pop()
                writer.append("pupil", d2)
                writer.append("pupil", d3)
                writer.append("gaze", g)
                tick = clock.add("write_eye", tick)
                eye_done += 1
            return tick

        for j, t_world in enumerate(world_t):
            tick = write_eye_until(t_world, tick)
            rendered = renderer.render(T_world[j])
            tick = clock.add("render_world", tick)
            writer.write_frame("world", rendered.bgr, float(t_world))
            tick = clock.add("write_world", tick)
            if s.record_depth:
                # Lossless and ~4x cheaper to encode: the aligned depth is the coarse grid upsampled.
                writer.write_depth_m_coarse(rendered.depth_coarse_m, float(t_world))
                tick = clock.add("write_depth", tick)
            for marker_id, corners in zip(rendered.markers.ids, rendered.markers.corners_px):
                marker_rows.append((j, int(marker_id), corners))
            if progress is not None:
                progress(float(t_world - s.t_start_s), s.duration_s)
        tick = write_eye_until(np.inf, tick)
        for note in notifications[next_note:]:
            writer.notify(note)
        writer.close(end_time_synced_s=s.t_end_s)
        tick = clock.add("write_eye", tick)

    truth = _ground_truth(s, eye_camera, trace, observations, closure, world_t, T_world, T_eye, marker_rows)
    write_ground_truth(rec_dir, truth)
    clock.add("ground_truth", tick)
    if progress is not None:
        progress(s.duration_s, s.duration_s)
    return SimulationResult(rec_dir, s.name, s.duration_s, len(eye_t), len(world_t), time.perf_counter() - started,
                            dict(clock.totals))


def _ground_truth(s: Scenario, eye_camera: EyeCamera, trace, observations, closure, world_t, T_world, T_eye,
                  marker_rows) -> dict:
    fixations = s.fixations
    index = trace.fixation_index
    valid = index >= 0
    safe = np.where(valid, index, 0)
    targets = np.array([f.target_world_m for f in fixations])[safe]
    normals = np.array([f.target_normal_world for f in fixations])[safe]
    targets[~valid] = np.nan
    normals[~valid] = np.nan
    frame_index = np.array([r[0] for r in marker_rows], dtype=np.int64)
    return {
        "scenario": s.summary(),
        "world": {
            "t_pupil_s": np.asarray(world_t, dtype=np.float64),
            "T_world_camera": np.asarray(T_world, dtype=np.float64),
            "intrinsics": d435(color_size=s.world_size).color.to_pupil(),
            "markers": {
                "frame_index": frame_index,
                "id": np.array([r[1] for r in marker_rows], dtype=np.int64),
                "corners_px": np.array([r[2] for r in marker_rows], dtype=np.float64).reshape(-1, 4, 2),
            },
        },
        "eye": {
            "eye_id": s.eye_id,
            "t_pupil_s": trace.t_pupil_s,
            "closure": np.asarray(closure, dtype=np.float64),
            "pupil_visible_fraction": observations.visible_fraction,
            "pupil_center_px": observations.projection.pupil_center_px,
            "T_camera_eyecam": eye_camera.T_camera_eyecam,
            "eye_center_camera_m": eye_camera.eye_center_camera_m,
            "upside_down": eye_camera.upside_down,
        },
        "gaze": {
            "t_pupil_s": trace.t_pupil_s,
            "T_world_camera": np.asarray(T_eye, dtype=np.float64),
            "true_normal_camera": trace.true_normal_camera,
            "reported_normal_camera": trace.reported_normal_camera,
            "angular_error_rad": trace.angular_error_rad,
            "fixation_index": index,
            "in_saccade": trace.in_saccade,
            "target_point_world_m": targets,
            "target_normal_world": normals,
        },
        "fixations": [
            {"t_start_s": f.t_start_s, "t_end_s": f.t_end_s, "target_id": f.target_id,
             "target_world_m": f.target_world_m.tolist(), "target_normal_world": f.target_normal_world.tolist(),
             "calibration": f.calibration}
            for f in fixations
        ],
        "blinks": [b.to_dict() for b in s.blinks],
        # Only what should move the robot is a command; cued calibration blinks have no goal.
        "commands": [c.to_dict() for c in s.commands if c.expected_goal is not None],
        "cued_blinks": [c.to_dict() for c in s.commands if c.expected_goal is None],
        "cues": list(s.cues),
        "group_poses": {name: np.asarray(T) for name, T in s.scene.group_poses.items()},
    }
