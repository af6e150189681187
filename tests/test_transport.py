"""shared.transport: config validation, and real Zenoh sessions on loopback (plain, user/password, TLS, mTLS + ACL).

Every session is closed and every callback entity undeclared in ``finally`` (an undeclared-at-exit callback
subscriber hangs the interpreter). Waits are on events (matching status, queues), never on sleeps.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import queue
import shutil
import socket
import subprocess
import threading
from pathlib import Path

import pytest

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib

from shared.codec import decode, encode
from shared.keys import CHANNEL_BY_NAME, CHANNELS, RobotKeys, TrackerKeys
from shared.messages import ArmCommand, ArmState, GoalPose
from shared.transport import (
    DEFAULT_PORT,
    TRACKER_LEASE_MS,
    SessionOpenError,
    TlsConfig,
    TransportConfig,
    UsrPwdConfig,
    open_session,
    publisher_options,
    to_zenoh_config,
    zenoh_settings,
)

zenoh = pytest.importorskip("zenoh")

REPO = Path(__file__).resolve().parents[1]
EXAMPLES = REPO / "examples" / "zenoh"
EXAMPLE_CERT_DIR = "/etc/gaze-robot/zenoh/"
ROBOT, TRACKER = RobotKeys("arm1"), TrackerKeys("tracker1", "arm1")
WAIT_S = 5.0

GOAL = GoalPose(sequence=1, t_unix_ns=1_700_000_000_000_000_000, position_m=(0.4, -0.2, 0.3),
                orientation_wxyz=(0.0, 1.0, 0.0, 0.0), method="closest_marker", target_id="marker:7", quality=0.9,
                tracker_id="tracker1")
STATE = ArmState(t_unix_ns=1, robot_id="arm1", backend="sim", mode="idle", connected=True,
                 position_m=(0.2, 0.0, 0.4), orientation_wxyz=(1, 0, 0, 0), fingers=(0, 0, 0))


# --- helpers ----------------------------------------------------------------------------------------


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def example(name: str, *, port: int | None = None, files: Path | None = None) -> dict:
    """An example's [zenoh] section with its port and /etc/gaze-robot/zenoh/ paths replaced."""
    text = (EXAMPLES / name).read_text()
    if files is not None:
        text = text.replace(EXAMPLE_CERT_DIR, f"{files}/")
    if port is not None:
        text = text.replace(f":{DEFAULT_PORT}\"", f":{port}\"").replace(":7448\"", f":{port}\"")
    return tomllib.loads(text)["zenoh"]


def role_of(name: str) -> str:
    return "tracker" if name.startswith("tracker") else "daemon"


@contextlib.contextmanager
def session(cfg: TransportConfig):
    z = open_session(cfg)
    try:
        yield z
    finally:
        z.close()


@contextlib.contextmanager
def collecting_subscriber(z, key: str):
    """A callback subscriber feeding a queue; undeclared on exit."""
    samples: queue.Queue = queue.Queue()
    sub = z.declare_subscriber(key, samples.put)
    try:
        yield samples
    finally:
        sub.undeclare()


@contextlib.contextmanager
def status_queryable(z, message):
    def reply(query):
        query.reply(ROBOT.status, encode(message), encoding=publisher_options(CHANNEL_BY_NAME["status"])["encoding"])

    q = z.declare_queryable(ROBOT.status, reply)
    try:
        yield
    finally:
        q.undeclare()


def wait_matched(publisher) -> bool:
    """Wait until Zenoh reports a subscriber for the publisher's key (the declaration has propagated)."""
    matched = threading.Event()
    listener = publisher.declare_matching_listener(lambda status: status.matching and matched.set())
    try:
        # MatchingStatus objects are always truthy; their .matching says whether a subscriber exists.
        return publisher.matching_status.matching or matched.wait(WAIT_S)
    finally:
        listener.undeclare()


