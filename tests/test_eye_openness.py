"""Eye openness (thesis shade, Eq. 4.2) on synthetic IR eye images."""

from __future__ import annotations

import math

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from pupil_plugin.core.eye_openness import (EyeOpenness, NoOpenness, OpennessParams, OpennessSample, disc_mask,
                                            refilter_openness)
from test_eye_synthetic import (BlinkSpec, EyeGeometry, aperture, pupil_detection, render_eye,
                                truth_closed_intervals)


def test_thesis_table6_defaults():
    p = OpennessParams()
    assert (p.shade_window_size_px, p.shade_lowpass_alpha, p.shade_threshold) == (10, 0.4, 0.15)


def test_disc_mask_has_the_gauss_circle_count():
    # Lattice points with x² + y² <= r²: N(1)=5, N(2)=13, N(5)=81, N(10)=317 (Gauss circle problem).
    for r, count in ((1, 5), (2, 13), (5, 81), (10, 317)):
        mask = disc_mask(r)
        assert mask.shape == (2 * r + 1, 2 * r + 1) and int(mask.sum()) == count


def _brute_force_mean(image, centre, r):
    h, w = image.shape
    yy, xx = np.mgrid[0:h, 0:w]
    cx, cy = round(centre[0]), round(centre[1])
    inside = (xx - cx) ** 2 + (yy - cy) ** 2 <= r * r
    return image[inside].mean()


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), cx=st.floats(0, 119.4), cy=st.floats(0, 89.4), r=st.integers(1, 15))
def test_shade_is_the_mean_grey_in_the_disc_even_at_the_border(seed, cx, cy, r):
    image = np.random.default_rng(seed).integers(0, 256, (90, 120), dtype=np.uint8)
    eo = EyeOpenness(OpennessParams(shade_window_size_px=r))
    sample = eo.update(image, (cx, cy), 1.0, 0.0)
    assert sample.shade * 255 == pytest.approx(_brute_force_mean(image, (cx, cy), r), abs=1e-6)
    assert sample.closure_raw == 0.0 and sample.openness == 1.0 and not sample.is_closed


def test_low_pass_is_equation_4_2():
    alpha = 0.4
    eo = EyeOpenness(OpennessParams(shade_lowpass_alpha=alpha, baseline_rise_time_s=1e9))
    dark = np.full((50, 50), 30, np.uint8)
    bright = np.full((50, 50), 30 + 51, np.uint8)  # closure_raw = 51 / 255 = 0.2
    eo.update(dark, (25, 25), 1.0, 0.0)
    expected = 0.0
    for k in range(1, 6):
        s = eo.update(bright, (25, 25), 1.0, k / 120)
        expected = (1 - alpha) * 0.2 + alpha * expected
        assert s.closure_raw == pytest.approx(0.2, abs=1e-9)
        assert s.closure == pytest.approx(expected, abs=1e-9)
        assert s.is_closed == (expected > 0.15)
        assert s.openness == pytest.approx(max(0.0, 1 - expected / 0.3), abs=1e-9)


def _run_blinks(blinks, *, fps=120.0, duration=4.0, seed=0, geometry=EyeGeometry(), params=OpennessParams()):
    rng = np.random.default_rng(seed)
    times = np.arange(0.0, duration, 1.0 / fps)
    rows = geometry.lid_row(aperture(times, blinks))
    eo = EyeOpenness(params)
    samples = []
    for t, row in zip(times, rows):
        centre, conf = pupil_detection(geometry, row, rng)
        samples.append(eo.update(render_eye(geometry, row, rng), centre, conf, t))
    return times, samples


def test_closing_the_lid_raises_closure_above_the_threshold_and_opening_lowers_it():
    blink = BlinkSpec(1.0, close_s=0.1, closed_s=0.3, open_s=0.12)
    times, samples = _run_blinks([blink], duration=2.0)
    assert all(samples)
    closed = np.array([s.is_closed for s in samples])
    onset, offset = truth_closed_intervals([blink])[0]
    inside = (times > onset + 0.02) & (times < offset - 0.02)
    outside = (times < onset - 0.02) | (times > offset + 0.03)
    assert closed[inside].all() and not closed[outside].any()
    shut = [s for s, t in zip(samples, times) if blink.start_s + 0.12 < t < blink.start_s + 0.38]
    assert all(s.centre_held and s.openness == 0.0 for s in shut)
    assert min(s.closure for s in shut) > 0.3  # skin is far brighter than the pupil


def test_the_last_good_centre_is_held_while_the_detector_reports_zero():
    eo = EyeOpenness()
    image = render_eye(EyeGeometry(), EyeGeometry().lid_row(1.0), np.random.default_rng(3))
    first = eo.update(image, (200.0, 210.0), 0.95, 0.0)
    held = eo.update(image, (0.0, 0.0), 0.0, 0.01)
    nan_centre = eo.update(image, (math.nan, 5.0), 0.99, 0.02)
    outside = eo.update(image, (900.0, 5.0), 0.99, 0.03)
    for s in (held, nan_centre, outside):
        assert s.centre_held and s.centre_px == first.centre_px and not s.is_closed
    moved = eo.update(image, (201.0, 211.0), 0.8, 0.04)
    assert not moved.centre_held and moved.centre_px == (201.0, 211.0)


