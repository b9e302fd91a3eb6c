"""Image -> table homography: known matrices, RANSAC outliers, hidden corners, camera bumps."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.detect.homography import (
    HomographyParams,
    NotEnoughCorners,
    apply_homography,
    estimate_segments,
    find_bumps,
    fit_homography,
    to_table,
)

CORNERS = {0: (4.0, 4.0), 1: (116.0, 4.0), 2: (116.0, 76.0), 3: (4.0, 76.0)}
# table cm -> image px: ~14 px/cm, slight rotation and perspective
TABLE_TO_IMAGE = np.array([[14.2, 0.9, 110.0], [-0.6, 14.5, 90.0], [0.0004, -0.0003, 1.0]])


def _observations(table_to_image: np.ndarray, frames: range, rng: np.random.Generator,
                  noise_px: float = 0.2, hidden: dict[int, range] | None = None
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    out_f, out_id, out_xy = [], [], []
    image = {t: apply_homography(table_to_image, np.array([c]))[0] for t, c in CORNERS.items()}
    for f in frames:
        for tag, xy in image.items():
            if hidden and tag in hidden and f in hidden[tag]:
                continue
            out_f.append(f)
            out_id.append(tag)
            out_xy.append(xy + rng.normal(0, noise_px, 2))
    return np.array(out_f), np.array(out_id), np.array(out_xy)


def _table_error_cm(h: np.ndarray, table_to_image: np.ndarray) -> float:
    """Max table-plane error of `h` over a grid covering the table."""
    grid = np.array([(x, y) for x in range(0, 121, 10) for y in range(0, 81, 10)], dtype=float)
    back = apply_homography(h, apply_homography(table_to_image, grid))
    return float(np.abs(back - grid).max())


def test_apply_homography_hand_computed() -> None:
    h = np.array([[2.0, 0.0, 10.0], [0.0, 3.0, -5.0], [0.0, 0.0, 1.0]])
    assert apply_homography(h, np.array([[1.0, 2.0]])).tolist() == [[12.0, 1.0]]
    # a perspective row divides: w = 0.5 * 2 + 1 = 2
    p = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.5, 0.0, 1.0]])
    assert apply_homography(p, np.array([[2.0, 4.0]])).tolist() == [[1.0, 2.0]]


def test_fit_homography_recovers_known_matrix_and_rejects_outliers() -> None:
    rng = np.random.default_rng(1)
    table = rng.uniform([0, 0], [120, 80], size=(40, 2))
    image = apply_homography(TABLE_TO_IMAGE, table) + rng.normal(0, 0.2, (40, 2))
    image[:6] += rng.uniform(40, 90, (6, 2))  # six gross outliers (wrong matches)
    h, inliers = fit_homography(image, table, ransac_px=3.0)
    assert not inliers[:6].any()
    assert inliers[6:].all()
    assert _table_error_cm(h, TABLE_TO_IMAGE) < 0.05


def test_fit_homography_needs_four_points() -> None:
    with pytest.raises(NotEnoughCorners):
        fit_homography(np.zeros((3, 2)), np.zeros((3, 2)))


def test_segment_from_noisy_corners_with_a_stray_sighting() -> None:
    rng = np.random.default_rng(2)
    f, i, xy = _observations(TABLE_TO_IMAGE, range(100), rng)
    # one sighting of tag 1 far away (a misdetection): not an inlier, no influence
    f, i, xy = np.append(f, 50), np.append(i, 1), np.vstack([xy, [[900.0, 700.0]]])
    segments, inlier = estimate_segments(f, i, xy, corners=CORNERS, n_frames=100)
    assert len(segments) == 1
    s = segments[0]
    assert (s.start_frame, s.end_frame, s.bumped) == (0, 100, False)
    assert s.corners_seen == (0, 1, 2, 3)
    assert not inlier[-1] and inlier[:-1].all()
    assert s.inliers == 400 and s.observations == 401
    assert s.reprojection_error_px < 0.5
    assert _table_error_cm(s.array, TABLE_TO_IMAGE) < 0.05


def test_corner_hidden_for_half_the_recording() -> None:
    rng = np.random.default_rng(3)
    f, i, xy = _observations(TABLE_TO_IMAGE, range(300), rng, hidden={2: range(0, 150)})
    segments, _ = estimate_segments(f, i, xy, corners=CORNERS, n_frames=300)
    assert len(segments) == 1 and segments[0].corners_seen == (0, 1, 2, 3)
    assert _table_error_cm(segments[0].array, TABLE_TO_IMAGE) < 0.05
    # the hand hiding corners is not a bump either
    f, i, xy = _observations(TABLE_TO_IMAGE, range(300), rng,
                             hidden={0: range(50, 120), 1: range(60, 130), 3: range(100, 200)})
    assert len(estimate_segments(f, i, xy, corners=CORNERS, n_frames=300)[0]) == 1


def test_bumped_camera_is_re_estimated_and_flagged() -> None:
    rng = np.random.default_rng(4)
    bumped = np.array([[1.0, -0.02, 25.0], [0.02, 1.0, -18.0], [0.0, 0.0, 1.0]]) @ TABLE_TO_IMAGE
    f0, i0, xy0 = _observations(TABLE_TO_IMAGE, range(0, 200), rng)
    f1, i1, xy1 = _observations(bumped, range(200, 420), rng, hidden={3: range(200, 260)})
    f, i, xy = np.concatenate([f0, f1]), np.concatenate([i0, i1]), np.vstack([xy0, xy1])
    segments, inlier = estimate_segments(f, i, xy, corners=CORNERS, n_frames=420)
    assert [(s.start_frame, s.end_frame, s.bumped) for s in segments] == [(0, 200, False),
                                                                          (200, 420, True)]
    assert inlier.all()
    assert _table_error_cm(segments[0].array, TABLE_TO_IMAGE) < 0.05
    assert _table_error_cm(segments[1].array, bumped) < 0.05
    # each image point maps through its own segment's homography
    frames = np.array([10, 300])
    points = np.vstack([apply_homography(TABLE_TO_IMAGE, np.array([[60.0, 40.0]])),
                        apply_homography(bumped, np.array([[60.0, 40.0]]))])
    assert np.abs(to_table(segments, frames, points) - 60.0 * np.array([1, 2 / 3])).max() < 0.05


def test_a_one_frame_jump_is_not_a_bump() -> None:
    rng = np.random.default_rng(5)
    f, i, xy = _observations(TABLE_TO_IMAGE, range(100), rng)
    glitch = (f >= 40) & (f < 45)  # all corners jump for 5 frames (< bump_min_frames)
    xy[glitch] += 30.0
    assert find_bumps(f, i, xy, params=HomographyParams(bump_min_frames=10)) == []
    segments, inlier = estimate_segments(f, i, xy, corners=CORNERS, n_frames=100)
    assert len(segments) == 1 and not inlier[glitch].any()


def test_bump_with_too_few_corners_falls_back_to_the_moved_homography() -> None:
    rng = np.random.default_rng(6)
    shift = np.array([[1.0, 0.0, 12.0], [0.0, 1.0, 9.0], [0.0, 0.0, 1.0]])
    bumped = shift @ TABLE_TO_IMAGE
    f0, i0, xy0 = _observations(TABLE_TO_IMAGE, range(0, 100), rng)
    f1, i1, xy1 = _observations(bumped, range(100, 200), rng, hidden={3: range(100, 200)})
    segments, _ = estimate_segments(np.concatenate([f0, f1]), np.concatenate([i0, i1]),
                                    np.vstack([xy0, xy1]), corners=CORNERS, n_frames=200)
    assert len(segments) == 2 and segments[1].bumped
    assert segments[1].fallback is not None and segments[1].corners_seen == (0, 1, 2)
    assert _table_error_cm(segments[1].array, bumped) < 0.1


def test_a_corner_seen_only_after_a_bump_anchors_the_stretch_before_it() -> None:
    """Tag 3 under a tool at home until the camera is knocked at frame 100 (then seen): the
    stretch after the bump has its own fit, and the one before takes it, moved back by the
    similarity of the three corners both see; every point of the table lands where it is."""
    rng = np.random.default_rng(8)
    turn = np.deg2rad(2.5)
    knock = np.array([[np.cos(turn), -np.sin(turn), 20.0], [np.sin(turn), np.cos(turn), -14.0],
                      [0.0, 0.0, 1.0]])
    bumped = knock @ TABLE_TO_IMAGE
    f0, i0, xy0 = _observations(TABLE_TO_IMAGE, range(0, 100), rng, hidden={3: range(0, 100)})
    f1, i1, xy1 = _observations(bumped, range(100, 250), rng, hidden={3: range(100, 180)})
    segments, inlier = estimate_segments(np.concatenate([f0, f1]), np.concatenate([i0, i1]),
                                         np.vstack([xy0, xy1]), corners=CORNERS, n_frames=250)
    assert [(s.start_frame, s.end_frame, s.bumped) for s in segments] == [(0, 100, False),
                                                                          (100, 250, True)]
    assert inlier.all()
    assert segments[0].corners_seen == (0, 1, 2)
    assert segments[0].fallback == "next segment moved by 3 corner tags (similarity)"
    assert segments[1].fallback is None and segments[1].corners_seen == (0, 1, 2, 3)
    assert _table_error_cm(segments[0].array, TABLE_TO_IMAGE) < 0.1
    assert _table_error_cm(segments[1].array, bumped) < 0.05


def test_no_stretch_between_bumps_with_four_corners_names_each_stretch() -> None:
    rng = np.random.default_rng(9)
    bumped = np.array([[1.0, 0.0, 25.0], [0.0, 1.0, 18.0], [0.0, 0.0, 1.0]]) @ TABLE_TO_IMAGE
    f0, i0, xy0 = _observations(TABLE_TO_IMAGE, range(0, 100), rng, hidden={3: range(0, 100)})
    f1, i1, xy1 = _observations(bumped, range(100, 200), rng, hidden={0: range(100, 200)})
    with pytest.raises(NotEnoughCorners) as raised:
        estimate_segments(np.concatenate([f0, f1]), np.concatenate([i0, i1]), np.vstack([xy0, xy1]),
                          corners=CORNERS, n_frames=200)
    assert str(raised.value) == ("no stretch between camera bumps sees four corner tags: "
                                 "frames 0-99 [0, 1, 2]; frames 100-199 [1, 2, 3]")


def test_fewer_than_four_corners_cannot_make_a_homography() -> None:
    rng = np.random.default_rng(7)
    f, i, xy = _observations(TABLE_TO_IMAGE, range(50), rng, hidden={1: range(50)})
    with pytest.raises(NotEnoughCorners):
        estimate_segments(f, i, xy, corners=CORNERS, n_frames=50)
