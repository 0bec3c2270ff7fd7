"""LiDAR reconstruction losses (reference §2.7), pure functions in fp32 with autocast off.

Terms (weights are applied by the caller):
- ``lidar_occupancy``: BCE-with-logits over all decoder voxels, target 1 = real voxel, 0 = fake;
- ``lidar_num_points``: smooth-L1 (beta 1) on the raw point count, masked voxels;
- ``lidar_chamfer_src`` / ``lidar_chamfer_dst``: two-way squared-L2 Chamfer between the K predicted
  points and the (up to M, padded) ground-truth points of each masked voxel.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from unim2ae.models.lidar.heads import LidarPredictions
from unim2ae.models.lidar.targets import VoxelTargets
from unim2ae.ops.chamfer import chamfer_distance, chamfer_loss

LIDAR_LOSS_NAMES: tuple[str, ...] = ("lidar_occupancy", "lidar_num_points", "lidar_chamfer_src", "lidar_chamfer_dst")


def _masked_mean(values: torch.Tensor) -> torch.Tensor:
    # an empty selection gives 0 (still connected to the graph) instead of NaN
    return values.sum() / max(values.numel(), 1)


def occupancy_loss(logit: torch.Tensor, fake: torch.Tensor) -> torch.Tensor:
    """``logit (N,)``, ``fake (N,)`` bool -> scalar BCE with target ``~fake``."""
    return _masked_mean(F.binary_cross_entropy_with_logits(logit.float(), (~fake).float(), reduction="none"))


def num_points_loss(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """``pred (N_m,)``, ``target (N_m,)`` counts -> scalar smooth-L1 (beta 1)."""
    return _masked_mean(F.smooth_l1_loss(pred.float(), target.float(), reduction="none", beta=1.0))


def lidar_losses(
    pred: LidarPredictions, targets: VoxelTargets, fake: torch.Tensor, masked: torch.Tensor
) -> dict[str, torch.Tensor]:
    """All LiDAR terms by name.

    Args:
        pred: heads on the ``N`` decoder voxels; targets: aligned with them (fakes: count 0, all padding).
        fake / masked: ``(N,)`` bool.
    """
    with torch.autocast(device_type=pred.points.device.type, enabled=False):
        idx = masked.nonzero()[:, 0]
        # index_select: same rows as [idx], with a cheaper backward on CPU
        dist = chamfer_distance(
            pred.points.index_select(0, idx).float(),
            targets.points.index_select(0, idx).float(),
            None,
            targets.padding.index_select(0, idx),
        )
        src, dst = chamfer_loss(dist)
        return {
            "lidar_occupancy": occupancy_loss(pred.occupancy_logit, fake),
            "lidar_num_points": num_points_loss(pred.num_points.index_select(0, idx), targets.num_points[idx]),
            "lidar_chamfer_src": src,
            "lidar_chamfer_dst": dst,
        }
