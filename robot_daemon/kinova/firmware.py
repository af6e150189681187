"""Facts about the Jaco² firmware that the arm client, the worker and the simulator rely on (pure)."""

from __future__ import annotations

import math

#: Cartesian speed limits the firmware accepts per point (``SendAdvanceTrajectory``); outside → refused.
TRANSLATION_SPEED_RANGE_M_S = (0.04, 0.2)
ORIENTATION_SPEED_RANGE_RAD_S = (0.16, 1.07)


def slower_than_firmware(max_speed_m_s: float, max_angular_speed_rad_s: float) -> str:
    """Why the firmware cannot keep to these speed limits ("" if it can): it refuses slower points, and
    raising a limit to its minimum would move the arm faster than asked."""
    for name, value, minimum, unit in (("max_speed_m_s", max_speed_m_s, TRANSLATION_SPEED_RANGE_M_S[0], "m/s"),
                                       ("max_angular_speed_rad_s", max_angular_speed_rad_s,
                                        ORIENTATION_SPEED_RANGE_RAD_S[0], "rad/s")):
        if value < minimum:
            return (f"{name} = {value:g} {unit} is below the Jaco² firmware's minimum of {minimum:g} {unit}: the arm "
                    "cannot move that slowly")
    return ""

#: Finger positions: 0 fully open … ≈ 6800 fully closed (JACO² 3-finger hand; varies a little per unit).
FINGER_RANGE = (0.0, 6800.0)

#: Arrival, as kinova-ros judges it (but comparing rotations by angle, not Euler angles element-wise).
POSITION_TOLERANCE_M = 0.01
ANGLE_TOLERANCE_RAD = math.radians(2.0)

#: Stall: the firmware stops short of an unreachable goal without an error, so watch for progress.
STALL_INTERVAL_S = 1.0
STALL_DISTANCE_M = 0.005
STALL_ANGLE_RAD = 0.005

#: The goal is re-sent this often until it is reached (kinova-ros: without it the arm may stop halfway).
RESEND_INTERVAL_S = 0.1
