"""``gaze-robot install-plugin``: put the plugin into Pupil Capture's (or Player's) plugins folder.

Pupil runs its plugins in its own Python (a frozen 3.11 for the v3.6 bundle, your venv when run from source), so
the package is installed *for* it, beside a thin loader (``pupil_plugin.loader_template``)::

    <settings dir>/plugins/gaze_robot_control.py     the loader
    <settings dir>/plugins/gaze_robot_deps/          pip install --target: this package, eclipse-zenoh, tomli,
                                                     zstandard (depth recordings)
                                                     (and pyrealsense2 with --realsense)

Everything goes in with ``--no-deps``: Pupil's own numpy (1.26), OpenCV (4.8), pyzmq and msgpack are used, never a
second copy (the loader appends the folder to ``sys.path``, and the installer refuses a deps folder that holds one
of them). Binary wheels are chosen for ``--python-version`` (3.11 by default, the bundle's) on this machine's
platform. Settings folders: the bundle's ``~/pupil_capture_settings`` / ``~/pupil_player_settings``; from source
``<pupil repo>/capture_settings`` / ``player_settings`` (pass it with ``--settings-dir``). Pupil creates that folder
the first time it starts; one that does not exist is refused (Pupil would never look there).

Exit codes: 0 installed (or removed, or printed with ``--dry-run``), 1 pip failed or the deps folder holds a copy of
a package Pupil ships, 2 the settings folder does not exist or cannot take a ``plugins`` folder (nothing was run).
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
from importlib import metadata
from pathlib import Path

from pupil_plugin.loader_template import DEPS_DIR, LOADER_FILE, loader_source

#: Third-party packages the plugin needs that Pupil does not ship (requirement strings as in setup.cfg).
EXTRA_REQUIREMENTS = ("eclipse-zenoh>=1.9,<2", "tomli>=2.0", "zstandard>=0.22")
REALSENSE_REQUIREMENT = "pyrealsense2>=2.54"
#: Top-level modules Pupil ships; a copy of any in the deps folder would shadow or clash with Pupil's.
PUPIL_SHIPPED = ("numpy", "cv2", "zmq", "msgpack", "scipy", "sklearn", "av", "pyglui", "glfw", "OpenGL",
                 "ndsi", "pupil_detectors", "pye3d", "uvc", "pupil_apriltags")
DISTRIBUTION = "gaze-robot-control"
_DEFAULT_DIRS = {"capture": "pupil_capture_settings", "player": "pupil_player_settings"}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--app", choices=sorted(_DEFAULT_DIRS), default="capture",
                        help="which Pupil application (default capture)")
    parser.add_argument("--settings-dir", type=Path, default=None,
                        help="Pupil's settings folder, created when Pupil first starts (default "
                             "~/pupil_capture_settings or ~/pupil_player_settings; from source: "
                             "<pupil repo>/capture_settings)")
    parser.add_argument("--source", default=None,
                        help="what to install: a checkout of gaze-robot-control, a wheel or a requirement "
                             "(default: this checkout when run from one, else gaze-robot-control==<this version>)")
    parser.add_argument("--realsense", action="store_true", help="also install pyrealsense2 (RealSense source)")
    parser.add_argument("--python-version", default="3.11", help="Pupil's Python version (default 3.11)")
    parser.add_argument("--no-deps", action="store_true",
                        help="install only this package, not eclipse-zenoh / tomli (they are there already)")
    parser.add_argument("--offline", action="store_true",
                        help="no package index: build from --source with what this environment has")
    parser.add_argument("--uninstall", action="store_true", help="remove the loader and the deps folder")
    parser.add_argument("--dry-run", action="store_true", help="print the commands, change nothing")


def settings_folder(app: str, settings_dir: Path | None) -> Path:
    """The settings folder: ``settings_dir``, or the bundle's default for ``app``."""
    base = settings_dir if settings_dir is not None else Path.home() / _DEFAULT_DIRS[app]
    return Path(base).expanduser()


def plugins_dir(app: str, settings_dir: Path | None) -> Path:
    return settings_folder(app, settings_dir) / "plugins"


