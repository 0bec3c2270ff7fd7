"""Volume <-> camera geometry on the real frame with augmentation on, and the per-sample camera hits."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest
import torch

from unim2ae.data.config import DataConfig
from unim2ae.data.dataset import PretrainDataset
from unim2ae.data.nuscenes import CAMERAS, NuScenesIndex
from unim2ae.geometry.projection import in_image, project_points
from unim2ae.geometry.voxel_grid import VoxelGrid
from unim2ae.models.fusion.camera_volume import (
    SpatialCrossAttention,
    project_anchors,
    query_anchors,
    rebatch_hits,
)
from unim2ae.models.fusion.config import FusionConfig
from unim2ae.models.fusion.to_tokens import volume_to_image

PAPER_GRID = VoxelGrid((-50.0, -50.0, -5.0, 50.0, 50.0, 3.0), (0.5, 0.5, 4.0))  # reference §13 (test data)


@pytest.fixture(scope="module")
def augmented_sample(real_frame, tmp_path_factory):
    """The real keyframe with training augmentation (LiDAR rotation/scale/flip, per-camera resize/crop/flip)."""
    index = NuScenesIndex.build(real_frame, "v1.0-mini", cache_dir=tmp_path_factory.mktemp("fusion_index"))
    ds = PretrainDataset(index, replace(DataConfig.paper(), num_sweeps=0), PAPER_GRID, train=True, seed=3)
    sample = ds[0]
    assert not torch.allclose(sample.lidar_aug, torch.eye(4))  # augmentation really is on
    return sample


def _expected_pixel(p_aug: np.ndarray, cam: dict, lidar_aug: np.ndarray, img_aug: np.ndarray) -> np.ndarray:
    """Independent route: undo the LiDAR aug, raw calibration from expected.json, then the image aug."""
    p_raw = np.linalg.inv(lidar_aug) @ np.append(p_aug, 1.0)
    pc = np.asarray(cam["lidar2cam"]) @ p_raw
    uv = (np.asarray(cam["cam2img"]) @ pc[:3])[:2] / pc[2]
    return (img_aug @ np.array([uv[0], uv[1], 0.0, 1.0]))[:2]


def test_cell_with_a_real_point_lands_in_that_points_stride32_cell(augmented_sample, real_frame):
    expected = json.loads((real_frame / "expected.json").read_text())
    s = augmented_sample
    H, W = s.images.shape[-2:]
    stride = 32
    h, w = H // stride, W // stride
    xyz = s.points[:, :3]
    checked = 0
    for k, name in enumerate(CAMERAS):
        uv, _, front = project_points(xyz, s.lidar2img[k])
        idx = in_image(uv, front, W, H).nonzero()[:, 0][::97][:12]
        assert idx.numel() > 0, name
        for i in idx.tolist():
            p = xyz[i].double().numpy()
            lidar_aug, img_aug = s.lidar_aug.double().numpy(), s.img_aug[k].double().numpy()
            pix = _expected_pixel(p, expected["cameras"][name], lidar_aug, img_aug)
            frac = pix / stride - np.floor(pix / stride)
            if np.any(np.minimum(frac, 1 - frac) < 1e-3):
                continue  # on a cell border: float noise decides
            cell = int(pix[1] // stride) * w + int(pix[0] // stride)
            half = 0.01  # a tiny grid holding one cell centred on the point
            grid = VoxelGrid(tuple(p - half) + tuple(p + half), (2 * half,) * 3)
            volume = torch.ones(1, 1, 1, 1, 1)
            feats, counts = volume_to_image(volume, grid, s.lidar2img[None], (H, W), (h, w))
            got = counts[k].flatten().nonzero()[:, 0].tolist()
            assert got == [cell], f"{name}: point {p} expected cell {cell}, got {got}"
            assert feats[k, 0].flatten()[cell] == 1.0
            checked += 1
    assert checked >= 6 * 8


def test_volume_to_image_matches_brute_force():
    torch.manual_seed(0)
    grid = VoxelGrid((-4.0, -4.0, -2.0, 4.0, 4.0, 2.0), (1.0, 1.0, 2.0))
    B, Ncam, C, (H, W), (h, w) = 2, 3, 5, (64, 96), (2, 3)
    volume = torch.randn(B, C, *grid.grid_size)
    lidar2img = torch.eye(4).repeat(B, Ncam, 1, 1)
    for b in range(B):
        for c in range(Ncam):
            yaw = 2.1 * c + 0.7 * b
            R = torch.tensor([[np.cos(yaw), np.sin(yaw), 0], [0, 0, -1.0], [-np.sin(yaw), np.cos(yaw), 0]]).float()
            K = torch.tensor([[40.0, 0, W / 2], [0, 40.0, H / 2], [0, 0, 1]])
            lidar2img[b, c, :3, :3] = K @ R
            lidar2img[b, c, :3, 3] = K @ torch.tensor([0.0, 0.0, 0.5])
    feats, counts = volume_to_image(volume, grid, lidar2img, (H, W), (h, w))
    centres = grid.dense_centers()
    X, Y, Z = grid.grid_size
    for b in range(B):
        for c in range(Ncam):
            acc = torch.zeros(h, w, C)
            n = torch.zeros(h, w)
            for x in range(X):
                for y in range(Y):
                    for z in range(Z):
                        q = lidar2img[b, c] @ torch.cat([centres[x, y, z], torch.ones(1)])
                        if q[2] <= 1e-5:
                            continue
                        u, v = float(q[0] / q[2]), float(q[1] / q[2])
                        if 0 <= u < W and 0 <= v < H:
                            acc[int(v // 32), int(u // 32)] += volume[b, :, x, y, z]
                            n[int(v // 32), int(u // 32)] += 1
            i = b * Ncam + c
            assert torch.equal(counts[i], n.long())
            torch.testing.assert_close(feats[i].permute(1, 2, 0), acc / n.clamp(min=1)[..., None])
    assert counts.sum() > 0


def test_anchors_and_hits():
    grid = PAPER_GRID.scaled((2.0, 2.0, 2.0))
    one = query_anchors(grid, 1)
    torch.testing.assert_close(one[:, 0], grid.dense_centers().reshape(-1, 3))
    assert float(one[0, 0, 2]) == pytest.approx(-1.0)  # official: pillar centre at z = -1 m
    two = query_anchors(grid, 2)
    torch.testing.assert_close(two[:, :, 2] - one[:, :, 2], torch.tensor([[-2.0, 2.0]]).expand(two.shape[0], 2))
    # a camera at the origin looking along +x: points behind it are never hit
    lidar2img = torch.eye(4)[None, None].repeat(1, 1, 1, 1)
    lidar2img[0, 0, :3, :3] = torch.tensor([[10.0, 0, 50], [0, 10.0, 20], [0, 0, 1]]) @ torch.tensor(
        [[0, -1.0, 0], [0, 0, -1], [1, 0, 0]]
    )
    hits = project_anchors(one, lidar2img, (40, 100))
    x = one[:, 0, 0]
    assert not bool(hits.hit[0, 0][x < 0].any())
    assert bool(hits.hit[0, 0][x > 0].any())
    uv, _, front = project_points(one[:, 0], lidar2img[0, 0])
    torch.testing.assert_close(hits.uv_norm[0, 0, :, 0], uv / torch.tensor([100.0, 40.0]))


def test_rebatch_hits_brute_force():
    hit = torch.rand(5, 17) < 0.3
    hit[2] = False
    index, valid = rebatch_hits(hit)
    for r in range(5):
        want = hit[r].nonzero()[:, 0].tolist()
        assert index[r][valid[r]].tolist() == want
    assert valid.sum() == hit.sum()


def test_camera_volume_uses_only_the_cameras_that_see_each_cell(augmented_sample):
    """Per sample: changing one camera's features changes exactly the queries that camera hits."""
    torch.manual_seed(0)
    cfg = replace(FusionConfig.tiny(), camera_dropout=0.0)
    grid = PAPER_GRID.scaled((8.0, 8.0, 2.0))  # 25 x 25 x 1 queries over the real 100 m range
    s = augmented_sample
    flipped = s.lidar2img @ torch.diag(torch.tensor([-1.0, -1.0, 1.0, 1.0]))  # a second sample, rotated 180 deg
    lidar2img = torch.stack([s.lidar2img, flipped])  # (B=2, 6, 4, 4)
    B, Ncam, (H, W), (h, w), D = 2, len(CAMERAS), s.images.shape[-2:], (8, 22), cfg.camera_dim
    hits = project_anchors(query_anchors(grid, 1), lidar2img, (H, W))
    assert not torch.equal(hits.hit[0], hits.hit[1])  # decided per sample
    sca = SpatialCrossAttention(D, cfg.camera_heads, cfg.camera_points, 0.0, "auto").eval()
    nn_init = torch.nn.init
    nn_init.normal_(sca.attn.attention_weights.weight, std=0.5)
    nn_init.normal_(sca.attn.sampling_offsets.weight, std=0.5)
    query = torch.randn(B, grid.num_cells, D)
    keys = torch.randn(B, Ncam, h * w, D)
    base = sca(query, keys, hits, (h, w))
    never = ~hits.hit.any(1)  # (B, Q) seen by no camera
    assert bool(never.any())
    torch.testing.assert_close(base[never], query[never])  # zero attention output
    for b, k in [(0, 0), (1, 3)]:
        keys2 = keys.clone()
        keys2[b, k] += 10 * torch.randn(h * w, D)
        out = sca(query, keys2, hits, (h, w))
        changed = (out - base).abs().amax(-1) > 1e-6  # (B, Q)
        seen = hits.hit[b, k]
        assert not bool((changed[b] & ~seen).any()), (b, k)  # nothing from a camera that does not see it
        # every seen query moves unless all its samples fell in the zero padding outside the map
        assert int(changed[b].sum()) >= 0.9 * int(seen.sum()) > 0, (b, k, int(changed[b].sum()), int(seen.sum()))
        assert not bool(changed[1 - b].any())
