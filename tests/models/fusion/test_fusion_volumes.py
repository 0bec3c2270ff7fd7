"""Token <-> volume moves, the camera volume's shape, MMIM structure and init, and the fusion config."""

from __future__ import annotations

import math
from dataclasses import replace

import pytest
import torch

from unim2ae.geometry.voxel_grid import VoxelGrid
from unim2ae.models.fusion.camera_volume import CameraToVolume
from unim2ae.models.fusion.config import FusionConfig
from unim2ae.models.fusion.deformable import msda_offset_bias
from unim2ae.models.fusion.lidar_volume import LidarToVolume
from unim2ae.models.fusion.mmim import MMIM, volume_reference_points
from unim2ae.models.fusion.to_tokens import volume_to_voxels
from unim2ae.ops.scatter import scatter_mean_to_volume, scatter_to_volume

GRID = VoxelGrid((-4.0, -4.0, -2.0, 4.0, 4.0, 2.0), (1.0, 1.0, 2.0))  # 8 x 8 x 2
PAPER_GRID = VoxelGrid((-50.0, -50.0, -5.0, 50.0, 50.0, 3.0), (0.5, 0.5, 4.0))


def _unique_coords(n: int, B: int, grid: VoxelGrid) -> torch.Tensor:
    X, Y, Z = grid.grid_size
    flat = torch.randperm(B * X * Y * Z)[:n]
    return grid.unlinear_index(flat)


def test_fusion_grids_derive_from_the_lidar_grid():
    cfg = FusionConfig.paper()
    assert cfg.volume_grid(PAPER_GRID).grid_size == (200, 200, 2)
    assert cfg.camera_grid(PAPER_GRID).grid_size == (100, 100, 1)
    bev = replace(FusionConfig.paper(), volume_z=1, camera_grid_scale=(2, 2, 1))
    assert bev.volume_grid(PAPER_GRID).grid_size == (200, 200, 1)
    with pytest.raises(ValueError, match="heads"):
        FusionConfig(mmim_heads=7)


def test_lidar_scatter_is_exact_on_the_same_grid_and_averages_otherwise():
    torch.manual_seed(0)
    coords = _unique_coords(40, 2, GRID)
    feats = torch.randn(40, 3)
    canvas = scatter_mean_to_volume(feats, GRID.cells_of_voxels(coords, GRID), GRID.grid_size, 2)
    torch.testing.assert_close(canvas, scatter_to_volume(feats, coords, GRID.grid_size, 2))
    torch.testing.assert_close(volume_to_voxels(canvas, coords, GRID, GRID), feats)
    # one z layer (BEV): each column averages its voxels
    bev = VoxelGrid(GRID.point_cloud_range, (1.0, 1.0, 4.0))
    flat = scatter_mean_to_volume(feats, bev.cells_of_voxels(coords, GRID), bev.grid_size, 2)
    b, z, y, x = coords.unbind(1)
    for i in range(8):
        same = (b == b[i]) & (y == y[i]) & (x == x[i])
        torch.testing.assert_close(flat[b[i], :, x[i], y[i], 0], feats[same].mean(0))


def test_lidar_to_volume_shapes_and_grad():
    coords = _unique_coords(30, 2, GRID)
    m = LidarToVolume(6, 12, 4, GRID, GRID)
    feats = torch.randn(30, 6, requires_grad=True)
    out = m(feats, coords, 2)
    assert out.shape == (2, 12, 8, 8, 2) and bool((out >= 0).all())
    out.sum().backward()
    assert feats.grad.abs().sum() > 0


