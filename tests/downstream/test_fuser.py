"""The fusion detectors' fusers: ConvFuser channel order and shapes; MMIMFuser shapes, the official parameter
count of its own layers, gradients, and that its MMIM is the pre-training module (export keys load by name)."""

from __future__ import annotations

import dataclasses

import torch

from unim2ae.downstream.fuser import ConvFuser, MMIMFuser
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


def test_mmim_fuser_shapes_gradients_and_official_counts():
    torch.manual_seed(0)
    fusion = dataclasses.replace(FusionConfig.tiny(), mmim=True)
    f = MMIMFuser(fusion, lidar_channels=8, camera_channels=6, out_channels=8, volume_z=2)
    lid, cam = torch.randn(2, 8, 8, 6, 2, requires_grad=True), torch.randn(2, 6, 8, 6, 2, requires_grad=True)
    out = f(lid, cam)
    assert out.shape == (2, 8, 8, 6)
    out.square().mean().backward()
    assert lid.grad.abs().sum() > 0 and cam.grad.abs().sum() > 0
    # the official numbers (§6): deblocks Conv3d 128/80 -> 192 + GN; deblock_fusion 384 -> 192 -> 192 -> 128
    paper = MMIMFuser(FusionConfig.paper(), 128, 80, 128, volume_z=2)
    own = {name: sum(p.numel() for p in m.parameters()) for name, m in paper.named_children()}
    assert own["deblock_lidar"] == 128 * 192 * 27 + 2 * 192
    assert own["deblock_camera"] == 80 * 192 * 27 + 2 * 192
    assert own["deblock_fusion"] == (384 * 192 + 2 * 192) + (192 * 192 * 4 + 2 * 192) + (192 * 128 + 2 * 128)
    # its MMIM is the pre-training module: the same parameter names and shapes as UniM2AE.mmim
    ref = MMIM(FusionConfig.paper(), 2).state_dict()
    assert {k: v.shape for k, v in paper.mmim.state_dict().items()} == {k: v.shape for k, v in ref.items()}
