"""Fixed sine-cosine positional embeddings.

- :func:`window_sine_embed`: SST's in-window embedding. Positions are centred on the window
  (``pos - ws / 2``); each embedded axis gets ``dim // n_axes`` channels with frequencies
  ``temperature ** (2 * (i // 2) / n)`` and sin/cos interleaved; axes are concatenated (x, then y).
- :func:`sine_embed_3d`: the MMIM volume embedding (DETR style, 3-D): per axis the 1-based cell index
  normalised to ``(i + 1) / (N + eps) * 2 pi``, ``num_feats`` channels per axis, concatenated
  (x, y, z) into ``[3 * num_feats, X, Y, Z]``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch


def _interleaved_sin_cos(pos: torch.Tensor, n: int, temperature: float) -> torch.Tensor:
    """``pos (...)`` float -> ``(..., n)``: sin(p/f0), cos(p/f0), sin(p/f1), cos(p/f1), ..."""
    i = torch.arange(n, dtype=torch.float32, device=pos.device)
    freq = temperature ** (2 * torch.div(i, 2, rounding_mode="floor") / n)
    angle = pos.float()[..., None] / freq
    out = torch.empty_like(angle)
    out[..., 0::2] = angle[..., 0::2].sin()
    out[..., 1::2] = angle[..., 1::2].cos()
    return out


def window_sine_embed(
    pos_in_window: torch.Tensor,
    window_shape: Sequence[int],
    dim: int,
    temperature: float = 10000.0,
) -> torch.Tensor:
    """In-window sine embedding of the axes whose window size is > 1.

    Args:
        pos_in_window: ``(L, A)`` int64 in-window positions, axes in the order to be embedded
            (SST: ``(x, y, z)``; the z axis with window 1 is skipped, as official).
        window_shape: ``A`` window sizes, same order.
        dim: output channels; must split evenly over the embedded axes.

    Returns:
        ``(L, dim)`` fp32.
    """
    axes = [a for a, w in enumerate(window_shape) if w > 1]
    if not axes:
        raise ValueError(f"window_sine_embed: no axis of window {tuple(window_shape)} is larger than 1")
    if dim % (2 * len(axes)):
        raise ValueError(f"window_sine_embed: dim {dim} does not split into sin/cos pairs over {len(axes)} axes")
    n = dim // len(axes)
    parts = [_interleaved_sin_cos(pos_in_window[:, a].float() - window_shape[a] / 2, n, temperature) for a in axes]
    return torch.cat(parts, dim=-1)


def sine_embed_3d(
    grid_xyz: Sequence[int],
    num_feats: int,
    temperature: float = 10000.0,
    normalize: bool = True,
    scale: float = 2 * math.pi,
    eps: float = 1e-6,
    device: torch.device | str | None = None,
) -> torch.Tensor:
    """Volume sine embedding (MMIM ``SinePositionalEncoding3D`` on an all-valid mask).

    Args:
        grid_xyz: ``(X, Y, Z)``; num_feats: channels per axis (even).

    Returns:
        ``[3 * num_feats, X, Y, Z]`` fp32.
    """
    if num_feats % 2:
        raise ValueError(f"sine_embed_3d: num_feats must be even, got {num_feats}")
    parts = []
    for axis, n in enumerate(grid_xyz):
        p = torch.arange(1, n + 1, dtype=torch.float32, device=device)
        if normalize:
            p = p / (n + eps) * scale
        e = _interleaved_sin_cos(p, num_feats, temperature)  # (n, F)
        shape = [1, 1, 1, num_feats]
        shape[axis] = n
        parts.append(e.view(shape).expand(*grid_xyz, num_feats))
    return torch.cat(parts, dim=-1).permute(3, 0, 1, 2).contiguous()
