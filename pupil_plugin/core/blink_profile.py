"""Per-user blink profile: the JSON file the plugin loads, and fitting it from a cued recording.

The thesis (end of §4.3): "these parameters are user-specific … for each new user a new blink detection profile
must be calibrated", with an experiment in which the user blinks once, or twice, on a beep every 5 s.
:func:`fit_blink_profile` does that calibration from eye-openness samples and the cue times.

File format (``docs/eye_events.md``)::

    {"format": "gaze-robot-blink-profile", "version": 1, "user": "…", "fitted_from": "…",
     "openness": {OpennessParams fields}, "blink": {BlinkParams fields},
     "fixation": {FixationParams fields}, "gate": {GateParams fields}}

Every section and field is optional (missing = the thesis default); unknown keys are errors, so a typo cannot be
silently ignored.
"""

from __future__ import annotations

import json
import math
from collections import Counter
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Iterable, Iterator, Mapping, Sequence

import numpy as np

from pupil_plugin.core.blink_detector import Blink, BlinkDetector, BlinkParams
from pupil_plugin.core.command_gate import GateParams
from pupil_plugin.core.eye_openness import OpennessParams, OpennessSample, refilter_openness
from pupil_plugin.core.fixation_detector import FixationParams
from pupil_plugin.core.output_file import OutputFileError, output_file_problem, write_output_file
from pupil_plugin.recording.problems import DecodeError

__all__ = [
    "PROFILE_FORMAT",
    "PROFILE_VERSION",
    "ProfileError",
    "BlinkProfile",
    "profile_to_dict",
    "profile_from_dict",
    "check_profile_destination",
    "save_blink_profile",
    "load_blink_profile",
    "Cue",
    "CUE_KINDS",
    "CueList",
    "cues_from_annotations",
    "cues_from_notifications",
    "CueResult",
    "ProfileFit",
    "NoProfileFit",
    "fit_blink_profile",
]

PROFILE_FORMAT = "gaze-robot-blink-profile"
PROFILE_VERSION = 1
CUE_KINDS = {"blink": 1, "double_blink": 2}  #: cue kind -> number of blinks asked for
_SECTIONS = {"openness": OpennessParams, "blink": BlinkParams, "fixation": FixationParams, "gate": GateParams}


class ProfileError(ValueError):
    """A blink profile file or dict is not valid; the message names the bad part."""


@dataclass(frozen=True)
class BlinkProfile:
    """Every eye-event parameter for one user."""

    openness: OpennessParams = field(default_factory=OpennessParams)
    blink: BlinkParams = field(default_factory=BlinkParams)
    fixation: FixationParams = field(default_factory=FixationParams)
    gate: GateParams = field(default_factory=GateParams)
    user: str = ""
    fitted_from: str = ""


def profile_to_dict(profile: BlinkProfile) -> dict:
    out = {"format": PROFILE_FORMAT, "version": PROFILE_VERSION, "user": profile.user,
           "fitted_from": profile.fitted_from}
    for name in _SECTIONS:
        out[name] = asdict(getattr(profile, name))
    return out


def profile_from_dict(data: Mapping) -> BlinkProfile:
    """Strictly parse a profile dict; raises :class:`ProfileError`."""
    if not isinstance(data, Mapping):
        raise ProfileError(f"a blink profile must be a JSON object, got {type(data).__name__}")
    if data.get("format", PROFILE_FORMAT) != PROFILE_FORMAT:
        raise ProfileError(f"'format' must be {PROFILE_FORMAT!r}, got {data.get('format')!r}")
    version = data.get("version", PROFILE_VERSION)
    if version != PROFILE_VERSION or isinstance(version, bool):
        raise ProfileError(f"unsupported blink profile version {version!r} (this software reads {PROFILE_VERSION})")
    unknown = set(data) - {"format", "version", "user", "fitted_from", *_SECTIONS}
    if unknown:
        raise ProfileError(f"unknown blink profile keys: {sorted(unknown)}")
    kwargs = {}
    for key in ("user", "fitted_from"):
        value = data.get(key, "")
        if not isinstance(value, str):
            raise ProfileError(f"{key!r} must be a string, got {value!r}")
        kwargs[key] = value
    for name, cls in _SECTIONS.items():
        section = data.get(name, {})
        if not isinstance(section, Mapping):
            raise ProfileError(f"section {name!r} must be an object, got {type(section).__name__}")
        allowed = {f.name for f in fields(cls)}
        unknown = set(section) - allowed
        if unknown:
            raise ProfileError(f"unknown keys in section {name!r}: {sorted(unknown)} (allowed: {sorted(allowed)})")
        if name == "gate" and section.get("enabled", True) is not True:
            raise ProfileError("section 'gate': enabled must be true in a profile: without the gate two natural "
                               "blinks move the arm (GateParams(enabled=False) is for benchmarks)")
        try:
            kwargs[name] = cls(**section)
        except (TypeError, ValueError) as exc:
            raise ProfileError(f"section {name!r}: {exc}") from exc
    return BlinkProfile(**kwargs)


