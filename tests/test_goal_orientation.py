"""Goal orientation from a surface normal: thesis Eq. 5.2–5.4 and the §6.1 goals."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from pupil_plugin.core.goal_orientation import DEGENERATE_CONE_DEG, goal_from_surface, orientation_from_z_axis
from shared.geometry import check_rotation_matrix

directions = st.tuples(*[st.floats(-1, 1, allow_nan=False) for _ in range(3)]).map(np.array).filter(
    lambda v: np.linalg.norm(v) > 1e-2)


@given(directions)
def test_orientation_is_a_rotation_with_the_requested_z_axis(z):
    R = orientation_from_z_axis(z)
    check_rotation_matrix(R, tol=1e-9)
    assert np.allclose(R[:, 2], z / np.linalg.norm(z))


_COS_CONE = np.cos(np.radians(DEGENERATE_CONE_DEG))


@given(directions.filter(lambda v: abs(v[1]) / np.linalg.norm(v) < _COS_CONE - 1e-9))
def test_outside_the_cone_x_is_eq_5_4(z):
    # Eq. 5.4: x = ŷ × z, so x lies in the world X-Z plane (no world-y component) and projects onto the
    # X-Y plane along world X.
    R = orientation_from_z_axis(z)
    expected = np.cross((0.0, 1.0, 0.0), z)
    assert np.allclose(R[:, 0], expected / np.linalg.norm(expected), atol=1e-9)
    assert abs(R[1, 0]) < 1e-9


def test_thesis_section_6_1_goals():
    # Location #2: table point (0, -0.6, 0), normal up -> goal 0.15 m above, tool z = (0, 0, -1).
    T = goal_from_surface((0.0, -0.6, 0.0), (0.0, 0.0, 1.0), offset_m=0.15)
    assert np.allclose(T[:3, 3], (0.0, -0.6, 0.15))
    assert np.allclose(T[:3, 2], (0.0, 0.0, -1.0))
    # Location #1 of §6.1: orientation (-0.584, 0, -0.812) is the tool z of a surface with normal (0.584, 0, 0.812).
    n = np.array([0.584, 0.0, 0.812])
    T = goal_from_surface((-0.584, -0.3, 0.144), n)
    assert np.allclose(T[:3, 2], -n / np.linalg.norm(n), atol=1e-9)
    assert np.allclose(T[:3, 3], np.array([-0.584, -0.3, 0.144]) + 0.15 * n / np.linalg.norm(n))


def test_degenerate_normal_parallel_to_world_y():
    # §5.1 location #3: a wall whose normal is (0, -1, 0); ŷ × z vanishes and x is world -X.
    for tool_z in ((0.0, 1.0, 0.0), (0.0, -1.0, 0.0)):
        R = orientation_from_z_axis(tool_z)
        check_rotation_matrix(R, tol=1e-9)
        assert np.allclose(R[:, 2], tool_z)
        assert np.allclose(R[:, 0], (-1, 0, 0))


def _roll_between_deg(R_a, R_b):
    """Angle between two poses' x axes, degrees."""
    return np.degrees(np.arccos(np.clip(R_a[:, 0] @ R_b[:, 0], -1.0, 1.0)))


def test_a_wall_facing_the_robot_keeps_one_roll_under_normal_noise():
    # Before the cone, 0.2° of normal noise on this wall rolled the tool by up to 180° between two looks.
    rng = np.random.default_rng(3)
    wall = orientation_from_z_axis((0.0, 1.0, 0.0))
    for _ in range(200):
        noisy = np.array([0.0, 1.0, 0.0]) + rng.normal(0.0, np.radians(0.2), 3)
        assert _roll_between_deg(orientation_from_z_axis(noisy), wall) < 1.0


def test_tabletop_to_upright_wall_keeps_one_roll():
    # Tool z from straight down (a tabletop) through boards leaning back to the upright wall, across the cone's
    # edge: Eq. 5.4 gives x = -X all the way, and the cone keeps it.
    for t_deg in np.linspace(0.0, 90.0, 181):
        t = np.radians(t_deg)
        for sign in (1.0, -1.0):
            R = orientation_from_z_axis((0.0, sign * np.cos(t), -np.sin(t)))
            assert np.allclose(R[:, 0], (-1, 0, 0), atol=1e-12), (t_deg, sign)


def test_the_roll_jumps_at_the_cone_edge_for_a_wall_turned_about_the_vertical():
    # The price of a steady roll inside the cone (no continuous rule can match Eq. 5.4 outside it): an upright wall
    # turned about the vertical changes roll by 90° as its normal leaves the cone.
    def turned(deg):
        return orientation_from_z_axis((np.sin(np.radians(deg)), np.cos(np.radians(deg)), 0.0))

    inside, outside = turned(DEGENERATE_CONE_DEG - 0.01), turned(DEGENERATE_CONE_DEG + 0.01)
    assert np.allclose(outside[:, 0], (0, 0, -1), atol=1e-9)  # Eq. 5.4
    assert _roll_between_deg(inside, outside) == pytest.approx(90.0, abs=0.1)


@pytest.mark.parametrize("bad", [(0, 0, 0), (np.nan, 0, 1), (1, 2)])
def test_bad_vectors_are_refused(bad):
    with pytest.raises(ValueError):
        orientation_from_z_axis(bad)


def test_bad_goal_arguments_are_refused():
    with pytest.raises(ValueError, match="offset_m"):
        goal_from_surface((0, 0, 0), (0, 0, 1), offset_m=-0.1)
    with pytest.raises(ValueError, match="point_world_m"):
        goal_from_surface((0, np.inf, 0), (0, 0, 1))
