"""On a real Jaco² (opt-in): KINOVA_LIBRARY=/path/to/USBCommandLayerUbuntu.so pytest -m real_arm.

Optional: KINOVA_FAMILY=ethernet with KINOVA_LOCAL_IP=…, KINOVA_SERIAL=<serial prefix>. The arm is homed
if it is not, then moves 3 cm up and back at 0.05 m/s. Keep the workspace clear and a hand on the
emergency stop.
"""

from __future__ import annotations

import os
import time

import numpy as np
import pytest

from robot_daemon.arm import ArmUnavailable, MotionLimits, MotionStatus
from robot_daemon.kinova.kinova_arm import EthernetSettings, KinovaArm

pytestmark = [pytest.mark.real_arm, pytest.mark.timeout(300)]


@pytest.fixture(scope="module")
def arm():
    library = os.environ.get("KINOVA_LIBRARY")
    if not library or not os.path.isfile(library):
        pytest.skip("KINOVA_LIBRARY does not point to a Kinova command-layer library")
    family = os.environ.get("KINOVA_FAMILY", "usb")
    ethernet = EthernetSettings(local_ip=os.environ["KINOVA_LOCAL_IP"]) if family == "ethernet" else None
    arm = KinovaArm(library, family=family, ethernet=ethernet, serial_prefix=os.environ.get("KINOVA_SERIAL"))
    try:
        arm.connect()
    except ArmUnavailable as exc:
        arm.close()
        pytest.skip(f"no arm answers: {exc}")
    deadline = time.monotonic() + 90.0  # an arm away from Home is homed after the first connect, in the background
    while arm.poll(time.monotonic()).status is MotionStatus.HOMING and time.monotonic() < deadline:
        time.sleep(0.1)
    yield arm
    arm.stop()
    arm.close()


def wait_for_end_of_motion(arm, timeout_s=30.0):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        snapshot = arm.poll(time.monotonic())
        if snapshot.status is not MotionStatus.MOVING or not snapshot.healthy:
            return snapshot
        time.sleep(0.05)
    return snapshot


def test_real_arm_reports_a_plausible_pose(arm):
    snapshot = arm.poll(time.monotonic())
    assert snapshot.healthy, snapshot.detail
    assert 0.1 < np.linalg.norm(snapshot.position_m) < 1.0  # the tool point is within reach of the base
    assert abs(np.linalg.norm(snapshot.orientation_wxyz) - 1.0) < 1e-6
    assert arm.device_info["api_version"][0] == 5


def test_real_arm_moves_up_and_back_within_tolerance(arm):
    start = arm.poll(time.monotonic())
    limits = MotionLimits(max_speed_m_s=0.05, max_angular_speed_rad_s=0.3)
    for dz in (0.03, 0.0):
        goal = np.add(start.position_m, (0.0, 0.0, dz))
        arm.move_to(tuple(goal), start.orientation_wxyz, limits)
        snapshot = wait_for_end_of_motion(arm)
        assert snapshot.status is MotionStatus.REACHED, snapshot.detail
        assert np.linalg.norm(np.subtract(snapshot.position_m, goal)) <= 0.01
