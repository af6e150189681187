"""``<name>.pldata`` + ``<name>_timestamps.npy``: Pupil Capture 3.x data streams, read lazily and written exactly.

Byte format (Pupil's ``file_methods.PLData_Writer``): the file is a plain concatenation of records, each an
independent msgpack 2-element array ``[topic, payload]`` packed with ``use_bin_type=True``, where ``topic`` is a str
and ``payload`` is bin holding ``msgpack.packb(datum, use_bin_type=True)``. There is no header, no index and no
footer. On close the writer saves ``<name>_timestamps.npy`` (float64) from each datum's ``"timestamp"``, in record
order.

The reader maps the file, walks the record headers once (a few bytes per record; payloads are not touched) and
decodes a datum only when it is asked for. A file cut short keeps every complete record and reports where it broke.
"""

from __future__ import annotations

import mmap
import struct
from collections.abc import Iterable, Iterator, Sequence
from pathlib import Path

import msgpack
import numpy as np

from .checks import check_finite, check_stream_name
from .problems import Damage, DecodeError, raise_if_damaged
from .timestamps import TimeIndex, load_timestamps, save_timestamps, timestamps_file_name

__all__ = [
    "PLDATA_SUFFIX",
    "NOTIFY_STREAM",
    "SERIALIZED_DICT_EXT_CODE",
    "DatumError",
    "pldata_file_name",
    "pack_record",
    "PldataWriter",
    "PldataReader",
]

PLDATA_SUFFIX = ".pldata"
#: Pupil's notification stream; Player needs ``notify.pldata`` to open a recording.
NOTIFY_STREAM = "notify"
#: msgpack ext type code of Pupil's ``Serialized_Dict`` nested inside a datum (Player writes these in offline data).
SERIALIZED_DICT_EXT_CODE = 13


class DatumError(ValueError):
    """A datum cannot be recorded: no topic, no finite timestamp, or a value msgpack (and so Pupil) cannot pack."""


def pldata_file_name(name: str) -> str:
    """``"gaze"`` → ``"gaze.pldata"``."""
    return f"{name}{PLDATA_SUFFIX}"


# --- writing ------------------------------------------------------------------------------------------------------

_PACKABLE_SCALARS = (str, bytes, bytearray, bool, int, float, type(None))


def _unpackable_value(value, path: str) -> tuple[str, str] | None:
    """(key path, what it is) of the first value Pupil could not record, or None."""
    # numpy first: np.float64 subclasses float and would slip through, but float32/int64/arrays make Pupil's
    # msgpack fail, so every numpy value is refused alike.
    if isinstance(value, (np.ndarray, np.generic)):
        return path, f"a numpy {type(value).__name__} (convert with float(), int() or .tolist())"
    if isinstance(value, dict):
        for key, item in value.items():
            if isinstance(key, np.generic) or not isinstance(key, (str, int, bytes)):
                return f"{path}[{key!r}]", f"a dict key of type {type(key).__name__}"
            found = _unpackable_value(item, f"{path}[{key!r}]")
            if found:
                return found
        return None
    if isinstance(value, (list, tuple)):
        for i, item in enumerate(value):
            found = _unpackable_value(item, f"{path}[{i}]")
            if found:
                return found
        return None
    if isinstance(value, _PACKABLE_SCALARS):
        return None
    return path, f"a {type(value).__module__}.{type(value).__name__}"


def pack_record(datum) -> tuple[float, bytes]:
    """Validate ``datum`` and return ``(timestamp_s, record_bytes)`` exactly as Pupil writes them.

    Raises
    ------
    DatumError
        ``datum`` is not a dict, has no str ``"topic"``, no finite numeric ``"timestamp"``, or holds a value msgpack
        cannot pack (numpy scalars and arrays included); the message names the key.
    """
    if not isinstance(datum, dict):
        raise DatumError(f"a datum must be a dict, got {type(datum).__name__}")
    if not isinstance(datum.get("topic"), str):
        raise DatumError(f"datum['topic'] must be a str, got {datum.get('topic', '<missing>')!r}")
    if "timestamp" not in datum:
        raise DatumError(f"datum with topic {datum['topic']!r} has no 'timestamp'")
    if isinstance(datum["timestamp"], np.generic):
        raise DatumError(f"datum['timestamp'] is a numpy {type(datum['timestamp']).__name__}; use float()")
    try:
        timestamp = check_finite(datum["timestamp"], name="datum['timestamp']")
    except ValueError as exc:
        raise DatumError(str(exc)) from None
    found = _unpackable_value(datum, "datum")
    if found:
        raise DatumError(f"{found[0]} is {found[1]}; Pupil's msgpack cannot record it")
    try:
        payload = msgpack.packb(datum, use_bin_type=True)
    except (TypeError, ValueError, OverflowError) as exc:
        raise DatumError(f"datum with topic {datum['topic']!r} cannot be packed: {exc}") from None
    return timestamp, msgpack.packb((datum["topic"], payload), use_bin_type=True)


