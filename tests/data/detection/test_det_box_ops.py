"""Box geometry against shapely: points in rotated boxes, BEV corners, the separating-axis overlap test."""

from __future__ import annotations

import numpy as np
from shapely.geometry import Point, Polygon

from unim2ae.data.detection.box_ops import bev_corners, bev_overlap, points_in_boxes


def random_boxes(rng, n, spread=6.0):
    b = np.zeros((n, 9))
    b[:, :2] = rng.uniform(-spread, spread, (n, 2))
    b[:, 2] = rng.uniform(-1, 1, n)
    b[:, 3:6] = rng.uniform(0.5, 5.0, (n, 3))
    b[:, 6] = rng.uniform(-np.pi, np.pi, n)
    return b


def polygon(box):
    x, y, _, length, width, _, yaw = box[:7]
    c, s = np.cos(yaw), np.sin(yaw)
    local = np.array([[1, 1], [-1, 1], [-1, -1], [1, -1]]) * [length / 2, width / 2]
    return Polygon(local @ np.array([[c, s], [-s, c]]) + [x, y])


def test_corners_are_the_rotated_rectangle():
    box = np.array([[1.0, 2.0, 0.0, 4.0, 2.0, 1.0, np.pi / 2, 0, 0]])
    corners = bev_corners(box)[0]
    # heading +y: length along y, width along x
    expected = sorted([(0, 4), (2, 4), (0, 0), (2, 0)])
    np.testing.assert_allclose(sorted(map(tuple, corners.round(9))), expected, atol=1e-9)
    assert polygon(box[0]).equals_exact(Polygon(corners), 1e-9)


def test_points_in_boxes_matches_shapely():
    rng = np.random.default_rng(0)
    boxes = random_boxes(rng, 12)
    xyz = np.concatenate([rng.uniform(-9, 9, (3000, 2)), rng.uniform(-3, 3, (3000, 1))], axis=1)
    got = points_in_boxes(xyz, boxes)
    for j, b in enumerate(boxes):
        poly = polygon(b)
        ref = np.array([poly.contains(Point(p[0], p[1])) for p in xyz]) & (np.abs(xyz[:, 2] - b[2]) < b[5] / 2)
        np.testing.assert_array_equal(got[:, j], ref)
    assert got.any()


def test_bev_overlap_matches_shapely_area():
    rng = np.random.default_rng(1)
    a, b = random_boxes(rng, 40), random_boxes(rng, 40)
    got = bev_overlap(a, b)
    area = np.array([[polygon(p).intersection(polygon(q)).area for q in b] for p in a])
    clear = (area > 1e-4) | (area == 0)  # skip grazing pairs
    np.testing.assert_array_equal(got[clear], area[clear] > 0)
    assert got.any() and (~got).any()


def test_touching_rectangles_do_not_overlap():
    a = np.array([[0.0, 0.0, 0, 2.0, 2.0, 1, 0.0]])
    b = np.array([[2.0, 0.0, 0, 2.0, 2.0, 1, 0.0], [1.9, 0.0, 0, 2.0, 2.0, 1, 0.0]])
    assert bev_overlap(a, b).tolist() == [[False, True]]
