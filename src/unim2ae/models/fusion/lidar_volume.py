"""LiDAR tokens -> 3-D volume (reference §2.6, §4.1): scatter decoder voxels, then Conv3d 3^3 + GN + ReLU.

Axis names: ``N`` decoder voxels (real + fake), ``C`` channels, ``B`` batch, ``X, Y, Z`` volume axes.
The LiDAR grid and the fusion volume grid are usually the same (then the scatter is a plain copy);
with another number of z layers a volume cell averages the voxels whose centres fall inside it.
"""

from __future__ import annotations

import torch
from torch import nn

from unim2ae.geometry.voxel_grid import VoxelGrid
from unim2ae.ops.scatter import scatter_mean_to_volume
from unim2ae.ops.volume_conv import VolumeConv3d


class LidarToVolume(nn.Module):
    """``forward(feats (N, C_in), coords_bzyx (N, 4), batch_size) -> [B, C_vol, X, Y, Z]``."""

    def __init__(self, in_dim: int, out_dim: int, norm_groups: int, voxel_grid: VoxelGrid, volume_grid: VoxelGrid):
        super().__init__()
        self.voxel_grid, self.volume_grid = voxel_grid, volume_grid
        self.conv = VolumeConv3d(in_dim, out_dim, kernel_size=3, padding=1, bias=False)
        self.norm = nn.GroupNorm(norm_groups, out_dim)

    def forward(self, feats: torch.Tensor, coords_bzyx: torch.Tensor, batch_size: int) -> torch.Tensor:
        cells = self.volume_grid.cells_of_voxels(coords_bzyx, self.voxel_grid)
        canvas = scatter_mean_to_volume(feats, cells, self.volume_grid.grid_size, batch_size)
        return torch.relu(self.norm(self.conv(canvas)))
