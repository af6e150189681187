"""Eye openness per eye frame: the thesis's "shade" (§4.3, Eq. 4.2, Table 6).

The shade is the mean grey inside a disc around the 2D pupil centre. In infrared eye images the pupil is the darkest
feature and eyelid skin is among the brightest, so closing the eye *raises* the mean grey in that disc.

The disc radius is ``shade_window_size_px`` (Table 6: 10 px) at most, and ``pupil_radius_fraction`` × the detected
pupil ellipse's semi-minor axis when the 2D detector gives one: a 10 px disc is larger than the pupil of a 192×192
eye camera, and once the gaze turns away from the camera the foreshortened pupil leaves iris inside it, which
brightens the open eye by as much as a closing lid does (seen on the simulator's eye video). Kept inside the pupil,
the open-eye shade is the pupil's own grey whatever the gaze direction. ``pupil_radius_fraction = 0`` gives the
thesis's fixed window.

The normalisation, made explicit here:

- ``shade = mean_grey / 255`` — the raw shade, in [0, 1];
- ``baseline`` — a running estimate of the shade while the eye is open (falls quickly, rises slowly and only while
  the eye looks open and the pupil centre is fresh), so the signal does not depend on how dark this user's pupil is,
  on the exposure of this camera or on slow illumination drift;
- ``closure_raw = x[k] = shade - baseline`` — how much brighter the disc is than the open eye, as a fraction of the
  8-bit range: about 0 open, typically 0.3–0.6 with the lid down;
- ``closure = x̄[k] = (1 - α) x[k] + α x̄[k-1]`` — Eq. 4.2 with ``α = shade_lowpass_alpha``;
- ``is_closed = closure > shade_threshold`` — the threshold is crossed *upwards* on closing;
- ``openness = clip(1 - closure / (2 · shade_threshold), 0, 1)`` — 1 open, 0 closed, exactly 0.5 at the threshold,
  so a detector can interpolate the crossing time on openness alone; ``openness_raw`` is the same of
  ``closure_raw``, for timing crossings without the filter's lag.

The 2D detector reports confidence 0 and centre (0, 0) while the lid covers the pupil; the last centre (and disc
radius) seen with confidence ≥ ``min_centre_confidence`` is held then (``centre_held``), which is exactly where the
pupil was when the lid came down. The other way round, a pupil the 2D detector keeps seeing confidently for
``baseline_reset_s`` while the shade says "closed" means the eye is open and the scene got brighter (a glint, a
lighting change): the baseline is reset to the current shade.

Cost: one small crop and a precomputed disc mask per frame, no full-frame operation (``benchmarks/bench_eye_openness.py``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Iterable, Mapping

import cv2
import numpy as np

__all__ = [
    "check_param",
    "OpennessParams",
    "OpennessSample",
    "NoOpenness",
    "EyeOpenness",
    "disc_mask",
    "refilter_openness",
    "openness_from_closure",
]

_MAX_DT_S = 1.0  # a longer gap in a stream does not mean the baseline may move further
_MIN_RADIUS_PX = 2  # a smaller disc is a handful of pixels: sensor noise would dominate the mean


def check_param(obj, name: str, *, low: float | None = None, high: float | None = None,
                low_open: bool = False, high_open: bool = False) -> None:
    """Validate the number ``obj.<name>`` of a frozen params dataclass against bounds and store it as a float.

    Raises ``ValueError`` naming the field and the bad value (bools, non-numbers, NaN and infinities included).
    ``low_open`` / ``high_open`` make a bound exclusive.
    """
    value = getattr(obj, name)
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)) \
            or not math.isfinite(value):
        raise ValueError(f"{name} must be a finite number, got {value!r}")
    if low is not None and (value < low or (low_open and value == low)):
        raise ValueError(f"{name} must be {'>' if low_open else '>='} {low}, got {value}")
    if high is not None and (value > high or (high_open and value == high)):
        raise ValueError(f"{name} must be {'<' if high_open else '<='} {high}, got {value}")
    object.__setattr__(obj, name, float(value))


@dataclass(frozen=True)
class OpennessParams:
    """Shade parameters; thesis Table 6 defaults plus the baseline tracker's time constants.

    Parameters
    ----------
    shade_window_size_px : int
        Largest radius of the disc around the pupil centre (Table 6: 10 px; the thesis figures call it a radius).
    pupil_radius_fraction : float
        Disc radius as a fraction of the detected pupil's semi-minor axis (capped at ``shade_window_size_px``,
        at least 2 px); 0 = always ``shade_window_size_px``.
    shade_lowpass_alpha : float
        Weight of the previous filtered value in Eq. 4.2, in [0, 1).
    shade_threshold : float
        Closure (normalised shade rise) above which the eye counts as closed.
    min_centre_confidence : float
        2D pupil confidence needed to trust (and move to) a new centre; below it the last good centre is held.
    baseline_rise_time_s, baseline_fall_time_s : float
        Time constants of the open-eye baseline: slow upwards (never follows a closing lid), fast downwards.
    baseline_reset_s : float
        A pupil detected confidently without a break for this long while the shade reads "closed" resets the
        baseline (the eye is evidently open).
    """

    shade_window_size_px: int = 10
    shade_lowpass_alpha: float = 0.4
    shade_threshold: float = 0.15
    min_centre_confidence: float = 0.6
    pupil_radius_fraction: float = 0.8
    baseline_rise_time_s: float = 5.0
    baseline_fall_time_s: float = 0.25
    baseline_reset_s: float = 0.3

    def __post_init__(self):
        size = self.shade_window_size_px
        if isinstance(size, bool) or not isinstance(size, (int, np.integer)) or not 1 <= size <= 100:
            raise ValueError(f"shade_window_size_px must be an integer in [1, 100], got {size!r}")
        object.__setattr__(self, "shade_window_size_px", int(size))
        check_param(self, "shade_lowpass_alpha", low=0.0, high=1.0, high_open=True)
        check_param(self, "shade_threshold", low=0.0, high=1.0, low_open=True, high_open=True)
        check_param(self, "min_centre_confidence", low=0.0, high=1.0)
        check_param(self, "pupil_radius_fraction", low=0.0, high=1.0)
        check_param(self, "baseline_reset_s", low=0.0, low_open=True)
        check_param(self, "baseline_rise_time_s", low=0.0, low_open=True)
        check_param(self, "baseline_fall_time_s", low=0.0, low_open=True)


def openness_from_closure(closure: float, shade_threshold: float) -> float:
    """Openness in [0, 1] from a filtered closure; 0.5 exactly at the threshold."""
    return min(1.0, max(0.0, 1.0 - closure / (2.0 * shade_threshold)))


@dataclass(frozen=True)
class OpennessSample:
    """Openness of one eye frame.

    ``shade`` is the raw mean grey / 255 in the disc, ``closure_raw`` and ``closure`` the normalised signal before
    and after the low-pass, ``openness_raw`` the openness of ``closure_raw`` (module docstring); ``centre_px`` is
    the (column, row) pixel centre used, ``radius_px`` the disc radius, ``centre_held`` says the centre was the
    last good one rather than this frame's detection.
    """

    t_pupil_s: float
    eye_id: int
    openness: float
    is_closed: bool
    shade: float
    closure_raw: float
    closure: float
    baseline: float
    centre_px: tuple[float, float]
    centre_held: bool
    openness_raw: float = 1.0
    radius_px: int = 10

    def __bool__(self) -> bool:
        return True

    def to_dict(self) -> dict:
        """Msgpack-native dict (plain floats, ints, bools, lists), e.g. for the eye process's IPC topic."""
        return {
            "t_pupil_s": float(self.t_pupil_s), "eye_id": int(self.eye_id), "openness": float(self.openness),
            "is_closed": bool(self.is_closed), "shade": float(self.shade), "closure_raw": float(self.closure_raw),
            "closure": float(self.closure), "baseline": float(self.baseline),
            "centre_px": [float(self.centre_px[0]), float(self.centre_px[1])], "centre_held": bool(self.centre_held),
            "openness_raw": float(self.openness_raw), "radius_px": int(self.radius_px),
        }

    @classmethod
    def from_dict(cls, data: Mapping) -> "OpennessSample":
        """Strict inverse of :meth:`to_dict`; raises ``ValueError`` naming the bad key.

        ``openness_raw`` and ``radius_px`` came later: when absent (older recordings) they default to ``openness``
        and the Table 6 window.
        """
        if not isinstance(data, Mapping):
            raise ValueError(f"an openness sample must be a mapping, got {type(data).__name__}")
        data = {"radius_px": OpennessParams().shade_window_size_px, **data}
        data.setdefault("openness_raw", data.get("openness"))
        values = {}
        for key in ("t_pupil_s", "openness", "shade", "closure_raw", "closure", "baseline", "openness_raw"):
            value = data.get(key)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                raise ValueError(f"openness sample {key!r} must be a finite number, got {value!r}")
            values[key] = float(value)
        for key in ("is_closed", "centre_held"):
            if not isinstance(data.get(key), bool):
                raise ValueError(f"openness sample {key!r} must be a bool, got {data.get(key)!r}")
            values[key] = data[key]
        eye_id = data.get("eye_id")
        if isinstance(eye_id, bool) or not isinstance(eye_id, int) or eye_id not in (0, 1):
            raise ValueError(f"openness sample 'eye_id' must be 0 or 1, got {eye_id!r}")
        centre = data.get("centre_px")
        if not isinstance(centre, (list, tuple)) or len(centre) != 2 or not all(
                isinstance(c, (int, float)) and not isinstance(c, bool) and math.isfinite(c) for c in centre):
            raise ValueError(f"openness sample 'centre_px' must be two finite numbers, got {centre!r}")
        for key in ("openness", "openness_raw"):
            if not 0.0 <= values[key] <= 1.0:
                raise ValueError(f"openness sample {key!r} must be in [0, 1], got {values[key]}")
        radius = data.get("radius_px")
        if isinstance(radius, bool) or not isinstance(radius, int) or radius < 1:
            raise ValueError(f"openness sample 'radius_px' must be a positive int, got {radius!r}")
        return cls(eye_id=eye_id, centre_px=(float(centre[0]), float(centre[1])), radius_px=radius, **values)


