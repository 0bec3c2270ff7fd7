"""TransFusion box coder: the paper grid's numbers, round trips, no input mutation, post-centre range."""

from __future__ import annotations

import math

import pytest
import torch

from unim2ae.downstream.detection.box_coder import BoxCoder
from unim2ae.geometry.voxel_grid import VoxelGrid

PAPER_GRID = VoxelGrid((-54.0, -54.0, -5.0, 54.0, 54.0, 3.0), (0.15, 0.15, 8.0))
PCR = (-61.2, -61.2, -10.0, 61.2, 61.2, 10.0)


def _coder() -> BoxCoder:
    return BoxCoder(PAPER_GRID, 4, PCR)


def _boxes(n: int, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    b = torch.empty(n, 9)
    b[:, :2] = (torch.rand(n, 2, generator=g) - 0.5) * 100
    b[:, 2] = torch.rand(n, generator=g) * 4 - 3
    b[:, 3:6] = torch.rand(n, 3, generator=g) * 10 + 0.1
    b[:, 6] = (torch.rand(n, generator=g) * 2 - 1) * math.pi * 0.999
    b[:, 7:] = torch.randn(n, 2, generator=g) * 5
    return b


def test_paper_grid_sizes():
    c = _coder()
    assert c.cell_size == pytest.approx((0.6, 0.6))
    assert c.feature_size == (180, 180)
    assert c.post_center_range == PCR and isinstance(c.post_center_range[0], float)


def test_encode_known_box():
    # reference §16 row 4: a box centred at (10, -20) -> x target 106.667, y target 56.667 cells
    box = torch.tensor([[10.0, -20.0, -1.0, 4.6, 1.95, 1.7, math.pi / 6, 2.0, -3.0]])
    code = _coder().encode(box)[0]
    expected = [106.6667, 56.6667, -1.0, math.log(4.6), math.log(1.95), math.log(1.7), 0.5, math.sqrt(3) / 2, 2.0, -3.0]
    torch.testing.assert_close(code, torch.tensor(expected), atol=1e-4, rtol=1e-5)


def test_round_trip_both_ways():
    c = _coder()
    boxes = _boxes(64)
    torch.testing.assert_close(c.decode(c.encode(boxes)), boxes, atol=2e-5, rtol=1e-5)
    code = c.encode(boxes)
    torch.testing.assert_close(c.encode(c.decode(code)), code, atol=2e-5, rtol=1e-5)


def test_decode_any_leading_shape_normalises_rotation_and_keeps_its_input():
    c = _coder()
    code = torch.randn(2, 5, 10)
    before = code.clone()
    boxes = c.decode(code)
    assert boxes.shape == (2, 5, 9)
    assert torch.equal(code, before)  # the official decode mutated center/dim in place
    # an unnormalised (sin, cos) still decodes to its angle
    code = torch.zeros(1, 10)
    code[0, 6:8] = torch.tensor([3.0, -3.0])
    assert c.decode(code)[0, 6].item() == pytest.approx(3 * math.pi / 4)
    # centre of cell (ix, iy) = (106.5, 56.5) decodes to (9.9, -20.1) m (reference §16 row 3)
    code[0, :2] = torch.tensor([106.5, 56.5])
    torch.testing.assert_close(c.decode(code)[0, :2], torch.tensor([9.9, -20.1]), atol=1e-4, rtol=0)


def test_fp32_under_bf16_autocast():
    c = _coder()
    boxes = _boxes(16)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        code = c.encode(boxes)
        back = c.decode(code.bfloat16())
    assert code.dtype == torch.float32 and back.dtype == torch.float32
    torch.testing.assert_close(code, c.encode(boxes))


def test_post_center_range_is_inclusive_on_the_centre():
    c = _coder()
    boxes = torch.zeros(5, 9)
    boxes[:, 3:6] = 1.0
    boxes[0, 0] = 61.2  # on the bound: kept
    boxes[1, 0] = 61.3
    boxes[2, 1] = -61.3
    boxes[3, 2] = 10.0  # the centre z, not the bottom
    boxes[4, 2] = -10.01
    assert c.in_post_center_range(boxes).tolist() == [True, False, False, True, False]
    assert c.in_post_center_range(boxes.view(1, 5, 9)).shape == (1, 5)


def test_bad_arguments_raise():
    with pytest.raises(ValueError, match="post_center_range"):
        BoxCoder(PAPER_GRID, 4, PCR[:4])
    with pytest.raises(ValueError, match="divisible"):
        BoxCoder(PAPER_GRID, 7, PCR)
    with pytest.raises(ValueError, match="out_size_factor"):
        BoxCoder(PAPER_GRID, 0, PCR)
    with pytest.raises(ValueError, match=r"\(M, 9\)"):
        _coder().encode(torch.zeros(3, 7))
    with pytest.raises(ValueError, match="10"):
        _coder().decode(torch.zeros(3, 9))
