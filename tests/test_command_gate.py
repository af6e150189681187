"""Command gate: deliberate double blinks pass, natural pairs and bad data do not — each refusal says why."""

from __future__ import annotations

import math

import numpy as np
import pytest

from pupil_plugin.core.blink_detector import Blink, ClosureOnset, DetectorReset, DoubleBlink, RejectedClosure
from pupil_plugin.core.command_gate import CommandDecision, CommandGate, GateParams
from pupil_plugin.core.eye_events import EyeEventDetector
from pupil_plugin.core.blink_profile import BlinkProfile
from pupil_plugin.core.fixation_detector import GazePoint
from test_eye_synthetic import (GazeTrack, deliberate_double_blink, gaze_samples, natural_blinks, openness_stream,
                                wandering_gaze)

FIRST, SECOND = Blink(2.0, 2.15), Blink(2.4, 2.55)
DOUBLE = DoubleBlink(FIRST, SECOND)


def gaze(t0, t1, target, *, rng, noise=0.004, confidence=0.95, fps=120.0, closed=(FIRST, SECOND)):
    out = []
    for t in np.arange(t0, t1, 1 / fps):
        if any(b.onset_s - 0.05 <= t <= b.offset_s + 0.05 for b in closed):
            out.append(GazePoint(float(t), tuple(rng.uniform(0, 1, 2)), 0.05))  # lid down: garbage
        else:
            out.append(GazePoint(float(t), tuple(np.asarray(target(t)) + rng.normal(0, noise, 2)), confidence))
    return out


def replay(gate, points, events):
    """Feed gaze and blink events in time order, polling as a host would; returns all decisions."""
    decisions = []
    timeline = [(p.t_pupil_s, 1, p) for p in points] + [(e.t_pupil_s, 0, e) for e in events]
    for t, kind, item in sorted(timeline, key=lambda x: (x[0], x[1])):
        if kind == 0:
            decisions += gate.add_blink_events([item], t)
        else:
            gate.add_gaze(item)
            decisions += gate.add_blink_events([], t)
        decisions += gate.poll()
    return decisions


def events_for(*blinks, double=True):
    out = []
    for b in blinks:
        out += [ClosureOnset(b.onset_s), b]
    if double:
        out.append(DoubleBlink(blinks[0], blinks[1]))
    return sorted(out, key=lambda e: e.t_pupil_s)


def at(target):
    return lambda t: target


def test_a_deliberate_double_blink_is_a_command():
    rng = np.random.default_rng(0)
    decisions = replay(CommandGate(), gaze(0.0, 4.0, at((0.3, 0.7)), rng=rng), events_for(FIRST, SECOND))
    assert len(decisions) == 1
    d = decisions[0]
    assert isinstance(d, CommandDecision) and d and d.reason == "accepted"
    np.testing.assert_allclose(d.target_norm_pos, (0.3, 0.7), atol=0.003)
    p = GateParams()
    assert d.t_pupil_s == pytest.approx(SECOND.offset_s + p.post_lag_s + p.post_window_s)
    assert d.dispersion_before < 0.01 and d.dispersion_after < 0.01 and d.target_shift < 0.005


def test_no_decision_before_both_streams_pass_the_post_window():
    gate = CommandGate()
    deadline = SECOND.offset_s + gate.params.post_lag_s + gate.params.post_window_s
    rng = np.random.default_rng(1)
    for p in gaze(0.0, deadline - 0.05, at((0.5, 0.5)), rng=rng):
        gate.add_gaze(p)
    gate.add_blink_events(events_for(FIRST, SECOND), deadline - 0.01)
    assert gate.poll() == []  # neither stream has reached the deadline
    gate.add_blink_events([], deadline + 0.5)
    assert gate.poll() == []  # the eye stream has, the gaze stream not yet
    for p in gaze(deadline - 0.05, deadline + 0.05, at((0.5, 0.5)), rng=rng):
        gate.add_gaze(p)
    assert gate.poll()


def test_gaze_wandering_before_the_first_blink_is_refused():
    rng = np.random.default_rng(2)
    target = lambda t: (0.2, 0.2) if t < 1.5 else (0.6, 0.6)  # a saccade 0.5 s before the blink
    d = replay(CommandGate(), gaze(0.0, 4.0, target, rng=rng), events_for(FIRST, SECOND))[0]
    assert not d and "not fixated before the first blink" in d.reason and d.dispersion_before > 0.07


def test_looking_elsewhere_after_the_blinks_is_refused():
    rng = np.random.default_rng(3)
    target = lambda t: (0.3, 0.3) if t < 2.3 else (0.4, 0.3)  # fixated both sides, 0.1 apart
    d = replay(CommandGate(), gaze(0.0, 4.0, target, rng=rng), events_for(FIRST, SECOND))[0]
    assert not d and "moved" in d.reason and d.target_shift == pytest.approx(0.1, abs=0.005)


