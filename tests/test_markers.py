"""ArUco detection: full frame, in regions, tracked; edge-based corner refinement against rendered ground truth."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from pupil_plugin.core.camera import CameraIntrinsics
from pupil_plugin.core.markers import (
    MarkerDetections,
    TrackingMarkerDetector,
    TrackingParams,
    aruco_dictionary,
    detect_markers,
    dictionary_codes,
    detect_markers_in_regions,
    make_aruco_detector,
    refine_corners,
    regions_around,
    to_gray,
    verify_markers,
)

DICTIONARY = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50)


def render(size, placements, *, background=128, supersample=4, blur_px=0.0, noise=0.0, rng=None, bgr=True):
    """Markers warped onto a flat background; ``placements`` are (id, corners (4, 2)) of the black square.

    Rendered at ``supersample`` × the resolution and area-averaged down, so edges are anti-aliased like a camera's.
    """
    width, height = size
    big = np.full((height * supersample, width * supersample), float(background))
    texture_px = 240
    margin = texture_px // 6
    for marker_id, corners in placements:
        texture = cv2.aruco.generateImageMarker(DICTIONARY, marker_id, texture_px, borderBits=1)
        texture = cv2.copyMakeBorder(texture, margin, margin, margin, margin, cv2.BORDER_CONSTANT, value=255)
        src = np.array([[margin, margin], [margin + texture_px, margin], [margin + texture_px, margin + texture_px],
                        [margin, margin + texture_px]], np.float32) - 0.5
        dst = ((np.asarray(corners, np.float64) + 0.5) * supersample - 0.5).astype(np.float32)
        H = cv2.getPerspectiveTransform(src, dst)
        warped = cv2.warpPerspective(texture.astype(np.float32), H, big.shape[::-1], flags=cv2.INTER_LINEAR)
        coverage = cv2.warpPerspective(np.ones(texture.shape, np.float32), H, big.shape[::-1],
                                       flags=cv2.INTER_LINEAR)
        big = big * (1 - coverage) + warped * coverage
    image = cv2.resize(big, (width, height), interpolation=cv2.INTER_AREA)
    if blur_px:
        image = cv2.GaussianBlur(image, (0, 0), blur_px)
    if noise:
        image = image + rng.normal(0, noise, image.shape)
    image = np.clip(np.round(image), 0, 255).astype(np.uint8)
    return cv2.cvtColor(image, cv2.COLOR_GRAY2BGR) if bgr else image


def square(centre, side, angle_deg=0.0, skew=(0.0, 0.0)):
    """Corners TL, TR, BR, BL of a (slightly perspective) square in image coordinates."""
    a = np.radians(angle_deg)
    R = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    unit = np.array([[-0.5, -0.5], [0.5, -0.5], [0.5, 0.5], [-0.5, 0.5]])
    unit = unit * (1 + np.array([[skew[0]], [skew[0]], [-skew[0]], [-skew[0]]]))  # top wider than bottom
    return np.asarray(centre, float) + side * unit @ R.T


def layout(rng, n, size=(960, 540), side=(28, 60)):
    """n non-overlapping random markers."""
    placements, centres = [], []
    while len(placements) < n:
        s = rng.uniform(*side)
        c = rng.uniform([s * 1.5, s * 1.5], [size[0] - s * 1.5, size[1] - s * 1.5])
        if all(np.linalg.norm(c - other) > 2.2 * max(s, 60) for other in centres):
            centres.append(c)
            placements.append((len(placements), square(c, s, rng.uniform(-40, 40), (rng.uniform(-0.08, 0.08), 0))))
    return placements


def match(detections: MarkerDetections, placements):
    truth = dict(placements)
    assert sorted(detections.ids.tolist()) == sorted(truth)
    return np.array([detections.corners_px[list(detections.ids).index(i)] - truth[i] for i in sorted(truth)])


# --- detection ------------------------------------------------------------------------------------


def test_full_frame_detection_finds_every_marker_with_sub_pixel_corners():
    rng = np.random.default_rng(0)
    placements = layout(rng, 8)
    image = render((960, 540), placements, blur_px=0.6, noise=2.0, rng=rng)
    detections = detect_markers(image, make_aruco_detector("DICT_4X4_50"))
    errors = np.linalg.norm(match(detections, placements), axis=2)
    assert errors.mean() < 0.08 and errors.max() < 0.3
    assert detections.full_frame


def test_edge_refinement_removes_the_bias_of_corner_subpix():
    rng = np.random.default_rng(1)
    placements = layout(rng, 6, side=(22, 40))
    image = render((960, 540), placements, blur_px=0.7, noise=1.0, rng=rng)
    subpix = make_aruco_detector(parameters={"cornerRefinementMethod": cv2.aruco.CORNER_REFINE_SUBPIX})
    ours = match(detect_markers(image, make_aruco_detector()), placements)
    theirs = match(detect_markers(image, subpix, refine=False), placements)

    def inward(errors):
        centres = np.array([c for _, c in sorted(placements)]).mean(axis=1, keepdims=True)
        corners = np.array([c for _, c in sorted(placements)])
        outward = (corners - centres) / np.linalg.norm(corners - centres, axis=2, keepdims=True)
        return -np.mean(np.sum(errors * outward, axis=2))

    # OpenCV's sub-pixel corners are biased: inwards by 0.1 - 0.3 px in 5.x, outwards by about 1 px in 4.8.
    assert abs(inward(theirs)) > 0.1
    assert abs(inward(ours)) < 0.05
    assert np.linalg.norm(ours, axis=2).mean() < 0.5 * np.linalg.norm(theirs, axis=2).mean()


def test_corner_order_follows_the_marker_not_the_image():
    corners = square((200, 150), 60, angle_deg=90)  # printed top edge now on the image's right
    image = render((400, 300), [(3, corners)])
    detections = detect_markers(image, make_aruco_detector())
    np.testing.assert_allclose(detections.corners_px[0], corners, atol=0.2)


def test_undistorted_corners_use_the_intrinsics():
    intrinsics = CameraIntrinsics.from_fov(640, 480, 70.0, D=[0.1, -0.05, 0.001, 0.0, 0.0])
    placements = [(5, square((420, 140), 50))]
    detections = detect_markers(render((640, 480), placements), make_aruco_detector(), intrinsics)
    np.testing.assert_allclose(detections.undistorted_px[0],
                               intrinsics.undistort_pixels(detections.corners_px[0]), atol=1e-9)
    assert not np.allclose(detections.undistorted_px, detections.corners_px, atol=0.5)


def test_no_markers_gives_empty_detections():
    detections = detect_markers(np.full((120, 160), 200, np.uint8), make_aruco_detector())
    assert len(detections) == 0 and detections.corners_px.shape == (0, 4, 2)


def test_refine_keeps_corners_it_cannot_measure():
    image = np.full((100, 100), 128, np.uint8)  # no edges at all
    corners = square((50, 50), 30)[None]
    refined, ok = refine_corners(image, corners)
    assert not ok[0]
    np.testing.assert_array_equal(refined, corners)


def test_refine_drops_edge_points_taken_on_an_occluder():
    corners = square((100, 80), 48, angle_deg=12)
    image = render((200, 160), [(7, corners)], blur_px=0.6, bgr=False)
    # A grey speck on the white margin just off the top edge, where its third profile crosses (0.43 of the way):
    # the half-level crossing there lies beyond it, far off the edge line, and must not pull the line.
    outward = np.array([corners[1, 1] - corners[0, 1], corners[0, 0] - corners[1, 0]]) / 48
    speck = corners[0] + 0.43 * (corners[1] - corners[0]) + 1.2 * outward
    cv2.circle(image, tuple(int(v) for v in np.round(speck)), 1, 90, -1)
    refined, ok = refine_corners(image, (corners + np.array([0.8, -0.6]))[None])
    assert ok[0]
    assert np.abs(refined[0] - corners).max() < 0.1


# --- regions --------------------------------------------------------------------------------------


def test_regions_are_padded_clipped_and_merged():
    corners = np.array([square((10, 10), 20), square((40, 12), 20), square((300, 200), 20),
                        np.full((4, 2), np.nan)])
    boxes = regions_around(corners, (320, 240), padding_px=5, padding_fraction=0.5)
    assert len(boxes) == 2  # the two near the origin overlap and merge; the NaN row is skipped
    merged = boxes[np.argmin(boxes[:, 0])]
    assert merged[0] == 0 and merged[1] == 0  # clipped at the image border
    assert merged[2] >= 40 + 10 + 15  # reaches past the second marker by its padding
    far = boxes[np.argmax(boxes[:, 0])]
    # x 290..310, y 190..210 grown by 5 + 0.5 * 20 px, end-exclusive, clipped to the 320 px width
    np.testing.assert_array_equal(far, [275, 175, 320, 226])
    assert regions_around(np.zeros((0, 4, 2)), (320, 240)).shape == (0, 4)


def test_region_detection_matches_full_frame_and_misses_nothing_inside():
    rng = np.random.default_rng(2)
    placements = layout(rng, 7)
    image = render((960, 540), placements, noise=2.0, rng=rng)
    detector = make_aruco_detector()
    full = detect_markers(image, detector)
    boxes = regions_around(full.corners_px, (960, 540), padding_px=10, padding_fraction=0.3)
    ids, corners = detect_markers_in_regions(image, detector, boxes)
    assert sorted(ids.tolist()) == sorted(full.ids.tolist())
    order = np.argsort(ids)
    np.testing.assert_allclose(corners[order], full.corners_px[np.argsort(full.ids)], atol=0.01)
    # Regions that hold no marker find none.
    ids, _ = detect_markers_in_regions(image, detector, np.array([[0, 0, 20, 20]]))
    assert len(ids) == 0


# --- tracking -------------------------------------------------------------------------------------


def intrinsics_for(size):
    return CameraIntrinsics.from_fov(size[0], size[1], 70.0)


def test_tracking_uses_regions_after_the_first_frame_and_agrees_with_full_frame():
    rng = np.random.default_rng(3)
    size = (960, 540)
    placements = layout(rng, 6)
    tracker = TrackingMarkerDetector(intrinsics_for(size), params=TrackingParams(discovery_grid=(0, 0)))
    first = tracker.detect(render(size, placements, noise=1.0, rng=rng))
    assert first.full_frame and len(first) == 6
    moved = [(i, c + (3.0, -2.0)) for i, c in placements]
    image = render(size, moved, noise=1.0, rng=rng)
    second = tracker.detect(image)
    assert not second.full_frame
    full = detect_markers(image, make_aruco_detector())
    assert sorted(second.ids.tolist()) == sorted(full.ids.tolist())
    # The regions use other threshold windows, so the refinement starts elsewhere; both land on the edges.
    assert np.abs(match(second, moved)).max() < 0.2
    assert np.abs(match(second, moved)).mean() < 1.5 * np.abs(match(full, moved)).mean() + 0.01


def test_tracking_falls_back_to_the_full_frame_when_markers_jump():
    rng = np.random.default_rng(4)
    size = (960, 540)
    placements = [(0, square((200, 200), 40)), (1, square((300, 300), 40))]
    tracker = TrackingMarkerDetector(intrinsics_for(size), params=TrackingParams(discovery_grid=(0, 0)))
    tracker.detect(render(size, placements))
    jumped = [(i, c + (400.0, 0.0)) for i, c in placements]
    detections = tracker.detect(render(size, jumped))
    assert detections.full_frame and sorted(detections.ids.tolist()) == [0, 1]


def test_expected_markers_are_tracked_without_the_detector():
    size = (960, 540)
    placements = [(0, square((200, 200), 40, angle_deg=10)), (1, square((700, 400), 48, skew=(0.05, 0)))]
    image = render(size, placements, blur_px=0.5, noise=1.0, rng=np.random.default_rng(5))
    tracker = TrackingMarkerDetector(intrinsics_for(size), params=TrackingParams(discovery_grid=(0, 0)))
    calls = []
    detect = tracker._detect
    tracker._detect = lambda *args: calls.append(args) or detect(*args)
    off = np.array([placements[0][1] + (2.0, -1.5), placements[1][1] - 2.5])
    detections = tracker.detect(image, np.array([0, 1]), off)
    assert not detections.full_frame and not calls  # both verified where expected
    assert sorted(detections.ids.tolist()) == [0, 1]
    assert np.abs(match(detections, placements)).max() < 0.25


def test_a_marker_whose_prediction_overshoots_is_found_where_it_was_last_seen():
    # A fast head turn: the caller's prediction puts marker 1 far from where it is, beyond the search region's
    # padding; it has moved little since the last frame, so the region around its last place finds it.
    size = (960, 540)
    seen = [(0, square((200, 200), 40)), (1, square((700, 400), 40)), (2, square((450, 150), 40))]
    tracker = TrackingMarkerDetector(intrinsics_for(size), params=TrackingParams(discovery_grid=(0, 0)))
    first = tracker.detect(render(size, seen), np.array([0, 1, 2]), np.array([c for _i, c in seen]))
    assert sorted(first.ids.tolist()) == [0, 1, 2]
    now = [(0, square((203, 201), 40)), (1, square((704, 401), 40)), (2, square((453, 151), 40))]
    overshot = np.array([now[0][1], square((560, 260), 40), now[2][1]])  # marker 1 predicted 200 px off
    detections = tracker.detect(render(size, now), np.array([0, 1, 2]), overshot)
    assert not detections.full_frame
    assert sorted(detections.ids.tolist()) == [0, 1, 2]
    np.testing.assert_allclose(detections.corners_px[detections.ids.tolist().index(1)], now[1][1], atol=0.3)
    # Switched off, the overshot prediction alone is searched, and marker 1 is missed in this frame.
    blind = TrackingMarkerDetector(intrinsics_for(size), params=TrackingParams(discovery_grid=(0, 0),
                                                                               search_last_seen=False))
    blind.detect(render(size, seen), np.array([0, 1, 2]), np.array([c for _i, c in seen]))
    assert sorted(blind.detect(render(size, now), np.array([0, 1, 2]), overshot).ids.tolist()) == [0, 2]


def test_a_wrong_expectation_is_not_confirmed():
    size = (960, 540)
    placements = [(0, square((200, 200), 40)), (1, square((700, 400), 40))]
    image = render(size, placements)
    tracker = TrackingMarkerDetector(intrinsics_for(size), params=TrackingParams(discovery_grid=(0, 0)))
    # Marker 1 expected where marker 0 is, marker 5 where nothing is: neither is reported; the detector, run
    # where tracking failed, finds marker 0 for what it is.
    detections = tracker.detect(image, np.array([1, 5]), np.array([placements[0][1], square((480, 100), 40)]))
    assert detections.ids.tolist() == [0]
    np.testing.assert_allclose(detections.corners_px[0], placements[0][1], atol=0.3)


def test_a_covered_marker_is_searched_for_less_and_less_often_and_found_again_at_once():
    """An expected marker hidden under an object: the detector looks for it after 1, 2, 4, 8, 8 … frames, not in
    every frame; tracking still checks its predicted place in every frame, so it is back as soon as it shows."""
    size = (960, 540)
    visible = [(0, square((200, 200), 40)), (1, square((700, 400), 40)), (2, square((450, 120), 40))]
    covered = (3, square((450, 420), 40))
    params = TrackingParams(discovery_grid=(0, 0), lost_retry_max_frames=8)
    tracker = TrackingMarkerDetector(intrinsics_for(size), params=params)
    searched = []
    detect = tracker._detect
    tracker._detect = lambda image, boxes: searched.append(len(boxes)) or detect(image, boxes)
    ids = np.array([i for i, _ in visible + [covered]])
    expected = np.array([c for _, c in visible + [covered]])
    hidden = render(size, visible)
    frames_searched = []
    for frame in range(1, 41):
        before = len(searched)
        detections = tracker.detect(hidden, ids, expected)
        assert sorted(detections.ids.tolist()) == [0, 1, 2] and not detections.full_frame
        if len(searched) > before:
            frames_searched.append(frame)
    assert frames_searched == [1, 2, 4, 8, 16, 24, 32, 40]
    shown = tracker.detect(render(size, visible + [covered]), ids, expected)
    assert sorted(shown.ids.tolist()) == [0, 1, 2, 3]
    assert len(searched) == len(frames_searched)  # found by tracking, not by the detector


def test_without_backoff_a_covered_marker_is_searched_for_in_every_frame():
    size = (960, 540)
    visible = [(0, square((200, 200), 40)), (1, square((700, 400), 40))]
    covered = (3, square((450, 420), 40))
    tracker = TrackingMarkerDetector(intrinsics_for(size),
                                     params=TrackingParams(discovery_grid=(0, 0), lost_retry_max_frames=1))
    searched = []
    detect = tracker._detect
    tracker._detect = lambda image, boxes: searched.append(len(boxes)) or detect(image, boxes)
    image = render(size, visible)
    for _ in range(6):
        tracker.detect(image, np.array([0, 1, 3]), np.array([c for _, c in visible + [covered]]))
    assert searched == [1] * 6


def test_verify_markers_checks_identity_and_orientation():
    placements = [(4, square((100, 100), 50))]
    image = render((200, 200), placements, bgr=False)
    codes = dictionary_codes(DICTIONARY)
    corners = placements[0][1]
    ok = verify_markers(image, [4, 5, 4, 4, 4], np.array([corners, corners, np.roll(corners, 1, axis=0),
                                                          corners + 30, np.full((4, 2), np.nan)]), codes)
    assert ok.tolist() == [True, False, False, False, False]
    assert not verify_markers(image, [99], corners[None], codes)[0]  # not in the dictionary
    assert verify_markers(image, [-1, 4, 50], np.array([corners] * 3), codes).tolist() == [False, True, False]
    assert verify_markers(np.repeat(image[..., None], 3, axis=2), [4], corners[None], codes)[0]  # BGR too


def test_discovery_finds_an_unpredicted_marker_within_one_cycle():
    size = (960, 540)
    grid = (3, 2)
    tracked = [(0, square((150, 120), 40))]
    newcomer = (9, square((800, 450), 36))
    params = TrackingParams(discovery_grid=grid, discovery_every=2)
    tracker = TrackingMarkerDetector(intrinsics_for(size), params=params)
    tracker.detect(render(size, tracked))
    image = render(size, tracked + [newcomer])
    seen = [9 in tracker.detect(image).ids for _ in range(grid[0] * grid[1] * params.discovery_every)]
    assert any(seen) and not seen[0]  # the first call scans no tile
    # Once found it is tracked in every later frame.
    assert all(seen[seen.index(True):])
    assert all(9 in tracker.detect(image).ids for _ in range(3))



def test_a_remembered_marker_counts_as_found_again_when_any_detection_lies_near_it():
    """Memory: a remembered marker is found again when some detection's centre lies within half that detection's
    extent of its centre, whatever the detection's id (the tracker tries the same id first; plain loops here)."""
    rng = np.random.default_rng(11)
    tracker = TrackingMarkerDetector(intrinsics_for((960, 540)))
    unit = np.array([[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]])
    outcomes = set()
    for _ in range(200):
        m, n = rng.integers(1, 7, 2)
        remembered_ids, remembered_centres = rng.integers(0, 5, m), rng.uniform(0, 400, (m, 2))
        ids, centres = rng.integers(0, 5, n), rng.uniform(0, 400, (n, 2))
        for k in range(n):  # most detections sit by a remembered marker, of its id or of another
            if rng.random() < 0.7:
                j = rng.integers(m)
                centres[k] = remembered_centres[j] + rng.normal(0, 8, 2)
                ids[k] = remembered_ids[j] if rng.random() < 0.6 else ids[k]
        corners = centres[:, None] + unit * rng.uniform(4, 30, (n, 1, 1))
        detections = MarkerDetections(ids, corners, corners.copy())
        candidates = rng.random(m) < 0.8
        tracker._state.ids, tracker._state.centres_px = remembered_ids, remembered_centres
        missing = tracker._not_found_again(candidates, detections, corners.sum(axis=1) / 4)
        missing = np.zeros(m, bool) if missing is None else missing
        extents = [float((q.max(axis=0) - q.min(axis=0)).max()) for q in corners]
        for j in range(m):
            near = [np.hypot(*(remembered_centres[j] - centres[k])) < 0.5 * extents[k] for k in range(n)]
            assert missing[j] == (candidates[j] and not any(near))
            same_id = [near[k] for k in range(n) if ids[k] == remembered_ids[j]]
            outcomes.add((bool(candidates[j]), any(same_id), any(near)))
    # Every case came up: not a candidate; settled by its own id; by another id only; by none.
    assert {(False, False, False), (True, True, True), (True, False, True), (True, False, False)} <= outcomes

