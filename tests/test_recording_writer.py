"""``RecordingWriter``: the folder it leaves is checked file by file with json, msgpack, numpy and cv2."""

from __future__ import annotations

import json
import uuid

import cv2
import msgpack
import numpy as np
import pytest

from pupil_plugin.core.camera import CameraIntrinsics
from pupil_plugin.recording.reader import PupilRecording
from pupil_plugin.recording.writer import RecordingWriter

START = {"start_time_system_s": 1_700_000_000.25, "start_time_synced_s": 100.0}
WORLD = CameraIntrinsics.from_fov(64, 48, 69.0)


def unpack_pairs(path):
    with open(path, "rb") as fh:
        return [(topic, msgpack.unpackb(payload)) for topic, payload in msgpack.Unpacker(fh, raw=False)]


def write_small_recording(rec_dir, n=5):
    with RecordingWriter(rec_dir, software_version="3.6.14", **START) as rec:
        rec.add_video("world", frame_size=(64, 48), fps=30, intrinsics=WORLD)
        rec.add_video("eye0", frame_size=(32, 32), fps=120)
        rec.add_depth(frame_size=(32, 24), intrinsics=WORLD.scaled_to(32, 24))
        rec.notify({"subject": "recording.started", "timestamp": 100.0, "record": True})
        for i in range(n):
            t = 100.0 + i / 30
            rec.write_frame("world", np.full((48, 64, 3), 30 * i, np.uint8), t)
            rec.write_frame("eye0", np.full((32, 32), 90, np.uint8), t + 0.001)
            rec.write_depth_m(np.full((24, 32), 1.0 + i / 100), t)
            rec.append("gaze", {"topic": "gaze.3d.0.", "timestamp": t + 0.002, "confidence": 1.0})
    return rec


def test_folder_has_what_pupil_player_needs(tmp_path):
    rec_dir = tmp_path / "2024_01_01" / "000"
    write_small_recording(rec_dir)
    names = {p.name for p in rec_dir.iterdir()}
    assert names == {
        "info.player.json", "notify.pldata", "notify_timestamps.npy", "world.mp4", "world_timestamps.npy",
        "world.intrinsics", "eye0.mp4", "eye0_timestamps.npy", "gaze.pldata", "gaze_timestamps.npy",
        "depth.pldata", "depth_timestamps.npy", "depth.intrinsics",
    }
    info = json.loads((rec_dir / "info.player.json").read_text())
    assert info["meta_version"] == "2.3" and info["min_player_version"] == "2.0"
    assert info["recording_software_name"] == "Pupil Capture" and info["recording_software_version"] == "3.6.14"
    assert info["start_time_synced_s"] == 100.0 and info["start_time_system_s"] == START["start_time_system_s"]
    assert info["duration_s"] == pytest.approx(4 / 30 + 0.002)     # last timestamp written − start
    assert info["recording_name"] == "000"
    uuid.UUID(info["recording_uuid"])
    (topic, note), = unpack_pairs(rec_dir / "notify.pldata")
    assert topic == "notify.recording.started" and note["topic"] == topic and note["record"] is True
    assert len(np.load(rec_dir / "notify_timestamps.npy")) == 1
    assert cv2.VideoCapture(str(rec_dir / "world.mp4")).get(cv2.CAP_PROP_FRAME_COUNT) == 5
    world = msgpack.unpackb((rec_dir / "world.intrinsics").read_bytes(), raw=False)
    assert world["version"] == 1 and world["(64, 48)"]["cam_type"] == "radial"
    depth = msgpack.unpackb((rec_dir / "depth.intrinsics").read_bytes(), raw=False)
    assert list(depth) == ["version", "(32, 24)"]


def test_what_it_writes_reads_back(tmp_path):
    write_small_recording(tmp_path / "rec")
    rec = PupilRecording(tmp_path / "rec")
    assert rec.check() == ()
    assert len(rec.video("world")) == 5 and len(rec.pldata("gaze")) == 5
    with rec.depth() as depth:
        assert depth.units(4)[0, 0] == 1040
    assert rec.camera_intrinsics("world", 64, 48) == WORLD


def test_notify_exists_even_when_nothing_was_recorded(tmp_path):
    info = RecordingWriter(tmp_path / "rec", **START).close()
    assert info.duration_s == 0.0
    assert (tmp_path / "rec" / "notify.pldata").read_bytes() == b""
    assert np.load(tmp_path / "rec" / "notify_timestamps.npy").shape == (0,)
    assert PupilRecording(tmp_path / "rec").streams == ("notify",)


def test_info_exists_while_recording(tmp_path):
    rec = RecordingWriter(tmp_path / "rec", **START)
    assert PupilRecording(tmp_path / "rec").info.duration_s == 0.0
    rec.close(end_time_synced_s=160.5)
    assert PupilRecording(tmp_path / "rec").info.duration_s == 60.5
    assert rec.close().duration_s == 60.5                              # idempotent


def test_bad_end_time_leaves_the_recording_open(tmp_path):
    rec = RecordingWriter(tmp_path / "rec", **START)
    with pytest.raises(ValueError, match="end_time_synced_s"):
        rec.close(end_time_synced_s=float("nan"))
    assert not rec.closed
    assert rec.close(end_time_synced_s=101.0).duration_s == 1.0


def test_an_exception_inside_still_finalises_every_file(tmp_path):
    with pytest.raises(RuntimeError, match="boom"):
        with RecordingWriter(tmp_path / "rec", **START) as rec:
            rec.add_video("world", frame_size=(64, 48), fps=30)
            rec.write_frame("world", np.zeros((48, 64, 3), np.uint8), 101.0)
            raise RuntimeError("boom")
    recording = PupilRecording(tmp_path / "rec")
    assert recording.info.duration_s == 1.0 and len(recording.video("world")) == 1


def test_never_writes_into_a_non_empty_folder(tmp_path):
    (tmp_path / "keep.txt").write_text("mine")
    with pytest.raises(FileExistsError):
        RecordingWriter(tmp_path, **START)
    assert [p.name for p in tmp_path.iterdir()] == ["keep.txt"]


def test_misuse_raises(tmp_path):
    with RecordingWriter(tmp_path / "rec", **START) as rec:
        with pytest.raises(ValueError, match="add_video"):
            rec.write_frame("world", np.zeros((48, 64, 3), np.uint8), 101.0)
        with pytest.raises(ValueError, match="add_depth"):
            rec.write_depth_m(np.zeros((48, 64)), 101.0)
        with pytest.raises(ValueError, match="depth"):
            rec.append("depth", {"topic": "depth", "timestamp": 1.0})
        with pytest.raises(ValueError, match="intrinsics are for"):
            rec.add_video("world", frame_size=(128, 96), fps=30, intrinsics=WORLD)
        with pytest.raises(ValueError, match="subject"):
            rec.notify({"timestamp": 1.0})
        rec.add_video("world", frame_size=(64, 48), fps=30)
        with pytest.raises(ValueError, match="already"):
            rec.add_video("world", frame_size=(64, 48), fps=30)
    with pytest.raises(ValueError, match="closed"):
        rec.append("gaze", {"topic": "gaze", "timestamp": 1.0})


@pytest.mark.parametrize("start", [{"start_time_system_s": float("nan"), "start_time_synced_s": 1.0},
                                   {"start_time_system_s": 1.0, "start_time_synced_s": "1"}])
def test_bad_start_times(tmp_path, start):
    with pytest.raises(ValueError):
        RecordingWriter(tmp_path / "rec", **start)
    assert not (tmp_path / "rec").exists()
