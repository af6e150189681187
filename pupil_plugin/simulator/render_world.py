"""Render the world camera's view of a scene: colour with ArUco textures, depth aligned to colour, ground truth.

How (one frame, no per-pixel Python):

1. Faces (planar convex quads) go to the camera frame; back faces and faces outside a guard-banded frustum are
   dropped, the rest clipped to it.
2. Visibility by the painter's algorithm in an exact order for planar faces: face A may be painted over face B
   only if B cannot hide A (A lies wholly on the camera's side of B's plane, or B wholly behind A's); coplanar
   faces (a marker on the table) paint the smaller last. Cycles (intersecting faces) fall back to distance order.
3. Colour: each face's outline, its edges sampled every few pixels, is projected *through the lens distortion*
   and filled (OpenCV polygon fill, anti-aliased), so straight edges bend as the lens bends them and no
   full-image remap is needed. Markers are texture-mapped by the homography of their distorted corners
   (``cv2.warpPerspective`` of a mip level at twice their size, box-filtered down), exact at the corners; a
   marker is too small for the distortion to bend its edges measurably. Image noise, optional blur.
4. Depth: the same outlines are filled with face ids at the depth sensor's angular resolution; each depth pixel's
   undistorted viewing ray is precomputed, so its depth on the face's plane is three gathers and a division. The
   depth noise model runs at that resolution (each sample gets its own noise, as each depth pixel does); a
   nearest-neighbour upsampling puts it into the colour image — what ``rs.align`` to colour delivers: metric depth
   with the colour intrinsics, float32 metres, 0 = invalid.
5. Ground truth: the visible markers and their corner pixels (projected with the distortion model), and on
   request the exact depth and the face id of every colour pixel.
"""

from __future__ import annotations

import heapq
from dataclasses import dataclass

import cv2
import numpy as np

from pupil_plugin.core.camera import CameraIntrinsics, check_points_3d
from pupil_plugin.simulator.depth_noise import DepthNoise
from pupil_plugin.simulator.scene import QUIET_ZONE_CELLS, RayHits, Scene
from pupil_plugin.simulator.world_camera import d435
from shared.geometry import apply_transform, check_transform, invert_transform

__all__ = ["MarkerTruth", "RenderedFrame", "WorldRenderer"]

_SUBPIXEL_BITS = 4
_GUARD_PX = 64
_EDGE_STEP_PX = 24
_MARKER_GUARD_SCALE = 1.3  # outline sampling: the distortion bends a 24 px chord by far less than a pixel
_MIP_CELL_PX = (1, 2, 4, 8, 16, 32, 64)
_MARKER_SUPERSAMPLING = 2
_PAPER_WHITE, _INK_BLACK = 235, 25
_BACKGROUND_BGR = (60, 60, 60)
_AMBIENT = 0.45
_NOISE_POOL_EXTRA = 4099  # random offsets into a pool one frame (plus this) long give fresh-looking noise


@dataclass(frozen=True, eq=False)  # holds arrays: no field-by-field ==
class MarkerTruth:
    """Markers fully in view and not hidden: ``ids`` (N,) int64 and ``corners_px`` (N, 4, 2) float64, the black
    square's corners in the delivered (distorted) image, ArUco order."""

    ids: np.ndarray
    corners_px: np.ndarray

    def corners_of(self, marker_id: int) -> np.ndarray:
        index = np.flatnonzero(self.ids == marker_id)
        if index.size == 0:
            raise KeyError(f"marker {marker_id} is not visible")
        return self.corners_px[index[0]]


