"""Gaze model: fixation targets → eye centre and gaze normal with noise and drift → Pupil datums.

The user looks at world points, one fixation after another. For each eye sample the true gaze normal
points from the eye centre (world camera pose ⊕ Pupil's eye offset) to the current target; between two
fixations the eye makes a saccade whose duration follows the main sequence (21 ms + 2.2 ms/deg). What
Pupil reports differs from the truth by three angular errors, all applied as a rotation of the normal:

- ``jitter_deg``: white, per sample (detection noise, fixational tremor);
- ``drift_deg``: slow, an Ornstein–Uhlenbeck process with time constant ``drift_tau_s`` (headset slippage,
  the 3D eye model wandering);
- ``calibration_bias_deg``: constant within one calibration, redrawn for each (``Fixation.calibration``).

Each is an isotropic 2D offset whose **RMS angle** is the number given, so the RMS angle between reported
and true normal is ``sqrt(jitter² + drift² + bias²)``.

The eye video shows the true eye; the 2D detector sees it with a small centre error and a confidence that
falls as the lid covers the pupil (lost — confidence 0, centre (0, 0) — once less than 35 % is visible).
The 3D datums (pye3d-like) carry the reported normal; a pupil the 2D detector lost gives pye3d's null
circle (zeros, ``theta = phi = model_confidence = 0``), and a partly covered one gets extra error. One
monocular gaze datum ``gaze.3d.<id>.`` is made per 3D pupil datum, exactly as Pupil's 3D gazer does:
``gaze_point_3d = eye_center_3d + 500 · gaze_normal_3d`` (mm, world camera frame) and ``norm_pos`` is that
point projected through the world intrinsics (distorted), bottom-left origin, clamped to ±100.

Frames: ``world`` (robot base), ``camera`` (world camera), ``eye_camera`` (see ``eye_camera.py``).
Metres here; datums are in Pupil's millimetres.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import cv2
import numpy as np

from pupil_plugin.core.camera import CameraIntrinsics
from pupil_plugin.simulator.eye_camera import EYE_RADIUS_M, EyeCamera, EyeProjection, ellipse_of_disc

__all__ = [
    "GazeNoise",
    "Fixation",
    "GazeTrace",
    "PupilObservations",
    "check_fixations",
    "gaze_trace",
    "observe_pupil",
    "pupil_datums",
    "gaze_datums",
    "PUPIL_3D_METHOD",
    "GAZE_DEPTH_MM",
]

GAZE_DEPTH_MM = 500.0  #: Pupil's hard-coded monocular gaze depth (``gaze_distance``)
PUPIL_3D_METHOD = "pye3d 0.3.0 real-time"
_MM = 1000.0
_LOST_BELOW_VISIBLE = 0.35
_FULL_ABOVE_VISIBLE = 0.85
_SWIRSKI_THRESHOLD = 0.7  # pye3d: below this 2D confidence the 3D circle comes from a search, not the model
_SACCADE_BASE_S = 0.021
_SACCADE_PER_DEG_S = 0.0022


@dataclass(frozen=True)
class GazeNoise:
    """Angular errors of the reported gaze (RMS angles in degrees) and of the 2D detector."""

    jitter_deg: float = 1.0
    drift_deg: float = 0.5
    drift_tau_s: float = 20.0
    calibration_bias_deg: float = 0.0
    center_noise_px: float = 0.15  #: 2D pupil-centre detection noise (per axis std)
    confidence_dips_per_s: float = 0.2  #: glare-like short confidence drops outside blinks

    def __post_init__(self):
        for name in ("jitter_deg", "drift_deg", "calibration_bias_deg", "center_noise_px", "confidence_dips_per_s"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not np.isfinite(value) or value < 0:
                raise ValueError(f"GazeNoise.{name} must be a finite number >= 0, got {value!r}")
        if not (np.isfinite(self.drift_tau_s) and self.drift_tau_s > 0):
            raise ValueError(f"GazeNoise.drift_tau_s must be > 0, got {self.drift_tau_s!r}")

    @property
    def total_rms_deg(self) -> float:
        return float(np.sqrt(self.jitter_deg ** 2 + self.drift_deg ** 2 + self.calibration_bias_deg ** 2))


@dataclass(frozen=True)
class Fixation:
    """Looking at one world point from ``t_start_s`` (saccade onset) to ``t_end_s``.

    ``target_normal_world`` is the surface normal at the target (ground truth), ``calibration`` numbers
    the Pupil calibration in force (the bias is redrawn when it changes).
    """

    t_start_s: float
    t_end_s: float
    target_world_m: np.ndarray
    target_id: str
    target_normal_world: np.ndarray = None
    calibration: int = 0

    def __post_init__(self):
        point = np.asarray(self.target_world_m, dtype=np.float64).reshape(-1)
        if point.shape != (3,) or not np.all(np.isfinite(point)):
            raise ValueError(f"Fixation.target_world_m must be 3 finite numbers, got {point.tolist()}")
        object.__setattr__(self, "target_world_m", point)
        normal = (np.full(3, np.nan) if self.target_normal_world is None
                  else np.asarray(self.target_normal_world, dtype=np.float64).reshape(-1))
        if normal.shape != (3,):
            raise ValueError(f"Fixation.target_normal_world must have 3 components, got {normal.tolist()}")
        object.__setattr__(self, "target_normal_world", normal)
        if not (np.isfinite(self.t_start_s) and np.isfinite(self.t_end_s) and self.t_end_s > self.t_start_s):
            raise ValueError(f"Fixation needs finite t_start_s < t_end_s, got {self.t_start_s}, {self.t_end_s}")
        if not isinstance(self.target_id, str):
            raise ValueError(f"Fixation.target_id must be a str, got {self.target_id!r}")


def check_fixations(fixations) -> list[Fixation]:
    """Return the fixations sorted by start; raise ``ValueError`` on a non-Fixation, an overlap or none."""
    fixations = list(fixations)
    if not fixations:
        raise ValueError("need at least one fixation")
    for i, f in enumerate(fixations):
        if not isinstance(f, Fixation):
            raise ValueError(f"fixations[{i}] must be a Fixation, got {type(f).__name__}")
    fixations.sort(key=lambda f: f.t_start_s)
    for a, b in zip(fixations, fixations[1:]):
        if b.t_start_s < a.t_end_s - 1e-9:
            raise ValueError(f"fixations overlap: {a.target_id!r} ends at {a.t_end_s} s, "
                             f"{b.target_id!r} starts at {b.t_start_s} s")
    return fixations


@dataclass(frozen=True)
class GazeTrace:
    """Per eye sample (N): the truth and what Pupil's 3D model reports, world camera frame.

    Attributes
    ----------
    t_pupil_s : (N,) float64
    eye_center_camera_m : (3,) float64
    true_normal_camera, reported_normal_camera : (N, 3) float64 unit
    fixation_index : (N,) int64
        Index into ``fixations`` of the target being looked at (or moved to, during a saccade); -1 before
        the first fixation.
    in_saccade : (N,) bool
    pupil_radius_m : (N,) float64
    angular_error_rad : (N,) float64
        Angle between reported and true normal.
    """

    t_pupil_s: np.ndarray
    eye_center_camera_m: np.ndarray
    true_normal_camera: np.ndarray
    reported_normal_camera: np.ndarray
    fixation_index: np.ndarray
    in_saccade: np.ndarray
    pupil_radius_m: np.ndarray
    angular_error_rad: np.ndarray
    fixations: tuple[Fixation, ...]

    def __len__(self) -> int:
        return len(self.t_pupil_s)


def _unit_rows(v):
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def _ornstein_uhlenbeck(t_s, sigma, tau_s, rng, dims=2):
    """Stationary OU samples (N, dims) at times ``t_s`` with per-dimension std ``sigma``."""
    n = len(t_s)
    out = np.zeros((n, dims))
    if n == 0 or sigma == 0:
        return out
    dt = np.diff(t_s, prepend=t_s[0])
    a = np.exp(-np.clip(dt, 0.0, None) / tau_s)
    shocks = rng.standard_normal((n, dims))
    out[0] = sigma * shocks[0]
    scale = sigma * np.sqrt(1.0 - a * a)
    for k in range(1, n):
        out[k] = a[k] * out[k - 1] + scale[k] * shocks[k]
    return out


def _tangent_basis(d):
    """Two unit vectors (N, 3) orthogonal to each unit row of ``d`` and to each other."""
    helper = np.where(np.abs(d[:, 1:2]) < 0.9, np.array([[0.0, 1.0, 0.0]]), np.array([[1.0, 0.0, 0.0]]))
    e1 = _unit_rows(np.cross(helper, d))
    e2 = np.cross(d, e1)
    return e1, e2


def rotate_by_offsets(d, offsets_rad):
    """Unit directions (N, 3) rotated by 2D angular offsets (N, 2) in their tangent planes."""
    e1, e2 = _tangent_basis(d)
    angle = np.linalg.norm(offsets_rad, axis=1, keepdims=True)
    safe = np.where(angle > 0, angle, 1.0)
    axis = (offsets_rad[:, :1] * e1 + offsets_rad[:, 1:2] * e2) / safe
    return _unit_rows(np.cos(angle) * d + np.sin(angle) * axis)


def gaze_trace(t_pupil_s, T_world_camera, fixations, *, eye_center_camera_m, noise: GazeNoise = GazeNoise(),
               rng: np.random.Generator, pupil_radius_mean_m: float = 2.0e-3) -> GazeTrace:
    """Gaze of one eye at the eye-sample times.

    Parameters
    ----------
    t_pupil_s : (N,) float
        Eye frame times, increasing.
    T_world_camera : (N, 4, 4) float
        Headset (world camera) pose at each of those times.
    fixations : sequence of Fixation
        What is looked at when; before the first one the eye rests on the first target.
    eye_center_camera_m : (3,) float
        Eye (rotation) centre in the world camera frame, metres.
    noise : GazeNoise
    rng : numpy.random.Generator
    """
    t = np.asarray(t_pupil_s, dtype=np.float64).reshape(-1)
    T = np.asarray(T_world_camera, dtype=np.float64)
    if T.shape != (len(t), 4, 4):
        raise ValueError(f"T_world_camera must have shape ({len(t)}, 4, 4), got {T.shape}")
    if len(t) and (not np.all(np.isfinite(t)) or np.any(np.diff(t) <= 0)):
        raise ValueError("t_pupil_s must be finite and strictly increasing")
    eye = np.asarray(eye_center_camera_m, dtype=np.float64).reshape(-1)
    if eye.shape != (3,) or not np.all(np.isfinite(eye)):
        raise ValueError(f"eye_center_camera_m must be 3 finite numbers, got {eye.tolist()}")
    fixations = check_fixations(fixations)

    starts = np.array([f.t_start_s for f in fixations])
    index = np.clip(np.searchsorted(starts, t, side="right") - 1, 0, None)
    targets = np.array([f.target_world_m for f in fixations])
    R_camera_world = np.transpose(T[:, :3, :3], (0, 2, 1))

    def direction_to(points_world):
        in_camera = np.einsum("nij,nj->ni", R_camera_world, points_world - T[:, :3, 3])
        return _unit_rows(in_camera - eye)

    true = direction_to(targets[index])
    previous = direction_to(targets[np.clip(index - 1, 0, None)])
    amplitude = np.arccos(np.clip(np.einsum("ij,ij->i", true, previous), -1.0, 1.0))
    duration = _SACCADE_BASE_S + _SACCADE_PER_DEG_S * np.degrees(amplitude)
    since = t - starts[index]
    in_saccade = (index > 0) & (since < duration) & (amplitude > 1e-6)
    if np.any(in_saccade):
        # Minimum-jerk position profile along the great circle from the old target to the new one.
        u = np.clip(since[in_saccade] / duration[in_saccade], 0.0, 1.0)
        s = u ** 3 * (10 - 15 * u + 6 * u * u)
        a, b, w = previous[in_saccade], true[in_saccade], amplitude[in_saccade]
        sin_w = np.sin(w)[:, None]
        true = true.copy()
        true[in_saccade] = _unit_rows((np.sin((1 - s) * w)[:, None] * a + np.sin(s * w)[:, None] * b) / sin_w)

    per_axis = np.radians([noise.jitter_deg, noise.drift_deg, noise.calibration_bias_deg]) / np.sqrt(2.0)
    offsets = rng.standard_normal((len(t), 2)) * per_axis[0]
    offsets += _ornstein_uhlenbeck(t, per_axis[1], noise.drift_tau_s, rng)
    calibrations = np.array([f.calibration for f in fixations])[index]
    for calibration in np.unique(calibrations):
        offsets[calibrations == calibration] += rng.standard_normal(2) * per_axis[2]
    reported = rotate_by_offsets(true, offsets)

    radius = pupil_radius_mean_m + _ornstein_uhlenbeck(t, 0.25e-3, 5.0, rng, dims=1)[:, 0]
    radius = np.clip(radius, 1.0e-3, 4.0e-3)
    error = np.arccos(np.clip(np.einsum("ij,ij->i", true, reported), -1.0, 1.0))
    index = np.where(t < starts[0], -1, index)
    return GazeTrace(t, eye, true, reported, index.astype(np.int64), in_saccade, radius, error, tuple(fixations))


# --- what the 2D and 3D detectors report ------------------------------------------------------------------


@dataclass(frozen=True)
class PupilObservations:
    """Per eye frame (N): the eye-image features and the detectors' outputs (raw image, eye camera frame).

    ``confidence_2d`` is 0 and ``center_px`` (0, 0) where the 2D detector lost the pupil; ``normal_eyecam``
    is zero where pye3d returned its null circle.
    """

    projection: EyeProjection  #: the true eye, what the video shows
    visible_fraction: np.ndarray  #: (N,) share of the pupil not covered by the lids
    center_px: np.ndarray  #: (N, 2) detected 2D ellipse centre
    axes_px: np.ndarray  #: (N, 2) minor, major (full lengths)
    angle_deg: np.ndarray  #: (N,)
    confidence_2d: np.ndarray  #: (N,)
    normal_eyecam: np.ndarray  #: (N, 3) reported pupil normal (unit or zero)
    confidence_3d: np.ndarray  #: (N,)
    pupil_radius_m: np.ndarray  #: (N,) reported 3D pupil radius (0 when null)

    def __len__(self) -> int:
        return len(self.confidence_2d)

    def take(self, index) -> "PupilObservations":
        """The frames ``index`` (a slice or an index array) of every per-frame array."""
        return PupilObservations(
            projection=EyeProjection(*(getattr(self.projection, f.name)[index]
                                       for f in dataclasses.fields(EyeProjection))),
            **{f.name: getattr(self, f.name)[index] for f in dataclasses.fields(self) if f.name != "projection"},
        )


def _segment_centroid_shift(d):
    """Centroid (in half-heights, +y away from the cut) of the part y > d of a unit disc."""
    d = np.clip(d, -1.0 + 1e-9, 1.0 - 1e-9)
    area = np.arccos(d) - d * np.sqrt(1.0 - d * d)
    return (2.0 / 3.0) * (1.0 - d * d) ** 1.5 / np.maximum(area, 1e-12)


def observe_pupil(eye_camera: EyeCamera, trace: GazeTrace, closure, *, noise: GazeNoise = GazeNoise(),
                  rng: np.random.Generator) -> PupilObservations:
    """The 2D and pye3d-like 3D detector outputs for every eye frame of ``trace`` with lid ``closure`` (N,)."""
    closure = np.asarray(closure, dtype=np.float64).reshape(-1)
    if closure.shape != (len(trace),):
        raise ValueError(f"closure must have shape ({len(trace)},), got {closure.shape}")
    n = len(trace)
    projection = eye_camera.project(trace.true_normal_camera, trace.pupil_radius_m)
    visible = eye_camera.pupil_visible_fraction(projection, closure)

    base = np.clip(rng.normal(0.965, 0.015, n), 0.0, 1.0)
    dips = _confidence_dips(trace.t_pupil_s, noise.confidence_dips_per_s, rng)
    base = np.where(dips > 0, np.minimum(base, dips), base)
    partial = np.clip((visible - _LOST_BELOW_VISIBLE) / (_FULL_ABOVE_VISIBLE - _LOST_BELOW_VISIBLE), 0.0, 1.0)
    confidence = base * partial
    lost = visible < _LOST_BELOW_VISIBLE

    center = projection.pupil_center_px + rng.normal(0.0, noise.center_noise_px, (n, 2))
    axes = projection.pupil_axes_px.copy()
    # A partly covered pupil is fitted to its visible part: the centre moves away from the lid.
    covered = (~lost) & (visible < _FULL_ABOVE_VISIBLE)
    if np.any(covered):
        half = axes[covered, 1] / 2.0
        d = 1.0 - 2.0 * visible[covered]
        shift_upright = _segment_centroid_shift(d) * half * 0.5
        sign = -1.0 if eye_camera.upside_down else 1.0
        center[covered, 1] += sign * shift_upright
        axes[covered, 0] *= np.sqrt(visible[covered])
    angle = projection.pupil_angle_deg.copy()
    center[lost] = 0.0
    axes[lost] = 0.0
    angle[lost] = 0.0
    confidence[lost] = 0.0
    # Now and then the detector latches onto the lashes of a closed eye with a low confidence.
    spurious = lost & (rng.random(n) < 0.05)
    if np.any(spurious):
        k = int(spurious.sum())
        center[spurious] = projection.pupil_center_px[spurious] + rng.normal(0.0, 6.0, (k, 2))
        axes[spurious] = projection.pupil_axes_px[spurious] * rng.uniform(0.6, 1.4, (k, 1))
        angle[spurious] = rng.uniform(0.0, 180.0, k)
        confidence[spurious] = rng.uniform(0.05, 0.3, k)

    normal = trace.reported_normal_camera @ eye_camera.R_eyecam_camera.T
    extra = (~lost) & (confidence < _SWIRSKI_THRESHOLD)
    if np.any(extra):
        spread = np.radians(8.0) * (1.0 - visible[extra])[:, None]
        normal[extra] = rotate_by_offsets(normal[extra], rng.standard_normal((int(extra.sum()), 2)) * spread)
    null_3d = confidence <= 0.0
    normal[null_3d] = 0.0
    radius = np.where(null_3d, 0.0, trace.pupil_radius_m)
    return PupilObservations(projection, visible, center, axes, angle, confidence, normal, confidence.copy(), radius)


def _confidence_dips(t_s, rate_per_s, rng):
    """Per-sample cap (0 = none) from short glare dips: 1–4 samples at confidence 0.3–0.8."""
    n = len(t_s)
    cap = np.zeros(n)
    if n < 2 or rate_per_s <= 0:
        return cap
    span = t_s[-1] - t_s[0]
    count = rng.poisson(rate_per_s * span)
    starts = rng.integers(0, n, count)
    for s, length, level in zip(starts, rng.integers(1, 5, count), rng.uniform(0.3, 0.8, count)):
        cap[s:s + length] = level
    return cap


# --- datums -------------------------------------------------------------------------------------------


def _normalize_px(px, size):
    """Pupil's ``normalize(..., flip_y=True)``: pixels (N, 2) → [0, 1] with a bottom-left origin."""
    return np.column_stack([px[:, 0] / size[0], 1.0 - px[:, 1] / size[1]])