def send_goal_and_receive(daemon, tracker, message=GOAL) -> GoalPose:
    with collecting_subscriber(daemon, ROBOT.goal) as samples:
        pub = tracker.declare_publisher(TRACKER.goal, **publisher_options(CHANNEL_BY_NAME["goal"]))
        try:
            assert wait_matched(pub)
            pub.put(encode(message))
            sample = samples.get(timeout=WAIT_S)
        finally:
            pub.undeclare()
    assert str(sample.key_expr) == ROBOT.goal
    assert str(sample.encoding) == "application/msgpack"
    return decode(sample.payload.to_bytes(), expected=GoalPose)


def query_status(z) -> list:
    return [decode(r.ok.payload.to_bytes(), expected=ArmState) for r in z.get(ROBOT.status, timeout=WAIT_S) if r.ok]


def settings_of(cfg) -> dict:
    return dict(zenoh_settings(cfg))


# --- configuration ----------------------------------------------------------------------------------


def test_relative_file_paths_are_resolved_against_the_config_folder(tmp_path):
    section = {"mode": "peer", "listen": ["tls/127.0.0.1:7448"],
               "tls": {"root_ca_certificate": "certs/ca.pem", "listen_certificate": "/abs/daemon.pem",
                       "listen_private_key": "../keys/daemon.key"},
               "usrpwd": {"dictionary_file": "users.txt"}}
    cfg = TransportConfig.from_dict(section, role="daemon", base_dir=str(tmp_path / "conf"))
    assert cfg.tls.root_ca_certificate == str(tmp_path / "conf" / "certs" / "ca.pem")
    assert cfg.tls.listen_certificate == "/abs/daemon.pem"  # absolute stays as written
    assert cfg.tls.listen_private_key == str(tmp_path / "keys" / "daemon.key")
    assert cfg.usrpwd.dictionary_file == str(tmp_path / "conf" / "users.txt")
    as_written = TransportConfig.from_dict(section, role="daemon")  # no folder given: Zenoh's own reading
    assert as_written.tls.root_ca_certificate == "certs/ca.pem"


def test_daemon_defaults_listen_on_loopback_only():
    cfg = TransportConfig.from_dict({})
    assert cfg == TransportConfig.defaults("daemon")
    assert (cfg.mode, cfg.listen, cfg.connect, cfg.lease_ms) == ("peer", ("tcp/127.0.0.1:7447",), (), None)
    assert (cfg.tls, cfg.usrpwd, cfg.access_control, cfg.timestamping) == (None, None, None, None)


def test_tracker_defaults_connect_as_client_with_short_lease():
    cfg = TransportConfig.from_dict({}, role="tracker")
    assert (cfg.mode, cfg.listen, cfg.connect) == ("client", (), ("tcp/127.0.0.1:7447",))
    assert cfg.lease_ms == TRACKER_LEASE_MS == 1000


@pytest.mark.parametrize("role", ["daemon", "tracker"])
def test_zenoh_config_contents(role):
    cfg = TransportConfig.from_dict({}, role=role)
    zc = to_zenoh_config(cfg)

    def get(key):
        return json.loads(zc.get_json(key))

    assert get("scouting/multicast/enabled") is False
    assert get("scouting/gossip/enabled") is False
    assert get("scouting/delay") == 0
    assert get("transport/shared_memory/enabled") is False
    assert get("mode") == cfg.mode
    assert get("listen/endpoints") == list(cfg.listen)
    assert get("connect/endpoints") == list(cfg.connect)
    assert all(e.startswith("tcp/127.0.0.1:") for e in get("listen/endpoints"))
    assert get("transport/link/tx/lease") == (1000 if role == "tracker" else 10000)  # 10000 = Zenoh's default


def test_lease_and_timestamping_appear_in_config():
    zc = to_zenoh_config(TransportConfig.from_dict({"lease_ms": 750, "timestamping": True}))
    assert json.loads(zc.get_json("transport/link/tx/lease")) == 750
    assert json.loads(zc.get_json("timestamping/enabled")) is True


