"""ArUco marker detection on the distorted colour image: full frame, and in regions predicted from the last pose.

OpenCV's ``cv2.aruco.ArucoDetector`` (the class API of OpenCV ≥ 4.7; the free ``detectMarkers`` function is gone
in 5.x) finds the markers; corner pixels come out in ArUco order (top-left, top-right, bottom-right, bottom-left of
the printed face) on the distorted image and are undistorted with the world camera's intrinsics.

Full-frame detection is the costly step of localisation (the thesis spent 76 ms per frame in it). Between frames
the markers move little, so :class:`TrackingMarkerDetector` looks only where they are expected: around the map's
markers projected with the last pose and around last frame's detections. It packs those padded crops into one
small mosaic and runs the detector once on it, scans one tile of the frame per call to discover markers that
nothing predicted (every tile once per ``rows * cols`` frames), and falls back to a full-frame scan when the
predicted regions come up (nearly) empty.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field
from typing import Mapping

import cv2
import numpy as np

from pupil_plugin.core.camera import CameraIntrinsics, _undistort_points

__all__ = [
    "MarkerDetections",
    "aruco_dictionary",
    "make_aruco_detector",
    "check_detector_parameters",
    "to_gray",
    "refine_corners",
    "detect_markers",
    "detect_markers_in_regions",
    "regions_around",
    "dictionary_codes",
    "quad_lattice",
    "sample_gray",
    "verify_markers",
    "TrackingParams",
    "TrackingMarkerDetector",
]

_MOSAIC_GAP_PX = 8


@dataclass(frozen=True)
class MarkerDetections:
    """Markers found in one image.

    Attributes
    ----------
    ids : (N,) int64
        Marker ids, as detected (duplicates possible if the scene has them).
    corners_px : (N, 4, 2) float64
        Corner pixels on the distorted image, ArUco order.
    undistorted_px : (N, 4, 2) float64
        The same corners on the ideal pinhole image with the same ``K`` (equal to ``corners_px`` without
        intrinsics or distortion).
    full_frame : bool
        True when the whole image was searched at full resolution.
    """

    ids: np.ndarray
    corners_px: np.ndarray
    undistorted_px: np.ndarray
    full_frame: bool = True

    def __len__(self) -> int:
        return len(self.ids)

    @classmethod
    def empty(cls, *, full_frame: bool = True) -> "MarkerDetections":
        return cls(np.zeros(0, np.int64), np.zeros((0, 4, 2)), np.zeros((0, 4, 2)), full_frame)

    @classmethod
    def from_corners(cls, ids, corners_px, intrinsics: CameraIntrinsics | None, *,
                     full_frame: bool = True) -> "MarkerDetections":
        ids = np.asarray(ids, dtype=np.int64).reshape(-1)
        corners = np.asarray(corners_px, dtype=np.float64).reshape(len(ids), 4, 2)
        if intrinsics is None or len(ids) == 0:
            undistorted = corners.copy()
        else:
            undistorted = intrinsics.undistort_pixels(corners.reshape(-1, 2)).reshape(-1, 4, 2)
        return cls(ids, corners, undistorted, full_frame)

    def select(self, mask) -> "MarkerDetections":
        mask = np.asarray(mask)
        return MarkerDetections(self.ids[mask], self.corners_px[mask], self.undistorted_px[mask], self.full_frame)


def aruco_dictionary(name: str | int) -> cv2.aruco.Dictionary:
    """A predefined ArUco dictionary by its OpenCV name (``"DICT_4X4_50"``, ``"4X4_50"``) or enum value."""
    if isinstance(name, (int, np.integer)):
        return cv2.aruco.getPredefinedDictionary(int(name))
    key = str(name).upper()
    if not key.startswith("DICT_"):
        key = "DICT_" + key
    value = getattr(cv2.aruco, key, None)
    if not isinstance(value, int):
        raise ValueError(f"unknown ArUco dictionary {name!r}")
    return cv2.aruco.getPredefinedDictionary(value)


def make_aruco_detector(dictionary: str | int = "DICT_4X4_50",
                        parameters: Mapping[str, float | int] | None = None) -> cv2.aruco.ArucoDetector:
    """An ``ArucoDetector`` with ``cv2.aruco.DetectorParameters`` overridden by name.

    Parameters
    ----------
    dictionary : str or int
        See :func:`aruco_dictionary`.
    parameters : mapping, optional
        ``DetectorParameters`` attribute → value; the rest keep OpenCV's defaults.
    """
    detector_parameters = cv2.aruco.DetectorParameters()
    for key, value in (parameters or {}).items():
        if key.startswith("_") or not hasattr(detector_parameters, key):
            raise ValueError(f"unknown ArUco detector parameter {key!r}")
        try:
            setattr(detector_parameters, key, value)
        except (TypeError, cv2.error) as exc:
            raise ValueError(f"bad value {value!r} for ArUco detector parameter {key!r}: {exc}") from exc
    return cv2.aruco.ArucoDetector(aruco_dictionary(dictionary), detector_parameters)


def check_detector_parameters(dictionary: str | int = "DICT_4X4_50",
                              parameters: Mapping[str, float | int] | None = None) -> None:
    """Raise ``ValueError`` for what OpenCV would refuse only when detecting: unknown names, values of the wrong
    type, and values its detector asserts against (an adaptive threshold window below 3, a step of 0, …).

    Detecting one marker of ``dictionary`` runs every stage that checks a parameter, so a host can refuse the
    settings when it loads them instead of failing on every frame.
    """
    detector = make_aruco_detector(dictionary, parameters)
    codes = detector.getDictionary()
    side_px = 10 * (codes.markerSize + 2)
    image = np.full((2 * side_px, 2 * side_px), 255, np.uint8)
    image[side_px // 2:side_px // 2 + side_px, side_px // 2:side_px // 2 + side_px] = \
        cv2.aruco.generateImageMarker(codes, 0, side_px)
    try:
        detector.detectMarkers(image)
    except cv2.error as exc:
        raise ValueError(f"OpenCV's ArUco detector refuses {dict(parameters or {})}: "
                         f"{getattr(exc, 'err', exc)}") from None


def to_gray(image) -> np.ndarray:
    """8-bit grayscale view of a BGR (H, W, 3), BGRA (H, W, 4) or gray (H, W) / (H, W, 1) uint8 image."""
    image = np.asarray(image)
    code = _gray_code(image)
    if code is not None:
        return cv2.cvtColor(image, code)
    return image[:, :, 0] if image.ndim == 3 else image


_GRAY_FROM = {3: cv2.COLOR_BGR2GRAY, 4: cv2.COLOR_BGRA2GRAY}  # cvtColor codes by channel count
_CHANNELS = (1, *_GRAY_FROM)


def _gray_code(image: np.ndarray) -> int | None:
    """The ``cv2.cvtColor`` code that turns ``image`` gray (None: it is gray); ValueError for other layouts."""
    if image.dtype != np.uint8:
        raise ValueError(f"image must be uint8, got {image.dtype}")
    if image.ndim == 2 or (image.ndim == 3 and image.shape[2] == 1):
        return None
    if image.ndim == 3 and image.shape[2] in _GRAY_FROM:
        return _GRAY_FROM[image.shape[2]]
    raise ValueError(f"image must be (H, W), (H, W, 1), (H, W, 3) or (H, W, 4), got {image.shape}")


# Side k of a quadrilateral runs from corner k to corner _NEXT[k]; corner k joins sides _SIDES_AT[k] = (k - 1, k).
_NEXT = np.array([1, 2, 3, 0])
_SIDES_AT = np.array([[3, 0], [0, 1], [1, 2], [2, 3]])
_FLIP_Y = np.array([1.0, -1.0])  # with x and y swapped, (dx, dy) becomes (dy, -dx): a quarter turn


def refine_corners(image: np.ndarray, corners_px, *, search_px: float = 2.5, samples_per_side: int = 6,
                   min_contrast: float = 20.0) -> tuple[np.ndarray, np.ndarray]:
    """Sub-pixel corners as intersections of the marker's four outer edges.

    OpenCV's ``CORNER_REFINE_SUBPIX`` is biased on small, slightly blurred markers (measured: 0.15 to 0.35 px
    inwards in OpenCV 5.x, about 1 px outwards in 4.8), which makes every marker look smaller or larger, nearer or
    further. An edge's half-way point between black and white does not move under symmetric blur, so we locate the
    outer edge of the black border at ``samples_per_side`` places per side (the half-intensity crossing along the
    edge normal, linearly interpolated), fit a line to each side and intersect neighbouring lines.

    Parameters
    ----------
    image : (H, W[, C]) uint8
        Gray or BGR(A).
    corners_px : (N, 4, 2) float
        Detected corners, ArUco order, within about ``search_px / 2`` of the truth.
    search_px : float or (N,) float
        Half-length of the intensity profile across each edge. Keep it below a cell of the marker: a longer
        profile reaches the marker's inner cells or beyond its white margin.
    samples_per_side : int
    min_contrast : float
        Profiles with less grey-level range (occluded or washed-out edges) are ignored.

    Returns
    -------
    corners : (N, 4, 2) float64
        Refined corners; a marker whose edges could not all be measured keeps its input corners.
    refined : (N,) bool
    """
    corners = np.asarray(corners_px, dtype=np.float64).reshape(-1, 4, 2)
    if len(corners) == 0:
        return corners.copy(), np.zeros(0, bool)
    search = np.broadcast_to(np.asarray(search_px, dtype=np.float64), (len(corners),))
    refined, good, _ = _refine(image, corners, search, samples_per_side, min_contrast)
    return refined, good


@dataclass(frozen=True)
class _Profiles:
    """Where the intensity profiles of :func:`refine_corners` are taken, for one number of steps."""

    fractions: np.ndarray  # (S,) along each side
    offsets: np.ndarray  # (K,) across it, in units of the search length, -1 … 1
    before: np.ndarray  # (K,) offsets[k - 1] (NaN for k = 0)
    after: np.ndarray  # (K, K) bool: [j, k] = k > j
    step: float  # offsets[1] - offsets[0]


@functools.lru_cache(maxsize=16)
def _profiles(samples_per_side: int, steps: int) -> _Profiles:
    offsets = np.linspace(-1.0, 1.0, steps + 1)
    index = np.arange(steps + 1)
    profiles = _Profiles(np.linspace(0.15, 0.85, samples_per_side), offsets, np.concatenate([[np.nan], offsets[:-1]]),
                         index > index[:, None], float(offsets[1] - offsets[0]))
    for array in (profiles.fractions, profiles.offsets, profiles.before, profiles.after):
        array.setflags(write=False)
    return profiles


_BEFORE_AND_AT = np.array([-1, 0])  # a crossing's sample and the one before it


def _sides(corners: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Corners (2, N, 4) with x and y first (C order keeps numpy's loops long), the side vectors (2, N, 4) from
    corner k to corner k + 1 and their lengths (N, 4)."""
    xy = np.ascontiguousarray(corners.transpose(2, 0, 1))
    side = xy[:, :, _NEXT] - xy
    return xy, side, np.sqrt((side * side).sum(axis=0))


