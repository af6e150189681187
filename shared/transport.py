"""Zenoh session configuration from our own config section, with safe defaults.

``TransportConfig.from_dict`` reads the ``[zenoh]`` section of a daemon or plugin TOML file (unknown keys are
refused by name) and ``to_zenoh_config`` turns it into a ``zenoh.Config``. Whatever the section says, the
session never scouts by multicast, never gossips, and never uses shared memory: discovery is by explicit
endpoints only, and nothing listens beyond 127.0.0.1 unless the config says so.

Supported topologies (Zenoh ≥ 1.9 no longer routes between two peers that only share a router):

(a) **default** — the daemon is a peer listening on ``tcp/127.0.0.1:7447`` (or a ``tls/`` endpoint); the tracker
    is a *client* connecting to it. Client mode makes a wrong port or refused credentials fail at open.
(b) several robots/trackers — one process in ``router`` mode listens; every daemon and tracker is a
    ``client`` of it.

This module is an edge: it imports zenoh only inside the functions that need it, so reading and validating a
config works without the library.
"""

from __future__ import annotations

import json
import os
import re
from collections.abc import Mapping
from dataclasses import dataclass, field, fields

__all__ = [
    "DEFAULT_PORT",
    "TRACKER_LEASE_MS",
    "ENCODING",
    "ROLES",
    "MODES",
    "TlsConfig",
    "UsrPwdConfig",
    "TransportConfig",
    "SessionOpenError",
    "zenoh_settings",
    "to_zenoh_config",
    "missing_files",
    "open_session",
    "publisher_options",
]

DEFAULT_PORT = 7447
#: The tracker announces a 1 s lease so the daemon notices a frozen tracker within ~1 s (Zenoh's default is
#: 10 s). Only the monitored side's own lease counts, so this belongs in the tracker's config.
TRACKER_LEASE_MS = 1000
#: Zenoh encoding of every payload written by ``shared.codec``.
ENCODING = "application/msgpack"
MODES = ("peer", "client", "router")
ROLES = ("daemon", "tracker")

_LOOPBACK_LISTEN = (f"tcp/127.0.0.1:{DEFAULT_PORT}",)
_ENDPOINT_RE = re.compile(r"[a-z][a-z0-9+-]*/\S+")
_MAX_LEASE_MS = 3_600_000


class SessionOpenError(RuntimeError):
    """``zenoh.open`` failed: nothing reachable, credentials or certificate refused, port in use…"""


def _reject_unknown(section: str, given: Mapping, known) -> None:
    if not isinstance(given, Mapping):
        raise ValueError(f"{section} must be a table, got {type(given).__name__}")
    unknown = sorted(set(given) - set(known))
    if unknown:
        raise ValueError(f"{section}: unknown key(s) {', '.join(map(str, unknown))}; known: {', '.join(known)}")


def _check_optional_str(section: str, name: str, value) -> None:
    if value is not None and (not isinstance(value, str) or not value):
        raise ValueError(f"{section}.{name} must be a non-empty string, got {value!r}")


def _check_endpoints(name: str, value) -> tuple[str, ...]:
    if isinstance(value, str) or not isinstance(value, (list, tuple)):
        raise ValueError(f"{name} must be a list of endpoints such as 'tcp/127.0.0.1:7447', got {value!r}")
    for endpoint in value:
        if not isinstance(endpoint, str) or not _ENDPOINT_RE.fullmatch(endpoint):
            raise ValueError(f"{name}: {endpoint!r} is not an endpoint of the form '<protocol>/<address>'")
    return tuple(value)


