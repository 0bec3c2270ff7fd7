"""The LiDAR encoder, reusable by pre-training and fine-tuning: points -> voxels -> DynamicVFE ->
(optional) masking with fake voxels -> SST encoder over the kept voxels.

Pre-training (``models/unim2ae.py``) masks and then runs the SST decoder, heads and losses it owns;
a detector calls :meth:`LidarEncoder.encode` (no masking) and scatters the tokens to a BEV map.

Axis names: ``P`` points, ``V`` real voxels, ``V_u`` voxels given to the encoder, ``C`` channels, ``B`` batch.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from unim2ae.models.lidar.config import LidarConfig
from unim2ae.models.lidar.masking import VoxelMasking, build_masking
from unim2ae.models.lidar.sst import SSTEncoder
from unim2ae.models.lidar.vfe import DynamicVFE
from unim2ae.ops.voxelize import Voxelization, crop_to_grid, voxelize
from unim2ae.ops.window_attention import window_ids


def rank_in_group(group: torch.Tensor, priority: torch.Tensor) -> torch.Tensor:
    """Rank of each row inside its group, by ascending ``priority``. ``group (L,)`` int64, ``priority (L,)`` ->
    ``(L,)`` int64 in ``[0, group size)``."""
    order = torch.argsort(priority)
    order = order[torch.argsort(group[order], stable=True)]
    sorted_group = group[order]
    start = torch.searchsorted(sorted_group, sorted_group, right=False)  # first row of each group
    rank = torch.empty_like(order)
    rank[order] = torch.arange(order.numel(), device=group.device) - start
    return rank


def cap_window_tokens(coords_bzyx: torch.Tensor, cfg: LidarConfig, limit: int,
                      generator: torch.Generator | None = None) -> torch.Tensor:
    """Keep at most ``limit`` voxels per window, a random subset: first on the shift-0 windows, then on the
    shifted windows of the survivors (official SST ``drop_info``, whose last level caps windows of >= 200
    voxels). ``coords_bzyx (V, 4)`` -> kept rows ``(V_kept,)`` int64, in their input order."""
    keep = torch.arange(coords_bzyx.shape[0], device=coords_bzyx.device)
    grid_zyx = tuple(cfg.grid.grid_size)[::-1]
    for shift in ((0, 0, 0), cfg.window_shift):
        ids = window_ids(coords_bzyx[keep], tuple(cfg.window_shape)[::-1], tuple(shift)[::-1], grid_zyx)
        gen_device = generator.device if generator is not None else coords_bzyx.device
        priority = torch.rand(keep.numel(), generator=generator, device=gen_device).to(coords_bzyx.device)
        keep = keep[rank_in_group(ids, priority) < limit]
    return keep


@dataclass(frozen=True)
class LidarVoxels:
    """Points inside the grid and their voxels.

    Attributes:
        points: ``(P, F)`` fp32 points inside the grid range (when ``crop_to_range``).
        batch_idx: ``(P,)`` int64.
        voxelization: the real voxels and the point -> voxel map.
        batch_size: ``B``; num_points_cropped: points dropped by the range crop.
    """

    points: torch.Tensor
    batch_idx: torch.Tensor
    voxelization: Voxelization
    batch_size: int
    num_points_cropped: int = 0

    @property
    def coords_bzyx(self) -> torch.Tensor:
        return self.voxelization.voxel_coords_bzyx


@dataclass(frozen=True)
class LidarTokens:
    """SST encoder output.

    Attributes:
        feats: ``(V_u, C)`` encoder tokens, one per kept voxel (all real voxels when unmasked and uncapped).
        coords_bzyx: ``(V_u, 4)`` int64 their voxels.
        voxels: the points and real voxels they come from.
        masking: the masking applied (None: every real voxel was encoded). When masked, the rows of
            ``feats`` are the decoder rows ``masking.visible_index``.
    """

    feats: torch.Tensor
    coords_bzyx: torch.Tensor
    voxels: LidarVoxels
    masking: VoxelMasking | None = None

    @property
    def batch_size(self) -> int:
        return self.voxels.batch_size


class LidarEncoder(nn.Module):
    """``voxelize -> vfe -> [mask] -> encoder``; parameters ``vfe.*`` and ``encoder.*`` (the SST encoder)."""

    def __init__(self, cfg: LidarConfig):
        super().__init__()
        self.cfg = cfg
        self.grid = cfg.grid
        self.vfe = DynamicVFE(self.grid, cfg.point_features, cfg.vfe_channels, cfg.bn_eps, cfg.bn_momentum)
        self.encoder = SSTEncoder(cfg)

    def voxelize(self, points: torch.Tensor, batch_idx: torch.Tensor, batch_size: int) -> LidarVoxels:
        """``points (P, point_features)`` fp32, ``batch_idx (P,)`` int64 -> :class:`LidarVoxels`."""
        n_before = points.shape[0]
        if self.cfg.crop_to_range:
            points, batch_idx = crop_to_grid(points, batch_idx, self.grid)
        if points.shape[0] == 0:
            raise ValueError(f"LidarEncoder: no points inside the grid range {self.grid.point_cloud_range}")
        vox = voxelize(points, batch_idx, self.grid)
        return LidarVoxels(points, batch_idx, vox, batch_size, n_before - points.shape[0])

    def random_mask(self, voxels: LidarVoxels, generator: torch.Generator | None = None) -> VoxelMasking:
        """Mask ``mask_ratio`` of the real voxels and add ``fake_ratio`` fake voxels from empty cells."""
        cfg = self.cfg
        return build_masking(voxels.coords_bzyx, self.grid, voxels.batch_size, cfg.mask_ratio, cfg.fake_ratio,
                             cfg.mask_mode, generator)

    def forward(self, voxels: LidarVoxels, masking: VoxelMasking | None = None,
                generator: torch.Generator | None = None) -> LidarTokens:
        """VFE over every point, then the SST encoder over the visible voxels (all of them without ``masking``).

        With ``cfg.max_window_tokens`` set (fine-tuning), an unmasked set keeps at most that many voxels per
        window (the training or the eval limit by ``self.training``; ``generator`` draws the subset)."""
        voxel_feats, _ = self.vfe(voxels.points, voxels.voxelization)
        if masking is None:
            coords = voxels.coords_bzyx
            limit = self.cfg.max_window_tokens[0 if self.training else 1]
            if limit > 0:
                kept = cap_window_tokens(coords, self.cfg, limit, generator)
                voxel_feats, coords = voxel_feats.index_select(0, kept), coords[kept]
        else:
            vis = masking.visible_index
            voxel_feats, coords = voxel_feats.index_select(0, vis), masking.coords_bzyx[vis]
        return LidarTokens(self.encoder(voxel_feats, coords), coords, voxels, masking)

    def encode(self, points: torch.Tensor, batch_idx: torch.Tensor, batch_size: int) -> LidarTokens:
        """Fine-tuning entry point: every voxel encoded, no masking."""
        return self(self.voxelize(points, batch_idx, batch_size))
