"""The LiDAR branch on its own: points -> voxels -> DynamicVFE -> mask -> SST encoder -> SST decoder
-> heads -> losses. In the full model (``models/unim2ae.py``) fusion sits between
:meth:`LidarBranch.encode_decode` and heads of the fused volume's width.

Axis names: ``P`` points, ``V`` real voxels, ``F`` fake voxels, ``N = V + F`` decoder voxels,
``V_u`` visible voxels, ``C`` channels, ``B`` batch.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from unim2ae.models.lidar.config import LidarConfig
from unim2ae.models.lidar.heads import LidarHeads, LidarPredictions
from unim2ae.models.lidar.losses import lidar_losses
from unim2ae.models.lidar.masking import VoxelMasking, build_masking
from unim2ae.models.lidar.sst import SSTDecoder, SSTEncoder
from unim2ae.models.lidar.targets import VoxelTargets, voxel_targets
from unim2ae.models.lidar.vfe import DynamicVFE
from unim2ae.ops.scatter import scatter_to_volume
from unim2ae.ops.voxelize import Voxelization, crop_to_grid, voxelize


@dataclass(frozen=True)
class LidarDecoderOutput:
    """What fusion and the heads consume (decoder order: real voxels, then fakes).

    Attributes:
        feats: ``(N, C)`` SST decoder tokens.
        coords_bzyx: ``(N, 4)`` int64 decoder voxels.
        visible / masked / fake: ``(N,)`` bool partition.
        targets: ground truth aligned with the ``N`` voxels (fakes: count 0, all padding).
        encoder_tokens: ``(V_u, C)`` SST encoder output at the visible voxels (rows ``visible``).
        voxelization: the real voxels and the point -> voxel map.
        batch_size: ``B``; num_points_cropped: points dropped by ``crop_to_range``.
    """

    feats: torch.Tensor
    coords_bzyx: torch.Tensor
    visible: torch.Tensor
    masked: torch.Tensor
    fake: torch.Tensor
    targets: VoxelTargets
    encoder_tokens: torch.Tensor
    voxelization: Voxelization
    batch_size: int
    num_points_cropped: int = 0

    def volume(self, grid_xyz: tuple[int, int, int]) -> torch.Tensor:
        """Decoder tokens in a dense ``[B, C, X, Y, Z]`` volume (zeros where there is no voxel)."""
        return scatter_to_volume(self.feats, self.coords_bzyx, grid_xyz, self.batch_size)


@dataclass(frozen=True)
class LidarBranchOutput:
    decoder: LidarDecoderOutput
    predictions: LidarPredictions
    losses: dict[str, torch.Tensor]


class LidarBranch(nn.Module):
    def __init__(self, cfg: LidarConfig):
        super().__init__()
        self.cfg = cfg
        self.grid = cfg.grid
        self.vfe = DynamicVFE(self.grid, cfg.point_features, cfg.vfe_channels, cfg.bn_eps, cfg.bn_momentum)
        self.encoder = SSTEncoder(cfg)
        self.decoder = SSTDecoder(cfg)
        self.heads = LidarHeads(cfg.d_model, cfg.num_chamfer_points, cfg.occupancy_prior)

    def encode_decode(
        self,
        points: torch.Tensor,
        batch_idx: torch.Tensor,
        batch_size: int | None = None,
        generator: torch.Generator | None = None,
    ) -> LidarDecoderOutput:
        """``points (P, point_features)`` fp32, ``batch_idx (P,)`` int64 -> decoder tokens and targets.

        ``generator`` seeds the mask, the fake voxels and the ground-truth subsets.
        """
        cfg = self.cfg
        if batch_size is None:
            batch_size = int(batch_idx.max()) + 1 if batch_idx.numel() else 1
        n_before = points.shape[0]
        if cfg.crop_to_range:
            points, batch_idx = crop_to_grid(points, batch_idx, self.grid)
        if points.shape[0] == 0:
            raise ValueError(f"LidarBranch: no points inside the grid range {self.grid.point_cloud_range}")
        vox = voxelize(points, batch_idx, self.grid)
        voxel_feats, _ = self.vfe(points, vox)
        real_targets = voxel_targets(points[:, :3], vox, self.grid, cfg.max_points_per_voxel, generator)
        masking: VoxelMasking = build_masking(
            vox.voxel_coords_bzyx, self.grid, batch_size, cfg.mask_ratio, cfg.fake_ratio, cfg.mask_mode, generator
        )
        vis = masking.visible_index
        encoder_tokens = self.encoder(voxel_feats.index_select(0, vis), masking.coords_bzyx[vis])
        feats = self.decoder(encoder_tokens, masking)
        targets = VoxelTargets.cat(
            [real_targets, VoxelTargets.empty(masking.num_fake, cfg.max_points_per_voxel, points.device)]
        )
        return LidarDecoderOutput(
            feats=feats,
            coords_bzyx=masking.coords_bzyx,
            visible=masking.visible,
            masked=masking.masked,
            fake=masking.fake,
            targets=targets,
            encoder_tokens=encoder_tokens,
            voxelization=vox,
            batch_size=batch_size,
            num_points_cropped=n_before - points.shape[0],
        )

    def forward(
        self,
        points: torch.Tensor,
        batch_idx: torch.Tensor,
        batch_size: int | None = None,
        generator: torch.Generator | None = None,
    ) -> LidarBranchOutput:
        dec = self.encode_decode(points, batch_idx, batch_size, generator)
        pred = self.heads(dec.feats)
        return LidarBranchOutput(dec, pred, lidar_losses(pred, dec.targets, dec.fake, dec.masked))
