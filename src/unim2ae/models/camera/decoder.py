"""Pixel decoder of the camera branch (official ``MAESwinDecoder``, with bug §10.2 fixed).

It takes a full final-stride feature map (encoder tokens placed on the grid with mask tokens, or
the fusion output projected back to the image plane), so no ``ids_restore`` gather is applied.
Linear ``in_dim → dim``, + fixed 2-D sin-cos positions (MAE formula), pre-norm ViT blocks, LN,
linear to ``patch² · out_chans`` per cell.

Axis names: ``N`` images (``B·Ncam``), ``h, w`` the final-stride grid, ``C`` channels.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from unim2ae.models.camera.config import CameraConfig


def sincos_1d(dim: int, positions: torch.Tensor) -> torch.Tensor:
    """MAE 1-D sin-cos embedding: ``[sin(p·ω), cos(p·ω)]``, ``ω_i = 10000^(−i / (dim/2))``.

    Args:
        positions (M,) float. Returns (M, dim).
    """
    omega = torch.arange(dim // 2, dtype=torch.float64, device=positions.device) / (dim / 2.0)
    omega = 1.0 / 10000**omega
    out = positions.double()[:, None] * omega[None, :]
    return torch.cat([torch.sin(out), torch.cos(out)], dim=1)


def sincos_2d(dim: int, grid_hw: tuple[int, int], device: torch.device | str | None = None) -> torch.Tensor:
    """MAE 2-D sin-cos embedding of an ``h × w`` grid in raster order: first half encodes the column,
    second half the row (MAE's ``meshgrid(grid_w, grid_h)`` convention).

    Returns (h·w, dim) float32.
    """
    h, w = grid_hw
    rows = torch.arange(h, device=device).repeat_interleave(w)
    cols = torch.arange(w, device=device).repeat(h)
    return torch.cat([sincos_1d(dim // 2, cols), sincos_1d(dim // 2, rows)], dim=1).float()


class Attention(nn.Module):
    """Multi-head self-attention (timm ``Attention`` names: ``qkv``, ``proj``)."""

    def __init__(self, dim: int, num_heads: int) -> None:
        super().__init__()
        self.num_heads = num_heads
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x (N, L, C) → (N, L, C)."""
        n, L, c = x.shape
        qkv = self.qkv(x).view(n, L, 3, self.num_heads, c // self.num_heads).permute(2, 0, 3, 1, 4)
        out = F.scaled_dot_product_attention(qkv[0], qkv[1], qkv[2])  # (N, H, L, Dh)
        return self.proj(out.transpose(1, 2).reshape(n, L, c))


class Block(nn.Module):
    """Pre-norm ViT block (timm ``Block`` names: ``norm1``, ``attn``, ``norm2``, ``mlp.fc1``, ``mlp.fc2``)."""

    def __init__(self, dim: int, num_heads: int, mlp_ratio: float, eps: float) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=eps)
        self.attn = Attention(dim, num_heads)
        self.norm2 = nn.LayerNorm(dim, eps=eps)
        hidden = int(dim * mlp_ratio)
        self.mlp = nn.Sequential()
        self.mlp.add_module("fc1", nn.Linear(dim, hidden))
        self.mlp.add_module("act", nn.GELU())
        self.mlp.add_module("fc2", nn.Linear(hidden, dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x + self.attn(self.norm1(x))
        return x + self.mlp(self.norm2(x))


class PixelDecoder(nn.Module):
    """Full-grid features → per-cell pixels: ``forward(grid (N, in_dim, h, w)) → (N, h·w, p²·Cin)``."""

    def __init__(self, cfg: CameraConfig) -> None:
        super().__init__()
        self.patch = cfg.stride
        self.out_chans = cfg.in_chans
        self.embed = nn.Linear(cfg.out_dim, cfg.decoder_dim)
        self.blocks = nn.ModuleList(
            Block(cfg.decoder_dim, cfg.decoder_heads, cfg.decoder_mlp_ratio, cfg.norm_eps)
            for _ in range(cfg.decoder_depth)
        )
        self.norm = nn.LayerNorm(cfg.decoder_dim, eps=cfg.norm_eps)
        self.pred = nn.Linear(cfg.decoder_dim, cfg.stride**2 * cfg.in_chans)
        self._reset_parameters()

    def _reset_parameters(self) -> None:
        # MAE init: Xavier-uniform Linears with zero bias, LayerNorm (1, 0)
        for m in self.modules():
            if isinstance(m, nn.Linear):
                nn.init.xavier_uniform_(m.weight)
                nn.init.zeros_(m.bias)
            elif isinstance(m, nn.LayerNorm):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)

    def forward(self, grid: torch.Tensor) -> torch.Tensor:
        """grid (N, in_dim, h, w) → pred (N, h·w, patch²·Cin) in (p, q, c) order per cell."""
        n, c, h, w = grid.shape
        x = self.embed(grid.flatten(2).transpose(1, 2))  # (N, h·w, dim)
        x = x + sincos_2d(x.shape[-1], (h, w), device=x.device).to(x.dtype)
        for block in self.blocks:
            x = block(x)
        return self.pred(self.norm(x))
