"""Command gate: a double blink becomes a command only when it looks deliberate.

Natural blinks come in close pairs many times a minute, so "two blinks within 0.5 s" alone fires constantly. A user
who commands the arm looks at the target, double-blinks and keeps looking at it; a natural pair mostly falls
between saccades. The gate checks, for each double blink from the blink detector (reasons in ``docs/eye_events.md``):

1. refractory — no command within ``refractory_s`` after the previous accepted one;
2. closure length — both closures last at least ``min_closure_s`` (deliberate blinks are longer than the
   shortest natural ones);
3. quiet before — no other closure in the ``quiet_before_s`` before the first blink (off by default);
4. nothing after — no further closure between the second blink and the decision (a triple blink is not a command);
5. fixation before — over ``min_fixation_before_s`` ending ``fixation_lead_s`` before the first blink, the gaze was
   confident (``min_confident_fraction``) and still (Eq. 4.4 dispersion ≤ ``dispersion_threshold``);
6. fixation after — the same over ``post_window_s`` starting ``post_lag_s`` after the second blink ended;
7. same target — the weighted gaze centroids before and after are within ``max_target_shift`` (normalised units).

The decision waits until both the gaze and the eye-openness streams have passed the end of the post window (a
third blink could still come); if one stream never gets there within ``decision_timeout_s`` the double blink is
refused. Decisions carry their reason either way.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from pupil_plugin.core.blink_detector import (Blink, BlinkEvent, ClosureOnset, DetectorReset, DoubleBlink,
                                              RejectedClosure)
from pupil_plugin.core.eye_openness import check_param
from pupil_plugin.core.fixation_detector import GazePoint, weighted_centroid, weighted_dispersion

__all__ = ["GateParams", "CommandDecision", "CommandGate"]

_MIN_WINDOW_SAMPLES = 3
_MIN_SPAN_FRACTION = 0.7  # confident samples must cover this much of a window, not cluster at one end


@dataclass(frozen=True)
class GateParams:
    """Command gate settings (seconds, normalised image units). ``enabled=False`` passes every double blink."""

    enabled: bool = True
    refractory_s: float = 2.0
    min_closure_s: float = 0.1
    quiet_before_s: float = 0.0
    min_counted_closure_s: float = 0.03
    min_fixation_before_s: float = 1.0
    fixation_lead_s: float = 0.1
    post_lag_s: float = 0.1
    post_window_s: float = 0.4
    dispersion_threshold: float = 0.07
    max_target_shift: float = 0.08
    min_confidence: float = 0.6
    min_confident_fraction: float = 0.6
    decision_timeout_s: float = 1.0

    def __post_init__(self):
        if not isinstance(self.enabled, bool):
            raise ValueError(f"enabled must be a bool, got {self.enabled!r}")
        positive = ("min_fixation_before_s", "post_window_s", "dispersion_threshold", "max_target_shift",
                    "decision_timeout_s")
        for name in positive:
            check_param(self, name, low=0.0, low_open=True)
        for name in ("refractory_s", "min_closure_s", "quiet_before_s", "min_counted_closure_s", "fixation_lead_s",
                     "post_lag_s"):
            check_param(self, name, low=0.0)
        for name in ("min_confidence", "min_confident_fraction"):
            check_param(self, name, low=0.0, high=1.0)

    @property
    def history_s(self) -> float:
        """How much gaze and closure history the gate must keep before a double blink's first onset."""
        return max(self.quiet_before_s, self.fixation_lead_s + self.min_fixation_before_s) + 2.0


@dataclass(frozen=True)
class CommandDecision:
    """What the gate made of one double blink. Truthy when it is a command.

    ``target_norm_pos`` is the weighted gaze centroid before the first blink (NaN when unknown);
    ``dispersion_before`` / ``dispersion_after`` the Eq. 4.4 dispersions of the two windows and ``target_shift``
    the distance between their centroids (normalised units; NaN when not computed).
    """

    accepted: bool
    reason: str
    t_pupil_s: float
    double_blink: DoubleBlink
    target_norm_pos: tuple[float, float] = (math.nan, math.nan)
    dispersion_before: float = math.nan
    dispersion_after: float = math.nan
    target_shift: float = math.nan

    def __bool__(self) -> bool:
        return self.accepted