def _theta_phi(normal_eyecam):
    """pye3d's spherical angles of its internal (y-up) pupil normal; 0, 0 for a null circle."""
    x, y, z = normal_eyecam[:, 0], -normal_eyecam[:, 1], normal_eyecam[:, 2]
    norm = np.linalg.norm(normal_eyecam, axis=1)
    null = norm < 1e-12
    theta = np.where(null, 0.0, np.arccos(np.clip(y / np.where(null, 1.0, norm), -1.0, 1.0)))
    phi = np.where(null, 0.0, np.arctan2(z, x))
    return theta, phi


def pupil_datums(eye_camera: EyeCamera, observations: PupilObservations, t_pupil_s) -> tuple[list, list]:
    """Pupil Capture's ``pupil.<id>.2d`` and ``pupil.<id>.3d`` datums (lists of N dicts each)."""
    eye_id = eye_camera.eye_id
    size = (eye_camera.resolution, eye_camera.resolution)
    t = np.asarray(t_pupil_s, dtype=np.float64).reshape(-1).tolist()
    obs = observations
    norm_pos = _normalize_px(obs.center_px, size).tolist()
    center, axes, angle = obs.center_px.tolist(), obs.axes_px.tolist(), obs.angle_deg.tolist()
    confidence = obs.confidence_2d.tolist()
    topic_2d = f"pupil.{eye_id}.2d"
    datums_2d = [
        {"id": eye_id, "topic": topic_2d, "method": "2d c++", "timestamp": t[i], "confidence": confidence[i],
         "diameter": axes[i][1], "norm_pos": norm_pos[i],
         "ellipse": {"center": center[i], "axes": axes[i], "angle": angle[i]}}
        for i in range(len(t))
    ]

    sphere_mm = (eye_camera.eye_center_eyecam_m * _MM).tolist()
    K = eye_camera.intrinsics.K
    sphere_c, sphere_ax, _ = ellipse_of_disc(eye_camera.eye_center_eyecam_m[None, :], np.array([[0.0, 0.0, -1.0]]),
                                             np.array([EYE_RADIUS_M]), K)
    projected_sphere = {"center": sphere_c[0].tolist(), "axes": [float(sphere_ax[0, 1])] * 2, "angle": 0.0}
    null = np.linalg.norm(obs.normal_eyecam, axis=1) < 1e-12
    circle_center = np.where(null[:, None], 0.0, eye_camera.eye_center_eyecam_m + EYE_RADIUS_M * obs.normal_eyecam)
    safe_normal = np.where(null[:, None], np.array([0.0, 0.0, -1.0]), obs.normal_eyecam)
    safe_center = np.where(null[:, None], eye_camera.eye_center_eyecam_m + EYE_RADIUS_M * safe_normal, circle_center)
    e_center, e_axes, e_angle = ellipse_of_disc(safe_center, safe_normal, np.maximum(obs.pupil_radius_m, 1e-6), K)
    e_center[null], e_axes[null], e_angle[null] = 0.0, 0.0, 0.0
    theta, phi = _theta_phi(obs.normal_eyecam)
    model_confidence = np.where(null, 0.0, 1.0)
    circle_center_mm = (circle_center * _MM).tolist()
    normal_list = obs.normal_eyecam.tolist()
    radius_mm = (obs.pupil_radius_m * _MM).tolist()
    e_center_l, e_axes_l, e_angle_l = e_center.tolist(), e_axes.tolist(), e_angle.tolist()
    e_norm = _normalize_px(e_center, size).tolist()
    conf3d = obs.confidence_3d.tolist()
    theta_l, phi_l, model_l = theta.tolist(), phi.tolist(), model_confidence.tolist()
    topic_3d = f"pupil.{eye_id}.3d"
    datums_3d = [
        {"id": eye_id, "topic": topic_3d, "method": PUPIL_3D_METHOD, "timestamp": t[i], "confidence": conf3d[i],
         "sphere": {"center": sphere_mm, "radius": EYE_RADIUS_M * _MM},
         "projected_sphere": projected_sphere,
         "circle_3d": {"center": circle_center_mm[i], "normal": normal_list[i], "radius": radius_mm[i]},
         "diameter_3d": 2.0 * radius_mm[i],
         "ellipse": {"center": e_center_l[i], "axes": e_axes_l[i], "angle": e_angle_l[i]},
         "location": e_center_l[i], "norm_pos": e_norm[i], "diameter": e_axes_l[i][1],
         "model_confidence": model_l[i], "theta": theta_l[i], "phi": phi_l[i]}
        for i in range(len(t))
    ]
    return datums_2d, datums_3d


