"""Blink profile: strict JSON file, cues from annotations / notifications, fitting from a cued recording."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from pupil_plugin.core.blink_detector import BlinkDetector, BlinkParams, DoubleBlink
from pupil_plugin.core.blink_profile import (PROFILE_VERSION, BlinkProfile, Cue, NoProfileFit, ProfileError,
                                             ProfileFit, cues_from_annotations, cues_from_notifications,
                                             fit_blink_profile, load_blink_profile, profile_from_dict,
                                             profile_to_dict, save_blink_profile)
from pupil_plugin.core.command_gate import GateParams
from pupil_plugin.core.eye_openness import OpennessParams, refilter_openness
from test_eye_synthetic import BlinkSpec, deliberate_double_blink, natural_blinks, openness_stream


def test_default_profile_round_trips_through_a_file(tmp_path):
    profile = BlinkProfile(openness=OpennessParams(shade_threshold=0.2), gate=GateParams(refractory_s=3.0),
                           user="alice", fitted_from="2024_01_01/000")
    path = save_blink_profile(profile, tmp_path / "alice.json")
    data = json.loads(path.read_text())
    assert data["format"] == "gaze-robot-blink-profile" and data["version"] == PROFILE_VERSION
    assert data["openness"]["shade_threshold"] == 0.2 and data["blink"]["maximum_blink_duration_s"] == 0.35
    assert load_blink_profile(path) == profile


def test_missing_sections_and_fields_take_the_thesis_defaults():
    profile = profile_from_dict({"openness": {"shade_threshold": 0.25}})
    assert profile.openness.shade_threshold == 0.25 and profile.openness.shade_lowpass_alpha == 0.4
    assert profile.blink == BlinkParams() and profile_from_dict({}) == BlinkProfile()


@pytest.mark.parametrize("data, word", [
    ({"version": 2}, "version"), ({"format": "other"}, "format"), ({"colour": 1}, "unknown blink profile keys"),
    ({"blink": {"maximum_blink_duration": 0.3}}, "unknown keys in section 'blink'"),
    ({"openness": {"shade_threshold": -1}}, "section 'openness'"), ({"gate": []}, "must be an object"),
    ({"user": 5}, "'user'"), ({"blink": {"minimum_blink_duration_s": 0.5}}, "minimum_blink_duration_s"),
    ([1, 2], "JSON object"), ({"version": True}, "version"),
    # A profile may not switch the command gate off, nor let blinks seconds apart make a double blink.
    ({"gate": {"enabled": False}}, "enabled must be true"),
    ({"blink": {"maximum_double_blink_wait_s": 1000.0}}, "maximum_double_blink_wait_s must be <= 1.5"),
    ({"blink": {"maximum_blink_duration_s": 10.0}}, "maximum_blink_duration_s must be <= 1.5")])
def test_bad_profiles_name_what_is_wrong(data, word):
    with pytest.raises(ProfileError, match=word):
        profile_from_dict(data)


def test_unreadable_files(tmp_path):
    with pytest.raises(ProfileError, match="cannot read"):
        load_blink_profile(tmp_path / "missing.json")
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(ProfileError, match="bad.json"):
        load_blink_profile(bad)
    wrong = tmp_path / "wrong.json"
    wrong.write_text(json.dumps({"openness": {"shade_window_size_px": 0}}))
    with pytest.raises(ProfileError, match="wrong.json.*shade_window_size_px"):
        load_blink_profile(wrong)
    assert issubclass(ProfileError, ValueError)


def test_profile_dict_is_json_native():
    json.dumps(profile_to_dict(BlinkProfile()))


def test_cues_from_annotations_and_notifications():
    annotations = [{"topic": "annotation.double", "label": "double", "timestamp": 7.0},
                   {"topic": "annotation.blink", "label": "blink", "timestamp": 2.0},
                   {"label": "other", "timestamp": 3.0}, {"label": "blink", "timestamp": math.nan}, "junk"]
    cues = cues_from_annotations(annotations, labels={"blink": "blink", "double": "double_blink"})
    assert cues == [Cue(2.0, "blink"), Cue(7.0, "double_blink")]
    assert cues_from_annotations(annotations) == [Cue(2.0, "blink")]
    notes = [{"subject": "gazerobot.cue", "action": "double_blink", "target_id": "marker:7", "timestamp": 4.0},
             {"subject": "gazerobot.cue", "kind": "blink", "timestamp": 4.5},
             {"subject": "gazerobot.cue", "action": "wink", "timestamp": 5.0},
             {"subject": "recording.started", "timestamp": 0.0}]
    assert cues_from_notifications(notes) == [Cue(4.0, "double_blink"), Cue(4.5, "blink")]
    assert cues_from_notifications(notes, subject="other") == []
    with pytest.raises(ValueError, match="kind"):
        Cue(1.0, "wink")


def cued_session(rng, *, n_cues=16, period=5.0, contrast_scale=1.0, natural=True):
    """The thesis's experiment: a beep every 5 s; the user blinks once or twice 0.3–0.7 s later."""
    cues, commanded = [], []
    for k in range(n_cues):
        t = 2.0 + k * period
        kind = "blink" if k % 2 == 0 else "double_blink"
        cues.append(Cue(t, kind))
        start = t + rng.uniform(0.3, 0.7)
        if kind == "blink":
            commanded.append(BlinkSpec(start, rng.uniform(0.07, 0.1), rng.uniform(0.05, 0.15), rng.uniform(0.09, 0.13)))
        else:
            commanded.extend(deliberate_double_blink(start, rng))
    duration = 2.0 + n_cues * period + 1.0
    blinks = list(commanded)
    if natural:  # natural blinks between the responses, never overlapping them
        for b in natural_blinks(duration, rng):
            if all(b.end_s < c.start_s - 0.8 or b.start_s > c.end_s + 0.8 for c in commanded):
                blinks.append(b)
    blinks.sort(key=lambda b: b.start_s)
    times = np.arange(0.0, duration, 1 / 120)
    return openness_stream(times, blinks, rng, noise=0.01 * contrast_scale), cues, commanded


