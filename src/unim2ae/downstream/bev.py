"""The BEV decoder of the detectors (reference §3.5-§3.6): sparse tokens -> dense BEV -> SECOND -> SECONDFPN.

Axis names: ``V`` voxels (tokens), ``B`` batch, ``C`` channels, ``X, Y, Z`` grid axes. Every BEV tensor is
x-major ``[B, C, X, Y]`` (dim 2 = x, dim 3 = y; flat cell ``ix * Y + iy``), every volume ``[B, C, X, Y, Z]``.

Every conv and BN keeps the PyTorch default initialisation: the official Kaiming ``init_cfg`` of SECOND and
SECONDFPN is never applied (§3.6).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import nn

from unim2ae.ops.scatter import scatter_to_volume
from unim2ae.ops.volume_conv import VolumeConv3d


# ---- sparse tokens -> dense grid ---------------------------------------------------------------------
def tokens_to_volume(
    feats: torch.Tensor, coords_bzyx: torch.Tensor, grid_xyz: tuple[int, int, int], batch_size: int
) -> torch.Tensor:
    """Scatter voxel tokens into a zero volume (official ``recover_volume``).

    Args:
        feats: ``(V, C)``; coords_bzyx: ``(V, 4)`` int64 ``(b, z, y, x)``, unique cells.
        grid_xyz: ``(X, Y, Z)`` (``VoxelGrid.grid_size``); batch_size: ``B``.

    Returns:
        ``[B, C, X, Y, Z]``, zeros where there is no token.
    """
    if feats.dim() != 2 or coords_bzyx.shape != (feats.shape[0], 4):
        raise ValueError(
            f"tokens_to_volume: feats must be (V, C) and coords_bzyx (V, 4), got "
            f"{tuple(feats.shape)}, {tuple(coords_bzyx.shape)}"
        )
    return scatter_to_volume(feats, coords_bzyx, tuple(grid_xyz), batch_size)


def tokens_to_bev(
    feats: torch.Tensor, coords_bzyx: torch.Tensor, grid_xyz: tuple[int, int, int], batch_size: int
) -> torch.Tensor:
    """Scatter voxel tokens of a one-layer grid into an x-major BEV map (official ``recover_bev``).

    Args:
        feats: ``(V, C)``; coords_bzyx: ``(V, 4)`` int64 ``(b, z, y, x)`` with ``z == 0``.
        grid_xyz: ``(X, Y, 1)``; use :func:`tokens_to_volume` when ``Z > 1``.

    Returns:
        ``[B, C, X, Y]``, zeros where there is no token.
    """
    if len(grid_xyz) != 3 or grid_xyz[2] != 1:
        raise ValueError(
            f"tokens_to_bev: the grid must have one z layer, got grid_xyz {tuple(grid_xyz)} "
            "(tokens_to_volume gives [B, C, X, Y, Z])"
        )
    return tokens_to_volume(feats, coords_bzyx, grid_xyz, batch_size).squeeze(-1)


# ---- layers ------------------------------------------------------------------------------------------
def _conv_bn_relu(dims: int, cin: int, cout: int, bn_eps: float, bn_momentum: float, **conv_kw) -> nn.Sequential:
    conv = {2: nn.Conv2d, 3: VolumeConv3d}[dims]
    norm = {2: nn.BatchNorm2d, 3: nn.BatchNorm3d}[dims]
    return nn.Sequential(
        conv(cin, cout, bias=False, **conv_kw), norm(cout, eps=bn_eps, momentum=bn_momentum), nn.ReLU()
    )


_ATTACHED_DILATIONS = (1, 1, 2)  # official default conv_kwargs: (k3, d1, p1), (k3, d1, p1), (k3, d2, p2)


class AttachedConvs(nn.Module):
    """The convs after the SST scatter (§3.5): ``num`` x (3x3 conv, no bias -> BN -> ReLU), same width.

    ``dims=2`` works on ``[B, C, X, Y]``; ``dims=3`` (the MMIM variant) on ``[B, C, X, Y, Z]``, where the
    dilation applies to all three axes. Padding equals dilation, so the shape is unchanged.
    """

    def __init__(self, channels: int, num: int = 3, dims: int = 2, bn_eps: float = 1e-3, bn_momentum: float = 0.01):
        super().__init__()
        if dims not in (2, 3):
            raise ValueError(f"AttachedConvs: dims must be 2 or 3, got {dims}")
        if not 1 <= num <= len(_ATTACHED_DILATIONS):
            raise ValueError(f"AttachedConvs: num must be in [1, {len(_ATTACHED_DILATIONS)}], got {num}")
        self.dims = dims
        self.convs = nn.Sequential(
            *[
                _conv_bn_relu(dims, channels, channels, bn_eps, bn_momentum, kernel_size=3, padding=d, dilation=d)
                for d in _ATTACHED_DILATIONS[:num]
            ]
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``[B, C, X, Y]`` (dims 2) or ``[B, C, X, Y, Z]`` (dims 3) -> the same shape."""
        if x.dim() != self.dims + 2:
            raise ValueError(
                f"AttachedConvs(dims={self.dims}): expected a {self.dims + 2}-D input, got {tuple(x.shape)}"
            )
        return self.convs(x)


