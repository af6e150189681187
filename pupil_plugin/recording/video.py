"""World and eye videos (``world.mp4``, ``eye0.mp4``, ``eye1.mp4``) with their ``<name>_timestamps.npy``.

Writing: MPEG-4 Part 2 (OpenCV fourcc ``mp4v``, Pupil's ``MPEG_Writer`` codec) in an ``.mp4`` container, always
3-channel BGR (grey eye images are expanded, as Pupil's eye recordings are colour videos too). Frame *i* of the
video has Pupil time ``timestamps[i]``; Pupil Player pairs them by index and ignores the container's own clock.
OpenCV's FFmpeg writer has no bit-rate or quality option, so the video is lossy (about 28 dB PSNR on a
keyframe of a sharp checkerboard, more on later frames); exact pixels belong to the simulator, not to the file.

Reading: any video OpenCV's FFmpeg backend decodes (Capture also writes raw MJPEG inside ``.mp4``), lazily, one
frame at a time, as BGR (:meth:`VideoReader.frames`) or as gray (:meth:`VideoReader.gray_frames`). Gray frames come
from PyAV (FFmpeg's own Python binding) as the decoder's luma plane, stretched from video range to full range: the
same values FFmpeg's gray conversion gives, without the YUV → BGR → gray round trip, which cost two thirds of the
decode time at 1280×720 (measured in ``benchmarks/bench_replay.py``). Without PyAV they come from OpenCV's BGR.
"""

from __future__ import annotations

import functools
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np

from .checks import check_finite, check_frame_size, check_next_time, check_stream_name
from .problems import Damage, FrameCountMismatchError, raise_if_damaged
from .timestamps import TimeIndex, load_timestamps, save_timestamps, timestamps_file_name

__all__ = [
    "VIDEO_SUFFIXES",
    "find_video",
    "VideoWriter",
    "VideoReader",
]

#: Video files Pupil Capture and Pupil Mobile write, in the order we look for them.
VIDEO_SUFFIXES = (".mp4", ".mjpeg")
_FOURCC = "mp4v"


def find_video(rec_dir, name: str) -> Path | None:
    """Path of ``<rec_dir>/<name>.mp4`` (or ``.mjpeg``) if one exists."""
    for suffix in VIDEO_SUFFIXES:
        path = Path(rec_dir) / f"{name}{suffix}"
        if path.is_file():
            return path
    return None


