"""Per-voxel reductions of per-point values, and dense <-> sparse volume moves.

Axis names: ``P`` points (or any rows), ``V`` voxels (groups), ``C`` channels, ``B`` batch,
``X, Y, Z`` volume axes. ``index (P,)`` maps each row to its group in ``[0, V)``.
"""

from __future__ import annotations

import torch

from unim2ae import debug


def accumulation_dtype(dtype: torch.dtype) -> torch.dtype:
    """The dtype sums are accumulated in: at least fp32 (fp64 stays fp64)."""
    return torch.promote_types(dtype, torch.float32)


def _check(values: torch.Tensor, index: torch.Tensor, num_groups: int) -> None:
    if values.dim() != 2 or index.shape != values.shape[:1]:
        raise ValueError(f"scatter: values must be (P, C) and index (P,), got {values.shape}, {index.shape}")
    if debug.enabled() and index.numel() and (int(index.min()) < 0 or int(index.max()) >= num_groups):
        raise ValueError(f"scatter: index outside [0, {num_groups})")


# ---- fast paths ------------------------------------------------------------------------------------
def scatter_max(values: torch.Tensor, index: torch.Tensor, num_groups: int) -> torch.Tensor:
    """Max of the rows of each group. ``values (P, C)``, ``index (P,)`` -> ``(V, C)``; empty groups are 0.

    Gradients go to the arg-max rows (shared evenly between exact ties).
    """
    _check(values, index, num_groups)
    out = values.new_zeros(num_groups, values.shape[1])
    idx = index.long()[:, None].expand_as(values)
    return out.scatter_reduce(0, idx, values, reduce="amax", include_self=False)


def scatter_mean(values: torch.Tensor, index: torch.Tensor, num_groups: int) -> torch.Tensor:
    """Mean of the rows of each group. ``values (P, C)``, ``index (P,)`` -> ``(V, C)``; empty groups are 0.

    Sums in fp32 whatever the input precision (bf16 sums of many rows lose the small ones), returns
    ``values.dtype``."""
    _check(values, index, num_groups)
    idx = index.long()
    acc = accumulation_dtype(values.dtype)
    total = values.new_zeros(num_groups, values.shape[1], dtype=acc).index_add(0, idx, values.to(acc))
    count = torch.bincount(idx, minlength=num_groups).clamp(min=1).to(acc)
    return (total / count[:, None]).to(values.dtype)


# ---- references (one group at a time) --------------------------------------------------------------
def scatter_max_reference(values: torch.Tensor, index: torch.Tensor, num_groups: int) -> torch.Tensor:
    _check(values, index, num_groups)
    rows = [
        values[index == g].max(0).values if bool((index == g).any()) else values.new_zeros(values.shape[1])
        for g in range(num_groups)
    ]
    return torch.stack(rows) if rows else values.new_zeros(0, values.shape[1])


def scatter_mean_reference(values: torch.Tensor, index: torch.Tensor, num_groups: int) -> torch.Tensor:
    _check(values, index, num_groups)
    rows = [
        values[index == g].mean(0) if bool((index == g).any()) else values.new_zeros(values.shape[1])
        for g in range(num_groups)
    ]
    return torch.stack(rows) if rows else values.new_zeros(0, values.shape[1])


# ---- sparse voxels <-> dense volume (the one place for x-major volume index math) -----------------
def flat_xyz_index(coords_bzyx: torch.Tensor, grid_xyz: tuple[int, int, int]) -> torch.Tensor:
    """Row of each cell in the ``[B, X, Y, Z]`` flattening of a volume (x-major, z fastest), i.e. the row of
    ``volume.permute(0, 2, 3, 4, 1).reshape(-1, C)``. ``coords_bzyx (V, 4)`` -> ``(V,)`` int64."""
    X, Y, Z = grid_xyz
    b, z, y, x = coords_bzyx.long().unbind(-1)
    return ((b * X + x) * Y + y) * Z + z


def cell_reference_points(grid_xyz: tuple[int, int, int], device=None) -> torch.Tensor:
    """Normalised cell centres ``(i + 0.5) / N`` per axis of a dense volume, ``[X, Y, Z, 3]`` fp32 in (x, y, z),
    indexed like the volume (``.reshape(-1, 3)`` is the x-major token order)."""
    axes = [(torch.arange(n, dtype=torch.float32, device=device) + 0.5) / n for n in grid_xyz]
    return torch.stack(torch.meshgrid(*axes, indexing="ij"), -1)


