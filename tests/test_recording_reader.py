"""``PupilRecording``: recording folders assembled file by file in the test (json, msgpack, cv2, numpy)."""

from __future__ import annotations

import json

import cv2
import msgpack
import numpy as np
import pytest

from pupil_plugin.recording.problems import MissingPartError, NotARecordingError
from pupil_plugin.recording.reader import PupilRecording

INFO = {
    "duration_s": 1.0, "meta_version": "2.3", "min_player_version": "2.0", "recording_name": "rec",
    "recording_software_name": "Pupil Capture", "recording_software_version": "3.6.14",
    "recording_uuid": "3e1c2d35-8a64-4b4f-9a8b-2f0c3f9d7e11", "start_time_synced_s": 50.0,
    "start_time_system_s": 1.7e9, "system_info": "User: x",
}
RADIAL = {"camera_matrix": [[80.0, 0.0, 32.0], [0.0, 80.0, 24.0], [0.0, 0.0, 1.0]],
          "dist_coefs": [[0.0, 0.0, 0.0, 0.0, 0.0]], "resolution": [64, 48], "cam_type": "radial"}


def pldata(rec_dir, name, data, *, timestamps=True):
    with open(rec_dir / f"{name}.pldata", "wb") as fh:
        for datum in data:
            fh.write(msgpack.packb((datum["topic"], msgpack.packb(datum, use_bin_type=True)), use_bin_type=True))
    if timestamps:
        np.save(rec_dir / f"{name}_timestamps.npy", np.array([d["timestamp"] for d in data], dtype=np.float64))


def video(rec_dir, name, n, size=(64, 48)):
    writer = cv2.VideoWriter(str(rec_dir / f"{name}.mp4"), cv2.CAP_FFMPEG, cv2.VideoWriter_fourcc(*"mp4v"), 30,
                             size, True)
    for i in range(n):
        writer.write(np.full((size[1], size[0], 3), 10 * i, np.uint8))
    writer.release()
    np.save(rec_dir / f"{name}_timestamps.npy", 50.0 + np.arange(n) / 30.0)


@pytest.fixture
def capture_folder(tmp_path):
    """A folder laid out as Pupil Capture 3.x leaves it, plus our depth stream and the simulator's ground truth."""
    rec = tmp_path / "000"
    rec.mkdir()
    (rec / "info.player.json").write_text(json.dumps(INFO, indent=4, sort_keys=True))
    pldata(rec, "notify", [{"topic": "notify.recording.started", "subject": "recording.started",
                            "timestamp": 50.0, "record": True}])
    pldata(rec, "gaze", [{"topic": "gaze.3d.0.", "timestamp": 50.0 + i / 60, "confidence": 0.9} for i in range(30)])
    pldata(rec, "pupil", [{"topic": f"pupil.{i % 2}.2d", "timestamp": 50.0 + i / 240} for i in range(20)])
    video(rec, "world", 6)
    video(rec, "eye0", 4, size=(32, 32))
    (rec / "world.intrinsics").write_bytes(msgpack.packb({"version": 1, "(64, 48)": RADIAL}, use_bin_type=True))
    ok, png = cv2.imencode(".png", np.full((48, 64), 750, np.uint16))
    depth = {"topic": "depth", "timestamp": 50.0, "format": "png16", "depth_unit_m": 0.001, "width": 64,
             "height": 48, "png": png.tobytes()}
    pldata(rec, "depth", [depth])
    (rec / "ground_truth.json").write_text("{}")
    (rec / "user_info.csv").write_text("key,value\n")
    return rec


def test_inventory_of_a_capture_folder(capture_folder):
    rec = PupilRecording(capture_folder)
    assert rec.info.start_time_synced_s == 50.0 and rec.info.recording_software_version == "3.6.14"
    assert set(rec.videos) == {"world", "eye0"}
    assert set(rec.streams) == {"notify", "gaze", "pupil"}
    assert rec.has_depth
    assert set(rec.intrinsics_files) == {"world"}
    assert rec.ground_truth_path.name == "ground_truth.json"
    assert rec.problems == () and rec.check() == ()
    assert "no problems found" in rec.summary()


def test_parts_are_lazy_readers(capture_folder):
    rec = PupilRecording(capture_folder)
    with rec.pldata("gaze") as gaze:
        assert len(gaze) == 30 and len(list(gaze.between(50.0, 50.1))) == 6
    assert len(rec.video("world")) == 6 and len(rec.video("eye0")) == 4
    with rec.depth() as depth:
        assert depth.depth_m(0)[0, 0] == np.float32(0.75)
    assert rec.camera_intrinsics("world", 64, 48).fx == 80.0
    assert rec.info.unix_s_from_pupil_s(51.0) == 1.7e9 + 1.0


@pytest.mark.parametrize("ask", [lambda r: r.video("eye1"), lambda r: r.pldata("fixations"),
                                 lambda r: r.intrinsics("eye0"), lambda r: r.camera_intrinsics("world", 1280, 720),
                                 lambda r: r.pldata("depth")])