def test_fit_recovers_a_threshold_and_timing_that_detect_every_cued_response():
    rng = np.random.default_rng(0)
    samples, cues, commanded = cued_session(rng)
    fit = fit_blink_profile(samples, cues, user="bob", fitted_from="synthetic")
    assert isinstance(fit, ProfileFit) and fit and fit.fraction_correct == 1.0
    p = fit.profile
    assert p.user == "bob" and p.fitted_from == "synthetic"
    closed_level = max(s.closure_raw for s in samples)
    assert 0.1 * closed_level < p.openness.shade_threshold < 0.9 * closed_level
    durations = [r.blinks[i].duration_s for r in fit.cue_results for i in range(len(r.blinks))]
    assert p.blink.minimum_blink_duration_s < min(durations) and max(durations) < p.blink.maximum_blink_duration_s
    assert 0.03 <= p.gate.min_closure_s < min(durations)
    # the duration window only widens: natural blinks, shorter than deliberate ones, stay blinks
    assert p.blink.minimum_blink_duration_s <= BlinkParams().minimum_blink_duration_s
    assert p.blink.maximum_blink_duration_s >= BlinkParams().maximum_blink_duration_s
    gaps = [r.blinks[1].onset_s - r.blinks[0].offset_s for r in fit.cue_results if len(r.blinks) == 2]
    assert p.blink.minimum_double_blink_wait_s < min(gaps) and max(gaps) < p.blink.maximum_double_blink_wait_s
    # the fitted profile finds every cued double blink
    detector = BlinkDetector(p.blink)
    doubles = [e for s in refilter_openness(samples, p.openness) for e in detector.update(s)
               if isinstance(e, DoubleBlink)]
    cued = [c for c in cues if c.kind == "double_blink"]
    assert all(any(c.t_pupil_s < d.first.onset_s < c.t_pupil_s + 2.0 for d in doubles) for c in cued)
    assert fit.scores.max() == len(cues) and len(fit.thresholds) == len(fit.scores)