def test_discovery_stays_locked_down_whatever_the_section_says():
    cfg = TransportConfig.from_dict(example("daemon_mtls_acl.toml"))
    s = settings_of(cfg)
    assert s["scouting/multicast/enabled"] is False and s["scouting/gossip/enabled"] is False
    assert s["transport/shared_memory/enabled"] is False
    assert s["transport/link/tls/enable_mtls"] is True
    assert s["access_control"]["default_permission"] == "deny"


def test_client_mode_section_needs_no_empty_listen():
    cfg = TransportConfig.from_dict({"mode": "client", "connect": ["tcp/127.0.0.1:7000"]})
    assert cfg.listen == ()


@pytest.mark.parametrize("section,d,named", [
    ("zenoh", {"mode": "peer", "multicast": True, "bogus": 1}, "bogus, multicast"),
    ("tls", {"listen": ["tls/127.0.0.1:7448"],
             "tls": {"listen_certificate": "a", "listen_private_key": "b", "verify": True}}, "verify"),
    ("usrpwd", {"usrpwd": {"user": "u", "password": "p", "pasword": "p"}}, "pasword"),
])
def test_unknown_keys_are_refused_by_name(section, d, named):
    with pytest.raises(ValueError, match=f"{section}: unknown key\\(s\\) {named}"):
        TransportConfig.from_dict(d)


@pytest.mark.parametrize("d,match", [
    ({"mode": "server"}, "mode must be one of peer, client, router"),
    ({"listen": "tcp/127.0.0.1:7447"}, "list of endpoints"),
    ({"listen": ["127.0.0.1:7447"]}, "not an endpoint"),
    ({"connect": [7447]}, "not an endpoint"),
    ({"mode": "client", "listen": ["tcp/127.0.0.1:7447"], "connect": ["tcp/127.0.0.1:7448"]}, "does not accept"),
    ({"mode": "client"}, "at least one connect endpoint"),
    ({"lease_ms": 0}, "lease_ms"),
    ({"lease_ms": True}, "lease_ms"),
    ({"lease_ms": 1000.0}, "lease_ms"),
    ({"timestamping": "yes"}, "timestamping"),
    ({"access_control": ["rule"]}, "access_control must be a table"),
    ({"access_control": {"x": float("nan")}}, "JSON-able"),
    ({"access_control": {"x": {1, 2}}}, "JSON-able"),
    # Zenoh ignores every rule of a table without `enabled = true`: every session would get in.
    ({"access_control": {"default_permission": "deny", "rules": []}}, "not true"),
    ({"access_control": {"enabled": False, "default_permission": "deny"}}, "not true"),
    ({"tls": "on"}, "tls must be a table"),
    ({"tls": {"root_ca_certificate": "ca.pem"}}, "no listen or connect endpoint uses tls/"),
    ({"listen": ["tls/127.0.0.1:7448"]}, "needs tls.listen_certificate"),
    ({"listen": ["tls/127.0.0.1:7448"], "tls": {"root_ca_certificate": "ca.pem"}}, "needs tls.listen_certificate"),
    ({"listen": ["tls/127.0.0.1:7448"], "tls": {"listen_certificate": "c.pem"}}, "given together"),
    ({"listen": ["tls/127.0.0.1:7448"], "tls": {"listen_certificate": "c", "listen_private_key": "k",
                                                "enable_mtls": True}}, "root_ca_certificate"),
    ({"listen": [], "connect": ["tls/127.0.0.1:7448"], "tls": {"root_ca_certificate": "ca", "enable_mtls": True}},
     "needs tls.connect_certificate"),
    ({"listen": [], "connect": ["tls/127.0.0.1:7448"],
      "tls": {"connect_certificate": "c", "connect_private_key": "k"}}, "never present it"),
    ({"listen": [], "connect": ["tls/127.0.0.1:7448"], "tls": {"enable_mtls": "yes"}}, "enable_mtls"),
    ({"listen": [], "connect": ["tls/127.0.0.1:7448"], "tls": {"root_ca_certificate": ""}}, "non-empty"),
    ({"usrpwd": {"user": "tracker1"}}, "given together"),
    ({"usrpwd": {}}, "needs user"),
    ({"usrpwd": {"user": "u", "password": 5}}, "non-empty string"),
])
def test_bad_values_are_refused(d, match):
    with pytest.raises(ValueError, match=match):
        TransportConfig.from_dict(d)


