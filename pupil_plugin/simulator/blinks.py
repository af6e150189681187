"""Eyelid kinematics and blink schedules: commanded single and double blinks, natural blinking.

A blink is one closure of the upper eyelid: it starts closing at ``t_start_s``, is fully closed after
``closing_s``, stays closed for ``closed_s`` and is open again ``opening_s`` later. Closure runs from 0
(open) to 1 (closed) with a raised-cosine profile in each moving phase, which has the bell-shaped lid
velocity of real blinks (peak velocity mid-phase, zero at the turning points).

Timing facts used (thesis §3.2.1 and §4.3, Table 6): a blink takes about 100 ms to close, a deliberate
one stays closed for up to ~300 ms and takes about 100 ms to reopen; natural blinks last 100–400 ms in
all and come 15–20 times per minute as a Poisson-like process, some of them in closely spaced pairs
(under 500 ms apart), which is exactly what a double-blink command detector can mistake for a command.

The **closure interval** of a blink is ``[t_half_closed_s, t_half_open_s]``: from the moment the lid passes
half closure on the way down to the moment it passes half closure on the way up. That is the ground truth
a detector's "closed" state is scored against; the gap of a double blink is measured between the two
closure intervals (the same quantity as the thesis's ``minimum/maximum_double_blink_wait``).

Times are Pupil time in seconds (``t_pupil_s``). Randomness comes from an ``rng`` argument.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

__all__ = [
    "Blink",
    "BlinkKind",
    "check_blinks",
    "closure_at",
    "commanded_single_blink",
    "commanded_double_blink",
    "natural_blinks",
    "merge_schedules",
    "closure_intervals",
]


class BlinkKind:
    """Why a blink happened (ground-truth label). Plain strings so they serialise as they are."""

    COMMANDED_SINGLE = "commanded_single"
    COMMANDED_DOUBLE = "commanded_double"
    NATURAL = "natural"
    NATURAL_PAIR = "natural_pair"  #: one of two closely spaced natural blinks

    ALL = (COMMANDED_SINGLE, COMMANDED_DOUBLE, NATURAL, NATURAL_PAIR)


@dataclass(frozen=True)
class Blink:
    """One eyelid closure.

    Parameters
    ----------
    t_start_s : float
        Pupil time the lid starts to close.
    closing_s, closed_s, opening_s : float
        Durations of the closing phase, the fully closed hold and the opening phase (s).
    kind : str
        One of ``BlinkKind.ALL``.
    group : int
        Blinks that belong together (the two of a double blink or of a natural pair) share a group
        number; a lone blink has its own.
    """

    t_start_s: float
    closing_s: float
    closed_s: float
    opening_s: float
    kind: str = BlinkKind.NATURAL
    group: int = 0

    def __post_init__(self):
        for name in ("t_start_s", "closing_s", "closed_s", "opening_s"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)):
                raise ValueError(f"Blink.{name} must be a number, got {value!r}")
            if not np.isfinite(value):
                raise ValueError(f"Blink.{name} must be finite, got {value}")
            object.__setattr__(self, name, float(value))
        if self.closing_s <= 0 or self.opening_s <= 0:
            raise ValueError(f"Blink closing_s and opening_s must be > 0, got {self.closing_s}, {self.opening_s}")
        if self.closed_s < 0:
            raise ValueError(f"Blink.closed_s must be >= 0, got {self.closed_s}")
        if self.kind not in BlinkKind.ALL:
            raise ValueError(f"Blink.kind must be one of {BlinkKind.ALL}, got {self.kind!r}")
        object.__setattr__(self, "group", int(self.group))

    @property
    def duration_s(self) -> float:
        return self.closing_s + self.closed_s + self.opening_s

    @property
    def t_end_s(self) -> float:
        """Pupil time the lid is fully open again."""
        return self.t_start_s + self.duration_s

    @property
    def t_closed_s(self) -> float:
        """Start of the fully closed hold."""
        return self.t_start_s + self.closing_s

    @property
    def t_reopening_s(self) -> float:
        """End of the fully closed hold."""
        return self.t_closed_s + self.closed_s

    @property
    def t_half_closed_s(self) -> float:
        """The lid passes half closure going down (the raised cosine is symmetric in each phase)."""
        return self.t_start_s + 0.5 * self.closing_s

    @property
    def t_half_open_s(self) -> float:
        """The lid passes half closure going up."""
        return self.t_reopening_s + 0.5 * self.opening_s

    def to_dict(self) -> dict:
        """Ground-truth record: the parameters plus the derived instants."""
        out = asdict(self)
        out.update(
            t_end_s=self.t_end_s,
            t_closed_s=self.t_closed_s,
            t_reopening_s=self.t_reopening_s,
            t_half_closed_s=self.t_half_closed_s,
            t_half_open_s=self.t_half_open_s,
        )
        return out


def check_blinks(blinks) -> list[Blink]:
    """Return ``blinks`` sorted by start, or raise ``ValueError`` if any two overlap or one is not a Blink."""
    blinks = list(blinks)
    for i, b in enumerate(blinks):
        if not isinstance(b, Blink):
            raise ValueError(f"blinks[{i}] must be a Blink, got {type(b).__name__}")
    blinks.sort(key=lambda b: b.t_start_s)
    for a, b in zip(blinks, blinks[1:]):
        if b.t_start_s < a.t_end_s:
            raise ValueError(f"blinks overlap: one at {a.t_start_s:.3f} s ends at {a.t_end_s:.3f} s, "
                             f"the next starts at {b.t_start_s:.3f} s")
    return blinks


def closure_at(t_s, blinks) -> np.ndarray:
    """Eyelid closure in [0, 1] (0 open, 1 closed) at the times ``t_s``.

    Parameters
    ----------
    t_s : (N,) float
        Pupil times (s), in any order.
    blinks : sequence of Blink
        Non-overlapping blinks (``check_blinks``).

    Returns
    -------
    (N,) float64 closure.
    """
    t = np.asarray(t_s, dtype=np.float64).reshape(-1)
    blinks = check_blinks(blinks)
    closure = np.zeros(len(t))
    if not blinks or len(t) == 0:
        return closure
    starts = np.array([b.t_start_s for b in blinks])
    # Each time belongs to at most one blink: the last one starting at or before it.
    index = np.searchsorted(starts, t, side="right") - 1
    inside = index >= 0
    if not np.any(inside):
        return closure
    params = np.array([(b.t_start_s, b.closing_s, b.closed_s, b.opening_s) for b in blinks])
    t0, c, h, o = (params[index[inside], k] for k in range(4))
    u = t[inside] - t0
    value = np.zeros(len(u))
    closing = (u >= 0) & (u < c)
    value[closing] = 0.5 * (1.0 - np.cos(np.pi * u[closing] / c[closing]))
    hold = (u >= c) & (u < c + h)
    value[hold] = 1.0
    opening = (u >= c + h) & (u < c + h + o)
    v = (u[opening] - c[opening] - h[opening]) / o[opening]
    value[opening] = 0.5 * (1.0 + np.cos(np.pi * v))
    closure[inside] = value
    return closure


def closure_intervals(blinks) -> np.ndarray:
    """``(N, 2)`` array of ``[t_half_closed_s, t_half_open_s]`` per blink, sorted by time."""
    blinks = check_blinks(blinks)
    return np.array([(b.t_half_closed_s, b.t_half_open_s) for b in blinks]).reshape(-1, 2)


# --- commanded blinks -----------------------------------------------------------------------------------


def _check_time(t_s: float, name: str) -> float:
    if isinstance(t_s, bool) or not isinstance(t_s, (int, float, np.floating, np.integer)) or not np.isfinite(t_s):
        raise ValueError(f"{name} must be a finite number, got {t_s!r}")
    return float(t_s)


def _deliberate_blink(t_start_s: float, rng: np.random.Generator, kind: str, group: int) -> Blink:
    # Deliberate blinks close and reopen in about 100 ms each and hold closed a little longer than a
    # natural one; the hold stays under the ~300 ms the brief allows.
    return Blink(
        t_start_s=t_start_s,
        closing_s=rng.uniform(0.08, 0.11),
        closed_s=rng.uniform(0.04, 0.16),
        opening_s=rng.uniform(0.09, 0.12),
        kind=kind,
        group=group,
    )


def commanded_single_blink(t_start_s: float, *, rng: np.random.Generator, group: int = 0) -> list[Blink]:
    """One deliberate blink starting at ``t_start_s``."""
    t_start_s = _check_time(t_start_s, "t_start_s")
    return [_deliberate_blink(t_start_s, rng, BlinkKind.COMMANDED_SINGLE, group)]


def commanded_double_blink(t_start_s: float, *, rng: np.random.Generator, gap_range_s=(0.15, 0.40),
                           group: int = 0) -> list[Blink]:
    """Two deliberate blinks; the second's closure interval starts ``gap`` after the first's ends.

    Parameters
    ----------
    t_start_s : float
        Pupil time the first blink starts closing.
    gap_range_s : (float, float)
        The gap (s) between the two closure intervals is drawn uniformly from this range.
    """
    t_start_s = _check_time(t_start_s, "t_start_s")
    low, high = (float(v) for v in gap_range_s)
    if not (0.0 < low <= high) or not np.isfinite(high):
        raise ValueError(f"gap_range_s must be 0 < low <= high, got {gap_range_s!r}")
    first = _deliberate_blink(t_start_s, rng, BlinkKind.COMMANDED_DOUBLE, group)
    gap = rng.uniform(low, high)
    second_closing = rng.uniform(0.08, 0.11)
    # t_half_closed(second) = t_half_open(first) + gap
    t_second = first.t_half_open_s + gap - 0.5 * second_closing
    t_second = max(t_second, first.t_end_s)
    second = Blink(t_second, second_closing, rng.uniform(0.04, 0.16), rng.uniform(0.09, 0.12),
                   kind=BlinkKind.COMMANDED_DOUBLE, group=group)
    return [first, second]


# --- natural blinking -----------------------------------------------------------------------------------


def _natural_blink(t_start_s: float, rng: np.random.Generator, kind: str, group: int) -> Blink:
    # Total duration 100–400 ms, most of them short (log-uniform); the lid opens more slowly than it
    # closes, and short blinks barely hold.
    duration = float(np.exp(rng.uniform(np.log(0.10), np.log(0.40))))
    closing = min(0.10, 0.35 * duration)
    opening = min(0.13, 0.45 * duration)
    return Blink(t_start_s, closing, duration - closing - opening, opening, kind=kind, group=group)


def natural_blinks(t_begin_s: float, t_end_s: float, *, rng: np.random.Generator, rate_per_min: float = 17.0,
                   pair_fraction: float = 0.15, pair_gap_range_s=(0.05, 0.45), refractory_s: float = 0.6,
                   first_group: int = 0) -> list[Blink]:
    """Natural blinks between ``t_begin_s`` and ``t_end_s``.

    Blink *events* arrive as a Poisson process with a dead time (``refractory_s`` after each event ends);
    a fraction ``pair_fraction`` of the events are closely spaced pairs whose closure intervals are
    ``pair_gap_range_s`` apart. Counting each blink of a pair, the long-run rate is ``rate_per_min``.

    Parameters
    ----------
    rate_per_min : float
        Blinks per minute (natural range 15–20).
    pair_fraction : float in [0, 1)
        Share of events that are pairs.
    first_group : int
        Group number of the first event; later events count up from it.

    Returns
    -------
    list of Blink, sorted, non-overlapping, all ending before ``t_end_s``.
    """
    t_begin_s = _check_time(t_begin_s, "t_begin_s")
    t_end_s = _check_time(t_end_s, "t_end_s")
    if t_end_s < t_begin_s:
        raise ValueError(f"t_end_s ({t_end_s}) must not be before t_begin_s ({t_begin_s})")
    if not (np.isfinite(rate_per_min) and rate_per_min > 0):
        raise ValueError(f"rate_per_min must be > 0, got {rate_per_min}")
    if not (0.0 <= pair_fraction < 1.0):
        raise ValueError(f"pair_fraction must be in [0, 1), got {pair_fraction}")
    events_per_s = rate_per_min / 60.0 / (1.0 + pair_fraction)
    mean_interval = 1.0 / events_per_s
    if mean_interval <= refractory_s + 0.5:
        raise ValueError(f"rate_per_min {rate_per_min} is too high for a refractory time of {refractory_s} s")
    blinks: list[Blink] = []
    group = int(first_group)
    # The dead time plus an exponential wait keeps the mean interval at 1 / events_per_s.
    t = t_begin_s + rng.exponential(mean_interval - refractory_s)
    while True:
        if rng.random() < pair_fraction:
            first = _natural_blink(t, rng, BlinkKind.NATURAL_PAIR, group)
            second_proto = _natural_blink(0.0, rng, BlinkKind.NATURAL_PAIR, group)
            gap = rng.uniform(*pair_gap_range_s)
            t_second = max(first.t_half_open_s + gap - 0.5 * second_proto.closing_s, first.t_end_s)
            event = [first, Blink(t_second, second_proto.closing_s, second_proto.closed_s, second_proto.opening_s,
                                  kind=BlinkKind.NATURAL_PAIR, group=group)]
        else:
            event = [_natural_blink(t, rng, BlinkKind.NATURAL, group)]
        if event[-1].t_end_s > t_end_s:
            break
        blinks.extend(event)
        group += 1
        t = event[-1].t_end_s + refractory_s + rng.exponential(mean_interval - refractory_s)
    return blinks


def merge_schedules(commanded, natural, *, margin_s: float = 0.8) -> list[Blink]:
    """Commanded blinks plus the natural ones that keep ``margin_s`` away from every commanded blink.

    A person does not blink spontaneously in the middle of a deliberate double blink; natural blinks
    that would fall within ``margin_s`` of a commanded one are dropped (whole natural pairs at once).
    """
    commanded = check_blinks(commanded)
    natural = check_blinks(natural)
    if not commanded:
        return natural
    spans = np.array([(b.t_start_s - margin_s, b.t_end_s + margin_s) for b in commanded])
    dropped_groups = set()
    for b in natural:
        if np.any((b.t_end_s > spans[:, 0]) & (b.t_start_s < spans[:, 1])):
            dropped_groups.add(b.group)
    kept = [b for b in natural if b.group not in dropped_groups]
    return check_blinks(commanded + kept)
