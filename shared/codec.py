"""The one wire codec for ``shared.messages``: versioned msgpack, strict decoding.

Every message travels as a msgpack map with exactly three keys, in this order::

    {"type": "goal_pose", "v": 1, "body": {<every field of the dataclass, in declaration order>}}

Field wire types follow the dataclass annotations: ``int`` → msgpack int, ``float`` → float64 (an int is
accepted when decoding), ``str`` → str, ``bool`` → bool, ``tuple[float, ...]`` → array of that many numbers,
enums → their string value. ``docs/messages.md`` is the specification for non-Python clients.

Decoding never trusts the input: size is checked before unpacking, msgpack's own container limits stop huge
arrays or strings early, and every field is type-checked before the dataclass validates values (finite
numbers, unit quaternions, ranges). Anything wrong raises ``DecodeError`` naming the field and the reason;
no other exception leaves ``decode`` for any bytes input.
"""

from __future__ import annotations

import enum
import typing
from dataclasses import dataclass, fields

import msgpack

from shared.messages import MESSAGE_TYPES, MessageError

__all__ = [
    "WIRE_VERSION",
    "SUPPORTED_VERSIONS",
    "DEFAULT_MAX_BYTES",
    "ENVELOPE_KEYS",
    "UNPACK_LIMITS",
    "MAX_REASON_CHARS",
    "MAX_FIELD_CHARS",
    "DecodeError",
    "FieldSpec",
    "SCHEMAS",
    "encode",
    "decode",
    "type_name_of",
]

#: Version of the envelope and of every body schema. Any change to any message's fields bumps it.
WIRE_VERSION = 1
SUPPORTED_VERSIONS = frozenset({WIRE_VERSION})

#: Largest accepted payload. The biggest legal message (an ArmState with two 1024-character texts of
#: 4-byte UTF-8) is about 8.5 KiB, so 16 KiB leaves room without letting a flood of large frames through.
DEFAULT_MAX_BYTES = 16 * 1024

ENVELOPE_KEYS = ("type", "v", "body")
#: ``DecodeError.reason`` and ``.field`` never exceed these lengths (characters).
MAX_REASON_CHARS = 512
MAX_FIELD_CHARS = 128

# Container limits handed to msgpack so it refuses oversize items while parsing, before allocating them.
# Strings: 1024 characters of at most 4 UTF-8 bytes (the longest text a message allows). Arrays: the longest
# vector is a quaternion. Maps: the largest body has 14 fields. No binary or extension types exist.
UNPACK_LIMITS = dict(
    max_str_len=4 * 1024,
    max_bin_len=0,
    max_array_len=8,
    max_map_len=32,
    max_ext_len=0,
)


class DecodeError(ValueError):
    """A payload is not a valid message.

    Attributes
    ----------
    field : str or None
        What was wrong: an envelope key (``"type"``, ``"v"``, ``"body"``), a body field name, or ``None``
        when the payload as a whole is at fault (too large, not msgpack, not a map).
    reason : str
        Why, in words a log reader understands; at most ``MAX_REASON_CHARS`` characters (a name longer than
        ``MAX_FIELD_CHARS`` in ``field`` is cut the same way).
    message_type : str or None
        The envelope's ``type`` when it was readable and known.
    """

    def __init__(self, reason: str, *, field: str | None = None, message_type: str | None = None):
        # Bounded so that a refusal can always quote them (GoalRefusal.reason holds at most 1024 characters).
        self.field = None if field is None else _shorten(field, MAX_FIELD_CHARS)
        self.reason = _shorten(reason, MAX_REASON_CHARS)
        self.message_type = message_type
        if self.field is None:
            where = "payload"
        elif message_type is not None and self.field not in ENVELOPE_KEYS:
            where = f"{message_type}.{self.field}"
        else:
            where = self.field
        super().__init__(f"{where}: {self.reason}")


def _shorten(text: str, limit: int) -> str:
    return text if len(text) <= limit else text[: limit - 1] + "…"


@dataclass(frozen=True)
class FieldSpec:
    """How one dataclass field is represented on the wire."""

    name: str
    kind: str  #: "int", "float", "str", "bool", "enum" or "vector"
    length: int = 0  #: number of components of a vector
    enum_type: type[enum.Enum] | None = None

    @property
    def wire_type(self) -> str:
        """The msgpack type as written in ``docs/messages.md``."""
        if self.kind == "float":
            return "float64"
        if self.kind == "vector":
            return f"array[{self.length}] of float64"
        if self.kind == "enum":
            return "str enum"
        return self.kind


