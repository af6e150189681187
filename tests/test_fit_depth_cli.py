"""``gaze-robot fit-depth`` on bad input: every unusable input or output is refused with exit 2, naming it."""

from __future__ import annotations

import argparse
import tomllib

import msgpack
import numpy as np
import pytest

from pupil_plugin import fit_depth_cli
from pupil_plugin.recording.depth import DepthWriter

TRUE_M = [0.75, 1.25, 1.75, 2.25, 2.75]
MEASURED_M = [0.7406, 1.2685, 1.7841, 2.3033, 2.8389]  # thesis Table 1


def main(argv):
    parser = argparse.ArgumentParser(prog="gaze-robot fit-depth")
    fit_depth_cli.add_arguments(parser)
    return fit_depth_cli.run(parser.parse_args(argv))


@pytest.fixture()
def pairs(tmp_path):
    path = tmp_path / "walls.csv"
    path.write_text("".join(f"{t},{m}\n" for t, m in zip(TRUE_M, MEASURED_M)))
    return path


@pytest.mark.parametrize("content, where", [
    (b"true_m,measured_m\n0.75,0.7406\n1.25,nan\n1.75,1.7841\n2.25,2.3033\n", "walls.csv:3"),
    (b"0.75,0.7406\n1.25,1.2685\n1.75,inf\n2.25,2.3033\n", "walls.csv:3"),
    (b"0.75,0.7406,-0.002\n1.25,1.2685,0.003\n1.75,1.7841,0.007\n2.25,2.3033,0.01\n", "walls.csv:1"),
    (b"0.75,0.7406\n1.25,1.2685\n1.75,1.78\xe9\n2.25,2.3033\n", "not a UTF-8 text file"),
])
def test_a_bad_pairs_file_names_the_line(tmp_path, capsys, content, where):
    path = tmp_path / "walls.csv"
    path.write_bytes(content)
    assert main(["--pairs", str(path)]) == 2
    assert where in capsys.readouterr().err


@pytest.mark.parametrize("section", ["a b", "", "[x]", "a..b"])
def test_the_section_must_be_a_toml_table_name(pairs, section, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--pairs", str(pairs), "--section", section])
    assert exc.value.code == 2 and "--section" in capsys.readouterr().err


def test_a_dotted_section_is_a_table_name(pairs, tmp_path):
    assert main(["--pairs", str(pairs), "--out", str(tmp_path / "c.toml"), "--section", "camera.depth-2"]) == 0
    assert "coefficients" in tomllib.loads((tmp_path / "c.toml").read_text())["camera"]["depth-2"]


def test_a_write_that_fails_after_the_fit_has_its_own_exit_status_and_the_fit_is_printed(pairs, tmp_path, capsys,
                                                                                        monkeypatch):
    from pathlib import Path

    def full_disk(self, *args, **kwargs):
        raise OSError(28, "No space left on device")

    out = tmp_path / "depth_correction.toml"
    out.write_text("the previous fit")
    monkeypatch.setattr(Path, "write_text", full_disk)
    assert main(["--pairs", str(pairs), "--out", str(out), "--force"]) == fit_depth_cli.EXIT_WRITE_FAILED == 3
    captured = capsys.readouterr()
    assert "No space left" in captured.err and "-0.0158195" in captured.out  # the coefficients are not lost
    monkeypatch.undo()
    assert out.read_text() == "the previous fit"  # written beside it, then renamed: a failed write keeps it


def test_an_out_folder_that_cannot_be_written_is_refused_before_the_fit(pairs, tmp_path, capsys, monkeypatch):
    import os

    folder = tmp_path / "read-only"
    folder.mkdir()
    real_access = os.access
    monkeypatch.setattr(os, "access", lambda path, mode: False if str(path) == str(folder) else real_access(path, mode))
    assert main(["--pairs", str(pairs), "--out", str(folder / "depth.toml")]) == 2
    err = capsys.readouterr().err
    assert "is not writable" in err and "--force" not in err  # the hint is for an existing file only


def test_an_existing_out_file_is_kept_unless_force(pairs, tmp_path, capsys):
    out = tmp_path / "depth_correction.toml"
    out.write_text("precious")
    assert main(["--pairs", str(pairs), "--out", str(out)]) == 2
    assert "already exists" in capsys.readouterr().err and out.read_text() == "precious"
    assert main(["--pairs", str(pairs), "--out", str(out), "--force"]) == 0
    assert "coefficients" in tomllib.loads(out.read_text())["depth_correction"]


def test_an_out_that_cannot_be_written_is_refused_before_the_work(pairs, tmp_path, capsys):
    assert main(["--pairs", str(pairs), "--out", str(tmp_path)]) == 2
    assert "is a folder" in capsys.readouterr().err
    assert main(["--pairs", str(pairs), "--out", str(tmp_path / "nodir" / "c.toml")]) == 2
    assert "does not exist" in capsys.readouterr().err
    # checked before the captures are read: the missing capture is not what is reported
    assert main(["--wall", "1.0", str(tmp_path / "missing.npy"), "--out", str(tmp_path)]) == 2
    assert "is a folder" in capsys.readouterr().err


def _wall_recording(path, true_m: float, *, frames: int = 4):
    path.mkdir()
    with DepthWriter(path, frame_size=(64, 48)) as writer:
        for k in range(frames):
            writer.write_m(np.full((48, 64), true_m, dtype=np.float32), k / 30)
    return path


def _damage_frame(rec, index: int):
    """Cut the depth bytes of record ``index`` in half, as a crash mid-write would."""
    path = rec / "depth.pldata"
    records = list(msgpack.Unpacker(path.open("rb"), raw=False))
    datum = msgpack.unpackb(records[index][1], raw=False)
    for key, value in datum.items():
        if isinstance(value, bytes):
            datum[key] = value[: len(value) // 2]
    records[index][1] = msgpack.packb(datum, use_bin_type=True)
    path.write_bytes(b"".join(msgpack.packb(r, use_bin_type=True) for r in records))


def test_a_damaged_depth_frame_is_left_out_with_a_note(tmp_path, capsys):
    args = ["--degree", "1"]
    for true_m in (1.0, 2.0, 3.0):
        args += ["--wall", str(true_m), str(_wall_recording(tmp_path / f"rec{true_m}", true_m))]
    _damage_frame(tmp_path / "rec2.0", 2)
    assert main(args) == 0
    captured = capsys.readouterr()
    assert "rec2.0: left out 1 damaged depth frame(s) (record 2), kept 3" in captured.err
    assert "RMS residual" in captured.out
