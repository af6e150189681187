"""Workspace files: the shipped thesis layout and the strict loader."""

from __future__ import annotations

import copy
import tomllib

import cv2
import numpy as np
import pytest

from pupil_plugin.core.workspace import (
    default_workspace_path,
    load_workspace,
    marker_pose,
    workspace_from_dict,
)
from shared.geometry import check_transform, invert_transform


@pytest.fixture(scope="module")
def ws():
    return load_workspace(default_workspace_path())


@pytest.fixture
def raw():
    with default_workspace_path().open("rb") as f:
        return tomllib.load(f)


# --- the thesis layout -------------------------------------------------------------------------------


def test_thesis_layout_has_17_static_markers_and_14_targets(ws):
    assert ws.dictionary == "DICT_4X4_50"
    assert ws.marker_size_m == pytest.approx(0.056)
    assert ws.static_ids == tuple(range(17))
    # Figure 30: 70 selections = 5 per world marker, so 14 selectable markers (the table grid).
    assert ws.target_ids == tuple(range(14))


def test_base_markers_at_thesis_positions(ws):
    expected = {14: (0.043, 0, 0.15), 15: (0, -0.043, 0.15), 16: (-0.043, 0, 0.15)}
    for marker_id, position in expected.items():
        marker = ws.static_marker(marker_id)
        np.testing.assert_allclose(marker.center_world_m, position, atol=1e-12)
        # facing outwards, horizontally
        radial = np.array(position[:2]) / np.linalg.norm(position[:2])
        np.testing.assert_allclose(marker.normal_world, [*radial, 0.0], atol=1e-12)
        assert not marker.target and marker.T_world_goal is None


def test_table_grid_is_35_by_30_cm_on_the_table(ws):
    centres = np.array([ws.static_marker(i).center_world_m for i in range(14)])
    assert np.all(centres[:, 2] == 0)
    assert sorted(set(np.round(centres[:, 0], 3))) == [-0.7, -0.35, 0.0, 0.35, 0.7]
    assert sorted(set(np.round(centres[:, 1], 3))) == [-0.6, -0.3, 0.0]
    # within a 160 x 80 cm table that has the robot on it
    assert np.ptp(centres[:, 0]) + ws.marker_size_m < 1.6 and np.ptp(centres[:, 1]) + ws.marker_size_m < 0.8


def test_marker_7_goal_is_the_thesis_goal(ws):
    np.testing.assert_allclose(ws.static_marker(7).center_world_m, (0, -0.6, 0), atol=1e-12)
    T = ws.goal_world(7)
    check_transform(T)
    np.testing.assert_allclose(T[:3, 3], (0, -0.6, 0.2), atol=1e-12)
    np.testing.assert_allclose(T[:3, 2], (0, 0, -1), atol=1e-12)


def test_default_goals_are_20_cm_up_tool_down(ws):
    # The far corners #2 and #13 are the exception: 20 cm above them is out of the arm's reach, so they are pulled in.
    pulled_in = {2: (-0.64, -0.55, 0.2), 13: (0.64, -0.55, 0.2)}
    for marker_id in ws.target_ids:
        marker = ws.static_marker(marker_id)
        expected = pulled_in.get(marker_id, marker.center_world_m + (0, 0, 0.2))
        np.testing.assert_allclose(marker.T_world_goal[:3, 3], expected, atol=1e-12)
        np.testing.assert_allclose(marker.T_world_goal[:3, 2], (0, 0, -1), atol=1e-12)
        np.testing.assert_allclose(marker.box_size_m, (0.15, 0.15, 0.15))


def test_box_group_goal_at_known_place_is_thesis_goal(ws):
    group = ws.group("box")
    assert len(group.markers) >= 3
    np.testing.assert_allclose(group.box_size_m, (0.32, 0.29, 0.16))
    # The box's known place (scene file): centre (0.45, -0.35, 0.11), group x up, z towards +x.
    T_world_group = np.eye(4)
    T_world_group[:3, :3] = np.column_stack([(0, 0, 1), (0, -1, 0), (1, 0, 0)])
    T_world_group[:3, 3] = (0.45, -0.35, 0.11)
    T_world_goal = T_world_group @ ws.group_goal("box")
    np.testing.assert_allclose(T_world_goal[:3, 3], (0.3, -0.35, 0.21), atol=1e-12)
    np.testing.assert_allclose(T_world_goal[:3, 2], (1, 0, 0), atol=1e-12)
    # markers lie on the box's 22 x 19 face (z = +3 cm) and inside it
    ids, corners = ws.group_corners("box")
    assert ws.group_of(int(ids[0])) is group and ws.group_of(7) is None
    np.testing.assert_allclose(corners[..., 2], 0.03)
    assert np.all(np.abs(corners[..., 0]) < 0.11) and np.all(np.abs(corners[..., 1]) < 0.095)