def check_profile_destination(path, *, overwrite: bool = False) -> Path:
    """``path`` as a place a profile can be written: raises :class:`ProfileError` naming what is wrong.

    Refused: a folder, a file whose folder does not exist (or is not a writable folder), and an existing file
    unless ``overwrite`` (a profile fitted from a long calibration session is not replaced by accident).
    """
    problem = output_file_problem(path, overwrite=overwrite)
    if problem:
        raise ProfileError(f"cannot write the blink profile: {problem}")
    return Path(path)


def save_blink_profile(profile: BlinkProfile, path, *, overwrite: bool = False) -> Path:
    """Write ``profile`` as JSON; raises :class:`ProfileError` (see :func:`check_profile_destination`, or the
    write failed). The file is replaced whole (written beside it, then renamed): a failed write keeps the old one."""
    try:
        return write_output_file(path, json.dumps(profile_to_dict(profile), indent=2) + "\n", overwrite=overwrite)
    except OutputFileError as exc:
        raise ProfileError(f"cannot write the blink profile: {exc}") from exc


def load_blink_profile(path) -> BlinkProfile:
    """Read a profile file; raises :class:`ProfileError` (unreadable, not JSON, invalid) naming the file."""
    path = Path(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ProfileError(f"cannot read blink profile {path}: {exc}") from exc
    try:
        return profile_from_dict(data)
    except ProfileError as exc:
        raise ProfileError(f"{path}: {exc}") from exc


# --- cues -------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Cue:
    """A prompt to blink: ``kind`` "blink" (once) or "double_blink", at ``t_pupil_s``."""

    t_pupil_s: float
    kind: str

    def __post_init__(self):
        if self.kind not in CUE_KINDS:
            raise ValueError(f"cue kind must be one of {sorted(CUE_KINDS)}, got {self.kind!r}")
        if not math.isfinite(self.t_pupil_s):
            raise ValueError(f"cue time must be finite, got {self.t_pupil_s!r}")


class CueList(list):
    """Cues in time order, and ``skipped``: how many records were passed over, by reason (``{reason: count}``).

    A plain list otherwise (compares equal to a list of the same cues).
    """

    def __init__(self, cues: Iterable[Cue] = (), skipped: Mapping[str, int] | None = None):
        super().__init__(sorted(cues, key=lambda c: c.t_pupil_s))
        self.skipped: dict[str, int] = dict(skipped or {})

    def skipped_text(self) -> str:
        """``"2 undecodable records, 1 cue with an action that is not text"`` ('' when nothing was skipped)."""
        return ", ".join(f"{n} {reason}" for reason, n in self.skipped.items())


def _datums(records: Iterable, skipped: Counter) -> Iterator:
    """Each record of ``records``; one that cannot be decoded (a damaged file) is counted and passed over."""
    if not isinstance(records, Sequence):  # plain iterables (lists of dicts, generators) cannot be damaged
        yield from records
        return
    for i in range(len(records)):  # by index: an iterator stops at the first error, an index goes on after it
        try:
            yield records[i]
        except DecodeError:
            skipped["undecodable records"] += 1


def _cue_time(datum: Mapping, skipped: Counter) -> float | None:
    t = datum.get("timestamp")
    if isinstance(t, (int, float)) and not isinstance(t, bool) and math.isfinite(t):
        return float(t)
    skipped["cues without a finite timestamp"] += 1
    return None


def cues_from_annotations(annotations: Iterable[Mapping], *, labels: Mapping[str, str] | None = None) -> CueList:
    """Cues from Pupil annotation datums (``annotation.pldata``: ``label``, ``timestamp``).

    ``labels`` maps annotation labels to cue kinds; default ``{"blink": "blink", "double_blink": "double_blink"}``.
    Other labels are passed over; undecodable records (``annotations`` a ``PldataReader``), datums that are not
    dicts, labels that are not text and cues without a finite time are passed over and counted in ``skipped``.
    """
    labels = dict(labels) if labels is not None else {kind: kind for kind in CUE_KINDS}
    cues, skipped = [], Counter()
    for datum in _datums(annotations, skipped):
        if not isinstance(datum, Mapping):
            skipped["records that are not datum dicts"] += 1
            continue
        label = datum.get("label")
        if not isinstance(label, str):
            skipped["annotations with a label that is not text"] += 1
            continue
        kind = labels.get(label)
        if kind is not None and (t := _cue_time(datum, skipped)) is not None:
            cues.append(Cue(t, kind))
    return CueList(cues, skipped)


def cues_from_notifications(notifications: Iterable[Mapping], *, subject: str = "gazerobot.cue") -> CueList:
    """Cues from recorded notifications (``notify.pldata``): ``subject``, ``timestamp`` and the cue kind in
    ``action`` (as the simulator records its cues) or ``kind``; notifications of other subjects are passed over.
    Undecodable records, cue notifications whose kind is not text or not a cue kind, and cues without a finite
    time are passed over and counted in ``skipped``."""
    cues, skipped = [], Counter()
    for datum in _datums(notifications, skipped):
        if not isinstance(datum, Mapping):
            skipped["records that are not datum dicts"] += 1
            continue
        if datum.get("subject") != subject:
            continue
        kind = datum.get("action", datum.get("kind"))
        if not isinstance(kind, str):
            skipped["cues with an action that is not text"] += 1
        elif kind not in CUE_KINDS:
            skipped[f"cues with an action other than {' or '.join(CUE_KINDS)}"] += 1
        elif (t := _cue_time(datum, skipped)) is not None:
            cues.append(Cue(t, kind))
    return CueList(cues, skipped)


# --- fitting ----------------------------------------------------------------------------------------------------

#: Blink timing used while searching the threshold: anything a person could produce on cue.
_SEARCH_BLINK = BlinkParams(minimum_blink_duration_s=0.02, maximum_blink_duration_s=1.0,
                            minimum_double_blink_wait_s=0.0, maximum_double_blink_wait_s=1.5)
_RESPONSE_GAP_S = 0.6  # blinks closer than this (offset to next onset) belong to one response
_PLATEAU_FRACTION = 0.25


@dataclass(frozen=True)
class CueResult:
    """How the user answered one cue at the fitted threshold."""

    cue: Cue
    blinks: tuple[Blink, ...]
    correct: bool


@dataclass(frozen=True)
class ProfileFit:
    """A fitted profile (truthy) with the evidence: per-cue results and the threshold search."""

    profile: BlinkProfile
    cue_results: tuple[CueResult, ...]
    thresholds: np.ndarray
    scores: np.ndarray
    reason: str = ""

    def __bool__(self) -> bool:
        return True

    @property
    def fraction_correct(self) -> float:
        return sum(r.correct for r in self.cue_results) / len(self.cue_results)


@dataclass(frozen=True)
class NoProfileFit:
    """Fitting failed (falsy), with the reason."""

    reason: str

    def __bool__(self) -> bool:
        return False


def _responses(samples: Sequence[OpennessSample], cues: Sequence[Cue], threshold: float, openness: OpennessParams,
               window: tuple[float, float]) -> list[CueResult]:
    detector = BlinkDetector(_SEARCH_BLINK)  # the samples between the cue windows are left out: gaps reset it
    blinks = [e for s in refilter_openness(samples, replace(openness, shade_threshold=threshold))
              for e in detector.update(s) if isinstance(e, Blink)]
    onsets = np.array([b.onset_s for b in blinks])
    results = []
    for cue in cues:
        lo, hi = np.searchsorted(onsets, [cue.t_pupil_s + window[0], cue.t_pupil_s + window[1]])
        clusters: list[list[Blink]] = []
        for b in blinks[lo:hi]:
            if clusters and b.onset_s - clusters[-1][-1].offset_s < _RESPONSE_GAP_S:
                clusters[-1].append(b)
            else:
                clusters.append([b])
        # The answer is the first group of blinks of the asked size (a natural blink may come before it).
        wanted = CUE_KINDS[cue.kind]
        answer = next((c for c in clusters if len(c) == wanted), clusters[0] if clusters else [])
        results.append(CueResult(cue, tuple(answer), len(answer) == wanted))
    return results


def fit_blink_profile(samples: Sequence[OpennessSample], cues: Sequence[Cue], *,
                      base: BlinkProfile = BlinkProfile(), response_window_s: tuple[float, float] = (0.1, 3.5),
                      min_cues: int = 4, min_fraction_correct: float = 0.8, n_thresholds: int = 30,
                      user: str = "", fitted_from: str = "") -> ProfileFit | NoProfileFit:
    """Fit ``shade_threshold`` and the blink timing windows from a recording with cued blinks.

    The threshold is searched on a grid between the open-eye closure level and the smallest cue-response peak:
    each candidate is scored by how many cues were answered in ``response_window_s`` after the cue by a group of
    exactly the asked number of blinks (1 or 2; blinks less than 0.6 s apart form a group, and a natural blink
    before the answer is passed over). The threshold is taken a quarter into the widest best-scoring run of
    thresholds, on the open-eye side. Then, from the correctly answered cues: the blink duration window widens
    (never narrows: natural blinks are blinks too) to ``[0.5·min, 1.3·max + 30 ms]`` of the user's closures; the
    wait between the two blinks of a double blink becomes ``[0.5·min, 1.3·max + 50 ms]`` of the user's gaps (kept
    from ``base`` when fewer than 3 double cues were answered); the command gate's ``min_closure_s`` becomes 0.75 ×
    the 10th percentile of the user's closures (within 30–200 ms). Other parameters come from ``base``.

    Parameters
    ----------
    samples : sequence of OpennessSample
        One or both eyes, any order (sorted here); their ``closure_raw`` is refiltered with each candidate.
    cues : sequence of Cue
    """
    samples = sorted(samples, key=lambda s: s.t_pupil_s)
    cues = sorted(cues, key=lambda c: c.t_pupil_s)
    if len(cues) < min_cues:
        return NoProfileFit(f"{len(cues)} cues, need at least {min_cues}")
    if len(samples) < 10:
        return NoProfileFit(f"{len(samples)} eye-openness samples, need a recording with eye video")
    lo_win, hi_win = response_window_s
    t = np.array([s.t_pupil_s for s in samples])
    raw = np.array([s.closure_raw for s in samples])
    peaks = []
    for cue in cues:
        in_window = (t >= cue.t_pupil_s + lo_win) & (t <= cue.t_pupil_s + hi_win)
        if np.any(in_window):
            peaks.append(raw[in_window].max())
    if not peaks:
        return NoProfileFit("no eye-openness samples after any cue: do the cue times match the eye video's clock?")
    open_level = float(np.median(raw))
    top = float(np.percentile(peaks, 10))
    if top - open_level < 0.05:
        return NoProfileFit(f"the eye barely changes after the cues (closure {top:.3f} vs open {open_level:.3f}): "
                            "no blink visible in the eye video?")
    thresholds = np.linspace(open_level + 0.1 * (top - open_level), open_level + 0.9 * (top - open_level),
                             n_thresholds)
    near_cues = np.zeros(len(t), dtype=bool)
    for cue in cues:  # only the responses matter for the search; skip the rest of the recording
        near_cues |= (t >= cue.t_pupil_s + lo_win - 0.5) & (t <= cue.t_pupil_s + hi_win + 0.5)
    windows = [s for s, keep in zip(samples, near_cues) if keep]
    scores = np.array([sum(r.correct for r in _responses(windows, cues, th, base.openness, response_window_s))
                       for th in thresholds])
    best = scores.max()
    if best < min_fraction_correct * len(cues):
        return NoProfileFit(f"at best {best} of {len(cues)} cues answered with the right number of blinks "
                            f"(need {min_fraction_correct:.0%})")
    runs, start = [], None
    for i, is_best in enumerate(np.append(scores == best, False)):
        if is_best and start is None:
            start = i
        elif not is_best and start is not None:
            runs.append((start, i - 1))
            start = None
    first, last = max(runs, key=lambda r: r[1] - r[0])
    # A quarter into the plateau, on the open-eye side: the crossing comes soon after the lid reaches the pupil
    # (better timing) and short natural blinks still cross, with room left above the open-eye noise.
    threshold = float(thresholds[first] + _PLATEAU_FRACTION * (thresholds[last] - thresholds[first]))
    results = _responses(windows, cues, threshold, base.openness, response_window_s)
    correct = [r for r in results if r.correct]
    durations = np.array([b.duration_s for r in correct for b in r.blinks])
    gaps = np.array([r.blinks[1].onset_s - r.blinks[0].offset_s for r in correct if len(r.blinks) == 2])
    # "Is it a blink" is physiology (natural blinks are shorter than deliberate ones): the duration window only
    # widens to take in this user's cued blinks. "Is it deliberate" is the gate's min_closure_s, below.
    blink = replace(base.blink,
                    minimum_blink_duration_s=min(base.blink.minimum_blink_duration_s, 0.5 * durations.min()),
                    maximum_blink_duration_s=max(base.blink.maximum_blink_duration_s, 1.3 * durations.max() + 0.03))
    reason = ""
    if len(gaps) >= 3:
        blink = replace(blink, minimum_double_blink_wait_s=0.5 * gaps.min(),
                        maximum_double_blink_wait_s=1.3 * gaps.max() + 0.05)
    else:
        reason = f"double-blink wait kept from the base profile ({len(gaps)} answered double cues, need 3)"
    # The gate's "deliberate closure" follows this user's own deliberate blinks, with a 25 % margin.
    gate = replace(base.gate, min_closure_s=float(np.clip(0.75 * np.percentile(durations, 10), 0.03, 0.2)))
    profile = replace(base, openness=replace(base.openness, shade_threshold=threshold), blink=blink, gate=gate,
                      user=user or base.user, fitted_from=fitted_from or base.fitted_from)
    return ProfileFit(profile, tuple(results), thresholds, scores, reason)
