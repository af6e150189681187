"""``gaze-robot-daemon --config FILE``: the robot daemon's entry point.

Exit codes: 0 after SIGTERM/SIGINT (the arm stopped), 1 when the service failed (Zenoh could not open,
or a bug; systemd restarts it), 2 for a bad command line or config (a restart would not help; the unit's
``RestartPreventExitStatus=2``).
"""

from __future__ import annotations

import argparse
import logging
import math
import os
import signal
import sys
import time

from robot_daemon.arm import Arm
from robot_daemon.config import ConfigError, DaemonConfig, default_config_text, load_config
from robot_daemon.service import Service
from robot_daemon.systemd_notify import SYSLOG_PRIORITY, Notifier, under_journald
from shared.transport import missing_files, to_zenoh_config

__all__ = ["main", "build_arm", "ScaledClock", "configure_logging"]

log = logging.getLogger("robot_daemon")


class ScaledClock:
    """Monotonic seconds that run ``scale`` times faster than real time (simulated arm only)."""

    def __init__(self, scale: float, clock=time.monotonic):
        if not (math.isfinite(scale) and scale > 0):
            raise ValueError(f"scale must be positive, got {scale!r}")
        self._scale = scale
        self._clock = clock
        self._t0 = clock()

    def __call__(self) -> float:
        return self._t0 + self._scale * (self._clock() - self._t0)


def build_arm(config: DaemonConfig) -> tuple[Arm, ScaledClock | None]:
    """The configured backend, not yet connected, and the clock to poll it with (None = real time).

    Raises
    ------
    ValueError
        The backend's own validation refused a setting (e.g. ``[sim] start_q_deg`` outside the joint limits).
    """
    backend = config.robot.backend
    if backend == "sim":
        from robot_daemon.sim_arm import SimArm

        sim = config.sim
        clock = None if sim.time_scale == 1.0 else ScaledClock(sim.time_scale)
        start_q_rad = None if sim.start_q_deg is None else [math.radians(q) for q in sim.start_q_deg]
        return SimArm(model=sim.model, clock=clock, start_q_rad=start_q_rad, start_fingers=sim.start_fingers), clock
    from robot_daemon.kinova.kinova_arm import KinovaArm

    k = config.kinova
    arm = KinovaArm(k.library_path, family=backend.removeprefix("kinova-"), serial_prefix=k.serial_prefix,
                    layout_override=k.layout_override, ethernet=k.ethernet, home_on_connect=k.home_on_connect,
                    init_fingers=k.init_fingers, call_timeout_s=k.call_timeout_s, home_timeout_s=k.home_timeout_s,
                    init_fingers_timeout_s=k.init_fingers_timeout_s, startup_timeout_s=k.startup_timeout_s)
    return arm, None


class _JournalFormatter(logging.Formatter):
    """``<priority>logger: message``: journald stamps the line and files it at that level."""

    def format(self, record: logging.LogRecord) -> str:
        priority = SYSLOG_PRIORITY.get(record.levelno, 6 if record.levelno < logging.WARNING else 3)
        return f"<{priority}>" + super().format(record).replace("\n", " | ")


def configure_logging(level: str = "INFO") -> None:
    """Log to stderr: plain timestamped lines in a terminal, level-prefixed lines without time under journald."""
    handler = logging.StreamHandler(sys.stderr)
    if under_journald():
        handler.setFormatter(_JournalFormatter("%(name)s: %(message)s"))
    else:
        handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    root = logging.getLogger()
    root.handlers[:] = [handler]
    root.setLevel(level)


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="gaze-robot-daemon",
                                     description="Robot daemon: Zenoh goal intake, safety envelope, arm control.")
    parser.add_argument("--config", metavar="FILE", help="TOML config (see --print-default-config)")
    parser.add_argument("--print-default-config", action="store_true",
                        help="print the commented default config and exit")
    parser.add_argument("--check-config", action="store_true", help="validate --config and exit")
    parser.add_argument("--log-level", default="INFO", choices=["DEBUG", "INFO", "WARNING", "ERROR"])
    return parser


