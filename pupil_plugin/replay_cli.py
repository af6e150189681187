"""``gaze-robot replay REC``: run the pipeline over a Pupil recording, write what it produced and a report.

    gaze-robot replay REC [--out DIR] [--config FILE] [--mode MODE] [--openness SOURCE] [--publish] [--quiet]

The same pipeline as the plugin, as fast as the machine allows. ``--out DIR`` (default ``./<recording>-replay``,
which must be new or empty) receives the ``.pldata`` streams and CSV files (``pupil_plugin.replay.write_outputs``)
and ``report/`` (figures and tables, ``pupil_plugin.report``). With ``--publish`` the goals also go to a running
daemon over Zenoh, paced as recorded and re-stamped with the current time (``pupil_plugin.goal_publisher``).
``docs/replay.md`` has the details.

Exit codes: 0 done; 1 the recording replayed but publishing failed (daemon unreachable, a goal refused, or a goal
neither reached nor superseded by a later one in time) or the outputs could not be written after all (a full disk);
2 the recording, the config or an option is unusable (``--out`` included: it must be creatable and writable), found
before any work.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import tempfile
from pathlib import Path

EXIT_OK, EXIT_FAILED, EXIT_BAD_INPUT = 0, 1, 2
EXIT_PUBLISH_FAILED = EXIT_FAILED
#: After the last goal went out, how long the arm may take to reach it.
ARM_TIMEOUT_S = 60.0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("recording", metavar="REC", help="recording folder (holds info.player.json)")
    parser.add_argument("--out", metavar="DIR", help="output folder, new or empty, and creatable and writable "
                                                    "(checked before the work; default: ./<REC name>-replay)")
    parser.add_argument("--config", metavar="FILE", help="replay config TOML (see docs/replay.md)")
    parser.add_argument("--mode", choices=("closest_marker", "gaze_intersection"),
                        help="goal method (overrides [pipeline] mode; default closest_marker)")
    parser.add_argument("--openness", choices=("auto", "video", "recorded"),
                        help="where eye openness comes from (overrides [replay] openness; default auto)")
    parser.add_argument("--publish", action="store_true",
                        help="send the goals to the daemon over Zenoh, paced as recorded ([publish], [zenoh])")
    parser.add_argument("--no-report", action="store_true", help="write the outputs but no report/")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def _fail(code: int, message: str) -> int:
    print(f"gaze-robot replay: {message}", file=sys.stderr)
    return code


def load_config(args):
    """The ``ReplayConfig`` from ``--config`` (or the defaults) with ``--mode`` / ``--openness`` applied."""
    from pupil_plugin.replay_config import ReplayConfig, load_replay_config

    config = load_replay_config(args.config) if args.config else ReplayConfig.defaults()
    if getattr(args, "mode", None):
        pipeline = config.pipeline
        pipeline = dataclasses.replace(pipeline, mode=args.mode,
                                       decision=dataclasses.replace(pipeline.decision, mode=args.mode))
        config = dataclasses.replace(config, pipeline=pipeline)
    if getattr(args, "openness", None):
        config = dataclasses.replace(config, openness=args.openness)
    return config


def check_out_dir(path: Path) -> None:
    """Refuse an output folder that exists and is not empty (the replay never overwrites files)."""
    if path.exists() and (not path.is_dir() or any(path.iterdir())):
        raise FileExistsError(f"{path} exists and is not an empty folder")


def check_out_writable(path: Path) -> None:
    """Refuse an output folder that cannot be created or written, before any work (the replay would otherwise
    fail only when writing, after replaying and publishing). Creates the folder and a file in it to find out, and
    removes what it made.

    Raises
    ------
    OSError
        The message names the path and why (a file where a folder must be, no permission, a read-only or
        virtual file system).
    """
    made = [p for p in (path, *path.parents) if not os.path.lexists(p)]
    try:
        blocking = next((p for p in reversed(path.parents) if p.exists() and not p.is_dir()), None)
        if blocking is not None:
            raise NotADirectoryError(f"{blocking} is a file, not a folder")
        path.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=path):
            pass
    except OSError as exc:
        reason = exc.strerror if exc.strerror else str(exc)
        existing = next((p for p in path.parents if os.path.lexists(p)), None)
        if isinstance(exc, FileNotFoundError) and existing is not None:  # a virtual file system: /proc, /sys
            reason = f"{existing} lets no folder be made in it ({reason})"
        raise OSError(f"{path} cannot be created or written: {reason}") from None
    finally:
        for p in made:  # deepest first
            try:
                p.rmdir()
            except OSError:
                continue


def progress_bar(total_s: float, *, desc: str, quiet: bool):
    """A tqdm bar over recording seconds and its ``progress(done_s, total_s)`` callback."""
    from tqdm import tqdm

    # Capture writes a negative duration_s when Pupil time was set back during the recording; Player opens it.
    total = round(max(total_s, 0.0), 1)
    bar = tqdm(total=total, desc=desc, disable=quiet, file=sys.stderr, mininterval=0.5,
               bar_format="{desc}: {percentage:3.0f}%|{bar}| {n:.1f}/{total:.1f} s replayed [{elapsed}<{remaining}]")

    def progress(done_s: float, _total_s: float) -> None:
        # update() (not refresh()) so tqdm's rate limit applies: a log file gets a line every 0.5 s, not per frame.
        target = min(max(done_s, 0.0), total)
        if target > bar.n:
            bar.update(target - bar.n)

    return bar, progress


def replay(recording, config, *, publisher=None, desc: str = "replay", quiet: bool = False):
    """Run the replay with a progress bar; with a started ``publisher`` every goal is submitted as it appears."""
    from pupil_plugin.replay import goal_t_pupil_s, run_replay

    on_goal = None
    if publisher is not None:
        offset = recording.info.unix_minus_pupil_s
        publisher.start_clock()

        def on_goal(goal):
            publisher.submit(goal, goal_t_pupil_s(goal, offset))

    bar, progress = progress_bar(recording.info.duration_s, desc=desc, quiet=quiet)
    with bar:
        return run_replay(recording, config, on_goal=on_goal, progress=progress)


def read_truth(recording):
    """The recording's ground truth (simulated recordings), or None; a broken file is reported and skipped."""
    from pupil_plugin.simulator.ground_truth import read_ground_truth

    if recording.ground_truth_path is None:
        return None
    try:
        return read_ground_truth(recording.ground_truth_path)
    except (ValueError, OSError) as exc:
        print(f"gaze-robot replay: ground truth not used: {exc}", file=sys.stderr)
        return None