def test_unknown_role_is_refused():
    with pytest.raises(ValueError, match="role"):
        TransportConfig.from_dict({}, role="robot")


def test_access_control_is_a_private_copy():
    acl = {"enabled": True, "default_permission": "deny", "rules": []}
    cfg = TransportConfig.from_dict({"access_control": acl})
    acl["rules"].append("changed")
    assert cfg.access_control["rules"] == []
    assert hash(cfg) == hash(dataclasses.replace(cfg))


def test_zenoh_refusal_is_a_value_error_naming_the_key():
    with pytest.raises(ValueError, match="zenoh refused access_control"):
        to_zenoh_config(TransportConfig.from_dict({"access_control": {"enabled": True, "bogus": 1}}))


def test_password_is_never_shown():
    cfg = TransportConfig.from_dict({"usrpwd": {"user": "tracker1", "password": "s3cret"}})
    assert "s3cret" not in repr(cfg)
    assert isinstance(cfg.usrpwd, UsrPwdConfig) and cfg.usrpwd.password == "s3cret"


def test_direct_construction_is_validated_too():
    with pytest.raises(ValueError):
        TransportConfig(mode="client")
    with pytest.raises(ValueError):
        TransportConfig(tls={"listen_certificate": "x"})
    assert TransportConfig(listen=["tcp/127.0.0.1:1"]).listen == ("tcp/127.0.0.1:1",)


EXAMPLE_FILES = sorted(p.name for p in EXAMPLES.glob("*.toml"))


def test_there_are_examples_for_each_security_level():
    for level in ("loopback", "usrpwd", "tls", "mtls_acl"):
        assert {f"daemon_{level}.toml", f"tracker_{level}.toml"} <= set(EXAMPLE_FILES)


@pytest.mark.parametrize("name", EXAMPLE_FILES)
def test_examples_are_accepted(name):
    cfg = TransportConfig.from_dict(example(name), role=role_of(name))
    to_zenoh_config(cfg)  # Zenoh accepts every value, including the ACL tables
    assert all(e.split("/", 1)[1].startswith("127.0.0.1:") for e in cfg.listen + cfg.connect)
    if role_of(name) == "tracker":
        assert cfg.mode == "client" and cfg.lease_ms == TRACKER_LEASE_MS and cfg.listen == ()


def test_loopback_examples_are_the_defaults():
    for role in ("daemon", "tracker"):
        assert TransportConfig.from_dict(example(f"{role}_loopback.toml"), role=role) == TransportConfig.defaults(role)


def test_publisher_options_follow_the_channel_table():
    goal = publisher_options(CHANNEL_BY_NAME["goal"])
    assert goal["congestion_control"] == zenoh.CongestionControl.BLOCK
    assert goal["priority"] == zenoh.Priority.REAL_TIME and goal["express"] is True
    assert goal["encoding"] == "application/msgpack"
    assert publisher_options(CHANNEL_BY_NAME["eye_status"])["congestion_control"] == zenoh.CongestionControl.DROP
    for channel in CHANNELS:
        publisher_options(channel)


# --- live sessions on loopback ----------------------------------------------------------------------


def loopback_pair(port):
    daemon = TransportConfig.from_dict({"listen": [f"tcp/127.0.0.1:{port}"]})
    tracker = TransportConfig.from_dict({"connect": [f"tcp/127.0.0.1:{port}"]}, role="tracker")
    return daemon, tracker


def test_goal_travels_from_tracker_client_to_daemon_peer():
    daemon_cfg, tracker_cfg = loopback_pair(free_port())
    with session(daemon_cfg) as daemon, session(tracker_cfg) as tracker:
        assert send_goal_and_receive(daemon, tracker) == GOAL
        assert str(daemon.zid()) in {str(z) for z in tracker.info.peers_zid()}


