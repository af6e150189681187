"""Horn's closed-form absolute orientation with unit quaternions (Horn 1987, JOSA A 4(4), 629–642).

Given the same points expressed in two frames, find the rigid transform ``T_a_b`` with
``p_a ≈ R p_b + t`` minimising ``Σ wᵢ ‖a_i − (R b_i + t)‖²``. The rotation is the eigenvector of the
largest eigenvalue of Horn's symmetric 4×4 matrix ``N`` built from the weighted cross-covariance of the
centred points (the thesis pseudo-code takes the eigenvectors of the covariance instead: that is a bug).
The quaternion comes out as ``(w, x, y, z)``, and a rotation, never a reflection, by construction.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pupil_plugin.core.camera import check_points_3d
from shared.geometry import matrix_from_quat, quat_canonical, quat_normalize

__all__ = ["RigidFit", "NoRigidFit", "horn_absolute_orientation", "horn_n_matrix"]

#: Smallest allowed ratio of the second to the first singular value of the centred points: below it the points are
#: (numerically) on a line, and the rotation about that line is undetermined.
_COLLINEAR_RATIO = 1e-6


@dataclass(frozen=True)
class RigidFit:
    """A solved rigid transform.

    Attributes
    ----------
    T_a_b : (4, 4) float64
        Maps points of frame b into frame a.
    quat_wxyz : (4,) float64
        The rotation of ``T_a_b`` as a canonical unit quaternion (w ≥ 0).
    residuals_m : (N,) float64
        ``‖a_i − T_a_b b_i‖`` per point, in the unit of the input (metres by convention).
    rms_m : float
        Weighted root mean square of ``residuals_m``.
    """

    T_a_b: np.ndarray
    quat_wxyz: np.ndarray
    residuals_m: np.ndarray
    rms_m: float

    def __bool__(self) -> bool:
        return True


@dataclass(frozen=True)
class NoRigidFit:
    """No transform: the points do not determine one. ``reason`` says why."""

    reason: str

    def __bool__(self) -> bool:
        return False


def horn_n_matrix(S) -> np.ndarray:
    """Horn's symmetric 4×4 matrix from the cross-covariance ``S = Σ wᵢ b'_i a'_iᵀ`` (b = source, a = target).

    ``qᵀ N q`` equals ``Σ wᵢ a'_i · (q b'_i q*)`` for a unit quaternion ``q = (w, x, y, z)``, so its maximiser
    is the best rotation.
    """
    S = np.asarray(S, dtype=np.float64)
    (sxx, sxy, sxz), (syx, syy, syz), (szx, szy, szz) = S
    return np.array(
        [
            [sxx + syy + szz, syz - szy, szx - sxz, sxy - syx],
            [syz - szy, sxx - syy - szz, sxy + syx, szx + sxz],
            [szx - sxz, sxy + syx, -sxx + syy - szz, syz + szy],
            [sxy - syx, szx + sxz, syz + szy, -sxx - syy + szz],
        ]
    )


def horn_absolute_orientation(points_a, points_b, *, weights=None) -> RigidFit | NoRigidFit:
    """Rigid transform ``T_a_b`` that best maps ``points_b`` onto ``points_a`` (least squares).

    Parameters
    ----------
    points_a : (N, 3) float
        Target points, frame a (e.g. the marker map in the world frame).
    points_b : (N, 3) float
        The same points in frame b (e.g. measured in the camera frame), row for row.
    weights : (N,) float, optional
        Non-negative weight per point (e.g. inverse depth variance); default all 1.

    Returns
    -------
    RigidFit or NoRigidFit
        ``NoRigidFit`` (falsy, with ``reason``) for fewer than 3 weighted points, non-finite values,
        or points on a line. Mismatched shapes are a bug and raise ``ValueError``.
    """
    a = check_points_3d(points_a, name="points_a")
    b = check_points_3d(points_b, name="points_b")
    if a.shape != b.shape:
        raise ValueError(f"points_a {a.shape} and points_b {b.shape} must have the same shape")
    if weights is None:
        w = np.ones(len(a))
    else:
        w = np.asarray(weights, dtype=np.float64).reshape(-1)
        if w.shape != (len(a),):
            raise ValueError(f"weights must have shape ({len(a)},), got {w.shape}")
    if not (np.all(np.isfinite(a)) and np.all(np.isfinite(b)) and np.all(np.isfinite(w))):
        return NoRigidFit("non-finite points or weights")
    if np.any(w < 0):
        return NoRigidFit("negative weights")
    used = w > 0
    if np.count_nonzero(used) < 3:
        return NoRigidFit(f"{np.count_nonzero(used)} weighted points, need 3")

    w_sum = w.sum()
    centroid_a = w @ a / w_sum
    centroid_b = w @ b / w_sum
    a0 = a - centroid_a
    b0 = b - centroid_b
    for name, centred in (("points_a", a0), ("points_b", b0)):
        # Eigenvalues of the weighted scatter are the squared singular values of the weighted points.
        spread = np.linalg.eigvalsh((centred * w[:, None]).T @ centred)
        if spread[2] <= 0 or spread[1] <= _COLLINEAR_RATIO**2 * spread[2]:
            return NoRigidFit(f"{name} are collinear or coincident: the rotation about their line is undetermined")

    S = (b0 * w[:, None]).T @ a0
    eigenvalues, eigenvectors = np.linalg.eigh(horn_n_matrix(S))
    q = quat_canonical(quat_normalize(eigenvectors[:, -1]))
    R = matrix_from_quat(q)
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = centroid_a - R @ centroid_b
    residuals = np.linalg.norm(a - (b @ R.T + T[:3, 3]), axis=1)
    rms = float(np.sqrt(w @ residuals**2 / w_sum))
    return RigidFit(T_a_b=T, quat_wxyz=q, residuals_m=residuals, rms_m=rms)