@dataclass(frozen=True)
class TlsConfig:
    """``transport/link/tls``: certificate and key files (PEM paths).

    The listening side needs ``listen_certificate`` + ``listen_private_key``; the connecting side verifies it
    with ``root_ca_certificate``. For mutual TLS **both** sides set ``enable_mtls`` (a connecting side
    without it never presents ``connect_certificate``) and the listener verifies clients against its
    ``root_ca_certificate``.
    """

    root_ca_certificate: str | None = None
    listen_certificate: str | None = None
    listen_private_key: str | None = None
    connect_certificate: str | None = None
    connect_private_key: str | None = None
    enable_mtls: bool = False

    def __post_init__(self):
        for f in fields(self):
            if f.name != "enable_mtls":
                _check_optional_str("tls", f.name, getattr(self, f.name))
        if not isinstance(self.enable_mtls, bool):
            raise ValueError(f"tls.enable_mtls must be true or false, got {self.enable_mtls!r}")
        for side in ("listen", "connect"):
            cert, key = getattr(self, f"{side}_certificate"), getattr(self, f"{side}_private_key")
            if (cert is None) != (key is None):
                raise ValueError(f"tls.{side}_certificate and tls.{side}_private_key must be given together")
        if self.connect_certificate is not None and not self.enable_mtls:
            raise ValueError("tls.connect_certificate is set but tls.enable_mtls is false: Zenoh would never "
                             "present it; set enable_mtls = true")


@dataclass(frozen=True)
class UsrPwdConfig:
    """``transport/auth/usrpwd``.

    ``user``/``password`` are what this node presents when it connects; ``dictionary_file`` (one
    ``user:password`` per line) is what a listening node accepts.
    """

    user: str | None = None
    password: str | None = field(default=None, repr=False)
    dictionary_file: str | None = None

    def __post_init__(self):
        for f in fields(self):
            _check_optional_str("usrpwd", f.name, getattr(self, f.name))
        if (self.user is None) != (self.password is None):
            raise ValueError("usrpwd.user and usrpwd.password must be given together")
        if self.user is None and self.dictionary_file is None:
            raise ValueError("usrpwd needs user + password (to connect) and/or dictionary_file (to accept)")


