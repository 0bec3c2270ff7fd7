"""GeneralizedLSSFPN: the official top-down wiring (against a functional re-computation from its own weights),
output shape and stride, parameter count by hand, every parameter gets a gradient."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from unim2ae.downstream.camera.fpn import GeneralizedLSSFPN


def _block(x: torch.Tensor, seq: torch.nn.Sequential) -> torch.Tensor:
    conv, bn = seq[0], seq[1]
    assert conv.bias is None
    y = F.conv2d(x, conv.weight, padding=conv.padding)
    y = (y - bn.running_mean[:, None, None]) / torch.sqrt(bn.running_var[:, None, None] + bn.eps)
    return torch.relu(y * bn.weight[:, None, None] + bn.bias[:, None, None])


def swin_like(n=2, c=(12, 24, 48), hw=(8, 22)):
    h, w = hw
    return [torch.randn(n, c[0], h, w), torch.randn(n, c[1], h // 2, w // 2), torch.randn(n, c[2], h // 4, w // 4)]


def test_matches_the_official_wiring():
    torch.manual_seed(0)
    fpn = GeneralizedLSSFPN((12, 24, 48), 16)
    for m in fpn.modules():  # non-trivial BN statistics and affine
        if isinstance(m, torch.nn.BatchNorm2d):
            m.running_mean.uniform_(-0.5, 0.5), m.running_var.uniform_(0.5, 2.0)
            m.weight.data.uniform_(0.5, 1.5), m.bias.data.uniform_(-0.5, 0.5)
    fpn.eval()
    s8, s16, s32 = swin_like()
    up = lambda x, ref: F.interpolate(x, size=ref.shape[-2:], mode="bilinear", align_corners=False)  # noqa: E731
    l1 = _block(_block(torch.cat([s16, up(s32, s16)], 1), fpn.lateral[1]), fpn.fpn[1])
    l0 = _block(_block(torch.cat([s8, up(l1, s8)], 1), fpn.lateral[0]), fpn.fpn[0])
    got = fpn([s8, s16, s32])
    assert got.shape == (2, 16, 8, 22)
    torch.testing.assert_close(got, l0, atol=1e-5, rtol=1e-5)
    # align_corners=True would give different numbers: the mode is really the official one
    l1_ac = F.interpolate(s32, size=s16.shape[-2:], mode="bilinear", align_corners=True)
    assert not torch.allclose(l1_ac, up(s32, s16))


def test_paper_parameter_count_and_gradients():
    fpn = GeneralizedLSSFPN((192, 384, 768), 256)
    # lat1 1x1 (384 + 768) -> 256, lat0 1x1 (192 + 256) -> 256, two 3x3 256 -> 256; no conv bias; BN 2 x 256 each
    want = 1152 * 256 + 448 * 256 + 2 * 256 * 256 * 9 + 4 * 512
    assert sum(p.numel() for p in fpn.parameters()) == want
    small = GeneralizedLSSFPN((12, 24, 48), 16)
    small([f.requires_grad_(True) for f in swin_like()]).square().mean().backward()
    assert all(p.grad is not None and bool(p.grad.abs().sum() > 0) for p in small.parameters())


def test_bad_inputs_raise():
    fpn = GeneralizedLSSFPN((12, 24, 48), 16)
    with pytest.raises(ValueError, match="level 1"):
        fpn([torch.randn(1, 12, 8, 8), torch.randn(1, 25, 4, 4), torch.randn(1, 48, 2, 2)])
    with pytest.raises(ValueError, match="3 feature maps"):
        fpn(swin_like()[:2])
