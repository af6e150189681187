"""Temporal averaging of gaze-surface intersections over the pose-stability window (thesis §5.1: 2 s).

Single intersections jitter with gaze noise (≈1°, ≈3.5 cm at 2 m) and depth noise. The goal is built
from the robust mean of the last ``window_s`` seconds: samples far from the window's median point
(more than ``k`` robust standard deviations, never less than ``min_outlier_distance_m``) are dropped —
a saccade to somewhere else or a blink's bad gaze must not drag the goal — and the rest averaged.
Normals are averaged the same way after aligning their signs.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

__all__ = ["StabilityParams", "StablePoint", "NotStable", "StabilityWindow"]


@dataclass(frozen=True)
class StabilityParams:
    window_s: float = 2.0  #: thesis §5.1 "pose stability" period
    min_samples: int = 5
    min_coverage: float = 0.5  #: samples must span at least this fraction of the window
    outlier_k: float = 3.0
    min_outlier_distance_m: float = 0.02
    #: With outlier_k ≥ 1/1.4826 at least half the samples are always inliers (their distance is at most the
    #: median's), so the default 0.5 never refuses by itself; a higher fraction demands a steadier look.
    min_inlier_fraction: float = 0.5
    max_spread_m: float = 0.08  #: RMS scatter of the inliers; 1° gaze noise at 2 m is ≈ 3.5 cm

    def __post_init__(self):
        if not np.isfinite(self.window_s) or self.window_s <= 0:
            raise ValueError(f"window_s must be positive, got {self.window_s}")
        if self.min_samples < 1:
            raise ValueError(f"min_samples must be >= 1, got {self.min_samples}")
        if not 0 <= self.min_coverage <= 1 or not 0 < self.min_inlier_fraction <= 1:
            raise ValueError("min_coverage and min_inlier_fraction must be fractions")


@dataclass(frozen=True)
class StablePoint:
    """Robust mean over the window, world frame."""

    point_m: np.ndarray  #: (3,)
    normal: np.ndarray  #: (3,) unit
    spread_m: float  #: RMS distance of the inliers to their mean
    normal_spread_rad: float  #: RMS angle of the inlier normals to their mean
    n_inliers: int
    n_samples: int
    t_first_s: float
    t_last_s: float

    def __bool__(self) -> bool:
        return True


@dataclass(frozen=True)
class NotStable:
    reason: str

    def __bool__(self) -> bool:
        return False


class StabilityWindow:
    """Keeps ``(t, point, normal)`` samples of one look and averages them robustly."""

    def __init__(self, params: StabilityParams = StabilityParams()):
        self.params = params
        self._samples: deque[tuple[float, np.ndarray, np.ndarray]] = deque()

    def clear(self) -> None:
        self._samples.clear()

    def __len__(self) -> int:
        return len(self._samples)

    def add(self, t_s: float, point_m, normal) -> None:
        """Add one intersection (world frame). Out-of-order samples are ignored."""
        point = np.asarray(point_m, dtype=np.float64).reshape(3)
        normal = np.asarray(normal, dtype=np.float64).reshape(3)
        if not (np.isfinite(t_s) and np.all(np.isfinite(point)) and np.all(np.isfinite(normal))):
            raise ValueError("stability samples must be finite")
        if self._samples and t_s < self._samples[-1][0]:
            return
        self._samples.append((float(t_s), point, normal / np.linalg.norm(normal)))
        self._expire(t_s)

    def _expire(self, t_now_s: float) -> None:
        while self._samples and self._samples[0][0] < t_now_s - self.params.window_s:
            self._samples.popleft()

    def estimate(self, t_now_s: float) -> StablePoint | NotStable:
        """The robust mean of the samples in ``[t_now_s − window, t_now_s]``."""
        self._expire(t_now_s)
        p = self.params
        samples = [s for s in self._samples if s[0] <= t_now_s]
        if len(samples) < p.min_samples:
            return NotStable(f"{len(samples)} gaze intersections in the last {p.window_s:.1f} s (need {p.min_samples})")
        times = np.array([s[0] for s in samples])
        if times[-1] - times[0] < p.min_coverage * p.window_s:
            return NotStable(f"gaze on this surface for {times[-1] - times[0]:.2f} s only "
                             f"(need {p.min_coverage * p.window_s:.2f} s)")
        points = np.array([s[1] for s in samples])
        normals = np.array([s[2] for s in samples])
        median = np.median(points, axis=0)
        distance = np.linalg.norm(points - median, axis=1)
        robust_sigma = 1.4826 * np.median(distance)
        inliers = distance <= max(p.outlier_k * robust_sigma, p.min_outlier_distance_m)
        n_inliers = int(np.count_nonzero(inliers))
        if n_inliers < max(p.min_samples, p.min_inlier_fraction * len(samples)):
            return NotStable(f"gaze is not steady: {n_inliers} of {len(samples)} intersections agree")
        mean_point = points[inliers].mean(axis=0)
        spread = float(np.sqrt(np.mean(np.sum((points[inliers] - mean_point) ** 2, axis=1))))
        if spread > p.max_spread_m:
            return NotStable(f"gaze is not steady: intersections scatter by {spread * 100:.1f} cm "
                             f"(allowed {p.max_spread_m * 100:.1f} cm)")
        reference = normals[inliers][0]
        aligned = normals[inliers] * np.sign(normals[inliers] @ reference)[:, None]
        mean_normal = aligned.mean(axis=0)
        mean_normal /= np.linalg.norm(mean_normal)
        angles = np.arccos(np.clip(aligned @ mean_normal, -1.0, 1.0))
        return StablePoint(
            point_m=mean_point,
            normal=mean_normal,
            spread_m=spread,
            normal_spread_rad=float(np.sqrt(np.mean(angles**2))),
            n_inliers=n_inliers,
            n_samples=len(samples),
            t_first_s=float(times[0]),
            t_last_s=float(times[-1]),
        )
