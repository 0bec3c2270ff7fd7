"""Pixel decoder (MAE sin-cos positions, full-grid input) and the norm-pix loss."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from unim2ae.models.camera.config import CameraConfig
from unim2ae.models.camera.decoder import PixelDecoder, sincos_2d
from unim2ae.models.camera.losses import (
    camera_reconstruction_loss,
    masked_patch_mse,
    norm_pix_target,
    patchify,
    unpatchify,
)


def _mae_sincos_numpy(dim, h, w):
    """MAE's get_2d_sincos_pos_embed for an h×w grid (meshgrid(grid_w, grid_h), w first)."""
    def one_d(d, pos):
        omega = 1.0 / 10000 ** (np.arange(d // 2, dtype=np.float64) / (d / 2.0))
        out = np.einsum("m,d->md", pos.reshape(-1), omega)
        return np.concatenate([np.sin(out), np.cos(out)], axis=1)

    gw, gh = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    return np.concatenate([one_d(dim // 2, gw), one_d(dim // 2, gh)], axis=1)


def test_sincos_matches_mae_formula_on_non_square_grid():
    got = sincos_2d(32, (8, 22)).double().numpy()
    np.testing.assert_allclose(got, _mae_sincos_numpy(32, 8, 22), atol=1e-6)


def test_decoder_shapes_and_positions_matter():
    cfg = CameraConfig.tiny()
    dec = PixelDecoder(cfg)
    grid = torch.randn(2, cfg.out_dim, 2, 6)
    pred = dec(grid)
    assert pred.shape == (2, 12, 32 * 32 * 3)
    # identical features at every cell: different outputs per cell only through the positions
    flat = dec(torch.ones(1, cfg.out_dim, 2, 6))
    assert not torch.allclose(flat[0, 0], flat[0, 7])


def test_patchify_order_and_roundtrip():
    imgs = torch.randn(2, 3, 64, 96)
    p = patchify(imgs, 32)
    assert p.shape == (2, 6, 32 * 32 * 3)
    # brute force: cell (r, c), pixel (i, j), channel k sits at ((i·32 + j)·3 + k)
    n, r, c, i, j, k = 1, 1, 2, 5, 17, 2
    assert p[n, r * 3 + c, (i * 32 + j) * 3 + k] == imgs[n, k, r * 32 + i, c * 32 + j]
    assert torch.equal(unpatchify(p, (2, 3), 32), imgs)


def test_norm_pix_target_uses_unbiased_var():
    t = torch.randn(2, 5, 48) * 3 + 1
    got = norm_pix_target(t, 1e-6)
    mean, var = t.mean(-1, keepdim=True), t.var(-1, keepdim=True, unbiased=True)
    torch.testing.assert_close(got, (t - mean) / torch.sqrt(var + 1e-6))
    torch.testing.assert_close(got.var(-1, unbiased=True), torch.ones(2, 5), rtol=1e-4, atol=1e-4)


def test_loss_counts_removed_patches_only():
    pred, target = torch.zeros(2, 4, 6), torch.zeros(2, 4, 6)
    mask = torch.tensor([[True, False, False, True], [False, True, False, False]])
    target[~mask] = 100.0  # visible patches are wrong but must not count
    target[0, 0] = 1.0
    target[0, 3] = 2.0
    target[1, 1] = 3.0
    assert float(masked_patch_mse(pred, target, mask)) == pytest.approx((1 + 4 + 9) / 3)
    with pytest.raises(ValueError, match="no removed patch"):
        masked_patch_mse(pred, target, torch.zeros(2, 4, dtype=torch.bool))


def test_camera_loss_is_zero_for_the_exact_norm_pix_prediction():
    imgs = torch.randn(3, 3, 64, 64)
    mask = torch.tensor([[True, False, True, False]] * 3)
    perfect = norm_pix_target(patchify(imgs, 32))
    assert float(camera_reconstruction_loss(perfect, imgs, mask, 32)) == pytest.approx(0.0, abs=1e-10)
    assert float(camera_reconstruction_loss(torch.zeros_like(perfect), imgs, mask, 32)) == pytest.approx(
        1.0 - 1.0 / (32 * 32 * 3), rel=1e-5
    )


def test_paper_decoder_widths():
    dec = PixelDecoder(CameraConfig.paper())
    shapes = {name: tuple(p.shape) for name, p in dec.named_parameters()}
    assert shapes["embed.weight"] == (512, 768) and len(dec.blocks) == 1
    assert dec.blocks[0].attn.num_heads == 16
    assert shapes["blocks.0.attn.qkv.weight"] == (1536, 512)
    assert shapes["blocks.0.mlp.fc1.weight"] == (2048, 512) and shapes["blocks.0.mlp.fc2.weight"] == (512, 2048)
    assert shapes["pred.weight"] == (32 * 32 * 3, 512)
    assert not any("pos" in name for name in shapes)  # fixed sin-cos positions, not learned
