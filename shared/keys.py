"""Zenoh key expressions, namespaced per robot and per tracker, so several users and arms share one network.

Everything lives under ``gaze_robot/``. A robot (one daemon, one arm) owns ``gaze_robot/<robot_id>/…``; a
tracker (one person's headset) owns ``gaze_robot/tracker/<tracker_id>/…`` for what it publishes to anyone,
and announces itself to the robot it drives with a liveliness token under that robot's namespace.
``CHANNELS`` lists every key with its payload and QoS; ``docs/messages.md`` renders the same table.

Ids are 1–64 characters of ``[A-Za-z0-9_-]``, so they can never contain Zenoh's separators or wildcards
(``/ * $ ? #``). ``"tracker"`` is not a valid robot id: it names the trackers' own namespace.

Pure module: builds strings, never imports zenoh.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

__all__ = [
    "ROOT",
    "MAX_ID_LEN",
    "check_id",
    "Channel",
    "CHANNELS",
    "CHANNEL_BY_NAME",
    "RobotKeys",
    "TrackerKeys",
]

ROOT = "gaze_robot"
MAX_ID_LEN = 64
_ID_RE = re.compile(r"[A-Za-z0-9_-]+")
_TRACKER_NAMESPACE = "tracker"


def check_id(value, *, name: str = "id") -> str:
    """Return ``value`` if it is a valid robot or tracker id, else raise ``ValueError`` naming it."""
    if not isinstance(value, str):
        raise ValueError(f"{name} must be a str, got {type(value).__name__}")
    if not value:
        raise ValueError(f"{name} must not be empty")
    if len(value) > MAX_ID_LEN:
        raise ValueError(f"{name} must be at most {MAX_ID_LEN} characters, got {len(value)}")
    if not _ID_RE.fullmatch(value):
        bad = sorted({c for c in value if not _ID_RE.fullmatch(c)})
        raise ValueError(f"{name} {value!r} may only contain A-Z a-z 0-9 _ -, found {''.join(bad)!r}")
    return value


def _check_robot_id(value) -> str:
    check_id(value, name="robot_id")
    if value == _TRACKER_NAMESPACE:
        raise ValueError(f"robot_id {value!r} is reserved for the trackers' namespace")
    return value


@dataclass(frozen=True)
class Channel:
    """One key expression: who sends what on it, and how.

    ``kind`` is ``"put"`` (publication), ``"queryable"`` (answered by ``sender``) or ``"liveliness"`` (a
    token ``sender`` declares while alive). ``payload`` is a ``shared.codec`` type name or ``None``.
    ``congestion`` (``"block"`` / ``"drop"``), ``priority`` (a ``zenoh.Priority`` name in lower case) and
    ``express`` are the publisher's QoS.
    """

    name: str
    template: str
    kind: str
    payload: str | None
    sender: str
    congestion: str = "drop"
    priority: str = "data"
    express: bool = False
    meaning: str = ""

    def key(self, **ids: str) -> str:
        """The concrete key for these ids (``robot_id=``, ``tracker_id=``); ids are validated."""
        for id_name, value in ids.items():
            if id_name == "robot_id":
                _check_robot_id(value)
            else:
                check_id(value, name=id_name)
        return self.template.format(**ids)

    @property
    def pattern(self) -> str:
        """The template with ``<robot_id>``-style placeholders, as printed in the docs."""
        return self.template.format(robot_id="<robot_id>", tracker_id="<tracker_id>")


_ROBOT = ROOT + "/{robot_id}"
_TRACKER = ROOT + "/" + _TRACKER_NAMESPACE + "/{tracker_id}"

#: Every key the system uses. Commands and goals must not be lost (BLOCK) and must not wait (REAL_TIME,
#: express); streams that are superseded by the next sample may drop under congestion.
CHANNELS: tuple[Channel, ...] = (
    Channel("goal", _ROBOT + "/goal", "put", "goal_pose", "tracker", "block", "real_time", True,
            "a goal for the arm, decided by a gated double blink"),
    Channel("command", _ROBOT + "/command", "put", "arm_command", "tracker", "block", "real_time", True,
            "stop, home, open or close the gripper"),
    Channel("state", _ROBOT + "/state", "put", "arm_state", "daemon", "drop", "data", False,
            "the arm's state, 10-50 Hz"),
    Channel("status", _ROBOT + "/status", "queryable", "arm_state", "daemon", "block", "data", False,
            "replies with the current arm state"),
    Channel("refusal", _ROBOT + "/refusal", "put", "goal_refusal", "daemon", "drop", "data", False,
            "every refused goal or command, with the reason"),
    Channel("alive", _ROBOT + "/alive", "liveliness", None, "daemon", meaning="present while the daemon runs"),
    Channel("tracker_alive", _ROBOT + "/tracker/{tracker_id}/alive", "liveliness", None, "tracker",
            meaning="present while the tracker drives this robot; the daemon's deadman"),
    Channel("eye_status", _TRACKER + "/eye_status", "put", "eye_status", "tracker", "drop", "data_low", False,
            "one per gaze sample"),
    Channel("headset_pose", _TRACKER + "/headset_pose", "put", "headset_pose", "tracker", "drop", "data_low",
            False, "T_world_camera per world frame, or why there is none"),
    Channel("goal_log", _TRACKER + "/goal_log", "put", "goal_pose", "tracker", "block", "data", False,
            "every goal the tracker decided, also those it did not send to a robot"),
)
CHANNEL_BY_NAME: dict[str, Channel] = {c.name: c for c in CHANNELS}


@dataclass(frozen=True)
class RobotKeys:
    """Keys of one robot (one daemon, one arm)."""

    robot_id: str

    def __post_init__(self):
        _check_robot_id(self.robot_id)

    def _key(self, name: str, **ids: str) -> str:
        return CHANNEL_BY_NAME[name].key(robot_id=self.robot_id, **ids)

    @property
    def goal(self) -> str:
        return self._key("goal")

    @property
    def command(self) -> str:
        return self._key("command")

    @property
    def state(self) -> str:
        return self._key("state")

    @property
    def status(self) -> str:
        return self._key("status")

    @property
    def refusal(self) -> str:
        return self._key("refusal")

    @property
    def alive(self) -> str:
        return self._key("alive")

    def tracker_alive(self, tracker_id: str) -> str:
        return self._key("tracker_alive", tracker_id=tracker_id)

    @property
    def trackers_alive(self) -> str:
        """Wildcard over every tracker's liveliness token for this robot (for the daemon's subscriber)."""
        return CHANNEL_BY_NAME["tracker_alive"].template.format(robot_id=self.robot_id, tracker_id="*")

    def tracker_id_from_alive(self, key: str) -> str | None:
        """The tracker id in a concrete ``tracker_alive`` key of this robot, or ``None`` if it is not one."""
        prefix, suffix = self.trackers_alive.split("*")
        if not (isinstance(key, str) and key.startswith(prefix) and key.endswith(suffix)):
            return None
        tracker_id = key[len(prefix):len(key) - len(suffix)]
        try:
            return check_id(tracker_id, name="tracker_id")
        except ValueError:
            return None


@dataclass(frozen=True)
class TrackerKeys:
    """Keys of one tracker (one headset) driving one robot."""

    tracker_id: str
    robot_id: str

    def __post_init__(self):
        check_id(self.tracker_id, name="tracker_id")
        _check_robot_id(self.robot_id)

    @property
    def robot(self) -> RobotKeys:
        return RobotKeys(self.robot_id)

    @property
    def goal(self) -> str:
        return self.robot.goal

    @property
    def command(self) -> str:
        return self.robot.command

    @property
    def alive(self) -> str:
        return self.robot.tracker_alive(self.tracker_id)

    def _key(self, name: str) -> str:
        return CHANNEL_BY_NAME[name].key(tracker_id=self.tracker_id)

    @property
    def eye_status(self) -> str:
        return self._key("eye_status")

    @property
    def headset_pose(self) -> str:
        return self._key("headset_pose")

    @property
    def goal_log(self) -> str:
        return self._key("goal_log")
