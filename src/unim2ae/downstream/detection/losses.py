"""TransFusion training losses (reference §4.5-§4.6), pure functions in fp32 with autocast off.

Terms (each already carries its official weight; sum them with weight 1):
- ``det_heatmap``: Gaussian focal loss (α 2, γ 4) of the dense heatmap against the Gaussian targets,
  normalised by the number of peak cells (``T == 1``) in the batch;
- ``det_cls``: sigmoid focal loss (γ 2, α 0.25) of every query's class logits, background = all-zero target,
  normalised by the number of positives in the batch;
- ``det_bbox``: ``loss_bbox_weight ·`` L1 of the positives' box codes, channels weighted by ``code_weights``,
  normalised by the number of positives in the batch.
The mean IoU3D of the matched queries is returned beside the terms, detached (logged, not a loss).
Axis names: ``B`` batch, ``Q`` queries, ``K`` classes, ``X, Y`` the head's x-major BEV map, ``G_b`` GT boxes.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from unim2ae.downstream.detection.assigner import hungarian_assign
from unim2ae.downstream.detection.box_coder import CODE_SIZE, BoxCoder
from unim2ae.downstream.detection.gaussian import heatmap_targets
from unim2ae.downstream.detection.outputs import TransFusionOutput

DETECTION_LOSS_NAMES: tuple[str, ...] = ("det_heatmap", "det_cls", "det_bbox")
OFFICIAL_CODE_WEIGHTS: tuple[float, ...] = (1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 0.2, 0.2)


@dataclass(frozen=True)
class DetectionLosses:
    """``terms``: ``{name: scalar}`` fp32 for :data:`DETECTION_LOSS_NAMES`; ``matched_iou``: scalar, detached."""

    terms: dict[str, torch.Tensor]
    matched_iou: torch.Tensor


def gaussian_focal_loss(logits: torch.Tensor, target: torch.Tensor, alpha: float = 2.0, gamma: float = 4.0,
                        eps: float = 1e-12) -> torch.Tensor:
    """``logits (B, K, X, Y)``, ``target`` of the same shape in [0, 1] -> scalar.

    ``p = clamp(σ(logits), 1e-4, 1 − 1e-4)``; ``Σ [−log(p + ε)(1 − p)^α·[T = 1] − log(1 − p + ε)·p^α·(1 − T)^γ]
    / max(#(T = 1), 1)``.
    """
    if logits.shape != target.shape:
        raise ValueError(f"gaussian_focal_loss: logits {tuple(logits.shape)} != target {tuple(target.shape)}")
    with torch.autocast(device_type=logits.device.type, enabled=False):
        p = logits.float().sigmoid().clamp(1e-4, 1 - 1e-4)
        t = target.float()
        peak = t.eq(1)
        pos = -(p + eps).log() * (1 - p).pow(alpha) * peak
        neg = -(1 - p + eps).log() * p.pow(alpha) * (1 - t).pow(gamma)
        return (pos + neg).sum() / peak.sum().clamp_min(1)


def sigmoid_focal_loss(logits: torch.Tensor, labels: torch.Tensor, weights: torch.Tensor | None,
                       avg_factor: float | torch.Tensor, gamma: float = 2.0, alpha: float = 0.25) -> torch.Tensor:
    """``logits (N, K)``, ``labels (N,)`` int in ``[0, K]`` (``K`` = background), ``weights (N,)`` or None -> scalar.

    Per element ``−α(1 − p)^γ log p`` at the label's class, ``−(1 − α)p^γ log(1 − p)`` elsewhere; rows × weight;
    ``Σ / avg_factor``.
    """
    N, K = logits.shape
    if labels.shape != (N,) or (weights is not None and weights.shape != (N,)):
        raise ValueError(f"sigmoid_focal_loss: logits {(N, K)} need labels and weights (N,), got "
                         f"{tuple(labels.shape)}, {None if weights is None else tuple(weights.shape)}")
    with torch.autocast(device_type=logits.device.type, enabled=False):
        x = logits.float()
        t = F.one_hot(labels.long(), K + 1)[:, :K].float()  # background -> all zeros
        p = x.sigmoid()
        pt = (1 - p) * t + p * (1 - t)  # probability of the wrong answer
        w = (alpha * t + (1 - alpha) * (1 - t)) * pt.pow(gamma)
        loss = F.binary_cross_entropy_with_logits(x, t, reduction="none") * w
        if weights is not None:
            loss = loss * weights.float()[:, None]
        return loss.sum() / avg_factor


def l1_loss(pred: torch.Tensor, target: torch.Tensor, weights: torch.Tensor,
            avg_factor: float | torch.Tensor) -> torch.Tensor:
    """``Σ |pred − target| · weights / avg_factor`` (all of one shape) -> scalar fp32."""
    if not pred.shape == target.shape == weights.shape:
        raise ValueError(f"l1_loss: shapes differ: {tuple(pred.shape)}, {tuple(target.shape)}, {tuple(weights.shape)}")
    with torch.autocast(device_type=pred.device.type, enabled=False):
        return ((pred.float() - target.float()).abs() * weights.float()).sum() / avg_factor


def transfusion_losses(
    out: TransFusionOutput,
    gt_boxes: Sequence[torch.Tensor],
    gt_labels: Sequence[torch.Tensor],
    coder: BoxCoder,
    code_weights: Sequence[float] = OFFICIAL_CODE_WEIGHTS,
    loss_bbox_weight: float = 0.25,
    *,
    min_radius: int = 2,
    gaussian_overlap: float = 0.1,
) -> DetectionLosses:
    """All TransFusion terms of one batch (official §4.5-§4.6).

    Per sample: Hungarian assignment of the ``Q`` decoded queries (detached) to its GT; class target = the matched
    GT's label, background ``K`` elsewhere (every query weighs 1); box target ``coder.encode`` of the matched GT at
    positives; Gaussian heatmap targets of all its GT. ``num_pos`` counts positives over the whole batch.

    Args:
        out: the head's predictions (``heatmap (B, K, Q)``, box channels ``(B, ·, Q)``, ``dense_heatmap (B, K, X, Y)``).
        gt_boxes: ``B`` tensors ``(G_b, 9)``; gt_labels: ``B`` tensors ``(G_b,)`` int in ``[0, K)``.
        coder: the head's box coder (its ``feature_size`` must be the dense heatmap's ``(X, Y)``).
        code_weights: 10 per-channel L1 weights; loss_bbox_weight: the L1 term's weight.
    """
    B, K, Q = out.heatmap.shape
    if len(gt_boxes) != B or len(gt_labels) != B:
        raise ValueError(f"transfusion_losses: {B} samples but {len(gt_boxes)} GT box and {len(gt_labels)} label sets")
    if tuple(out.dense_heatmap.shape) != (B, K, *coder.feature_size):
        raise ValueError(f"transfusion_losses: dense_heatmap {tuple(out.dense_heatmap.shape)} != "
                         f"(B, K, X, Y) = {(B, K, *coder.feature_size)} of the coder")
    if len(code_weights) != CODE_SIZE:
        raise ValueError(f"transfusion_losses: {len(code_weights)} code weights, expected {CODE_SIZE}")
    device = out.heatmap.device
    with torch.autocast(device_type=device.type, enabled=False):
        code = out.box_code().float()  # (B, Q, 10)
        boxes_pred = coder.decode(code.detach())  # (B, Q, 9)
        labels, targets, positives, heat, ious = [], [], [], [], []
        for b in range(B):
            gt, gl = gt_boxes[b].to(device).float(), gt_labels[b].to(device).long()
            a = hungarian_assign(out.heatmap[b].detach().T, boxes_pred[b], gt, gl, coder)
            pos = a.positive  # (Q,)
            idx = a.gt_index.clamp_min(0)
            if gt.shape[0] > 0:
                labels.append(torch.where(pos, gl[idx], K))
                targets.append(coder.encode(gt)[idx] * pos[:, None])
            else:
                labels.append(torch.full((Q,), K, dtype=torch.long, device=device))
                targets.append(torch.zeros(Q, CODE_SIZE, device=device))
            positives.append(pos)
            ious.append((a.matched_iou * pos).sum() / pos.sum().clamp_min(1))
            heat.append(heatmap_targets(gt, gl, coder, K, min_radius, gaussian_overlap))
        pos = torch.stack(positives)  # (B, Q)
        num_pos = pos.sum().clamp_min(1)  # the whole batch, as the official (a tensor: no host sync)
        cls = sigmoid_focal_loss(out.heatmap.float().permute(0, 2, 1).reshape(B * Q, K), torch.stack(labels).view(-1),
                                 None, num_pos)
        weights = pos[..., None] * torch.tensor(code_weights, dtype=torch.float32, device=device)
        bbox = loss_bbox_weight * l1_loss(code, torch.stack(targets), weights, num_pos)
        terms = {
            "det_heatmap": gaussian_focal_loss(out.dense_heatmap, torch.stack(heat)),
            "det_cls": cls,
            "det_bbox": bbox,
        }
        return DetectionLosses(terms=terms, matched_iou=torch.stack(ious).mean().detach())
