"""Jaco² 6-DOF kinematics from Kinova's classic Denavit–Hartenberg parameters (the ones in the arm's DSP).

Frames: ``base`` is Kinova's ``link_base`` (the robot base = our world frame); ``tool`` is the end-effector
point, classic-DH frame 6, which equals the URDF ``<prefix>_end_effector`` (``link_6`` offset 0.16 m).
Link ``i`` maps frame ``i`` into frame ``i-1`` as ``Rz(θᵢ) · Tz(dᵢ) · Tx(aᵢ) · Rx(αᵢ)`` with
``θᵢ = signᵢ · qᵢ + offsetᵢ``; ``q`` are the arm's joint angles in radians (``GetAngularPosition`` in
degrees, converted).

Two models: ``J2N6S300`` (non-spherical 60° wrist, the default) and ``J2S6S300`` (spherical wrist).
Joint limits are the URDF's: j2 47°–313°, j3 19°–341° (and j5 30°–330° on the spherical wrist); the other
joints turn without limit.

Only numpy. Inverse kinematics is a Levenberg–Marquardt least-squares solve on this forward model; its
expected failures (no convergence, a joint pinned at a limit) are values (``IKFailure``), not exceptions.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from shared.geometry import check_transform, rotvec_from_matrix

__all__ = [
    "Jaco2Model",
    "J2N6S300",
    "J2S6S300",
    "MODELS",
    "model_by_name",
    "check_joint_angles",
    "forward",
    "link_frames",
    "jacobian",
    "singularity_measure",
    "joint_limit_violation",
    "IKSolution",
    "IKFailure",
    "inverse",
    "ROTATION_WEIGHT_M",
]

#: Length that makes one radian of tool rotation weigh like this many metres of tool travel, wherever
#: position and orientation are mixed (IK residual, singularity measure).
ROTATION_WEIGHT_M = 0.1


@dataclass(frozen=True, eq=False)
class Jaco2Model:
    """One arm's classic-DH chain. Arrays have shape (6,); lengths in metres, angles in radians.

    ``lower_rad`` / ``upper_rad`` are ``-inf`` / ``+inf`` for continuous joints. ``T_base_root`` is the fixed
    transform in front of link 1 (identity for the non-spherical arm, ``Rx(π)`` for the spherical one).
    ``home_q_rad`` is the joint configuration the arm's Home button drives to.
    """

    name: str
    a_m: np.ndarray
    alpha_rad: np.ndarray
    d_m: np.ndarray
    theta_sign: np.ndarray
    theta_offset_rad: np.ndarray
    T_base_root: np.ndarray
    lower_rad: np.ndarray
    upper_rad: np.ndarray
    home_q_rad: np.ndarray

    def __post_init__(self):
        for field in ("a_m", "alpha_rad", "d_m", "theta_sign", "theta_offset_rad", "lower_rad", "upper_rad",
                      "home_q_rad"):
            value = np.array(getattr(self, field), dtype=np.float64)
            if value.shape != (6,):
                raise ValueError(f"{self.name}: {field} must have shape (6,), got {value.shape}")
            value.flags.writeable = False
            object.__setattr__(self, field, value)
        T = check_transform(self.T_base_root, name=f"{self.name}.T_base_root").copy()
        T.flags.writeable = False
        object.__setattr__(self, "T_base_root", T)
        # Constant parts of the link transforms, precomputed once: forward() runs a few thousand times per
        # simulated second.
        object.__setattr__(self, "_cos_alpha", np.cos(self.alpha_rad))
        object.__setattr__(self, "_sin_alpha", np.sin(self.alpha_rad))

    @property
    def limited(self) -> np.ndarray:
        """(6,) bool: which joints have finite limits."""
        return np.isfinite(self.lower_rad)

    @property
    def shoulder_position_m(self) -> np.ndarray:
        """(3,) float64: the shoulder (joint 2 axis on the joint 1 axis) in the base frame, metres."""
        return (self.T_base_root @ np.array([0.0, 0.0, self.d_m[0], 1.0]))[:3]


def _j2n6s300() -> Jaco2Model:
    d3, d4, d5, d6, e2 = 0.2073, 0.0741, 0.0741, 0.1600, 0.0098
    half_wrist = np.radians(30.0)
    ratio = np.sin(half_wrist) / np.sin(2.0 * half_wrist)
    deg = np.radians
    return Jaco2Model(
        name="j2n6s300",
        a_m=[0.0, 0.41, 0.0, 0.0, 0.0, 0.0],
        alpha_rad=[np.pi / 2, np.pi, np.pi / 2, 2 * half_wrist, 2 * half_wrist, np.pi],
        d_m=[0.2755, 0.0, -e2, -(d3 + ratio * d4), -ratio * (d4 + d5), -(ratio * d5 + d6)],
        theta_sign=[-1, 1, 1, 1, 1, 1],
        theta_offset_rad=[0.0, -np.pi / 2, np.pi / 2, 0.0, -np.pi, np.pi / 2],
        T_base_root=np.eye(4),
        lower_rad=[-np.inf, deg(47), deg(19), -np.inf, -np.inf, -np.inf],
        upper_rad=[np.inf, deg(313), deg(341), np.inf, np.inf, np.inf],
        # MoveIt SRDF "Home" of kinova-ros j2n6s300_moveit_config.
        home_q_rad=[4.8047, 2.9248, 1.002, 4.2032, 1.4458, 1.3233],
    )


def _j2s6s300() -> Jaco2Model:
    deg = np.radians
    T_base_root = np.diag([1.0, -1.0, -1.0, 1.0])  # Rx(π)
    return Jaco2Model(
        name="j2s6s300",
        a_m=[0.0, 0.41, 0.0, 0.0, 0.0, 0.0],
        alpha_rad=[np.pi / 2, np.pi, np.pi / 2, np.pi / 2, np.pi / 2, np.pi],
        d_m=[-0.2755, 0.0, -0.0098, -(0.2073 + 0.1038), 0.0, -(0.1038 + 0.16)],
        theta_sign=[1, 1, 1, 1, 1, 1],
        theta_offset_rad=[-np.pi, np.pi / 2, np.pi / 2, 0.0, 0.0, -np.pi / 2],
        T_base_root=T_base_root,
        lower_rad=[-np.inf, deg(47), deg(19), -np.inf, deg(30), -np.inf],
        upper_rad=[np.inf, deg(313), deg(341), np.inf, deg(330), np.inf],
        # kinova-ros publishes no home for the spherical arm; the non-spherical Home angles are used.
        home_q_rad=[4.8047, 2.9248, 1.002, 4.2032, 1.4458, 1.3233],
    )


J2N6S300 = _j2n6s300()
J2S6S300 = _j2s6s300()
MODELS = {J2N6S300.name: J2N6S300, J2S6S300.name: J2S6S300}


def model_by_name(name: str) -> Jaco2Model:
    """The model called ``name`` (``"j2n6s300"`` or ``"j2s6s300"``); ``ValueError`` for any other."""
    try:
        return MODELS[name]
    except (KeyError, TypeError):
        raise ValueError(f"unknown Jaco² model {name!r}; known: {sorted(MODELS)}") from None


def check_joint_angles(q_rad, *, name: str = "q_rad") -> np.ndarray:
    """Return ``q_rad`` as a float64 (6,) array of finite joint angles, or raise ``ValueError``."""
    q = np.asarray(q_rad, dtype=np.float64)
    if q.shape != (6,):
        raise ValueError(f"{name} must have shape (6,), got {q.shape}")
    if not np.all(np.isfinite(q)):
        raise ValueError(f"{name} contains non-finite values: {q.tolist()}")
    return q


def _link_transforms(q: np.ndarray, model: Jaco2Model) -> np.ndarray:
    """(6, 4, 4): link i's ``T_{i-1}_i`` for joint angles ``q`` (already checked)."""
    theta = model.theta_sign * q + model.theta_offset_rad
    ct, st = np.cos(theta), np.sin(theta)
    ca, sa = model._cos_alpha, model._sin_alpha
    A = np.zeros((6, 4, 4))
    A[:, 0, 0] = ct
    A[:, 0, 1] = -st * ca
    A[:, 0, 2] = st * sa
    A[:, 0, 3] = model.a_m * ct
    A[:, 1, 0] = st
    A[:, 1, 1] = ct * ca
    A[:, 1, 2] = -ct * sa
    A[:, 1, 3] = model.a_m * st
    A[:, 2, 1] = sa
    A[:, 2, 2] = ca
    A[:, 2, 3] = model.d_m
    A[:, 3, 3] = 1.0
    return A