def test_no_openness_before_a_confident_centre():
    eo = EyeOpenness()
    image = np.zeros((100, 100), np.uint8)
    result = eo.update(image, (0.0, 0.0), 0.0, 0.0)
    assert isinstance(result, NoOpenness) and not result and "no confident pupil centre" in result.reason
    assert eo.update(image, (50, 50), 0.3, 0.01).reason  # below min_centre_confidence (0.6)
    assert eo.update(image, (50, 50), 0.7, 0.02)


def test_baseline_follows_slow_illumination_drift_without_closing():
    eo = EyeOpenness()
    g = EyeGeometry()
    rng = np.random.default_rng(5)
    base = render_eye(g, g.lid_row(1.0), rng, noise=0.0).astype(np.float64)
    for k in range(1200):  # 10 s at 120 Hz, the scene brightens by 50 %
        image = np.clip(base * (1.0 + 0.5 * k / 1200), 0, 255).astype(np.uint8)
        s = eo.update(image, g.centre, 0.95, k / 120)
        assert not s.is_closed
    # A first-order tracker lags a ramp by (time constant × slope): 5 s × 1.4 grey levels/s here.
    lag = image[200, 200] - s.baseline * 255
    assert 0.0 <= lag <= 5.0 * (image[200, 200] - base[200, 200]) / 10.0 + 0.5


def test_a_long_closure_stays_closed():
    # The baseline must not creep up to the lid: a 3 s closure is closed all the way through.
    blink = BlinkSpec(0.5, close_s=0.1, closed_s=3.0, open_s=0.12)
    times, samples = _run_blinks([blink], duration=4.0)
    shut = [s for s, t in zip(samples, times) if 0.65 < t < 3.55]
    assert shut and all(s.is_closed for s in shut)


def test_time_going_back_restarts_the_filter():
    eo = EyeOpenness()
    dark, bright = np.full((40, 40), 20, np.uint8), np.full((40, 40), 200, np.uint8)
    eo.update(dark, (20, 20), 1.0, 10.0)
    assert eo.update(bright, (20, 20), 0.0, 10.01).is_closed
    restarted = eo.update(bright, (20, 20), 1.0, 1.0)
    assert restarted.closure_raw == 0.0 and not restarted.is_closed


@pytest.mark.parametrize("image", [np.zeros((10, 10), np.float32), np.zeros((10, 10, 3), np.uint8),
                                   np.zeros((0, 10), np.uint8), [[0, 1], [2, 3]]])
def test_bad_images_raise(image):
    with pytest.raises(ValueError, match="eye image"):
        EyeOpenness().update(image, (1, 1), 1.0, 0.0)


def test_bad_time_raises():
    with pytest.raises(ValueError, match="t_pupil_s"):
        EyeOpenness().update(np.zeros((10, 10), np.uint8), (1, 1), 1.0, math.nan)


def test_garbage_centre_or_confidence_is_treated_as_no_detection():
    eo = EyeOpenness()
    image = np.full((10, 10), 50, np.uint8)
    assert not eo.update(image, None, 1.0, 0.0)
    assert not eo.update(image, (1, 2), "high", 0.01)
    assert not eo.update(image, (1,), 1.0, 0.02)


@pytest.mark.parametrize("kwargs", [dict(shade_window_size_px=0), dict(shade_window_size_px=2.5),
                                    dict(shade_lowpass_alpha=1.0), dict(shade_lowpass_alpha=-0.1),
                                    dict(shade_threshold=0.0), dict(shade_threshold=math.nan),
                                    dict(min_centre_confidence=1.5), dict(baseline_rise_time_s=0)])
def test_bad_params_raise(kwargs):
    with pytest.raises(ValueError):
        OpennessParams(**kwargs)


def test_bad_eye_id_raises():
    with pytest.raises(ValueError, match="eye_id"):
        EyeOpenness(eye_id=2)


def test_sample_round_trips_through_msgpack():
    _, samples = _run_blinks([BlinkSpec(0.2)], duration=0.5)
    for s in samples:
        wire = msgpack.unpackb(msgpack.packb(s.to_dict(), use_bin_type=True), raw=False)
        assert OpennessSample.from_dict(wire) == s


def test_sample_dicts_from_before_openness_raw_and_radius_still_read():
    _, samples = _run_blinks([], duration=0.05)
    old = {k: v for k, v in samples[0].to_dict().items() if k not in ("openness_raw", "radius_px")}
    s = OpennessSample.from_dict(old)
    assert s.openness_raw == s.openness and s.radius_px == 10


@pytest.mark.parametrize("change", [{"t_pupil_s": math.nan}, {"eye_id": 3}, {"eye_id": True}, {"is_closed": 1},
                                    {"centre_px": [1.0]}, {"openness": 1.5}, {"shade": "x"}, {"radius_px": 0},
                                    {"openness_raw": -0.1}])
