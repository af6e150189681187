"""Make rendered depth look like the RealSense's: bias, noise, quantisation, range limits, holes at edges.

The model is the thesis' own measurement (§3.2.2, Table 1: a wall orthogonal to the camera at 0.75–2.75 m):

- **Bias.** The camera reads a wall at 750 mm as 740.6 mm and one at 2750 mm as 2838.9 mm. The thesis corrects this
  with Eq. 4.1, ``ẑ = −0.0158 z³ + 0.0798 z² + 0.8361 z + 0.0933``; the simulated raw depth is that polynomial's
  inverse of the true depth, so applying Eq. 4.1 to it gives back the truth exactly (the real camera keeps the
  residual bias of Table 4, up to 1.6 mm, which the simulator leaves out).
- **Noise.** Gaussian, independent per depth pixel and frame, with Table 1's standard deviation (2.0 mm at 0.75 m …
  29.3 mm at 2.75 m; ``depth_noise_model.depth_std_m`` interpolates it), held constant beyond the valid range.
- **Range.** Values below 0.7 m or above 3.5 m are invalid (the thesis discards them).
- **Edges.** Stereo depth fails at depth discontinuities: pixels on the far side of an edge (the occlusion shadow)
  are mostly lost, some on the near side too, and of the rest some read a depth between the two surfaces (flying
  pixels). A few random pixels drop out anywhere.
- **Quantisation.** Depth units of 1 mm, the D400 default.

Invalid depth is 0 (``docs/conventions.md``). Randomness comes only from the ``rng`` argument.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import cv2
import numpy as np

from pupil_plugin.core.depth_correction import DepthCorrection
from pupil_plugin.core.depth_noise_model import depth_std_m

__all__ = ["DepthNoise", "raw_depth_mean_m"]

_LUT_STEP_M = 0.001
_LUT_MAX_M = 6.0
_NO_SURFACE_M = 1000.0  # stands in for "nothing hit" when looking for edges: empty space is the far side


def raw_depth_mean_m(depth_true_m) -> np.ndarray:
    """Mean raw depth (m) the camera reports for true depth ``depth_true_m`` (m): Eq. 4.1's inverse.

    Parameters
    ----------
    depth_true_m : array_like of float
        True optical-axis depth, metres; beyond 4.58 m (raw 6.2 m, where Eq. 4.1 stops increasing) the
        result stays at 6.2 m.
    """
    z = np.asarray(depth_true_m, dtype=np.float64)
    # Eq. 4.1 increases up to a raw 6.2 m (true 4.58 m); beyond, the raw value is out of range anyway.
    raw_grid = np.arange(0.05, 6.2, 1e-4)
    return np.interp(z, DepthCorrection().apply(raw_grid), raw_grid)


@dataclass(frozen=True)
class DepthNoise:
    """The depth degradation model; ``DepthNoise.none()`` keeps depth exact (range limits aside).

    Parameters
    ----------
    range_m : (float, float)
        Valid measured depth, metres (thesis: 0.7–3.5 m).
    bias : bool
        Report raw depth with the thesis camera's bias (Eq. 4.1's inverse) rather than the truth.
    std_scale : float
        Multiplies Table 1's standard deviation (0 = no noise).
    quantum_m : float
        Depth unit, metres (0 = no quantisation).
    edge_jump_m, edge_jump_fraction : float
        A pixel is on a depth edge when depth within its 3×3 neighbourhood spans more than
        ``max(edge_jump_m, edge_jump_fraction · depth)``.
    far_hole_probability, near_hole_probability : float
        Chance that an edge pixel on the far / near side of the edge is invalid.
    flying_probability : float
        Chance that a surviving edge pixel reads a depth uniformly between the edge's two sides.
    dropout_probability : float
        Chance that any other pixel is invalid.
    """

    range_m: tuple[float, float] = (0.7, 3.5)
    bias: bool = True
    std_scale: float = 1.0
    quantum_m: float = 0.001
    edge_jump_m: float = 0.03
    edge_jump_fraction: float = 0.02
    far_hole_probability: float = 0.8
    near_hole_probability: float = 0.2
    flying_probability: float = 0.3
    dropout_probability: float = 0.002

    def __post_init__(self):
        low, high = self.range_m
        if not (0 <= low < high):
            raise ValueError(f"range_m must be 0 <= low < high, got {self.range_m}")
        for name in ("std_scale", "quantum_m", "edge_jump_m", "edge_jump_fraction"):
            value = getattr(self, name)
            if not np.isfinite(value) or value < 0:
                raise ValueError(f"{name} must be finite and >= 0, got {value}")
        for name in ("far_hole_probability", "near_hole_probability", "flying_probability", "dropout_probability"):
            value = getattr(self, name)
            if not 0 <= value <= 1:
                raise ValueError(f"{name} must be a probability in [0, 1], got {value}")

    @classmethod
    def none(cls, *, range_m: tuple[float, float] = (0.0, np.inf)) -> "DepthNoise":
        """Exact depth: no bias, noise, quantisation or edge effects."""
        return cls(range_m=range_m, bias=False, std_scale=0.0, quantum_m=0.0, far_hole_probability=0.0,
                   near_hole_probability=0.0, flying_probability=0.0, dropout_probability=0.0)

    @property
    def has_edge_effects(self) -> bool:
        return max(self.far_hole_probability, self.near_hole_probability, self.flying_probability) > 0

    @cached_property
    def _bias_lut(self) -> np.ndarray:
        z = np.arange(0.0, _LUT_MAX_M + _LUT_STEP_M, _LUT_STEP_M) + _LUT_STEP_M / 2
        return (raw_depth_mean_m(z) - z).astype(np.float32) if self.bias else np.zeros_like(z, dtype=np.float32)

    @cached_property
    def _std_lut(self) -> np.ndarray:
        z = np.arange(0.0, _LUT_MAX_M + _LUT_STEP_M, _LUT_STEP_M) + _LUT_STEP_M / 2
        # Table 1 ends at 2.75 m; its extrapolation is held from the end of the valid range on, where it would
        # otherwise grow without bound and scatter out-of-range depth back into range.
        z = np.minimum(z, self.range_m[1]) if np.isfinite(self.range_m[1]) else z
        return (depth_std_m(z) * self.std_scale).astype(np.float32)

    def apply(self, depth_true_m, rng: np.random.Generator) -> np.ndarray:
        """Measured depth for a true depth image.

        Parameters
        ----------
        depth_true_m : (H, W) float
            True optical-axis depth, metres; 0 where no surface was hit.
        rng : numpy.random.Generator

        Returns
        -------
        (H, W) float32
            Measured depth, metres; 0 = invalid.
        """
        z = np.asarray(depth_true_m, dtype=np.float32)
        if z.ndim != 2:
            raise ValueError(f"depth_true_m must have shape (H, W), got {z.shape}")
        if not isinstance(rng, np.random.Generator):
            raise ValueError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
        hit = z > 0  # False for NaN too
        index = (np.where(hit, z, np.float32(0.0)) * np.float32(1.0 / _LUT_STEP_M)).astype(np.int32)
        measured = np.take(self._bias_lut, index, mode="clip")
        measured += z
        if self.std_scale > 0:
            noise = rng.standard_normal(z.shape, dtype=np.float32)
            noise *= np.take(self._std_lut, index, mode="clip")
            measured += noise
        if self.has_edge_effects:
            self._edges(z, hit, measured, rng)
        if self.dropout_probability > 0:
            count = rng.binomial(z.size, self.dropout_probability)
            measured.reshape(-1)[rng.integers(0, z.size, count)] = 0.0
        if self.quantum_m > 0:
            measured *= np.float32(1.0 / self.quantum_m)
            np.rint(measured, out=measured)
            measured *= np.float32(self.quantum_m)
        low, high = self.range_m
        valid = measured >= low
        valid &= measured <= high
        valid &= hit
        return np.where(valid, measured, np.float32(0.0))

    def _edges(self, z, hit, measured, rng) -> None:
        filled = np.where(hit, z, np.float32(_NO_SURFACE_M))
        kernel = np.ones((3, 3), np.uint8)
        near = cv2.erode(filled, kernel)
        far = cv2.dilate(filled, kernel)
        threshold = np.maximum(np.float32(self.edge_jump_m), np.float32(self.edge_jump_fraction) * near)
        edge = np.flatnonzero(hit & (far - near > threshold))
        if edge.size == 0:
            return
        z_edge, near_edge = z.reshape(-1)[edge], near.reshape(-1)[edge]
        far_edge = np.minimum(far.reshape(-1)[edge], z_edge + np.float32(1.0))  # empty space: fly 1 m at most
        far_side = z_edge > 0.5 * (near_edge + far_edge)
        hole = rng.random(edge.size) < np.where(far_side, self.far_hole_probability, self.near_hole_probability)
        flying = ~hole & (rng.random(edge.size) < self.flying_probability)
        flat = measured.reshape(-1)
        flat[edge[hole]] = 0.0
        mix = rng.random(int(flying.sum())).astype(np.float32)
        flat[edge[flying]] = near_edge[flying] + mix * (far_edge[flying] - near_edge[flying])
