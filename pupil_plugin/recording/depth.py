"""The project's lossless depth recording: ``depth.pldata`` (zstd or 16-bit PNG frames) + ``depth_timestamps.npy``.

Format (see ``docs/recording.md`` for the reasons): a Pupil ``.pldata`` stream named ``depth`` — the exact framing
of :mod:`.pldata` — with one datum per depth frame::

    {"topic": "depth", "timestamp": <Pupil time, s>, "format": "zstd16", "depth_unit_m": 0.001,
     "width": <px>, "height": <px>, "zstd": <bin: one Zstandard frame of the depth units, uint16 little-endian,
     row by row>}

or, by writers without the ``zstandard`` package (and in recordings made before it), ``"format": "png16"`` with
``"png": <bin: a 16-bit greyscale PNG of the frame in depth units>``. Both decode to the same frame.

plus ``depth_timestamps.npy`` (float64, index-aligned, written on close like every Pupil stream). Pixel value
``v`` means ``v * depth_unit_m`` metres along the camera's optical axis (z, not range); ``0`` means "no depth".
Every record is an independent frame (one Zstandard frame or one PNG), so frame *i* is one seek and one decode
(random access); each record carries its own unit and size, so a file cut short still describes itself, and Pupil's
own ``load_pldata_file(rec_dir, "depth")`` reads it. Decoding a ``zstd16`` record needs ``zstandard``, a ``png16``
record cv2; this module imports cv2 in any case (PNG coding, the upsampling of coarse records).
"""

from __future__ import annotations

import functools

from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np

try:
    import zstandard
except ImportError:  # e.g. inside a Pupil bundle without it: png16 is written and read, zstd16 records say why not
    zstandard = None

from .checks import check_finite, check_frame_size, check_next_time
from .pldata import PldataReader, PldataWriter
from .problems import Damage, DecodeError, raise_if_damaged
from .timestamps import TimeIndex

__all__ = [
    "DEPTH_STREAM",
    "DEPTH_FORMAT",
    "DEPTH_FORMATS",
    "DEFAULT_DEPTH_UNIT_M",
    "MAX_DEPTH_UNITS",
    "depth_units_from_m",
    "depth_m_from_units",
    "encode_depth_png",
    "DepthWriter",
    "DepthReader",
]

DEPTH_STREAM = "depth"
#: Record formats → the key of their payload. zstd16 reads 5× faster than png16 and writes 1.6× faster, for 8–11 %
#: more bytes (zstd level 3 against PNG zlib level 1, ``benchmarks/bench_depth_format.py``).
DEPTH_FORMATS = {"zstd16": "zstd", "png16": "png"}
#: What a DepthWriter writes by default: zstd16 where the zstandard package is installed.
DEPTH_FORMAT = "zstd16" if zstandard is not None else "png16"
_ZSTD_LEVEL = 3
#: The only upsampling a record stored on a coarser grid may ask for (``cv2.INTER_NEAREST_EXACT``).
UPSAMPLING = "nearest_exact"
#: RealSense D400 default ``depth_units``: 1 mm per unit, 65.535 m at most.
DEFAULT_DEPTH_UNIT_M = 0.001
MAX_DEPTH_UNITS = np.iinfo(np.uint16).max
# zlib level 1 with the RLE strategy: measured the fastest lossless setting that keeps up at 30 FPS on one core,
# and slightly smaller than the default filter strategy on noisy depth (benchmarks/bench_depth_format.py). Where
# OpenCV lets us choose (≥ 4.10), every row takes the "up" filter instead of libpng's per-row search: encoding is
# 40 % faster and decoding 10 % faster for 1 % more bytes (measured on simulated and synthetic D435 depth).
_PNG_PARAMS = [cv2.IMWRITE_PNG_COMPRESSION, 1, cv2.IMWRITE_PNG_STRATEGY, cv2.IMWRITE_PNG_STRATEGY_RLE]
if hasattr(cv2, "IMWRITE_PNG_FILTER"):
    _PNG_PARAMS += [cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_UP]


