"""Per-voxel ground truth: counts, normalised offsets, random subsets, padding."""

from __future__ import annotations

import torch

from unim2ae.geometry.voxel_grid import VoxelGrid
from unim2ae.models.lidar.targets import VoxelTargets, voxel_targets
from unim2ae.ops.voxelize import voxelize

GRID = VoxelGrid((-2.0, -2.0, -2.0, 2.0, 2.0, 2.0), (1.0, 2.0, 4.0))


def _cloud():
    g = torch.Generator().manual_seed(0)
    xyz = torch.rand(300, 3, generator=g) * 4 - 2
    xyz[:60] = xyz[:60] * 0.1 + 0.5  # one dense voxel (60+ points)
    return torch.cat([xyz, torch.zeros(300, 2)], 1), torch.zeros(300, dtype=torch.long)


def test_targets_are_real_points_normalised_and_padded():
    pts, b = _cloud()
    vox = voxelize(pts, b, GRID)
    M = 16
    t = voxel_targets(pts[:, :3], vox, GRID, M, torch.Generator().manual_seed(1))
    assert torch.equal(t.num_points, vox.num_points)
    assert t.points.shape == (vox.num_voxels, M, 3) and t.padding.shape == (vox.num_voxels, M)
    assert torch.equal((~t.padding).sum(1), vox.num_points.clamp(max=M))
    assert bool((t.points[~t.padding].abs() <= 1).all()) and bool((t.points[t.padding] == 0).all())
    half = torch.tensor(GRID.voxel_size) / 2
    for v in range(vox.num_voxels):
        own = pts[vox.point2voxel == v, :3]
        centre = GRID.voxel_centers(vox.voxel_coords_bzyx[v : v + 1])[0]
        metric = t.points[v][~t.padding[v]] * half + centre
        # every kept offset is one of the voxel's own points, each at most once
        d = (metric[:, None] - own[None]).norm(dim=-1)
        assert bool((d.min(1).values < 1e-5).all())
        assert len(torch.unique(d.argmin(1))) == len(metric)
        assert bool((~t.padding[v, : len(metric)]).all())  # real slots first


def test_subset_is_random_and_seeded():
    pts, b = _cloud()
    vox = voxelize(pts, b, GRID)
    dense = int(vox.num_points.argmax())
    assert int(vox.num_points[dense]) > 16
    a = voxel_targets(pts[:, :3], vox, GRID, 16, torch.Generator().manual_seed(1))
    a2 = voxel_targets(pts[:, :3], vox, GRID, 16, torch.Generator().manual_seed(1))
    c = voxel_targets(pts[:, :3], vox, GRID, 16, torch.Generator().manual_seed(2))
    assert torch.equal(a.points, a2.points)
    assert not torch.equal(a.points[dense], c.points[dense])


def test_empty_targets_for_fakes():
    e = VoxelTargets.empty(3, 5)
    assert e.num_points.tolist() == [0, 0, 0] and bool(e.padding.all())
