"""``.pldata`` streams: fixtures packed by hand with plain msgpack, as Pupil Capture's PLData_Writer packs them."""

from __future__ import annotations

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pupil_plugin.recording.pldata import DatumError, PldataReader, PldataWriter
from pupil_plugin.recording.problems import DamagedRecordingError, DecodeError


def pupil_record(datum: dict) -> bytes:
    """One record exactly as Pupil's file_methods.PLData_Writer.append writes it."""
    payload = msgpack.packb(datum, use_bin_type=True)
    return msgpack.packb((datum["topic"], payload), use_bin_type=True)


def write_pupil_stream(rec_dir, name, data, *, timestamps=True):
    records = [pupil_record(d) for d in data]
    (rec_dir / f"{name}.pldata").write_bytes(b"".join(records))
    if timestamps:
        np.save(rec_dir / f"{name}_timestamps.npy", np.array([d["timestamp"] for d in data], dtype=np.float64))
    return records


def gaze(t, eye=0, **extra):
    return {"topic": f"gaze.3d.{eye}.", "timestamp": t, "confidence": 0.95, "norm_pos": [0.5, 0.25],
            "gaze_normal_3d": [0.0, 0.1, 0.99], **extra}


# --- reading what Pupil writes ------------------------------------------------------------------------------------

def test_reads_hand_packed_stream(tmp_path):
    data = [gaze(10.0 + i / 120, eye=i % 2) for i in range(20)]
    write_pupil_stream(tmp_path, "gaze", data)
    with PldataReader(tmp_path, "gaze") as reader:
        assert len(reader) == 20
        assert reader.damage == ()
        assert reader.topics == tuple(d["topic"] for d in data)
        assert reader.unique_topics == ("gaze.3d.0.", "gaze.3d.1.")
        assert reader[0] == data[0] and reader[-1] == data[-1]
        assert list(reader) == data
        assert reader[2:5] == data[2:5]
        np.testing.assert_array_equal(reader.timestamps, [d["timestamp"] for d in data])
        assert reader.timestamps.dtype == np.float64


def test_every_msgpack_length_form_of_topic_and_payload(tmp_path):
    data = [
        {"topic": "t", "timestamp": 1.0},                                    # fixstr, bin8
        {"topic": "x" * 40, "timestamp": 2.0, "blob": b"\x00" * 300},       # str8, bin16
        {"topic": "ü" * 200, "timestamp": 3.0, "blob": b"\x01" * 70_000},   # str16, bin32
    ]
    records = write_pupil_stream(tmp_path, "mixed", data)
    assert [r[1] for r in records] == [0xA1, 0xD9, 0xDA]
    with PldataReader(tmp_path, "mixed") as reader:
        assert list(reader) == data
        assert reader.topics == tuple(d["topic"] for d in data)


def test_nested_serialized_dict_is_decoded(tmp_path):
    """Player's offline data nests Serialized_Dict as msgpack ext type 13 (file_methods.Serialized_Dict)."""
    inner = msgpack.packb({"topic": "pupil.0.3d", "timestamp": 1.0, "confidence": 0.8}, use_bin_type=True)
    datum = {"topic": "gaze.3d.0.", "timestamp": 1.0, "base_data": [msgpack.ExtType(13, inner)]}
    (tmp_path / "gaze.pldata").write_bytes(
        msgpack.packb(("gaze.3d.0.", msgpack.packb(datum, use_bin_type=True)), use_bin_type=True))
    np.save(tmp_path / "gaze_timestamps.npy", np.array([1.0]))
    with PldataReader(tmp_path, "gaze") as reader:
        assert reader[0]["base_data"] == [{"topic": "pupil.0.3d", "timestamp": 1.0, "confidence": 0.8}]


def test_empty_stream(tmp_path):
    (tmp_path / "notify.pldata").write_bytes(b"")
    np.save(tmp_path / "notify_timestamps.npy", np.array([], dtype=np.float64))
    with PldataReader(tmp_path, "notify") as reader:
        assert len(reader) == 0 and reader.damage == () and list(reader.between(0, 1e9)) == []


def test_missing_file_raises(tmp_path):
    with pytest.raises(FileNotFoundError):
        PldataReader(tmp_path, "gaze")


def test_index_type_and_range(tmp_path):
    write_pupil_stream(tmp_path, "gaze", [gaze(1.0)])
    with PldataReader(tmp_path, "gaze") as reader:
        assert reader[-1] == gaze(1.0)
        for bad in (1, -2):
            with pytest.raises(IndexError):
                reader[bad]
        for bad in ("0", 0.0, True):
            with pytest.raises(TypeError):
                reader[bad]


