"""Reading and writing Pupil Capture 3.x recordings (pure: msgpack, numpy, cv2).

Formats and clocks are documented in ``docs/recording.md``. The names most callers need are re-exported here.
"""

from .depth import DepthReader, DepthWriter
from .info import RecordingInfo, read_info, write_info
from .intrinsics import read_intrinsics, save_intrinsics
from .pldata import DatumError, PldataReader, PldataWriter
from .problems import (
    Damage,
    DamagedRecordingError,
    DecodeError,
    FrameCountMismatchError,
    MissingPartError,
    NotARecordingError,
    RecordingError,
)
from .reader import PupilRecording
from .video import VideoReader, VideoWriter
from .writer import RecordingWriter

__all__ = [
    "Damage", "DamagedRecordingError", "DatumError", "DecodeError", "DepthReader", "DepthWriter",
    "FrameCountMismatchError", "MissingPartError", "NotARecordingError", "PldataReader", "PldataWriter",
    "PupilRecording", "RecordingError", "RecordingInfo", "RecordingWriter", "VideoReader", "VideoWriter",
    "read_info", "read_intrinsics", "save_intrinsics", "write_info",
]
