"""Segmentation losses (official-downstream §7.3): one sigmoid focal loss per map class, named ``seg_<class>``.

``focal(x, t) = BCE(x, t) * (1 - p_t) ** gamma`` with ``p = sigmoid(x)``, ``p_t = p t + (1 - p)(1 - t)``, gamma 2 and
no alpha weighting (official ``alpha = -1``), averaged over every cell of the batch (``B * X' * Y'``). The official
terms ``loss/map/<class>/focal`` are summed with weight 1 each; here they go through
:func:`unim2ae.losses.weighted_sum`. Computed in fp32 with autocast off, whatever the caller's precision.

Axis names: ``B`` batch, ``K`` classes, ``X', Y'`` raster cells (x-major).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F

from unim2ae.data.segmentation.rasters import SEG_CLASSES


def loss_names(classes: Sequence[str] = SEG_CLASSES) -> tuple[str, ...]:
    """``("seg_drivable_area", ..., "seg_divider")`` for the official classes."""
    return tuple(f"seg_{c}" for c in classes)


SEGMENTATION_LOSS_NAMES: tuple[str, ...] = loss_names()


def sigmoid_focal_loss(logits: torch.Tensor, targets: torch.Tensor, gamma: float = 2.0,
                       alpha: float | None = None) -> torch.Tensor:
    """Mean sigmoid focal loss (fp32). ``logits`` and ``targets`` of one shape (targets 0/1, any dtype) -> scalar.

    ``alpha``: ``None`` (official) weighs positives and negatives alike; else ``alpha`` / ``1 - alpha``.
    """
    if logits.shape != targets.shape:
        raise ValueError(f"sigmoid_focal_loss: logits {tuple(logits.shape)} and targets {tuple(targets.shape)} differ")
    with torch.autocast(device_type=logits.device.type, enabled=False):
        x, t = logits.float(), targets.float()
        p = torch.sigmoid(x)
        ce = F.binary_cross_entropy_with_logits(x, t, reduction="none")
        p_t = p * t + (1 - p) * (1 - t)
        loss = ce * (1 - p_t) ** gamma
        if alpha is not None:
            loss = (alpha * t + (1 - alpha) * (1 - t)) * loss
        return loss.mean()


def segmentation_losses(logits: torch.Tensor, masks: torch.Tensor, classes: Sequence[str] = SEG_CLASSES,
                        gamma: float = 2.0) -> dict[str, torch.Tensor]:
    """One focal term per class.

    Args:
        logits: ``[B, K, X', Y']`` (any float dtype); masks: ``[B, K, X', Y']`` bool / 0-1 ground truth.
        classes: the ``K`` class names, in channel order.
    Returns:
        ``{"seg_<class>": scalar fp32}`` in class order (each the mean over ``B * X' * Y'``).
    """
    if logits.dim() != 4 or logits.shape[1] != len(classes):
        raise ValueError(f"segmentation_losses: logits must be [B, {len(classes)}, X, Y], got {tuple(logits.shape)}")
    if masks.shape != logits.shape:
        raise ValueError(f"segmentation_losses: masks {tuple(masks.shape)} must match logits {tuple(logits.shape)} "
                         "(the raster grid of the head)")
    return {name: sigmoid_focal_loss(logits[:, k], masks[:, k], gamma)
            for k, name in enumerate(loss_names(classes))}
