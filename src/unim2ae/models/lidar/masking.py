"""Voxel masking with fake (empty) voxels (reference §2.3 ``mask_voxels``).

The decoder set is the ``V`` real voxels followed by the ``F`` fake ones; every sample gets
``floor(fake_ratio * V_b)`` fakes drawn uniformly without replacement from its empty cells (the
whole grid, as official). Real voxels are masked per sample: Bernoulli(``ratio``) per voxel
(official) or exactly ``round(ratio * V_b)`` (option). The encoder sees the visible real voxels.

Axis names: ``V`` real voxels, ``F`` fake voxels, ``N = V + F`` decoder voxels.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from unim2ae.geometry.voxel_grid import VoxelGrid


@dataclass(frozen=True)
class VoxelMasking:
    """Attributes (decoder order: real voxels in their input order, then fakes sorted by sample):
    coords_bzyx: ``(N, 4)`` int64 decoder voxels.
    visible / masked / fake: ``(N,)`` bool, a partition of the decoder voxels (fakes are never visible
        nor masked).
    num_real: ``V``.
    """

    coords_bzyx: torch.Tensor
    visible: torch.Tensor
    masked: torch.Tensor
    fake: torch.Tensor
    num_real: int

    @property
    def visible_index(self) -> torch.Tensor:
        """``(V_u,)`` decoder rows of the encoder tokens, in encoder order."""
        return self.visible.nonzero()[:, 0]

    @property
    def num_fake(self) -> int:
        return int(self.coords_bzyx.shape[0]) - self.num_real


def _rand(shape: tuple[int, ...], generator: torch.Generator | None, device: torch.device) -> torch.Tensor:
    gen_device = generator.device if generator is not None else device
    return torch.rand(shape, generator=generator, device=gen_device).to(device)


def mask_voxels(
    batch_idx: torch.Tensor,
    ratio: float,
    mode: str = "bernoulli",
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    """``batch_idx (V,)`` -> ``masked (V,)`` bool."""
    u = _rand(tuple(batch_idx.shape), generator, batch_idx.device)
    if mode == "bernoulli":
        return u < ratio
    if mode != "exact":
        raise ValueError(f"mask_voxels: unknown mode {mode!r} (bernoulli | exact)")
    # exact count per sample: rank voxels by (sample, random key); mask the first round(ratio * V_b)
    order = torch.argsort(u)
    order = order[torch.argsort(batch_idx[order], stable=True)]
    counts = torch.bincount(batch_idx, minlength=1)
    start = torch.cumsum(counts, 0) - counts
    rank = torch.empty_like(batch_idx)
    rank[order] = torch.arange(len(batch_idx), device=batch_idx.device) - start[batch_idx[order]]
    n_mask = torch.round(counts.double() * ratio).long()
    return rank < n_mask[batch_idx]


def sample_fake_voxels(
    coords_bzyx: torch.Tensor,
    grid: VoxelGrid,
    batch_size: int,
    ratio: float,
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    """``floor(ratio * V_b)`` empty cells per sample, without replacement. ``(V, 4)`` -> ``(F, 4)``."""
    device = coords_bzyx.device
    cells = grid.num_cells
    counts = torch.bincount(coords_bzyx[:, 0], minlength=batch_size)
    out = []
    for b in range(batch_size):
        n_fake = math.floor(int(counts[b]) * ratio + 1e-9)  # tolerance: 0.1 * 30 must give 3
        if n_fake == 0:
            continue
        occupied = torch.zeros(cells, dtype=torch.bool, device=device)
        own = coords_bzyx[coords_bzyx[:, 0] == b]
        occupied[grid.linear_index(own) - b * cells] = True
        empty = (~occupied).nonzero()[:, 0]
        if n_fake > len(empty):
            raise ValueError(f"sample_fake_voxels: sample {b} needs {n_fake} fake voxels, only {len(empty)} empty")
        pick = empty[torch.argsort(_rand((len(empty),), generator, device))[:n_fake]]
        out.append(grid.unlinear_index(pick + b * cells))
    return torch.cat(out) if out else torch.zeros(0, 4, dtype=torch.long, device=device)


def build_masking(
    coords_bzyx: torch.Tensor,
    grid: VoxelGrid,
    batch_size: int,
    mask_ratio: float,
    fake_ratio: float,
    mode: str = "bernoulli",
    generator: torch.Generator | None = None,
) -> VoxelMasking:
    """Mask the real voxels and append the fake ones. ``coords_bzyx (V, 4)`` real voxels."""
    masked_real = mask_voxels(coords_bzyx[:, 0], mask_ratio, mode, generator)
    fakes = sample_fake_voxels(coords_bzyx, grid, batch_size, fake_ratio, generator)
    V, F = coords_bzyx.shape[0], fakes.shape[0]
    no = torch.zeros(F, dtype=torch.bool, device=coords_bzyx.device)
    return VoxelMasking(
        coords_bzyx=torch.cat([coords_bzyx, fakes]),
        visible=torch.cat([~masked_real, no]),
        masked=torch.cat([masked_real, no]),
        fake=torch.cat([torch.zeros(V, dtype=torch.bool, device=coords_bzyx.device), ~no]),
        num_real=V,
    )
