"""DepthLSSTransform (official-downstream §5.4 a, b): LSS whose depth net also sees the sparse LiDAR depth image.

1. ``sparse_depth_image`` of the (augmented) points with the folded ``lidar2img`` -> ``(B, N, 1, H, W)``;
2. ``dtransform``: Conv2d(1 -> 8, k1) BN ReLU -> Conv2d(8 -> 32, k5, s4, p2) BN ReLU -> Conv2d(32 -> 64, k5, s2, p2)
   BN ReLU: stride 8, the image feature grid (all with conv bias);
3. ``depthnet`` on ``cat([depth64, image])`` (depth first): Conv2d(320 -> 256, k3, p1) BN ReLU -> Conv2d(256 -> 256,
   k3, p1) BN ReLU -> Conv2d(256 -> D + C, k1);
4. softmax over the ``D`` bins, lift-splat into the grid (:class:`~unim2ae.downstream.camera.lss.LiftSplat`).

Parameter names follow the official module (``dtransform.0`` ... ``dtransform.7``, ``depthnet.0`` ... ``depthnet.6``).
Axis names as in :mod:`unim2ae.downstream.camera.lss`; ``P`` points, ``H, W`` network image size.
"""

from __future__ import annotations

import torch
from torch import nn

from unim2ae.downstream.camera.config import LSSConfig
from unim2ae.downstream.camera.depth_image import sparse_depth_image
from unim2ae.downstream.camera.lss import LiftSplat, split_depth_context

DEPTH_STRIDES = (1, 4, 2)  # the dtransform's strides: 1 * 4 * 2 = the image feature stride 8
DEPTH_KERNELS = (1, 5, 5)


class DepthLSSTransform(LiftSplat):
    """``forward(features (B, N, C_in, fH, fW), xyz (P, 3), batch_idx (P,), lidar2img (B, N, 4, 4)) -> BEV``."""

    def __init__(self, cfg: LSSConfig):
        super().__init__(cfg)
        (H, W), (fh, fw) = cfg.image_size, cfg.feature_size
        stride = DEPTH_STRIDES[0] * DEPTH_STRIDES[1] * DEPTH_STRIDES[2]
        if (-(-H // stride), -(-W // stride)) != (fh, fw):
            raise ValueError(f"DepthLSSTransform: the depth stack has stride {stride}, so image {cfg.image_size} "
                             f"gives {(-(-H // stride), -(-W // stride))} cells, not feature_size {cfg.feature_size}")
        layers: list[nn.Module] = []
        c_in = 1
        for c, k, s in zip(cfg.dtransform_channels, DEPTH_KERNELS, DEPTH_STRIDES):
            layers += [nn.Conv2d(c_in, c, k, stride=s, padding=k // 2),
                       nn.BatchNorm2d(c, momentum=cfg.bn_momentum), nn.ReLU(inplace=True)]
            c_in = c
        self.dtransform = nn.Sequential(*layers)
        C = cfg.in_channels
        self.depthnet = nn.Sequential(
            nn.Conv2d(C + c_in, C, 3, padding=1), nn.BatchNorm2d(C, momentum=cfg.bn_momentum), nn.ReLU(inplace=True),
            nn.Conv2d(C, C, 3, padding=1), nn.BatchNorm2d(C, momentum=cfg.bn_momentum), nn.ReLU(inplace=True),
            nn.Conv2d(C, cfg.num_depth_bins + cfg.out_channels, 1),
        )

    def depth_and_context(
        self, features: torch.Tensor, depth_image: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``features (B, N, C_in, fH, fW)``, ``depth_image (B, N, 1, H, W)`` -> depth ``(B, N, D, fH, fW)``,
        context ``(B, N, fH, fW, C)``."""
        B = features.shape[0]
        d = self.dtransform(depth_image.flatten(0, 1).to(features.dtype))
        x = self.depthnet(torch.cat([d, features.flatten(0, 1)], dim=1))
        return split_depth_context(x, B, self.cfg.num_depth_bins, self.cfg.out_channels)

    def forward(
        self, features: torch.Tensor, xyz: torch.Tensor, batch_idx: torch.Tensor, lidar2img: torch.Tensor
    ) -> torch.Tensor:
        self._check_features(features, lidar2img)
        depth_image = sparse_depth_image(xyz, batch_idx, lidar2img, self.cfg.image_size)
        depth, context = self.depth_and_context(features, depth_image)
        return self.splat(depth, context, lidar2img)
