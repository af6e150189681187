"""The lossless depth stream: bit-exact round trips, and files packed by hand with msgpack + cv2."""

from __future__ import annotations

import cv2
import msgpack
import numpy as np
import pytest

from pupil_plugin.recording.depth import (
    DepthReader,
    DepthWriter,
    depth_m_from_units,
    depth_units_from_m,
)
from pupil_plugin.recording.problems import DecodeError

W, H = 40, 30


def random_units(rng, *, holes=0.1) -> np.ndarray:
    units = rng.integers(1, 65536, (H, W), dtype=np.uint16)
    units[rng.random((H, W)) < holes] = 0
    units[0, 0], units[0, 1], units[0, 2] = 0, 1, 65535
    return units


def hand_packed_depth(rec_dir, frames, stamps, *, unit=0.001):
    """depth.pldata as docs/recording.md specifies it, written with plain msgpack and cv2.imencode."""
    with open(rec_dir / "depth.pldata", "wb") as fh:
        for units, t in zip(frames, stamps):
            ok, png = cv2.imencode(".png", units)
            assert ok
            datum = {"topic": "depth", "timestamp": float(t), "format": "png16", "depth_unit_m": unit,
                     "width": units.shape[1], "height": units.shape[0], "png": png.tobytes()}
            fh.write(msgpack.packb(("depth", msgpack.packb(datum, use_bin_type=True)), use_bin_type=True))
    np.save(rec_dir / "depth_timestamps.npy", np.asarray(stamps, dtype=np.float64))


def test_units_round_trip_bit_exact_through_the_file(tmp_path):
    rng = np.random.default_rng(7)
    frames = [random_units(rng) for _ in range(6)]
    stamps = 100.0 + np.arange(6) / 30
    with DepthWriter(tmp_path, frame_size=(W, H)) as writer:
        for units, t in zip(frames, stamps):
            writer.write_units(units, t)
    with DepthReader(tmp_path) as reader:
        assert len(reader) == 6 and reader.damage == ()
        assert reader.frame_size == (W, H) and reader.depth_unit_m == 0.001
        np.testing.assert_array_equal(reader.timestamps, stamps)
        for i in (4, 0, 5, 2):                      # random access, any order
            got = reader.units(i)
            assert got.dtype == np.uint16
            np.testing.assert_array_equal(got, frames[i])


def test_every_uint16_value_survives_metres_and_back():
    units = np.arange(65536, dtype=np.uint32).astype(np.uint16).reshape(256, 256)
    for unit in (0.001, 0.0001, 0.00025):
        depth_m = depth_m_from_units(units, unit)
        assert depth_m.dtype == np.float32
        np.testing.assert_array_equal(depth_units_from_m(depth_m, unit), units)


def test_metric_write_quantises_to_nearest_and_marks_invalid_as_zero(tmp_path):
    depth = np.full((H, W), 0.75)
    depth[0, :5] = [np.nan, -1.0, 0.0, np.inf, 0.0004]       # no depth (0.0004 m rounds to 0 mm)
    depth[1, :3] = [0.7504, 0.7506, 3.5]
    with DepthWriter(tmp_path, frame_size=(W, H)) as writer:
        writer.write_m(depth, 1.0)
    with DepthReader(tmp_path) as reader:
        units = reader.units(0)
        assert list(units[0, :5]) == [0, 0, 0, 0, 0]
        assert list(units[1, :3]) == [750, 751, 3500]
        depth_m = reader.depth_m(0)
        assert depth_m.dtype == np.float32 and depth_m[0, 0] == 0
        assert depth_m[1, 2] == np.float32(3.5)
        np.testing.assert_array_equal(reader[0], depth_m)


def test_reads_a_hand_packed_stream_and_time_windows(tmp_path):
    rng = np.random.default_rng(1)
    frames = [random_units(rng) for _ in range(5)]
    stamps = [10.0, 10.1, 10.2, 10.3, 10.4]
    hand_packed_depth(tmp_path, frames, stamps, unit=0.0001)
    with DepthReader(tmp_path) as reader:
        assert reader.depth_unit_m == 0.0001
        np.testing.assert_array_equal(reader.units(3), frames[3])
        np.testing.assert_allclose(reader.depth_m(3), frames[3] * 0.0001, rtol=1e-6)
        assert [i for i, _, _ in reader.between(10.1, 10.3)] == [1, 2]
        assert reader.nearest(10.26) == 3 and reader.nearest(10.25 - 1e-9) == 2 and reader.nearest(-5) == 0
        assert [i for i, _, _ in reader] == [0, 1, 2, 3, 4]


def _only_datum(tmp_path) -> dict:
    with open(tmp_path / "depth.pldata", "rb") as fh:
        ((topic, payload),) = list(msgpack.Unpacker(fh, raw=False))
    assert topic == "depth"
    return msgpack.unpackb(payload, raw=False)


