"""systemd integration without a dependency: ``sd_notify`` over ``$NOTIFY_SOCKET``, the watchdog interval,
and whether stderr goes to the journal.

The protocol (sd_notify(3)): newline-separated ``KEY=VALUE`` lines in one datagram to the AF_UNIX socket
named by ``NOTIFY_SOCKET``; a leading ``@`` means Linux's abstract namespace. Outside systemd the variable is
absent and every call is a no-op, so the daemon runs the same in a terminal, in tests and under systemd.
"""

from __future__ import annotations

import logging
import os
import socket
from collections.abc import Mapping

__all__ = ["Notifier", "under_journald", "SYSLOG_PRIORITY"]

log = logging.getLogger(__name__)

#: logging level → syslog priority, for the ``<N>`` prefix journald reads from stderr lines.
SYSLOG_PRIORITY = {logging.CRITICAL: 2, logging.ERROR: 3, logging.WARNING: 4, logging.INFO: 6, logging.DEBUG: 7}


class Notifier:
    """Sends service state to systemd.

    Parameters
    ----------
    socket_path : str or None
        ``$NOTIFY_SOCKET``; ``None`` disables notification.
    watchdog_usec : int or None
        ``$WATCHDOG_USEC``: systemd's watchdog timeout in microseconds; ``None`` = no watchdog.
    """

    def __init__(self, socket_path: str | None = None, *, watchdog_usec: int | None = None):
        if socket_path is not None and (not socket_path or socket_path[0] not in "/@"):
            raise ValueError(f"NOTIFY_SOCKET must be an absolute path or start with '@', got {socket_path!r}")
        if watchdog_usec is not None and watchdog_usec <= 0:
            raise ValueError(f"watchdog_usec must be positive, got {watchdog_usec}")
        self._address = None if socket_path is None else (
            "\0" + socket_path[1:] if socket_path.startswith("@") else socket_path)
        self._watchdog_usec = watchdog_usec
        self._socket: socket.socket | None = None
        self._failed = False

    @classmethod
    def from_environment(cls, environ: Mapping[str, str] | None = None) -> Notifier:
        """From ``NOTIFY_SOCKET``, ``WATCHDOG_USEC`` and ``WATCHDOG_PID`` (a watchdog meant for another
        process is ignored). Malformed values disable the feature with a warning."""
        env = os.environ if environ is None else environ
        path = env.get("NOTIFY_SOCKET") or None
        if path is not None and path[0] not in "/@":
            log.warning("ignoring NOTIFY_SOCKET=%r: neither an absolute path nor an abstract '@' name", path)
            path = None
        usec = None
        text = env.get("WATCHDOG_USEC")
        watchdog_pid = env.get("WATCHDOG_PID")
        if text and (watchdog_pid is None or watchdog_pid == str(os.getpid())):
            try:
                usec = int(text)
                if usec <= 0:
                    raise ValueError
            except ValueError:
                log.warning("ignoring WATCHDOG_USEC=%r: not a positive integer", text)
                usec = None
        return cls(path, watchdog_usec=usec)

    @property
    def enabled(self) -> bool:
        return self._address is not None

    @property
    def watchdog_interval_s(self) -> float | None:
        """How often to send ``WATCHDOG=1``: half the timeout, as sd_watchdog_enabled(3) recommends."""
        return None if self._watchdog_usec is None else self._watchdog_usec / 2e6

    def notify(self, *lines: str) -> bool:
        """Send ``lines`` as one datagram; ``True`` if sent. Never raises (a lost notification is logged once:
        systemd then times the service out, which is the right outcome for a daemon that cannot tell it)."""
        if self._address is None:
            return False
        for line in lines:
            if "\n" in line or "=" not in line:
                raise ValueError(f"a notification line is KEY=VALUE without newlines, got {line!r}")
        try:
            if self._socket is None:
                self._socket = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
            self._socket.sendto("\n".join(lines).encode("utf-8"), self._address)
            return True
        except OSError as e:
            if not self._failed:
                self._failed = True
                log.error("cannot notify systemd at %s: %s", self._address.replace("\0", "@"), e)
            return False

    def ready(self, status: str = "") -> bool:
        return self.notify("READY=1", *([f"STATUS={status}"] if status else []))

    def watchdog(self) -> bool:
        return self.notify("WATCHDOG=1")

    def stopping(self, status: str = "") -> bool:
        return self.notify("STOPPING=1", *([f"STATUS={status}"] if status else []))

    def status(self, text: str) -> bool:
        return self.notify(f"STATUS={text}")

    def close(self) -> None:
        if self._socket is not None:
            self._socket.close()
            self._socket = None


def under_journald(environ: Mapping[str, str] | None = None, *, stream_fd: int = 2) -> bool:
    """True when ``stream_fd`` (stderr) is the journal stream systemd connected (``$JOURNAL_STREAM`` is
    ``<device>:<inode>`` of it); then the journal adds timestamps and reads ``<N>`` priority prefixes."""
    env = os.environ if environ is None else environ
    value = env.get("JOURNAL_STREAM", "")
    try:
        device, inode = (int(part) for part in value.split(":"))
        st = os.fstat(stream_fd)
    except (ValueError, OSError):
        return False
    return (st.st_dev, st.st_ino) == (device, inode)