def _frames(q: np.ndarray, model: Jaco2Model) -> np.ndarray:
    A = _link_transforms(q, model)
    frames = np.empty((7, 4, 4))
    frames[0] = model.T_base_root
    for i in range(6):
        frames[i + 1] = frames[i] @ A[i]
    return frames


def link_frames(q_rad, *, model: Jaco2Model = J2N6S300) -> np.ndarray:
    """Every DH frame in the base frame.

    Returns
    -------
    (7, 4, 4) float64
        ``[T_base_root, T_base_1, …, T_base_6]``; ``T_base_6`` is ``T_base_tool``.
    """
    return _frames(check_joint_angles(q_rad), model)


def forward(q_rad, *, model: Jaco2Model = J2N6S300) -> np.ndarray:
    """``T_base_tool`` (4, 4) float64 for joint angles ``q_rad`` (6,) in radians."""
    return _frames(check_joint_angles(q_rad), model)[6]


def _jacobian_from_frames(frames: np.ndarray, model: Jaco2Model) -> np.ndarray:
    z = frames[:6, :3, 2].T  # (3, 6): joint axes
    lever = frames[6, :3, 3:4] - frames[:6, :3, 3].T  # (3, 6): joint origins to the tool point
    J = np.empty((6, 6))
    # z × lever, written out: np.cross costs more than the rest of the Jacobian on 6 columns.
    J[0] = z[1] * lever[2] - z[2] * lever[1]
    J[1] = z[2] * lever[0] - z[0] * lever[2]
    J[2] = z[0] * lever[1] - z[1] * lever[0]
    J[3:] = z
    return J * model.theta_sign


