"""The depth camera's measured error by distance: thesis Table 1 (orthogonal wall, 100 frames).

Used where an algorithm must know how noisy depth is (planarity checks, weighting) and by the
simulator to make depth as bad as the real camera.
"""

from __future__ import annotations

import numpy as np

__all__ = ["TABLE_1_TRUE_M", "TABLE_1_MEAN_M", "TABLE_1_STD_M", "depth_std_m", "depth_mean_m"]

#: True wall distances (m), mean measured depth (m) and its standard deviation (m) — thesis Table 1.
TABLE_1_TRUE_M = np.array([0.750, 1.250, 1.750, 2.250, 2.750])
TABLE_1_MEAN_M = np.array([0.7406, 1.2685, 1.7841, 2.3033, 2.8389])
TABLE_1_STD_M = np.array([0.0020, 0.0028, 0.0069, 0.0116, 0.0293])


def depth_std_m(z_m) -> np.ndarray:
    """Standard deviation (m) of measured depth at true depth ``z_m`` (m).

    Interpolated in log space between the table's rows (the error grows roughly geometrically
    with distance) and extrapolated with the end segments' slopes.
    """
    z = np.asarray(z_m, dtype=np.float64)
    log_std = np.log(TABLE_1_STD_M)
    slope_lo = (log_std[1] - log_std[0]) / (TABLE_1_TRUE_M[1] - TABLE_1_TRUE_M[0])
    slope_hi = (log_std[-1] - log_std[-2]) / (TABLE_1_TRUE_M[-1] - TABLE_1_TRUE_M[-2])
    inside = np.interp(z, TABLE_1_TRUE_M, log_std)
    below = log_std[0] + slope_lo * (z - TABLE_1_TRUE_M[0])
    above = log_std[-1] + slope_hi * (z - TABLE_1_TRUE_M[-1])
    return np.exp(np.where(z < TABLE_1_TRUE_M[0], below, np.where(z > TABLE_1_TRUE_M[-1], above, inside)))


def depth_mean_m(z_m) -> np.ndarray:
    """Mean measured depth (m) at true depth ``z_m`` (m): the bias Eq. 4.1 corrects (linear interpolation)."""
    z = np.asarray(z_m, dtype=np.float64)
    slope = np.polyfit(TABLE_1_TRUE_M, TABLE_1_MEAN_M, 1)[0]
    inside = np.interp(z, TABLE_1_TRUE_M, TABLE_1_MEAN_M)
    below = TABLE_1_MEAN_M[0] + slope * (z - TABLE_1_TRUE_M[0])
    above = TABLE_1_MEAN_M[-1] + slope * (z - TABLE_1_TRUE_M[-1])
    return np.where(z < TABLE_1_TRUE_M[0], below, np.where(z > TABLE_1_TRUE_M[-1], above, inside))
