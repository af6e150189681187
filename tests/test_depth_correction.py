"""Depth correction (thesis Eq. 4.1), its fit pinned to the thesis Tables 1 and 4, and ``gaze-robot fit-depth``."""

from __future__ import annotations

import argparse
import tomllib

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from pupil_plugin import fit_depth_cli
from pupil_plugin.cli import SUBCOMMANDS
from pupil_plugin.core.depth_correction import (
    THESIS_DEPTH_COEFFICIENTS,
    DepthCorrection,
    NoDepthFit,
    fit_depth_correction,
    wall_statistics,
)
from pupil_plugin.plugin_settings import PluginSettings, depth_coefficients_from_text
from pupil_plugin.recording.depth import DepthWriter

# Thesis Table 1 (measured wall depth, 100 frames) and Table 4 (after the correction), millimetres.
TRUE_MM = np.array([750.0, 1250.0, 1750.0, 2250.0, 2750.0])
TABLE1_MEAN_MM = np.array([740.6, 1268.5, 1784.1, 2303.3, 2838.9])
TABLE1_STD_MM = np.array([2.0, 2.8, 6.9, 11.6, 29.3])
TABLE4_MEAN_MM = np.array([749.9, 1250.1, 1749.2, 2249.3, 2748.4])


def test_thesis_polynomial_reproduces_table4():
    corrected_mm = DepthCorrection().apply(TABLE1_MEAN_MM / 1000) * 1000
    np.testing.assert_allclose(corrected_mm, TABLE4_MEAN_MM, atol=0.2)


def test_thesis_polynomial_by_hand():
    z = 2.0
    expected = -0.0158 * z**3 + 0.0798 * z**2 + 0.8361 * z + 0.0933
    assert DepthCorrection().apply(np.array([z]))[0] == pytest.approx(expected, abs=1e-12)
    assert DepthCorrection().coefficients == THESIS_DEPTH_COEFFICIENTS


def test_fitting_table1_reproduces_table4():
    fit = fit_depth_correction(TRUE_MM / 1000, TABLE1_MEAN_MM / 1000)
    assert fit
    corrected_mm = fit.correction.apply(TABLE1_MEAN_MM / 1000) * 1000
    np.testing.assert_allclose(corrected_mm, fit.corrected_m * 1000, atol=1e-9)
    # Within 1 mm of Table 4 up to 2250 mm. At 2750 mm Table 4 itself is 1.6 mm short of the truth (the thesis
    # polynomial was not fitted to these averages, see below); the least-squares fit lands within 1.6 mm of it.
    assert np.all(np.abs(corrected_mm - TABLE4_MEAN_MM)[:4] <= 1.0)
    assert abs(corrected_mm[4] - TABLE4_MEAN_MM[4]) <= 1.6
    # And it corrects the averages to within 0.35 mm of the true distances (thesis: 1.6 mm).
    assert np.max(np.abs(corrected_mm - TRUE_MM)) <= 0.35
    np.testing.assert_allclose(fit.correction.coefficients, THESIS_DEPTH_COEFFICIENTS, atol=1e-3)


def test_thesis_polynomial_is_not_the_least_squares_fit_of_table1():
    # A least-squares polynomial with a constant term has residuals summing to zero; the thesis's sum to −2.9 mm,
    # so it came from other data (per-pixel captures), which is why no fit of Table 1 reproduces Table 4 exactly.
    residuals_mm = DepthCorrection().apply(TABLE1_MEAN_MM / 1000) * 1000 - TRUE_MM
    assert residuals_mm.sum() == pytest.approx(-2.9, abs=0.05)
    fit = fit_depth_correction(TRUE_MM / 1000, TABLE1_MEAN_MM / 1000)
    assert abs(fit.residuals_m.sum()) < 1e-12


@settings(max_examples=200, deadline=None)
@given(st.lists(st.floats(1e-3, 1e3), min_size=5, max_size=5))
def test_weighted_fits_of_table1_alternate_around_the_truth(weights):
    # Whatever the (positive) weights, a cubic's residuals at five points are orthogonal to every cubic in the
    # weighted inner product, so they alternate in sign. Table 4's errors (-0.1, +0.1, -0.8, -0.7, -1.6 mm) do
    # not: no least-squares fit of Table 1, weighted in any way, gives Table 4 exactly.
    fit = fit_depth_correction(TRUE_MM / 1000, TABLE1_MEAN_MM / 1000, std_m=1.0 / np.sqrt(weights))
    residuals = fit.residuals_m
    scale = np.abs(residuals).max()
    signs = np.sign(np.where(np.abs(residuals) > 1e-9 * max(scale, 1e-12), residuals, 0.0))
    nonzero = signs[signs != 0]
    assert np.all(nonzero[1:] != nonzero[:-1])
    assert np.any(np.diff(np.sign(TABLE4_MEAN_MM - TRUE_MM)) == 0)


