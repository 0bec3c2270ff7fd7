"""The BEV decoder of the camera-only segmentation model (official-downstream §7.1, ``camera-bev256d2.yaml``).

- :class:`GeneralizedResNet`: stages of ResNet basic blocks on the BEV map (official ``(80; [2, 160, s2],
  [2, 320, s2], [2, 640, s1])``); each stage's first block has the stage stride and a 1x1 conv + BN shortcut when the
  stride or the width changes; block = 3x3 conv (no bias) BN ReLU 3x3 conv BN, + shortcut, ReLU. Returns every
  stage's output.
- :class:`LSSFPN`: the coarse map ``x[in_indices[0]]`` upsampled (bilinear, ``align_corners=True``) to the size of
  ``x[in_indices[1]]``, ``cat`` (coarse first) -> 1x1 conv BN ReLU -> 3x3 conv BN ReLU -> x ``scale_factor``
  upsampling (bilinear, ``align_corners=True``) -> 3x3 conv BN ReLU (convs without bias).

BatchNorms keep PyTorch's defaults (mmcv's BN2d); parameter names follow the official modules (``conv1``, ``bn1``,
``downsample.0``, ``fuse.*``, ``upsample.*``). PyTorch default initialisation (the official wrapper never applies
an ``init_cfg`` outside the camera backbone).

Axis names: ``B`` batch, ``C`` channels, ``X, Y`` x-major BEV cells.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn


class BasicBlock(nn.Module):
    """``[B, cin, X, Y]`` -> ``[B, cout, X / s, Y / s]``: conv3x3(s) BN ReLU conv3x3 BN (+ shortcut) ReLU."""

    def __init__(self, cin: int, cout: int, stride: int = 1):
        super().__init__()
        self.conv1 = nn.Conv2d(cin, cout, 3, stride=stride, padding=1, bias=False)
        self.bn1 = nn.BatchNorm2d(cout)
        self.conv2 = nn.Conv2d(cout, cout, 3, padding=1, bias=False)
        self.bn2 = nn.BatchNorm2d(cout)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = None
        if stride != 1 or cin != cout:
            self.downsample = nn.Sequential(nn.Conv2d(cin, cout, 1, stride=stride, bias=False), nn.BatchNorm2d(cout))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        return self.relu(self.bn2(self.conv2(out)) + identity)


class GeneralizedResNet(nn.ModuleList):
    """``forward([B, in, X, Y]) -> [stage outputs]``; ``blocks``: one ``(num_blocks, channels, stride)`` per stage."""

    def __init__(self, in_channels: int, blocks: tuple[tuple[int, int, int], ...]):
        super().__init__()
        if not blocks or any(n < 1 or c < 1 or s < 1 for n, c, s in blocks):
            raise ValueError(f"GeneralizedResNet: blocks must be non-empty (num >= 1, channels >= 1, stride >= 1), "
                             f"got {blocks}")
        cin = in_channels
        for n, c, s in blocks:
            self.append(nn.Sequential(BasicBlock(cin, c, s), *[BasicBlock(c, c) for _ in range(n - 1)]))
            cin = c

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        outs = []
        for stage in self:
            x = stage(x)
            outs.append(x)
        return outs


def _conv_bn_relu(cin: int, cout: int, k: int) -> list[nn.Module]:
    return [nn.Conv2d(cin, cout, k, padding=k // 2, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True)]


class LSSFPN(nn.Module):
    """``forward([stage maps]) -> [B, out, X_f * scale, Y_f * scale]`` with ``X_f, Y_f`` the size of
    ``x[in_indices[1]]``; ``in_channels`` are the widths of ``x[in_indices[0]]``, ``x[in_indices[1]]``."""

    def __init__(self, in_indices: tuple[int, int], in_channels: tuple[int, int], out_channels: int,
                 scale_factor: int = 1):
        super().__init__()
        if len(in_indices) != 2 or len(in_channels) != 2 or scale_factor < 1:
            raise ValueError(f"LSSFPN: two in_indices and in_channels and scale_factor >= 1 expected, got "
                             f"{in_indices}, {in_channels}, {scale_factor}")
        self.in_indices = tuple(in_indices)
        self.in_channels = tuple(in_channels)
        self.scale_factor = int(scale_factor)
        self.fuse = nn.Sequential(*_conv_bn_relu(sum(in_channels), out_channels, 1),
                                  *_conv_bn_relu(out_channels, out_channels, 3))
        self.upsample = None
        if scale_factor > 1:
            self.upsample = nn.Sequential(nn.Upsample(scale_factor=scale_factor, mode="bilinear", align_corners=True),
                                          *_conv_bn_relu(out_channels, out_channels, 3))

    def forward(self, feats: list[torch.Tensor]) -> torch.Tensor:
        coarse, fine = feats[self.in_indices[0]], feats[self.in_indices[1]]
        if (coarse.shape[1], fine.shape[1]) != self.in_channels:
            raise ValueError(f"LSSFPN: inputs have {coarse.shape[1]}, {fine.shape[1]} channels, expected "
                             f"{self.in_channels}")
        up = F.interpolate(coarse, size=fine.shape[-2:], mode="bilinear", align_corners=True)
        x = self.fuse(torch.cat([up, fine], dim=1))
        return x if self.upsample is None else self.upsample(x)


@dataclass(frozen=True)
class ResNetDecoderConfig:
    """GeneralizedResNet + LSSFPN; defaults = ``camera-bev256d2.yaml`` (80 -> ``[B, 256, X, Y]`` at the input
    resolution)."""

    in_channels: int = 80
    blocks: tuple[tuple[int, int, int], ...] = ((2, 160, 2), (2, 320, 2), (2, 640, 1))
    in_indices: tuple[int, int] = (-1, 0)
    out_channels: int = 256
    scale_factor: int = 2

    def __post_init__(self) -> None:
        n = len(self.blocks)
        if any(not -n <= i < n for i in self.in_indices):
            raise ValueError(f"ResNetDecoderConfig: in_indices {self.in_indices} out of range for {n} stages")
        if abs(self.out_stride - round(self.out_stride)) > 1e-9 or self.out_stride < 1:
            raise ValueError(f"ResNetDecoderConfig: output stride {self.out_stride} must be a whole number >= 1")

    def stage_stride(self, i: int) -> int:
        """Input cells per cell of stage ``i`` (official: 2, 4, 4)."""
        i = i % len(self.blocks)
        return math.prod(s for _, _, s in self.blocks[: i + 1])

    @property
    def out_stride(self) -> float:
        """Input cells per output cell (official 1: the 128 x 128 map of 0.8 m in, 128 x 128 out)."""
        return self.stage_stride(self.in_indices[1]) / self.scale_factor

    @property
    def neck_in_channels(self) -> tuple[int, int]:
        return tuple(self.blocks[i][1] for i in self.in_indices)  # type: ignore[return-value]

    @classmethod
    def paper(cls) -> ResNetDecoderConfig:
        return cls()

    @classmethod
    def tiny(cls) -> ResNetDecoderConfig:
        """One block per stage, 8 -> 16/32/64 -> 32 channels, the official strides."""
        return cls(in_channels=8, blocks=((1, 16, 2), (1, 32, 2), (1, 64, 1)), out_channels=32)


class ResNetDecoder(nn.Module):
    """``[B, in_channels, X, Y]`` -> ``[B, out_channels, X / out_stride, Y / out_stride]``."""

    def __init__(self, cfg: ResNetDecoderConfig):
        super().__init__()
        self.cfg = cfg
        self.backbone = GeneralizedResNet(cfg.in_channels, cfg.blocks)
        self.neck = LSSFPN(cfg.in_indices, cfg.neck_in_channels, cfg.out_channels, cfg.scale_factor)

    def forward(self, bev: torch.Tensor) -> torch.Tensor:
        if bev.dim() != 4 or bev.shape[1] != self.cfg.in_channels:
            raise ValueError(f"ResNetDecoder: expected [B, {self.cfg.in_channels}, X, Y], got {tuple(bev.shape)}")
        f = self.cfg.stage_stride(len(self.cfg.blocks) - 1)
        if bev.shape[2] % f or bev.shape[3] % f:
            raise ValueError(f"ResNetDecoder: X, Y {tuple(bev.shape[2:])} must be multiples of {f}")
        # the LSS output is channels-last; torch 2.13 CPU corrupts memory in the backward of a strided 1x1 conv on
        # some narrow channels-last inputs (8 -> 16 channels, the tiny shortcut), so the decoder runs contiguous
        return self.neck(self.backbone(bev.contiguous()))