def _check_unit(depth_unit_m) -> float:
    unit = check_finite(depth_unit_m, name="depth_unit_m")
    if not 1e-6 <= unit <= 1.0:
        raise ValueError(f"depth_unit_m must be between 1 µm and 1 m, got {unit}")
    return unit


def depth_units_from_m(depth_m, depth_unit_m: float = DEFAULT_DEPTH_UNIT_M) -> np.ndarray:
    """Quantise metric depth to uint16 units, rounding to nearest.

    Parameters
    ----------
    depth_m : (H, W) float
        Metres along the optical axis; NaN, ±inf and values ≤ 0 mean "no depth".
    depth_unit_m : float
        Metres per unit.

    Returns
    -------
    (H, W) uint16
        0 where there is no depth.

    Raises
    ------
    ValueError
        When a valid depth exceeds what uint16 can hold (``65535 * depth_unit_m``).
    """
    unit = _check_unit(depth_unit_m)
    depth = np.asarray(depth_m)
    if depth.ndim != 2:
        raise ValueError(f"depth_m must be (H, W), got shape {depth.shape}")
    # float32 in, float32 arithmetic: a 1280x720 frame converts in ~1 ms instead of ~19 ms in float64, and
    # float32 holds 65535 units with margin to round exactly.
    dtype = np.float32 if depth.dtype == np.float32 else np.float64
    depth = depth.astype(dtype, copy=False)
    valid = np.isfinite(depth) & (depth > 0)
    units = np.zeros(depth.shape, dtype=dtype)
    np.divide(depth, dtype(unit), out=units, where=valid)
    np.rint(units, out=units)
    if units.max(initial=0.0) > MAX_DEPTH_UNITS:
        raise ValueError(f"depth up to {float(depth[valid].max()):.3f} m does not fit uint16 at "
                         f"{unit} m per unit (max {MAX_DEPTH_UNITS * unit:.3f} m)")
    return units.astype(np.uint16)


def depth_m_from_units(depth_units, depth_unit_m: float = DEFAULT_DEPTH_UNIT_M) -> np.ndarray:
    """(H, W) uint16 units → (H, W) float32 metres (0 stays 0 = no depth)."""
    units = np.asarray(depth_units)
    if units.dtype != np.uint16 or units.ndim != 2:
        raise ValueError(f"depth_units must be (H, W) uint16, got {units.dtype} {units.shape}")
    return _metres_table(_check_unit(depth_unit_m)).take(units)  # take: the same values as [units], twice as fast


@functools.lru_cache(maxsize=4)
def _metres_table(depth_unit_m: float) -> np.ndarray:
    # Every uint16 value's metres, computed in float64 and rounded once to float32 (3500 units of 1 mm give
    # exactly 3.5, not the 3.5000002 of a float32 product); a lookup is several times faster than the product.
    table = (np.arange(MAX_DEPTH_UNITS + 1, dtype=np.float64) * depth_unit_m).astype(np.float32)
    table.setflags(write=False)
    return table


def encode_depth_png(depth_units) -> bytes:
    """A 16-bit greyscale PNG of (H, W) uint16 ``depth_units`` (lossless)."""
    units = np.asarray(depth_units)
    if units.dtype != np.uint16 or units.ndim != 2:
        raise ValueError(f"depth_units must be (H, W) uint16, got {units.dtype} {units.shape}")
    ok, png = cv2.imencode(".png", np.ascontiguousarray(units), _PNG_PARAMS)
    if not ok:
        raise RuntimeError("OpenCV failed to encode a 16-bit PNG")
    return png.tobytes()