class VideoWriter:
    """Write ``<rec_dir>/<name>.mp4`` frame by frame; ``close()`` writes ``<name>_timestamps.npy``.

    Parameters
    ----------
    frame_size : (width, height)
        Pixels; both even (MPEG-4 encodes whole 2×2 chroma blocks and OpenCV would silently crop).
    fps : float
        Nominal frame rate written into the container (Player uses the timestamps, not this).
    """

    def __init__(self, rec_dir, name: str, *, frame_size, fps: float):
        self.name = check_stream_name(name)
        self.frame_size = check_frame_size(frame_size, even=True)
        fps = check_finite(fps, name="fps")
        if fps <= 0:
            raise ValueError(f"fps must be positive, got {fps}")
        self.path = Path(rec_dir) / f"{name}.mp4"
        self.timestamps_path = Path(rec_dir) / timestamps_file_name(name)
        for path in (self.path, self.timestamps_path):
            if path.exists():
                raise FileExistsError(f"{path} already exists")
        self._writer = cv2.VideoWriter(str(self.path), cv2.CAP_FFMPEG, cv2.VideoWriter_fourcc(*_FOURCC), fps,
                                       self.frame_size, True)
        if not self._writer.isOpened():
            raise RuntimeError(f"OpenCV could not open an {_FOURCC} writer for {self.path}")
        self._timestamps: list[float] = []

    def __len__(self) -> int:
        return len(self._timestamps)

    @property
    def closed(self) -> bool:
        return self._writer is None

    @property
    def last_timestamp_s(self) -> float | None:
        return self._timestamps[-1] if self._timestamps else None

    def write(self, image, t_pupil_s: float) -> None:
        """Append one frame.

        Parameters
        ----------
        image : (height, width, 3) uint8 BGR, or (height, width) uint8 grey
        t_pupil_s : float
            Pupil time of the frame; must increase strictly from frame to frame (Pupil stops a recording that
            does not).
        """
        if self._writer is None:
            raise ValueError(f"{self.path.name} writer is closed")
        t = check_next_time(t_pupil_s, self.last_timestamp_s, what=self.name)
        image = np.asarray(image)
        width, height = self.frame_size
        if image.dtype != np.uint8 or image.shape not in ((height, width), (height, width, 3)):
            raise ValueError(f"{self.name} frame must be uint8 ({height}, {width}) or ({height}, {width}, 3), "
                             f"got {image.dtype} {image.shape}")
        if image.ndim == 2:
            image = cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
        self._writer.write(np.ascontiguousarray(image))
        self._timestamps.append(t)

    def close(self) -> None:
        """Finish the container and write the timestamps file. Idempotent."""
        if self._writer is None:
            return
        self._writer.release()
        self._writer = None
        save_timestamps(self.timestamps_path, self._timestamps)

    def __enter__(self) -> "VideoWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class VideoReader:
    """Frames of one recorded video with their Pupil timestamps, decoded lazily.

    Parameters
    ----------
    rec_dir : path
    name : str
        ``"world"``, ``"eye0"``, ``"eye1"``: reads ``<name>.mp4`` (or ``.mjpeg``) and ``<name>_timestamps.npy``.
    strict : bool
        Raise :class:`FrameCountMismatchError` when the video and its timestamps disagree in length, instead of
        reporting it in ``damage`` and using the frames that have a timestamp.

    Raises
    ------
    FileNotFoundError
        Video or timestamps file missing (a frame without a time cannot be used).
    DecodeError
        The timestamps file is not a 1-D numeric array.
    RuntimeError
        OpenCV cannot open the video.
    """

    def __init__(self, rec_dir, name: str, *, strict: bool = False):
        self.name = check_stream_name(name)
        path = find_video(rec_dir, name)
        if path is None:
            raise FileNotFoundError(f"no {name}{'/'.join(VIDEO_SUFFIXES)} in {rec_dir}")
        self.path = path
        self.timestamps_path = Path(rec_dir) / timestamps_file_name(name)
        if not self.timestamps_path.is_file():
            raise FileNotFoundError(f"{path.name} has no {self.timestamps_path.name} beside it")
        timestamps = load_timestamps(self.timestamps_path)
        capture = self._open()
        try:
            self.video_frame_count = int(capture.get(cv2.CAP_PROP_FRAME_COUNT))
            self.frame_size = (int(capture.get(cv2.CAP_PROP_FRAME_WIDTH)), int(capture.get(cv2.CAP_PROP_FRAME_HEIGHT)))
            self.fps = float(capture.get(cv2.CAP_PROP_FPS))
        finally:
            capture.release()
        damage = []
        n = len(timestamps)
        if self.video_frame_count <= 0 and n > 0:
            damage.append(Damage(path.name, f"the container does not say how many frames it has; assuming the "
                                            f"{n} of {self.timestamps_path.name}"))
        elif self.video_frame_count != n:
            message = f"{path.name} has {self.video_frame_count} frames but {self.timestamps_path.name} has " \
                      f"{n} timestamps"
            if strict:
                raise FrameCountMismatchError(message)
            n = min(n, self.video_frame_count)
            damage.append(Damage(path.name, f"{message}; using the first {n}"))
        steps = np.diff(timestamps[:n])
        if not np.all(np.isfinite(timestamps[:n])) or np.any(steps <= 0):
            damage.append(Damage(self.timestamps_path.name, "timestamps are not finite and strictly increasing"))
        self.timestamps = timestamps[:n]
        self.damage: tuple[Damage, ...] = tuple(damage)
        self._time_index: TimeIndex | None = None

    def _open(self) -> cv2.VideoCapture:
        capture = cv2.VideoCapture(str(self.path), cv2.CAP_FFMPEG)
        if not capture.isOpened():
            raise RuntimeError(f"OpenCV cannot open {self.path}")
        return capture

    def __len__(self) -> int:
        """Frames that have a timestamp."""
        return len(self.timestamps)

    def frames(self, start: int = 0, stop: int | None = None) -> Iterator[tuple[int, float, np.ndarray]]:
        """Yield ``(index, t_pupil_s, bgr)`` for frames ``start ≤ index < stop``; bgr is (h, w, 3) uint8.

        Frames before ``start`` are decoded and dropped (MPEG-4 seeking in OpenCV is not frame exact).

        Raises
        ------
        FrameCountMismatchError
            When the video ends before frame ``stop - 1`` although its container and timestamps promise it.
        """
        n = len(self)
        stop = n if stop is None else min(int(stop), n)
        start = max(int(start), 0)
        if start >= stop:
            return
        capture = self._open()
        try:
            for index in range(stop):
                if index < start:
                    ok = capture.grab()
                    image = None
                else:
                    ok, image = capture.read()
                if not ok:
                    raise FrameCountMismatchError(
                        f"{self.path.name} could only decode {index} frames, but its container says "
                        f"{self.video_frame_count} and {self.timestamps_path.name} has "
                        f"{len(self.timestamps)} timestamps")
                if image is not None:
                    yield index, float(self.timestamps[index]), image
        finally:
            capture.release()

    def gray_frames(self, start: int = 0, stop: int | None = None, *,
                    threads: bool = True) -> Iterator[tuple[int, float, np.ndarray]]:
        """Like :meth:`frames`, with (h, w) uint8 gray images (full range, as ``COLOR_BGR2GRAY`` would give within
        the chroma rounding of the BGR conversion, ±3 levels).

        ``threads=False`` keeps FFmpeg to the calling thread (for a decoder that must leave the other cores free).

        Raises
        ------
        FrameCountMismatchError
            As :meth:`frames`; also when FFmpeg reports a damaged packet (frames before it are yielded).
        """
        n = len(self)
        stop = n if stop is None else min(int(stop), n)
        start = max(int(start), 0)
        if start >= stop:
            return
        try:
            import av
        except ImportError:  # PyAV is a dependency; a bare environment still replays, a little slower
            for index, t, bgr in self.frames(start, stop):
                yield index, t, cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY)
            return
        index = 0
        try:
            with av.open(str(self.path)) as container:
                stream = container.streams.video[0]
                # FFmpeg's frame threads pay off on large frames only (measured: 0.66 → 0.50 ms at 1280×720, slower
                # on 192×192 eye frames).
                stream.thread_type = "AUTO" if threads and stream.width * stream.height >= 640 * 480 else "NONE"
                for frame in container.decode(stream):
                    if index >= stop:
                        break
                    if index >= start:
                        yield index, float(self.timestamps[index]), _gray_from_av_frame(frame)
                    index += 1
        except av.FFmpegError as exc:
            raise FrameCountMismatchError(f"{self.path.name}: FFmpeg could only decode {index} frames ({exc}); its "
                                          f"container says {self.video_frame_count} and "
                                          f"{self.timestamps_path.name} has {len(self.timestamps)} timestamps") from exc
        if index < stop:
            raise FrameCountMismatchError(
                f"{self.path.name} could only decode {index} frames, but its container says "
                f"{self.video_frame_count} and {self.timestamps_path.name} has {len(self.timestamps)} timestamps")

    def __iter__(self) -> Iterator[tuple[int, float, np.ndarray]]:
        return self.frames()

    @property
    def time_index(self) -> TimeIndex:
        if self._time_index is None:
            self._time_index = TimeIndex(self.timestamps)
        return self._time_index

    def between(self, t0_s: float, t1_s: float) -> Iterator[tuple[int, float, np.ndarray]]:
        """Frames with ``t0_s <= t < t1_s``, as :meth:`frames` yields them."""
        indices = self.time_index.indices_between(t0_s, t1_s)
        if len(indices) == 0:
            return iter(())
        return self.frames(int(indices.min()), int(indices.max()) + 1)

    def raise_if_damaged(self) -> None:
        raise_if_damaged(self.damage)

    def __repr__(self) -> str:
        return f"VideoReader({str(self.path)!r}, frames={len(self)}, damage={len(self.damage)})"


