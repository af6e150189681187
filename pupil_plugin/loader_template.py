"""The thin loader ``gaze-robot install-plugin`` writes into Pupil's plugins folder.

Pupil imports every ``.py`` file in ``<user dir>/plugins`` in the world process and in both eye processes, and keeps
the ``Plugin`` subclasses it finds in the module's namespace. The loader does two things only:

1. appends the sibling folder ``gaze_robot_deps/`` (our package and the few dependencies Pupil does not ship, put
   there by ``pip install --target``) to ``sys.path`` — *appends*, so Pupil's own numpy, OpenCV, pyzmq and msgpack
   always win over anything of the same name — and, for a frozen bundle that lacks ``tomllib`` (PyInstaller keeps
   only the standard-library modules Pupil itself imports), aliases ``tomli`` to it;
2. imports our plugin classes, so Pupil finds them: each process keeps its own (the eye processes the
   ``PupilDetectorPlugin``, world and Player the others).

Importing it has no other side effect. Pupil scans ``gaze_robot_deps/`` too, as an inert namespace package.
"""

from __future__ import annotations

__all__ = ["LOADER_FILE", "DEPS_DIR", "PLUGIN_CLASSES", "loader_source"]

LOADER_FILE = "gaze_robot_control.py"
DEPS_DIR = "gaze_robot_deps"
#: module → the classes the loader exposes to Pupil
PLUGIN_CLASSES = {
    "pupil_plugin.capture_plugin": ("Gaze_Robot_Control",),
    "pupil_plugin.player_plugin": ("Gaze_Robot_Player",),
    "pupil_plugin.eye_plugin": ("Gaze_Robot_Eye_Openness",),
    "pupil_plugin.realsense_source": ("RealSense_Source", "RealSense_Manager"),
}

_TEMPLATE = '''"""Gaze Robot Control for Pupil Capture and Player, version {version}.

Written by `gaze-robot install-plugin`; see install.md of gaze-robot-control. Uninstall with
`gaze-robot install-plugin --uninstall` (or delete this file and the folder {deps}/ beside it).
"""

import os as _os
import sys as _sys

_DEPS = _os.path.join(_os.path.dirname(_os.path.abspath(__file__)), "{deps}")
if _os.path.isdir(_DEPS) and _DEPS not in _sys.path:
    _sys.path.append(_DEPS)  # appended: what Pupil ships (numpy, cv2, zmq, msgpack ...) comes first

try:
    import tomllib as _tomllib  # noqa: F401
except ImportError:  # a frozen Pupil bundle may lack standard-library modules Pupil never imports
    import tomli as _tomllib

    _sys.modules["tomllib"] = _tomllib

{imports}
'''


def loader_source(*, version: str) -> str:
    """The loader file's text for package ``version``."""
    imports = "\n".join(f"from {module} import {', '.join(names)}  # noqa: F401"
                        for module, names in PLUGIN_CLASSES.items())
    return _TEMPLATE.format(version=version, deps=DEPS_DIR, imports=imports)