def test_tracking_checks_the_image():
    tracker = TrackingMarkerDetector(intrinsics_for((320, 240)))
    with pytest.raises(ValueError):
        tracker.detect(np.zeros((240, 320), np.float32))
    with pytest.raises(ValueError):
        tracker.detect(np.zeros((200, 320, 3), np.uint8))
    with pytest.raises(ValueError):
        tracker.detect(np.zeros((240, 320, 2), np.uint8))


# --- configuration --------------------------------------------------------------------------------


def test_detector_parameters_and_dictionaries_by_name():
    detector = make_aruco_detector("4X4_50", {"adaptiveThreshWinSizeMin": 5, "adaptiveThreshWinSizeMax": 15})
    assert detector.getDetectorParameters().adaptiveThreshWinSizeMin == 5
    assert aruco_dictionary("DICT_5X5_100").markerSize == 5
    assert aruco_dictionary(cv2.aruco.DICT_6X6_50).markerSize == 6
    with pytest.raises(ValueError, match="unknown ArUco detector parameter"):
        make_aruco_detector(parameters={"adaptiveThreshWinSize": 5})
    with pytest.raises(ValueError, match="bad value"):
        make_aruco_detector(parameters={"adaptiveThreshWinSizeMin": "five"})
    with pytest.raises(ValueError, match="unknown ArUco dictionary"):
        aruco_dictionary("DICT_9X9_1")


