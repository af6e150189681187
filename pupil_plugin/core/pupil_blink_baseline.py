"""Pupil Capture's built-in online blink detector, reimplemented for comparison (reference: ``pupil.md`` §12).

Pupil runs it once per world frame on all 2D pupil datums (both eyes in one history) received since the previous
frame: the history keeps the samples of the last ``history_length_s`` (plus the one just before, so that it spans
the whole length); once it spans that long, a box filter of N taps (+1/N for the older half, −1/N for the newer
half, 0 in the middle when N is odd) is applied to the confidences and divided by 0.45. A response above
``onset_confidence_threshold`` is an "onset", below ``-offset_confidence_threshold`` an "offset", stamped with the
middle sample's time. It emits one event per world frame for as long as the response stays beyond a threshold.

Pupil's online detector never merges them; for scoring we do what its offline detector does: a run of onsets
followed by a run of offsets is one blink from the first onset to the last offset (:func:`merge_blink_events`).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from typing import Iterable, Sequence

import numpy as np

from pupil_plugin.core.eye_openness import check_param

__all__ = ["PupilBlinkParams", "PupilConfidence", "PupilBlinkEvent", "PupilBlinkBaseline", "merge_blink_events"]

_RESPONSE_SCALE = 0.45  # Pupil: "a response of ±0.45 seems sufficient for a confidence of 1"


@dataclass(frozen=True)
class PupilBlinkParams:
    """Pupil's defaults (UI ranges 0.1–0.5 s and 0–1)."""

    history_length_s: float = 0.2
    onset_confidence_threshold: float = 0.5
    offset_confidence_threshold: float = 0.5

    def __post_init__(self):
        check_param(self, "history_length_s", low=0.0, low_open=True)
        check_param(self, "onset_confidence_threshold", low=0.0)
        check_param(self, "offset_confidence_threshold", low=0.0)


@dataclass(frozen=True)
class PupilConfidence:
    """What the baseline reads from a pupil datum: its topic (e.g. ``"pupil.0.2d"``), time and confidence."""

    topic: str
    t_pupil_s: float
    confidence: float


@dataclass(frozen=True)
class PupilBlinkEvent:
    """One online event: ``kind`` "onset" or "offset", ``confidence = min(|response|, 1)``."""

    kind: str
    t_pupil_s: float
    confidence: float


class PupilBlinkBaseline:
    """Pupil's online confidence-filter detector: ``update(datums_of_one_world_frame) -> list[PupilBlinkEvent]``."""

    def __init__(self, params: PupilBlinkParams = PupilBlinkParams()):
        self.params = params
        self._history: deque[PupilConfidence] = deque()

    def update(self, datums: Iterable[PupilConfidence]) -> list[PupilBlinkEvent]:
        """Process the pupil datums of one world frame; at most one event comes back, as in Pupil."""
        history = self._history
        for datum in datums:
            if not isinstance(datum, PupilConfidence):
                raise ValueError(f"PupilBlinkBaseline.update needs PupilConfidence items, got {type(datum).__name__}")
            if "2d" in datum.topic and math.isfinite(datum.t_pupil_s) and math.isfinite(datum.confidence):
                history.append(datum)
        if not history:
            return []
        if history[-1].t_pupil_s < history[0].t_pupil_s:
            history.clear()  # inconsistent timestamps: Pupil resets its history
            return []
        age_threshold = history[-1].t_pupil_s - self.params.history_length_s
        while len(history) > 1 and history[1].t_pupil_s < age_threshold:
            history.popleft()
        n = len(history)
        if n < 2 or history[-1].t_pupil_s - history[0].t_pupil_s < self.params.history_length_s:
            return []
        taps = np.full(n, 1.0 / n)
        taps[n // 2:] *= -1.0
        if n % 2 == 1:
            taps[n // 2] = 0.0
        confidences = np.fromiter((d.confidence for d in history), dtype=np.float64, count=n)
        response = float(confidences @ taps) / _RESPONSE_SCALE
        if response > self.params.onset_confidence_threshold:
            kind = "onset"
        elif response < -self.params.offset_confidence_threshold:
            kind = "offset"
        else:
            return []
        return [PupilBlinkEvent(kind, history[n // 2].t_pupil_s, min(abs(response), 1.0))]


def merge_blink_events(events: Sequence[PupilBlinkEvent]) -> list[tuple[float, float]]:
    """Blinks (start_s, end_s) from online events: an onset run then an offset run, first onset to last offset.

    Offsets with no onset before them and an onset run with no offset after it are dropped (no complete blink).
    """
    blinks: list[tuple[float, float]] = []
    start = end = None
    for event in sorted(events, key=lambda e: e.t_pupil_s):
        if event.kind == "onset":
            if end is not None:
                blinks.append((start, end))
                start = end = None
            if start is None:
                start = event.t_pupil_s
        elif event.kind == "offset" and start is not None:
            end = event.t_pupil_s
    if start is not None and end is not None:
        blinks.append((start, end))
    return blinks
