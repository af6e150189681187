"""Pupil's online confidence-filter blink detector, reimplemented (reference pupil.md §12)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from pupil_plugin.core.blink_detector import score_intervals
from pupil_plugin.core.pupil_blink_baseline import (PupilBlinkBaseline, PupilBlinkEvent, PupilBlinkParams,
                                                    PupilConfidence, merge_blink_events)
from test_eye_synthetic import EyeGeometry, aperture, natural_blinks, truth_closed_intervals, visible_pupil_fraction


def datums(confidences, *, dt=0.04, t0=0.0, topic="pupil.0.2d"):
    return [PupilConfidence(topic, t0 + k * dt, c) for k, c in enumerate(confidences)]


def test_defaults_are_pupils():
    p = PupilBlinkParams()
    assert (p.history_length_s, p.onset_confidence_threshold, p.offset_confidence_threshold) == (0.2, 0.5, 0.5)


def test_response_by_hand_even_taps():
    # 6 samples 0.04 s apart span 0.2 s; taps +1/6 ×3, −1/6 ×3: (1+1+1 − 0.2·3)/6 / 0.45 = 0.8889 → onset
    events = PupilBlinkBaseline().update(datums([1, 1, 1, 0.2, 0.2, 0.2]))
    assert events == [PupilBlinkEvent("onset", 0.12, pytest.approx((2.4 / 6) / 0.45))]


def test_response_by_hand_odd_taps_zero_the_middle():
    # 5 samples 0.05 s apart: taps +1/5, +1/5, 0, −1/5, −1/5; (0 + 0 − 0.9 − 0.9)/5/0.45 = −0.8 → offset
    events = PupilBlinkBaseline().update(datums([0.0, 0.0, 123.0, 0.9, 0.9], dt=0.05))
    assert len(events) == 1 and events[0].kind == "offset" and events[0].t_pupil_s == pytest.approx(0.10)
    assert events[0].confidence == pytest.approx(0.8)


def test_confidence_of_the_event_is_clamped_at_one():
    events = PupilBlinkBaseline(PupilBlinkParams(history_length_s=0.1)).update(datums([1, 1, 0, 0], dt=0.04))
    assert events[0].confidence == 1.0


def test_below_threshold_and_short_history_give_nothing():
    assert PupilBlinkBaseline().update(datums([1, 1, 1, 0.9, 0.9, 0.9])) == []
    assert PupilBlinkBaseline().update(datums([1, 1, 0, 0], dt=0.04)) == []  # spans 0.12 s < 0.2 s
    assert PupilBlinkBaseline().update([]) == []


def test_only_2d_topics_count():
    mixed = datums([1, 1, 1, 0, 0, 0], topic="pupil.0.3d")
    assert PupilBlinkBaseline().update(mixed) == []


def test_history_keeps_one_sample_older_than_the_length():
    b = PupilBlinkBaseline()
    b.update(datums([1.0] * 50, dt=0.01))  # 0 … 0.49 s
    assert len(b._history) == 22  # newest − 0.2 = 0.29: keep 0.28 … 0.49


def test_one_event_per_call_and_repeats_while_the_response_stays_high():
    b = PupilBlinkBaseline()
    confid = [1.0] * 20 + [0.0] * 20 + [1.0] * 20
    stream = datums(confid, dt=0.01)
    events = [e for k in range(0, 60, 3) for e in b.update(stream[k:k + 3])]  # a "world frame" every 30 ms
    kinds = [e.kind for e in events]
    assert "onset" in kinds and "offset" in kinds and kinds.index("onset") < kinds.index("offset")
    assert kinds.count("onset") >= 2  # Pupil repeats events; merging makes them one blink
    assert len(merge_blink_events(events)) == 1


def test_clock_going_back_clears_the_history():
    b = PupilBlinkBaseline()
    b.update(datums([1.0] * 10, t0=5.0))
    assert b.update(datums([1.0], t0=1.0)) == [] and len(b._history) == 0


def test_merge_hand_made():
    ev = lambda kind, t: PupilBlinkEvent(kind, t, 1.0)
    events = [ev("offset", 0.5), ev("onset", 1.0), ev("onset", 1.03), ev("offset", 1.2), ev("offset", 1.23),
              ev("onset", 2.0), ev("offset", 2.2), ev("onset", 3.0)]
    assert merge_blink_events(events) == [(1.0, 1.23), (2.0, 2.2)]
    assert merge_blink_events([]) == []


def test_rejects_wrong_items_and_params():
    with pytest.raises(ValueError, match="PupilConfidence"):
        PupilBlinkBaseline().update([{"confidence": 1.0}])
    for kwargs in (dict(history_length_s=0), dict(onset_confidence_threshold=-1),
                   dict(offset_confidence_threshold=math.nan)):
        with pytest.raises(ValueError):
            PupilBlinkParams(**kwargs)


def _confidence_stream(blinks, times, rng, *, dips=()):
    g = EyeGeometry()
    rows = g.lid_row(aperture(times, blinks))
    out = []
    for t, row in zip(times, rows):
        visible = visible_pupil_fraction(g, row)
        conf = 0.0 if visible < 0.35 else float(np.clip(0.97 * (visible - 0.35) / 0.65 + rng.normal(0, 0.02), 0, 1))
        if any(a <= t < b for a, b in dips):
            conf = 0.1  # glare / looking away: the detector loses the pupil with the eye open
        out.append(PupilConfidence("pupil.0.2d", float(t), conf))
    return out


def _run_world_frames(stream, fps_world=30.0):
    b, events, k = PupilBlinkBaseline(), [], 0
    t_frame = stream[0].t_pupil_s
    while k < len(stream):
        t_frame += 1 / fps_world
        batch = []
        while k < len(stream) and stream[k].t_pupil_s < t_frame:
            batch.append(stream[k])
            k += 1
        events += b.update(batch)
    return merge_blink_events(events)


def test_finds_real_blinks_on_a_clean_stream_and_mistakes_confidence_dips_for_blinks():
    rng = np.random.default_rng(3)
    blinks = natural_blinks(120.0, rng)
    times = np.arange(0.0, 120.0, 1 / 120)
    truth = truth_closed_intervals(blinks)
    clean = score_intervals(_run_world_frames(_confidence_stream(blinks, times, rng)), truth, tolerance_s=0.1)
    assert clean.recall > 0.8
    dips = [(10.0 + 10 * k, 10.25 + 10 * k) for k in range(10)]  # eye open all along
    dipped = score_intervals(_run_world_frames(_confidence_stream(blinks, times, rng, dips=dips)), truth,
                             tolerance_s=0.1)
    assert dipped.false_positives >= clean.false_positives + 5
