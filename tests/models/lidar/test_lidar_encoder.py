"""The LiDAR encoder (voxelize -> VFE -> optional masking -> SST encoder) on the real nuScenes frame, and the
LiDAR-only pre-training model built around it (the same code the full model runs)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from unim2ae.data.batch import Batch
from unim2ae.models.lidar.config import LidarConfig
from unim2ae.models.lidar.encoder import LidarEncoder
from unim2ae.models.lidar.losses import LIDAR_LOSS_NAMES
from unim2ae.models.unim2ae import UniM2AE
from unim2ae.presets import tiny


def _real_points(real_frame, real_expected) -> torch.Tensor:
    """Key-frame points as (x, y, z, intensity, dt = 0), the ego-close square removed as official."""
    raw = np.fromfile(real_frame / real_expected["lidar"]["filename"], dtype=np.float32).reshape(-1, 5)
    close = (np.abs(raw[:, 0]) < 2.0) & (np.abs(raw[:, 1]) < 2.0)
    pts = torch.from_numpy(raw[~close].copy())
    pts[:, 4] = 0.0
    return pts


def _cfg() -> LidarConfig:
    # the tiny preset on a 20 m x 20 m crop (40 x 40 x 2 voxels) to keep the test short
    return dataclasses.replace(LidarConfig.tiny(), point_cloud_range=(-10.0, -10.0, -5.0, 10.0, 10.0, 3.0))


def _lidar_batch(points: torch.Tensor, batch_idx: torch.Tensor, batch_size: int) -> Batch:
    eye = torch.eye(4).expand(batch_size, 4, 4)
    return Batch(points, batch_idx, torch.zeros(batch_size, 0, 3, 32, 32), torch.zeros(batch_size, 0, 4, 4),
                 torch.zeros(batch_size, 0, 4, 4), eye)


def test_encoder_unmasked_encodes_every_voxel_masked_only_the_visible(real_frame, real_expected):
    pts = _real_points(real_frame, real_expected)
    pts2 = torch.cat([pts, pts[::3]])  # a second sample: a third of the same points
    b2 = torch.cat([torch.zeros(len(pts), dtype=torch.long), torch.ones(len(pts[::3]), dtype=torch.long)])
    cfg = _cfg()
    enc = LidarEncoder(cfg)
    voxels = enc.voxelize(pts2, b2, 2)
    assert voxels.num_points_cropped == int((~cfg.grid.in_range(pts2[:, :3])).sum()) > 0
    full = enc(voxels)
    assert full.masking is None and torch.equal(full.coords_bzyx, voxels.coords_bzyx)
    assert full.feats.shape == (voxels.coords_bzyx.shape[0], cfg.d_model)
    masking = enc.random_mask(voxels, torch.Generator().manual_seed(0))
    part = enc(voxels, masking)
    vis = masking.visible_index
    assert torch.equal(part.coords_bzyx, masking.coords_bzyx[vis]) and part.feats.shape[0] == vis.numel()
    assert 0.2 < vis.numel() / voxels.coords_bzyx.shape[0] < 0.4  # 70 % of the real voxels masked
    fakes = int(masking.fake.sum())
    assert fakes == sum(int(0.1 * int((voxels.coords_bzyx[:, 0] == s).sum())) for s in range(2))
    # encode() is voxelize + forward without a mask
    torch.testing.assert_close(enc.encode(pts2, b2, 2).feats, full.feats)
    full.feats.square().sum().backward()
    missing = [n for n, p in enc.named_parameters() if p.grad is None or not bool(p.grad.abs().sum() > 0)]
    assert missing == []


@pytest.mark.slow
def test_lidar_only_pretraining_halves_its_loss_on_the_real_frame(real_frame, real_expected):
    torch.manual_seed(0)
    pts = _real_points(real_frame, real_expected)
    batch = _lidar_batch(pts, torch.zeros(len(pts), dtype=torch.long), 1)
    base = tiny()
    no_mmim = dataclasses.replace(base.fusion, mmim=False)
    cfg = dataclasses.replace(base, modalities="lidar", lidar=_cfg(), fusion=no_mmim)
    model = UniM2AE(cfg)
    opt = torch.optim.AdamW(model.parameters(), lr=5e-3)
    history = []
    for step in range(150):
        out = model(batch, generator=torch.Generator().manual_seed(step))  # a new mask each step
        assert tuple(out.terms) == LIDAR_LOSS_NAMES
        opt.zero_grad()
        out.loss.backward()
        opt.step()
        history.append(float(out.loss.detach()))
    first, last = np.mean(history[:3]), np.mean(history[-10:])
    assert last < 0.5 * first, (first, last)