def test_a_png16_file_needs_only_msgpack_and_cv2(tmp_path):
    """What Pupil Player (or any tool) does without our code: unpack the pairs, decode the PNG."""
    units = random_units(np.random.default_rng(2))
    with DepthWriter(tmp_path, frame_size=(W, H), depth_unit_m=0.0005, depth_format="png16") as writer:
        writer.write_units(units, 3.25)
    datum = _only_datum(tmp_path)
    assert datum["format"] == "png16" and datum["depth_unit_m"] == 0.0005
    assert (datum["width"], datum["height"], datum["timestamp"]) == (W, H, 3.25)
    np.testing.assert_array_equal(cv2.imdecode(np.frombuffer(datum["png"], np.uint8), cv2.IMREAD_UNCHANGED), units)
    np.testing.assert_array_equal(np.load(tmp_path / "depth_timestamps.npy"), [3.25])


def test_a_zstd16_file_needs_only_msgpack_and_zstandard(tmp_path):
    """The default format, by hand: one Zstandard frame of the little-endian uint16 rows."""
    zstandard = pytest.importorskip("zstandard")
    units = random_units(np.random.default_rng(3))
    with DepthWriter(tmp_path, frame_size=(W, H), depth_unit_m=0.0005) as writer:
        assert writer.depth_format == "zstd16"
        writer.write_units(units, 3.25)
    datum = _only_datum(tmp_path)
    assert datum["format"] == "zstd16" and datum["depth_unit_m"] == 0.0005 and "png" not in datum
    assert (datum["width"], datum["height"], datum["timestamp"]) == (W, H, 3.25)
    raw = zstandard.ZstdDecompressor().decompress(datum["zstd"])
    np.testing.assert_array_equal(np.frombuffer(raw, "<u2").reshape(H, W), units)


