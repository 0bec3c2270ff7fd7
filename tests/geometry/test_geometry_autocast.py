"""Geometry under CPU bf16 autocast equals fp32 (issue #10, "Mixed precision"): the real keyframe with training
augmentation folded into ``lidar2img``, on the paper grid (200 x 200 x 2 volume, 100 x 100 x 1 camera queries).

Autocast lowers matmuls to bf16; without :mod:`unim2ae.geometry.precision` the ``lidar2img`` product moves
pixels by several pixels here (checked below on the undecorated function, so the fixture can tell).
"""

from __future__ import annotations

from dataclasses import replace

import pytest
import torch

import unim2ae.models.fusion.deformable as deformable_module
from unim2ae.data.config import DataConfig
from unim2ae.data.dataset import PretrainDataset
from unim2ae.data.nuscenes import NuScenesIndex
from unim2ae.geometry.projection import in_image, project_points
from unim2ae.models.fusion.camera_volume import project_anchors, query_anchors
from unim2ae.models.fusion.deformable import DeformableAttention
from unim2ae.models.fusion.to_tokens import volume_to_image
from unim2ae.ops.voxelize import crop_to_grid, voxelize
from unim2ae.presets import paper

BF16 = dict(device_type="cpu", dtype=torch.bfloat16)


@pytest.fixture(scope="module")
def paper_sample(real_frame, tmp_path_factory):
    """The augmented real keyframe (LiDAR rotation/scale/flip, per-camera resize/crop/flip) and the paper grids."""
    cfg = paper()
    lidar_grid = cfg.lidar.grid
    index = NuScenesIndex.build(real_frame, "v1.0-mini", cache_dir=tmp_path_factory.mktemp("geom_amp_index"))
    sample = PretrainDataset(index, replace(DataConfig.paper(), num_sweeps=0), lidar_grid, train=True, seed=3)[0]
    assert not torch.allclose(sample.lidar_aug, torch.eye(4))  # augmentation is on
    return sample, lidar_grid, cfg.fusion.volume_grid(lidar_grid), cfg.fusion.camera_grid(lidar_grid)


def test_projection_is_fp32_under_bf16_autocast(paper_sample):
    s, _, volume_grid, _ = paper_sample
    H, W = s.images.shape[-2:]
    xyz = torch.cat([s.points[:, :3], volume_grid.dense_centers().reshape(-1, 3)])  # real points + every cell
    uv32, depth32, front32 = project_points(xyz, s.lidar2img[:, None])
    with torch.autocast(**BF16):
        uv, depth, front = project_points(xyz, s.lidar2img[:, None])
        uv_low, _, _ = project_points.__wrapped__(xyz, s.lidar2img[:, None])  # the same math without fp32
    ok = in_image(uv32, front32, W, H)
    assert uv.dtype == depth.dtype == torch.float32
    assert torch.equal(front, front32)
    assert float((uv - uv32).norm(dim=-1)[ok].max()) <= 0.5
    # the fixture can tell: in bf16 the same product misses by more than the tolerance
    assert float((uv_low.float() - uv32).norm(dim=-1)[ok].max()) > 0.5


def test_sca_hits_and_volume_to_image_cells_are_unchanged_by_bf16_autocast(paper_sample):
    s, _, volume_grid, camera_grid = paper_sample
    H, W = s.images.shape[-2:]
    lidar2img = s.lidar2img[None]
    anchors = query_anchors(camera_grid, 1)
    hits32 = project_anchors(anchors, lidar2img, (H, W))
    volume = torch.randn(1, 4, *volume_grid.grid_size)
    feats32, counts32 = volume_to_image(volume, volume_grid, lidar2img, (H, W), (H // 32, W // 32))
    with torch.autocast(**BF16):
        hits = project_anchors(anchors, lidar2img, (H, W))
        feats, counts = volume_to_image(volume.bfloat16(), volume_grid, lidar2img, (H, W), (H // 32, W // 32))
    assert bool(hits32.hit.any())
    assert torch.equal(hits.hit, hits32.hit)
    assert hits.uv_norm.dtype == torch.float32
    assert float((hits.uv_norm - hits32.uv_norm)[hits32.hit].abs().max()) * W <= 0.5
    assert counts32.sum() > 0
    assert torch.equal(counts, counts32)  # every cell in the same stride-32 cell
    torch.testing.assert_close(feats.float(), feats32, atol=0.02, rtol=0.02)  # bf16 features, fp32 means


def test_voxel_coordinates_are_unchanged_by_bf16_autocast(paper_sample):
    s, lidar_grid, volume_grid, _ = paper_sample
    points, batch_idx = crop_to_grid(s.points, torch.zeros(len(s.points), dtype=torch.long), lidar_grid)
    vox32 = voxelize(points, batch_idx, lidar_grid)
    offsets32 = lidar_grid.voxel_offsets(points[:, :3], vox32.point_coords_bzyx)
    with torch.autocast(**BF16):
        vox = voxelize(points, batch_idx, lidar_grid)
        offsets = lidar_grid.voxel_offsets(points[:, :3], vox.point_coords_bzyx)
        cells = volume_grid.cells_of_voxels(vox.voxel_coords_bzyx, lidar_grid)
        back = lidar_grid.offsets_to_xyz(offsets, vox.point_coords_bzyx)
    assert torch.equal(vox.point_coords_bzyx, vox32.point_coords_bzyx)
    assert torch.equal(vox.voxel_coords_bzyx, vox32.voxel_coords_bzyx)
    assert torch.equal(cells, volume_grid.cells_of_voxels(vox32.voxel_coords_bzyx, lidar_grid))
    assert offsets.dtype == back.dtype == torch.float32
    assert torch.equal(offsets, offsets32)
    torch.testing.assert_close(back, points[:, :3], atol=1e-4, rtol=0)


@pytest.mark.parametrize("ndim", [2, 3])
def test_deformable_sampling_locations_and_weights_are_fp32(ndim, monkeypatch):
    """Locations of a 200-cell axis (bf16 steps a whole cell near 1) stay within 0.05 cell of fp32."""
    torch.manual_seed(0)
    shapes = ((2, 200, 200),) if ndim == 3 else ((8, 22),)
    attn = DeformableAttention(32, heads=4, levels=1, points=4, ndim=ndim)
    torch.nn.init.normal_(attn.sampling_offsets.weight, std=0.1)
    torch.nn.init.normal_(attn.attention_weights.weight, std=0.1)
    B, Q = 1, 64
    n = 1
    for side in shapes[0]:
        n *= side
    query, value = torch.randn(B, Q, 32), torch.randn(B, n, 32)
    reference = torch.rand(B, Q, 1, ndim) * 0.9 + 0.05
    seen = []
    real_op = deformable_module.deform_attn

    def spy(v, sh, st, loc, w, impl):
        seen.append((loc, w))
        return real_op(v, sh, st, loc, w, impl=impl)

    monkeypatch.setattr(deformable_module, "deform_attn", spy)
    with torch.no_grad():
        out32 = attn(query, value, reference, shapes)
        with torch.autocast(**BF16):
            out = attn(query, value, reference, shapes)
    (loc32, w32), (loc, w) = seen
    assert loc.dtype == w.dtype == torch.float32
    size = torch.tensor(shapes[0][::-1], dtype=torch.float32)  # (x, y[, z]) cells, like the coordinates
    assert float(((loc - loc32) * size).abs().max()) < 0.05
    torch.testing.assert_close(w, w32, atol=0.01, rtol=0)
    assert torch.isfinite(out).all()
    torch.testing.assert_close(out.float(), out32, atol=0.05, rtol=0.05)
