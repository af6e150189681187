"""Argument checks shared by the recording writers (each raises ``ValueError`` naming the bad value)."""

from __future__ import annotations

import math

import numpy as np

__all__ = ["check_finite", "check_stream_name", "check_frame_size", "check_next_time"]


def check_finite(value, *, name: str = "t_pupil_s") -> float:
    """Return ``value`` as a float; raise ``ValueError`` unless it is a finite real number (not a bool)."""
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ValueError(f"{name} must be a finite number, got {type(value).__name__} {value!r}")
    result = float(value)
    if not math.isfinite(result):
        raise ValueError(f"{name} must be finite, got {result}")
    return result


def check_stream_name(name) -> str:
    """Return ``name`` unless it cannot name a file inside a recording folder."""
    if not isinstance(name, str) or not name or name.strip() != name or any(c in name for c in "/\\\0") \
            or name in (".", ".."):
        raise ValueError(f"stream name must be a plain file name stem, got {name!r}")
    return name


def check_frame_size(frame_size, *, even: bool = False) -> tuple[int, int]:
    """``(width, height)`` as positive ints (both even when ``even``)."""
    try:
        width, height = (int(v) for v in frame_size)
    except (TypeError, ValueError):
        raise ValueError(f"frame_size must be (width, height), got {frame_size!r}") from None
    if width <= 0 or height <= 0 or (even and (width % 2 or height % 2)):
        raise ValueError(f"frame_size must be positive{' and even' if even else ''}, got {width}x{height}")
    return width, height


def check_next_time(t_pupil_s, last_s: float | None, *, what: str) -> float:
    """``t_pupil_s`` as a float, finite and later than the previous frame's ``last_s``."""
    t = check_finite(t_pupil_s)
    if last_s is not None and t <= last_s:
        raise ValueError(f"{what} timestamps must increase: {t} after {last_s}")
    return t
