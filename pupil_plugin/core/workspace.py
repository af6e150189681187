"""Workspace files: the marker dictionary, where each marker is, what can be selected and where the tool goes.

A workspace file is TOML (read with ``tomllib``); the thesis layout ships as the default
(``pupil_plugin/workspaces/thesis.toml``) and a user writes the same format for a real workspace.
``docs/workspace.md`` gives the format key by key.

Frames (``docs/conventions.md``): world = robot base, metres. A marker's frame is OpenCV's ArUco object
frame: x along the top edge to the right, y up the printed face, z out of the face. A static marker's
pose is given in the world frame; a group marker's pose in its group's frame. Static target boxes are
world-axis aligned (thesis §5.2); a group's box lives in the group frame.

Loading is strict: an unknown key, a duplicate id, a group with fewer than three markers or a bad size
raises ``ValueError`` naming the file and the key.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import cv2
import numpy as np

from pupil_plugin.core.goal_orientation import orientation_from_z_axis
from shared.geometry import check_transform, matrix_from_quat

__all__ = [
    "StaticMarker",
    "GroupMarker",
    "MarkerGroup",
    "Workspace",
    "load_workspace",
    "workspace_from_dict",
    "default_workspace_path",
    "marker_corners",
    "marker_pose",
    "read_toml",
    "TomlChecker",
    "FORMAT_VERSION",
]

FORMAT_VERSION = 1

#: Corners of a marker of side 1 in its own frame, OpenCV ArUco order: top-left, top-right, bottom-right,
#: bottom-left as seen looking at the printed face (x right, y up, z towards the viewer).
_UNIT_CORNERS = np.array([[-0.5, 0.5, 0.0], [0.5, 0.5, 0.0], [0.5, -0.5, 0.0], [-0.5, -0.5, 0.0]])

_DEFAULT_TARGET_BOX_M = (0.15, 0.15, 0.15)  # thesis §5.2
_DEFAULT_GOAL_OFFSET_M = 0.20  # thesis §6.2: marker #7 at z = 0 -> goal z = 0.2


def default_workspace_path() -> Path:
    """The shipped thesis workspace (``pupil_plugin/workspaces/thesis.toml``)."""
    return Path(str(resources.files("pupil_plugin.workspaces").joinpath("thesis.toml")))


def marker_corners(T_frame_marker, size_m: float) -> np.ndarray:
    """Corners (4, 3) of a square marker of side ``size_m`` in the frame of ``T_frame_marker``, ArUco order."""
    T = np.asarray(T_frame_marker, dtype=np.float64)
    return (_UNIT_CORNERS * size_m) @ T[:3, :3].T + T[:3, 3]


def marker_pose(position_m, normal, up=None) -> np.ndarray:
    """``T_frame_marker`` (4, 4) of a marker centred at ``position_m`` facing ``normal``.

    Parameters
    ----------
    position_m : (3,) float
        Centre of the marker (of its black square) in the frame, metres.
    normal : (3,) float
        Direction out of the printed face (marker z).
    up : (3,) float, optional
        Direction of the marker's top edge seen from its centre (marker y), made orthogonal to the
        normal. Default: frame +z projected onto the face, or frame −x for a marker facing up or down
        (so a table marker reads upright to a viewer on the table's +x side looking towards −x).
    """
    z = _unit(normal, "normal")
    if up is None:
        up = (-1.0, 0.0, 0.0) if abs(z[2]) > 0.99 else (0.0, 0.0, 1.0)
    y = np.asarray(up, dtype=np.float64).reshape(-1)
    if y.shape != (3,) or not np.all(np.isfinite(y)):
        raise ValueError(f"up must be 3 finite numbers, got {y.tolist()}")
    y = y - (y @ z) * z
    if np.linalg.norm(y) < 1e-6:
        raise ValueError(f"up {np.asarray(up).tolist()} is parallel to the normal {z.tolist()}")
    y /= np.linalg.norm(y)
    T = np.eye(4)
    T[:3, :3] = np.column_stack([np.cross(y, z), y, z])
    T[:3, 3] = np.asarray(position_m, dtype=np.float64)
    return T


# --- the workspace ---------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)  # holds arrays: no field-by-field ==
class StaticMarker:
    """A marker fixed in the world.

    Attributes
    ----------
    id : int
        ArUco id.
    T_world_marker : (4, 4) float64
        Pose of the marker frame in the world.
    target : bool
        Whether the marker can be selected (thesis §5.2). Localisation-only markers (the robot base) are not.
    box_size_m : (3,) float64 or None
        Edge lengths of the world-axis-aligned selection box centred on the marker, metres; None for a non-target.
    T_world_goal : (4, 4) float64 or None
        Tool pose commanded when the marker is selected; None for a non-target.
    """

    id: int
    T_world_marker: np.ndarray
    target: bool
    box_size_m: np.ndarray | None
    T_world_goal: np.ndarray | None

    @property
    def center_world_m(self) -> np.ndarray:
        return self.T_world_marker[:3, 3].copy()

    @property
    def normal_world(self) -> np.ndarray:
        return self.T_world_marker[:3, 2].copy()


@dataclass(frozen=True, eq=False)  # holds arrays: no field-by-field ==
class GroupMarker:
    """A marker of a group: ``T_group_marker`` (4, 4) is its pose in the group frame."""

    id: int
    T_group_marker: np.ndarray


@dataclass(frozen=True, eq=False)  # holds arrays: no field-by-field ==
class MarkerGroup:
    """Markers rigidly attached to one movable object (the thesis box, §5.2).

    Attributes
    ----------
    name : str
    markers : tuple of GroupMarker
        At least three (thesis §5.2: "groups require +3 markers").
    box_size_m : (3,) float64
        Edge lengths of the selection box in the group frame, metres.
    box_center_group_m : (3,) float64
        Centre of the selection box in the group frame.
    T_group_goal : (4, 4) float64
        Tool pose, relative to the group, commanded when the group is selected.
    """

    name: str
    markers: tuple[GroupMarker, ...]
    box_size_m: np.ndarray
    box_center_group_m: np.ndarray
    T_group_goal: np.ndarray

    @property
    def ids(self) -> tuple[int, ...]:
        return tuple(m.id for m in self.markers)


@dataclass(frozen=True, eq=False)  # holds arrays: no field-by-field ==
class Workspace:
    """A loaded workspace file. Build with :func:`load_workspace` or :func:`workspace_from_dict`."""

    name: str
    dictionary: str
    marker_size_m: float
    static_markers: tuple[StaticMarker, ...]
    groups: tuple[MarkerGroup, ...]
    source: str = "<memory>"

    # --- lookups -----------------------------------------------------------------------------------

    @property
    def static_ids(self) -> tuple[int, ...]:
        return tuple(m.id for m in self.static_markers)

    @property
    def target_ids(self) -> tuple[int, ...]:
        """Static markers that can be selected."""
        return tuple(m.id for m in self.static_markers if m.target)

    def static_marker(self, marker_id: int) -> StaticMarker:
        for marker in self.static_markers:
            if marker.id == marker_id:
                return marker
        raise KeyError(f"{self.source}: no static marker with id {marker_id}")

    def group(self, name: str) -> MarkerGroup:
        for group in self.groups:
            if group.name == name:
                return group
        raise KeyError(f"{self.source}: no marker group named {name!r}")

    def group_of(self, marker_id: int) -> MarkerGroup | None:
        """The group a marker id belongs to, or None for a static or unknown id."""
        for group in self.groups:
            if marker_id in group.ids:
                return group
        return None

    def aruco_dictionary(self) -> cv2.aruco.Dictionary:
        return cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))

    # --- corners -----------------------------------------------------------------------------------

    def marker_corners_world(self, marker_id: int) -> np.ndarray:
        """Corners (4, 3) of a static marker in the world frame, metres, ArUco order (TL, TR, BR, BL)."""
        return marker_corners(self.static_marker(marker_id).T_world_marker, self.marker_size_m)

    def static_corners_world(self) -> tuple[np.ndarray, np.ndarray]:
        """All static markers: ids (N,) int and corners (N, 4, 3) in the world frame, metres."""
        ids = np.array(self.static_ids, dtype=np.int64)
        corners = np.array([marker_corners(m.T_world_marker, self.marker_size_m) for m in self.static_markers])
        return ids, corners.reshape(-1, 4, 3)

    def group_corners(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        """A group's markers: ids (N,) int and corners (N, 4, 3) in the group frame, metres."""
        group = self.group(name)
        ids = np.array(group.ids, dtype=np.int64)
        corners = np.array([marker_corners(m.T_group_marker, self.marker_size_m) for m in group.markers])
        return ids, corners

    # --- goals -------------------------------------------------------------------------------------

    def goal_world(self, marker_id: int) -> np.ndarray:
        """``T_world_goal`` (4, 4) of a target static marker."""
        marker = self.static_marker(marker_id)
        if marker.T_world_goal is None:
            raise KeyError(f"{self.source}: marker {marker_id} is not a target")
        return marker.T_world_goal.copy()

    def group_goal(self, name: str) -> np.ndarray:
        """``T_group_goal`` (4, 4) of a group."""
        return self.group(name).T_group_goal.copy()


# --- loading ---------------------------------------------------------------------------------------


def load_workspace(path) -> Workspace:
    """Read and validate a workspace TOML file.

    Raises
    ------
    ValueError
        The file is not valid TOML or breaks the format; the message names the file and the key.
    OSError
        The file cannot be read.
    """
    path = Path(path)
    return workspace_from_dict(read_toml(path), source=str(path))


def read_toml(path) -> dict:
    """Parse a TOML file; a syntax error becomes ``ValueError`` naming the file."""
    path = Path(path)
    with path.open("rb") as f:
        try:
            return tomllib.load(f)
        except tomllib.TOMLDecodeError as exc:
            raise ValueError(f"{path}: not valid TOML: {exc}") from exc


def workspace_from_dict(data: dict, *, source: str = "<memory>") -> Workspace:
    """Validate parsed workspace data (the TOML's tables as dicts) into a :class:`Workspace`."""
    r = TomlChecker(source)
    r.keys(data, "", required={"format", "dictionary", "marker_size_m"},
           optional={"name", "defaults", "marker", "group"})
    version = data["format"]
    if version != FORMAT_VERSION:
        r.fail("format", f"unsupported format version {version!r} (this software reads {FORMAT_VERSION})")
    name = data.get("name", Path(source).stem)
    if not isinstance(name, str):
        r.fail("name", f"must be a string, got {name!r}")
    dictionary = data["dictionary"]
    if not isinstance(dictionary, str) or not dictionary.startswith("DICT_") or not hasattr(cv2.aruco, dictionary):
        r.fail("dictionary", f"{dictionary!r} is not an OpenCV ArUco dictionary (e.g. 'DICT_4X4_50')")
    dictionary_size = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, dictionary)).bytesList.shape[0]
    marker_size_m = r.positive(data["marker_size_m"], "marker_size_m")

    defaults = data.get("defaults", {})
    r.table(defaults, "defaults")
    r.keys(defaults, "defaults", optional={"box_m", "goal_offset_m"})
    default_box = r.size3(defaults.get("box_m", _DEFAULT_TARGET_BOX_M), "defaults.box_m")
    goal_offset_m = r.non_negative(defaults.get("goal_offset_m", _DEFAULT_GOAL_OFFSET_M), "defaults.goal_offset_m")

    seen_ids: dict[int, str] = {}

    def claim_id(value, key: str) -> int:
        if not isinstance(value, int) or isinstance(value, bool):
            r.fail(key, f"must be an integer, got {value!r}")
        if not 0 <= value < dictionary_size:
            r.fail(key, f"id {value} is outside {dictionary} (0..{dictionary_size - 1})")
        if value in seen_ids:
            r.fail(key, f"duplicate marker id {value} (also {seen_ids[value]})")
        seen_ids[value] = key
        return value

    static = []
    for i, entry in enumerate(r.array_of_tables(data.get("marker", []), "marker")):
        key = f"marker[{i}]"
        r.keys(entry, key, required={"id", "position_m", "normal"}, optional={"up", "target", "box_m", "goal"})
        marker_id = claim_id(entry["id"], f"{key}.id")
        T_world_marker = r.pose(entry, key)
        target = entry.get("target", True)
        if not isinstance(target, bool):
            r.fail(f"{key}.target", f"must be true or false, got {target!r}")
        if not target and ("goal" in entry or "box_m" in entry):
            r.fail(key, "a marker with target = false has no goal or box_m")
        box = goal = None
        if target:
            box = r.size3(entry["box_m"], f"{key}.box_m") if "box_m" in entry else default_box
            normal = T_world_marker[:3, 2]
            default_goal = (T_world_marker[:3, 3] + goal_offset_m * normal, -normal)
            goal = r.goal(entry.get("goal"), f"{key}.goal", default_goal)
        static.append(StaticMarker(marker_id, _frozen(T_world_marker), target, _frozen(box), _frozen(goal)))

    groups = []
    group_names: set[str] = set()
    for i, entry in enumerate(r.array_of_tables(data.get("group", []), "group")):
        key = f"group[{i}]"
        r.keys(entry, key, required={"name", "marker", "box_m", "goal"}, optional={"box_center_m"})
        group_name = entry["name"]
        if not isinstance(group_name, str) or not group_name:
            r.fail(f"{key}.name", f"must be a non-empty string, got {group_name!r}")
        if group_name in group_names:
            r.fail(f"{key}.name", f"duplicate group name {group_name!r}")
        group_names.add(group_name)
        members = []
        for j, marker in enumerate(r.array_of_tables(entry["marker"], f"{key}.marker")):
            mkey = f"{key}.marker[{j}]"
            r.keys(marker, mkey, required={"id", "position_m", "normal"}, optional={"up"})
            members.append(GroupMarker(claim_id(marker["id"], f"{mkey}.id"), _frozen(r.pose(marker, mkey))))
        if len(members) < 3:
            r.fail(f"{key}.marker", f"group {group_name!r} has {len(members)} markers, a group needs at least 3")
        box = r.size3(entry["box_m"], f"{key}.box_m")
        center = r.vector3(entry.get("box_center_m", (0.0, 0.0, 0.0)), f"{key}.box_center_m")
        T_group_goal = r.goal(entry["goal"], f"{key}.goal", None)
        groups.append(MarkerGroup(group_name, tuple(members), _frozen(box), _frozen(center), _frozen(T_group_goal)))

    if not static and not groups:
        r.fail("marker", "the workspace has no markers")
    return Workspace(name, dictionary, marker_size_m, tuple(static), tuple(groups), source)