@dataclass(frozen=True)
class NoOpenness:
    """No openness for this frame (falsy), with the reason."""

    t_pupil_s: float
    eye_id: int
    reason: str

    def __bool__(self) -> bool:
        return False


def disc_mask(radius_px: int) -> np.ndarray:
    """Boolean (2r+1, 2r+1) mask of the pixels whose centres lie within ``radius_px`` of the middle pixel."""
    r = int(radius_px)
    yy, xx = np.mgrid[-r:r + 1, -r:r + 1]
    return (xx * xx + yy * yy) <= r * r


def _check_image(image) -> np.ndarray:
    if not isinstance(image, np.ndarray):
        raise ValueError(f"eye image must be a numpy array, got {type(image).__name__}")
    if image.ndim != 2 or image.dtype != np.uint8:
        raise ValueError(f"eye image must be a 2D uint8 (gray) array, got shape {image.shape} dtype {image.dtype}")
    if image.shape[0] == 0 or image.shape[1] == 0:
        raise ValueError(f"eye image is empty: shape {image.shape}")
    return image


class EyeOpenness:
    """Streaming shade for one eye: ``update(image, centre_px, confidence, t_pupil_s) -> OpennessSample | NoOpenness``.

    Parameters
    ----------
    params : OpennessParams
    eye_id : int
        0 or 1, copied into every sample.
    """

    def __init__(self, params: OpennessParams = OpennessParams(), *, eye_id: int = 0):
        if eye_id not in (0, 1) or isinstance(eye_id, bool):
            raise ValueError(f"eye_id must be 0 or 1, got {eye_id!r}")
        self.params = params
        self.eye_id = int(eye_id)
        self._masks = {r: disc_mask(r).astype(np.uint8) for r in range(1, params.shade_window_size_px + 1)}
        self.reset()

    def reset(self) -> None:
        self._centre: tuple[float, float] | None = None
        self._radius = self.params.shade_window_size_px
        self._baseline: float | None = None
        self._closure: float | None = None
        self._last_t: float | None = None
        self._seen_closed_since: float | None = None  # since when a confidently seen pupil reads "closed"

    def _radius_from_axes(self, axes_px) -> int:
        p = self.params
        if p.pupil_radius_fraction == 0.0 or axes_px is None:
            return p.shade_window_size_px
        try:
            semi_minor = 0.5 * min(float(axes_px[0]), float(axes_px[1]))
        except (TypeError, ValueError, IndexError):
            return self._radius
        if not math.isfinite(semi_minor) or semi_minor <= 0.0:
            return self._radius
        return int(min(p.shade_window_size_px, max(_MIN_RADIUS_PX, round(p.pupil_radius_fraction * semi_minor))))

    def _mean_grey(self, image: np.ndarray, centre: tuple[float, float]) -> float:
        r = self._radius
        cx, cy = int(round(centre[0])), int(round(centre[1]))
        h, w = image.shape
        x0, x1 = max(cx - r, 0), min(cx + r + 1, w)
        y0, y1 = max(cy - r, 0), min(cy + r + 1, h)
        if x0 >= x1 or y0 >= y1:
            return math.nan
        mask = self._masks[r][y0 - (cy - r):y1 - (cy - r), x0 - (cx - r):x1 - (cx - r)]
        # cv2.mean on the crop with the disc mask is one C call: a few microseconds whatever the image size.
        return cv2.mean(image[y0:y1, x0:x1], mask)[0]

    def update(self, image, centre_px, confidence: float, t_pupil_s: float, *,
               axes_px=None) -> OpennessSample | NoOpenness:
        """Openness of one eye frame.

        Parameters
        ----------
        image : (h, w) uint8
            Raw gray eye image (eye0 is *not* flipped).
        centre_px : (2,) float
            2D pupil centre (column, row) in pixels, as ``ellipse.center`` of Pupil's 2D datum.
        confidence : float
            The 2D detector's confidence; below ``min_centre_confidence`` (or a non-finite / out-of-image centre)
            the last good centre is used.
        t_pupil_s : float
            Frame timestamp, Pupil time.
        axes_px : (2,) float, optional
            The 2D pupil ellipse's full axis lengths (``ellipse.axes``); sets the disc radius when the detection
            is confident (``pupil_radius_fraction``).
        """
        image = _check_image(image)
        t = float(t_pupil_s)
        if not math.isfinite(t):
            raise ValueError(f"t_pupil_s must be finite, got {t_pupil_s!r}")
        if self._last_t is not None and t < self._last_t:
            self.reset()  # the clock was reset (Pupil time sync): the old filter state means nothing now
        h, w = image.shape
        try:
            cx, cy = float(centre_px[0]), float(centre_px[1])
            conf = float(confidence)
        except (TypeError, ValueError, IndexError):
            cx = cy = conf = math.nan
        fresh = (conf >= self.params.min_centre_confidence and math.isfinite(cx) and math.isfinite(cy)
                 and 0.0 <= cx < w and 0.0 <= cy < h)
        if fresh:
            self._centre = (cx, cy)
            self._radius = self._radius_from_axes(axes_px)
        if self._centre is None:
            return NoOpenness(t, self.eye_id, "no confident pupil centre seen yet")
        centre = self._centre
        mean_grey = self._mean_grey(image, centre)
        if not math.isfinite(mean_grey):
            return NoOpenness(t, self.eye_id, f"held pupil centre {centre} lies outside the {w}x{h} image")
        shade = mean_grey / 255.0
        dt = 0.0 if self._last_t is None else min(t - self._last_t, _MAX_DT_S)
        self._last_t = t

        if self._baseline is None:
            if not fresh:
                return NoOpenness(t, self.eye_id, "open-eye baseline not initialised (pupil centre held)")
            self._baseline = shade
        closure_raw = shade - self._baseline
        threshold = self.params.shade_threshold
        if closure_raw < 0.0:
            self._baseline += (1.0 - math.exp(-dt / self.params.baseline_fall_time_s)) * closure_raw
        elif fresh and closure_raw < 0.5 * threshold:
            self._baseline += (1.0 - math.exp(-dt / self.params.baseline_rise_time_s)) * closure_raw
        # A pupil seen confidently the whole time the shade reads "closed" (not just while a lid passes it).
        contradiction = fresh and closure_raw >= 0.5 * threshold
        if not contradiction:
            self._seen_closed_since = None
        elif self._seen_closed_since is None:
            self._seen_closed_since = t
        elif t - self._seen_closed_since >= self.params.baseline_reset_s:
            self._baseline, closure_raw, self._closure, self._seen_closed_since = shade, 0.0, 0.0, None

        alpha = self.params.shade_lowpass_alpha
        closure = closure_raw if self._closure is None else (1.0 - alpha) * closure_raw + alpha * self._closure
        self._closure = closure
        return OpennessSample(
            t_pupil_s=t, eye_id=self.eye_id, openness=openness_from_closure(closure, threshold),
            is_closed=closure > threshold, shade=shade, closure_raw=closure_raw, closure=closure,
            baseline=self._baseline, centre_px=centre, centre_held=not fresh,
            openness_raw=openness_from_closure(closure_raw, threshold), radius_px=self._radius,
        )


def refilter_openness(samples: Iterable[OpennessSample], params: OpennessParams) -> list[OpennessSample]:
    """Re-apply Eq. 4.2 and the threshold of ``params`` to recorded samples (their ``closure_raw`` kept).

    Used to try other thresholds / alphas on a recording without decoding its eye video again. The baseline is the
    one measured live; it depends on the threshold only through its "rise only while looking open" gate.
    Samples are processed per eye in the given order.
    """
    alpha, threshold = params.shade_lowpass_alpha, params.shade_threshold
    previous: dict[int, float] = {}
    out = []
    for s in samples:
        prev = previous.get(s.eye_id)
        closure = s.closure_raw if prev is None else (1.0 - alpha) * s.closure_raw + alpha * prev
        previous[s.eye_id] = closure
        out.append(replace(s, closure=closure, is_closed=closure > threshold,
                           openness=openness_from_closure(closure, threshold),
                           openness_raw=openness_from_closure(s.closure_raw, threshold)))
    return out
