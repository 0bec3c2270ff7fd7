"""The fusion detectors' fusers: ConvFuser channel order and shapes; the MMIM path (volume deblocks -> the
pre-training MMIM -> deblock_fusion): shapes, gradients and the official parameter counts."""

from __future__ import annotations

import pytest
import torch

from unim2ae.downstream.fuser import ConvFuser, DeblockFusion, VolumeDeblock
from unim2ae.models.fusion.config import FusionConfig
from unim2ae.models.fusion.mmim import MMIM


def test_conv_fuser_concatenates_camera_first():
    torch.manual_seed(0)
    f = ConvFuser(3, 2, 4).eval()
    cam, lid = torch.randn(1, 3, 5, 6), torch.randn(1, 2, 5, 6)
    out = f(cam, lid)
    assert out.shape == (1, 4, 5, 6)
    # the conv's first 3 input channels read the camera: zeroing them removes the camera's influence
    with torch.no_grad():
        f.fuse[0].weight[:, :3] = 0
    torch.testing.assert_close(f(cam, lid), f(torch.randn_like(cam), lid))
    assert sum(p.numel() for p in ConvFuser(80, 128, 128).parameters()) == 208 * 128 * 9 + 2 * 128


def test_mmim_path_shapes_gradients_and_official_counts():
    torch.manual_seed(0)
    fusion = FusionConfig.tiny()
    C = fusion.volume_dim
    deblock_l, deblock_c = VolumeDeblock(8, C, fusion.norm_groups), VolumeDeblock(6, C, fusion.norm_groups)
    mmim, fuse = MMIM(fusion, 2), DeblockFusion(C, 1, 8)
    lid, cam = torch.randn(2, 8, 8, 6, 2, requires_grad=True), torch.randn(2, 6, 8, 6, 2, requires_grad=True)
    vl, vc = deblock_l(lid), deblock_c(cam)
    assert vl.shape == (2, C, 4, 3, 1)
    out = fuse(*mmim([vl, vc]))
    assert out.shape == (2, 8, 8, 6)
    out.square().mean().backward()
    assert lid.grad.abs().sum() > 0 and cam.grad.abs().sum() > 0
    # the official numbers (§6): deblocks Conv3d 128/80 -> 192 + GN; deblock_fusion 384 -> 192 -> 192 -> 128
    count = lambda m: sum(p.numel() for p in m.parameters())  # noqa: E731
    assert count(VolumeDeblock(128, 192, 16)) == 128 * 192 * 27 + 2 * 192
    assert count(VolumeDeblock(80, 192, 16)) == 80 * 192 * 27 + 2 * 192
    fusion_want = (384 * 192 + 2 * 192) + (192 * 192 * 4 + 2 * 192) + (192 * 128 + 2 * 128)
    assert count(DeblockFusion(192, 1, 128)) == fusion_want
    with pytest.raises(ValueError, match="one shape"):
        fuse(vl, vc[..., :0])
