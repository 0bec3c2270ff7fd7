"""Heads and loss terms: class convention, masked selection, Chamfer reductions."""

from __future__ import annotations

import math

import torch

from unim2ae.models.lidar.heads import LidarHeads, LidarPredictions
from unim2ae.models.lidar.losses import LIDAR_LOSS_NAMES, lidar_losses
from unim2ae.models.lidar.targets import VoxelTargets


def _targets(N=6, M=4, seed=0):
    g = torch.Generator().manual_seed(seed)
    pts = torch.rand(N, M, 3, generator=g) * 2 - 1
    pad = torch.rand(N, M, generator=g) < 0.3
    pad[:, 0] = False
    pts[pad] = 0
    return VoxelTargets((~pad).sum(1) * 3, pts, pad)


def test_heads_shapes_tanh_and_prior():
    h = LidarHeads(16, num_chamfer_points=5, occupancy_prior=0.99)
    p = h(torch.randn(7, 16) * 100)
    assert p.occupancy_logit.shape == (7,) and p.num_points.shape == (7,) and p.points.shape == (7, 5, 3)
    assert bool((p.points.abs() <= 1).all())
    assert abs(float(h.occupancy.bias.detach()) - math.log(99)) < 1e-6


def test_losses_by_name_and_selection():
    t = _targets()
    N = 6
    fake = torch.tensor([False, False, False, False, True, True])
    masked = torch.tensor([True, False, True, True, False, False])
    g = torch.Generator().manual_seed(1)
    pred = LidarPredictions(torch.randn(N, generator=g), torch.randn(N, generator=g) * 5, torch.rand(N, 3, 3) * 2 - 1)
    losses = lidar_losses(pred, t, fake, masked)
    assert tuple(losses) == LIDAR_LOSS_NAMES
    # occupancy: BCE over all voxels, target 1 = real (not fake)
    want_occ = (
        sum(
            -math.log(
                torch.sigmoid(pred.occupancy_logit[i]) if not fake[i] else 1 - torch.sigmoid(pred.occupancy_logit[i])
            )
            for i in range(N)
        )
        / N
    )
    assert abs(float(losses["lidar_occupancy"]) - want_occ) < 1e-5
    # point count: smooth-L1 beta 1 over masked voxels only
    d = (pred.num_points[masked] - t.num_points[masked].float()).abs()
    want_np = torch.where(d < 1, 0.5 * d**2, d - 0.5).mean()
    assert abs(float(losses["lidar_num_points"]) - float(want_np)) < 1e-5
    # chamfer: official reductions on masked voxels
    src_terms, dst_means = [], []
    for i in masked.nonzero()[:, 0].tolist():
        P, G = pred.points[i], t.points[i][~t.padding[i]]
        D = ((P[:, None] - G[None]) ** 2).sum(-1)
        src_terms += D.min(1).values.tolist()
        dst_means.append(float(D.min(0).values.mean()))
    assert abs(float(losses["lidar_chamfer_src"]) - sum(src_terms) / len(src_terms)) < 1e-5
    assert abs(float(losses["lidar_chamfer_dst"]) - sum(dst_means) / len(dst_means)) < 1e-5


def test_perfect_occupancy_is_zero_loss_and_no_masked_is_finite():
    t = _targets()
    fake = torch.tensor([False, True, False, True, False, False])
    logit = torch.where(fake, -50.0, 50.0)
    pred = LidarPredictions(logit, torch.zeros(6), torch.zeros(6, 3, 3))
    none = torch.zeros(6, dtype=torch.bool)
    losses = lidar_losses(pred, t, fake, none)
    assert float(losses["lidar_occupancy"]) < 1e-12
    assert all(bool(torch.isfinite(v)) for v in losses.values())