def test_unsteady_gaze_after_is_refused():
    rng = np.random.default_rng(4)
    target = lambda t: (0.3, 0.3) if t < 2.6 else (0.3 + 1.2 * (t - 2.6), 0.3)  # smooth drift away
    d = replay(CommandGate(), gaze(0.0, 4.0, target, rng=rng), events_for(FIRST, SECOND))[0]
    assert not d and "after the second blink" in d.reason


def test_a_third_blink_is_refused():
    rng = np.random.default_rng(5)
    third = Blink(2.75, 2.85)
    points = gaze(0.0, 4.0, at((0.5, 0.5)), rng=rng, closed=(FIRST, SECOND, third))
    d = replay(CommandGate(), points, events_for(FIRST, SECOND) + [ClosureOnset(2.75), third])[0]
    assert not d and "after the double blink" in d.reason


def test_eye_still_closed_at_decision_time_is_refused():
    gate = CommandGate()
    rng = np.random.default_rng(6)
    for p in gaze(0.0, 4.0, at((0.5, 0.5)), rng=rng):
        gate.add_gaze(p)
    gate.add_blink_events(events_for(FIRST, SECOND) + [ClosureOnset(2.8)], 3.2)
    d = gate.poll()[0]
    assert not d and "closed again" in d.reason


def test_refractory_period():
    rng = np.random.default_rng(7)
    later = DoubleBlink(Blink(3.5, 3.65), Blink(3.8, 3.95))
    blinks = (FIRST, SECOND, later.first, later.second)
    events = events_for(FIRST, SECOND) + events_for(later.first, later.second)
    decisions = replay(CommandGate(), gaze(0.0, 6.0, at((0.5, 0.5)), rng=rng, closed=blinks), events)
    assert [bool(d) for d in decisions] == [True, False]
    assert "refractory" in decisions[1].reason
    decisions = replay(CommandGate(GateParams(refractory_s=0.5)), gaze(0.0, 6.0, at((0.5, 0.5)), rng=rng,
                                                                      closed=blinks), events)
    assert [bool(d) for d in decisions] == [True, True]


def test_optional_longer_closure():
    rng = np.random.default_rng(8)
    gate = CommandGate(GateParams(min_closure_s=0.2))
    d = replay(gate, gaze(0.0, 4.0, at((0.5, 0.5)), rng=rng), events_for(FIRST, SECOND))[0]
    assert not d and "shorter than the deliberate 200 ms" in d.reason


def test_optional_quiet_period_before():
    rng = np.random.default_rng(9)
    earlier = Blink(1.2, 1.3)
    closed = (earlier, FIRST, SECOND)
    events = [ClosureOnset(1.2), earlier] + events_for(FIRST, SECOND)
    params = GateParams(quiet_before_s=1.0, min_fixation_before_s=0.5)
    d = replay(CommandGate(params), gaze(0.0, 4.0, at((0.5, 0.5)), rng=rng, closed=closed), events)[0]
    assert not d and "before the double blink" in d.reason
    assert replay(CommandGate(GateParams(min_fixation_before_s=0.5)),
                  gaze(0.0, 4.0, at((0.5, 0.5)), rng=rng, closed=closed), events)[0]


def test_bad_confidence_is_refused():
    rng = np.random.default_rng(10)
    d = replay(CommandGate(), gaze(0.0, 4.0, at((0.5, 0.5)), rng=rng, confidence=0.4), events_for(FIRST, SECOND))[0]
    assert not d and "confident gaze samples" in d.reason
    points = [GazePoint(p.t_pupil_s, p.norm_pos, 0.3) if 0.9 < p.t_pupil_s < 1.9 and k % 3 else p
              for k, p in enumerate(gaze(0.0, 4.0, at((0.5, 0.5)), rng=rng))]
    d = replay(CommandGate(), points, events_for(FIRST, SECOND))[0]
    assert not d and "confidence too low" in d.reason


@pytest.mark.parametrize("gap_end_s, accepted", [(1.15, True), (1.25, False), (1.75, False)])
def test_confident_gaze_must_cover_most_of_the_window_before_the_first_blink(gap_end_s, accepted):
    # The window before is [2.0 - 0.1 - 1.0, 2.0 - 0.1] = [0.9, 1.9] s (onset, fixation lead, fixation length); a
    # gaze-stream gap up to gap_end_s leaves 1.9 - gap_end_s of it covered, of the 0.7 s needed.
    rng = np.random.default_rng(13)
    points = [p for p in gaze(0.0, 4.0, at((0.3, 0.7)), rng=rng) if not 0.0 <= p.t_pupil_s < gap_end_s]
    (d,) = replay(CommandGate(), points, events_for(FIRST, SECOND))
    if accepted:
        assert d and d.reason == "accepted"
    else:
        covered = f"{1.9 - gap_end_s:.2f}"
        assert not d and d.reason == f"confident gaze covers only {covered} s of the 1.00 s before the first blink"


