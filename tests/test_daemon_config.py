"""The daemon's TOML config and command line: strict keys and types, the shipped default, exit codes."""

from __future__ import annotations

import dataclasses
import os
import subprocess
import sys

import pytest

from robot_daemon.config import BACKENDS, ConfigError, DaemonConfig, config_from_dict, config_from_text, load_config, \
    default_config_text
from robot_daemon.main import ScaledClock, build_arm, main
from robot_daemon.safety_envelope import KeepOutBox, KeepOutCylinder
from robot_daemon.sim_arm import SimArm


def same(a: DaemonConfig, b: DaemonConfig) -> bool:
    return dataclasses.replace(a, source="") == dataclasses.replace(b, source="")


def test_the_shipped_default_config_is_the_default_and_is_commented():
    text = default_config_text()
    assert same(config_from_text(text), DaemonConfig()) and same(config_from_dict({}), DaemonConfig())
    assert text.count("\n#") > 40
    for section in ("[robot]", "[zenoh]", "[safety]", "[[safety.keep_out]]", "[sim]", "[kinova]", "[tracker]"):
        assert f"\n{section}\n" in text
    # Every key of every section appears in it, so the file documents them all (optional ones commented out).
    for section in ("robot", "sim", "kinova", "tracker"):
        for f in dataclasses.fields(getattr(DaemonConfig(), section)):
            assert f"\n{f.name} = " in text or f"\n# {f.name} = " in text or f.name == "ethernet", f.name


def test_defaults_are_safe():
    config = DaemonConfig()
    assert config.robot.backend == "sim" and config.zenoh.listen == ("tcp/127.0.0.1:7447",)
    assert config.safety.max_age_ms == 500 and config.safety.max_speed_m_s <= 0.2 and config.safety.reach_m <= 0.9
    assert {v.name for v in config.safety.keep_out} == {"table surface", "robot base"}
    assert 10 <= config.robot.state_rate_hz <= 50


def test_a_full_config():
    config = config_from_text("""
        [robot]
        robot_id = "kitchen-arm"
        control_rate_hz = 50
        state_rate_hz = 50
        [zenoh]
        listen = ["tcp/127.0.0.1:7500"]
        [safety]
        max_speed_m_s = 0.15
        workspace_min_m = [-0.5, -0.8, 0]
        [[safety.keep_out]]
        kind = "box"
        name = "shelf"
        min_m = [0.3, 0.3, 0.0]
        max_m = [0.6, 0.6, 0.5]
        [[safety.keep_out]]
        kind = "cylinder"
        name = "wheelchair"
        center_xy_m = [0.5, 0.0]
        radius_m = 0.3
        z_min_m = -1
        z_max_m = 1.5
        [sim]
        time_scale = 10
        start_q_deg = [275.3, 167.6, 57.4, 240.8, 82.8, 75.8]
        [tracker]
        allowed = ["tracker1", "tracker2"]
        stop_on_any_loss = false
    """, source="kitchen.toml")
    assert config.robot.robot_id == "kitchen-arm" and config.robot.control_rate_hz == 50.0
    assert config.zenoh.listen == ("tcp/127.0.0.1:7500",)
    assert config.safety.max_speed_m_s == 0.15 and config.safety.workspace_min_m == (-0.5, -0.8, 0.0)
    assert config.safety.keep_out == (KeepOutBox("shelf", (0.3, 0.3, 0.0), (0.6, 0.6, 0.5)),
                                      KeepOutCylinder("wheelchair", (0.5, 0.0), 0.3, -1.0, 1.5))
    assert config.safety.allowed_trackers == ("tracker1", "tracker2") == config.tracker.allowed
    assert config.sim.time_scale == 10.0 and config.tracker.stop_on_any_loss is False
    assert config.source == "kitchen.toml"


def test_no_keep_out_volumes_when_asked_explicitly():
    assert config_from_text("[safety]\nkeep_out = []").safety.keep_out == ()