def _spec_from_annotation(name: str, annotation) -> FieldSpec:
    if annotation is bool:
        return FieldSpec(name, "bool")
    if annotation is int:
        return FieldSpec(name, "int")
    if annotation is float:
        return FieldSpec(name, "float")
    if annotation is str:
        return FieldSpec(name, "str")
    if isinstance(annotation, type) and issubclass(annotation, enum.Enum):
        return FieldSpec(name, "enum", enum_type=annotation)
    args = typing.get_args(annotation)
    if typing.get_origin(annotation) is tuple and args and all(a is float for a in args):
        return FieldSpec(name, "vector", length=len(args))
    raise TypeError(f"the codec has no wire form for field {name!r} of type {annotation!r}")


def _schema_of(message_type: type) -> tuple[FieldSpec, ...]:
    hints = typing.get_type_hints(message_type)
    return tuple(_spec_from_annotation(f.name, hints[f.name]) for f in fields(message_type))


#: Body schema of every message type, keyed by its wire ``type`` name; fields in declaration order.
SCHEMAS: dict[str, tuple[FieldSpec, ...]] = {name: _schema_of(cls) for name, cls in MESSAGE_TYPES.items()}
_NAME_BY_TYPE: dict[type, str] = {cls: name for name, cls in MESSAGE_TYPES.items()}


def type_name_of(message_type: type) -> str:
    """The wire ``type`` name of a message class (``GoalPose`` → ``"goal_pose"``)."""
    try:
        return _NAME_BY_TYPE[message_type]
    except KeyError:
        raise TypeError(f"{message_type!r} is not a message type; known: {sorted(MESSAGE_TYPES)}") from None


# --- encoding ---------------------------------------------------------------------------------------


def _wire_value(value):
    if isinstance(value, enum.Enum):
        return value.value
    if isinstance(value, tuple):
        return list(value)
    return value


def encode(message) -> bytes:
    """Encode a message dataclass into its msgpack envelope.

    The output is deterministic: equal messages give identical bytes (fixed key order, floats always as
    float64, ints in their shortest msgpack form).

    Raises
    ------
    TypeError
        ``message`` is not an instance of one of ``shared.messages.MESSAGE_TYPES``.
    """
    name = type_name_of(type(message))
    body = {spec.name: _wire_value(getattr(message, spec.name)) for spec in SCHEMAS[name]}
    return msgpack.packb({"type": name, "v": WIRE_VERSION, "body": body}, use_bin_type=True)


# --- decoding ---------------------------------------------------------------------------------------


class _DuplicateKey(ValueError):
    pass


def _unique_map(pairs):
    result = dict(pairs)
    if len(result) != len(pairs):
        seen = set()
        for key, _ in pairs:
            if key in seen:
                raise _DuplicateKey(f"map key {key!r} appears more than once")
            seen.add(key)
    return result


def _wire_name(value) -> str:
    """msgpack's name for the type of an unpacked value, for error messages."""
    if value is None:
        return "nil"
    if isinstance(value, bool):
        return "bool"
    if isinstance(value, int):
        return "int"
    if isinstance(value, float):
        return "float"
    if isinstance(value, str):
        return "str"
    if isinstance(value, (bytes, bytearray)):
        return "bin"
    if isinstance(value, list):
        return "array"
    if isinstance(value, dict):
        return "map"
    return "ext"


def _is_number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _check_wire_field(spec: FieldSpec, value, message_type: str):
    """Return the field value in the form the dataclass expects, or raise DecodeError."""

    def fail(reason: str):
        raise DecodeError(reason, field=spec.name, message_type=message_type)

    kind = spec.kind
    if kind == "bool":
        if not isinstance(value, bool):
            fail(f"expected bool, got {_wire_name(value)}")
        return value
    if kind == "int":
        if isinstance(value, bool) or not isinstance(value, int):
            fail(f"expected int, got {_wire_name(value)}")
        return value
    if kind == "float":
        if not _is_number(value):
            fail(f"expected float64 or int, got {_wire_name(value)}")
        return float(value)
    if kind in ("str", "enum"):
        if not isinstance(value, str):
            fail(f"expected str, got {_wire_name(value)}")
        return value
    # vector
    if not isinstance(value, list):
        fail(f"expected array of {spec.length} numbers, got {_wire_name(value)}")
    if len(value) != spec.length:
        fail(f"expected array of {spec.length} numbers, got {len(value)} elements")
    for i, component in enumerate(value):
        if not _is_number(component):
            fail(f"element {i}: expected float64 or int, got {_wire_name(component)}")
    return tuple(float(c) for c in value)