def jacobian(q_rad, *, model: Jaco2Model = J2N6S300) -> np.ndarray:
    """Geometric Jacobian of the tool point, in the base frame.

    Returns
    -------
    (6, 6) float64
        Rows 0–2 map joint rates (rad/s) to tool-point velocity (m/s); rows 3–5 to angular velocity (rad/s),
        both expressed in the base frame.
    """
    q = check_joint_angles(q_rad)
    return _jacobian_from_frames(_frames(q, model), model)


def _weighted(J: np.ndarray) -> np.ndarray:
    Jw = J.copy()
    Jw[3:] *= ROTATION_WEIGHT_M
    return Jw


def singularity_measure(q_rad, *, model: Jaco2Model = J2N6S300) -> float:
    """Smallest singular value of the Jacobian with rotation rows weighted by ``ROTATION_WEIGHT_M``.

    In metres per radian: the slowest tool motion (translation, plus rotation counted at 0.1 m per rad) that
    one rad/s of joint motion can produce in the worst direction. 0 at a singularity; a few centimetres per
    radian in the open workspace.
    """
    return _singularity_from_frames(_frames(check_joint_angles(q_rad), model), model)


def _singularity_from_frames(frames: np.ndarray, model: Jaco2Model) -> float:
    return float(np.linalg.svd(_weighted(_jacobian_from_frames(frames, model)), compute_uv=False)[-1])


def joint_limit_violation(q_rad, *, model: Jaco2Model = J2N6S300) -> str:
    """``""`` if ``q_rad`` is inside the joint limits, else a sentence naming the first joint outside."""
    q = check_joint_angles(q_rad)
    for i in np.flatnonzero(model.limited):
        for side, limit, outside in (("below", model.lower_rad[i], q[i] < model.lower_rad[i]),
                                     ("above", model.upper_rad[i], q[i] > model.upper_rad[i])):
            if outside:
                return f"joint {i + 1} at {np.degrees(q[i]):.1f}° is {side} its limit {np.degrees(limit):.0f}°"
    return ""


@dataclass(frozen=True)
class IKSolution:
    """Joint angles that put the tool on the goal.

    Attributes
    ----------
    q_rad : (6,) float64
        Joint angles in radians, inside the joint limits.
    T_base_tool : (4, 4) float64
        ``forward(q_rad)``.
    singularity_m : float
        ``singularity_measure(q_rad)``.
    position_error_m, rotation_error_rad : float
        Remaining distance and geodesic angle between ``forward(q_rad)`` and the goal.
    iterations : int
        Levenberg–Marquardt steps taken (0 when the seed already solved it).
    """

    q_rad: np.ndarray
    T_base_tool: np.ndarray
    singularity_m: float
    position_error_m: float
    rotation_error_rad: float
    iterations: int

    def __bool__(self) -> bool:
        return True


@dataclass(frozen=True)
class IKFailure:
    """No solution within tolerance from this seed. ``q_rad`` is the best configuration found (inside the
    limits) and the errors are its distance from the goal; ``reason`` says why the solve ended."""

    reason: str
    q_rad: np.ndarray
    position_error_m: float
    rotation_error_rad: float
    iterations: int

    def __bool__(self) -> bool:
        return False


IKResult = IKSolution | IKFailure


def _pose_error(T_goal: np.ndarray, T: np.ndarray) -> np.ndarray:
    """(6,): goal minus current, position (m) then rotation vector of ``R_goal R^T`` (rad, base frame)."""
    error = np.empty(6)
    error[:3] = T_goal[:3, 3] - T[:3, 3]
    R = T_goal[:3, :3] @ T[:3, :3].T
    cos_angle = 0.5 * (R[0, 0] + R[1, 1] + R[2, 2] - 1.0)
    if cos_angle > -0.5:
        # Below 120° the axis is well conditioned in the skew part (sin θ · axis), and this is the IK's hot
        # path (warm starts sit within a fraction of a degree); larger angles go through the quaternion.
        axis_sin = 0.5 * np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
        sin_angle = math.sqrt(float(axis_sin @ axis_sin))
        if sin_angle < 1e-15:
            error[3:] = axis_sin
        else:
            error[3:] = axis_sin * (math.atan2(sin_angle, cos_angle) / sin_angle)
    else:
        error[3:] = rotvec_from_matrix(R)
    return error


