"""Typed outputs of the TransFusion head, shared by the head, the targets/losses and inference.

Axis names: ``B`` batch, ``K`` classes (:data:`~unim2ae.downstream.detection.classes.NUM_CLASSES`),
``Q`` proposals (queries), ``X, Y`` the head's BEV feature map (x-major).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch


@dataclass(frozen=True)
class TransFusionOutput:
    """One decoder layer's predictions for every query, plus the dense heatmap.

    Attributes:
        center: ``(B, 2, Q)`` box centre (x, y) in feature-cell units (``(x - x_min) / cell``), query position added.
        height: ``(B, 1, Q)`` box-centre z in metres.
        dim: ``(B, 3, Q)`` log of (l, w, h) in metres.
        rot: ``(B, 2, Q)`` (sin yaw, cos yaw).
        vel: ``(B, 2, Q)`` (vx, vy) in m/s.
        heatmap: ``(B, K, Q)`` class logits of each query.
        query_labels: ``(B, Q)`` int64 class of each proposal (from the heatmap).
        query_heatmap_score: ``(B, K, Q)`` the local-max-filtered heatmap probabilities at each proposal.
        query_pos: ``(B, Q, 2)`` proposal cell centres ``(ix + 0.5, iy + 0.5)``.
        dense_heatmap: ``(B, K, X, Y)`` heatmap logits over the whole BEV map.
    """

    center: torch.Tensor
    height: torch.Tensor
    dim: torch.Tensor
    rot: torch.Tensor
    vel: torch.Tensor
    heatmap: torch.Tensor
    query_labels: torch.Tensor
    query_heatmap_score: torch.Tensor
    query_pos: torch.Tensor
    dense_heatmap: torch.Tensor

    def box_code(self) -> torch.Tensor:
        """``(B, Q, 10)`` the regression code ``[center 2, height 1, dim 3, rot 2, vel 2]`` (the coder's layout)."""
        return torch.cat([self.center, self.height, self.dim, self.rot, self.vel], dim=1).transpose(1, 2)


@dataclass(frozen=True)
class Detections:
    """Boxes of one sample after decoding. ``boxes (M, 9)`` fp32 (project convention), ``scores (M,)``,
    ``labels (M,)`` int64 indexing ``DETECTION_CLASSES``."""

    boxes: torch.Tensor
    scores: torch.Tensor
    labels: torch.Tensor
