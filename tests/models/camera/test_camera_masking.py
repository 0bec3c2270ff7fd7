"""Camera masking on the stride-32 grid and the way back to the full grid (fix of official §10.2)."""

from __future__ import annotations

import pytest
import torch

from unim2ae import debug
from unim2ae.models.camera.masking import MaskTokenGrid, num_visible, random_grid_mask, tokens_to_grid, upsample_mask


def test_official_keep_count():
    assert num_visible(8 * 22, 0.75) == 44
    assert num_visible(12, 0.0) == 12
    with pytest.raises(ValueError, match="keeps no cell"):
        num_visible(3, 0.9)


def test_per_image_mask_is_seeded_exact_and_differs_between_images():
    g = torch.Generator().manual_seed(0)
    mask = random_grid_mask(6, (8, 22), 0.75, generator=g)
    assert mask.shape == (6, 176) and mask.dtype == torch.bool
    assert ((~mask).sum(1) == 44).all()
    assert len({tuple(row.tolist()) for row in mask}) == 6
    again = random_grid_mask(6, (8, 22), 0.75, generator=torch.Generator().manual_seed(0))
    assert torch.equal(mask, again)


def test_shared_mask_is_one_mask_for_every_image():
    mask = random_grid_mask(12, (8, 22), 0.75, shared=True, generator=torch.Generator().manual_seed(3))
    assert (mask == mask[0]).all() and ((~mask[0]).sum() == 44)


def test_upsample_mask_repeats_each_cell():
    mask = torch.tensor([[True, False, False, True, False, True]])
    up = upsample_mask(mask, (2, 3), 4)
    assert up.shape == (1, 8, 12)
    for r in range(8):
        for c in range(12):
            assert bool(up[0, r, c]) == bool(mask[0, (r // 4) * 3 + c // 4])


def test_tokens_land_on_their_own_cells():
    h, w, n = 3, 5, 4
    mask = random_grid_mask(n, (h, w), 0.6, generator=torch.Generator().manual_seed(1))
    cells = torch.nonzero(~mask.view(n, h, w))  # visible (image, row, col) in raster order
    tokens = cells.double().view(n, -1, 3)  # coordinate-encoded tokens
    token = torch.full((3,), -7.0, dtype=torch.float64)
    grid = tokens_to_grid(tokens, mask, (h, w), token)  # (N, 3, h, w)
    assert grid.shape == (n, 3, h, w)
    for i in range(n):
        for r in range(h):
            for c in range(w):
                expect = [-7.0] * 3 if mask[i, r * w + c] else [i, r, c]
                assert grid[i, :, r, c].tolist() == expect


def test_mask_token_grid_gets_gradients_and_checks_counts():
    assert abs(float(MaskTokenGrid(4096).mask_token.detach().std()) - 0.02) < 0.002
    grid = MaskTokenGrid(8)
    mask = random_grid_mask(2, (2, 3), 0.5, generator=torch.Generator().manual_seed(0))
    tokens = torch.randn(2, 3, 8, requires_grad=True)
    grid(tokens, mask, (2, 3)).sum().backward()
    assert torch.equal(grid.mask_token.grad, torch.full((8,), 6.0))
    assert torch.equal(tokens.grad, torch.ones(2, 3, 8))
    with debug.checks(), pytest.raises(ValueError, match="cells per image"):  # a value check: debug only
        grid(torch.randn(2, 4, 8), mask, (2, 3))
