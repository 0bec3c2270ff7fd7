"""The LiDAR encoder's precision under CPU bf16 autocast: the raw-coordinate layer of the VFE runs in fp32."""

from __future__ import annotations

import torch

from unim2ae.geometry.voxel_grid import VoxelGrid
from unim2ae.models.lidar.vfe import DynamicVFE
from unim2ae.ops.voxelize import voxelize

FAR = VoxelGrid((-64.0, -64.0, -5.0, 64.0, 64.0, 3.0), (0.5, 0.5, 4.0))


def _far_points(n: int = 400) -> torch.Tensor:
    """Points 32-64 m away, where bf16 steps 0.25 m."""
    g = torch.Generator().manual_seed(0)
    r = 32.0 + 31.9 * torch.rand(n, generator=g)
    a = 2 * torch.pi * torch.rand(n, generator=g)
    xyz = torch.stack([r * a.cos(), r * a.sin(), -4.9 + 7.8 * torch.rand(n, generator=g)], 1)
    return torch.cat([xyz, torch.rand(n, 2, generator=g)], 1)


def test_vfe_first_layer_is_fp32_under_bf16_autocast():
    pts = _far_points()
    vox = voxelize(pts, torch.zeros(len(pts), dtype=torch.long), FAR)
    vfe = DynamicVFE(FAR, 5, (16, 32)).eval()
    first = vfe.vfe_layers[0]
    got = {}
    first.register_forward_hook(lambda m, i, o: got.__setitem__("out", o))
    with torch.no_grad():
        ref = first(vfe(pts, vox)[1])
        got.clear()
        with torch.autocast("cpu", dtype=torch.bfloat16):
            feats, decorated = vfe(pts, vox)
            low = first[0](decorated)  # what a bf16 first layer would compute
        exact = first[0](decorated)
    assert decorated.dtype == got["out"].dtype == torch.float32
    torch.testing.assert_close(got["out"], ref, rtol=1e-5, atol=1e-5)
    # the layer being fp32 is what keeps it exact: the same Linear in bf16 is off by far more
    err_low = float((low.float() - exact).abs().max())
    assert err_low > 100 * float((got["out"] - ref).abs().max()) and err_low > 1e-3
    assert feats.dtype == torch.bfloat16 and torch.isfinite(feats.float()).all()  # later layers: autocast
