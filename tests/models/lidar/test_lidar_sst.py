"""SST window layouts, locality, permutation equivariance, decoder token placement."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from unim2ae.models.lidar.config import LidarConfig
from unim2ae.models.lidar.masking import build_masking
from unim2ae.models.lidar.sst import SSTDecoder, SSTEncoder, SSTLayer, sst_window_layouts
from unim2ae.ops.pos_embed import window_sine_embed

CFG = dataclasses.replace(
    LidarConfig.tiny(), point_cloud_range=(-10.0, -10.0, -5.0, 10.0, 10.0, 3.0), encoder_blocks=2, decoder_blocks=1
)  # 40 x 40 x 2, windows 8 x 8 x 1, shift (4, 4, 0)


def _coords(n=400, B=2, seed=0):
    g = torch.Generator().manual_seed(seed)
    grid = CFG.grid
    cells = torch.randperm(B * grid.num_cells, generator=g)[:n]
    return grid.unlinear_index(cells)


def test_layouts_windows_and_positions():
    c = _coords()
    X, Y, Z = CFG.grid.grid_size
    lay0, lay1 = sst_window_layouts(c, (X, Y, Z), (8, 8, 1), (4, 4, 0), (8, 16, 32, 64), 32)
    for lay, off in ((lay0, 0), (lay1, 4)):
        plan = lay.plan
        seen = torch.cat([b.token_index[b.token_index >= 0] for b in plan.buckets])
        assert torch.equal(torch.sort(seen).values, torch.arange(len(c)))
        for b in plan.buckets:
            for row in b.token_index:
                t = c[row[row >= 0]]
                # one sample, one z slice, one 8 x 8 window (with the shift offset)
                assert len(torch.unique(t[:, 0])) == 1 and len(torch.unique(t[:, 1])) == 1
                assert len(torch.unique((t[:, 2] + off) // 8)) == 1 and len(torch.unique((t[:, 3] + off) // 8)) == 1
        pos_xyz = torch.stack([(c[:, 3] + off) % 8, (c[:, 2] + off) % 8, torch.zeros_like(c[:, 0])], 1)
        torch.testing.assert_close(lay.pos, window_sine_embed(pos_xyz, (8, 8, 1), 32))


def test_encoder_is_permutation_equivariant_and_window_local():
    enc = SSTEncoder(CFG).eval()
    c = _coords()
    x = torch.randn(len(c), CFG.d_model)
    perm = torch.randperm(len(c))
    with torch.no_grad():
        out = enc(x, c)
        out_p = enc(x[perm], c[perm])
    torch.testing.assert_close(out_p, out[perm], rtol=1e-5, atol=1e-5)
    # the other sample never influences sample 0
    keep = c[:, 0] == 0
    with torch.no_grad():
        out0 = enc(x[keep], c[keep])
    torch.testing.assert_close(out0, out[keep], rtol=1e-5, atol=1e-5)


def test_decoder_places_encoder_tokens_and_mask_token():
    c = _coords()
    m = build_masking(c, CFG.grid, 2, 0.7, 0.1, generator=torch.Generator().manual_seed(0))
    dec = SSTDecoder(dataclasses.replace(CFG, decoder_blocks=0))  # no blocks: see the input tokens
    enc_tokens = torch.randn(int(m.visible.sum()), CFG.d_model)
    out = dec(enc_tokens, m)
    assert out.shape == (m.coords_bzyx.shape[0], CFG.d_model)
    torch.testing.assert_close(out[m.visible], enc_tokens)
    assert torch.equal(out[~m.visible], dec.mask_token.expand(int((~m.visible).sum()), -1))


def test_paper_shapes_and_init():
    cfg = LidarConfig.paper()
    enc, dec = SSTEncoder(cfg), SSTDecoder(cfg)
    assert len(enc.blocks) == 8 and len(dec.blocks) == 6
    layer = enc.blocks[0].layers[0]
    assert layer.self_attn.in_proj_weight.shape == (384, 128) and layer.linear1.weight.shape == (256, 128)
    assert 0.01 < float(dec.mask_token.detach().std()) < 0.04
    # xavier-uniform bound sqrt(6 / (fan_in + fan_out))
    w = layer.linear1.weight.detach()
    assert float(w.abs().max()) <= (6 / (128 + 256)) ** 0.5 + 1e-6


@pytest.mark.slow
def test_sst_block_gradcheck_float64():
    c = _coords(n=40, B=1, seed=4)
    cfg = dataclasses.replace(CFG, d_model=8, num_heads=2, ffn_dim=8, vfe_channels=(8, 8))
    enc = SSTEncoder(dataclasses.replace(cfg, encoder_blocks=1)).double()
    x = torch.randn(len(c), 8, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda t: enc(t, c), (x,), atol=1e-6)


def test_dropout_only_in_training():
    c = _coords(n=100, seed=5)
    enc = SSTEncoder(dataclasses.replace(CFG, dropout=0.5))
    x = torch.randn(len(c), CFG.d_model)
    enc.eval()
    with torch.no_grad():
        assert torch.equal(enc(x, c), enc(x, c))
    enc.train()
    with torch.no_grad():
        assert not torch.allclose(enc(x, c), enc(x, c))


def test_layer_is_post_norm_with_position_on_queries_and_keys_only():
    """One window holding every token: an SST layer equals torch's MultiheadAttention with the same
    weights, q = k = x + pos, v = x, then post-norm residuals and a GELU FFN."""
    g = torch.Generator().manual_seed(6)
    cells = torch.randperm(64, generator=g)[:20]  # 20 cells of the first 8 x 8 window, z = 0
    c = torch.stack([torch.zeros_like(cells), torch.zeros_like(cells), cells // 8, cells % 8], 1)
    lay0, _ = sst_window_layouts(c, CFG.grid.grid_size, CFG.window_shape, CFG.window_shift, CFG.buckets, CFG.d_model)
    assert lay0.plan.num_windows == 1
    layer = SSTLayer(CFG.d_model, CFG.num_heads, CFG.ffn_dim).eval()
    with torch.no_grad():
        for p in layer.parameters():
            p.normal_(std=0.3)
    mha = torch.nn.MultiheadAttention(CFG.d_model, CFG.num_heads, batch_first=True).eval()
    mha.load_state_dict(layer.self_attn.state_dict())
    x = torch.randn(len(c), CFG.d_model, generator=g)
    with torch.no_grad():
        qk = (x + lay0.pos)[None]
        h = layer.norm1(x + mha(qk, qk, x[None], need_weights=False)[0][0])
        want = layer.norm2(h + layer.linear2(torch.nn.functional.gelu(layer.linear1(h))))
        torch.testing.assert_close(layer(x, lay0), want, rtol=1e-5, atol=1e-5)
