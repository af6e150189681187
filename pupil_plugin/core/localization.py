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
import math
from dataclasses import dataclass, field, replace
from typing import Mapping

import cv2
import numpy as np

from pupil_plugin.core.camera import CameraIntrinsics
from pupil_plugin.core.depth_correction import DepthCorrection
from pupil_plugin.core.horn import horn_fit, rigid_transform_pair
from pupil_plugin.core.marker_depth import MarkerCorners3D, MarkerDepthParams, checked_marker_corners_3d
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

# The depth step of every frame, under the name the localisation benchmark's stage timer patches: the localizer
# checks the frame itself, so the depth stage need not check it again.
marker_corners_3d = checked_marker_corners_3d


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
        Largest accepted RMS of the 3D corner residuals of the markers used (Horn and fused).
    min_horn_spread_m : float
        ``horn``: the corners with depth must spread at least this far (RMS) across their main line. Depth of markers
        in a row leaves the rotation about the row open (measured: 2 markers side by side, 15 cm and 4° off with good
        residuals); such a frame goes to PnP.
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
    min_horn_spread_m: float = 0.05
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
        for name in ("marker_gate_m", "marker_gate_factor", "max_residual_rms_m", "min_horn_spread_m",
                     "max_reprojection_rms_px",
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
    T_camera_world: np.ndarray | None = None  # the inverse, where the estimator had it

    def camera_world(self) -> np.ndarray:
        """``T_camera_world``, inverted once if the estimator did not have it."""
        if self.T_camera_world is None:
            self.T_camera_world = _inverse(self.T_world_camera)
        return self.T_camera_world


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
        self._T_camera_world: np.ndarray | None = None  # the inverse of the last estimate's raw pose, if known
        # What depends only on the map, the camera and the parameters, once: the per-frame work is on a few
        # dozen points, where each numpy call costs more than its arithmetic.
        self._camera = _Pinhole(intrinsics)
        self._size = intrinsics.size
        corners = marker_map.corners_world_m
        self._corners_world_h = np.concatenate((corners, np.ones((*corners.shape[:2], 1))), axis=2)
        normals_h = np.concatenate((marker_map.normals_world, np.zeros((len(corners), 1))), axis=1)
        self._corners_normals_world = np.concatenate((self._corners_world_h.reshape(-1, 4), normals_h)).T.copy()
        self._corner_columns = np.arange(4 * len(corners)).reshape(-1, 4)  # each marker's columns there
        # The ids and corner columns of the markers in view, by the markers in view: the set changes rarely.
        self._in_view: dict[tuple[int, ...], tuple[np.ndarray, np.ndarray]] = {}
        # Map rows (N,), homogeneous world corners (N, 4, 4) and sizes (N,) of detections that are distinct map
        # markers, by their ids in detection order (read-only: every frame with those ids shares them).
        self._map_rows: dict[tuple[int, ...], tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
        # Each map marker's normal n (out of its face) and n · c for its centre c, world frame: facing tests in
        # Python floats, cheaper than numpy calls for a few dozen markers.
        offsets = np.einsum("nd,nd->n", marker_map.normals_world, corners.mean(axis=1))
        self._facing = [(*n, o) for n, o in zip(marker_map.normals_world.tolist(), offsets.tolist())]
        self._image_max_px = (intrinsics.width - 1.0, intrinsics.height - 1.0)
        # Map index of each id from 0 to the largest in the map (-1: not in it); other ids go by the dict.
        self._index_of_id = np.full(max(int(marker_map.ids.max(initial=-1)) + 1, 0), -1, np.int64)
        self._index_of_id[marker_map.ids[marker_map.ids >= 0]] = np.flatnonzero(marker_map.ids >= 0)
        self._view_min_z_m = max(params.min_z_m, 1e-9)  # CameraIntrinsics.project gives NaN for z <= 1e-9
        other = marker_map.other_marker_size_m
        self._other_size_m = float("nan") if other is None else float(other)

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
        expected_ids, expected_px, normals_camera = self._expected_markers(self._predicted_pose(t))
        detections = self.detector.detect(bgr, expected_ids, expected_px)
        try:
            estimate = self._estimate(detections, depth_m, t, normals_camera)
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
        width, height = self._size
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
                  normals_camera: np.ndarray | None) -> LocalizationResult | NoEstimate:
        """The pose from one frame's detections; ``normals_camera`` (N, 3): the map markers' normals at the
        predicted pose, or None without one."""
        n = len(detections)
        if n == 0:
            return NoEstimate("no markers detected", t, (), detections)
        ids = detections.ids
        id_list = ids.tolist()
        rejected: list[tuple[int, str]] = []
        rows = None  # None: every detection is a distinct map marker (the usual frame)
        # The usual frame finds the ids of the last frames again, in the same order: their map rows, corners and
        # sizes are those of then.
        known = self._map_rows.get(tuple(id_list))
        if known is not None:
            index, world_h, marker_sizes = known
            duplicated, index_list = (), None
        elif 0 <= min(id_list) and max(id_list) < len(self._index_of_id):
            index = self._index_of_id[ids]
            index_list = index.tolist()
        else:
            find = self.marker_map._index.get
            index_list = [find(i, -1) for i in id_list]
            index = np.array(index_list, dtype=np.int64)
        if known is None:
            duplicated = _duplicates(id_list) if len(set(id_list)) < n else ()
        if known is None and (duplicated or -1 in index_list):
            for marker_id, k in zip(id_list, index_list):
                if marker_id in duplicated:
                    rejected.append((marker_id, "id seen more than once in the frame"))
                elif k < 0:
                    rejected.append((marker_id, "not in the marker map"))
            rows = np.flatnonzero((index >= 0) & ~np.isin(ids, list(duplicated)))
            if len(rows) == 0:
                return NoEstimate(f"no usable map markers among {n} detected", t, tuple(rejected), detections)
        if rows is None:
            pixels, marker_ids = detections.undistorted_px, ids
            if known is None:
                world_h, marker_sizes = self._corners_world_h.take(index, axis=0), self.marker_map.sizes_m.take(index)
                if len(self._map_rows) >= 64:
                    self._map_rows.clear()
                for array in (index, world_h, marker_sizes):
                    array.setflags(write=False)
                self._map_rows[tuple(id_list)] = (index, world_h, marker_sizes)
        else:
            pixels, marker_ids = detections.undistorted_px[rows], ids[rows]
            world_h = self._corners_world_h.take(index[rows], axis=0)

        depth = None
        if depth_m is None:
            corners_camera = np.full((n, 4, 3), np.nan)
        else:
            pnp = self.params.method == "pnp"
            if rows is None and not pnp:  # every detection a distinct map marker: all are measured
                measured = None
                sizes = marker_sizes
                corners_px, undistorted_px = detections.corners_px, detections.undistorted_px
                expected_normals = None if normals_camera is None else normals_camera.take(index, axis=0)
            else:
                in_map = index >= 0
                sizes = np.full(n, self._other_size_m)
                # With PnP the pose does not use depth: measure only markers outside the map.
                sizes[in_map] = np.nan if pnp else self.marker_map.sizes_m[index[in_map]]
                keep = np.isfinite(sizes)
                if duplicated:
                    keep &= ~np.isin(ids, list(duplicated))
                measured = np.flatnonzero(keep)
                sizes, corners_px = sizes[measured], detections.corners_px[measured]
                undistorted_px = detections.undistorted_px[measured]
                expected_normals = None
                if normals_camera is not None:
                    expected_normals = normals_camera[index[measured]]
                    expected_normals[index[measured] < 0] = np.nan
            # The frame is checked (_check_frame), detections are (N, 4, 2) float64, sizes those of the map.
            all_depth = marker_corners_3d(depth_m, corners_px, self.intrinsics, sizes,
                                          correction=self.params.correction, params=self.params.depth,
                                          undistorted_px=undistorted_px, expected_normals_camera=expected_normals)
            if measured is None or len(measured) == n:
                corners_camera = all_depth.corners_camera_m  # a new array of this frame's
            else:
                corners_camera = np.full((n, 4, 3), np.nan)
                corners_camera[measured] = all_depth.corners_camera_m
            if not pnp:
                own = None if measured is None or (rows is None and len(measured) == n) else \
                    np.searchsorted(measured, np.arange(n) if rows is None else rows)
                depth = _MarkerDepth.of(all_depth, own, self.params.depth_sigma_floor_m)
        solve = _Solve(self, world_h, pixels, marker_ids, depth, t)
        estimate = solve.run()
        self._noise = solve.noise
        if not estimate:
            if depth is not None:
                explained = {marker_id for marker_id, _ in solve.rejected}
                solve.rejected += [(i, r) for i, r in zip(marker_ids.tolist(), depth.reasons)
                                   if r and i not in explained]
            return NoEstimate(estimate.reason, t, tuple(rejected + solve.rejected), detections)
        self._T_camera_world = estimate.T_camera_world
        used = estimate.used
        every = estimate.every or bool(used.all())
        if not every:
            explained = {marker_id for marker_id, _ in solve.rejected}
            for k in np.flatnonzero(~used).tolist():
                marker_id = int(marker_ids[k])
                if marker_id not in explained:
                    reason = depth.reasons[k] if depth is not None and depth.reasons[k] else "not used"
                    solve.rejected.append((marker_id, reason))
        return LocalizationResult(  # positional: a frozen dataclass's keywords cost more than its fields
            estimate.T_world_camera, t, estimate.method, estimate.residual_rms_m, estimate.reprojection_rms_px,
            tuple(id_list if every and rows is None else marker_ids[used].tolist()), tuple(rejected + solve.rejected),
            detections, corners_camera)

    # --- prediction, memory, smoothing ---------------------------------------------------------------

    def _recent_pose(self, t: float) -> np.ndarray | None:
        if not self._raw or t - self._raw[-1].t_pupil_s > self.params.max_prediction_age_s:
            return None
        return self._raw[-1].T_world_camera

    def _predicted_pose(self, t: float) -> tuple[np.ndarray, list[float]] | None:
        """The last pose, moved on at the velocity of the last two (constant-velocity head motion), as
        ``T_camera_world`` (4, 4) and the camera's position in the world; or None."""
        if not self._raw or t - self._raw[-1].t_pupil_s > self.params.max_prediction_age_s:
            return None
        latest = self._raw[-1]
        dt_previous = latest.t_pupil_s - self._raw[0].t_pupil_s
        if len(self._raw) < 2 or not 0 < dt_previous <= self.params.max_prediction_age_s:
            return latest.camera_world(), latest.T_world_camera[:3, 3].tolist()
        # The camera's motion over the last frame, in its own frame, scaled to this frame's interval.
        m00, m01, m02, sx, m10, m11, m12, sy, m20, m21, m22, sz = \
            (self._raw[0].camera_world() @ latest.T_world_camera).ravel()[:12].tolist()
        fraction = (t - latest.t_pupil_s) / dt_previous
        x, y, z = _rotvec_from_matrix(m00, m01, m02, m10, m11, m12, m20, m21, m22)
        (a00, a01, a02), (a10, a11, a12), (a20, a21, a22) = _matrix_from_rotvec(x * fraction, y * fraction,
                                                                                 z * fraction)
        sx, sy, sz = sx * fraction, sy * fraction, sz * fraction
        # predicted = latest · [[dR, s], [0, 1]], so its inverse is [[dRᵀ, −dRᵀ s], [0, 1]] · latest⁻¹.
        T_camera_world = np.array([
            a00, a10, a20, -(a00 * sx + a10 * sy + a20 * sz),
            a01, a11, a21, -(a01 * sx + a11 * sy + a21 * sz),
            a02, a12, a22, -(a02 * sx + a12 * sy + a22 * sz),
            0.0, 0.0, 0.0, 1.0,
        ]).reshape(4, 4) @ latest.camera_world()
        (r00, r01, r02, x), (r10, r11, r12, y), (r20, r21, r22, z) = T_camera_world[:3].tolist()
        return T_camera_world, [-(r00 * x + r10 * y + r20 * z), -(r01 * x + r11 * y + r21 * z),
                                -(r02 * x + r12 * y + r22 * z)]

    def _expected_markers(self, pose: tuple[np.ndarray, list[float]] | None):
        """Map markers a (predicted) pose, ``(T_camera_world, camera position)``, puts in view: ids (M,) and
        distorted corner pixels (M, 4, 2); and the camera-frame normals (N, 3) of every map marker at that pose.
        All None without a pose."""
        if pose is None:
            return None, None, None
        T_camera_world, position = pose
        if not self._facing:  # an empty map
            return np.zeros(0, np.int64), np.zeros((0, 4, 2)), np.zeros((0, 3))
        # One product: every corner (homogeneous), then every normal (a direction: 0 for its fourth coordinate).
        columns = T_camera_world[:3] @ self._corners_normals_world
        corners = columns[:, :-len(self._facing)]  # (3, 4N)
        normals = columns[:, -len(self._facing):].T  # (N, 3), out of the face, camera frame
        # Markers seen from behind, or behind the camera, cannot be detected: do not look for them. Facing the
        # camera: n · (c − t) < 0 for the normal n (out of the face), centre c and camera position t.
        x, y, z = position
        keep = [k for k, (n0, n1, n2, offset) in enumerate(self._facing) if n0 * x + n1 * y + n2 * z > offset]
        if cv2.minMaxLoc(corners[2])[0] <= self._view_min_z_m:  # some corner is not in front
            in_front = (corners[2].reshape(-1, 4).min(axis=1) > self._view_min_z_m).tolist()
            keep = [k for k in keep if in_front[k]]
        if len(keep) == len(self._facing):
            ids = self.marker_map.ids.copy()
        elif keep:
            key = tuple(keep)
            in_view = self._in_view.get(key)
            if in_view is None:
                if len(self._in_view) >= 64:
                    self._in_view.clear()
                in_view = self._in_view[key] = (self.marker_map.ids.take(keep), self._corner_columns[keep].ravel())
            ids, corners = in_view[0].copy(), corners.take(in_view[1], axis=1)
        else:
            return np.zeros(0, np.int64), np.zeros((0, 4, 2)), normals
        pixels = self._camera.project(corners)  # (4M, 2)
        # 255 for a corner on the image (NaN is not); markers with all four in.
        on_image = cv2.inRange(pixels.reshape(-1, 1, 2), (0.0, 0.0), self._image_max_px)
        pixels = pixels.reshape(-1, 4, 2)
        if cv2.countNonZero(on_image) == len(on_image):
            return ids, pixels, normals
        on_image = on_image.reshape(-1, 4).min(axis=1) > 0
        return ids[on_image], pixels[on_image], normals

    def _remember(self, estimate: LocalizationResult) -> None:
        self._raw = (self._raw + [_Pose(estimate.T_world_camera, estimate.t_pupil_s, self._T_camera_world)])[-2:]

    def _smooth(self, estimate: LocalizationResult) -> LocalizationResult:
        tau = self.params.smoothing_time_constant_s
        if tau == 0:
            return estimate
        raw = estimate.T_world_camera
        previous = self._smoothed
        # A jump is judged against the last raw pose (``_remember`` has just added this one): the smoothed pose lags
        # a steady head turn by its rate × tau, which would read as a jump every few frames.
        last_raw = self._raw[-2] if len(self._raw) == 2 else None
        if previous is None or last_raw is None or not self._continues(last_raw, raw, estimate.t_pupil_s):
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


def _spread_across_main_line(points: np.ndarray) -> float:
    """RMS distance (m) of points (…, 3) from the line through their centroid along their main axis."""
    flat = points.reshape(-1, 3)
    centred = flat - flat.mean(axis=0)
    smallest_two = np.linalg.eigvalsh(centred.T @ centred / len(flat))[:2]
    return math.sqrt(max(float(smallest_two.sum()), 0.0))


# --- one frame's solve ------------------------------------------------------------------------------


class _Pinhole:
    """The camera constants the per-frame arithmetic uses, as floats and small arrays made once."""

    def __init__(self, intrinsics: CameraIntrinsics):
        self.K = intrinsics.K
        self.D = intrinsics.D
        self.distorted = intrinsics.has_distortion
        self.fx, self.fy = float(intrinsics.K[0, 0]), float(intrinsics.K[1, 1])
        self.cx, self.cy = float(intrinsics.K[0, 2]), float(intrinsics.K[1, 2])
        self.focal = np.array([self.fx, self.fy])
        self.focal_column = self.focal[:, None]
        # The Jacobian map of _gauss_newton: _PIXEL_MAP's u rows scaled by fx, v rows by fy, then _DEPTH_MAP.
        self.row_map = _PIXEL_MAP * np.array([self.fx, self.fy, 0.0] * 7)[:, None] + _DEPTH_MAP
        self.centre = np.array([self.cx, self.cy])
        self._zero = np.zeros(3)
        coefficients = np.asarray(intrinsics.D, dtype=np.float64).ravel().tolist()
        self._radial_tangential = None
        p1 = p2 = 0.0
        if len(coefficients) in (4, 5):
            k1, k2, p1, p2, k3 = (coefficients + [0.0])[:5]
            self._radial_tangential = (k1, k2, k3, np.array([2 * p2, 2 * p1]))
        # (x', y', r², 1) → (u, v)
        self._affine = np.array([[self.fx, 0.0], [0.0, self.fy], [self.fx * p2, self.fy * p1], [self.cx, self.cy]])

    def project(self, points_camera_m: np.ndarray) -> np.ndarray:
        """Distorted pixels (N, 2) of camera-frame points (3, N), one per column, with z > 1e-9 (as
        ``CameraIntrinsics.project``: OpenCV's model, to rounding)."""
        if self.distorted and self._radial_tangential is None:  # OpenCV's rational, prism or tilt terms
            return cv2.projectPoints(np.ascontiguousarray(points_camera_m.T), self._zero, self._zero, self.K,
                                     self.D)[0].reshape(-1, 2)
        # Rows x', y', r², 1, then pixels = their transpose times a 4×2 matrix: fx x' + fx p2 r² + cx, and for v.
        basis = np.empty((4, points_camera_m.shape[1]))
        basis[3] = 1.0
        xy = np.divide(points_camera_m[:2], points_camera_m[2], basis[:2])
        if not self.distorted:
            basis[2] = 0.0
            return basis.T @ self._affine
        k1, k2, k3, tangential = self._radial_tangential
        # x' = x (1 + k1 r² + k2 r⁴ + k3 r⁶) + 2 p1 x y + p2 (r² + 2x²), y' likewise, as
        # (x, y) (radial + 2 p2 x + 2 p1 y) + r² (p2, p1): a few calls for every point at once.
        squares = xy * xy
        r2 = np.add(squares[0], squares[1], basis[2])
        factor = r2 * k3
        factor += k2
        factor *= r2
        factor += k1
        factor *= r2
        factor += 1.0
        factor += tangential @ xy
        xy *= factor
        return basis.T @ self._affine

    def undistorted_px(self, points_camera_m: np.ndarray) -> np.ndarray:
        """Ideal-pinhole pixels (..., 2) of camera-frame points (..., 3); non-finite behind z = 0."""
        return points_camera_m[..., :2] / points_camera_m[..., 2:3] * self.focal + self.centre


class _MarkerDepth:
    """The depth corners of the usable markers (M of them), with the depth σ the estimators weigh them by."""

    __slots__ = ("corners_camera_m", "valid", "reasons", "sigma_m", "inverse_sigma")

    def __init__(self, corners_camera_m: np.ndarray, valid: np.ndarray, reasons: tuple[str, ...],
                 sigma_m: np.ndarray):
        self.corners_camera_m = corners_camera_m  # (M, 4, 3)
        self.valid = valid  # (M,) bool
        self.reasons = reasons
        self.sigma_m = sigma_m  # (M, 4) corner depth σ, NaN taken as 1 m, at least the floor
        self.inverse_sigma = 1.0 / sigma_m

    @classmethod
    def of(cls, corners: MarkerCorners3D, rows: np.ndarray | None, floor_m: float) -> "_MarkerDepth":
        """``corners``' rows ``rows`` (None: all)."""
        camera, valid, sigma, reasons = (corners.corners_camera_m, corners.valid, corners.corner_depth_sigma_m,
                                         corners.reasons)
        if rows is not None:
            camera, valid, sigma = camera[rows], valid[rows], sigma[rows]
            reasons = tuple(reasons[i] for i in rows.tolist())
        # np.maximum(np.nan_to_num(sigma, nan=1.0), floor_m) without nan_to_num's cost on the usual frame, where
        # every σ is finite.
        floored = np.maximum(sigma, floor_m)
        if not math.isfinite(float(floored.sum())):
            floored = np.minimum(np.maximum(np.where(np.isnan(sigma), 1.0, sigma), floor_m), _FLOAT_MAX)
        return cls(camera, np.asarray(valid, dtype=bool), tuple(reasons), floored)


_FLOAT_MAX = float(np.finfo(np.float64).max)


class _Estimate:
    """A pose that passed (or, from Horn for the fused refinement, skipped) the gates; truthy."""

    __slots__ = ("T_world_camera", "method", "used", "residual_rms_m", "reprojection_rms_px", "T_camera_world",
                 "every")

    def __init__(self, T_world_camera: np.ndarray, method: str, used: np.ndarray, residual_rms_m: float,
                 reprojection_rms_px: float, T_camera_world: np.ndarray | None = None, every: bool = False):
        self.T_world_camera = T_world_camera
        self.T_camera_world = T_camera_world  # its inverse, where the estimator has it
        self.every = every  # whether ``used`` is known to be all true
        self.method = method
        self.used = used  # (M,) bool over the usable markers
        self.residual_rms_m = residual_rms_m
        self.reprojection_rms_px = reprojection_rms_px


@dataclass(frozen=True)
class _Failure:
    reason: str
    in_a_row: bool = False  # Horn refused markers in a row: the frame goes to PnP

    def __bool__(self) -> bool:
        return False


class _Solve:
    """Solve one frame's pose from the usable map markers (M of them)."""

    def __init__(self, localizer: HeadsetLocalizer, world_h, pixels, ids, depth: _MarkerDepth | None, t: float):
        self.params = localizer.params
        self.camera = localizer._camera
        self.K = localizer.intrinsics.K
        self.prior = localizer._recent_pose(t)
        self.world_h = world_h  # (M, 4, 4) homogeneous world corners
        self.world = world_h[..., :3]  # (M, 4, 3)
        self.pixels = pixels  # (M, 4, 2) undistorted
        self.ids = ids
        self.depth = depth
        self.noise: _Noise | None = localizer._noise
        self.rejected: list[tuple[int, str]] = []

    def reject(self, k: int, reason: str) -> None:
        self.rejected.append((int(self.ids[k]), reason))

    def run(self) -> _Estimate | _Failure:
        p = self.params
        with_depth = np.zeros(len(self.ids), bool) if self.depth is None else self.depth.valid
        # One marker's depth gives Horn a poor rotation, but the image fixes that in the fused refinement, and
        # depth resolves the single marker's two-fold ambiguity PnP cannot.
        needed = 1 if p.method == "fused" else p.min_depth_markers
        count = int(np.count_nonzero(with_depth))
        if p.method != "pnp" and count >= needed:
            # The fused estimate is gated after the refinement: Horn's own gate would only cost time.
            horn = self.horn(with_depth, count, gated=p.method == "horn")
            if horn:
                return self.fused(horn, with_depth, count == len(with_depth)) if p.method == "fused" else horn
            if p.method == "horn" and not horn.in_a_row:
                return horn
        return self.pnp()

    # --- Horn with outlier rejection over markers ----------------------------------------------------

    def horn(self, with_depth: np.ndarray, count: int, *, gated: bool = True) -> _Estimate | _Failure:
        """Horn over the corners of the ``count`` markers with depth; ``gated=False`` skips the final
        reprojection gate (a start for the fused refinement, which is gated itself)."""
        p = self.params
        # (M, 4, 7): homogeneous world corner, camera corner; each weighted by 1/σ² (horn_fit takes √weight).
        points = np.concatenate((self.world_h, self.depth.corners_camera_m), axis=2)
        root_weights = self.depth.inverse_sigma
        active = with_depth  # never written: the rounds below replace it
        every = count == len(active)
        result = self._fit(points, root_weights, None if every else active)
        if not result:
            return _Failure(f"Horn: {result.reason}")
        T_world_camera, T_camera_world, predicted, marker_rms = result
        while count > 2:
            worst = int(marker_rms.argmax() if every else np.argmax(np.where(active, marker_rms, -np.inf)))
            s0, s1, s2, s3 = self.depth.sigma_m[worst].tolist()
            own_gate = 3.0 * math.sqrt((s0 * s0 + s1 * s1 + s2 * s2 + s3 * s3) / 4)
            gate = max(p.marker_gate_m, own_gate)
            # Leaving one of M markers out grows its residual by about 1 / (1 - 1/M) (its leverage), at most 2×
            # for the few markers that still allow the test: below that, nobody is an outlier.
            if marker_rms[worst] < gate * max(0.5, 1.0 - 1.5 / count):
                break
            without = active.copy()
            without[worst] = False
            loo = self._fit(points, root_weights, without)
            if not loo:
                break
            loo_rms = loo[3]
            typical = _median(loo_rms[without].tolist())
            if loo_rms[worst] > max(gate, p.marker_gate_factor * typical):
                self.reject(worst, f"outlier: corners {loo_rms[worst] * 1000:.0f} mm RMS off the other markers' pose")
                # The fit without it is the next round's fit.
                active, count, every = without, count - 1, False
                T_world_camera, T_camera_world, predicted, marker_rms = loo
                continue
            break
        if count == 2 and marker_rms[active].max() > p.marker_gate_m:
            for k in np.flatnonzero(active):
                self.reject(k, "two markers with depth disagree")
            return _Failure(f"the {count} markers with depth disagree by "
                            f"{marker_rms[active].max() * 1000:.0f} mm RMS")
        rms = _rms(marker_rms if every else marker_rms[active])
        if rms > p.max_residual_rms_m:
            return _Failure(f"Horn residual {rms * 1000:.1f} mm RMS exceeds {p.max_residual_rms_m * 1000:.0f} mm")
        if gated:  # the fused refinement takes the rotation about a row of markers from the image
            across = _spread_across_main_line(self.world[active])
            if across < p.min_horn_spread_m:
                return _Failure(f"Horn: the {count} markers with depth lie in a row (their corners spread "
                                f"{across * 1000:.0f} mm across it, less than {p.min_horn_spread_m * 1000:.0f} mm): "
                                "depth leaves the rotation about it open", in_a_row=True)
        if not gated:
            return _Estimate(T_world_camera, "horn", active, rms, float("nan"), T_camera_world, every)
        return self._gate(T_world_camera, "horn", active, residual_rms_m=rms,
                          camera=predicted if every else predicted[active])

    def _fit(self, points, root_weights, mask):
        """Horn over the markers ``mask`` (None: all) of ``points`` (M, 4, 7, see :meth:`horn`): T_world_camera,
        T_camera_world, every marker's corners in the camera frame at that pose (M, 4, 3), and each marker's RMS
        distance from its depth corners (M,)."""
        if mask is None:
            result = horn_fit(points.reshape(-1, 7), root_weights.reshape(-1))
        else:
            result = horn_fit(points[mask].reshape(-1, 7), root_weights[mask].reshape(-1))
        if not result:
            return result
        T_world_camera, T_camera_world, _ = result
        predicted = self.world_h.reshape(-1, 4) @ T_camera_world[:3].T
        offset = predicted - self.depth.corners_camera_m.reshape(-1, 3)
        marker_rms = np.sqrt((offset * offset).reshape(-1, 12) @ _QUARTERS)  # mean over 4 corners of |offset|²
        return T_world_camera, T_camera_world, predicted.reshape(-1, 4, 3), marker_rms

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
            camera = _to_camera_from(T_camera_world, self.world)
            errors = self._marker_reprojection(camera)
            worst = int(np.argmax(np.where(active, errors, -np.inf)))
            if errors[worst] <= p.max_reprojection_rms_px or active.sum() <= 2:
                break
            self.reject(worst, f"outlier: reprojects {errors[worst]:.1f} px RMS off the other markers' pose")
            active[worst] = False
        return self._gate(_inverse(T_camera_world), "pnp", active, camera=camera[active])

    def _pnp_many(self, active: np.ndarray) -> np.ndarray | None:
        object_points = self.world[active].reshape(-1, 1, 3)
        image_points = self.pixels[active].reshape(-1, 1, 2)
        ok, rvec, tvec = cv2.solvePnP(object_points, image_points, self.K, None, flags=cv2.SOLVEPNP_SQPNP)
        if not ok:
            return None
        rvec, tvec = cv2.solvePnPRefineLM(object_points, image_points, self.K, None, rvec, tvec)
        return _transform_from_rvec(rvec, tvec)

    def _pnp_single(self) -> _Estimate | _Failure:
        object_points = np.ascontiguousarray(self.world[0]).reshape(-1, 1, 3)  # OpenCV needs it dense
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

    def _marker_reprojection(self, camera: np.ndarray) -> np.ndarray:
        """RMS reprojection error (M,) of each marker whose corners are at ``camera`` (M, 4, 3); inf where it
        has none (a corner at or behind z = 0)."""
        with np.errstate(divide="ignore", invalid="ignore"):
            offset = self.camera.undistorted_px(camera) - self.pixels
            error = np.sqrt(np.einsum("mcd,mcd->m", offset, offset) * 0.25)
        return np.where(np.isfinite(error), error, np.inf)

    # --- joint refinement ----------------------------------------------------------------------------

    def fused(self, horn: _Estimate, with_depth: np.ndarray, every_depth: bool) -> _Estimate | _Failure:
        """Refine Horn's pose on reprojection of every marker plus depth of the markers Horn used
        (``every_depth``: every marker has depth)."""
        p = self.params
        depth_markers = horn.used
        T_camera_world = horn.T_camera_world
        image_markers = depth_markers
        if not every_depth:
            # Markers without depth join if the depth pose already puts them where they are seen.
            errors = self._marker_reprojection(_to_camera_from(T_camera_world, self.world))
            image_markers = depth_markers | (~with_depth & (errors <= p.max_reprojection_rms_px))
            contradicting = ~with_depth & ~image_markers
            if np.count_nonzero(contradicting) > np.count_nonzero(image_markers):
                # More markers contradict the depth markers' pose than support it: the image outvotes a few
                # markers' depth (a bad depth patch, a stale depth frame), so the image alone decides.
                return self.pnp()
            for k in np.flatnonzero(contradicting):
                self.reject(k, f"{self.depth.reasons[k]}; reprojects {errors[k]:.1f} px off the depth markers' "
                               "pose")
        # The balance of image and depth noise changes slowly: start from the last frame's, refine it once.
        carried = self.noise is not None
        try:
            refined = _refine(T_camera_world, self.world_h, self.pixels, self.depth, image_markers, depth_markers,
                              self.camera, self.noise or _Noise(p.pixel_sigma_px, 1.0), rounds=1 if carried else 3,
                              every_image=every_depth and horn.every, every_depth=every_depth and horn.every)
        except np.linalg.LinAlgError:
            refined = None
        if refined is None:
            return self._horn_alone(horn, "fused: the refinement did not converge")
        (T_camera_world, T_world_camera), noise, nearest_z, reprojection, depth_rms = refined
        estimate = self._gate(T_world_camera, "fused", image_markers, residual_rms_m=depth_rms, nearest_z_m=nearest_z,
                              reprojection_rms_px=reprojection, finite=True)
        if not estimate:
            return self._horn_alone(horn, estimate.reason)
        estimate.T_camera_world, estimate.every = T_camera_world, every_depth and horn.every
        self.noise = noise
        return estimate

    def _horn_alone(self, horn: _Estimate, fused_reason: str) -> _Estimate | _Failure:
        """Horn's pose where the fused one failed: only if it passes the image's gate itself. Depth and image
        disagreeing is a reason to give no pose, not a PnP one (the image may be the wrong one)."""
        across = _spread_across_main_line(self.world[horn.used])
        if across < self.params.min_horn_spread_m:
            return _Failure(f"{fused_reason}; horn: its markers lie in a row")
        gated = self._gate(horn.T_world_camera, "horn", horn.used, residual_rms_m=horn.residual_rms_m)
        return gated if gated else _Failure(f"{fused_reason}; {gated.reason}")

    # --- gates ---------------------------------------------------------------------------------------

    def _gate(self, T_world_camera: np.ndarray, method: str, used: np.ndarray, *,
              residual_rms_m: float = float("nan"), camera: np.ndarray | None = None,
              nearest_z_m: float | None = None, reprojection_rms_px: float | None = None,
              finite: bool = False) -> _Estimate | _Failure:
        """Gate a pose. ``camera`` (U, 4, 3): the used markers' corners in the camera frame at that pose, or their
        nearest z and RMS reprojection error, where the caller has them; ``finite``: the pose is known finite."""
        p = self.params
        if not finite and not math.isfinite(float(T_world_camera.sum())):
            return _Failure(f"{method}: non-finite pose")
        if nearest_z_m is None:
            if camera is None:
                camera = _to_camera_from(_inverse(T_world_camera), self.world[used])
            nearest_z_m = camera[..., 2].min()
        if nearest_z_m < p.min_z_m:
            return _Failure(f"{method}: pose puts markers behind the camera")
        if residual_rms_m > p.max_residual_rms_m:  # NaN (PnP: no depth residual) passes
            return _Failure(f"{method}: depth residual {residual_rms_m * 1000:.1f} mm RMS exceeds "
                            f"{p.max_residual_rms_m * 1000:.0f} mm")
        reprojection = reprojection_rms_px
        if reprojection is None:
            offset = self.camera.undistorted_px(camera) - (self.pixels if len(camera) == len(used)
                                                           else self.pixels[used])
            reprojection = _rms(np.sqrt((offset * offset).reshape(-1, 8).sum(axis=1) * 0.25))
        if not math.isfinite(reprojection):  # a corner without an image position counts as infinitely off
            reprojection = math.inf
        if not reprojection <= p.max_reprojection_rms_px:
            return _Failure(f"{method}: reprojection error {reprojection:.1f} px RMS exceeds "
                            f"{p.max_reprojection_rms_px:.1f} px")
        return _Estimate(T_world_camera, method, used, residual_rms_m, reprojection)


class _Noise:
    """Noise the fused refinement weighs with: σ of a corner pixel, and a factor on each corner's depth σ."""

    __slots__ = ("pixel_sigma_px", "depth_factor")

    def __init__(self, pixel_sigma_px: float, depth_factor: float):
        self.pixel_sigma_px = pixel_sigma_px
        self.depth_factor = depth_factor


def _refine(T_camera_world, world_h, pixels, depth: _MarkerDepth, image_markers, depth_markers, camera: _Pinhole,
            noise: _Noise, *, rounds: int, iterations: int = 2, every_image: bool = False,
            every_depth: bool = False):
    """Weighted Gauss–Newton on ``T_camera_world``: reprojection residuals / σ_px of the markers
    ``image_markers`` plus depth residuals / σ_z of the markers ``depth_markers`` (a subset); ``every_image``,
    ``every_depth``: the masks are known to be all true.

    The update perturbs camera-frame points, ``X ← X + δθ × X + δt``, with the analytic Jacobian of the pinhole
    projection. ``noise`` gives σ_px and the factor on each corner's depth σ (``depth.sigma_m``); after each
    round both are rescaled by their group's normalised residuals (variance component estimation), so whichever
    of image and depth is the more precise in these frames carries the more weight.

    Returns the pose (T_camera_world and its inverse), the updated noise, and at the pose the image markers'
    nearest corner z, their RMS reprojection error and the depth markers' RMS 3D corner residual; or None.
    """
    # Points as columns (coordinates as rows): the per-point arithmetic then runs along contiguous rows.
    if every_image and every_depth:  # the usual frame: every marker, each with depth
        Xh, uv, depth_columns = world_h.reshape(-1, 4).T.copy(), pixels.reshape(-1, 2), slice(None)
        observed, inverse_sigma = depth.corners_camera_m.reshape(-1, 3).T, depth.inverse_sigma.reshape(-1)
    else:
        Xh, uv = world_h[image_markers].reshape(-1, 4).T.copy(), pixels[image_markers].reshape(-1, 2)
        with_depth = depth_markers[image_markers]
        depth_columns = slice(None) if with_depth.all() else np.repeat(with_depth, 4)
        observed = depth.corners_camera_m[depth_markers].reshape(-1, 3).T  # (3, D)
        inverse_sigma = depth.inverse_sigma[depth_markers].reshape(-1)  # (D,)
    n = Xh.shape[1]
    sigma_px, depth_factor = noise.pixel_sigma_px, noise.depth_factor
    n_px, n_z = 2 * n, len(inverse_sigma)
    # Degrees of freedom shared out in proportion: each group loses its share of the 6 pose parameters.
    dof = max(n_px + n_z - 6, 1) / (n_px + n_z)
    # The per-point features of the Jacobian rows (see _jacobian_maps); where a point has no depth, its s and
    # z_obs/σ_z stay 0.
    features = np.empty((17, n))
    features[16] = 1.0
    if not isinstance(depth_columns, slice):
        features[9] = features[15] = 0.0
    normalised_observed = features[13:15]
    np.divide((uv - camera.centre).T, camera.focal_column, normalised_observed)  # (u − cx) / fx, (v − cy) / fy
    T = T_camera_world
    for _ in range(rounds):
        # Every row times σ_px (pixel rows by fx, fy instead of fx/σ_px, fy/σ_px; depth rows by σ_px/σ_z): the same
        # step, and the map stays the camera's.
        scaled = inverse_sigma * (sigma_px / depth_factor)  # σ_px / σ_z
        if isinstance(depth_columns, slice):
            np.multiply(observed[2], scaled, features[15])
        else:
            features[15, depth_columns] = observed[2] * scaled
        pose = _gauss_newton(T, Xh, camera.row_map, features, scaled, depth_columns, iterations)
        if pose is None:
            return None
        T = pose[0]
        points = T[:3] @ Xh
        offset = points[:2] / points[2] - normalised_observed  # (projected − observed) / focal length
        offset *= camera.focal_column
        offset = offset.ravel()
        squares = float(offset @ offset)  # Σ (projected − observed)² over u and v, in pixels
        sigma_before = sigma_px
        sigma_px *= math.sqrt(min(max(squares / (sigma_px * sigma_px) / (n_px * dof), 1e-4), 1e4))
        residual = (points if isinstance(depth_columns, slice) else points[:, depth_columns]) - observed
        if n_z:
            z_residual = residual[2] * scaled  # σ_px (z − z_obs) / σ_z
            v_z = float(z_residual @ z_residual) / (sigma_before * sigma_before) / (n_z * dof)
            depth_factor *= math.sqrt(min(max(v_z, 1e-4), 1e4))
    # Every marker has 4 corners: the RMS over markers of their RMS over corners is the RMS over corners.
    reprojection = math.sqrt(squares / n)
    residual = residual.ravel()
    depth_rms = math.sqrt(float(residual @ residual) / n_z)
    return pose, _Noise(sigma_px, depth_factor), cv2.minMaxLoc(points[2])[0], reprojection, depth_rms


def _jacobian_maps():
    """Linear maps that give Gauss–Newton's Jacobian rows and residuals from one product per iteration.

    Per point, 17 features: the 9 products of (a, b, 1/z) with (s, a, b); s, a, b, 1/z; (u − cx)/fx,
    (v − cy)/fy, z_obs σ_px/σ_z; 1 — with a = x/z, b = y/z (camera frame), s = z σ_px/σ_z (0 without depth).
    The map (21, 17), ``_PIXEL_MAP`` with its u rows scaled by fx and v rows by fy plus ``_DEPTH_MAP``, takes them
    to the point's rows of u, v and z, ordered (column, u / v / z) for the columns (δθ, δt, residual), the
    residual being observed − projected, each row times σ_px (which leaves the Gauss–Newton step as it is):

    u: fx (−ab, 1 + a², −b, 1/z, 0, −a/z | (u − cx)/fx − a);
    v: fy (−(1 + b²), ab, a, 0, 1/z, −b/z | (v − cy)/fy − b);
    z: (y, −x, 0, 0, 0, 1 | z_obs − z) σ_px/σ_z, with x σ_px/σ_z = a s, y σ_px/σ_z = b s, σ_px/σ_z = s/z,
    s = z σ_px/σ_z.
    """
    a_s, a_a, a_b, b_s, b_a, b_b, iz_s, iz_a, iz_b, s, a, b, iz, u0, v0, z0, one = range(17)
    rows = {
        0: [((a_b, -1),), ((one, 1), (a_a, 1)), ((b, -1),), ((iz, 1),), (), ((iz_a, -1),), ((u0, 1), (a, -1))],
        1: [((one, -1), (b_b, -1)), ((a_b, 1),), ((a, 1),), (), ((iz, 1),), ((iz_b, -1),), ((v0, 1), (b, -1))],
        2: [((b_s, 1),), ((a_s, -1),), (), (), (), ((iz_s, 1),), ((s, -1),)],
    }
    pixel, depth = np.zeros((21, 17)), np.zeros((21, 17))
    for kind, columns in rows.items():
        for column, terms in enumerate(columns):
            for feature, sign in terms:
                (depth if kind == 2 else pixel)[3 * column + kind, feature] = sign
    depth[3 * 6 + 2, z0] = 1.0  # z_obs σ_px/σ_z, as it is
    return pixel, depth


_PIXEL_MAP, _DEPTH_MAP = _jacobian_maps()


def _gauss_newton(T_camera_world, Xh, row_map, features, depth_weights, depth_columns, iterations):
    """``iterations`` Gauss–Newton steps from ``T_camera_world``; the new pose, or None.

    ``Xh`` (4, N): homogeneous world points, one per column; ``row_map`` (21, 17) and ``features`` (17, N): the
    map from the points' features to their weighted Jacobian rows and residuals, and the features' buffer with
    the residuals' constant terms and the row of ones filled in (see :func:`_jacobian_maps`);
    ``depth_weights`` (D,): σ_px/σ_z of the points ``depth_columns``. The rows come out of one product as a
    (7, 3N) array whose Gram matrix is at once JᵀJ and Jᵀr: on a few dozen points the count of numpy calls, not
    the arithmetic, is the cost (and 4×4 arithmetic is cheaper in Python floats).
    """
    n = Xh.shape[1]
    system = np.empty((21, n))
    rows = system.reshape(7, 3 * n)
    products = features[:9].reshape(3, 3, n)
    (r00, r01, r02, x), (r10, r11, r12, y), (r20, r21, r22, z), _ = T_camera_world.tolist()
    for _ in range(iterations):
        # Rows (x, y, 1, z) of the pose, so that one division by z gives a, b and 1/z.
        T = np.array([r00, r01, r02, x, r10, r11, r12, y, 0.0, 0.0, 0.0, 1.0, r20, r21, r22, z]).reshape(4, 4)
        X = T @ Xh
        depth = X[3]
        if cv2.minMaxLoc(depth)[0] <= 0:
            return None
        np.divide(X[:3], depth, features[10:13])  # a, b, 1/z
        if isinstance(depth_columns, slice):
            np.multiply(depth, depth_weights, features[9])  # s
        else:
            features[9, depth_columns] = depth[depth_columns] * depth_weights
        np.multiply(features[10:13, None], features[None, 9:12], products)  # (a, b, 1/z) ⊗ (s, a, b)
        np.matmul(row_map, features, system)
        gram = cv2.mulTransposed(rows, False)
        # A non-finite or singular system (degenerate geometry) makes no step: None, or LinAlgError as from
        # numpy.linalg.solve; either way the caller keeps its start.
        solved, step = cv2.solve(gram[:6, :6], gram[:6, 6:], flags=cv2.DECOMP_LU)
        if not solved:
            raise np.linalg.LinAlgError("Singular matrix")
        d = step.ravel().tolist()
        (a00, a01, a02), (a10, a11, a12), (a20, a21, a22) = _matrix_from_rotvec(d[0], d[1], d[2])
        # (R, t) ← (dR R, dR t + δt)
        r00, r01, r02, r10, r11, r12, r20, r21, r22, x, y, z = (
            a00 * r00 + a01 * r10 + a02 * r20, a00 * r01 + a01 * r11 + a02 * r21, a00 * r02 + a01 * r12 + a02 * r22,
            a10 * r00 + a11 * r10 + a12 * r20, a10 * r01 + a11 * r11 + a12 * r21, a10 * r02 + a11 * r12 + a12 * r22,
            a20 * r00 + a21 * r10 + a22 * r20, a20 * r01 + a21 * r11 + a22 * r21, a20 * r02 + a21 * r12 + a22 * r22,
            a00 * x + a01 * y + a02 * z + d[3], a10 * x + a11 * y + a12 * z + d[4], a20 * x + a21 * y + a22 * z + d[5])
        if max(abs(d[0]), abs(d[1]), abs(d[2])) < 1e-8 and max(abs(d[3]), abs(d[4]), abs(d[5])) < 1e-7:
            break
    if not math.isfinite(r00 + r01 + r02 + r10 + r11 + r12 + r20 + r21 + r22 + x + y + z):
        return None
    both = rigid_transform_pair(r00, r01, r02, r10, r11, r12, r20, r21, r22, x, y, z)
    return both[0], both[1]  # T_camera_world and its inverse


def _matrix_from_rotvec(x: float, y: float, z: float):
    """Rotation matrix rows of a rotation vector, by OpenCV's ``Rodrigues`` formula (the same arithmetic)."""
    theta = math.sqrt(x * x + y * y + z * z)
    if theta < _DBL_EPSILON:
        return ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))
    c, s = math.cos(theta), math.sin(theta)
    c1 = 1.0 - c
    x, y, z = x / theta, y / theta, z / theta
    return ((c + c1 * (x * x), c1 * (x * y) - s * z, c1 * (x * z) + s * y),
            (c1 * (x * y) + s * z, c + c1 * (y * y), c1 * (y * z) - s * x),
            (c1 * (x * z) - s * y, c1 * (y * z) + s * x, c + c1 * (z * z)))