def test_table4_within_1mm_only_with_weights_that_correct_worse():
    # Fits weighted by sigma^-p (p = 0: plain least squares, p = 2: inverse variance). Only p near 4 lands within
    # 1 mm of Table 4, and it leaves the 2750 mm average more than 2 mm off the truth (Table 4 itself: 1.6 mm).
    for p in np.arange(0.0, 8.01, 0.25):
        fit = fit_depth_correction(TRUE_MM / 1000, TABLE1_MEAN_MM / 1000, std_m=(TABLE1_STD_MM / 1000) ** (p / 2))
        corrected_mm = fit.corrected_m * 1000
        if np.max(np.abs(corrected_mm - TABLE4_MEAN_MM)) <= 1.0:
            assert 3.5 < p < 4.25
            assert np.max(np.abs(corrected_mm - TRUE_MM)) > 2.0
        else:
            assert not 3.75 <= p <= 4.0


def test_std_weighted_fit_is_weighted_least_squares():
    fit = fit_depth_correction(TRUE_MM / 1000, TABLE1_MEAN_MM / 1000, std_m=TABLE1_STD_MM / 1000)
    weights = 1.0 / TABLE1_STD_MM
    design = np.vander(TABLE1_MEAN_MM / 1000, 4)
    expected, *_ = np.linalg.lstsq(design * weights[:, None], TRUE_MM / 1000 * weights, rcond=None)
    np.testing.assert_allclose(fit.correction.coefficients, expected, rtol=1e-8)
    # Trusting the precise near walls more moves the far-wall residual, never above its own spread.
    assert np.all(np.abs(fit.residuals_m) <= TABLE1_STD_MM / 1000)


def test_fit_recovers_a_known_polynomial():
    rng = np.random.default_rng(1)
    true = np.linspace(0.6, 3.2, 12)
    coefficients = (0.01, -0.03, 1.05, -0.02)
    # measured such that polyval(coefficients, measured) == true: invert numerically
    grid = np.linspace(0.3, 4.0, 200001)
    measured = np.interp(true, np.polyval(coefficients, grid), grid) + rng.normal(0, 1e-7, 12)
    fit = fit_depth_correction(true, measured)
    np.testing.assert_allclose(fit.correction.coefficients, coefficients, atol=1e-4)
    assert fit.rms_m < 1e-6


def test_apply_keeps_invalid_pixels_invalid_and_the_dtype():
    depth = np.array([[0.0, np.nan, 2.0], [-1.0, np.inf, 1.0]], dtype=np.float32)
    out = DepthCorrection().apply(depth)
    assert out.dtype == np.float32 and out.shape == depth.shape
    assert out[0, 0] == 0 and out[0, 1] == 0 and out[1, 0] == 0 and out[1, 1] == 0
    assert out[0, 2] == pytest.approx(np.polyval(THESIS_DEPTH_COEFFICIENTS, 2.0), abs=1e-6)
    assert DepthCorrection().apply([1, 2]).dtype == np.float64


def test_identity():
    depth = np.array([0.0, 0.5, 2.5])
    np.testing.assert_array_equal(DepthCorrection.identity().apply(depth), depth)
    assert DepthCorrection((0.0, 1.0, 0.0)).is_identity
    assert not DepthCorrection().is_identity


def test_toml_snippet_round_trips():
    correction = DepthCorrection((-0.01581954, 0.08019901, 0.83551345, 0.0936048))
    parsed = tomllib.loads(correction.to_toml(comment="from 5 walls"))
    assert DepthCorrection(parsed["depth_correction"]["coefficients"]) == correction


@pytest.mark.parametrize("coefficients", [(), (np.nan, 1.0), ("a",)])
def test_bad_coefficients_raise(coefficients):
    with pytest.raises(ValueError):
        DepthCorrection(coefficients)


