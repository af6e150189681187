"""Blink kinematics and schedules: timing facts from the thesis (§3.2.1, §4.3 Table 6) and the brief."""

from __future__ import annotations

import numpy as np
import pytest

from pupil_plugin.simulator.blinks import (
    Blink,
    BlinkKind,
    check_blinks,
    closure_at,
    closure_intervals,
    commanded_double_blink,
    commanded_single_blink,
    merge_schedules,
    natural_blinks,
)


def test_closure_profile_turning_points():
    b = Blink(10.0, 0.1, 0.2, 0.1)
    t = np.array([9.9, 10.0, b.t_half_closed_s, b.t_closed_s, 10.2, b.t_reopening_s, b.t_half_open_s, b.t_end_s, 11])
    c = closure_at(t, [b])
    np.testing.assert_allclose(c, [0, 0, 0.5, 1, 1, 1, 0.5, 0, 0], atol=1e-9)


def test_closure_is_monotonic_in_each_phase_and_bounded():
    b = Blink(0.0, 0.09, 0.05, 0.12)
    closing = closure_at(np.linspace(0, b.closing_s, 50, endpoint=False), [b])
    opening = closure_at(np.linspace(b.t_reopening_s, b.t_end_s, 50, endpoint=False), [b])
    assert np.all(np.diff(closing) > 0)
    assert np.all(np.diff(opening) < 0)
    assert closing.min() >= 0 and opening.max() <= 1


def test_closure_of_unsorted_times_and_several_blinks():
    blinks = [Blink(5.0, 0.1, 0.1, 0.1), Blink(1.0, 0.1, 0.1, 0.1)]
    t = np.array([5.15, 0.5, 1.15, 3.0])
    np.testing.assert_allclose(closure_at(t, blinks), [1, 0, 1, 0])
    assert closure_at(np.array([]), blinks).shape == (0,)
    np.testing.assert_array_equal(closure_at([1.0, 2.0], []), [0.0, 0.0])


def test_commanded_single_blink_has_deliberate_kinematics():
    rng = np.random.default_rng(0)
    for _ in range(200):
        (b,) = commanded_single_blink(3.0, rng=rng)
        assert b.kind == BlinkKind.COMMANDED_SINGLE
        assert 0.08 <= b.closing_s <= 0.11 and 0.09 <= b.opening_s <= 0.12  # ≈ 100 ms each
        assert b.closed_s <= 0.3


@pytest.mark.parametrize("gap_range", [(0.15, 0.40), (0.2, 0.2)])
def test_commanded_double_blink_gap_between_closure_intervals(gap_range):
    rng = np.random.default_rng(1)
    for _ in range(200):
        first, second = commanded_double_blink(7.0, rng=rng, gap_range_s=gap_range, group=4)
        gap = second.t_half_closed_s - first.t_half_open_s
        assert gap_range[0] - 1e-9 <= gap <= gap_range[1] + 1e-9
        assert second.t_start_s >= first.t_end_s
        assert first.group == second.group == 4
        # Both closures fit the thesis Table 6 single-blink window (0.03–0.35 s).
        for b in (first, second):
            assert 0.03 <= b.t_half_open_s - b.t_half_closed_s <= 0.35


def test_natural_blinking_rate_durations_and_pairs():
    rng = np.random.default_rng(2)
    hours = 3.0
    blinks = natural_blinks(0.0, hours * 3600, rng=rng, rate_per_min=17.0, pair_fraction=0.15)
    check_blinks(blinks)  # sorted, no overlap
    rate = len(blinks) / (hours * 60)
    assert 15.5 < rate < 18.5
    durations = np.array([b.duration_s for b in blinks])
    assert durations.min() >= 0.1 - 1e-9 and durations.max() <= 0.4 + 1e-9
    intervals = closure_intervals(blinks)
    gaps = intervals[1:, 0] - intervals[:-1, 1]
    short = gaps < 0.5
    # Closely spaced natural pairs exist (what makes double-blink commands misfire), as configured.
    pair_share = short.sum() / (len(blinks) - short.sum())
    assert 0.10 < pair_share < 0.20
    kinds = [b.kind for b in blinks]
    assert set(kinds) == {BlinkKind.NATURAL, BlinkKind.NATURAL_PAIR}
    # Lone blinks are separated at least by the refractory time.
    lone = gaps[~short]
    assert lone.min() >= 0.6


