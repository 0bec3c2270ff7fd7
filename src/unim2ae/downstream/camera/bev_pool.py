"""BEV pooling (official-downstream §5.4 d): sum frustum features into the cells of a voxel grid.

Cell rule, as official (§13.6): per axis ``i = trunc((p - lo) / step)`` (truncation toward zero), kept when
``0 <= i < n`` on every axis. Truncation means a point up to one cell *below* a lower bound lands in cell 0;
points above the upper bounds, further below, or not finite are dropped.

Layouts: cells are flat per sample in the x-major volume order ``ix * Y * Z + iy * Z + iz``; the output is
``[B, C, X, Y, Z]`` (``keep_z``) or ``[B, Z * C, X, Y]`` with channel ``z * C + c`` (the official
``cat(unbind(dim=2), dim=1)``; ``[B, C, X, Y]`` for one z bin). Sums accumulate in fp32 (fp64 stays fp64)
and the result keeps that dtype.

Two implementations with one signature, selected by :func:`bev_pool`'s ``impl``:
- ``reference``: one camera at a time, a dense one-hot ``(P, cells)`` matrix times the features (tiny inputs);
- ``fast``: one ``index_add_`` over all points; dropped points go to a spare row that is cut off afterwards
  (no host sync, no boolean indexing). :func:`lift_splat` is the same pooling fused with the depth x context
  outer product, a chunk of depth bins at a time, so ``[B, N, D, fH, fW, C]`` never exists at once.
On CUDA ``index_add_`` accumulates with atomics: sums are not bitwise reproducible run to run.

Axis names: ``B`` batch, ``N`` cameras, ``D`` depth bins, ``fH, fW`` feature rows / columns, ``C`` channels,
``X, Y, Z`` grid cells (from one :class:`~unim2ae.geometry.VoxelGrid`).
"""

from __future__ import annotations

from typing import Literal

import torch
import torch.nn.functional as F

from unim2ae.geometry.precision import fp32
from unim2ae.geometry.voxel_grid import VoxelGrid
from unim2ae.ops.scatter import accumulation_dtype

DROPPED = -1  # the cell id of a point outside the grid


@fp32
def frustum_cells(xyz: torch.Tensor, grid: VoxelGrid) -> torch.Tensor:
    """Flat per-sample cell of each point by the official truncation rule.

    Args:
        xyz: ``(..., 3)`` metric points (e.g. ``(B, N, D, fH, fW, 3)`` from ``frustum_to_lidar``).
        grid: the BEV / volume grid.

    Returns:
        ``(...)`` int64 ``ix * Y * Z + iy * Z + iz``, :data:`DROPPED` outside.
    """
    if xyz.shape[-1] != 3:
        raise ValueError(f"frustum_cells: points must be (..., 3), got {tuple(xyz.shape)}")
    lo = torch.tensor(grid.min_xyz, dtype=torch.float32, device=xyz.device)
    step = torch.tensor(grid.voxel_size, dtype=torch.float32, device=xyz.device)
    n = torch.tensor(grid.grid_size, dtype=torch.float32, device=xyz.device)
    rel = torch.nan_to_num((xyz.float() - lo) / step, nan=-2.0)
    idx = torch.minimum(torch.maximum(rel, torch.full_like(n, -2.0)), n + 1).long()  # .long() truncates to 0
    ok = ((idx >= 0) & (idx < n.long())).all(dim=-1)
    _, Y, Z = grid.grid_size
    flat = (idx[..., 0] * Y + idx[..., 1]) * Z + idx[..., 2]
    return torch.where(ok, flat, torch.full_like(flat, DROPPED))


def _check(feats: torch.Tensor, cells: torch.Tensor, where: str) -> None:
    if feats.dim() != 6 or cells.shape != feats.shape[:5]:
        raise ValueError(f"{where}: feats must be (B, N, D, fH, fW, C) and cells (B, N, D, fH, fW), got "
                         f"{tuple(feats.shape)}, {tuple(cells.shape)}")
    if cells.dtype != torch.int64:
        raise ValueError(f"{where}: cells must be int64 (from frustum_cells), got {cells.dtype}")


def _rows(cells: torch.Tensor, num_cells: int) -> torch.Tensor:
    """``(B, ...)`` per-sample cells -> rows of a ``(B * cells + 1, C)`` buffer; dropped -> the spare last row."""
    B = cells.shape[0]
    offset = (torch.arange(B, device=cells.device) * num_cells).view(B, *([1] * (cells.dim() - 1)))
    return torch.where(cells >= 0, cells + offset, torch.full_like(cells, B * num_cells))


def _to_layout(flat: torch.Tensor, batch_size: int, grid: VoxelGrid, keep_z: bool) -> torch.Tensor:
    """``(B * X * Y * Z, C)`` -> ``[B, C, X, Y, Z]`` or ``[B, Z * C, X, Y]`` (channel ``z * C + c``)."""
    X, Y, Z = grid.grid_size
    C = flat.shape[-1]
    vol = flat.view(batch_size, X, Y, Z, C)
    if keep_z:
        return vol.permute(0, 4, 1, 2, 3).contiguous()
    return vol.permute(0, 3, 4, 1, 2).reshape(batch_size, Z * C, X, Y)


