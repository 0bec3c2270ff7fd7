"""Reconstruction ground truth per voxel (reference §2.3 ``get_ground_truth``).

- point count: every point of every sweep in the voxel (no cap);
- up to ``max_points`` point offsets to the voxel centre divided by half the voxel size (so in
  ``[-1, 1]``); a voxel with more points keeps a uniformly random subset; empty slots are padding.

Axis names: ``P`` points, ``V`` voxels, ``M`` point slots.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from unim2ae.geometry.voxel_grid import VoxelGrid
from unim2ae.ops.voxelize import Voxelization


@dataclass(frozen=True)
class VoxelTargets:
    """Attributes:
    num_points: ``(V,)`` int64 point count per voxel.
    points: ``(V, M, 3)`` fp32 normalised offsets (x, y, z); 0 at padding.
    padding: ``(V, M)`` bool, True where the slot holds no point.
    """

    num_points: torch.Tensor
    points: torch.Tensor
    padding: torch.Tensor

    def index(self, rows: torch.Tensor) -> VoxelTargets:
        return VoxelTargets(self.num_points[rows], self.points[rows], self.padding[rows])

    @staticmethod
    def cat(parts: list[VoxelTargets]) -> VoxelTargets:
        return VoxelTargets(*(torch.cat([getattr(p, f) for p in parts]) for f in ("num_points", "points", "padding")))

    @staticmethod
    def empty(n: int, max_points: int, device: torch.device | str | None = None) -> VoxelTargets:
        """Targets of ``n`` empty (fake) voxels: zero count, all padding."""
        return VoxelTargets(
            torch.zeros(n, dtype=torch.long, device=device),
            torch.zeros(n, max_points, 3, device=device),
            torch.ones(n, max_points, dtype=torch.bool, device=device),
        )


def _random_keys(n: int, generator: torch.Generator | None, device: torch.device) -> torch.Tensor:
    gen_device = generator.device if generator is not None else device
    return torch.rand(n, generator=generator, device=gen_device).to(device)


def voxel_targets(
    xyz: torch.Tensor,
    vox: Voxelization,
    grid: VoxelGrid,
    max_points: int = 100,
    generator: torch.Generator | None = None,
) -> VoxelTargets:
    """Args: xyz ``(P, 3)`` the voxelized points; vox from :func:`voxelize`; max_points ``M``."""
    device = xyz.device
    P, V = xyz.shape[0], vox.num_voxels
    offsets = grid.voxel_offsets(xyz, vox.point_coords_bzyx)  # (P, 3) in half-voxel units
    # random order inside each voxel: sort by (voxel, random key), then slot = rank in the voxel
    order = torch.argsort(_random_keys(P, generator, device))
    order = order[torch.argsort(vox.point2voxel[order], stable=True)]
    start = torch.cumsum(vox.num_points, 0) - vox.num_points
    rank = torch.arange(P, device=device) - start[vox.point2voxel[order]]
    keep = rank < max_points
    rows, slots = vox.point2voxel[order][keep], rank[keep]
    points = torch.zeros(V, max_points, 3, device=device)
    points[rows, slots] = offsets[order][keep]
    padding = torch.ones(V, max_points, dtype=torch.bool, device=device)
    padding[rows, slots] = False
    return VoxelTargets(vox.num_points.clone(), points, padding)