def test_natural_blinks_deterministic_for_a_seed_and_inside_the_window():
    a = natural_blinks(10.0, 70.0, rng=np.random.default_rng(5))
    b = natural_blinks(10.0, 70.0, rng=np.random.default_rng(5))
    assert a == b
    assert all(10.0 <= x.t_start_s and x.t_end_s <= 70.0 for x in a)
    assert natural_blinks(10.0, 10.0, rng=np.random.default_rng(5)) == []


def test_merge_keeps_natural_blinks_away_from_commands():
    rng = np.random.default_rng(3)
    commanded = commanded_double_blink(30.0, rng=rng, group=0)
    natural = natural_blinks(0.0, 60.0, rng=rng, rate_per_min=20.0, first_group=100)
    merged = merge_schedules(commanded, natural, margin_s=1.0)
    check_blinks(merged)
    for b in merged:
        if b.kind in (BlinkKind.NATURAL, BlinkKind.NATURAL_PAIR):
            assert b.t_end_s <= commanded[0].t_start_s - 1.0 or b.t_start_s >= commanded[-1].t_end_s + 1.0
    assert sum(b.kind == BlinkKind.COMMANDED_DOUBLE for b in merged) == 2
    # Natural pairs are kept or dropped whole.
    groups = [b.group for b in merged if b.kind == BlinkKind.NATURAL_PAIR]
    assert all(groups.count(g) == 2 for g in groups)


def test_to_dict_carries_derived_instants():
    d = Blink(1.0, 0.1, 0.0, 0.1, kind=BlinkKind.NATURAL, group=3).to_dict()
    assert d["t_end_s"] == pytest.approx(1.2) and d["t_half_open_s"] == pytest.approx(1.15)
    assert d["kind"] == "natural" and d["group"] == 3


@pytest.mark.parametrize("kwargs", [
    dict(t_start_s=0.0, closing_s=0.0, closed_s=0.1, opening_s=0.1),
    dict(t_start_s=0.0, closing_s=0.1, closed_s=-0.1, opening_s=0.1),
    dict(t_start_s=float("nan"), closing_s=0.1, closed_s=0.1, opening_s=0.1),
    dict(t_start_s="1", closing_s=0.1, closed_s=0.1, opening_s=0.1),
    dict(t_start_s=0.0, closing_s=0.1, closed_s=0.1, opening_s=0.1, kind="wink"),
])
def test_invalid_blinks_raise(kwargs):
    with pytest.raises(ValueError):
        Blink(**kwargs)


def test_schedule_errors():
    rng = np.random.default_rng(0)
    with pytest.raises(ValueError, match="overlap"):
        check_blinks([Blink(0.0, 0.1, 0.1, 0.1), Blink(0.2, 0.1, 0.1, 0.1)])
    with pytest.raises(ValueError):
        check_blinks([Blink(0.0, 0.1, 0.1, 0.1), "blink"])
    with pytest.raises(ValueError):
        natural_blinks(5.0, 1.0, rng=rng)
    with pytest.raises(ValueError):
        natural_blinks(0.0, 10.0, rng=rng, rate_per_min=0.0)
    with pytest.raises(ValueError, match="too high"):
        natural_blinks(0.0, 10.0, rng=rng, rate_per_min=200.0)
    with pytest.raises(ValueError):
        natural_blinks(0.0, 10.0, rng=rng, pair_fraction=1.0)
    with pytest.raises(ValueError):
        commanded_double_blink(0.0, rng=rng, gap_range_s=(0.4, 0.1))
    with pytest.raises(ValueError):
        commanded_single_blink(float("inf"), rng=rng)
