"""DynamicVFE (reference §2.2): per-point features -> per-voxel features with max scatter.

Per point: the raw features (x, y, z, intensity, dt), the offset to the mean of its voxel's points
(3) and the offset to its voxel centre (3), i.e. ``point_features + 6`` inputs. Each layer is
Linear (no bias) -> BatchNorm1d -> ReLU over the points, then a per-voxel max; all but the last
layer concatenate the voxel maximum back onto every point.

Precision: the decorations are computed in fp32 and the first layer (the only one that sees raw
coordinates) runs in fp32 whatever autocast says: bf16 keeps 8 significant bits, so a raw x of 32-64 m
moves in steps of 0.25 m (half a paper voxel) and the within-voxel position would be lost. The later
layers see features, and run in the autocast dtype (docs/fidelity.md L11).

Axis names: ``P`` points, ``V`` voxels, ``C`` channels.
"""

from __future__ import annotations

import torch
from torch import nn

from unim2ae.data.batch import POINT_FEATURES
from unim2ae.geometry.precision import full_precision
from unim2ae.geometry.voxel_grid import VoxelGrid
from unim2ae.ops.scatter import scatter_max, scatter_mean
from unim2ae.ops.voxelize import Voxelization


def point_decorations(points: torch.Tensor, vox: Voxelization, grid: VoxelGrid) -> torch.Tensor:
    """``points (P, F)`` -> ``(P, F + 6)``: raw features, offset to voxel point mean, offset to voxel centre."""
    xyz = points[:, :3].float()
    # index_select rather than x[idx]: same values, a cheaper and thread-order-independent backward on CPU
    cluster_mean = scatter_mean(xyz, vox.point2voxel, vox.num_voxels).index_select(0, vox.point2voxel)
    centre = grid.voxel_centers(vox.point_coords_bzyx)
    return torch.cat([points.float(), xyz - cluster_mean, xyz - centre], dim=1)


class DynamicVFE(nn.Module):
    """Args: grid; in_channels: raw point features (``len(POINT_FEATURES)``); channels: output width per layer."""

    def __init__(
        self,
        grid: VoxelGrid,
        in_channels: int = len(POINT_FEATURES),
        channels: tuple[int, ...] = (64, 128),
        bn_eps: float = 1e-3,
        bn_momentum: float = 0.01,
    ):
        super().__init__()
        self.grid = grid
        self.in_channels = in_channels
        widths = [in_channels + 6, *channels]
        layers = []
        for i, (cin, cout) in enumerate(zip(widths[:-1], widths[1:])):
            cin = cin * 2 if i > 0 else cin  # point features concatenated with their voxel maximum
            layers.append(
                nn.Sequential(
                    nn.Linear(cin, cout, bias=False), nn.BatchNorm1d(cout, eps=bn_eps, momentum=bn_momentum), nn.ReLU()
                )
            )
        self.vfe_layers = nn.ModuleList(layers)

    def forward(self, points: torch.Tensor, vox: Voxelization) -> tuple[torch.Tensor, torch.Tensor]:
        """``points (P, in_channels)``, ``vox`` from :func:`voxelize` on the same points.

        Returns:
            ``voxel_feats (V, channels[-1])`` aligned with ``vox.voxel_coords_bzyx``, and the decorated
            per-point inputs ``(P, in_channels + 6)`` (the official ``low_level_point_feature``).
        """
        if points.shape[1] != self.in_channels:
            raise ValueError(f"DynamicVFE: expected {self.in_channels} point features, got {points.shape[1]}")
        decorated = point_decorations(points, vox, self.grid)
        x = decorated
        for i, layer in enumerate(self.vfe_layers):
            if i == 0:
                with full_precision():  # raw xyz: 0.25 m steps at 32-64 m in bf16
                    x = layer(x.float())
            else:
                x = layer(x)
            voxel = scatter_max(x, vox.point2voxel, vox.num_voxels)
            if i < len(self.vfe_layers) - 1:
                x = torch.cat([x, voxel.index_select(0, vox.point2voxel)], dim=1)
        return voxel, decorated