def test_camera_volume_reaches_the_lidar_volume_shape():
    cfg = replace(FusionConfig.tiny(), num_cameras=2)
    vol, cam = cfg.volume_grid(GRID), cfg.camera_grid(GRID)
    assert cam.grid_size == (4, 4, 1)
    m = CameraToVolume(cfg, 10, vol, cam)
    lidar2img = torch.eye(4).repeat(1, 2, 1, 1)
    lidar2img[..., :3, :3] = torch.tensor([[16.0, 0, 32], [0, 16.0, 32], [0, 0, 1]]) @ torch.tensor(
        [[0, -1.0, 0], [0, 0, -1], [1, 0, 0]]
    )
    out = m(torch.randn(2, 10, 2, 2), lidar2img, (64, 64))
    assert out.shape == (1, cfg.volume_dim, 8, 8, 2)
    with pytest.raises(ValueError, match="cameras"):
        m(torch.randn(3, 10, 2, 2), torch.eye(4).repeat(1, 3, 1, 1), (64, 64))
    with pytest.raises(ValueError, match="not a uniform stride"):  # (u/W, v/H) would miss the map
        m(torch.randn(2, 10, 2, 2), lidar2img, (64, 72))


def test_msda_offset_init_matches_official_formula():
    bias = msda_offset_bias(8, 2, 4, 3)
    t = 2 * math.pi / 8 * 3  # head 3
    d = torch.tensor([math.cos(t), math.sin(t), (math.sin(t) + math.cos(t)) / 2])
    d = d / d.abs().max()
    torch.testing.assert_close(bias[3, 1, 2], 3 * d)


def test_volume_reference_points_are_cell_centres_in_zyx():
    ref = volume_reference_points(GRID.grid_size)
    torch.testing.assert_close(ref, GRID.reference_points().reshape(-1, 3).flip(-1))


@pytest.mark.parametrize("mode", ["levels", "channel_concat"])
def test_mmim_mixes_modalities(mode):
    torch.manual_seed(0)
    cfg = replace(FusionConfig.tiny(), mmim_mode=mode)
    m = MMIM(cfg, 2)
    lidar = torch.randn(1, cfg.volume_dim, 4, 4, 2)
    camera = torch.randn(1, cfg.volume_dim, 4, 4, 2, requires_grad=True)
    out_l, out_c = m([lidar, camera])
    assert out_l.shape == lidar.shape and out_c.shape == camera.shape
    assert bool((out_l >= 0).all())  # outer ReLU residual
    (g,) = torch.autograd.grad(out_l.sum(), camera)
    assert g.abs().sum() > 0  # the LiDAR volume reads the camera volume


def test_mmim_single_level_and_bad_input():
    cfg = FusionConfig.tiny()
    m = MMIM(cfg, 1)
    (out,) = m([torch.randn(2, cfg.volume_dim, 3, 4, 1)])
    assert out.shape == (2, cfg.volume_dim, 3, 4, 1)
    with pytest.raises(ValueError, match="volumes"):
        m([torch.randn(1, cfg.volume_dim, 3, 4, 1)] * 2)


def test_mmim_attention_at_zero_offsets_reads_each_cell_in_both_volumes():
    """Layout check: x-major tokens, shapes (X, Y, Z), coordinates (z, y, x) address the same cell."""
    from unim2ae.models.fusion.deformable import DeformableAttention
    from unim2ae.models.fusion.mmim import to_tokens

    torch.manual_seed(0)
    C, grid = 6, (3, 4, 2)
    attn = DeformableAttention(C, heads=2, levels=2, points=2, ndim=3)
    with torch.no_grad():
        attn.sampling_offsets.bias.zero_()  # every point at the reference; uniform weights (zero init)
        for lin in (attn.value_proj, attn.output_proj):
            lin.weight.copy_(torch.eye(C))
            lin.bias.zero_()
    vol_l, vol_c = torch.randn(1, C, *grid), torch.randn(1, C, *grid)
    x = torch.cat([to_tokens(vol_l), to_tokens(vol_c)], 1)
    ref = volume_reference_points(grid).repeat(2, 1)[None, :, None, :]
    out = attn(x, x, ref, torch.tensor([grid, grid]))
    n = 3 * 4 * 2
    want = 0.5 * (to_tokens(vol_l) + to_tokens(vol_c))
    torch.testing.assert_close(out[:, :n], want)
    torch.testing.assert_close(out[:, n:], want)