def _check_keys(found: dict, required: tuple[str, ...], *, what: str, message_type: str | None):
    missing = [k for k in required if k not in found]
    if missing:
        raise DecodeError(f"missing {what}", field=missing[0], message_type=message_type)
    extra = [k for k in found if k not in required]
    if extra:
        name = extra[0] if isinstance(extra[0], str) else repr(extra[0])
        raise DecodeError(f"unknown {what}; expected only {', '.join(required)}", field=name,
                          message_type=message_type)


def decode(data: bytes, *, expected: type | None = None, max_bytes: int = DEFAULT_MAX_BYTES):
    """Decode one msgpack envelope into a validated message dataclass.

    Parameters
    ----------
    data : bytes, bytearray or memoryview
        One complete payload; trailing bytes are an error.
    expected : type, optional
        A message class; a payload of any other type is refused.
    max_bytes : int
        Payloads longer than this are refused before they are parsed.

    Returns
    -------
    One of ``shared.messages.MESSAGE_TYPES``' classes.

    Raises
    ------
    DecodeError
        For every way ``data`` can be wrong; ``.field`` and ``.reason`` say how.
    TypeError
        ``data`` is not bytes-like or ``expected`` is not a message class (bugs of the caller).
    """
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise TypeError(f"decode needs bytes, got {type(data).__name__}")
    expected_name = None if expected is None else type_name_of(expected)
    size = memoryview(data).nbytes
    if size > max_bytes:
        raise DecodeError(f"{size} bytes exceeds the limit of {max_bytes}")
    if isinstance(data, memoryview):
        data = data.tobytes()  # msgpack reads only contiguous single-byte buffers

    try:
        envelope = msgpack.unpackb(
            data, raw=False, strict_map_key=True, object_pairs_hook=_unique_map, **UNPACK_LIMITS
        )
    except _DuplicateKey as e:
        raise DecodeError(str(e)) from None
    except (ValueError, msgpack.UnpackException) as e:
        # FormatError, StackError (nesting), ExtraData (trailing bytes), the size limits, binary or extension
        # items and bad UTF-8 all surface as ValueErrors; their text says which.
        detail = str(e) or type(e).__name__
        raise DecodeError(f"not one valid msgpack document of this format: {detail}") from None

    if not isinstance(envelope, dict):
        raise DecodeError(f"expected a map envelope, got {_wire_name(envelope)}")
    _check_keys(envelope, ENVELOPE_KEYS, what="envelope key", message_type=None)

    type_name = envelope["type"]
    if not isinstance(type_name, str):
        raise DecodeError(f"expected str, got {_wire_name(type_name)}", field="type")
    if type_name not in MESSAGE_TYPES:
        raise DecodeError(f"unknown message type {type_name!r}; known: {', '.join(MESSAGE_TYPES)}", field="type")
    if expected_name is not None and type_name != expected_name:
        raise DecodeError(f"expected {expected_name}, got {type_name}", field="type", message_type=type_name)

    version = envelope["v"]
    if isinstance(version, bool) or not isinstance(version, int):
        raise DecodeError(f"expected int, got {_wire_name(version)}", field="v", message_type=type_name)
    if version not in SUPPORTED_VERSIONS:
        raise DecodeError(
            f"unsupported version {version}; this decoder reads {sorted(SUPPORTED_VERSIONS)}",
            field="v",
            message_type=type_name,
        )

    body = envelope["body"]
    if not isinstance(body, dict):
        raise DecodeError(f"expected map, got {_wire_name(body)}", field="body", message_type=type_name)
    schema = SCHEMAS[type_name]
    _check_keys(body, tuple(spec.name for spec in schema), what=f"field of {type_name} v{version}",
                message_type=type_name)

    values = {spec.name: _check_wire_field(spec, body[spec.name], type_name) for spec in schema}
    try:
        return MESSAGE_TYPES[type_name](**values)
    except MessageError as e:
        raise DecodeError(e.problem, field=e.field, message_type=type_name) from None
