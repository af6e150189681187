"""Corrupt recordings through the recording layer (``PupilRecording``) and through the replay (``run_replay``).

One short simulated recording (the gaze-intersection scenario: one commanded double blink, 7 s, 640×360 world
video at 10 FPS with aligned depth, eye0 at 120 Hz) is copied and damaged one way per test: a ``.pldata`` cut
inside a record, timestamp files that are too long, too short, missing, garbage or not increasing, a world video
cut short (unfinalised, or finalised with fewer frames than timestamps), random bytes, a broken camera model.

Each time: ``PupilRecording.check()`` names the damaged file and says what is wrong, the other parts read exactly
as before, and the replay runs to the end, names the file in its notes and produces from the intact parts what
the undamaged recording gives. (Missing parts, a cut gaze file and a broken depth frame are in ``test_replay.py``.)
"""

from __future__ import annotations

import json
import shutil
from dataclasses import dataclass
from pathlib import Path

import cv2
import msgpack
import numpy as np
import pytest

from pupil_plugin.recording import NotARecordingError, PupilRecording, RecordingError
from pupil_plugin.replay import run_replay
from pupil_plugin.replay_config import ReplayConfig
from pupil_plugin.simulator.record import record_scenario
from pupil_plugin.simulator.scenarios import build_scenario

SCENARIO = dict(duration_s=7.0, world_size=(640, 360), world_fps=10.0)  # one command, ends about 5.8 s in
CONFIG = ReplayConfig.defaults(mode="gaze_intersection")