@pytest.mark.parametrize(
    ("true", "measured", "std", "reason"),
    [
        ([1, 2, 3], [1, 2, 3], None, "3 distinct"),
        ([1, 2, 3, 4], [1, 1, 1, 1], None, "1 distinct"),
        ([1, 2, 3, 4], [1, 2, np.nan, 4], None, "non-finite"),
        ([1, 2, 3, 4], [1, 2, 0, 4], None, "positive"),
        ([1, 2, 3, 4], [1, 2, 3, 4], [1, 1, 0, 1], "standard deviations"),
    ],
)
def test_fit_refuses_what_cannot_be_fitted(true, measured, std, reason):
    fit = fit_depth_correction(true, measured, std_m=std)
    assert isinstance(fit, NoDepthFit) and not fit and reason in fit.reason


def test_fit_bad_arguments_raise():
    with pytest.raises(ValueError):
        fit_depth_correction([1, 2], [1, 2, 3])
    with pytest.raises(ValueError):
        fit_depth_correction([1, 2, 3], [1, 2, 3], degree=0)
    with pytest.raises(ValueError):
        fit_depth_correction([1, 2, 3], [1, 2, 3], std_m=[1, 2])


def test_wall_statistics_uses_the_centre_and_the_valid_range():
    rng = np.random.default_rng(2)
    frames = rng.normal(2.0, 0.01, (5, 48, 64)).astype(np.float32)
    frames[:, :, :8] = 9.0  # outside the central region and out of range
    frames[0, 20, 30] = 0.0  # a hole
    stats = wall_statistics(frames, roi_fraction=0.5)
    assert stats and stats.valid_pixels == 5 * 24 * 32 - 1
    assert stats.mean_m == pytest.approx(2.0, abs=1e-3)
    assert stats.std_m == pytest.approx(0.01, rel=0.1)
    assert not wall_statistics(np.zeros((4, 4)))
    with pytest.raises(ValueError):
        wall_statistics(np.zeros(4))
    with pytest.raises(ValueError):
        wall_statistics(np.zeros((4, 4)), roi_fraction=0)


# --- gaze-robot fit-depth ---------------------------------------------------------------------------

def main(argv):
    """``gaze-robot fit-depth …`` without building every other subcommand's parser."""
    assert argv[0] == "fit-depth" and SUBCOMMANDS["fit-depth"][0] == fit_depth_cli.__name__
    parser = argparse.ArgumentParser(prog="gaze-robot fit-depth")
    fit_depth_cli.add_arguments(parser)
    return fit_depth_cli.run(parser.parse_args(argv[1:]))


TRUE_M = [0.75, 1.25, 1.75, 2.25, 2.75]
TABLE1_MEAN_M = [0.7406, 1.2685, 1.7841, 2.3033, 2.8389]
TABLE1_STD_M = [0.0020, 0.0028, 0.0069, 0.0116, 0.0293]


def raw_from_true(true_m):
    """What the thesis camera reads for a true depth: the inverse of Eq. 4.1."""
    grid = np.linspace(0.3, 4.0, 370001)
    return np.interp(true_m, DepthCorrection().apply(grid), grid)


def wall_frames(true_m, rng, *, frames=3, shape=(48, 64), std_m=0.004):
    depth = raw_from_true(true_m) + rng.normal(0, std_m, (frames,) + shape)
    depth[:, :, :4] = 0.0  # a stereo shadow at the edge, outside the central region anyway
    return depth.astype(np.float32)


def test_walls_in_npy_files_give_back_the_thesis_polynomial(tmp_path, capsys):
    rng = np.random.default_rng(0)
    args = ["fit-depth", "--out", str(tmp_path / "correction.toml")]
    for i, true_m in enumerate(TRUE_M):
        units = np.rint(wall_frames(true_m, rng) * 1000).astype(np.uint16)  # millimetre units, as the D400 gives
        np.save(tmp_path / f"wall{i}.npy", units)
        args += ["--wall", str(true_m), str(tmp_path / f"wall{i}.npy")]
    assert main(args) == 0
    printed = capsys.readouterr().out
    assert "RMS residual" in printed and "wrote" in printed
    snippet = tomllib.loads((tmp_path / "correction.toml").read_text())
    coefficients = snippet["depth_correction"]["coefficients"]
    np.testing.assert_allclose(coefficients, THESIS_DEPTH_COEFFICIENTS, atol=0.01)
    corrected = DepthCorrection(coefficients).apply(raw_from_true(np.array(TRUE_M)))
    np.testing.assert_allclose(corrected, TRUE_M, atol=0.002)


