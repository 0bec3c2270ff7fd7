"""A test-only model and dataset for the training infrastructure (not collected by pytest).

``ToyPretrainModel`` consumes a real :class:`unim2ae.data.batch.Batch` and returns ``.loss`` and
``.terms`` like ``UniM2AE`` does, with the same kinds of randomness (random masking and dropout from
the global torch RNG). ``ToyDataset`` makes ragged samples and draws a random augmentation from the
global torch/numpy RNGs, as a real data pipeline does.

Run as a script it trains the toy (used by the SIGKILL and torchrun tests)::

    python tests/train/toy_pretrain.py --out RUN --steps 6 [--resume] [--batch-size 2] ...
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from dataclasses import dataclass, replace

import numpy as np
import torch
from torch import nn

from unim2ae.data.batch import Batch, Sample


@dataclass(frozen=True)
class ToyOutput:
    loss: torch.Tensor
    terms: dict


class ToyDataset(torch.utils.data.Dataset):
    """``n`` samples; sample ``i`` has ``8 + i % 5`` points, ``ncam`` cameras of ``hw × hw`` pixels."""

    def __init__(self, n: int = 24, ncam: int = 2, hw: int = 8, augment: bool = True) -> None:
        self.n, self.ncam, self.hw, self.augment = n, ncam, hw, augment

    def __len__(self) -> int:
        return self.n

    def __getitem__(self, i: int) -> Sample:
        g = torch.Generator().manual_seed(1000 + i)
        points = torch.randn(8 + i % 5, 5, generator=g)
        images = torch.rand(self.ncam, 3, self.hw, self.hw, generator=g)
        if self.augment:  # random, from the global RNGs (as a real pipeline does)
            points = points * float(np.random.uniform(0.95, 1.05)) + 0.01 * torch.randn_like(points)
            if torch.rand(()) < 0.5:
                images = images.flip(-1)
        eye = torch.eye(4)
        return Sample(points=points, images=images, lidar2img=eye.expand(self.ncam, 4, 4).clone(),
                      img_aug=eye.expand(self.ncam, 4, 4).clone(), lidar_aug=eye.clone(),
                      boxes=torch.zeros(0, 9), labels=torch.zeros(0, dtype=torch.long), token=f"toy{i}")


class ToyPretrainModel(nn.Module):
    """Masked reconstruction of point features and image pixels; per-sample mean losses.

    Args:
        mask_ratio: fraction of point features / pixels hidden (random per call; 0 → deterministic).
        dropout: dropout probability in the point MLP.
        nan_calls: forward-call numbers (1-based) whose loss is made NaN (for the NaN guard).
    """

    def __init__(self, mask_ratio: float = 0.5, dropout: float = 0.1, nan_calls: tuple[int, ...] = ()) -> None:
        super().__init__()
        self.mask_ratio, self.nan_calls, self.calls = mask_ratio, set(nan_calls), 0
        self.point_mlp = nn.Sequential(nn.Linear(5, 32), nn.GELU(), nn.Dropout(dropout), nn.LayerNorm(32),
                                       nn.Linear(32, 5))
        self.img_net = nn.Sequential(nn.Conv2d(3, 8, 3, padding=1), nn.GELU(), nn.Conv2d(8, 3, 3, padding=1))
        self.mask_token = nn.Parameter(torch.zeros(5))

    def forward(self, batch: Batch) -> ToyOutput:
        self.calls += 1
        pts, b = batch.points, batch.batch_idx
        if self.mask_ratio > 0:
            hide = torch.rand(pts.shape, device=pts.device) < self.mask_ratio
        else:
            hide = torch.zeros_like(pts, dtype=torch.bool)
        inp = torch.where(hide, self.mask_token.expand_as(pts), pts)
        err = (self.point_mlp(inp) - pts).pow(2).mean(-1)  # (P,)
        per_sample = torch.zeros(batch.batch_size, device=pts.device).index_add(0, b, err)
        counts = torch.bincount(b, minlength=batch.batch_size).clamp(min=1)
        point_loss = (per_sample / counts).mean()
        imgs = batch.images.flatten(0, 1)  # (B·Ncam, 3, H, W)
        if self.mask_ratio > 0:
            keep = (torch.rand(imgs.shape[0], 1, *imgs.shape[-2:], device=imgs.device) >= self.mask_ratio)
        else:
            keep = torch.ones(imgs.shape[0], 1, *imgs.shape[-2:], dtype=torch.bool, device=imgs.device)
        image_loss = (self.img_net(imgs * keep) - imgs).pow(2).mean()
        loss = point_loss + image_loss
        if self.calls in self.nan_calls:
            loss = loss * float("nan")
        return ToyOutput(loss=loss, terms={"points": point_loss, "image": image_loss})


def main(argv: list[str] | None = None) -> int:
    from unim2ae.train.loop import pretrain

    p = argparse.ArgumentParser()
    p.add_argument("--out", required=True)
    p.add_argument("--steps", type=int, default=6)
    p.add_argument("--batch-size", type=int, default=2)
    p.add_argument("--accum", type=int, default=1)
    p.add_argument("--ckpt-interval", type=int, default=2)
    p.add_argument("--mask-ratio", type=float, default=0.5)
    p.add_argument("--dropout", type=float, default=0.1)
    p.add_argument("--workers", type=int, default=0)
    p.add_argument("--resume", action="store_true")
    p.add_argument("--history", default="", help="write rank 0's history here as JSON")
    a = p.parse_args(argv)
    torch.set_num_threads(1)
    cfg = toy_config(steps=a.steps, batch_size=a.batch_size, accum_steps=a.accum, ckpt_interval=a.ckpt_interval,
                     num_workers=a.workers)
    model = build_toy_model(mask_ratio=a.mask_ratio, dropout=a.dropout)
    try:
        result = pretrain(model, ToyDataset(), cfg, a.out, config_yaml="toy: true\n", resume=a.resume)
    except Exception as e:  # the CLI's boundary: one line and the family's exit code
        from unim2ae.errors import report

        return report("toy", e)
    if a.history and int(os.environ.get("RANK", "0")) == 0:  # one writer: two ranks racing on one file corrupt it
        with open(a.history, "w") as f:
            json.dump(result.history, f)
    return 0


def build_toy_model(**kw) -> ToyPretrainModel:
    """The toy model with a fixed initialisation (seed 123)."""
    torch.manual_seed(123)
    return ToyPretrainModel(**kw)


def toy_config(**kw):
    """A TrainConfig for in-process toy runs."""
    from unim2ae.train.config import TrainConfig

    base = dict(steps=6, batch_size=2, lr=1e-2, warmup_steps=2, ckpt_interval=3, keep_last=3, log_interval=1,
                num_workers=0, device="cpu", progress=False)
    return replace(TrainConfig(), **{**base, **kw})


if __name__ == "__main__":
    sys.exit(main())
