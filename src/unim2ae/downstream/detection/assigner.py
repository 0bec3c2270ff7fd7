"""Hungarian assignment of proposals to GT boxes (reference §4.5), one sample at a time.

Cost of query ``i`` for GT ``j`` (all on detached fp32 copies):

    ``C = cls_weight · focal(i, label_j) + reg_weight · |xy_i − xy_j|₁ (range-normalised) − iou_weight · IoU3D(i, j)``

minimised by ``scipy.optimize.linear_sum_assignment``; matched queries are positives, all others negatives.
Axis names: ``Q`` queries, ``K`` classes, ``G`` GT boxes of the sample.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from scipy.optimize import linear_sum_assignment

from unim2ae.downstream.detection.box_coder import BoxCoder
from unim2ae.downstream.detection.iou import iou_3d

# stands in for a non-finite cost: the matching still completes; the loss then shows the non-finite prediction
_BAD_COST = 1e6


@dataclass(frozen=True)
class Assignment:
    """``gt_index (Q,)`` int64: the GT matched to each query, -1 = negative; ``matched_iou (Q,)`` fp32: IoU3D
    of each matched pair clamped to [0, 1], 0 for negatives (logged only)."""

    gt_index: torch.Tensor
    matched_iou: torch.Tensor

    @property
    def positive(self) -> torch.Tensor:
        """``(Q,)`` bool."""
        return self.gt_index >= 0


def focal_cost(cls_logits: torch.Tensor, labels: torch.Tensor, alpha: float = 0.25, gamma: float = 2.0,
               eps: float = 1e-12) -> torch.Tensor:
    """mmdet-style focal matching cost. ``cls_logits (Q, K)``, ``labels (G,)`` -> ``(Q, G)`` ``pos − neg`` at the
    GT's class, with ``pos = −log(p + ε)·α·(1 − p)^γ``, ``neg = −log(1 − p + ε)·(1 − α)·p^γ``, ``p = σ(logit)``."""
    p = cls_logits.float().sigmoid()
    pos = -(p + eps).log() * alpha * (1 - p).pow(gamma)
    neg = -(1 - p + eps).log() * (1 - alpha) * p.pow(gamma)
    return (pos - neg)[:, labels]


def bev_l1_cost(boxes_pred: torch.Tensor, boxes_gt: torch.Tensor, coder: BoxCoder) -> torch.Tensor:
    """``(Q, ≥3)``, ``(G, ≥3)`` -> ``(Q, G)`` L1 distance of the x, y centres normalised by the grid's range."""
    a = coder.grid.normalize(boxes_pred[:, :3])[:, :2]
    b = coder.grid.normalize(boxes_gt[:, :3])[:, :2]
    return (a[:, None] - b[None]).abs().sum(dim=-1)


def assignment_cost(
    cls_logits: torch.Tensor,
    boxes_pred: torch.Tensor,
    boxes_gt: torch.Tensor,
    labels_gt: torch.Tensor,
    coder: BoxCoder,
    cls_weight: float = 0.15,
    reg_weight: float = 0.25,
    iou_weight: float = 0.25,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The matching cost and the IoU3D it used: ``(cost (Q, G), iou (Q, G))`` fp32, no graph."""
    with torch.no_grad(), torch.autocast(device_type=cls_logits.device.type, enabled=False):
        iou = iou_3d(boxes_pred.detach(), boxes_gt.detach())
        cost = (
            cls_weight * focal_cost(cls_logits.detach(), labels_gt)
            + reg_weight * bev_l1_cost(boxes_pred.detach(), boxes_gt.detach(), coder)
            - iou_weight * iou
        )
    return cost, iou


def hungarian_assign(
    cls_logits: torch.Tensor,
    boxes_pred: torch.Tensor,
    boxes_gt: torch.Tensor,
    labels_gt: torch.Tensor,
    coder: BoxCoder,
    cls_weight: float = 0.15,
    reg_weight: float = 0.25,
    iou_weight: float = 0.25,
) -> Assignment:
    """One-to-one assignment of ``Q`` proposals to ``G`` GT boxes of one sample (official HungarianAssigner3D).

    Args:
        cls_logits: ``(Q, K)`` class logits of the queries. boxes_pred: ``(Q, 9)`` decoded query boxes.
        boxes_gt: ``(G, 9)``; labels_gt: ``(G,)`` int in ``[0, K)``. coder: its grid normalises the L1 term.
    Returns:
        :class:`Assignment` on ``cls_logits``' device; ``min(Q, G)`` positives. ``G = 0`` gives all negatives
        (the official code crashes there).
    """
    Q, K = cls_logits.shape if cls_logits.dim() == 2 else (-1, -1)
    G = boxes_gt.shape[0] if boxes_gt.dim() == 2 else -1
    if Q < 0 or boxes_pred.shape != (Q, 9) or G < 0 or boxes_gt.shape[1] != 9 or labels_gt.shape != (G,):
        raise ValueError(
            "hungarian_assign: expected cls_logits (Q, K), boxes_pred (Q, 9), boxes_gt (G, 9), labels_gt (G,); got "
            f"{tuple(cls_logits.shape)}, {tuple(boxes_pred.shape)}, {tuple(boxes_gt.shape)}, {tuple(labels_gt.shape)}"
        )
    device = cls_logits.device
    gt_index = torch.full((Q,), -1, dtype=torch.int64)
    matched_iou = torch.zeros(Q, dtype=torch.float32)
    if G > 0 and Q > 0:
        labels_cpu = labels_gt.detach().cpu().long()
        if labels_cpu.min() < 0 or labels_cpu.max() >= K:
            raise ValueError(f"hungarian_assign: GT labels {labels_cpu.tolist()} outside [0, {K})")
        cost, iou = assignment_cost(cls_logits, boxes_pred, boxes_gt, labels_gt.long(), coder,
                                    cls_weight, reg_weight, iou_weight)
        cost = cost.cpu().double().nan_to_num(nan=_BAD_COST, posinf=_BAD_COST, neginf=_BAD_COST)
        rows, cols = linear_sum_assignment(cost.numpy())
        rows, cols = torch.from_numpy(rows).long(), torch.from_numpy(cols).long()
        gt_index[rows] = cols
        matched_iou[rows] = iou.cpu()[rows, cols].clamp(0.0, 1.0)
    return Assignment(gt_index.to(device), matched_iou.to(device))
