"""Sparse shifted-window transformer (SST v2) encoder and decoder (reference §2.3-2.5).

Windows are ``window_shape`` voxels in (x, y, z) (official 16 x 16 x 1, so the two z slices never
share a window); layer ``2i`` uses shift 0 and layer ``2i + 1`` the configured shift (official
(8, 8, 0)). Each layer is post-norm: ``x = LN(x + MHA(q = k = x + pos, v = x))`` then
``x = LN(x + W2 gelu(W1 x))``, with the in-window 2-D sine position (x, then y) added to q and k
only. All ragged window batching is :mod:`unim2ae.ops.window_attention`.

Axis names: ``L`` tokens (voxels), ``C`` channels, ``H`` heads.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from unim2ae.models.lidar.config import LidarConfig
from unim2ae.models.lidar.masking import VoxelMasking
from unim2ae.ops.pos_embed import window_sine_embed
from unim2ae.ops.window_attention import WindowPlan, plan_windows, window_attention, window_coords, window_ids


# ---- window layouts (pure index math) ---------------------------------------------------------------
@dataclass(frozen=True)
class WindowLayout:
    """One window partition of a token set: the attention plan and the in-window position embedding.

    Attributes: plan (``L`` tokens); pos ``(L, C)`` fp32.
    """

    plan: WindowPlan
    pos: torch.Tensor


def sst_window_layouts(
    coords_bzyx: torch.Tensor,
    grid_xyz: Sequence[int],
    window_xyz: Sequence[int],
    shift_xyz: Sequence[int],
    buckets: Sequence[int],
    dim: int,
    temperature: float = 10000.0,
) -> tuple[WindowLayout, WindowLayout]:
    """The (shift 0, shifted) layouts of voxels ``coords_bzyx (L, 4)`` on a grid ``(X, Y, Z)``."""
    out = []
    for shift in ((0,) * len(shift_xyz), tuple(shift_xyz)):
        win_zyx, shift_zyx, grid_zyx = tuple(window_xyz)[::-1], shift[::-1], tuple(grid_xyz)[::-1]
        ids = window_ids(coords_bzyx, win_zyx, shift_zyx, grid_zyx)
        _, pos_zyx = window_coords(coords_bzyx, win_zyx, shift_zyx)
        pos = window_sine_embed(pos_zyx.flip(1), window_xyz, dim, temperature)
        out.append(WindowLayout(plan_windows(ids, buckets), pos))
    return out[0], out[1]


# ---- modules -------------------------------------------------------------------------------------------
class WindowSelfAttention(nn.Module):
    """Multi-head self-attention inside windows; parameter names follow ``nn.MultiheadAttention``."""

    def __init__(self, dim: int, num_heads: int, dropout: float = 0.0):
        super().__init__()
        self.num_heads = num_heads
        self.dropout = dropout
        self.in_proj_weight = nn.Parameter(torch.empty(3 * dim, dim))
        self.in_proj_bias = nn.Parameter(torch.zeros(3 * dim))
        self.out_proj = nn.Linear(dim, dim)
        nn.init.xavier_uniform_(self.in_proj_weight)
        nn.init.zeros_(self.out_proj.bias)

    def forward(self, x: torch.Tensor, pos: torch.Tensor, plan: WindowPlan) -> torch.Tensor:
        """``x, pos (L, C)`` -> ``(L, C)``; pos is added to queries and keys, not values."""
        L, C = x.shape
        w_q, w_k, w_v = self.in_proj_weight.chunk(3)
        b_q, b_k, b_v = self.in_proj_bias.chunk(3)
        qk_in = x + pos.to(x.dtype)
        q = F.linear(qk_in, w_q, b_q).view(L, self.num_heads, -1)
        k = F.linear(qk_in, w_k, b_k).view(L, self.num_heads, -1)
        v = F.linear(x, w_v, b_v).view(L, self.num_heads, -1)
        o = window_attention(q, k, v, plan, dropout_p=self.dropout if self.training else 0.0)
        return self.out_proj(o.reshape(L, C))


class SSTLayer(nn.Module):
    """One post-norm transformer layer over one window layout."""

    def __init__(self, dim: int, num_heads: int, ffn_dim: int, dropout: float = 0.0):
        super().__init__()
        self.self_attn = WindowSelfAttention(dim, num_heads, dropout)
        self.linear1 = nn.Linear(dim, ffn_dim)
        self.linear2 = nn.Linear(ffn_dim, dim)
        self.norm1 = nn.LayerNorm(dim)
        self.norm2 = nn.LayerNorm(dim)
        self.dropout = nn.Dropout(dropout)

    def forward(self, x: torch.Tensor, layout: WindowLayout) -> torch.Tensor:
        x = self.norm1(x + self.dropout(self.self_attn(x, layout.pos, layout.plan)))
        return self.norm2(x + self.dropout(self.linear2(self.dropout(F.gelu(self.linear1(x))))))


class SSTBlock(nn.Module):
    """Two layers: shift 0, then shifted."""

    def __init__(self, dim: int, num_heads: int, ffn_dim: int, dropout: float = 0.0):
        super().__init__()
        self.layers = nn.ModuleList([SSTLayer(dim, num_heads, ffn_dim, dropout) for _ in range(2)])

    def forward(self, x: torch.Tensor, layouts: tuple[WindowLayout, WindowLayout]) -> torch.Tensor:
        for layer, layout in zip(self.layers, layouts):
            x = layer(x, layout)
        return x


class SSTStack(nn.Module):
    """``num_blocks`` SST blocks over one token set; xavier-uniform on every weight matrix (official)."""

    def __init__(self, cfg: LidarConfig, num_blocks: int):
        super().__init__()
        self.cfg = cfg
        self.blocks = nn.ModuleList(
            [SSTBlock(cfg.d_model, cfg.num_heads, cfg.ffn_dim, cfg.dropout) for _ in range(num_blocks)]
        )
        for p in self.blocks.parameters():
            if p.dim() > 1:
                nn.init.xavier_uniform_(p)

    def layouts(self, coords_bzyx: torch.Tensor) -> tuple[WindowLayout, WindowLayout]:
        c = self.cfg
        return sst_window_layouts(
            coords_bzyx, c.grid.grid_size, c.window_shape, c.window_shift, c.buckets, c.d_model, c.pos_temperature
        )

    def forward(self, x: torch.Tensor, coords_bzyx: torch.Tensor) -> torch.Tensor:
        """``x (L, C)``, ``coords_bzyx (L, 4)`` -> ``(L, C)``."""
        layouts = self.layouts(coords_bzyx)
        for block in self.blocks:
            x = block(x, layouts)
        return x


class SSTEncoder(SSTStack):
    """The encoder over the visible voxels (official: 8 blocks)."""

    def __init__(self, cfg: LidarConfig):
        super().__init__(cfg, cfg.encoder_blocks)


class SSTDecoder(SSTStack):
    """The decoder over all decoder voxels: encoder output at visible ones, one learned mask token at
    masked and fake ones (official: 6 blocks, mask token N(0, 0.02), no projection)."""

    def __init__(self, cfg: LidarConfig):
        super().__init__(cfg, cfg.decoder_blocks)
        self.mask_token = nn.Parameter(torch.empty(1, cfg.d_model))
        nn.init.normal_(self.mask_token, std=0.02)

    def forward(self, encoder_tokens: torch.Tensor, masking: VoxelMasking) -> torch.Tensor:  # type: ignore[override]
        """``encoder_tokens (V_u, C)`` in ``masking.visible_index`` order -> decoder tokens ``(N, C)``."""
        N = masking.coords_bzyx.shape[0]
        placed = encoder_tokens.new_zeros(N, encoder_tokens.shape[1]).index_copy(
            0, masking.visible_index, encoder_tokens
        )
        x = torch.where(masking.visible[:, None], placed, self.mask_token.to(placed.dtype))
        return super().forward(x, masking.coords_bzyx)
