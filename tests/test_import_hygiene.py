"""Core modules must not pull in host libraries: the core runs in Pupil, in replay and in tests alike."""

from __future__ import annotations

import json
import pkgutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ("shared", "pupil_plugin", "robot_daemon")

#: Modules that are allowed to touch hosts (Zenoh, ctypes, Pupil, pyglui, RealSense). Everything else is core.
EDGE_MODULES = {
    "shared.transport",
    "pupil_plugin.cli",
}
EDGE_PREFIXES = (
    "robot_daemon.kinova",
)

FORBIDDEN = ("zenoh", "ctypes", "pyglui", "pyrealsense2", "plugin", "zmq_tools", "file_methods",
             "pupil_detector_plugins", "video_capture", "camera_models", "glfw", "OpenGL", "zmq")


def _all_modules() -> list[str]:
    names = []
    for package in PACKAGES:
        names.append(package)
        for info in pkgutil.walk_packages([str(REPO / package)], prefix=f"{package}."):
            names.append(info.name)
    return sorted(names)


def _is_edge(name: str) -> bool:
    if name in EDGE_MODULES or name.startswith(EDGE_PREFIXES):
        return True
    # Host adapters are named for their host; the CLI subcommand modules are edges too.
    leaf = name.rsplit(".", 1)[-1]
    return leaf.endswith(("_plugin", "_source", "_link")) or leaf in {"service", "main", "systemd_notify"} or \
        leaf.startswith("cli")


CORE_MODULES = [m for m in _all_modules() if not _is_edge(m)]


def test_there_is_a_core():
    assert "shared.geometry" in CORE_MODULES


@pytest.mark.parametrize("module", CORE_MODULES)
def test_core_module_imports_no_host_library(module):
    code = (
        "import importlib, json, sys\n"
        f"importlib.import_module({module!r})\n"
        f"bad = sorted(m for m in sys.modules if m.split('.')[0] in {FORBIDDEN!r})\n"
        "print(json.dumps(bad))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    loaded = json.loads(out.stdout.strip().splitlines()[-1])
    assert loaded == [], f"{module} loaded host modules {loaded}"
