"""Synthetic eye data for the eye-event tests, and checks that the synthetic data itself is what it claims.

Blink kinematics (thesis §3, issue 3): closing ≈ 100 ms, closed ≤ 300 ms, opening ≈ 100 ms (slower than closing);
natural blinks Poisson 15–20 per minute with close pairs. The eye image is an IR-like picture: mid-grey iris, a dark
pupil disc, a glint, and an upper eyelid (bright skin) that slides down over the pupil. Ground truth "closed" is
the interval during which the lid edge is below the pupil centre — the moment the pupil stops being visible to a
detector looking at its centre.

Other test files import the generators from here (``from test_eye_synthetic import …``; pytest puts ``tests/`` on
``sys.path``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pytest

from pupil_plugin.core.eye_openness import OpennessSample, openness_from_closure

SKIN_GREY, IRIS_GREY, PUPIL_GREY, GLINT_GREY = 185, 110, 28, 250


@dataclass(frozen=True)
class BlinkSpec:
    """One blink: the lid starts closing at ``start_s``."""

    start_s: float
    close_s: float = 0.09
    closed_s: float = 0.08
    open_s: float = 0.13

    @property
    def end_s(self) -> float:
        return self.start_s + self.close_s + self.closed_s + self.open_s


def aperture(t, blinks) -> np.ndarray:
    """Lid aperture in [0, 1] (1 open, 0 shut) at times ``t`` (N,), half-cosine closing and opening."""
    t = np.asarray(t, dtype=np.float64)
    a = np.ones_like(t)
    for b in blinks:
        u = t - b.start_s
        closing = (u >= 0) & (u < b.close_s)
        a[closing] = np.minimum(a[closing], 0.5 + 0.5 * np.cos(np.pi * u[closing] / b.close_s))
        shut = (u >= b.close_s) & (u < b.close_s + b.closed_s)
        a[shut] = 0.0
        v = u - b.close_s - b.closed_s
        opening = (v >= 0) & (v < b.open_s)
        a[opening] = np.minimum(a[opening], 0.5 - 0.5 * np.cos(np.pi * v[opening] / b.open_s))
    return a


@dataclass(frozen=True)
class EyeGeometry:
    """Where things are in the eye image (pixels, rows grow downwards)."""

    size: int = 400
    centre: tuple[float, float] = (200.0, 210.0)
    pupil_radius: float = 32.0
    lid_open_row: float = 150.0  # lid edge when open: above the pupil
    lid_closed_row: float = 330.0  # lid edge when shut: the lower lid

    def lid_row(self, a):
        return self.lid_open_row + (1.0 - np.asarray(a)) * (self.lid_closed_row - self.lid_open_row)

    @property
    def aperture_at_centre(self) -> float:
        """Aperture at which the lid edge passes the pupil centre."""
        return 1.0 - (self.centre[1] - self.lid_open_row) / (self.lid_closed_row - self.lid_open_row)


def truth_closed_intervals(blinks, geometry: EyeGeometry = EyeGeometry()) -> list[tuple[float, float]]:
    """Exact (onset, offset) of each blink's lid-below-pupil-centre interval."""
    a_c = geometry.aperture_at_centre
    out = []
    for b in blinks:
        # closing: 0.5 + 0.5 cos(pi u / T) = a_c ; opening: 0.5 - 0.5 cos(pi v / T) = a_c
        u = b.close_s * math.acos(2 * a_c - 1) / math.pi
        v = b.open_s * math.acos(1 - 2 * a_c) / math.pi
        out.append((b.start_s + u, b.start_s + b.close_s + b.closed_s + v))
    return out


def render_eye(geometry: EyeGeometry, lid_row: float, rng: np.random.Generator, *,
               centre: tuple[float, float] | None = None, noise: float = 6.0) -> np.ndarray:
    """A gray uint8 IR-like eye image with the lid edge at ``lid_row``."""
    n = geometry.size
    cx, cy = geometry.centre if centre is None else centre
    yy, xx = np.mgrid[0:n, 0:n]
    img = np.full((n, n), float(IRIS_GREY))
    img[(xx - cx) ** 2 + (yy - cy) ** 2 <= geometry.pupil_radius ** 2] = PUPIL_GREY
    img[(xx - (cx + 12)) ** 2 + (yy - (cy - 10)) ** 2 <= 9] = GLINT_GREY
    img[yy < lid_row] = SKIN_GREY
    img += rng.normal(0.0, noise, img.shape)
    return np.clip(img, 0, 255).astype(np.uint8)


