"""``gaze-robot calibrate-blinks REC`` on a recording written like Capture's: eye video, 2D pupil data, cues."""

from __future__ import annotations

import json

import numpy as np
import pytest

from pupil_plugin.cli import main
from pupil_plugin.core.blink_profile import load_blink_profile
from pupil_plugin.recording import RecordingWriter
from test_eye_synthetic import (BlinkSpec, EyeGeometry, aperture, deliberate_double_blink, pupil_detection,
                                render_eye)

GEOMETRY = EyeGeometry(size=192, centre=(96.0, 100.0), pupil_radius=15.0, lid_open_row=72.0, lid_closed_row=160.0)
FPS = 60.0


def _write_recording(path, *, cue_as: str, n_cues: int = 8, period: float = 3.0, seed: int = 0):
    rng = np.random.default_rng(seed)
    blinks, cues = [], []
    for k in range(n_cues):
        t = 1.0 + k * period
        kind = "blink" if k % 2 == 0 else "double_blink"
        cues.append((t, kind))
        start = t + rng.uniform(0.3, 0.6)
        blinks += [BlinkSpec(start, 0.09, 0.1, 0.12)] if kind == "blink" else list(deliberate_double_blink(start, rng))
    times = 100.0 + np.arange(0.0, 1.0 + n_cues * period, 1 / FPS)
    rows = GEOMETRY.lid_row(aperture(times - 100.0, blinks))
    with RecordingWriter(path, start_time_system_s=1.7e9, start_time_synced_s=100.0) as rec:
        rec.add_video("eye0", frame_size=(192, 192), fps=FPS)
        for t, row in zip(times, rows):
            rec.write_frame("eye0", render_eye(GEOMETRY, row, rng, noise=3.0), float(t))
            centre, conf = pupil_detection(GEOMETRY, row, rng)
            rec.append("pupil", {"topic": "pupil.0.2d", "id": 0, "method": "2d c++", "timestamp": float(t),
                                 "confidence": conf, "norm_pos": [centre[0] / 192, 1 - centre[1] / 192],
                                 "diameter": 30.0, "ellipse": {"center": list(centre), "axes": [30.0, 30.0],
                                                               "angle": 0.0}})
        for t, kind in cues:
            if cue_as == "annotations":
                rec.append("annotation", {"topic": f"annotation.{kind}", "label": kind, "timestamp": 100.0 + t,
                                          "duration": 0.0})
            else:
                rec.notify({"subject": "gazerobot.cue", "action": kind, "timestamp": 100.0 + t, "record": True})
    return path


@pytest.fixture(scope="module")
def annotated(tmp_path_factory):
    return _write_recording(tmp_path_factory.mktemp("rec") / "000", cue_as="annotations")


def test_writes_a_profile_the_plugin_can_load(annotated, tmp_path, capsys):
    out = tmp_path / "alice.json"
    assert main(["calibrate-blinks", str(annotated), "--out", str(out), "--user", "alice", "--quiet"]) == 0
    profile = load_blink_profile(out)
    assert profile.user == "alice" and profile.fitted_from == "000"
    assert 0.03 < profile.openness.shade_threshold < 0.5
    assert profile.blink.maximum_double_blink_wait_s > profile.blink.minimum_double_blink_wait_s
    printed = capsys.readouterr().out
    assert "single 4/4" in printed and "double 4/4" in printed and str(out) in printed
    assert "command gate on" in printed and f"at least {profile.gate.min_closure_s * 1e3:.0f} ms" in printed


def test_cues_from_notifications(tmp_path):
    rec = _write_recording(tmp_path / "rec", cue_as="notifications", n_cues=6, seed=1)
    out = tmp_path / "p.json"
    assert main(["calibrate-blinks", str(rec), "-o", str(out), "--cues", "notifications", "--quiet"]) == 0
    assert json.loads(out.read_text())["format"] == "gaze-robot-blink-profile"


def test_keeps_the_base_profile_settings(annotated, tmp_path):
    base = tmp_path / "base.json"
    base.write_text(json.dumps({"gate": {"refractory_s": 4.0}, "openness": {"shade_lowpass_alpha": 0.3}}))
    out = tmp_path / "p.json"
    assert main(["calibrate-blinks", str(annotated), "-o", str(out), "--base", str(base), "--quiet"]) == 0
    profile = load_blink_profile(out)
    assert profile.gate.refractory_s == 4.0 and profile.openness.shade_lowpass_alpha == 0.3


def test_failures_say_why(annotated, tmp_path, capsys):
    assert main(["calibrate-blinks", str(tmp_path / "nowhere"), "--quiet"]) == 2
    assert "does not exist" in capsys.readouterr().err
    assert main(["calibrate-blinks", str(annotated), "--eye", "1", "--quiet"]) == 2
    assert "no eye video" in capsys.readouterr().err
    assert main(["calibrate-blinks", str(annotated), "--cues", "notifications", "--quiet"]) == 1
    assert "no cues found" in capsys.readouterr().err
    bad = tmp_path / "bad.json"
    bad.write_text('{"version": 9}')
    assert main(["calibrate-blinks", str(annotated), "--base", str(bad), "--quiet"]) == 2
    assert "version" in capsys.readouterr().err
    assert main(["calibrate-blinks", str(annotated), "--single-label", "beep", "--double-label", "beep2",
                 "--cues", "annotations", "--quiet"]) == 1