def bev_pool_reference(feats: torch.Tensor, cells: torch.Tensor, grid: VoxelGrid, keep_z: bool = False) -> torch.Tensor:
    """Sum-pool, one camera at a time through a dense one-hot matrix (tiny inputs only: ``P x cells`` floats).

    Args:
        feats: ``(B, N, D, fH, fW, C)``; cells: ``(B, N, D, fH, fW)`` int64 from :func:`frustum_cells`.
        grid: the grid ``cells`` index; keep_z: keep the z axis (see the module docstring for layouts).

    Returns:
        ``[B, C, X, Y, Z]`` if ``keep_z`` else ``[B, Z * C, X, Y]``, in the accumulation dtype.
    """
    _check(feats, cells, "bev_pool_reference")
    B, N, C = feats.shape[0], feats.shape[1], feats.shape[-1]
    acc = accumulation_dtype(feats.dtype)
    num = grid.num_cells
    out = []
    for b in range(B):
        total = feats.new_zeros(num, C, dtype=acc)
        for n in range(N):
            idx = torch.where(cells[b, n] >= 0, cells[b, n], num).reshape(-1)  # dropped -> an extra column
            onehot = F.one_hot(idx, num + 1)[:, :num].to(acc)  # (P, cells)
            total = total + onehot.T @ feats[b, n].reshape(-1, C).to(acc)
        out.append(total)
    return _to_layout(torch.cat(out), B, grid, keep_z)


def bev_pool_fast(feats: torch.Tensor, cells: torch.Tensor, grid: VoxelGrid, keep_z: bool = False) -> torch.Tensor:
    """Same contract as :func:`bev_pool_reference`: one ``index_add_`` over every point of the batch."""
    _check(feats, cells, "bev_pool_fast")
    B, C = feats.shape[0], feats.shape[-1]
    acc = accumulation_dtype(feats.dtype)
    rows = _rows(cells, grid.num_cells).reshape(-1)
    flat = feats.new_zeros(B * grid.num_cells + 1, C, dtype=acc)
    flat.index_add_(0, rows, feats.reshape(-1, C).to(acc))
    return _to_layout(flat[:-1], B, grid, keep_z)


BEV_POOL_IMPLS = {"reference": bev_pool_reference, "fast": bev_pool_fast}


def bev_pool(
    feats: torch.Tensor, cells: torch.Tensor, grid: VoxelGrid, keep_z: bool = False,
    impl: Literal["fast", "reference"] = "fast",
) -> torch.Tensor:
    """Sum frustum features into grid cells (see :func:`bev_pool_reference` for shapes); ``impl`` picks the path."""
    if impl not in BEV_POOL_IMPLS:
        raise ValueError(f"bev_pool: impl must be one of {sorted(BEV_POOL_IMPLS)}, got {impl!r}")
    return BEV_POOL_IMPLS[impl](feats, cells, grid, keep_z)


def lift_splat(
    depth: torch.Tensor, context: torch.Tensor, cells: torch.Tensor, grid: VoxelGrid, keep_z: bool = False,
    depth_chunk: int | None = 16,
) -> torch.Tensor:
    """``bev_pool(depth[..., None] * context[:, :, None], cells, grid, keep_z)`` without materialising the product.

    Args:
        depth: ``(B, N, D, fH, fW)`` depth distribution; context: ``(B, N, fH, fW, C)`` features.
        cells: ``(B, N, D, fH, fW)`` int64 from :func:`frustum_cells`.
        depth_chunk: depth bins per ``index_add_`` (peak extra memory ``B * N * depth_chunk * fH * fW * C``
            accumulation floats, forward and backward); ``None``: all bins at once.

    Returns:
        as :func:`bev_pool_fast`. Gradients reach ``depth`` and ``context``; nothing is saved per chunk.
    """
    if depth.dim() != 5 or context.dim() != 5 or context.shape[:2] != depth.shape[:2] \
            or context.shape[2:4] != depth.shape[3:5] or cells.shape != depth.shape:
        raise ValueError(f"lift_splat: depth (B, N, D, fH, fW), context (B, N, fH, fW, C) and cells like depth, got "
                         f"{tuple(depth.shape)}, {tuple(context.shape)}, {tuple(cells.shape)}")
    if cells.dtype != torch.int64:
        raise ValueError(f"lift_splat: cells must be int64 (from frustum_cells), got {cells.dtype}")
    B, D, C = depth.shape[0], depth.shape[2], context.shape[-1]
    step = D if depth_chunk is None else int(depth_chunk)
    if step < 1:
        raise ValueError(f"lift_splat: depth_chunk must be >= 1 or None, got {depth_chunk}")
    acc = accumulation_dtype(torch.promote_types(depth.dtype, context.dtype))
    # depth bins leading (small copies: no C axis), so every chunk below is a contiguous slice
    rows = _rows(cells, grid.num_cells).movedim(2, 0).contiguous()  # (D, B, N, fH, fW)
    depth_d = depth.movedim(2, 0).to(acc).contiguous()  # (D, B, N, fH, fW)
    ctx = context.to(acc)[None]  # (1, B, N, fH, fW, C)
    flat = depth.new_zeros(B * grid.num_cells + 1, C, dtype=acc)
    for d0 in range(0, D, step):
        part = depth_d[d0:d0 + step, ..., None] * ctx  # (d, B, N, fH, fW, C)
        flat.index_add_(0, rows[d0:d0 + step].reshape(-1), part.reshape(-1, C))
    return _to_layout(flat[:-1], B, grid, keep_z)
