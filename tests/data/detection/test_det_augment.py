"""Global detection augmentation: points in a box stay in the transformed box; velocities, flips, yaw wrap."""

from __future__ import annotations

import numpy as np
import pytest
from shapely.geometry import Point, Polygon

from unim2ae.data.detection.augment import (
    GlobalAug,
    apply_global_aug,
    global_aug_matrix,
    sample_global_aug,
    wrap_yaw,
)

BOXES = np.array(
    [
        [10.0, 5.0, 0.5, 4.5, 1.9, 1.6, 0.3, 2.0, 1.0],
        [-20.0, 8.0, -1.0, 0.7, 0.6, 1.8, -2.5, -0.5, 0.4],
        [3.0, -30.0, 1.0, 12.0, 2.9, 3.5, 1.6, 0.0, -6.0],
    ]
)


def inside_brute_force(xyz, box):
    """Shapely polygon of the box's BEV rectangle (corners built here, independently) + z extent."""
    x, y, z, length, width, height, yaw = box[:7]
    c, s = np.cos(yaw), np.sin(yaw)
    corners = [(x + c * a - s * b, y + s * a + c * b) for a, b in
               [(length / 2, width / 2), (-length / 2, width / 2), (-length / 2, -width / 2), (length / 2, -width / 2)]]
    poly = Polygon(corners)
    return np.array([poly.contains(Point(p[0], p[1])) and abs(p[2] - z) < height / 2 for p in xyz])


def points_in_box(rng, box, n=200):
    """``n`` points strictly inside ``box`` (drawn in the box frame, 95 % of each half size)."""
    local = rng.uniform(-0.475, 0.475, (n, 3)) * box[3:6]
    c, s = np.cos(box[6]), np.sin(box[6])
    xyz = np.stack([box[0] + c * local[:, 0] - s * local[:, 1], box[1] + s * local[:, 0] + c * local[:, 1],
                    box[2] + local[:, 2]], axis=1)
    return np.concatenate([xyz, rng.uniform(0, 255, (n, 1)), np.zeros((n, 1))], axis=1).astype(np.float32)


AUGS = {
    "rotation": GlobalAug(rotation=0.7),
    "scale": GlobalAug(scale=1.08),
    "translation": GlobalAug(translation=(0.4, -0.9, 0.3)),
    "flip_x": GlobalAug(flip_x=True),
    "flip_y": GlobalAug(flip_y=True),
    "both_flips": GlobalAug(flip_x=True, flip_y=True),
    "all": GlobalAug(-0.6, 0.91, (-0.3, 0.5, -0.2), True, True),
}


@pytest.mark.parametrize("name", list(AUGS))
def test_points_inside_a_box_stay_inside_the_transformed_box(name):
    rng = np.random.default_rng(0)
    m = AUGS[name].matrix()
    for box in BOXES:
        pts = points_in_box(rng, box)
        assert inside_brute_force(pts[:, :3], box).all()
        out_pts, out_box = apply_global_aug(pts, box[None], m)
        assert inside_brute_force(out_pts[:, :3], out_box[0]).all()
        # a point just outside the box stays outside
        off = pts[:1].copy()
        off[0, :2] = box[:2] + 0.55 * box[3] * np.array([np.cos(box[6]), np.sin(box[6])])
        assert not inside_brute_force(apply_global_aug(off, box[None], m)[0][:, :3], out_box[0]).any()


def test_random_draws_keep_points_in_boxes_and_yaw_wrapped():
    for seed in range(10):
        rng = np.random.default_rng(seed)
        aug = sample_global_aug(rng, (-np.pi / 4, np.pi / 4), (0.9, 1.1), 0.5, 0.5, 0.5)
        pts = np.concatenate([points_in_box(rng, b, 50) for b in BOXES])
        out_pts, out_boxes = apply_global_aug(pts, BOXES, aug.matrix())
        for j, b in enumerate(out_boxes):
            assert inside_brute_force(out_pts[50 * j : 50 * (j + 1), :3], b).all()
        assert ((out_boxes[:, 6] >= -np.pi) & (out_boxes[:, 6] < np.pi)).all()


