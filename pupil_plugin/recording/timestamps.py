"""``<name>_timestamps.npy``: one Pupil-time stamp (float64 seconds) per frame or datum, index-aligned.

Pupil writes these with ``np.save`` when a writer closes. Video timestamps increase strictly; data streams need not
(the two eyes' pupil data interleave), so :class:`TimeIndex` sorts once when it has to and answers time windows by
bisection.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .checks import check_finite
from .problems import DecodeError

__all__ = [
    "timestamps_file_name",
    "load_timestamps",
    "save_timestamps",
    "check_time_window",
    "TimeIndex",
]


def timestamps_file_name(name: str) -> str:
    """``"world"`` → ``"world_timestamps.npy"``."""
    return f"{name}_timestamps.npy"


def load_timestamps(path) -> np.ndarray:
    """Read a timestamps file lazily.

    Returns
    -------
    (N,) float64, read-only
        Pupil time in seconds, memory-mapped when the file already holds float64.

    Raises
    ------
    FileNotFoundError
        When ``path`` does not exist.
    DecodeError
        When the file is not a 1-D numeric ``.npy`` array.
    """
    path = Path(path)
    try:
        timestamps = np.load(path, mmap_mode="r", allow_pickle=False)
    except FileNotFoundError:
        raise
    except (ValueError, OSError, EOFError) as exc:
        raise DecodeError(f"{path.name} is not a readable .npy file: {exc}") from exc
    if timestamps.ndim != 1:
        raise DecodeError(f"{path.name} must hold a 1-D array, got shape {timestamps.shape}")
    if timestamps.dtype != np.float64:
        if timestamps.dtype.kind not in "fiu":
            raise DecodeError(f"{path.name} must hold numbers, got dtype {timestamps.dtype}")
        timestamps = np.array(timestamps, dtype=np.float64)
        timestamps.setflags(write=False)
    return timestamps


def save_timestamps(path, t_pupil_s) -> None:
    """Write ``t_pupil_s`` (N,) float seconds as ``path`` (float64 ``.npy``, as Pupil does)."""
    timestamps = np.asarray(t_pupil_s, dtype=np.float64).reshape(-1)
    np.save(Path(path), timestamps, allow_pickle=False)


def check_time_window(t0_s, t1_s) -> tuple[float, float]:
    """Return ``(t0_s, t1_s)`` as floats; raise ``ValueError`` unless finite with ``t0_s <= t1_s``."""
    t0 = check_finite(t0_s, name="t0_s")
    t1 = check_finite(t1_s, name="t1_s")
    if t1 < t0:
        raise ValueError(f"time window ends before it starts: t0_s={t0}, t1_s={t1}")
    return t0, t1


class TimeIndex:
    """Time windows and nearest-time look-ups over one timestamps array.

    Parameters
    ----------
    timestamps : (N,) float64
        Pupil time in seconds, index-aligned with a stream; need not be sorted. Non-finite entries are never
        returned by :meth:`indices_between`.
    """

    def __init__(self, timestamps):
        timestamps = np.asarray(timestamps, dtype=np.float64)
        if timestamps.ndim != 1:
            raise ValueError(f"timestamps must be 1-D, got shape {timestamps.shape}")
        self._timestamps = timestamps
        if timestamps.size < 2 or bool(np.all(timestamps[1:] >= timestamps[:-1])):
            self._order = None
            self._sorted = timestamps
        else:
            # Stable, so equal stamps keep their recorded order; NaN sorts last and is never inside a window.
            self._order = np.argsort(timestamps, kind="stable")
            self._sorted = timestamps[self._order]

    def __len__(self) -> int:
        return len(self._timestamps)

    @property
    def is_sorted(self) -> bool:
        """True when the stream is already in time order."""
        return self._order is None

    def indices_between(self, t0_s, t1_s) -> np.ndarray:
        """Indices (int64, in time order) of the entries with ``t0_s <= t < t1_s``."""
        t0, t1 = check_time_window(t0_s, t1_s)
        start = int(np.searchsorted(self._sorted, t0, side="left"))
        stop = int(np.searchsorted(self._sorted, t1, side="left"))
        if self._order is None:
            return np.arange(start, stop, dtype=np.int64)
        return self._order[start:stop].astype(np.int64)

    def nearest(self, t_pupil_s) -> int:
        """Index of the entry closest in time to ``t_pupil_s`` (the earlier one on a tie); -1 when empty."""
        t = check_finite(t_pupil_s)
        n_not_nan = int(np.searchsorted(self._sorted, np.inf, side="right"))
        if n_not_nan == 0:
            return -1
        right = min(int(np.searchsorted(self._sorted[:n_not_nan], t, side="left")), n_not_nan - 1)
        left = max(right - 1, 0)
        best = left if abs(self._sorted[left] - t) <= abs(self._sorted[right] - t) else right
        return int(best if self._order is None else self._order[best])
