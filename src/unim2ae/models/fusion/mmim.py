"""Multi-modal 3-D Interaction Module (reference §5; paper §3.3.2).

Official mode (``"levels"``): each modality volume ``[B, C, X, Y, Z]`` is one level of a 3-D
multi-scale deformable self-attention, so every query (a cell of either volume) samples ``K`` points
in the LiDAR volume and ``K`` in the camera volume. Post-norm layers
``self_attn -> norm -> ffn -> norm``; query position = 3-D sine embedding + level embedding; after
the layers each modality gets ``ReLU(out + input)``.

Paper-text mode (``"channel_concat"``): the two volumes are concatenated along channels into one
``2C`` volume (a single level) and split back after the layers.

Tokens are flattened x-major (``[B, X, Y, Z]``, z fastest); in the op's convention the level shape
is ``(X, Y, Z)`` and coordinates are ``(z, y, x)``, exactly the official ``grid_sample`` layout.
"""

from __future__ import annotations

import torch
from torch import nn

from unim2ae.models.fusion.config import FusionConfig
from unim2ae.models.fusion.deformable import DeformableAttention
from unim2ae.ops.pos_embed import sine_embed_3d
from unim2ae.ops.scatter import cell_reference_points, tokens_to_volume, volume_to_tokens


def volume_reference_points(grid_xyz: tuple[int, int, int], device=None) -> torch.Tensor:
    """Normalised cell centres of an x-major volume, ``(X*Y*Z, 3)`` in the op's (z, y, x) order."""
    return cell_reference_points(grid_xyz, device).reshape(-1, 3).flip(-1)


# the x-major volume <-> token layout lives in ops/scatter
to_tokens = volume_to_tokens
from_tokens = tokens_to_volume


class MMIMLayer(nn.Module):
    def __init__(self, dim: int, heads: int, levels: int, points: int, ffn_dim: int, dropout: float, impl: str):
        super().__init__()
        self.self_attn = DeformableAttention(dim, heads, levels, points, ndim=3, impl=impl)
        self.drop = nn.Dropout(dropout)
        self.norm1 = nn.LayerNorm(dim)
        self.ffn = nn.Sequential(
            nn.Linear(dim, ffn_dim), nn.ReLU(inplace=True), nn.Dropout(dropout), nn.Linear(ffn_dim, dim),
            nn.Dropout(dropout),
        )
        self.norm2 = nn.LayerNorm(dim)

    def forward(self, x, pos, reference, shapes):
        """x, pos ``(B, S, C)``; reference ``(B, S, 1, 3)``; shapes ``(Lv, 3)`` -> ``(B, S, C)``."""
        x = self.norm1(x + self.drop(self.self_attn(x + pos, x, reference, shapes)))
        return self.norm2(x + self.ffn(x))


class MMIM(nn.Module):
    """``forward(volumes: list of [B, C, X, Y, Z]) -> list of fused volumes`` (same shapes, same order)."""

    def __init__(self, cfg: FusionConfig, num_modalities: int):
        super().__init__()
        self.cfg, self.num_modalities = cfg, num_modalities
        concat = cfg.mmim_mode == "channel_concat"
        self.width = cfg.volume_dim * (num_modalities if concat else 1)
        self.levels = 1 if concat else num_modalities
        self.layers = nn.ModuleList(
            MMIMLayer(self.width, cfg.mmim_heads, self.levels, cfg.mmim_points, cfg.mmim_ffn_dim, cfg.mmim_dropout,
                      cfg.deform_impl)
            for _ in range(cfg.mmim_layers)
        )
        self.level_encoding = nn.Embedding(self.levels, self.width)  # N(0, 1), never re-initialised (official)
        # official: Xavier-normal on the fusion encoder's weights with dim > 1, then the MSDA init
        for layer in self.layers:
            for p in layer.parameters():
                if p.dim() > 1:
                    nn.init.xavier_normal_(p)
            layer.self_attn.reset_parameters()

    def forward(self, volumes: list[torch.Tensor]) -> list[torch.Tensor]:
        if len(volumes) != self.num_modalities or len({tuple(v.shape) for v in volumes}) != 1:
            raise ValueError(f"MMIM: expected {self.num_modalities} volumes of one shape, got "
                             f"{[tuple(v.shape) for v in volumes]}")
        B, C, X, Y, Z = volumes[0].shape
        grid = (X, Y, Z)
        if self.cfg.mmim_mode == "channel_concat":
            x = to_tokens(torch.cat(volumes, 1))  # (B, XYZ, n*C)
        else:
            x = torch.cat([to_tokens(v) for v in volumes], 1)  # (B, n*XYZ, C): levels = modalities
        pe = to_tokens(sine_embed_3d(grid, self.width // 3, self.cfg.pos_temperature, device=x.device)[None])
        pos = torch.cat([pe + self.level_encoding.weight[lvl] for lvl in range(self.levels)], 1).to(x.dtype)
        ref = volume_reference_points(grid, x.device).repeat(self.levels, 1)
        ref = ref[None, :, None, :].expand(B, -1, 1, 3)
        shapes = (tuple(grid),) * self.levels  # static: a tuple, never a device tensor
        for layer in self.layers:
            x = layer(x, pos, ref, shapes)
        if self.cfg.mmim_mode == "channel_concat":
            outs = from_tokens(x, grid).split(C, 1)
        else:
            outs = [from_tokens(t, grid) for t in x.split(X * Y * Z, 1)]
        return [torch.relu(o + v) for o, v in zip(outs, volumes)]  # outer residual per modality
