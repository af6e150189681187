"""Supervision of the Kinova worker process: start it, talk to it with a timeout on every call, detect
its crash or hang, and kill it.

``WorkerProcess`` is not thread-safe; ``KinovaArm`` serialises every use under its one lock.
"""

from __future__ import annotations

import os
import select
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from robot_daemon.arm import ArmError, ArmOperationError, ArmTimeout, ArmUnavailable
from robot_daemon.kinova.protocol import FrameDecoder, FrameError, encode_frame, error_from_wire

__all__ = ["WorkerProcess", "describe_exit"]

_PACKAGE_ROOT = Path(__file__).resolve().parents[2]
_KILL_WAIT_S = 5.0


def describe_exit(returncode: int | None) -> str:
    if returncode is None:
        return "still running"
    if returncode < 0:
        try:
            name = signal.Signals(-returncode).name
        except ValueError:
            name = f"signal {-returncode}"
        return f"killed by {name} (exit code {returncode})"
    return f"exited with code {returncode}"


class WorkerProcess:
    """One worker child process hosting the vendor library at ``library_path``.

    Parameters
    ----------
    library_path
        The command layer (``USBCommandLayerUbuntu.so`` or ``EthCommandLayerUbuntu.so``). Its directory is
        prepended to the child's ``LD_LIBRARY_PATH`` so the command layer's bare-name ``dlopen`` of the comm
        layer finds a comm layer installed next to it.
    family, layout_override
        Passed to ``raw.load_library`` in the child.
    startup_timeout_s
        How long the child may take to start and load the library.
    env
        Environment for the child (default: this process's), before ``LD_LIBRARY_PATH`` is adjusted.
    """

    def __init__(self, library_path: str | os.PathLike, *, family: str = "usb", layout_override: str | None = None,
                 startup_timeout_s: float = 20.0, env: dict[str, str] | None = None):
        self._library_path = Path(library_path).absolute()
        self._family = family
        self._layout_override = layout_override
        self._startup_timeout_s = startup_timeout_s
        self._env = env
        self._proc: subprocess.Popen | None = None
        self._to_worker: int | None = None
        self._from_worker: int | None = None
        self._decoder = FrameDecoder()
        self._inbox: list[dict] = []
        self._next_id = 1
        self._last_call: str | None = None
        self._pending: tuple[int, str, float, float] | None = None  # id, op, deadline, timeout

    # --- lifecycle ----------------------------------------------------------------------------------------

    @property
    def alive(self) -> bool:
        return self._proc is not None and self._proc.poll() is None

    @property
    def pid(self) -> int | None:
        return None if self._proc is None else self._proc.pid

    @property
    def pending(self) -> str | None:
        """The op submitted with :meth:`submit` that has not answered yet."""
        return None if self._pending is None else self._pending[1]

    def start(self) -> dict:
        """Spawn the worker and wait for it to load the library; returns its hello (pid, sha256, layout)."""
        if self._proc is not None:
            raise RuntimeError("WorkerProcess.start() called twice")
        env = dict(os.environ if self._env is None else self._env)
        library_dir = str(self._library_path.parent)
        env["LD_LIBRARY_PATH"] = os.pathsep.join(p for p in (library_dir, env.get("LD_LIBRARY_PATH")) if p)
        env["PYTHONPATH"] = os.pathsep.join(p for p in (str(_PACKAGE_ROOT), env.get("PYTHONPATH")) if p)
        request_read, request_write = os.pipe()
        reply_read, reply_write = os.pipe()
        command = [sys.executable, "-m", "robot_daemon.kinova.worker", "--library", str(self._library_path),
                   "--family", self._family, "--fd-in", str(request_read), "--fd-out", str(reply_write)]
        if self._layout_override:
            command += ["--layout-override", self._layout_override]
        try:
            # subprocess execs at once (no Python runs in a forked copy of a process that may hold zenoh threads).
            self._proc = subprocess.Popen(command, env=env, stdin=subprocess.DEVNULL,
                                          pass_fds=(request_read, reply_write), close_fds=True)
        except OSError as exc:
            for fd in (request_read, request_write, reply_read, reply_write):
                os.close(fd)
            raise ArmUnavailable(f"cannot start the Kinova worker: {exc}") from exc
        finally:
            if self._proc is not None:
                os.close(request_read)
                os.close(reply_write)
        self._to_worker, self._from_worker = request_write, reply_read
        try:
            return self._await(0, "start-up", time.monotonic() + self._startup_timeout_s, self._startup_timeout_s)
        except ArmOperationError as exc:
            self._reap()  # a worker that could not load the library exits by itself
            raise ArmUnavailable(str(exc), code=exc.code, function=exc.function) from exc
        except BaseException:
            self._reap()
            raise

    def close(self, *, timeout_s: float = 2.0) -> list[str]:
        """Ask the worker to stop the arm and CloseAPI, then reap it (killed if it does not comply).

        Returns the vendor failures it reported while closing. Never raises for a dead or hung worker.
        """
        failures: list[str] = []
        if self.alive and self._pending is None:
            try:
                failures = list(self.call("close", timeout_s=timeout_s) or [])
            except ArmError as exc:
                failures = [str(exc)]
        self._reap(grace_s=timeout_s)
        return failures

    def kill(self) -> None:
        """Kill the worker at once (a hung vendor call cannot be interrupted any other way)."""
        self._reap(grace_s=0.0)

    def _reap(self, *, grace_s: float = 0.0) -> int | None:
        proc = self._proc
        for fd in (self._to_worker, self._from_worker):
            if fd is not None:
                os.close(fd)
        self._to_worker = self._from_worker = None
        self._pending = None
        if proc is None:
            return None
        try:
            proc.wait(timeout=grace_s) if grace_s > 0 else None
        except subprocess.TimeoutExpired:
            pass
        if proc.poll() is None:
            proc.kill()
        return proc.wait(timeout=_KILL_WAIT_S)

    # --- calls ----------------------------------------------------------------------------------------------

    def call(self, op: str, args: dict | None = None, *, timeout_s: float) -> Any:
        """Run ``op`` in the worker and return its result; raise its ``ArmError``, or ``ArmTimeout`` (worker
        killed) when it takes longer than ``timeout_s``, or ``ArmUnavailable`` when the worker died."""
        if self._pending is not None:
            raise ArmOperationError(f"Kinova worker is busy with {self._pending[1]}; cannot run {op}")
        request_id = self._send(op, args)
        return self._await(request_id, op, time.monotonic() + timeout_s, timeout_s)

    def submit(self, op: str, args: dict | None = None, *, timeout_s: float) -> None:
        """Start ``op`` without waiting (for ``MoveHome``); collect it with :meth:`poll_pending`."""
        if self._pending is not None:
            raise ArmOperationError(f"Kinova worker is busy with {self._pending[1]}; cannot start {op}")
        request_id = self._send(op, args)
        self._pending = (request_id, op, time.monotonic() + timeout_s, timeout_s)

    def poll_pending(self) -> tuple[bool, Any]:
        """``(False, None)`` while the submitted op runs, ``(True, result)`` once it answered; raises like
        :meth:`call` (including ``ArmTimeout`` once its timeout passed)."""
        if self._pending is None:
            raise RuntimeError("no submitted op to poll")
        request_id, op, deadline, timeout_s = self._pending
        if time.monotonic() < deadline:
            self._receive(0.0, op, timeout_s)
            if not any(message.get("id") == request_id for message in self._inbox):
                return False, None
        self._pending = None
        return True, self._await(request_id, op, deadline, timeout_s)

    def _send(self, op: str, args: dict | None) -> int:
        if self._proc is None or self._to_worker is None:
            raise ArmUnavailable(f"the Kinova worker is not running; cannot run {op} (connect() starts a new one)")
        if self._proc.poll() is not None:
            self._died(op)
        request_id = self._next_id
        self._next_id += 1
        self._last_call = None  # breadcrumbs are per request
        data = encode_frame({"id": request_id, "op": op, "args": args or {}})
        try:
            view = memoryview(data)
            while view:
                view = view[os.write(self._to_worker, view):]
        except OSError:  # broken pipe: the worker died between calls
            self._died(op)
        return request_id

    def _await(self, request_id: int, op: str, deadline: float, timeout_s: float) -> Any:
        expired = False
        while True:
            reply = self._take_reply(request_id)
            if reply is not None:
                return self._result_of(reply, op)
            if expired:
                self._timed_out(op, timeout_s)
            remaining = deadline - time.monotonic()
            expired = remaining <= 0  # one last look at the pipe before giving up
            self._receive(remaining, op, timeout_s)

    def _receive(self, wait_s: float, op: str, timeout_s: float) -> None:
        if self._from_worker is None:
            self._died(op)
        ready, _, _ = select.select([self._from_worker], [], [], max(wait_s, 0.0))
        if not ready:
            return
        data = os.read(self._from_worker, 1 << 16)
        if not data:
            self._died(op)
        try:
            messages = self._decoder.feed(data)
        except FrameError as exc:
            self.kill()
            raise ArmUnavailable(f"Kinova worker sent a corrupt reply during {op}: {exc}; killed it") from exc
        for message in messages:
            if "calling" in message:
                self._last_call = str(message["calling"])
            else:
                self._inbox.append(message)

    def _take_reply(self, request_id: int) -> dict | None:
        for i, message in enumerate(self._inbox):
            if message.get("id") == request_id:
                del self._inbox[i]
                return message
        return None

    def _result_of(self, reply: dict, op: str) -> Any:
        if reply.get("ok"):
            return reply.get("result")
        raise error_from_wire(reply.get("error") or {}, op=op)

    def _where(self) -> str:
        return f" (last vendor call: {self._last_call})" if self._last_call else ""

    def _timed_out(self, op: str, timeout_s: float):
        pid, where = self.pid, self._where()
        self.kill()
        raise ArmTimeout(f"Kinova worker did not answer {op} within {timeout_s:.1f} s{where}; killed it (pid {pid})",
                         function=self._last_call)

    def _died(self, op: str):
        pid, where = self.pid, self._where()
        returncode = self._reap(grace_s=1.0)
        raise ArmUnavailable(f"Kinova worker {pid} died during {op}{where}: {describe_exit(returncode)}",
                             function=self._last_call)
