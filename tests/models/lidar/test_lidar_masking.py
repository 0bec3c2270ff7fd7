"""Masking invariants: partition, fake voxels in empty cells, counts and ratios, seeding."""

from __future__ import annotations

import math

import torch

from unim2ae.geometry.voxel_grid import VoxelGrid
from unim2ae.models.lidar.masking import build_masking, mask_voxels

GRID = VoxelGrid((-10.0, -10.0, -4.0, 10.0, 10.0, 4.0), (0.5, 0.5, 4.0))  # 40 x 40 x 2


def _voxels(seed=0, per_sample=(500, 37, 0, 1200)):
    g = torch.Generator().manual_seed(seed)
    rows = []
    for b, n in enumerate(per_sample):
        cells = torch.randperm(GRID.num_cells, generator=g)[:n] + b * GRID.num_cells
        rows.append(GRID.unlinear_index(cells))
    return torch.cat(rows)


def test_partition_and_fake_voxels():
    coords = _voxels()
    B = 4
    m = build_masking(coords, GRID, B, 0.7, 0.1, "bernoulli", torch.Generator().manual_seed(3))
    N = m.coords_bzyx.shape[0]
    # partition: every decoder voxel is exactly one of visible / masked / fake
    assert torch.equal(m.visible.long() + m.masked.long() + m.fake.long(), torch.ones(N, dtype=torch.long))
    assert torch.equal(m.coords_bzyx[: m.num_real], coords) and not bool(m.fake[: m.num_real].any())
    assert bool(m.fake[m.num_real :].all())
    # fake voxels: floor(0.1 * V_b) per sample, inside the grid, in empty cells, no duplicates
    fakes = m.coords_bzyx[m.fake]
    counts = torch.bincount(coords[:, 0], minlength=B)
    fake_counts = torch.bincount(fakes[:, 0], minlength=B)
    assert fake_counts.tolist() == [math.floor(0.1 * int(c)) for c in counts]
    keys = GRID.linear_index(m.coords_bzyx)
    assert len(torch.unique(keys)) == N
    X, Y, Z = GRID.grid_size
    assert bool(((fakes[:, 1] < Z) & (fakes[:, 2] < Y) & (fakes[:, 3] < X) & (fakes >= 0).all(1)).all())
    assert m.visible_index.tolist() == m.visible.nonzero()[:, 0].tolist()


def test_bernoulli_ratio_and_exact_ratio():
    coords = _voxels(per_sample=(3000, 2000))
    m = mask_voxels(coords[:, 0], 0.7, "bernoulli", torch.Generator().manual_seed(0))
    assert abs(float(m.float().mean()) - 0.7) < 0.03
    e = mask_voxels(coords[:, 0], 0.7, "exact", torch.Generator().manual_seed(0))
    for b, n in enumerate((3000, 2000)):
        assert int(e[coords[:, 0] == b].sum()) == round(0.7 * n)
    small = _voxels(per_sample=(7, 3))
    e = mask_voxels(small[:, 0], 0.5, "exact", torch.Generator().manual_seed(0))
    assert [int(e[small[:, 0] == b].sum()) for b in range(2)] == [round(3.5), round(1.5)]


def test_seeded_and_varies_with_seed():
    coords = _voxels()
    a = build_masking(coords, GRID, 4, 0.7, 0.1, generator=torch.Generator().manual_seed(5))
    b = build_masking(coords, GRID, 4, 0.7, 0.1, generator=torch.Generator().manual_seed(5))
    c = build_masking(coords, GRID, 4, 0.7, 0.1, generator=torch.Generator().manual_seed(6))
    assert torch.equal(a.masked, b.masked) and torch.equal(a.coords_bzyx, b.coords_bzyx)
    assert not torch.equal(a.masked, c.masked)
