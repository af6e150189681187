"""Where a command may write the one file it produces (a blink profile, a depth-correction snippet).

Checked before the work, so that minutes of fitting are not lost to a typo in the path: refused are a folder, a file
in a folder that does not exist or is not writable, and an existing file unless the caller allows replacing it (a
profile fitted from a long calibration session is not replaced by accident). The file is written beside its place and
then renamed over it, so a write that fails (a full disk) keeps the old file, and the check (a writable folder)
is exactly what that write needs.
"""

from __future__ import annotations

import os
from pathlib import Path

__all__ = ["OutputFileError", "output_file_problem", "write_output_file"]


class OutputFileError(Exception):
    """The output file cannot be written; the message names the path and why."""


def output_file_problem(path, *, overwrite: bool = False) -> str:
    """Why ``path`` cannot take the output ("" if it can), naming the path."""
    path = Path(path)
    if path.is_dir():
        return f"{path} is a folder; name a file in it"
    folder = path.parent
    if not folder.is_dir():
        return f"{path}: the folder {folder} does not exist"
    if not os.access(folder, os.W_OK | os.X_OK):
        return f"{path}: the folder {folder} is not writable"
    if path.exists() and not overwrite:
        return f"{path} already exists; choose another file or allow replacing it"
    return ""


def write_output_file(path, text: str, *, overwrite: bool = False) -> Path:
    """Write ``text`` (UTF-8) to ``path`` whole, or raise :class:`OutputFileError` (see :func:`output_file_problem`,
    or the write failed: then any old file is kept)."""
    problem = output_file_problem(path, overwrite=overwrite)
    if problem:
        raise OutputFileError(problem)
    path = Path(path)
    partial = path.with_name(f".{path.name}.partial")
    try:
        partial.write_text(text, encoding="utf-8")
        os.replace(partial, path)
    except OSError as exc:
        partial.unlink(missing_ok=True)
        raise OutputFileError(f"cannot write {path}: {exc.strerror or exc}") from exc
    return path