@dataclass(frozen=True, eq=False)  # holds arrays: no field-by-field ==
class RenderedFrame:
    """One simulated RGB-D frame.

    Attributes
    ----------
    bgr : (H, W, 3) uint8
        Colour image as the camera delivers it (distorted).
    depth_m : (H, W) float32
        Measured depth aligned to the colour image (colour intrinsics), metres, 0 = invalid.
    T_world_camera : (4, 4) float64
    intrinsics : CameraIntrinsics
        The colour camera's (depth shares them).
    markers : MarkerTruth
    depth_coarse_m : (h, w) float32
        The measured depth on the depth sensor's own angular grid; ``depth_m`` is exactly its
        ``cv2.INTER_NEAREST_EXACT`` upsampling to the colour size (what a recording stores losslessly).
    depth_true_m : (H, W) float32 or None
        Exact depth of the surface seen by each colour pixel (0 = none); with ``render(..., truth=True)``.
    face_id : (H, W) uint8 or None
        ``1 + `` index of the scene face seen by each colour pixel (0 = none); with ``truth=True``.
    """

    bgr: np.ndarray
    depth_m: np.ndarray
    T_world_camera: np.ndarray
    intrinsics: CameraIntrinsics
    markers: MarkerTruth
    depth_coarse_m: np.ndarray | None = None
    depth_true_m: np.ndarray | None = None
    face_id: np.ndarray | None = None


