"""``RecordingWriter``: create a recording folder that Pupil Player opens, plus our depth stream.

What it writes, as Pupil Capture 3.x does: ``info.player.json`` (meta 2.3; written at once with duration 0 so even
an interrupted recording is recognisable, rewritten with the duration on close), ``notify.pldata`` +
``notify_timestamps.npy`` (always, possibly empty: Player needs it), each video with its timestamps and
``<name>.intrinsics``, each ``.pldata`` stream, and ``depth.pldata`` when depth is added.
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path

from ..core.camera import CameraIntrinsics
from .depth import DEFAULT_DEPTH_UNIT_M, DEPTH_STREAM, DepthWriter
from .info import RecordingInfo, pupil_system_info, write_info
from .intrinsics import save_intrinsics
from .checks import check_finite, check_stream_name
from .pldata import NOTIFY_STREAM, PldataWriter
from .video import VideoWriter

__all__ = ["RecordingWriter"]


def _check_intrinsics_size(intrinsics, frame_size, what: str) -> None:
    if intrinsics is None:
        return
    if not isinstance(intrinsics, CameraIntrinsics):
        raise ValueError(f"{what} intrinsics must be a CameraIntrinsics, got {type(intrinsics).__name__}")
    if intrinsics.size != tuple(int(v) for v in frame_size):
        raise ValueError(f"{what} intrinsics are for {intrinsics.size}, frames are {tuple(frame_size)}")


class RecordingWriter:
    """Write one recording into ``rec_dir`` (created if needed; must be empty).

    Parameters
    ----------
    rec_dir : path
    start_time_system_s : float
        Unix time (s) of the recording start.
    start_time_synced_s : float
        Pupil time (s) of the same instant.
    software_version : str
        ``recording_software_version`` (inside Capture pass ``g_pool.version``).
    recording_name, system_info, recording_uuid : str, optional
        Default: the folder name, Pupil's system info string, a fresh uuid4.

    Use as a context manager; ``close()`` finalises every file and the duration.
    """

    def __init__(self, rec_dir, *, start_time_system_s: float, start_time_synced_s: float,
                 software_version: str = "3.6.0", recording_name: str | None = None,
                 system_info: str | None = None, recording_uuid: str | None = None):
        self.rec_dir = Path(rec_dir)
        extra = {} if recording_uuid is None else {"recording_uuid": recording_uuid}
        self.info = RecordingInfo(
            start_time_system_s=check_finite(start_time_system_s, name="start_time_system_s"),
            start_time_synced_s=check_finite(start_time_synced_s, name="start_time_synced_s"),
            recording_software_version=software_version,
            recording_name=Path(os.path.abspath(rec_dir)).name if recording_name is None else recording_name,
            system_info=pupil_system_info() if system_info is None else system_info,
            **extra,
        )
        self.rec_dir.mkdir(parents=True, exist_ok=True)
        if any(self.rec_dir.iterdir()):
            raise FileExistsError(f"{self.rec_dir} is not empty; a recording is never written over another")
        write_info(self.rec_dir, self.info)
        self._streams: dict[str, PldataWriter] = {NOTIFY_STREAM: PldataWriter(self.rec_dir, NOTIFY_STREAM)}
        self._videos: dict[str, VideoWriter] = {}
        self._depth: DepthWriter | None = None
        self._closed = False

    @property
    def closed(self) -> bool:
        return self._closed

    def _check_open(self) -> None:
        if self._closed:
            raise ValueError(f"recording {self.rec_dir} is closed")

    # --- videos -------------------------------------------------------------------------------------------

    def add_video(self, name: str, *, frame_size, fps: float, intrinsics: CameraIntrinsics | None = None) -> None:
        """Start ``<name>.mp4`` (``"world"``, ``"eye0"``, ``"eye1"``) and write ``<name>.intrinsics`` if given."""
        self._check_open()
        check_stream_name(name)
        if name in self._videos:
            raise ValueError(f"video {name!r} was already added")
        _check_intrinsics_size(intrinsics, frame_size, name)
        self._videos[name] = VideoWriter(self.rec_dir, name, frame_size=frame_size, fps=fps)
        if intrinsics is not None:
            save_intrinsics(self.rec_dir, name, intrinsics)

    def write_frame(self, name: str, image, t_pupil_s: float) -> None:
        """Append a frame (BGR or grey uint8) at Pupil time ``t_pupil_s`` to video ``name``."""
        self._check_open()
        try:
            writer = self._videos[name]
        except KeyError:
            raise ValueError(f"video {name!r} was not added (add_video first)") from None
        writer.write(image, t_pupil_s)

    # --- data streams ---------------------------------------------------------------------------------------

    def append(self, stream: str, datum: dict) -> None:
        """Append ``datum`` (dict with ``"topic"``, ``"timestamp"``) to ``<stream>.pldata``, created on first use."""
        self._check_open()
        writer = self._streams.get(stream)
        if writer is None:
            if stream == DEPTH_STREAM:
                raise ValueError(f"{DEPTH_STREAM!r} is the depth recording; use add_depth / write_depth_*")
            writer = self._streams[stream] = PldataWriter(self.rec_dir, stream)
        writer.append(datum)

    def notify(self, notification: dict) -> None:
        """Record a notification as Capture does: ``topic = "notify." + subject`` into ``notify.pldata``."""
        subject = notification.get("subject") if isinstance(notification, dict) else None
        if not isinstance(subject, str) or not subject:
            raise ValueError(f"a notification needs a str 'subject', got {notification!r}")
        self.append(NOTIFY_STREAM, {**notification, "topic": f"notify.{subject}"})

    # --- depth ------------------------------------------------------------------------------------------------

    def add_depth(self, *, frame_size, depth_unit_m: float = DEFAULT_DEPTH_UNIT_M,
                  intrinsics: CameraIntrinsics | None = None) -> None:
        """Start ``depth.pldata``; ``intrinsics`` (if the depth image has its own) go to ``depth.intrinsics``."""
        self._check_open()
        if self._depth is not None:
            raise ValueError("depth was already added")
        _check_intrinsics_size(intrinsics, frame_size, DEPTH_STREAM)
        self._depth = DepthWriter(self.rec_dir, frame_size=frame_size, depth_unit_m=depth_unit_m)
        if intrinsics is not None:
            save_intrinsics(self.rec_dir, DEPTH_STREAM, intrinsics)

    def _depth_writer(self) -> DepthWriter:
        self._check_open()
        if self._depth is None:
            raise ValueError("depth was not added (add_depth first)")
        return self._depth

    def write_depth_m(self, depth_m, t_pupil_s: float) -> None:
        """Append a metric depth frame ((H, W) float metres, NaN / ≤ 0 = none)."""
        self._depth_writer().write_m(depth_m, t_pupil_s)

    def write_depth_m_coarse(self, coarse_depth_m, t_pupil_s: float) -> None:
        """Append a depth frame stored on a coarser grid (see ``DepthWriter.write_units_coarse``)."""
        self._depth_writer().write_m_coarse(coarse_depth_m, t_pupil_s)

    def write_depth_units(self, depth_units, t_pupil_s: float) -> None:
        """Append a depth frame in the stream's units ((H, W) uint16, 0 = none)."""
        self._depth_writer().write_units(depth_units, t_pupil_s)

    # --- closing ----------------------------------------------------------------------------------------------

    def _last_timestamp_s(self) -> float | None:
        writers = [*self._streams.values(), *self._videos.values(), *([self._depth] if self._depth else [])]
        stamps = [w.last_timestamp_s for w in writers if w.last_timestamp_s is not None]
        return max(stamps) if stamps else None

    def close(self, *, end_time_synced_s: float | None = None) -> RecordingInfo:
        """Close every file and write the final ``info.player.json``; returns it. Idempotent.

        ``duration_s`` = ``end_time_synced_s`` (default: the latest timestamp written) − ``start_time_synced_s``,
        never negative.
        """
        if self._closed:
            return self.info
        end = None if end_time_synced_s is None else check_finite(end_time_synced_s, name="end_time_synced_s")
        self._closed = True
        errors = []
        for writer in [*self._videos.values(), *self._streams.values(), *([self._depth] if self._depth else [])]:
            try:
                writer.close()
            except Exception as exc:  # close the others first: one broken file must not lose the rest
                errors.append(exc)
        if end is None:
            end = self._last_timestamp_s()
        duration = 0.0 if end is None else max(end - self.info.start_time_synced_s, 0.0)
        self.info = dataclasses.replace(self.info, duration_s=duration)
        write_info(self.rec_dir, self.info)
        if errors:
            raise errors[0]
        return self.info

    def __enter__(self) -> "RecordingWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
