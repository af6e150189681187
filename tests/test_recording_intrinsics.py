"""``.intrinsics`` files: fixtures packed by hand as Pupil's ``Camera_Model.save`` packs them."""

from __future__ import annotations

import ast

import msgpack
import numpy as np
import pytest

from pupil_plugin.core.camera import CameraIntrinsics
from pupil_plugin.recording.intrinsics import intrinsics_file_name, read_intrinsics, save_intrinsics
from pupil_plugin.recording.problems import DecodeError

RADIAL_720 = {
    "camera_matrix": [[794.3, 0.0, 633.0], [0.0, 793.5, 397.4], [0.0, 0.0, 1.0]],
    "dist_coefs": [[-0.43, 0.19, -0.0012, 0.0018, -0.039]],
    "resolution": [1280, 720],
    "cam_type": "radial",
}
FISHEYE_1080 = {
    "camera_matrix": [[793.8, 0.0, 953.2], [0.0, 793.8, 572.5], [0.0, 0.0, 1.0]],
    "dist_coefs": [[-0.18], [0.04], [-0.05], [0.02]],
    "resolution": [1920, 1080],
    "cam_type": "fisheye",
}


def pupil_file(path, entries: dict, version=1):
    """What ``Camera_Model.save`` writes: save_object(dict, path) = msgpack.pack(..., use_bin_type=True)."""
    path.write_bytes(msgpack.packb({"version": version, **entries}, use_bin_type=True))
    return path


def test_reads_radial_and_reports_fisheye(tmp_path):
    path = pupil_file(tmp_path / "world.intrinsics", {"(1280, 720)": RADIAL_720, "(1920, 1080)": FISHEYE_1080})
    result = read_intrinsics(path)
    assert result.version == 1
    assert set(result.by_size) == {(1280, 720)}
    cam = result.get(1280, 720)
    np.testing.assert_array_equal(cam.K, RADIAL_720["camera_matrix"])
    np.testing.assert_array_equal(cam.D, RADIAL_720["dist_coefs"][0])
    (damage,) = result.damage
    assert "(1920, 1080)" in damage.reason and "fisheye" in damage.reason


def test_resolution_comes_from_the_key_as_in_pupil(tmp_path):
    # Pupil's built-in defaults carry no "resolution" inside the entry
    entry = {k: v for k, v in RADIAL_720.items() if k != "resolution"}
    result = read_intrinsics(pupil_file(tmp_path / "world.intrinsics", {"(1280, 720)": entry}))
    assert result.get(1280, 720).size == (1280, 720)


def test_dummy_camera_entry(tmp_path):
    dummy = {"camera_matrix": [[1000, 0.0, 96.0], [0.0, 1000, 96.0], [0.0, 0.0, 1.0]],
             "dist_coefs": [[0.0, 0.0, 0.0, 0.0, 0.0]], "resolution": [192, 192], "cam_type": "dummy"}
    cam = read_intrinsics(pupil_file(tmp_path / "eye0.intrinsics", {"(192, 192)": dummy})).get(192, 192)
    assert cam.fx == 1000 and not cam.has_distortion


def test_saved_file_reads_back_the_way_pupil_reads_it(tmp_path):
    cam = CameraIntrinsics(1280, 720, np.array(RADIAL_720["camera_matrix"]), np.array(RADIAL_720["dist_coefs"][0]))
    path = save_intrinsics(tmp_path, "world", cam)
    assert path.name == "world.intrinsics"
    raw = msgpack.unpackb(path.read_bytes(), raw=False)
    assert raw["version"] == 1
    keys = [k for k in raw if k != "version"]
    assert keys == ["(1280, 720)"]
    # Camera_Model.all_from_file: ast.literal_eval(key) must give the frame-size tuple it is looked up with
    assert ast.literal_eval(keys[0]) == (1280, 720)
    entry = raw[keys[0]]
    assert entry["cam_type"] == "radial" and entry["resolution"] == [1280, 720]
    assert entry["camera_matrix"] == RADIAL_720["camera_matrix"]
    assert entry["dist_coefs"] == RADIAL_720["dist_coefs"]
    assert read_intrinsics(path).get(1280, 720) == cam


def test_save_merges_like_pupil(tmp_path):
    pupil_file(tmp_path / "world.intrinsics", {"(1920, 1080)": FISHEYE_1080, "(1280, 720)": RADIAL_720})
    new = CameraIntrinsics.from_fov(640, 480, 69.0)
    save_intrinsics(tmp_path, "world", new)
    raw = msgpack.unpackb((tmp_path / "world.intrinsics").read_bytes(), raw=False)
    assert raw["(1920, 1080)"] == FISHEYE_1080 and raw["(1280, 720)"] == RADIAL_720
    assert read_intrinsics(tmp_path / "world.intrinsics").get(640, 480) == new


def test_file_name_as_pupil_names_it():
    assert intrinsics_file_name("Pupil Cam1 ID2") == "Pupil_Cam1_ID2.intrinsics"


@pytest.mark.parametrize("content", [
    msgpack.packb({"version": 0, "(1280, 720)": RADIAL_720}),    # deprecated: Pupil renames it away
    msgpack.packb({"(1280, 720)": RADIAL_720}),                  # no version
    msgpack.packb({"version": "1"}),
    msgpack.packb([1, 2, 3]),
    b"\xc1",
])
def test_unusable_files_raise(tmp_path, content):
    (tmp_path / "world.intrinsics").write_bytes(content)
    with pytest.raises(DecodeError):
        read_intrinsics(tmp_path / "world.intrinsics")


def test_bad_entries_are_skipped_and_reported(tmp_path):
    path = pupil_file(tmp_path / "world.intrinsics", {
        "[1280, 720]": RADIAL_720,
        "(640, 480)": "nope",
        "(320, 240)": {"cam_type": "radial", "camera_matrix": [[1, 2], [3, 4]], "dist_coefs": [[]]},
        "(1280, 720)": RADIAL_720,
    })
    result = read_intrinsics(path)
    assert set(result.by_size) == {(1280, 720)}
    assert len(result.damage) == 3


def test_save_rejects_non_intrinsics(tmp_path):
    with pytest.raises(ValueError):
        save_intrinsics(tmp_path, "world", RADIAL_720)