def visible_pupil_fraction(geometry: EyeGeometry, lid_row: float) -> float:
    """Fraction of the pupil disc below the lid edge (analytic circular segment)."""
    r = geometry.pupil_radius
    d = lid_row - geometry.centre[1]  # lid edge relative to the centre, + = below the centre
    if d <= -r:
        return 1.0
    if d >= r:
        return 0.0
    covered = r * r * math.acos(-d / r) + d * math.sqrt(r * r - d * d)  # area of the segment above the edge
    return 1.0 - covered / (math.pi * r * r)


def pupil_detection(geometry: EyeGeometry, lid_row: float, rng: np.random.Generator,
                    centre: tuple[float, float] | None = None):
    """A 2D-detector-like result: centre (column, row) px and confidence; (0, 0) and 0 when the pupil is hidden."""
    visible = visible_pupil_fraction(geometry, lid_row)
    if visible < 0.35:
        return (0.0, 0.0), 0.0
    cx, cy = geometry.centre if centre is None else centre
    confidence = float(np.clip(0.97 * (visible - 0.35) / 0.65 + rng.normal(0, 0.02), 0.0, 1.0))
    return (cx + rng.normal(0, 0.5), cy + rng.normal(0, 0.5)), confidence


def disc_coverage(geometry: EyeGeometry, lid_row: float, radius: float) -> float:
    """Fraction of the shade disc (radius, at the pupil centre) under the lid."""
    r = radius
    d = lid_row - geometry.centre[1]
    if d <= -r:
        return 0.0
    if d >= r:
        return 1.0
    return (r * r * math.acos(-d / r) + d * math.sqrt(r * r - d * d)) / (math.pi * r * r)


def openness_stream(times, blinks, rng: np.random.Generator, *, geometry: EyeGeometry = EyeGeometry(),
                    eye_id: int = 0, threshold: float = 0.15, alpha: float = 0.4, radius: float = 10.0,
                    noise: float = 0.01) -> list[OpennessSample]:
    """Openness samples without rendering: closure = disc coverage × (skin − pupil contrast) + noise, Eq. 4.2."""
    contrast = (SKIN_GREY - PUPIL_GREY) / 255.0
    rows = geometry.lid_row(aperture(times, blinks))
    out, previous = [], None
    for t, row in zip(times, rows):
        raw = disc_coverage(geometry, row, radius) * contrast + rng.normal(0.0, noise)
        closure = raw if previous is None else (1 - alpha) * raw + alpha * previous
        previous = closure
        out.append(OpennessSample(float(t), eye_id, openness_from_closure(closure, threshold), closure > threshold,
                                  PUPIL_GREY / 255 + raw, raw, closure, PUPIL_GREY / 255, geometry.centre,
                                  bool(visible_pupil_fraction(geometry, row) < 0.35),
                                  openness_from_closure(raw, threshold), int(radius)))
    return out


def natural_blinks(duration_s: float, rng: np.random.Generator, *, rate_per_min: float = 17.0,
                   pair_probability: float = 0.15, t0: float = 0.5) -> list[BlinkSpec]:
    """Poisson natural blinking (durations 100–400 ms) with close pairs (second blink 0.05–0.5 s after the first)."""
    blinks, t = [], t0
    while True:
        t = (blinks[-1].end_s if blinks else t) + rng.exponential(60.0 / rate_per_min)
        if t > duration_s - 1.0:
            return blinks
        first = _natural_blink(t, rng)
        blinks.append(first)
        if rng.random() < pair_probability:
            second = _natural_blink(first.end_s + rng.uniform(0.05, 0.5), rng)
            blinks.append(second)


def _natural_blink(start: float, rng: np.random.Generator) -> BlinkSpec:
    close = rng.uniform(0.06, 0.1)
    opening = rng.uniform(0.08, 0.18)
    closed = rng.uniform(0.0, max(0.0, min(0.15, rng.uniform(0.1, 0.4) - close - opening)))
    return BlinkSpec(start, close, closed, opening)


def deliberate_double_blink(start: float, rng: np.random.Generator) -> tuple[BlinkSpec, BlinkSpec]:
    """A commanded double blink: two firm closures, the second 0.1–0.35 s after the first reopened."""
    first = BlinkSpec(start, rng.uniform(0.07, 0.1), rng.uniform(0.05, 0.15), rng.uniform(0.09, 0.13))
    second = BlinkSpec(first.end_s + rng.uniform(0.1, 0.35), rng.uniform(0.07, 0.1), rng.uniform(0.05, 0.15),
                       rng.uniform(0.09, 0.13))
    return first, second


