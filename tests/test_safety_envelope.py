"""The safety envelope: each check refuses what it must, and nothing outside the envelope is ever accepted."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.optimize import lsq_linear, minimize_scalar

from robot_daemon.safety_envelope import (
    HARD_MAX_SPEED_M_S,
    EnvelopeConfig,
    EnvelopeState,
    KeepOutBox,
    KeepOutCylinder,
    check_command,
    check_goal,
)
from shared.messages import ArmCommand, CommandKind, GoalPose

NOW_NS = 1_765_000_000_000_000_000
HOME = (0.2128, -0.2566, 0.5069)
CONFIG = EnvelopeConfig()


def goal(position=(0.0, -0.6, 0.2), *, sequence=1, age_ms=10.0, ttl_ms=500, tracker="tracker"):
    return GoalPose(sequence=sequence, t_unix_ns=int(NOW_NS - age_ms * 1e6), position_m=position,
                    orientation_wxyz=(0.0, 1.0, 0.0, 0.0), method="closest_marker", target_id="marker:7",
                    quality=0.9, ttl_ms=ttl_ms, tracker_id=tracker)


def judge(g, state=EnvelopeState(), config=CONFIG, *, now_s=100.0, arm=HOME):
    return check_goal(g, state, config, now_unix_ns=NOW_NS, now_monotonic_s=now_s, arm_position_m=arm)


def test_thesis_goals_are_accepted_with_capped_limits():
    state = EnvelopeState()
    for i, position in enumerate([(0.0, -0.6, 0.2), (0.3, -0.35, 0.21), (0.0, -0.6, 0.15)], start=1):
        verdict, state = judge(goal(position, sequence=i), state, now_s=100.0 + i)
        assert verdict and verdict.check == "ok", verdict.reason
        assert verdict.limits.max_speed_m_s <= HARD_MAX_SPEED_M_S


@pytest.mark.parametrize("make, check, words", [
    (lambda: goal(age_ms=600), "freshness", "old"),
    (lambda: goal(age_ms=300, ttl_ms=200), "freshness", "limit 200"),
    (lambda: goal(age_ms=-500), "freshness", "future"),
    (lambda: goal((1.5, 0.0, 0.3)), "workspace", "outside"),
    (lambda: goal((0.0, -0.85, 0.6)), "reach", "from the shoulder"),
    (lambda: goal((0.05, 0.0, 0.3)), "reach", "closer than"),
    (lambda: goal((0.3, -0.5, 0.01)), "keep_out", "table surface"),
    (lambda: goal((0.13, 0.0, 0.05)), "keep_out", "robot base"),
])
def test_each_check_refuses_with_its_name(make, check, words):
    verdict, _ = judge(make())
    assert not verdict and verdict.check == check and words in verdict.reason


def test_replays_and_old_sequences_are_refused():
    verdict, state = judge(goal(sequence=5))
    assert verdict
    for seq in (5, 4):
        verdict, state = judge(goal(sequence=seq), state, now_s=200.0)
        assert not verdict and verdict.check == "sequence"
    verdict, _ = judge(goal(sequence=6), state, now_s=200.0)
    assert verdict
    other, _ = judge(goal(sequence=1, tracker="other"), state, now_s=200.0)
    assert other  # sequences are per tracker


def test_rate_limit():
    verdict, state = judge(goal(sequence=1), now_s=10.0)
    assert verdict
    verdict, state = judge(goal(sequence=2), state, now_s=10.2)
    assert not verdict and verdict.check == "rate"
    verdict, _ = judge(goal(sequence=3), state, now_s=10.6)
    assert verdict


def test_path_through_the_base_is_refused_and_unknown_arm_position_too():
    verdict, _ = judge(goal((-0.25, 0.25, 0.25)), arm=(0.25, -0.25, 0.25))  # straight through the column
    assert not verdict and verdict.check == "path" and "robot base" in verdict.reason
    verdict, _ = judge(goal(), arm=None)
    assert not verdict and verdict.check == "arm"
    verdict, _ = judge(goal(), arm=(np.nan, 0, 0))
    assert not verdict and verdict.check == "arm"


def test_an_arm_resting_in_a_volume_may_leave_it():
    verdict, _ = judge(goal((0.3, -0.5, 0.3)), arm=(0.3, -0.5, 0.02))  # starts just above the table top
    assert verdict, verdict.reason


def test_allowed_trackers_and_frames():
    config = EnvelopeConfig(allowed_trackers=("alice",))
    verdict, _ = judge(goal(tracker="mallory"), config=config)
    assert not verdict and verdict.check == "tracker"
    assert judge(goal(tracker="alice"), config=config)[0]


def test_commands_from_a_tracker_outside_the_allowed_list_are_refused():
    config = EnvelopeConfig(allowed_trackers=("alice",))
    for kind in (CommandKind.HOME, CommandKind.GRIPPER_OPEN, CommandKind.STOP):  # a stop from mallory too
        command = ArmCommand(sequence=1, t_unix_ns=NOW_NS, kind=kind, tracker_id="mallory")
        verdict, state = check_command(command, EnvelopeState(), config, now_unix_ns=NOW_NS, now_monotonic_s=1.0)
        assert not verdict and verdict.check == "tracker" and "'mallory'" in verdict.reason
        assert state == EnvelopeState()  # its sequence is not recorded
    home = ArmCommand(sequence=1, t_unix_ns=NOW_NS, kind=CommandKind.HOME, tracker_id="alice")
    assert check_command(home, EnvelopeState(), config, now_unix_ns=NOW_NS, now_monotonic_s=1.0)[0]


def test_commands():
    stop = ArmCommand(sequence=1, t_unix_ns=NOW_NS, kind=CommandKind.STOP)
    config = EnvelopeConfig(min_command_interval_s=1.0)
    verdict, state = check_command(stop, EnvelopeState(), config, now_unix_ns=NOW_NS, now_monotonic_s=1.0)
    assert verdict
    home = ArmCommand(sequence=2, t_unix_ns=NOW_NS, kind=CommandKind.HOME)
    verdict, state = check_command(home, state, config, now_unix_ns=NOW_NS, now_monotonic_s=1.1)
    assert not verdict and verdict.check == "rate"
    stop2 = ArmCommand(sequence=3, t_unix_ns=NOW_NS, kind=CommandKind.STOP)
    verdict, state = check_command(stop2, state, config, now_unix_ns=NOW_NS, now_monotonic_s=1.2)
    assert verdict  # stop is never rate limited
    verdict, _ = check_command(stop2, state, config, now_unix_ns=NOW_NS, now_monotonic_s=5.0)
    assert not verdict and verdict.check == "sequence"
    old = ArmCommand(sequence=9, t_unix_ns=NOW_NS - 2_000_000_000, kind=CommandKind.HOME)
    verdict, _ = check_command(old, state, config, now_unix_ns=NOW_NS, now_monotonic_s=9.0)
    assert not verdict and verdict.check == "freshness"


def test_wrong_types_are_refused_not_raised():
    verdict, _ = check_goal({"position_m": (0, 0, 0)}, EnvelopeState(), CONFIG, now_unix_ns=NOW_NS,
                            now_monotonic_s=0.0, arm_position_m=HOME)
    assert not verdict and verdict.check == "schema"


@pytest.mark.parametrize("kwargs", [
    dict(max_speed_m_s=0.5), dict(max_angular_speed_rad_s=2.0), dict(reach_m=0.1, min_reach_m=0.2),
    dict(workspace_min_m=(0, 0, 0), workspace_max_m=(1, 1, 0)), dict(keep_out=("table",)),
])
def test_invalid_configurations(kwargs):
    with pytest.raises(ValueError):
        EnvelopeConfig(**kwargs)
    with pytest.raises(ValueError):
        KeepOutBox("x", (0, 0, 0), (0, 1, 1))
    with pytest.raises(ValueError):
        KeepOutCylinder("x", (0, 0), -1.0, 0.0, 1.0)


# --- the property: nothing outside the envelope is ever accepted ---------------------------------------

coords = st.floats(-1.5, 1.5, allow_nan=False)


@settings(max_examples=400, deadline=None)
@given(
    positions=st.lists(st.tuples(coords, coords, st.floats(-0.3, 1.4, allow_nan=False)), min_size=1, max_size=8),
    ages=st.lists(st.floats(-300, 900), min_size=8, max_size=8),
    sequences=st.lists(st.integers(0, 12), min_size=8, max_size=8),
    gaps=st.lists(st.floats(0.0, 2.0), min_size=8, max_size=8),
)
def test_accepted_goals_are_inside_the_envelope(positions, ages, sequences, gaps):
    state, now_s, arm = EnvelopeState(), 50.0, np.array(HOME)
    last_sequence, last_accept_s = -1, -np.inf
    for position, age_ms, sequence, gap in zip(positions, ages, sequences, gaps):
        now_s += gap
        g = goal(position, sequence=sequence, age_ms=age_ms)
        verdict, state = judge(g, state, now_s=now_s, arm=arm)
        if not verdict:
            continue
        p = np.asarray(position)
        # Independent restatement of the envelope.
        assert -CONFIG.max_clock_skew_ms <= age_ms <= CONFIG.max_age_ms
        assert sequence > last_sequence and now_s - last_accept_s >= CONFIG.min_goal_interval_s
        assert np.all(p >= CONFIG.workspace_min_m) and np.all(p <= CONFIG.workspace_max_m)
        assert CONFIG.min_reach_m <= np.linalg.norm(p - (0.0, 0.0, 0.2755)) <= CONFIG.reach_m
        for t in np.linspace(0, 1, 200):
            q = arm + t * (p - arm)
            assert not (q[2] <= 0.03 and -0.9 <= q[0] <= 0.9 and -0.9 <= q[1] <= 0.15), "path enters the table"
            assert not (np.hypot(q[0], q[1]) <= 0.14 and q[2] <= 0.32), "path enters the base"
        last_sequence, last_accept_s, arm = sequence, now_s, p


def test_nothing_decided_before_the_arm_became_ready_is_accepted():
    ready = EnvelopeState(not_before_unix_ns=NOW_NS - 50_000_000)  # the arm became ready 50 ms ago
    verdict, _ = judge(goal(age_ms=100), ready)  # young enough for freshness, but from the previous run
    assert not verdict and verdict.check == "freshness" and "before the arm became ready" in verdict.reason
    assert judge(goal(age_ms=10), ready)[0]
    home = ArmCommand(sequence=1, t_unix_ns=NOW_NS - 100_000_000, kind=CommandKind.HOME)
    verdict, _ = check_command(home, ready, CONFIG, now_unix_ns=NOW_NS, now_monotonic_s=1.0)
    assert not verdict and verdict.check == "freshness"
    stop = ArmCommand(sequence=2, t_unix_ns=NOW_NS - 100_000_000, kind=CommandKind.STOP)
    assert check_command(stop, ready, CONFIG, now_unix_ns=NOW_NS, now_monotonic_s=1.0)[0]  # a stop always may


# --- the path check is exact: no keep-out volume is thin enough to slip between two checked points -----------

PATH_CONFIG = dict(min_goal_interval_s=0.0, workspace_min_m=(-10.0, -10.0, -10.0), workspace_max_m=(10.0, 10.0, 10.0),
                   reach_m=10.0, min_reach_m=0.0)


def judge_path(volumes, arm, target):
    return judge(goal(tuple(float(v) for v in target)), config=EnvelopeConfig(keep_out=tuple(volumes), **PATH_CONFIG),
                 arm=tuple(float(v) for v in arm))[0]


def distance_to(volume, points_m):
    """Euclidean distance from each point to the closed volume (0 inside), written independently of the module."""
    p = np.atleast_2d(np.asarray(points_m, dtype=float))
    if isinstance(volume, KeepOutBox):
        excess = np.maximum(np.maximum(np.subtract(volume.min_m, p), np.subtract(p, volume.max_m)), 0.0)
        return np.hypot(np.hypot(excess[:, 0], excess[:, 1]), excess[:, 2])  # no underflow of tiny excesses
    radial = np.hypot(p[:, 0] - volume.center_xy_m[0], p[:, 1] - volume.center_xy_m[1])
    beyond_z = np.maximum(np.maximum(volume.z_min_m - p[:, 2], p[:, 2] - volume.z_max_m), 0.0)
    return np.hypot(np.maximum(radial - volume.radius_m, 0.0), beyond_z)


def box_segment_distance(box, start, end):
    """min |start + t (end - start) - q| over t in [0, 1], q in the box: a bounded least-squares problem."""
    start, direction = np.asarray(start, float), np.subtract(end, start)
    a = np.hstack([direction[:, None], -np.eye(3)])
    fit = lsq_linear(a, -start, bounds=([0.0, *box.min_m], [1.0, *box.max_m]), method="bvls", tol=1e-15)
    return float(np.linalg.norm(a @ fit.x + start))


def samples_on(start, end, spacing_m=1e-4):
    t = np.linspace(0.0, 1.0, max(2, int(np.ceil(np.linalg.norm(np.subtract(end, start)) / spacing_m)) + 1))
    return t, np.asarray(start, float) + t[:, None] * np.subtract(end, start)


@pytest.mark.parametrize("thickness_m", [5e-3, 1e-3, 1e-5])
def test_a_thin_pane_is_never_crossed(thickness_m):
    # The audit's case: a pane at x = 0.300 m; the arm at x = 0.25, every goal beyond the pane, some oblique.
    pane = KeepOutBox("glass pane", (0.30, -0.6, 0.0), (0.30 + thickness_m, 0.6, 1.0))
    for x_goal in np.arange(0.31, 0.60, 0.001):
        for y_goal, z_goal in ((-0.3, 0.4), (0.2, 0.7)):
            verdict = judge_path([pane], (0.25, -0.3, 0.4), (x_goal, y_goal, z_goal))
            assert not verdict and verdict.check == "path", (x_goal, verdict.reason)
            assert verdict.reason.endswith("the straight path from the arm crosses 'glass pane'")
    assert judge_path([pane], (0.25, -0.3, 0.4), (0.2999, 0.5, 0.9))  # up to the pane, not into it


def test_grazing_a_box_corner_or_edge_enters_it():
    box = KeepOutBox("shelf", (0.3, -0.5, 0.3), (0.5, -0.3, 0.5))
    corner, v = np.array([0.3, -0.3, 0.3]), np.array([1.0, 1.0, -1.0]) * 0.1  # meets the box at the corner only
    for shift, crosses in (((0, 0, 0), True), ((1e-6, -1e-6, 1e-6), True), ((-1e-6, 1e-6, -1e-6), False)):
        arm, target = corner + shift - v, corner + shift + v
        gap_m = 0.0 if crosses else 1e-6 * (8 / 3) ** 0.5  # the shift's part normal to the path
        assert box_segment_distance(box, arm, target) == pytest.approx(gap_m, abs=1e-12)
        verdict = judge_path([box], arm, target)
        assert bool(verdict) is not crosses, (shift, verdict.reason)
    # Along the edge x = 0.3, y = -0.3, then 1 µm outside of it, then lying in the face z = 0.5.
    assert not judge_path([box], (0.3, -0.3, 0.2), (0.3, -0.3, 0.6))
    assert judge_path([box], (0.3 - 1e-6, -0.3, 0.2), (0.3 - 1e-6, -0.3, 0.6))
    assert not judge_path([box], (0.2, -0.4, 0.5), (0.6, -0.4, 0.5))
    assert judge_path([box], (0.2, -0.4, 0.5 + 1e-6), (0.6, -0.4, 0.5 + 1e-6))


def test_grazing_a_cylinder_side_rim_or_cap_enters_it():
    post = KeepOutCylinder("post", (0.4, -0.4), 0.1, 0.2, 0.5)
    for y, crosses in ((-0.3, True), (-0.3 - 1e-6, True), (-0.3 + 1e-6, False)):  # tangent to the side at y = -0.3
        assert bool(judge_path([post], (0.2, y, 0.35), (0.6, y, 0.35))) is not crosses, y
    rim, v = np.array([0.5, -0.4, 0.5]), np.array([1.0, 0.0, -1.0]) * 0.1  # meets the top rim only
    for shift, crosses in ((0.0, True), (-1e-6, True), (1e-6, False)):
        offset = shift * np.array([1.0, 0.0, 1.0])
        assert bool(judge_path([post], rim + offset - v, rim + offset + v)) is not crosses, shift
    assert not judge_path([post], (0.2, -0.4, 0.5), (0.6, -0.4, 0.5))  # in the cap's plane, across it
    assert judge_path([post], (0.2, -0.4, 0.5 + 1e-6), (0.6, -0.4, 0.5 + 1e-6))
    disc = KeepOutCylinder("disc", (0.4, -0.4), 0.1, 0.4, 0.4005)  # 0.5 mm thick: crossed obliquely
    verdict = judge_path([disc], (0.35, -0.35, 0.3), (0.45, -0.42, 0.6))
    assert not verdict and verdict.check == "path" and "'disc'" in verdict.reason


def test_segments_starting_or_ending_on_a_face():
    box = KeepOutBox("shelf", (0.3, -0.5, 0.3), (0.5, -0.3, 0.5))
    other = KeepOutBox("bin", (0.3, -0.5, 0.6), (0.5, -0.3, 0.7))
    assert judge_path([box], (0.4, -0.4, 0.5), (0.4, -0.4, 0.55))  # from the top face, up and away
    # Starting on a face is starting inside (volumes are closed): the arm may leave, through the box...
    assert judge_path([box], (0.4, -0.4, 0.5), (0.4, -0.4, 0.25))
    # ...but may not enter another volume afterwards, even one whose face the goal sits just beyond.
    verdict = judge_path([box, other], (0.4, -0.4, 0.5), (0.4, -0.4, 0.7 + 1e-6))
    assert not verdict and verdict.check == "path" and "'bin'" in verdict.reason
    verdict = judge_path([box], (0.4, -0.4, 0.55), (0.4, -0.4, 0.5))  # the goal on the face is inside
    assert not verdict and verdict.check == "keep_out"
    assert judge_path([box], (0.4, -0.4, 0.55), (0.4, -0.4, 0.5 + 1e-6))  # stops 1 µm short of it
    assert not judge_path([box], (0.4, -0.4, 0.25), (0.4, -0.4, 0.5 + 1e-6))  # comes through it from below


def test_zero_length_paths():
    box = KeepOutBox("shelf", (0.3, -0.5, 0.3), (0.5, -0.3, 0.5))
    post = KeepOutCylinder("post", (0.4, -0.4), 0.1, 0.2, 0.25)
    for point in ((0.4, -0.4, 0.5 + 1e-6), (0.5 + 5e-9, -0.4, 0.4), (0.1, 0.1, 0.1)):
        assert judge_path([box, post], point, point), point
    for volume, inside, outside in ((box, (0.4, -0.4, 0.4), (0.6, -0.4, 0.4)),
                                    (post, (0.4, -0.4, 0.22), (0.4, -0.4, 0.3))):
        assert volume.segment_span(inside, inside) == (0.0, 1.0)
        assert volume.segment_span(outside, outside) is None


def test_starting_inside_touching_volumes_may_leave_both_but_not_reenter():
    low = KeepOutBox("low", (0.3, -0.5, 0.3), (0.5, -0.3, 0.5))
    high = KeepOutBox("high", (0.3, -0.5, 0.5), (0.5, -0.3, 0.6))  # shares low's top face
    far = KeepOutCylinder("far", (0.4, -0.4), 0.05, 0.8, 0.9)
    assert judge_path([high, low], (0.4, -0.4, 0.4), (0.4, -0.4, 0.7))  # low, straight into high, out
    verdict = judge_path([far, high, low], (0.4, -0.4, 0.4), (0.4, -0.4, 0.95))
    assert not verdict and verdict.check == "path" and "'far'" in verdict.reason
    verdict = judge_path([far, high], (0.4, -0.4, 0.2), (0.4, -0.4, 0.95))  # from outside: the first one met
    assert not verdict and "'high'" in verdict.reason


def test_a_corrupt_arm_position_is_refused_not_raised():
    for arm in ((1e300, 0.0, 0.0), (0.0, -1e200, 0.3), (150.0, 0.0, 0.0)):
        verdict, _ = judge(goal(), arm=arm)
        assert not verdict and verdict.check == "arm" and "not valid" in verdict.reason


# Volumes of every thickness from 1 µm, segments from anywhere, from the volume's faces and corners, or of length 0.
sizes = st.one_of(st.floats(1e-6, 5e-3), st.floats(0.01, 0.5))
centre = st.floats(-0.5, 0.5)
boxes = st.builds(lambda lo, size: KeepOutBox("box", lo, tuple(a + s for a, s in zip(lo, size))),
                  st.tuples(centre, centre, centre), st.tuples(sizes, sizes, sizes))
cylinders = st.builds(lambda xy, r, z, h: KeepOutCylinder("cylinder", xy, r, z, z + h),
                      st.tuples(centre, centre), sizes, centre, sizes)
free_points = st.tuples(*[st.floats(-1.0, 1.0)] * 3)


@st.composite
def segment_near(draw, volume):
    """Ends anywhere, on the volume's faces, corners or rims, equal, or the end beyond the volume's inside."""
    fractions = draw(st.tuples(*[st.floats(0, 1)] * 3))

    def point():
        if isinstance(volume, KeepOutBox):
            lo, hi = np.array(volume.min_m), np.array(volume.max_m)
            on_surface = lo + np.array(draw(st.tuples(*[st.floats(0, 1)] * 3))) * (hi - lo)
            axis, side = draw(st.integers(0, 2)), draw(st.integers(0, 1))
            on_surface[axis] = (lo, hi)[side][axis]
            corner = np.where(draw(st.tuples(*[st.booleans()] * 3)), hi, lo)
        else:
            angle, height = draw(st.floats(0, 2 * np.pi)), draw(st.floats(0, 1))
            rim = np.array([*np.add(volume.center_xy_m, volume.radius_m * np.array([np.cos(angle), np.sin(angle)])),
                            (volume.z_min_m, volume.z_max_m)[draw(st.integers(0, 1))]])
            on_surface, corner = rim.copy(), rim
            on_surface[2] = volume.z_min_m + height * (volume.z_max_m - volume.z_min_m)
        return tuple(draw(st.sampled_from([draw(free_points), tuple(on_surface), tuple(corner)])))

    if isinstance(volume, KeepOutBox):
        interior = np.add(volume.min_m, np.multiply(fractions, np.subtract(volume.max_m, volume.min_m)))
    else:
        radius, angle = volume.radius_m * fractions[0], 2 * np.pi * fractions[1]
        interior = np.array([volume.center_xy_m[0] + radius * np.cos(angle),
                             volume.center_xy_m[1] + radius * np.sin(angle),
                             volume.z_min_m + fractions[2] * (volume.z_max_m - volume.z_min_m)])
    start = point()
    through = tuple(np.add(start, draw(st.floats(1.0, 3.0)) * np.subtract(interior, start)))
    return start, draw(st.sampled_from([start, point(), through]))


@settings(max_examples=300, deadline=None)
@given(data=st.data(), volume=st.one_of(boxes, cylinders))
def test_segment_span_is_exactly_the_part_inside(data, volume):
    start, end = data.draw(segment_near(volume))
    span, grown = volume.segment_span(start, end), volume.segment_span(start, end, grow_m=1e-9)
    t, points = samples_on(start, end)
    inside = distance_to(volume, points) == 0.0
    if isinstance(volume, KeepOutBox):
        gap_m = box_segment_distance(volume, start, end)
    else:  # distance to a convex volume is convex along the segment
        gap_m = float(min(minimize_scalar(lambda s: distance_to(volume, np.add(start, s * np.subtract(end, start)))[0],
                                          bounds=(0.0, 1.0), method="bounded", options={"xatol": 1e-12}).fun,
                          *distance_to(volume, points)))
    if gap_m > 1e-9:
        assert span is None, (gap_m, span)
    if gap_m > 1e-8:
        assert grown is None, (gap_m, grown)
    for t_in, t_out in [s for s in (span, grown) if s is not None]:
        assert 0.0 <= t_in <= t_out <= 1.0
        ends = np.add(start, np.array([t_in, (t_in + t_out) / 2, t_out])[:, None] * np.subtract(end, start))
        assert np.all(distance_to(volume, ends) <= 1e-8), distance_to(volume, ends)
    # Grown by a nanometre, the span holds every point of the volume, even where the segment only touches it.
    # Ungrown, rounding may lose a touch or a few nm of a near-tangent chord (its ends are ill-conditioned
    # there): that is why the path check grows the volumes.
    if gap_m == 0.0 or inside.any():
        assert grown is not None, gap_m
        assert off_span_m(t[inside], grown, float(np.linalg.norm(np.subtract(end, start)))) <= 1e-12


def off_span_m(t, span, length_m):
    """How far (metres along the segment) the farthest of the parameters ``t`` lies outside ``span``."""
    return float(np.max(np.maximum(span[0] - t, t - span[1]), initial=0.0)) * length_m


@settings(max_examples=150, deadline=None)
@given(data=st.data(), volumes=st.lists(st.one_of(boxes, cylinders), min_size=1, max_size=3))
def test_the_path_check_agrees_with_a_dense_walk_along_the_path(data, volumes):
    volumes = [replace(v, name=f"v{i}") for i, v in enumerate(volumes)]
    start, target = data.draw(segment_near(volumes[0]))
    if data.draw(st.booleans()):
        target = data.draw(segment_near(volumes[-1]))[1]
    verdict = judge_path(volumes, start, target)
    distances = np.array([distance_to(v, samples_on(start, target)[1]) for v in volumes])
    if verdict.check == "keep_out":
        assert min(distance_to(v, target)[0] for v in volumes) == 0.0
        return
    # The oracle walks the path every 0.1 mm: it may leave the volumes it starts in, never enter one.
    inside = (distances == 0.0).any(axis=0)
    start_region = np.cumprod(inside).sum()
    entered = inside[start_region:].any()
    if entered:
        assert verdict.check == "path", verdict.reason
    if verdict.check == "path":  # unless the path passes within 0.1 mm of a volume, where the walk cannot tell
        assert entered or ((distances > 0) & (distances <= 1e-4)).any(), verdict.reason
    else:
        assert verdict.check == "ok", verdict.reason
