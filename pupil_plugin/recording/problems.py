"""What can be wrong with a recording: a typed damage report, and the errors for what cannot be read at all.

Damage is an expected state of a recording (Capture crashed, a copy was cut short), so readers keep what they can
and list the rest as :class:`Damage` values instead of raising. Errors are for the cases where nothing sensible can
be returned: the folder is not a recording, a requested part does not exist, or one record cannot be decoded.
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = [
    "Damage",
    "RecordingError",
    "NotARecordingError",
    "MissingPartError",
    "DamagedRecordingError",
    "DecodeError",
    "FrameCountMismatchError",
    "raise_if_damaged",
]


@dataclass(frozen=True)
class Damage:
    """One problem found in one file of a recording.

    Parameters
    ----------
    file : str
        File name inside the recording folder (e.g. ``"gaze.pldata"``).
    reason : str
        What is wrong and what the reader did about it, in plain words.
    byte_offset : int or None
        Where in ``file`` the problem starts, when that is known.
    record_index : int or None
        Index of the first record or frame affected, when that is known.
    """

    file: str
    reason: str
    byte_offset: int | None = None
    record_index: int | None = None

    def __str__(self) -> str:
        where = []
        if self.record_index is not None:
            where.append(f"record {self.record_index}")
        if self.byte_offset is not None:
            where.append(f"byte {self.byte_offset}")
        return f"{self.file}: {self.reason}" + (f" ({', '.join(where)})" if where else "")


class RecordingError(ValueError):
    """Base of every error raised for a recording's content (a ``ValueError``)."""


class NotARecordingError(RecordingError):
    """The folder is not a Pupil recording (missing or invalid ``info.player.json``)."""


class MissingPartError(RecordingError, LookupError):
    """A part (video, data stream, depth, intrinsics) was asked for that the recording does not have."""


class DamagedRecordingError(RecordingError):
    """Raised by ``raise_if_damaged()`` for callers that want damage to be fatal; ``damage`` lists it."""

    def __init__(self, damage: tuple[Damage, ...]):
        self.damage = tuple(damage)
        super().__init__("; ".join(str(d) for d in self.damage))


class DecodeError(RecordingError):
    """One record or frame could not be decoded (its bytes are not what the format says)."""


class FrameCountMismatchError(RecordingError):
    """A video holds a different number of frames than its timestamps file has timestamps."""


def raise_if_damaged(damage: tuple[Damage, ...]) -> None:
    """Raise :class:`DamagedRecordingError` listing ``damage`` unless it is empty."""
    if damage:
        raise DamagedRecordingError(damage)
