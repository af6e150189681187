"""``gaze-robot fit-depth``: fit the depth correction polynomial (thesis Eq. 4.1) from captures of a wall.

Capture a flat wall square-on to the camera at a few known distances (the thesis used 0.75 … 2.75 m, every 0.5 m,
100 frames each), then::

    gaze-robot fit-depth --wall 0.75 rec_075 --wall 1.25 rec_125 ... --out depth_correction.toml

Each ``--wall DISTANCE SOURCE`` is one capture: ``SOURCE`` is a Pupil recording folder holding a depth stream
(``depth.pldata``, as the plugin records it), or a ``.npy`` array of depth frames, (H, W) or (F, H, W), in metres
(float) or depth units (integers, ``--depth-unit`` metres each). The central region of every frame is averaged
over the valid depth (``--roi``, ``--range``), as the thesis did for its Table 1. Alternatively ``--pairs FILE``
reads a CSV of ``true_m,measured_m[,std_m]`` rows (a header line is allowed).

The fit maps measured depth to true depth; the table of residuals is printed and the coefficients are written
as a TOML snippet (``[depth_correction]``, ``coefficients`` highest power first) to ``--out`` or stdout. The
replay config takes that snippet as it is (pasted, or named by ``[pipeline] depth_correction``); the printed
coefficient line is what the Capture/Player menu's "Depth polynomial" field takes.
"""

from __future__ import annotations

import argparse
import csv
import math
import re
import sys
from pathlib import Path

#: Exit codes: 0 fitted, 1 the captures cannot determine the polynomial, 2 an input is unusable (the ``--out`` file
#: included: an existing one is kept unless ``--force``; checked before the captures are read), 3 the fit could not
#: be written (it is printed all the same).
EXIT_OK, EXIT_NO_FIT, EXIT_BAD_INPUT, EXIT_WRITE_FAILED = 0, 1, 2, 3
#: A TOML table name as ``--section`` may give it: bare keys (letters, digits, ``_``, ``-``), dotted for a sub-table.
_TOML_TABLE = re.compile(r"[A-Za-z0-9_-]+(\.[A-Za-z0-9_-]+)*")


def _toml_table(value: str) -> str:
    if not _TOML_TABLE.fullmatch(value):
        raise argparse.ArgumentTypeError(f"must be a TOML table name (letters, digits, _ and -, parts joined by "
                                         f"'.'), got {value!r}")
    return value


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--wall", nargs=2, action="append", default=[], metavar=("DISTANCE_M", "SOURCE"),
                        help="a capture of the wall at a known distance: recording folder or .npy depth frames")
    parser.add_argument("--pairs", metavar="CSV", help="rows of true_m,measured_m[,std_m] instead of captures")
    parser.add_argument("--degree", type=int, default=3, help="polynomial degree (default: %(default)s, thesis)")
    parser.add_argument("--weighted", action="store_true",
                        help="weigh each distance by 1/std² (maximum likelihood; default: all alike)")
    parser.add_argument("--roi", type=float, default=0.5,
                        help="central fraction of the frame used (default: %(default)s)")
    parser.add_argument("--range", type=float, nargs=2, default=(0.7, 3.5), metavar=("MIN_M", "MAX_M"),
                        help="valid measured depth (default: 0.7 3.5, thesis §3.2.2)")
    parser.add_argument("--depth-unit", type=float, default=0.001,
                        help="metres per unit of integer .npy depth (default: %(default)s)")
    parser.add_argument("--section", type=_toml_table, default="depth_correction",
                        help="TOML table name (default: %(default)s)")
    parser.add_argument("-o", "--out", help="write the TOML snippet here (default: print it); an existing file is "
                                            "refused unless --force")
    parser.add_argument("--force", action="store_true", help="replace the --out file if it exists")


class _BadInput(Exception):
    pass


def _check_out(path: Path, *, overwrite: bool) -> None:
    """Refuse an ``--out`` the snippet could not be written to, before any capture is read."""
    from pupil_plugin.core.output_file import output_file_problem

    problem = output_file_problem(path, overwrite=overwrite)
    if problem:
        raise _BadInput(f"--out {problem}" + (" (--force replaces it)" if path.is_file() and not overwrite else ""))


def _frames_of(source: str, depth_unit_m: float, notes: list[str]):
    """Depth frames (F, H, W) float metres of one capture; a damaged recorded frame is left out with a note."""
    import numpy as np

    path = Path(source)
    if path.is_dir():
        from pupil_plugin.recording.depth import DepthReader

        try:
            with_reader = DepthReader(path)
        except (FileNotFoundError, ValueError) as exc:
            raise _BadInput(f"{source}: no readable depth stream ({exc})") from exc
        from pupil_plugin.recording.problems import DecodeError

        frames, damaged = [], []
        for i in range(len(with_reader)):
            try:
                frames.append(with_reader.depth_m(i))
            except DecodeError:
                damaged.append(i)
        if damaged:
            notes.append(f"{source}: left out {len(damaged)} damaged depth frame(s) (record {damaged[0]}"
                         + (" and others" if len(damaged) > 1 else "") + f"), kept {len(frames)}")
        if not frames:
            raise _BadInput(f"{source}: the depth stream is empty" + (" once its damaged frames are left out"
                                                                       if damaged else ""))
        return np.stack(frames)
    if path.suffix != ".npy" or not path.is_file():
        raise _BadInput(f"{source}: expected a recording folder or a .npy file")
    try:
        array = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as exc:
        raise _BadInput(f"{source}: cannot read ({exc})") from exc
    if array.ndim not in (2, 3) or array.size == 0:
        raise _BadInput(f"{source}: depth must be (H, W) or (F, H, W), got {array.shape}")
    if np.issubdtype(array.dtype, np.integer):
        return array.astype(np.float64) * depth_unit_m
    if np.issubdtype(array.dtype, np.floating):
        return array.astype(np.float64)
    raise _BadInput(f"{source}: depth of dtype {array.dtype} is neither metres nor units")


