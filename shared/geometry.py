"""Rotations and rigid transforms: the one place frames are converted.

Conventions (see ``docs/conventions.md``):

- ``T_a_b`` is a 4×4 homogeneous transform mapping points in frame *b* into frame *a*:
  ``p_a = T_a_b @ p_b``, so ``T_a_c = T_a_b @ T_b_c``.
- Rotation matrices are 3×3, proper orthonormal (det = +1), acting on column vectors.
- Quaternions are **scalar first** ``(w, x, y, z)``, unit norm, and are canonicalised to ``w >= 0``
  whenever this module produces one (``q`` and ``-q`` are the same rotation).
- Rotation vectors ("axis-angle") are ``axis * angle_rad``, shape (3,).
- Kinova Euler angles are "XYZ": ``R = Rx(theta_x) @ Ry(theta_y) @ Rz(theta_z)`` (radians).

Only numpy. No function here keeps state; invalid input raises ``ValueError`` naming the problem.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "check_rotation_matrix",
    "check_transform",
    "check_unit_quat",
    "quat_from_matrix",
    "matrix_from_quat",
    "quat_normalize",
    "quat_multiply",
    "quat_conjugate",
    "quat_canonical",
    "rotvec_from_matrix",
    "matrix_from_rotvec",
    "euler_xyz_from_matrix",
    "matrix_from_euler_xyz",
    "transform_from",
    "rotation_of",
    "translation_of",
    "invert_transform",
    "compose",
    "apply_transform",
    "rotation_angle_between",
    "mean_rotation",
    "rot_x",
    "rot_y",
    "rot_z",
]

_ORTHONORMAL_TOL = 1e-6
_UNIT_QUAT_TOL = 1e-6


# --- input checks ----------------------------------------------------------------------------------


def check_rotation_matrix(R, *, name: str = "R", tol: float = _ORTHONORMAL_TOL) -> np.ndarray:
    """Return ``R`` as a float64 (3, 3) array, or raise ``ValueError`` if it is not a rotation."""
    R = np.asarray(R, dtype=np.float64)
    if R.shape != (3, 3):
        raise ValueError(f"{name} must have shape (3, 3), got {R.shape}")
    if not np.all(np.isfinite(R)):
        raise ValueError(f"{name} contains non-finite values")
    err = np.max(np.abs(R.T @ R - np.eye(3)))
    if err > tol:
        raise ValueError(f"{name} is not orthonormal (max |R^T R - I| = {err:.3g})")
    if np.linalg.det(R) < 0:
        raise ValueError(f"{name} is a reflection (det < 0), not a rotation")
    return R


def check_transform(T, *, name: str = "T") -> np.ndarray:
    """Return ``T`` as a float64 (4, 4) rigid transform, or raise ``ValueError``."""
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"{name} must have shape (4, 4), got {T.shape}")
    if not np.all(np.isfinite(T)):
        raise ValueError(f"{name} contains non-finite values")
    if not np.allclose(T[3], (0.0, 0.0, 0.0, 1.0), atol=1e-9):
        raise ValueError(f"{name} last row must be (0, 0, 0, 1), got {T[3].tolist()}")
    check_rotation_matrix(T[:3, :3], name=f"{name}[:3, :3]")
    return T


def check_unit_quat(q, *, name: str = "q", tol: float = _UNIT_QUAT_TOL) -> np.ndarray:
    """Return ``q`` as a float64 (4,) array if it is a finite unit quaternion (w, x, y, z)."""
    q = np.asarray(q, dtype=np.float64)
    if q.shape != (4,):
        raise ValueError(f"{name} must have shape (4,), got {q.shape}")
    if not np.all(np.isfinite(q)):
        raise ValueError(f"{name} contains non-finite values")
    norm = float(np.linalg.norm(q))
    if abs(norm - 1.0) > tol:
        raise ValueError(f"{name} is not a unit quaternion (|q| = {norm:.9g})")
    return q


# --- elementary rotations ----------------------------------------------------------------------------


def rot_x(angle_rad: float) -> np.ndarray:
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(angle_rad: float) -> np.ndarray:
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(angle_rad: float) -> np.ndarray:
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


# --- quaternions -------------------------------------------------------------------------------------


def quat_canonical(q) -> np.ndarray:
    """Return the representative of ``±q`` with ``w >= 0`` (ties broken on the first non-zero of x, y, z)."""
    q = np.asarray(q, dtype=np.float64)
    for component in q:
        if component > 0.0:
            return q.copy()
        if component < 0.0:
            return -q
    return q.copy()


def quat_normalize(q) -> np.ndarray:
    """Scale ``q`` (4,) to unit norm; raise ``ValueError`` for a zero or non-finite quaternion."""
    q = np.asarray(q, dtype=np.float64)
    if q.shape != (4,):
        raise ValueError(f"quaternion must have shape (4,), got {q.shape}")
    norm = np.linalg.norm(q)
    if not np.isfinite(norm) or norm < 1e-12:
        raise ValueError(f"cannot normalise quaternion {q.tolist()}")
    return q / norm


def quat_multiply(q_a, q_b) -> np.ndarray:
    """Hamilton product ``q_a ⊗ q_b`` (w, x, y, z): the rotation ``q_b`` followed by ``q_a``."""
    wa, xa, ya, za = np.asarray(q_a, dtype=np.float64)
    wb, xb, yb, zb = np.asarray(q_b, dtype=np.float64)
    return np.array(
        [
            wa * wb - xa * xb - ya * yb - za * zb,
            wa * xb + xa * wb + ya * zb - za * yb,
            wa * yb - xa * zb + ya * wb + za * xb,
            wa * zb + xa * yb - ya * xb + za * wb,
        ]
    )


def quat_conjugate(q) -> np.ndarray:
    w, x, y, z = np.asarray(q, dtype=np.float64)
    return np.array([w, -x, -y, -z])


def matrix_from_quat(q) -> np.ndarray:
    """Rotation matrix (3, 3) from a unit quaternion (w, x, y, z)."""
    w, x, y, z = check_unit_quat(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def quat_from_matrix(R) -> np.ndarray:
    """Unit quaternion (w, x, y, z), ``w >= 0``, from a rotation matrix.

    Uses the largest-diagonal branch (Shepperd's method) so 180° rotations, where ``w`` vanishes,
    stay accurate.
    """
    R = check_rotation_matrix(R)
    trace = np.trace(R)
    diag = np.diag(R)
    if trace >= diag.max():
        s = 2.0 * np.sqrt(1.0 + trace)
        q = np.array([0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s])
    else:
        i = int(np.argmax(diag))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * np.sqrt(1.0 + R[i, i] - R[j, j] - R[k, k])
        q = np.empty(4)
        q[0] = (R[k, j] - R[j, k]) / s
        q[1 + i] = 0.25 * s
        q[1 + j] = (R[j, i] + R[i, j]) / s
        q[1 + k] = (R[k, i] + R[i, k]) / s
    return quat_canonical(q / np.linalg.norm(q))


# --- rotation vectors --------------------------------------------------------------------------------


def matrix_from_rotvec(rotvec) -> np.ndarray:
    """Rotation matrix from a rotation vector ``axis * angle_rad`` (3,) (Rodrigues' formula)."""
    rotvec = np.asarray(rotvec, dtype=np.float64).reshape(-1)
    if rotvec.shape != (3,) or not np.all(np.isfinite(rotvec)):
        raise ValueError(f"rotation vector must be 3 finite numbers, got {rotvec.tolist()}")
    angle = float(np.linalg.norm(rotvec))
    if angle < 1e-12:
        return np.eye(3)
    k = rotvec / angle
    K = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + np.sin(angle) * K + (1.0 - np.cos(angle)) * (K @ K)


def rotvec_from_matrix(R) -> np.ndarray:
    """Rotation vector ``axis * angle_rad`` (3,), angle in [0, π], from a rotation matrix.

    Goes through the quaternion, which is well conditioned at 0 and at π alike.
    """
    w, x, y, z = quat_from_matrix(R)
    v = np.array([x, y, z])
    sin_half = np.linalg.norm(v)
    if sin_half < 1e-12:
        return np.zeros(3)
    angle = 2.0 * np.arctan2(sin_half, w)
    return v / sin_half * angle


# --- Kinova Euler XYZ --------------------------------------------------------------------------------


def matrix_from_euler_xyz(theta_x_rad: float, theta_y_rad: float, theta_z_rad: float) -> np.ndarray:
    """``R = Rx(θx) @ Ry(θy) @ Rz(θz)``: Kinova's ThetaX/ThetaY/ThetaZ (intrinsic X→Y′→Z″)."""
    return rot_x(theta_x_rad) @ rot_y(theta_y_rad) @ rot_z(theta_z_rad)


def euler_xyz_from_matrix(R) -> np.ndarray:
    """Kinova Euler angles ``(θx, θy, θz)`` in radians with ``θy ∈ [-π/2, π/2]``, ``θx, θz ∈ (-π, π]``.

    At gimbal lock (``|θy| = π/2``) only ``θx ± θz`` is defined; ``θz`` is then set to 0 and the whole
    rotation about the locked axis is carried by ``θx``, so ``matrix_from_euler_xyz`` still reproduces ``R``.
    """
    R = check_rotation_matrix(R)
    sin_y = float(np.clip(R[0, 2], -1.0, 1.0))
    theta_y = float(np.arcsin(sin_y))
    if abs(sin_y) < 1.0 - 1e-9:
        theta_x = float(np.arctan2(-R[1, 2], R[2, 2]))
        theta_z = float(np.arctan2(-R[0, 1], R[0, 0]))
    else:
        # cos(θy) = 0: R[1,0] = sin(θx ± θz), R[1,1] = cos(θx ± θz) with θz = 0.
        theta_z = 0.0
        theta_x = float(np.arctan2(R[2, 1], R[1, 1]))
    # atan2 returns -π for a negative zero; the documented range is (-π, π].
    return np.array([_half_open_angle(theta_x), theta_y, _half_open_angle(theta_z)])


def _half_open_angle(angle_rad: float) -> float:
    return angle_rad + 2.0 * np.pi if angle_rad <= -np.pi else angle_rad


# --- rigid transforms --------------------------------------------------------------------------------


def transform_from(R, t) -> np.ndarray:
    """4×4 transform from a rotation (3, 3) and a translation (3,)."""
    R = check_rotation_matrix(R)
    t = np.asarray(t, dtype=np.float64).reshape(-1)
    if t.shape != (3,) or not np.all(np.isfinite(t)):
        raise ValueError(f"translation must be 3 finite numbers, got {t.tolist()}")
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def rotation_of(T) -> np.ndarray:
    return np.asarray(T, dtype=np.float64)[:3, :3].copy()


def translation_of(T) -> np.ndarray:
    return np.asarray(T, dtype=np.float64)[:3, 3].copy()


def invert_transform(T) -> np.ndarray:
    """``T_b_a`` from ``T_a_b`` (exact, using the rotation's transpose)."""
    T = check_transform(T)
    R = T[:3, :3]
    out = np.eye(4)
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ T[:3, 3]
    return out


def compose(*transforms) -> np.ndarray:
    """``compose(T_a_b, T_b_c, ...)`` → ``T_a_c``: the matrix product, left to right."""
    if not transforms:
        raise ValueError("compose() needs at least one transform")
    out = check_transform(transforms[0], name="transforms[0]").copy()
    for i, T in enumerate(transforms[1:], start=1):
        out = out @ check_transform(T, name=f"transforms[{i}]")
    return out


def apply_transform(T_a_b, points_b) -> np.ndarray:
    """Map points (N, 3) or (3,) expressed in frame b into frame a."""
    T = np.asarray(T_a_b, dtype=np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"T_a_b must have shape (4, 4), got {T.shape}")
    points = np.asarray(points_b, dtype=np.float64)
    if points.shape[-1:] != (3,) or points.ndim > 2:
        raise ValueError(f"points must have shape (N, 3) or (3,), got {points.shape}")
    return points @ T[:3, :3].T + T[:3, 3]


# --- comparing and averaging rotations ---------------------------------------------------------------


def rotation_angle_between(R_a, R_b) -> float:
    """Geodesic angle in radians, in [0, π], of the rotation taking ``R_a`` to ``R_b``."""
    R_a = check_rotation_matrix(R_a, name="R_a")
    R_b = check_rotation_matrix(R_b, name="R_b")
    return float(np.linalg.norm(rotvec_from_matrix(R_a.T @ R_b)))


def mean_rotation(rotations, weights=None) -> np.ndarray:
    """Weighted chordal mean of rotation matrices (N, 3, 3) → (3, 3).

    The quaternion average of Markley et al. (2007): the eigenvector of ``Σ wᵢ qᵢ qᵢᵀ`` with the
    largest eigenvalue. It is indifferent to the sign of each ``qᵢ`` and exact for identical inputs.
    """
    rotations = np.asarray(rotations, dtype=np.float64)
    if rotations.ndim != 3 or rotations.shape[1:] != (3, 3) or len(rotations) == 0:
        raise ValueError(f"rotations must have shape (N, 3, 3) with N >= 1, got {rotations.shape}")
    if weights is None:
        weights = np.ones(len(rotations))
    weights = np.asarray(weights, dtype=np.float64).reshape(-1)
    if weights.shape != (len(rotations),):
        raise ValueError(f"weights must have shape ({len(rotations)},), got {weights.shape}")
    if not np.all(np.isfinite(weights)) or np.any(weights < 0) or weights.sum() <= 0:
        raise ValueError("weights must be finite, non-negative and not all zero")
    quats = np.array([quat_from_matrix(R) for R in rotations])
    M = (quats * weights[:, None]).T @ quats
    _, eigenvectors = np.linalg.eigh(M)
    return matrix_from_quat(quat_canonical(quat_normalize(eigenvectors[:, -1])))