@pytest.mark.parametrize("depth_format", ["png16", "zstd16"])
def test_both_formats_read_back_the_same_frames(tmp_path, depth_format):
    rng = np.random.default_rng(8)
    frames = [random_units(rng) for _ in range(3)]
    coarse = rng.integers(0, 4000, size=(H // 2, W // 2), dtype=np.uint16)
    with DepthWriter(tmp_path, frame_size=(W, H), depth_format=depth_format) as writer:
        for i, units in enumerate(frames):
            writer.write_units(units, float(i))
        writer.write_units_coarse(coarse, 3.0)
    with DepthReader(tmp_path) as reader:
        for i, units in enumerate(frames):
            got = reader.units(i)
            np.testing.assert_array_equal(got, units)
            got[0, 0] = 7  # the caller's array
            np.testing.assert_array_equal(reader.depth_m(i), depth_m_from_units(units))
        np.testing.assert_array_equal(reader.units(3), cv2.resize(coarse, (W, H),
                                                                  interpolation=cv2.INTER_NEAREST_EXACT))


def test_writer_refuses_an_unknown_format(tmp_path):
    with pytest.raises(ValueError, match="depth_format must be one of"):
        DepthWriter(tmp_path, frame_size=(W, H), depth_format="jpeg")


def _zstd_record(payload: bytes) -> dict:
    return {"topic": "depth", "timestamp": 1.0, "format": "zstd16", "depth_unit_m": 0.001, "width": W, "height": H,
            "zstd": payload}


@pytest.mark.parametrize("case", ["garbage", "short", "claims too much"])
def test_a_damaged_zstd_frame_is_a_decode_error(tmp_path, case):
    zstandard = pytest.importorskip("zstandard")
    good = np.zeros((H, W), "<u2").tobytes()
    payload = {"garbage": b"not a zstd frame at all",
               "short": zstandard.ZstdCompressor().compress(good[:-2]),
               "claims too much": zstandard.ZstdCompressor().compress(good + good)}[case]
    with open(tmp_path / "depth.pldata", "wb") as fh:
        for record in (_zstd_record(zstandard.ZstdCompressor().compress(good)), _zstd_record(payload)):
            fh.write(msgpack.packb(("depth", msgpack.packb(record, use_bin_type=True)), use_bin_type=True))
    np.save(tmp_path / "depth_timestamps.npy", np.array([1.0, 2.0]))
    with DepthReader(tmp_path) as reader:
        assert not reader.units(0).any()
        with pytest.raises(DecodeError, match="depth.pldata record 1: .*zstd frame"):
            reader.depth_m(1)


def test_cut_off_file_keeps_whole_frames(tmp_path):
    rng = np.random.default_rng(3)
    frames = [random_units(rng) for _ in range(4)]
    hand_packed_depth(tmp_path, frames, [1.0, 2.0, 3.0, 4.0])
    blob = (tmp_path / "depth.pldata").read_bytes()
    (tmp_path / "depth.pldata").write_bytes(blob[: len(blob) - 50])
    with DepthReader(tmp_path) as reader:
        assert len(reader) == 3
        np.testing.assert_array_equal(reader.units(2), frames[2])
        assert {d.file for d in reader.damage} == {"depth.pldata", "depth_timestamps.npy"}


def test_not_a_depth_stream(tmp_path):
    datum = {"topic": "gaze", "timestamp": 1.0}
    (tmp_path / "depth.pldata").write_bytes(
        msgpack.packb(("gaze", msgpack.packb(datum, use_bin_type=True)), use_bin_type=True))
    with pytest.raises(DecodeError, match="format"):
        DepthReader(tmp_path)


def test_a_frame_of_another_size_fails_when_read(tmp_path):
    rng = np.random.default_rng(4)
    odd = rng.integers(0, 100, (H + 2, W), dtype=np.uint16)
    hand_packed_depth(tmp_path, [random_units(rng), odd], [1.0, 2.0])
    with DepthReader(tmp_path) as reader:
        reader.units(0)
        with pytest.raises(DecodeError, match="record 1"):
            reader.units(1)


def test_eight_bit_png_is_refused(tmp_path):
    hand_packed_depth(tmp_path, [np.zeros((H, W), np.uint8)], [1.0])
    with DepthReader(tmp_path) as reader, pytest.raises(DecodeError, match="uint8"):
        reader.units(0)


def test_writer_rejects_bad_input(tmp_path):
    with DepthWriter(tmp_path, frame_size=(W, H)) as writer:
        writer.write_units(np.zeros((H, W), np.uint16), 1.0)
        for bad in (np.zeros((H, W), np.int32), np.zeros((W, H), np.uint16), np.zeros((H, W, 1), np.uint16)):
            with pytest.raises(ValueError, match="uint16"):
                writer.write_units(bad, 2.0)
        for t in (1.0, 0.0, float("nan")):
            with pytest.raises(ValueError):
                writer.write_units(np.zeros((H, W), np.uint16), t)
        with pytest.raises(ValueError, match="does not fit"):
            writer.write_m(np.full((H, W), 70.0), 2.0)
        assert len(writer) == 1
    for kwargs in ({"frame_size": (W, H), "depth_unit_m": 0.0}, {"frame_size": (W, H), "depth_unit_m": 2.0},
                   {"frame_size": (0, H)}, {"frame_size": "big"}):
        with pytest.raises(ValueError):
            DepthWriter(tmp_path / "other", **kwargs)


@pytest.mark.parametrize("bad", [np.zeros(5), np.zeros((2, 2, 2))])
def test_conversions_check_shapes(bad):
    with pytest.raises(ValueError):
        depth_units_from_m(bad)
    with pytest.raises(ValueError):
        depth_m_from_units(bad.astype(np.uint16))


def test_coarse_frames_read_back_as_their_exact_upsampling(tmp_path):
    from pupil_plugin.recording.depth import DepthReader, DepthWriter

    rng = np.random.default_rng(4)
    coarse = rng.integers(0, 4000, size=(38, 67), dtype=np.uint16)
    with DepthWriter(tmp_path, frame_size=(128, 72)) as writer:
        writer.write_units_coarse(coarse, 1.0)
        writer.write_units(np.full((72, 128), 7, np.uint16), 2.0)  # full-size frames mix freely
        with pytest.raises(ValueError, match="no larger"):
            writer.write_units_coarse(np.zeros((80, 10), np.uint16), 3.0)
    reader = DepthReader(tmp_path)
    assert np.array_equal(reader.units(0), cv2.resize(coarse, (128, 72), interpolation=cv2.INTER_NEAREST_EXACT))
    assert np.array_equal(reader.units(1), np.full((72, 128), 7, np.uint16))
    reader.close()


def test_depth_decodes_into_a_given_array(tmp_path):
    rng = np.random.default_rng(5)
    coarse = rng.integers(0, 4000, size=(38, 67), dtype=np.uint16)
    full = random_units(rng)
    with DepthWriter(tmp_path, frame_size=(W, H)) as writer:
        writer.write_units(full, 1.0)
        writer.write_units_coarse(coarse[:H // 2, :W // 2], 2.0)
    with DepthReader(tmp_path) as reader:
        for i in (0, 1):
            out = np.full((H, W), np.nan, np.float32)
            got = reader.depth_m(i, out=out)
            assert got is out or np.shares_memory(got, out)
            assert np.array_equal(out, reader.depth_m(i))  # the same values as a new array
        # The metres of depth_m_from_units, whichever path decoded them.
        np.testing.assert_array_equal(reader.depth_m(0), depth_m_from_units(full))
        for bad in (np.zeros((H, W), np.float64), np.zeros((H, W + 1), np.float32),
                    np.zeros((W, H), np.float32).T):
            with pytest.raises(ValueError, match="out must be"):
                reader.depth_m(0, out=bad)
