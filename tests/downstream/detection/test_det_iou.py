"""Rotated BEV / 3-D IoU against shapely polygons, on random and degenerate box pairs."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from shapely.geometry import Polygon

from unim2ae.downstream.detection.iou import bev_intersection_area, box_corners_bev, iou_3d, iou_bev


def _random_boxes(n: int, seed: int, spread: float = 4.0, columns: int = 9) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    b = torch.zeros(n, columns)
    b[:, :2] = (torch.rand(n, 2, generator=g) - 0.5) * 2 * spread
    b[:, 2] = torch.rand(n, generator=g) - 0.5
    b[:, 3:6] = torch.rand(n, 3, generator=g) * 3 + 0.2
    b[:, 6] = (torch.rand(n, generator=g) - 0.5) * 4 * math.pi  # beyond [-pi, pi) on purpose
    return b


def _polygons(boxes: torch.Tensor) -> list[Polygon]:
    return [Polygon(c) for c in box_corners_bev(boxes.double()).numpy()]


def _shapely_iou(a: torch.Tensor, b: torch.Tensor) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(inter_area, bev_iou, 3d_iou) by polygon clipping, pair by pair (float64)."""
    pa, pb = _polygons(a), _polygons(b)
    a, b = a.double().numpy(), b.double().numpy()
    inter = np.array([[p.intersection(q).area for q in pb] for p in pa]).reshape(len(pa), len(pb))
    area_a, area_b = a[:, 3] * a[:, 4], b[:, 3] * b[:, 4]
    bev = inter / np.maximum(area_a[:, None] + area_b[None] - inter, 1e-8)
    top = np.minimum(a[:, None, 2] + a[:, None, 5] / 2, b[None, :, 2] + b[None, :, 5] / 2)
    bottom = np.maximum(a[:, None, 2] - a[:, None, 5] / 2, b[None, :, 2] - b[None, :, 5] / 2)
    inter3 = inter * np.maximum(top - bottom, 0)
    vol_a, vol_b = area_a * a[:, 5], area_b * b[:, 5]
    return inter, bev, inter3 / np.maximum(vol_a[:, None] + vol_b[None] - inter3, 1e-8)


def test_corners_follow_the_box_convention():
    # l along the heading (yaw CCW from +x), w across it; counter-clockwise from the front-left corner
    box = torch.tensor([[10.0, -20.0, 0.0, 4.0, 2.0, 1.5, math.pi / 2]])
    expected = torch.tensor([[[9.0, -18.0], [9.0, -22.0], [11.0, -22.0], [11.0, -18.0]]])
    torch.testing.assert_close(box_corners_bev(box), expected)
    assert Polygon(box_corners_bev(box)[0].numpy()).exterior.is_ccw


@pytest.mark.parametrize("spread", [1.0, 4.0])
def test_random_pairs_match_shapely(spread):
    a, b = _random_boxes(40, seed=1, spread=spread), _random_boxes(30, seed=2, spread=spread, columns=7)
    inter, bev, iou3 = _shapely_iou(a, b)
    assert (inter > 0).mean() > 0.1  # the test exercises real overlaps (and the no-overlap filter)
    np.testing.assert_allclose(bev_intersection_area(a, b).numpy(), inter, atol=2e-5, rtol=1e-4)
    np.testing.assert_allclose(iou_bev(a, b).numpy(), bev, atol=2e-6)
    np.testing.assert_allclose(iou_3d(a, b).numpy(), iou3, atol=2e-6)


def test_symmetric_and_self_iou_is_one():
    a = _random_boxes(25, seed=3)
    iou = iou_3d(a, a)
    torch.testing.assert_close(iou, iou.T, atol=1e-6, rtol=0)
    torch.testing.assert_close(iou.diagonal(), torch.ones(25), atol=1e-6, rtol=0)
    b = _random_boxes(15, seed=4)
    torch.testing.assert_close(iou_bev(a, b), iou_bev(b, a).T, atol=1e-6, rtol=0)


def _shift(box: torch.Tensor, along_l: float = 0.0, along_w: float = 0.0, dyaw: float = 0.0) -> torch.Tensor:
    out = box.clone()
    c, s = math.cos(box[0, 6].item()), math.sin(box[0, 6].item())
    out[0, 0] += c * along_l - s * along_w
    out[0, 1] += s * along_l + c * along_w
    out[0, 6] += dyaw
    return out


BOX = torch.tensor([[30.0, -45.0, 0.5, 4.0, 2.0, 1.5, 0.3, 1.0, -1.0]])


@pytest.mark.parametrize(
    "other, expected",
    [
        (_shift(BOX), 1.0),  # identical
        (_shift(BOX, dyaw=math.pi), 1.0),  # rotated by pi: the same rectangle
        (_shift(BOX, dyaw=-3 * math.pi), 1.0),
        (_shift(BOX, along_l=4.0), 0.0),  # touching end to end
        (_shift(BOX, along_w=2.0), 0.0),  # touching side by side
        (_shift(BOX, along_w=-2.0, dyaw=math.pi), 0.0),
        (_shift(BOX, along_l=2.0), 4.0 / 12.0),  # half along l: two coincident edges
        (_shift(BOX, along_w=1.0), 4.0 / 12.0),  # half along w
        (_shift(BOX, along_l=10.0), 0.0),  # far apart
    ],
)
def test_degenerate_pairs(other, expected):
    assert iou_bev(BOX, other).item() == pytest.approx(expected, abs=1e-6)
    _, bev, _ = _shapely_iou(BOX, other)
    assert bev.item() == pytest.approx(expected, abs=1e-5)  # the reference itself, on fp32 boxes


