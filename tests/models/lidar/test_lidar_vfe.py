"""DynamicVFE against a per-voxel loop."""

from __future__ import annotations

import torch

from unim2ae.geometry.voxel_grid import VoxelGrid
from unim2ae.models.lidar.vfe import DynamicVFE, point_decorations
from unim2ae.ops.voxelize import voxelize

GRID = VoxelGrid((-2.0, -2.0, -1.0, 2.0, 2.0, 1.0), (1.0, 1.0, 2.0))


def _cloud(n=120, seed=0):
    g = torch.Generator().manual_seed(seed)
    xyz = torch.rand(n, 3, generator=g) * torch.tensor([4.0, 4.0, 2.0]) - torch.tensor([2.0, 2.0, 1.0])
    pts = torch.cat([xyz, torch.rand(n, 2, generator=g)], 1)
    return pts, torch.randint(0, 2, (n,), generator=g)


def test_decorations_match_loop():
    pts, b = _cloud()
    vox = voxelize(pts, b, GRID)
    dec = point_decorations(pts, vox, GRID)
    assert dec.shape == (len(pts), 11)
    for i in range(len(pts)):
        same = vox.point2voxel == vox.point2voxel[i]
        mean = pts[same, :3].mean(0)
        c = vox.point_coords_bzyx[i]
        centre = (torch.tensor([c[3], c[2], c[1]]).float() + 0.5) * torch.tensor(GRID.voxel_size) + torch.tensor(
            GRID.min_xyz
        )
        torch.testing.assert_close(dec[i, :5], pts[i])
        torch.testing.assert_close(dec[i, 5:8], pts[i, :3] - mean)
        torch.testing.assert_close(dec[i, 8:], pts[i, :3] - centre)


def test_vfe_matches_loop_and_shapes():
    pts, b = _cloud()
    vox = voxelize(pts, b, GRID)
    vfe = DynamicVFE(GRID, 5, (8, 16)).eval()
    with torch.no_grad():
        for m in vfe.modules():
            if isinstance(m, torch.nn.BatchNorm1d):
                m.running_mean.uniform_(-0.5, 0.5)
                m.running_var.uniform_(0.5, 2.0)
        feats, dec = vfe(pts, vox)
        assert feats.shape == (vox.num_voxels, 16)
        l1, l2 = vfe.vfe_layers
        h = l1(dec)
        want = []
        for v in range(vox.num_voxels):
            sel = vox.point2voxel == v
            vmax = h[sel].max(0).values
            h2 = l2(torch.cat([h[sel], vmax.expand(int(sel.sum()), -1)], 1))
            want.append(h2.max(0).values)
        torch.testing.assert_close(feats, torch.stack(want))
    # official widths: 11 -> 64, (64 + 64) -> 128, no bias, BN eps 1e-3 momentum 0.01
    paper = DynamicVFE(GRID)
    shapes = [tuple(p.shape) for n, p in paper.named_parameters() if n.endswith("0.weight")]
    assert shapes == [(64, 11), (128, 128)]
    assert all(m.eps == 1e-3 and m.momentum == 0.01 for m in paper.modules() if isinstance(m, torch.nn.BatchNorm1d))


def test_backward_is_bit_identical_with_two_threads():
    # many points per voxel: a gather whose backward accumulates in thread order would differ run to run
    pts, b = _cloud(n=30000, seed=3)
    vox = voxelize(pts, b, GRID)
    vfe = DynamicVFE(GRID, 5, (16, 32))
    threads = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        grads = []
        for _ in range(4):
            vfe.zero_grad()
            feats, _ = vfe(pts, vox)
            feats.square().mean().backward()
            grads.append([p.grad.clone() for p in vfe.parameters()])
    finally:
        torch.set_num_threads(threads)
    for g in grads[1:]:
        assert all(torch.equal(a, b) for a, b in zip(grads[0], g))
