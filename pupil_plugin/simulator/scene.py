"""Simulated scenes: the workspace's markers plus the geometry around them, as flat convex quads.

A scene file (TOML) names a workspace file and adds what only the simulator needs: the table, the robot base,
boards and walls, the physical box each marker group is fixed to and where it stands, and named gaze-target
locations. The thesis scene ships as ``pupil_plugin/workspaces/thesis_scene.toml``; ``docs/workspace.md``
gives the format.

Everything is built from quads (4 vertices, counter-clockwise seen from the front, the normal pointing to the
viewer): a plane is one, a box six, a marker one (its black square plus a one-cell white quiet zone). Faces are
single-sided: seen from behind they are not there, which is what a closed box needs.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path
from types import MappingProxyType

import numpy as np

from pupil_plugin.core.workspace import (
    TomlChecker,
    Workspace,
    default_workspace_path,
    load_workspace,
    marker_pose,
    read_toml,
)
from shared.geometry import check_transform, matrix_from_quat

__all__ = [
    "Surface",
    "Location",
    "Scene",
    "RayHits",
    "load_scene",
    "default_scene_path",
    "QUIET_ZONE_CELLS",
    "MAX_FACES",
]

SCENE_FORMAT_VERSION = 1
#: White margin printed around each marker, in marker cells (a cell is 1/6 of a 4x4 marker's side).
QUIET_ZONE_CELLS = 1.0
#: Face ids are stored as uint8 by the renderer (0 = nothing).
MAX_FACES = 254

_SQUARE = np.array([[-0.5, -0.5, 0.0], [0.5, -0.5, 0.0], [0.5, 0.5, 0.0], [-0.5, 0.5, 0.0]])  # CCW from +z


def default_scene_path() -> Path:
    """The thesis scene (``pupil_plugin/workspaces/thesis_scene.toml``)."""
    return default_workspace_path().with_name("thesis_scene.toml")


@dataclass(frozen=True, eq=False)  # holds arrays: no field-by-field ==
class Surface:
    """A named piece of geometry: ``quads_m`` (F, 4, 3) in the frame it was defined in, one colour."""

    name: str
    quads_m: np.ndarray
    color_bgr: tuple[int, int, int]
    group: str | None = None  # set for a group's box: its quads are in the group frame


@dataclass(frozen=True, eq=False)  # holds arrays: no field-by-field ==
class Location:
    """A named point to look at (thesis §5.1 / §6.1 gaze-intersection locations), world frame."""

    name: str
    point_world_m: np.ndarray
    normal_world: np.ndarray
    surface: str
    note: str = ""


@dataclass(frozen=True, eq=False)  # holds arrays: no field-by-field ==
class RayHits:
    """First front-facing surface hit by each ray (N rays).

    Attributes
    ----------
    hit : (N,) bool
    point_world_m : (N, 3) float64, NaN where nothing was hit
    normal_world : (N, 3) float64, NaN where nothing was hit
    distance_m : (N,) float64, along the ray's unit direction; inf where nothing was hit
    face : (N,) int, index into ``Scene.face_vertices_world_m``; -1 where nothing was hit
    marker_id : (N,) int, the marker hit (its black square or quiet zone), -1 otherwise
    surface : tuple of str or None, the surface hit (for a marker: the surface it is stuck on)
    """

    hit: np.ndarray
    point_world_m: np.ndarray
    normal_world: np.ndarray
    distance_m: np.ndarray
    face: np.ndarray
    marker_id: np.ndarray
    surface: tuple


@dataclass(frozen=True, eq=False)  # holds arrays: no field-by-field ==
class Scene:
    """A workspace in its surroundings. Build with :func:`load_scene`; arrays are world frame, metres.

    Attributes
    ----------
    workspace : Workspace
    surfaces : tuple of Surface
    group_poses : mapping group name -> ``T_world_group`` (4, 4) of every group placed in the scene
    locations : mapping name -> Location
    light_direction_world : (3,) unit vector towards the light (for shading)
    face_vertices_world_m : (F, 4, 3) every face, counter-clockwise seen from the front
    face_normals_world : (F, 3)
    face_colors_bgr : (F, 3) float
    face_marker_ids : (F,) int, -1 for faces that are not markers
    face_surfaces : tuple of F str, the surface each face belongs to (markers: the surface under them)
    """

    workspace: Workspace
    surfaces: tuple[Surface, ...]
    group_poses: MappingProxyType
    locations: MappingProxyType
    light_direction_world: np.ndarray
    face_vertices_world_m: np.ndarray = field(init=False)
    face_normals_world: np.ndarray = field(init=False)
    face_colors_bgr: np.ndarray = field(init=False)
    face_marker_ids: np.ndarray = field(init=False)
    face_surfaces: tuple = field(init=False)

    def __post_init__(self):
        vertices, colors, owners = [], [], []
        for surface in self.surfaces:
            if surface.group is not None and surface.group not in self.group_poses:
                continue
            T = self.group_poses[surface.group] if surface.group is not None else np.eye(4)
            quads = surface.quads_m @ T[:3, :3].T + T[:3, 3]
            vertices.extend(quads)
            colors.extend([surface.color_bgr] * len(quads))
            owners.extend([surface.name] * len(quads))
        marker_ids = [-1] * len(vertices)
        surface_vertices = np.array(vertices).reshape(-1, 4, 3)
        for marker_id, quad in self._marker_quads():
            vertices.append(quad)
            colors.append((255, 255, 255))
            marker_ids.append(marker_id)
            owners.append(_surface_under(quad, surface_vertices, owners, f"marker:{marker_id}"))
        if len(vertices) > MAX_FACES:
            raise ValueError(f"the scene has {len(vertices)} faces, at most {MAX_FACES} are supported")
        vertices = np.array(vertices, dtype=np.float64).reshape(-1, 4, 3)
        normals = np.cross(vertices[:, 1] - vertices[:, 0], vertices[:, 2] - vertices[:, 1])
        normals /= np.linalg.norm(normals, axis=1, keepdims=True)
        for name, value in (("face_vertices_world_m", vertices), ("face_normals_world", normals),
                            ("face_colors_bgr", np.array(colors, dtype=np.float64).reshape(-1, 3)),
                            ("face_marker_ids", np.array(marker_ids, dtype=np.int64))):
            value.setflags(write=False)
            object.__setattr__(self, name, value)
        object.__setattr__(self, "face_surfaces", tuple(owners))

    def _marker_quads(self):
        side = self.workspace.marker_size_m * (1 + 2 * QUIET_ZONE_CELLS / 6)
        for marker in self.workspace.static_markers:
            yield marker.id, _quad(marker.T_world_marker, side, side)
        for group in self.workspace.groups:
            if group.name in self.group_poses:
                T_world_group = self.group_poses[group.name]
                for marker in group.markers:
                    yield marker.id, _quad(T_world_group @ marker.T_group_marker, side, side)

    # --- variants ----------------------------------------------------------------------------------

    def with_group_pose(self, name: str, T_world_group) -> "Scene":
        """The same scene with group ``name`` (and its box) moved to ``T_world_group`` (4, 4)."""
        self.workspace.group(name)  # raises KeyError for an unknown group
        T = check_transform(T_world_group, name="T_world_group").copy()
        T.setflags(write=False)
        poses = dict(self.group_poses)
        poses[name] = T
        return replace(self, group_poses=MappingProxyType(poses))

    def without(self, *names: str) -> "Scene":
        """The same scene without the named surfaces (a group's name removes the group from the scene)."""
        known = {s.name for s in self.surfaces} | set(self.group_poses)
        unknown = sorted(set(names) - known)
        if unknown:
            raise KeyError(f"no surface or group named {', '.join(unknown)}")
        surfaces = tuple(s for s in self.surfaces if s.name not in names)
        poses = {k: v for k, v in self.group_poses.items() if k not in names}
        return replace(self, surfaces=surfaces, group_poses=MappingProxyType(poses))

    @property
    def marker_face_side_m(self) -> float:
        """Side of a marker face: the black square plus the quiet zone."""
        return self.workspace.marker_size_m * (1 + 2 * QUIET_ZONE_CELLS / 6)

    def marker_corners_world(self) -> tuple[np.ndarray, np.ndarray]:
        """Every marker in the scene (static and placed groups): ids (N,) and black-square corners (N, 4, 3),
        world frame, ArUco order."""
        ids, corners = self.workspace.static_corners_world()
        ids, corners = list(ids), list(corners)
        for group in self.workspace.groups:
            if group.name in self.group_poses:
                T = self.group_poses[group.name]
                group_ids, group_corners = self.workspace.group_corners(group.name)
                ids.extend(group_ids)
                corners.extend(group_corners @ T[:3, :3].T + T[:3, 3])
        return np.array(ids, dtype=np.int64), np.array(corners).reshape(-1, 4, 3)

    # --- ray casting -------------------------------------------------------------------------------

    def raycast(self, origins_world_m, directions_world) -> RayHits:
        """First front-facing face along each ray.

        Parameters
        ----------
        origins_world_m : (N, 3) or (3,) float
            Ray origins, world frame, metres.
        directions_world : (N, 3) or (3,) float
            Ray directions, world frame (normalised here; zero or non-finite raises ``ValueError``).
        """
        origins = _rays(origins_world_m, "origins_world_m")
        directions = _rays(directions_world, "directions_world")
        if origins.shape != directions.shape:
            raise ValueError(f"origins {origins.shape} and directions {directions.shape} differ in shape")
        norms = np.linalg.norm(directions, axis=1, keepdims=True)
        if np.any(norms < 1e-12):
            raise ValueError("ray directions must not be zero")
        directions = directions / norms
        V, n = self.face_vertices_world_m, self.face_normals_world
        facing = directions @ n.T  # (N, F)
        front = facing < -1e-12  # single-sided faces, seen from the front only
        numerator = np.einsum("fk,fk->f", n, V[:, 0])[None, :] - origins @ n.T
        t = np.where(front, numerator / np.where(front, facing, -1.0), np.inf)
        t = np.where(t > 1e-9, t, np.inf)
        finite_t = np.where(np.isfinite(t), t, 0.0)
        points = origins[:, None, :] + finite_t[..., None] * directions[:, None, :]  # (N, F, 3)
        inside = np.isfinite(t)
        for k in range(4):
            edge = V[:, (k + 1) % 4] - V[:, k]
            inside &= np.einsum("nfk,fk->nf", np.cross(edge[None], points - V[None, :, k]), n) >= -1e-12
        # markers lie on their surface: at equal distance the marker wins
        distance = np.where(inside, t - 1e-7 * (self.face_marker_ids >= 0)[None, :], np.inf)
        face = np.argmin(distance, axis=1)
        hit = np.isfinite(distance[np.arange(len(face)), face])
        rows = np.arange(len(face))
        point = np.where(hit[:, None], points[rows, face], np.nan)
        normal = np.where(hit[:, None], n[face], np.nan)
        return RayHits(
            hit=hit,
            point_world_m=point,
            normal_world=normal,
            distance_m=np.where(hit, t[rows, face], np.inf),
            face=np.where(hit, face, -1),
            marker_id=np.where(hit, self.face_marker_ids[face], -1),
            surface=tuple(self.face_surfaces[f] if h else None for f, h in zip(face, hit)),
        )


# --- building faces ------------------------------------------------------------------------------


def _quad(T_frame_quad, width_m: float, height_m: float) -> np.ndarray:
    """A width × height rectangle in the x–y plane of ``T_frame_quad``, CCW seen from its +z."""
    local = _SQUARE * (width_m, height_m, 0.0)
    return local @ T_frame_quad[:3, :3].T + T_frame_quad[:3, 3]


def _box_quads(T_frame_box, size_m) -> np.ndarray:
    """Six outward-facing quads (6, 4, 3) of a box of edge lengths ``size_m`` centred on ``T_frame_box``'s origin."""
    half = np.asarray(size_m, dtype=np.float64) / 2
    quads = []
    for axis in range(3):
        for sign in (1.0, -1.0):
            a, b = (axis + 1) % 3, (axis + 2) % 3  # e_a x e_b = e_axis
            if sign < 0:
                a, b = b, a
            R = np.zeros((3, 3))
            R[a, 0], R[b, 1], R[axis, 2] = 1.0, 1.0, sign
            T = np.eye(4)
            T[:3, :3] = R
            T[axis, 3] = sign * half[axis]
            quad = _quad(T, 2 * half[a], 2 * half[b])
            quads.append(quad @ T_frame_box[:3, :3].T + T_frame_box[:3, 3])
    return np.array(quads)


def _surface_under(quad, surface_quads, owners, fallback: str) -> str:
    """Name of the surface face coplanar with a marker quad that contains its centre."""
    centre = quad.mean(axis=0)
    normal = np.cross(quad[1] - quad[0], quad[2] - quad[1])
    normal /= np.linalg.norm(normal)
    for index, face in enumerate(surface_quads):
        face_normal = np.cross(face[1] - face[0], face[2] - face[1])
        face_normal /= np.linalg.norm(face_normal)
        if face_normal @ normal < 0.999 or abs((centre - face[0]) @ face_normal) > 1e-4:
            continue
        if all(np.cross(face[(k + 1) % 4] - face[k], centre - face[k]) @ face_normal >= 0 for k in range(4)):
            return owners[index]
    return fallback


def _rays(value, name: str) -> np.ndarray:
    rays = np.asarray(value, dtype=np.float64)
    if rays.ndim == 1:
        rays = rays[None]
    if rays.ndim != 2 or rays.shape[1] != 3 or not np.all(np.isfinite(rays)):
        raise ValueError(f"{name} must be finite with shape (N, 3), got shape {np.shape(value)}")
    return rays


# --- loading -------------------------------------------------------------------------------------


def load_scene(path, *, include=(), exclude=(), workspace: Workspace | None = None) -> Scene:
    """Read a scene file.

    Parameters
    ----------
    path : path-like
        The scene TOML.
    include : iterable of str
        Surfaces or groups marked ``enabled = false`` in the file to add.
    exclude : iterable of str
        Surfaces or groups to leave out.
    workspace : Workspace, optional
        Use this workspace instead of the file the scene names.

    Raises
    ------
    ValueError
        The file breaks the format (the message names the file and key), or ``include`` / ``exclude`` names
        something the file does not have.
    """
    path = Path(path)
    data = read_toml(path)
    r = TomlChecker(str(path))
    r.keys(data, "", required={"format", "workspace"},
           optional={"light_direction", "box", "plane", "group", "location"})
    if data["format"] != SCENE_FORMAT_VERSION:
        r.fail("format", f"unsupported scene format {data['format']!r} (this software reads {SCENE_FORMAT_VERSION})")
    if workspace is None:
        if not isinstance(data["workspace"], str):
            r.fail("workspace", "must be a path (relative to the scene file)")
        workspace = load_workspace(path.parent / data["workspace"])
    light = r.direction(data.get("light_direction", (0.3, -0.5, 1.0)), "light_direction")

    entries: list[tuple[str, bool, object]] = []  # (name, enabled, Surface or (group, T))

    def common(entry, key, kind_required, kind_optional):
        r.keys(entry, key, required={"name", *kind_required}, optional={"enabled", "color_bgr", *kind_optional})
        name = entry["name"]
        if not isinstance(name, str) or not name:
            r.fail(f"{key}.name", f"must be a non-empty string, got {name!r}")
        if name in {e[0] for e in entries}:
            r.fail(f"{key}.name", f"duplicate name {name!r}")
        enabled = entry.get("enabled", True)
        if not isinstance(enabled, bool):
            r.fail(f"{key}.enabled", f"must be true or false, got {enabled!r}")
        color = r.vector(entry.get("color_bgr", (180, 180, 180)), f"{key}.color_bgr", 3)
        if np.any(color < 0) or np.any(color > 255):
            r.fail(f"{key}.color_bgr", f"components must be in 0..255, got {color.tolist()}")
        return name, enabled, tuple(int(round(c)) for c in color)

    def pose(entry, key, position_key):
        T = np.eye(4)
        T[:3, 3] = r.vector3(entry[position_key], f"{key}.{position_key}")
        if "quat_wxyz" in entry:
            q = r.vector(entry["quat_wxyz"], f"{key}.quat_wxyz", 4)
            if abs(np.linalg.norm(q) - 1) > 1e-6:
                r.fail(f"{key}.quat_wxyz", f"must be a unit quaternion, |q| = {np.linalg.norm(q):.6g}")
            T[:3, :3] = matrix_from_quat(q)
        return T

    for i, entry in enumerate(r.array_of_tables(data.get("box", []), "box")):
        key = f"box[{i}]"
        name, enabled, color = common(entry, key, {"center_m", "size_m"}, {"quat_wxyz"})
        quads = _box_quads(pose(entry, key, "center_m"), r.size3(entry["size_m"], f"{key}.size_m"))
        entries.append((name, enabled, Surface(name, _frozen(quads), color)))
    for i, entry in enumerate(r.array_of_tables(data.get("plane", []), "plane")):
        key = f"plane[{i}]"
        name, enabled, color = common(entry, key, {"center_m", "normal", "size_m"}, {"up"})
        size = r.vector(entry["size_m"], f"{key}.size_m", 2)
        if np.any(size <= 0):
            r.fail(f"{key}.size_m", f"sizes must be > 0, got {size.tolist()}")
        normal = r.direction(entry["normal"], f"{key}.normal")
        up = r.direction(entry["up"], f"{key}.up") if "up" in entry else None
        try:
            T = marker_pose(r.vector3(entry["center_m"], f"{key}.center_m"), normal, up)
        except ValueError as exc:
            r.fail(f"{key}.up", str(exc))
        entries.append((name, enabled, Surface(name, _frozen(_quad(T, *size)[None]), color)))
    group_poses = {}
    for i, entry in enumerate(r.array_of_tables(data.get("group", []), "group")):
        key = f"group[{i}]"
        name, enabled, color = common(entry, key, {"position_m", "size_m"}, {"quat_wxyz", "box_center_m"})
        try:
            workspace.group(name)
        except KeyError:
            r.fail(f"{key}.name", f"the workspace {workspace.source} has no group {name!r}")
        T_group_box = np.eye(4)
        T_group_box[:3, 3] = r.vector3(entry.get("box_center_m", (0, 0, 0)), f"{key}.box_center_m")
        quads = _box_quads(T_group_box, r.size3(entry["size_m"], f"{key}.size_m"))
        entries.append((name, enabled, Surface(name, _frozen(quads), color, group=name)))
        group_poses[name] = pose(entry, key, "position_m")

    known = {e[0] for e in entries}
    for label, names in (("include", include), ("exclude", exclude)):
        unknown = sorted(set(names) - known)
        if unknown:
            raise ValueError(f"{path}: {label}: no surface or group named {', '.join(map(repr, unknown))}")
    chosen = {name for name, enabled, _ in entries if (enabled or name in include) and name not in exclude}
    surfaces = tuple(s for name, _, s in entries if name in chosen)
    poses = {}
    for name, T in group_poses.items():
        if name in chosen:
            T.setflags(write=False)
            poses[name] = T

    locations = {}
    for i, entry in enumerate(r.array_of_tables(data.get("location", []), "location")):
        key = f"location[{i}]"
        r.keys(entry, key, required={"name", "point_m", "normal", "surface"}, optional={"note"})
        if entry["surface"] not in known:
            r.fail(f"{key}.surface", f"no surface named {entry['surface']!r}")
        if entry["name"] in locations:
            r.fail(f"{key}.name", f"duplicate location {entry['name']!r}")
        locations[entry["name"]] = Location(entry["name"], _frozen(r.vector3(entry["point_m"], f"{key}.point_m")),
                                            _frozen(r.direction(entry["normal"], f"{key}.normal")),
                                            entry["surface"], str(entry.get("note", "")))
    return Scene(workspace, surfaces, MappingProxyType(poses), MappingProxyType(locations), _frozen(light))


def _frozen(a) -> np.ndarray:
    a = np.array(a, dtype=np.float64)
    a.setflags(write=False)
    return a
