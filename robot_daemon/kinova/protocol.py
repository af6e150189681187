"""Wire format between ``KinovaArm`` and its worker process: length-prefixed msgpack frames on pipes.

A frame is a 4-byte big-endian length followed by that many bytes of msgpack. The client sends
``{"id", "op", "args"}``; the worker answers ``{"id", "ok": True, "result"}`` or ``{"id", "ok": False,
"error": {...}}``, and before each vendor call it sends ``{"id", "calling": "<function>"}`` so that a crash
or hang can be reported with the function that caused it. The worker's first frame (``id`` 0) says
whether the library loaded.
"""

from __future__ import annotations

import struct

import msgpack

from robot_daemon.arm import ArmError, ArmInitError, ArmOperationError, ArmTimeout, ArmUnavailable

__all__ = ["MAX_FRAME_BYTES", "FrameError", "encode_frame", "FrameDecoder", "error_to_wire", "error_from_wire"]

MAX_FRAME_BYTES = 1 << 20
_HEADER = struct.Struct(">I")
_ERRORS = {cls.__name__: cls for cls in (ArmUnavailable, ArmInitError, ArmOperationError, ArmTimeout)}


class FrameError(ValueError):
    """A frame that cannot be part of this protocol (oversized, not msgpack, not a map)."""


def encode_frame(message: dict) -> bytes:
    payload = msgpack.packb(message, use_bin_type=True)
    if len(payload) > MAX_FRAME_BYTES:
        raise FrameError(f"frame of {len(payload)} bytes exceeds {MAX_FRAME_BYTES}")
    return _HEADER.pack(len(payload)) + payload


class FrameDecoder:
    """Incremental decoder: ``feed(bytes)`` returns the complete messages seen so far."""

    def __init__(self):
        self._buffer = bytearray()

    def feed(self, data: bytes) -> list[dict]:
        self._buffer += data
        messages = []
        while len(self._buffer) >= _HEADER.size:
            (length,) = _HEADER.unpack_from(self._buffer)
            if length > MAX_FRAME_BYTES:
                raise FrameError(f"frame header announces {length} bytes (max {MAX_FRAME_BYTES})")
            if len(self._buffer) < _HEADER.size + length:
                break
            payload = bytes(self._buffer[_HEADER.size:_HEADER.size + length])
            del self._buffer[:_HEADER.size + length]
            try:
                message = msgpack.unpackb(payload, raw=False)
            except (ValueError, msgpack.UnpackException) as exc:
                raise FrameError(f"frame is not msgpack: {exc}") from exc
            if not isinstance(message, dict):
                raise FrameError(f"frame is a {type(message).__name__}, not a map")
            messages.append(message)
        return messages


def error_to_wire(exc: BaseException) -> dict:
    """An exception as a map; anything but an ``ArmError`` is a worker bug and travels as one."""
    if isinstance(exc, ArmError):
        kind = next((name for name, cls in _ERRORS.items() if isinstance(exc, cls)), "ArmOperationError")
        return {"type": kind, "message": str(exc), "code": exc.code, "function": exc.function}
    return {"type": "bug", "message": f"{type(exc).__name__}: {exc}", "code": None, "function": None}


def error_from_wire(error: dict, *, op: str) -> ArmError:
    """The ``ArmError`` a worker reported for ``op``; a worker bug becomes an ``ArmOperationError``."""
    cls = _ERRORS.get(error.get("type"), ArmOperationError)
    message = str(error.get("message", ""))
    if error.get("type") == "bug":
        message = f"Kinova worker failed in {op}: {message}"
    return cls(message, code=error.get("code"), function=error.get("function"))