@pytest.mark.parametrize("kwargs", [
    {"padding_px": -1}, {"track_search_px": 0}, {"memory_frames": -1},
    {"discovery_grid": (2, 0)}, {"discovery_grid": (1.5, 2)}, {"min_found_fraction": 2},
    {"discovery_every": 0}, {"discovery_scale": 0.1}, {"lost_retry_max_frames": 0}, {"lost_retry_max_frames": 2.5},
])
def test_tracking_params_are_checked(kwargs):
    with pytest.raises(ValueError):
        TrackingParams(**kwargs)


def test_to_gray_accepts_common_layouts_and_refuses_others():
    gray = np.arange(12, dtype=np.uint8).reshape(3, 4)
    assert to_gray(gray) is gray
    np.testing.assert_array_equal(to_gray(gray[..., None]), gray)
    np.testing.assert_array_equal(to_gray(np.repeat(gray[..., None], 3, axis=2)), gray)
    np.testing.assert_array_equal(to_gray(np.concatenate([np.repeat(gray[..., None], 3, axis=2),
                                                          np.zeros((3, 4, 1), np.uint8)], axis=2)), gray)
    for bad in (gray.astype(np.float32), np.zeros((3, 4, 2), np.uint8), np.zeros(4, np.uint8)):
        with pytest.raises(ValueError):
            to_gray(bad)


def test_sampling_more_points_than_remap_takes_in_one_row():
    from pupil_plugin.core.markers import sample_gray
    """cv2.remap refuses a row of SHRT_MAX samples (a large marker seen obliquely asked for that many)."""
    rng = np.random.default_rng(11)
    image = rng.integers(0, 256, (300, 400, 3), dtype=np.uint8)
    xy = rng.uniform(-5, 405, (40000, 2))
    many = sample_gray(image, xy)
    few = np.concatenate([sample_gray(image, chunk) for chunk in np.array_split(xy, 8)])
    np.testing.assert_array_equal(many, few)
    assert many.shape == (40000,)
