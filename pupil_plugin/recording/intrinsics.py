"""``<camera>.intrinsics``: Pupil's camera intrinsics file (``camera_models.Camera_Model.save``).

Byte format: one msgpack map (``use_bin_type=True``) ``{"version": 1, "(w, h)": entry, ...}`` with one entry per
resolution, keyed by ``str((width, height))`` — Pupil reads every key but ``"version"`` back with
``ast.literal_eval`` and looks it up by the tuple, so no other key may appear. An entry is ``{"camera_matrix": 3×3
nested list, "dist_coefs": [[k1, k2, p1, p2, k3, ...]], "resolution": [w, h], "cam_type": "radial" | "fisheye" |
"dummy"}``. Files with ``version < 1`` are renamed away by Pupil as deprecated. Saving merges into an existing file,
as Pupil's ``save`` does, so other resolutions survive.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import msgpack

from ..core.camera import CameraIntrinsics
from .problems import Damage, DecodeError

__all__ = [
    "INTRINSICS_SUFFIX",
    "INTRINSICS_VERSION",
    "intrinsics_file_name",
    "resolution_key",
    "IntrinsicsFile",
    "read_intrinsics",
    "save_intrinsics",
]

INTRINSICS_SUFFIX = ".intrinsics"
#: ``camera_models.__version__`` in Pupil 3.x.
INTRINSICS_VERSION = 1
_KEY_RE = re.compile(r"^\(\s*(\d+)\s*,\s*(\d+)\s*\)$")


def intrinsics_file_name(camera_name: str) -> str:
    """File name Pupil uses for a camera: spaces become underscores (``"Pupil Cam1 ID2"`` → ``Pupil_Cam1_ID2``)."""
    return camera_name.replace(" ", "_") + INTRINSICS_SUFFIX


def resolution_key(width: int, height: int) -> str:
    """``(1280, 720)`` → ``"(1280, 720)"``, the key Pupil writes (``str`` of a tuple)."""
    return str((int(width), int(height)))


@dataclass(frozen=True)
class IntrinsicsFile:
    """The usable entries of one ``.intrinsics`` file.

    ``by_size`` maps ``(width, height)`` to :class:`CameraIntrinsics`; entries we cannot use (fisheye, malformed)
    are listed in ``damage`` instead.
    """

    path: Path
    version: int
    by_size: dict
    damage: tuple[Damage, ...] = ()

    def get(self, width: int, height: int) -> CameraIntrinsics | None:
        return self.by_size.get((int(width), int(height)))


def _load_raw(path: Path) -> dict:
    try:
        with open(path, "rb") as fh:
            data = msgpack.unpack(fh, raw=False, strict_map_key=False)
    except (ValueError, msgpack.UnpackException) as exc:
        raise DecodeError(f"{path.name} is not a msgpack intrinsics file: {exc}") from None
    if not isinstance(data, dict):
        raise DecodeError(f"{path.name} must hold a msgpack map, got {type(data).__name__}")
    return data


def read_intrinsics(path) -> IntrinsicsFile:
    """Read a Pupil ``.intrinsics`` file.

    Raises
    ------
    FileNotFoundError
        When ``path`` does not exist.
    DecodeError
        When the file is not a msgpack map, or has no integer ``version`` ≥ 1 (Pupil uses such a file once, then
        renames it).
    """
    path = Path(path)
    data = _load_raw(path)
    version = data.get("version")
    if isinstance(version, bool) or not isinstance(version, int):
        raise DecodeError(f"{path.name} has no integer 'version' (got {version!r})")
    if version < INTRINSICS_VERSION:
        raise DecodeError(f"{path.name} has deprecated version {version}: Pupil still uses its entries for the "
                          f"session, renames it to {path.name}.deprecated.v{version} and asks to recalculate them")
    by_size, damage = {}, []
    for key, entry in data.items():
        if key == "version":
            continue
        match = _KEY_RE.match(key) if isinstance(key, str) else None
        if match is None:
            damage.append(Damage(path.name, f"key {key!r} is not a resolution like '(1280, 720)'; skipped"))
            continue
        size = (int(match.group(1)), int(match.group(2)))
        if not isinstance(entry, dict):
            damage.append(Damage(path.name, f"entry {key} is a {type(entry).__name__}, not a map; skipped"))
            continue
        # Pupil takes the resolution from the key; "resolution" inside the entry is informational.
        try:
            by_size[size] = CameraIntrinsics.from_pupil({**entry, "resolution": list(size)})
        except ValueError as exc:
            damage.append(Damage(path.name, f"entry {key} skipped: {exc}"))
    return IntrinsicsFile(path=path, version=version, by_size=by_size, damage=tuple(damage))


def save_intrinsics(rec_dir, camera_name: str, intrinsics: CameraIntrinsics) -> Path:
    """Write ``intrinsics`` into ``<rec_dir>/<camera_name>.intrinsics`` as Pupil does; returns the path.

    Other resolutions already in the file are kept (Pupil's ``Camera_Model.save`` merges the same way); a file that
    is not a readable intrinsics file is replaced.
    """
    if not isinstance(intrinsics, CameraIntrinsics):
        raise ValueError(f"intrinsics must be a CameraIntrinsics, got {type(intrinsics).__name__}")
    path = Path(rec_dir) / intrinsics_file_name(camera_name)
    try:
        data = _load_raw(path)
    except (FileNotFoundError, DecodeError):
        data = {}
    data = {key: value for key, value in data.items() if key == "version" or
            (isinstance(key, str) and _KEY_RE.match(key))}
    data["version"] = INTRINSICS_VERSION
    data[resolution_key(intrinsics.width, intrinsics.height)] = intrinsics.to_pupil()
    with open(path, "wb") as fh:
        msgpack.pack(data, fh, use_bin_type=True)
    return path
