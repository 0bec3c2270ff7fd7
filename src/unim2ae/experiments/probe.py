"""A frozen probe: how much object layout the LiDAR encoder's BEV features carry, before any fine-tuning.

The detector's LiDAR encoder (pre-trained export, or randomly initialised for ``scratch``) is frozen; its dense BEV
map ``[C, X, Y]`` (x-major, zeros where no voxel) is computed once per keyframe (test pipeline, no augmentation),
and a probe is trained on the training keyframes to predict BEV object occupancy (cells whose centre lies inside
a GT box footprint, class-agnostic) and scored on held-out keyframes by the IoU of the occupied cells at
probability 0.5, pooled over the keyframes. The features are standardised per channel with the training
keyframes' mean and standard deviation first (MAE's linear-probe BatchNorm without affine parameters), so a probe
sees every encoder at the same scale. Two probes: ``linear`` (a 1 x 1 conv) and ``conv`` (two 3 x 3 conv +
ReLU layers and a 1 x 1 conv). The loss is the class-balanced BCE (positive weight = negative / positive cells of
the training set), the same for every encoder; nothing is tuned per variant.

Beside the IoU, :func:`effective_rank` of the raw held-out features says how many directions the encoder's BEV
features really use (a pre-training that collapses them to a few directions shows here before any probe).
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

from unim2ae.geometry.voxel_grid import VoxelGrid

PROBES = ("linear", "conv")
# bumped whenever the protocol changes, so that stored results of another protocol are recomputed
# (1: raw features; 2: features standardised per channel with the training statistics; 3: 2 + the features'
# effective rank)
PROTOCOL = 3


@dataclass(frozen=True)
class ProbeConfig:
    """Attributes: steps / lr / batch of the probe's Adam training; hidden width of the ``conv`` probe."""

    steps: int = 300
    lr: float = 1e-2
    batch: int = 8
    hidden: int = 32
    threshold: float = 0.5


def box_occupancy(boxes: torch.Tensor, grid: VoxelGrid) -> torch.Tensor:
    """``[X, Y]`` bool: the BEV cells of ``grid`` whose centre lies inside the footprint of one of ``boxes``.

    The footprint test is :func:`unim2ae.data.detection.box_ops.points_in_boxes` (float64) on the cell centres,
    every box made infinitely tall (a BEV cell has no height).

    Args:
        boxes: ``(M, 9)`` ``(x, y, z, l, w, h, yaw, vx, vy)`` in the grid's frame (l along the heading, yaw
            counter-clockwise from +x).
    """
    from unim2ae.data.detection.box_ops import points_in_boxes

    centres = grid.dense_centers()[:, :, 0, :2]  # [X, Y, 2]
    X, Y = centres.shape[:2]
    if boxes.shape[0] == 0:
        return torch.zeros(X, Y, dtype=torch.bool, device=boxes.device)
    cells = np.zeros((X * Y, 3))
    cells[:, :2] = centres.reshape(-1, 2).numpy()
    footprints = boxes.detach().cpu().double().numpy()[:, :7].copy()
    footprints[:, 2], footprints[:, 5] = 0.0, np.inf
    inside = points_in_boxes(cells, footprints).any(axis=1)
    return torch.from_numpy(inside).view(X, Y).to(boxes.device)


def make_probe(kind: str, channels: int, hidden: int) -> nn.Module:
    if kind == "linear":
        return nn.Conv2d(channels, 1, 1)
    if kind == "conv":
        return nn.Sequential(nn.Conv2d(channels, hidden, 3, padding=1), nn.ReLU(),
                             nn.Conv2d(hidden, hidden, 3, padding=1), nn.ReLU(), nn.Conv2d(hidden, 1, 1))
    raise ValueError(f"unknown probe {kind!r}; known: {PROBES}")


@torch.no_grad()
def encoder_features(detector, dataset) -> tuple[torch.Tensor, torch.Tensor]:
    """The frozen LiDAR BEV map and the occupancy target of every keyframe of ``dataset``.

    Returns ``(feats [N, C, X, Y] fp32, targets [N, X, Y] bool)``, x-major on the LiDAR grid.
    """
    from unim2ae.data.batch import collate

    detector.eval()
    feats, targets = [], []
    for i in range(len(dataset)):
        batch = collate([dataset[i]])
        feats.append(detector.lidar_map(batch)[0].float())
        targets.append(box_occupancy(batch.boxes[0], detector.grid))
    return torch.stack(feats), torch.stack(targets)


