"""Message dataclasses validate themselves: an invalid message cannot be constructed."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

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
    MessageError,
    field_names,
    next_sequence,
)

T_NS = 1_700_000_000_000_000_000
SQRT_HALF = math.sqrt(0.5)

#: One valid set of constructor arguments per message type, written out by hand.
VALID = {
    GoalPose: dict(sequence=3, t_unix_ns=T_NS, position_m=(0.4, -0.2, 0.3), orientation_wxyz=(SQRT_HALF, SQRT_HALF, 0, 0),
                   method="gaze_intersection", target_id="gaze", quality=0.8, ttl_ms=500, tracker_id="t1"),
    EyeStatus: dict(t_pupil_s=12.5, t_unix_ns=T_NS, confidence=0.9, gaze_normal=(0.0, 0.6, 0.8),
                    eye_center_m=(0.02, 0.01, -0.03), is_closed=False, blink=False, double_blink=False,
                    is_fixating=True, dispersion=0.01),
    HeadsetPose: dict(t_pupil_s=12.5, t_unix_ns=T_NS, valid=True, position_m=(0.1, 0.2, 0.3),
                      orientation_wxyz=(0.5, 0.5, 0.5, 0.5), method="horn", markers_used=4, residual_rms_m=0.004),
    ArmState: dict(t_unix_ns=T_NS, robot_id="arm1", backend="sim", mode="idle", connected=True,
                   position_m=(0.2, -0.3, 0.4), orientation_wxyz=(1, 0, 0, 0), fingers=(0, 0, 0)),
    ArmCommand: dict(sequence=0, t_unix_ns=T_NS, kind="home"),
    GoalRefusal: dict(t_unix_ns=T_NS, robot_id="arm1", sequence=-1, check="decode", reason="not msgpack"),
}


def make(cls, **changes):
    return cls(**{**VALID[cls], **changes})


def fields_of_kind(cls, predicate):
    return [name for name in field_names(cls) if predicate(getattr(make(cls), name))]


def is_float(v):
    return isinstance(v, float)


def is_int(v):
    return isinstance(v, int) and not isinstance(v, bool)


def is_vector(v):
    return isinstance(v, tuple)


def is_bool(v):
    return isinstance(v, bool)


def is_plain_str(v):
    return isinstance(v, str) and not isinstance(v, (GoalMethod, CommandKind, ArmMode))


ALL = list(VALID)


def cases(predicate):
    return [(cls, name) for cls in ALL for name in fields_of_kind(cls, predicate)]


def expect_error(cls, name, value):
    with pytest.raises(MessageError) as info:
        make(cls, **{name: value})
    assert info.value.field == name
    assert info.value.message_type == cls.__name__
    assert str(info.value).startswith(f"{cls.__name__}.{name}: ")
    return info.value


def test_every_message_type_has_a_valid_example():
    assert set(VALID) == set(MESSAGE_TYPES.values())


@pytest.mark.parametrize("cls", ALL)
def test_valid_example_constructs_and_is_frozen(cls):
    message = make(cls)
    with pytest.raises(dataclasses.FrozenInstanceError):
        setattr(message, field_names(cls)[0], 0)


def test_message_error_is_a_value_error():
    assert issubclass(MessageError, ValueError)


# --- numbers ----------------------------------------------------------------------------------------


@pytest.mark.parametrize("cls,name", cases(is_float))
@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf])
def test_float_fields_reject_non_finite(cls, name, value):
    assert "finite" in expect_error(cls, name, value).problem


@pytest.mark.parametrize("cls,name", cases(is_float))
@pytest.mark.parametrize("value", ["0.5", None, True, [0.5]])
def test_float_fields_reject_non_numbers(cls, name, value):
    assert "number" in expect_error(cls, name, value).problem


@pytest.mark.parametrize("cls,name", cases(is_float))
def test_float_fields_accept_ints_and_store_floats(cls, name):
    value = make(cls, **{name: 1 if name != "t_pupil_s" else 7})
    assert type(getattr(value, name)) is float


@pytest.mark.parametrize("cls,name", cases(is_int))
@pytest.mark.parametrize("value", [1.0, "1", None, True, False])
def test_int_fields_reject_non_ints_including_bool(cls, name, value):
    assert "int" in expect_error(cls, name, value).problem


@pytest.mark.parametrize("cls,name", cases(is_int))
def test_int_fields_must_fit_int64(cls, name):
    assert "64-bit" in expect_error(cls, name, 2**63).problem


@pytest.mark.parametrize("cls,name,minimum", [
    (GoalPose, "sequence", 0), (GoalPose, "t_unix_ns", 0), (GoalPose, "ttl_ms", 1), (ArmCommand, "ttl_ms", 1),
    (ArmState, "goal_sequence", -1), (GoalRefusal, "sequence", -1), (HeadsetPose, "markers_used", 0),
])
def test_int_minimums(cls, name, minimum):
    make(cls, **{name: minimum})
    assert f">= {minimum}" in expect_error(cls, name, minimum - 1).problem


@pytest.mark.parametrize("cls,name,low,high", [
    (GoalPose, "quality", 0.0, 1.0), (EyeStatus, "confidence", 0.0, 1.0), (EyeStatus, "openness", 0.0, 1.0),
])
def test_float_ranges(cls, name, low, high):
    make(cls, **{name: low})
    make(cls, **{name: high})
    expect_error(cls, name, low - 1e-9)
    expect_error(cls, name, high + 1e-9)


@pytest.mark.parametrize("cls,name", [(EyeStatus, "dispersion"), (HeadsetPose, "residual_rms_m")])
def test_non_negative_floats(cls, name):
    make(cls, **{name: 0.0})
    expect_error(cls, name, -1e-12)


# --- vectors and quaternions ------------------------------------------------------------------------


@pytest.mark.parametrize("cls,name", cases(is_vector))
def test_vectors_reject_wrong_length(cls, name):
    n = len(getattr(make(cls), name))
    assert f"{n} components" in expect_error(cls, name, (0.0,) * (n + 1)).problem
    expect_error(cls, name, (0.0,) * (n - 1))


@pytest.mark.parametrize("cls,name", cases(is_vector))
@pytest.mark.parametrize("bad", [math.nan, math.inf, "1", None, True])
def test_vectors_reject_bad_components(cls, name, bad):
    n = len(getattr(make(cls), name))
    expect_error(cls, name, (bad,) + (0.0,) * (n - 1))


@pytest.mark.parametrize("cls,name", cases(is_vector))
@pytest.mark.parametrize("bad", ["abc", 1.0, None, b"abc"])
def test_vectors_reject_non_sequences(cls, name, bad):
    expect_error(cls, name, bad)


def test_vectors_accept_numpy_and_store_float_tuples():
    goal = make(GoalPose, position_m=np.array([1, 2, 3], dtype=np.int32),
                orientation_wxyz=np.array([0, 0, 0, 1], dtype=np.float32))
    assert goal.position_m == (1.0, 2.0, 3.0)
    assert all(type(c) is float for c in goal.position_m + goal.orientation_wxyz)


QUAT_FIELDS = [(GoalPose, "orientation_wxyz"), (HeadsetPose, "orientation_wxyz"), (ArmState, "orientation_wxyz")]


@pytest.mark.parametrize("cls,name", QUAT_FIELDS)
@pytest.mark.parametrize("q", [(0, 0, 0, 0), (1, 1, 0, 0), (0.5, 0.5, 0.5, 0.5 + 1e-5), (2, 0, 0, 0)])
def test_quaternions_must_be_unit(cls, name, q):
    assert "unit quaternion" in expect_error(cls, name, q).problem


@pytest.mark.parametrize("cls,name", QUAT_FIELDS)
def test_negated_quaternion_is_accepted(cls, name):
    assert getattr(make(cls, **{name: (0, 0, -1, 0)}), name) == (0.0, 0.0, -1.0, 0.0)


def test_gaze_normal_must_be_unit():
    expect_error(EyeStatus, "gaze_normal", (0.0, 0.0, 0.5))
    expect_error(EyeStatus, "gaze_normal", (0.0, 0.0, 0.0))


# --- strings, enums, bools --------------------------------------------------------------------------

TEXT_FIELDS = {"reason", "last_refusal", "detail"}
EMPTY_ALLOWED = {(HeadsetPose, "reason"), (ArmState, "last_refusal"), (ArmState, "detail")}


@pytest.mark.parametrize("cls,name", cases(is_plain_str))
def test_strings_reject_non_str(cls, name):
    assert "str" in expect_error(cls, name, 7).problem
    expect_error(cls, name, None)
    expect_error(cls, name, b"bytes")


@pytest.mark.parametrize("cls,name", [c for c in cases(is_plain_str) if c not in EMPTY_ALLOWED])
def test_ids_must_not_be_empty(cls, name):
    assert "empty" in expect_error(cls, name, "").problem


@pytest.mark.parametrize("cls,name", cases(is_plain_str))
def test_string_length_limits(cls, name):
    limit = 1024 if name in TEXT_FIELDS else 128
    if name != "frame_id":
        make(cls, **{name: "é" * limit})
    assert f"at most {limit}" in expect_error(cls, name, "x" * (limit + 1)).problem


@pytest.mark.parametrize("cls", [GoalPose, HeadsetPose, ArmState])
def test_frame_must_be_world(cls):
    assert "world" in expect_error(cls, "frame_id", "camera").problem


@pytest.mark.parametrize("cls,name,enum_type", [
    (GoalPose, "method", GoalMethod), (ArmCommand, "kind", CommandKind), (ArmState, "mode", ArmMode),
])
def test_enums(cls, name, enum_type):
    for member in enum_type:
        assert getattr(make(cls, **{name: member.value}), name) is member
    problem = expect_error(cls, name, "teleport").problem
    assert all(m.value in problem for m in enum_type)
    expect_error(cls, name, 1)
    expect_error(cls, name, None)
    expect_error(cls, name, member.value.upper())


@pytest.mark.parametrize("cls,name", cases(is_bool))
@pytest.mark.parametrize("value", [0, 1, "true", None, 1.0])
def test_bools_reject_non_bools(cls, name, value):
    assert "bool" in expect_error(cls, name, value).problem


def test_invalid_headset_pose_must_say_why():
    with pytest.raises(MessageError) as info:
        make(HeadsetPose, valid=False, method="none", markers_used=0)
    assert info.value.field == "reason"
    pose = make(HeadsetPose, valid=False, method="none", markers_used=0, reason="2 markers with depth, need 3")
    assert not pose.valid and pose.reason


def test_defaults_are_valid_and_documented_values():
    goal = make(GoalPose)
    assert goal.frame_id == "world"
    assert GoalPose(**{k: v for k, v in VALID[GoalPose].items() if k not in ("ttl_ms", "tracker_id")}).ttl_ms == 500
    assert make(ArmCommand).ttl_ms == 1000
    assert make(ArmState).goal_sequence == -1


def test_next_sequence_is_the_unix_millisecond_and_always_above_the_last():
    t_ns = 1_765_000_000_123_456_789
    assert next_sequence(-1, t_ns) == 1_765_000_000_123
    assert next_sequence(1_765_000_000_123, t_ns) == 1_765_000_000_124  # the same millisecond: one more
    assert next_sequence(1_765_000_009_000, t_ns) == 1_765_000_009_001  # a clock set back: still increasing
