"""Blink state machine: ``is_closed`` → ``blink`` → ``double_blink`` (thesis §4.3, Table 6), one or two eyes.

Fed :class:`~pupil_plugin.core.eye_openness.OpennessSample` s; time comes from the samples. The state follows the
low-passed ``is_closed``; the onset and offset *times* are interpolated where the unfiltered openness
(``openness_raw``) last crossed 0.5 — the shade threshold, by construction of the openness scale — so they carry
neither the eye frame quantisation nor the filter's lag (~0.7 frame at α = 0.4).

With two eyes the eye counts as closed while *every eye with fresh data* is closed: a wink or one eye's detector
noise is not a blink, and when one eye's stream stops the other carries on alone. The combined onset is the time
the last eye closed, the offset the time the first eye opened.

A closure is a ``blink`` when ``minimum_blink_duration_s ≤ duration ≤ maximum_blink_duration_s``. Two blinks make a
``double_blink`` when the second *starts* between ``minimum_double_blink_wait_s`` and ``maximum_double_blink_wait_s``
after the first *ended* (the open interval between them). A blink used in a double blink cannot start another one,
so three quick blinks give one double blink. A closure shorter than the minimum is ignored (detector noise); a
longer one breaks any pending pair. A gap in the data longer than ``max_sample_gap_s`` or a clock jump backwards
aborts the closure in progress and the pending pair: what happened in the gap is unknown.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from pupil_plugin.core.eye_openness import OpennessSample, check_param

__all__ = [
    "BlinkParams",
    "ClosureOnset",
    "Blink",
    "RejectedClosure",
    "DoubleBlink",
    "DetectorReset",
    "BlinkEvent",
    "BlinkDetector",
    "IntervalScore",
    "score_intervals",
]


#: Upper bound of every blink duration and double-blink wait (s): Table 6's are 0.35 and 0.5 s.
MAX_BLINK_TIMING_S = 1.5


@dataclass(frozen=True)
class BlinkParams:
    """Timing windows in seconds; defaults are the thesis's Table 6."""

    minimum_blink_duration_s: float = 0.03
    maximum_blink_duration_s: float = 0.35
    minimum_double_blink_wait_s: float = 0.04
    maximum_double_blink_wait_s: float = 0.5
    max_sample_gap_s: float = 0.1

    def __post_init__(self):
        # Bounded above: a profile with a 1000 s wait would make any two blinks a command.
        for name in ("minimum_blink_duration_s", "maximum_blink_duration_s", "minimum_double_blink_wait_s",
                     "maximum_double_blink_wait_s"):
            check_param(self, name, low=0.0, high=MAX_BLINK_TIMING_S)
        check_param(self, "max_sample_gap_s", low=0.0, low_open=True)
        if self.minimum_blink_duration_s >= self.maximum_blink_duration_s:
            raise ValueError(f"minimum_blink_duration_s ({self.minimum_blink_duration_s}) must be < "
                             f"maximum_blink_duration_s ({self.maximum_blink_duration_s})")
        if self.minimum_double_blink_wait_s >= self.maximum_double_blink_wait_s:
            raise ValueError(f"minimum_double_blink_wait_s ({self.minimum_double_blink_wait_s}) must be < "
                             f"maximum_double_blink_wait_s ({self.maximum_double_blink_wait_s})")


# --- events ------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ClosureOnset:
    """The eye(s) just closed (``is_closed`` became true) at ``t_pupil_s``."""

    t_pupil_s: float


@dataclass(frozen=True)
class Blink:
    """A closure of valid blink duration; emitted when the eye reopens."""

    onset_s: float
    offset_s: float

    @property
    def duration_s(self) -> float:
        return self.offset_s - self.onset_s

    @property
    def t_pupil_s(self) -> float:
        return self.offset_s


@dataclass(frozen=True)
class RejectedClosure:
    """A closure that is not a blink (falsy), with the reason."""

    onset_s: float
    offset_s: float
    reason: str

    def __bool__(self) -> bool:
        return False

    @property
    def t_pupil_s(self) -> float:
        return self.offset_s


@dataclass(frozen=True)
class DoubleBlink:
    """Two blinks with a valid wait between them; emitted when the second ends."""

    first: Blink
    second: Blink

    @property
    def gap_s(self) -> float:
        return self.second.onset_s - self.first.offset_s

    @property
    def t_pupil_s(self) -> float:
        return self.second.offset_s


