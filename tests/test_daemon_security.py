"""The real daemon under the shipped mutual-TLS + access-control example (examples/zenoh/daemon_mtls_acl.toml):
its own declarations (wildcard liveliness subscriber, queryable, token) pass the ACL, the tracker with the right
certificate drives the arm, and a session with another valid certificate cannot even see where to send goals.

tests/test_transport.py covers the transport side of every example (passwords, TLS, rogue CAs, silent denials)."""

from __future__ import annotations

import os
import shutil
import subprocess
import threading

import pytest
from test_daemon_support import REPO, DaemonProcess, TrackerSession, free_port, write_config

from shared.keys import CHANNEL_BY_NAME
from shared.messages import ArmMode
from shared.transport import TransportConfig, publisher_options

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib

pytestmark = [pytest.mark.timeout(120),
              pytest.mark.skipif(shutil.which("openssl") is None, reason="openssl not installed")]

EXAMPLES = REPO / "examples" / "zenoh"
CERT_DIR = "/etc/gaze-robot/zenoh/"


@pytest.fixture(scope="module")
def certs(tmp_path_factory):
    directory = tmp_path_factory.mktemp("certs")
    subprocess.run(["sh", str(EXAMPLES / "make_test_certs.sh"), str(directory), "tracker1", "intruder"], check=True,
                   capture_output=True, timeout=60)
    return directory


def example_text(name: str, port: int, certs) -> str:
    return (EXAMPLES / name).read_text().replace(CERT_DIR, f"{certs}/").replace(":7448\"", f":{port}\"")


def tracker_transport(port: int, certs, cn: str) -> TransportConfig:
    section = tomllib.loads(example_text("tracker_mtls_acl.toml", port, certs))["zenoh"]
    section["tls"]["connect_certificate"] = str(certs / f"{cn}.pem")
    section["tls"]["connect_private_key"] = str(certs / f"{cn}.key")
    return TransportConfig.from_dict(section, role="tracker")


def matched_within(session, key: str, timeout_s: float) -> bool:
    """Whether a publisher on ``key`` learns of a matching subscriber within ``timeout_s``."""
    publisher = session.declare_publisher(key, **publisher_options(CHANNEL_BY_NAME["goal"]))
    try:
        matched = threading.Event()
        listener = publisher.declare_matching_listener(lambda status: status.matching and matched.set())
        try:
            return publisher.matching_status.matching or matched.wait(timeout_s)
        finally:
            listener.undeclare()
    finally:
        publisher.undeclare()


def test_only_the_tracker_identity_drives_the_daemon_under_mtls_and_acl(tmp_path, certs):
    port = free_port()
    config = write_config(tmp_path / "daemon.toml", port, '[tracker]\nallowed = ["tracker1"]\n[safety]\nmin_goal_interval_s = 0.0\n',
                          zenoh=example_text("daemon_mtls_acl.toml", port, certs))
    with DaemonProcess(config, tmp_path / "daemon.log"):
        with TrackerSession(port, "tracker1", transport=tracker_transport(port, certs, "tracker1")) as tracker:
            state = tracker.wait_state(lambda s: s.connected and s.tracker_alive)
            tracker.send_goal((0.30, -0.30, 0.40), state.orientation_wxyz)
            arrived = tracker.wait_state(lambda s: s.goal_reached and s.goal_sequence == 1)
            assert arrived.mode is ArmMode.IDLE
            tracker.send_goal((1.5, 0.0, 0.3), state.orientation_wxyz)
            assert tracker.wait_refusals(1)[0].check == "workspace"  # refusals reach the tracker too
            _, status = tracker.status()
            assert status["trackers_alive"] == ["tracker1"] and status["accepted_goals"] == 1
            daemon_alive = list(tracker.session.liveliness().get(tracker.keys.robot.alive, timeout=5.0))
            assert len(daemon_alive) == 1

            # A control: a second publisher of the real tracker learns of the daemon's subscriber at once.
            assert matched_within(tracker.session, tracker.keys.goal, 5.0)
            with TrackerSession(port, "tracker1", token=False,
                                transport=tracker_transport(port, certs, "intruder")) as intruder:
                # A valid certificate of our CA, but not the tracker's: the ACL never tells it of the daemon's
                # goal subscriber (its puts would go nowhere), answers no query and sends it no state.
                assert not matched_within(intruder.session, intruder.keys.goal, 1.0)
                assert list(intruder.session.get(intruder.keys.robot.status, timeout=1.0)) == []
                with pytest.raises(TimeoutError):
                    intruder.wait_state(lambda s: True, timeout_s=1.0)
            _, status = tracker.status()
            assert status["accepted_goals"] == 1 and status["refusals"] == {"workspace": 1}


def test_check_config_loads_the_certificates_as_the_start_would(tmp_path, certs, capsys):
    from robot_daemon.main import main

    config = tmp_path / "daemon.toml"
    config.write_text(example_text("daemon_mtls_acl.toml", free_port(), certs))
    assert main(["--config", str(config), "--check-config"]) == 0
    assert "ok (robot" in capsys.readouterr().out
    # Files that exist and can be read but are not PEM: Zenoh would refuse them at start.
    junk = tmp_path / "junk.pem"
    junk.write_bytes(b"\x00\x01 not a certificate\n")
    for field in ("root_ca_certificate", "listen_certificate", "listen_private_key"):
        value = tomllib.loads(config.read_text())["zenoh"]["tls"][field]
        broken = tmp_path / f"broken_{field}.toml"
        broken.write_text(config.read_text().replace(f'{field} = "{value}"', f'{field} = "{junk}"'))
        assert main(["--config", str(broken), "--check-config"]) == 2
        err = capsys.readouterr().err
        assert f"tls.{field}" in err and str(junk) in err and "is not a PEM certificate" in err, err


def test_relative_tls_paths_are_read_from_the_config_files_folder(tmp_path, certs, capsys, monkeypatch):
    # As [kinova] library_path: relative to the config file, whatever the working directory (/ under systemd).
    config = tmp_path / "conf" / "daemon.toml"
    config.parent.mkdir()
    relative = os.path.relpath(certs, config.parent)
    config.write_text(example_text("daemon_mtls_acl.toml", free_port(), certs).replace(f"{certs}/", f"{relative}/"))
    from robot_daemon.config import load_config
    from robot_daemon.main import main

    monkeypatch.chdir(tmp_path)
    assert main(["--config", str(config), "--check-config"]) == 0, capsys.readouterr().err
    tls = load_config(config).zenoh.tls
    assert tls.root_ca_certificate == os.path.join(str(certs), "ca.pem")
    assert os.path.isabs(tls.listen_certificate) and os.path.isabs(tls.listen_private_key)