class WorldRenderer:
    """Renders a scene as the RealSense world camera sees it.

    Parameters
    ----------
    scene : Scene
    color : CameraIntrinsics
        The colour camera (image size, K, distortion). Presets: ``world_camera.d435().color``.
    depth : CameraIntrinsics, optional
        The depth sensor before alignment; only its focal length matters (depth samples per colour pixel).
        Default: the D435's 848×480 depth stream.
    depth_noise : DepthNoise, optional
        Default ``DepthNoise()`` (thesis Table 1); ``DepthNoise.none()`` for exact depth.
    image_noise_std : float
        Standard deviation of additive colour noise, grey levels (0 = none).
    blur_sigma_px : float
        Gaussian blur of the colour image (0 = none).
    rng : numpy.random.Generator, optional
        The only source of randomness (default: seeded with 0).
    near_m : float
        Near clipping distance.
    """

    def __init__(self, scene: Scene, color: CameraIntrinsics, *, depth: CameraIntrinsics | None = None,
                 depth_noise: DepthNoise | None = None, image_noise_std: float = 2.0, blur_sigma_px: float = 0.0,
                 rng: np.random.Generator | None = None, near_m: float = 0.05):
        if not isinstance(color, CameraIntrinsics):
            raise ValueError(f"color must be CameraIntrinsics, got {type(color).__name__}")
        if depth is None:
            depth = d435().depth
        for name, value in (("image_noise_std", image_noise_std), ("blur_sigma_px", blur_sigma_px)):
            if not np.isfinite(value) or value < 0:
                raise ValueError(f"{name} must be finite and >= 0, got {value}")
        if not np.isfinite(near_m) or near_m <= 0:
            raise ValueError(f"near_m must be > 0, got {near_m}")
        self.color = color
        self.depth_noise = DepthNoise() if depth_noise is None else depth_noise
        self.blur_sigma_px = float(blur_sigma_px)
        self.rng = np.random.default_rng(0) if rng is None else rng
        self.near_m = float(near_m)
        self._depth_scale = min(1.0, depth.fx / color.fx)
        self.scene: Scene | None = None
        self._prepare_maps()
        self._prepare_noise(float(image_noise_std))
        self.set_scene(scene)

    # --- set-up ----------------------------------------------------------------------------------

    def set_scene(self, scene: Scene) -> None:
        """Render ``scene`` from now on (e.g. the same scene with the box moved)."""
        if not isinstance(scene, Scene):
            raise ValueError(f"scene must be a Scene, got {type(scene).__name__}")
        if getattr(self, "scene", None) is None or scene.workspace.dictionary != self.scene.workspace.dictionary:
            self._textures = {}  # textures are per dictionary
        self.scene = scene
        self._dictionary = scene.workspace.aruco_dictionary()
        shade = _AMBIENT + (1 - _AMBIENT) * np.clip(scene.face_normals_world @ scene.light_direction_world, 0, 1)
        self._face_shade = shade
        self._face_bgr = np.clip(scene.face_colors_bgr * shade[:, None], 0, 255)
        self._marker_face = {int(m): int(f) for f, m in enumerate(scene.face_marker_ids) if m >= 0}

    def _prepare_maps(self) -> None:
        c = self.color
        W, H = c.size
        x, y = _normalised(c, _pixel_grid(W, H))
        self._ray_x, self._ray_y = x.reshape(H, W).astype(np.float32), y.reshape(H, W).astype(np.float32)
        # the depth sensor's sample grid over the colour image: pixel i covers colour pixels with
        # floor((u + 0.5) * sx) = i, as cv2.INTER_NEAREST_EXACT upsamples
        wd, hd = max(1, round(W * self._depth_scale)), max(1, round(H * self._depth_scale))
        self._depth_size = (wd, hd)
        self._depth_step = np.array([wd / W, hd / H])
        centres = (_pixel_grid(wd, hd) + 0.5) / self._depth_step - 0.5
        x, y = _normalised(c, centres)
        self._depth_ray_x, self._depth_ray_y = x.reshape(hd, wd).astype(np.float32), y.reshape(hd, wd).astype(np.float32)
        # guard-banded view frustum in normalised image coordinates
        border = np.concatenate([[(u, v) for u in (-_GUARD_PX, W - 1 + _GUARD_PX) for v in np.linspace(0, H - 1, 9)],
                                 [(u, v) for v in (-_GUARD_PX, H - 1 + _GUARD_PX) for u in np.linspace(0, W - 1, 9)]])
        bx, by = _normalised(c, border)
        self._frustum = (bx.min(), bx.max(), by.min(), by.max())
        self._blank = np.empty((H, W, 3), np.uint8)
        self._blank[:] = _BACKGROUND_BGR

    def _prepare_noise(self, std: float) -> None:
        self._noise_pools = None
        if std > 0:
            n = self.color.width * self.color.height * 3 + _NOISE_POOL_EXTRA
            noise = np.rint(self.rng.normal(0.0, std, n)).clip(-255, 255)
            self._noise_pools = (np.maximum(noise, 0).astype(np.uint8), np.maximum(-noise, 0).astype(np.uint8))

    def _texture(self, marker_id: int, projected_side_px: float) -> np.ndarray:
        levels = self._textures.get(marker_id)
        if levels is None:
            levels = []
            for cell in _MIP_CELL_PX:
                quiet = int(round(QUIET_ZONE_CELLS * cell))
                code = cv2.aruco.generateImageMarker(self._dictionary, marker_id, 6 * cell, borderBits=1)
                printed = np.where(code > 127, _PAPER_WHITE, _INK_BLACK).astype(np.uint8)
                printed = cv2.copyMakeBorder(printed, quiet, quiet, quiet, quiet, cv2.BORDER_CONSTANT,
                                             value=_PAPER_WHITE)
                levels.append(cv2.cvtColor(printed, cv2.COLOR_GRAY2BGR))
            self._textures[marker_id] = levels
        # The largest level not bigger than the marker on screen: magnified, bilinear sampling blurs an edge
        # over a pixel or two, as a lens does; minified, it would alias and move the edges.
        chosen = levels[0]
        for level in levels:
            if level.shape[0] <= projected_side_px:
                chosen = level
        return chosen

    # --- rendering ---------------------------------------------------------------------------------

    def render(self, T_world_camera, *, truth: bool = False) -> RenderedFrame:
        """Render one frame seen from ``T_world_camera`` (4, 4).

        Parameters
        ----------
        T_world_camera : (4, 4) float
            Pose of the colour camera's optical frame in the world.
        truth : bool
            Also return the exact depth and the face id of every pixel (costs a few ms).
        """
        T_world_camera = check_transform(T_world_camera, name="T_world_camera")
        T_camera_world = invert_transform(T_world_camera)
        faces = self._visible_faces(T_camera_world)
        outlines = self._outlines(faces)
        canvas, ids = self._paint(faces, outlines)
        bgr = self._finish_color(canvas)
        depth_low = self.depth_noise.apply(self._depth_samples(faces, outlines), self.rng)
        depth_m = cv2.resize(depth_low, self.color.size, interpolation=cv2.INTER_NEAREST_EXACT)
        markers = self._marker_truth(T_camera_world, ids)
        depth_true = face_id = None
        if truth:
            face_id = ids
            depth_true = self._plane_depth(faces, ids, self._ray_x, self._ray_y)
        return RenderedFrame(bgr, depth_m, T_world_camera.copy(), self.color, markers, depth_low, depth_true, face_id)

    def raycast(self, T_world_camera, origins_camera_m, directions_camera) -> RayHits:
        """First surface along rays given in the camera frame (e.g. a gaze ray); hits come back in the world frame.

        Parameters
        ----------
        T_world_camera : (4, 4) float
        origins_camera_m : (N, 3) or (3,) float, camera frame, metres
        directions_camera : (N, 3) or (3,) float, camera frame
        """
        T = check_transform(T_world_camera, name="T_world_camera")
        origins = apply_transform(T, check_points_3d(origins_camera_m, name="origins_camera_m"))
        directions = check_points_3d(directions_camera, name="directions_camera") @ T[:3, :3].T
        return self.scene.raycast(origins, directions)

    # --- stages ------------------------------------------------------------------------------------

    def _visible_faces(self, T_camera_world):
        """Front-facing faces in view, in painting order: (face index, camera-frame polygon (M, 3), normal, d)
        with the face's plane ``normal · X = d`` in the camera frame."""
        scene = self.scene
        R, t = T_camera_world[:3, :3], T_camera_world[:3, 3]
        V = scene.face_vertices_world_m @ R.T + t  # (F, 4, 3)
        n = scene.face_normals_world @ R.T
        d = np.einsum("fk,fk->f", n, V[:, 0])
        planes = self._frustum_planes(1.0)
        inside = np.einsum("pk,fvk->fvp", planes[:, :3], V) + planes[:, 3] >= 0  # (F, 4, P)
        candidates = np.flatnonzero((d < -1e-9) & ~np.any(~inside.any(axis=1), axis=1))
        # A marker crossing the image border keeps its four corners (for its texture) while they stay where the
        # distortion model is still one-to-one; only beyond that it is clipped (and then painted blank).
        wide = self._frustum_planes(_MARKER_GUARD_SCALE)
        marker_whole = np.all(np.einsum("pk,fvk->fvp", wide[:, :3], V) + wide[:, 3] >= 0, axis=(1, 2))
        marker_whole &= scene.face_marker_ids >= 0
        polygons = {}
        for f in candidates:
            polygon = V[f] if inside[f].all() or marker_whole[f] else _clip(V[f], planes)
            if len(polygon) >= 3:
                polygons[f] = polygon
        order = _paint_order(list(polygons), V, n, d, {f: self._pinhole_px(p) for f, p in polygons.items()})
        return [(f, polygons[f], n[f], d[f]) for f in order]

    def _frustum_planes(self, scale: float) -> np.ndarray:
        """The guard-banded view frustum, widened by ``scale`` in normalised coordinates: planes (5, 4) with
        ``a·X + b >= 0`` inside, camera frame."""
        x_lo, x_hi, y_lo, y_hi = (scale * b for b in self._frustum)
        return np.array([[0, 0, 1, -self.near_m], [1, 0, -x_lo, 0], [-1, 0, x_hi, 0], [0, 1, -y_lo, 0],
                         [0, -1, y_hi, 0]], dtype=np.float64)

    def _pinhole_px(self, points_camera) -> np.ndarray:
        """Undistorted pixel coordinates (M, 2) of camera-frame points (M, 3) in front of the camera."""
        c = self.color
        return points_camera[:, :2] / points_camera[:, 2:3] * (c.fx, c.fy) + (c.cx, c.cy)

    def _outlines(self, faces) -> list[tuple[np.ndarray, np.ndarray | None]]:
        """Each face's boundary in the delivered (distorted) image, (P, 2) pixels with the edges sampled every
        ``_EDGE_STEP_PX``, and for a marker face the corners (4, 2) of its black square (the texture is placed
        by those, so they are exact), else None."""
        points, counts = [], []
        inner = 1 / (1 + 2 * QUIET_ZONE_CELLS / 6)
        for f, polygon, _, _ in faces:
            if self.scene.face_marker_ids[f] >= 0 and len(polygon) == 4:
                centre = polygon.mean(axis=0)
                points.append(np.concatenate([polygon, centre + inner * (polygon - centre)]))
                counts.append(8)
                continue
            if not self.color.has_distortion:
                points.append(polygon)
                counts.append(len(polygon))
                continue
            pixels = self._pinhole_px(polygon)
            ends = np.roll(polygon, -1, axis=0)
            lengths = np.linalg.norm(np.roll(pixels, -1, axis=0) - pixels, axis=1)
            steps = np.clip(np.ceil(lengths / _EDGE_STEP_PX).astype(int), 1, 128)
            fractions = np.concatenate([np.arange(k) / k for k in steps])
            starts = np.repeat(np.arange(len(polygon)), steps)
            points.append(polygon[starts] + (ends[starts] - polygon[starts]) * fractions[:, None])
            counts.append(len(fractions))
        if not points:
            return []
        pixels = self.color.project(np.concatenate(points))
        outlines = np.split(pixels, np.cumsum(counts)[:-1])
        return [(o[:4], o[4:]) if self.scene.face_marker_ids[f] >= 0 and len(o) == 8 else (o, None)
                for (f, _, _, _), o in zip(faces, outlines)]

    def _paint(self, faces, outlines):
        canvas = self._blank.copy()
        ids = np.zeros(canvas.shape[:2], np.uint8)
        scale = 1 << _SUBPIXEL_BITS
        for (f, _, _, _), (outline, square) in zip(faces, outlines):
            points = [np.round(outline * scale).astype(np.int32)]
            cv2.fillPoly(canvas, points, self._face_bgr[f].tolist(), cv2.LINE_AA, _SUBPIXEL_BITS)
            cv2.fillPoly(ids, points, int(f) + 1, cv2.LINE_8, _SUBPIXEL_BITS)
            if square is not None:
                self._paint_marker(canvas, ids, f, int(self.scene.face_marker_ids[f]), outline, square)
        return canvas, ids

    def _paint_marker(self, canvas, ids, face, marker_id, pixels, square_pixels) -> None:
        """Texture a marker face: ``pixels`` (4, 2) its outline, ``square_pixels`` (4, 2) its black square's
        corners (both in face order, counter-clockwise from the bottom-left)."""
        aruco_order = square_pixels[[3, 2, 1, 0]]  # CCW face vertices -> TL, TR, BR, BL
        edges = aruco_order - aruco_order[[3, 0, 1, 2]]
        side = float(np.sqrt(np.max(np.einsum("ij,ij->i", edges, edges))))
        texture = self._texture(marker_id, _MARKER_SUPERSAMPLING * side * (1 + 2 * QUIET_ZONE_CELLS / 6))
        S = texture.shape[0]
        lo = S * QUIET_ZONE_CELLS / (6 + 2 * QUIET_ZONE_CELLS) - 0.5  # the black square's edges in texture pixels
        hi = S - 1 - lo
        source = np.array([[lo, lo], [hi, lo], [hi, hi], [lo, hi]], np.float32)
        h, w = ids.shape
        x0, y0 = max(0, int(np.floor(pixels[:, 0].min()))), max(0, int(np.floor(pixels[:, 1].min())))
        x1, y1 = min(w, int(np.ceil(pixels[:, 0].max())) + 1), min(h, int(np.ceil(pixels[:, 1].max())) + 1)
        if x1 <= x0 or y1 <= y0:
            return
        # Warp at k x the resolution and box-filter down: pixel o of the patch covers supersamples k*o .. k*o+k-1,
        # whose centres sit at k*o + (k-1)/2 in supersample coordinates.
        k = _MARKER_SUPERSAMPLING
        target = (aruco_order - (x0, y0)) * k + (k - 1) / 2
        H = cv2.getPerspectiveTransform(source, target.astype(np.float32))
        patch = cv2.warpPerspective(texture, H, ((x1 - x0) * k, (y1 - y0) * k), flags=cv2.INTER_LINEAR,
                                    borderMode=cv2.BORDER_REPLICATE)
        patch = cv2.resize(patch, (x1 - x0, y1 - y0), interpolation=cv2.INTER_AREA)
        patch = cv2.convertScaleAbs(patch, alpha=float(self._face_shade[face]))
        mine = cv2.compare(ids[y0:y1, x0:x1], face + 1, cv2.CMP_EQ)
        cv2.copyTo(patch, mine, canvas[y0:y1, x0:x1])

    def _finish_color(self, bgr) -> np.ndarray:
        if self.blur_sigma_px > 0:
            bgr = cv2.GaussianBlur(bgr, (0, 0), self.blur_sigma_px)
        if self._noise_pools is not None:
            size = bgr.size
            offset = int(self.rng.integers(0, _NOISE_POOL_EXTRA))
            positive, negative = (pool[offset:offset + size].reshape(bgr.shape) for pool in self._noise_pools)
            bgr = cv2.subtract(cv2.add(bgr, positive), negative)
        return bgr

    def _depth_samples(self, faces, outlines) -> np.ndarray:
        """True depth (hd, wd) float32 on the depth sensor's sample grid over the colour image, 0 = nothing."""
        wd, hd = self._depth_size
        ids = np.zeros((hd, wd), np.uint8)
        scale = 1 << _SUBPIXEL_BITS
        for (f, _, _, _), (outline, _) in zip(faces, outlines):
            samples = (outline + 0.5) * self._depth_step - 0.5
            cv2.fillPoly(ids, [np.round(samples * scale).astype(np.int32)], int(f) + 1, cv2.LINE_8, _SUBPIXEL_BITS)
        return self._plane_depth(faces, ids, self._depth_ray_x, self._depth_ray_y)

    @staticmethod
    def _plane_depth(faces, ids, ray_x, ray_y) -> np.ndarray:
        """Depth (H, W) float32 where each pixel's ray (x̃, ỹ, 1) meets the plane of its face; 0 = no face."""
        # on the plane n·X = d, a point z·(x̃, ỹ, 1) has 1/z = (n_x x̃ + n_y ỹ + n_z) / d
        A, B, C = (np.zeros(256, np.float32) for _ in range(3))
        for f, _, n, d in faces:
            A[f + 1], B[f + 1], C[f + 1] = n[0] / d, n[1] / d, n[2] / d
        inverse = np.take(A, ids) * ray_x
        inverse += np.take(B, ids) * ray_y
        inverse += np.take(C, ids)
        depth = np.zeros_like(inverse)
        np.divide(1.0, inverse, out=depth, where=inverse > 0)
        return depth

    def _marker_truth(self, T_camera_world, ids) -> MarkerTruth:
        none = MarkerTruth(np.zeros(0, np.int64), np.zeros((0, 4, 2)))
        marker_ids, corners_world = self.scene.marker_corners_world()
        if len(marker_ids) == 0:
            return none
        corners = corners_world @ T_camera_world[:3, :3].T + T_camera_world[:3, 3]  # (N, 4, 3)
        centres = corners.mean(axis=1)
        normals = np.cross(corners[:, 1] - corners[:, 0], corners[:, 0] - corners[:, 3])  # right x up
        facing = np.einsum("nk,nk->n", normals, centres) < 0
        keep = np.flatnonzero(facing & np.all(corners[..., 2] > self.near_m, axis=1))
        if keep.size == 0:
            return none
        # the corners, then probes of the face: its centre and points near each corner of the black square
        probes = centres[keep, None, :] + 0.8 * (corners[keep] - centres[keep, None, :])
        points = np.concatenate([corners[keep], centres[keep, None, :], probes], axis=1)  # (K, 9, 3)
        pixels = self.color.project(points.reshape(-1, 3)).reshape(-1, 9, 2)
        W, H = self.color.size
        inside = np.all((pixels[..., 0] >= 0) & (pixels[..., 0] <= W - 1) & (pixels[..., 1] >= 0)
                        & (pixels[..., 1] <= H - 1), axis=1)
        probe_px = np.clip(np.rint(pixels[:, 4:]).astype(np.int64), 0, (W - 1, H - 1))
        seen = ids[probe_px[..., 1], probe_px[..., 0]].astype(np.int64) - 1
        expected = np.array([self._marker_face[int(m)] for m in marker_ids[keep]])
        visible = inside & np.all(seen == expected[:, None], axis=1)
        return MarkerTruth(marker_ids[keep][visible], pixels[visible, :4])


