"""Orientation of a goal pose from a surface normal (thesis Eq. 5.2–5.4) and the approach offset (§6.1).

A plane normal fixes two of the three rotational degrees of freedom. The thesis removes the third by
requiring that the pose's x axis projects onto the world (robot base) X–Y plane along world X:

    x = ŷ_world × z,   y = z × x        (Eq. 5.4, evaluated in the world frame)

which puts x in the world X–Z plane. When z is parallel to world y (a wall facing the robot, e.g. the
thesis location #3 with normal (0, −1, 0)) the cross product vanishes. A measured normal is never exactly
parallel, and near ±y the rule's x follows the direction of the normal's tiny x and z components: two looks
at the same wall would roll the tool by anything up to 180°. So "parallel" means within
``DEGENERATE_CONE_DEG`` of ±y, and there x is world −X made orthogonal to z. −X, not +X: it is what Eq. 5.4
gives all the way from a tabletop (z = −Z) through boards leaning back to the upright wall (z = (0, ±cos t,
−sin t) gives x = −X for every t), so that common family of surfaces keeps one roll. A continuous rule that
equals Eq. 5.4 outside the cone cannot exist (a tangent field round a pole that winds once cannot be filled
in without a zero), so the roll jumps at the cone's edge: by 90° for upright walls turned about the vertical, by 180° for
surfaces leaning forward (the underside of a shelf).

The goal for the tool looks *into* the surface: tool z = −normal, placed ``offset_m`` in front of it.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["orientation_from_z_axis", "goal_from_surface", "check_unit_vector", "DEGENERATE_CONE_DEG"]

_WORLD_X = np.array([1.0, 0.0, 0.0])
_WORLD_Y = np.array([0.0, 1.0, 0.0])
#: Within this angle of the reference axis a z axis counts as parallel to it (see the module docstring).
DEGENERATE_CONE_DEG = 10.0
_DEGENERATE_SIN = math.sin(math.radians(DEGENERATE_CONE_DEG))


def check_unit_vector(v, *, name: str = "vector", tol: float = 1e-6) -> np.ndarray:
    """Return ``v`` as a float64 (3,) array, normalised, or raise ``ValueError`` if zero or non-finite."""
    v = np.asarray(v, dtype=np.float64).reshape(-1)
    if v.shape != (3,) or not np.all(np.isfinite(v)):
        raise ValueError(f"{name} must be 3 finite numbers, got {v.tolist()}")
    norm = np.linalg.norm(v)
    if norm < tol:
        raise ValueError(f"{name} must not be zero, got {v.tolist()}")
    return v / norm


def orientation_from_z_axis(z_axis_world, *, reference_axis=_WORLD_Y) -> np.ndarray:
    """Rotation ``R_world_pose`` (3, 3) whose third column is ``z_axis_world`` (Eq. 5.2–5.4; within
    ``DEGENERATE_CONE_DEG`` of the reference axis, x is world −X made orthogonal to z).

    Parameters
    ----------
    z_axis_world : (3,) float
        Desired z axis of the pose in the world frame (normalised here).
    reference_axis : (3,) float, optional
        The axis crossed with z to get x; the thesis uses world y.

    Returns
    -------
    (3, 3) float64 proper rotation, columns ``[x, y, z]``.
    """
    z = check_unit_vector(z_axis_world, name="z_axis_world")
    reference = check_unit_vector(reference_axis, name="reference_axis")
    x = np.cross(reference, z)
    if np.linalg.norm(x) < _DEGENERATE_SIN:
        fallback = -_WORLD_X if abs(z @ _WORLD_X) < 0.9 else _WORLD_Y
        x = fallback - (fallback @ z) * z
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return np.column_stack([x, y, z])


def goal_from_surface(point_world_m, normal_world, *, offset_m: float = 0.15) -> np.ndarray:
    """``T_world_goal`` (4, 4): the tool ``offset_m`` in front of a surface point, tool z = −normal.

    Parameters
    ----------
    point_world_m : (3,) float
        Surface point in the world frame, metres.
    normal_world : (3,) float
        Surface normal in the world frame, pointing out of the surface (towards the viewer).
    offset_m : float
        Stand-off distance along the normal (thesis §6.1: 0.15 m).
    """
    point = np.asarray(point_world_m, dtype=np.float64).reshape(-1)
    if point.shape != (3,) or not np.all(np.isfinite(point)):
        raise ValueError(f"point_world_m must be 3 finite numbers, got {point.tolist()}")
    if not np.isfinite(offset_m) or offset_m < 0:
        raise ValueError(f"offset_m must be a finite distance >= 0, got {offset_m}")
    normal = check_unit_vector(normal_world, name="normal_world")
    T = np.eye(4)
    T[:3, :3] = orientation_from_z_axis(-normal)
    T[:3, 3] = point + offset_m * normal
    return T
