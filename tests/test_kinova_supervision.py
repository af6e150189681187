"""The supervised worker process end to end, with the compiled fake library as the vendor library, and
fault injection: a worker that segfaults on purpose and one that hangs. KinovaArm must report it, never
block its caller beyond the call's timeout, treat the arm as stopped, and recover with a new worker."""

from __future__ import annotations

import hashlib
import os
import signal
import struct

import pytest
from kinova_fake.build import build_fake_library, eth_path, usb_path  # noqa: F401 (fixtures)

from robot_daemon.arm import ArmInitError, ArmTimeout, ArmUnavailable, MotionLimits, MotionStatus
from robot_daemon.kinova.client import WorkerProcess, describe_exit
from robot_daemon.kinova.kinova_arm import EthernetSettings, KinovaArm
from robot_daemon.kinova.worker import FAULT_ENV

pytestmark = pytest.mark.timeout(120)

OVERRIDE = "kinova-ros-7dof"
LIMITS = MotionLimits(max_speed_m_s=0.1, max_angular_speed_rad_s=0.6)
START = ["GetAPIVersion", "InitAPI", "GetDevices", "SetActiveDevice", "GetClientConfigurations", "StartControlAPI",
         "StopControlAPI", "EraseAllTrajectories", "StartControlAPI", "GetQuickStatus"]


@pytest.fixture()
def log(tmp_path, monkeypatch):
    """The fake library's call log, written by whichever worker process loads it."""
    path = tmp_path / "calls.log"
    monkeypatch.setenv("KINOVA_FAKE_LOG", str(path))
    for name in ("KINOVA_FAKE_SKIP_COMM_LAYER", "KINOVA_FAKE_INIT_CODE", "KINOVA_FAKE_RETRACT_TYPE", "KINOVA_FAKE_STUCK",
                 "KINOVA_FAKE_HOME_MS", FAULT_ENV):
        monkeypatch.delenv(name, raising=False)

    def read() -> list[tuple[str, bytes]]:
        if not path.exists():
            return []
        lines = [line.split(" ") for line in path.read_text().splitlines()]
        return [(name, bytes.fromhex(data)) for name, data in lines]

    return read


def names(entries) -> list[str]:
    return [name for name, _ in entries]


def make_arm(path, **options) -> KinovaArm:
    options.setdefault("layout_override", OVERRIDE)
    options.setdefault("startup_timeout_s", 60.0)
    options.setdefault("home_settle_s", 0.0)
    return KinovaArm(path, **options)


def poll_until(arm, status, *, t0=0.0, max_polls=200):
    for i in range(max_polls):
        snapshot = arm.poll(t0 + 0.1 * i)
        if snapshot.status is status or not snapshot.healthy:
            return snapshot
    return snapshot


def last_start(calls: list[str]) -> int:
    """Where the last worker's start-up begins in the call log."""
    return len(calls) - 1 - calls[::-1].index("GetAPIVersion")


# --- the worker as a process ------------------------------------------------------------------------------------


def test_end_to_end_connect_home_move_close(usb_path, log, monkeypatch):
    monkeypatch.setenv("KINOVA_FAKE_RETRACT_TYPE", "5")
    arm = make_arm(usb_path)
    arm.connect()  # succeeds only because the worker's LD_LIBRARY_PATH lets InitAPI dlopen the comm layer
    assert poll_until(arm, MotionStatus.IDLE).status is MotionStatus.IDLE  # homed
    assert names(log())[:16] == START + ["GetCartesianPosition", "GetQuickStatus", "StopControlAPI",
                                         "EraseAllTrajectories", "StartControlAPI", "MoveHome"]
    arm.move_to((0.3, -0.2, 0.45), (1.0, 0.0, 0.0, 0.0), LIMITS)
    snapshot = poll_until(arm, MotionStatus.REACHED)
    assert snapshot.healthy and snapshot.status is MotionStatus.REACHED
    assert snapshot.position_m == pytest.approx((0.3, -0.2, 0.45), abs=1e-6)
    sent = [data for name, data in log() if name == "SendAdvanceTrajectory"]
    assert len(sent) >= 2 and len(set(sent)) == 1  # the same goal, re-sent
    assert struct.unpack_from("<6f", sent[0], 8)[:3] == pytest.approx((0.3, -0.2, 0.45))
    assert struct.unpack_from("<ii", sent[0], 76) == (1, 0)
    arm.set_fingers((6800.0, 3400.0, 0.0))
    assert arm.poll(30.0).fingers == (6800.0, 3400.0, 0.0)
    arm.close()
    assert names(log())[-3:] == ["EraseAllTrajectories", "StopControlAPI", "CloseAPI"]