# --- damage -------------------------------------------------------------------------------------------------------

def test_truncated_inside_a_record_keeps_complete_records(tmp_path):
    data = [gaze(1.0 + i) for i in range(5)]
    records = write_pupil_stream(tmp_path, "gaze", data)
    blob = b"".join(records)
    cut = len(b"".join(records[:3])) + 7      # 7 bytes into record 3
    (tmp_path / "gaze.pldata").write_bytes(blob[:cut])
    with PldataReader(tmp_path, "gaze") as reader:
        assert len(reader) == 3
        assert list(reader) == data[:3]
        breaks = [d for d in reader.damage if d.file == "gaze.pldata"]
        assert len(breaks) == 1
        assert breaks[0].record_index == 3
        assert breaks[0].byte_offset == len(b"".join(records[:3]))
        # the timestamps file (5) now disagrees with the data (3): reported, times come from the datums
        mismatch = [d for d in reader.damage if d.file == "gaze_timestamps.npy"]
        assert len(mismatch) == 1 and "5" in mismatch[0].reason and "3" in mismatch[0].reason
        assert "gaze.pldata" in mismatch[0].reason
        np.testing.assert_array_equal(reader.timestamps, [1.0, 2.0, 3.0])
        with pytest.raises(DamagedRecordingError, match="gaze.pldata"):
            reader.raise_if_damaged()


@settings(max_examples=40, deadline=None)
@given(st.data())
def test_any_cut_keeps_exactly_the_complete_records(tmp_path_factory, data):
    rec_dir = tmp_path_factory.mktemp("cut")
    datums = [gaze(float(i), blob=b"\x07" * (i * 37)) for i in range(6)]
    records = write_pupil_stream(rec_dir, "gaze", datums, timestamps=False)
    blob = b"".join(records)
    cut = data.draw(st.integers(0, len(blob)))
    (rec_dir / "gaze.pldata").write_bytes(blob[:cut])
    ends = np.cumsum([len(r) for r in records])
    complete = int(np.sum(ends <= cut))
    with PldataReader(rec_dir, "gaze") as reader:
        assert len(reader) == complete
        assert list(reader) == datums[:complete]
        breaks = [d for d in reader.damage if d.file == "gaze.pldata"]
        at_boundary = cut == 0 or cut in ends
        assert (breaks == []) == at_boundary
        if breaks:
            assert breaks[0].record_index == complete
            assert breaks[0].byte_offset == (ends[complete - 1] if complete else 0)


def test_garbage_between_records_stops_with_a_report(tmp_path):
    records = write_pupil_stream(tmp_path, "gaze", [gaze(1.0), gaze(2.0)], timestamps=False)
    (tmp_path / "gaze.pldata").write_bytes(records[0] + b"\x00\x00\x00" + records[1])
    with PldataReader(tmp_path, "gaze") as reader:
        assert len(reader) == 1
        damage = [d for d in reader.damage if d.file == "gaze.pldata"][0]
        assert damage.byte_offset == len(records[0]) and damage.record_index == 1
        assert "0x00" in damage.reason


def test_non_msgpack_payload_fails_only_when_read(tmp_path):
    good = pupil_record(gaze(1.0))
    bad = msgpack.packb(("gaze.3d.0.", b"\xc1\xc1\xc1"), use_bin_type=True)   # 0xc1 is never valid msgpack
    (tmp_path / "gaze.pldata").write_bytes(good + bad)
    np.save(tmp_path / "gaze_timestamps.npy", np.array([1.0, 2.0]))
    with PldataReader(tmp_path, "gaze") as reader:
        assert len(reader) == 2 and reader.damage == ()
        assert reader[0] == gaze(1.0)
        with pytest.raises(DecodeError, match="record 1"):
            reader[1]


def test_longer_timestamps_file_is_reported_with_both_names_and_counts(tmp_path):
    write_pupil_stream(tmp_path, "pupil", [gaze(1.0), gaze(2.0)])
    np.save(tmp_path / "pupil_timestamps.npy", np.array([1.0, 2.0, 3.0, 4.0]))
    with PldataReader(tmp_path, "pupil") as reader:
        (damage,) = reader.damage
        assert damage.file == "pupil_timestamps.npy"
        assert "4 timestamps" in damage.reason and "pupil.pldata has 2" in damage.reason
        np.testing.assert_array_equal(reader.timestamps, [1.0, 2.0])