@pytest.mark.parametrize("text, words", [
    ("[robot]\nspeed = 1", ["[robot]", "unknown key 'speed'", "known keys: robot_id"]),
    ("[robots]\n", ["unknown section [robots]"]),
    ("[zenoh]\nmodee = 'peer'", ["[zenoh]", "modee"]),
    ("[zenoh.tls]\nroot_ca = 'x'", ["[zenoh]", "root_ca"]),
    ("[safety]\nmax_speed = 0.1", ["[safety]", "'max_speed'"]),
    ("[safety]\nallowed_trackers = ['a']", ["[tracker] allowed"]),
    ("[[safety.keep_out]]\nkind = 'box'\nname = 'x'\nmin_m = [0,0,0]\nmax_m = [1,1,1]\ncolour = 'red'",
     ["[[safety.keep_out]] #1", "'colour'"]),
    ("[sim]\ntimescale = 2", ["[sim]", "'timescale'"]),
    ("[kinova]\nlibrary = 'x.so'", ["[kinova]", "'library'"]),
    ("[kinova.ethernet]\nlocal_ip = '10.0.0.2'\nrobot_address = '1.2.3.4'", ["[kinova.ethernet]", "robot_address"]),
    ("[tracker]\nallow = ['t1']", ["[tracker]", "'allow'"]),
])
def test_unknown_keys_are_refused_naming_file_section_and_key(text, words):
    with pytest.raises(ConfigError) as info:
        config_from_text(text, source="daemon.toml")
    message = str(info.value)
    assert message.startswith("daemon.toml: ")
    for word in words:
        assert word in message, message


@pytest.mark.parametrize("text, words", [
    ("[robot]\ncontrol_rate_hz = 'fast'", ["[robot] control_rate_hz", "number", "string"]),
    ("[robot]\ncontrol_rate_hz = true", ["control_rate_hz", "boolean"]),
    ("[robot]\nstate_rate_hz = 60", ["state_rate_hz", "[10, 50]"]),
    ("[robot]\ncontrol_rate_hz = 20\nstate_rate_hz = 30", ["cannot exceed control_rate_hz"]),
    ("[robot]\nbackend = 'ros'", ["backend", "sim, kinova-usb, kinova-ethernet"]),
    ("[robot]\nrobot_id = 'arm/1'", ["robot_id", "may only contain"]),
    ("[robot]\nrobot_id = 'tracker'", ["reserved"]),
    ("[robot]\nreconnect_initial_s = 5\nreconnect_max_s = 1", ["reconnect_initial_s <= reconnect_max_s"]),
    ("[safety]\nmax_age_ms = 0.5", ["max_age_ms", "integer", "float"]),
    ("[safety]\nmax_speed_m_s = 0.5", ["max_speed_m_s must be in (0, 0.2]"]),
    ("[safety]\nworkspace_min_m = [0, 0]", ["workspace_min_m", "array of 3 numbers"]),
    ("[safety]\nworkspace_min_m = [0, 'a', 0]", ["workspace_min_m[1]", "number"]),
    ("[safety]\nreach_m = nan", ["reach_m", "finite"]),
    ("[safety]\nkeep_out = {}", ["array of tables"]),
    ("[[safety.keep_out]]\nkind = 'sphere'\nname = 'x'", ["#1", "box", "cylinder"]),
    ("[[safety.keep_out]]\nkind = 'box'\nname = 'x'\nmin_m = [0,0,0]", ["missing max_m"]),
    ("[[safety.keep_out]]\nkind = 'box'\nname = 'x'\nmin_m = [1,0,0]\nmax_m = [0,1,1]", ["min_m must be below"]),
    ("[[safety.keep_out]]\nkind = 'cylinder'\nname = 'x'\ncenter_xy_m = [0,0]\nradius_m = -1\nz_min_m = 0\n"
     "z_max_m = 1", ["radius_m > 0"]),
    ("[sim]\nmodel = 'j2n7s300'", ["model", "j2n6s300"]),
    ("[sim]\ntime_scale = 0", ["time_scale"]),
    ("[sim]\ntime_scale = 1e-300", ["time_scale must be in [0.01, 100]"]),
    ("[sim]\nstart_fingers = [0, 0, 7000]", ["start_fingers"]),
    ("[kinova]\ncall_timeout_s = 0", ["call_timeout_s must be positive"]),
    ("[kinova]\nhome_on_connect = 'yes'", ["home_on_connect", "true or false"]),
    ("[kinova.ethernet]\nrobot_ip = '1.2.3.4'", ["local_ip is required"]),
    ("[kinova.ethernet]\nlocal_ip = '10.0.0.300'", ["IPv4"]),
    ("[kinova.ethernet]\nlocal_ip = '10.0.0.2'\nrobot_port = '55000'", ["robot_port", "integer"]),
    ("[robot]\nbackend = 'kinova-usb'", ["library_path is required"]),
    ("[robot]\nbackend = 'kinova-ethernet'\n[kinova]\nlibrary_path = 'x.so'", ["[kinova.ethernet] is required"]),
    ("[tracker]\nallowed = 'tracker1'", ["allowed", "array"]),
    ("[tracker]\nallowed = ['ok', 'not ok']", ["allowed[1]"]),
    ("[zenoh]\nmode = 'client'", ["[zenoh]", "connect endpoint"]),
    ("robot = 3", ["[robot] must be a table"]),
    ("[robot\n", ["not valid TOML"]),
])
def test_wrong_types_and_values_are_refused_by_name(text, words):
    with pytest.raises(ConfigError) as info:
        config_from_text(text, source="daemon.toml")
    for word in words:
        assert word in str(info.value), str(info.value)


