"""Gaussian heatmap targets: the official radii, x-major peaks at known cells, border clipping, max combination."""

from __future__ import annotations

import math

import pytest
import torch

from unim2ae.downstream.detection.box_coder import BoxCoder
from unim2ae.downstream.detection.gaussian import draw_gaussian, gaussian_radius, heatmap_targets
from unim2ae.geometry.voxel_grid import VoxelGrid

CODER = BoxCoder(VoxelGrid((-54.0, -54.0, -5.0, 54.0, 54.0, 3.0), (0.15, 0.15, 8.0)), 4, (-61.2,) * 2 + (-10.0,)
                 + (61.2,) * 2 + (10.0,))
CELL = 0.6


def _box(x, y, l, w, yaw=0.0):
    return [x, y, 0.0, l, w, 1.7, yaw, 0.0, 0.0]


@pytest.mark.parametrize(
    "l, w, radius, final",
    [
        (4.6, 1.95, 2.096, 2),  # car
        (11.0, 2.9, 3.788, 3),  # bus
        (0.8, 0.7, None, 2),  # pedestrian: the minimum radius
    ],
)
def test_official_radii(l, w, radius, final):
    # reference §4.5 / §16 row 5, replayed: (height, width) = (l', w') in 0.6 m cells, overlap 0.1
    r = gaussian_radius(l / CELL, w / CELL, 0.1)
    if radius is not None:
        assert r == pytest.approx(radius, abs=1e-3)
    assert max(2, int(r)) == final
    rt = gaussian_radius(torch.tensor([l / CELL]), torch.tensor([w / CELL]), 0.1)
    assert rt.item() == pytest.approx(r, rel=1e-5)
    assert gaussian_radius(w / CELL, l / CELL, 0.1) == pytest.approx(r)  # symmetric


def test_radius_keeps_the_missing_division_by_2a():
    # the third root with its /(2a) restored (a = 4·o) is 4·o times the official one
    h, w, o = 7.0, 3.0, 0.1
    b3, c3 = -2 * o * (h + w), (o - 1) * w * h
    corrected_r3 = (b3 + math.sqrt(b3**2 - 16 * o * c3)) / (2 * 4 * o)
    assert gaussian_radius(h, w, o) == pytest.approx(corrected_r3 * 4 * o)


def test_draw_gaussian_values_and_no_mutation():
    heat = torch.zeros(9, 7)
    out = draw_gaussian(heat, (4, 2), 2)
    assert heat.abs().sum() == 0  # a new tensor
    assert out[4, 2] == 1.0 and out.argmax().item() == 4 * 7 + 2  # x-major: row = ix
    sigma = 5 / 6
    assert out[5, 2].item() == pytest.approx(math.exp(-1 / (2 * sigma**2)), rel=1e-6)
    assert out[6, 4].item() == pytest.approx(math.exp(-8 / (2 * sigma**2)), rel=1e-6)
    assert (out[:2] == 0).all() and (out[7:] == 0).all() and (out[:, 5:] == 0).all()  # radius 2 only
    patch = out[2:7, 0:5]
    assert torch.equal(patch, patch.T) and torch.equal(patch, patch.flip(0)) and torch.equal(patch, patch.flip(1))


def test_draw_gaussian_clips_at_the_borders():
    full = draw_gaussian(torch.zeros(20, 20), (10, 10), 3)[7:14, 7:14]  # the whole 7x7 kernel
    corner = draw_gaussian(torch.zeros(20, 20), (0, 0), 3)
    torch.testing.assert_close(corner[:4, :4], full[3:, 3:])
    assert corner[4:].sum() == 0 and corner[:, 4:].sum() == 0
    edge = draw_gaussian(torch.zeros(20, 20), (19, 5), 3)
    torch.testing.assert_close(edge[16:, 2:9], full[:4])
    off = draw_gaussian(torch.zeros(20, 20), (-2, 5), 3)  # centre off the map: its overlapping column
    torch.testing.assert_close(off[:2, 2:9], full[5:])
    assert draw_gaussian(torch.zeros(20, 20), (-4, 5), 3).sum() == 0
    assert draw_gaussian(torch.zeros(20, 20), (5, 23), 3).sum() == 0


def test_draw_gaussian_combines_with_max():
    a = draw_gaussian(torch.zeros(12, 12), (4, 4), 2)
    b = draw_gaussian(torch.zeros(12, 12), (6, 5), 2)
    both = draw_gaussian(a, (6, 5), 2)
    torch.testing.assert_close(both, torch.maximum(a, b))
    assert both.max() == 1.0


def test_heatmap_peak_lands_at_the_known_cell_x_major():
    # reference §16 row 4: a box centred at (10, -20) peaks at heat[label, 106, 56] of the 180x180 map
    boxes = torch.tensor([_box(10.0, -20.0, 4.6, 1.95, 0.4), _box(-30.0, 40.0, 11.0, 2.9)])
    labels = torch.tensor([0, 3])
    heat = heatmap_targets(boxes, labels, CODER, num_classes=10)
    assert heat.shape == (10, 180, 180) and heat.dtype == torch.float32
    assert heat[0, 106, 56] == 1.0 and heat[0, 56, 106] == 0.0
    assert heat[3, 40, 156] == 1.0  # (-30 + 54) / 0.6 = 40, (40 + 54) / 0.6 = 156.67 -> 156
    assert (heat == 1).sum() == 2 and heat[[1, 2, 4, 5, 6, 7, 8, 9]].sum() == 0
    # the bus got radius 3, the car radius 2 (yaw plays no role)
    assert heat[3, 43, 156] > 0 and heat[3, 44, 156] == 0
    assert heat[0, 108, 56] > 0 and heat[0, 109, 56] == 0


def test_heatmap_skips_empty_boxes_and_checks_labels():
    boxes = torch.tensor([_box(0.0, 0.0, 4.0, 0.0), _box(1.0, 1.0, 4.0, 2.0)])
    heat = heatmap_targets(boxes, torch.tensor([1, 2]), CODER, 10)
    assert heat[1].sum() == 0 and heat[2].max() == 1.0
    assert heatmap_targets(boxes[:0], torch.zeros(0, dtype=torch.long), CODER, 10).sum() == 0
    with pytest.raises(ValueError, match="label 10"):
        heatmap_targets(boxes, torch.tensor([10, 0]), CODER, 10)
    with pytest.raises(ValueError, match=r"boxes \(M, 9\)"):
        heatmap_targets(boxes[:, :7], torch.tensor([1, 2]), CODER, 10)


def test_heatmap_under_bf16_autocast_is_unchanged():
    boxes = torch.tensor([_box(10.0, -20.0, 4.6, 1.95), _box(-12.3, 7.7, 0.6, 0.6)])
    labels = torch.tensor([0, 8])
    ref = heatmap_targets(boxes, labels, CODER, 10)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = heatmap_targets(boxes, labels, CODER, 10)
    assert torch.equal(out, ref)