def test_status_query_and_tracker_liveliness():
    daemon_cfg, tracker_cfg = loopback_pair(free_port())
    events: queue.Queue = queue.Queue()
    with session(daemon_cfg) as daemon:
        watcher = daemon.liveliness().declare_subscriber(ROBOT.trackers_alive, events.put, history=True)
        try:
            with status_queryable(daemon, STATE), session(tracker_cfg) as tracker:
                token = tracker.liveliness().declare_token(TRACKER.alive)
                try:
                    put = events.get(timeout=WAIT_S)
                    assert put.kind == zenoh.SampleKind.PUT
                    assert ROBOT.tracker_id_from_alive(str(put.key_expr)) == "tracker1"
                    assert query_status(tracker) == [STATE]
                finally:
                    token.undeclare()
                gone = events.get(timeout=WAIT_S)
                assert gone.kind == zenoh.SampleKind.DELETE and str(gone.key_expr) == TRACKER.alive
        finally:
            watcher.undeclare()


def test_client_to_a_closed_port_fails_at_open():
    _, tracker_cfg = loopback_pair(free_port())
    with pytest.raises(SessionOpenError, match="client.*tcp/127.0.0.1"):
        open_session(tracker_cfg).close()


def test_user_password(tmp_path):
    port = free_port()
    shutil.copy(EXAMPLES / "credentials.example.txt", tmp_path / "credentials.txt")
    daemon_cfg = TransportConfig.from_dict(example("daemon_usrpwd.toml", port=port, files=tmp_path))
    tracker_section = example("tracker_usrpwd.toml", port=port, files=tmp_path)
    tracker_cfg = TransportConfig.from_dict(tracker_section, role="tracker")
    wrong = dataclasses.replace(tracker_cfg, usrpwd=UsrPwdConfig(user="tracker1", password="guess"))
    stranger = dataclasses.replace(tracker_cfg, usrpwd=UsrPwdConfig(user="mallory", password="x"))
    anonymous = dataclasses.replace(tracker_cfg, usrpwd=None)
    with session(daemon_cfg) as daemon:
        with session(tracker_cfg) as tracker:
            assert send_goal_and_receive(daemon, tracker) == GOAL
        for refused in (wrong, stranger, anonymous):
            with pytest.raises(SessionOpenError):
                open_session(refused).close()


def test_missing_dictionary_file_fails_at_open(tmp_path):
    cfg = TransportConfig.from_dict({"listen": [f"tcp/127.0.0.1:{free_port()}"],
                                     "usrpwd": {"dictionary_file": str(tmp_path / "missing.txt")}})
    with pytest.raises(SessionOpenError, match="dictionary"):
        open_session(cfg).close()


# --- TLS and mutual TLS with access control (certificates made by the example script) -----------------

needs_openssl = pytest.mark.skipif(shutil.which("openssl") is None, reason="openssl not installed")


def make_certs(directory: Path, *client_cns: str) -> Path:
    subprocess.run(["sh", str(EXAMPLES / "make_test_certs.sh"), str(directory), *client_cns], check=True,
                   capture_output=True, timeout=60)
    return directory


@pytest.fixture(scope="module")
def certs(tmp_path_factory):
    if shutil.which("openssl") is None:
        pytest.skip("openssl not installed")
    base = tmp_path_factory.mktemp("zenoh")
    good = make_certs(base / "good", "tracker1", "intruder")
    rogue = make_certs(base / "rogue", "tracker1")
    shutil.copy(EXAMPLES / "credentials.example.txt", good / "credentials.txt")
    return good, rogue


@needs_openssl
def test_make_test_certs_deletes_the_ca_key(certs):
    good, _ = certs
    assert {"ca.pem", "daemon.pem", "daemon.key", "tracker1.pem", "tracker1.key"} <= {p.name for p in good.iterdir()}
    assert not (good / "ca.key").exists()


