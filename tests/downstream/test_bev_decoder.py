"""BEV decoder: token scatter layout (x-major), SECOND + SECONDFPN shapes and official parameter counts, gradients."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from unim2ae import debug
from unim2ae.downstream.bev import (
    SECONDFPN,
    AttachedConvs,
    BEVDecoder,
    BEVDecoderConfig,
    tokens_to_bev,
    tokens_to_volume,
)


def _n_params(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def _bn(c: int) -> int:
    return 2 * c


def test_tokens_to_bev_is_x_major_on_a_non_square_grid():
    X, Y = 5, 3
    coords_bzyx = torch.tensor([[0, 0, 2, 4], [1, 0, 0, 1], [1, 0, 1, 0]])  # (b, z, y, x)
    feats = torch.arange(6, dtype=torch.float32).view(3, 2) + 1
    bev = tokens_to_bev(feats, coords_bzyx, (X, Y, 1), batch_size=2)
    assert bev.shape == (2, 2, X, Y)
    expected = torch.zeros(2, 2, X, Y)
    for (b, _, y, x), f in zip(coords_bzyx.tolist(), feats):
        expected[b, :, x, y] = f
    assert torch.equal(bev, expected)
    # flat cell index of the x-major map is ix * Y + iy
    assert torch.equal(bev.flatten(2)[0, :, 4 * Y + 2], feats[0])


def test_tokens_to_volume_and_the_bev_form_refuses_z_layers():
    coords_bzyx = torch.tensor([[0, 1, 2, 3]])
    feats = torch.tensor([[7.0, 8.0]])
    vol = tokens_to_volume(feats, coords_bzyx, (4, 3, 2), batch_size=1)
    assert vol.shape == (1, 2, 4, 3, 2) and torch.equal(vol[0, :, 3, 2, 1], feats[0])
    assert float(vol.abs().sum()) == 15.0
    with pytest.raises(ValueError, match="one z layer"):
        tokens_to_bev(feats, coords_bzyx, (4, 3, 2), batch_size=1)
    with debug.checks(), pytest.raises(ValueError, match="outside"):  # a host sync: checked under debug only
        tokens_to_bev(feats, torch.tensor([[0, 0, 3, 4]]), (4, 3, 1), batch_size=1)  # x outside the grid


def test_tokens_to_bev_passes_gradients_to_the_tokens():
    feats = torch.randn(2, 3, requires_grad=True)
    bev = tokens_to_bev(feats, torch.tensor([[0, 0, 0, 0], [0, 0, 1, 1]]), (2, 2, 1), batch_size=1)
    (bev * torch.arange(12.0).view(1, 3, 2, 2)).sum().backward()
    assert torch.equal(feats.grad, torch.tensor([[0.0, 4, 8], [3, 7, 11]]))


def test_attached_convs_official_count_shape_and_dilation():
    convs = AttachedConvs(128)
    assert _n_params(convs) == 3 * (128 * 128 * 9 + _bn(128))
    small = AttachedConvs(4, dims=2).eval()
    with torch.no_grad():  # positive weights and inputs: every ReLU passes, the reach is the receptive field
        for p in small.parameters():
            p.abs_()
    x = torch.rand(1, 4, 15, 15, requires_grad=True)
    out = small(x)
    assert out.shape == x.shape
    out[0, :, 7, 7].sum().backward()
    reach = x.grad.abs().sum(dim=(0, 1)) > 0
    ix, iy = torch.nonzero(reach, as_tuple=True)
    # receptive field radius 1 + 1 + 2 = 4 (the third conv has dilation 2)
    assert int((ix - 7).abs().max()) == 4 and int((iy - 7).abs().max()) == 4
    vol = torch.randn(1, 4, 6, 6, 3)
    assert AttachedConvs(4, dims=3)(vol).shape == vol.shape
    assert _n_params(AttachedConvs(8, dims=3)) == 3 * (8 * 8 * 27 + _bn(8))
    with pytest.raises(ValueError):
        small(vol)
    with pytest.raises(ValueError):
        AttachedConvs(4, num=4)


def test_paper_decoder_official_parameter_count():
    # SECOND (§3.6): stage i = conv3x3 (stride 2) + layer_nums[i] conv3x3, each no bias + BN
    second = 0
    for cin, cout, n in ((128, 64, 3), (64, 128, 5), (128, 256, 5)):
        second += cin * cout * 9 + _bn(cout) + n * (cout * cout * 9 + _bn(cout))
    # SECONDFPN: Conv2d(64,128,k2,s2), Conv2d(128,128,k1), ConvTranspose2d(256,128,k2,s2), no bias, each + BN
    fpn = 64 * 128 * 4 + 128 * 128 * 1 + 256 * 128 * 4 + 3 * _bn(128)
    dec = BEVDecoder(BEVDecoderConfig.paper())
    assert _n_params(dec.backbone) == second == 4_244_480
    assert _n_params(dec.neck) == fpn == 180_992
    assert _n_params(dec) == second + fpn


def test_paper_decoder_shape_arithmetic():
    cfg = BEVDecoderConfig.paper()
    assert cfg.out_size_factor == 4 and cfg.out_channels_total == 384
    dec = BEVDecoder(cfg).eval()
    # 720 x 720 -> 180 x 180 in the real run; the same strides on a small non-square map
    with torch.no_grad():
        out = dec(torch.randn(1, 128, 48, 40))
    assert out.shape == (1, 384, 12, 10)
    stages = dec.backbone(torch.randn(1, 128, 48, 40))
    assert [tuple(s.shape[1:]) for s in stages] == [(64, 24, 20), (128, 12, 10), (256, 6, 5)]
    with pytest.raises(ValueError, match="multiples"):
        dec(torch.randn(1, 128, 44, 40))
    with pytest.raises(ValueError):
        dec(torch.randn(1, 64, 48, 40))


def test_fpn_stride_choice():
    fpn = SECONDFPN((4, 6, 8), (5, 5, 5), (0.5, 1, 2))
    first = [d[0] for d in fpn.deblocks]
    assert isinstance(first[0], nn.Conv2d) and first[0].kernel_size == (2, 2) and first[0].stride == (2, 2)
    assert isinstance(first[1], nn.Conv2d) and first[1].kernel_size == (1, 1)
    assert isinstance(first[2], nn.ConvTranspose2d) and first[2].stride == (2, 2)
    assert all(m.bias is None for m in first)
    out = fpn([torch.randn(2, 4, 16, 8), torch.randn(2, 6, 8, 4), torch.randn(2, 8, 4, 2)])
    assert out.shape == (2, 15, 8, 4)


def test_config_rejects_stages_that_do_not_meet():
    with pytest.raises(ValueError, match="one resolution"):
        BEVDecoderConfig(upsample_strides=(1, 1, 2))
    with pytest.raises(ValueError, match="length"):
        BEVDecoderConfig(layer_nums=(3, 5))


def test_every_parameter_gets_a_gradient_and_eval_is_deterministic():
    cfg = BEVDecoderConfig.tiny()
    dec = BEVDecoder(cfg)
    x = torch.randn(2, cfg.in_channels, 16, 24)
    out = dec(x)
    assert out.shape == (2, cfg.out_channels_total, 4, 6)
    (out * torch.randn_like(out)).sum().backward()
    missing = [n for n, p in dec.named_parameters() if p.grad is None or not bool(p.grad.abs().sum() > 0)]
    assert missing == []
    dec.eval()
    with torch.no_grad():
        assert torch.equal(dec(x), dec(x))
