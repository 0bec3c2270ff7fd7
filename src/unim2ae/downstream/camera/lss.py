"""LSSTransform (official-downstream §7.1): image features -> depth distribution x context -> BEV, no LiDAR input.

``depthnet = Conv2d(in, D + C, 1)`` on the image features; ``depth = softmax`` over the first ``D`` channels,
context = the next ``C``; every pixel's context, weighted by each depth bin's probability, is summed into the grid
cell of that frustum point (:func:`~unim2ae.downstream.camera.bev_pool.lift_splat`; the ``[B, N, D, fH, fW, C]``
product is never materialised whole). Then the optional ``downsample 2`` stack.

:class:`LiftSplat` holds what LSS and DepthLSS share (frustum, geometry, pooling, downsample). Parameter names
follow the official module (``depthnet.*``, ``downsample.*``); the official frustum is a frozen ``nn.Parameter``
in the state dict, here it is rebuilt from the config on each call (fp32 even after ``module.half()``, and
~1 M floats: cheap).

Axis names: ``B`` batch, ``N`` cameras, ``D`` depth bins, ``C`` channels, ``fH, fW`` feature rows / columns,
``X, Y, Z`` grid cells (x-major).
"""

from __future__ import annotations

import torch
from torch import nn

from unim2ae.downstream.camera.bev_pool import frustum_cells, lift_splat
from unim2ae.downstream.camera.config import LSSConfig
from unim2ae.downstream.camera.frustum import frustum, frustum_to_lidar
from unim2ae.ops.volume_conv import VolumeConv3d


def downsample_stack(channels: int, factor: int, dims: int, bn_momentum: float = 0.1) -> nn.Module:
    """``factor`` 1: identity. 2: 3x3 conv-BN-ReLU, the same with stride 2, and again (no conv bias); Conv3d /
    BatchNorm3d when ``dims == 3`` (the volume variant of the MMIM segmentation model)."""
    if factor == 1:
        return nn.Identity()
    conv, bn = (nn.Conv2d, nn.BatchNorm2d) if dims == 2 else (VolumeConv3d, nn.BatchNorm3d)
    layers: list[nn.Module] = []
    for stride in (1, factor, 1):
        layers += [conv(channels, channels, 3, stride=stride, padding=1, bias=False),
                   bn(channels, momentum=bn_momentum), nn.ReLU(inplace=True)]
    return nn.Sequential(*layers)


def split_depth_context(x: torch.Tensor, batch_size: int, num_depth: int, num_context: int):
    """Depth-net output ``(B * N, D + C, fH, fW)`` -> depth probabilities ``(B, N, D, fH, fW)`` (softmax over D) and
    context ``(B, N, fH, fW, C)``."""
    BN, _, fh, fw = x.shape
    x = x.view(batch_size, BN // batch_size, num_depth + num_context, fh, fw)
    depth = x[:, :, :num_depth].softmax(dim=2)
    context = x[:, :, num_depth:].permute(0, 1, 3, 4, 2)
    return depth, context


class LiftSplat(nn.Module):
    """The shared part: ``splat(depth, context, lidar2img) -> BEV`` and the output ``downsample``."""

    def __init__(self, cfg: LSSConfig):
        super().__init__()
        self.cfg = cfg
        self.grid = cfg.grid
        self.downsample = downsample_stack(cfg.bev_channels, cfg.downsample, 3 if cfg.keep_z else 2, cfg.bn_momentum)

    def _check_features(self, features: torch.Tensor, lidar2img: torch.Tensor) -> None:
        fh, fw = self.cfg.feature_size
        if features.dim() != 5 or features.shape[2:] != (self.cfg.in_channels, fh, fw):
            raise ValueError(f"{type(self).__name__}: features must be (B, N, {self.cfg.in_channels}, {fh}, {fw}), "
                             f"got {tuple(features.shape)}")
        if lidar2img.shape != (*features.shape[:2], 4, 4):
            raise ValueError(f"{type(self).__name__}: lidar2img must be (B, N, 4, 4) = {(*features.shape[:2], 4, 4)}, "
                             f"got {tuple(lidar2img.shape)}")

    def cells(self, lidar2img: torch.Tensor) -> torch.Tensor:
        """``lidar2img (B, N, 4, 4)`` -> ``(B, N, D, fH, fW)`` int64 grid cell of every frustum point (-1: dropped)."""
        with torch.no_grad():
            uvd = frustum(self.cfg.image_size, self.cfg.feature_size, self.cfg.dbound, device=lidar2img.device)
            return frustum_cells(frustum_to_lidar(uvd, lidar2img), self.grid)

    def splat(self, depth: torch.Tensor, context: torch.Tensor, lidar2img: torch.Tensor) -> torch.Tensor:
        """``depth (B, N, D, fH, fW)``, ``context (B, N, fH, fW, C)`` -> ``[B, Z * C, X, Y]`` or ``[B, C, X, Y, Z]``
        (``keep_z``) fp32, then ``downsample`` (X, Y halved when 2; Z too for the Conv3d stack)."""
        pooled = lift_splat(depth, context, self.cells(lidar2img), self.grid, self.cfg.keep_z, self.cfg.depth_chunk)
        return self.downsample(pooled)


class LSSTransform(LiftSplat):
    """``forward(features (B, N, C_in, fH, fW), lidar2img (B, N, 4, 4)) -> BEV`` (see :meth:`LiftSplat.splat`)."""

    def __init__(self, cfg: LSSConfig):
        super().__init__(cfg)
        self.depthnet = nn.Conv2d(cfg.in_channels, cfg.num_depth_bins + cfg.out_channels, 1)

    def depth_and_context(self, features: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(B, N, C_in, fH, fW)`` -> depth ``(B, N, D, fH, fW)`` (sums to 1 over D), context ``(B, N, fH, fW, C)``."""
        B = features.shape[0]
        x = self.depthnet(features.flatten(0, 1))
        return split_depth_context(x, B, self.cfg.num_depth_bins, self.cfg.out_channels)

    def forward(self, features: torch.Tensor, lidar2img: torch.Tensor) -> torch.Tensor:
        self._check_features(features, lidar2img)
        depth, context = self.depth_and_context(features)
        return self.splat(depth, context, lidar2img)