def inverse(
    T_base_tool_goal,
    q_seed_rad,
    *,
    model: Jaco2Model = J2N6S300,
    tol_m: float = 1e-6,
    tol_rad: float = 1e-5,
    max_iterations: int = 100,
) -> IKResult:
    """Joint angles near ``q_seed_rad`` that put the tool at ``T_base_tool_goal``.

    Levenberg–Marquardt with Sugihara's damping (residual energy plus a small constant) on the residual
    ``[Δposition; ROTATION_WEIGHT_M · Δrotation]``; a step that does not lower the residual is retried with
    ten times the damping. Limited joints are clamped into their range after every step, so the solver
    slides along a limit; a goal that needs a joint past its limit ends pinned there, as an ``IKFailure``.
    The solution is the local one the seed leads to: seed with the current joints to stay on the arm's
    branch.

    Parameters
    ----------
    T_base_tool_goal : (4, 4) array_like
        Goal pose of the tool in the base frame (metres).
    q_seed_rad : (6,) array_like
        Start configuration, radians; clamped into the joint limits first.
    tol_m, tol_rad : float
        Converged when the position error is ≤ ``tol_m`` and the rotation error ≤ ``tol_rad``.
    max_iterations : int
        Accepted or rejected steps, together, before giving up.

    Returns
    -------
    IKSolution or IKFailure
        Truthy solution, or a falsy failure with ``reason`` and the best configuration found.
    """
    T_goal = check_transform(T_base_tool_goal, name="T_base_tool_goal")
    q = np.clip(check_joint_angles(q_seed_rad, name="q_seed_rad"), model.lower_rad, model.upper_rad)
    if not (tol_m > 0 and tol_rad > 0):
        raise ValueError(f"tolerances must be positive, got tol_m={tol_m}, tol_rad={tol_rad}")
    if max_iterations < 1:
        raise ValueError(f"max_iterations must be >= 1, got {max_iterations}")

    weights = np.array([1.0, 1.0, 1.0, ROTATION_WEIGHT_M, ROTATION_WEIGHT_M, ROTATION_WEIGHT_M])
    frames = _frames(q, model)
    error = _pose_error(T_goal, frames[6])
    residual = error * weights
    energy = 0.5 * float(residual @ residual)
    damping_scale = 1.0
    iterations = 0

    def converged(e: np.ndarray) -> bool:
        return float(np.linalg.norm(e[:3])) <= tol_m and float(np.linalg.norm(e[3:])) <= tol_rad

    while not converged(error) and iterations < max_iterations:
        iterations += 1
        Jw = _jacobian_from_frames(frames, model) * weights[:, None]
        # 1e-6 keeps the step bounded in singular directions (rad per metre of residual ~ 1 / (2·1e-3)).
        damping = damping_scale * (energy + 1e-6)
        step = np.linalg.solve(Jw.T @ Jw + damping * np.eye(6), Jw.T @ residual)
        q_new = np.clip(q + step, model.lower_rad, model.upper_rad)
        frames_new = _frames(q_new, model)
        error_new = _pose_error(T_goal, frames_new[6])
        residual_new = error_new * weights
        energy_new = 0.5 * float(residual_new @ residual_new)
        if energy_new < energy:
            q, frames, error, residual, energy = q_new, frames_new, error_new, residual_new, energy_new
            damping_scale = max(damping_scale / 10.0, 1.0)
        else:
            damping_scale *= 10.0
            if damping_scale > 1e8:
                break

    position_error = float(np.linalg.norm(error[:3]))
    rotation_error = float(np.linalg.norm(error[3:]))
    if converged(error):
        return IKSolution(q_rad=q, T_base_tool=frames[6], singularity_m=_singularity_from_frames(frames, model),
                          position_error_m=position_error, rotation_error_rad=rotation_error, iterations=iterations)
    at_limit = model.limited & ((q <= model.lower_rad + 1e-9) | (q >= model.upper_rad - 1e-9))
    distance = f"{position_error * 1000:.2f} mm and {np.degrees(rotation_error):.3f}° from the goal"
    if np.any(at_limit):
        i = int(np.flatnonzero(at_limit)[0])
        reason = f"joint {i + 1} at its limit ({np.degrees(q[i]):.0f}°), {distance}"
    elif damping_scale > 1e8:
        reason = f"no further progress (local minimum or singularity), {distance}"
    else:
        reason = f"not converged after {max_iterations} iterations, {distance}"
    return IKFailure(reason=reason, q_rad=q, position_error_m=position_error, rotation_error_rad=rotation_error,
                     iterations=iterations)
