"""The datums the plugins put on Pupil's IPC and into recordings, and Pupil's datums made plain.

Pupil's rules (``docs/recording.md``, Pupil's ``launchables/world.py``): every custom ``events`` key holds a
**list of dicts**, each with ``"topic"`` and ``"timestamp"`` (Pupil time) and only msgpack-native values; the
world loop sends each on the IPC (Pupil Remote clients see them) and the Recorder writes ``<key>.pldata``.

=========================== ================================ ================================================
events key (``.pldata`` file) topic                            body
=========================== ================================ ================================================
``gazerobot_goal``          ``gazerobot.goal``               a ``GoalPose``'s wire body + ``sent``, ``not_sent``
``gazerobot_command``       ``gazerobot.command``            an ``ArmCommand``'s wire body + ``sent``, ``not_sent``
``gazerobot_eye_status``    ``gazerobot.eye_status``         an ``EyeStatus``'s wire body
``gazerobot_headset_pose``  ``gazerobot.headset_pose``       a ``HeadsetPose``'s wire body
``gazerobot_refusal``       ``gazerobot.refusal``            ``reason``, ``source`` (``pipeline`` or ``plugin``)
``gazerobot_eye_openness``  ``gazerobot_eye_openness.<eye>`` ``OpennessSample.to_dict()`` (the recorded copy)
=========================== ================================ ================================================

File names and topics are those the replay writes (``pupil_plugin.replay``), so Player and the replay read both
alike — except the recorded openness's topic, which must not be the eye plugin's IPC topic: Capture republishes
every ``events`` datum on the IPC, and the world plugin would receive its own copies forever.

The eye-process plugin publishes on ``gazerobot.eye_openness.<eye id>``: not ``pupil…`` (the gaze mappers would
consume it) nor ``gaze…``, and not the recorded topic either, or the world plugin would receive its own copies.
Message bodies are exactly the Zenoh wire bodies (``shared.codec``), so one decoder reads both.

Pure module: msgpack and the shared codec.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import msgpack

from pupil_plugin.core.eye_openness import NoOpenness, OpennessSample
from shared import codec
from shared.messages import ArmCommand, EyeStatus, GoalPose, HeadsetPose

__all__ = [
    "OPENNESS_IPC_PREFIX",
    "OPENNESS_KEY",
    "GOAL_KEY",
    "COMMAND_KEY",
    "EYE_STATUS_KEY",
    "HEADSET_POSE_KEY",
    "REFUSAL_KEY",
    "EVENT_KEYS",
    "TOPICS",
    "InvalidOpenness",
    "openness_ipc_topic",
    "openness_ipc_datum",
    "openness_from_datum",
    "openness_event_datum",
    "message_datum",
    "message_from_datum",
    "refusal_datum",
    "plain_datum",
]

OPENNESS_IPC_PREFIX = "gazerobot.eye_openness."
OPENNESS_KEY = "gazerobot_eye_openness"
GOAL_KEY = "gazerobot_goal"
COMMAND_KEY = "gazerobot_command"
EYE_STATUS_KEY = "gazerobot_eye_status"
HEADSET_POSE_KEY = "gazerobot_headset_pose"
REFUSAL_KEY = "gazerobot_refusal"
EVENT_KEYS = (GOAL_KEY, COMMAND_KEY, EYE_STATUS_KEY, HEADSET_POSE_KEY, OPENNESS_KEY, REFUSAL_KEY)
#: events key → topic of its datums
TOPICS = {key: key.replace("gazerobot_", "gazerobot.", 1) for key in EVENT_KEYS if key != OPENNESS_KEY}
_MESSAGE_KEYS = {GoalPose: GOAL_KEY, ArmCommand: COMMAND_KEY, EyeStatus: EYE_STATUS_KEY, HeadsetPose: HEADSET_POSE_KEY}
_SERIALIZED_DICT_EXT = 13  # Pupil Player's Serialized_Dict nested inside a datum


@dataclass(frozen=True)
class InvalidOpenness:
    """An IPC or recorded datum that is not a usable openness sample (falsy), with the reason."""

    reason: str

    def __bool__(self) -> bool:
        return False


def openness_ipc_topic(eye_id: int) -> str:
    return f"{OPENNESS_IPC_PREFIX}{int(eye_id)}"


def openness_ipc_datum(result: OpennessSample | NoOpenness, *, eye_id: int, t_pupil_s: float) -> dict:
    """What the eye plugin's ``detect()`` returns: always a msgpack-native dict with a topic, valid or not."""
    t = float(t_pupil_s) if isinstance(t_pupil_s, (int, float)) and math.isfinite(t_pupil_s) else 0.0
    base = {"topic": openness_ipc_topic(eye_id), "timestamp": t, "eye_id": int(eye_id)}
    if isinstance(result, OpennessSample):
        return {**base, **result.to_dict(), "valid": True}
    reason = result.reason if isinstance(result, NoOpenness) else str(result)
    return {**base, "valid": False, "reason": reason[:300]}