def test_square_rotated_by_quarter_turn_and_nested_box():
    square = torch.tensor([[5.0, 5.0, 0.0, 2.0, 2.0, 2.0, 0.7]])
    assert iou_3d(square, _shift(square, dyaw=math.pi / 2)).item() == pytest.approx(1.0, abs=1e-6)
    inner = torch.tensor([[30.2, -45.1, 0.5, 1.0, 0.5, 0.5, 1.3]])  # fully inside BOX, rotated
    assert bev_intersection_area(BOX, inner).item() == pytest.approx(0.5, rel=1e-5)
    # nested in height too: IoU3D = inner volume / outer volume
    assert iou_3d(BOX, inner).item() == pytest.approx(0.25 / 12.0, rel=1e-5)


def test_height_overlap_uses_the_box_centre():
    upper = BOX.clone()
    upper[0, 2] += 0.75  # half the 1.5 m height: half the volume overlaps
    assert iou_3d(BOX, upper).item() == pytest.approx(1 / 3, abs=1e-6)
    upper[0, 2] += 0.75  # stacked: touching faces
    assert iou_3d(BOX, upper).item() == 0.0
    assert iou_bev(BOX, upper).item() == pytest.approx(1.0, abs=1e-6)


@pytest.mark.parametrize("scale, spread", [(1e-3, 1e-3), (1e3, 1e3)])
def test_tiny_and_huge_boxes_far_from_the_origin(scale, spread):
    a = _random_boxes(12, seed=5, spread=spread)
    b = _random_boxes(10, seed=6, spread=spread)
    for x in (a, b):
        x[:, 3:6] *= scale
        x[:, :2] += 50.0  # fp32 at 50 m: the clipping works relative to the pair
    inter, bev, _ = _shapely_iou(a, b)
    assert (inter > 0).any()
    np.testing.assert_allclose(bev_intersection_area(a, b).numpy() / scale**2, inter / scale**2, atol=1e-3)
    np.testing.assert_allclose(iou_bev(a, b).numpy(), bev, atol=1e-4)


def test_empty_inputs_and_chunking(monkeypatch):
    a = _random_boxes(7, seed=7)
    assert iou_3d(a[:0], a).shape == (0, 7) and iou_3d(a, a[:0]).shape == (7, 0)
    assert bev_intersection_area(a[:0], a[:0]).shape == (0, 0)
    full = bev_intersection_area(a, a)
    import unim2ae.downstream.detection.iou as iou_mod

    monkeypatch.setattr(iou_mod, "_MAX_PAIRS", 3)  # many chunks of overlapping pairs
    torch.testing.assert_close(bev_intersection_area(a, a), full)
    monkeypatch.setattr(iou_mod, "_MAX_FILTER_PAIRS", 10)  # and of prefilter rows (1 row of 7 per chunk)
    torch.testing.assert_close(bev_intersection_area(a, a), full)


def test_paper_sized_batch_and_bf16_autocast():
    a, b = _random_boxes(200, seed=8, spread=20.0), _random_boxes(100, seed=9, spread=20.0)
    ref = iou_3d(a, b)
    assert ref.shape == (200, 100) and ref.dtype == torch.float32 and (ref > 0).any()
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = iou_3d(a.bfloat16().float(), b.bfloat16().float())
        out_bf16_in = iou_bev(a[:20].bfloat16(), b[:20].bfloat16())
    assert out.dtype == torch.float32 and out_bf16_in.dtype == torch.float32
    torch.testing.assert_close(out, iou_3d(a.bfloat16().float(), b.bfloat16().float()))


def test_bad_shapes_raise():
    with pytest.raises(ValueError, match=r"\(M, 7\) or \(M, 9\)"):
        iou_3d(torch.zeros(3, 8), torch.zeros(2, 9))
    with pytest.raises(ValueError, match="box_corners_bev"):
        box_corners_bev(torch.zeros(9))


@pytest.mark.parametrize("yaw_offset", [0.0, 0.3])
def test_snapped_boxes_with_many_coincident_edges_match_shapely(yaw_offset):
    # centres and sizes on a 0.5 m lattice, yaws in quarter turns: shared edges and corners on edges everywhere
    g = torch.Generator().manual_seed(11)
    b = torch.zeros(40, 7)
    b[:, :2] = torch.randint(-4, 5, (40, 2), generator=g) * 0.5 + 20.0
    b[:, 3:5] = torch.randint(1, 6, (40, 2), generator=g) * 0.5
    b[:, 5] = 1.0
    b[:, 6] = torch.randint(-4, 5, (40,), generator=g) * (math.pi / 2) + yaw_offset
    inter, _, _ = _shapely_iou(b, b)
    np.testing.assert_allclose(bev_intersection_area(b, b).numpy(), inter, atol=1e-5, rtol=1e-5)