@needs_openssl
def test_tls_with_password(certs):
    good, rogue = certs
    port = free_port()
    daemon_cfg = TransportConfig.from_dict(example("daemon_tls.toml", port=port, files=good))
    tracker_cfg = TransportConfig.from_dict(example("tracker_tls.toml", port=port, files=good), role="tracker")
    rogue_ca = dataclasses.replace(tracker_cfg, tls=TlsConfig(root_ca_certificate=str(rogue / "ca.pem")))
    plain_tcp = dataclasses.replace(tracker_cfg, connect=(f"tcp/127.0.0.1:{port}",), tls=None)
    with session(daemon_cfg) as daemon:
        with session(tracker_cfg) as tracker:
            assert send_goal_and_receive(daemon, tracker) == GOAL
        for refused in (rogue_ca, plain_tcp):
            with pytest.raises(SessionOpenError):
                open_session(refused).close()


def mtls_tracker(good: Path, port: int, cert_dir: Path, cn: str) -> TransportConfig:
    section = example("tracker_mtls_acl.toml", port=port, files=good)
    section["tls"]["connect_certificate"] = str(cert_dir / f"{cn}.pem")
    section["tls"]["connect_private_key"] = str(cert_dir / f"{cn}.key")
    return TransportConfig.from_dict(section, role="tracker")


@needs_openssl
def test_mutual_tls_refuses_sessions_without_our_certificate(certs):
    good, rogue = certs
    port = free_port()
    daemon_cfg = TransportConfig.from_dict(example("daemon_mtls_acl.toml", port=port, files=good))
    no_cert = TransportConfig.from_dict({"connect": [f"tls/127.0.0.1:{port}"],
                                         "tls": {"root_ca_certificate": str(good / "ca.pem")}}, role="tracker")
    with session(daemon_cfg):
        for refused in (no_cert, mtls_tracker(good, port, rogue, "tracker1")):
            with pytest.raises(SessionOpenError):
                open_session(refused).close()


@needs_openssl
def test_access_control_lets_only_the_tracker_identity_command(certs):
    good, _ = certs
    port = free_port()
    section = example("daemon_mtls_acl.toml", port=port, files=good)
    # A canary the example does not have: CN=intruder may publish harmless eye status. Its samples travel the
    # same link in order, so once the canary arrives, a goal or command it sent earlier would have arrived too.
    canary = TrackerKeys("intruder", "arm1").eye_status
    acl = section["access_control"]
    acl["rules"].append({"id": "canary", "permission": "allow", "flows": ["ingress", "egress"],
                         "messages": ["put", "declare_subscriber"], "key_exprs": [canary]})
    acl["subjects"].append({"id": "intruder", "cert_common_names": ["intruder"]})
    # The intruder also learns of the daemon's subscriptions, so its puts really leave it (matching status).
    acl["policies"].append({"rules": ["canary", "daemon_to_tracker"], "subjects": ["intruder"]})
    daemon_cfg = TransportConfig.from_dict(section)
    command = ArmCommand(sequence=1, t_unix_ns=1, kind="stop", tracker_id="intruder")

    with session(daemon_cfg) as daemon, status_queryable(daemon, STATE):
        with collecting_subscriber(daemon, ROBOT.goal) as goals, \
                collecting_subscriber(daemon, ROBOT.command) as commands, \
                collecting_subscriber(daemon, canary) as canaries:
            with session(mtls_tracker(good, port, good, "intruder")) as intruder:
                pubs = [intruder.declare_publisher(key) for key in (ROBOT.goal, ROBOT.command, canary)]
                try:
                    assert all(wait_matched(p) for p in pubs)
                    for pub, payload in zip(pubs, (encode(GOAL), encode(command), b"canary")):
                        pub.put(payload)
                    assert canaries.get(timeout=WAIT_S).payload.to_bytes() == b"canary"
                finally:
                    for pub in pubs:
                        pub.undeclare()
                assert query_status(intruder) == []  # denied queries get no reply
            assert goals.empty() and commands.empty()

        with session(mtls_tracker(good, port, good, "tracker1")) as tracker:
            assert send_goal_and_receive(daemon, tracker) == GOAL
            assert query_status(tracker) == [STATE]
