"""shared.keys: namespaced key expressions, id validation, no collisions between robots and trackers."""

from __future__ import annotations

import itertools

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from shared.codec import SCHEMAS
from shared.keys import CHANNEL_BY_NAME, CHANNELS, MAX_ID_LEN, RobotKeys, TrackerKeys, check_id

valid_ids = st.text(alphabet="abcXYZ019_-", min_size=1, max_size=MAX_ID_LEN)


def test_robot_keys_spelled_out():
    r = RobotKeys("arm1")
    assert r.goal == "gaze_robot/arm1/goal"
    assert r.command == "gaze_robot/arm1/command"
    assert r.state == "gaze_robot/arm1/state"
    assert r.status == "gaze_robot/arm1/status"
    assert r.refusal == "gaze_robot/arm1/refusal"
    assert r.alive == "gaze_robot/arm1/alive"
    assert r.tracker_alive("alice") == "gaze_robot/arm1/tracker/alice/alive"
    assert r.trackers_alive == "gaze_robot/arm1/tracker/*/alive"


def test_tracker_keys_spelled_out():
    t = TrackerKeys("alice", "arm1")
    assert t.eye_status == "gaze_robot/tracker/alice/eye_status"
    assert t.headset_pose == "gaze_robot/tracker/alice/headset_pose"
    assert t.goal_log == "gaze_robot/tracker/alice/goal_log"
    assert t.alive == "gaze_robot/arm1/tracker/alice/alive"
    assert (t.goal, t.command) == ("gaze_robot/arm1/goal", "gaze_robot/arm1/command")
    assert t.robot == RobotKeys("arm1")


def test_keys_are_frozen_and_hashable():
    with pytest.raises(AttributeError):
        RobotKeys("a").robot_id = "b"
    assert len({RobotKeys("a"), RobotKeys("a"), TrackerKeys("t", "a")}) == 2


@pytest.mark.parametrize("bad", ["", "a/b", "a*", "a$", "a?", "a#", "a b", "é", "a.b", "x" * (MAX_ID_LEN + 1),
                                 "**", "a\n"])
def test_invalid_ids_are_refused(bad):
    with pytest.raises(ValueError, match="robot_id"):
        RobotKeys(bad)
    with pytest.raises(ValueError, match="tracker_id"):
        TrackerKeys(bad, "arm1")
    with pytest.raises(ValueError, match="tracker_id"):
        RobotKeys("arm1").tracker_alive(bad)


@pytest.mark.parametrize("bad", [None, 3, b"arm"])
def test_non_string_ids_are_refused(bad):
    with pytest.raises(ValueError, match="must be a str"):
        RobotKeys(bad)


def test_error_names_the_bad_characters():
    with pytest.raises(ValueError, match=r"found '\*/'"):
        check_id("a/b*", name="robot_id")


def test_tracker_is_not_a_robot_id():
    with pytest.raises(ValueError, match="reserved"):
        RobotKeys("tracker")
    assert TrackerKeys("tracker", "arm1").eye_status == "gaze_robot/tracker/tracker/eye_status"


@given(valid_ids, valid_ids)
@settings(max_examples=200)
def test_valid_ids_make_wildcard_free_keys(robot_id, tracker_id):
    if robot_id == "tracker":
        return
    t = TrackerKeys(tracker_id, robot_id)
    for key in (t.goal, t.command, t.alive, t.eye_status, t.headset_pose, t.goal_log, t.robot.state,
                t.robot.status, t.robot.refusal, t.robot.alive):
        assert not set(key) & set("*$?#") and "//" not in key
        assert key.startswith("gaze_robot/") and not key.endswith("/")
        chunks = key.split("/")
        assert robot_id in chunks or tracker_id in chunks


@given(valid_ids, valid_ids)
@settings(max_examples=200)
def test_tracker_id_parsed_back_from_its_alive_key(robot_id, tracker_id):
    if robot_id == "tracker":
        return
    r = RobotKeys(robot_id)
    assert r.tracker_id_from_alive(r.tracker_alive(tracker_id)) == tracker_id


@pytest.mark.parametrize("key", ["gaze_robot/arm1/tracker/a/b/alive", "gaze_robot/arm1/tracker//alive",
                                 "gaze_robot/arm2/tracker/a/alive", "gaze_robot/arm1/tracker/a/alive/x",
                                 "gaze_robot/arm1/alive", "", None])
def test_foreign_keys_are_not_alive_keys(key):
    assert RobotKeys("arm1").tracker_id_from_alive(key) is None


def test_no_two_parties_share_a_key():
    robots, trackers = ["arm1", "arm2", "goal"], ["alice", "bob", "goal", "arm1"]
    owners = {}
    for robot_id, tracker_id in itertools.product(robots, trackers):
        t = TrackerKeys(tracker_id, robot_id)
        r = t.robot
        for role, key in [(("robot", robot_id, name), getattr(r, name))
                          for name in ("goal", "command", "state", "status", "refusal", "alive")] + [
            (("tracker", tracker_id, name), getattr(t, name)) for name in ("eye_status", "headset_pose", "goal_log")
        ] + [(("link", robot_id, tracker_id), t.alive)]:
            assert owners.setdefault(key, role) == role, f"{key} used by {owners[key]} and {role}"


def test_channel_table_is_complete_and_consistent():
    assert len(CHANNEL_BY_NAME) == len(CHANNELS)
    assert set(CHANNEL_BY_NAME) == {"goal", "command", "state", "status", "refusal", "alive", "tracker_alive",
                                    "eye_status", "headset_pose", "goal_log"}
    for channel in CHANNELS:
        assert channel.kind in {"put", "queryable", "liveliness"}
        assert channel.sender in {"tracker", "daemon"}
        assert channel.congestion in {"block", "drop"}
        assert channel.priority in {"real_time", "interactive_high", "interactive_low", "data_high", "data",
                                    "data_low", "background"}
        assert (channel.payload is None) == (channel.kind == "liveliness")
        assert channel.payload is None or channel.payload in SCHEMAS
        assert channel.meaning


def test_commands_and_goals_are_never_dropped():
    for name in ("goal", "command"):
        c = CHANNEL_BY_NAME[name]
        assert (c.congestion, c.priority, c.express, c.sender) == ("block", "real_time", True, "tracker")


def test_channel_key_validates_ids():
    assert CHANNEL_BY_NAME["goal"].key(robot_id="r") == "gaze_robot/r/goal"
    with pytest.raises(ValueError):
        CHANNEL_BY_NAME["goal"].key(robot_id="r/x")
    assert CHANNEL_BY_NAME["tracker_alive"].pattern == "gaze_robot/<robot_id>/tracker/<tracker_id>/alive"
