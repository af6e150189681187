"""Headset localisation: ``T_world_camera`` from ArUco markers of known world position and aligned depth.

Per frame (:meth:`HeadsetLocalizer.update`):

1. detect markers, following those the predicted pose puts in view
   (:class:`~pupil_plugin.core.markers.TrackingMarkerDetector`);
2. keep markers of the map, drop duplicated ids;
3. 3D corners from depth: a robust plane through the depth inside each marker
   (:mod:`~pupil_plugin.core.marker_depth`);
4. with at least ``min_depth_markers`` markers carrying depth (one for ``fused``): Horn's absolute orientation over
   their corners, rejecting markers that disagree with the others (leave-one-out residuals); then, for ``fused``, a
   joint refinement of the pose that minimises reprojection error of every map marker and the depth residual of
   those with depth, each weighted by its noise;
5. otherwise PnP on the undistorted corners (IPPE for one marker, SQPnP + Levenberg–Marquardt for more);
6. sanity gates (corners in front of the camera, bounded residuals), then optional smoothing that resets on jumps.

Why fuse: depth measures each marker's distance directly but is noisy along the viewing ray (millimetres to
centimetres); the image measures directions to a fraction of a pixel but distance only through the apparent size of
the marker layout, which is weak for few or distant markers. Horn gets distance from depth and, from the depth of
spread-out markers, rotation; the refinement keeps that and takes the directions from the image.

Every failure is a :class:`NoEstimate` with a reason; nothing raises for bad frames.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field, replace
from typing import Mapping

import cv2
import numpy as np

from pupil_plugin.core.camera import CameraIntrinsics
from pupil_plugin.core.depth_correction import DepthCorrection
from pupil_plugin.core.horn import horn_absolute_orientation
from pupil_plugin.core.marker_depth import MarkerCorners3D, MarkerDepthParams, marker_corners_3d
from pupil_plugin.core.markers import MarkerDetections, TrackingMarkerDetector, TrackingParams
from shared.geometry import (
    matrix_from_rotvec,
    rotation_angle_between,
    rotvec_from_matrix,
)

__all__ = [
    "MarkerMap",
    "LocalizerParams",
    "LocalizationResult",
    "NoEstimate",
    "HeadsetLocalizer",
    "METHODS",
]

METHODS = ("horn", "pnp", "fused")


# --- the marker map ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class MarkerMap:
    """Where the static markers are.

    Attributes
    ----------
    ids : (N,) int64
        Distinct marker ids.
    corners_world_m : (N, 4, 3) float64
        Corners in the world frame, metres, ArUco order (top-left, top-right, bottom-right, bottom-left).
    dictionary : str
        ArUco dictionary name (e.g. ``"DICT_4X4_50"``).
    other_marker_size_m : float or None
        Side of markers outside the map (e.g. on a movable group); given, their corners are measured in depth too
        (``LocalizationResult.corners_camera_m``), for the stages that pose those groups.
    """

    ids: np.ndarray
    corners_world_m: np.ndarray
    dictionary: str = "DICT_4X4_50"
    other_marker_size_m: float | None = None

    def __post_init__(self):
        ids = np.asarray(self.ids, dtype=np.int64).reshape(-1)
        corners = np.asarray(self.corners_world_m, dtype=np.float64)
        if corners.shape != (len(ids), 4, 3) or not np.all(np.isfinite(corners)):
            raise ValueError(f"corners_world_m must be finite with shape ({len(ids)}, 4, 3), got {corners.shape}")
        if len(np.unique(ids)) != len(ids):
            raise ValueError(f"marker map ids must be distinct, got {ids.tolist()}")
        sides = np.linalg.norm(corners - np.roll(corners, -1, axis=1), axis=2)
        if np.any(sides <= 0):
            raise ValueError("marker map has a marker with coincident corners")
        if self.other_marker_size_m is not None and not (np.isfinite(self.other_marker_size_m)
                                                          and self.other_marker_size_m > 0):
            raise ValueError(f"other_marker_size_m must be positive, got {self.other_marker_size_m!r}")
        ids.setflags(write=False)
        corners.setflags(write=False)
        object.__setattr__(self, "ids", ids)
        object.__setattr__(self, "corners_world_m", corners)
        object.__setattr__(self, "_index", {int(i): k for k, i in enumerate(ids)})

    @classmethod
    def from_workspace(cls, workspace) -> "MarkerMap":
        """The static markers of a :class:`~pupil_plugin.core.workspace.Workspace`."""
        ids, corners = workspace.static_corners_world()
        return cls(ids, corners, workspace.dictionary, float(workspace.marker_size_m))

    @functools.cached_property
    def sizes_m(self) -> np.ndarray:
        """Mean side of each marker (N,), metres."""
        return np.linalg.norm(self.corners_world_m - np.roll(self.corners_world_m, -1, axis=1), axis=2).mean(axis=1)

    @functools.cached_property
    def normals_world(self) -> np.ndarray:
        """Unit normal of each marker (N, 3), out of its printed face, world frame."""
        c = self.corners_world_m
        normal = np.cross(c[:, 3] - c[:, 0], c[:, 1] - c[:, 0])
        return normal / np.linalg.norm(normal, axis=1, keepdims=True)

    def index_of(self, marker_id: int) -> int | None:
        return self._index.get(int(marker_id))


# --- parameters and results -------------------------------------------------------------------------


@dataclass(frozen=True)
class LocalizerParams:
    """Configuration of :class:`HeadsetLocalizer` (defaults are what the simulator measurements support).

    Attributes
    ----------
    method : {"fused", "horn", "pnp"}
        Estimator when depth is usable; without usable depth PnP is the fallback for every method.
    min_depth_markers : int
        Markers with valid depth needed for a Horn estimate (one marker's rotation from depth is poor); the fused
        refinement starts from one, the image fixing the rotation and depth resolving the single-marker ambiguity.
    marker_gate_m : float
        A marker whose corners lie farther than this (RMS) from the fit of the other markers is an outlier…
    marker_gate_factor : float
        …if also farther than this many times the typical marker residual.
    max_residual_rms_m : float
        Largest accepted RMS of the 3D corner residuals of the markers used.
    max_reprojection_rms_px : float
        Largest accepted RMS reprojection error (PnP and fused); also the per-marker outlier gate of PnP.
    pixel_sigma_px : float
        Corner noise assumed when weighing image against depth (fused).
    depth_sigma_floor_m : float
        Least depth uncertainty assumed per marker (the plane fit's own estimate ignores systematic errors).
    min_z_m : float
        Every corner used must be at least this far in front of the camera.
    pnp_ambiguity_ratio : float
        A single marker's two IPPE solutions are told apart only if their reprojection errors differ by this
        factor, or if a recent pose picks one.
    max_prediction_age_s : float
        A pose older than this neither predicts where to look for markers nor resolves ambiguities.
    smoothing_time_constant_s : float
        Exponential smoothing of the pose; 0 = off.
    jump_translation_m, jump_rotation_deg : float
        A change larger than either restarts the smoothing at the new pose.
    dictionary : str or None
        ArUco dictionary; None = the marker map's.
    detector_parameters : mapping
        ``cv2.aruco.DetectorParameters`` overrides.
    tracking : TrackingParams
    depth : MarkerDepthParams
    correction : DepthCorrection
        Depth correction polynomial (thesis Eq. 4.1 by default).
    """

    method: str = "fused"
    min_depth_markers: int = 2
    marker_gate_m: float = 0.010
    marker_gate_factor: float = 4.0
    max_residual_rms_m: float = 0.03
    max_reprojection_rms_px: float = 4.0
    pixel_sigma_px: float = 0.3
    depth_sigma_floor_m: float = 0.001
    min_z_m: float = 0.1
    pnp_ambiguity_ratio: float = 2.0
    max_prediction_age_s: float = 0.5
    smoothing_time_constant_s: float = 0.0
    jump_translation_m: float = 0.05
    jump_rotation_deg: float = 5.0
    dictionary: str | None = None
    detector_parameters: Mapping[str, float | int] = field(default_factory=dict)
    tracking: TrackingParams = TrackingParams()
    depth: MarkerDepthParams = MarkerDepthParams()
    correction: DepthCorrection = DepthCorrection()

    def __post_init__(self):
        if self.method not in METHODS:
            raise ValueError(f"method must be one of {METHODS}, got {self.method!r}")
        if not isinstance(self.min_depth_markers, int) or self.min_depth_markers < 1:
            raise ValueError(f"min_depth_markers must be a positive integer, got {self.min_depth_markers!r}")
        for name in ("marker_gate_m", "marker_gate_factor", "max_residual_rms_m", "max_reprojection_rms_px",
                     "pixel_sigma_px", "depth_sigma_floor_m", "min_z_m", "pnp_ambiguity_ratio",
                     "max_prediction_age_s", "jump_translation_m", "jump_rotation_deg"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be positive, got {value!r}")
        if not (np.isfinite(self.smoothing_time_constant_s) and self.smoothing_time_constant_s >= 0):
            raise ValueError(f"smoothing_time_constant_s must be >= 0, got {self.smoothing_time_constant_s!r}")


@dataclass(frozen=True)
class LocalizationResult:
    """A pose that passed every gate.

    Attributes
    ----------
    T_world_camera : (4, 4) float64
        Maps camera-frame points into the world (smoothed if smoothing is on).
    t_pupil_s : float
        Time of the frame.
    method : {"horn", "pnp", "fused"}
    residual_rms_m : float
        RMS distance between the used markers' depth corners and the map mapped into the camera (NaN for PnP).
    reprojection_rms_px : float
        RMS reprojection error of the used markers' corners, undistorted pixels.
    markers_used : tuple of int
    markers_rejected : tuple of (int, str)
        Detected markers left out, with the reason.
    detections : MarkerDetections
        Everything detected in the frame (map or not), for the stages that select markers.
    corners_camera_m : (N, 4, 3) float64
        Depth corners of the detections, camera frame, row for row with ``detections``; NaN where depth failed,
        for duplicated ids, for markers outside the map without ``other_marker_size_m``, and, with
        ``method="pnp"``, for map markers (their depth is not measured).
    smoothed : bool
    """

    T_world_camera: np.ndarray
    t_pupil_s: float
    method: str
    residual_rms_m: float
    reprojection_rms_px: float
    markers_used: tuple[int, ...]
    markers_rejected: tuple[tuple[int, str], ...]
    detections: MarkerDetections
    corners_camera_m: np.ndarray
    smoothed: bool = False

    def __bool__(self) -> bool:
        return True

    @property
    def rejected(self) -> dict[int, str]:
        return dict(self.markers_rejected)


@dataclass(frozen=True)
class NoEstimate:
    """No pose for this frame; ``reason`` says why. Detections, if any, are still reported."""

    reason: str
    t_pupil_s: float = float("nan")
    markers_rejected: tuple[tuple[int, str], ...] = ()
    detections: MarkerDetections = field(default_factory=MarkerDetections.empty)

    def __bool__(self) -> bool:
        return False

    @property
    def rejected(self) -> dict[int, str]:
        return dict(self.markers_rejected)


# --- the localizer ----------------------------------------------------------------------------------


@dataclass
class _Pose:
    T_world_camera: np.ndarray
    t_pupil_s: float


class HeadsetLocalizer:
    """Streaming ``T_world_camera`` estimator: feed it frames in time order.

    Parameters
    ----------
    marker_map : MarkerMap or Workspace
        The static markers (a workspace is converted with :meth:`MarkerMap.from_workspace`).
    intrinsics : CameraIntrinsics
        Of the colour image; depth must be aligned to it (same size).
    params : LocalizerParams
    """

    def __init__(self, marker_map, intrinsics: CameraIntrinsics, params: LocalizerParams = LocalizerParams()):
        if not isinstance(marker_map, MarkerMap):
            if not hasattr(marker_map, "static_corners_world"):
                raise ValueError(f"marker_map must be a MarkerMap or a Workspace, got {type(marker_map).__name__}")
            marker_map = MarkerMap.from_workspace(marker_map)
        if not isinstance(intrinsics, CameraIntrinsics):
            raise ValueError(f"intrinsics must be CameraIntrinsics, got {type(intrinsics).__name__}")
        self.marker_map = marker_map
        self.intrinsics = intrinsics
        self.params = params
        self.detector = TrackingMarkerDetector(
            intrinsics,
            dictionary=params.dictionary or marker_map.dictionary,
            detector_parameters=params.detector_parameters,
            params=params.tracking,
        )
        self._raw: list[_Pose] = []  # the last two raw poses, oldest first
        self._smoothed: _Pose | None = None
        self._noise: _Noise | None = None  # the fused refinement's current estimate of image and depth noise

    def reset(self) -> None:
        """Forget the past: the next frame is searched in full and nothing is smoothed."""
        self.detector.reset()
        self._raw = []
        self._smoothed = None
        self._noise = None

    # --- the frame -----------------------------------------------------------------------------------

    def update(self, bgr, depth_m, t_pupil_s) -> LocalizationResult | NoEstimate:
        """Localise the camera in one frame.

        Parameters
        ----------
        bgr : (H, W, 3) uint8
            Distorted colour image (gray (H, W) works too), of the intrinsics' size.
        depth_m : (H, W) float32/float64 or None
            Depth in metres aligned to the colour image, 0 or NaN = none. None: PnP only.
        t_pupil_s : float
            Frame time, Pupil clock.
        """
        problem = self._check_frame(bgr, depth_m, t_pupil_s)
        if problem:
            return NoEstimate(problem, t_pupil_s=_as_time(t_pupil_s))
        t = float(t_pupil_s)
        predicted = self._predicted_pose(t)
        detections = self.detector.detect(bgr, *self._expected_markers(predicted))
        try:
            estimate = self._estimate(detections, depth_m, t, predicted)
        except (cv2.error, np.linalg.LinAlgError) as exc:
            estimate = NoEstimate(f"solver failed: {exc}", t_pupil_s=t, detections=detections)
        if not estimate:
            return estimate
        self._remember(estimate)
        return self._smooth(estimate)

    def _check_frame(self, bgr, depth_m, t_pupil_s) -> str:
        if not _is_finite_number(t_pupil_s):
            return f"frame time {t_pupil_s!r} is not a finite number"
        if self._raw and float(t_pupil_s) < self._raw[-1].t_pupil_s:
            return f"frame time {float(t_pupil_s):.6f} s is before the previous frame's {self._raw[-1].t_pupil_s:.6f} s"
        width, height = self.intrinsics.size
        if not isinstance(bgr, np.ndarray):
            return f"colour image must be a numpy array, got {type(bgr).__name__}"
        if bgr.dtype != np.uint8:
            return f"colour image must be uint8, got {bgr.dtype}"
        if bgr.ndim not in (2, 3) or (bgr.ndim == 3 and bgr.shape[2] not in (1, 3, 4)):
            return f"colour image must be (H, W) or (H, W, 3), got shape {bgr.shape}"
        if bgr.shape[:2] != (height, width):
            return f"colour image is {bgr.shape[1]}x{bgr.shape[0]}, the intrinsics are for {width}x{height}"
        if depth_m is None:
            return ""
        if not isinstance(depth_m, np.ndarray):
            return f"depth must be a numpy array or None, got {type(depth_m).__name__}"
        if depth_m.dtype not in (np.float32, np.float64):
            return f"depth must be float metres, got {depth_m.dtype} (apply the depth scale first)"
        if depth_m.ndim != 2 or depth_m.shape != (height, width):
            return (f"depth has shape {depth_m.shape}, the colour image {height}x{width}: "
                    "depth must be aligned to the colour image")
        return ""

    def _estimate(self, detections: MarkerDetections, depth_m, t: float,
                  predicted: np.ndarray | None) -> LocalizationResult | NoEstimate:
        rejected: list[tuple[int, str]] = []
        index = np.array([-1 if (k := self.marker_map.index_of(i)) is None else k for i in detections.ids],
                         dtype=np.int64)
        ids, counts = np.unique(detections.ids, return_counts=True)
        duplicated = set(ids[counts > 1].tolist())
        usable = np.zeros(len(detections), bool)
        for row, (marker_id, k) in enumerate(zip(detections.ids.tolist(), index)):
            if marker_id in duplicated:
                rejected.append((marker_id, "id seen more than once in the frame"))
            elif k < 0:
                rejected.append((marker_id, "not in the marker map"))
            else:
                usable[row] = True
        corners_camera = np.full((len(detections), 4, 3), np.nan)
        if not np.any(usable):
            reason = ("no markers detected" if len(detections) == 0
                      else f"no usable map markers among {len(detections)} detected")
            return NoEstimate(reason, t, tuple(rejected), detections)
        rows = np.flatnonzero(usable)
        world = self.marker_map.corners_world_m[index[rows]]
        pixels = detections.undistorted_px[rows]
        marker_ids = detections.ids[rows]

        depth3d = None
        if depth_m is not None:
            sizes = np.full(len(detections), np.nan if self.marker_map.other_marker_size_m is None
                            else self.marker_map.other_marker_size_m)
            sizes[index >= 0] = self.marker_map.sizes_m[index[index >= 0]]
            if self.params.method == "pnp":
                sizes[index >= 0] = np.nan  # the pose does not use depth: measure only markers outside the map
            unique = np.array([i not in duplicated for i in detections.ids.tolist()], dtype=bool)
            measured = np.flatnonzero(np.isfinite(sizes) & unique)
            all_depth = marker_corners_3d(depth_m, detections.corners_px[measured], self.intrinsics, sizes[measured],
                                          correction=self.params.correction, params=self.params.depth,
                                          undistorted_px=detections.undistorted_px[measured],
                                          expected_normals_camera=self._expected_normals(index[measured], predicted))
            corners_camera[measured] = all_depth.corners_camera_m
            if self.params.method != "pnp":
                depth3d = _rows_of(all_depth, np.searchsorted(measured, rows))
        solve = _Solve(self, world, pixels, marker_ids, depth3d, t)
        estimate = solve.run()
        self._noise = solve.noise
        if not estimate:
            if depth3d is not None:
                explained = {marker_id for marker_id, _ in solve.rejected}
                solve.rejected += [(int(i), r) for i, r in zip(marker_ids, depth3d.reasons) if r and i not in explained]
            return NoEstimate(estimate.reason, t, tuple(rejected + solve.rejected), detections)
        used = estimate.used
        explained = {marker_id for marker_id, _ in solve.rejected}
        for k in np.flatnonzero(~used):
            if int(marker_ids[k]) not in explained:
                reason = depth3d.reasons[k] if depth3d is not None and depth3d.reasons[k] else "not used"
                solve.rejected.append((int(marker_ids[k]), reason))
        return LocalizationResult(
            T_world_camera=estimate.T_world_camera,
            t_pupil_s=t,
            method=estimate.method,
            residual_rms_m=estimate.residual_rms_m,
            reprojection_rms_px=estimate.reprojection_rms_px,
            markers_used=tuple(int(i) for i in marker_ids[used]),
            markers_rejected=tuple(rejected + solve.rejected),
            detections=detections,
            corners_camera_m=corners_camera,
        )

    # --- prediction, memory, smoothing ---------------------------------------------------------------

    def _recent_pose(self, t: float) -> np.ndarray | None:
        if not self._raw or t - self._raw[-1].t_pupil_s > self.params.max_prediction_age_s:
            return None
        return self._raw[-1].T_world_camera

    def _predicted_pose(self, t: float) -> np.ndarray | None:
        """The last pose, moved on at the velocity of the last two (constant-velocity head motion)."""
        last = self._recent_pose(t)
        if last is None or len(self._raw) < 2:
            return last
        previous, latest = self._raw
        dt_previous = latest.t_pupil_s - previous.t_pupil_s
        if not 0 < dt_previous <= self.params.max_prediction_age_s:
            return last
        # The camera's motion over the last frame, in its own frame, scaled to this frame's interval.
        R_previous, R_latest = previous.T_world_camera[:3, :3], latest.T_world_camera[:3, :3]
        fraction = (t - latest.t_pupil_s) / dt_previous
        rotvec = cv2.Rodrigues(R_previous.T @ R_latest)[0] * fraction
        shift = R_previous.T @ (latest.T_world_camera[:3, 3] - previous.T_world_camera[:3, 3]) * fraction
        predicted = latest.T_world_camera.copy()
        predicted[:3, :3] = R_latest @ cv2.Rodrigues(rotvec)[0]
        predicted[:3, 3] += R_latest @ shift
        return predicted

    def _expected_markers(self, T_world_camera: np.ndarray | None) -> tuple[np.ndarray | None, np.ndarray | None]:
        """Map markers a (predicted) pose puts in view: ids (M,) and distorted corner pixels (M, 4, 2)."""
        if T_world_camera is None:
            return None, None
        corners = _to_camera(T_world_camera, self.marker_map.corners_world_m)
        # Markers seen from behind, or behind the camera, cannot be detected: do not look for them.
        normal = self.marker_map.normals_world @ T_world_camera[:3, :3]  # out of the face, camera frame
        facing = np.einsum("nd,nd->n", normal, corners.mean(axis=1)) < 0
        in_front = np.all(corners[..., 2] > self.params.min_z_m, axis=1)
        keep = facing & in_front
        if not np.any(keep):
            return np.zeros(0, np.int64), np.zeros((0, 4, 2))
        pixels = self.intrinsics.project(corners[keep].reshape(-1, 3)).reshape(-1, 4, 2)
        size = np.array(self.intrinsics.size, dtype=np.float64)
        on_image = np.all((pixels >= 0) & (pixels <= size - 1), axis=(1, 2))
        return self.marker_map.ids[keep][on_image], pixels[on_image]

    def _expected_normals(self, index: np.ndarray, T_world_camera: np.ndarray | None) -> np.ndarray | None:
        """Camera-frame normals (N, 3) of map markers (``index`` into the map, -1 = not in it: NaN) at a
        (predicted) pose, or None without one."""
        if T_world_camera is None:
            return None
        normals = np.full((len(index), 3), np.nan)
        known = index >= 0
        normals[known] = self.marker_map.normals_world[index[known]] @ T_world_camera[:3, :3]
        return normals

    def _remember(self, estimate: LocalizationResult) -> None:
        self._raw = (self._raw + [_Pose(estimate.T_world_camera, estimate.t_pupil_s)])[-2:]

    def _smooth(self, estimate: LocalizationResult) -> LocalizationResult:
        tau = self.params.smoothing_time_constant_s
        if tau == 0:
            return estimate
        raw = estimate.T_world_camera
        previous = self._smoothed
        if previous is None or not self._continues(previous, raw, estimate.t_pupil_s):
            self._smoothed = _Pose(raw, estimate.t_pupil_s)
            return estimate
        alpha = 1.0 - np.exp(-(estimate.t_pupil_s - previous.t_pupil_s) / tau)
        R_prev, R_raw = previous.T_world_camera[:3, :3], raw[:3, :3]
        T = np.eye(4)
        T[:3, :3] = R_prev @ matrix_from_rotvec(alpha * rotvec_from_matrix(R_prev.T @ R_raw))
        T[:3, 3] = previous.T_world_camera[:3, 3] + alpha * (raw[:3, 3] - previous.T_world_camera[:3, 3])
        self._smoothed = _Pose(T, estimate.t_pupil_s)
        return replace(estimate, T_world_camera=T, smoothed=True)

    def _continues(self, previous: _Pose, raw: np.ndarray, t: float) -> bool:
        if t - previous.t_pupil_s > self.params.max_prediction_age_s:
            return False
        moved = np.linalg.norm(raw[:3, 3] - previous.T_world_camera[:3, 3])
        turned = np.degrees(rotation_angle_between(previous.T_world_camera[:3, :3], raw[:3, :3]))
        return moved <= self.params.jump_translation_m and turned <= self.params.jump_rotation_deg


# --- one frame's solve ------------------------------------------------------------------------------


@dataclass(frozen=True)
class _Estimate:
    T_world_camera: np.ndarray
    method: str
    used: np.ndarray  # (M,) bool over the usable markers
    residual_rms_m: float
    reprojection_rms_px: float

    def __bool__(self) -> bool:
        return True


@dataclass(frozen=True)
class _Failure:
    reason: str

    def __bool__(self) -> bool:
        return False


class _Solve:
    """Solve one frame's pose from the usable map markers (M of them)."""

    def __init__(self, localizer: HeadsetLocalizer, world, pixels, ids, depth3d: MarkerCorners3D | None, t: float):
        self.params = localizer.params
        self.K = localizer.intrinsics.K
        self.prior = localizer._recent_pose(t)
        self.world = world  # (M, 4, 3)
        self.pixels = pixels  # (M, 4, 2) undistorted
        self.ids = ids
        self.depth3d = depth3d
        self.noise: _Noise | None = localizer._noise
        self.rejected: list[tuple[int, str]] = []

    def reject(self, k: int, reason: str) -> None:
        self.rejected.append((int(self.ids[k]), reason))

    def run(self) -> _Estimate | _Failure:
        p = self.params
        with_depth = np.zeros(len(self.ids), bool) if self.depth3d is None else self.depth3d.valid.copy()
        # One marker's depth gives Horn a poor rotation, but the image fixes that in the fused refinement, and
        # depth resolves the single marker's two-fold ambiguity PnP cannot.
        needed = 1 if p.method == "fused" else p.min_depth_markers
        if p.method != "pnp" and with_depth.sum() >= needed:
            # The fused estimate is gated after the refinement: Horn's own gate would only cost time.
            horn = self.horn(with_depth, gated=p.method == "horn")
            if horn:
                return self.fused(horn, with_depth) if p.method == "fused" else horn
            if p.method == "horn":
                return horn
        return self.pnp()

    # --- Horn with outlier rejection over markers ----------------------------------------------------

    def horn(self, with_depth: np.ndarray, *, gated: bool = True) -> _Estimate | _Failure:
        """Horn over the corners of the markers with depth; ``gated=False`` skips the final reprojection gate
        (a start for the fused refinement, which is gated itself)."""
        p = self.params
        active = with_depth.copy()
        camera = self.depth3d.corners_camera_m
        sigma = np.maximum(np.nan_to_num(self.depth3d.corner_depth_sigma_m, nan=1.0), p.depth_sigma_floor_m)
        weights = 1.0 / sigma**2

        def fit(mask):
            return horn_absolute_orientation(self.world[mask].reshape(-1, 3), camera[mask].reshape(-1, 3),
                                             weights=weights[mask].reshape(-1))

        own_gate = 3.0 * np.sqrt(np.mean(sigma**2, axis=1))
        while True:
            result = fit(active)
            if not result:
                return _Failure(f"Horn: {result.reason}")
            marker_rms = self._marker_rms(result.T_a_b, camera)
            if active.sum() <= 2:
                break
            candidates = np.flatnonzero(active)
            worst = candidates[np.argmax(marker_rms[candidates])]
            gate = max(p.marker_gate_m, own_gate[worst])
            # Leaving one of M markers out grows its residual by about 1 / (1 - 1/M) (its leverage), at most 2×
            # for the few markers that still allow the test: below that, nobody is an outlier.
            if marker_rms[worst] < gate * max(0.5, 1.0 - 1.5 / active.sum()):
                break
            without = active.copy()
            without[worst] = False
            loo = fit(without)
            if not loo:
                break
            loo_rms = self._marker_rms(loo.T_a_b, camera)
            typical = float(np.median(loo_rms[without]))
            if loo_rms[worst] > max(gate, p.marker_gate_factor * typical):
                self.reject(worst, f"outlier: corners {loo_rms[worst] * 1000:.0f} mm RMS off the other markers' pose")
                active = without
                continue
            break
        if active.sum() == 2 and marker_rms[active].max() > p.marker_gate_m:
            for k in np.flatnonzero(active):
                self.reject(k, "two markers with depth disagree")
            return _Failure(f"the {active.sum()} markers with depth disagree by "
                            f"{marker_rms[active].max() * 1000:.0f} mm RMS")
        T_world_camera = result.T_a_b
        rms = float(np.sqrt(np.mean(marker_rms[active] ** 2)))
        if rms > p.max_residual_rms_m:
            return _Failure(f"Horn residual {rms * 1000:.1f} mm RMS exceeds {p.max_residual_rms_m * 1000:.0f} mm")
        if not gated:
            return _Estimate(T_world_camera, "horn", active, rms, float("nan"))
        return self._gate(T_world_camera, "horn", active, residual_rms_m=rms)

    def _marker_rms(self, T_world_camera: np.ndarray, camera: np.ndarray) -> np.ndarray:
        predicted = _to_camera(T_world_camera, self.world)
        return np.sqrt(np.mean(np.sum((predicted - camera) ** 2, axis=2), axis=1))

    # --- PnP -----------------------------------------------------------------------------------------

    def pnp(self) -> _Estimate | _Failure:
        p = self.params
        active = np.ones(len(self.ids), bool)
        if len(self.ids) == 1:
            return self._pnp_single()
        while True:
            T_camera_world = self._pnp_many(active)
            if T_camera_world is None:
                return _Failure("PnP found no solution")
            errors = self._marker_reprojection(T_camera_world)
            candidates = np.flatnonzero(active)
            worst = candidates[np.argmax(errors[candidates])]
            if errors[worst] <= p.max_reprojection_rms_px or active.sum() <= 2:
                break
            self.reject(worst, f"outlier: reprojects {errors[worst]:.1f} px RMS off the other markers' pose")
            active[worst] = False
        return self._gate(_inverse(T_camera_world), "pnp", active)

    def _pnp_many(self, active: np.ndarray) -> np.ndarray | None:
        object_points = self.world[active].reshape(-1, 1, 3)
        image_points = self.pixels[active].reshape(-1, 1, 2)
        ok, rvec, tvec = cv2.solvePnP(object_points, image_points, self.K, None, flags=cv2.SOLVEPNP_SQPNP)
        if not ok:
            return None
        rvec, tvec = cv2.solvePnPRefineLM(object_points, image_points, self.K, None, rvec, tvec)
        return _transform_from_rvec(rvec, tvec)

    def _pnp_single(self) -> _Estimate | _Failure:
        object_points = self.world[0].reshape(-1, 1, 3)
        image_points = self.pixels[0].reshape(-1, 1, 2)
        count, rvecs, tvecs, errors = cv2.solvePnPGeneric(object_points, image_points, self.K, None,
                                                          flags=cv2.SOLVEPNP_IPPE)
        if count == 0:
            return _Failure("PnP (IPPE) found no solution for the single marker")
        candidates = [_inverse(_transform_from_rvec(r, t)) for r, t in zip(rvecs, tvecs)]
        errors = np.asarray(errors, dtype=np.float64).reshape(-1)
        choice = 0
        if count > 1 and errors[1] < self.params.pnp_ambiguity_ratio * max(errors[0], 1e-3):
            if self.prior is None:
                return _Failure("one marker only, and its two pose solutions fit the image alike (ambiguous)")
            distance = [rotation_angle_between(self.prior[:3, :3], T[:3, :3]) for T in candidates]
            choice = int(np.argmin(distance))
        return self._gate(candidates[choice], "pnp", np.ones(1, bool))

    def _marker_reprojection(self, T_camera_world: np.ndarray) -> np.ndarray:
        camera = _to_camera_from(T_camera_world, self.world)
        with np.errstate(divide="ignore", invalid="ignore"):
            projected = camera[..., :2] / camera[..., 2:3] * (self.K[0, 0], self.K[1, 1]) + self.K[:2, 2]
        error = np.sqrt(np.mean(np.sum((projected - self.pixels) ** 2, axis=2), axis=1))
        return np.where(np.isfinite(error), error, np.inf)

    # --- joint refinement ----------------------------------------------------------------------------

    def fused(self, horn: _Estimate, with_depth: np.ndarray) -> _Estimate | _Failure:
        """Refine Horn's pose on reprojection of every marker plus depth of the markers Horn used."""
        p = self.params
        depth_markers = horn.used
        T_camera_world = _inverse(horn.T_world_camera)
        image_markers = depth_markers.copy()
        if not np.all(with_depth):
            # Markers without depth join if the depth pose already puts them where they are seen.
            errors = self._marker_reprojection(T_camera_world)
            image_markers |= ~with_depth & (errors <= p.max_reprojection_rms_px)
            for k in np.flatnonzero(~with_depth & ~image_markers):
                self.reject(k, f"{self.depth3d.reasons[k]}; reprojects {errors[k]:.1f} px off the depth markers' "
                               "pose")
        z_observed = self.depth3d.corners_camera_m[..., 2]
        sigma_z = np.maximum(np.nan_to_num(self.depth3d.corner_depth_sigma_m, nan=1.0), p.depth_sigma_floor_m)
        # The balance of image and depth noise changes slowly: start from the last frame's, refine it once.
        carried = self.noise is not None
        noise = replace(self.noise or _Noise(p.pixel_sigma_px, 1.0), depth_sigma_m=sigma_z)
        try:
            refined = _refine(T_camera_world, self.world, self.pixels, z_observed, image_markers, depth_markers,
                              self.K, noise, rounds=1 if carried else 3)
        except np.linalg.LinAlgError:
            refined = None
        if refined is None:
            return horn
        T, noise = refined
        estimate = self._gate(_inverse(T), "fused", image_markers,
                              residual_rms_m=self._depth_rms(T, depth_markers))
        if not estimate:
            return horn
        self.noise = replace(noise, depth_sigma_m=None)
        return estimate

    def _depth_rms(self, T_camera_world: np.ndarray, markers: np.ndarray) -> float:
        camera = _to_camera_from(T_camera_world, self.world[markers])
        residual = camera - self.depth3d.corners_camera_m[markers]
        return float(np.sqrt(np.mean(np.sum(residual**2, axis=2))))

    # --- gates ---------------------------------------------------------------------------------------

    def _gate(self, T_world_camera: np.ndarray, method: str, used: np.ndarray, *,
              residual_rms_m: float = float("nan")) -> _Estimate | _Failure:
        p = self.params
        if not np.all(np.isfinite(T_world_camera)):
            return _Failure(f"{method}: non-finite pose")
        T_camera_world = _inverse(T_world_camera)
        camera = _to_camera_from(T_camera_world, self.world[used])
        if np.any(camera[..., 2] < p.min_z_m):
            return _Failure(f"{method}: pose puts markers behind the camera")
        errors = self._marker_reprojection(T_camera_world)[used]
        reprojection = float(np.sqrt(np.mean(errors**2)))
        if not reprojection <= p.max_reprojection_rms_px:
            return _Failure(f"{method}: reprojection error {reprojection:.1f} px RMS exceeds "
                            f"{p.max_reprojection_rms_px:.1f} px")
        return _Estimate(T_world_camera, method, used, residual_rms_m, reprojection)


def _refine(T_camera_world, world, pixels, z_observed, image_markers, depth_markers, K, noise: "_Noise", *,
            rounds: int, iterations: int = 2):
    """Weighted Gauss–Newton on ``T_camera_world``: reprojection residuals / σ_px plus depth residuals / σ_z.

    The update perturbs camera-frame points, ``X ← X + δθ × X + δt``, with the analytic Jacobian of the pinhole
    projection. ``noise`` gives σ_px and the factor on each corner's depth σ; after each round both are rescaled
    by their group's normalised residuals (variance component estimation), so whichever of image and depth is the
    more precise in these frames carries the more weight. Returns the pose and the updated noise, or None.
    """
    X_world = world[image_markers].reshape(-1, 3)
    uv = pixels[image_markers].reshape(-1, 2)
    depth_rows = np.repeat(depth_markers[image_markers], 4)
    z_obs = z_observed[image_markers].reshape(-1)[depth_rows]
    sigma_fit = noise.depth_sigma_m[image_markers].reshape(-1)[depth_rows]
    sigma_px, depth_factor = noise.pixel_sigma_px, noise.depth_factor
    n_px, n_z = 2 * len(uv), int(depth_rows.sum())
    # Degrees of freedom shared out in proportion: each group loses its share of the 6 pose parameters.
    dof = max(n_px + n_z - 6, 1) / (n_px + n_z)
    T = T_camera_world
    for _ in range(rounds):
        T = _gauss_newton(T, X_world, uv, depth_rows, z_obs, K, sigma_px, sigma_fit * depth_factor, iterations)
        if T is None:
            return None
        camera = X_world @ T[:3, :3].T + T[:3, 3]
        projected = camera[:, :2] / camera[:, 2:3] * (K[0, 0], K[1, 1]) + K[:2, 2]
        v_px = np.sum(((projected - uv) / sigma_px) ** 2) / (n_px * dof)
        sigma_px *= float(np.sqrt(np.clip(v_px, 1e-4, 1e4)))
        if n_z:
            v_z = np.sum(((camera[depth_rows, 2] - z_obs) / (sigma_fit * depth_factor)) ** 2) / (n_z * dof)
            depth_factor *= float(np.sqrt(np.clip(v_z, 1e-4, 1e4)))
    return T, replace(noise, pixel_sigma_px=sigma_px, depth_factor=depth_factor)


@dataclass(frozen=True)
class _Noise:
    """Noise the fused refinement weighs with: σ of a corner pixel, and a factor on each corner's depth σ."""

    pixel_sigma_px: float
    depth_factor: float
    depth_sigma_m: np.ndarray | None = None  # (M, 4) this frame's plane-fit σ


def _gauss_newton(T_camera_world, X_world, uv, depth_rows, z_obs, K, sigma_px, sigma_z, iterations):
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    R, t = T_camera_world[:3, :3].copy(), T_camera_world[:3, 3].copy()
    zeros = np.zeros(len(X_world))
    ones = np.ones(int(depth_rows.sum()))
    for _ in range(iterations):
        X = X_world @ R.T + t
        x, y, z = X.T
        if np.any(z <= 0):
            return None
        a, b = x / z, y / z
        # Jacobians of u, v and z for the perturbation X ← X + δθ × X + δt, columns (δθ, δt).
        J_u = np.column_stack([-fx * a * b, fx * (1 + a * a), -fx * b, fx / z, zeros, -fx * a / z])
        J_v = np.column_stack([-fy * (1 + b * b), fy * a * b, fy * a, zeros, fy / z, -fy * b / z])
        J_z = np.column_stack([y[depth_rows], -x[depth_rows], zeros[depth_rows], zeros[depth_rows],
                               zeros[depth_rows], ones])
        J = np.concatenate([J_u / sigma_px, J_v / sigma_px, J_z / sigma_z[:, None]])
        r = np.concatenate([(fx * a + cx - uv[:, 0]) / sigma_px, (fy * b + cy - uv[:, 1]) / sigma_px,
                            (z[depth_rows] - z_obs) / sigma_z])
        H = J.T @ J
        if not np.all(np.isfinite(H)):
            return None
        delta = -np.linalg.solve(H, J.T @ r)  # a singular H (degenerate geometry) raises LinAlgError
        dR = cv2.Rodrigues(delta[:3])[0]
        R, t = dR @ R, dR @ t + delta[3:]
        if np.abs(delta[:3]).max() < 1e-8 and np.abs(delta[3:]).max() < 1e-7:
            break
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T if np.all(np.isfinite(T)) else None


# --- helpers ----------------------------------------------------------------------------------------


def _inverse(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid transform built here (no validation: ``shared.geometry.invert_transform`` checks its
    input, which costs more than the inversion)."""
    out = np.eye(4)
    out[:3, :3] = T[:3, :3].T
    out[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return out


def _rows_of(corners: MarkerCorners3D, rows: np.ndarray) -> MarkerCorners3D:
    return MarkerCorners3D(corners.corners_camera_m[rows], corners.valid[rows],
                           tuple(corners.reasons[i] for i in rows), corners.corner_depth_sigma_m[rows],
                           corners.plane_rms_m[rows], corners.normals_camera[rows], corners.samples[rows])


def _to_camera(T_world_camera: np.ndarray, points_world: np.ndarray) -> np.ndarray:
    """World points (..., 3) in the camera frame, given ``T_world_camera``."""
    R, t = T_world_camera[:3, :3], T_world_camera[:3, 3]
    return (points_world - t) @ R


def _to_camera_from(T_camera_world: np.ndarray, points_world: np.ndarray) -> np.ndarray:
    return points_world @ T_camera_world[:3, :3].T + T_camera_world[:3, 3]


def _transform_from_rvec(rvec, tvec) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(np.asarray(rvec, dtype=np.float64).reshape(3))[0]
    T[:3, 3] = np.asarray(tvec, dtype=np.float64).reshape(3)
    return T


def _is_finite_number(value) -> bool:
    return isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, bool) \
        and bool(np.isfinite(value))


def _as_time(value) -> float:
    return float(value) if _is_finite_number(value) else float("nan")