# --- helpers ---------------------------------------------------------------------------------------


def _unit(v, name: str) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64).reshape(-1)
    if v.shape != (3,) or not np.all(np.isfinite(v)):
        raise ValueError(f"{name} must be 3 finite numbers, got {v.tolist()}")
    norm = float(np.linalg.norm(v))
    if norm < 1e-9:
        raise ValueError(f"{name} must not be zero")
    return v / norm


def _frozen(a):
    if a is None:
        return None
    a = np.array(a, dtype=np.float64)
    a.setflags(write=False)
    return a


class TomlChecker:
    """Checks for values read from one of our TOML files; errors name the file and the key.

    Shared by the workspace loader and the simulator's scene loader so both files fail the same way.
    """

    def __init__(self, source: str):
        self.source = source

    def fail(self, key: str, message: str):
        raise ValueError(f"{self.source}: {key}: {message}" if key else f"{self.source}: {message}")

    def table(self, value, key: str) -> dict:
        if not isinstance(value, dict):
            self.fail(key, f"must be a table, got {type(value).__name__}")
        return value

    def keys(self, table: dict, key: str, *, required=frozenset(), optional=frozenset()):
        self.table(table, key)
        unknown = sorted(set(table) - set(required) - set(optional))
        if unknown:
            allowed = ", ".join(sorted(set(required) | set(optional)))
            self.fail(key, f"unknown key(s) {', '.join(map(repr, unknown))} (allowed: {allowed})")
        missing = sorted(set(required) - set(table))
        if missing:
            self.fail(key, f"missing key(s) {', '.join(map(repr, missing))}")

    def array_of_tables(self, value, key: str) -> list:
        if not isinstance(value, list) or not all(isinstance(v, dict) for v in value):
            self.fail(key, f"must be an array of tables ([[{key.split('.')[-1]}]])")
        return value

    def number(self, value, key: str) -> float:
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            self.fail(key, f"must be a finite number, got {value!r}")
        return float(value)

    def positive(self, value, key: str) -> float:
        number = self.number(value, key)
        if number <= 0:
            self.fail(key, f"must be > 0, got {number}")
        return number

    def non_negative(self, value, key: str) -> float:
        number = self.number(value, key)
        if number < 0:
            self.fail(key, f"must be >= 0, got {number}")
        return number

    def vector(self, value, key: str, n: int) -> np.ndarray:
        if not isinstance(value, (list, tuple)) or len(value) != n:
            self.fail(key, f"must be a list of {n} numbers, got {value!r}")
        return np.array([self.number(v, f"{key}[{i}]") for i, v in enumerate(value)])

    def vector3(self, value, key: str) -> np.ndarray:
        return self.vector(value, key, 3)

    def direction(self, value, key: str) -> np.ndarray:
        v = self.vector3(value, key)
        if np.linalg.norm(v) < 1e-9:
            self.fail(key, "must not be the zero vector")
        return v / np.linalg.norm(v)

    def size3(self, value, key: str) -> np.ndarray:
        v = self.vector3(value, key)
        if np.any(v <= 0):
            self.fail(key, f"sizes must be > 0, got {v.tolist()}")
        return v

    def pose(self, entry: dict, key: str) -> np.ndarray:
        position = self.vector3(entry["position_m"], f"{key}.position_m")
        normal = self.direction(entry["normal"], f"{key}.normal")
        up = self.direction(entry["up"], f"{key}.up") if "up" in entry else None
        try:
            return marker_pose(position, normal, up)
        except ValueError as exc:
            self.fail(f"{key}.up", str(exc))

    def goal(self, value, key: str, default) -> np.ndarray:
        """A goal table: ``position_m`` and one of ``tool_z`` (thesis Eq. 5.4 fixes the roll) or ``quat_wxyz``."""
        if value is None:
            position, tool_z = default
            return _goal_transform(position, orientation_from_z_axis(tool_z))
        self.keys(value, key, required={"position_m"}, optional={"tool_z", "quat_wxyz"})
        position = self.vector3(value["position_m"], f"{key}.position_m")
        if ("tool_z" in value) == ("quat_wxyz" in value):
            self.fail(key, "give exactly one of 'tool_z' and 'quat_wxyz'")
        if "tool_z" in value:
            return _goal_transform(position, orientation_from_z_axis(self.direction(value["tool_z"], f"{key}.tool_z")))
        q = self.vector(value["quat_wxyz"], f"{key}.quat_wxyz", 4)
        if abs(np.linalg.norm(q) - 1.0) > 1e-6:
            self.fail(f"{key}.quat_wxyz", f"must be a unit quaternion (w, x, y, z), |q| = {np.linalg.norm(q):.6g}")
        return _goal_transform(position, matrix_from_quat(q))


def _goal_transform(position, R) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = position
    return check_transform(T, name="goal")