@dataclass(frozen=True)
class TransportConfig:
    """Our Zenoh settings. Build with ``from_dict`` (defaults depend on the role) or directly.

    Attributes
    ----------
    mode : "peer", "client" or "router"
    listen, connect : tuple of str
        Zenoh endpoints (``tcp/127.0.0.1:7447``, ``tls/localhost:7448``…). A client does not listen.
    tls : TlsConfig or None
    usrpwd : UsrPwdConfig or None
    lease_ms : int or None
        ``transport/link/tx/lease`` this node announces: how soon others notice it froze. ``None`` = Zenoh's
        default (10 s).
    access_control : dict or None
        Zenoh's ``access_control`` object, passed through unchanged (JSON-able; Zenoh validates it).
    timestamping : bool or None
        ``timestamping/enabled``; ``None`` = Zenoh's per-mode default (only routers stamp).
    """

    mode: str = "peer"
    listen: tuple[str, ...] = _LOOPBACK_LISTEN
    connect: tuple[str, ...] = ()
    tls: TlsConfig | None = None
    usrpwd: UsrPwdConfig | None = None
    lease_ms: int | None = None
    access_control: dict | None = field(default=None, hash=False)
    timestamping: bool | None = None

    def __post_init__(self):
        if self.mode not in MODES:
            raise ValueError(f"mode must be one of {', '.join(MODES)}, got {self.mode!r}")
        object.__setattr__(self, "listen", _check_endpoints("listen", self.listen))
        object.__setattr__(self, "connect", _check_endpoints("connect", self.connect))
        if self.mode == "client":
            if self.listen:
                raise ValueError(f"a client does not accept connections; remove listen {list(self.listen)}")
            if not self.connect:
                raise ValueError("a client needs at least one connect endpoint (scouting is off)")
        if self.tls is not None and not isinstance(self.tls, TlsConfig):
            raise ValueError(f"tls must be a TlsConfig, got {type(self.tls).__name__}")
        if self.usrpwd is not None and not isinstance(self.usrpwd, UsrPwdConfig):
            raise ValueError(f"usrpwd must be a UsrPwdConfig, got {type(self.usrpwd).__name__}")
        self._check_tls_matches_endpoints()
        if self.lease_ms is not None and (
            isinstance(self.lease_ms, bool) or not isinstance(self.lease_ms, int)
            or not 1 <= self.lease_ms <= _MAX_LEASE_MS
        ):
            raise ValueError(f"lease_ms must be an int in 1..{_MAX_LEASE_MS}, got {self.lease_ms!r}")
        if self.timestamping is not None and not isinstance(self.timestamping, bool):
            raise ValueError(f"timestamping must be true or false, got {self.timestamping!r}")
        if self.access_control is not None:
            if not isinstance(self.access_control, Mapping):
                raise ValueError(f"access_control must be a table, got {type(self.access_control).__name__}")
            try:  # a private deep copy, and proof that it is JSON
                copy = json.loads(json.dumps(self.access_control, allow_nan=False))
            except (TypeError, ValueError) as e:
                raise ValueError(f"access_control must be JSON-able: {e}") from None
            # Zenoh takes rules without `enabled` and ignores them all: an ACL copied without that one line would
            # let every session in, silently. Leave the table out to run without access control.
            if copy.get("enabled") is not True:
                raise ValueError(f"access_control is given but its enabled is {copy.get('enabled')!r}, not true: "
                                 "Zenoh would ignore every rule (leave the table out to run without access control)")
            object.__setattr__(self, "access_control", copy)

    def _check_tls_matches_endpoints(self) -> None:
        tls_listen = any(e.startswith("tls/") for e in self.listen)
        tls_connect = any(e.startswith("tls/") for e in self.connect)
        if self.tls is None:
            if tls_listen:
                raise ValueError("a tls/ listen endpoint needs tls.listen_certificate and tls.listen_private_key")
            return
        if not (tls_listen or tls_connect):
            raise ValueError("tls is configured but no listen or connect endpoint uses tls/")
        if tls_listen and self.tls.listen_certificate is None:
            raise ValueError("a tls/ listen endpoint needs tls.listen_certificate and tls.listen_private_key")
        if self.tls.enable_mtls:
            if tls_listen and self.tls.root_ca_certificate is None:
                raise ValueError("mutual TLS on a listener needs tls.root_ca_certificate to verify clients")
            if tls_connect and self.tls.connect_certificate is None:
                raise ValueError("mutual TLS on a tls/ connect endpoint needs tls.connect_certificate and "
                                 "tls.connect_private_key")

    @classmethod
    def defaults(cls, role: str = "daemon") -> TransportConfig:
        """The default for a role: the daemon listens on loopback; the tracker is a client of it."""
        if role == "daemon":
            return cls()
        if role == "tracker":
            return cls(mode="client", listen=(), connect=_LOOPBACK_LISTEN, lease_ms=TRACKER_LEASE_MS)
        raise ValueError(f"role must be one of {', '.join(ROLES)}, got {role!r}")

    @classmethod
    def from_dict(cls, d: Mapping, *, role: str = "daemon", base_dir: str | None = None) -> TransportConfig:
        """Build from our config section (a dict from TOML); missing keys take ``defaults(role)``. ``base_dir``
        (the config file's folder): relative certificate, key and password-file paths are resolved against it, not
        against whatever the working directory is when Zenoh opens them (``/`` under systemd).

        Raises
        ------
        ValueError
            Unknown keys (named), wrong types or inconsistent settings.
        """
        base = cls.defaults(role)
        _reject_unknown("zenoh", d, [f.name for f in fields(cls)])
        values = {f.name: d.get(f.name, getattr(base, f.name)) for f in fields(cls)}
        if values["mode"] == "client" and "listen" not in d:
            values["listen"] = ()  # a client never listens, so the role's default listener does not apply
        for name, section_type in (("tls", TlsConfig), ("usrpwd", UsrPwdConfig)):
            section = d.get(name)
            if section is not None:
                _reject_unknown(name, section, [f.name for f in fields(section_type)])
                if base_dir is not None:
                    section = {key: _resolved(value, base_dir) if key in _FILE_FIELDS else value
                               for key, value in section.items()}
                values[name] = section_type(**section)
        return cls(**values)


_FILE_FIELDS = {f.name for f in fields(TlsConfig) if f.name.endswith(("_certificate", "_private_key"))} | {
    "dictionary_file"}