# --- bad input: damaged recordings and unusable outputs ------------------------------------------------------------


def _damage_notify(rec, *, undecodable: int):
    """Replace the payload of record ``undecodable`` of notify.pldata with bytes that are not msgpack."""
    import msgpack

    path = rec / "notify.pldata"
    records = list(msgpack.Unpacker(path.open("rb"), raw=False))
    records[undecodable][1] = b"\xc1\xc1"  # 0xc1 is never used by msgpack
    path.write_bytes(b"".join(msgpack.packb(r, use_bin_type=True) for r in records))


def test_an_eye_frame_without_a_finite_time_is_left_out_with_a_note(tmp_path, capsys):
    rec = _write_recording(tmp_path / "rec", cue_as="annotations")
    times = np.load(rec / "eye0_timestamps.npy")
    times[100] = np.nan
    np.save(rec / "eye0_timestamps.npy", times)
    assert main(["calibrate-blinks", str(rec), "-o", str(tmp_path / "p.json"), "--quiet"]) == 0
    assert "eye0: left out 1 frame(s) whose timestamp in eye0_timestamps.npy is not a finite number" in \
        capsys.readouterr().out
    load_blink_profile(tmp_path / "p.json")


def test_damaged_cue_records_are_passed_over_and_counted(tmp_path, capsys):
    rec = tmp_path / "rec"
    _write_recording(rec, cue_as="notifications", n_cues=7, seed=1)
    _damage_notify(rec, undecodable=2)
    assert main(["calibrate-blinks", str(rec), "-o", str(tmp_path / "p.json"), "--quiet"]) == 0
    out = capsys.readouterr().out
    assert "notify.pldata: passed over 1 undecodable records" in out and "6 cues" in out


def test_cue_readers_count_what_they_pass_over():
    from pupil_plugin.core.blink_profile import Cue, cues_from_annotations, cues_from_notifications
    from pupil_plugin.recording.problems import DecodeError

    class Damaged(list):
        """A stream whose record 1 cannot be decoded, as PldataReader raises it."""

        def __getitem__(self, i):
            if i == 1:
                raise DecodeError("notify.pldata record 1 is not msgpack")
            return super().__getitem__(i)

    notes = Damaged([{"subject": "gazerobot.cue", "action": "blink", "timestamp": 1.0}, {},
                     {"subject": "gazerobot.cue", "action": ["blink"], "timestamp": 2.0},
                     {"subject": "gazerobot.cue", "action": "wink", "timestamp": 3.0},
                     {"subject": "gazerobot.cue", "action": "double_blink", "timestamp": float("nan")},
                     {"subject": "gazerobot.cue", "action": "double_blink", "timestamp": 4.0}, 7])
    cues = cues_from_notifications(notes)
    assert cues == [Cue(1.0, "blink"), Cue(4.0, "double_blink")]
    assert cues.skipped == {"undecodable records": 1, "cues with an action that is not text": 1,
                            "cues with an action other than blink or double_blink": 1,
                            "cues without a finite timestamp": 1, "records that are not datum dicts": 1}
    annotations = Damaged([{"label": "blink", "timestamp": 2.0}, {}, {"label": ["blink"], "timestamp": 3.0},
                           {"label": "other", "timestamp": 4.0}])
    cues = cues_from_annotations(annotations)
    assert cues == [Cue(2.0, "blink")]
    assert cues.skipped == {"undecodable records": 1, "annotations with a label that is not text": 1}


def test_an_output_that_cannot_be_written_is_refused_before_the_work(annotated, tmp_path, capsys):
    assert main(["calibrate-blinks", str(annotated), "-o", str(tmp_path), "--quiet"]) == 2
    assert "is a folder" in capsys.readouterr().err
    assert main(["calibrate-blinks", str(annotated), "-o", str(tmp_path / "nodir" / "p.json"), "--quiet"]) == 2
    assert "does not exist" in capsys.readouterr().err and not (tmp_path / "nodir").exists()


def test_an_existing_profile_is_kept_unless_force(annotated, tmp_path, capsys):
    out = tmp_path / "alice.json"
    out.write_text("precious")
    assert main(["calibrate-blinks", str(annotated), "-o", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "already exists" in err and "--force" in err and out.read_text() == "precious"
    assert main(["calibrate-blinks", str(annotated), "-o", str(out), "--force", "--quiet"]) == 0
    load_blink_profile(out)
    assert [p.name for p in tmp_path.iterdir()] == ["alice.json"]  # no partial file left beside it


def test_a_profile_that_cannot_be_written_after_the_fit_exits_3_and_keeps_the_old_one(annotated, tmp_path, capsys,
                                                                                      monkeypatch):
    import os

    out = tmp_path / "alice.json"
    out.write_text("precious")

    def full_disk(src, dst):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(os, "replace", full_disk)
    assert main(["calibrate-blinks", str(annotated), "-o", str(out), "--force", "--quiet"]) == 3
    assert "No space left" in capsys.readouterr().err
    monkeypatch.undo()
    assert out.read_text() == "precious" and [p.name for p in tmp_path.iterdir()] == ["alice.json"]
