"""World / eye videos with their timestamps; fixtures made with cv2 and numpy directly in the test."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from pupil_plugin.recording.problems import FrameCountMismatchError
from pupil_plugin.recording.video import VideoReader, VideoWriter

W, H = 64, 48


def smooth_frame(i: int) -> np.ndarray:
    """Smooth colour gradients (mpeg4 keeps these close) that change from frame to frame."""
    y, x = np.mgrid[0:H, 0:W]
    return np.stack([(x * 3 + i * 5) % 256, (y * 4 + 40) % 256, np.full_like(x, 60 + i * 10)], axis=-1).astype(np.uint8)


def cv2_video(rec_dir, name, frames, timestamps):
    """A Pupil-style video made without our writer: cv2 mp4v + np.save of the timestamps."""
    h, w = frames[0].shape[:2]
    writer = cv2.VideoWriter(str(rec_dir / f"{name}.mp4"), cv2.CAP_FFMPEG, cv2.VideoWriter_fourcc(*"mp4v"), 30,
                             (w, h), True)
    for frame in frames:
        writer.write(frame)
    writer.release()
    np.save(rec_dir / f"{name}_timestamps.npy", np.asarray(timestamps, dtype=np.float64))


def test_round_trip_colour_world(tmp_path):
    frames = [smooth_frame(i) for i in range(12)]
    stamps = 500.0 + np.arange(12) / 30.0
    with VideoWriter(tmp_path, "world", frame_size=(W, H), fps=30) as writer:
        for frame, t in zip(frames, stamps):
            writer.write(frame, t)
        assert len(writer) == 12
    saved = np.load(tmp_path / "world_timestamps.npy")
    assert saved.dtype == np.float64
    np.testing.assert_array_equal(saved, stamps)
    reader = VideoReader(tmp_path, "world")
    assert len(reader) == 12 and reader.video_frame_count == 12 and reader.damage == ()
    assert reader.frame_size == (W, H)
    out = list(reader)
    assert [i for i, _, _ in out] == list(range(12))
    assert [t for _, t, _ in out] == list(stamps)
    for (_, _, image), frame in zip(out, frames):
        assert image.shape == (H, W, 3) and image.dtype == np.uint8
        assert np.abs(image.astype(int) - frame).mean() < 6     # mpeg4 is lossy; colours stay close


def test_grey_eye_video_is_written_as_three_channels(tmp_path):
    grey = [np.full((32, 32), 40 + 15 * i, np.uint8) for i in range(5)]
    with VideoWriter(tmp_path, "eye0", frame_size=(32, 32), fps=120) as writer:
        for i, frame in enumerate(grey):
            writer.write(frame, 1.0 + i / 120)
    capture = cv2.VideoCapture(str(tmp_path / "eye0.mp4"))
    ok, first = capture.read()
    capture.release()
    assert ok and first.shape == (32, 32, 3)
    for (_, _, image), frame in zip(VideoReader(tmp_path, "eye0"), grey):
        assert abs(float(cv2.cvtColor(image, cv2.COLOR_BGR2GRAY).mean()) - float(frame.mean())) < 6


def test_reads_a_video_made_without_our_writer_and_windows(tmp_path):
    frames = [smooth_frame(i) for i in range(10)]
    cv2_video(tmp_path, "world", frames, 2.0 + np.arange(10) * 0.1)
    reader = VideoReader(tmp_path, "world")
    assert [i for i, _, _ in reader.between(2.3, 2.6)] == [3, 4, 5]
    assert [i for i, _, _ in reader.frames(7)] == [7, 8, 9]
    assert [i for i, _, _ in reader.frames(2, 4)] == [2, 3]
    assert list(reader.between(5.0, 6.0)) == []
    _, _, image = next(reader.frames(6, 7))
    assert np.abs(image.astype(int) - frames[6]).mean() < 6


@pytest.mark.parametrize("n_timestamps", [8, 12])
def test_frame_count_and_timestamps_disagree(tmp_path, n_timestamps):
    cv2_video(tmp_path, "world", [smooth_frame(i) for i in range(10)], np.arange(n_timestamps) / 30.0)
    reader = VideoReader(tmp_path, "world")
    (damage,) = reader.damage
    assert "world.mp4 has 10 frames" in damage.reason
    assert f"world_timestamps.npy has {n_timestamps} timestamps" in damage.reason
    assert len(reader) == min(10, n_timestamps) == len(list(reader))
    with pytest.raises(FrameCountMismatchError, match=f"10 frames.*{n_timestamps} timestamps"):
        VideoReader(tmp_path, "world", strict=True)


def test_non_increasing_timestamps_are_reported(tmp_path):
    cv2_video(tmp_path, "world", [smooth_frame(i) for i in range(3)], [1.0, 1.0, 2.0])
    assert "strictly increasing" in VideoReader(tmp_path, "world").damage[0].reason


def test_missing_parts(tmp_path):
    with pytest.raises(FileNotFoundError, match="world"):
        VideoReader(tmp_path, "world")
    cv2_video(tmp_path, "world", [smooth_frame(0), smooth_frame(1)], [0.0, 1.0])
    (tmp_path / "world_timestamps.npy").unlink()
    with pytest.raises(FileNotFoundError, match="world_timestamps.npy"):
        VideoReader(tmp_path, "world")


@pytest.mark.parametrize("kwargs", [{"frame_size": (63, 48), "fps": 30}, {"frame_size": (0, 48), "fps": 30},
                                    {"frame_size": (64,), "fps": 30}, {"frame_size": (64, 48), "fps": 0},
                                    {"frame_size": (64, 48), "fps": float("nan")}])
def test_writer_rejects_bad_setup(tmp_path, kwargs):
    with pytest.raises(ValueError):
        VideoWriter(tmp_path, "world", **kwargs)


def test_writer_rejects_bad_frames_and_times(tmp_path):
    with VideoWriter(tmp_path, "world", frame_size=(W, H), fps=30) as writer:
        writer.write(smooth_frame(0), 1.0)
        for bad in (np.zeros((H, W, 3), np.float32), np.zeros((H, W + 2, 3), np.uint8), np.zeros((H, W, 4), np.uint8)):
            with pytest.raises(ValueError, match="frame"):
                writer.write(bad, 2.0)
        for t in (1.0, 0.5, float("nan"), None):
            with pytest.raises(ValueError):
                writer.write(smooth_frame(1), t)
        assert len(writer) == 1
    with pytest.raises(ValueError, match="closed"):
        writer.write(smooth_frame(2), 3.0)
    with pytest.raises(FileExistsError):
        VideoWriter(tmp_path, "world", frame_size=(W, H), fps=30)


# --- gray frames (the replay's world and eye input) ---


def test_gray_frames_are_the_bgr_frames_in_gray(tmp_path):
    frames = [smooth_frame(i) for i in range(10)]
    cv2_video(tmp_path, "world", frames, 2.0 + np.arange(10) * 0.1)
    reader = VideoReader(tmp_path, "world")
    gray, bgr = list(reader.gray_frames()), list(reader.frames())
    assert [(i, t) for i, t, _ in gray] == [(i, t) for i, t, _ in bgr]
    for (_, _, g), (_, _, colour) in zip(gray, bgr):
        assert g.shape == (H, W) and g.dtype == np.uint8 and g.flags.c_contiguous
        # The same decoded picture: the luma, or BGR converted back to gray (chroma rounding only).
        assert np.abs(g.astype(int) - cv2.cvtColor(colour, cv2.COLOR_BGR2GRAY)).max() <= 3
    assert [i for i, _, _ in reader.gray_frames(7)] == [7, 8, 9]
    assert [i for i, _, _ in reader.gray_frames(2, 4)] == [2, 3]
    assert list(reader.gray_frames(5, 5)) == []


def test_gray_frames_are_the_same_with_and_without_ffmpeg_threads(tmp_path):
    # 640x480: large enough for FFmpeg's frame threads (smaller videos never use them).
    frames = [cv2.resize(smooth_frame(i), (640, 480), interpolation=cv2.INTER_LINEAR) for i in range(12)]
    cv2_video(tmp_path, "world", frames, np.arange(12) / 30.0)
    reader = VideoReader(tmp_path, "world")
    threaded, single = list(reader.gray_frames()), list(reader.gray_frames(threads=False))
    assert len(single) == 12
    for (i, t, a), (j, u, b) in zip(threaded, single):
        assert (i, t) == (j, u) and np.array_equal(a, b)


def test_gray_frames_without_pyav_come_from_opencv(tmp_path, monkeypatch):
    cv2_video(tmp_path, "world", [smooth_frame(i) for i in range(4)], np.arange(4) / 30.0)
    reader = VideoReader(tmp_path, "world")
    monkeypatch.setitem(__import__("sys").modules, "av", None)  # `import av` raises ImportError
    for (_, _, g), (_, _, colour) in zip(reader.gray_frames(), reader.frames()):
        np.testing.assert_array_equal(g, cv2.cvtColor(colour, cv2.COLOR_BGR2GRAY))


def test_gray_frames_of_a_full_range_mjpeg_video_are_not_stretched(tmp_path):
    """Capture records MJPEG (full-range yuvj) in .mp4: its luma is gray as it is; video-range luma is stretched."""
    av = pytest.importorskip("av")
    levels = (5, 128, 250)
    with av.open(str(tmp_path / "world.mp4"), "w") as container:
        stream = container.add_stream("mjpeg", rate=30)
        stream.width, stream.height, stream.pix_fmt = W, H, "yuvj420p"
        for level in levels:
            frame = av.VideoFrame.from_ndarray(np.full((H, W, 3), level, np.uint8), format="bgr24")
            container.mux(stream.encode(frame.reformat(format="yuvj420p")))
        container.mux(stream.encode())
    np.save(tmp_path / "world_timestamps.npy", np.arange(len(levels)) / 30.0)
    gray = [g for _, _, g in VideoReader(tmp_path, "world").gray_frames()]
    assert [int(np.median(g)) for g in gray] == pytest.approx(levels, abs=2)


def test_gray_frames_say_when_the_video_ends_early(tmp_path):
    cv2_video(tmp_path, "world", [smooth_frame(i) for i in range(10)], np.arange(10) / 30.0)
    reader = VideoReader(tmp_path, "world")
    reader.timestamps = np.arange(14) / 30.0  # promises more frames than the file holds
    seen = []
    with pytest.raises(FrameCountMismatchError, match="could only decode 10 frames"):
        for index, _, _ in reader.gray_frames():
            seen.append(index)
    assert seen == list(range(10))