def test_confident_gaze_must_cover_most_of_the_window_after_the_second_blink():
    # The window after is [2.55 + 0.1, 2.55 + 0.1 + 0.4] = [2.65, 3.05] s; gaze stops at 2.76 s, resumes at 3.1 s.
    rng = np.random.default_rng(14)
    points = [p for p in gaze(0.0, 4.0, at((0.3, 0.7)), rng=rng) if not 2.76 <= p.t_pupil_s < 3.1]
    (d,) = replay(CommandGate(), points, events_for(FIRST, SECOND))
    assert not d and "confident gaze covers only 0.1" in d.reason and "of the 0.40 s after the second blink" in d.reason


def test_missing_gaze_times_out():
    gate = CommandGate()
    rng = np.random.default_rng(11)
    for p in gaze(0.0, 2.0, at((0.5, 0.5)), rng=rng):
        gate.add_gaze(p)
    gate.add_blink_events(events_for(FIRST, SECOND), 3.0)
    assert gate.poll() == []
    gate.add_blink_events([], 4.2)  # past the deadline (3.05 s) + the 1 s timeout
    d = gate.poll()[0]
    assert not d and d.reason == "no gaze data after the double blink"


def test_detector_reset_refuses_pending_and_reset_clears():
    gate = CommandGate()
    gate.add_blink_events(events_for(FIRST, SECOND), 2.6)
    d = gate.add_blink_events([DetectorReset(2.7, "eye0 data gap of 0.2 s")], 2.7)[0]
    assert not d and "data gap" in d.reason
    gate.add_blink_events([DOUBLE], 2.8)
    assert [x.reason for x in gate.reset(2.9, "recording changed")] == ["recording changed"]
    assert gate.poll() == []


def test_disabled_gate_passes_every_double_blink_at_once():
    d = CommandGate(GateParams(enabled=False)).add_blink_events([DOUBLE], 2.55)
    assert len(d) == 1 and d[0] and "gate disabled" in d[0].reason


def test_short_rejected_closures_are_not_counted_but_long_ones_are():
    rng = np.random.default_rng(12)
    flicker = RejectedClosure(2.7, 2.71, "closure of 10 ms is shorter than 30 ms")
    d = replay(CommandGate(), gaze(0.0, 4.0, at((0.5, 0.5)), rng=rng), events_for(FIRST, SECOND) + [flicker])[0]
    assert d
    long_one = RejectedClosure(2.7, 2.9, "closure too long")
    d = replay(CommandGate(), gaze(0.0, 4.0, at((0.5, 0.5)), rng=rng), events_for(FIRST, SECOND) + [long_one])[0]
    assert not d


def test_input_type_errors():
    with pytest.raises(ValueError, match="GazePoint"):
        CommandGate().add_gaze((0.0, (0.5, 0.5), 1.0))


@pytest.mark.parametrize("kwargs", [dict(enabled=1), dict(refractory_s=-1), dict(post_window_s=0),
                                    dict(min_confidence=2.0), dict(max_target_shift=math.nan)])
def test_bad_params_raise(kwargs):
    with pytest.raises(ValueError):
        GateParams(**kwargs)


# --- on realistic synthetic streams ----------------------------------------------------------------------------

FPS = 120.0


def _commands(detector, openness, gazes):
    out = detector.update(openness, gazes)
    return out.decisions


def _stream(duration, blinks, track, rng):
    times = np.arange(0.0, duration, 1 / FPS)
    return openness_stream(times, blinks, rng), gaze_samples(times, track, blinks, rng)


def test_natural_blinking_rarely_commands_with_the_gate_and_often_without():
    rng = np.random.default_rng(20)
    duration = 400.0  # the benchmark runs 30 minutes; a few are enough to see the difference here
    blinks = natural_blinks(duration, rng)
    openness, gazes = _stream(duration, blinks, wandering_gaze(duration, rng), rng)
    gated = [d for d in _commands(EyeEventDetector(), openness, gazes) if d]
    ungated_profile = BlinkProfile(gate=GateParams(enabled=False))
    ungated = [d for d in _commands(EyeEventDetector(ungated_profile), openness, gazes) if d]
    assert len(ungated) >= 10
    assert len(gated) <= 1


def test_commanded_double_blinks_during_fixations_pass():
    rng = np.random.default_rng(21)
    starts, targets, blinks, t = [0.0], [rng.uniform(0.2, 0.8, 2)], [], 0.0
    for _ in range(25):
        # fixate a new target 1.2–2 s, double blink, keep looking 1 s, then move on
        t_blink = t + rng.uniform(1.2, 2.0)
        pair = deliberate_double_blink(t_blink, rng)
        blinks += pair
        t = pair[1].end_s + 1.0
        starts.append(t)
        targets.append(rng.uniform(0.2, 0.8, 2))
    track = GazeTrack(np.array(starts), np.array(targets))
    openness, gazes = _stream(t + 1.0, blinks, track, rng)
    commands = [d for d in _commands(EyeEventDetector(), openness, gazes) if d]
    assert len(commands) == 25  # every one