def test_sample_from_bad_dict_raises(change):
    _, samples = _run_blinks([], duration=0.05)
    data = {**samples[0].to_dict(), **change}
    with pytest.raises(ValueError):
        OpennessSample.from_dict(data)
    with pytest.raises(ValueError):
        OpennessSample.from_dict([1, 2])


def test_refilter_with_the_same_params_reproduces_the_live_stream():
    _, samples = _run_blinks([BlinkSpec(0.3), BlinkSpec(1.0, closed_s=0.2)], duration=1.5)
    again = refilter_openness(samples, OpennessParams())
    for a, b in zip(samples, again):
        assert a.closure == pytest.approx(b.closure, abs=1e-12) and a.is_closed == b.is_closed
    stricter = refilter_openness(samples, OpennessParams(shade_threshold=0.3))
    assert sum(s.is_closed for s in stricter) < sum(s.is_closed for s in samples)


def _pupil_image(pupil_radius, *, n=192, centre=(96, 96), pupil=28, iris=108, ellipse_minor=None):
    yy, xx = np.mgrid[0:n, 0:n]
    img = np.full((n, n), iris, np.uint8)
    minor = pupil_radius if ellipse_minor is None else ellipse_minor
    inside = ((xx - centre[0]) / minor) ** 2 + ((yy - centre[1]) / pupil_radius) ** 2 <= 1.0
    img[inside] = pupil
    return img


def test_disc_radius_follows_the_detected_pupil():
    eo = EyeOpenness()
    s = eo.update(_pupil_image(8), (96, 96), 0.95, 0.0, axes_px=(16.0, 16.0))
    assert s.radius_px == round(0.8 * 8)
    assert s.shade * 255 == pytest.approx(28, abs=0.5)  # only pupil pixels in the disc
    big = eo.update(_pupil_image(30), (96, 96), 0.95, 0.01, axes_px=(60.0, 60.0))
    assert big.radius_px == 10  # capped at shade_window_size_px (Table 6)
    tiny = eo.update(_pupil_image(2), (96, 96), 0.95, 0.02, axes_px=(2.0, 2.0))
    assert tiny.radius_px == 2
    held = eo.update(_pupil_image(2), (0, 0), 0.0, 0.03, axes_px=(0.0, 0.0))
    assert held.radius_px == 2 and held.centre_held
    assert EyeOpenness(OpennessParams(pupil_radius_fraction=0.0)).update(
        _pupil_image(8), (96, 96), 0.95, 0.0, axes_px=(16.0, 16.0)).radius_px == 10
    assert EyeOpenness().update(_pupil_image(8), (96, 96), 0.95, 0.0).radius_px == 10  # no axes: Table 6


def test_a_foreshortened_pupil_does_not_look_like_a_closed_eye():
    # Gaze turning away: the pupil ellipse narrows to 3.5 px semi-minor; a fixed 10 px disc fills with iris.
    round_pupil, narrow = _pupil_image(8), _pupil_image(8, ellipse_minor=3.5)
    adaptive, fixed = EyeOpenness(), EyeOpenness(OpennessParams(pupil_radius_fraction=0.0))
    for k in range(10):
        adaptive.update(round_pupil, (96, 96), 0.95, k / 120, axes_px=(16.0, 16.0))
        fixed.update(round_pupil, (96, 96), 0.95, k / 120, axes_px=(16.0, 16.0))
    a = adaptive.update(narrow, (96, 96), 0.95, 0.1, axes_px=(7.0, 16.0))
    f = fixed.update(narrow, (96, 96), 0.95, 0.1, axes_px=(7.0, 16.0))
    # Fixed disc: 317 px of which 201 → 88 pupil: (88·28 + 229·108)/317 − (201·28 + 116·108)/317 ≈ 28 grey levels,
    # past half the threshold, where the baseline stops following. The adaptive disc stays inside the pupil.
    assert 0.5 * 0.15 < f.closure_raw == pytest.approx(28.3 / 255, abs=0.01)
    assert abs(a.closure_raw) < 0.01


def test_a_pupil_seen_confidently_resets_a_baseline_that_reads_closed():
    eo = EyeOpenness(OpennessParams(pupil_radius_fraction=0.0))
    dark, brighter = np.full((40, 40), 30, np.uint8), np.full((40, 40), 100, np.uint8)  # a lighting jump
    eo.update(dark, (20, 20), 0.95, 0.0)
    states = [eo.update(brighter, (20, 20), 0.95, 0.01 * k) for k in range(1, 50)]
    closed_for = sum(s.is_closed for s in states) * 0.01
    assert 0.25 <= closed_for <= 0.35  # baseline_reset_s = 0.3
    assert not states[-1].is_closed and states[-1].baseline * 255 == pytest.approx(100)
    # a real closure (pupil not detected) is never reset, however long
    eo2 = EyeOpenness(OpennessParams(pupil_radius_fraction=0.0))
    eo2.update(dark, (20, 20), 0.95, 0.0)
    assert all(eo2.update(brighter, (0, 0), 0.0, 0.01 * k).is_closed for k in range(1, 300))