class PldataWriter:
    """Write ``<rec_dir>/<name>.pldata`` record by record; ``close()`` writes ``<name>_timestamps.npy``.

    The files must not exist yet (a recording is never overwritten). Use as a context manager.
    """

    def __init__(self, rec_dir, name: str):
        self.name = check_stream_name(name)
        self.rec_dir = Path(rec_dir)
        self.path = self.rec_dir / pldata_file_name(name)
        self.timestamps_path = self.rec_dir / timestamps_file_name(name)
        if self.timestamps_path.exists():
            raise FileExistsError(f"{self.timestamps_path} already exists")
        self._file = open(self.path, "xb")
        self._timestamps: list[float] = []

    def __len__(self) -> int:
        return len(self._timestamps)

    @property
    def closed(self) -> bool:
        return self._file is None

    @property
    def last_timestamp_s(self) -> float | None:
        """Pupil time of the latest datum appended (by time, not order), or None before the first."""
        return max(self._timestamps) if self._timestamps else None

    def append(self, datum: dict) -> None:
        """Append one datum (a dict with ``"topic"`` and ``"timestamp"``); invalid datums raise :class:`DatumError`."""
        if self._file is None:
            raise ValueError(f"{self.path.name} writer is closed")
        timestamp, record = pack_record(datum)
        self._file.write(record)
        self._timestamps.append(timestamp)

    def extend(self, data: Iterable[dict]) -> None:
        for datum in data:
            self.append(datum)

    def close(self) -> None:
        """Flush the data and write the timestamps file. Idempotent."""
        if self._file is None:
            return
        self._file.close()
        self._file = None
        save_timestamps(self.timestamps_path, self._timestamps)

    def __enter__(self) -> "PldataWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# --- reading ------------------------------------------------------------------------------------------------------

_STR_HEADERS = {0xD9: 1, 0xDA: 2, 0xDB: 4}    # str8 / str16 / str32: bytes of the length field
_BIN_HEADERS = {0xC4: 1, 0xC5: 2, 0xC6: 4}    # bin8 / bin16 / bin32
_LENGTH_FORMATS = {1: ">B", 2: ">H", 4: ">I"}


class _Truncated(Exception):
    pass


def _read_length(buf, pos: int, size: int) -> int:
    if pos + size > len(buf):
        raise _Truncated
    return struct.unpack_from(_LENGTH_FORMATS[size], buf, pos)[0]


def _scan_records(buf, file_name: str):
    """Walk the record headers. Returns (payload starts, payload ends, topics, damage or None)."""
    starts: list[int] = []
    ends: list[int] = []
    topics: list[str] = []
    topic_cache: dict[bytes, str] = {}
    pos, size = 0, len(buf)
    while pos < size:
        record_start = pos
        try:
            if buf[pos] != 0x92:
                return starts, ends, topics, Damage(
                    file_name, f"expected a 2-element msgpack array (0x92), found byte 0x{buf[pos]:02x}; "
                               f"kept the {len(starts)} records before it", record_start, len(starts))
            pos += 1
            if pos >= size:
                raise _Truncated
            marker = buf[pos]
            if 0xA0 <= marker <= 0xBF:
                topic_len, pos = marker & 0x1F, pos + 1
            elif marker in _STR_HEADERS:
                topic_len = _read_length(buf, pos + 1, _STR_HEADERS[marker])
                pos += 1 + _STR_HEADERS[marker]
            else:
                return starts, ends, topics, Damage(
                    file_name, f"topic is not a msgpack str (byte 0x{marker:02x}); "
                               f"kept the {len(starts)} records before it", record_start, len(starts))
            if pos + topic_len > size:
                raise _Truncated
            raw_topic = bytes(buf[pos:pos + topic_len])
            pos += topic_len
            if pos >= size:
                raise _Truncated
            marker = buf[pos]
            if marker not in _BIN_HEADERS:
                return starts, ends, topics, Damage(
                    file_name, f"payload is not msgpack bin (byte 0x{marker:02x}); "
                               f"kept the {len(starts)} records before it", record_start, len(starts))
            payload_len = _read_length(buf, pos + 1, _BIN_HEADERS[marker])
            pos += 1 + _BIN_HEADERS[marker]
            if pos + payload_len > size:
                raise _Truncated
        except _Truncated:
            return starts, ends, topics, Damage(
                file_name, f"file ends inside a record ({size - record_start} of its bytes present); "
                           f"kept the {len(starts)} complete records before it", record_start, len(starts))
        topic = topic_cache.get(raw_topic)
        if topic is None:
            try:
                topic = topic_cache[raw_topic] = raw_topic.decode("utf-8")
            except UnicodeDecodeError:
                return starts, ends, topics, Damage(
                    file_name, f"topic is not UTF-8; kept the {len(starts)} records before it",
                    record_start, len(starts))
        starts.append(pos)
        ends.append(pos + payload_len)
        topics.append(topic)
        pos += payload_len
    return starts, ends, topics, None