@dataclass(frozen=True)
class DetectorReset:
    """The detector dropped its state (data gap, clock jump); no double blink spans this."""

    t_pupil_s: float
    reason: str


BlinkEvent = ClosureOnset | Blink | RejectedClosure | DoubleBlink | DetectorReset


# --- the state machine ----------------------------------------------------------------------------------------------


_RECENT = 4  # samples kept per eye to find the unfiltered crossing behind a filtered one


@dataclass
class _EyeTrack:
    closed: bool
    crossing_s: float  # time of this eye's latest open/closed transition
    last_t: float
    recent: deque  # (t, openness_raw, openness) of the last samples


class BlinkDetector:
    """Streaming blink / double-blink detector: ``update(sample) -> list[BlinkEvent]``.

    Parameters
    ----------
    params : BlinkParams
    """

    def __init__(self, params: BlinkParams = BlinkParams()):
        self.params = params
        self._eyes: dict[int, _EyeTrack] = {}
        self._clear()

    def _clear(self) -> None:
        self._eyes.clear()
        self._closed = False
        self._onset_s = math.nan
        self._pending: Blink | None = None
        self._newest_t = -math.inf

    @property
    def is_closed(self) -> bool:
        """Combined closed state after the latest sample."""
        return self._closed

    def _abort(self, t: float, reason: str) -> list[BlinkEvent]:
        events: list[BlinkEvent] = []
        if self._closed:
            events.append(RejectedClosure(self._onset_s, t, reason))
        # Always, even with nothing closed or pending here: a double blink already handed on must not be decided
        # over data nobody saw (a third closure in the gap would make it a triple blink).
        events.append(DetectorReset(t, reason))
        self._closed = False
        self._pending = None
        return events

    def update(self, sample: OpennessSample) -> list[BlinkEvent]:
        """Process one eye's sample; events come back in time order."""
        if not isinstance(sample, OpennessSample):
            raise ValueError(f"BlinkDetector.update needs an OpennessSample, got {type(sample).__name__}")
        t, eye = sample.t_pupil_s, sample.eye_id
        track = self._eyes.get(eye)
        events: list[BlinkEvent] = []
        if track is not None and t < track.last_t:
            events = self._abort(t, f"eye{eye} clock went back {track.last_t - t:.3f} s")
            self._clear()
            track = None
        elif track is not None and t - track.last_t > self.params.max_sample_gap_s:
            events = self._abort(t, f"eye{eye} data gap of {t - track.last_t:.3f} s")
            track = None
        if track is None:
            track = self._eyes[eye] = _EyeTrack(sample.is_closed, t, t, deque(maxlen=_RECENT))
            track.recent.append((t, sample.openness_raw, sample.openness))
        else:
            track.recent.append((t, sample.openness_raw, sample.openness))
            if sample.is_closed != track.closed:
                track.crossing_s = _crossing_time(track.recent, closing=sample.is_closed)
                track.closed = sample.is_closed
            track.last_t = t
        self._newest_t = max(self._newest_t, t)
        events.extend(self._combine())
        return events

    def _combine(self) -> list[BlinkEvent]:
        fresh = [tr for tr in self._eyes.values() if self._newest_t - tr.last_t <= self.params.max_sample_gap_s]
        closed = bool(fresh) and all(tr.closed for tr in fresh)
        if closed == self._closed:
            return []
        self._closed = closed
        if closed:
            self._onset_s = max(tr.crossing_s for tr in fresh)
            return [ClosureOnset(self._onset_s)]
        opened = [tr.crossing_s for tr in fresh if not tr.closed and tr.crossing_s >= self._onset_s]
        offset = min(opened) if opened else self._newest_t
        return self._classify(self._onset_s, offset)

    def _classify(self, onset: float, offset: float) -> list[BlinkEvent]:
        p = self.params
        duration = offset - onset
        if duration < p.minimum_blink_duration_s:
            return [RejectedClosure(onset, offset, f"closure of {duration * 1e3:.0f} ms is shorter than "
                                                   f"{p.minimum_blink_duration_s * 1e3:.0f} ms")]
        if duration > p.maximum_blink_duration_s:
            self._pending = None
            return [RejectedClosure(onset, offset, f"closure of {duration * 1e3:.0f} ms is longer than "
                                                   f"{p.maximum_blink_duration_s * 1e3:.0f} ms")]
        blink = Blink(onset, offset)
        events: list[BlinkEvent] = [blink]
        first = self._pending
        if first is not None and p.minimum_double_blink_wait_s <= onset - first.offset_s <= p.maximum_double_blink_wait_s:
            events.append(DoubleBlink(first, blink))
            self._pending = None
        else:
            self._pending = blink
        return events