def test_an_arm_that_does_not_move_stalls_and_is_halted(usb_path, log, monkeypatch):
    monkeypatch.setenv("KINOVA_FAKE_STUCK", "1")
    arm = make_arm(usb_path)
    arm.connect()
    arm.move_to((0.5, 0.3, 0.2), (1.0, 0.0, 0.0, 0.0), LIMITS)
    snapshot = poll_until(arm, MotionStatus.STALLED)
    assert snapshot.healthy and snapshot.status is MotionStatus.STALLED
    assert names(log())[-4:] == ["GetCartesianPosition", "StopControlAPI", "EraseAllTrajectories", "StartControlAPI"]
    arm.close()


def test_comm_layer_missing_from_the_library_directory_is_explained(tmp_path, log):
    library = build_fake_library(tmp_path / "lonely", "usb", with_comm_layer=False)
    arm = make_arm(library)
    with pytest.raises(ArmInitError) as info:
        arm.connect()
    assert info.value.code == 2002 and "LD_LIBRARY_PATH" in str(info.value)
    assert names(log()) == ["GetAPIVersion", "InitAPI", "CloseAPI"]
    assert not arm.poll(0.0).healthy


def test_unknown_library_is_refused_by_the_worker_naming_its_hash(usb_path, log):
    arm = KinovaArm(usb_path, startup_timeout_s=60.0)
    with pytest.raises(ArmUnavailable, match=hashlib.sha256(usb_path.read_bytes()).hexdigest()):
        arm.connect()
    assert log() == []  # nothing was called


def test_missing_library_is_unavailable(tmp_path, log):
    with pytest.raises(ArmUnavailable, match="not found"):
        make_arm(tmp_path / "USBCommandLayerUbuntu.so").connect()


def test_no_arm_attached(usb_path, log, monkeypatch):
    monkeypatch.setenv("KINOVA_FAKE_INIT_CODE", "1015")
    with pytest.raises(ArmUnavailable) as info:
        make_arm(usb_path).connect()
    assert info.value.code == 1015
    assert names(log()) == ["GetAPIVersion", "InitAPI", "CloseAPI"]


def test_ethernet_worker(eth_path, log):
    arm = make_arm(eth_path, family="ethernet", ethernet=EthernetSettings(local_ip="192.168.100.2"))
    arm.connect()
    assert arm.poll(0.0).healthy
    arm.close()
    entries = log()
    assert names(entries)[:2] == ["Ethernet_GetAPIVersion", "Ethernet_InitEthernetAPI"]
    config = entries[1][1]
    assert config[0:4] == bytes([192, 168, 100, 2]) and config[16:20] == bytes([192, 168, 100, 11])
    assert names(entries)[-1] == "Ethernet_CloseAPI"


def test_worker_ignores_sigterm_and_stops_the_arm_when_its_parent_goes(usb_path, log):
    worker = WorkerProcess(usb_path, layout_override=OVERRIDE, startup_timeout_s=60.0)
    hello = worker.start()
    assert hello["layout"] == OVERRIDE and hello["pid"] == worker.pid
    worker.call("start", timeout_s=10.0)
    os.kill(worker.pid, signal.SIGTERM)  # systemd signals the whole cgroup; the daemon decides
    assert worker.call("read_pose", timeout_s=10.0)["pose"][2] == pytest.approx(0.5096)
    proc = worker._proc
    os.close(worker._to_worker)  # what the worker sees when the daemon dies
    worker._to_worker = None
    assert proc.wait(timeout=30) == 0
    assert names(log())[-3:] == ["EraseAllTrajectories", "StopControlAPI", "CloseAPI"]
    worker.kill()


# --- fault injection -----------------------------------------------------------------------------------------------


def test_segfault_in_a_call_is_reported_and_a_new_worker_recovers(usb_path, log, monkeypatch):
    monkeypatch.setenv(FAULT_ENV, "segfault:GetCartesianPosition:2")  # the first poll after connect
    arm = make_arm(usb_path)
    arm.connect()
    arm.move_to((0.4, -0.2, 0.45), (1.0, 0.0, 0.0, 0.0), LIMITS)
    snapshot = arm.poll(1.0)
    assert not snapshot.healthy and snapshot.status is MotionStatus.STOPPED
    assert "SIGSEGV" in snapshot.detail and "-11" in snapshot.detail and "GetCartesianPosition" in snapshot.detail
    with pytest.raises(ArmUnavailable, match="not connected"):
        arm.move_to((0.4, -0.2, 0.45), (1.0, 0.0, 0.0, 0.0), LIMITS)
    monkeypatch.delenv(FAULT_ENV)
    arm.stop()  # restarts the worker: InitAPI + EraseAllTrajectories stop the firmware's queue
    assert names(log())[-11:] == START + ["GetCartesianPosition"]
    snapshot = arm.poll(2.0)
    assert snapshot.healthy and snapshot.status is MotionStatus.STOPPED
    arm.move_to((0.25, -0.25, 0.5), (1.0, 0.0, 0.0, 0.0), LIMITS)
    assert poll_until(arm, MotionStatus.REACHED, t0=3.0).status is MotionStatus.REACHED
    arm.close()


