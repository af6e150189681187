"""Blink state machine: is_closed / blink / double_blink with Table 6 timing, one or two eyes."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from pupil_plugin.core.blink_detector import (Blink, BlinkDetector, BlinkParams, ClosureOnset, DetectorReset,
                                              DoubleBlink, RejectedClosure, score_intervals)
from pupil_plugin.core.eye_openness import OpennessSample
from test_eye_synthetic import (BlinkSpec, deliberate_double_blink, natural_blinks, openness_stream,
                                truth_closed_intervals)

FPS = 120.0


def sample(t, openness, eye=0, raw=None):
    closure = (1.0 - openness) * 0.3
    raw = openness if raw is None else raw
    return OpennessSample(t, eye, openness, openness < 0.5, 0.1 + closure, (1.0 - raw) * 0.3, closure, 0.1,
                          (50.0, 50.0), openness < 0.5, raw)


def square(intervals, *, eye=0, t_end=None, fps=FPS):
    """Samples at ``fps`` with openness 1 outside and 0 inside the (onset, offset) intervals."""
    t_end = t_end if t_end is not None else max(b for _, b in intervals) + 0.5
    out = []
    for t in np.arange(0.0, t_end, 1.0 / fps):
        inside = any(a <= t < b for a, b in intervals)
        out.append(sample(float(t), 0.0 if inside else 1.0, eye))
    return out


def run(detector, samples):
    events = []
    for s in samples:
        events.extend(detector.update(s))
    return events


def of(events, kind):
    return [e for e in events if type(e) is kind]


def test_thesis_table6_defaults():
    p = BlinkParams()
    assert (p.minimum_blink_duration_s, p.maximum_blink_duration_s) == (0.03, 0.35)
    assert (p.minimum_double_blink_wait_s, p.maximum_double_blink_wait_s) == (0.04, 0.5)


def test_crossing_times_are_interpolated_between_samples():
    # openness 1 → 0.2 between t=1.0 and 1.01: crosses 0.5 at 1.0 + (0.5/0.8)·0.01; reopens 0.0 → 1.0 at
    # t=1.1..1.11: crosses at 1.105.
    samples = [sample(1.0 - 0.01 * k, 1.0) for k in range(5, 0, -1)]
    samples += [sample(1.0, 1.0), sample(1.01, 0.2), sample(1.05, 0.0), sample(1.1, 0.0), sample(1.11, 1.0),
                sample(1.12, 1.0)]
    events = run(BlinkDetector(), samples)
    assert of(events, ClosureOnset)[0].t_pupil_s == pytest.approx(1.00625)
    blink = of(events, Blink)[0]
    assert blink.onset_s == pytest.approx(1.00625) and blink.offset_s == pytest.approx(1.105)
    assert blink.duration_s == pytest.approx(0.09875)


def test_times_come_from_the_unfiltered_crossing_not_the_filtered_one():
    # The raw openness falls through 0.5 between 0.99 and 1.00 (0.8 → 0.2); the filtered one only between 1.00 and
    # 1.01. Reopening: raw crosses between 1.20 and 1.21, filtered between 1.21 and 1.22.
    samples = [sample(0.95 + 0.01 * k, 1.0) for k in range(4)]
    samples += [sample(0.99, 0.9, raw=0.8), sample(1.00, 0.6, raw=0.2), sample(1.01, 0.3, raw=0.1),
                sample(1.1, 0.0, raw=0.0), sample(1.2, 0.1, raw=0.3), sample(1.21, 0.4, raw=0.9),
                sample(1.22, 0.7, raw=1.0), sample(1.23, 1.0)]
    blink = of(run(BlinkDetector(), samples), Blink)[0]
    assert blink.onset_s == pytest.approx(0.99 + 0.01 * 0.3 / 0.6)
    assert blink.offset_s == pytest.approx(1.20 + 0.01 * 0.2 / 0.6)


def test_without_a_raw_crossing_the_filtered_one_is_used():
    samples = [sample(0.0, 1.0, raw=0.4), sample(0.01, 1.0, raw=0.4), sample(0.02, 0.0, raw=0.4),
               sample(0.1, 0.0, raw=0.4), sample(0.2, 0.0, raw=0.4), sample(0.21, 1.0, raw=0.4),
               sample(0.22, 1.0, raw=0.4)]
    blink = of(run(BlinkDetector(), samples), Blink)[0]
    assert blink.onset_s == pytest.approx(0.015) and blink.offset_s == pytest.approx(0.205)


@pytest.mark.parametrize("duration, valid", [(0.025, False), (0.035, True), (0.2, True), (0.345, True),
                                             (0.36, False), (1.0, False)])
def test_blink_duration_window(duration, valid):
    events = run(BlinkDetector(), square([(0.5, 0.5 + duration)], fps=1000.0))
    assert len(of(events, Blink)) == int(valid)
    if not valid:
        rejected = of(events, RejectedClosure)
        assert len(rejected) == 1 and not rejected[0] and "ms" in rejected[0].reason


@pytest.mark.parametrize("gap, double", [(0.03, False), (0.05, True), (0.3, True), (0.49, True), (0.52, False)])
def test_double_blink_wait_window(gap, double):
    first = (0.5, 0.65)
    second = (first[1] + gap, first[1] + gap + 0.15)
    events = run(BlinkDetector(), square([first, second], fps=1000.0))
    doubles = of(events, DoubleBlink)
    assert len(doubles) == int(double)
    if double:
        assert doubles[0].gap_s == pytest.approx(gap, abs=2e-3)
        assert doubles[0].t_pupil_s == doubles[0].second.offset_s


def test_three_quick_blinks_make_one_double_blink():
    events = run(BlinkDetector(), square([(0.5, 0.6), (0.8, 0.9), (1.1, 1.2)]))
    assert len(of(events, Blink)) == 3 and len(of(events, DoubleBlink)) == 1


def test_four_quick_blinks_make_two_double_blinks():
    events = run(BlinkDetector(), square([(0.5, 0.6), (0.8, 0.9), (1.1, 1.2), (1.4, 1.5)]))
    assert len(of(events, DoubleBlink)) == 2


def test_a_long_closure_breaks_a_pending_pair():
    events = run(BlinkDetector(), square([(0.5, 0.6), (0.7, 1.2), (1.3, 1.4)]))
    assert len(of(events, DoubleBlink)) == 0


def test_a_flicker_between_two_blinks_does_not_break_the_pair():
    events = run(BlinkDetector(), square([(0.5, 0.6), (0.7, 0.71), (0.8, 0.9)], fps=1000.0))
    assert len(of(events, DoubleBlink)) == 1 and len(of(events, RejectedClosure)) == 1


def test_is_closed_follows_the_state():
    d = BlinkDetector()
    run(d, square([(0.5, 0.7)], t_end=0.6))
    assert d.is_closed
    run(d, [sample(0.7, 1.0)])
    assert not d.is_closed


def test_two_eyes_a_wink_is_not_a_blink():
    left = square([(0.5, 0.7)], eye=0, t_end=1.5)
    right = square([], eye=1, t_end=1.5)
    events = run(BlinkDetector(), sorted(left + right, key=lambda s: (s.t_pupil_s, s.eye_id)))
    assert of(events, ClosureOnset) == [] and of(events, Blink) == []


def test_two_eyes_onset_is_the_later_close_and_offset_the_earlier_open():
    left = square([(0.50, 0.70)], eye=0, t_end=1.5, fps=1000.0)
    right = square([(0.52, 0.72)], eye=1, t_end=1.5, fps=1000.0)
    events = run(BlinkDetector(), sorted(left + right, key=lambda s: (s.t_pupil_s, s.eye_id)))
    blink = of(events, Blink)[0]
    assert blink.onset_s == pytest.approx(0.52, abs=1.5e-3) and blink.offset_s == pytest.approx(0.70, abs=1.5e-3)


def test_when_one_eye_stops_the_other_carries_on():
    left = square([(1.5, 1.65), (1.9, 2.05)], eye=0, t_end=3.0)
    right = [s for s in square([], eye=1, t_end=3.0) if s.t_pupil_s < 1.0]
    events = run(BlinkDetector(), sorted(left + right, key=lambda s: (s.t_pupil_s, s.eye_id)))
    assert len(of(events, DoubleBlink)) == 1


def test_a_data_gap_aborts_the_closure_and_the_pending_pair():
    samples = [s for s in square([(0.5, 0.6), (0.8, 0.9)]) if not 0.84 < s.t_pupil_s < 1.0]
    events = run(BlinkDetector(), samples)
    assert of(events, DoubleBlink) == []
    resets = of(events, DetectorReset)
    assert len(resets) == 1 and "gap" in resets[0].reason


def test_the_clock_going_back_resets():
    d = BlinkDetector()
    run(d, square([(0.5, 0.6)], t_end=0.8))
    events = run(d, square([(0.1, 0.2)], t_end=0.4))
    resets = of(events, DetectorReset)
    assert resets and "back" in resets[0].reason
    assert of(events, DoubleBlink) == []


def test_rejects_a_wrong_input_type():
    with pytest.raises(ValueError, match="OpennessSample"):
        BlinkDetector().update({"t_pupil_s": 0.0})


@pytest.mark.parametrize("kwargs", [dict(minimum_blink_duration_s=0.4), dict(maximum_double_blink_wait_s=0.01),
                                    dict(minimum_blink_duration_s=-1.0), dict(max_sample_gap_s=0.0),
                                    dict(maximum_blink_duration_s=math.inf), dict(minimum_double_blink_wait_s="x")])
def test_bad_params_raise(kwargs):
    with pytest.raises(ValueError):
        BlinkParams(**kwargs)


def test_realistic_stream_timing_is_within_a_frame_and_ten_ms():
    rng = np.random.default_rng(11)
    blinks = natural_blinks(120.0, rng)
    times = np.arange(0.0, 120.0, 1.0 / FPS)
    samples = openness_stream(times, blinks, rng)
    events = run(BlinkDetector(BlinkParams(maximum_blink_duration_s=0.5)), samples)
    detected = [(b.onset_s, b.offset_s) for b in of(events, Blink)]
    score = score_intervals(detected, truth_closed_intervals(blinks))
    assert score.recall >= 0.98 and score.precision >= 0.98
    tolerance = 1.0 / FPS + 0.010
    assert np.max(np.abs(score.onset_errors_s)) <= tolerance
    assert np.max(np.abs(score.offset_errors_s)) <= tolerance


def test_deliberate_double_blinks_are_found():
    rng = np.random.default_rng(12)
    blinks = [b for k in range(20) for b in deliberate_double_blink(1.0 + 3.0 * k, rng)]
    samples = openness_stream(np.arange(0.0, 62.0, 1.0 / FPS), blinks, rng)
    assert len(of(run(BlinkDetector(), samples), DoubleBlink)) == 20


# --- scoring ---------------------------------------------------------------------------------------------------


def test_score_hand_made_case():
    truth = [(1.0, 1.2), (2.0, 2.2), (3.0, 3.2)]
    detected = [(1.01, 1.19), (2.05, 2.3), (5.0, 5.1)]
    s = score_intervals(detected, truth)
    assert (s.true_positives, s.false_positives, s.false_negatives) == (2, 1, 1)
    assert s.precision == pytest.approx(2 / 3) and s.recall == pytest.approx(2 / 3) and s.f1 == pytest.approx(2 / 3)
    np.testing.assert_allclose(s.onset_errors_s, [0.01, 0.05])
    np.testing.assert_allclose(s.offset_errors_s, [-0.01, 0.1])
    summary = s.summary()
    assert summary["onset_abs_error_ms_max"] == pytest.approx(50.0)


def test_one_detection_matches_one_truth_only():
    s = score_intervals([(1.0, 3.0)], [(1.0, 1.5), (2.0, 2.5)])
    assert (s.true_positives, s.false_negatives) == (1, 1)


def test_score_empty_and_errors():
    s = score_intervals([], [])
    assert math.isnan(s.precision) and math.isnan(s.recall) and math.isnan(s.f1)
    assert math.isnan(s.summary()["onset_abs_error_ms_median"])
    with pytest.raises(ValueError, match="ends before"):
        score_intervals([(2.0, 1.0)], [])
    with pytest.raises(ValueError, match="finite"):
        score_intervals([], [(0.0, math.nan)])


@settings(max_examples=40, deadline=None)
@given(st.lists(st.tuples(st.floats(0.02, 5.0), st.floats(0.01, 0.5)), max_size=20), st.floats(-0.005, 0.005))
def test_score_of_slightly_shifted_copies_is_perfect(gaps_and_durations, shift):
    truth, t = [], 0.0
    for gap, duration in gaps_and_durations:  # blinks never overlap
        truth.append((t + gap, t + gap + duration))
        t += gap + duration
    detected = [(a + shift, b + shift) for a, b in truth]
    s = score_intervals(detected, truth)
    assert s.true_positives == len(truth) and s.false_positives == 0
    if truth:
        np.testing.assert_allclose(np.sort(s.onset_errors_s), shift, atol=1e-9)