def tls_problems(cfg) -> list[str]:
    """The TLS files of ``cfg`` (a ``TransportConfig``) that do not load as PEM, as ``"field: path (why)"``.

    Each is loaded with :mod:`ssl` the way a TLS stack must load it at start (CA bundle; certificate chain with
    its key). Paths are resolved as Zenoh resolves them at start: as given, against the working directory.
    """
    import ssl

    tls = cfg.tls
    if tls is None:
        return []
    problems = []
    if tls.root_ca_certificate is not None:
        try:
            ssl.SSLContext(ssl.PROTOCOL_TLS_CLIENT).load_verify_locations(cafile=tls.root_ca_certificate)
        except (ssl.SSLError, OSError) as e:
            problems.append(f"tls.root_ca_certificate: {os.path.abspath(tls.root_ca_certificate)} is not a PEM "
                            f"certificate ({e})")
    for side in ("listen", "connect"):
        certificate, key = getattr(tls, f"{side}_certificate"), getattr(tls, f"{side}_private_key")
        if certificate is None:
            continue
        try:  # an encrypted key would make ssl prompt on the terminal; Zenoh cannot use one either
            ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER).load_cert_chain(certificate, key, password=lambda: b"")
        except (ssl.SSLError, OSError) as e:
            problems.append(f"tls.{side}_certificate / tls.{side}_private_key: {os.path.abspath(certificate)} with "
                            f"{os.path.abspath(key)} is not a PEM certificate and its unencrypted key ({e})")
    return problems


def library_problem(config: DaemonConfig) -> str:
    """Why the Kinova backend could never load its vendor library ('' when it is a file, or the backend is sim)."""
    path = config.kinova.library_path
    if not config.robot.backend.startswith("kinova") or path is None or os.path.isfile(path):
        return ""
    what = "is a folder" if os.path.isdir(path) else "does not exist"
    return (f"[kinova] library_path {path} {what} (relative paths are resolved against the config file's folder): "
            "the daemon would start and retry 'library not found' forever")


def _check_config(config_path: str, config: DaemonConfig) -> int:
    """``--check-config``: what the daemon would find at start, resolved as it resolves it."""
    problems = [f"cannot read {p}" for p in missing_files(config.zenoh)] or tls_problems(config.zenoh)
    if library_problem(config):
        problems.append(library_problem(config))
    if not problems:
        try:
            to_zenoh_config(config.zenoh)
        except ValueError as e:
            problems.append(str(e))
    if problems:
        for problem in problems:
            log.error("invalid configuration: %s: %s", config_path, problem)
        return 2
    print(f"{config_path}: ok (robot {config.robot.robot_id}, backend {config.robot.backend})")
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = _parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as e:  # --help, or a usage error already printed
        return int(e.code or 0)
    if args.print_default_config:
        sys.stdout.write(default_config_text())
        return 0
    if not args.config:
        parser.print_usage(sys.stderr)
        print("gaze-robot-daemon: error: --config FILE is required", file=sys.stderr)
        return 2
    configure_logging(args.log_level)
    try:
        config = load_config(args.config)
        arm, arm_clock = build_arm(config)
    except (ConfigError, ValueError) as e:
        log.error("invalid configuration: %s", e)
        return 2
    if args.check_config:
        return _check_config(args.config, config)

    import zenoh

    zenoh.init_log_from_env_or("error")
    service = Service(config, arm, notifier=Notifier.from_environment(), arm_clock_s=arm_clock)

    def on_signal(signum, _frame):
        service.request_stop()  # only a flag: the loop notices, stops the arm and returns

    previous = {s: signal.signal(s, on_signal) for s in (signal.SIGTERM, signal.SIGINT)}
    try:
        return service.run()
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)


if __name__ == "__main__":
    sys.exit(main())