def _read_pairs(path: str):
    rows = []
    try:
        with open(path, newline="", encoding="utf-8") as fh:
            for line_number, row in enumerate(csv.reader(fh), start=1):
                if not row or not "".join(row).strip() or row[0].lstrip().startswith("#"):
                    continue
                try:
                    values = [float(v) for v in row]
                except ValueError:
                    if line_number == 1:
                        continue  # a header
                    raise _BadInput(f"{path}:{line_number}: not numbers: {row}") from None
                if len(values) not in (2, 3):
                    raise _BadInput(f"{path}:{line_number}: expected true_m,measured_m[,std_m], got {row}")
                if not all(math.isfinite(v) for v in values):
                    raise _BadInput(f"{path}:{line_number}: not finite numbers: {row}")
                if len(values) == 3 and values[2] < 0:
                    raise _BadInput(f"{path}:{line_number}: std_m must be >= 0, got {row[2]}")
                rows.append(values + [float("nan")] * (3 - len(values)))
    except OSError as exc:
        raise _BadInput(f"{path}: {exc}") from exc
    except UnicodeDecodeError as exc:
        raise _BadInput(f"{path}: not a UTF-8 text file ({exc.reason} at byte {exc.start})") from None
    if not rows:
        raise _BadInput(f"{path}: no rows")
    return rows


def _captures(args, notes: list[str]) -> list[list[float]]:
    from pupil_plugin.core.depth_correction import wall_statistics

    rows = []
    for distance, source in args.wall:
        try:
            true_m = float(distance)
        except ValueError:
            raise _BadInput(f"--wall {distance} {source}: the distance must be a number of metres") from None
        stats = wall_statistics(_frames_of(source, args.depth_unit, notes), roi_fraction=args.roi,
                                min_m=args.range[0], max_m=args.range[1])
        if not stats:
            raise _BadInput(f"{source}: no valid depth in the central {args.roi:.0%} of the frames")
        rows.append([true_m, stats.mean_m, stats.std_m])
    return rows


def run(args) -> int:
    import numpy as np

    from pupil_plugin.core.depth_correction import fit_depth_correction
    from pupil_plugin.plugin_settings import depth_coefficients_text

    if bool(args.wall) == bool(args.pairs):
        print("fit-depth: give either --wall captures or --pairs, not both or neither", file=sys.stderr)
        return EXIT_BAD_INPUT
    if not 0 < args.roi <= 1 or not 0 <= args.range[0] < args.range[1] or not args.depth_unit > 0:
        print("fit-depth: --roi must be in (0, 1], --range MIN < MAX, --depth-unit > 0", file=sys.stderr)
        return EXIT_BAD_INPUT
    notes: list[str] = []
    try:
        if args.out:
            _check_out(Path(args.out), overwrite=args.force)
        rows = _read_pairs(args.pairs) if args.pairs else _captures(args, notes)
    except _BadInput as exc:
        print(f"fit-depth: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    true_m, measured_m, std_m = (np.array(column) for column in zip(*rows))
    if args.weighted and not np.all(np.isfinite(std_m)):
        print("fit-depth: --weighted needs a standard deviation for every distance", file=sys.stderr)
        return EXIT_BAD_INPUT
    try:
        fit = fit_depth_correction(true_m, measured_m, degree=args.degree, std_m=std_m if args.weighted else None)
    except ValueError as exc:
        print(f"fit-depth: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    for note in notes:
        print(f"fit-depth: note: {note}", file=sys.stderr)
    if not fit:
        print(f"fit-depth: {fit.reason}", file=sys.stderr)
        return EXIT_NO_FIT

    print(f"{'true mm':>9} {'measured mm':>12} {'std mm':>7} {'corrected mm':>13} {'residual mm':>12}")
    for t, m, s, c, r in zip(fit.true_m, fit.measured_m, std_m, fit.corrected_m, fit.residuals_m):
        std = f"{s * 1000:7.1f}" if np.isfinite(s) else f"{'-':>7}"
        print(f"{t * 1000:9.1f} {m * 1000:12.1f} {std} {c * 1000:13.1f} {r * 1000:12.2f}")
    print(f"RMS residual {fit.rms_m * 1000:.2f} mm; corrected = polyval(coefficients, measured), metres "
          "(for the plugin menu's Depth polynomial field):")
    print("  " + depth_coefficients_text(fit.correction.coefficients))
    comment = (f"fitted by gaze-robot fit-depth from {len(rows)} distances "
               f"({fit.true_m.min():.2f}-{fit.true_m.max():.2f} m), RMS residual {fit.rms_m * 1000:.2f} mm")
    snippet = fit.correction.to_toml(section=args.section, comment=comment)
    if args.out:
        from pupil_plugin.core.output_file import OutputFileError, write_output_file

        try:
            write_output_file(args.out, snippet, overwrite=args.force)
        except OutputFileError as exc:
            print(f"fit-depth: {exc}", file=sys.stderr)
            return EXIT_WRITE_FAILED
        print(f"wrote {args.out}")
        if args.section == "depth_correction":
            print("a replay config takes it pasted as it is, or named as [pipeline] depth_correction = \"<file>\"")
    else:
        print(snippet, end="")
    return EXIT_OK
