"""Core modules must not pull in host libraries: the core runs in Pupil, in replay and in tests alike."""

from __future__ import annotations

import ast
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

#: Host libraries no core module may load, directly or through another module.
FORBIDDEN = ("zenoh", "pyglui", "pyrealsense2", "plugin", "zmq_tools", "file_methods",
             "pupil_detector_plugins", "video_capture", "camera_models", "glfw", "OpenGL", "zmq")
#: Modules a core module may not import itself. numpy >= 2.4 loads ctypes on import, so ctypes can only be
#: checked in the source.
FORBIDDEN_IN_SOURCE = FORBIDDEN + ("ctypes",)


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


def _source_path(module: str) -> Path:
    path = REPO / Path(*module.split("."))
    return path / "__init__.py" if path.is_dir() else path.with_suffix(".py")


@pytest.mark.parametrize("module", CORE_MODULES)
def test_core_module_source_imports_no_host_library(module):
    tree = ast.parse(_source_path(module).read_text(), filename=str(_source_path(module)))
    imported = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            imported.update(alias.name.split(".")[0] for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            imported.add(node.module.split(".")[0])
    assert not imported & set(FORBIDDEN_IN_SOURCE), f"{module} imports {sorted(imported & set(FORBIDDEN_IN_SOURCE))}"
