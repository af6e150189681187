"""``gaze-robot install-plugin`` into a temporary settings folder, checked in a fresh interpreter like Pupil's."""

from __future__ import annotations

import json
import subprocess
import sys
import sysconfig
from pathlib import Path

import pytest

from pupil_plugin.cli import main
from pupil_plugin.install_plugin_cli import PUPIL_SHIPPED, plugins_dir
from pupil_plugin.loader_template import DEPS_DIR, LOADER_FILE, PLUGIN_CLASSES, loader_source

REPO = Path(__file__).resolve().parents[1]
TESTS = Path(__file__).resolve().parent

# Pupil's world and eye processes: our stand-ins for Pupil's modules, Pupil's own loader on the plugins folder.
# -S keeps site-packages' .pth files (our editable install) out; numpy, cv2, zmq, msgpack come from there by path,
# as Pupil's own copies would.
PROBE = r"""
import json, sys
sys.path[:0] = [{tests!r}]
sys.path += {site!r}
import pupil_host
pupil_host.install()
import plugin
found = plugin.import_runtime_plugins({plugins!r})
import pupil_plugin, numpy, cv2
print(json.dumps({{"classes": sorted(c.__name__ for c in found), "package": pupil_plugin.__file__,
                  "numpy": numpy.__file__, "cv2": cv2.__file__, "tomllib": "tomllib" in sys.modules}}))
"""


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    settings = tmp_path_factory.mktemp("pupil_capture_settings")
    code = main(["install-plugin", "--settings-dir", str(settings), "--source", str(REPO), "--no-deps", "--offline"])
    assert code == 0
    return settings / "plugins"


def probe(plugins: Path, cwd: Path) -> dict:
    site = sorted({sysconfig.get_paths()["purelib"], sysconfig.get_paths()["platlib"]})
    code = PROBE.format(tests=str(TESTS), site=site, plugins=str(plugins))
    out = subprocess.run([sys.executable, "-S", "-c", code], cwd=cwd, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_the_loader_makes_the_installed_package_importable_without_shadowing_pupil(installed, tmp_path):
    assert (installed / LOADER_FILE).is_file() and (installed / DEPS_DIR / "pupil_plugin").is_dir()
    assert not [name for name in PUPIL_SHIPPED if (installed / DEPS_DIR / name).exists()]
    result = probe(installed, tmp_path)
    expected = sorted(name for names in PLUGIN_CLASSES.values() for name in names)
    assert result["classes"] == expected
    assert result["package"].startswith(str(installed / DEPS_DIR))  # ours from the deps folder…
    assert not result["numpy"].startswith(str(installed)) and not result["cv2"].startswith(str(installed))  # …theirs


def test_loader_text_names_the_version_and_appends(installed):
    text = (installed / LOADER_FILE).read_text()
    assert "version 0." in text and "_sys.path.append(_DEPS)" in text and "insert" not in text
    compile(loader_source(version="1.2.3"), LOADER_FILE, "exec")


def test_dry_run_uninstall_and_default_folders(tmp_path, capsys):
    assert main(["install-plugin", "--settings-dir", str(tmp_path), "--dry-run", "--realsense",
                 "--python-version", "3.9"]) == 0
    out = capsys.readouterr().out
    assert "eclipse-zenoh" in out and "pyrealsense2" in out and "--only-binary=:all:" in out and "--no-deps" in out
    assert not (tmp_path / "plugins").exists()
    (tmp_path / "plugins" / DEPS_DIR).mkdir(parents=True)
    (tmp_path / "plugins" / LOADER_FILE).write_text("#")
    assert main(["install-plugin", "--settings-dir", str(tmp_path), "--uninstall"]) == 0
    assert list((tmp_path / "plugins").iterdir()) == []
    assert plugins_dir("player", None) == Path.home() / "pupil_player_settings" / "plugins"


def test_a_failing_pip_writes_no_loader(tmp_path):
    code = main(["install-plugin", "--settings-dir", str(tmp_path), "--source", str(tmp_path / "nothing"),
                 "--no-deps", "--offline"])
    assert code == 1 and not (tmp_path / "plugins" / LOADER_FILE).exists()


@pytest.mark.parametrize("app", ["capture", "player"])
def test_the_closing_advice_matches_what_pupil_does(tmp_path, capsys, monkeypatch, app):
    import pupil_plugin.install_plugin_cli as cli

    monkeypatch.setattr(cli.subprocess, "run", lambda command: subprocess.CompletedProcess(command, 0))
    assert main(["install-plugin", "--app", app, "--settings-dir", str(tmp_path), "--no-deps", "--offline"]) == 0
    advice = capsys.readouterr().out.strip().splitlines()[-1]
    assert "switch on 'Gaze Robot Control'" in advice
    # v3.6 eye processes start the detectors found in the plugins folder themselves (launchables/eye.py); there is
    # no per-eye detector list to switch anything on in
    assert "detector list" not in advice
    assert ("Each eye window runs 'Gaze Robot eye openness' by itself" in advice) == (app == "capture")


def test_a_settings_folder_that_does_not_exist_is_refused(tmp_path, capsys):
    missing = tmp_path / "pupil" / "capture_settings"
    for extra in ([], ["--dry-run"]):
        assert main(["install-plugin", "--settings-dir", str(missing), "--no-deps", "--offline", *extra]) == 2
        err = capsys.readouterr().err
        assert f"{missing} does not exist: start Pupil Capture once" in err
    assert not (tmp_path / "pupil").exists()
    (tmp_path / "afile").write_text("x")
    assert main(["install-plugin", "--settings-dir", str(tmp_path / "afile"), "--no-deps", "--offline"]) == 2
    assert "is not a folder" in capsys.readouterr().err
    (tmp_path / "settings").mkdir()
    (tmp_path / "settings" / "plugins").write_text("x")
    assert main(["install-plugin", "--settings-dir", str(tmp_path / "settings"), "--no-deps", "--offline"]) == 2
    assert "plugins is not a folder" in capsys.readouterr().err


def test_the_default_folder_works_once_pupil_has_started(tmp_path, capsys, monkeypatch):
    import pupil_plugin.install_plugin_cli as cli

    monkeypatch.setenv("HOME", str(tmp_path))
    monkeypatch.setattr(cli.subprocess, "run", lambda command: subprocess.CompletedProcess(command, 0))
    assert main(["install-plugin", "--app", "player", "--no-deps", "--offline"]) == 2
    assert "pupil_player_settings does not exist: start Pupil Player once" in capsys.readouterr().err
    (tmp_path / "pupil_player_settings").mkdir()  # what Pupil Player creates at its first start
    assert main(["install-plugin", "--app", "player", "--no-deps", "--offline"]) == 0
    assert (tmp_path / "pupil_player_settings" / "plugins" / LOADER_FILE).is_file()
