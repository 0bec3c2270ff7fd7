"""BEVSegmentationHead: the official resampling (cell 0 reads input index 1.3125), x-major order, a feature at a
metric position lands at the raster cell of that position (bilinear tent, brute force), classifier shape/errors."""

from __future__ import annotations

import pytest
import torch

from unim2ae.data.segmentation.rasters import OFFICIAL_GRID, MapGrid
from unim2ae.downstream.segmentation.head import BEVSegmentationHead, resample_bev, sample_grid
from unim2ae.geometry.voxel_grid import VoxelGrid

SEG_DECODER_GRID = VoxelGrid((-51.2, -51.2, -5.0, 51.2, 51.2, 3.0), (0.8, 0.8, 8.0))  # 128 x 128 of 0.8 m


def _pixel_index(norm: torch.Tensor, n: int) -> torch.Tensor:
    """align_corners=False: normalised coordinate -> continuous input index."""
    return (norm.double() + 1) / 2 * n - 0.5


def test_official_grid_reads_input_index_1_3125_at_cell_0():
    g = sample_grid(SEG_DECODER_GRID, OFFICIAL_GRID)
    assert g.shape == (200, 200, 2) and g.dtype == torch.float32
    ix = _pixel_index(g[..., 1], 128)  # x along dim 2 of the raster
    iy = _pixel_index(g[..., 0], 128)
    torch.testing.assert_close(ix[0, 0], torch.tensor(1.3125, dtype=torch.float64), atol=1e-5, rtol=0)
    torch.testing.assert_close(iy[0, 0], torch.tensor(1.3125, dtype=torch.float64), atol=1e-5, rtol=0)
    # x varies with the first raster index only, y with the second (x-major), 0.5 / 0.8 input cells per step
    torch.testing.assert_close(ix[:, 0], 1.3125 + 0.625 * torch.arange(200, dtype=torch.float64), atol=1e-4, rtol=0)
    assert torch.equal(ix[:, 0:1].expand(-1, 200), ix) and torch.equal(iy[0:1].expand(200, -1), iy)


def test_ramps_are_resampled_exactly_and_stay_x_major():
    """Bilinear reproduces a linear ramp: channel 0 = x index, channel 1 = y index of the input."""
    X, Y = SEG_DECODER_GRID.grid_size[:2]
    ramp_x = torch.arange(X, dtype=torch.float32)[:, None].expand(X, Y)
    ramp_y = torch.arange(Y, dtype=torch.float32)[None, :].expand(X, Y) * 2.0
    out = resample_bev(torch.stack([ramp_x, ramp_y])[None], sample_grid(SEG_DECODER_GRID, OFFICIAL_GRID))
    assert out.shape == (1, 2, 200, 200)
    want = 1.3125 + 0.625 * torch.arange(200, dtype=torch.float32)
    torch.testing.assert_close(out[0, 0], want[:, None].expand(200, 200), atol=1e-4, rtol=0)
    torch.testing.assert_close(out[0, 1], 2 * want[None, :].expand(200, 200), atol=1e-4, rtol=0)


@pytest.mark.parametrize("cell", [(100, 30), (3, 120), (64, 64)])
def test_a_feature_at_a_metric_position_lands_at_the_raster_cell_of_that_position(cell):
    grid = SEG_DECODER_GRID
    X, Y = grid.grid_size[:2]
    bev = torch.zeros(1, 1, X, Y)
    bev[0, 0, cell[0], cell[1]] = 1.0
    out = resample_bev(bev, sample_grid(grid, OFFICIAL_GRID))[0, 0].double()
    # the metric position of the input cell centre, and the raster cell containing it
    x = -51.2 + 0.8 * (cell[0] + 0.5)
    y = -51.2 + 0.8 * (cell[1] + 0.5)
    i, j = int((x + 50) // 0.5), int((y + 50) // 0.5)
    assert divmod(int(out.argmax()), 200) == (i, j)
    # brute force: every raster cell weighs the feature by the bilinear tent of its centre's distance
    cx = -50 + 0.5 * (torch.arange(200, dtype=torch.float64) + 0.5)
    tent = lambda d: (1 - d.abs() / 0.8).clamp(min=0)  # noqa: E731
    torch.testing.assert_close(out, tent(cx - x)[:, None] * tent(cx - y)[None, :], atol=1e-5, rtol=0)


def test_non_square_grids_keep_their_axes():
    """x and y of different extents and steps: a feature at (x, y) lands at raster (x, y), not (y, x)."""
    grid = VoxelGrid((-10.0, -20.0, -5.0, 10.0, 20.0, 3.0), (0.5, 2.0, 8.0))  # 40 x 20
    raster = MapGrid((-8.0, 8.0), (-16.0, 16.0), 0.4)  # 40 x 80
    bev = torch.zeros(1, 1, 40, 20)
    bev[0, 0, 30, 4] = 1.0  # x = 5.25, y = -11
    out = resample_bev(bev, sample_grid(grid, raster))[0, 0]
    assert out.shape == (40, 80)
    assert divmod(int(out.argmax()), 80) == (int((5.25 + 8) // 0.4), int((-11 + 16) // 0.4)) == (33, 12)


def test_head_classifies_after_resampling_and_checks_its_input():
    torch.manual_seed(0)
    head = BEVSegmentationHead(16, SEG_DECODER_GRID, OFFICIAL_GRID).eval()
    assert [type(m).__name__ for m in head.classifier] == ["Conv2d", "BatchNorm2d", "ReLU"] * 2 + ["Conv2d"]
    logits = head(torch.randn(2, 16, 128, 128))
    assert logits.shape == (2, 6, 200, 200) and torch.isfinite(logits).all()
    with pytest.raises(ValueError, match=r"\[B, 16, 128, 128\]"):
        head(torch.randn(2, 16, 100, 128))
    with torch.autocast("cpu", dtype=torch.bfloat16):
        assert torch.isfinite(head(torch.randn(1, 16, 128, 128)).float()).all()
