"""``KinovaArm``: the real Jaco² behind the ``Arm`` protocol, driving the vendor library in a worker process.

Every vendor call runs in the supervised worker (``client.WorkerProcess``) with a timeout. A worker that
crashes or hangs is killed, reported (``ArmUnavailable`` / ``ArmTimeout``, or ``healthy=False`` from
``poll``), and the arm is treated as stopped; ``connect()`` starts a new worker, and so does the first
``stop()`` or ``close()`` after such a failure, because the firmware keeps executing its trajectory FIFO
after the worker died and only a fresh ``InitAPI`` + ``EraseAllTrajectories`` stops it.

The arm moves by itself only once: the first successful ``connect()`` of a ``KinovaArm`` homes an arm
that is not at Home (kinova-ros does so at driver start). A later ``connect()`` is a recovery after a
fault, and a recovery never moves the arm.

Liveness comes from getters only: with no arm attached the vendor setters still report success, so
every ``poll`` reads ``GetCartesianPosition`` and any failure makes the arm unhealthy.
"""

from __future__ import annotations

import ipaddress
import logging
import math
import os
import threading
from dataclasses import asdict, dataclass
from typing import Any, Callable

import numpy as np

from robot_daemon.arm import ArmError, ArmOperationError, ArmSnapshot, ArmUnavailable, MotionLimits, MotionStatus
from robot_daemon.kinova import firmware
from robot_daemon.kinova.client import WorkerProcess
from robot_daemon.kinova.goal_monitor import GoalMonitor, Verdict
from shared.geometry import (
    check_unit_quat,
    euler_xyz_from_matrix,
    matrix_from_euler_xyz,
    matrix_from_quat,
    quat_from_matrix,
)

__all__ = ["EthernetSettings", "KinovaArm", "speeds_for_firmware"]

log = logging.getLogger(__name__)

_READY_STANDBY = 1  # QuickStatus.RetractType when the arm is homed (layouts.RetractType.READY_STANDBY)


@dataclass(frozen=True)
class EthernetSettings:
    """Network settings of an Ethernet Jaco² (defaults: kinova-ros's)."""

    local_ip: str
    subnet_mask: str = "255.255.255.0"
    robot_ip: str = "192.168.100.11"
    local_cmd_port: int = 25000
    local_broadcast_port: int = 25025
    robot_port: int = 55000
    rx_timeout_ms: int = 1000

    def __post_init__(self):
        for name in ("local_ip", "subnet_mask", "robot_ip"):
            try:
                ipaddress.IPv4Address(getattr(self, name))
            except ValueError:
                raise ValueError(f"{name} must be an IPv4 address, got {getattr(self, name)!r}") from None
        for name in ("local_cmd_port", "local_broadcast_port", "robot_port"):
            if not 0 < int(getattr(self, name)) < 65536:
                raise ValueError(f"{name} must be a port number, got {getattr(self, name)!r}")
        if not 0 < int(self.rx_timeout_ms) < 2**31:
            raise ValueError(f"rx_timeout_ms must be positive, got {self.rx_timeout_ms!r}")


def speeds_for_firmware(limits: MotionLimits) -> tuple[float, float]:
    """(m/s, rad/s) for ``Limitations.speedParameter1/2``: the limits, lowered to the firmware's maximum.

    Raises
    ------
    ValueError
        A limit is not positive and finite.
    ArmOperationError
        A limit is below the firmware's minimum (0.04 m/s, 0.16 rad/s). The firmware refuses slower
        points, and raising the limit would move the arm faster than asked.
    """
    speeds = (float(limits.max_speed_m_s), float(limits.max_angular_speed_rad_s))
    if not all(math.isfinite(s) and s > 0 for s in speeds):
        raise ValueError(f"speed limits must be positive and finite, got {speeds}")
    too_slow = firmware.slower_than_firmware(*speeds)
    if too_slow:
        raise ArmOperationError(f"{too_slow}, so the goal is refused")
    return min(speeds[0], firmware.TRANSLATION_SPEED_RANGE_M_S[1]), min(speeds[1], firmware.ORIENTATION_SPEED_RANGE_RAD_S[1])


def _check_vector(values, count: int, name: str) -> tuple[float, ...]:
    array = np.asarray(values, dtype=np.float64)
    if array.shape != (count,) or not np.all(np.isfinite(array)):
        raise ValueError(f"{name} must be {count} finite numbers, got {values!r}")
    return tuple(float(v) for v in array)