def test_missing_timestamps_file_falls_back_to_the_datums(tmp_path):
    write_pupil_stream(tmp_path, "gaze", [gaze(5.0), gaze(4.0)], timestamps=False)
    with PldataReader(tmp_path, "gaze") as reader:
        (damage,) = reader.damage
        assert damage.file == "gaze_timestamps.npy" and "missing" in damage.reason
        np.testing.assert_array_equal(reader.timestamps, [5.0, 4.0])


def test_unreadable_timestamps_file(tmp_path):
    write_pupil_stream(tmp_path, "gaze", [gaze(5.0)], timestamps=False)
    (tmp_path / "gaze_timestamps.npy").write_bytes(b"not numpy")
    with PldataReader(tmp_path, "gaze") as reader:
        assert reader.damage[0].file == "gaze_timestamps.npy"
        np.testing.assert_array_equal(reader.timestamps, [5.0])


def test_non_finite_timestamps_are_reported_with_file_and_count_and_taken_from_the_datums(tmp_path):
    write_pupil_stream(tmp_path, "gaze", [gaze(1.0 + i) for i in range(5)])
    np.save(tmp_path / "gaze_timestamps.npy", np.array([1.0, np.nan, 3.0, np.inf, -np.inf]))
    with PldataReader(tmp_path, "gaze") as reader:
        (damage,) = reader.damage
        assert damage.file == "gaze_timestamps.npy" and damage.record_index == 1
        assert "3 of its 5 timestamps are not finite" in damage.reason
        np.testing.assert_array_equal(reader.timestamps, [1.0, 2.0, 3.0, 4.0, 5.0])
        assert list(reader.indices_between(0.0, 10.0)) == [0, 1, 2, 3, 4]  # nothing lost


def test_a_non_finite_timestamp_whose_datum_has_none_either_is_never_in_a_window(tmp_path):
    data = [gaze(1.0), gaze(2.0), {"topic": "gaze.3d.0.", "timestamp": "soon"}]
    (tmp_path / "gaze.pldata").write_bytes(b"".join(pupil_record(d) for d in data))
    np.save(tmp_path / "gaze_timestamps.npy", np.array([1.0, np.nan, np.nan]))
    with PldataReader(tmp_path, "gaze") as reader:
        assert {d.file for d in reader.damage} == {"gaze_timestamps.npy", "gaze.pldata"}
        assert any(d.file == "gaze.pldata" and d.record_index == 2 for d in reader.damage)
        np.testing.assert_array_equal(reader.timestamps, [1.0, 2.0, np.nan])
        assert list(reader.indices_between(-1e9, 1e9)) == [0, 1]


def test_datum_without_timestamp_is_reported_and_never_in_a_window(tmp_path):
    records = [pupil_record(gaze(1.0)), msgpack.packb(("x", msgpack.packb({"topic": "x"}, use_bin_type=True)),
                                                      use_bin_type=True)]
    (tmp_path / "odd.pldata").write_bytes(b"".join(records))
    with PldataReader(tmp_path, "odd") as reader:
        assert any(d.record_index == 1 and "timestamp" in d.reason for d in reader.damage)
        assert list(reader.indices_between(-1e9, 1e9)) == [0]


# --- time windows -------------------------------------------------------------------------------------------------

def test_between_is_half_open_in_time_order_and_filters_topics(tmp_path):
    # two eyes interleave slightly out of order, as Capture records pupil data
    stamps = [1.00, 1.02, 1.01, 1.03, 1.05, 1.04, 1.06]
    data = [{"topic": f"pupil.{i % 2}.2d", "timestamp": t, "i": i} for i, t in enumerate(stamps)]
    write_pupil_stream(tmp_path, "pupil", data)
    with PldataReader(tmp_path, "pupil") as reader:
        assert [d["timestamp"] for d in reader.between(1.01, 1.05)] == [1.01, 1.02, 1.03, 1.04]
        assert [d["i"] for d in reader.between(1.0, 2.0, topic_prefix="pupil.1")] == [1, 3, 5]
        assert list(reader.between(1.06, 1.06)) == []
        assert list(reader.between(1.06, 1.0600001)) == [data[6]]
        assert list(reader.between(2.0, 3.0)) == []


