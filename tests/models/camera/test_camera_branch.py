"""The camera branch alone (mask → Swin → full grid + mask tokens → decoder → norm-pix loss) learns
on the real frame's six images."""

from __future__ import annotations

import numpy as np
import torch
from PIL import Image

from unim2ae.models.camera.branch import CameraBranch
from unim2ae.models.camera.config import CameraConfig

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


def _real_images(real_frame, real_expected, hw=(64, 192)) -> torch.Tensor:
    mean = torch.tensor(IMAGENET_MEAN).view(3, 1, 1)
    std = torch.tensor(IMAGENET_STD).view(3, 1, 1)
    out = []
    for rec in real_expected["cameras"].values():
        with Image.open(real_frame / rec["filename"]) as im:
            small = im.convert("RGB").resize((hw[1], hw[0]), Image.BILINEAR)
        pixels = torch.from_numpy(np.asarray(small).copy()).permute(2, 0, 1).float() / 255.0
        out.append((pixels - mean) / std)
    return torch.stack(out)


def test_camera_branch_halves_its_loss_on_the_real_frame(real_frame, real_expected):
    imgs = _real_images(real_frame, real_expected)
    assert imgs.shape == (6, 3, 64, 192)
    model = CameraBranch(CameraConfig.tiny())
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3, weight_decay=0.0)
    gen = torch.Generator().manual_seed(0)  # a fresh random per-image mask every step
    losses = []
    for _ in range(300):
        out = model(imgs, generator=gen)
        opt.zero_grad()
        out.loss.backward()
        opt.step()
        losses.append(float(out.loss.detach()))
    assert out.pred.shape == (6, 12, 32 * 32 * 3)
    assert ((~out.encoding.mask).sum(1) == 3).all()  # 75 % of the 2×6 grid removed
    start, end = np.mean(losses[:10]), np.mean(losses[-20:])
    assert np.isfinite(losses).all()
    assert end <= 0.5 * start, (start, end)
