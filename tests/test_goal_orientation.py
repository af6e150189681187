"""Goal orientation from a surface normal: thesis Eq. 5.2–5.4 and the §6.1 goals."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from pupil_plugin.core.goal_orientation import goal_from_surface, orientation_from_z_axis
from shared.geometry import check_rotation_matrix

directions = st.tuples(*[st.floats(-1, 1, allow_nan=False) for _ in range(3)]).map(np.array).filter(
    lambda v: np.linalg.norm(v) > 1e-2)


@given(directions)
def test_orientation_is_a_rotation_with_the_requested_z_axis(z):
    R = orientation_from_z_axis(z)
    check_rotation_matrix(R, tol=1e-9)
    assert np.allclose(R[:, 2], z / np.linalg.norm(z))


@given(directions.filter(lambda v: abs(v[1]) / np.linalg.norm(v) < 0.999))
def test_x_axis_projects_onto_world_x(z):
    # Eq. 5.4's purpose: the pose's x axis lies in the world X-Z plane (no world-y component)
    # and therefore projects onto the X-Y plane along world X.
    R = orientation_from_z_axis(z)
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
    # §5.1 location #3: a wall whose normal is (0, -1, 0); ŷ × z vanishes.
    R = orientation_from_z_axis((0.0, 1.0, 0.0))
    check_rotation_matrix(R, tol=1e-9)
    assert np.allclose(R[:, 2], (0, 1, 0))
    assert np.allclose(R[:, 0], (1, 0, 0))
    R = orientation_from_z_axis((0.0, -1.0, 0.0))
    check_rotation_matrix(R, tol=1e-9)


def test_near_the_degenerate_axis_the_rule_still_holds():
    near = orientation_from_z_axis((1e-4, -1.0, 0.0))
    assert near[1, 0] == pytest.approx(0.0, abs=1e-9)


@pytest.mark.parametrize("bad", [(0, 0, 0), (np.nan, 0, 1), (1, 2)])
def test_bad_vectors_are_refused(bad):
    with pytest.raises(ValueError):
        orientation_from_z_axis(bad)


def test_bad_goal_arguments_are_refused():
    with pytest.raises(ValueError, match="offset_m"):
        goal_from_surface((0, 0, 0), (0, 0, 1), offset_m=-0.1)
    with pytest.raises(ValueError, match="point_world_m"):
        goal_from_surface((0, np.inf, 0), (0, 0, 1))
