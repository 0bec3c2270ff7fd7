"""Camera + LiDAR fusers of the fusion detectors (official-downstream §5.5, §6).

- :class:`ConvFuser` (BEVFusion-SST): ``cat([camera, lidar])`` along channels -> 3x3 conv (no bias) -> BN -> ReLU.
- UniM²AE w/MMIM: both modality volumes ``[B, C, X, Y, Z]`` (Z = 2) -> :class:`VolumeDeblock` (Conv3d stride 2 +
  GroupNorm + ReLU to the MMIM width) -> the project's :class:`~unim2ae.models.fusion.mmim.MMIM` (two levels, LiDAR
  then camera; a module of the detector named ``mmim`` as in pre-training, so the export loads by name) ->
  :class:`DeblockFusion` (``cat([lidar, camera])`` with z folded into channels, 1x1 conv, 2x transposed conv back to
  the input resolution, 1x1 conv) -> ``[B, C_out, X, Y]``.

Axis names: ``B`` batch, ``C`` channels, ``X, Y, Z`` x-major BEV / volume axes.
"""

from __future__ import annotations

import torch
from torch import nn

from unim2ae.ops.volume_conv import VolumeConv3d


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


class VolumeDeblock(nn.Sequential):
    """Conv3d(k3, s2, p1, no bias) -> GroupNorm -> ReLU: ``[B, cin, X, Y, Z]`` -> ``[B, cout, X/2, Y/2, ceil(Z/2)]``
    (official ``deblock_lidar`` / ``deblock_camera``, PyTorch default init)."""

    def __init__(self, cin: int, cout: int, groups: int):
        super().__init__(VolumeConv3d(cin, cout, 3, stride=2, padding=1, bias=False), nn.GroupNorm(groups, cout),
                         nn.ReLU(inplace=True))


def _conv_bn_relu(conv: nn.Module, channels: int, eps: float, momentum: float) -> list[nn.Module]:
    return [conv, nn.BatchNorm2d(channels, eps=eps, momentum=momentum), nn.ReLU(inplace=True)]


class DeblockFusion(nn.Module):
    """``forward(lidar, camera)`` fused volumes ``[B, C, X', Y', Z']`` -> ``cat`` along channels, z folded into the
    channels (channel = ``z * 2C + c``) -> 1x1 conv -> 2x transposed conv -> 1x1 conv, each BN + ReLU ->
    ``[B, out, 2X', 2Y']`` (official ``deblock_fusion``)."""

    def __init__(self, volume_dim: int, volume_z: int, out_channels: int, bn_eps: float = 1e-3,
                 bn_momentum: float = 0.01):
        super().__init__()
        C = volume_dim
        self.volume_z = volume_z
        self.layers = nn.Sequential(
            *_conv_bn_relu(nn.Conv2d(2 * C * volume_z, C, 1, bias=False), C, bn_eps, bn_momentum),
            *_conv_bn_relu(nn.ConvTranspose2d(C, C, 2, stride=2, bias=False), C, bn_eps, bn_momentum),
            *_conv_bn_relu(nn.Conv2d(C, out_channels, 1, bias=False), out_channels, bn_eps, bn_momentum),
        )

    def forward(self, lidar: torch.Tensor, camera: torch.Tensor) -> torch.Tensor:
        if lidar.shape != camera.shape or lidar.dim() != 5 or lidar.shape[-1] != self.volume_z:
            raise ValueError(f"DeblockFusion: LiDAR {tuple(lidar.shape)} and camera {tuple(camera.shape)} volumes "
                             f"must be [B, C, X, Y, {self.volume_z}] of one shape")
        x = torch.cat([lidar, camera], dim=1)
        return self.layers(torch.cat(x.unbind(-1), dim=1))
