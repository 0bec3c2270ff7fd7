"""GeneralizedLSSFPN (official-downstream §5.3): Swin stages at strides 8/16/32 -> one 256-channel map at stride 8.

Top-down, two levels: ``l1 = fpn1(lat1(cat[s16, up(s32)]))``, ``l0 = fpn0(lat0(cat[s8, up(l1)]))``; ``lat`` are
1x1 and ``fpn`` 3x3 conv-BN-ReLU blocks without conv bias; upsampling is bilinear with ``align_corners=False``.
Only the stride-8 output ``l0`` is used downstream, so only it is returned.

Axis names: ``N`` images (``B * Ncam``), ``C`` channels, ``h, w`` feature rows / columns.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import nn


def conv_bn_relu(in_channels: int, out_channels: int, kernel: int) -> nn.Sequential:
    """``Conv2d(k, padding k // 2, no bias) -> BatchNorm2d -> ReLU`` (mmcv ``ConvModule`` with BN2d + ReLU)."""
    return nn.Sequential(
        nn.Conv2d(in_channels, out_channels, kernel, padding=kernel // 2, bias=False),
        nn.BatchNorm2d(out_channels),
        nn.ReLU(inplace=True),
    )


class GeneralizedLSSFPN(nn.Module):
    """``forward(features) -> (N, out_channels, h0, w0)``.

    Args:
        in_channels: channels of the inputs, finest first (Swin-T stages 2-4: ``(192, 384, 768)``).
        out_channels: the output width (256).
    Lateral ``i`` sees ``in_channels[i] + (in_channels[i+1] if i is the last-but-one level else out_channels)``
    channels: ``1152 -> 256`` and ``448 -> 256`` for Swin-T.
    """

    def __init__(self, in_channels: Sequence[int] = (192, 384, 768), out_channels: int = 256):
        super().__init__()
        self.in_channels = tuple(int(c) for c in in_channels)
        if len(self.in_channels) < 2:
            raise ValueError(f"GeneralizedLSSFPN needs at least two input levels, got in_channels {in_channels}")
        n = len(self.in_channels)
        self.lateral = nn.ModuleList()
        self.fpn = nn.ModuleList()
        for i in range(n - 1):
            above = self.in_channels[i + 1] if i == n - 2 else out_channels
            self.lateral.append(conv_bn_relu(self.in_channels[i] + above, out_channels, 1))
            self.fpn.append(conv_bn_relu(out_channels, out_channels, 3))

    def forward(self, features: Sequence[torch.Tensor]) -> torch.Tensor:
        """features: one ``(N, in_channels[i], h_i, w_i)`` map per level, finest first -> ``(N, C_out, h_0, w_0)``."""
        if len(features) != len(self.in_channels):
            raise ValueError(f"GeneralizedLSSFPN: expected {len(self.in_channels)} feature maps, got {len(features)}")
        for i, (f, c) in enumerate(zip(features, self.in_channels)):
            if f.dim() != 4 or f.shape[1] != c:
                raise ValueError(f"GeneralizedLSSFPN: level {i} must be (N, {c}, h, w), got {tuple(f.shape)}")
        x = features[-1]
        for i in range(len(features) - 2, -1, -1):
            up = F.interpolate(x, size=features[i].shape[-2:], mode="bilinear", align_corners=False)
            x = self.fpn[i](self.lateral[i](torch.cat([features[i], up], dim=1)))
        return x