class DepthWriter:
    """Write depth frames into ``<rec_dir>/depth.pldata`` (+ ``depth_timestamps.npy`` on close).

    Parameters
    ----------
    frame_size : (width, height)
        Every frame must have this size.
    depth_unit_m : float
        Metres per stored unit (RealSense: the sensor's ``get_depth_scale()``).
    depth_format : {"zstd16", "png16"}
        Record format (default :data:`DEPTH_FORMAT`).

    Raises
    ------
    ValueError
        An unknown ``depth_format``, or ``"zstd16"`` without the zstandard package.
    """

    def __init__(self, rec_dir, *, frame_size, depth_unit_m: float = DEFAULT_DEPTH_UNIT_M,
                 name: str = DEPTH_STREAM, depth_format: str = DEPTH_FORMAT):
        self.frame_size = check_frame_size(frame_size)
        self.depth_unit_m = _check_unit(depth_unit_m)
        if depth_format not in DEPTH_FORMATS:
            raise ValueError(f"depth_format must be one of {', '.join(DEPTH_FORMATS)}, got {depth_format!r}")
        if depth_format == "zstd16" and zstandard is None:
            raise ValueError("depth_format 'zstd16' needs the zstandard package (pip install zstandard)")
        self.depth_format = depth_format
        # One compression context per writer: they are not thread-safe, and a writer is written from one thread.
        self._encode = (zstandard.ZstdCompressor(level=_ZSTD_LEVEL).compress if depth_format == "zstd16"
                        else None)
        self._writer = PldataWriter(rec_dir, name)
        self.path = self._writer.path
        self._last_t: float | None = None

    def __len__(self) -> int:
        return len(self._writer)

    @property
    def closed(self) -> bool:
        return self._writer.closed

    @property
    def last_timestamp_s(self) -> float | None:
        return self._last_t

    def write_units(self, depth_units, t_pupil_s: float) -> None:
        """Append one frame given in depth units: (height, width) uint16, 0 = no depth."""
        t = check_next_time(t_pupil_s, self._last_t, what="depth")
        units = np.asarray(depth_units)
        width, height = self.frame_size
        if units.dtype != np.uint16 or units.shape != (height, width):
            raise ValueError(f"depth frame must be uint16 ({height}, {width}), got {units.dtype} {units.shape}")
        self._writer.append(self._record(t, units))
        self._last_t = t

    def write_m(self, depth_m, t_pupil_s: float) -> None:
        """Append one frame of metric depth (height, width) float; NaN / ≤ 0 = no depth."""
        self.write_units(depth_units_from_m(depth_m, self.depth_unit_m), t_pupil_s)

    def write_units_coarse(self, coarse_units, t_pupil_s: float) -> None:
        """Append one frame stored on a coarser grid whose nearest-exact upsampling *is* the frame.

        Depth aligned to a colour image has more pixels than the depth sensor measured (a D435's 848×480
        covers 1280×720 colour pixels with about 670×380 samples). When the aligned frame is exactly
        ``cv2.resize(coarse, frame_size, interpolation=cv2.INTER_NEAREST_EXACT)`` — as the simulator makes
        it — storing ``coarse`` is lossless and several times cheaper to encode. The reader upsamples.
        """
        t = check_next_time(t_pupil_s, self._last_t, what="depth")
        units = np.asarray(coarse_units)
        width, height = self.frame_size
        if units.dtype != np.uint16 or units.ndim != 2 or not (0 < units.shape[0] <= height and
                                                              0 < units.shape[1] <= width):
            raise ValueError(f"coarse depth must be uint16 (h, w) no larger than ({height}, {width}), "
                             f"got {units.dtype} {units.shape}")
        record = self._record(t, units)
        record.update(stored_size=[int(units.shape[1]), int(units.shape[0])], upsampling=UPSAMPLING)
        self._writer.append(record)
        self._last_t = t

    def _record(self, t: float, units: np.ndarray) -> dict:
        width, height = self.frame_size
        if self._encode is None:
            payload = encode_depth_png(units)
        else:
            payload = self._encode(np.ascontiguousarray(units, dtype="<u2").tobytes())
        return {"topic": DEPTH_STREAM, "timestamp": t, "format": self.depth_format,
                "depth_unit_m": self.depth_unit_m, "width": width, "height": height,
                DEPTH_FORMATS[self.depth_format]: payload}

    def write_m_coarse(self, coarse_depth_m, t_pupil_s: float) -> None:
        """:meth:`write_units_coarse` for metric depth."""
        self.write_units_coarse(depth_units_from_m(coarse_depth_m, self.depth_unit_m), t_pupil_s)

    def close(self) -> None:
        self._writer.close()

    def __enter__(self) -> "DepthWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class DepthReader:
    """Random access to a recorded depth stream.

    ``len(reader)`` frames; ``reader.depth_m(i)`` is (H, W) float32 metres (0 = no depth), ``reader.units(i)`` the
    stored uint16, ``reader.timestamps[i]`` the Pupil time. Damage (cut-off file, missing timestamps) is listed in
    ``damage``; a frame whose bytes are broken raises :class:`DecodeError` when it is read.

    Raises
    ------
    FileNotFoundError
        When ``depth.pldata`` does not exist.
    DecodeError
        When its first record is not a ``zstd16`` or ``png16`` depth frame (this is not a depth stream).
    """

    def __init__(self, rec_dir, name: str = DEPTH_STREAM):
        self._data = PldataReader(rec_dir, name)
        self.path: Path = self._data.path
        self.timestamps = self._data.timestamps
        damage = list(self._data.damage)
        self.frame_size: tuple[int, int] | None = None
        self.depth_unit_m: float | None = None
        if len(self._data):
            try:
                first = self._data[0]
                self._check_header(first, 0)
            except DecodeError:
                self._data.close()
                raise
            self.frame_size = (first["width"], first["height"])
            self.depth_unit_m = float(first["depth_unit_m"])
        if len(self.timestamps) > 1 and not np.all(np.diff(self.timestamps) > 0):
            damage.append(Damage(self._data.timestamps_path.name, "depth timestamps do not increase strictly"))
        self.damage: tuple[Damage, ...] = tuple(damage)
        self._time_index: TimeIndex | None = None
        # A decompression context is not thread-safe: a reader is read from one thread at a time (as files are).
        self._decompress = None

    def _check_header(self, datum: dict, index: int) -> None:
        def bad(reason: str) -> DecodeError:
            return DecodeError(f"{self.path.name} record {index}: {reason}")

        key = DEPTH_FORMATS.get(datum.get("format"))
        if key is None:
            raise bad(f"format is {datum.get('format')!r}, expected one of {', '.join(map(repr, DEPTH_FORMATS))}")
        if not isinstance(datum.get(key), bytes):
            raise bad(f"has no {key!r} bytes")
        size = (datum.get("width"), datum.get("height"))
        unit = datum.get("depth_unit_m")
        if not all(isinstance(v, int) and not isinstance(v, bool) and v > 0 for v in size):
            raise bad(f"width/height {size} are not positive integers")
        if isinstance(unit, bool) or not isinstance(unit, (int, float)) or not 0 < unit <= 1:
            raise bad(f"depth_unit_m {unit!r} is not a unit in metres")
        if self.frame_size is not None and (size != self.frame_size or float(unit) != self.depth_unit_m):
            raise bad(f"size {size} / unit {unit} differ from the first frame's {self.frame_size} / "
                      f"{self.depth_unit_m}")

    def __len__(self) -> int:
        return len(self._data)

    def units(self, index: int) -> np.ndarray:
        """Frame ``index`` as stored: (H, W) uint16 depth units, 0 = no depth."""
        units, coarse = self._stored(index)
        if coarse:
            return cv2.resize(units, self.frame_size, interpolation=cv2.INTER_NEAREST_EXACT)
        return units if units.flags.writeable else units.astype(np.uint16)  # a zstd frame is a view of its bytes

    def depth_m(self, index: int, *, out: np.ndarray | None = None) -> np.ndarray:
        """Frame ``index`` in metres: (H, W) float32, 0 = no depth; decoded into ``out`` (and returned) if given.

        Raises
        ------
        DecodeError
            The record is damaged.
        ValueError
            ``out`` is not a C-contiguous (H, W) float32 array of :attr:`frame_size`.
        """
        if out is not None:
            width, height = self.frame_size
            if out.dtype != np.float32 or out.shape != (height, width) or not out.flags.c_contiguous:
                raise ValueError(f"out must be a C-contiguous ({height}, {width}) float32 array, got {out.dtype} "
                                 f"{out.shape}")
        units, coarse = self._stored(index)
        if not coarse:
            return _metres_table(self.depth_unit_m).take(units, out=out)
        # Convert the few stored pixels, then upsample (the same frame, a quarter of the work).
        depth = depth_m_from_units(units, self.depth_unit_m)
        return cv2.resize(depth, self.frame_size, dst=out, interpolation=cv2.INTER_NEAREST_EXACT)

    def _stored(self, index: int) -> tuple[np.ndarray, bool]:
        """The record's PNG decoded, and whether it is a coarse grid to upsample."""
        datum = self._data[index]
        self._check_header(datum, index)
        width, height = self.frame_size
        stored = datum.get("stored_size")
        if stored is not None:
            if (datum.get("upsampling") != UPSAMPLING or not isinstance(stored, list) or len(stored) != 2
                    or not all(isinstance(v, int) and not isinstance(v, bool) and 0 < v for v in stored)
                    or stored[0] > width or stored[1] > height):
                raise DecodeError(f"{self.path.name} record {index}: bad coarse grid {stored!r} / "
                                  f"upsampling {datum.get('upsampling')!r}")
            expected = (stored[1], stored[0])
        else:
            expected = (height, width)
        if datum["format"] == "png16":
            units = cv2.imdecode(np.frombuffer(datum["png"], dtype=np.uint8), cv2.IMREAD_UNCHANGED)
            got = "undecodable bytes" if units is None else f"{units.dtype} {units.shape}"
            if units is None or units.dtype != np.uint16 or units.shape != expected:
                raise DecodeError(f"{self.path.name} record {index}: PNG holds {got}, expected uint16 {expected}")
        else:
            units = self._zstd_units(datum["zstd"], expected, index)
        return units, stored is not None

    def _zstd_units(self, payload: bytes, shape: tuple[int, int], index: int) -> np.ndarray:
        if zstandard is None:
            raise DecodeError(f"{self.path.name} record {index}: a zstd16 frame, and the zstandard package is not "
                              f"installed (pip install zstandard)")
        if self._decompress is None:
            self._decompress = zstandard.ZstdDecompressor().decompress
        size = 2 * shape[0] * shape[1]
        try:
            # The header's size is checked first: a damaged one must not make us allocate whatever it claims.
            claimed = zstandard.frame_content_size(payload)
            if claimed not in (size, -1):
                raise DecodeError(f"{self.path.name} record {index}: zstd frame of {claimed} bytes, expected {size} "
                                  f"(uint16 {shape})")
            raw = self._decompress(payload, max_output_size=size)
        except zstandard.ZstdError as exc:
            raise DecodeError(f"{self.path.name} record {index}: undecodable zstd frame ({exc})") from None
        if len(raw) != size:
            raise DecodeError(f"{self.path.name} record {index}: zstd frame holds {len(raw)} bytes, expected "
                              f"{size} (uint16 {shape})")
        return np.frombuffer(raw, dtype="<u2").reshape(shape)

    __getitem__ = depth_m

    def __iter__(self) -> Iterator[tuple[int, float, np.ndarray]]:
        for i in range(len(self)):
            yield i, float(self.timestamps[i]), self.depth_m(i)

    @property
    def time_index(self) -> TimeIndex:
        if self._time_index is None:
            self._time_index = TimeIndex(self.timestamps)
        return self._time_index

    def nearest(self, t_pupil_s: float) -> int:
        """Index of the depth frame closest in time to ``t_pupil_s`` (e.g. a world frame's); -1 when empty."""
        return self.time_index.nearest(t_pupil_s)

    def between(self, t0_s: float, t1_s: float) -> Iterator[tuple[int, float, np.ndarray]]:
        """``(index, t_pupil_s, depth_m)`` of the frames with ``t0_s <= t < t1_s``, in time order."""
        for i in self.time_index.indices_between(t0_s, t1_s):
            yield int(i), float(self.timestamps[i]), self.depth_m(int(i))

    def raise_if_damaged(self) -> None:
        raise_if_damaged(self.damage)

    def close(self) -> None:
        self._data.close()

    def __enter__(self) -> "DepthReader":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"DepthReader({str(self.path)!r}, frames={len(self)}, size={self.frame_size}, " \
               f"unit_m={self.depth_unit_m}, damage={len(self.damage)})"