@pytest.mark.parametrize("name", list(AUGS))
def test_velocity_turns_and_flips_with_the_heading(name):
    aug = AUGS[name]
    boxes = BOXES.copy()
    speed = np.array([3.0, 1.0, 7.0])
    boxes[:, 7:9] = speed[:, None] * np.stack([np.cos(boxes[:, 6]), np.sin(boxes[:, 6])], axis=1)  # moving forward
    _, out = apply_global_aug(np.zeros((0, 5), np.float32), boxes, aug.matrix())
    heading = np.stack([np.cos(out[:, 6]), np.sin(out[:, 6])], axis=1)
    np.testing.assert_allclose(out[:, 7:9], (aug.scale * speed)[:, None] * heading, atol=1e-9)


def test_flips_mirror_a_known_box_to_the_known_place():
    box = np.array([[10.0, 5.0, 1.0, 4.0, 2.0, 1.5, 0.3, 1.0, 2.0]])
    empty = np.zeros((0, 5), np.float32)
    _, fx = apply_global_aug(empty, box, GlobalAug(flip_x=True).matrix())
    np.testing.assert_allclose(fx[0], [-10.0, 5.0, 1.0, 4.0, 2.0, 1.5, np.pi - 0.3, -1.0, 2.0], atol=1e-12)
    _, fy = apply_global_aug(empty, box, GlobalAug(flip_y=True).matrix())
    np.testing.assert_allclose(fy[0], [10.0, -5.0, 1.0, 4.0, 2.0, 1.5, -0.3, 1.0, -2.0], atol=1e-12)
    _, fxy = apply_global_aug(empty, box, GlobalAug(flip_x=True, flip_y=True).matrix())
    np.testing.assert_allclose(fxy[0], [-10.0, -5.0, 1.0, 4.0, 2.0, 1.5, 0.3 - np.pi, -1.0, -2.0], atol=1e-12)


def test_matrix_is_flip_scale_translate_rotate():
    m = global_aug_matrix(0.5, 1.1, (1.0, 2.0, 3.0), True, False)
    c, s = np.cos(0.5), np.sin(0.5)
    rot = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    f = np.diag([-1.0, 1.0, 1.0])
    np.testing.assert_allclose(m[:3, :3], f @ (1.1 * rot))
    np.testing.assert_allclose(m[:3, 3], f @ (1.1 * np.array([1.0, 2.0, 3.0])))  # official lidar_aug [:3, 3] = s t
    p = np.array([3.0, -1.0, 0.5])
    np.testing.assert_allclose(m[:3, :3] @ p + m[:3, 3], f @ (1.1 * (rot @ p + [1.0, 2.0, 3.0])))


def test_draw_distribution_and_identity_without_rng():
    assert sample_global_aug(None, (-1, 1), (0.9, 1.1), 0.5, 0.5, 0.5) == GlobalAug()
    rng = np.random.default_rng(3)
    draws = [sample_global_aug(rng, (-np.pi / 4, np.pi / 4), (0.9, 1.1), 0.5, 0.5, 0.5) for _ in range(2000)]
    rot = np.array([d.rotation for d in draws])
    t = np.array([d.translation for d in draws])
    assert rot.min() >= -np.pi / 4 and rot.max() <= np.pi / 4 and rot.std() > 0.4
    assert 0.9 <= min(d.scale for d in draws) and max(d.scale for d in draws) <= 1.1
    np.testing.assert_allclose(t.std(axis=0), 0.5, atol=0.05)
    fx, fy = np.array([d.flip_x for d in draws]), np.array([d.flip_y for d in draws])
    assert abs(fx.mean() - 0.5) < 0.05 and abs(fy.mean() - 0.5) < 0.05 and abs((fx & fy).mean() - 0.25) < 0.04


def test_wrap_yaw_half_open_interval_and_inputs_untouched():
    np.testing.assert_allclose(wrap_yaw(np.array([np.pi, -np.pi, 1.5 * np.pi, 7.0, -0.2])),
                               [-np.pi, -np.pi, -0.5 * np.pi, 7.0 - 2 * np.pi, -0.2], atol=1e-12)
    pts, boxes = points_in_box(np.random.default_rng(0), BOXES[0], 5), BOXES.copy()
    p0, b0 = pts.copy(), boxes.copy()
    apply_global_aug(pts, boxes, AUGS["all"].matrix())
    np.testing.assert_array_equal(pts, p0)
    np.testing.assert_array_equal(boxes, b0)
