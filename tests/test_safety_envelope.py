"""The safety envelope: each check refuses what it must, and nothing outside the envelope is ever accepted."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from robot_daemon.safety_envelope import (
    HARD_MAX_SPEED_M_S,
    EnvelopeConfig,
    EnvelopeState,
    KeepOutBox,
    KeepOutCylinder,
    check_command,
    check_goal,
)
from shared.messages import ArmCommand, CommandKind, GoalPose

NOW_NS = 1_765_000_000_000_000_000
HOME = (0.2128, -0.2566, 0.5069)
CONFIG = EnvelopeConfig()


def goal(position=(0.0, -0.6, 0.2), *, sequence=1, age_ms=10.0, ttl_ms=500, tracker="tracker"):
    return GoalPose(sequence=sequence, t_unix_ns=int(NOW_NS - age_ms * 1e6), position_m=position,
                    orientation_wxyz=(0.0, 1.0, 0.0, 0.0), method="closest_marker", target_id="marker:7",
                    quality=0.9, ttl_ms=ttl_ms, tracker_id=tracker)


def judge(g, state=EnvelopeState(), config=CONFIG, *, now_s=100.0, arm=HOME):
    return check_goal(g, state, config, now_unix_ns=NOW_NS, now_monotonic_s=now_s, arm_position_m=arm)


def test_thesis_goals_are_accepted_with_capped_limits():
    state = EnvelopeState()
    for i, position in enumerate([(0.0, -0.6, 0.2), (0.3, -0.35, 0.21), (0.0, -0.6, 0.15)], start=1):
        verdict, state = judge(goal(position, sequence=i), state, now_s=100.0 + i)
        assert verdict and verdict.check == "ok", verdict.reason
        assert verdict.limits.max_speed_m_s <= HARD_MAX_SPEED_M_S


@pytest.mark.parametrize("make, check, words", [
    (lambda: goal(age_ms=600), "freshness", "old"),
    (lambda: goal(age_ms=300, ttl_ms=200), "freshness", "limit 200"),
    (lambda: goal(age_ms=-500), "freshness", "future"),
    (lambda: goal((1.5, 0.0, 0.3)), "workspace", "outside"),
    (lambda: goal((0.0, -0.85, 0.6)), "reach", "from the shoulder"),
    (lambda: goal((0.05, 0.0, 0.3)), "reach", "closer than"),
    (lambda: goal((0.3, -0.5, 0.01)), "keep_out", "table surface"),
    (lambda: goal((0.13, 0.0, 0.05)), "keep_out", "robot base"),
])
def test_each_check_refuses_with_its_name(make, check, words):
    verdict, _ = judge(make())
    assert not verdict and verdict.check == check and words in verdict.reason


def test_replays_and_old_sequences_are_refused():
    verdict, state = judge(goal(sequence=5))
    assert verdict
    for seq in (5, 4):
        verdict, state = judge(goal(sequence=seq), state, now_s=200.0)
        assert not verdict and verdict.check == "sequence"
    verdict, _ = judge(goal(sequence=6), state, now_s=200.0)
    assert verdict
    other, _ = judge(goal(sequence=1, tracker="other"), state, now_s=200.0)
    assert other  # sequences are per tracker


def test_rate_limit():
    verdict, state = judge(goal(sequence=1), now_s=10.0)
    assert verdict
    verdict, state = judge(goal(sequence=2), state, now_s=10.2)
    assert not verdict and verdict.check == "rate"
    verdict, _ = judge(goal(sequence=3), state, now_s=10.6)
    assert verdict


def test_path_through_the_base_is_refused_and_unknown_arm_position_too():
    verdict, _ = judge(goal((-0.25, 0.25, 0.25)), arm=(0.25, -0.25, 0.25))  # straight through the column
    assert not verdict and verdict.check == "path" and "robot base" in verdict.reason
    verdict, _ = judge(goal(), arm=None)
    assert not verdict and verdict.check == "arm"
    verdict, _ = judge(goal(), arm=(np.nan, 0, 0))
    assert not verdict and verdict.check == "arm"


def test_an_arm_resting_in_a_volume_may_leave_it():
    verdict, _ = judge(goal((0.3, -0.5, 0.3)), arm=(0.3, -0.5, 0.02))  # starts just above the table top
    assert verdict, verdict.reason


def test_allowed_trackers_and_frames():
    config = EnvelopeConfig(allowed_trackers=("alice",))
    verdict, _ = judge(goal(tracker="mallory"), config=config)
    assert not verdict and verdict.check == "tracker"
    assert judge(goal(tracker="alice"), config=config)[0]


def test_commands():
    stop = ArmCommand(sequence=1, t_unix_ns=NOW_NS, kind=CommandKind.STOP)
    config = EnvelopeConfig(min_command_interval_s=1.0)
    verdict, state = check_command(stop, EnvelopeState(), config, now_unix_ns=NOW_NS, now_monotonic_s=1.0)
    assert verdict
    home = ArmCommand(sequence=2, t_unix_ns=NOW_NS, kind=CommandKind.HOME)
    verdict, state = check_command(home, state, config, now_unix_ns=NOW_NS, now_monotonic_s=1.1)
    assert not verdict and verdict.check == "rate"
    stop2 = ArmCommand(sequence=3, t_unix_ns=NOW_NS, kind=CommandKind.STOP)
    verdict, state = check_command(stop2, state, config, now_unix_ns=NOW_NS, now_monotonic_s=1.2)
    assert verdict  # stop is never rate limited
    verdict, _ = check_command(stop2, state, config, now_unix_ns=NOW_NS, now_monotonic_s=5.0)
    assert not verdict and verdict.check == "sequence"
    old = ArmCommand(sequence=9, t_unix_ns=NOW_NS - 2_000_000_000, kind=CommandKind.HOME)
    verdict, _ = check_command(old, state, config, now_unix_ns=NOW_NS, now_monotonic_s=9.0)
    assert not verdict and verdict.check == "freshness"


def test_wrong_types_are_refused_not_raised():
    verdict, _ = check_goal({"position_m": (0, 0, 0)}, EnvelopeState(), CONFIG, now_unix_ns=NOW_NS,
                            now_monotonic_s=0.0, arm_position_m=HOME)
    assert not verdict and verdict.check == "schema"


@pytest.mark.parametrize("kwargs", [
    dict(max_speed_m_s=0.5), dict(max_angular_speed_rad_s=2.0), dict(reach_m=0.1, min_reach_m=0.2),
    dict(workspace_min_m=(0, 0, 0), workspace_max_m=(1, 1, 0)), dict(keep_out=("table",)),
])
def test_invalid_configurations(kwargs):
    with pytest.raises(ValueError):
        EnvelopeConfig(**kwargs)
    with pytest.raises(ValueError):
        KeepOutBox("x", (0, 0, 0), (0, 1, 1))
    with pytest.raises(ValueError):
        KeepOutCylinder("x", (0, 0), -1.0, 0.0, 1.0)


# --- the property: nothing outside the envelope is ever accepted ---------------------------------------

coords = st.floats(-1.5, 1.5, allow_nan=False)


@settings(max_examples=400, deadline=None)
@given(
    positions=st.lists(st.tuples(coords, coords, st.floats(-0.3, 1.4, allow_nan=False)), min_size=1, max_size=8),
    ages=st.lists(st.floats(-300, 900), min_size=8, max_size=8),
    sequences=st.lists(st.integers(0, 12), min_size=8, max_size=8),
    gaps=st.lists(st.floats(0.0, 2.0), min_size=8, max_size=8),
)
def test_accepted_goals_are_inside_the_envelope(positions, ages, sequences, gaps):
    state, now_s, arm = EnvelopeState(), 50.0, np.array(HOME)
    last_sequence, last_accept_s = -1, -np.inf
    for position, age_ms, sequence, gap in zip(positions, ages, sequences, gaps):
        now_s += gap
        g = goal(position, sequence=sequence, age_ms=age_ms)
        verdict, state = judge(g, state, now_s=now_s, arm=arm)
        if not verdict:
            continue
        p = np.asarray(position)
        # Independent restatement of the envelope.
        assert -CONFIG.max_clock_skew_ms <= age_ms <= CONFIG.max_age_ms
        assert sequence > last_sequence and now_s - last_accept_s >= CONFIG.min_goal_interval_s
        assert np.all(p >= CONFIG.workspace_min_m) and np.all(p <= CONFIG.workspace_max_m)
        assert CONFIG.min_reach_m <= np.linalg.norm(p - (0.0, 0.0, 0.2755)) <= CONFIG.reach_m
        for t in np.linspace(0, 1, 200):
            q = arm + t * (p - arm)
            assert not (q[2] <= 0.03 and -0.9 <= q[0] <= 0.9 and -0.9 <= q[1] <= 0.15), "path enters the table"
            assert not (np.hypot(q[0], q[1]) <= 0.14 and q[2] <= 0.32), "path enters the base"
        last_sequence, last_accept_s, arm = sequence, now_s, p


def test_nothing_decided_before_the_arm_became_ready_is_accepted():
    ready = EnvelopeState(not_before_unix_ns=NOW_NS - 50_000_000)  # the arm became ready 50 ms ago
    verdict, _ = judge(goal(age_ms=100), ready)  # young enough for freshness, but from the previous run
    assert not verdict and verdict.check == "freshness" and "before the arm became ready" in verdict.reason
    assert judge(goal(age_ms=10), ready)[0]
    home = ArmCommand(sequence=1, t_unix_ns=NOW_NS - 100_000_000, kind=CommandKind.HOME)
    verdict, _ = check_command(home, ready, CONFIG, now_unix_ns=NOW_NS, now_monotonic_s=1.0)
    assert not verdict and verdict.check == "freshness"
    stop = ArmCommand(sequence=2, t_unix_ns=NOW_NS - 100_000_000, kind=CommandKind.STOP)
    assert check_command(stop, ready, CONFIG, now_unix_ns=NOW_NS, now_monotonic_s=1.0)[0]  # a stop always may