KINOVA_USB = "[robot]\nbackend = 'kinova-usb'\n[kinova]\nlibrary_path = 'x.so'\n"
KINOVA_ETH = ("[robot]\nbackend = 'kinova-ethernet'\n[kinova]\nlibrary_path = 'x.so'\n"
              "[kinova.ethernet]\nlocal_ip = '10.0.0.2'\n")


@pytest.mark.parametrize("base", [KINOVA_USB, KINOVA_ETH])
@pytest.mark.parametrize("safety, words", [
    ("max_speed_m_s = 0.02", ["[safety] max_speed_m_s = 0.02", "minimum of 0.04 m/s"]),
    ("max_angular_speed_rad_s = 0.1", ["[safety] max_angular_speed_rad_s = 0.1", "minimum of 0.16 rad/s"]),
])
def test_kinova_refuses_speed_limits_below_the_firmware_minimum(base, safety, words):
    """Kinova's firmware cannot go slower than 0.04 m/s / 0.16 rad/s (kinova-ros #84); the limit must
    never be raised behind the user's back, so such a config is refused."""
    with pytest.raises(ConfigError) as info:
        config_from_text(base + f"[safety]\n{safety}\n", source="daemon.toml")
    for word in ["daemon.toml", *words]:
        assert word in str(info.value), str(info.value)
    with pytest.raises(ConfigError, match="firmware"):  # nor can the simulated Jaco²
        config_from_text(f"[safety]\n{safety}\n")


def test_kinova_accepts_speed_limits_at_the_firmware_minimum():
    config = config_from_text(KINOVA_USB + "[safety]\nmax_speed_m_s = 0.04\nmax_angular_speed_rad_s = 0.16\n")
    assert (config.safety.max_speed_m_s, config.safety.max_angular_speed_rad_s) == (0.04, 0.16)


def test_kinova_library_path_is_relative_to_the_config_file(tmp_path):
    path = tmp_path / "etc" / "daemon.toml"
    path.parent.mkdir()
    path.write_text("[robot]\nbackend = 'kinova-usb'\n[kinova]\nlibrary_path = '../lib/USBCommandLayerUbuntu.so'\n")
    config = load_config(path)
    assert config.kinova.library_path == str(tmp_path / "lib" / "USBCommandLayerUbuntu.so")
    assert config.source == str(path)


def test_unreadable_files_are_config_errors(tmp_path):
    with pytest.raises(ConfigError, match="cannot read"):
        load_config(tmp_path / "missing.toml")
    (tmp_path / "binary.toml").write_bytes(b"\xff\xfe")
    with pytest.raises(ConfigError, match="binary.toml"):
        load_config(tmp_path / "binary.toml")


def test_build_arm_for_each_backend(tmp_path):
    arm, clock = build_arm(config_from_dict({}))
    assert isinstance(arm, SimArm) and clock is None
    arm, clock = build_arm(config_from_dict({"sim": {"time_scale": 4.0, "model": "j2s6s300"}}))
    assert isinstance(clock, ScaledClock) and arm.model.name == "j2s6s300"
    for backend in BACKENDS[1:]:
        config = config_from_dict({"robot": {"backend": backend}, "kinova": {
            "library_path": str(tmp_path / "lib.so"), "ethernet": {"local_ip": "192.168.100.2"}}})
        arm, clock = build_arm(config)
        assert arm.backend_name == backend and clock is None  # nothing is loaded before connect()
    with pytest.raises(ValueError, match="joint limits"):
        build_arm(config_from_dict({"sim": {"start_q_deg": [0, 0, 0, 0, 0, 0]}}))