class SECOND(nn.Module):
    """Stages of strided 3x3 convs (§3.6). Stage i: conv(stride ``layer_strides[i]``) + ``layer_nums[i]`` convs,
    each conv (no bias) -> BN -> ReLU. ``[B, in, X, Y]`` -> list of ``[B, out_i, X / s_0..s_i, Y / s_0..s_i]``."""

    def __init__(
        self,
        in_channels: int,
        out_channels: tuple[int, ...] = (64, 128, 256),
        layer_nums: tuple[int, ...] = (3, 5, 5),
        layer_strides: tuple[int, ...] = (2, 2, 2),
        bn_eps: float = 1e-3,
        bn_momentum: float = 0.01,
    ):
        super().__init__()
        if not len(out_channels) == len(layer_nums) == len(layer_strides):
            raise ValueError(
                f"SECOND: out_channels {out_channels}, layer_nums {layer_nums} and layer_strides "
                f"{layer_strides} must have the same length"
            )
        widths = [in_channels, *out_channels]
        blocks = []
        for cin, cout, n, s in zip(widths[:-1], widths[1:], layer_nums, layer_strides):
            layers = [_conv_bn_relu(2, cin, cout, bn_eps, bn_momentum, kernel_size=3, stride=s, padding=1)]
            layers += [_conv_bn_relu(2, cout, cout, bn_eps, bn_momentum, kernel_size=3, padding=1) for _ in range(n)]
            blocks.append(nn.Sequential(*layers))
        self.blocks = nn.ModuleList(blocks)

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        outs = []
        for block in self.blocks:
            x = block(x)
            outs.append(x)
        return outs


class SECONDFPN(nn.Module):
    """Bring every SECOND stage to one resolution and concatenate (§3.6), ``[B, sum(out_channels), X', Y']``.

    Per stage: stride > 1 -> ConvTranspose2d(k = s = stride); stride <= 1 -> Conv2d(k = s = round(1 / stride))
    (the official ``use_conv_for_no_stride``, so stride 1 is a 1x1 conv); all without bias, then BN -> ReLU.
    """

    def __init__(
        self,
        in_channels: tuple[int, ...] = (64, 128, 256),
        out_channels: tuple[int, ...] = (128, 128, 128),
        upsample_strides: tuple[float, ...] = (0.5, 1, 2),
        bn_eps: float = 1e-3,
        bn_momentum: float = 0.01,
    ):
        super().__init__()
        if not len(in_channels) == len(out_channels) == len(upsample_strides):
            raise ValueError(
                f"SECONDFPN: in_channels {in_channels}, out_channels {out_channels} and "
                f"upsample_strides {upsample_strides} must have the same length"
            )
        deblocks = []
        for cin, cout, s in zip(in_channels, out_channels, upsample_strides):
            if s > 1:
                k = _whole(s, "upsample stride")
                up = nn.ConvTranspose2d(cin, cout, kernel_size=k, stride=k, bias=False)
            else:
                k = _whole(1.0 / s, "1 / upsample stride")
                up = nn.Conv2d(cin, cout, kernel_size=k, stride=k, bias=False)
            deblocks.append(nn.Sequential(up, nn.BatchNorm2d(cout, eps=bn_eps, momentum=bn_momentum), nn.ReLU()))
        self.deblocks = nn.ModuleList(deblocks)

    def forward(self, feats: list[torch.Tensor]) -> torch.Tensor:
        if len(feats) != len(self.deblocks):
            raise ValueError(f"SECONDFPN: expected {len(self.deblocks)} feature maps, got {len(feats)}")
        ups = [deblock(f) for deblock, f in zip(self.deblocks, feats)]
        if len({u.shape[2:] for u in ups}) != 1:
            raise ValueError(f"SECONDFPN: stages do not meet at one resolution: {[tuple(u.shape) for u in ups]}")
        return torch.cat(ups, dim=1)