def openness_from_datum(datum) -> OpennessSample | InvalidOpenness:
    """An openness sample from an IPC or recorded datum (``valid`` false → :class:`InvalidOpenness`)."""
    if not isinstance(datum, Mapping):
        return InvalidOpenness(f"openness datum must be a mapping, got {type(datum).__name__}")
    if datum.get("valid") is False:
        return InvalidOpenness(str(datum.get("reason", "no openness"))[:300])
    try:
        return OpennessSample.from_dict(datum)
    except ValueError as exc:
        return InvalidOpenness(str(exc)[:300])


def openness_event_datum(sample: OpennessSample) -> dict:
    """The recorded copy of an openness sample (``events["eye_openness"]``)."""
    return {"topic": f"{OPENNESS_KEY}.{sample.eye_id}", "timestamp": float(sample.t_pupil_s), **sample.to_dict()}


def message_datum(message, t_pupil_s: float, **extra) -> dict:
    """A message as an events datum: its stream's topic, ``timestamp`` = ``t_pupil_s``, its wire body, then
    ``extra`` (msgpack-native values)."""
    topic = TOPICS[_MESSAGE_KEYS[type(message)]]
    body = msgpack.unpackb(codec.encode(message), raw=False)["body"]
    return {"topic": topic, "timestamp": float(t_pupil_s), **body, **extra}


def message_from_datum(datum: Mapping, message_type: type):
    """Inverse of :func:`message_datum` (extra keys ignored); raises ``shared.codec.DecodeError``."""
    names = [spec.name for spec in codec.SCHEMAS[codec.type_name_of(message_type)]]
    missing = [n for n in names if n not in datum]
    if missing:
        raise codec.DecodeError(f"datum lacks {', '.join(missing)}", message_type=codec.type_name_of(message_type))
    body = {n: plain_datum(datum[n]) for n in names}
    envelope = {"type": codec.type_name_of(message_type), "v": codec.WIRE_VERSION, "body": body}
    return codec.decode(msgpack.packb(envelope, use_bin_type=True), expected=message_type)


def refusal_datum(reason: str, t_pupil_s: float, *, source: str) -> dict:
    return {"topic": TOPICS[REFUSAL_KEY], "timestamp": float(t_pupil_s), "reason": str(reason)[:1000],
            "source": source}


def _ext_hook(code: int, data: bytes):
    if code == _SERIALIZED_DICT_EXT:
        return msgpack.unpackb(data, raw=False, strict_map_key=False, ext_hook=_ext_hook)
    return msgpack.ExtType(code, data)


def plain_datum(value):
    """Plain dicts, lists and scalars from Pupil's datum types.

    Capture hands plugins plain dicts; Player hands out ``file_methods.Serialized_Dict`` (not a Mapping: no
    ``in``, no iteration) whose nested dicts are read-only ``MappingProxyType`` s and whose lists are tuples.
    """
    serialized = getattr(value, "serialized", None)
    if isinstance(serialized, bytes):
        return plain_datum(msgpack.unpackb(serialized, raw=False, strict_map_key=False, ext_hook=_ext_hook))
    if isinstance(value, Mapping):
        return {k: plain_datum(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [plain_datum(v) for v in value]
    return value