def _refine(image: np.ndarray, corners: np.ndarray, search: np.ndarray, samples_per_side: int,
            min_contrast: float, sides=None, longest: float | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`refine_corners` on (N ≥ 1, 4, 2) float64 corners and (N,) float64 ``search``; ``sides`` is
    :func:`_sides` of the corners and ``longest`` the largest search if the caller has them. Also returns how far
    each refined corner is from its input (N, 4) (NaN where the edges do not meet).

    It runs on every tracked marker of every frame, so it is written for few numpy calls on few arrays: x and y
    stacked on the first axis, profiles ordered (place along the side, marker, side) so that the line fits reduce
    over a leading axis, the sample positions computed straight into the float32 maps of a single ``cv2.remap``,
    the grey levels compared as integers.
    """
    n, per_side = len(corners), samples_per_side
    xy, side, length = _sides(corners) if sides is None else sides
    # Image y points down: a clockwise quad has positive area, Σ x dy - Σ y dx > 0, and outward normals (dy, -dx).
    area = (xy * side[::-1]).sum(axis=2)
    clockwise = area[0] > area[1]
    signed_length = np.maximum(length, 1e-9)
    if not clockwise.all():
        signed_length *= np.where(clockwise, 1.0, -1.0)[:, None]
    outward = side[::-1] / (signed_length * _FLIP_Y[:, None, None])  # (2, N, 4) unit normals
    steps = 2 * max(5, math.ceil(2 * (float(search.max()) if longest is None else longest)))
    count = steps + 1
    grid = _profiles(per_side, steps)
    centres = xy[:, None] + side[:, None] * grid.fractions[:, None, None]  # (2, S, N, 4): where profiles cross
    maps = np.empty((2, per_side, n, 4, count), np.float32)  # along each profile, profile after profile
    np.add(centres[..., None], (outward[..., None] * (search[:, None] * grid.offsets)[:, None])[:, None], out=maps)
    along = _samples(image, maps[0].reshape(1, -1), maps[1].reshape(1, -1), cv2.BORDER_REPLICATE).reshape(-1, count)
    across = np.ascontiguousarray(along.T)  # (K, S·N·4): numpy reduces fast over a leading axis
    low, high = across.min(axis=0), across.max(axis=0)
    level2 = low + high.astype(np.int16)  # twice the half level
    # First crossing of the half level going outwards from the darkest sample: black border to white margin.
    darkest = (along == low[:, None]).argmax(axis=1)  # the first of the darkest
    above = np.multiply(along, 2, dtype=np.int16) >= level2[:, None]  # v >= ceil(level2 / 2), as 2 v is even
    above &= grid.after[darkest]
    crossing = above.argmax(axis=1)  # 0: none (no sample up to the darkest is past it)
    ok = (crossing > 0) & (high - low >= min_contrast)
    i1 = np.maximum(crossing, 1)
    # The samples before and at each crossing, from the flat (S·N·4, K) values.
    v0, v1 = along.ravel()[(np.arange(0, along.size, count) + i1)[:, None] + _BEFORE_AND_AT].astype(np.float64).T
    # Where a crossing was found, v0 < half level <= v1: t lies in (0, 1]. Elsewhere t only has to be finite.
    t = (0.5 * level2 - v0) / np.maximum(v1 - v0, 1.0)
    shift = (grid.before[i1] + t * grid.step).reshape(per_side, n, 4) * search[:, None]
    edges = centres + outward[:, None] * shift  # (2, S, N, 4)
    lines, fitted = _fit_lines(edges.reshape(2, per_side, -1), ok.reshape(per_side, -1))
    lines = lines.reshape(n, 4, 3)
    refined = _intersect(lines[:, _SIDES_AT])
    moved = refined - corners
    distance = np.sqrt((moved * moved).sum(axis=2))
    # Each edge may move by up to search_px across itself, so a corner by up to about twice that (NaN fails too).
    good = (fitted.reshape(n, 4) & (distance <= 2 * search[:, None])).all(axis=1)
    if good.all():
        return refined, good, distance
    return np.where(good[:, None, None], refined, corners), good, distance


def sample_gray(image: np.ndarray, xy, *, border: int = cv2.BORDER_CONSTANT) -> np.ndarray:
    """Grey levels (…) float64 at sub-pixel points ``xy`` (…, 2), bilinear; BGR(A) converted at the samples only.

    Converting a whole 1080p frame to gray costs more than everything done with the few thousand samples
    tracking needs.
    """
    xy = np.asarray(xy)
    flat = xy.reshape(-1, 2).astype(np.float32)
    values = _samples(image, flat[:, 0].reshape(1, -1), flat[:, 1].reshape(1, -1), border)
    return values.astype(np.float64).reshape(xy.shape[:-1])


#: cv2.remap refuses maps of SHRT_MAX columns or more (error -215): longer sample rows are folded into several rows.
_MAX_REMAP_COLS = 16384


def _samples(image: np.ndarray, map_x: np.ndarray, map_y: np.ndarray, border: int) -> np.ndarray:
    """Bilinear grey levels (P,) uint8 at the points of the (1, P) float32 maps."""
    count = map_x.size
    if count > _MAX_REMAP_COLS:  # each output pixel depends on its own map entry only: the layout changes nothing
        rows = -(-count // _MAX_REMAP_COLS)
        pad = np.full(rows * _MAX_REMAP_COLS - count, -1.0, np.float32)  # outside the image: sampled, then dropped
        map_x = np.concatenate([map_x.reshape(-1), pad]).reshape(rows, _MAX_REMAP_COLS)
        map_y = np.concatenate([map_y.reshape(-1), pad]).reshape(rows, _MAX_REMAP_COLS)
    values = cv2.remap(image, map_x, map_y, cv2.INTER_LINEAR, borderMode=border, borderValue=0)
    if values.ndim == 3:  # (rows, P, C): the samples as an image
        code = _GRAY_FROM.get(values.shape[2])
        values = to_gray(values) if code is None else cv2.cvtColor(values, code)
    return values.reshape(-1)[:count]


def _fit_lines(xy: np.ndarray, ok: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Total-least-squares lines ``a x + b y = c`` with ``a² + b² = 1`` through the ok points of each side, refitted
    once without points more than 0.5 px off.

    Parameters
    ----------
    xy : (2, S, L) float64
        The points of L sides, S each.
    ok : (S, L) bool

    Returns
    -------
    lines : (L, 3) float64
        ``a, b, c``.
    fitted : (L,) bool
        Whether the side kept 3 points.
    """
    if ok.all():
        lines, residual = _fit_once(xy, None)
        if np.abs(residual).max() <= 0.5:  # a refit would give the same lines
            return lines, np.full(xy.shape[2], xy.shape[1] >= 3)
        kept = np.abs(residual) <= 0.5
    else:
        lines, residual = _fit_once(xy, ok)
        kept = ok & (np.abs(residual) <= 0.5)
        if np.count_nonzero(kept) == np.count_nonzero(ok):  # kept ⊆ ok: a refit would give the same lines
            return lines, np.count_nonzero(ok, axis=0) >= 3
    lines, residual = _fit_once(xy, kept)
    return lines, np.count_nonzero(ok & (np.abs(residual) <= 0.5), axis=0) >= 3


def _fit_once(xy: np.ndarray, used: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """Lines (L, 3) through the ``used`` points (None: all) and the signed distances (S, L) of all points."""
    if used is None:  # weights of 1 would change none of the sums below
        mean = xy.sum(axis=1) / xy.shape[1]  # (2, L)
        d = xy - mean[:, None]
        moments = (d[:, None] * d).sum(axis=2)  # (2, 2, L): sxx, sxy / syx, syy
    else:
        weights = used.astype(np.float64)
        mean = (weights * xy).sum(axis=1) / np.maximum(weights.sum(axis=0), 1e-12)
        d = xy - mean[:, None]
        moments = ((weights * d)[:, None] * d).sum(axis=2)
    # The line runs along the scatter's major axis; its normal is the minor one.
    angle = 0.5 * np.arctan2(2.0 * moments[0, 1], moments[0, 0] - moments[1, 1])
    lines = np.empty((len(angle), 3))
    a, b, c = lines.T
    np.negative(np.sin(angle), out=a)
    np.cos(angle, out=b)
    np.add(a * mean[0], b * mean[1], out=c)
    return lines, a * d[0] + b * d[1]


def _intersect(pairs: np.ndarray) -> np.ndarray:
    """Points (…, 2) where two lines ``a x + b y = c`` meet, given as (…, 2, 3) rows ``a, b, c`` (NaN where near
    parallel).

    By LAPACK's LU solve, as ``np.linalg.solve`` does it for one pair, not by Cramer's rule: Cramer's rule differs in
    the last bits, and a localiser's closed loop (pose, prediction, float32 profile positions) turns such
    differences into visible ones within a few hundred frames.
    """
    normals = pairs[..., :2]
    safe = np.abs(normals[..., 0, 0] * normals[..., 1, 1] - normals[..., 0, 1] * normals[..., 1, 0]) > 1e-9
    if safe.all():
        return np.linalg.solve(normals, pairs[..., 2:])[..., 0]
    points = np.linalg.solve(np.where(safe[..., None, None], normals, np.eye(2)), pairs[..., 2:])[..., 0]
    return np.where(safe[..., None], points, np.nan)


def _unpack(corners, ids) -> tuple[np.ndarray, np.ndarray]:
    if ids is None or len(ids) == 0:
        return np.zeros(0, np.int64), np.zeros((0, 4, 2))
    return (np.asarray(ids, dtype=np.int64).reshape(-1),
            np.asarray(corners, dtype=np.float64).reshape(-1, 4, 2))


def detect_markers(image, detector: cv2.aruco.ArucoDetector, intrinsics: CameraIntrinsics | None = None, *,
                   refine: bool = True) -> MarkerDetections:
    """Detect markers in the whole image.

    Parameters
    ----------
    image : (H, W[, C]) uint8
        Distorted colour (BGR) or gray image.
    detector : cv2.aruco.ArucoDetector
    intrinsics : CameraIntrinsics, optional
        Used to undistort the corners; must match the image size.
    refine : bool
        Refine the corners on the marker edges (:func:`refine_corners`).
    """
    gray = to_gray(image)
    if intrinsics is not None:
        intrinsics.check_image(gray)
    corners, ids, _ = detector.detectMarkers(gray)
    ids, corners = _unpack(corners, ids)
    if refine:
        corners, _ = refine_corners(gray, corners)
    return MarkerDetections.from_corners(ids, corners, intrinsics, full_frame=True)


def regions_around(corners_px, image_size: tuple[int, int], *, padding_px: float = 16.0,
                   padding_fraction: float = 0.5) -> np.ndarray:
    """Padded, clipped, merged boxes around quadrilaterals.

    Parameters
    ----------
    corners_px : (M, 4, 2) float
        Expected corner pixels; rows with any non-finite value are skipped.
    image_size : (width, height)
    padding_px, padding_fraction : float
        Each box grows by ``padding_px + padding_fraction * side`` on every side, ``side`` being the larger
        extent of the quadrilateral: room for motion between frames and for the marker's white margin.

    Returns
    -------
    (K, 4) int64
        Boxes ``(x0, y0, x1, y1)``, end-exclusive, overlapping boxes merged into their union.
    """
    corners = np.asarray(corners_px, dtype=np.float64).reshape(-1, 4, 2)
    corners = corners[np.all(np.isfinite(corners), axis=(1, 2))]
    width, height = image_size
    if len(corners) == 0:
        return np.zeros((0, 4), np.int64)
    low, high = corners.min(axis=1), corners.max(axis=1)
    pad = padding_px + padding_fraction * (high - low).max(axis=1, keepdims=True)
    low = np.floor(low - pad)
    high = np.ceil(high + pad) + 1
    boxes = np.column_stack([low, high])
    boxes[:, [0, 2]] = np.clip(boxes[:, [0, 2]], 0, width)
    boxes[:, [1, 3]] = np.clip(boxes[:, [1, 3]], 0, height)
    boxes = boxes[(boxes[:, 2] > boxes[:, 0]) & (boxes[:, 3] > boxes[:, 1])].astype(np.int64)
    return _merge_boxes(boxes)


def _merge_boxes(boxes: np.ndarray) -> np.ndarray:
    boxes = [list(b) for b in boxes]
    merged = True
    while merged and len(boxes) > 1:
        merged = False
        out: list[list[int]] = []
        for box in boxes:
            for other in out:
                if box[0] < other[2] and other[0] < box[2] and box[1] < other[3] and other[1] < box[3]:
                    other[:] = [min(box[0], other[0]), min(box[1], other[1]),
                                max(box[2], other[2]), max(box[3], other[3])]
                    merged = True
                    break
            else:
                out.append(box)
        boxes = out
    return np.array(boxes, dtype=np.int64).reshape(-1, 4)


def _pack(sizes: np.ndarray, max_width: int) -> tuple[np.ndarray, int, int]:
    """Shelf-pack (w, h) rectangles: their top-left offsets in a canvas, and the canvas size."""
    order = np.argsort(-sizes[:, 1], kind="stable")
    offsets = np.zeros((len(sizes), 2), np.int64)
    x = y = shelf = 0
    canvas_width = 0
    for i in order:
        w, h = sizes[i]
        if x > 0 and x + w + _MOSAIC_GAP_PX > max_width:
            x, y, shelf = 0, y + shelf + _MOSAIC_GAP_PX, 0
        offsets[i] = (x + _MOSAIC_GAP_PX, y + _MOSAIC_GAP_PX)
        x += w + _MOSAIC_GAP_PX
        shelf = max(shelf, h)
        canvas_width = max(canvas_width, x + _MOSAIC_GAP_PX)
    return offsets, canvas_width, y + shelf + 2 * _MOSAIC_GAP_PX


def _mosaic_width(sizes: np.ndarray) -> int:
    # Squarish: shelves of similar heights then waste little, and the blank canvas is scanned too.
    padded = sizes + _MOSAIC_GAP_PX
    return int(max(padded[:, 0].max() + _MOSAIC_GAP_PX, np.ceil(1.15 * np.sqrt(np.prod(padded, axis=1).sum()))))


def detect_markers_in_regions(image: np.ndarray, detector: cv2.aruco.ArucoDetector, boxes: np.ndarray, *,
                              refine: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Detect markers inside boxes of one image with a single detector call.

    The crops are packed into a mosaic separated by blank gaps (only the mosaic is converted to gray); each
    detection maps back to the crop its centre falls in. Markers cut by a box edge are not found: pad the boxes
    (:func:`regions_around`).

    Parameters
    ----------
    image : (H, W[, C]) uint8
        BGR, BGRA or gray.
    detector : cv2.aruco.ArucoDetector
    boxes : (K, 4) int
        ``(x0, y0, x1, y1)``, end-exclusive, inside the image.
    refine : bool
        Refine the corners on the marker edges (:func:`refine_corners`).

    Returns
    -------
    ids : (N,) int64
    corners_px : (N, 4, 2) float64
        Corner pixels in ``image`` coordinates.
    """
    boxes = np.asarray(boxes, dtype=np.int64).reshape(-1, 4)
    if len(boxes) == 0:
        return _unpack(None, None)
    sizes = np.column_stack([boxes[:, 2] - boxes[:, 0], boxes[:, 3] - boxes[:, 1]])
    offsets, canvas_w, canvas_h = _pack(sizes, _mosaic_width(sizes))
    canvas = np.full((canvas_h, canvas_w) + image.shape[2:], 255, np.uint8)
    for (x0, y0, x1, y1), (ox, oy) in zip(boxes, offsets):
        canvas[oy:oy + y1 - y0, ox:ox + x1 - x0] = image[y0:y1, x0:x1]
    canvas = to_gray(canvas)
    corners, ids, _ = detector.detectMarkers(canvas)
    ids, corners = _unpack(corners, ids)
    if len(ids) == 0:
        return ids, corners
    if refine:
        corners, _ = refine_corners(canvas, corners)
    centres = corners.mean(axis=1)
    inside = ((centres[:, None, 0] >= offsets[None, :, 0]) & (centres[:, None, 0] < offsets[None, :, 0] + sizes[:, 0])
              & (centres[:, None, 1] >= offsets[None, :, 1]) & (centres[:, None, 1] < offsets[None, :, 1] + sizes[:, 1]))
    found = inside.any(axis=1)
    crop = inside.argmax(axis=1)
    shift = (boxes[crop, :2] - offsets[crop]).astype(np.float64)
    return ids[found], (corners + shift[:, None, :])[found]


def dictionary_codes(dictionary: cv2.aruco.Dictionary) -> np.ndarray:
    """Every marker of a dictionary as cells (K, n + 2, n + 2) bool with the one-cell black border, True = white,
    in the printed orientation (top-left cell first)."""
    cells = dictionary.markerSize + 2
    count = dictionary.bytesList.shape[0]
    return np.array([cv2.aruco.generateImageMarker(dictionary, i, cells, borderBits=1) > 127 for i in range(count)])


def verify_markers(image: np.ndarray, ids, corners_px, codes: np.ndarray, *, min_contrast: float = 30.0,
                   max_bit_errors: int = 0) -> np.ndarray:
    """Does each quadrilateral show the marker it is said to be, in that corner order?

    The cell centres are sampled through the quadrilateral (:func:`quad_lattice`), split at the midpoint between
    the mean of the cells that should be black and of those that should be white, and compared with the
    marker's code. A quadrilateral that is not on a marker, on another marker or turned by 90° fails.

    Parameters
    ----------
    image : (H, W[, C]) uint8
        Gray or BGR(A).
    ids : (N,) int
    corners_px : (N, 4, 2) float
        ArUco corner order.
    codes : (K, n + 2, n + 2) bool
        :func:`dictionary_codes` of the dictionary.
    min_contrast : float
        Least grey-level difference between the black and the white cells.
    max_bit_errors : int
        Cells allowed to disagree with the code.

    Returns
    -------
    (N,) bool
    """
    ids = np.asarray(ids, dtype=np.int64).reshape(-1)
    corners = np.asarray(corners_px, dtype=np.float64).reshape(len(ids), 4, 2)
    if len(ids) == 0:
        return np.zeros(0, bool)
    finite = np.isfinite(corners).reshape(len(ids), 8).all(axis=1)
    if not finite.all():
        corners = np.where(finite[:, None, None], corners, -1e6)  # sampled outside the image: fails
    return finite & _verify(image, ids, corners, _Codebook.of(codes), min_contrast, max_bit_errors)


@dataclass(frozen=True)
class _Codebook:
    """A dictionary's codes as :func:`verify_markers` uses them."""

    cells: int
    white: np.ndarray  # (K, cells²) bool, row by row
    counts: np.ndarray  # (K, 2) float64: white cells, black cells
    _rows: dict = field(default_factory=dict, compare=False, repr=False)  # see rows()

    @classmethod
    def of(cls, codes: np.ndarray) -> "_Codebook":
        white = np.asarray(codes, dtype=bool).reshape(len(codes), -1)
        count = white.sum(axis=1)
        return cls(codes.shape[1], white, np.column_stack([count, white.shape[1] - count]).astype(np.float64))

    def rows(self, ids: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The white cells (N, cells²) bool, black cells and counts (N, 2) of known ids (N,) int64, read-only: a
        tracker asks for the same ids frame after frame."""
        key = ids.tobytes()
        rows = self._rows.get(key)
        if rows is None:
            if len(self._rows) >= 64:
                self._rows.clear()
            white = self.white[ids]
            rows = (white, ~white, self.counts[ids])
            for array in rows:
                array.setflags(write=False)
            self._rows[key] = rows
        return rows


def _verify(image: np.ndarray, ids: np.ndarray, corners: np.ndarray, book: _Codebook, min_contrast: float,
            max_bit_errors: int) -> np.ndarray:
    """:func:`verify_markers` on (N ≥ 1,) int64 ids and (N, 4, 2) finite float64 corners."""
    n = len(ids)
    id_list = ids.tolist()
    all_known = min(id_list) >= 0 and max(id_list) < len(book.white)
    if not all_known:
        known = ids.view(np.uint64) < len(book.white)  # negative ids wrap around to huge ones
        ids = np.where(known, ids, 0)
    points = (quad_lattice(book.cells) @ corners).transpose(2, 0, 1).astype(np.float32, order="C")  # (2, N, C²)
    values = _samples(image, points[0].reshape(1, -1), points[1].reshape(1, -1), cv2.BORDER_CONSTANT).reshape(n, -1)
    white_cells, black_cells, counts = book.rows(ids)
    # Sums of grey levels are integers: exact in any order.
    white = np.add.reduce(values, axis=1, where=white_cells) / counts[:, 0]
    black = np.add.reduce(values, axis=1, where=black_cells) / counts[:, 1]
    errors = np.add.reduce((values > 0.5 * (white + black)[:, None]) != white_cells, axis=1)
    good = (white - black >= min_contrast) & (errors <= max_bit_errors)
    return good if all_known else known & good


@functools.lru_cache(maxsize=16)
def quad_lattice(count: int, scale: float = 1.0) -> np.ndarray:
    """Bilinear weights (count², 4) of the cell centres of a count × count grid over a quadrilateral.

    ``weights @ corners`` with corners (…, 4, 2) in ArUco order (TL, TR, BR, BL) gives the points (…, count², 2),
    row by row from the top-left cell; ``scale`` shrinks (< 1) or grows the grid about the centre. Within one
    marker the perspective is negligible, so bilinear stands in for the homography.
    """
    t = ((np.arange(count) + 0.5) / count - 0.5) * scale + 0.5
    u, v = np.meshgrid(t, t)
    u, v = u.ravel(), v.ravel()
    weights = np.stack([(1 - u) * (1 - v), u * (1 - v), u * v, (1 - u) * v], axis=1)
    weights.setflags(write=False)
    return weights


@dataclass(frozen=True)
class TrackingParams:
    """How :class:`TrackingMarkerDetector` spends its time.

    Attributes
    ----------
    track_search_px : float
        How far from its expected place a marker's edges are looked for when tracking it (then refined again
        within 2.5 px): the prediction error the tracker absorbs without running the detector.
    padding_px, padding_fraction : float
        Search margin of the detector around expected markers that tracking lost (see :func:`regions_around`).
    discovery_grid : (rows, cols)
        The frame is split into this many tiles; one is scanned per call, so every part of the frame is searched
        once every ``rows * cols`` frames for markers nothing predicted. (0, 0) turns discovery off.
    discovery_scale : float
        Tiles are scanned at this scale (≤ 1) and what they find is refined at full resolution: a marker new to
        the view needs to be found once, not measured.
    discovery_every : int
        Scan a tile on every n-th call only: the scan has a fixed cost that small tiles do not amortise. The whole
        frame is covered every ``rows * cols * discovery_every`` frames (1.5 s at 30 FPS by default).
    memory_frames : int
        A marker not found is still looked for where it was last seen during this many frames.
    lost_retry_max_frames : int
        An expected marker that tracking and the detector both missed is searched for by the detector again after
        1, 2, 4 … frames, at most this many (1: every frame). A marker covered by an object stays expected from the
        pose in every frame; searching for it every frame cost a fifth of the tracking path on the pick-and-place
        recording. Markers coming back into view are found by tracking or by the discovery tiles meanwhile.
    min_found_fraction : float
        If fewer than this fraction of the expected markers are found (or none at all), the whole frame is
        scanned in the same call.
    refine_corners : bool
        Refine detected corners on the marker edges (:func:`refine_corners`).
    search_last_seen : bool
        A lost marker that the caller expected elsewhere is searched for where it was last seen too: a prediction
        that overshoots a fast head turn is wrong by more than the region's padding.
    """

    track_search_px: float = 5.0
    padding_px: float = 8.0
    padding_fraction: float = 0.5
    discovery_grid: tuple[int, int] = (5, 3)
    discovery_scale: float = 0.5
    discovery_every: int = 3
    memory_frames: int = 15
    lost_retry_max_frames: int = 8
    min_found_fraction: float = 0.3
    refine_corners: bool = True
    search_last_seen: bool = True

    def __post_init__(self):
        if not self.track_search_px > 0:
            raise ValueError(f"track_search_px must be positive, got {self.track_search_px}")
        if self.padding_px < 0 or self.padding_fraction < 0:
            raise ValueError(f"padding must be non-negative, got {self.padding_px}, {self.padding_fraction}")
        grid = tuple(self.discovery_grid)
        if len(grid) != 2 or not all(isinstance(n, int) and n >= 0 for n in grid) or (0 in grid and grid != (0, 0)):
            raise ValueError(f"discovery_grid must be two positive integers or (0, 0), got {self.discovery_grid!r}")
        object.__setattr__(self, "discovery_grid", grid)
        if not 0.2 <= self.discovery_scale <= 1.0:
            raise ValueError(f"discovery_scale must be in [0.2, 1], got {self.discovery_scale}")
        if not isinstance(self.discovery_every, int) or self.discovery_every < 1:
            raise ValueError(f"discovery_every must be a positive integer, got {self.discovery_every!r}")
        if not isinstance(self.memory_frames, int) or self.memory_frames < 0:
            raise ValueError(f"memory_frames must be a non-negative integer, got {self.memory_frames!r}")
        if not isinstance(self.lost_retry_max_frames, int) or self.lost_retry_max_frames < 1:
            raise ValueError(f"lost_retry_max_frames must be a positive integer, got {self.lost_retry_max_frames!r}")
        if not 0.0 <= self.min_found_fraction <= 1.0:
            raise ValueError(f"min_found_fraction must be in [0, 1], got {self.min_found_fraction}")


@dataclass
class _TrackState:
    ids: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))  # last seen markers…
    corners_px: np.ndarray = field(default_factory=lambda: np.zeros((0, 4, 2)))  # …where…
    age: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))  # …and how many frames ago
    centres_px: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))  # the corners' means
    tile: int = 0
    calls: int = 0
    frames: int = 0
    misses: dict = field(default_factory=dict)  # id → (failed region searches in a row, frame of the next one)


class TrackingMarkerDetector:
    """Marker detection that follows the markers it expects and scans the rest of the frame a tile at a time.

    Per call: every expected marker (given by the caller, e.g. the marker map projected with a predicted pose,
    or remembered from recent frames) is tracked: its edges are located near the expected corners and its
    cells are checked against its code (:func:`verify_markers`). Only markers that fail that go to the ArUco
    detector, in padded regions around them packed into one mosaic (:func:`detect_markers_in_regions`). One
    tile of the frame is scanned for markers nobody expected. If too few expected markers are found, the whole
    frame is scanned instead.

    Parameters
    ----------
    intrinsics : CameraIntrinsics
        Of the images to come (their size is checked).
    dictionary : str or int
        ArUco dictionary.
    detector_parameters : mapping, optional
        ``DetectorParameters`` overrides (see :func:`make_aruco_detector`).
    params : TrackingParams
    """

    def __init__(self, intrinsics: CameraIntrinsics, *, dictionary: str | int = "DICT_4X4_50",
                 detector_parameters: Mapping[str, float | int] | None = None,
                 params: TrackingParams = TrackingParams()):
        self.intrinsics = intrinsics
        self.params = params
        self.detector = make_aruco_detector(dictionary, detector_parameters)
        self.codes = dictionary_codes(self.detector.getDictionary())
        self._codebook = _Codebook.of(self.codes)
        self._distorted = intrinsics.has_distortion
        self._image_shape = (intrinsics.height, intrinsics.width)
        self._cells = self.codes.shape[1]
        # Regions are small: keep the full frame's minimum marker perimeter in pixels, not relative to the region,
        # so they neither find smaller markers than a full scan would nor chase tiny candidates.
        self._min_perimeter_px = self.detector.getDetectorParameters().minMarkerPerimeterRate * max(intrinsics.size)
        self._region_detector = make_aruco_detector(dictionary, detector_parameters)
        self._discovery_detector = make_aruco_detector(dictionary, detector_parameters)
        # Discovery looks for new markers, not for every marker on every pass: one threshold window, the middle
        # of the full scan's range at the tiles' scale.
        full = self.detector.getDetectorParameters()
        parameters = self._discovery_detector.getDetectorParameters()
        middle = 0.5 * (full.adaptiveThreshWinSizeMin + full.adaptiveThreshWinSizeMax) * params.discovery_scale
        parameters.adaptiveThreshWinSizeMin = parameters.adaptiveThreshWinSizeMax = max(3, int(round(middle)) | 1)
        self._discovery_detector.setDetectorParameters(parameters)
        self._state = _TrackState()

    def reset(self) -> None:
        """Forget the past (the next call scans the whole frame unless told where to look)."""
        self._state = _TrackState()

    def detect(self, image, expected_ids=None, expected_corners_px=None) -> MarkerDetections:
        """Markers in ``image``.

        Parameters
        ----------
        image : (H, W[, C]) uint8
            The distorted colour image (BGR) or its gray version, at the intrinsics' size.
        expected_ids : (M,) int, optional
        expected_corners_px : (M, 4, 2) float, optional
            Markers expected in this frame and where (distorted pixels, ArUco order), e.g. the marker map projected
            with a predicted pose; rows with non-finite corners are ignored. Markers seen in recent frames are
            expected too.
        """
        image = np.asarray(image)
        shape = image.shape
        if not (image.dtype == np.uint8 and shape[:2] == self._image_shape
                and (len(shape) == 2 or (len(shape) == 3 and shape[2] in _CHANNELS))):
            _gray_code(image)  # raise for the wrong dtype or channels without converting the whole frame…
            self.intrinsics.check_image(image)  # …or for the wrong size
        ids, corners, expected_count = self._expected(expected_ids, expected_corners_px)
        if len(ids) == 0:
            return self._remember(self._full_frame(image))
        self._state.frames += 1
        found_ids, found_corners, lost = self._track(image, ids, corners)
        if lost is not None:
            search = lost & self._search_due(ids)
            if search.any():
                boxes = regions_around(self._search_places(ids[search], corners[search]), self.intrinsics.size,
                                       padding_px=self.params.padding_px,
                                       padding_fraction=self.params.padding_fraction)
                more_ids, more_corners = self._detect(image, boxes)
                new = ~_near_any(more_corners, found_corners)
                found_ids = np.concatenate([found_ids, more_ids[new]])
                found_corners = np.concatenate([found_corners, more_corners[new]])
            self._count_misses(ids[search], found_ids)
        if len(found_ids) == 0 or len(found_ids) < self.params.min_found_fraction * expected_count:
            return self._remember(self._full_frame(image))
        found_ids, found_corners = self._add_discoveries(image, found_ids, found_corners)
        return self._remember(self._tracked(found_ids, found_corners))

    # --- steps -------------------------------------------------------------------------------------

    def _expected(self, expected_ids, expected_corners_px) -> tuple[np.ndarray, np.ndarray, int]:
        """Expected markers (the caller's, then remembered ones the caller did not mention) and how many of them
        should be found: the caller's and those seen in the previous frame."""
        if expected_ids is None:
            ids, corners = np.zeros(0, np.int64), np.zeros((0, 4, 2))
        else:
            ids = np.asarray(expected_ids, dtype=np.int64).reshape(-1)
            corners = np.asarray(expected_corners_px, dtype=np.float64).reshape(len(ids), 4, 2)
            if not math.isfinite(corners.sum()):  # a sum of finite values may overflow: then the rows decide
                keep = np.isfinite(corners).reshape(len(ids), 8).all(axis=1)
                ids, corners = ids[keep], corners[keep]
        state = self._state
        if len(state.ids) == 0:
            return ids, corners, len(ids)
        given = set(ids.tolist())
        remembered = [i not in given for i in state.ids.tolist()]
        if not any(remembered):  # the usual frame: the caller expects every marker we remember
            return ids, corners, len(ids)
        remembered = np.array(remembered)
        count = len(ids) + int(np.count_nonzero(remembered & (state.age == 0)))
        return (np.concatenate([ids, state.ids[remembered]]),
                np.concatenate([corners, state.corners_px[remembered]]), count)

    def _search_places(self, ids: np.ndarray, corners: np.ndarray) -> np.ndarray:
        """Where to look for lost markers: their expected corners and, for those seen recently, where they were last
        seen too. A prediction that overshoots a fast head turn is wrong by more than the region's padding, while
        the last place is wrong by one frame's motion."""
        state = self._state
        if len(state.ids) == 0 or not self.params.search_last_seen:
            return corners
        row_of = {marker_id: row for row, marker_id in enumerate(state.ids.tolist())}
        rows = [row_of[i] for i in ids.tolist() if i in row_of]
        return np.concatenate([corners, state.corners_px[rows]]) if rows else corners

    def _search_due(self, ids: np.ndarray) -> np.ndarray:
        """Which expected markers the detector may look for in this frame (not backed off after misses)."""
        misses, frame = self._state.misses, self._state.frames
        if not misses:
            return np.ones(len(ids), bool)
        return np.array([misses.get(i, (0, 0))[1] <= frame for i in ids.tolist()], dtype=bool)

    def _count_misses(self, searched_ids: np.ndarray, found_ids: np.ndarray) -> None:
        misses, frame, limit = self._state.misses, self._state.frames, self.params.lost_retry_max_frames
        found = set(found_ids.tolist())
        for i in found & misses.keys():
            del misses[i]
        for i in set(searched_ids.tolist()) - found:
            count = misses.get(i, (0, 0))[0] + 1
            misses[i] = (count, frame + min(1 << (count - 1), limit))

    def _track(self, image, ids, corners):
        sides = _sides(corners)
        cells, cap = self._cells, self.params.track_search_px
        search = [min(max(0.9 * (side / cells), 1.5), cap) for side in sides[2].min(axis=1).tolist()]
        tracked, ok, moved = _refine(image, corners, np.array(search), 6, 20.0, sides, max(search))
        # Profiles taken across a badly predicted edge measure it less well: measure again where it moved.
        again = ok & (moved.max(axis=1) > 1.0)
        if again.any():
            tracked[again], ok[again], _ = _refine(image, tracked[again], np.full(np.count_nonzero(again), 2.5), 6,
                                                   20.0)
        verified = ok & _verify(image, ids, tracked, self._codebook, 30.0, 0)
        if verified.all():  # the usual frame; the ids may be the caller's array
            return ids.copy(), tracked, None
        return ids[verified], tracked[verified], ~verified

    def _detect(self, image: np.ndarray, boxes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if len(boxes) == 0:
            return _unpack(None, None)
        parameters = self._region_detector.getDetectorParameters()
        # The rate is relative to the mosaic's larger side, only known after packing; an estimate within a few per
        # cent is enough.
        parameters.minMarkerPerimeterRate = self._min_perimeter_px / _mosaic_width(boxes[:, 2:] - boxes[:, :2])
        self._region_detector.setDetectorParameters(parameters)
        return detect_markers_in_regions(image, self._region_detector, boxes, refine=self.params.refine_corners)

    def _tracked(self, ids: np.ndarray, corners: np.ndarray) -> MarkerDetections:
        """:meth:`MarkerDetections.from_corners` for (N,) int64 ids and (N, 4, 2) float64 corners of this camera."""
        if self._distorted and len(ids):
            undistorted = _undistort_points(corners.reshape(-1, 1, 2), self.intrinsics.K, self.intrinsics.D)
            return MarkerDetections(ids, corners, undistorted.reshape(-1, 4, 2), full_frame=False)
        return MarkerDetections(ids, corners, corners.copy(), full_frame=False)

    def _full_frame(self, image: np.ndarray) -> MarkerDetections:
        self._state.tile = 0
        return detect_markers(image, self.detector, self.intrinsics, refine=self.params.refine_corners)

    def _add_discoveries(self, image, ids, corners):
        rows, cols = self.params.discovery_grid
        self._state.calls += 1
        if rows == 0 or self._state.calls % self.params.discovery_every:
            return ids, corners
        height, width = image.shape[:2]
        tile = self._state.tile % (rows * cols)
        self._state.tile = tile + 1
        row, col = divmod(tile, cols)
        # Tiles reach into their neighbours below and to the right by more than the largest marker seen, so every
        # marker lies whole inside one of them.
        overlap = math.ceil(max(32.0, 1.5 * float((corners.max(axis=1) - corners.min(axis=1)).max(initial=0.0))))
        x0, y0 = col * width // cols, row * height // rows
        x1, y1 = min(width, (col + 1) * width // cols + overlap), min(height, (row + 1) * height // rows + overlap)
        scale = self.params.discovery_scale
        crop = to_gray(image[y0:y1, x0:x1])
        crop = cv2.resize(crop, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA) if scale < 1 else crop.copy()
        # Markers already found are painted over: the detector would only find them again.
        centres = corners.sum(axis=1, keepdims=True) / 4  # the mean, without np.mean's overhead
        grown = np.rint((centres + 1.3 * (corners - centres) - (x0, y0) + 0.5) * scale - 0.5).astype(np.int32)
        inside = (grown.max(axis=1) >= 0).all(axis=1) & (grown.min(axis=1) < crop.shape[::-1]).all(axis=1)
        for quad in grown[inside]:
            cv2.fillConvexPoly(crop, quad, 255)
        parameters = self._discovery_detector.getDetectorParameters()
        parameters.minMarkerPerimeterRate = self._min_perimeter_px * scale / max(crop.shape)
        self._discovery_detector.setDetectorParameters(parameters)
        found_corners, found_ids, _ = self._discovery_detector.detectMarkers(crop)
        found_ids, found_corners = _unpack(found_corners, found_ids)
        if len(found_ids) == 0:
            return ids, corners
        found_corners = (found_corners + 0.5) / scale - 0.5 + (x0, y0)
        new = ~_near_any(found_corners, corners)
        found_ids, found_corners = found_ids[new], found_corners[new]
        if self.params.refine_corners and len(found_ids):
            found_corners = _refine(image, found_corners, np.full(len(found_ids), max(2.5, 1.0 / scale)), 6, 20.0)[0]
        return np.concatenate([ids, found_ids]), np.concatenate([corners, found_corners])

    def _remember(self, detections: MarkerDetections) -> MarkerDetections:
        state = self._state
        centres = detections.corners_px.sum(axis=1) / 4  # the mean, without np.mean's overhead
        missing = state.age < self.params.memory_frames
        if len(centres) and missing.any():
            missing = self._not_found_again(missing, detections, centres)
        if missing is None or not missing.any():  # the usual frame: every marker remembered was found again
            state.ids, state.corners_px = detections.ids.copy(), detections.corners_px.copy()
            state.centres_px, state.age = centres, np.zeros(len(centres), np.int64)
            return detections
        state.ids = np.concatenate([detections.ids, state.ids[missing]])
        state.corners_px = np.concatenate([detections.corners_px, state.corners_px[missing]])
        state.centres_px = np.concatenate([centres, state.centres_px[missing]])
        state.age = np.concatenate([np.zeros(len(centres), np.int64), state.age[missing] + 1])
        return detections

    def _not_found_again(self, candidates: np.ndarray, detections: MarkerDetections,
                         centres: np.ndarray) -> np.ndarray | None:
        """Which remembered markers among ``candidates`` (bool, over the state) no detection lies near (see
        :func:`_near`); None if there is none.

        Usually a remembered marker's detection is the one with its id: that pair is tried first, in Python floats
        with :func:`_near`'s arithmetic (the dozen numpy calls of the all-pairs test cost more than the loop); only
        the markers it does not settle go through the all-pairs test."""
        state = self._state
        index = {i: k for k, i in enumerate(detections.ids.tolist())}
        extents = _extent(detections.corners_px)
        centre_list, extent_list = centres.tolist(), extents.tolist()
        unsettled = []
        for m, (i, (x, y), candidate) in enumerate(zip(state.ids.tolist(), state.centres_px.tolist(),
                                                          candidates.tolist())):
            if not candidate:
                continue
            k = index.get(i)
            if k is not None:
                dx, dy = x - centre_list[k][0], y - centre_list[k][1]
                if math.sqrt(dx * dx + dy * dy) < 0.5 * extent_list[k]:
                    continue
            unsettled.append(m)
        if not unsettled:
            return None
        missing = np.zeros(len(candidates), bool)
        missing[unsettled] = ~_near(state.centres_px[unsettled], centres, extents)
        return missing


def _near_any(quads: np.ndarray, others: np.ndarray) -> np.ndarray:
    """For each quad, does its centre lie within half a side of the centre of one of ``others``?"""
    if len(quads) == 0 or len(others) == 0:
        return np.zeros(len(quads), bool)
    return _near(quads.sum(axis=1) / 4, others.sum(axis=1) / 4, _extent(others))


def _extent(quads: np.ndarray) -> np.ndarray:
    """The larger side (M,) of each quad's (M, 4, 2) bounding box."""
    return (quads.max(axis=1) - quads.min(axis=1)).max(axis=1)


def _near(centres: np.ndarray, other_centres: np.ndarray, other_extents: np.ndarray) -> np.ndarray:
    """:func:`_near_any` from the quads' centres (N, 2) and the others' centres (M, 2) and extents (M,)."""
    d = centres[:, None] - other_centres
    return (np.sqrt(d[..., 0] ** 2 + d[..., 1] ** 2) < 0.5 * other_extents).any(axis=1)