def _whole(value: float, what: str) -> int:
    if value <= 0 or abs(value - round(value)) > 1e-6:
        raise ValueError(f"SECONDFPN: {what} must be a whole number, got {value}")
    return int(round(value))


# ---- composition -------------------------------------------------------------------------------------
@dataclass(frozen=True)
class BEVDecoderConfig:
    """SECOND + SECONDFPN; defaults = the official detector decoder (§1.4, §3.6)."""

    in_channels: int = 128
    out_channels: tuple[int, ...] = (64, 128, 256)
    layer_nums: tuple[int, ...] = (3, 5, 5)
    layer_strides: tuple[int, ...] = (2, 2, 2)
    fpn_out_channels: tuple[int, ...] = (128, 128, 128)
    upsample_strides: tuple[float, ...] = (0.5, 1, 2)
    bn_eps: float = 1e-3
    bn_momentum: float = 0.01

    def __post_init__(self) -> None:
        n = len(self.out_channels)
        if (
            not n
            == len(self.layer_nums)
            == len(self.layer_strides)
            == len(self.fpn_out_channels)
            == len(self.upsample_strides)
        ):
            raise ValueError(f"BEVDecoderConfig: per-stage tuples must all have length {n}: {self}")
        factors = {self._stage_factor(i) for i in range(n)}
        if len(factors) != 1:
            raise ValueError(
                f"BEVDecoderConfig: stages end at different strides {sorted(factors)}; "
                "layer_strides / upsample_strides must meet at one resolution"
            )

    def _stage_factor(self, i: int) -> float:
        return round(math.prod(self.layer_strides[: i + 1]) / self.upsample_strides[i], 6)

    @property
    def out_size_factor(self) -> int:
        """Input cells per output cell (official 4: 720 -> 180)."""
        return int(round(self._stage_factor(0)))

    @property
    def out_channels_total(self) -> int:
        """Channels of the decoder output (official 384)."""
        return sum(self.fpn_out_channels)

    @classmethod
    def paper(cls) -> BEVDecoderConfig:
        return cls()

    @classmethod
    def tiny(cls) -> BEVDecoderConfig:
        """Narrow, one conv per stage, the official strides (same shape arithmetic)."""
        return cls(in_channels=32, out_channels=(16, 32, 64), layer_nums=(1, 1, 1), fpn_out_channels=(16, 16, 16))


class BEVDecoder(nn.Module):
    """``[B, in_channels, X, Y]`` -> ``[B, out_channels_total, X / f, Y / f]`` with ``f = cfg.out_size_factor``."""

    def __init__(self, cfg: BEVDecoderConfig):
        super().__init__()
        self.cfg = cfg
        self.backbone = SECOND(
            cfg.in_channels, cfg.out_channels, cfg.layer_nums, cfg.layer_strides, cfg.bn_eps, cfg.bn_momentum
        )
        self.neck = SECONDFPN(cfg.out_channels, cfg.fpn_out_channels, cfg.upsample_strides, cfg.bn_eps, cfg.bn_momentum)

    def forward(self, bev: torch.Tensor) -> torch.Tensor:
        if bev.dim() != 4 or bev.shape[1] != self.cfg.in_channels:
            raise ValueError(f"BEVDecoder: expected [B, {self.cfg.in_channels}, X, Y], got {tuple(bev.shape)}")
        f = math.prod(self.cfg.layer_strides)  # the deepest stage must divide evenly for the stages to meet
        if bev.shape[2] % f or bev.shape[3] % f:
            raise ValueError(f"BEVDecoder: X, Y {tuple(bev.shape[2:])} must be multiples of {f}")
        return self.neck(self.backbone(bev))