def _rotvec_from_matrix(r00, r01, r02, r10, r11, r12, r20, r21, r22):
    """Rotation vector of a rotation matrix, by OpenCV's ``Rodrigues`` formula (it orthonormalises first, which
    changes a rotation matrix by rounding only): below 1e-5 rad the angle is zero, as there; near 180° it is
    OpenCV's own call."""
    rx, ry, rz = r21 - r12, r02 - r20, r10 - r01
    s = math.sqrt((rx * rx + ry * ry + rz * rz) * 0.25)
    c = min(max((r00 + r11 + r22 - 1) * 0.5, -1.0), 1.0)
    if s < 1e-5:
        if c > 0:
            return 0.0, 0.0, 0.0
        R = np.array([r00, r01, r02, r10, r11, r12, r20, r21, r22]).reshape(3, 3)
        return tuple(cv2.Rodrigues(R)[0].ravel().tolist())
    scale = math.acos(c) / (2 * s)
    return rx * scale, ry * scale, rz * scale


_DBL_EPSILON = float(np.finfo(np.float64).eps)


# --- helpers ----------------------------------------------------------------------------------------


def _duplicates(ids: list[int]) -> set[int]:
    seen: set[int] = set()
    return {i for i in ids if i in seen or seen.add(i)}


def _median(values: list[float]) -> float:
    """np.median of a short list, without its cost."""
    values = sorted(values)
    half = len(values) // 2
    return values[half] if len(values) % 2 else (values[half - 1] + values[half]) / 2


