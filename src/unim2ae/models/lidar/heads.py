"""Per-voxel reconstruction heads (reference §2.7): occupancy, point count, K points.

Each head is a per-voxel linear map (the official 1x1 Conv1d), callable on any ``(N, C)`` features:
the SST decoder output when the branch runs alone, or the fused volume sampled at the decoder
voxels once fusion sits in between.

Occupancy class convention (differs from the official code, see fidelity L1): the logit is for
**"real, occupied voxel" = 1**, "fake / empty cell" = 0. The official head predicts the opposite
class with a prior of 0.01 on "fake"; we start from the mirrored prior 0.99 on "real", so
``logit_ours = -logit_official`` and BCE is identical.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import nn

from unim2ae.geometry.precision import full_precision


@dataclass(frozen=True)
class LidarPredictions:
    """Attributes:
    occupancy_logit: ``(N,)`` logit of "real voxel".
    num_points: ``(N,)`` predicted point count.
    points: ``(N, K, 3)`` predicted offsets in voxel-normalised coordinates, in ``(-1, 1)`` (tanh).
    """

    occupancy_logit: torch.Tensor
    num_points: torch.Tensor
    points: torch.Tensor


class LidarHeads(nn.Module):
    def __init__(self, in_channels: int, num_chamfer_points: int = 10, occupancy_prior: float = 0.99):
        super().__init__()
        self.num_chamfer_points = num_chamfer_points
        self.occupancy = nn.Linear(in_channels, 1)
        self.num_points = nn.Linear(in_channels, 1)
        self.points = nn.Linear(in_channels, 3 * num_chamfer_points)
        nn.init.normal_(self.occupancy.weight, std=0.01)
        nn.init.constant_(self.occupancy.bias, math.log(occupancy_prior / (1 - occupancy_prior)))

    def forward(self, feats: torch.Tensor) -> LidarPredictions:
        """``feats (N, C)`` -> fp32 predictions for all ``N`` voxels.

        Runs in fp32 whatever autocast says: the count head regresses values up to ~10^3 (bf16 steps of 4 there,
        an error floor of about +-2 points) and the offsets feed the Chamfer distance."""
        N = feats.shape[0]
        with full_precision():
            feats = feats.float()
            return LidarPredictions(
                occupancy_logit=self.occupancy(feats)[:, 0],
                num_points=self.num_points(feats)[:, 0],
                points=torch.tanh(self.points(feats).view(N, self.num_chamfer_points, 3)),
            )
