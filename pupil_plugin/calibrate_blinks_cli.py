"""``gaze-robot calibrate-blinks REC``: fit a per-user blink profile from a recording with cued blinks.

The recording (Pupil Capture, or ``gaze-robot simulate``) must hold the eye video(s) with their timestamps, the 2D
pupil data (``pupil.pldata``) and the cues: annotations (``annotation.pldata``, labels ``blink`` /
``double_blink`` by default) or recorded notifications (``notify.pldata``, subject ``gazerobot.cue`` with
``action`` — as the simulator records them — or ``kind``), e.g. a beep every 5 s as in the thesis, the user
blinking once or twice within 3.5 s after each. The eye openness is
recomputed from the eye video (the eye plugin's live values are not recorded by Capture), the shade threshold and
timing windows are fitted (``pupil_plugin.core.blink_profile.fit_blink_profile``) and written as a profile file
the plugin loads.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

#: Exit codes: 0 written, 1 the fit failed (the reason is printed), 2 the recording or an option is unusable (the
#: output file included: an existing file is kept unless --force; checked before the eye video is read), 3 the
#: fitted profile could not be written.
EXIT_OK, EXIT_NO_FIT, EXIT_BAD_INPUT, EXIT_WRITE_FAILED = 0, 1, 2, 3


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("recording", metavar="REC", help="recording folder (holds info.player.json)")
    parser.add_argument("-o", "--out", default="blink_profile.json",
                        help="profile file to write (default: %(default)s); an existing file is refused unless "
                             "--force")
    parser.add_argument("--force", action="store_true", help="replace the --out file if it exists")
    parser.add_argument("--eye", choices=("0", "1", "both"), default="both",
                        help="which eye video(s) to use (default: every eye video in the recording)")
    parser.add_argument("--base", metavar="PROFILE", help="profile whose other settings are kept (default: thesis)")
    parser.add_argument("--user", default="", help="user name stored in the profile")
    parser.add_argument("--cues", choices=("auto", "annotations", "notifications"), default="auto",
                        help="where the cues are (auto: annotations if there are any, else notifications)")
    parser.add_argument("--single-label", default="blink", help="annotation label of a single-blink cue")
    parser.add_argument("--double-label", default="double_blink", help="annotation label of a double-blink cue")
    parser.add_argument("--cue-subject", default="gazerobot.cue",
                        help="notification subject of a cue (its 'action' or 'kind' is blink or double_blink)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def _fail(code: int, message: str) -> int:
    print(f"calibrate-blinks: {message}", file=sys.stderr)
    return code


def _read_cues(recording, args):
    from pupil_plugin.core.blink_profile import cues_from_annotations, cues_from_notifications

    cues, notes = [], []
    if args.cues in ("auto", "annotations") and "annotation" in recording.streams:
        labels = {args.single_label: "blink", args.double_label: "double_blink"}
        cues = cues_from_annotations(recording.pldata("annotation"), labels=labels)
        if cues.skipped:
            notes.append(f"annotation.pldata: passed over {cues.skipped_text()}")
    if not cues and args.cues in ("auto", "notifications") and "notify" in recording.streams:
        cues = cues_from_notifications(recording.pldata("notify"), subject=args.cue_subject)
        if cues.skipped:
            notes.append(f"notify.pldata: passed over {cues.skipped_text()}")
    return cues, notes


def _openness_samples(recording, eye_id: int, params, *, quiet: bool, notes: list[str]):
    from tqdm import tqdm

    from pupil_plugin.core.eye_events import openness_from_eye_frames

    pupil = recording.pldata("pupil")
    prefix = f"pupil.{eye_id}."
    datums = (pupil[i] for i, topic in enumerate(pupil.topics) if topic.startswith(prefix))
    video = recording.video(f"eye{eye_id}")
    untimed = 0

    def timed_frames():
        nonlocal untimed
        for _, t, image in tqdm(video.gray_frames(), total=len(video), desc=f"eye{eye_id}", unit="frame",
                                disable=quiet):
            if math.isfinite(t):
                yield t, image
            else:  # a damaged timestamps file: a frame without a time cannot be placed against the cues
                untimed += 1

    samples = [s for s in openness_from_eye_frames(timed_frames(), datums, eye_id=eye_id, params=params) if s]
    if untimed:
        notes.append(f"eye{eye_id}: left out {untimed} frame(s) whose timestamp in eye{eye_id}_timestamps.npy is "
                     "not a finite number")
    return samples


def run(args: argparse.Namespace) -> int:
    from pupil_plugin.core.blink_profile import (BlinkProfile, ProfileError, check_profile_destination,
                                                 fit_blink_profile, load_blink_profile, save_blink_profile)
    from pupil_plugin.recording import PupilRecording, RecordingError

    try:
        base = load_blink_profile(args.base) if args.base else BlinkProfile()
    except ProfileError as exc:
        return _fail(EXIT_BAD_INPUT, str(exc))
    try:
        check_profile_destination(args.out, overwrite=args.force)
    except ProfileError as exc:
        hint = " (--force replaces it)" if Path(args.out).is_file() and not args.force else ""
        return _fail(EXIT_BAD_INPUT, f"-o: {exc}{hint}")
    try:
        recording = PupilRecording(args.recording)
    except RecordingError as exc:
        return _fail(EXIT_BAD_INPUT, str(exc))
    eyes = [e for e in (0, 1) if f"eye{e}" in recording.videos and args.eye in (str(e), "both")]
    if not eyes:
        return _fail(EXIT_BAD_INPUT, f"{recording.path} has no eye video for --eye {args.eye} "
                                     f"(videos: {', '.join(sorted(recording.videos)) or 'none'})")
    if "pupil" not in recording.streams:
        return _fail(EXIT_BAD_INPUT, f"{recording.path} has no pupil.pldata: the pupil centres are needed")
    cues, notes = _read_cues(recording, args)
    if not cues:
        return _fail(EXIT_NO_FIT, f"no cues found in {recording.path} (--cues {args.cues}, labels "
                                  f"{args.single_label!r}/{args.double_label!r}, subject {args.cue_subject!r})"
                                  + "".join(f"; {note}" for note in notes))
    try:
        samples = [s for eye in eyes
                   for s in _openness_samples(recording, eye, base.openness, quiet=args.quiet, notes=notes)]
    except (RecordingError, OSError, RuntimeError) as exc:
        return _fail(EXIT_BAD_INPUT, f"cannot read the eye video: {exc}")
    fit = fit_blink_profile(samples, cues, base=base, user=args.user,
                            fitted_from=recording.info.recording_name or recording.path.name)
    if not fit:
        return _fail(EXIT_NO_FIT, fit.reason)
    try:
        path = save_blink_profile(fit.profile, Path(args.out), overwrite=args.force)
    except ProfileError as exc:
        return _fail(EXIT_WRITE_FAILED, str(exc))
    p = fit.profile
    singles = [r for r in fit.cue_results if r.cue.kind == "blink"]
    doubles = [r for r in fit.cue_results if r.cue.kind == "double_blink"]
    print(f"blink profile written to {path}")
    print(f"  eyes {', '.join(map(str, eyes))}; {len(cues)} cues: single {sum(r.correct for r in singles)}/"
          f"{len(singles)} answered right, double {sum(r.correct for r in doubles)}/{len(doubles)}")
    print(f"  shade_threshold {p.openness.shade_threshold:.3f} (thesis 0.15)")
    print(f"  blink duration {p.blink.minimum_blink_duration_s * 1e3:.0f}–{p.blink.maximum_blink_duration_s * 1e3:.0f} "
          f"ms; double-blink wait {p.blink.minimum_double_blink_wait_s * 1e3:.0f}–"
          f"{p.blink.maximum_double_blink_wait_s * 1e3:.0f} ms")
    print(f"  command gate {'on' if p.gate.enabled else 'OFF'}; each closure of a command at least "
          f"{p.gate.min_closure_s * 1e3:.0f} ms")
    for note in ([fit.reason] if fit.reason else []) + notes:
        print(f"  note: {note}")
    return EXIT_OK
