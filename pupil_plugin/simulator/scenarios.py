"""Scenarios: who looks where, when they blink, what each command should make the robot do.

A scenario is data: a scene, a head path, the fixations (target points with ground truth), the blinks
(commanded and natural), the commands with the goal each should produce, the cue notifications (the thesis's
beeps), the gaze-noise model and the sensor rates. :mod:`pupil_plugin.simulator.record` turns it into a
recording. Every random choice comes from ``SeedSequence(seed)``, so a seed gives the same scenario.

The scenarios (thesis chapters in brackets):

``gaze-intersection`` (§5.1, §6.1)
    A beep every 5 s; at each the user turns to the next of three locations (the scene's §6.1 locations: the
    slanted board, the table at marker #7, the side wall), fixates it and double blinks. Expected goal: the
    surface point 0.15 m out along its normal, tool z into the surface, Eq. 5.2–5.4 orientation.
``marker-selection`` (§5.2, Figure 30)
    Each selectable static marker is fixated and selected with a double blink, 5 rounds over the 14 table
    markers = 70 attempts; every round is a new Pupil calibration (a new constant gaze bias). Expected goal:
    the marker's predefined goal.
``pick-and-place`` (§6.2)
    About 60 s: look around, select the box (its group goal where the box stands), watch the joystick
    manipulation, then select marker #7 (goal (0, −0.6, 0.2), tool z down). Rendered at 1280×720.
``blink-calibration`` (§4.3)
    The thesis's blink-detector tuning experiment: a beep every 5 s, the user changes focus to another table marker
    and blinks once (10 cues), then twice (10 cues), 0.6–2 s after the beep. The cues carry ``action`` "blink" /
    "double_blink", which ``gaze-robot calibrate-blinks`` reads; no goal is expected.
``natural-blinking``
    30 minutes of looking around the workspace with natural blinks only — no command at all, so every double
    blink a detector reports is a false positive. The world camera runs at 1 FPS without depth (the eye data is
    the point).

Natural blinks (15–20 per minute, with close pairs) run through every scenario, kept 0.8 s away from the
commanded ones. Times are Pupil time; the recording starts at ``t_start_s``.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pupil_plugin.simulator.blinks import (
    Blink,
    check_blinks,
    commanded_double_blink,
    commanded_single_blink,
    merge_schedules,
    natural_blinks,
)
from pupil_plugin.simulator.gaze import Fixation, GazeNoise
from pupil_plugin.simulator.ground_truth import ExpectedGoal, group_goal, marker_goal, surface_goal
from pupil_plugin.simulator.head_motion import (
    EYE_CENTER_CAMERA_M,
    TABLE_CENTER_M,
    LookAroundHead,
    SwayingHead,
    default_head_pose,
)
from pupil_plugin.simulator.scene import Scene, default_scene_path, load_scene

__all__ = [
    "SCENARIOS",
    "CUE_SUBJECT",
    "Command",
    "Scenario",
    "build_scenario",
    "default_gaze_noise",
]

SCENARIOS = ("gaze-intersection", "marker-selection", "pick-and-place", "natural-blinking", "blink-calibration")
CUE_SUBJECT = "gazerobot.cue"
DOUBLE_BLINK = "double_blink"
SINGLE_BLINK = "blink"
_T_START_S = 100.0  # Pupil time of the first sample: Pupil's epoch is arbitrary
_LEAD_IN_S = 2.0
_REACTION_S = 0.25  # cue → saccade onset
_EYE_ID = 0


@dataclass(frozen=True)
class Command:
    """A commanded eye action and what it should produce.

    Attributes
    ----------
    t_cue_s : float
        When the cue (beep) told the user to look at the target.
    action : str
        ``"double_blink"`` or ``"blink"`` (the cue actions ``calibrate-blinks`` reads).
    target_id : str
        ``"marker:7"``, ``"group:box"``, or a scene location's name for gaze intersection.
    blinks : tuple of Blink
        The commanded blinks (their closures are the ground truth of the command's timing).
    expected_goal : ExpectedGoal or None
        None for a blink that only calibrates (``blink-calibration``).
    fixation_index : int
        The fixation during which the command is given.
    """

    t_cue_s: float
    action: str
    target_id: str
    blinks: tuple[Blink, ...]
    expected_goal: ExpectedGoal | None
    fixation_index: int

    @property
    def t_command_s(self) -> float:
        """The instant the command is complete: the last blink's closure has ended (half-open)."""
        return self.blinks[-1].t_half_open_s

    def to_dict(self) -> dict:
        return {
            "t_cue_s": self.t_cue_s,
            "action": self.action,
            "target_id": self.target_id,
            "t_command_s": self.t_command_s,
            "blink_group": self.blinks[0].group,
            "blinks": [b.to_dict() for b in self.blinks],
            "expected_goal": None if self.expected_goal is None else self.expected_goal.to_dict(),
            "fixation_index": self.fixation_index,
        }


@dataclass(frozen=True)
class Scenario:
    """Everything a recording is generated from (see the module docstring)."""

    name: str
    seed: int
    t_start_s: float
    duration_s: float
    scene: Scene
    head: object  #: has ``T_world_camera(t_s) -> (N, 4, 4)``
    fixations: tuple[Fixation, ...]
    blinks: tuple[Blink, ...]
    commands: tuple[Command, ...]
    cues: tuple[dict, ...]
    gaze_noise: GazeNoise
    eye_id: int = _EYE_ID
    eye_fps: float = 120.0
    eye_resolution: int = 192
    world_fps: float = 30.0
    world_size: tuple[int, int] = (1280, 720)
    record_depth: bool = True
    scene_path: str = ""
    params: dict = field(default_factory=dict)

    @property
    def t_end_s(self) -> float:
        return self.t_start_s + self.duration_s

    def summary(self) -> dict:
        """The parameters that define the scenario (for the ground truth and ``info``)."""
        return {
            "name": self.name, "seed": self.seed, "t_start_s": self.t_start_s, "duration_s": self.duration_s,
            "eye_id": self.eye_id, "eye_fps": self.eye_fps, "eye_resolution": self.eye_resolution,
            "world_fps": self.world_fps, "world_size": list(self.world_size), "record_depth": self.record_depth,
            "scene_path": self.scene_path, "gaze_noise": dataclasses.asdict(self.gaze_noise),
            "counts": {"fixations": len(self.fixations), "blinks": len(self.blinks), "commands": len(self.commands)},
            **self.params,
        }


# --- building blocks ----------------------------------------------------------------------------------


def _scene_with(path, wanted: set[str]) -> Scene:
    """The scene file with the ``wanted`` surfaces and groups switched on (whether or not they are by default)."""
    plain = load_scene(path)
    present = {s.name for s in plain.surfaces} | set(plain.group_poses)
    missing = sorted(wanted - present)
    if not missing:
        return plain
    try:
        return load_scene(path, include=missing)
    except ValueError as exc:
        raise ValueError(f"scene {path} lacks {', '.join(missing)}, which this scenario needs ({exc})") from exc


class _Timeline:
    """Collects fixations, commands and cues in time order, with ground truth from the scene."""

    def __init__(self, scenario_name: str, scene: Scene, head, t_start_s: float, rng: np.random.Generator):
        self.name = scenario_name
        self.scene = scene
        self.head = head
        self.t = t_start_s
        self.rng = rng
        self.fixations: list[Fixation] = []
        self.commands: list[Command] = []
        self.cues: list[dict] = []
        self.commanded_blinks: list[Blink] = []

    def _eye_world(self, t_s: float) -> np.ndarray:
        T = self.head.T_world_camera(np.array([t_s]))[0]
        return T[:3, :3] @ EYE_CENTER_CAMERA_M[_EYE_ID] + T[:3, 3]

    def fixate(self, duration_s: float, point_world_m, target_id: str, *, calibration: int = 0) -> int:
        """Look at ``point_world_m`` for ``duration_s`` from now; the surface normal is found by ray casting."""
        t0, t1 = self.t, self.t + duration_s
        eye = self._eye_world(0.5 * (t0 + t1))
        point = np.asarray(point_world_m, dtype=np.float64)
        hits = self.scene.raycast(eye, point - eye)
        normal = hits.normal_world[0] if hits.hit[0] else np.full(3, np.nan)
        self.fixations.append(Fixation(t0, t1, point, target_id, normal, calibration))
        self.t = t1
        return len(self.fixations) - 1

    def look_around(self, duration_s: float, *, calibration: int = 0, spread_deg=(22.0, 14.0)) -> None:
        """Free viewing: fixations of log-normal length (median 0.8 s) on scene points near the head's view."""
        t_end = self.t + duration_s
        while self.t < t_end - 1e-9:
            length = float(np.clip(self.rng.lognormal(np.log(0.8), 0.6), 0.25, 4.0))
            if t_end - (self.t + length) < 0.25:  # no sliver of a fixation at the end
                length = t_end - self.t
            point, target_id = self._random_scene_point(self.t + 0.5 * length, spread_deg)
            self.fixate(length, point, target_id, calibration=calibration)

    def _random_scene_point(self, t_s: float, spread_deg) -> tuple[np.ndarray, str]:
        T = self.head.T_world_camera(np.array([t_s]))[0]
        eye = T[:3, :3] @ EYE_CENTER_CAMERA_M[_EYE_ID] + T[:3, 3]
        for _ in range(50):
            yaw, pitch = np.radians(self.rng.uniform(-1.0, 1.0, 2) * np.asarray(spread_deg))
            direction_camera = np.array([np.tan(yaw), np.tan(pitch), 1.0])
            hits = self.scene.raycast(eye, T[:3, :3] @ direction_camera)
            if hits.hit[0] and hits.distance_m[0] < 6.0:
                marker = int(hits.marker_id[0])
                return hits.point_world_m[0], (f"marker:{marker}" if marker >= 0 else f"surface:{hits.surface[0]}")
        raise ValueError(f"{self.name}: the head looks at nothing in the scene at t = {t_s:.2f} s")

    def command(self, t_cue_s: float, fixation_index: int, target_id: str, goal: ExpectedGoal | None,
                blink_after_s=(2.2, 2.8), action: str = DOUBLE_BLINK) -> None:
        """A double (or single) blink during fixation ``fixation_index``, ``blink_after_s`` after the cue."""
        group = len(self.commands)
        t_blink = t_cue_s + self.rng.uniform(*blink_after_s)
        make = commanded_double_blink if action == DOUBLE_BLINK else commanded_single_blink
        blinks = make(t_blink, rng=self.rng, group=group)
        fixation = self.fixations[fixation_index]
        if blinks[-1].t_end_s > fixation.t_end_s:
            raise ValueError(f"{self.name}: the double blink at {t_blink:.2f} s outlasts its fixation")
        self.commanded_blinks.extend(blinks)
        self.commands.append(Command(t_cue_s, action, target_id, tuple(blinks), goal, fixation_index))
        self.cue(t_cue_s, action, target_id)

    def cue(self, t_s: float, action: str, target_id: str) -> None:
        self.cues.append({"subject": CUE_SUBJECT, "action": action, "target_id": target_id, "timestamp": float(t_s),
                          "record": True})


def _head_for(eye_world_m, keyframes, rng) -> LookAroundHead:
    sway = SwayingHead(np.eye(4), rng=rng)
    return LookAroundHead(eye_world_m, tuple(keyframes), turn_s=0.8, sway=sway)


def _toward(point, weight: float = 0.6) -> np.ndarray:
    """The head turns only part of the way; the eyes do the rest."""
    return weight * np.asarray(point, dtype=np.float64) + (1.0 - weight) * TABLE_CENTER_M


def _marker_center(scene: Scene, marker_id: int) -> np.ndarray:
    return scene.workspace.static_marker(marker_id).center_world_m


def _group_center(scene: Scene, name: str) -> np.ndarray:
    """Centre of a placed group's markers, world frame: the middle of the face the user looks at."""
    ids, corners = scene.workspace.group_corners(name)
    T = scene.group_poses[name]
    return corners.reshape(-1, 3).mean(axis=0) @ T[:3, :3].T + T[:3, 3]


# --- the scenarios -----------------------------------------------------------------------------------------


def _gaze_intersection(scene_path, rng):
    plain = load_scene(scene_path)
    names = [n for n in ("gaze_6_1_1", "gaze_6_1_2", "gaze_6_1_3") if n in plain.locations]
    if len(names) < 3:
        names = sorted(plain.locations)[:3]
    if not names:
        raise ValueError(f"scene {scene_path} has no [[location]] to look at")
    locations = [plain.locations[n] for n in names]
    scene = _scene_with(scene_path, {loc.surface for loc in locations})
    eye = default_head_pose()[:3, 3]
    period = 5.0  # thesis: a beep every 5 s
    cues = [_T_START_S + _LEAD_IN_S + k * period for k in range(len(locations))]
    head = _head_for(eye, [(t, _toward(loc.point_world_m)) for t, loc in zip(cues, locations)], rng)
    timeline = _Timeline("gaze-intersection", scene, head, _T_START_S, rng)
    timeline.look_around(_LEAD_IN_S + _REACTION_S)
    for t_cue, loc in zip(cues, locations):
        timeline.t = t_cue + _REACTION_S
        index = timeline.fixate(period, loc.point_world_m, loc.name)
        fixation = timeline.fixations[index]
        if not np.all(np.isfinite(fixation.target_normal_world)):
            raise ValueError(f"location {loc.name} cannot be seen from the head position")
        timeline.command(t_cue, index, loc.name, surface_goal(fixation.target_world_m, fixation.target_normal_world),
                         blink_after_s=(2.8, 3.4))
    duration = timeline.t - _T_START_S
    return scene, head, timeline, duration, {"locations": names, "cue_period_s": period}


def _marker_selection(scene_path, rng, *, rounds: int = 5):
    scene = _scene_with(scene_path, set())
    targets = list(scene.workspace.target_ids)
    if not targets:
        raise ValueError(f"scene {scene_path}: its workspace has no selectable static marker")
    eye = default_head_pose()[:3, 3]
    period = 4.0
    order = [(r, m) for r in range(rounds) for m in targets]
    cues = [_T_START_S + _LEAD_IN_S + k * period for k in range(len(order))]
    head = _head_for(eye, [(t, _toward(_marker_center(scene, m))) for t, (_, m) in zip(cues, order)], rng)
    timeline = _Timeline("marker-selection", scene, head, _T_START_S, rng)
    timeline.look_around(_LEAD_IN_S + _REACTION_S)
    for t_cue, (round_index, marker_id) in zip(cues, order):
        timeline.t = t_cue + _REACTION_S
        index = timeline.fixate(period, _marker_center(scene, marker_id), f"marker:{marker_id}",
                                calibration=round_index)
        timeline.command(t_cue, index, f"marker:{marker_id}", marker_goal(scene.workspace, marker_id))
    duration = timeline.t - _T_START_S
    return scene, head, timeline, duration, {"rounds": rounds, "targets": targets, "attempts": len(order)}


def _pick_and_place(scene_path, rng, *, group: str = "box", place_marker: int = 7):
    scene = _scene_with(scene_path, {group})
    box = _group_center(scene, group)
    place = _marker_center(scene, place_marker)
    eye = default_head_pose()[:3, 3]
    t = _T_START_S
    # (cue time, what the head turns to): look around, the box, the manipulation near the box, marker #7.
    t_box, t_manipulate, t_place, t_after = t + 8.0, t + 13.0, t + 38.0, t + 43.0
    keyframes = [(t, TABLE_CENTER_M), (t_box, _toward(box)), (t_manipulate, _toward(box, 0.8)),
                 (t_place, _toward(place)), (t_after, TABLE_CENTER_M)]
    head = _head_for(eye, keyframes, rng)
    timeline = _Timeline("pick-and-place", scene, head, t, rng)
    timeline.look_around(t_box + _REACTION_S - t)
    index = timeline.fixate(t_manipulate - timeline.t, box, f"group:{group}")
    timeline.command(t_box, index, f"group:{group}", group_goal(scene.workspace, group, scene.group_poses[group]))
    # Joystick manipulation (thesis: the user grabs the box with the joystick): the eyes follow the gripper
    # around the box, natural blinks only.
    while timeline.t < t_place + _REACTION_S - 0.3:
        offset = rng.normal(0.0, 0.05, 3)
        timeline.fixate(min(rng.uniform(0.6, 2.0), t_place + _REACTION_S - timeline.t), box + offset,
                        "surface:manipulation")
    timeline.t = t_place + _REACTION_S
    index = timeline.fixate(t_after - timeline.t, place, f"marker:{place_marker}")
    timeline.command(t_place, index, f"marker:{place_marker}", marker_goal(scene.workspace, place_marker))
    timeline.look_around(t + 60.0 - timeline.t)
    duration = timeline.t - _T_START_S
    return scene, head, timeline, duration, {"group": group, "place_marker": place_marker}


def _natural_blinking(scene_path, rng, *, duration_s: float = 1800.0):
    scene = _scene_with(scene_path, set())
    eye = default_head_pose()[:3, 3]
    # The head wanders over the table: a new spot every 4–12 s.
    keyframes, t = [], _T_START_S
    while t < _T_START_S + duration_s + 12.0:
        keyframes.append((t, TABLE_CENTER_M + np.array([rng.uniform(-0.6, 0.6), rng.uniform(-0.3, 0.3), 0.0])))
        t += rng.uniform(4.0, 12.0)
    head = _head_for(eye, keyframes, rng)
    timeline = _Timeline("natural-blinking", scene, head, _T_START_S, rng)
    timeline.look_around(duration_s)
    return scene, head, timeline, duration_s, {}


def _blink_calibration(scene_path, rng, *, per_kind: int = 10):
    scene = _scene_with(scene_path, set())
    targets = list(scene.workspace.target_ids)
    eye = default_head_pose()[:3, 3]
    period = 5.0  # thesis §4.3: "change focus and blink once when a 5 second period sound signal occurs"
    actions = [SINGLE_BLINK] * per_kind + [DOUBLE_BLINK] * per_kind
    markers = [targets[k % len(targets)] for k in rng.permutation(len(actions))]
    cues = [_T_START_S + _LEAD_IN_S + k * period for k in range(len(actions))]
    head = _head_for(eye, [(t, _toward(_marker_center(scene, m))) for t, m in zip(cues, markers)], rng)
    timeline = _Timeline("blink-calibration", scene, head, _T_START_S, rng)
    timeline.look_around(_LEAD_IN_S + _REACTION_S)
    for t_cue, action, marker_id in zip(cues, actions, markers):
        timeline.t = t_cue + _REACTION_S
        index = timeline.fixate(period, _marker_center(scene, marker_id), f"marker:{marker_id}")
        timeline.command(t_cue, index, f"marker:{marker_id}", None, blink_after_s=(0.6, 2.0), action=action)
    duration = timeline.t - _T_START_S
    return scene, head, timeline, duration, {"per_kind": per_kind, "cue_period_s": period}


_BUILDERS = {
    "gaze-intersection": _gaze_intersection,
    "marker-selection": _marker_selection,
    "pick-and-place": _pick_and_place,
    "natural-blinking": _natural_blinking,
    "blink-calibration": _blink_calibration,
}
_DEFAULT_SENSORS = {
    "natural-blinking": {"world_fps": 1.0, "record_depth": False},
}


def default_gaze_noise(name: str) -> GazeNoise:
    """The gaze noise a scenario uses unless told otherwise: ``GazeNoise()``; marker selection adds a 0.5° bias
    redrawn for each of its calibration rounds (thesis §5.2: "each time with a new Pupil calibration")."""
    if name not in _BUILDERS:
        raise ValueError(f"unknown scenario {name!r}; choose one of {', '.join(SCENARIOS)}")
    return GazeNoise(calibration_bias_deg=0.5) if name == "marker-selection" else GazeNoise()


def build_scenario(name: str, *, seed: int = 0, duration_s: float | None = None, gaze_noise: GazeNoise | None = None,
                   scene_path=None, blink_rate_per_min: float = 17.0, eye_fps: float | None = None,
                   eye_resolution: int = 192, world_fps: float | None = None, world_size=(1280, 720),
                   record_depth: bool | None = None) -> Scenario:
    """Build a named scenario.

    Parameters
    ----------
    name : str
        One of ``SCENARIOS``.
    seed : int
        Everything random derives from it.
    duration_s : float, optional
        Cut the scenario to this length (commands that do not end before the cut are dropped); for
        ``natural-blinking`` the length itself (default 1800 s).
    gaze_noise : GazeNoise, optional
        Default: :func:`default_gaze_noise`.
    scene_path : path, optional
        A scene file (default: the thesis scene).
    blink_rate_per_min : float
        Natural blink rate.
    eye_fps, eye_resolution, world_fps, world_size, record_depth
        Sensor settings (eye 120 Hz at 192×192, world 30 FPS at 1280×720 with depth by default; the
        natural-blinking world camera runs at 1 FPS without depth).
    """
    if name not in _BUILDERS:
        raise ValueError(f"unknown scenario {name!r}; choose one of {', '.join(SCENARIOS)}")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    if duration_s is not None and not (np.isfinite(duration_s) and duration_s > 0):
        raise ValueError(f"duration_s must be > 0, got {duration_s!r}")
    if gaze_noise is not None and not isinstance(gaze_noise, GazeNoise):
        raise ValueError(f"gaze_noise must be a GazeNoise, got {type(gaze_noise).__name__}")
    scene_path = Path(default_scene_path() if scene_path is None else scene_path)
    timeline_seed, blink_seed = np.random.SeedSequence(int(seed)).spawn(2)
    rng = np.random.default_rng(timeline_seed)
    extra = {"duration_s": duration_s} if name == "natural-blinking" and duration_s is not None else {}
    scene, head, timeline, full_duration, params = _BUILDERS[name](scene_path, rng, **extra)
    noise = default_gaze_noise(name) if gaze_noise is None else gaze_noise
    duration = full_duration if duration_s is None else min(float(duration_s), full_duration)
    t_end = _T_START_S + duration

    fixations = [f for f in timeline.fixations if f.t_start_s < t_end]
    fixations[-1] = dataclasses.replace(fixations[-1], t_end_s=min(fixations[-1].t_end_s, t_end))
    commands = tuple(c for c in timeline.commands if c.blinks[-1].t_end_s <= t_end)
    commanded = [b for c in commands for b in c.blinks]
    natural = natural_blinks(_T_START_S, t_end, rng=np.random.default_rng(blink_seed), rate_per_min=blink_rate_per_min,
                             first_group=len(timeline.commands))
    blinks = check_blinks(merge_schedules(commanded, natural))
    # A cue belongs to its command: a command cut off by the duration takes its beep with it.
    kept = {(c.t_cue_s, c.target_id) for c in commands}
    cues = tuple(c for c in timeline.cues if (c["timestamp"], c["target_id"]) in kept)
    rates = {"world_fps": 30.0, "eye_fps": 120.0, "record_depth": True, **_DEFAULT_SENSORS.get(name, {})}
    return Scenario(
        name=name, seed=int(seed), t_start_s=_T_START_S, duration_s=duration, scene=scene, head=head,
        fixations=tuple(fixations), blinks=tuple(blinks), commands=commands, cues=cues, gaze_noise=noise,
        eye_fps=float(eye_fps or rates["eye_fps"]), eye_resolution=int(eye_resolution),
        world_fps=float(world_fps or rates["world_fps"]), world_size=tuple(int(v) for v in world_size),
        record_depth=bool(rates["record_depth"] if record_depth is None else record_depth),
        scene_path=str(scene_path), params=params,
    )
