"""Multi-scale deformable attention module (projections + init) shared by the SCA (2-D) and MMIM (3-D).

``value_proj`` on the keys, ``sampling_offsets`` and ``attention_weights`` predicted from the query,
softmax over the ``(level, point)`` samples of each head, :func:`unim2ae.ops.deform_attn.deform_attn`,
``output_proj``. Offsets are in cells of each level (divided by the level size), as official.

Axis names: ``B`` batch, ``Q`` queries, ``S`` keys (levels flattened), ``A`` reference anchors per
query, ``d`` spatial dims; coordinates follow the op's convention (fastest axis first).
"""

from __future__ import annotations

import math

import torch
from torch import nn

from unim2ae.geometry.precision import full_precision
from unim2ae.ops.deform_attn import deform_attn, level_starts, level_tensors, static_shapes


def msda_offset_bias(heads: int, levels: int, points: int, ndim: int) -> torch.Tensor:
    """Official MSDA init of the offset bias: one direction per head on a circle, scaled by point index.

    2-D: ``(cos t, sin t)``; 3-D: ``(cos t, sin t, (sin t + cos t) / 2)``; each normalised by its
    largest component; point ``k`` gets ``k + 1`` times it. Returns ``(heads, levels, points, ndim)``.
    """
    theta = torch.arange(heads, dtype=torch.float32) * (2.0 * math.pi / heads)
    comps = [theta.cos(), theta.sin()]
    if ndim == 3:
        comps.append((theta.sin() + theta.cos()) / 2)
    grid = torch.stack(comps, -1)
    grid = grid / grid.abs().max(-1, keepdim=True).values
    grid = grid.view(heads, 1, 1, ndim).repeat(1, levels, points, 1)
    return grid * torch.arange(1, points + 1, dtype=torch.float32).view(1, 1, points, 1)


class DeformableAttention(nn.Module):
    """``forward(query (B,Q,C), value (B,S,C), reference (B,Q,A,d), spatial_shapes (Lv,d)) -> (B,Q,C)``."""

    def __init__(self, dim: int, heads: int, levels: int, points: int, ndim: int, impl: str = "auto"):
        super().__init__()
        if dim % heads:
            raise ValueError(f"DeformableAttention: dim {dim} not divisible by {heads} heads")
        self.dim, self.heads, self.levels, self.points, self.ndim, self.impl = dim, heads, levels, points, ndim, impl
        self.sampling_offsets = nn.Linear(dim, heads * levels * points * ndim)
        self.attention_weights = nn.Linear(dim, heads * levels * points)
        self.value_proj = nn.Linear(dim, dim)
        self.output_proj = nn.Linear(dim, dim)
        self.reset_parameters()

    def reset_parameters(self) -> None:
        nn.init.zeros_(self.sampling_offsets.weight)
        with torch.no_grad():
            bias = msda_offset_bias(self.heads, self.levels, self.points, self.ndim)
            self.sampling_offsets.bias.copy_(bias.flatten())
        nn.init.zeros_(self.attention_weights.weight)
        nn.init.zeros_(self.attention_weights.bias)
        for lin in (self.value_proj, self.output_proj):
            nn.init.xavier_uniform_(lin.weight)
            nn.init.zeros_(lin.bias)

    def forward(
        self, query: torch.Tensor, value: torch.Tensor, reference: torch.Tensor, spatial_shapes: torch.Tensor
    ) -> torch.Tensor:
        """Args:
        query: ``(B, Q, C)`` (position embedding already added by the caller).
        value: ``(B, S, C)`` keys of all levels, flattened in ``spatial_shapes`` order.
        reference: ``(B, Q, A, d)`` normalised reference points shared by all levels; the ``K`` points
            of a head are split evenly over the ``A`` anchors (BEVFormer's z-anchors).
        spatial_shapes: ``(Lv, d)`` level sizes, slowest axis first: a tuple (static) or a CPU tensor.
        """
        B, Q, _ = query.shape
        H, Lv, K, d = self.heads, self.levels, self.points, self.ndim
        A = reference.shape[2]
        if K % A:
            raise ValueError(f"DeformableAttention: {K} points do not split over {A} reference anchors")
        shapes = static_shapes(spatial_shapes)
        v = self.value_proj(value).view(B, value.shape[1], H, self.dim // H)
        off = self.sampling_offsets(query).view(B, Q, H, Lv, K // A, A, d)
        logits = self.attention_weights(query).view(B, Q, H, Lv * K)
        with full_precision():  # locations and weights in fp32 whatever autocast says (geometry)
            attn = logits.float().softmax(-1).view(B, Q, H, Lv, K)
            # (Lv, d) sizes, fastest axis first like the coordinates; offsets are in cells of each level
            size = level_tensors(shapes, query.device)[2]  # cached per device: no host -> device copy per call
            loc = reference.float().view(B, Q, 1, 1, 1, A, d) + off.float() / size.view(1, 1, 1, Lv, 1, 1, d)
            loc = loc.reshape(B, Q, H, Lv, K, d)
        out = deform_attn(v, shapes, level_starts(shapes), loc, attn, impl=self.impl)
        return self.output_proj(out.to(v.dtype))