def test_segfault_during_init_api_fails_connect_and_the_next_connect_works(usb_path, log, monkeypatch):
    monkeypatch.setenv(FAULT_ENV, "segfault:InitAPI")  # what a foreign-owned KinovaMutex semaphore does
    arm = make_arm(usb_path)
    with pytest.raises(ArmUnavailable) as info:
        arm.connect()
    assert "InitAPI" in str(info.value) and "SIGSEGV" in str(info.value)
    assert info.value.function == "InitAPI"
    arm.close()
    monkeypatch.delenv(FAULT_ENV)
    arm.connect()
    assert arm.poll(0.0).healthy
    arm.close()


def test_hanging_call_times_out_kills_the_worker_and_a_new_one_recovers(usb_path, log, monkeypatch):
    monkeypatch.setenv(FAULT_ENV, "hang:GetCartesianPosition:2")
    arm = make_arm(usb_path, call_timeout_s=0.5)
    arm.connect()
    pid = arm._worker.pid
    snapshot = arm.poll(1.0)  # returns after the 0.5 s call timeout, not never
    assert not snapshot.healthy and snapshot.status is MotionStatus.STOPPED
    assert "ArmTimeout" in snapshot.detail and "GetCartesianPosition" in snapshot.detail
    with pytest.raises(ProcessLookupError):
        os.kill(pid, 0)  # killed and reaped
    monkeypatch.delenv(FAULT_ENV)
    arm.connect()
    assert arm._worker.pid != pid
    assert arm.poll(2.0).healthy
    arm.close()


def test_move_home_that_never_returns_at_connect_loses_the_arm_after_its_timeout(usb_path, log, monkeypatch):
    monkeypatch.setenv("KINOVA_FAKE_RETRACT_TYPE", "5")
    monkeypatch.setenv(FAULT_ENV, "hang:MoveHome")
    arm = make_arm(usb_path, home_timeout_s=1.0)
    arm.connect()
    pid = arm._worker.pid
    snapshot = poll_until(arm, None, max_polls=10**6)  # until unhealthy
    assert not snapshot.healthy and snapshot.status is MotionStatus.STOPPED
    assert "ArmTimeout" in snapshot.detail and "MoveHome" in snapshot.detail and "1.0 s" in snapshot.detail
    with pytest.raises(ProcessLookupError):
        os.kill(pid, 0)  # killed and reaped
    arm.close()


def test_connect_does_not_wait_for_homing_and_stop_interrupts_it(usb_path, log, monkeypatch):
    monkeypatch.setenv("KINOVA_FAKE_RETRACT_TYPE", "5")
    monkeypatch.setenv("KINOVA_FAKE_HOME_MS", "30000")
    arm = make_arm(usb_path)
    arm.connect()  # returns while the worker is blocked in MoveHome for 30 s
    assert arm.poll(0.0).status is MotionStatus.HOMING
    first = arm._worker.pid
    arm.stop()
    assert arm._worker.pid != first
    with pytest.raises(ProcessLookupError):
        os.kill(first, 0)
    calls = names(log())  # the killed worker may or may not have reached MoveHome; the new one never calls it
    assert calls.count("InitAPI") == 2 and calls[last_start(calls):] == START + ["GetCartesianPosition"]
    snapshot = arm.poll(1.0)
    assert snapshot.healthy and snapshot.status is MotionStatus.STOPPED
    arm.close()


def test_close_while_homing_erases_the_trajectory_before_closing(usb_path, log, monkeypatch):
    monkeypatch.setenv("KINOVA_FAKE_HOME_MS", "30000")
    arm = make_arm(usb_path)
    arm.connect()
    arm.home()
    assert arm.poll(0.0).status is MotionStatus.HOMING
    first = arm._worker.pid
    arm.close()
    with pytest.raises(ProcessLookupError):
        os.kill(first, 0)
    calls = names(log())
    assert calls.count("InitAPI") == 2 and calls[last_start(calls):] == START + [
        "GetCartesianPosition", "EraseAllTrajectories", "StopControlAPI", "CloseAPI"]
    assert not arm.poll(1.0).healthy


def test_stop_during_a_blocking_move_home_restarts_the_worker(usb_path, log, monkeypatch):
    monkeypatch.setenv("KINOVA_FAKE_HOME_MS", "30000")
    arm = make_arm(usb_path)
    arm.connect()
    first = arm._worker.pid
    arm.home()
    assert arm.poll(0.0).status is MotionStatus.HOMING  # the worker is blocked in MoveHome for 30 s
    arm.stop()
    assert arm._worker.pid != first
    snapshot = arm.poll(1.0)
    assert snapshot.healthy and snapshot.status is MotionStatus.STOPPED
    arm.close()


def test_describe_exit():
    assert describe_exit(-11) == "killed by SIGSEGV (exit code -11)"
    assert describe_exit(-9) == "killed by SIGKILL (exit code -9)"
    assert describe_exit(3) == "exited with code 3"
