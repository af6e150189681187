"""``PupilRecording``: one recording folder — what it holds, lazy access to each part, and what is wrong with it.

Opening checks only that the folder is a recording (a valid ``info.player.json``) and takes an inventory. Parts are
opened when asked for; :meth:`PupilRecording.check` opens all of them and lists every problem, so one damaged
stream never makes the rest unreadable.
"""

from __future__ import annotations

from pathlib import Path

from ..core.camera import CameraIntrinsics
from .depth import DEPTH_STREAM, DepthReader
from .info import INFO_FILE_NAME, InfoFileError, RecordingInfo, read_info
from .intrinsics import INTRINSICS_SUFFIX, IntrinsicsFile, read_intrinsics
from .pldata import NOTIFY_STREAM, PLDATA_SUFFIX, PldataReader
from .problems import Damage, DecodeError, MissingPartError, NotARecordingError
from .timestamps import timestamps_file_name
from .video import VIDEO_SUFFIXES, VideoReader

__all__ = ["GROUND_TRUTH_STEM", "PupilRecording"]

#: The simulator writes its ground truth as ``ground_truth.<ext>``; the reader only finds it.
GROUND_TRUTH_STEM = "ground_truth"
_TIMESTAMPS_SUFFIX = "_timestamps.npy"
_LISTED_NAMES = 12


