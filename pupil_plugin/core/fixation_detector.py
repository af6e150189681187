"""Fixation from gaze ``norm_pos``: the thesis's confidence-weighted dispersion (Eq. 4.3–4.4) and an angular variant.

Eq. 4.3 as printed divides by ``Σ_{i=0}^N C_i`` and subtracts ``ū_i``; we read it as the weighted standard deviation
it describes: ``σ_u = sqrt(Σ C_i (u_i - ū)² / Σ C_i)`` with the *weighted* mean ``ū = Σ C_i u_i / Σ C_i`` over the
same N samples, likewise ``σ_v``, and ``dispersion = sqrt(σ_u² + σ_v²)`` (Eq. 4.4) in normalised image units.

The angular variant follows Pupil's own online detector (``fixation_detector.py``): ``norm_pos`` (origin bottom-left)
→ pixel → viewing ray through the world camera's intrinsics (distortion removed) → the largest angle between any two
rays of the window, in degrees. The intrinsics can come after the detector is built (a host learns them with its
first world frame): until then the angular method reports "not fixating" with that reason.

Samples below ``min_confidence`` are left out of both (as Pupil does at 0.6): during a blink the 2D position is
garbage at a confidence that is low but not zero, and weighting alone lets it through. The window must hold at
least ``min_confident_fraction`` of confident samples, otherwise the gaze is "not fixating: too few confident
samples".
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from pupil_plugin.core.camera import CameraIntrinsics
from pupil_plugin.core.eye_openness import check_param

__all__ = [
    "FixationParams",
    "GazePoint",
    "FixationState",
    "FixationDetector",
    "weighted_dispersion",
    "weighted_centroid",
    "rays_from_norm_pos",
    "max_pairwise_angle_deg",
]


@dataclass(frozen=True)
class FixationParams:
    """Fixation parameters; the first two are the thesis's Table 6 (§5.1 used ``dispersion_threshold = 0.03``).

    Parameters
    ----------
    minimum_fixation_duration_s : float
        Length of the window the dispersion is computed over; a fixation lasts at least this long.
    dispersion_threshold : float
        Eq. 4.4 dispersion (normalised units) at or below which the gaze is fixating.
    method : {"weighted_2d", "angular"}
        Which dispersion decides ``is_fixating``; "angular" needs the world intrinsics.
    max_dispersion_deg : float
        Threshold of the angular variant (Pupil's online default 3°).
    min_confidence : float
        Gaze samples below this confidence are ignored.
    min_confident_fraction : float
        Fraction of the window's samples that must be confident.
    """

    minimum_fixation_duration_s: float = 1.0
    dispersion_threshold: float = 0.07
    method: str = "weighted_2d"
    max_dispersion_deg: float = 3.0
    min_confidence: float = 0.6
    min_confident_fraction: float = 0.5

    def __post_init__(self):
        for name in ("minimum_fixation_duration_s", "dispersion_threshold", "max_dispersion_deg"):
            check_param(self, name, low=0.0, low_open=True)
        for name in ("min_confidence", "min_confident_fraction"):
            check_param(self, name, low=0.0, high=1.0)
        if self.method not in ("weighted_2d", "angular"):
            raise ValueError(f"method must be 'weighted_2d' or 'angular', got {self.method!r}")


@dataclass(frozen=True)
class GazePoint:
    """The part of a gaze datum the fixation detector needs: time, ``norm_pos`` (bottom-left origin), confidence."""

    t_pupil_s: float
    norm_pos: tuple[float, float]
    confidence: float


def _weights_and_points(norm_pos, confidence) -> tuple[np.ndarray, np.ndarray]:
    points = np.asarray(norm_pos, dtype=np.float64)
    weights = np.asarray(confidence, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 2:
        raise ValueError(f"norm_pos must have shape (N, 2), got {points.shape}")
    if weights.shape != (len(points),):
        raise ValueError(f"confidence must have shape ({len(points)},), got {weights.shape}")
    if not (np.all(np.isfinite(points)) and np.all(np.isfinite(weights))):
        raise ValueError("norm_pos and confidence must be finite")
    if np.any(weights < 0):
        raise ValueError("confidence must be >= 0")
    return points, weights


def weighted_centroid(norm_pos, confidence) -> np.ndarray:
    """Confidence-weighted mean ``(ū, v̄)`` of ``norm_pos`` (N, 2); NaNs when the weights sum to 0."""
    points, weights = _weights_and_points(norm_pos, confidence)
    total = weights.sum()
    if total <= 0:
        return np.full(2, np.nan)
    return weights @ points / total


def weighted_dispersion(norm_pos, confidence) -> float:
    """Eq. 4.3–4.4: norm of the confidence-weighted standard deviations of u and v.

    Parameters
    ----------
    norm_pos : (N, 2) float
        Gaze positions in normalised image units.
    confidence : (N,) float
        Weights ``C_i`` ≥ 0.

    Returns
    -------
    float
        Dispersion in normalised units; NaN for no samples or zero total weight.
    """
    points, weights = _weights_and_points(norm_pos, confidence)
    total = weights.sum()
    if total <= 0:
        return math.nan
    mean = weights @ points / total
    variance = weights @ ((points - mean) ** 2) / total  # (2,): σ_u², σ_v²
    return float(math.sqrt(max(variance.sum(), 0.0)))


def rays_from_norm_pos(norm_pos, intrinsics: CameraIntrinsics) -> np.ndarray:
    """Unit viewing rays (N, 3) in the world-camera frame for ``norm_pos`` (N, 2) with a bottom-left origin."""
    points = np.asarray(norm_pos, dtype=np.float64).reshape(-1, 2)
    pixels = np.column_stack([points[:, 0] * intrinsics.width, (1.0 - points[:, 1]) * intrinsics.height])
    rays = intrinsics.rays(pixels, distorted=True)
    return rays / np.linalg.norm(rays, axis=1, keepdims=True)


def max_pairwise_angle_deg(directions) -> float:
    """Largest angle (degrees) between any two of the directions (N, 3); 0 for fewer than two."""
    d = np.asarray(directions, dtype=np.float64)
    if d.ndim != 2 or d.shape[1] != 3:
        raise ValueError(f"directions must have shape (N, 3), got {d.shape}")
    if len(d) < 2:
        return 0.0
    unit = d / np.linalg.norm(d, axis=1, keepdims=True)
    min_cos = float(np.min(unit @ unit.T))
    return math.degrees(math.acos(min(1.0, max(-1.0, min_cos))))


@dataclass(frozen=True)
class FixationState:
    """Fixation status after one gaze sample.

    ``dispersion`` is Eq. 4.4 (normalised units), ``dispersion_deg`` the angular variant (NaN without intrinsics),
    ``centroid_norm_pos`` the weighted mean gaze of the window. ``reason`` says why the gaze is not fixating
    (empty when it is). Truthy when fixating.
    """

    t_pupil_s: float
    is_fixating: bool
    dispersion: float
    dispersion_deg: float
    centroid_norm_pos: tuple[float, float]
    window_s: float
    n_confident: int
    reason: str = ""

    def __bool__(self) -> bool:
        return self.is_fixating


class _RayWindow:
    """Unit rays of the window's confident samples, oldest first, each with the smallest cosine to any later ray.

    A pair leaves the window when its older ray does, so the window's largest pairwise angle is the smallest of
    these cosines: a new ray costs one (N, 3) @ (3,) product instead of re-forming all N² pairs.
    """

    def __init__(self):
        self._rays = np.empty((256, 3))
        self._min_cos = np.empty(256)
        self._start = self._end = 0

    def __len__(self) -> int:
        return self._end - self._start

    def clear(self) -> None:
        self._start = self._end = 0

    def append(self, ray: np.ndarray) -> None:
        if self._end == len(self._rays):
            self._make_room()
        live = slice(self._start, self._end)
        np.minimum(self._min_cos[live], self._rays[live] @ ray, out=self._min_cos[live])
        self._rays[self._end] = ray
        self._min_cos[self._end] = 1.0
        self._end += 1

    def popleft(self) -> None:
        self._start += 1

    def max_angle_deg(self) -> float:
        if len(self) < 2:
            return 0.0
        min_cos = float(self._min_cos[self._start:self._end].min())
        return math.degrees(math.acos(min(1.0, max(-1.0, min_cos))))

    def _make_room(self) -> None:
        n = len(self)
        capacity = len(self._rays) * (2 if 2 * n > len(self._rays) else 1)
        rays, min_cos = np.empty((capacity, 3)), np.empty(capacity)
        rays[:n], min_cos[:n] = self._rays[self._start:self._end], self._min_cos[self._start:self._end]
        self._rays, self._min_cos, self._start, self._end = rays, min_cos, 0, n


class FixationDetector:
    """Streaming fixation over the last ``minimum_fixation_duration_s``: ``update(GazePoint) -> FixationState``.

    Keeps running confidence-weighted sums of the window's confident samples, so an update costs the same
    whatever the gaze rate; the sums are recomputed exactly every ``_RESUM_EVERY`` updates to stop rounding drift.

    Parameters
    ----------
    params : FixationParams
    intrinsics : CameraIntrinsics, optional
        World camera intrinsics, for the angular dispersion; may also come later, through :meth:`set_intrinsics`.
        The angular method is "not fixating" while there are none. When given, ``dispersion_deg`` is reported
        whichever method decides (O(N) per update: each sample's ray is computed once).
    """

    _RESUM_EVERY = 4096

    def __init__(self, params: FixationParams = FixationParams(), *, intrinsics: CameraIntrinsics | None = None):
        self.params = params
        self.intrinsics: CameraIntrinsics | None = None
        self._window: deque[GazePoint] = deque()
        self._rays = _RayWindow()
        self.reset()
        if intrinsics is not None:
            self.set_intrinsics(intrinsics)

    def reset(self) -> None:
        self._window.clear()
        self._rays.clear()
        self._sums = np.zeros(6)  # Σc, Σc·u, Σc·v, Σc·u², Σc·v², count of confident samples
        self._updates = 0

    def set_intrinsics(self, intrinsics: CameraIntrinsics) -> None:
        """Use these world camera intrinsics from now on; the window's samples are re-projected through them."""
        if not isinstance(intrinsics, CameraIntrinsics):
            raise ValueError(f"intrinsics must be CameraIntrinsics, got {type(intrinsics).__name__}")
        if intrinsics == self.intrinsics:
            return
        self.intrinsics = intrinsics
        self._rays.clear()
        confident = [g.norm_pos for g in self._window if g.confidence >= self.params.min_confidence]
        if confident:
            for ray in rays_from_norm_pos(confident, intrinsics):
                self._rays.append(ray)

    def _terms(self, point: GazePoint) -> np.ndarray | None:
        if point.confidence < self.params.min_confidence:
            return None
        c, (u, v) = point.confidence, point.norm_pos
        return np.array([c, c * u, c * v, c * u * u, c * v * v, 1.0])

    def update(self, point: GazePoint) -> FixationState:
        if not isinstance(point, GazePoint):
            raise ValueError(f"FixationDetector.update needs a GazePoint, got {type(point).__name__}")
        u, v = point.norm_pos
        if not (math.isfinite(point.t_pupil_s) and math.isfinite(point.confidence) and math.isfinite(u)
                and math.isfinite(v)):
            raise ValueError(f"gaze point must be finite, got {point}")
        window = self._window
        if window and point.t_pupil_s < window[-1].t_pupil_s:
            self.reset()  # clock reset
        window.append(point)
        terms = self._terms(point)
        if terms is not None:
            self._sums += terms
            if self.intrinsics is not None:
                self._rays.append(rays_from_norm_pos([point.norm_pos], self.intrinsics)[0])
        horizon = point.t_pupil_s - self.params.minimum_fixation_duration_s
        # Keep one sample at or before the horizon so that a full window can be told from a short one.
        while len(window) > 1 and window[1].t_pupil_s <= horizon:
            terms = self._terms(window.popleft())
            if terms is not None:
                self._sums -= terms
                if self.intrinsics is not None:
                    self._rays.popleft()
        self._updates += 1
        if self._updates % self._RESUM_EVERY == 0:
            self._sums = sum((t for t in map(self._terms, window) if t is not None), np.zeros(6))
        return self._state(point.t_pupil_s)

    def _state(self, t: float) -> FixationState:
        p = self.params
        span = t - self._window[0].t_pupil_s
        total, su, sv, suu, svv, count = self._sums
        n = int(round(count))
        if n == 0 or total <= 0:
            return FixationState(t, False, 0.0, math.nan, (math.nan, math.nan), span, 0, "no confident gaze samples")
        mean_u, mean_v = su / total, sv / total
        # Σc(u-ū)²/Σc = Σc·u²/Σc − ū² (Eq. 4.3); clipped at 0 against rounding.
        dispersion = math.sqrt(max(suu / total - mean_u * mean_u, 0.0) + max(svv / total - mean_v * mean_v, 0.0))
        angle = self._rays.max_angle_deg() if self.intrinsics is not None else math.nan

        def state(fixating: bool, reason: str = "") -> FixationState:
            return FixationState(t, fixating, dispersion, angle, (mean_u, mean_v), span, n, reason)

        if p.method == "angular" and self.intrinsics is None:
            return state(False, "no world camera intrinsics yet: the angular method measures the dispersion "
                                "in degrees through them")
        if span < p.minimum_fixation_duration_s:
            return state(False, f"window of {span:.2f} s is shorter than {p.minimum_fixation_duration_s:.2f} s")
        if n < p.min_confident_fraction * len(self._window):
            return state(False, f"too few confident gaze samples ({n} of {len(self._window)})")
        if p.method == "angular":
            if angle > p.max_dispersion_deg:
                return state(False, f"dispersion {angle:.2f} deg > {p.max_dispersion_deg:.2f} deg")
        elif dispersion > p.dispersion_threshold:
            return state(False, f"dispersion {dispersion:.3f} > {p.dispersion_threshold:.3f}")
        return state(True)
