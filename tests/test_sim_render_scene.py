"""Scene files: the thesis scene, its surfaces and locations, ray casting, and the strict loader."""

from __future__ import annotations

import numpy as np
import pytest

from pupil_plugin.core.workspace import default_workspace_path
from pupil_plugin.simulator.scene import default_scene_path, load_scene


@pytest.fixture(scope="module")
def full():
    return load_scene(default_scene_path(), include=["box", "slanted_board", "back_wall", "side_wall"])


def test_default_scene_is_table_floor_and_base():
    scene = load_scene(default_scene_path())
    assert {s.name for s in scene.surfaces} == {"table", "floor", "robot_base"}
    assert dict(scene.group_poses) == {}
    assert set(scene.face_marker_ids[scene.face_marker_ids >= 0].tolist()) == set(range(17))


def test_faces_are_counter_clockwise_from_their_front(full):
    V, n = full.face_vertices_world_m, full.face_normals_world
    for k in range(4):  # every vertex turns the same way around the normal: convex and CCW
        turn = np.cross(V[:, (k + 1) % 4] - V[:, k], V[:, (k + 2) % 4] - V[:, (k + 1) % 4])
        assert np.all(np.einsum("fk,fk->f", turn, n) > 0)
    # box faces point outwards
    table = [i for i, s in enumerate(full.face_surfaces) if s == "table" and full.face_marker_ids[i] < 0]
    centre = np.array([0.0, -0.30, -0.015])
    for i in table:
        assert (V[i].mean(axis=0) - centre) @ n[i] > 0


def test_markers_lie_on_their_surfaces(full):
    on = {full.face_marker_ids[i]: full.face_surfaces[i] for i in range(len(full.face_surfaces))
          if full.face_marker_ids[i] >= 0}
    assert all(on[i] == "table" for i in range(14))
    assert all(on[i] == "robot_base" for i in (14, 15, 16))
    assert all(on[i] == "box" for i in (20, 21, 22, 23))


def test_box_stands_on_the_table_at_its_known_place(full):
    box = np.array([full.face_vertices_world_m[i] for i, s in enumerate(full.face_surfaces)
                    if s == "box" and full.face_marker_ids[i] < 0]).reshape(-1, 3)
    np.testing.assert_allclose(box.min(axis=0), (0.42, -0.445, 0.0), atol=1e-9)
    np.testing.assert_allclose(box.max(axis=0), (0.48, -0.255, 0.22), atol=1e-9)


def test_locations_are_on_their_surfaces(full):
    assert {"gaze_5_1_1", "gaze_5_1_2", "gaze_5_1_3", "gaze_6_1_1", "gaze_6_1_2", "gaze_6_1_3"} <= set(full.locations)
    for location in full.locations.values():
        origin = location.point_world_m + 0.5 * location.normal_world
        hits = full.raycast(origin, -location.normal_world)
        assert hits.hit[0], location.name
        np.testing.assert_allclose(hits.point_world_m[0], location.point_world_m, atol=1e-9)
        np.testing.assert_allclose(hits.normal_world[0], location.normal_world, atol=1e-9)
        assert hits.surface[0] == location.surface


def test_thesis_6_1_goals_are_15_cm_off_the_locations(full):
    goals = {"gaze_6_1_1": (-0.496, -0.3, 0.266), "gaze_6_1_3": (0.70, -0.3, 0.3)}
    for name, goal in goals.items():
        location = full.locations[name]
        np.testing.assert_allclose(location.point_world_m + 0.15 * location.normal_world, goal, atol=1e-3)


def test_raycast_finds_marker_7_and_misses_into_the_sky(full):
    hits = full.raycast([[0.0, -0.6, 1.0], [0.0, -0.6, 1.0]], [[0, 0, -1], [0, 0, 1]])
    assert hits.hit.tolist() == [True, False]
    assert hits.marker_id[0] == 7 and hits.surface[0] == "table"
    np.testing.assert_allclose(hits.point_world_m[0], (0, -0.6, 0))
    assert np.isinf(hits.distance_m[1]) and np.all(np.isnan(hits.point_world_m[1])) and hits.face[1] == -1


