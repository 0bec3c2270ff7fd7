"""Camera + LiDAR fusers of the fusion detectors (official-downstream §5.5, §6).

- :class:`ConvFuser` (BEVFusion-SST): ``cat([camera, lidar])`` along channels -> 3x3 conv (no bias) -> BN -> ReLU.
- :class:`MMIMFuser` (UniM²AE w/MMIM): both modality volumes ``[B, C, X, Y, Z]`` (Z = 2) -> Conv3d stride 2 +
  GroupNorm + ReLU to the MMIM width -> the project's :class:`~unim2ae.models.fusion.mmim.MMIM` (two levels, LiDAR
  then camera; its weights are the pre-trained ones) -> ``cat([lidar, camera])`` with z folded into channels ->
  ``deblock_fusion`` (1x1 conv, 2x transposed conv back to the input resolution, 1x1 conv) -> ``[B, C_out, X, Y]``.

Axis names: ``B`` batch, ``C`` channels, ``X, Y, Z`` x-major BEV / volume axes.
"""

from __future__ import annotations

import torch
from torch import nn

from unim2ae.models.fusion.config import FusionConfig
from unim2ae.models.fusion.mmim import MMIM


class ConvFuser(nn.Module):
    """``forward(camera [B, C_cam, X, Y], lidar [B, C_lidar, X, Y]) -> [B, out, X, Y]`` (BN default eps/momentum)."""

    def __init__(self, camera_channels: int, lidar_channels: int, out_channels: int):
        super().__init__()
        self.fuse = nn.Sequential(
            nn.Conv2d(camera_channels + lidar_channels, out_channels, 3, padding=1, bias=False),
            nn.BatchNorm2d(out_channels),
            nn.ReLU(inplace=True),
        )

    def forward(self, camera: torch.Tensor, lidar: torch.Tensor) -> torch.Tensor:
        if camera.shape[2:] != lidar.shape[2:]:
            raise ValueError(f"ConvFuser: camera BEV {tuple(camera.shape)} and LiDAR BEV {tuple(lidar.shape)} differ "
                             "in X, Y")
        return self.fuse(torch.cat([camera, lidar], dim=1))


def _volume_deblock(cin: int, cout: int, groups: int) -> nn.Sequential:
    """Conv3d(k3, s2, p1, no bias) -> GroupNorm -> ReLU: ``[B, cin, X, Y, Z]`` -> ``[B, cout, X/2, Y/2, Z/2]``."""
    return nn.Sequential(nn.Conv3d(cin, cout, 3, stride=2, padding=1, bias=False), nn.GroupNorm(groups, cout),
                         nn.ReLU(inplace=True))


def _conv_bn_relu(conv: nn.Module, channels: int, eps: float, momentum: float) -> list[nn.Module]:
    return [conv, nn.BatchNorm2d(channels, eps=eps, momentum=momentum), nn.ReLU(inplace=True)]


class MMIMFuser(nn.Module):
    """``forward(lidar [B, C_lidar, X, Y, Z], camera [B, C_cam, X, Y, Z]) -> [B, out_channels, X, Y]``.

    ``mmim`` holds the pre-training MMIM (``fusion.volume_dim`` wide, 2 levels); its level embedding is loaded from
    the export too (the official export drops it and starts it at N(0, 1): docs/fidelity.md)."""

    def __init__(self, fusion: FusionConfig, lidar_channels: int, camera_channels: int, out_channels: int,
                 volume_z: int, bn_eps: float = 1e-3, bn_momentum: float = 0.01):
        super().__init__()
        if not fusion.mmim or fusion.mmim_mode != "levels":
            raise ValueError("MMIMFuser: needs fusion.mmim=True in the official 'levels' mode")
        C = fusion.volume_dim
        self.volume_z = volume_z
        self.deblock_lidar = _volume_deblock(lidar_channels, C, fusion.norm_groups)
        self.deblock_camera = _volume_deblock(camera_channels, C, fusion.norm_groups)
        self.mmim = MMIM(fusion, 2)
        z_out = (volume_z + 1) // 2  # the stride-2 deblock halves Z too (2 -> 1)
        self.deblock_fusion = nn.Sequential(
            *_conv_bn_relu(nn.Conv2d(2 * C * z_out, C, 1, bias=False), C, bn_eps, bn_momentum),
            *_conv_bn_relu(nn.ConvTranspose2d(C, C, 2, stride=2, bias=False), C, bn_eps, bn_momentum),
            *_conv_bn_relu(nn.Conv2d(C, out_channels, 1, bias=False), out_channels, bn_eps, bn_momentum),
        )

    def forward(self, lidar: torch.Tensor, camera: torch.Tensor) -> torch.Tensor:
        if lidar.shape[2:] != camera.shape[2:] or lidar.dim() != 5 or lidar.shape[-1] != self.volume_z:
            raise ValueError(f"MMIMFuser: LiDAR {tuple(lidar.shape)} and camera {tuple(camera.shape)} volumes must be "
                             f"[B, C, X, Y, {self.volume_z}] of one shape")
        fused_l, fused_c = self.mmim([self.deblock_lidar(lidar), self.deblock_camera(camera)])
        x = torch.cat([fused_l, fused_c], dim=1)  # [B, 2C, X/2, Y/2, Z']
        x = torch.cat(x.unbind(-1), dim=1)  # z folded into channels: channel = z * 2C + c
        return self.deblock_fusion(x)
