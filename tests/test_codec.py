"""shared.codec: every message round-trips; decoding is strict and only ever raises DecodeError.

The oracle for the wire layout is plain ``msgpack.packb``/``unpackb`` of hand-written maps; the fuzz tests feed
random bytes, random msgpack documents, and byte- and value-level mutations of valid encodings.
``CODEC_FUZZ_EXAMPLES`` (default 300) sets how many inputs each fuzz test tries.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import msgpack
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from shared import codec
from shared.codec import DEFAULT_MAX_BYTES, WIRE_VERSION, DecodeError, decode, encode
from shared.messages import (
    MESSAGE_TYPES,
    ArmCommand,
    ArmMode,
    ArmState,
    CommandKind,
    EyeStatus,
    GoalMethod,
    GoalPose,
    GoalRefusal,
    HeadsetPose,
    field_names,
)

FUZZ = settings(max_examples=int(os.environ.get("CODEC_FUZZ_EXAMPLES", "300")), deadline=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])

# --- strategies, one per message type, written from the dataclass docs -------------------------------

i64 = st.integers(0, 2**63 - 1)
finite = st.floats(-1e6, 1e6, allow_nan=False, allow_infinity=False)
unit = st.floats(0.0, 1.0)
vec3 = st.tuples(finite, finite, finite)
ids = st.text(min_size=1, max_size=128)
texts = st.text(max_size=1024)


def _unit_vectors(n):
    return (st.tuples(*[st.floats(-1, 1) for _ in range(n)])
            .filter(lambda v: math.sqrt(sum(c * c for c in v)) > 1e-3)
            .map(lambda v: tuple(c / math.sqrt(sum(x * x for x in v)) for c in v)))


quats = _unit_vectors(4)

STRATEGIES = {
    GoalPose: st.builds(GoalPose, sequence=i64, t_unix_ns=i64, position_m=vec3, orientation_wxyz=quats,
                        method=st.sampled_from(GoalMethod), target_id=ids, quality=unit,
                        ttl_ms=st.integers(1, 2**63 - 1), tracker_id=ids),
    EyeStatus: st.builds(EyeStatus, t_pupil_s=finite, t_unix_ns=i64, confidence=unit, gaze_normal=_unit_vectors(3),
                         eye_center_m=vec3, is_closed=st.booleans(), blink=st.booleans(), double_blink=st.booleans(),
                         is_fixating=st.booleans(), dispersion=st.floats(0, 1e3), openness=unit,
                         command=st.booleans(), tracker_id=ids),
    HeadsetPose: st.builds(HeadsetPose, t_pupil_s=finite, t_unix_ns=i64, valid=st.just(True), position_m=vec3,
                           orientation_wxyz=quats, method=ids, markers_used=st.integers(0, 1000),
                           residual_rms_m=st.floats(0, 1), reason=texts, tracker_id=ids)
    | st.builds(HeadsetPose, t_pupil_s=finite, t_unix_ns=i64, valid=st.just(False),
                reason=st.text(min_size=1, max_size=1024)),
    ArmState: st.builds(ArmState, t_unix_ns=i64, robot_id=ids, backend=ids, mode=st.sampled_from(ArmMode),
                        connected=st.booleans(), position_m=vec3, orientation_wxyz=quats,
                        fingers=st.tuples(*[st.floats(0, 6800)] * 3), goal_sequence=st.integers(-1, 2**63 - 1),
                        goal_reached=st.booleans(), tracker_alive=st.booleans(), last_refusal=texts, detail=texts),
    ArmCommand: st.builds(ArmCommand, sequence=i64, t_unix_ns=i64, kind=st.sampled_from(CommandKind),
                          ttl_ms=st.integers(1, 10**6), tracker_id=ids),
    GoalRefusal: st.builds(GoalRefusal, t_unix_ns=i64, robot_id=ids, sequence=st.integers(-1, 2**63 - 1),
                           check=ids, reason=st.text(min_size=1, max_size=1024), tracker_id=ids),
}
any_message = st.one_of(*STRATEGIES.values())

GOAL = GoalPose(sequence=5, t_unix_ns=1_700_000_000_000_000_000, position_m=(0.4, -0.2, 0.3),
                orientation_wxyz=(0.0, 1.0, 0.0, 0.0), method="closest_marker", target_id="marker:7", quality=0.75)


def envelope_of(message) -> dict:
    """Hand-built wire form, independent of the codec: the oracle for the layout."""
    name = {cls: n for n, cls in MESSAGE_TYPES.items()}[type(message)]
    body = {}
    for f in field_names(type(message)):
        v = getattr(message, f)
        body[f] = v.value if hasattr(v, "value") else list(v) if isinstance(v, tuple) else v
    return {"type": name, "v": 1, "body": body}


def pack(obj) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


def goal_envelope(**body_changes) -> dict:
    env = envelope_of(GOAL)
    env["body"].update(body_changes)
    return env


def refused(data, **kwargs) -> DecodeError:
    with pytest.raises(DecodeError) as info:
        decode(data, **kwargs)
    return info.value


def test_every_message_type_has_a_strategy():
    assert set(STRATEGIES) == set(MESSAGE_TYPES.values())


def test_wire_version_and_error_type():
    assert WIRE_VERSION == 1
    assert issubclass(DecodeError, ValueError)


# --- round trip, layout, determinism -----------------------------------------------------------------


@pytest.mark.parametrize("cls", list(STRATEGIES))
def test_round_trip(cls):
    @settings(max_examples=100, deadline=None)
    @given(STRATEGIES[cls])
    def check(message):
        data = encode(message)
        assert decode(data) == message
        assert decode(data, expected=cls) == message
        assert len(data) <= DEFAULT_MAX_BYTES

    check()


@given(any_message)
@settings(max_examples=200, deadline=None)
def test_encoding_matches_hand_built_envelope_and_is_deterministic(message):
    data = encode(message)
    assert data == pack(envelope_of(message))
    unpacked = msgpack.unpackb(data, raw=False)
    assert list(unpacked) == ["type", "v", "body"]
    assert list(unpacked["body"]) == list(field_names(type(message)))
    assert encode(decode(data)) == data
    assert encode(type(message)(**{f: getattr(message, f) for f in field_names(type(message))})) == data


def test_floats_are_always_float64_ints_shortest():
    data = encode(GoalPose(**{**{f: getattr(GOAL, f) for f in field_names(GoalPose)}, "quality": 1}))
    assert bytes.fromhex("a7") + b"quality" + bytes.fromhex("cb3ff0000000000000") in data  # 1 → float64 1.0
    assert b"\xa8sequence\x05" in data  # positive fixint


def test_largest_legal_message_fits_the_default_limit():
    big = ArmState(t_unix_ns=2**63 - 1, robot_id="r" * 128, backend="b" * 128, mode="fault", connected=False,
                   position_m=(-1e308,) * 3, orientation_wxyz=(1, 0, 0, 0), fingers=(1e308,) * 3,
                   goal_sequence=2**63 - 1, last_refusal="𝄞" * 1024, detail="𝄞" * 1024)
    data = encode(big)
    assert len(data) <= DEFAULT_MAX_BYTES
    assert decode(data) == big


def test_decode_accepts_bytes_like():
    data = encode(GOAL)
    assert decode(bytearray(data)) == GOAL
    assert decode(memoryview(data)) == GOAL


def test_encode_and_decode_reject_non_messages_as_bugs():
    with pytest.raises(TypeError):
        encode({"type": "goal_pose"})
    with pytest.raises(TypeError):
        decode("not bytes")
    with pytest.raises(TypeError):
        decode(encode(GOAL), expected=dict)


# --- every way a payload can be wrong ---------------------------------------------------------------


def test_oversize_is_refused_before_parsing(monkeypatch):
    def must_not_parse(*args, **kwargs):
        raise AssertionError("unpackb called on an oversize payload")

    monkeypatch.setattr(codec.msgpack, "unpackb", must_not_parse)
    e = refused(b"\x00" * (DEFAULT_MAX_BYTES + 1))
    assert e.field is None and "exceeds the limit" in e.reason
    e = refused(encode(GOAL), max_bytes=10)
    assert str(len(encode(GOAL))) in e.reason


@pytest.mark.parametrize("data", [b"", b"\xc1", b"\x92\x01", encode(GOAL)[:-1], encode(GOAL) + b"\x00",
                                  b"\xa2\xff\xfe", b"\x91" * 5000])
def test_not_one_valid_msgpack_object(data):
    e = refused(data, max_bytes=10**6)
    assert e.field is None and "msgpack" in e.reason


@pytest.mark.parametrize("obj", [[1, 2], "goal_pose", 3, None, 1.5, True, b""])
def test_envelope_must_be_a_map(obj):
    e = refused(pack(obj))
    assert e.field is None and "map" in e.reason


def test_envelope_keys_exact():
    env = goal_envelope()
    del env["v"]
    assert refused(pack(env)).field == "v"
    e = refused(pack({**goal_envelope(), "extra": 1}))
    assert e.field == "extra" and "unknown envelope key" in e.reason


def test_duplicate_keys_are_refused():
    # A map with "v" twice: parsers that keep the first or the last value would disagree.
    raw = pack(goal_envelope())
    assert raw[0] == 0x83
    dup = b"\x84" + raw[1:] + pack("v") + pack(2)
    e = refused(dup)
    assert "'v'" in e.reason and "more than once" in e.reason


def test_non_string_map_keys_are_refused():
    assert "msgpack" in refused(pack({1: 2})).reason
    env = goal_envelope()
    env["body"][7] = 1
    refused(pack(env))


@pytest.mark.parametrize("type_value,reason", [("goal", "unknown message type"), (1, "expected str"),
                                               (None, "expected str"), (["goal_pose"], "expected str")])
def test_type_must_be_known(type_value, reason):
    e = refused(pack({**goal_envelope(), "type": type_value}))
    assert e.field == "type" and reason in e.reason


def test_expected_type_mismatch():
    e = refused(encode(GOAL), expected=ArmCommand)
    assert e.field == "type" and e.reason == "expected arm_command, got goal_pose" and e.message_type == "goal_pose"


@pytest.mark.parametrize("version,reason", [(2, "unsupported version 2"), (0, "unsupported version 0"),
                                            (-1, "unsupported"), (True, "expected int"), (1.0, "expected int"),
                                            ("1", "expected int")])
def test_version_must_be_supported(version, reason):
    e = refused(pack({**goal_envelope(), "v": version}))
    assert e.field == "v" and reason in e.reason and e.message_type == "goal_pose"


@pytest.mark.parametrize("body", [[1, 2], "x", None, 3])
def test_body_must_be_a_map(body):
    e = refused(pack({**goal_envelope(), "body": body}))
    assert e.field == "body" and "expected map" in e.reason


@pytest.mark.parametrize("name", field_names(GoalPose))
def test_every_field_is_required_even_with_a_default(name):
    env = goal_envelope()
    del env["body"][name]
    e = refused(pack(env))
    assert (e.field, e.message_type) == (name, "goal_pose") and "missing" in e.reason
    assert str(e).startswith(f"goal_pose.{name}: missing")


def test_unknown_extra_field():
    e = refused(pack(goal_envelope(priority=1)))
    assert e.field == "priority" and "unknown field of goal_pose v1" in e.reason


@pytest.mark.parametrize("name,value,reason", [
    ("sequence", True, "expected int, got bool"),
    ("sequence", 5.0, "expected int, got float"),
    ("sequence", "5", "expected int, got str"),
    ("sequence", -1, ">= 0"),
    ("sequence", 2**64 - 1, "64-bit"),
    ("quality", False, "expected float64 or int, got bool"),
    ("quality", "0.5", "expected float64 or int, got str"),
    ("quality", [0.5], "expected float64 or int, got array"),
    ("quality", {"v": 0.5}, "expected float64 or int, got map"),
    ("quality", None, "got nil"),
    ("quality", math.nan, "finite"),
    ("quality", math.inf, "finite"),
    ("quality", 1.5, "<= 1.0"),
    ("target_id", 7, "expected str, got int"),
    ("target_id", ["marker:7"], "expected str, got array"),
    ("target_id", b"", "expected str, got bin"),
    ("target_id", "", "empty"),
    ("method", "teleport", "must be one of gaze_intersection, closest_marker"),
    ("method", 0, "expected str, got int"),
    ("position_m", [0.1, 0.2], "expected array of 3 numbers, got 2 elements"),
    ("position_m", [0.1, 0.2, 0.3, 0.4], "got 4 elements"),
    ("position_m", [0.1, True, 0.3], "element 1: expected float64 or int, got bool"),
    ("position_m", [0.1, [0.2], 0.3], "element 1: expected float64 or int, got array"),
    ("position_m", [0.1, "0.2", 0.3], "element 1: expected float64 or int, got str"),
    ("position_m", [0.1, -math.inf, 0.3], "component 1 must be finite"),
    ("position_m", {"x": 1}, "expected array of 3 numbers, got map"),
    ("position_m", 0.1, "expected array of 3 numbers, got float"),
    ("orientation_wxyz", [1.0, 1.0, 0.0, 0.0], "unit quaternion"),
    ("orientation_wxyz", [0, 0, 0, 0], "unit quaternion"),
    ("orientation_wxyz", [1, 0, 0, math.nan], "finite"),
    ("frame_id", "camera", "must be 'world'"),
    ("ttl_ms", 0, ">= 1"),
])
def test_field_errors_name_field_and_reason(name, value, reason):
    e = refused(pack(goal_envelope(**{name: value})))
    assert e.field == name, e
    assert reason in e.reason, e
    assert e.message_type == "goal_pose"


def test_ints_are_accepted_for_floats():
    message = decode(pack(goal_envelope(quality=1, position_m=[1, 0, -2], orientation_wxyz=[0, 0, 1, 0])))
    assert message.quality == 1.0 and type(message.quality) is float
    assert message.position_m == (1.0, 0.0, -2.0)


def test_float32_on_the_wire_is_accepted():
    data = msgpack.packb(goal_envelope(quality=0.5), use_single_float=True)
    assert decode(data).quality == 0.5


def test_bool_fields_are_bools_only():
    env = envelope_of(EyeStatus(t_pupil_s=1.0, t_unix_ns=1, confidence=1.0, gaze_normal=(0, 0, 1),
                                eye_center_m=(0, 0, 0), is_closed=False, blink=True, double_blink=False,
                                is_fixating=False, dispersion=0.0))
    env["body"]["blink"] = 0
    e = refused(pack(env))
    assert e.field == "blink" and e.reason == "expected bool, got int"


def test_headset_pose_invalid_without_reason():
    env = envelope_of(HeadsetPose(t_pupil_s=1.0, t_unix_ns=1, valid=False, reason="no markers"))
    env["body"]["reason"] = ""
    assert refused(pack(env)).field == "reason"


@pytest.mark.parametrize("header,reason", [
    (b"\xdd\xff\xff\xff\xff", "max_array_len"),  # array32 claiming 4 G elements, no data
    (b"\xdb\xff\xff\xff\xff", "incomplete"),  # str32 claiming 4 GB: refused without allocating
    (b"\xdb\x00\x00\x10\x01" + b"x" * 4097, "max_str_len"),
    (b"\xdf\xff\xff\xff\xff", "max_map_len"),
    (b"\xc6\x00\x00\x00\x01x", "max_bin_len"),
    (b"\xd4\x01\x00", "max_ext_len"),  # fixext1
])
def test_huge_containers_are_refused_while_parsing(header, reason):
    e = refused(header, max_bytes=10**6)
    assert e.field is None and reason in e.reason


@pytest.mark.parametrize("name,value", [("position_m", [0.0] * 100), ("target_id", "x" * 5000),
                                        ("target_id", "x" * 129)])
def test_huge_values_inside_a_valid_envelope(name, value):
    e = refused(pack(goal_envelope(**{name: value})), max_bytes=10**6)
    assert e.field in (None, name)


def test_error_texts_are_bounded_so_a_refusal_can_quote_them():
    long_type = refused(pack({**goal_envelope(), "type": "x" * 4000}), max_bytes=10**6)
    long_key = refused(pack(goal_envelope(**{"k" * 4000: 1})), max_bytes=10**6)
    long_enum = refused(pack(goal_envelope(method="m" * 4000)), max_bytes=10**6)
    assert long_type.reason.endswith("…") and long_enum.reason.endswith("…")
    assert long_key.field == "k" * 127 + "…"
    for e in (long_type, long_key, long_enum):
        assert len(e.reason) <= codec.MAX_REASON_CHARS
        GoalRefusal(t_unix_ns=1, robot_id="arm1", sequence=-1, check="decode", reason=str(e))


def test_non_contiguous_and_multibyte_buffers():
    data = encode(GOAL)
    interleaved = bytes(b for byte in data for b in (byte, 0))
    assert decode(memoryview(interleaved)[::2]) == GOAL
    assert "msgpack" in refused(memoryview(bytearray(16)).cast("d")).reason


def test_ext_and_timestamp_types_are_refused():
    refused(pack(goal_envelope(t_unix_ns=msgpack.Timestamp(1, 0))))
    e = refused(pack(goal_envelope(target_id=msgpack.ExtType(1, b""))))
    assert e.field == "target_id" and "got ext" in e.reason


def test_error_message_format():
    e = refused(pack(goal_envelope(quality=2.0)))
    assert str(e) == "goal_pose.quality: must be <= 1.0, got 2.0"
    assert str(refused(b"")).startswith("payload: ")
    assert str(refused(pack({**goal_envelope(), "v": 9}))).startswith("v: unsupported version 9")


# --- fuzzing: nothing but DecodeError ever escapes ---------------------------------------------------


def decodes_or_refuses(data: bytes):
    try:
        message = decode(data)
    except DecodeError as e:
        assert isinstance(e.reason, str) and 0 < len(e.reason) <= codec.MAX_REASON_CHARS
        assert e.field is None or (isinstance(e.field, str) and len(e.field) <= codec.MAX_FIELD_CHARS)
        return None
    assert type(message) in MESSAGE_TYPES.values()
    assert decode(encode(message)) == message
    return message


@FUZZ
@given(st.binary(max_size=600))
def test_fuzz_random_bytes(data):
    decodes_or_refuses(data)


@FUZZ
@given(st.data())
def test_fuzz_byte_mutations_of_valid_encodings(data):
    raw = bytearray(encode(data.draw(any_message)))
    for _ in range(data.draw(st.integers(1, 6))):
        op = data.draw(st.sampled_from(["flip", "set", "insert", "delete", "truncate", "duplicate"]))
        i = data.draw(st.integers(0, max(len(raw) - 1, 0)))
        if op == "flip" and raw:
            raw[i] ^= 1 << data.draw(st.integers(0, 7))
        elif op == "set" and raw:
            raw[i] = data.draw(st.integers(0, 255))
        elif op == "insert":
            raw[i:i] = data.draw(st.binary(min_size=1, max_size=8))
        elif op == "delete":
            del raw[i:i + data.draw(st.integers(1, 8))]
        elif op == "truncate":
            del raw[i:]
        elif op == "duplicate":
            raw[i:i] = raw[i:i + data.draw(st.integers(1, 16))]
    decodes_or_refuses(bytes(raw))


msgpack_leaves = (st.none() | st.booleans() | st.integers(-2**63, 2**64 - 1) | st.floats() | st.text(max_size=40)
                  | st.binary(max_size=10))


def _msgpack_containers(children):
    return st.lists(children, max_size=6) | st.dictionaries(st.text(max_size=12), children, max_size=6)


msgpack_values = st.recursive(msgpack_leaves, _msgpack_containers, max_leaves=25)
small_msgpack_values = st.recursive(msgpack_leaves, _msgpack_containers, max_leaves=4)


@FUZZ
@given(msgpack_values)
def test_fuzz_random_msgpack_documents(obj):
    decodes_or_refuses(pack(obj))


@FUZZ
@given(st.data())
def test_fuzz_random_envelopes(data):
    name = data.draw(st.sampled_from(sorted(MESSAGE_TYPES)) | st.text(max_size=12))
    body = data.draw(st.dictionaries(st.sampled_from(sum((field_names(c) for c in MESSAGE_TYPES.values()), ()))
                                     | st.text(max_size=8), small_msgpack_values, max_size=16))
    decodes_or_refuses(pack({"type": name, "v": data.draw(st.sampled_from([1, 1, 2, 0, True])), "body": body}))


@FUZZ
@given(st.data())
def test_fuzz_one_field_replaced(data):
    message = data.draw(any_message)
    env = envelope_of(message)
    name = data.draw(st.sampled_from(list(env["body"])))
    value = data.draw(msgpack_values)
    env["body"][name] = value
    try:
        decoded = decode(pack(env))
    except DecodeError as e:
        # The error names the changed field, unless msgpack itself refused the value while parsing
        # (binary data, a string or array beyond the limits).
        assert e.field == name or (e.field is None and "msgpack" in e.reason), e
        return
    got = getattr(decoded, name)
    got = got.value if hasattr(got, "value") else list(got) if isinstance(got, tuple) else got
    assert got == value and type(got) in (type(value), float)



# --- docs/messages.md is checked against the code ----------------------------------------------------

DOC = (Path(__file__).resolve().parents[1] / "docs" / "messages.md").read_text()


def doc_block_after(marker: str) -> str:
    """The fenced block that follows an HTML comment marker in the doc."""
    after = DOC[DOC.index(marker):]
    start = after.index("```")
    body_start = after.index("\n", start) + 1
    return after[body_start:after.index("```", body_start)]


def hex_dump(data: bytes) -> str:
    lines = []
    for offset in range(0, len(data), 16):
        chunk = data[offset:offset + 16]
        text = "".join(chr(b) if 32 <= b < 127 else "." for b in chunk)
        lines.append(f"{offset:04x}  {' '.join(f'{b:02x}' for b in chunk):<47}  {text}")
    return "\n".join(lines) + "\n"


def doc_table_rows(heading: str) -> list[list[str]]:
    section = DOC[DOC.index(heading):]
    rows = []
    for line in section.split("\n")[1:]:
        if line.startswith("### ") or line.startswith("## "):
            break
        if line.startswith("|") and not line.startswith("|---"):
            rows.append([cell.strip() for cell in line.strip().strip("|").split(" | ")])
    return rows[1:]  # without the header row


def test_doc_example_runs_and_matches_the_hex_dump():
    namespace: dict = {}
    exec(doc_block_after("<!-- goal-pose-example"), namespace)
    payload = namespace["payload"]
    assert payload == encode(namespace["goal"])
    assert doc_block_after("<!-- goal-pose-hex -->") == hex_dump(payload)
    assert f"# {len(payload)} bytes" in doc_block_after("<!-- goal-pose-example")


def test_doc_hex_dump_is_the_documented_goal_by_plain_msgpack():
    lines = doc_block_after("<!-- goal-pose-hex -->").strip().split("\n")
    data = bytes.fromhex("".join(line[6:53] for line in lines))
    assert msgpack.unpackb(data, raw=False) == {"type": "goal_pose", "v": 1, "body": {
        "sequence": 42, "t_unix_ns": 1767225600000000000, "position_m": [0.45, -0.1, 0.3],
        "orientation_wxyz": [0.0, 1.0, 0.0, 0.0], "method": "closest_marker", "target_id": "marker:7",
        "quality": 0.875, "ttl_ms": 500, "tracker_id": "tracker1", "frame_id": "world"}}
    assert decode(data).sequence == 42


@pytest.mark.parametrize("name", sorted(MESSAGE_TYPES))
def test_doc_field_tables_match_the_codec(name):
    rows = doc_table_rows(f"### {name} ({MESSAGE_TYPES[name].__name__})")
    assert [(row[0].strip("`"), row[1]) for row in rows] == [(s.name, s.wire_type) for s in codec.SCHEMAS[name]]
    for row, spec in zip(rows, codec.SCHEMAS[name]):
        if spec.enum_type is not None:
            assert all(f"`{m.value}`" in row[3] for m in spec.enum_type), row


def test_doc_key_table_matches_the_channels():
    from shared.keys import CHANNELS

    def qos(channel, value):
        return value if channel.kind == "put" else "—"

    expected = [[f"`{c.pattern}`", c.kind, c.payload or "—", c.sender, qos(c, c.congestion), qos(c, c.priority),
                 qos(c, "yes" if c.express else "no"), c.meaning] for c in CHANNELS]
    assert doc_table_rows("<!-- key-table") == expected


def test_doc_states_the_limits_of_the_code():
    assert f"currently **{WIRE_VERSION}**" in DOC
    assert f"payload ≤ **{DEFAULT_MAX_BYTES} bytes**" in DOC
    limits = codec.UNPACK_LIMITS
    assert (f"any str ≤ {limits['max_str_len']} bytes, any array ≤ {limits['max_array_len']} elements, any map ≤ "
            f"{limits['max_map_len']} entries") in DOC
