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

Two targets (:data:`TARGETS`): ``objects``, the occupancy above, and ``map``, the six BEV map-segmentation classes
(``SEG_CLASSES``: the rasters a segmentation run learns, from the dataroot's map expansion) rasterised on the same
LiDAR BEV grid (:func:`raster_grid`), predicted by a 6-output probe (one class-balanced BCE per class) and scored by
the mean over classes of the pooled held-out IoU at probability 0.5 (``val_iou``; per class in ``class_iou``). The
map probe asks what the object probe asks, for the layers the segmentation tables need: how much of the map the
frozen LiDAR features carry before any fine-tuning.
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
TARGETS = ("objects", "map", "camera_map")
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


def raster_grid(grid: VoxelGrid):
    """The :class:`~unim2ae.data.segmentation.rasters.MapGrid` whose cells are the BEV cells of ``grid`` (its x and
    y ranges and cell size; ``grid``'s cells must be square), so that map rasters and the encoder's BEV map share
    the ``[X, Y]`` axes. The devkit draws a raster half a cell off the nominal centres (the rasters' module), as
    every segmentation target does."""
    from unim2ae.data.segmentation.rasters import MapGrid

    (x0, y0, _), (x1, y1, _) = grid.min_xyz, grid.max_xyz
    vx, vy = float(grid.voxel_size[0]), float(grid.voxel_size[1])
    if abs(vx - vy) > 1e-9:
        raise ValueError(f"the map probe needs square BEV cells, the LiDAR grid has {vx} x {vy} m")
    return MapGrid((float(x0), float(x1)), (float(y0), float(y1)), vx)


def make_probe(kind: str, channels: int, hidden: int, outputs: int = 1) -> nn.Module:
    if kind == "linear":
        return nn.Conv2d(channels, outputs, 1)
    if kind == "conv":
        return nn.Sequential(nn.Conv2d(channels, hidden, 3, padding=1), nn.ReLU(),
                             nn.Conv2d(hidden, hidden, 3, padding=1), nn.ReLU(), nn.Conv2d(hidden, outputs, 1))
    raise ValueError(f"unknown probe {kind!r}; known: {PROBES}")


def check_raster_grid(map_truth, grid: VoxelGrid, who: str) -> None:
    """Refuse rasters (``map_truth.grid``) whose cells are not ``grid``'s BEV cells (see :func:`raster_grid`)."""
    if tuple(map_truth.grid.shape) != tuple(grid.grid_size[:2]):
        raise ValueError(f"{who}: the rasters' grid {map_truth.grid.shape} is not the LiDAR BEV grid "
                         f"{tuple(grid.grid_size[:2])}; use probe.raster_grid(grid)")


def map_target(map_truth, keyframe, lidar_aug: torch.Tensor) -> torch.Tensor:
    """``[6, X, Y]`` bool: the map rasters of ``keyframe`` under ``lidar_aug (4, 4)`` (``SEG_CLASSES`` order)."""
    return torch.from_numpy(map_truth.masks(keyframe, lidar_aug.double().numpy()).copy())


@torch.no_grad()
def encoder_features(detector, dataset, map_truth=None) -> tuple[torch.Tensor, torch.Tensor]:
    """The frozen LiDAR BEV map and the target of every keyframe of ``dataset``.

    ``map_truth``: None for the object-occupancy target; a
    :class:`~unim2ae.data.segmentation.ground_truth.MapGroundTruth` on :func:`raster_grid` of the detector's grid
    (and ``dataset``'s dataroot) for the map target.

    Returns ``(feats [N, C, X, Y] fp32, targets)``, x-major on the LiDAR grid: targets ``[N, X, Y]`` bool (objects)
    or ``[N, 6, X, Y]`` bool (map, ``SEG_CLASSES`` order).
    """
    from unim2ae.data.batch import collate

    if map_truth is not None:
        check_raster_grid(map_truth, detector.grid, "map probe")
    detector.eval()
    feats, targets = [], []
    for i in range(len(dataset)):
        batch = collate([dataset[i]])
        feats.append(detector.lidar_map(batch)[0].float())
        if map_truth is None:
            targets.append(box_occupancy(batch.boxes[0], detector.grid))
        else:
            targets.append(map_target(map_truth, dataset.keyframes[i], batch.lidar_aug[0]))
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


def class_ious(logits: torch.Tensor, targets: torch.Tensor, threshold: float = 0.5) -> tuple[float, ...]:
    """:func:`iou` of each class of ``logits`` / ``targets [N, K, X, Y]``, pooled over the keyframes."""
    return tuple(iou(logits[:, k], targets[:, k], threshold) for k in range(targets.shape[1]))


def mean_iou(ious: tuple[float, ...]) -> float:
    """The mean of the classes' IoUs, NaN classes (absent and never predicted) left out; NaN when all are."""
    kept = [v for v in ious if not math.isnan(v)]
    return sum(kept) / len(kept) if kept else math.nan


def train_probe(kind: str, feats: torch.Tensor, targets: torch.Tensor, cfg: ProbeConfig, seed: int) -> nn.Module:
    """Fit a ``kind`` probe on ``feats [N, C, X, Y]`` -> ``targets [N, X, Y]`` (one output) or ``[N, K, X, Y]``
    (``K`` outputs, each class balanced by its own positive weight); class-balanced BCE, Adam."""
    gen = torch.Generator().manual_seed(seed)
    multi = targets.dim() == 4
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        probe = make_probe(kind, feats.shape[1], cfg.hidden, targets.shape[1] if multi else 1)
    if multi:
        pos = targets.sum(dim=(0, 2, 3)).clamp(min=1)
        pos_weight = ((targets[:, 0].numel() - pos) / pos).view(-1, 1, 1)
    else:
        pos = targets.sum().clamp(min=1)
        pos_weight = ((targets.numel() - pos) / pos).reshape(1)
    loss_fn = nn.BCEWithLogitsLoss(pos_weight=pos_weight)
    opt = torch.optim.Adam(probe.parameters(), lr=cfg.lr)
    y = targets.float()
    with torch.enable_grad():
        _fit(probe, opt, loss_fn, feats, y, cfg, gen, multi)
    return probe.eval()


def _fit(probe, opt, loss_fn, feats, y, cfg: ProbeConfig, gen, multi: bool = False) -> None:
    for _ in range(cfg.steps):
        idx = torch.randint(0, feats.shape[0], (min(cfg.batch, feats.shape[0]),), generator=gen)
        out = probe(feats[idx])
        loss = loss_fn(out if multi else out[:, 0], y[idx])
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()


@dataclass(frozen=True)
class ProbeResult:
    """One probe of one encoder: the held-out IoU (percent) and the training IoU (percent) for reference;
    ``feature_rank`` the :func:`effective_rank` of the encoder's raw held-out features (the same for each probe
    of an encoder). ``target`` (:data:`TARGETS`): for ``map`` the IoUs are the mean over classes and
    ``class_iou`` the held-out IoU (percent) of each class of ``SEG_CLASSES``."""

    variant: str
    probe: str
    seed: int
    val_iou: float
    train_iou: float
    feature_rank: float = math.nan
    target: str = "objects"
    class_iou: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        if self.target not in TARGETS:
            raise ValueError(f"unknown probe target {self.target!r}; known: {TARGETS}")
        object.__setattr__(self, "class_iou", tuple(float(v) for v in self.class_iou))


def standardise(train: torch.Tensor, *others: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """Per-channel ``(x - mean) / std`` of ``[N, C, X, Y]`` maps, the statistics from ``train`` (every cell);
    a constant channel keeps std 1."""
    mean = train.mean(dim=(0, 2, 3), keepdim=True)
    std = train.std(dim=(0, 2, 3), keepdim=True)
    std = torch.where(std > 1e-6, std, torch.ones_like(std))
    return tuple((x - mean) / std for x in (train, *others))


def run_probes(detector, train_set, val_set, variant: str, seeds: int, cfg: ProbeConfig,
               map_truths=None) -> list[ProbeResult]:
    """Every probe kind x seed ``0..seeds-1`` on the frozen encoder of ``detector``; ``map_truths``:
    ``(train, val)`` :class:`~unim2ae.data.segmentation.ground_truth.MapGroundTruth` on :func:`raster_grid` for
    the map target (None: objects)."""
    tr_truth, va_truth = map_truths if map_truths is not None else (None, None)
    tr_x, tr_y = encoder_features(detector, train_set, tr_truth)
    va_x, va_y = encoder_features(detector, val_set, va_truth)
    return fit_and_score(tr_x, tr_y, va_x, va_y, variant, seeds, cfg, "objects" if map_truths is None else "map")


def fit_and_score(tr_x: torch.Tensor, tr_y: torch.Tensor, va_x: torch.Tensor, va_y: torch.Tensor, variant: str,
                  seeds: int, cfg: ProbeConfig, target: str = "objects") -> list[ProbeResult]:
    """Every probe kind x seed on frozen features ``[N, C, X, Y]`` (training ``tr_*``, held-out ``va_*``):
    standardised with the training statistics, each probe trained on the training keyframes and scored on both.
    Targets ``[N, X, Y]`` (``objects``) or ``[N, K, X, Y]`` (the map targets: scored by the mean class IoU)."""
    if target not in TARGETS:
        raise ValueError(f"unknown probe target {target!r}; known: {TARGETS}")
    rank = effective_rank(va_x)
    tr_x, va_x = standardise(tr_x, va_x)
    out = []
    for kind in PROBES:
        for s in range(seeds):
            probe = train_probe(kind, tr_x, tr_y, cfg, seed=s)
            with torch.no_grad():
                if target == "objects":
                    out.append(ProbeResult(variant, kind, s, 100 * iou(probe(va_x)[:, 0], va_y, cfg.threshold),
                                           100 * iou(probe(tr_x)[:, 0], tr_y, cfg.threshold), rank))
                    continue
                va = class_ious(probe(va_x), va_y, cfg.threshold)
                tr = class_ious(probe(tr_x), tr_y, cfg.threshold)
                out.append(ProbeResult(variant, kind, s, 100 * mean_iou(va), 100 * mean_iou(tr), rank, target,
                                       tuple(100 * v for v in va)))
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
