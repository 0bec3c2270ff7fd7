"""Dynamic voxelization: every point gets its voxel; no per-voxel cap, nothing dropped.

Axis names: ``P`` points, ``V`` occupied voxels. Coordinates are ``(b, z, y, x)`` int64 as in the
official code; the grid (range, voxel size, shape) comes only from :class:`VoxelGrid`.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from unim2ae.geometry.voxel_grid import VoxelGrid


@dataclass(frozen=True)
class Voxelization:
    """Result of :func:`voxelize`.

    Attributes:
        point_coords_bzyx: ``(P, 4)`` int64 voxel of each point.
        voxel_coords_bzyx: ``(V, 4)`` int64 unique occupied voxels, sorted by the grid's linear index
            (sample, then z, y, x).
        point2voxel: ``(P,)`` int64 row of each point in ``voxel_coords_bzyx``.
        num_points: ``(V,)`` int64 points per voxel.
    """

    point_coords_bzyx: torch.Tensor
    voxel_coords_bzyx: torch.Tensor
    point2voxel: torch.Tensor
    num_points: torch.Tensor

    @property
    def num_voxels(self) -> int:
        return int(self.voxel_coords_bzyx.shape[0])


def _check(xyz: torch.Tensor, batch_idx: torch.Tensor, grid: VoxelGrid) -> None:
    if xyz.dim() != 2 or xyz.shape[1] < 3 or batch_idx.shape != xyz.shape[:1]:
        raise ValueError(f"voxelize: points must be (P, >=3) and batch_idx (P,), got {xyz.shape}, {batch_idx.shape}")
    inside = grid.in_range(xyz[:, :3].float())
    # the three value checks in one host read (one sync, not three)
    finite, all_inside, negative = torch.stack(
        [torch.isfinite(xyz[:, :3]).all(), inside.all(), (batch_idx < 0).any()]
    ).tolist()
    if not finite:
        raise ValueError("voxelize: points contain NaN or inf coordinates")
    if not all_inside:
        n = int((~inside).sum())
        raise ValueError(
            f"voxelize: {n} of {len(xyz)} points lie outside the grid range {grid.point_cloud_range}; "
            "crop them first (see crop_to_grid)"
        )
    if negative:
        raise ValueError("voxelize: negative batch index")


def crop_to_grid(points: torch.Tensor, batch_idx: torch.Tensor, grid: VoxelGrid) -> tuple[torch.Tensor, torch.Tensor]:
    """Keep the points inside the grid range (an explicit choice of the caller, never implicit).

    ``points (P, F)``, ``batch_idx (P,)`` -> the kept rows of both.
    """
    keep = grid.in_range(points[:, :3].float())
    return points[keep], batch_idx[keep]


def voxelize(points: torch.Tensor, batch_idx: torch.Tensor, grid: VoxelGrid) -> Voxelization:
    """Point -> voxel coordinates, the unique voxels and the inverse map.

    Args:
        points: ``(P, F)`` with ``x, y, z`` first, all inside ``grid`` (else ValueError).
        batch_idx: ``(P,)`` int64 sample index of each point.
    """
    _check(points, batch_idx, grid)
    pc = grid.coords_bzyx(points[:, :3], batch_idx)
    keys = grid.linear_index(pc)
    uniq, inverse, counts = torch.unique(keys, return_inverse=True, return_counts=True)
    return Voxelization(pc, grid.unlinear_index(uniq), inverse, counts)


def voxelize_reference(points: torch.Tensor, batch_idx: torch.Tensor, grid: VoxelGrid) -> Voxelization:
    """Same contract as :func:`voxelize`, one point at a time with a dictionary."""
    _check(points, batch_idx, grid)
    lo, vs = grid.min_xyz, grid.voxel_size
    point_coords, cells = [], {}
    for p, b in zip(points[:, :3].tolist(), batch_idx.tolist()):
        # fp32 like the fast path, so boundary points agree
        ix = [int(torch.floor((torch.tensor(p[a], dtype=torch.float32) - lo[a]) / vs[a])) for a in range(3)]
        n = grid.grid_size
        ix = [min(ix[a], n[a] - 1) for a in range(3)]  # fp32 round-up at the max face (see VoxelGrid.coords_xyz)
        c = (int(b), ix[2], ix[1], ix[0])
        point_coords.append(c)
        cells[c] = cells.get(c, 0) + 1
    X, Y, Z = grid.grid_size
    order = sorted(cells, key=lambda c: ((c[0] * Z + c[1]) * Y + c[2]) * X + c[3])
    row = {c: i for i, c in enumerate(order)}
    dev = points.device
    return Voxelization(
        torch.tensor(point_coords, dtype=torch.long, device=dev).view(-1, 4),
        torch.tensor(order, dtype=torch.long, device=dev).view(-1, 4),
        torch.tensor([row[c] for c in point_coords], dtype=torch.long, device=dev),
        torch.tensor([cells[c] for c in order], dtype=torch.long, device=dev),
    )