def test_raycast_ignores_back_faces(full):
    # from under the table looking up: the table's top is seen from behind, its bottom face from the front
    hits = full.raycast([0.0, -0.3, -0.5], [0, 0, 1])
    np.testing.assert_allclose(hits.point_world_m[0], (0, -0.3, -0.03))


def test_raycast_bad_input(full):
    with pytest.raises(ValueError):
        full.raycast(np.zeros((2, 3)), np.zeros((3, 3)))
    with pytest.raises(ValueError):
        full.raycast([0, 0, 1], [0, 0, 0])
    with pytest.raises(ValueError):
        full.raycast([0, 0, np.nan], [0, 0, 1])


def test_moving_and_removing(full):
    T = np.array(full.group_poses["box"])
    T[0, 3] -= 0.2
    moved = full.with_group_pose("box", T)
    ids, corners = moved.marker_corners_world()
    before = dict(zip(*full.marker_corners_world()))
    np.testing.assert_allclose(dict(zip(ids, corners))[20], before[20] - (0.2, 0, 0))
    without = full.without("box", "side_wall")
    assert "box" not in without.group_poses and 20 not in without.face_marker_ids
    with pytest.raises(KeyError):
        full.without("chair")
    with pytest.raises(KeyError):
        full.with_group_pose("crate", T)
    with pytest.raises(ValueError):
        full.with_group_pose("box", np.zeros((4, 4)))


def _scene_file(tmp_path, body: str):
    path = tmp_path / "scene.toml"
    path.write_text(f'format = 1\nworkspace = "{default_workspace_path().as_posix()}"\n' + body)
    return path


@pytest.mark.parametrize("body, message", [
    ('[[plane]]\nname = "p"\ncenter_m = [0, 0, 0]\nnormal = [0, 0, 1]\nsize_m = [1, 1]\ncolour = [1, 2, 3]\n',
     "plane[0]: unknown key(s) 'colour'"),
    ('[[plane]]\nname = "p"\ncenter_m = [0, 0, 0]\nnormal = [0, 0, 1]\nsize_m = [1, 0]\n', "plane[0].size_m"),
    ('[[box]]\nname = "b"\ncenter_m = [0, 0, 0]\nsize_m = [1, 1, -1]\n', "box[0].size_m"),
    ('[[box]]\nname = "b"\ncenter_m = [0, 0, 0]\nsize_m = [1, 1, 1]\ncolor_bgr = [0, 0, 300]\n', "0..255"),
    ('[[box]]\nname = "b"\ncenter_m = [0, 0, 0]\nsize_m = [1, 1, 1]\n[[box]]\nname = "b"\ncenter_m = [0, 0, 0]\n'
     'size_m = [1, 1, 1]\n', "duplicate name 'b'"),
    ('[[group]]\nname = "crate"\nposition_m = [0, 0, 0]\nsize_m = [1, 1, 1]\n', "has no group 'crate'"),
    ('[[group]]\nname = "box"\nposition_m = [0, 0, 0]\nquat_wxyz = [1, 1, 0, 0]\nsize_m = [1, 1, 1]\n',
     "unit quaternion"),
    ('[[location]]\nname = "l"\npoint_m = [0, 0, 0]\nnormal = [0, 0, 1]\nsurface = "moon"\n', "no surface named"),
    ('lights = 3\n', "unknown key(s) 'lights'"),
])
def test_bad_scene_files_are_rejected(tmp_path, body, message):
    path = _scene_file(tmp_path, body)
    with pytest.raises(ValueError) as info:
        load_scene(path)
    assert str(path) in str(info.value) and message in str(info.value)


def test_include_and_exclude_must_name_something():
    with pytest.raises(ValueError, match="include: no surface or group named 'chair'"):
        load_scene(default_scene_path(), include=["chair"])
    scene = load_scene(default_scene_path(), exclude=["floor"])
    assert "floor" not in {s.name for s in scene.surfaces}
