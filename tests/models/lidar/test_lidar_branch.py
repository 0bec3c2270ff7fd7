"""The LiDAR branch alone, end to end on the real nuScenes frame."""

from __future__ import annotations

import dataclasses

import numpy as np
import torch

from unim2ae.models.lidar.branch import LidarBranch
from unim2ae.models.lidar.config import LidarConfig
from unim2ae.models.lidar.losses import LIDAR_LOSS_NAMES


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


def test_branch_runs_and_every_parameter_gets_a_gradient(real_frame, real_expected):
    pts = _real_points(real_frame, real_expected)
    b = torch.zeros(len(pts), dtype=torch.long)
    pts2 = torch.cat([pts, pts[::3]])  # a second sample: a third of the same points
    b2 = torch.cat([b, torch.ones(len(pts[::3]), dtype=torch.long)])
    cfg = _cfg()
    model = LidarBranch(cfg)
    out = model(pts2, b2, batch_size=2, generator=torch.Generator().manual_seed(0))
    dec = out.decoder
    N = dec.coords_bzyx.shape[0]
    assert tuple(out.losses) == LIDAR_LOSS_NAMES
    assert all(bool(torch.isfinite(v)) for v in out.losses.values())
    assert dec.feats.shape == (N, cfg.d_model) and dec.targets.points.shape[0] == N
    assert out.predictions.points.shape == (N, cfg.num_chamfer_points, 3)
    assert dec.num_points_cropped == int((~cfg.grid.in_range(pts2[:, :3])).sum()) > 0
    assert int(dec.fake.sum()) == sum(int(0.1 * int((dec.coords_bzyx[~dec.fake, 0] == s).sum())) for s in range(2))
    vol = dec.volume(cfg.grid.grid_size)
    assert vol.shape == (2, cfg.d_model, *cfg.grid.grid_size)
    sum(out.losses.values()).backward()
    missing = [n for n, p in model.named_parameters() if p.grad is None or not bool(p.grad.abs().sum() > 0)]
    assert missing == []


def test_branch_alone_halves_its_loss_on_the_real_frame(real_frame, real_expected):
    torch.manual_seed(0)
    pts = _real_points(real_frame, real_expected)
    b = torch.zeros(len(pts), dtype=torch.long)
    model = LidarBranch(_cfg())
    opt = torch.optim.AdamW(model.parameters(), lr=5e-3)
    history = []
    for step in range(150):
        out = model(pts, b, batch_size=1, generator=torch.Generator().manual_seed(step))  # a new mask each step
        loss = sum(out.losses.values())
        opt.zero_grad()
        loss.backward()
        opt.step()
        history.append(float(loss.detach()))
    first, last = np.mean(history[:3]), np.mean(history[-10:])
    assert last < 0.5 * first, (first, last)