def _ext_hook(code: int, data: bytes):
    if code == SERIALIZED_DICT_EXT_CODE:
        return msgpack.unpackb(data, raw=False, strict_map_key=False, ext_hook=_ext_hook)
    return msgpack.ExtType(code, data)


class PldataReader(Sequence):
    """Lazy, read-only view of one ``.pldata`` stream and its timestamps.

    Parameters
    ----------
    rec_dir : path
        The recording folder.
    name : str
        Stream name: ``"gaze"`` reads ``gaze.pldata`` and ``gaze_timestamps.npy``.

    Indexing gives the decoded datum (a ``dict``; arrays come back as lists) of record *i* in file order.
    ``timestamps[i]`` is its Pupil time in seconds. Damage never raises here: ``damage`` lists it (cut-off
    records, a missing or disagreeing timestamps file, in which case the timestamps are taken from the data, and
    NaN or infinite timestamps in it, each then taken from its datum).

    Raises
    ------
    FileNotFoundError
        When ``<name>.pldata`` does not exist.
    """

    def __init__(self, rec_dir, name: str):
        self.name = check_stream_name(name)
        self.rec_dir = Path(rec_dir)
        self.path = self.rec_dir / pldata_file_name(name)
        self.timestamps_path = self.rec_dir / timestamps_file_name(name)
        self._file = open(self.path, "rb")
        try:
            size = self.path.stat().st_size
            self._buf = mmap.mmap(self._file.fileno(), 0, access=mmap.ACCESS_READ) if size else b""
            starts, ends, topics, damage = _scan_records(self._buf, self.path.name)
        except BaseException:
            self._file.close()
            raise
        self._starts = np.asarray(starts, dtype=np.int64)
        self._ends = np.asarray(ends, dtype=np.int64)
        self.topics: tuple[str, ...] = tuple(topics)
        damages = [damage] if damage else []
        self.timestamps = self._load_timestamps(damages)
        self.damage: tuple[Damage, ...] = tuple(damages)
        self._time_index: TimeIndex | None = None

    def _load_timestamps(self, damages: list[Damage]) -> np.ndarray:
        n = len(self._starts)
        ts_name = self.timestamps_path.name
        try:
            timestamps = load_timestamps(self.timestamps_path)
        except FileNotFoundError:
            damages.append(Damage(ts_name, f"missing; timestamps were taken from the {n} datums of {self.path.name}"))
        except DecodeError as exc:
            damages.append(Damage(ts_name, f"{exc}; timestamps were taken from the datums of {self.path.name}"))
        else:
            if len(timestamps) == n:
                return self._finite(timestamps, damages)
            damages.append(Damage(
                ts_name, f"has {len(timestamps)} timestamps but {self.path.name} has {n} complete records; "
                         f"timestamps were taken from the datums"))
        return self._timestamps_from_data(damages)

    def _finite(self, timestamps: np.ndarray, damages: list[Damage]) -> np.ndarray:
        """``timestamps`` with each non-finite one (NaN or inf in the file) replaced by its datum's own."""
        bad = np.flatnonzero(~np.isfinite(timestamps))
        if not bad.size:
            return timestamps
        damages.append(Damage(self.timestamps_path.name, f"{bad.size} of its {len(timestamps)} timestamps are not "
                                                         f"finite; those were taken from the datums",
                              record_index=int(bad[0])))
        return self._timestamps_from_data(damages, np.array(timestamps), bad)

    def _timestamps_from_data(self, damages: list[Damage], timestamps: np.ndarray | None = None,
                              indices=None) -> np.ndarray:
        """``timestamps`` (all NaN by default) with those at ``indices`` (all by default) read from the datums."""
        if timestamps is None:
            timestamps = np.full(len(self._starts), np.nan)
        bad = []
        for i in range(len(timestamps)) if indices is None else map(int, indices):
            try:
                timestamps[i] = check_finite(self[i].get("timestamp"))
            except (ValueError, DecodeError):
                timestamps[i] = np.nan
                bad.append(i)
        if bad:
            damages.append(Damage(self.path.name, f"{len(bad)} datums have no usable 'timestamp'; they are never "
                                                  f"in a time window", record_index=bad[0]))
        timestamps.setflags(write=False)
        return timestamps

    # --- sequence ---------------------------------------------------------------------------------------------

    def __len__(self) -> int:
        return len(self._starts)

    def __getitem__(self, index):
        if isinstance(index, slice):
            return [self[i] for i in range(*index.indices(len(self)))]
        if isinstance(index, bool) or not isinstance(index, (int, np.integer)):
            raise TypeError(f"record index must be an int, got {type(index).__name__}")
        n = len(self)
        i = int(index) + n if index < 0 else int(index)
        if not 0 <= i < n:
            raise IndexError(f"record {index} out of range: {self.path.name} has {n} records")
        return self._decode(i)

    def __iter__(self) -> Iterator[dict]:
        for i in range(len(self)):
            yield self._decode(i)

    def _decode(self, i: int) -> dict:
        start, end = int(self._starts[i]), int(self._ends[i])
        if self._buf is None:
            raise ValueError(f"{self.path.name} reader is closed")
        try:
            datum = msgpack.unpackb(self._buf[start:end], raw=False, strict_map_key=False, ext_hook=_ext_hook)
        except (ValueError, msgpack.UnpackException) as exc:
            raise DecodeError(f"{self.path.name} record {i} (payload at byte {start}) is not msgpack: {exc}") from None
        if not isinstance(datum, dict):
            raise DecodeError(f"{self.path.name} record {i} (payload at byte {start}) holds a "
                              f"{type(datum).__name__}, not a datum dict")
        return datum

    # --- time -------------------------------------------------------------------------------------------------

    @property
    def unique_topics(self) -> tuple[str, ...]:
        """The distinct topics in the stream, sorted."""
        return tuple(sorted(set(self.topics)))

    @property
    def time_index(self) -> TimeIndex:
        if self._time_index is None:
            self._time_index = TimeIndex(self.timestamps)
        return self._time_index

    def indices_between(self, t0_s: float, t1_s: float, *, topic_prefix: str | None = None) -> np.ndarray:
        """Record indices (int64, in time order) with ``t0_s <= timestamp < t1_s``, optionally by topic prefix."""
        indices = self.time_index.indices_between(t0_s, t1_s)
        if topic_prefix is not None:
            indices = indices[[self.topics[i].startswith(topic_prefix) for i in indices]].astype(np.int64)
        return indices

    def between(self, t0_s: float, t1_s: float, *, topic_prefix: str | None = None) -> Iterator[dict]:
        """Decoded datums with ``t0_s <= timestamp < t1_s`` in time order (topics matched by prefix, as ZMQ does)."""
        for i in self.indices_between(t0_s, t1_s, topic_prefix=topic_prefix):
            yield self._decode(int(i))

    # --- lifetime ---------------------------------------------------------------------------------------------

    def raise_if_damaged(self) -> None:
        """Raise :class:`DamagedRecordingError` when ``damage`` is not empty."""
        raise_if_damaged(self.damage)

    def close(self) -> None:
        if isinstance(self._buf, mmap.mmap):
            self._buf.close()
        self._buf = None
        self._file.close()

    def __enter__(self) -> "PldataReader":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"PldataReader({str(self.path)!r}, records={len(self)}, damage={len(self.damage)})"

