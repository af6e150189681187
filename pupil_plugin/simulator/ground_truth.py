"""The simulator's ground truth: the goal each command should produce, and the ``ground_truth.msgpack`` file.

Expected goals (frames per ``docs/conventions.md``, world = robot base, metres):

- a static marker: the workspace's ``T_world_goal`` of that marker (method ``closest_marker``);
- a marker group: ``T_world_group @ T_group_goal`` with the group where the scene put it (``closest_marker``);
- a gaze-intersection location: the surface point the true gaze ray hits, with the surface normal there,
  through :func:`pupil_plugin.core.goal_orientation.goal_from_surface` — thesis Eq. 5.2–5.4, tool z = −normal,
  0.15 m in front of the surface (§6.1) (method ``gaze_intersection``).

The file is one msgpack map (``use_bin_type``). Arrays are stored as ``{"__ndarray__": dtype-str, "shape": [...],
"data": <bin>}`` (little-endian, C order) so a 30-minute run stays compact; :func:`read_ground_truth` turns them
back into numpy arrays. ``docs/simulator.md`` lists every key.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import msgpack
import numpy as np

from pupil_plugin.core.goal_orientation import goal_from_surface
from shared.geometry import check_transform, quat_from_matrix

__all__ = [
    "GROUND_TRUTH_FILE",
    "GROUND_TRUTH_FORMAT",
    "GROUND_TRUTH_VERSION",
    "GAZE_GOAL_OFFSET_M",
    "ExpectedGoal",
    "marker_goal",
    "group_goal",
    "surface_goal",
    "write_ground_truth",
    "read_ground_truth",
]

GROUND_TRUTH_FILE = "ground_truth.msgpack"
GROUND_TRUTH_FORMAT = "gazerobot.ground_truth"
GROUND_TRUTH_VERSION = 1
GAZE_GOAL_OFFSET_M = 0.15  # thesis §6.1
_ARRAY_KEY = "__ndarray__"


@dataclass(frozen=True)
class ExpectedGoal:
    """The goal pose a command should produce.

    ``method`` and ``target_id`` use the values of ``shared.messages.GoalMethod`` and ``GoalPose.target_id``
    (``"marker:7"``, ``"group:box"``, ``"gaze"``).
    """

    T_world_goal: np.ndarray
    method: str
    target_id: str

    def __post_init__(self):
        object.__setattr__(self, "T_world_goal", check_transform(self.T_world_goal, name="T_world_goal").copy())

    @property
    def position_m(self) -> np.ndarray:
        return self.T_world_goal[:3, 3].copy()

    @property
    def orientation_wxyz(self) -> np.ndarray:
        return quat_from_matrix(self.T_world_goal[:3, :3])

    @property
    def tool_z_world(self) -> np.ndarray:
        return self.T_world_goal[:3, 2].copy()

    def to_dict(self) -> dict:
        return {
            "method": self.method,
            "target_id": self.target_id,
            "position_m": self.position_m.tolist(),
            "orientation_wxyz": self.orientation_wxyz.tolist(),
            "T_world_goal": self.T_world_goal.tolist(),
        }


def marker_goal(workspace, marker_id: int) -> ExpectedGoal:
    """The predefined goal of a selectable static marker (raises ``KeyError`` for a non-target)."""
    return ExpectedGoal(workspace.goal_world(marker_id), "closest_marker", f"marker:{marker_id}")


def group_goal(workspace, name: str, T_world_group) -> ExpectedGoal:
    """The goal of a marker group standing at ``T_world_group`` (4, 4)."""
    T = check_transform(T_world_group, name="T_world_group")
    return ExpectedGoal(T @ workspace.group_goal(name), "closest_marker", f"group:{name}")


def surface_goal(point_world_m, normal_world, *, offset_m: float = GAZE_GOAL_OFFSET_M) -> ExpectedGoal:
    """The gaze-intersection goal for a surface point and its outward normal (world frame)."""
    return ExpectedGoal(goal_from_surface(point_world_m, normal_world, offset_m=offset_m), "gaze_intersection", "gaze")


# --- the file -------------------------------------------------------------------------------------------


def _encode(value):
    if isinstance(value, np.ndarray):
        array = np.ascontiguousarray(value)
        if array.dtype.kind not in "biuf":
            raise ValueError(f"cannot store a {array.dtype} array in the ground truth")
        array = array.astype(array.dtype.newbyteorder("<"), copy=False)
        return {_ARRAY_KEY: array.dtype.str, "shape": list(array.shape), "data": array.tobytes()}
    if isinstance(value, dict):
        return {str(k): _encode(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_encode(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    return value


def _decode(value):
    if isinstance(value, dict):
        if _ARRAY_KEY in value:
            dtype = np.dtype(value[_ARRAY_KEY])
            return np.frombuffer(value["data"], dtype=dtype).reshape(value["shape"]).copy()
        return {k: _decode(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_decode(v) for v in value]
    return value


def write_ground_truth(rec_dir, truth: dict) -> Path:
    """Write ``truth`` (nested dicts/lists of plain values and numpy arrays) to ``<rec_dir>/ground_truth.msgpack``."""
    if not isinstance(truth, dict):
        raise ValueError(f"ground truth must be a dict, got {type(truth).__name__}")
    path = Path(rec_dir) / GROUND_TRUTH_FILE
    payload = {"format": GROUND_TRUTH_FORMAT, "version": GROUND_TRUTH_VERSION, **_encode(truth)}
    path.write_bytes(msgpack.packb(payload, use_bin_type=True))
    return path


def read_ground_truth(path) -> dict:
    """Read a ground-truth file (or the one in a recording folder) back, arrays as numpy arrays.

    Raises ``ValueError`` if the file is not a ground-truth file of a version this code reads.
    """
    path = Path(path)
    if path.is_dir():
        path = path / GROUND_TRUTH_FILE
    try:
        payload = msgpack.unpackb(path.read_bytes(), raw=False, strict_map_key=False)
    except (msgpack.ExtraData, msgpack.FormatError, msgpack.StackError, ValueError) as exc:
        raise ValueError(f"{path}: not a msgpack ground-truth file ({exc})") from exc
    if not isinstance(payload, dict) or payload.get("format") != GROUND_TRUTH_FORMAT:
        raise ValueError(f"{path}: not a {GROUND_TRUTH_FORMAT} file")
    if payload.get("version") != GROUND_TRUTH_VERSION:
        raise ValueError(f"{path}: ground-truth version {payload.get('version')!r}, this code reads "
                         f"{GROUND_TRUTH_VERSION}")
    return _decode(payload)