def test_fitted_timings_are_the_documented_formulas_of_the_users_cued_closures():
    # docs/eye_events.md, calibration step 2: blink duration window widened to [0.5 min, 1.3 max + 30 ms] of the
    # cued closures, double-blink wait [0.5 min, 1.3 max + 50 ms] of the gaps, gate min_closure_s 0.75 x their
    # 10th percentile. A narrow base window (0.1-0.2 s) makes both duration bounds come from the formulas.
    rng = np.random.default_rng(0)
    samples, cues, _ = cued_session(rng)
    base = BlinkProfile(blink=BlinkParams(minimum_blink_duration_s=0.1, maximum_blink_duration_s=0.2))
    fit = fit_blink_profile(samples, cues, base=base)
    assert fit and fit.fraction_correct == 1.0
    answered = [r for r in fit.cue_results if r.correct]
    durations = sorted(b.duration_s for r in answered for b in r.blinks)
    gaps = [r.blinks[1].onset_s - r.blinks[0].offset_s for r in answered if len(r.blinks) == 2]
    assert len(durations) == 24 and len(gaps) == 8  # 8 single and 8 double cues
    # The 10th percentile of 24 values, linearly interpolated: rank 0.1 * 23 = 2.3.
    p10 = durations[2] + 0.3 * (durations[3] - durations[2])
    blink, gate = fit.profile.blink, fit.profile.gate
    assert 0.5 * durations[0] < 0.1 and 1.3 * durations[-1] + 0.03 > 0.2  # the base window is widened both ways
    assert blink.minimum_blink_duration_s == pytest.approx(0.5 * durations[0], rel=1e-9)
    assert blink.maximum_blink_duration_s == pytest.approx(1.3 * durations[-1] + 0.03, rel=1e-9)
    assert blink.minimum_double_blink_wait_s == pytest.approx(0.5 * min(gaps), rel=1e-9)
    assert blink.maximum_double_blink_wait_s == pytest.approx(1.3 * max(gaps) + 0.05, rel=1e-9)
    assert 0.03 < 0.75 * p10 < 0.2 and gate.min_closure_s == pytest.approx(0.75 * p10, rel=1e-9)


def test_fit_follows_a_low_contrast_eye():
    # a dim camera: the lid raises the shade far less; the thesis threshold 0.15 would miss blinks
    rng = np.random.default_rng(1)
    samples, cues, _ = cued_session(rng)
    dim = [type(s)(**{**s.__dict__, "closure_raw": 0.3 * s.closure_raw}) for s in samples]
    fit = fit_blink_profile(dim, cues)
    assert fit and fit.profile.openness.shade_threshold < 0.15


def test_fit_failures_are_values():
    rng = np.random.default_rng(2)
    samples, cues, _ = cued_session(rng, n_cues=6)
    assert isinstance(fit_blink_profile(samples, cues[:2]), NoProfileFit)
    assert "cues" in fit_blink_profile(samples, cues[:2]).reason
    assert "samples" in fit_blink_profile(samples[:3], cues).reason
    late = [Cue(c.t_pupil_s + 1000.0, c.kind) for c in cues]
    assert "clock" in fit_blink_profile(samples, late).reason
    flat = [type(s)(**{**s.__dict__, "closure_raw": 0.0}) for s in samples]
    assert "barely changes" in fit_blink_profile(flat, cues).reason
    mislabelled = [Cue(c.t_pupil_s, "double_blink") for c in cues]  # half the answers are single blinks
    result = fit_blink_profile(samples, mislabelled)
    assert not result and "cues answered" in result.reason


def test_fit_with_too_few_double_cues_keeps_the_base_wait():
    rng = np.random.default_rng(3)
    samples, cues, _ = cued_session(rng, n_cues=8)
    singles = [c for c in cues if c.kind == "blink"]
    fit = fit_blink_profile(samples, singles)
    assert fit and "kept from the base profile" in fit.reason
    assert fit.profile.blink.maximum_double_blink_wait_s == 0.5


def test_the_documented_profile_is_the_default_profile():
    from pathlib import Path

    text = (Path(__file__).resolve().parents[1] / "docs" / "eye_events.md").read_text(encoding="utf-8")
    block = text.split("```json", 1)[1].split("```", 1)[0]
    documented = json.loads(block)
    assert set(documented) == set(profile_to_dict(BlinkProfile()))
    for section in ("openness", "blink", "fixation", "gate"):
        assert documented[section] == profile_to_dict(BlinkProfile())[section], section
    assert profile_from_dict(documented).user == "alice"
