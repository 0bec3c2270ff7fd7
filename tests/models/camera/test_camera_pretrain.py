"""Camera-only pre-training (mask -> Swin -> full grid + mask tokens -> volume -> back to the image grid ->
pixel decoder -> norm-pix loss), the same code the full model runs, learns on the real frame's six images."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from unim2ae.data.batch import collate
from unim2ae.data.config import DataConfig
from unim2ae.data.dataset import PretrainDataset
from unim2ae.data.nuscenes import NuScenesIndex
from unim2ae.models.unim2ae import UniM2AE
from unim2ae.presets import tiny


@pytest.mark.slow
def test_camera_only_pretraining_halves_its_loss_on_the_real_frame(real_frame, tmp_path):
    torch.manual_seed(0)
    base = tiny()
    cfg = dataclasses.replace(base, modalities="camera", fusion=dataclasses.replace(base.fusion, mmim=False))
    index = NuScenesIndex.build(real_frame, "v1.0-mini", cache_dir=tmp_path)
    dcfg = dataclasses.replace(DataConfig.paper(), image_size=(64, 192), resize_lim=(0.12, 0.125), num_sweeps=1)
    batch = collate([PretrainDataset(index, dcfg, cfg.lidar.grid, train=False, seed=0)[0]])
    model = UniM2AE(cfg)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3, weight_decay=0.0)
    gen = torch.Generator().manual_seed(0)  # a fresh random per-image mask every step
    losses = []
    for _ in range(200):
        out = model(batch, generator=gen)
        opt.zero_grad()
        out.loss.backward()
        opt.step()
        losses.append(float(out.loss.detach()))
    assert out.camera_pred.shape == (6, 12, 32 * 32 * 3)
    assert ((~out.camera_mask).sum(1) == 3).all()  # 75 % of the 2×6 grid removed
    start, end = np.mean(losses[:10]), np.mean(losses[-20:])
    assert np.isfinite(losses).all()
    assert end <= 0.5 * start, (start, end)
