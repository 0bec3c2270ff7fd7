"""LiDAR tokens -> 3-D volume (reference §2.6, §4.1): scatter decoder voxels, then Conv3d 3^3 + GN + ReLU.

Axis names: ``N`` decoder voxels (real + fake), ``C`` channels, ``B`` batch, ``X, Y, Z`` volume axes.
The LiDAR grid and the fusion volume grid are usually the same (then the scatter is a plain copy);
with another number of z layers a volume cell averages the voxels whose centres fall inside it.
"""

from __future__ import annotations

import torch
from torch import nn

from unim2ae.geometry.voxel_grid import VoxelGrid


def volume_cells(coords_bzyx: torch.Tensor, voxel_grid: VoxelGrid, volume_grid: VoxelGrid) -> torch.Tensor:
    """Volume cell of each voxel (the cell containing its centre). ``(N, 4)`` -> ``(N, 4)`` (b, z, y, x)."""
    if voxel_grid == volume_grid:
        return coords_bzyx.long()
    centres = voxel_grid.voxel_centers(coords_bzyx)
    return volume_grid.coords_bzyx(centres, coords_bzyx[:, 0])


def flat_xyz_index(coords_bzyx: torch.Tensor, grid_xyz: tuple[int, int, int]) -> torch.Tensor:
    """Row of each cell in a ``[B, X, Y, Z]``-ordered flattening (x-major, z fastest). ``(N, 4)`` -> ``(N,)``."""
    X, Y, Z = grid_xyz
    b, z, y, x = coords_bzyx.long().unbind(-1)
    return ((b * X + x) * Y + y) * Z + z


def scatter_mean_volume(
    feats: torch.Tensor, coords_bzyx: torch.Tensor, grid_xyz: tuple[int, int, int], batch_size: int
) -> torch.Tensor:
    """Average the rows landing in each cell. ``feats (N, C)`` -> ``[B, C, X, Y, Z]`` (zeros elsewhere)."""
    X, Y, Z = grid_xyz
    if coords_bzyx.numel():
        lo = torch.tensor([0, 0, 0, 0], device=coords_bzyx.device)
        hi = torch.tensor([batch_size, Z, Y, X], device=coords_bzyx.device)
        if not bool(((coords_bzyx >= lo) & (coords_bzyx < hi)).all()):
            raise ValueError(f"scatter_mean_volume: coordinates outside batch {batch_size} x grid {grid_xyz}")
    flat = flat_xyz_index(coords_bzyx, grid_xyz)
    n_cells = batch_size * X * Y * Z
    total = feats.new_zeros(n_cells, feats.shape[1]).index_add(0, flat, feats)
    count = torch.bincount(flat, minlength=n_cells).clamp(min=1).to(feats.dtype)
    return (total / count[:, None]).view(batch_size, X, Y, Z, -1).permute(0, 4, 1, 2, 3)


class LidarToVolume(nn.Module):
    """``forward(feats (N, C_in), coords_bzyx (N, 4), batch_size) -> [B, C_vol, X, Y, Z]``."""

    def __init__(self, in_dim: int, out_dim: int, norm_groups: int, voxel_grid: VoxelGrid, volume_grid: VoxelGrid):
        super().__init__()
        self.voxel_grid, self.volume_grid = voxel_grid, volume_grid
        self.conv = nn.Conv3d(in_dim, out_dim, kernel_size=3, padding=1, bias=False)
        self.norm = nn.GroupNorm(norm_groups, out_dim)

    def forward(self, feats: torch.Tensor, coords_bzyx: torch.Tensor, batch_size: int) -> torch.Tensor:
        cells = volume_cells(coords_bzyx, self.voxel_grid, self.volume_grid)
        canvas = scatter_mean_volume(feats, cells, self.volume_grid.grid_size, batch_size)
        return torch.relu(self.norm(self.conv(canvas)))