@dataclass
class _ActiveGoal:
    pose: list[float]  # X, Y, Z m; ThetaX/Y/Z rad (Euler XYZ)
    speeds: tuple[float, float]
    monitor: GoalMonitor
    last_sent_t: float | None = None  # poll clock; None = sent since the last poll


class KinovaArm:
    """A Kinova Jaco² through the vendor's command-layer library (user-supplied, never vendored).

    Parameters
    ----------
    library_path
        ``USBCommandLayerUbuntu.so`` (or ``EthCommandLayerUbuntu.so``); its comm layer must sit in the
        same directory or be known to ``ldconfig``. Its sha256 must be a known layout.
    family
        ``"usb"`` or ``"ethernet"`` (then ``ethernet`` is required).
    serial_prefix
        Use the first arm whose serial number starts with this (default: the first arm).
    layout_override
        For a library whose sha256 is unknown: the layout the user vouches it has (``"kinova-ros-7dof"``).
    home_on_connect
        Home the arm after the first successful ``connect()`` of this object when it is not at Home
        (cartesian control needs one homing after power-up). The arm moves. ``connect()`` returns at
        once and ``poll`` reports HOMING until it is home; a later ``connect()`` (a recovery) never homes.
    init_fingers
        ``InitFingers`` at the first successful ``connect()`` (the fingers open fully), after its homing
        when there is one.
    home_settle_s
        Pause between stopping the arm and ``MoveHome`` (kinova-ros waits 1 s).
    call_timeout_s, home_timeout_s, init_fingers_timeout_s, startup_timeout_s
        Deadlines for ordinary calls, ``MoveHome``, ``InitFingers`` and worker start-up + ``InitAPI``.
    resend_interval_s
        The active goal is re-sent this often (poll clock) until reached.
    worker_factory
        Makes the worker handle (default: a ``WorkerProcess`` for ``library_path``); a seam for tests.
    """

    def __init__(self, library_path: str | os.PathLike, *, family: str = "usb", serial_prefix: str | None = None,
                 layout_override: str | None = None, ethernet: EthernetSettings | None = None,
                 home_on_connect: bool = True, init_fingers: bool = False, home_settle_s: float = 1.0,
                 call_timeout_s: float = 2.0, home_timeout_s: float = 60.0, init_fingers_timeout_s: float = 20.0, startup_timeout_s: float = 20.0,
                 resend_interval_s: float = firmware.RESEND_INTERVAL_S,
                 worker_factory: Callable[[], Any] | None = None):
        if family not in ("usb", "ethernet"):
            raise ValueError(f"family must be 'usb' or 'ethernet', got {family!r}")
        if family == "ethernet" and ethernet is None:
            raise ValueError("family='ethernet' needs ethernet=EthernetSettings(...)")
        if not (math.isfinite(home_settle_s) and 0.0 <= home_settle_s <= 10.0):
            raise ValueError(f"home_settle_s must be within 0–10 s, got {home_settle_s!r}")
        for name, value in (("call_timeout_s", call_timeout_s), ("home_timeout_s", home_timeout_s),
                            ("init_fingers_timeout_s", init_fingers_timeout_s),
                            ("startup_timeout_s", startup_timeout_s), ("resend_interval_s", resend_interval_s)):
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be positive, got {value!r}")
        self.backend_name = f"kinova-{family}"
        self._library_path = library_path
        self._serial_prefix = serial_prefix
        self._ethernet = ethernet
        self._home_on_connect = home_on_connect
        self._init_fingers = init_fingers
        self._call_timeout_s = call_timeout_s
        self._home_timeout_s = home_timeout_s
        self._home_settle_s = home_settle_s
        self._init_fingers_timeout_s = init_fingers_timeout_s
        self._startup_timeout_s = startup_timeout_s
        self._resend_interval_s = resend_interval_s
        self._worker_factory = worker_factory or (lambda: WorkerProcess(
            library_path, family=family, layout_override=layout_override, startup_timeout_s=startup_timeout_s))
        self._lock = threading.RLock()  # one lock around every use of the worker and of the state below
        self._worker = None
        self._device: dict | None = None
        self._pose: list[float] | None = None
        self._fingers = (0.0, 0.0, 0.0)
        self._status = MotionStatus.STOPPED
        self._detail = "not connected"
        self._goal: _ActiveGoal | None = None
        self._fifo_dirty = False  # points may be queued in the firmware; a new goal must erase them first
        self._stop_should_restart = False  # the worker died: the next stop()/close() restarts it to erase the FIFO
        self._connected_before = False  # a connect() succeeded once: later ones are recoveries and never home
        self._init_fingers_after_home = False

    # --- Arm protocol ---------------------------------------------------------------------------------------

    @property
    def device_info(self) -> dict | None:
        """What ``connect()`` learnt: serial, model, firmware, API version, client limits; None before."""
        with self._lock:
            return None if self._device is None else dict(self._device)

    def connect(self) -> None:
        """Start a worker, initialise the API and select the arm. Idempotent.

        The first successful connect homes an arm that is not at Home (``home_on_connect``) the way
        ``home()`` does, without waiting for it: ``poll`` reports HOMING meanwhile and ``stop()`` works.
        A later connect (a recovery) never moves the arm, nor the fingers; it only warns when the arm is
        not at Home.
        """
        with self._lock:
            if self._worker is not None and self._worker.alive:
                return
            first = not self._connected_before  # kinova-ros homes and opens the hand at driver start only
            self._start_worker(home=self._home_on_connect and first, init_fingers=self._init_fingers and first)

    def close(self) -> None:
        """Stop the arm and end the worker (idempotent; never raises).

        A worker blocked in ``MoveHome`` cannot take the close request and the firmware would go on
        homing, so it is replaced first by a fresh one, whose start-up erases the FIFO (as ``stop()`` does);
        so is a worker that died, whose FIFO the firmware would go on executing.
        """
        with self._lock:
            if (self._worker is not None and self._worker.pending is not None) or (
                    self._worker is None and self._stop_should_restart):
                try:
                    self._restart_to_stop("close")
                except ArmError as exc:
                    log.error("Kinova close could not restart the worker to stop the arm: %s", exc)
            worker, self._worker = self._worker, None
            self._goal = None
            self._fifo_dirty = False
            self._stop_should_restart = False
            self._status, self._detail = MotionStatus.STOPPED, "closed"
            if worker is not None:
                for failure in worker.close(timeout_s=self._call_timeout_s):
                    log.warning("Kinova close: %s", failure)

    def poll(self, t_monotonic_s: float) -> ArmSnapshot:
        """Read the measured pose (the liveness check), judge and re-send the active goal."""
        with self._lock:
            worker = self._worker
            if worker is None:
                return self._snapshot(t_monotonic_s, healthy=False)
            if worker.pending is not None:
                done_op = worker.pending
                try:
                    done, _ = worker.poll_pending()
                except ArmError as exc:
                    self._lose(exc)
                    return self._snapshot(t_monotonic_s, healthy=False)
                if not done:
                    return self._snapshot(t_monotonic_s)
                if self._init_fingers_after_home:
                    self._init_fingers_after_home = False
                    log.info("Kinova arm is home; InitFingers")
                    try:
                        worker.submit("init_fingers", timeout_s=self._init_fingers_timeout_s)
                    except ArmError as exc:
                        self._lose(exc)
                        return self._snapshot(t_monotonic_s, healthy=False)
                    return self._snapshot(t_monotonic_s)
                log.info("Kinova arm is %s", "home" if done_op == "move_home" else "ready (fingers initialised)")
                self._status, self._detail = MotionStatus.IDLE, ""
            try:
                self._read_pose(worker)
            except ArmError as exc:  # the liveness check failed, whatever the code
                self._lose(exc)
                return self._snapshot(t_monotonic_s, healthy=False)
            if self._goal is not None:
                try:
                    self._follow_goal(worker, t_monotonic_s)
                except ArmError:
                    pass  # _call abandoned the goal or lost the arm; the snapshot says which
            return self._snapshot(t_monotonic_s)

    def move_to(self, position_m, orientation_wxyz, limits: MotionLimits) -> None:
        """Send a cartesian goal (replacing any active one); progress shows in later ``poll`` results.

        Limits below the firmware's minimum speeds raise ``ArmOperationError`` and send nothing: the arm
        never moves faster than asked. Limits above its maximum are lowered to it.
        """
        position = _check_vector(position_m, 3, "position_m")
        R = matrix_from_quat(check_unit_quat(orientation_wxyz, name="orientation_wxyz"))
        if not isinstance(limits, MotionLimits):
            raise ValueError(f"limits must be a MotionLimits, got {type(limits).__name__}")
        speeds = speeds_for_firmware(limits)
        pose = [*position, *(float(a) for a in euler_xyz_from_matrix(R))]
        with self._lock:
            worker = self._require_worker("move_to")
            if worker.pending is not None:
                self._ignored_while_homing("goal")
                return
            self._call(worker, "send_goal", {"pose": pose, "speeds": list(speeds), "replace": self._fifo_dirty},
                       refusable=True)
            self._fifo_dirty = True
            self._goal = _ActiveGoal(pose, speeds, GoalMonitor(position, R))
            self._status, self._detail = MotionStatus.MOVING, ""

    def stop(self) -> None:
        """Stop now and abandon the goal: StopControlAPI + EraseAllTrajectories + StartControlAPI.

        After the worker died this restarts it (once) so the firmware's queued points are erased; while
        homing it kills the blocked worker and restarts it the same way.
        """
        with self._lock:
            worker = self._worker
            if worker is None and not self._stop_should_restart:
                raise ArmUnavailable(f"Kinova arm not connected ({self._detail}); nothing to stop")
            if worker is None or worker.pending is not None:
                self._restart_to_stop("stop")
            else:
                self._call(worker, "halt")
            self._goal = None
            self._fifo_dirty = False
            self._status, self._detail = MotionStatus.STOPPED, "stopped on request"

    def home(self) -> None:
        """Start homing: stop, settle, ``MoveHome``. It blocks the worker until home; ``poll`` reports
        HOMING meanwhile (and a lost arm at the next ``poll``)."""
        with self._lock:
            worker = self._require_worker("home")
            if worker.pending is not None:
                return
            self._submit_home(worker)

    def set_fingers(self, fingers) -> None:
        """Move the fingers (0 open … 6800 closed, clamped) while the arm holds its commanded pose."""
        lo, hi = firmware.FINGER_RANGE
        values = [min(max(f, lo), hi) for f in _check_vector(fingers, 3, "fingers")]
        with self._lock:
            worker = self._require_worker("set_fingers")
            if worker.pending is not None:
                self._ignored_while_homing("finger command")
                return
            self._call(worker, "set_fingers", {"fingers": values}, refusable=True)
            self._fifo_dirty = True
            if self._goal is not None:
                self._goal.last_sent_t = -math.inf  # the finger command erased the goal's points: re-send it

    def __enter__(self) -> "KinovaArm":
        self.connect()
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()

    # --- internals ------------------------------------------------------------------------------------------

    def _start_worker(self, *, home: bool, init_fingers: bool) -> None:
        """A new worker through start-up (which erases the FIFO); ``home``: start homing (not waiting for
        it) when the arm is not at Home, then ``init_fingers`` once it is."""
        self._discard_worker()
        self._status, self._detail = MotionStatus.STOPPED, "connecting"
        self._init_fingers_after_home = False
        worker = self._worker_factory()
        try:
            worker.start()
            args = {"serial_prefix": self._serial_prefix,
                    "ethernet": None if self._ethernet is None else asdict(self._ethernet)}
            device = worker.call("start", args, timeout_s=self._startup_timeout_s)
            retract_type = device["quick_status"]["RetractType"]
            at_home = retract_type == _READY_STANDBY
            if init_fingers and (at_home or not home):
                worker.call("init_fingers", timeout_s=self._init_fingers_timeout_s)
            self._read_pose(worker)
        except BaseException as exc:
            worker.close(timeout_s=self._call_timeout_s)
            self._detail = f"connect failed: {exc}"
            raise
        self._worker = worker
        self._device = device
        self._goal = None
        self._fifo_dirty = False
        self._stop_should_restart = False
        self._status, self._detail = MotionStatus.IDLE, ""
        log.info("Kinova arm connected: serial %s, model %s, firmware %s, API %s", device["serial"], device["model"],
                 ".".join(map(str, device["firmware"])), ".".join(map(str, device["api_version"])))
        if not at_home and home:
            log.info("Kinova arm %s is not at Home (RetractType %d): homing it", device["serial"], retract_type)
            self._submit_home(worker)
            self._init_fingers_after_home = init_fingers
        elif not at_home:
            log.warning("Kinova arm %s is not at Home (RetractType %d) and is not homed automatically; a home "
                        "command homes it", device["serial"], retract_type)
        self._connected_before = True

    def _restart_to_stop(self, why: str) -> None:
        """Replace a worker that is blocked (homing) or dead by a fresh one, whose start-up erases the FIFO."""
        if self._worker is not None:
            log.warning("Kinova %s requested during %s: killing the blocked worker and restarting it", why,
                        self._worker.pending)
        self._stop_should_restart = False
        self._start_worker(home=False, init_fingers=False)

    def _submit_home(self, worker) -> None:
        self._goal = None
        self._fifo_dirty = False
        try:
            worker.submit("move_home", {"settle_s": self._home_settle_s},
                          timeout_s=self._home_timeout_s + self._home_settle_s)
        except ArmError as exc:
            self._lose(exc)
            raise
        self._status, self._detail = MotionStatus.HOMING, ""

    def _discard_worker(self) -> None:
        if self._worker is not None:
            self._worker.kill()
            self._worker = None

    def _require_worker(self, what: str):
        if self._worker is None:
            raise ArmUnavailable(f"Kinova arm not connected ({self._detail}); cannot {what}")
        return self._worker

    def _call(self, worker, op: str, args: dict | None = None, *, refusable: bool = False) -> Any:
        """One worker call; a failure loses the arm, except that a ``refusable`` command the arm refused
        with an error code (worker alive) only abandons the goal: the connection is fine."""
        try:
            return worker.call(op, args, timeout_s=self._call_timeout_s)
        except ArmOperationError as exc:
            if refusable and worker.alive:
                self._abandon_goal(worker, exc)
            else:
                self._lose(exc)
            raise
        except ArmError as exc:
            self._lose(exc)
            raise

    def _abandon_goal(self, worker, exc: ArmError) -> None:
        """A refused command ends the goal. Its earlier points may still be queued in the firmware, which
        would go on executing them, so the arm is halted; if even that fails the arm is lost."""
        self._goal = None
        log.warning("Kinova command refused: %s", exc)
        if self._fifo_dirty:
            try:
                worker.call("halt", timeout_s=self._call_timeout_s)
            except ArmError as halt_exc:
                self._lose(halt_exc)
                return
            self._fifo_dirty = False
        self._status, self._detail = MotionStatus.STOPPED, f"command refused: {exc}"

    def _lose(self, exc: ArmError) -> None:
        """Any failure: the arm is treated as stopped and must be reconnected."""
        worker, self._worker = self._worker, None
        if worker is not None:
            if worker.alive:
                worker.close(timeout_s=self._call_timeout_s)
            else:
                self._stop_should_restart = True
        self._goal = None
        self._fifo_dirty = False
        self._status, self._detail = MotionStatus.STOPPED, f"{type(exc).__name__}: {exc}"
        log.error("Kinova arm lost: %s", exc)

    def _ignored_while_homing(self, what: str) -> None:
        self._detail = f"{what} ignored: homing in progress"
        log.warning("Kinova %s ignored: homing in progress", what)

    def _read_pose(self, worker) -> None:
        reading = worker.call("read_pose", timeout_s=self._call_timeout_s)
        pose, fingers = [float(v) for v in reading["pose"]], tuple(float(f) for f in reading["fingers"])
        if not all(math.isfinite(v) for v in (*pose, *fingers)):
            raise ArmOperationError(f"GetCartesianPosition returned a non-finite pose {pose}, fingers {fingers}",
                                    function="GetCartesianPosition")
        self._pose, self._fingers = pose, fingers

    def _follow_goal(self, worker, t_s: float) -> None:
        goal = self._goal
        progress = goal.monitor.update(t_s, self._pose[:3], matrix_from_euler_xyz(*self._pose[3:]))
        if progress.verdict is Verdict.REACHED:
            self._goal = None
            self._status, self._detail = MotionStatus.REACHED, ""
        elif progress.verdict is Verdict.STALLED:
            log.warning("Kinova goal abandoned: %s", progress.detail)
            self._call(worker, "halt")
            self._goal = None
            self._fifo_dirty = False
            self._status, self._detail = MotionStatus.STALLED, progress.detail
        elif goal.last_sent_t is None:
            goal.last_sent_t = t_s
        elif t_s - goal.last_sent_t >= 0.9 * self._resend_interval_s:  # slack: a 10 Hz loop jitters both ways
            self._call(worker, "resend_goal", {"pose": goal.pose, "speeds": list(goal.speeds)}, refusable=True)
            goal.last_sent_t = t_s

    def _snapshot(self, t_s: float, *, healthy: bool = True) -> ArmSnapshot:
        if self._pose is None:
            position, orientation = (0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0)
        else:
            position = tuple(self._pose[:3])
            orientation = tuple(float(q) for q in quat_from_matrix(matrix_from_euler_xyz(*self._pose[3:])))
        return ArmSnapshot(t_monotonic_s=t_s, position_m=position, orientation_wxyz=orientation,
                           fingers=self._fingers, status=self._status, healthy=healthy and self._worker is not None,
                           detail=self._detail)
