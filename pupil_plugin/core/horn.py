"""Horn's closed-form absolute orientation with unit quaternions (Horn 1987, JOSA A 4(4), 629–642).

Given the same points expressed in two frames, find the rigid transform ``T_a_b`` with
``p_a ≈ R p_b + t`` minimising ``Σ wᵢ ‖a_i − (R b_i + t)‖²``. The rotation is the eigenvector of the
largest eigenvalue of Horn's symmetric 4×4 matrix ``N`` built from the weighted cross-covariance of the
centred points (the thesis pseudo-code takes the eigenvectors of the covariance instead: that is a bug).
The quaternion comes out as ``(w, x, y, z)``, and a rotation, never a reflection, by construction.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from pupil_plugin.core.camera import check_points_3d

__all__ = ["RigidFit", "NoRigidFit", "horn_absolute_orientation", "horn_fit", "horn_n_matrix", "rigid_transform_pair"]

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
    if S.shape != (3, 3):
        raise ValueError(f"S must have shape (3, 3), got {S.shape}")
    return _n_matrix(*S.ravel().tolist())


def _n_matrix(sxx, sxy, sxz, syx, syy, syz, szx, szy, szz) -> np.ndarray:
    # Python floats: on a 3×3 input, numpy calls would cost more than the arithmetic.
    return np.array([
        sxx + syy + szz, syz - szy, szx - sxz, sxy - syx,
        syz - szy, sxx - syy - szz, sxy + syx, szx + sxz,
        szx - sxz, sxy + syx, -sxx + syy - szz, syz + szy,
        sxy - syx, szx + sxz, syz + szy, -sxx - syy + szz,
    ]).reshape(4, 4)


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
    # About their means, the raw moments horn_fit works from keep their precision wherever the points are.
    offset_a, offset_b = (a.mean(axis=0), b.mean(axis=0)) if len(a) else (np.zeros(3), np.zeros(3))
    fit = horn_fit(np.concatenate((a - offset_a, np.ones((len(a), 1)), b - offset_b), axis=1), np.sqrt(w))
    if not fit:
        return fit
    T, _, q = fit
    T = T.copy()
    T[:3, 3] += offset_a - T[:3, :3] @ offset_b
    residuals = np.linalg.norm(a - (b @ T[:3, :3].T + T[:3, 3]), axis=1)
    rms = float(np.sqrt(w @ residuals**2 / w.sum()))
    return RigidFit(T_a_b=T, quat_wxyz=np.array(q), residuals_m=residuals, rms_m=rms)


def horn_fit(points: np.ndarray, root_weights: np.ndarray) -> tuple[np.ndarray, np.ndarray, tuple] | NoRigidFit:
    """The solve of :func:`horn_absolute_orientation`, for callers that build and check their input themselves.

    Parameters
    ----------
    points : (N, 7) float64
        Each point in frame a (3 columns), a 1, then the point in frame b (3 columns): a homogeneous frame-a
        point beside the frame-b point. The fit works from raw weighted moments, so both sets should be near
        their frame's origin compared with their spread (offset them first otherwise).
    root_weights : (N,) float64
        Square roots of the non-negative weights (not checked).

    Returns
    -------
    (T_a_b, T_b_a, quat_wxyz) : (4, 4) float64, (4, 4) float64, tuple of 4 floats
        The transform, its inverse, and its rotation as a canonical unit quaternion (w ≥ 0).
    NoRigidFit
        For fewer than 3 weighted points, non-finite values, or points on a line.
    """
    weighted = np.count_nonzero(root_weights)  # non-negative weights: non-zero is positive
    if weighted < 3:
        return NoRigidFit(f"{weighted} weighted points, need 3")
    scaled = points * root_weights[:, None]
    # One product: Σ w zᵢ zⱼ for z = (a, 1, b) — the weight sum, the first moments and both second moments.
    (aa, ab, ac, a1, au, av, aw), (_, bb, bc, b1, bu, bv, bw), (_, _, cc, c1, cu, cv, cw), \
        (_, _, _, total, u1, v1, w1), (_, _, _, _, uu, uv, uw), (_, _, _, _, _, vv, vw), \
        (_, _, _, _, _, _, ww) = (scaled.T @ scaled).tolist()
    if not math.isfinite(a1 + b1 + c1 + total + u1 + v1 + w1):  # a non-finite point makes these so, whatever its weight
        return NoRigidFit("non-finite points or weights")
    # Centroids, and the centred moments Σ w p'ᵢ q'ⱼ = Σ w pᵢ qⱼ − (Σ w pᵢ) q̄ⱼ; (a, b, c) frame a, (u, v, w) frame b.
    ax, ay, az, bx, by, bz = a1 / total, b1 / total, c1 / total, u1 / total, v1 / total, w1 / total
    if _collinear(aa - a1 * ax, ab - a1 * ay, ac - a1 * az, bb - b1 * ay, bc - b1 * az, cc - c1 * az):
        return NoRigidFit("points_a are collinear or coincident: the rotation about their line is undetermined")
    if _collinear(uu - u1 * bx, uv - u1 * by, uw - u1 * bz, vv - v1 * by, vw - v1 * bz, ww - w1 * bz):
        return NoRigidFit("points_b are collinear or coincident: the rotation about their line is undetermined")
    # S = Σ w b' a'ᵀ
    N = _n_matrix(au - u1 * ax, bu - u1 * ay, cu - u1 * az, av - v1 * ax, bv - v1 * ay, cv - v1 * az,
                  aw - w1 * ax, bw - w1 * ay, cw - w1 * az)
    # OpenCV's Jacobi solver: the same eigenvector as LAPACK to rounding, at a fraction of numpy.linalg's call cost.
    ok, _, eigenvectors = cv2.eigen(N)
    qw, qx, qy, qz = eigenvectors[0].tolist() if ok else np.linalg.eigh(N)[1][:, -1].tolist()
    norm = math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
    # Canonical sign: w ≥ 0, ties broken on the first non-zero of x, y, z.
    if (qw or qx or qy or qz) < 0:
        norm = -norm
    qw, qx, qy, qz = qw / norm, qx / norm, qy / norm, qz / norm
    r00, r01, r02 = 1 - 2 * (qy * qy + qz * qz), 2 * (qx * qy - qz * qw), 2 * (qx * qz + qy * qw)
    r10, r11, r12 = 2 * (qx * qy + qz * qw), 1 - 2 * (qx * qx + qz * qz), 2 * (qy * qz - qx * qw)
    r20, r21, r22 = 2 * (qx * qz - qy * qw), 2 * (qy * qz + qx * qw), 1 - 2 * (qx * qx + qy * qy)
    both = rigid_transform_pair(r00, r01, r02, r10, r11, r12, r20, r21, r22, ax - (r00 * bx + r01 * by + r02 * bz),
                                ay - (r10 * bx + r11 * by + r12 * bz), az - (r20 * bx + r21 * by + r22 * bz))
    return both[0], both[1], (qw, qx, qy, qz)


def rigid_transform_pair(r00: float, r01: float, r02: float, r10: float, r11: float, r12: float, r20: float,
                         r21: float, r22: float, tx: float, ty: float, tz: float) -> np.ndarray:
    """A rigid transform from its rotation (row by row) and translation, and its inverse: (2, 4, 4) float64.

    From Python floats into one array: on 4×4 transforms, numpy calls cost more than the arithmetic.
    """
    return np.array([
        r00, r01, r02, tx, r10, r11, r12, ty, r20, r21, r22, tz, 0.0, 0.0, 0.0, 1.0,
        r00, r10, r20, -(r00 * tx + r10 * ty + r20 * tz),
        r01, r11, r21, -(r01 * tx + r11 * ty + r21 * tz),
        r02, r12, r22, -(r02 * tx + r12 * ty + r22 * tz),
        0.0, 0.0, 0.0, 1.0,
    ]).reshape(2, 4, 4)


def _collinear(m00: float, m01: float, m02: float, m11: float, m12: float, m22: float) -> bool:
    """Whether points with this weighted scatter (symmetric 3×3, upper triangle) are on a line or a point: the
    middle eigenvalue at most ``_COLLINEAR_RATIO²`` of the largest (or the largest not positive).

    The eigenvalues λ₁ ≤ λ₂ ≤ λ₃ of a scatter bound λ₂/λ₃ from below by c₂ / (3 tr²), c₂ = λ₁λ₂ + λ₁λ₃ + λ₂λ₃ the
    sum of its principal 2×2 minors (λ₂λ₃ ≤ c₂, λ₃ ≤ tr): that settles every spread-out point set without an
    eigendecomposition (the margin of 10 covers the rounding of c₂).
    """
    trace = m00 + m11 + m22
    minors = m00 * m11 - m01 * m01 + m00 * m22 - m02 * m02 + m11 * m22 - m12 * m12
    if trace > 0 and minors > 30 * _COLLINEAR_RATIO**2 * trace * trace:
        return False
    scatter = np.array([[m00, m01, m02], [m01, m11, m12], [m02, m12, m22]])
    _, middle, largest = np.linalg.eigvalsh(scatter).tolist()
    return largest <= 0 or middle <= _COLLINEAR_RATIO**2 * largest