def test_corner_order_matches_opencv_ippe_square(ws):
    """IPPE_SQUARE only accepts ArUco's corner order; it must recover the true marker pose from our corners."""
    K = np.array([[900.0, 0, 640], [0, 900, 360], [0, 0, 1]])
    s = ws.marker_size_m
    object_points = np.array([[-s / 2, s / 2, 0], [s / 2, s / 2, 0], [s / 2, -s / 2, 0], [-s / 2, -s / 2, 0]])
    for marker_id, position_camera in [(7, (0.1, 0.05, 1.2)), (14, (-0.2, 0.1, 1.5))]:
        marker = ws.static_marker(marker_id)
        # a camera looking straight at the marker face from 1.2-1.5 m, rolled by 20°
        R_camera_marker = cv2.Rodrigues(np.array([0.2, -0.3, 0.35]))[0] @ np.diag([1.0, -1.0, -1.0])
        T_camera_marker = np.eye(4)
        T_camera_marker[:3, :3] = R_camera_marker
        T_camera_marker[:3, 3] = position_camera
        T_camera_world = T_camera_marker @ invert_transform(marker.T_world_marker)
        corners_camera = ws.marker_corners_world(marker_id) @ T_camera_world[:3, :3].T + T_camera_world[:3, 3]
        pixels = corners_camera[:, :2] / corners_camera[:, 2:] * 900 + (640, 360)
        ok, rvec, tvec = cv2.solvePnP(object_points, pixels, K, None, flags=cv2.SOLVEPNP_IPPE_SQUARE)
        assert ok
        np.testing.assert_allclose(cv2.Rodrigues(rvec)[0], R_camera_marker, atol=1e-6)
        np.testing.assert_allclose(tvec.ravel(), position_camera, atol=1e-6)


def test_static_corners_world_is_all_markers(ws):
    ids, corners = ws.static_corners_world()
    assert ids.tolist() == list(range(17)) and corners.shape == (17, 4, 3)
    np.testing.assert_allclose(corners[7], ws.marker_corners_world(7))
    edges = np.linalg.norm(np.diff(corners, axis=1, append=corners[:, :1]), axis=2)
    np.testing.assert_allclose(edges, ws.marker_size_m)


def test_marker_pose_default_up():
    T = marker_pose((0, 0, 0), (0, 0, 1))
    np.testing.assert_allclose(T[:3, 1], (-1, 0, 0))
    T = marker_pose((0, 0, 0), (0, -1, 0))
    np.testing.assert_allclose(T[:3, 1], (0, 0, 1))
    check_transform(T)
    with pytest.raises(ValueError, match="parallel"):
        marker_pose((0, 0, 0), (0, 0, 1), up=(0, 0, 2))


# --- strict loading ----------------------------------------------------------------------------------


def _write(tmp_path, text: str):
    path = tmp_path / "ws.toml"
    path.write_text(text)
    return path


_MINIMAL = """
format = 1
dictionary = "DICT_4X4_50"
marker_size_m = 0.05
[[marker]]
id = 3
position_m = [0, 0, 0]
normal = [0, 0, 1]
"""


def test_minimal_file_loads_with_defaults(tmp_path):
    ws = load_workspace(_write(tmp_path, _MINIMAL))
    assert ws.name == "ws" and ws.static_ids == (3,) and ws.groups == ()
    np.testing.assert_allclose(ws.goal_world(3)[:3, 3], (0, 0, 0.2))