#: Planar YUV formats whose first plane is the luma; the "j" ones (JPEG, as Capture's MJPEG) are full range already.
_LUMA_FIRST = ("yuv420p", "yuv422p", "yuv444p", "yuv411p", "yuv440p", "nv12", "nv21")
_FULL_RANGE = ("yuvj420p", "yuvj422p", "yuvj444p", "yuvj411p", "yuvj440p", "gray")
_AVCOL_RANGE_JPEG = 2  # FFmpeg's AVCOL_RANGE_JPEG: the stream says its luma is full range


@functools.lru_cache(maxsize=1)
def _full_range_table() -> np.ndarray:
    """Video-range luma (16–235) → full range (0–255), rounded and clipped, as FFmpeg's gray conversion does."""
    luma = np.arange(256, dtype=np.float64)
    return np.clip(np.rint((luma - 16.0) * 255.0 / 219.0), 0, 255).astype(np.uint8)


def _gray_from_av_frame(frame) -> np.ndarray:
    """A PyAV video frame as an (h, w) uint8 full-range gray image."""
    name = frame.format.name
    if name in _LUMA_FIRST or name in _FULL_RANGE:
        plane = frame.planes[0]
        luma = np.frombuffer(plane, np.uint8).reshape(frame.height, plane.line_size)[:, :frame.width]
        if name in _FULL_RANGE or getattr(frame, "color_range", 0) == _AVCOL_RANGE_JPEG:
            return luma.copy()
        return cv2.LUT(luma, _full_range_table())
    return frame.to_ndarray(format="gray")
