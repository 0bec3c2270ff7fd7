"""Masked Swin: parity with a plain dense Swin, no leakage, own-block merging, gradients."""

from __future__ import annotations

from dataclasses import replace

import pytest
import torch
import torch.nn.functional as F

from unim2ae.models.camera.config import CameraConfig
from unim2ae.models.camera.masking import random_grid_mask, upsample_mask
from unim2ae.models.camera.swin import MaskedSwin, merge_children, stage_window

# ---- a plain dense Swin over the same parameters (standard window partition, written here) -------------


def _dense_attention(attn, x, valid, ws, shift, table_w):
    """x (N, h, w, C) normed; valid (N, h, w) bool (keys that exist). Non-cyclic shift: pad
    ``(ws - shift) % ws`` before, partition into ws×ws windows, mask padded/removed keys."""
    n, h, w, c = x.shape
    heads = attn.num_heads
    before = (ws - shift) % ws
    ph, pw = -(-(h + before) // ws) * ws, -(-(w + before) // ws) * ws
    xp = F.pad(x, (0, 0, before, pw - w - before, before, ph - h - before))
    vp = F.pad(valid, (before, pw - w - before, before, ph - h - before), value=False)
    nh, nw = ph // ws, pw // ws
    win = xp.view(n, nh, ws, nw, ws, c).permute(0, 1, 3, 2, 4, 5).reshape(-1, ws * ws, c)
    vwin = vp.view(n, nh, ws, nw, ws).permute(0, 1, 3, 2, 4).reshape(-1, ws * ws)
    qkv = attn.qkv(win).view(win.shape[0], ws * ws, 3, heads, c // heads).permute(2, 0, 3, 1, 4)
    q, k, v = qkv[0], qkv[1], qkv[2]
    logits = q @ k.transpose(-1, -2) / (c // heads) ** 0.5
    # standard Swin relative position index inside a ws×ws window, into a (2·table_w − 1)² table
    yy, xx = torch.meshgrid(torch.arange(ws), torch.arange(ws), indexing="ij")
    yy, xx = yy.flatten(), xx.flatten()
    index = (yy[:, None] - yy[None] + table_w - 1) * (2 * table_w - 1) + (xx[:, None] - xx[None] + table_w - 1)
    logits = logits + attn.relative_position_bias_table[index].permute(2, 0, 1)[None]
    logits = logits.masked_fill(~vwin[:, None, None, :], float("-inf"))
    prob = torch.softmax(logits, dim=-1).nan_to_num(0.0)  # windows without any key: rows of zeros
    out = (prob @ v).transpose(1, 2).reshape(-1, ws * ws, c)
    out = attn.proj(out).view(n, nh, nw, ws, ws, c).permute(0, 1, 3, 2, 4, 5).reshape(n, ph, pw, c)
    return out[:, before : before + h, before : before + w]


def dense_swin(model: MaskedSwin, imgs: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
    """Dense Swin on the full image; with ``mask`` removed tokens are no keys (visible outputs only
    are meaningful). Returns the final grid (N, h·w, C) after the final LN."""
    cfg = model.cfg
    pe = model.patch_embed
    x = F.conv2d(imgs, pe.proj.weight, pe.proj.bias, stride=cfg.patch_size).permute(0, 2, 3, 1)
    x = pe.norm(x)
    n, h, w, _ = x.shape
    grid32 = (imgs.shape[2] // cfg.stride, imgs.shape[3] // cfg.stride)
    if mask is None:
        mask = torch.zeros(n, grid32[0] * grid32[1], dtype=torch.bool)
    for i, stage in enumerate(model.layers):
        valid = ~upsample_mask(mask, grid32, 2 ** (cfg.num_stages - 1 - i))
        for j, block in enumerate(stage.blocks):
            ws, shift = stage_window((h, w), cfg.window_size, cfg.window_size // 2 if j % 2 else 0)
            x = x + _dense_attention(block.attn, block.norm1(x), valid, ws, shift, cfg.window_size)
            x = x + block.mlp(block.norm2(x))
        if stage.downsample is not None:
            x = torch.cat([x[:, 0::2, 0::2], x[:, 1::2, 0::2], x[:, 0::2, 1::2], x[:, 1::2, 1::2]], dim=-1)
            x = stage.downsample.reduction(stage.downsample.norm(x))
            h, w = h // 2, w // 2
    return model.norm(x).reshape(n, h * w, -1)


def _model(**kw) -> MaskedSwin:
    cfg = replace(CameraConfig.tiny(), embed_dim=8, depths=(2, 2, 2, 2), num_heads=(1, 2, 2, 4), **kw)
    model = MaskedSwin(cfg).double()
    with torch.no_grad():  # non-trivial biases so any mis-indexing shows
        for m in model.modules():
            if isinstance(m, torch.nn.LayerNorm):
                m.weight.uniform_(0.5, 1.5)
                m.bias.normal_(std=0.1)
        for blk in (b for s in model.layers for b in s.blocks):
            blk.attn.relative_position_bias_table.normal_(std=1.0)
    return model


# window 3 on 64×224: stage grids 16×56, 8×28, 4×14 (partial windows, shift 1), 2×7 (one 2×2 window)
@pytest.mark.parametrize(("window", "hw"), [(3, (64, 224)), (7, (256, 704))])
def test_unmasked_equals_dense_swin(window, hw):
    model = _model(window_size=window)
    imgs = torch.randn(2 if window == 3 else 1, 3, *hw, dtype=torch.float64)
    enc = model(imgs)
    assert enc.grid_hw == (hw[0] // 32, hw[1] // 32)
    assert enc.tokens.shape == (imgs.shape[0], enc.grid_hw[0] * enc.grid_hw[1], model.cfg.out_dim)
    torch.testing.assert_close(enc.tokens, dense_swin(model, imgs), rtol=1e-9, atol=1e-9)


def test_masked_equals_dense_swin_on_visible_cells():
    model = _model(window_size=3)
    imgs = torch.randn(3, 3, 64, 224, dtype=torch.float64)
    mask = random_grid_mask(3, (2, 7), 0.5, generator=torch.Generator().manual_seed(1))
    enc = model(imgs, mask)
    dense = dense_swin(model, imgs, mask)[~mask].view(3, 7, -1)
    assert enc.tokens.shape == (3, 7, model.cfg.out_dim)
    torch.testing.assert_close(enc.tokens, dense, rtol=1e-9, atol=1e-9)
    # gradients of every parameter agree too
    probe = torch.randn_like(dense)
    sparse_grads = torch.autograd.grad((enc.tokens * probe).sum(), list(model.parameters()))
    dense_grads = torch.autograd.grad((dense * probe).sum(), list(model.parameters()))
    for (name, _), a, b in zip(model.named_parameters(), sparse_grads, dense_grads):
        torch.testing.assert_close(a, b, rtol=1e-8, atol=1e-9, msg=name)


def test_no_leakage_from_masked_pixels():
    model = _model(window_size=3)
    imgs = torch.randn(2, 3, 64, 224, dtype=torch.float64)
    mask = random_grid_mask(2, (2, 7), 0.75, generator=torch.Generator().manual_seed(2))
    pixel_removed = upsample_mask(mask, (2, 7), 32)[:, None].expand_as(imgs)
    changed = torch.where(pixel_removed, torch.randn_like(imgs) * 10, imgs)
    a, b = model(imgs, mask), model(changed, mask)
    assert torch.equal(a.tokens, b.tokens)
    # and the test can fail: touching one visible pixel does change the output
    touched = imgs.clone()
    touched.view(-1)[torch.nonzero(~pixel_removed.reshape(-1))[0]] += 1.0
    assert not torch.equal(model(touched, mask).tokens, a.tokens)


def test_merge_children_takes_each_own_block_on_non_square_grid():
    h, w = 6, 10  # rows != cols: the official key r·H + c would mix blocks here
    keep = torch.zeros(2, h // 2, w // 2, dtype=torch.bool)
    keep[0, 0, 1] = keep[0, 2, 4] = keep[0, 1, 0] = True
    keep[1, 1, 3] = keep[1, 0, 0] = True
    vis = keep.repeat_interleave(2, 1).repeat_interleave(2, 2)
    coords = torch.nonzero(vis)  # (L, 3) raster order
    feats = coords.double()  # coordinate-encoded tokens: the feature is the token's own (n, y, x)
    nxt, children = merge_children(coords, 2, (h, w))
    assert torch.equal(nxt, torch.nonzero(keep))
    got = feats[children]  # (L', 4, 3)
    for (n, Y, X), kids in zip(nxt.tolist(), got.tolist()):
        assert kids == [[n, 2 * Y, 2 * X], [n, 2 * Y + 1, 2 * X], [n, 2 * Y, 2 * X + 1], [n, 2 * Y + 1, 2 * X + 1]]


def test_merge_children_rejects_partial_blocks():
    vis = torch.zeros(1, 4, 4, dtype=torch.bool)
    vis[0, 0, 0] = vis[0, 0, 1] = vis[0, 1, 0] = True
    with pytest.raises(ValueError, match="2×2"):
        merge_children(torch.nonzero(vis), 1, (4, 4))


def test_stage_window_rule():
    assert stage_window((64, 176), 7, 3) == (7, 3)
    assert stage_window((8, 22), 7, 3) == (7, 3)
    assert stage_window((7, 22), 7, 3) == (7, 0)
    assert stage_window((2, 6), 4, 2) == (2, 0)


def test_every_parameter_gets_a_gradient():
    cfg = replace(CameraConfig.tiny(), depths=(2, 2, 2, 2))
    model = MaskedSwin(cfg)
    imgs = torch.randn(2, 3, 128, 192)
    mask = random_grid_mask(2, model.grid_hw((128, 192)), cfg.mask_ratio, generator=torch.Generator().manual_seed(0))
    model(imgs, mask).tokens.square().sum().backward()
    for name, p in model.named_parameters():
        assert p.grad is not None and p.grad.abs().sum() > 0, name


def test_activation_checkpointing_gives_the_same_gradients():
    cfg = CameraConfig.tiny()
    model = MaskedSwin(cfg).train()
    imgs = torch.randn(2, 3, 64, 128)
    mask = random_grid_mask(2, (2, 4), 0.5, generator=torch.Generator().manual_seed(0))
    model(imgs, mask).tokens.square().sum().backward()
    ref = [p.grad.clone() for p in model.parameters()]
    model.zero_grad()
    ckpt = MaskedSwin(replace(CameraConfig.tiny(), checkpoint=True)).train()
    ckpt.load_state_dict(model.state_dict())
    ckpt(imgs, mask).tokens.square().sum().backward()
    for r, p in zip(ref, ckpt.parameters()):
        torch.testing.assert_close(p.grad, r)


def test_bad_inputs_are_rejected():
    model = MaskedSwin(CameraConfig.tiny())
    with pytest.raises(ValueError, match="divisible"):
        model(torch.randn(1, 3, 64, 100))
    with pytest.raises(ValueError, match="same non-zero number"):
        mask = torch.zeros(2, 8, dtype=torch.bool)
        mask[0, 0] = True
        model(torch.randn(2, 3, 64, 128), mask)


def test_paper_preset_is_swin_t():
    model = MaskedSwin(CameraConfig.paper())
    # Swin-T without its 1000-class head has 27 519 354 parameters
    assert sum(p.numel() for p in model.parameters()) == 27_519_354
    assert model.cfg.out_dim == 768 and model.cfg.stride == 32


def test_paper_preset_on_a_256x704_camera_gives_44_visible_768_d_tokens():
    model = MaskedSwin(CameraConfig.paper()).eval()
    mask = random_grid_mask(1, (8, 22), 0.75, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        enc = model(torch.randn(1, 3, 256, 704), mask)
    assert enc.grid_hw == (8, 22) and enc.tokens.shape == (1, 44, 768) and torch.equal(enc.mask, mask)
    assert bool(torch.isfinite(enc.tokens).all())
    norms = [m for m in model.modules() if isinstance(m, torch.nn.LayerNorm)]
    assert len(norms) == 2 + 2 * 12 + 3 and all(m.eps == 1e-6 for m in norms)  # embed, final, blocks, merges


def test_multi_scale_features_dense_shapes_values_and_names():
    """``out_stages`` (mmdet's out_indices) returns each stage's pre-merging map; the last is the final tokens."""
    torch.manual_seed(0)
    cfg = replace(CameraConfig.tiny(), out_stages=(1, 2, 3))
    model = MaskedSwin(cfg).eval()
    plain = MaskedSwin(CameraConfig.tiny()).eval()
    plain.load_state_dict({k: v for k, v in model.state_dict().items() if not k.startswith(("norm1.", "norm2."))})
    names = {n for n, _ in model.named_parameters()} - {n for n, _ in plain.named_parameters()}
    assert names == {"norm1.weight", "norm1.bias", "norm2.weight", "norm2.bias"}  # mmdet norm3 is `norm`
    assert model.out_norm(3) is model.norm
    for m in (model.norm1, model.norm2):  # non-trivial affine so the test sees which norm ran
        torch.nn.init.normal_(m.weight)
        torch.nn.init.normal_(m.bias)
    imgs = torch.randn(2, 3, 64, 128)
    captured = {}
    for i in (1, 2):  # the stage output before its downsample, captured at the PatchMerging input
        model.layers[i].downsample.register_forward_hook(lambda m, a, o, i=i: captured.__setitem__(i, a[0]))
    with torch.no_grad():
        enc = model(imgs)
        base = plain(imgs)
    assert [tuple(f.shape) for f in enc.features] == [(2, 32, 8, 16), (2, 64, 4, 8), (2, 128, 2, 4)]
    assert plain(imgs).features == ()
    torch.testing.assert_close(enc.tokens, base.tokens)  # the extra norms change nothing else
    last = enc.features[-1].flatten(2).transpose(1, 2)  # (N, h*w, C) raster order
    torch.testing.assert_close(last, enc.tokens)
    for k, i in enumerate((1, 2)):
        h, w = enc.features[k].shape[-2:]
        want = model.out_norm(i)(captured[i]).view(2, h, w, -1).permute(0, 3, 1, 2)
        torch.testing.assert_close(enc.features[k], want)
    # masked: removed cells are zero at every scale, visible ones equal the unmasked maps' layout
    mask = random_grid_mask(2, (2, 4), 0.5, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        menc = model(imgs, mask)
    for f in menc.features:
        factor = f.shape[-1] // 4
        removed = upsample_mask(mask, (2, 4), factor).view(2, 1, *f.shape[-2:])
        assert bool((f * removed == 0).all()) and bool((f[~removed.expand_as(f)] != 0).all())
    with pytest.raises(ValueError, match="out_stages"):
        CameraConfig(out_stages=(3, 1))
    with pytest.raises(ValueError, match="out_stages"):
        CameraConfig(out_stages=(4,))