def volume_to_tokens(volume: torch.Tensor) -> torch.Tensor:
    """``[B, C, X, Y, Z]`` -> ``(B, X*Y*Z, C)``, x-major (z fastest): the token order of :func:`flat_xyz_index`."""
    return volume.flatten(2).transpose(1, 2)


def tokens_to_volume(tokens: torch.Tensor, grid_xyz: tuple[int, int, int]) -> torch.Tensor:
    """Inverse of :func:`volume_to_tokens`: ``(B, X*Y*Z, C)`` -> ``[B, C, X, Y, Z]``."""
    return tokens.transpose(1, 2).reshape(tokens.shape[0], tokens.shape[2], *grid_xyz)


def check_cells(coords_bzyx: torch.Tensor, grid_xyz: tuple[int, int, int], batch_size: int | None, where: str) -> None:
    """Raise if a cell lies outside ``batch_size x grid_xyz`` (a host sync: only under :mod:`unim2ae.debug`)."""
    if not debug.enabled() or not coords_bzyx.numel():
        return
    X, Y, Z = grid_xyz
    b, z, y, x = coords_bzyx.long().unbind(-1)
    ok = (x >= 0) & (x < X) & (y >= 0) & (y < Y) & (z >= 0) & (z < Z) & (b >= 0)
    if batch_size is not None:
        ok &= b < batch_size
    if not bool(ok.all()):
        raise ValueError(f"{where}: voxel coordinates outside batch {batch_size} x grid {grid_xyz}")


def scatter_to_volume(
    feats: torch.Tensor, coords_bzyx: torch.Tensor, grid_xyz: tuple[int, int, int], batch_size: int
) -> torch.Tensor:
    """Write voxel features into a zero dense volume.

    Args:
        feats: ``(V, C)``; coords_bzyx: ``(V, 4)`` int64, unique cells.
        grid_xyz: ``(X, Y, Z)`` (e.g. ``VoxelGrid.grid_size``); batch_size: ``B``.

    Returns:
        ``[B, C, X, Y, Z]``, zeros where there is no voxel.
    """
    check_cells(coords_bzyx, grid_xyz, batch_size, "scatter_to_volume")
    X, Y, Z = grid_xyz
    C = feats.shape[1]
    flat = flat_xyz_index(coords_bzyx, grid_xyz)
    canvas = feats.new_zeros(batch_size * X * Y * Z, C).index_copy(0, flat, feats)
    return canvas.view(batch_size, X, Y, Z, C).permute(0, 4, 1, 2, 3)


def scatter_mean_to_volume(
    feats: torch.Tensor, coords_bzyx: torch.Tensor, grid_xyz: tuple[int, int, int], batch_size: int
) -> torch.Tensor:
    """Average the rows landing in each cell. ``feats (V, C)``, cells may repeat -> ``[B, C, X, Y, Z]``
    (zeros elsewhere). Accumulates in fp32 whatever the input precision and returns ``feats.dtype``."""
    check_cells(coords_bzyx, grid_xyz, batch_size, "scatter_mean_to_volume")
    X, Y, Z = grid_xyz
    flat = flat_xyz_index(coords_bzyx, grid_xyz)
    n_cells = batch_size * X * Y * Z
    acc = accumulation_dtype(feats.dtype)
    total = feats.new_zeros(n_cells, feats.shape[1], dtype=acc).index_add(0, flat, feats.to(acc))
    count = torch.bincount(flat, minlength=n_cells).clamp(min=1).to(acc)
    mean = (total / count[:, None]).to(feats.dtype)
    return mean.view(batch_size, X, Y, Z, -1).permute(0, 4, 1, 2, 3)


def gather_from_volume(volume: torch.Tensor, coords_bzyx: torch.Tensor) -> torch.Tensor:
    """Read a dense volume at voxel cells. ``volume [B, C, X, Y, Z]``, ``coords_bzyx (V, 4)`` -> ``(V, C)``."""
    B, C, X, Y, Z = volume.shape
    check_cells(coords_bzyx, (X, Y, Z), B, "gather_from_volume")
    flat = flat_xyz_index(coords_bzyx, (X, Y, Z))
    return volume.permute(0, 2, 3, 4, 1).reshape(B * X * Y * Z, C).index_select(0, flat)