def test_scaled_clock():
    now = [10.0]
    clock = ScaledClock(4.0, clock=lambda: now[0])
    now[0] = 12.5
    assert clock() == pytest.approx(20.0)
    with pytest.raises(ValueError):
        ScaledClock(0.0)


# --- the command line --------------------------------------------------------------------------------------


def test_print_default_config(capsys):
    assert main(["--print-default-config"]) == 0
    assert capsys.readouterr().out == default_config_text()


def test_check_config(tmp_path, capsys):
    good = tmp_path / "good.toml"
    good.write_text("[robot]\nrobot_id = 'arm7'\n")
    assert main(["--config", str(good), "--check-config"]) == 0
    assert "ok (robot arm7, backend sim)" in capsys.readouterr().out
    bad = tmp_path / "bad.toml"
    bad.write_text("[robot]\nrobot_idd = 'arm7'\n")
    assert main(["--config", str(bad), "--check-config"]) == 2
    assert "bad.toml: [robot]: unknown key 'robot_idd'" in capsys.readouterr().err


def test_check_config_reads_the_certificate_files_as_the_daemon_will(tmp_path, capsys):
    # The daemon fails at start when a certificate or key cannot be read; the check must say so first.
    config = tmp_path / "mtls.toml"
    config.write_text("[zenoh]\nlisten = ['tls/127.0.0.1:7448']\n[zenoh.tls]\n"
                      "root_ca_certificate = '/nonexistent/ca.pem'\nlisten_certificate = '/nonexistent/daemon.pem'\n"
                      "listen_private_key = '/nonexistent/daemon.key'\nenable_mtls = true\n")
    assert main(["--config", str(config), "--check-config"]) == 2
    err = capsys.readouterr().err
    for field in ("tls.root_ca_certificate: /nonexistent/ca.pem", "tls.listen_certificate", "tls.listen_private_key"):
        assert field in err, err


def test_usage_errors_exit_2(capsys):
    assert main([]) == 2
    assert "--config FILE is required" in capsys.readouterr().err
    assert main(["--bogus"]) == 2
    assert main(["--help"]) == 0


def test_console_script_module_runs(tmp_path):
    result = subprocess.run([sys.executable, "-m", "robot_daemon.main", "--print-default-config"],
                            capture_output=True, text=True, timeout=60)
    assert result.returncode == 0 and result.stdout == default_config_text()


def test_a_start_pose_outside_the_joint_limits_names_the_file_and_the_key(tmp_path, capsys):
    config = tmp_path / "daemon.toml"
    config.write_text("[sim]\nstart_q_deg = [1, 2, 3, 4, 5, 6]\n")
    with pytest.raises(ConfigError, match=r"daemon\.toml: \[sim\] start_q_deg .* joint 2 at 2\.0° is below"):
        load_config(config)
    assert main(["--config", str(config), "--check-config"]) == 2
    assert f"{config}: [sim] start_q_deg [1.0, 2.0, 3.0, 4.0, 5.0, 6.0] is outside the j2n6s300 joint limits" in \
        capsys.readouterr().err


def test_check_config_says_when_the_kinova_library_is_not_a_file(tmp_path, capsys):
    config = tmp_path / "daemon.toml"
    for library, says in (("lib/missing.so", "does not exist"), (".", "is a folder")):
        config.write_text(f'[robot]\nbackend = "kinova-usb"\n[kinova]\nlibrary_path = "{library}"\n')
        assert main(["--config", str(config), "--check-config"]) == 2
        err = capsys.readouterr().err
        resolved = os.path.normpath(tmp_path / library)  # against the config file's folder, as the start does
        assert f"[kinova] library_path {resolved} {says}" in err and "library not found" in err
    (tmp_path / "USBCommandLayerUbuntu.so").write_bytes(b"")
    config.write_text('[robot]\nbackend = "kinova-usb"\n[kinova]\nlibrary_path = "USBCommandLayerUbuntu.so"\n')
    assert main(["--config", str(config), "--check-config"]) == 0
