"""The daemon's loop with the real ``KinovaArm`` on the compiled fake vendor library: a worker that segfaults or
hangs on purpose surfaces as an arm fault, the arm is stopped, goals are refused, and the daemon recovers."""

from __future__ import annotations

import pytest
from kinova_fake.build import build_fake_library
from test_daemon_controller import Clock, alive, goal, run

from robot_daemon.config import config_from_dict
from robot_daemon.kinova.worker import FAULT_ENV
from robot_daemon.main import build_arm
from robot_daemon.service import Controller, CycleInput
from shared.messages import ArmMode

pytestmark = pytest.mark.timeout(120)

TARGET = (0.3, -0.2, 0.45)


@pytest.fixture(scope="module")
def library(tmp_path_factory):
    return build_fake_library(tmp_path_factory.mktemp("kinova_usb"), "usb")


def vendor_calls(tmp_path) -> list[str]:
    """The fake library's call log, across every worker process that loaded it."""
    path = tmp_path / "calls.log"
    return [line.split(" ")[0] for line in path.read_text().splitlines()] if path.exists() else []


@pytest.fixture()
def clean_env(monkeypatch, tmp_path):
    monkeypatch.setenv("KINOVA_FAKE_LOG", str(tmp_path / "calls.log"))
    for name in ("KINOVA_FAKE_SKIP_COMM_LAYER", "KINOVA_FAKE_INIT_CODE", "KINOVA_FAKE_RETRACT_TYPE",
                 "KINOVA_FAKE_STUCK", "KINOVA_FAKE_HOME_MS", "KINOVA_FAKE_POSE_ERROR_AT", FAULT_ENV):
        monkeypatch.delenv(name, raising=False)
    return monkeypatch


def kinova_controller(library, **kinova):
    config = config_from_dict({
        "robot": {"backend": "kinova-usb", "reconnect_initial_s": 0.5},
        "kinova": {"library_path": str(library), "layout_override": "kinova-ros-7dof", "startup_timeout_s": 60.0,
                   **kinova},
    })
    arm, arm_clock = build_arm(config)
    assert arm_clock is None and arm.backend_name == "kinova-usb"
    clock = Clock()
    return Controller(arm, config, clock_s=clock, clock_unix_ns=clock.unix_ns), arm, clock


@pytest.mark.parametrize("fault, words", [
    ("segfault:GetCartesianPosition:4", "SIGSEGV"),
    ("hang:GetCartesianPosition:4", "ArmTimeout"),
])
def test_a_crashing_or_hanging_worker_faults_stops_and_recovers(library, clean_env, tmp_path, fault, words):
    clean_env.setenv(FAULT_ENV, fault)  # read by the first worker only: the restarted one behaves
    controller, arm, clock = kinova_controller(library, call_timeout_s=0.5)
    try:
        out = run(controller, clock, CycleInput(liveliness=(alive(),)))  # connect + poll: two pose reads
        clean_env.delenv(FAULT_ENV)
        assert out.ready and out.state.backend == "kinova-usb"
        out = run(controller, clock, CycleInput(goal=goal(clock, 1, TARGET)))
        assert out.refusals == () and out.state.mode is ArmMode.MOVING
        out = run(controller, clock)  # the fourth GetCartesianPosition: the worker dies or hangs
        assert out.state.mode is ArmMode.FAULT and not out.state.connected and not out.ready
        assert words in out.state.detail and "GetCartesianPosition" in out.state.detail
        # Stopped: a new worker ran InitAPI and erased the firmware's trajectory queue the dead one left.
        calls = vendor_calls(tmp_path)
        assert calls.count("InitAPI") == 2
        after_restart = calls[len(calls) - calls[::-1].index("InitAPI"):]
        assert "EraseAllTrajectories" in after_restart and "SendAdvanceTrajectory" not in after_restart
        out = run(controller, clock, CycleInput(goal=goal(clock, 2, TARGET)))
        assert [r.check for r in out.refusals] == ["not_ready"]
        clock.t_s += 0.5  # the reconnect backoff
        out = run(controller, clock)
        assert out.ready and out.state.mode is ArmMode.STOPPED and out.state.detail == "recovered from a fault"
        assert controller.status()["faults"] == 1
        out = run(controller, clock, CycleInput(goal=goal(clock, 3, TARGET)))
        assert out.refusals == () and out.state.mode is ArmMode.MOVING
        for _ in range(100):
            out = run(controller, clock, dt_s=0.1)
            if out.state.goal_reached:
                break
        assert out.state.goal_reached and out.state.position_m == pytest.approx(TARGET, abs=1e-4)
    finally:
        controller.stop_and_close("test over")


def test_the_arm_is_homed_at_start_without_blocking_and_never_by_a_recovery(library, clean_env, tmp_path):
    clean_env.setenv("KINOVA_FAKE_RETRACT_TYPE", "5")  # every worker's fake arm is away from Home
    clean_env.setenv("KINOVA_FAKE_POSE_ERROR_AT", "3")  # read by the first worker only
    controller, arm, clock = kinova_controller(library)
    try:
        out = run(controller, clock, CycleInput(liveliness=(alive(),)))
        clean_env.delenv("KINOVA_FAKE_POSE_ERROR_AT")
        assert out.ready and out.state.mode is ArmMode.HOMING  # connect returned; the worker homes
        for _ in range(10**6):  # until the worker reports MoveHome done (a few ms of real time)
            out = run(controller, clock)
            if out.state.mode is not ArmMode.HOMING:
                break
        assert out.ready and out.state.mode is ArmMode.IDLE
        out = run(controller, clock)  # the third pose read fails once: a USB hiccup
        assert out.state.mode is ArmMode.FAULT and "1022" in out.state.detail
        clock.t_s += 0.5  # the reconnect backoff
        out = run(controller, clock)
        assert out.ready and out.state.mode is not ArmMode.HOMING
        calls = vendor_calls(tmp_path)
        assert calls.count("InitAPI") == 2 and calls.count("MoveHome") == 1
        assert calls.index("MoveHome") < len(calls) - calls[::-1].index("InitAPI") - 1  # before the recovery
    finally:
        controller.stop_and_close("test over")


def test_a_missing_library_keeps_the_daemon_disconnected_and_retrying(tmp_path, clean_env):
    controller, arm, clock = kinova_controller(tmp_path / "USBCommandLayerUbuntu.so")
    try:
        out = run(controller, clock, CycleInput(goal=goal(clock, 1, TARGET)))
        assert out.state.mode is ArmMode.DISCONNECTED and "not found" in out.state.detail
        assert "retrying in 0.5 s" in out.state.detail and out.refusals[0].check == "not_ready"
    finally:
        controller.stop_and_close("test over")