def check_settings_folder(app: str, settings_dir: Path | None) -> Path:
    """The plugins folder inside an existing settings folder.

    Pupil creates its settings folder the first time it starts; a folder that does not exist is a wrong path (a
    Pupil clone elsewhere, a typo), where Pupil would never look for the plugin.

    Raises
    ------
    ValueError
        The settings folder does not exist or is not a folder, or its ``plugins`` is not a folder.
    """
    settings = settings_folder(app, settings_dir)
    if not settings.exists():
        raise ValueError(f"the settings folder {settings} does not exist: start Pupil {app.capitalize()} once, or "
                         "pass the folder it created with --settings-dir")
    if not settings.is_dir():
        raise ValueError(f"the settings folder {settings} is not a folder")
    plugins = settings / "plugins"
    if plugins.exists() and not plugins.is_dir():
        raise ValueError(f"{plugins} is not a folder (Pupil loads plugins from the folder of that name)")
    return plugins


def default_source() -> str:
    """This checkout (when the package runs from one), else the released distribution of this version."""
    root = Path(__file__).resolve().parents[1]
    if (root / "setup.cfg").is_file() and (root / "pupil_plugin").is_dir():
        return str(root)
    return f"{DISTRIBUTION}=={metadata.version(DISTRIBUTION)}"


def pip_commands(target: Path, args) -> list[list[str]]:
    """The ``pip install --target`` commands (ours first, then the extra dependencies)."""
    base = [sys.executable, "-m", "pip", "install", "--target", str(target), "--upgrade", "--no-deps",
            "--disable-pip-version-check"]
    if args.offline:
        base += ["--no-index", "--no-build-isolation"]
    commands = [base + [args.source or default_source()]]
    extras = [] if args.no_deps else list(EXTRA_REQUIREMENTS)
    if args.realsense:
        extras.append(REALSENSE_REQUIREMENT)
    if extras:
        here = f"{sys.version_info.major}.{sys.version_info.minor}"
        binary = [] if args.python_version == here else ["--python-version", args.python_version,
                                                         "--only-binary=:all:"]
        commands.append(base + binary + extras)
    return commands


def shadowing(target: Path) -> list[str]:
    """Modules in the deps folder that Pupil ships itself."""
    return sorted(name for name in PUPIL_SHIPPED if (target / name).exists() or (target / f"{name}.py").exists())


def _version_of(target: Path) -> str:
    for info in target.glob("gaze_robot_control-*.dist-info"):
        return info.name[:-len(".dist-info")].split("-")[1]
    return "unknown"


def run(args) -> int:
    try:
        plugins = check_settings_folder(args.app, args.settings_dir)
    except ValueError as exc:
        print(f"install-plugin: {exc}", file=sys.stderr)
        return 2
    target, loader = plugins / DEPS_DIR, plugins / LOADER_FILE
    if args.uninstall:
        for path in (loader, target):
            print(f"remove {path}")
            if not args.dry_run:
                shutil.rmtree(path, ignore_errors=True) if path.is_dir() else path.unlink(missing_ok=True)
        return 0
    commands = pip_commands(target, args)
    for command in commands:
        print("$ " + " ".join(command))
    if args.dry_run:
        print(f"write {loader}")
        return 0
    try:
        plugins.mkdir(exist_ok=True)  # the settings folder exists (checked): only plugins/ may be new
    except OSError as exc:
        print(f"install-plugin: cannot create {plugins}: {exc.strerror or exc}", file=sys.stderr)
        return 2
    for command in commands:
        result = subprocess.run(command)
        if result.returncode != 0:
            print(f"install-plugin: pip failed ({result.returncode}); nothing written to {loader}", file=sys.stderr)
            return 1
    clashes = shadowing(target)
    if clashes:
        print(f"install-plugin: {target} holds {', '.join(clashes)}, which Pupil ships itself; remove them "
              "(or the folder) and install again", file=sys.stderr)
        return 1
    loader.write_text(loader_source(version=_version_of(target)), encoding="utf-8")
    print(f"installed: {loader}\n           {target}")
    print("Start Pupil " + args.app.capitalize() + " (restart it if it is running), open the Plugin Manager and "
          "switch on 'Gaze Robot Control'."
          + (" Each eye window runs 'Gaze Robot eye openness' by itself (Pupil starts the detectors it finds in "
             "the plugins folder)." if args.app == "capture" else ""))
    return 0