def _crossing_time(recent: deque, *, closing: bool) -> float:
    """When the openness went through 0.5 in this direction, linearly between two samples.

    The latest such crossing of the unfiltered openness among the recent samples; else that of the filtered one
    between the last two samples; else the last sample's time.
    """
    samples = list(recent)
    for column in (1, 2):
        pairs = list(zip(samples[:-1], samples[1:]))
        if column == 2:
            pairs = pairs[-1:]
        for (t0, *v0), (t1, *v1) in reversed(pairs):
            a, b = v0[column - 1], v1[column - 1]
            if (a > 0.5 >= b) if closing else (a < 0.5 <= b):
                return t0 + (a - 0.5) / (a - b) * (t1 - t0)
    return samples[-1][0]


# --- scoring against ground truth ------------------------------------------------------------------------------------


@dataclass(frozen=True)
class IntervalScore:
    """Detected vs true intervals: counts, precision / recall / F1, onset and offset errors of the matches (s)."""

    true_positives: int
    false_positives: int
    false_negatives: int
    onset_errors_s: np.ndarray  #: detected - true, one per match
    offset_errors_s: np.ndarray

    @property
    def precision(self) -> float:
        n = self.true_positives + self.false_positives
        return self.true_positives / n if n else math.nan

    @property
    def recall(self) -> float:
        n = self.true_positives + self.false_negatives
        return self.true_positives / n if n else math.nan

    @property
    def f1(self) -> float:
        p, r = self.precision, self.recall
        return 2 * p * r / (p + r) if p + r > 0 else math.nan

    def summary(self) -> dict:
        """JSON-able figures: counts, P/R/F1, median / p95 / max absolute onset and offset errors in ms."""
        out = {"tp": self.true_positives, "fp": self.false_positives, "fn": self.false_negatives,
               "precision": self.precision, "recall": self.recall, "f1": self.f1}
        for name, errors in (("onset", self.onset_errors_s), ("offset", self.offset_errors_s)):
            magnitude = np.abs(errors) * 1e3
            for stat, fn in (("median", np.median), ("p95", lambda a: np.percentile(a, 95)), ("max", np.max)):
                out[f"{name}_abs_error_ms_{stat}"] = float(fn(magnitude)) if magnitude.size else math.nan
        return {k: (float(v) if isinstance(v, float) else v) for k, v in out.items()}


def _check_intervals(intervals, name: str) -> np.ndarray:
    arr = np.asarray(intervals, dtype=np.float64).reshape(-1, 2) if len(intervals) else np.zeros((0, 2))
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite (onset, offset) pairs")
    if np.any(arr[:, 1] < arr[:, 0]):
        raise ValueError(f"{name} has an interval that ends before it starts")
    return arr[np.argsort(arr[:, 0], kind="stable")]


def score_intervals(detected: Sequence[tuple[float, float]], truth: Sequence[tuple[float, float]], *,
                    tolerance_s: float = 0.0) -> IntervalScore:
    """Match detected (onset, offset) intervals to true ones one-to-one and score them.

    A detected interval matches a true one when they overlap after widening both by ``tolerance_s``; each true
    interval takes the unmatched detection with the largest overlap (ties: nearest onset).

    Parameters
    ----------
    detected, truth : sequence of (onset_s, offset_s)
    tolerance_s : float
        Slack for intervals that touch without overlapping.
    """
    det = _check_intervals(detected, "detected")
    tru = _check_intervals(truth, "truth")
    used = np.zeros(len(det), dtype=bool)
    onset_err, offset_err = [], []
    for t0, t1 in tru:
        overlap = np.minimum(det[:, 1], t1 + tolerance_s) - np.maximum(det[:, 0], t0 - tolerance_s)
        candidates = np.flatnonzero((overlap >= 0) & ~used)
        if candidates.size == 0:
            continue
        order = np.lexsort((np.abs(det[candidates, 0] - t0), -overlap[candidates]))
        k = candidates[order[0]]
        used[k] = True
        onset_err.append(det[k, 0] - t0)
        offset_err.append(det[k, 1] - t1)
    tp = int(used.sum())
    return IntervalScore(tp, int(len(det) - tp), int(len(tru) - tp), np.asarray(onset_err), np.asarray(offset_err))