@pytest.fixture(scope="module")
def recording(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("corrupt") / "rec"
    record_scenario(build_scenario("gaze-intersection", seed=0, **SCENARIO), path)
    return path


@pytest.fixture(scope="module")
def intact(recording):
    result = run_replay(recording, CONFIG)
    assert len(result.goals) == 1 and result.notes == ()  # the control: what a damage is compared with
    return result


# --- ways to damage a copy ---------------------------------------------------------------------------------------


def cut(name: str, fraction: float, *, inside_a_record: bool = True):
    """Keep the first ``fraction`` of the file; for a .pldata, ending in the middle of the record found there."""
    def damage(rec: Path) -> None:
        data = (rec / name).read_bytes()
        end = int(len(data) * fraction)
        if inside_a_record:  # msgpack's own framing finds the record boundaries (an independent reader)
            unpacker = msgpack.Unpacker()
            unpacker.feed(data)
            start = 0
            for _ in unpacker:
                if unpacker.tell() > end:
                    end = (start + unpacker.tell()) // 2
                    break
                start = unpacker.tell()
        (rec / name).write_bytes(data[:end])
    return damage


def timestamps(stream: str, change):
    def damage(rec: Path) -> None:
        path = rec / f"{stream}_timestamps.npy"
        np.save(path, change(np.load(path)))
    return damage


def remove(*names: str):
    def damage(rec: Path) -> None:
        for name in names:
            (rec / name).unlink()
    return damage


def overwrite(name: str, data: bytes):
    def damage(rec: Path) -> None:
        (rec / name).write_bytes(data)
    return damage


def shorter_world_video(frames: int):
    """Rewrite world.mp4 as a valid, finalised video of its first ``frames`` frames (timestamps untouched)."""
    def damage(rec: Path) -> None:
        capture = cv2.VideoCapture(str(rec / "world.mp4"))
        images = [capture.read()[1] for _ in range(frames)]
        capture.release()
        h, w = images[0].shape[:2]
        writer = cv2.VideoWriter(str(rec / "world.mp4"), cv2.VideoWriter_fourcc(*"mp4v"), 10.0, (w, h))
        for image in images:
            writer.write(image)
        writer.release()
    return damage


def longer(a: np.ndarray, n: int) -> np.ndarray:
    return np.concatenate([a, a[-1] + 0.01 * np.arange(1, n + 1)])


@dataclass(frozen=True)
class Case:
    id: str
    damage: object
    file: str  #: the file check() and the replay must name
    says: str  #: a fragment of what check() says about it
    replay_notes: bool = True  #: False: the replay does not read the file, so it has nothing to say
    #: what the replay gives, as changes from the intact recording's counts (None = unchanged):
    world_frames: int | None = None  # absolute
    gaze_samples: int | None = None
    openness: int | None = None
    goals: int | None = None


def cases(n_world: int, n_gaze: int, n_eye: int) -> list[Case]:
    rng = np.random.default_rng(0)
    return [
        # truncated .pldata (Capture killed mid-write, a copy cut short)
        Case("pupil.pldata cut inside a record", cut("pupil.pldata", 0.5), "pupil.pldata", "ends inside a record"),
        Case("notify.pldata cut inside a record", cut("notify.pldata", 0.5), "notify.pldata", "ends inside a record",
             replay_notes=False),
        Case("depth.pldata cut inside a record", cut("depth.pldata", 0.3), "depth.pldata", "ends inside a record",
             goals=0),  # the command comes after the cut: no depth there, no gaze point
        Case("gaze.pldata all random bytes", overwrite("gaze.pldata", rng.bytes(50_000)), "gaze.pldata",
             "kept the 0 records", gaze_samples=0, goals=0),
        # wrong timestamp counts
        Case("world timestamps 10 short", timestamps("world", lambda a: a[:-10]), "world.mp4",
             f"{n_world} frames but world_timestamps.npy has {n_world - 10}", world_frames=n_world - 10, goals=0),
        Case("world timestamps 10 too many", timestamps("world", lambda a: longer(a, 10)), "world.mp4",
             f"has {n_world + 10} timestamps; using the first {n_world}"),
        Case("gaze timestamps 50 short", timestamps("gaze", lambda a: a[:-50]), "gaze_timestamps.npy",
             f"has {n_gaze - 50} timestamps but gaze.pldata has {n_gaze}"),
        Case("gaze timestamps 50 too many", timestamps("gaze", lambda a: longer(a, 50)), "gaze_timestamps.npy",
             f"has {n_gaze + 50} timestamps but gaze.pldata has {n_gaze}"),
        Case("depth timestamps 5 short", timestamps("depth", lambda a: a[:-5]), "depth_timestamps.npy",
             "timestamps were taken from the datums"),
        Case("eye0 timestamps 20 short", timestamps("eye0", lambda a: a[:-20]), "eye0.mp4",
             f"using the first {n_eye - 20}", openness=n_eye - 20),
        Case("gaze timestamps partly NaN",
             timestamps("gaze", lambda a: np.where(np.arange(len(a)) % 5 == 0, np.nan, a)), "gaze_timestamps.npy", f"{-(-n_gaze // 5)} of its {n_gaze} timestamps are not finite"),  # none lost
        Case("eye0 timestamp NaN", timestamps("eye0", lambda a: np.where(np.arange(len(a)) == 5, np.nan, a)),
             "eye0_timestamps.npy", "not finite and strictly increasing", openness=n_eye - 1),
        Case("depth.pldata empty", overwrite("depth.pldata", b""), "depth_timestamps.npy",
             "but depth.pldata has 0 complete records", goals=0),
        Case("gaze timestamps two-dimensional", timestamps("gaze", lambda a: np.stack([a, a], 1)),
             "gaze_timestamps.npy", "must hold a 1-D array"),
        Case("world timestamps running backwards", timestamps("world", lambda a: a[::-1].copy()),
             "world_timestamps.npy", "not finite and strictly increasing", world_frames=1, goals=0),
        # missing files
        Case("world timestamps missing", remove("world_timestamps.npy"), "world_timestamps.npy", "missing",
             world_frames=0, goals=0),
        Case("gaze timestamps missing", remove("gaze_timestamps.npy"), "gaze_timestamps.npy",
             f"taken from the {n_gaze} datums"),
        Case("eye0 timestamps missing", remove("eye0_timestamps.npy"), "eye0_timestamps.npy", "missing",
             openness=0, goals=0),
        Case("notify stream missing", remove("notify.pldata", "notify_timestamps.npy"), "notify.pldata",
             "Pupil Player needs it", replay_notes=False),
        # garbage in place of a file
        Case("world timestamps not a .npy", overwrite("world_timestamps.npy", b"\x93NUMPY" + rng.bytes(200)),
             "world.mp4", "not a readable .npy file", world_frames=0, goals=0),
        Case("world.intrinsics garbage", overwrite("world.intrinsics", rng.bytes(256)), "world.intrinsics",
             "cannot be read", world_frames=0, goals=0),
        # the world video cut short
        Case("world video cut in the middle (unfinalised)", cut("world.mp4", 0.5, inside_a_record=False),
             "world.mp4", "cannot be read", world_frames=0, goals=0),
        Case("world video finalised with 30 frames", shorter_world_video(30), "world.mp4",
             f"has 30 frames but world_timestamps.npy has {n_world} timestamps", world_frames=30, goals=0),
        Case("world video empty", overwrite("world.mp4", b""), "world.mp4", "cannot be read", world_frames=0,
             goals=0),
    ]


def damaged_copy(recording: Path, tmp_path: Path, damage) -> Path:
    copy = tmp_path / "damaged"
    shutil.copytree(recording, copy)
    damage(copy)
    return copy


def _counts(recording) -> tuple[int, int, int]:
    rec = PupilRecording(recording)
    return len(rec.video("world")), len(rec.pldata("gaze")), len(rec.video("eye0"))


CASE_IDS = [c.id for c in cases(0, 0, 0)]  # ids do not depend on the recording's counts


@pytest.fixture(scope="module")
def all_cases(recording):
    return {c.id: c for c in cases(*_counts(recording))}


def _readable_parts(rec: PupilRecording) -> dict:
    """What every part holds, read through the recording layer: (kind, name) → a comparable summary."""
    openers = [(("pldata", n), lambda n=n: rec.pldata(n)) for n in rec.streams]
    openers += [(("video", n), lambda n=n: rec.video(n)) for n in rec.videos]
    openers += [(("depth", "depth"), rec.depth)] if rec.has_depth else []
    parts = {}
    for key, open_part in openers:
        try:
            part = open_part()
        except (RecordingError, RuntimeError, OSError) as exc:  # the damaged part: noted, not compared
            parts[key] = ("unreadable", type(exc).__name__)
            continue
        parts[key] = (len(part), tuple(np.round(np.asarray(part.timestamps)[:len(part)], 9)))
        getattr(part, "close", lambda: None)()
    return parts


def _touches(case: Case, key: tuple) -> bool:
    """Whether the damaged file belongs to the part ``key`` (``world_timestamps.npy`` to the world video)."""
    return key[1] == case.file.split(".")[0].removesuffix("_timestamps")


@pytest.mark.parametrize("case_id", CASE_IDS)
def test_the_recording_layer_names_the_damaged_file_and_reads_the_rest(recording, tmp_path, all_cases, case_id):
    case = all_cases[case_id]
    copy = damaged_copy(recording, tmp_path, case.damage)
    rec = PupilRecording(copy)
    problems = rec.check()
    named = [p for p in problems if p.file == case.file]
    assert named, [str(p) for p in problems]
    assert any(case.says in p.reason for p in named), [str(p) for p in named]
    assert rec.summary().count("problem:") == len(problems)
    # every part that was not damaged reads exactly as in the intact recording
    before, after = _readable_parts(PupilRecording(recording)), _readable_parts(rec)
    for key, value in before.items():
        if not _touches(case, key) and key in after:
            assert after[key] == value, key


@pytest.mark.parametrize("case_id", CASE_IDS)
def test_the_replay_runs_to_the_end_names_the_file_and_uses_the_intact_parts(recording, intact, tmp_path,
                                                                             all_cases, case_id):
    case = all_cases[case_id]
    result = run_replay(damaged_copy(recording, tmp_path, case.damage), CONFIG)
    if case.replay_notes:
        assert any(case.file in note for note in result.notes), result.notes
    else:
        assert result.notes == ()
    expected = {
        "world_frames": intact.world_frames if case.world_frames is None else case.world_frames,
        "gaze_samples": intact.gaze_samples if case.gaze_samples is None else case.gaze_samples,
        "openness": len(intact.openness) if case.openness is None else case.openness,
        "goals": len(intact.goals) if case.goals is None else case.goals,
    }
    got = {"world_frames": result.world_frames, "gaze_samples": result.gaze_samples,
           "openness": len(result.openness), "goals": len(result.goals)}
    assert got == expected
    if case.goals is None:
        assert [g.target_id for g in result.goals] == [g.target_id for g in intact.goals]
        assert all(np.allclose(g.position_m, h.position_m, atol=1e-6) for g, h in zip(result.goals, intact.goals))
    if expected["gaze_samples"] and expected["openness"] and not expected["goals"]:
        # the eyes still run: the double blink came and was refused, with a reason, for want of what is damaged
        assert result.refusals and all(r.reason for r in result.refusals)


def test_non_finite_world_timestamps_skip_those_frames_with_a_note(recording, tmp_path):
    copy = damaged_copy(recording, tmp_path,
                        timestamps("world", lambda a: np.where(np.arange(len(a)) % 7 == 3, np.nan, a)))
    assert any("world_timestamps.npy" in p.file for p in PupilRecording(copy).check())
    result = run_replay(copy, CONFIG)
    assert any("world_timestamps.npy" in note for note in result.notes)


def _edit_info(rec: Path, **values) -> None:
    info = json.loads((rec / "info.player.json").read_text(encoding="utf-8"))
    (rec / "info.player.json").write_text(json.dumps({**info, **values}), encoding="utf-8")


@pytest.mark.parametrize("damage, says", [
    (remove("info.player.json"), "has no info.player.json"),
    (overwrite("info.player.json", b'{"meta_version": "2.3", "duration_s": '), "info.player.json is not valid JSON"),
    (overwrite("info.player.json", b'{"meta_version": "2.3"}'), "info.player.json"),
    (lambda rec: _edit_info(rec, start_time_system_s=1e300), "start_time_system_s must be a Unix time"),
    (lambda rec: ((rec / "info.player.json").unlink(), (rec / "info.player.json").mkdir()),
     "info.player.json is a folder"),
])
def test_without_a_valid_info_file_it_is_not_a_recording_and_the_error_names_the_file(recording, tmp_path, damage,
                                                                                       says):
    copy = damaged_copy(recording, tmp_path, damage)
    with pytest.raises(NotARecordingError, match=says) as layer:
        PupilRecording(copy)
    with pytest.raises(NotARecordingError) as replay:
        run_replay(copy, CONFIG)
    assert str(copy) in str(layer.value) and str(replay.value) == str(layer.value)
