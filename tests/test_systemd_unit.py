"""The shipped systemd unit: the settings the daemon relies on, and ``systemd-analyze verify`` accepts it."""

from __future__ import annotations

import configparser
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

UNIT = Path(__file__).resolve().parents[1] / "robot_daemon" / "systemd" / "gaze-robot-daemon.service"


def service_settings() -> dict[str, list[str]]:
    """Every ``[Service]`` key with all its values (systemd allows repeated keys)."""
    settings: dict[str, list[str]] = {}
    section = None
    for raw in UNIT.read_text().splitlines():
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        if line.startswith("["):
            section = line
            continue
        if section == "[Service]":
            key, _, value = line.partition("=")
            settings.setdefault(key, []).append(value)
    return settings


def test_unit_declares_notify_watchdog_restart_and_a_dedicated_user():
    s = service_settings()
    assert s["Type"] == ["notify"] and s["NotifyAccess"] == ["main"]
    assert s["WatchdogSec"] == ["30s"] and s["Restart"] == ["on-failure"]
    assert s["RestartPreventExitStatus"] == ["2"]  # a bad config is not retried
    assert s["User"] == ["gaze-robot"] and s["Group"] == ["gaze-robot"] and s["DynamicUser"] == ["no"]
    assert s["SupplementaryGroups"] == ["plugdev"]
    assert s["KillMode"] == ["mixed"]  # SIGTERM to the daemon only: it stops the arm through its worker
    assert s["ExecStart"][0].split()[0].endswith("/gaze-robot-daemon") and "--config" in s["ExecStart"][0]


def test_unit_is_hardened():
    s = service_settings()
    for key, value in {"NoNewPrivileges": "yes", "ProtectSystem": "strict", "ProtectHome": "yes",
                       "PrivateTmp": "yes", "ProtectKernelTunables": "yes", "ProtectKernelModules": "yes",
                       "ProtectControlGroups": "yes", "RestrictNamespaces": "yes", "DevicePolicy": "closed",
                       "CapabilityBoundingSet": "", "IPAddressDeny": "any"}.items():
        assert s[key] == [value], key
    assert s["RestrictAddressFamilies"][0].split() == ["AF_UNIX", "AF_INET", "AF_INET6", "AF_NETLINK"]
    assert s["DeviceAllow"] == ["char-usb_device rw"]
    assert s["IPAddressAllow"] == ["localhost"]


def test_unit_parses_as_ini():
    parser = configparser.ConfigParser(strict=False, interpolation=None)
    parser.optionxform = str
    parser.read_string(UNIT.read_text())
    assert set(parser.sections()) == {"Unit", "Service", "Install"}
    assert parser["Install"]["WantedBy"] == "multi-user.target"


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze is not installed")
def test_systemd_analyze_verify_accepts_the_unit(tmp_path):
    # ExecStart must name an existing executable for verify to pass: point a copy at this interpreter.
    text = UNIT.read_text()
    exec_start = next(line for line in text.splitlines() if line.startswith("ExecStart="))
    arguments = exec_start.split(maxsplit=1)[1]
    copy = tmp_path / UNIT.name
    copy.write_text(text.replace(exec_start, f"ExecStart={sys.executable} -m robot_daemon.main {arguments}"))
    result = subprocess.run(["systemd-analyze", "verify", str(copy)], capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr
    # Unknown or misspelt keys are only warnings ("Unknown key ..., ignoring"): refuse them too.
    assert copy.name not in result.stderr and "Unknown" not in result.stderr, result.stderr


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze is not installed")
def test_systemd_analyze_verify_would_catch_a_misspelt_key(tmp_path):
    copy = tmp_path / UNIT.name
    copy.write_text(UNIT.read_text().replace("ExecStart=", "ExecStart=/bin/true\n#", 1).replace(
        "WatchdogSec=", "WatchdogSecs=", 1))
    result = subprocess.run(["systemd-analyze", "verify", str(copy)], capture_output=True, text=True, timeout=60)
    assert "WatchdogSecs" in result.stderr
