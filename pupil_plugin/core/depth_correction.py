"""Depth correction polynomial (thesis Equation 4.1) and fitting it from wall captures at known distances.

The thesis measured the RealSense depth of a wall orthogonal to the camera at five known distances (its Table 1)
and fitted a cubic mapping measured depth ``z`` to corrected depth ``ẑ`` (both in metres)::

    ẑ = −0.0158 z³ + 0.0798 z² + 0.8361 z + 0.0933

Coefficients are configuration (highest power first, ``numpy.polyval`` order); the thesis values are the default.
Depth images follow the project convention: float metres, invalid pixels 0 (NaN is treated as invalid too).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = [
    "THESIS_DEPTH_COEFFICIENTS",
    "DepthCorrection",
    "DepthFit",
    "NoDepthFit",
    "fit_depth_correction",
    "WallStatistics",
    "wall_statistics",
]

#: Thesis Eq. 4.1, highest power first, z in metres.
THESIS_DEPTH_COEFFICIENTS: tuple[float, ...] = (-0.0158, 0.0798, 0.8361, 0.0933)


@dataclass(frozen=True)
class DepthCorrection:
    """``ẑ = polyval(coefficients, z)`` for valid depth; invalid depth (≤ 0 or non-finite) stays 0.

    Parameters
    ----------
    coefficients : sequence of float
        Polynomial coefficients, highest power first, for z in metres. Default: thesis Eq. 4.1.
    """

    coefficients: tuple[float, ...] = THESIS_DEPTH_COEFFICIENTS

    def __post_init__(self):
        coefficients = tuple(float(c) for c in np.asarray(self.coefficients, dtype=np.float64).reshape(-1))
        if not coefficients or not all(np.isfinite(coefficients)):
            raise ValueError(f"depth correction coefficients must be finite and not empty, got {self.coefficients!r}")
        object.__setattr__(self, "coefficients", coefficients)

    @classmethod
    def identity(cls) -> "DepthCorrection":
        """No correction: ẑ = z."""
        return cls((1.0, 0.0))

    @property
    def is_identity(self) -> bool:
        leading = 0
        while leading < len(self.coefficients) - 1 and self.coefficients[leading] == 0.0:
            leading += 1
        return self.coefficients[leading:] == (1.0, 0.0)

    def apply(self, depth_m) -> np.ndarray:
        """Corrected depth, same shape; float32 input stays float32, anything else becomes float64.

        Parameters
        ----------
        depth_m : array_like of float
            Measured depth in metres (optical-axis z, not range); 0 or NaN = no measurement.

        Returns
        -------
        ndarray
            Corrected depth in metres, 0 where the input was invalid.
        """
        depth = np.asarray(depth_m)
        dtype = np.float32 if depth.dtype == np.float32 else np.float64
        depth = depth.astype(dtype, copy=False)
        valid = np.isfinite(depth) & (depth > 0)
        out = np.zeros(depth.shape, dtype=dtype)
        if self.is_identity:
            out[valid] = depth[valid]
        else:
            # Horner in the input precision; a cubic in float32 on metres is exact to ~0.1 µm.
            z = depth[valid]
            acc = np.full(z.shape, self.coefficients[0], dtype=dtype)
            for c in self.coefficients[1:]:
                acc = acc * z + dtype(c)
            out[valid] = acc
        return out

    def to_toml(self, *, section: str = "depth_correction", comment: str = "") -> str:
        """A config snippet holding these coefficients."""
        lines = [f"[{section}]"]
        if comment:
            lines += [f"# {line}" for line in comment.splitlines()]
        lines.append("# corrected_m = polyval(coefficients, measured_m): highest power first, depth in metres")
        lines.append("coefficients = [" + ", ".join(repr(c) for c in self.coefficients) + "]")
        return "\n".join(lines) + "\n"


@dataclass(frozen=True)
class DepthFit:
    """A fitted correction and how well it explains the captures (all arrays (N,), metres)."""

    correction: DepthCorrection
    true_m: np.ndarray
    measured_m: np.ndarray
    corrected_m: np.ndarray
    residuals_m: np.ndarray  # corrected − true
    rms_m: float

    def __bool__(self) -> bool:
        return True


@dataclass(frozen=True)
class NoDepthFit:
    reason: str

    def __bool__(self) -> bool:
        return False


def fit_depth_correction(true_m, measured_m, *, degree: int = 3, std_m=None) -> DepthFit | NoDepthFit:
    """Least-squares polynomial ``true ≈ polyval(c, measured)``.

    Parameters
    ----------
    true_m : (N,) float
        Known distances of the wall, metres.
    measured_m : (N,) float
        Mean measured depth at each distance, metres.
    degree : int
        Polynomial degree (thesis: 3).
    std_m : (N,) float, optional
        Standard deviation of the depth at each distance. Given, the fit weights each distance by ``1 / std²``
        (maximum likelihood for independent Gaussian errors); omitted, all distances weigh the same.

    Returns
    -------
    DepthFit or NoDepthFit
        ``NoDepthFit`` when the captures cannot determine the polynomial (too few distinct distances, non-finite
        or non-positive values).
    """
    if not isinstance(degree, (int, np.integer)) or degree < 1:
        raise ValueError(f"degree must be a positive integer, got {degree!r}")
    true = np.asarray(true_m, dtype=np.float64).reshape(-1)
    measured = np.asarray(measured_m, dtype=np.float64).reshape(-1)
    if true.shape != measured.shape:
        raise ValueError(f"true_m {true.shape} and measured_m {measured.shape} must have the same length")
    weights = None
    if std_m is not None:
        std = np.asarray(std_m, dtype=np.float64).reshape(-1)
        if std.shape != true.shape:
            raise ValueError(f"std_m must have shape {true.shape}, got {std.shape}")
        if not np.all(np.isfinite(std)) or np.any(std <= 0):
            return NoDepthFit(f"standard deviations must be finite and positive, got {std.tolist()}")
        weights = 1.0 / std  # numpy.polyfit squares its weights
    if not (np.all(np.isfinite(true)) and np.all(np.isfinite(measured))):
        return NoDepthFit("non-finite distances")
    if np.any(true <= 0) or np.any(measured <= 0):
        return NoDepthFit("distances must be positive")
    distinct = len(np.unique(np.round(measured, 6)))
    if distinct < degree + 1:
        return NoDepthFit(f"{distinct} distinct measured distances, a degree-{degree} polynomial needs {degree + 1}")
    coefficients = np.polyfit(measured, true, degree, w=weights)
    correction = DepthCorrection(tuple(coefficients))
    corrected = np.polyval(coefficients, measured)
    residuals = corrected - true
    return DepthFit(
        correction=correction,
        true_m=true,
        measured_m=measured,
        corrected_m=corrected,
        residuals_m=residuals,
        rms_m=float(np.sqrt(np.mean(residuals**2))),
    )


@dataclass(frozen=True)
class WallStatistics:
    """Depth of a wall capture: mean and standard deviation over valid pixels of the central region, metres."""

    mean_m: float
    std_m: float
    valid_pixels: int
    valid_fraction: float

    def __bool__(self) -> bool:
        return self.valid_pixels > 0


def wall_statistics(depth_frames_m, *, roi_fraction: float = 0.5, min_m: float = 0.7,
                    max_m: float = 3.5) -> WallStatistics:
    """Mean and spread of a wall's depth over frames, as the thesis measured it (Table 1).

    Parameters
    ----------
    depth_frames_m : (H, W) or (F, H, W) float
        Depth frames of a wall orthogonal to the camera, metres, 0 = invalid.
    roi_fraction : float
        Width and height of the central region used, as a fraction of the frame (0 < f ≤ 1).
    min_m, max_m : float
        Depth outside this range counts as invalid (thesis: 0.7 m and 3.5 m).
    """
    depth = np.asarray(depth_frames_m, dtype=np.float64)
    if depth.ndim == 2:
        depth = depth[None]
    if depth.ndim != 3 or depth.shape[1] < 1 or depth.shape[2] < 1:
        raise ValueError(f"depth frames must have shape (H, W) or (F, H, W), got {np.shape(depth_frames_m)}")
    if not 0 < roi_fraction <= 1:
        raise ValueError(f"roi_fraction must be in (0, 1], got {roi_fraction}")
    _, height, width = depth.shape
    rh, rw = max(1, round(height * roi_fraction)), max(1, round(width * roi_fraction))
    top, left = (height - rh) // 2, (width - rw) // 2
    roi = depth[:, top:top + rh, left:left + rw]
    valid = np.isfinite(roi) & (roi >= min_m) & (roi <= max_m)
    values = roi[valid]
    if values.size == 0:
        return WallStatistics(float("nan"), float("nan"), 0, 0.0)
    return WallStatistics(float(values.mean()), float(values.std()), int(values.size), float(valid.mean()))
