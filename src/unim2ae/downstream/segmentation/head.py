"""BEVSegmentationHead (official-downstream §7.3): resample the decoder's BEV map onto the raster grid, classify.

1. ``grid_sample`` (bilinear, ``align_corners=False``, zero padding) from the decoder's grid (official input scope
   ±51.2 m at 0.8 m) to the centres of the ground-truth raster cells (output scope ±50 m at 0.5 m): output cell
   ``i`` along x is centred at ``lo_out + step_out * (i + 1/2)``, which reads the input at continuous index
   ``(x - lo_in) / step_in - 1/2`` (cell 0 -> ``(-49.75 + 51.2) / 0.8 - 0.5 = 1.3125``);
2. ``classifier``: 3x3 conv (no bias) -> BN -> ReLU, twice, then a 1x1 conv (bias) to one logit per class, applied
   after the resampling (so at the raster resolution).

Both grids come from the configs (:class:`~unim2ae.geometry.VoxelGrid` of the decoder output, x/y only, and the
:class:`~unim2ae.data.segmentation.MapGrid` of the rasters); nothing is restated here.

Axis names: ``B`` batch, ``C`` channels, ``K`` classes; ``X, Y`` input cells, ``X', Y'`` raster cells. All maps are
x-major (dim 2 = x, dim 3 = y), like the rasters ``(K, X', Y')``.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from unim2ae.data.segmentation.rasters import OFFICIAL_GRID, SEG_CLASSES, MapGrid
from unim2ae.geometry.voxel_grid import VoxelGrid


def _cell_centres(lo: float, step: float, n: int) -> torch.Tensor:
    return lo + step * (torch.arange(n, dtype=torch.float64) + 0.5)


def sample_grid(input_grid: VoxelGrid, output_grid: MapGrid) -> torch.Tensor:
    """The ``grid_sample`` grid that reads ``input_grid`` at the cell centres of ``output_grid``.

    Args:
        input_grid: the BEV grid of the decoder output (its x and y axes; z is ignored).
        output_grid: the raster grid.
    Returns:
        ``(X', Y', 2)`` fp32 in ``[-1, 1]`` (``align_corners=False`` convention): ``[..., 0]`` the normalised y
        (``grid_sample`` reads it along the last input dim), ``[..., 1]`` the normalised x (dim 2).
    """
    lo, hi = input_grid.min_xyz, input_grid.max_xyz
    nx, ny = output_grid.shape
    x = _cell_centres(output_grid.x_range[0], output_grid.resolution, nx)
    y = _cell_centres(output_grid.y_range[0], output_grid.resolution, ny)
    nx_norm = (x - lo[0]) / (hi[0] - lo[0]) * 2 - 1
    ny_norm = (y - lo[1]) / (hi[1] - lo[1]) * 2 - 1
    u, v = torch.meshgrid(nx_norm, ny_norm, indexing="ij")  # (X', Y') each
    return torch.stack([v, u], dim=-1).float()


def resample_bev(bev: torch.Tensor, grid: torch.Tensor) -> torch.Tensor:
    """``bev [B, C, X, Y]`` x-major, ``grid (X', Y', 2)`` from :func:`sample_grid` -> ``[B, C, X', Y']`` (bilinear;
    raster cells outside the input grid read zeros)."""
    B = bev.shape[0]
    g = grid.to(device=bev.device, dtype=bev.dtype).unsqueeze(0).expand(B, -1, -1, -1)
    return F.grid_sample(bev, g, mode="bilinear", padding_mode="zeros", align_corners=False)


class BEVSegmentationHead(nn.Module):
    """``forward(bev [B, C, X, Y]) -> logits [B, K, X', Y']`` (fp of the input; sigmoid gives the class maps).

    Args:
        in_channels: ``C`` of the decoder output (256 camera-only, 384 with SECONDFPN).
        input_grid: the decoder output's grid (``X, Y`` = its x, y cells).
        output_grid: the raster grid (default the official 200 x 200 x 0.5 m).
        num_classes: ``K`` (6, ``SEG_CLASSES``).
        bn_momentum: of both BatchNorms (official: PyTorch's default 0.1).
    """

    def __init__(self, in_channels: int, input_grid: VoxelGrid, output_grid: MapGrid = OFFICIAL_GRID,
                 num_classes: int = len(SEG_CLASSES), bn_momentum: float = 0.1):
        super().__init__()
        if in_channels < 1 or num_classes < 1:
            raise ValueError(f"BEVSegmentationHead: in_channels {in_channels} and num_classes {num_classes} must be "
                             ">= 1")
        self.input_grid = input_grid
        self.output_grid = output_grid
        self.register_buffer("grid", sample_grid(input_grid, output_grid), persistent=False)
        C = in_channels
        self.classifier = nn.Sequential(
            nn.Conv2d(C, C, 3, padding=1, bias=False), nn.BatchNorm2d(C, momentum=bn_momentum), nn.ReLU(inplace=True),
            nn.Conv2d(C, C, 3, padding=1, bias=False), nn.BatchNorm2d(C, momentum=bn_momentum), nn.ReLU(inplace=True),
            nn.Conv2d(C, num_classes, 1),
        )

    def forward(self, bev: torch.Tensor) -> torch.Tensor:
        X, Y = self.input_grid.grid_size[:2]
        C = self.classifier[0].in_channels
        if bev.dim() != 4 or tuple(bev.shape[1:]) != (C, X, Y):
            raise ValueError(f"BEVSegmentationHead: expected [B, {C}, {X}, {Y}] (x-major, the decoder grid), got "
                             f"{tuple(bev.shape)}")
        return self.classifier(resample_bev(bev, self.grid))