def effective_rank(feats: torch.Tensor) -> float:
    """The effective rank (Roy & Vetterli 2007) of BEV features ``[N, C, X, Y]``: ``exp`` of the entropy of the
    normalised squared singular values of the centred ``(cells, C)`` matrix, over the cells where some channel is
    non-zero (cells with no voxel are zeros and carry nothing). ``k`` equal directions give ``k``; one gives 1.
    In float64, whatever the input dtype."""
    x = feats.permute(0, 2, 3, 1).reshape(-1, feats.shape[1]).double()
    x = x[x.abs().sum(1) > 0]
    if x.shape[0] < 2:
        return math.nan
    energy = torch.linalg.svdvals(x - x.mean(0)).square()
    if energy.sum() <= 0:
        return math.nan
    p = energy / energy.sum()
    p = p[p > 0]
    return float(torch.exp(-(p * p.log()).sum()))


def iou(logits: torch.Tensor, targets: torch.Tensor, threshold: float = 0.5) -> float:
    """Pooled IoU of ``sigmoid(logits) > threshold`` against ``targets`` (same shape); NaN when both are empty."""
    pred = torch.sigmoid(logits) > threshold
    inter = (pred & targets).sum().item()
    union = (pred | targets).sum().item()
    return inter / union if union else math.nan


def train_probe(kind: str, feats: torch.Tensor, targets: torch.Tensor, cfg: ProbeConfig, seed: int) -> nn.Module:
    """Fit a ``kind`` probe on ``feats [N, C, X, Y]`` -> ``targets [N, X, Y]`` (class-balanced BCE, Adam)."""
    gen = torch.Generator().manual_seed(seed)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        probe = make_probe(kind, feats.shape[1], cfg.hidden)
    pos = targets.sum().clamp(min=1)
    pos_weight = ((targets.numel() - pos) / pos).reshape(1)
    loss_fn = nn.BCEWithLogitsLoss(pos_weight=pos_weight)
    opt = torch.optim.Adam(probe.parameters(), lr=cfg.lr)
    y = targets.float()
    with torch.enable_grad():
        _fit(probe, opt, loss_fn, feats, y, cfg, gen)
    return probe.eval()


def _fit(probe, opt, loss_fn, feats, y, cfg: ProbeConfig, gen) -> None:
    for _ in range(cfg.steps):
        idx = torch.randint(0, feats.shape[0], (min(cfg.batch, feats.shape[0]),), generator=gen)
        loss = loss_fn(probe(feats[idx])[:, 0], y[idx])
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()


@dataclass(frozen=True)
class ProbeResult:
    """One probe of one encoder: the held-out IoU (percent) and the training IoU (percent) for reference;
    ``feature_rank`` the :func:`effective_rank` of the encoder's raw held-out features (the same for each probe
    of an encoder)."""

    variant: str
    probe: str
    seed: int
    val_iou: float
    train_iou: float
    feature_rank: float = math.nan


def standardise(train: torch.Tensor, *others: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """Per-channel ``(x - mean) / std`` of ``[N, C, X, Y]`` maps, the statistics from ``train`` (every cell);
    a constant channel keeps std 1."""
    mean = train.mean(dim=(0, 2, 3), keepdim=True)
    std = train.std(dim=(0, 2, 3), keepdim=True)
    std = torch.where(std > 1e-6, std, torch.ones_like(std))
    return tuple((x - mean) / std for x in (train, *others))


def run_probes(detector, train_set, val_set, variant: str, seeds: int, cfg: ProbeConfig) -> list[ProbeResult]:
    """Every probe kind x seed ``0..seeds-1`` on the frozen encoder of ``detector``."""
    tr_x, tr_y = encoder_features(detector, train_set)
    va_x, va_y = encoder_features(detector, val_set)
    rank = effective_rank(va_x)
    tr_x, va_x = standardise(tr_x, va_x)
    out = []
    for kind in PROBES:
        for s in range(seeds):
            probe = train_probe(kind, tr_x, tr_y, cfg, seed=s)
            with torch.no_grad():
                out.append(ProbeResult(variant, kind, s, 100 * iou(probe(va_x)[:, 0], va_y, cfg.threshold),
                                       100 * iou(probe(tr_x)[:, 0], tr_y, cfg.threshold), rank))
    return out


def write_results(path: Path, results: list[ProbeResult], source: str) -> None:
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Path(path).write_text(json.dumps({"encoder": source, "protocol": PROTOCOL,
                                      "results": [asdict(r) for r in results]}, indent=1) + "\n")


def read_results(path: Path, protocol: int | None = PROTOCOL) -> list[ProbeResult]:
    """The stored results; ``[]`` when they were made by another protocol (``protocol=None``: any)."""
    data = json.loads(Path(path).read_text())
    if protocol is not None and data.get("protocol", 1) != protocol:
        return []
    return [ProbeResult(**r) for r in data["results"]]
