"""Where a command may write the one file it produces (a blink profile, a depth-correction snippet).

Checked before the work, so that minutes of fitting are not lost to a typo in the path: refused are a folder, a file
in a folder that does not exist or is not writable, and an existing file unless the caller allows replacing it (a
profile fitted from a long calibration session is not replaced by accident).
"""

from __future__ import annotations

import os
from pathlib import Path

__all__ = ["output_file_problem"]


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