def gaze_datums(eye_camera: EyeCamera, datums_3d, world_intrinsics: CameraIntrinsics) -> list[dict]:
    """One monocular ``gaze.3d.<id>.`` datum per 3D pupil datum (Pupil's ``Model3D_Monocular``)."""
    if not isinstance(world_intrinsics, CameraIntrinsics):
        raise ValueError(f"world_intrinsics must be CameraIntrinsics, got {type(world_intrinsics).__name__}")
    n = len(datums_3d)
    if n == 0:
        return []
    T = eye_camera.T_camera_eyecam
    R, t_mm = T[:3, :3], T[:3, 3] * _MM
    sphere = np.array(datums_3d[0]["sphere"]["center"], dtype=np.float64)
    normals = np.array([d["circle_3d"]["normal"] for d in datums_3d], dtype=np.float64)
    eye_center = R @ sphere + t_mm
    normal_camera = normals @ R.T
    gaze_point = eye_center + GAZE_DEPTH_MM * normal_camera
    # Pupil projects with cv2 whatever the sign of z (a null normal puts the point behind the lens).
    image, _ = cv2.projectPoints(gaze_point.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), world_intrinsics.K,
                                 world_intrinsics.D)
    norm_pos = np.clip(_normalize_px(image.reshape(-1, 2), world_intrinsics.size), -100.0, 100.0).tolist()
    eye_center_l = eye_center.tolist()
    normal_l, point_l = normal_camera.tolist(), gaze_point.tolist()
    topic = f"gaze.3d.{eye_camera.eye_id}."
    return [
        {"topic": topic, "eye_center_3d": eye_center_l, "gaze_normal_3d": normal_l[i], "gaze_point_3d": point_l[i],
         "norm_pos": norm_pos[i], "confidence": d["confidence"], "timestamp": d["timestamp"], "base_data": [d]}
        for i, d in enumerate(datums_3d)
    ]