# --- geometry helpers ----------------------------------------------------------------------------


def _pixel_grid(width: int, height: int) -> np.ndarray:
    """Pixel coordinates (height * width, 2), row by row."""
    u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    return np.column_stack([u.ravel(), v.ravel()])


def _normalised(camera: CameraIntrinsics, pixels) -> tuple[np.ndarray, np.ndarray]:
    """Undistorted normalised image coordinates (x̃, ỹ) (the ray (x̃, ỹ, 1)) of delivered pixels (N, 2)."""
    rays = camera.rays(pixels)  # iterates the undistortion to convergence, on OpenCV 4.8 and 5.x alike
    return rays[:, 0], rays[:, 1]


def _clip(polygon, planes) -> np.ndarray:
    """Sutherland–Hodgman: the part of a convex polygon (M, 3) with ``a·X + b >= 0`` for every plane."""
    for plane in planes:
        if len(polygon) == 0:
            break
        side = polygon @ plane[:3] + plane[3]
        if np.all(side >= 0):
            continue
        out = []
        for k in range(len(polygon)):
            a, b = polygon[k], polygon[(k + 1) % len(polygon)]
            sa, sb = side[k], side[(k + 1) % len(polygon)]
            if sa >= 0:
                out.append(a)
            if (sa >= 0) != (sb >= 0):
                out.append(a + (b - a) * (sa / (sa - sb)))
        polygon = np.array(out).reshape(-1, 3)
    return polygon