def _rms(values: np.ndarray) -> float:
    """Root mean square of a 1D array."""
    return math.sqrt(float(values @ values) / len(values))


_QUARTERS = np.full(12, 0.25)


def _inverse(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid transform built here (no validation: ``shared.geometry.invert_transform`` checks its
    input, which costs more than the inversion)."""
    r00, r01, r02, x, r10, r11, r12, y, r20, r21, r22, z = T.ravel()[:12].tolist()
    return rigid_transform_pair(r00, r01, r02, r10, r11, r12, r20, r21, r22, x, y, z)[1]


def _to_camera_from(T_camera_world: np.ndarray, points_world: np.ndarray) -> np.ndarray:
    return points_world @ T_camera_world[:3, :3].T + T_camera_world[:3, 3]


def _transform_from_rvec(rvec, tvec) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(np.asarray(rvec, dtype=np.float64).reshape(3))[0]
    T[:3, 3] = np.asarray(tvec, dtype=np.float64).reshape(3)
    return T


def _is_finite_number(value) -> bool:
    if type(value) is float:  # the usual frame time, without numpy's scalar call
        return math.isfinite(value)
    return isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, bool) \
        and bool(np.isfinite(value))


def _as_time(value) -> float:
    return float(value) if _is_finite_number(value) else float("nan")