def test_a_recording_with_a_depth_stream_is_a_capture(tmp_path):
    rng = np.random.default_rng(1)
    args = ["fit-depth", "--degree", "1", "--out", str(tmp_path / "c.toml"), "--section", "camera.depth"]
    for true_m in (1.0, 2.0, 3.0):
        rec = tmp_path / f"rec{true_m}"
        rec.mkdir()
        with DepthWriter(rec, frame_size=(64, 48)) as writer:
            for k, frame in enumerate(wall_frames(true_m, rng, std_m=0.0)):
                writer.write_m(1.02 * frame / raw_from_true(true_m) * true_m, k / 30)  # a 2 % scale error
        args += ["--wall", str(true_m), str(rec)]
    assert main(args) == 0
    coefficients = tomllib.loads((tmp_path / "c.toml").read_text())["camera"]["depth"]["coefficients"]
    np.testing.assert_allclose(coefficients, [1 / 1.02, 0.0], atol=2e-3)


def test_pairs_from_csv_with_a_header_and_weights(tmp_path, capsys):
    table = tmp_path / "walls.csv"
    std = TABLE1_STD_M
    rows = "".join(f"{t},{m},{s}\n" for t, m, s in zip(TRUE_M, TABLE1_MEAN_M, std))
    table.write_text("true_m,measured_m,std_m\n" + rows)
    assert main(["fit-depth", "--pairs", str(table), "--weighted"]) == 0
    out = capsys.readouterr().out
    snippet = tomllib.loads(out[out.index("[depth_correction]"):])
    expected = np.polyfit(TABLE1_MEAN_M, TRUE_M, 3, w=1 / np.array(std))  # inverse-variance least squares
    np.testing.assert_allclose(snippet["depth_correction"]["coefficients"], expected, rtol=1e-5)
    assert "2750.0" in out and "2838.9" in out


def test_the_printed_coefficients_are_what_the_plugin_menu_takes_exactly(tmp_path, capsys):
    table = tmp_path / "walls.csv"
    table.write_text("".join(f"{t},{m}\n" for t, m in zip(TRUE_M, TABLE1_MEAN_M)))
    assert main(["fit-depth", "--pairs", str(table), "--out", str(tmp_path / "dc.toml")]) == 0
    out = capsys.readouterr().out
    lines = out.splitlines()
    line = lines[next(i for i, text in enumerate(lines) if "menu" in text) + 1]
    coefficients = tomllib.loads((tmp_path / "dc.toml").read_text())["depth_correction"]["coefficients"]
    assert depth_coefficients_from_text(line) == tuple(coefficients)  # full precision, not 6 digits
    assert PluginSettings().replace(depth_correction=coefficients).depth_correction == tuple(coefficients)
    assert "[pipeline] depth_correction" in out


@pytest.mark.parametrize(
    ("content", "extra", "code", "message"),
    [
        ("1,1\n2,2\n", [], 1, "distinct"),  # too few distances for a cubic
        ("a,b\nx,y\n", [], 2, "not numbers"),
        ("", [], 2, "no rows"),
        ("1,2,3,4\n", [], 2, "expected true_m"),
        ("1,1\n2,2\n3,3\n4,4\n", ["--weighted"], 2, "standard deviation"),
    ],
)
def test_bad_pairs(tmp_path, capsys, content, extra, code, message):
    table = tmp_path / "pairs.csv"
    table.write_text(content)
    assert main(["fit-depth", "--pairs", str(table)] + extra) == code
    assert message in capsys.readouterr().err


def test_bad_captures(tmp_path, capsys):
    assert main(["fit-depth"]) == 2
    assert "either --wall" in capsys.readouterr().err
    assert main(["fit-depth", "--wall", "one", str(tmp_path)]) == 2
    assert "must be a number" in capsys.readouterr().err
    assert main(["fit-depth", "--wall", "1.0", str(tmp_path / "missing.npy")]) == 2
    assert "expected a recording folder or a .npy" in capsys.readouterr().err
    assert main(["fit-depth", "--wall", "1.0", str(tmp_path)]) == 2
    assert "no readable depth stream" in capsys.readouterr().err
    np.save(tmp_path / "empty.npy", np.zeros((4, 5, 6)))
    assert main(["fit-depth", "--wall", "1.0", str(tmp_path / "empty.npy")]) == 2
    assert "no valid depth" in capsys.readouterr().err
    np.save(tmp_path / "flat.npy", np.zeros(7))
    assert main(["fit-depth", "--wall", "1.0", str(tmp_path / "flat.npy")]) == 2
    assert "(H, W)" in capsys.readouterr().err
    assert main(["fit-depth", "--pairs", str(tmp_path / "none.csv"), "--roi", "0"]) == 2