@pytest.mark.parametrize(
    "edit, key, message",
    [
        (lambda d: d.update(colour="red"), "ws.toml", "unknown key"),
        (lambda d: d["marker"][0].update(postion_m=[0, 0, 0]), "marker[0]", "'postion_m'"),
        (lambda d: d["marker"].append(dict(d["marker"][0])), "marker[17].id", "duplicate marker id 0"),
        (lambda d: d["group"][0]["marker"][0].update(id=7), "group[0].marker[0].id", "duplicate marker id 7"),
        (lambda d: d["group"][0]["marker"].__delitem__(slice(2, None)), "group[0].marker", "at least 3"),
        (lambda d: d["group"][0].update(box_m=[0.3, 0.0, 0.1]), "group[0].box_m", "> 0"),
        (lambda d: d["group"][0].update(box_m=[0.3, 0.2]), "group[0].box_m", "3 numbers"),
        (lambda d: d["defaults"].update(box_m=[0.1, -0.1, 0.1]), "defaults.box_m", "> 0"),
        (lambda d: d.update(marker_size_m=0), "marker_size_m", "> 0"),
        (lambda d: d.update(marker_size_m="big"), "marker_size_m", "finite number"),
        (lambda d: d.update(marker_size_m=float("nan")), "marker_size_m", "finite number"),
        (lambda d: d.update(dictionary="DICT_9X9_1"), "dictionary", "not an OpenCV ArUco dictionary"),
        (lambda d: d["marker"][0].update(id=50), "marker[0].id", "outside DICT_4X4_50"),
        (lambda d: d["marker"][0].update(id=True), "marker[0].id", "integer"),
        (lambda d: d["marker"][0].update(normal=[0, 0, 0]), "marker[0].normal", "zero"),
        (lambda d: d["marker"][0].update(up=[0, 0, 5]), "marker[0].up", "parallel"),
        (lambda d: d["marker"][0].update(goal={"position_m": [0, 0, 1]}), "marker[0].goal", "exactly one"),
        (lambda d: d["marker"][0].update(goal={"position_m": [0, 0, 1], "tool_z": [0, 0, -1],
                                               "quat_wxyz": [1, 0, 0, 0]}), "marker[0].goal", "exactly one"),
        (lambda d: d["marker"][0].update(goal={"position_m": [0, 0, 1], "tool_y": [0, 0, -1]}),
         "marker[0].goal", "'tool_y'"),
        (lambda d: d["group"][0].update(goal={"position_m": [0, 0, 1], "quat_wxyz": [1, 0, 0, 1]}),
         "group[0].goal.quat_wxyz", "unit quaternion"),
        (lambda d: d["marker"][14].update(goal={"position_m": [0, 0, 1], "tool_z": [0, 0, -1]}),
         "marker[14]", "target = false"),
        (lambda d: d["marker"][0].update(target="yes"), "marker[0].target", "true or false"),
        (lambda d: d.update(format=2), "format", "unsupported format version"),
        (lambda d: d.update(marker={"id": 1}), "marker", "array of tables"),
        (lambda d: d["group"].append(copy.deepcopy(d["group"][0])), "group[1].name", "duplicate group name"),
        (lambda d: d["marker"][0].pop("normal"), "marker[0]", "missing key(s) 'normal'"),
    ],
)
def test_bad_workspace_is_rejected_naming_file_and_key(raw, edit, key, message):
    edit(raw)
    with pytest.raises(ValueError) as info:
        workspace_from_dict(raw, source="ws.toml")
    text = str(info.value)
    assert text.startswith("ws.toml") and key in text and message in text


def test_invalid_toml_names_the_file(tmp_path):
    path = _write(tmp_path, "format = = 1\n")
    with pytest.raises(ValueError, match="ws.toml: not valid TOML"):
        load_workspace(path)


def test_empty_workspace_is_rejected(tmp_path):
    with pytest.raises(ValueError, match="no markers"):
        load_workspace(_write(tmp_path, 'format = 1\ndictionary = "DICT_4X4_50"\nmarker_size_m = 0.05\n'))


def test_lookups_raise_key_error_for_unknown_names(ws):
    with pytest.raises(KeyError):
        ws.static_marker(42)
    with pytest.raises(KeyError):
        ws.group("crate")
    with pytest.raises(KeyError, match="not a target"):
        ws.goal_world(15)


def test_loaded_arrays_are_read_only(ws):
    with pytest.raises(ValueError):
        ws.static_marker(0).T_world_marker[0, 3] = 1.0


def test_every_shipped_target_goal_is_one_the_daemon_takes_from_home():
    # A goal the envelope refuses (the Jaco²'s 0.9 m reach, a keep-out volume, the workspace box) would be a marker
    # the user can select but the arm never goes to. The two far corners' goals are pulled in for that.
    from robot_daemon.config import config_from_dict
    from robot_daemon.jaco2_kinematics import J2N6S300, forward
    from robot_daemon.safety_envelope import EnvelopeState, check_goal
    from shared.geometry import quat_from_matrix
    from shared.messages import GoalPose

    workspace = load_workspace(default_workspace_path())
    safety = config_from_dict({}).safety
    home_m = forward(J2N6S300.home_q_rad)[:3, 3]
    now_ns = 1_765_000_000_000_000_000
    targets = [m.id for m in workspace.static_markers if m.target]
    assert len(targets) == 14
    for sequence, marker_id in enumerate(targets, start=1):
        T = workspace.goal_world(marker_id)
        goal = GoalPose(sequence=sequence, t_unix_ns=now_ns, position_m=tuple(T[:3, 3]),
                        orientation_wxyz=tuple(quat_from_matrix(T[:3, :3])), method="closest_marker",
                        target_id=f"marker:{marker_id}", quality=1.0, tracker_id="t1")
        verdict, _ = check_goal(goal, EnvelopeState(), safety, now_unix_ns=now_ns, now_monotonic_s=100.0,
                                arm_position_m=tuple(home_m))
        assert verdict, f"marker {marker_id}: {verdict.reason}"
