"""Camera masking on the final-stride grid, and the way back to a full grid with mask tokens.

Axis names: ``N`` images (``B·Ncam``), ``h, w`` the final-stride grid (8×22 for 256×704 at stride 32),
``L_vis`` visible cells per image, ``C`` channels. A mask is bool ``(N, h·w)``, True = removed,
raster order (row-major). Every image keeps the same number of cells, so visible tokens stack into
a dense ``(N, L_vis, C)`` tensor in raster order.
"""

from __future__ import annotations

import torch
from torch import nn

from unim2ae import debug


def num_visible(num_cells: int, mask_ratio: float) -> int:
    """Cells kept per image: ``int(num_cells · (1 − ratio))`` as the official ``random_masking``."""
    keep = int(num_cells * (1.0 - mask_ratio))
    if keep < 1:
        raise ValueError(f"mask ratio {mask_ratio} keeps no cell of a {num_cells}-cell grid")
    return keep


def random_grid_mask(
    num_images: int,
    grid_hw: tuple[int, int],
    mask_ratio: float,
    *,
    shared: bool = False,
    generator: torch.Generator | None = None,
    device: torch.device | str | None = None,
) -> torch.Tensor:
    """Random mask on the final-stride grid.

    Args:
        num_images: ``N`` = ``B·Ncam``.
        grid_hw: ``(h, w)`` final-stride grid.
        mask_ratio: fraction of cells removed (0.75 official).
        shared: one mask for every image (the official behaviour); default one mask per image.
        generator: seeded ``torch.Generator`` (its device draws the noise).
    Returns:
        mask (N, h·w) bool, True = removed; exactly ``num_visible`` False per row.
    """
    h, w = grid_hw
    cells = h * w
    keep = num_visible(cells, mask_ratio)
    noise_device = generator.device if generator is not None else device
    rows = 1 if shared else num_images
    noise = torch.rand(rows, cells, generator=generator, device=noise_device)
    ids_keep = noise.argsort(dim=1)[:, :keep]
    mask = torch.ones(rows, cells, dtype=torch.bool, device=noise_device)
    mask.scatter_(1, ids_keep, False)
    return mask.expand(num_images, cells).contiguous().to(device if device is not None else mask.device)


def upsample_mask(mask: torch.Tensor, grid_hw: tuple[int, int], factor: int) -> torch.Tensor:
    """Repeat every cell of a grid mask ``factor×factor`` times (stride-32 mask → stride-4 mask).

    Args:
        mask (N, h·w) bool; grid_hw ``(h, w)``.
    Returns:
        (N, h·factor, w·factor) bool.
    """
    h, w = grid_hw
    grid = mask.view(mask.shape[0], h, w)
    return grid.repeat_interleave(factor, dim=1).repeat_interleave(factor, dim=2)


def tokens_to_grid(
    tokens: torch.Tensor, mask: torch.Tensor, grid_hw: tuple[int, int], mask_token: torch.Tensor
) -> torch.Tensor:
    """Place visible tokens at their own cells of the full grid; removed cells get the mask token.

    This is the fix of official bug §10.2: visible tokens are in raster order, so they are
    scattered into ``full[~mask]`` (raster order too); no ``ids_restore`` gather.

    Args:
        tokens (N, L_vis, C) visible tokens in raster order; mask (N, h·w) bool, True = removed;
        mask_token (C,).
    Returns:
        (N, C, h, w)
    """
    n, l_vis, c = tokens.shape
    h, w = grid_hw
    if mask.shape != (n, h * w):
        raise ValueError(f"tokens_to_grid: mask shape {tuple(mask.shape)} != ({n}, {h * w})")
    visible = ~mask
    if debug.enabled():  # a value check (host sync); masked_scatter below needs only the total to fit
        counts = visible.sum(dim=1)
        if bool((counts != l_vis).any()):
            raise ValueError(f"tokens_to_grid: mask keeps {counts.tolist()} cells per image, tokens have {l_vis}")
    full = mask_token.to(tokens.dtype).expand(n, h * w, c)
    # boolean indexing walks cells in raster order, which is the order of the visible tokens
    full = full.masked_scatter(visible.unsqueeze(-1), tokens)
    return full.transpose(1, 2).reshape(n, c, h, w)


class MaskTokenGrid(nn.Module):
    """The learned mask token (N(0, 0.02)) and the scatter of visible tokens onto the full grid."""

    def __init__(self, dim: int, std: float = 0.02) -> None:
        super().__init__()
        self.mask_token = nn.Parameter(torch.empty(dim))
        nn.init.normal_(self.mask_token, std=std)

    def forward(self, tokens: torch.Tensor, mask: torch.Tensor, grid_hw: tuple[int, int]) -> torch.Tensor:
        """tokens (N, L_vis, C), mask (N, h·w) → (N, C, h, w)."""
        return tokens_to_grid(tokens, mask, grid_hw, self.mask_token)