def _resolved(path, base_dir: str):
    """``path`` made absolute against ``base_dir`` (``~`` expanded); anything not a string is left for the type
    checks to name."""
    if not isinstance(path, str) or not path:
        return path
    return os.path.normpath(os.path.join(base_dir, os.path.expanduser(path)))


def zenoh_settings(cfg: TransportConfig) -> list[tuple[str, object]]:
    """Every ``(key, value)`` that ``to_zenoh_config`` inserts, in order; values are plain JSON."""
    settings: list[tuple[str, object]] = [
        ("mode", cfg.mode),
        ("listen/endpoints", list(cfg.listen)),
        ("connect/endpoints", list(cfg.connect)),
        ("scouting/multicast/enabled", False),
        ("scouting/gossip/enabled", False),
        ("scouting/delay", 0),  # explicit endpoints only: the 500 ms scouting wait at open buys nothing
        ("transport/shared_memory/enabled", False),
    ]
    if cfg.lease_ms is not None:
        settings.append(("transport/link/tx/lease", cfg.lease_ms))
    for section, prefix in ((cfg.tls, "transport/link/tls"), (cfg.usrpwd, "transport/auth/usrpwd")):
        if section is not None:
            for f in fields(section):
                value = getattr(section, f.name)
                if value is not None and value is not False:
                    settings.append((f"{prefix}/{f.name}", value))
    if cfg.access_control is not None:
        settings.append(("access_control", cfg.access_control))
    if cfg.timestamping is not None:
        settings.append(("timestamping/enabled", cfg.timestamping))
    return settings


def missing_files(cfg: TransportConfig) -> list[str]:
    """The certificate, key and password files ``cfg`` names that cannot be read, as ``"field: path (why)"``."""
    named = []
    if cfg.tls is not None:
        named += [(f"tls.{f.name}", getattr(cfg.tls, f.name)) for f in fields(cfg.tls) if f.name.endswith(
            ("_certificate", "_private_key"))]
    if cfg.usrpwd is not None:
        named.append(("usrpwd.dictionary_file", cfg.usrpwd.dictionary_file))
    problems = []
    for field_name, path in named:
        if path is None:
            continue
        try:
            with open(path, "rb"):
                pass
        except OSError as e:
            problems.append(f"{field_name}: {path} ({e.strerror or e})")
    return problems


def to_zenoh_config(cfg: TransportConfig):
    """A ``zenoh.Config`` holding ``zenoh_settings(cfg)`` on top of Zenoh's defaults.

    Raises
    ------
    ValueError
        Zenoh refused a value (e.g. an invalid ``access_control`` table); the message names the key.
    """
    import zenoh

    config = zenoh.Config()
    for key, value in zenoh_settings(cfg):
        try:
            config.insert_json5(key, json.dumps(value))
        except zenoh.ZError as e:
            shown = "<hidden>" if key.endswith("password") else json.dumps(value)[:200]
            raise ValueError(f"zenoh refused {key} = {shown}: {e}") from None
    return config


def open_session(cfg: TransportConfig):
    """Open a Zenoh session; the caller closes it (``with open_session(cfg) as z:`` or ``z.close()``).

    Raises
    ------
    SessionOpenError
        The session could not be opened. In client mode this includes "nothing reachable" and refused
        credentials or certificates; a peer retries silently instead (check ``z.info.peers_zid()``).
    """
    import zenoh

    config = to_zenoh_config(cfg)
    try:
        return zenoh.open(config)
    except zenoh.ZError as e:
        raise SessionOpenError(
            f"cannot open a zenoh {cfg.mode} session (listen {list(cfg.listen)}, connect {list(cfg.connect)}): {e}"
        ) from None


def publisher_options(channel) -> dict:
    """Keyword arguments for ``session.declare_publisher(key, **options)`` from a ``shared.keys.Channel``."""
    import zenoh

    return {
        "encoding": zenoh.Encoding(ENCODING),
        "congestion_control": getattr(zenoh.CongestionControl, channel.congestion.upper()),
        "priority": getattr(zenoh.Priority, channel.priority.upper()),
        "express": channel.express,
    }