def result_lines(result) -> list[str]:
    """A few plain lines: speed, what was produced, what could not run."""
    lines = [f"{result.recording}: {result.duration_s:.1f} s replayed in {result.wall_s:.1f} s "
             f"({result.realtime_factor:.2f}x real time); {result.world_frames} world frames, "
             f"{result.gaze_samples} gaze samples, {len(result.openness)} eye-openness samples, "
             f"{sum(p.valid for p in result.headset_poses)}/{len(result.headset_poses)} headset poses valid"]
    for goal in result.goals:
        position = ", ".join(f"{v:.3f}" for v in goal.position_m)
        lines.append(f"  goal {goal.sequence} at {result.goal_t_pupil_s(goal) - result.t_start_pupil_s:.2f} s: "
                     f"{goal.target_id} ({goal.method.value}) at ({position}) m, quality {goal.quality:.2f}")
    if not result.goals:
        lines.append("  no goal")
    for refusal in result.refusals:
        lines.append(f"  refused at {refusal.t_pupil_s - result.t_start_pupil_s:.2f} s: {refusal.reason}")
    if result.invalid_inputs:
        lines.append(f"  {result.invalid_inputs} inputs the pipeline refused, last: {result.last_invalid_input}")
    lines += [f"  could not run: {note}" for note in result.notes]
    return lines


def delivery_lines(deliveries) -> list[str]:
    lines = []
    for d in deliveries:
        if not d.sent:
            fate = "not sent"
        elif d.refusal:
            fate = f"refused by the daemon ({d.refusal})"
        elif d.reached:
            fate = f"reached by the arm {d.reach_time_s:.2f} s after sending"
        elif d.superseded:
            fate = "superseded by a later goal before the arm reached it"
        elif d.stopped:
            fate = f"the arm stopped short of it ({d.stopped})"
        else:
            fate = "sent, not reached"
        late = f", sent {d.lateness_s * 1e3:.0f} ms late" if d.sent and d.lateness_s > 0.0005 else ""
        lines.append(f"  goal {d.sequence} ({d.target_id}): {fate}{late}")
    return lines


def run(args: argparse.Namespace) -> int:
    from pupil_plugin.recording import PupilRecording, RecordingError
    from pupil_plugin.replay import write_outputs

    try:
        config = load_config(args)
    except (ValueError, OSError) as exc:
        return _fail(EXIT_BAD_INPUT, f"config: {exc}")
    try:
        recording = PupilRecording(args.recording)
    except RecordingError as exc:
        return _fail(EXIT_BAD_INPUT, str(exc))
    out = Path(args.out) if args.out else Path.cwd() / f"{recording.path.resolve().name}-replay"
    try:
        check_out_dir(out)
        check_out_writable(out)
    except OSError as exc:
        return _fail(EXIT_BAD_INPUT, f"--out: {exc}")

    publisher = None
    if args.publish:
        from pupil_plugin.goal_publisher import GoalPublisher, PublishError

        publisher = GoalPublisher(config.publish, tracker_id=config.tracker_id,
                                  t_start_pupil_s=recording.info.start_time_synced_s)
        try:
            publisher.open()
        except PublishError as exc:
            return _fail(EXIT_PUBLISH_FAILED, str(exc))
    try:
        result = replay(recording, config, publisher=publisher, desc=recording.path.name, quiet=args.quiet)
        settled = True
        if publisher is not None:
            remaining_s = max(0.0, result.duration_s / config.publish.speed - result.wall_s)
            settled = publisher.wait_until_settled(remaining_s + ARM_TIMEOUT_S)
    finally:
        if publisher is not None:
            publisher.close()
    print("\n".join(result_lines(result)))
    try:
        write_outputs(result, out)
        if not args.no_report:
            from pupil_plugin.report import ArmTrack, write_report

            arm = deliveries = None
            if publisher is not None:
                arm = ArmTrack.from_arm_states(publisher.arm_states, publisher.pupil_s_from_unix_ns)
                deliveries = publisher.deliveries
            report = write_report(result, out / "report", ground_truth=read_truth(recording), arm=arm,
                                  deliveries=deliveries)
            print(f"report: {report.markdown}")
    except OSError as exc:  # it was writable before the work: a full disk, or the folder changed meanwhile
        return _fail(EXIT_FAILED, f"--out: the outputs could not be written: {exc}")
    print(f"outputs: {out}")
    if publisher is None:
        return EXIT_OK
    print("\n".join(delivery_lines(publisher.deliveries)))
    failed = not settled or any(d.refusal for d in publisher.deliveries)
    return EXIT_PUBLISH_FAILED if failed else EXIT_OK
