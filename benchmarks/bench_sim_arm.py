"""SimArm cost per 10 ms firmware cycle: ours (warm-started Levenberg–Marquardt IK) against a naive cycle
(the same trajectory, IK by scipy's generic ``least_squares`` with finite-difference Jacobians, seeded with the
present joints), measured in the same run on the same continuous motion: four goals around the home pose at
the firmware's top speeds, each replaced by the next after 1.5 s, before it is reached, so the timed cycles
are moving ones.

Also reports the CPU seconds ours needs for 10 s of simulated motion (the target: well under one second).

    python -m benchmarks.bench_sim_arm
"""

from __future__ import annotations

import json
import time
from collections import Counter

import numpy as np
from scipy.optimize import least_squares

from benchmarks.timing import compare, time_calls
from robot_daemon import jaco2_kinematics as kin
from robot_daemon import trajectory as traj
from robot_daemon.arm import MotionLimits
from robot_daemon.sim_arm import SimArm
from shared.geometry import matrix_from_quat, matrix_from_rotvec, quat_from_matrix, rotvec_from_matrix

CYCLES = 1000  # 10 s of simulated motion
GOAL_EVERY = 150
LIMITS = MotionLimits(max_speed_m_s=0.2, max_angular_speed_rad_s=1.07)
_HOME_T = kin.forward(kin.J2N6S300.home_q_rad)
OFFSETS_M = [(0.0, -0.3, 0.0), (0.15, -0.1, -0.15), (-0.05, 0.05, 0.1), (0.1, -0.25, 0.05)]
TURNS_RAD = [(0.0, 0.0, 0.4), (0.2, 0.0, 0.0), (0.0, 0.0, 0.3), (0.0, 0.15, 0.0)]


def goals():
    """(position (3,), orientation wxyz (4,)) of the scripted goals."""
    return [(_HOME_T[:3, 3] + np.array(offset), quat_from_matrix(matrix_from_rotvec(turn) @ _HOME_T[:3, :3]))
            for offset, turn in zip(OFFSETS_M, TURNS_RAD)]


class OurCycle:
    """One ``SimArm.poll`` per call, 10 ms of simulated time apart."""

    def __init__(self):
        self.arm = SimArm()
        self.arm.connect()
        self.arm.poll(0.0)
        self.goals = goals()
        self.cycle = 0
        self.statuses = []

    def __call__(self):
        if self.cycle % GOAL_EVERY == 0:
            position, orientation = self.goals[(self.cycle // GOAL_EVERY) % len(self.goals)]
            self.arm.move_to(position, orientation, LIMITS)
        self.cycle += 1
        self.statuses.append(self.arm.poll(self.cycle * traj.FIRMWARE_DT_S).status)


class NaiveCycle:
    """The same motion, one trajectory step then a generic least-squares IK from the present joints."""

    def __init__(self):
        self.q = kin.J2N6S300.home_q_rad.copy()
        self.state = traj.CartesianState.at_rest(_HOME_T[:3, 3], _HOME_T[:3, :3])
        self.goals = goals()
        self.goal = None
        self.cycle = 0
        self.worst_position_error_m = 0.0

    def __call__(self):
        if self.cycle % GOAL_EVERY == 0:
            position, orientation = self.goals[(self.cycle // GOAL_EVERY) % len(self.goals)]
            self.goal = traj.CartesianGoal.of(position, matrix_from_quat(orientation), LIMITS)
        self.cycle += 1
        self.state = traj.step_toward(self.state, self.goal)
        target_p, target_R = self.state.position_m, self.state.R_base_tool

        def residual(q):
            T = kin.forward(q)
            return np.concatenate([T[:3, 3] - target_p, 0.1 * rotvec_from_matrix(T[:3, :3] @ target_R.T)])

        bounds = (np.where(kin.J2N6S300.limited, kin.J2N6S300.lower_rad, -np.inf),
                  np.where(kin.J2N6S300.limited, kin.J2N6S300.upper_rad, np.inf))
        self.q = least_squares(residual, self.q, bounds=bounds, xtol=1e-10, ftol=1e-10).x
        kin.singularity_measure(self.q)
        error = np.linalg.norm(kin.forward(self.q)[:3, 3] - target_p)
        self.worst_position_error_m = max(self.worst_position_error_m, float(error))


def cpu_seconds_for_motion(cycles: int = CYCLES) -> float:
    cycle = OurCycle()
    t0 = time.process_time()
    for _ in range(cycles):
        cycle()
    return time.process_time() - t0


def main() -> dict:
    print(f"SimArm: one 10 ms firmware cycle during continuous motion ({CYCLES} cycles = 10 s simulated)")
    ours = OurCycle()
    ours_timing = time_calls("ours: SimArm.poll", ours, runs=CYCLES, warmup=0)
    naive = NaiveCycle()
    naive_timing = time_calls("naive: scipy least_squares IK", naive, runs=CYCLES // 4, warmup=0)
    result = compare(ours_timing, naive_timing)
    statuses = dict(Counter(s.value for s in ours.statuses))
    cpu_s = cpu_seconds_for_motion()
    print(f"  statuses over the timed cycles: {statuses}")
    print(f"  CPU for 10 s of simulated motion: {cpu_s:.3f} s")
    print(f"  naive IK worst position error: {naive.worst_position_error_m * 1e6:.1f} µm")
    result.update({"statuses": statuses, "cpu_s_per_10_s_simulated": round(cpu_s, 4)})
    return result


if __name__ == "__main__":
    print(json.dumps(main(), indent=2))