@dataclass(frozen=True)
class GazeTrack:
    """Fixation targets over time: target ``k`` (norm_pos) is looked at from ``starts[k]`` on."""

    starts: np.ndarray
    targets: np.ndarray

    def target_at(self, t) -> np.ndarray:
        k = np.searchsorted(self.starts, np.asarray(t), side="right") - 1
        return self.targets[np.clip(k, 0, len(self.targets) - 1)]


def wandering_gaze(duration_s: float, rng: np.random.Generator, *, mean_fixation_s: float = 0.35) -> GazeTrack:
    """Natural looking around: gamma-distributed fixations (shape 3) between saccades to random targets."""
    starts, t = [0.0], 0.0
    while t < duration_s:
        t += rng.gamma(3.0, mean_fixation_s / 3.0)
        starts.append(t)
    return GazeTrack(np.array(starts), rng.uniform(0.15, 0.85, size=(len(starts), 2)))


def gaze_samples(times, track: GazeTrack, blinks, rng: np.random.Generator, *, noise: float = 0.01,
                 geometry: EyeGeometry = EyeGeometry()):
    """Gaze (t, norm_pos, confidence): noisy around the target, garbage at low confidence while the lid is down."""
    from pupil_plugin.core.eye_events import GazeSample

    rows = geometry.lid_row(aperture(times, blinks))
    targets = track.target_at(times)
    out = []
    for t, row, target in zip(times, rows, targets):
        visible = visible_pupil_fraction(geometry, row)
        if visible < 0.35:
            conf, pos = float(rng.uniform(0.0, 0.1)), rng.uniform(0, 1, 2)
        else:
            conf = float(np.clip(0.97 * (visible - 0.35) / 0.65 + rng.normal(0, 0.02), 0, 1))
            spread = noise if visible > 0.8 else 0.1
            pos = target + rng.normal(0, spread, 2)
        out.append(GazeSample(float(t), (float(pos[0]), float(pos[1])), conf, (0.0, 0.0, 1.0), (0.02, 0.015, -0.02)))
    return out


# --- the synthetic data is what it says ------------------------------------------------------------------------


def test_aperture_follows_the_kinematics():
    b = BlinkSpec(1.0, close_s=0.1, closed_s=0.2, open_s=0.1)
    t = np.array([0.99, 1.0, 1.05, 1.1, 1.2, 1.3, 1.35, 1.4, 1.41])
    np.testing.assert_allclose(aperture(t, [b]), [1, 1, 0.5, 0, 0, 0, 0.5, 1, 1], atol=1e-12)


def test_truth_interval_is_where_the_lid_crosses_the_pupil_centre():
    g = EyeGeometry()
    b = BlinkSpec(2.0)
    onset, offset = truth_closed_intervals([b], g)[0]
    for t in (onset, offset):
        assert g.lid_row(aperture([t], [b]))[0] == pytest.approx(g.centre[1], abs=1e-6)
    assert b.start_s < onset < offset < b.end_s


def test_rendered_lid_covers_the_pupil_when_shut():
    g, rng = EyeGeometry(), np.random.default_rng(0)
    cx, cy = (int(c) for c in g.centre)
    open_img = render_eye(g, g.lid_row(1.0), rng)
    shut_img = render_eye(g, g.lid_row(0.0), rng)
    assert open_img[cy, cx] < 60 and shut_img[cy, cx] > 150


def test_visible_fraction_matches_pixel_count():
    g = EyeGeometry()
    yy, xx = np.mgrid[0:g.size, 0:g.size]
    pupil = (xx - g.centre[0]) ** 2 + (yy - g.centre[1]) ** 2 <= g.pupil_radius ** 2
    for row in (170.0, 200.0, 210.0, 225.0, 240.0):
        counted = np.count_nonzero(pupil & (yy >= row)) / np.count_nonzero(pupil)
        assert visible_pupil_fraction(g, row) == pytest.approx(counted, abs=0.03)


def test_natural_blinking_rate_and_pairs():
    rng = np.random.default_rng(1)
    blinks = natural_blinks(1800.0, rng)
    rate = len(blinks) / 30.0
    assert 15.0 <= rate <= 22.0
    gaps = np.array([b.start_s - a.end_s for a, b in zip(blinks, blinks[1:])])
    assert np.all(gaps > 0)
    assert 0.05 < np.mean(gaps < 0.5) < 0.3  # close pairs are common, as in life
    durations = np.array([b.end_s - b.start_s for b in blinks])
    assert durations.min() >= 0.1 - 1e-9 and durations.max() <= 0.4 + 1e-9
