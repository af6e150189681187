"""``info.player.json``: fixtures written as Pupil Capture 3.x writes them (json.dump, indent 4, sorted keys)."""

from __future__ import annotations

import json

import pytest

from pupil_plugin.recording import RecordingWriter
from pupil_plugin.recording.info import InfoFileError, RecordingInfo, read_info, write_info

PUPIL_INFO = {
    "duration_s": 12.5,
    "meta_version": "2.3",
    "min_player_version": "2.0",
    "recording_name": "2024_05_01",
    "recording_software_name": "Pupil Capture",
    "recording_software_version": "3.6.14",
    "recording_uuid": "3e1c2d35-8a64-4b4f-9a8b-2f0c3f9d7e11",
    "start_time_synced_s": 4567.25,
    "start_time_system_s": 1714550400.5,
    "system_info": "User: me, Platform: Linux, Machine: box, Release: 6.1, Version: #1",
}


def write_json(rec_dir, data):
    (rec_dir / "info.player.json").write_text(json.dumps(data, indent=4, sort_keys=True))


def test_reads_pupils_file(tmp_path):
    write_json(tmp_path, PUPIL_INFO)
    info = read_info(tmp_path)
    assert info.duration_s == 12.5
    assert info.start_time_synced_s == 4567.25
    assert info.recording_uuid == PUPIL_INFO["recording_uuid"]
    assert info.recording_software_version == "3.6.14"
    assert info.to_json_dict() == PUPIL_INFO


def test_clock_conversion_by_hand():
    info = RecordingInfo(start_time_system_s=1000.0, start_time_synced_s=10.0)
    assert info.unix_minus_pupil_s == 990.0
    assert info.unix_s_from_pupil_s(12.5) == 1002.5
    assert info.pupil_s_from_unix_s(1002.5) == 12.5


def test_written_file_is_what_pupil_writes(tmp_path):
    info = RecordingInfo.from_json_dict(PUPIL_INFO)
    write_info(tmp_path, info)
    text = (tmp_path / "info.player.json").read_text()
    assert text == json.dumps(PUPIL_INFO, indent=4, sort_keys=True)
    assert not (tmp_path / "info.player.json.tmp").exists()


def test_defaults_are_meta_2_3():
    data = RecordingInfo(start_time_system_s=1.0, start_time_synced_s=2).to_json_dict()
    assert data["meta_version"] == "2.3" and data["min_player_version"] == "2.0"
    assert data["recording_software_name"] == "Pupil Capture"
    assert isinstance(data["start_time_synced_s"], float) and isinstance(data["duration_s"], float)
    assert set(data) == set(PUPIL_INFO)


def test_optional_keys_default_like_pupil(tmp_path):
    rec_dir = tmp_path / "007"
    rec_dir.mkdir()
    write_json(rec_dir, {k: v for k, v in PUPIL_INFO.items() if k not in ("recording_name", "system_info")})
    info = read_info(rec_dir)
    assert info.recording_name == "007" and info.system_info == ""


@pytest.mark.parametrize("change, needle", [
    ({"duration_s": None}, "duration_s"),
    ({"start_time_synced_s": 4567}, "start_time_synced_s must be a JSON float"),  # Pupil refuses ints too
    ({"start_time_system_s": float("nan")}, "finite"),
    ({"recording_uuid": "not-a-uuid"}, "recording_uuid"),
    ({"meta_version": "1.16"}, "2.x"),
    ({"meta_version": "two"}, "meta_version"),
    ({"recording_software_version": 3.6}, "recording_software_version"),
])
def test_invalid_values_name_the_key(tmp_path, change, needle):
    write_json(tmp_path, {**PUPIL_INFO, **change})
    with pytest.raises(InfoFileError, match=needle):
        read_info(tmp_path)


@pytest.mark.parametrize("start_s", [1e300, 4.2e9, -1.0])
def test_a_start_time_outside_1970_to_2100_is_refused_naming_the_key(tmp_path, start_s):
    # 1e300 s made the first Unix-time stamp an OverflowError deep in the replay, not an error about the file
    write_json(tmp_path, {**PUPIL_INFO, "start_time_system_s": start_s})
    with pytest.raises(InfoFileError, match="start_time_system_s must be a Unix time from 1970 to 2100"):
        read_info(tmp_path)
    with pytest.raises(ValueError, match="start_time_system_s"):
        RecordingInfo(start_time_system_s=start_s, start_time_synced_s=2.0)


@pytest.mark.parametrize("start_s", [0.0, 1.7e9, 4_102_444_799.0])
def test_any_start_time_from_1970_to_2100_is_read(tmp_path, start_s):
    write_json(tmp_path, {**PUPIL_INFO, "start_time_system_s": start_s})
    assert read_info(tmp_path).start_time_system_s == start_s


@pytest.mark.parametrize("duration_s", [-4990.0, -0.5, 0.0])
def test_negative_duration_is_read_as_player_reads_it(tmp_path, duration_s):
    # Capture writes stop − start in Pupil time: negative after Pupil Remote "T" set the clock back mid-recording,
    # and Pupil 3.6's validator only asks for a float
    write_json(tmp_path, {**PUPIL_INFO, "duration_s": duration_s})
    assert read_info(tmp_path).duration_s == duration_s


@pytest.mark.parametrize("duration_s", [float("nan"), float("-inf"), -3])
def test_duration_must_still_be_a_finite_float(tmp_path, duration_s):
    write_json(tmp_path, {**PUPIL_INFO, "duration_s": duration_s})
    with pytest.raises(InfoFileError, match="duration_s"):
        read_info(tmp_path)


def test_our_writer_never_writes_a_negative_duration(tmp_path):
    with RecordingWriter(tmp_path / "rec", start_time_system_s=1.7e9, start_time_synced_s=5000.0,
                         system_info="x") as rec:
        rec.close(end_time_synced_s=10.0)  # Pupil time set back during the recording
    assert read_info(tmp_path / "rec").duration_s == 0.0


@pytest.mark.parametrize("key", ["meta_version", "recording_uuid", "start_time_synced_s", "duration_s",
                                 "recording_software_name"])
def test_missing_key_is_named(tmp_path, key):
    write_json(tmp_path, {k: v for k, v in PUPIL_INFO.items() if k != key})
    with pytest.raises(InfoFileError, match=key):
        read_info(tmp_path)


@pytest.mark.parametrize("text", ["{not json", "[1, 2]", "\xff"])
def test_not_an_info_file(tmp_path, text):
    (tmp_path / "info.player.json").write_bytes(text.encode("latin-1"))
    with pytest.raises(InfoFileError):
        read_info(tmp_path)


def test_missing_file(tmp_path):
    with pytest.raises(FileNotFoundError):
        read_info(tmp_path)


@pytest.mark.parametrize("kwargs", [{"start_time_system_s": "1"}, {"start_time_synced_s": True},
                                    {"start_time_system_s": float("inf")}])
def test_constructor_validates(kwargs):
    with pytest.raises(ValueError):
        RecordingInfo(**{"start_time_system_s": 1.0, "start_time_synced_s": 2.0, **kwargs})
