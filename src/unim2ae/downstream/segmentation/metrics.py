"""Map IoU as the official ``evaluate_map`` (official-downstream §7.4), as an accumulator.

Per class ``k`` and threshold ``tau`` (0.35, 0.40, ..., 0.65), over every pixel of every frame of the split:
``TP += [p >= tau and gt]``, ``FP += [p >= tau and not gt]``, ``FN += [p < tau and gt]``;
``IoU = TP / (TP + FP + FN + 1e-7)``; the reported IoU of a class is its max over the thresholds (chosen on the
evaluated split itself, as official) and the mIoU is the mean of those maxima.

:class:`MapIoU` keeps the three counts as one ``(3, K, T)`` int64 tensor (``update`` per batch, ``compute`` at the
end). int64 is exact; the official float32 counters stop counting single pixels past 2**24 (a class of ~6 000 val
frames x 40 000 pixels exceeds it). Under DDP, sum ``counts`` over ranks (:meth:`MapIoU.all_reduce`) before
``compute``: the counts are sums, so the pooled IoU equals the single-process one.

Axis names: ``B`` batch, ``K`` classes, ``T`` thresholds, ``X', Y'`` raster cells.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch

from unim2ae.data.segmentation.rasters import SEG_CLASSES

MAP_THRESHOLDS: tuple[float, ...] = (0.35, 0.40, 0.45, 0.50, 0.55, 0.60, 0.65)
IOU_EPS = 1e-7


def confusion_counts(probs: torch.Tensor, masks: torch.Tensor, thresholds: Sequence[float]) -> torch.Tensor:
    """``probs [B, K, X', Y']`` in [0, 1], ``masks`` same shape (bool / 0-1) -> ``(3, K, T)`` int64 ``(TP, FP, FN)``
    summed over the batch and the pixels."""
    if probs.dim() != 4 or masks.shape != probs.shape:
        raise ValueError(f"confusion_counts: probs [B, K, X, Y] and masks of the same shape expected, got "
                         f"{tuple(probs.shape)} and {tuple(masks.shape)}")
    p = probs.detach().float().transpose(0, 1).flatten(1)  # (K, B * X' * Y')
    gt = masks.detach().bool().transpose(0, 1).flatten(1)
    positives = gt.sum(dim=1)  # (K,)
    tp, fp = [], []
    for tau in thresholds:  # T passes of K * N compares: no (K, N, T) tensor
        pred = p >= tau
        n_tp = (pred & gt).sum(dim=1)
        tp.append(n_tp)
        fp.append(pred.sum(dim=1) - n_tp)
    tp_t, fp_t = torch.stack(tp, dim=1), torch.stack(fp, dim=1)  # (K, T)
    return torch.stack([tp_t, fp_t, positives[:, None] - tp_t]).long()


@dataclass(frozen=True)
class MapIoUResult:
    """Attributes: iou ``(K, T)`` fp64 per class and threshold; best ``(K,)`` the max over T; best_threshold
    ``(K,)``; miou the mean of ``best``; classes / thresholds the names and values of the axes."""

    classes: tuple[str, ...]
    thresholds: tuple[float, ...]
    iou: torch.Tensor
    best: torch.Tensor
    best_threshold: tuple[float, ...]
    miou: float

    def as_dict(self) -> dict[str, float]:
        """Flat metrics: ``<class>/iou@max``, ``<class>/iou@0.35`` ..., ``mean/iou@max`` (the mIoU)."""
        out: dict[str, float] = {}
        for k, name in enumerate(self.classes):
            out[f"{name}/iou@max"] = float(self.best[k])
            for t, tau in enumerate(self.thresholds):
                out[f"{name}/iou@{tau:.2f}"] = float(self.iou[k, t])
        out["mean/iou@max"] = self.miou
        return out


class MapIoU:
    """Accumulate ``(TP, FP, FN)`` per class and threshold over batches; :meth:`compute` the pooled IoUs."""

    def __init__(self, classes: Sequence[str] = SEG_CLASSES, thresholds: Sequence[float] = MAP_THRESHOLDS,
                 device: torch.device | str = "cpu"):
        if not classes or not thresholds:
            raise ValueError("MapIoU: needs at least one class and one threshold")
        self.classes = tuple(classes)
        self.thresholds = tuple(float(t) for t in thresholds)
        self.counts = torch.zeros(3, len(self.classes), len(self.thresholds), dtype=torch.long, device=device)

    def reset(self) -> None:
        self.counts.zero_()

    def update(self, probs: torch.Tensor, masks: torch.Tensor) -> None:
        """Add one batch: ``probs [B, K, X', Y']`` (sigmoid outputs), ``masks`` the ground truth of the same shape."""
        if probs.dim() != 4 or probs.shape[1] != len(self.classes):
            raise ValueError(f"MapIoU.update: probs must be [B, {len(self.classes)}, X, Y], got {tuple(probs.shape)}")
        self.counts += confusion_counts(probs, masks, self.thresholds).to(self.counts.device)

    def all_reduce(self) -> None:
        """Sum the counts over the ranks of the default process group (no-op without one)."""
        import torch.distributed as dist

        if dist.is_available() and dist.is_initialized():
            dist.all_reduce(self.counts, op=dist.ReduceOp.SUM)

    def compute(self) -> MapIoUResult:
        tp, fp, fn = self.counts.double().cpu()
        iou = tp / (tp + fp + fn + IOU_EPS)
        best, arg = iou.max(dim=1)
        return MapIoUResult(self.classes, self.thresholds, iou, best,
                            tuple(self.thresholds[int(i)] for i in arg), float(best.mean()))