@pytest.mark.parametrize("window", [(2.0, 1.0), (float("nan"), 1.0), (0.0, float("inf")), ("0", 1.0)])
def test_bad_time_window_raises(tmp_path, window):
    write_pupil_stream(tmp_path, "gaze", [gaze(1.0)])
    with PldataReader(tmp_path, "gaze") as reader, pytest.raises(ValueError):
        list(reader.between(*window))


def test_between_agrees_with_a_brute_force_filter(tmp_path):
    rng = np.random.default_rng(3)
    stamps = np.round(rng.uniform(0, 10, 300), 3)
    write_pupil_stream(tmp_path, "gaze", [gaze(float(t), i=i) for i, t in enumerate(stamps)])
    with PldataReader(tmp_path, "gaze") as reader:
        for t0, t1 in rng.uniform(-1, 11, (20, 2)):
            t0, t1 = sorted((t0, t1))
            got = [d["i"] for d in reader.between(t0, t1)]
            expected = sorted(np.flatnonzero((stamps >= t0) & (stamps < t1)), key=lambda i: (stamps[i], i))
            assert got == list(expected)


# --- writing ------------------------------------------------------------------------------------------------------

def test_writer_bytes_are_pupils_bytes(tmp_path):
    data = [gaze(1.5), {"topic": "notify.recording.started", "timestamp": 2, "record": True, "x": None}]
    with PldataWriter(tmp_path, "mine") as writer:
        writer.extend(data)
        assert len(writer) == 2
    assert (tmp_path / "mine.pldata").read_bytes() == b"".join(pupil_record(d) for d in data)
    timestamps = np.load(tmp_path / "mine_timestamps.npy")
    assert timestamps.dtype == np.float64
    np.testing.assert_array_equal(timestamps, [1.5, 2.0])
    # and Pupil's own reading loop (file_methods.load_pldata_file) gets the datums back
    with open(tmp_path / "mine.pldata", "rb") as fh:
        pairs = list(msgpack.Unpacker(fh, use_list=False, strict_map_key=False))
    assert [topic for topic, _ in pairs] == [d["topic"] for d in data]
    assert msgpack.unpackb(pairs[0][1]) == data[0]


def test_writer_never_overwrites(tmp_path):
    PldataWriter(tmp_path, "gaze").close()
    with pytest.raises(FileExistsError):
        PldataWriter(tmp_path, "gaze")


@pytest.mark.parametrize("datum, needle", [
    ({"timestamp": 1.0}, "topic"),
    ({"topic": 3, "timestamp": 1.0}, "topic"),
    ({"topic": "gaze"}, "timestamp"),
    ({"topic": "gaze", "timestamp": float("nan")}, "finite"),
    ({"topic": "gaze", "timestamp": "1.0"}, "timestamp"),
    ({"topic": "gaze", "timestamp": True}, "timestamp"),
    ({"topic": "gaze", "timestamp": np.float64(1.0)}, "numpy"),
    ({"topic": "gaze", "timestamp": 1.0, "confidence": np.float32(0.5)}, "datum['confidence']"),
    ({"topic": "gaze", "timestamp": 1.0, "norm_pos": np.zeros(2)}, "datum['norm_pos']"),
    ({"topic": "gaze", "timestamp": 1.0, "base": [{"c": np.int64(1)}]}, "datum['base'][0]['c']"),
    ({"topic": "gaze", "timestamp": 1.0, "obj": object()}, "datum['obj']"),
    ({"topic": "gaze", "timestamp": 1.0, "huge": 2 ** 70}, "cannot be packed"),
    ({"topic": "gaze", "timestamp": 1.0, (1, 2): 3}, "dict key"),
    ([1, 2], "dict"),
])
def test_writer_rejects_what_pupil_cannot_record(tmp_path, datum, needle):
    with PldataWriter(tmp_path, "gaze") as writer:
        with pytest.raises(DatumError, match=needle.replace("[", r"\[").replace("]", r"\]").replace("(", r"\(")):
            writer.append(datum)
        assert len(writer) == 0
    assert (tmp_path / "gaze.pldata").read_bytes() == b""


def test_closed_writer_refuses(tmp_path):
    writer = PldataWriter(tmp_path, "gaze")
    writer.close()
    writer.close()
    with pytest.raises(ValueError, match="closed"):
        writer.append(gaze(1.0))


@pytest.mark.parametrize("name", ["", "a/b", "..", " x", 3])
def test_bad_stream_names(tmp_path, name):
    with pytest.raises(ValueError):
        PldataWriter(tmp_path, name)