class PupilRecording:
    """A Pupil Capture recording folder (meta format 2.x), optionally with our depth stream and ground truth.

    Parameters
    ----------
    path : path
        The recording folder (the one holding ``info.player.json``).

    Attributes
    ----------
    info : RecordingInfo
    videos : dict[str, Path]
        ``{"world": .../world.mp4, "eye0": ...}`` for every video file.
    streams : tuple[str, ...]
        Names of the ``.pldata`` data streams (``"notify"``, ``"gaze"``, ``"pupil"``, …), depth excluded.
    has_depth : bool
        Whether ``depth.pldata`` exists.
    intrinsics_files : dict[str, Path]
        ``{"world": .../world.intrinsics, ...}``.
    ground_truth_path : Path or None
        ``ground_truth.*`` if present.
    problems : tuple[Damage, ...]
        What the inventory alone shows to be wrong or missing (:meth:`check` looks inside the files too).

    Raises
    ------
    NotARecordingError
        The path does not exist, is not a folder, or has no valid ``info.player.json`` (the message says which).
    """

    def __init__(self, path):
        self.path = Path(path)
        self.info: RecordingInfo = self._read_info()
        names = sorted(p.name for p in self.path.iterdir() if p.is_file())
        self.videos = {Path(n).stem: self.path / n for n in names if Path(n).suffix in VIDEO_SUFFIXES}
        stems = [n[: -len(PLDATA_SUFFIX)] for n in names if n.endswith(PLDATA_SUFFIX)]
        self.streams: tuple[str, ...] = tuple(s for s in stems if s != DEPTH_STREAM)
        self.has_depth = DEPTH_STREAM in stems
        self.intrinsics_files = {n[: -len(INTRINSICS_SUFFIX)]: self.path / n for n in names
                                 if n.endswith(INTRINSICS_SUFFIX)}
        ground_truth = [n for n in names if Path(n).stem == GROUND_TRUTH_STEM]
        self.ground_truth_path = self.path / ground_truth[0] if ground_truth else None
        self.problems: tuple[Damage, ...] = tuple(self._inventory_problems(names, stems))
        self._checked: tuple[Damage, ...] | None = None

    def _read_info(self) -> RecordingInfo:
        if not self.path.exists():
            raise NotARecordingError(f"{self.path} does not exist")
        if not self.path.is_dir():
            raise NotARecordingError(f"{self.path} is a file, not a recording folder")
        info_path = self.path / INFO_FILE_NAME
        if info_path.exists() and not info_path.is_file():
            kind = "a folder" if info_path.is_dir() else "not a regular file"
            raise NotARecordingError(f"{self.path}: {INFO_FILE_NAME} is {kind}, not the recording's meta data file, "
                                     f"so this is not a Pupil recording")
        if not info_path.is_file():
            if (self.path / "info.csv").is_file():
                raise NotARecordingError(f"{self.path} is an old-style Pupil recording (info.csv, no "
                                         f"{INFO_FILE_NAME}); open it once in Pupil Player 2.0+ to upgrade it")
            content = sorted(p.name for p in self.path.iterdir())
            shown = ", ".join(content[:_LISTED_NAMES]) + (", …" if len(content) > _LISTED_NAMES else "")
            raise NotARecordingError(f"{self.path} has no {INFO_FILE_NAME}, so it is not a Pupil recording "
                                     f"(it holds: {shown or 'nothing'})")
        try:
            return read_info(self.path)
        except InfoFileError as exc:
            raise NotARecordingError(f"{self.path}: {exc}") from exc

    def _inventory_problems(self, names: list[str], stems: list[str]) -> list[Damage]:
        problems = []
        if NOTIFY_STREAM not in stems:
            problems.append(Damage(f"{NOTIFY_STREAM}{PLDATA_SUFFIX}", "missing; Pupil Player needs it to open "
                                                                     "the recording"))
        if "world" not in self.videos:
            problems.append(Damage("world.mp4", "missing; Pupil Player will show a grey stand-in world video"))
        present = set(names)
        for stem in [*self.videos, *stems]:
            if timestamps_file_name(stem) not in present:
                problems.append(Damage(timestamps_file_name(stem), f"missing for {stem}"))
        has_data = set(self.videos) | set(stems)
        for name in names:
            if name.endswith(_TIMESTAMPS_SUFFIX) and name[: -len(_TIMESTAMPS_SUFFIX)] not in has_data:
                problems.append(Damage(name, "has no video or .pldata file it belongs to"))
        return problems

    # --- parts ------------------------------------------------------------------------------------------------

    def video(self, name: str = "world", *, strict: bool = False) -> VideoReader:
        """The ``name`` video (``"world"``, ``"eye0"``, ``"eye1"``) with its timestamps."""
        if name not in self.videos:
            raise MissingPartError(f"{self.path} has no {name} video (videos: {sorted(self.videos) or 'none'})")
        return VideoReader(self.path, name, strict=strict)

    def pldata(self, name: str) -> PldataReader:
        """The ``name`` data stream (``"gaze"``, ``"pupil"``, ``"notify"``, …)."""
        if name not in self.streams:
            raise MissingPartError(f"{self.path} has no {name}{PLDATA_SUFFIX} "
                                   f"(streams: {', '.join(self.streams) or 'none'})")
        return PldataReader(self.path, name)

    def depth(self) -> DepthReader:
        """The recorded depth stream (``depth.pldata``)."""
        if not self.has_depth:
            raise MissingPartError(f"{self.path} has no depth recording ({DEPTH_STREAM}{PLDATA_SUFFIX})")
        return DepthReader(self.path)

    def intrinsics(self, name: str = "world") -> IntrinsicsFile:
        """The ``<name>.intrinsics`` file, all resolutions."""
        if name not in self.intrinsics_files:
            raise MissingPartError(f"{self.path} has no {name}{INTRINSICS_SUFFIX} "
                                   f"(intrinsics: {sorted(self.intrinsics_files) or 'none'})")
        return read_intrinsics(self.intrinsics_files[name])

    def camera_intrinsics(self, name: str, width: int, height: int) -> CameraIntrinsics:
        """Intrinsics of camera ``name`` at ``width`` × ``height`` pixels."""
        entry = self.intrinsics(name).get(width, height)
        if entry is None:
            raise MissingPartError(f"{name}{INTRINSICS_SUFFIX} has no usable entry for {width}x{height}")
        return entry

    # --- checking ---------------------------------------------------------------------------------------------

    def check(self) -> tuple[Damage, ...]:
        """Open every part and return all problems found (inventory and content); cached."""
        if self._checked is not None:
            return self._checked
        found = list(self.problems)
        openers = [(f"{n}{PLDATA_SUFFIX}", lambda n=n: self.pldata(n)) for n in self.streams]
        openers += [(p.name, lambda n=n: self.video(n)) for n, p in self.videos.items()]
        openers += [(p.name, lambda n=n: self.intrinsics(n)) for n, p in self.intrinsics_files.items()]
        if self.has_depth:
            openers.append((f"{DEPTH_STREAM}{PLDATA_SUFFIX}", self.depth))
        for file_name, open_part in openers:
            try:
                part = open_part()
            except (DecodeError, RuntimeError, OSError) as exc:
                found.append(Damage(file_name, f"cannot be read: {exc}"))
                continue
            found.extend(d for d in part.damage if d not in found)
            if hasattr(part, "close"):
                part.close()
        self._checked = tuple(found)
        return self._checked

    def summary(self) -> str:
        """A few plain lines: what the recording holds and what is wrong with it."""
        info = self.info
        lines = [
            f"{self.path}: {info.recording_software_name} {info.recording_software_version}, "
            f"{info.duration_s:.1f} s, started at Pupil time {info.start_time_synced_s:.3f} s",
            f"videos: {', '.join(sorted(self.videos)) or 'none'}",
            f"data streams: {', '.join(self.streams) or 'none'}",
            f"depth: {'yes' if self.has_depth else 'no'}; intrinsics: "
            f"{', '.join(sorted(self.intrinsics_files)) or 'none'}; ground truth: "
            f"{self.ground_truth_path.name if self.ground_truth_path else 'no'}",
        ]
        problems = self.check()
        lines += [f"problem: {p}" for p in problems] or ["no problems found"]
        return "\n".join(lines)

    def __repr__(self) -> str:
        return f"PupilRecording({str(self.path)!r})"
