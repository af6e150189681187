"""``<name>_timestamps.npy`` files and time look-ups, against brute-force numpy."""

from __future__ import annotations

import numpy as np
import pytest

from pupil_plugin.recording.problems import DecodeError
from pupil_plugin.recording.timestamps import TimeIndex, load_timestamps, save_timestamps


def test_save_and_load_are_float64_and_memory_mapped(tmp_path):
    save_timestamps(tmp_path / "world_timestamps.npy", [1, 2.5, 3])
    loaded = load_timestamps(tmp_path / "world_timestamps.npy")
    assert loaded.dtype == np.float64 and isinstance(loaded, np.memmap)
    np.testing.assert_array_equal(loaded, [1.0, 2.5, 3.0])
    with pytest.raises(ValueError):
        loaded[0] = 5.0


def test_integer_timestamps_are_converted(tmp_path):
    np.save(tmp_path / "x_timestamps.npy", np.array([1, 2, 3], dtype=np.int32))
    loaded = load_timestamps(tmp_path / "x_timestamps.npy")
    assert loaded.dtype == np.float64 and list(loaded) == [1.0, 2.0, 3.0]


@pytest.mark.parametrize("content", [np.zeros((2, 2)), np.array(["a", "b"])])
def test_wrong_arrays_are_refused(tmp_path, content):
    np.save(tmp_path / "x_timestamps.npy", content)
    with pytest.raises(DecodeError):
        load_timestamps(tmp_path / "x_timestamps.npy")


def test_pickled_objects_are_not_loaded(tmp_path):
    np.save(tmp_path / "x_timestamps.npy", np.array([{"a": 1}], dtype=object), allow_pickle=True)
    with pytest.raises(DecodeError):
        load_timestamps(tmp_path / "x_timestamps.npy")


def test_missing_file(tmp_path):
    with pytest.raises(FileNotFoundError):
        load_timestamps(tmp_path / "x_timestamps.npy")


def test_nearest_matches_brute_force_on_unsorted_stamps():
    rng = np.random.default_rng(5)
    stamps = rng.uniform(0, 10, 200)
    index = TimeIndex(stamps)
    assert not index.is_sorted
    for t in rng.uniform(-2, 12, 50):
        assert index.nearest(t) == int(np.argmin(np.abs(stamps - t)))


def test_nearest_prefers_the_earlier_on_a_tie_and_skips_nan():
    index = TimeIndex([1.0, np.nan, 2.0])
    assert index.nearest(1.5) == 0 and index.nearest(1.9) == 2 and index.nearest(100.0) == 2
    assert list(index.indices_between(0.0, 10.0)) == [0, 2]
    assert TimeIndex([]).nearest(1.0) == -1 and TimeIndex([np.nan]).nearest(1.0) == -1


def test_windows_on_sorted_stamps():
    index = TimeIndex([0.0, 1.0, 1.0, 2.0])
    assert index.is_sorted
    assert list(index.indices_between(1.0, 2.0)) == [1, 2]
    assert list(index.indices_between(1.0, 1.0)) == []


@pytest.mark.parametrize("bad", [np.zeros((2, 2)), np.zeros((1, 3))])
def test_index_needs_1d(bad):
    with pytest.raises(ValueError):
        TimeIndex(bad)