def _paint_order(faces, V, n, d, pixels) -> list[int]:
    """Faces (indices) ordered so that no face is painted before one that it may hide."""
    if not faces:
        return []
    faces = np.array(faces)
    k = len(faces)
    eps = 1e-6
    # s[b, a, v]: signed distance of vertex v of face a to the plane of face b, > 0 on the camera's side
    s = np.einsum("bk,avk->bav", n[faces], V[faces]) - d[faces][:, None, None]
    all_front = s.min(axis=2) >= -eps  # [b, a]: a wholly on the camera's side of b's plane: b cannot hide a
    all_behind = s.max(axis=2) <= eps  # [b, a]: a wholly behind b's plane: a cannot hide b
    cannot_hide = all_front | all_behind.T  # [b, a]: b cannot hide a
    coplanar = all_front & all_behind
    lo = np.array([pixels[f].min(axis=0) for f in faces])
    hi = np.array([pixels[f].max(axis=0) for f in faces])
    overlap = np.all((lo[:, None] <= hi[None]) & (lo[None] <= hi[:, None]), axis=2)
    area = np.linalg.norm(np.cross(V[faces, 2] - V[faces, 0], V[faces, 3] - V[faces, 1]), axis=1)
    # before[a, b]: a must be painted before b, because a cannot hide b but b may hide a
    before = overlap & cannot_hide & ~cannot_hide.T
    before |= overlap & coplanar & coplanar.T & (area[:, None] > area[None, :])
    np.fill_diagonal(before, False)
    key = -V[faces, :, 2].mean(axis=1)  # heap order: farthest first
    pending = before.sum(axis=0)
    heap = [(key[i], i) for i in range(k) if pending[i] == 0]
    heapq.heapify(heap)
    done = np.zeros(k, dtype=bool)
    order = []
    while len(order) < k:
        if not heap:  # a cycle: paint the farthest remaining face
            rest = np.flatnonzero(~done)
            i = int(rest[np.argmin(key[rest])])
        else:
            _, i = heapq.heappop(heap)
            if done[i]:
                continue
        done[i] = True
        order.append(int(faces[i]))
        for j in np.flatnonzero(before[i] & ~done):
            pending[j] -= 1
            if pending[j] == 0:
                heapq.heappush(heap, (key[j], j))
    return order
