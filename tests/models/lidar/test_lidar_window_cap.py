"""The per-window voxel cap of fine-tuning (official SST drop_info): at most ``limit`` voxels per window on both
window partitions, a random subset, windows under the limit untouched; rank_in_group against brute force."""

from __future__ import annotations

import dataclasses
from collections import Counter

import torch

from unim2ae.models.lidar.config import LidarConfig
from unim2ae.models.lidar.encoder import LidarEncoder, cap_window_tokens, rank_in_group
from unim2ae.ops.window_attention import window_ids


def _cfg() -> LidarConfig:
    # 16 x 16 pillars, windows 8 x 8 shifted by 4
    return dataclasses.replace(LidarConfig.tiny(), point_cloud_range=(0.0, 0.0, -5.0, 16.0, 16.0, 3.0),
                               voxel_size=(1.0, 1.0, 8.0))


def _ids(coords, cfg, shift):
    return window_ids(coords, tuple(cfg.window_shape)[::-1], tuple(shift)[::-1], tuple(cfg.grid.grid_size)[::-1])


def test_rank_in_group_matches_brute_force():
    g = torch.Generator().manual_seed(0)
    group = torch.randint(0, 7, (200,), generator=g)
    priority = torch.rand(200, generator=g)
    rank = rank_in_group(group, priority)
    for i in range(200):
        same = group == group[i]
        assert int(rank[i]) == int((priority[same] < priority[i]).sum())


def test_cap_keeps_at_most_limit_per_window_on_both_partitions():
    cfg = _cfg()
    X, Y, _ = cfg.grid.grid_size
    yy, xx = torch.meshgrid(torch.arange(Y), torch.arange(X), indexing="ij")
    full = torch.stack([torch.zeros(X * Y, dtype=torch.long), torch.zeros(X * Y, dtype=torch.long),
                        yy.flatten(), xx.flatten()], 1)  # every pillar of sample 0: windows of 64
    sparse = full[::5].clone()
    sparse[:, 0] = 1  # sample 1: windows of at most 13 voxels
    coords = torch.cat([full, sparse])
    kept = cap_window_tokens(coords, cfg, 40, torch.Generator().manual_seed(0))
    assert torch.equal(kept, kept.sort().values)  # input order
    for shift in ((0, 0, 0), cfg.window_shift):
        counts = Counter(_ids(coords[kept], cfg, shift).tolist())
        assert max(counts.values()) <= 40
    assert set(range(len(full), len(coords))) <= set(kept.tolist())  # sample 1 is untouched
    assert len(kept) < len(coords)
    again = cap_window_tokens(coords, cfg, 40, torch.Generator().manual_seed(0))
    other = cap_window_tokens(coords, cfg, 40, torch.Generator().manual_seed(1))
    assert torch.equal(kept, again) and not torch.equal(kept, other)


def test_encoder_applies_the_train_or_eval_limit():
    cfg = dataclasses.replace(_cfg(), max_window_tokens=(10, 64))
    enc = LidarEncoder(cfg)
    g = torch.Generator().manual_seed(0)
    pts = torch.cat([torch.rand(3000, 2, generator=g) * 16, torch.zeros(3000, 3)], 1)
    vox = enc.voxelize(pts, torch.zeros(3000, dtype=torch.long), 1)
    assert vox.coords_bzyx.shape[0] == 256
    enc.train()
    tok = enc(vox, generator=torch.Generator().manual_seed(0))
    assert tok.feats.shape[0] == tok.coords_bzyx.shape[0] < 256
    for shift in ((0, 0, 0), cfg.window_shift):
        assert max(Counter(_ids(tok.coords_bzyx, cfg, shift).tolist()).values()) <= 10
    enc.eval()
    assert enc(vox).coords_bzyx.shape[0] == 256  # 64 per window: nothing dropped at the eval limit