@dataclass(frozen=True)
class _Window:
    ok: bool
    reason: str
    dispersion: float = math.nan
    centroid: np.ndarray | None = None


class CommandGate:
    """Streaming gate. Feed it gaze (``add_gaze``) and blink events (``add_blink_events``); ``poll()`` decides.

    Parameters
    ----------
    params : GateParams
    """

    def __init__(self, params: GateParams = GateParams()):
        self.params = params
        self._gaze: deque[GazePoint] = deque()
        self._closures: deque[tuple[float, float]] = deque()
        self._pending: list[DoubleBlink] = []
        self._closed_since: float | None = None
        self._gaze_t = -math.inf
        self._eye_t = -math.inf
        self._last_command_s = -math.inf

    # --- input -------------------------------------------------------------------------------------------------

    def add_gaze(self, point: GazePoint) -> None:
        if not isinstance(point, GazePoint):
            raise ValueError(f"CommandGate.add_gaze needs a GazePoint, got {type(point).__name__}")
        if point.t_pupil_s < self._gaze_t:
            self._gaze.clear()  # clock reset: old gaze cannot be compared with new
        self._gaze.append(point)
        self._gaze_t = point.t_pupil_s
        horizon = self._gaze_t - self._keep_s()
        while self._gaze and self._gaze[0].t_pupil_s < horizon:
            self._gaze.popleft()

    def add_blink_events(self, events: Sequence[BlinkEvent], t_pupil_s: float) -> list[CommandDecision]:
        """Record the blink detector's events; ``t_pupil_s`` is how far the eye-openness stream has got.

        Returns decisions forced by the events (a detector reset refuses pending double blinks).
        """
        decisions = []
        for event in events:
            if isinstance(event, ClosureOnset):
                self._closed_since = event.t_pupil_s
            elif isinstance(event, (Blink, RejectedClosure)):
                self._closed_since = None
                if event.offset_s - event.onset_s >= self.params.min_counted_closure_s:
                    self._closures.append((event.onset_s, event.offset_s))
            elif isinstance(event, DoubleBlink):
                if self.params.enabled:
                    self._pending.append(event)
                else:
                    decisions.append(self._decide_ungated(event))
            elif isinstance(event, DetectorReset):
                self._closed_since = None
                decisions.extend(self._refuse_pending(event.t_pupil_s, f"blink detector reset: {event.reason}"))
                if event.t_pupil_s < self._eye_t:  # the clock went back: nothing of the old time base compares
                    self._forget_clocks()
        self._eye_t = max(self._eye_t, float(t_pupil_s))
        horizon = self._eye_t - self._keep_s()
        while self._closures and self._closures[0][1] < horizon:
            self._closures.popleft()
        return decisions

    def reset(self, t_pupil_s: float, reason: str) -> list[CommandDecision]:
        """Forget all history; pending double blinks are refused with ``reason``."""
        decisions = self._refuse_pending(t_pupil_s, reason)
        self._forget_clocks()
        return decisions

    def _forget_clocks(self) -> None:
        """Drop what is measured in the present time base (a reset, or Pupil time set back)."""
        self._gaze.clear()
        self._closures.clear()
        self._closed_since = None
        self._gaze_t = self._eye_t = self._last_command_s = -math.inf

    def _keep_s(self) -> float:
        p = self.params
        return p.history_s + p.post_lag_s + p.post_window_s + p.decision_timeout_s

    def _refuse_pending(self, t: float, reason: str) -> list[CommandDecision]:
        decisions = [CommandDecision(False, reason, t, db) for db in self._pending]
        self._pending = []
        return decisions

    # --- decisions ---------------------------------------------------------------------------------------------

    def _deadline(self, db: DoubleBlink) -> float:
        return db.second.offset_s + self.params.post_lag_s + self.params.post_window_s

    def poll(self) -> list[CommandDecision]:
        """Decide every pending double blink whose post window both streams have passed (or timed out)."""
        decisions, still = [], []
        for db in self._pending:
            deadline = self._deadline(db)
            if self._gaze_t >= deadline and self._eye_t >= deadline:
                decisions.append(self._decide(db, deadline))
            elif max(self._gaze_t, self._eye_t) >= deadline + self.params.decision_timeout_s:
                missing = "gaze" if self._gaze_t < deadline else "eye openness"
                decisions.append(CommandDecision(False, f"no {missing} data after the double blink",
                                                 max(self._gaze_t, self._eye_t), db))
            else:
                still.append(db)
        self._pending = still
        return decisions

    def _decide_ungated(self, db: DoubleBlink) -> CommandDecision:
        self._last_command_s = db.t_pupil_s
        return CommandDecision(True, "accepted (gate disabled)", db.t_pupil_s, db)

    def _window(self, t0: float, t1: float, label: str) -> _Window:
        p = self.params
        samples = [g for g in self._gaze if t0 <= g.t_pupil_s <= t1]
        confident = [g for g in samples if g.confidence >= p.min_confidence]
        if len(confident) < _MIN_WINDOW_SAMPLES:
            return _Window(False, f"only {len(confident)} confident gaze samples {label}")
        fraction = len(confident) / len(samples)
        if fraction < p.min_confident_fraction:
            return _Window(False, f"gaze confidence too low {label} ({fraction:.0%} of samples ≥ "
                                  f"{p.min_confidence:.2f}, need {p.min_confident_fraction:.0%})")
        span = confident[-1].t_pupil_s - confident[0].t_pupil_s
        if span < _MIN_SPAN_FRACTION * (t1 - t0):
            return _Window(False, f"confident gaze covers only {span:.2f} s of the {t1 - t0:.2f} s {label}")
        points = np.array([g.norm_pos for g in confident])
        weights = np.array([g.confidence for g in confident])
        dispersion = weighted_dispersion(points, weights)
        centroid = weighted_centroid(points, weights)
        if dispersion > p.dispersion_threshold:
            return _Window(False, f"gaze not fixated {label} (dispersion {dispersion:.3f} > "
                                  f"{p.dispersion_threshold:.3f})", dispersion, centroid)
        return _Window(True, "", dispersion, centroid)

    def _decide(self, db: DoubleBlink, t: float) -> CommandDecision:
        p = self.params

        def refuse(reason: str, before: _Window | None = None, after: _Window | None = None) -> CommandDecision:
            return CommandDecision(False, reason, t, db,
                                   dispersion_before=before.dispersion if before else math.nan,
                                   dispersion_after=after.dispersion if after else math.nan)

        since = db.first.onset_s - self._last_command_s
        if since < p.refractory_s:
            return refuse(f"refractory: {since:.2f} s since the last command (< {p.refractory_s:.2f} s)")
        shortest = min(db.first.duration_s, db.second.duration_s)
        if shortest < p.min_closure_s:
            return refuse(f"closure of {shortest * 1e3:.0f} ms is shorter than the deliberate "
                          f"{p.min_closure_s * 1e3:.0f} ms")
        own = {(db.first.onset_s, db.first.offset_s), (db.second.onset_s, db.second.offset_s)}
        for onset, offset in self._closures:
            if (onset, offset) in own:
                continue
            if db.first.onset_s - p.quiet_before_s <= offset < db.first.onset_s:
                return refuse(f"another closure {db.first.onset_s - offset:.2f} s before the double blink")
            if db.second.offset_s < onset <= t:
                return refuse(f"another closure {onset - db.second.offset_s:.2f} s after the double blink")
        if self._closed_since is not None and self._closed_since > db.second.offset_s:
            return refuse("the eye closed again after the double blink")
        end_before = db.first.onset_s - p.fixation_lead_s
        before = self._window(end_before - p.min_fixation_before_s, end_before, "before the first blink")
        if not before.ok:
            return refuse(before.reason, before)
        start_after = db.second.offset_s + p.post_lag_s
        after = self._window(start_after, start_after + p.post_window_s, "after the second blink")
        if not after.ok:
            return refuse(after.reason, before, after)
        shift = float(np.linalg.norm(after.centroid - before.centroid))
        if shift > p.max_target_shift:
            return CommandDecision(False, f"gaze moved {shift:.3f} across the blinks (> {p.max_target_shift:.3f})",
                                   t, db, dispersion_before=before.dispersion, dispersion_after=after.dispersion,
                                   target_shift=shift)
        self._last_command_s = db.t_pupil_s
        return CommandDecision(True, "accepted", t, db, tuple(float(c) for c in before.centroid),
                               before.dispersion, after.dispersion, shift)