def test_asking_for_a_missing_part(capture_folder, ask):
    rec = PupilRecording(capture_folder)
    with pytest.raises(MissingPartError) as info:
        ask(rec)
    assert isinstance(info.value, LookupError) and isinstance(info.value, ValueError)


def test_missing_depth(capture_folder):
    (capture_folder / "depth.pldata").unlink()
    (capture_folder / "depth_timestamps.npy").unlink()
    rec = PupilRecording(capture_folder)
    assert not rec.has_depth
    with pytest.raises(MissingPartError, match="depth"):
        rec.depth()


def test_damaged_parts_are_listed_and_the_rest_stays_readable(capture_folder):
    blob = (capture_folder / "gaze.pldata").read_bytes()
    (capture_folder / "gaze.pldata").write_bytes(blob[:-5])                    # cut off
    (capture_folder / "pupil_timestamps.npy").unlink()                          # Capture crashed
    np.save(capture_folder / "world_timestamps.npy", np.arange(4.0))            # 6 frames, 4 timestamps
    (capture_folder / "notify.pldata").unlink()
    (capture_folder / "notify_timestamps.npy").unlink()
    (capture_folder / "eye0.mp4").unlink()                                      # orphaned eye0_timestamps.npy
    rec = PupilRecording(capture_folder)
    files = {d.file for d in rec.problems}
    assert files == {"notify.pldata", "pupil_timestamps.npy", "eye0_timestamps.npy"}
    found = rec.check()
    text = "\n".join(str(d) for d in found)
    assert "gaze.pldata" in text and "world.mp4 has 6 frames but world_timestamps.npy has 4" in text
    assert "notify.pldata: missing" in text
    assert len(rec.pldata("gaze")) == 29 and len(rec.pldata("pupil")) == 20 and len(rec.video("world")) == 4
    assert "problem: " in rec.summary()


def test_unreadable_part_is_a_problem_not_a_crash(capture_folder):
    (capture_folder / "world.intrinsics").write_bytes(b"\xc1")
    (capture_folder / "depth.pldata").write_bytes(
        msgpack.packb(("x", msgpack.packb({"topic": "x", "timestamp": 1.0}, use_bin_type=True)), use_bin_type=True))
    text = "\n".join(str(d) for d in PupilRecording(capture_folder).check())
    assert "world.intrinsics: cannot be read" in text and "depth.pldata: cannot be read" in text


def test_missing_world_video_is_reported(capture_folder):
    (capture_folder / "world.mp4").unlink()
    (capture_folder / "world_timestamps.npy").unlink()
    assert [d.file for d in PupilRecording(capture_folder).problems] == ["world.mp4"]


# --- not a recording ----------------------------------------------------------------------------------------------

def test_path_that_does_not_exist(tmp_path):
    with pytest.raises(NotARecordingError, match="does not exist"):
        PupilRecording(tmp_path / "nope")


def test_a_file_is_not_a_recording(tmp_path):
    (tmp_path / "world.mp4").write_bytes(b"")
    with pytest.raises(NotARecordingError, match="is a file"):
        PupilRecording(tmp_path / "world.mp4")


def test_folder_without_info_names_what_is_missing_and_what_is_there(tmp_path):
    (tmp_path / "holiday.jpg").write_bytes(b"")
    with pytest.raises(NotARecordingError, match=r"no info.player.json.*holiday.jpg") as info:
        PupilRecording(tmp_path)
    assert isinstance(info.value, ValueError)


def test_empty_folder(tmp_path):
    with pytest.raises(NotARecordingError, match="holds: nothing"):
        PupilRecording(tmp_path)


def test_old_style_recording(tmp_path):
    (tmp_path / "info.csv").write_text("Recording Name,x\n")
    with pytest.raises(NotARecordingError, match="old-style"):
        PupilRecording(tmp_path)


def test_invalid_info_file(tmp_path):
    (tmp_path / "info.player.json").write_text(json.dumps({**INFO, "start_time_synced_s": "soon"}))
    with pytest.raises(NotARecordingError, match="start_time_synced_s"):
        PupilRecording(tmp_path)


def test_an_info_file_that_is_a_folder_is_named_as_such(capture_folder):
    (capture_folder / "info.player.json").unlink()
    (capture_folder / "info.player.json").mkdir()
    with pytest.raises(NotARecordingError, match="info.player.json is a folder") as refused:
        PupilRecording(capture_folder)
    assert "has no info.player.json" not in str(refused.value)


def test_non_finite_stream_timestamps_are_a_problem_check_names(capture_folder):
    path = capture_folder / "gaze_timestamps.npy"
    timestamps = np.load(path)
    timestamps[[1, 2]] = [np.nan, np.inf]
    np.save(path, timestamps)
    rec = PupilRecording(capture_folder)
    named = [p for p in rec.check() if p.file == "gaze_timestamps.npy"]
    assert len(named) == 1 and f"2 of its {len(timestamps)} timestamps are not finite" in named[0].reason
    assert np.all(np.isfinite(rec.pldata("gaze").timestamps))  # each taken from its datum
