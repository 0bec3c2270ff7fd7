"""Dynamic voxelization vs a numpy brute force."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from unim2ae.geometry.voxel_grid import VoxelGrid
from unim2ae.ops.voxelize import crop_to_grid, voxelize, voxelize_reference

GRID = VoxelGrid((-4.0, -3.0, -2.0, 4.0, 3.0, 2.0), (0.5, 0.5, 2.0))


def _points(n: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    lo, hi = torch.tensor(GRID.min_xyz), torch.tensor(GRID.max_xyz)
    xyz = lo + torch.rand(n, 3, generator=g) * (hi - lo) * 0.999
    # a few points exactly on voxel faces
    xyz[:5, 0] = torch.tensor([-4.0, -3.5, 0.0, 0.5, 3.5])
    feats = torch.cat([xyz, torch.rand(n, 2, generator=g)], 1)
    batch = torch.sort(torch.randint(0, 3, (n,), generator=g)).values
    return feats, batch


def _numpy_brute(points: np.ndarray, batch: np.ndarray):
    lo, vs = np.array(GRID.min_xyz, np.float32), np.array(GRID.voxel_size, np.float32)
    X, Y, Z = GRID.grid_size
    ijk = np.floor((points[:, :3].astype(np.float32) - lo) / vs).astype(np.int64)
    bzyx = np.stack([batch, ijk[:, 2], ijk[:, 1], ijk[:, 0]], 1)
    voxels = sorted({tuple(r) for r in bzyx.tolist()}, key=lambda c: ((c[0] * Z + c[1]) * Y + c[2]) * X + c[3])
    row = {c: i for i, c in enumerate(voxels)}
    inv = np.array([row[tuple(r)] for r in bzyx.tolist()])
    counts = np.bincount(inv, minlength=len(voxels))
    return bzyx, np.array(voxels), inv, counts


@pytest.mark.parametrize("fn", [voxelize, voxelize_reference])
def test_voxelize_matches_numpy(fn):
    pts, b = _points(400)
    v = fn(pts, b, GRID)
    bzyx, voxels, inv, counts = _numpy_brute(pts.numpy(), b.numpy())
    np.testing.assert_array_equal(v.point_coords_bzyx.numpy(), bzyx)
    np.testing.assert_array_equal(v.voxel_coords_bzyx.numpy(), voxels)
    np.testing.assert_array_equal(v.point2voxel.numpy(), inv)
    np.testing.assert_array_equal(v.num_points.numpy(), counts)
    # every point sits in the voxel it maps to
    assert torch.equal(v.voxel_coords_bzyx[v.point2voxel], v.point_coords_bzyx)
    X, Y, Z = GRID.grid_size
    c = v.voxel_coords_bzyx
    assert bool(((c[:, 3] < X) & (c[:, 2] < Y) & (c[:, 1] < Z) & (c >= 0).all(1)).all())


def test_out_of_range_and_nan_rejected_and_crop_is_explicit():
    pts, b = _points(50)
    bad = pts.clone()
    bad[3, 0] = 4.0  # the max face is outside the half-open range
    with pytest.raises(ValueError, match="outside the grid range"):
        voxelize(bad, b, GRID)
    kept, kb = crop_to_grid(bad, b, GRID)
    assert len(kept) == 49 and len(kb) == 49
    voxelize(kept, kb, GRID)
    bad[3, 0] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        voxelize(bad, b, GRID)


@pytest.mark.parametrize("fn", [voxelize, voxelize_reference])
def test_points_just_below_the_max_face_stay_in_the_grid(fn):
    # fp32: (nextafter(50, 0) + 50) / 0.5 rounds to 200.0 although the point is inside the range
    grid = VoxelGrid((-50.0, -50.0, -5.0, 50.0, 50.0, 3.0), (0.5, 0.5, 4.0))
    below = torch.nextafter(torch.tensor([50.0, 50.0, 3.0]), torch.zeros(3))
    pts = torch.stack([below, torch.tensor([49.9, 49.9, 2.0])])
    v = fn(pts, torch.zeros(2, dtype=torch.long), grid)
    assert v.point_coords_bzyx.tolist() == [[0, 1, 199, 199], [0, 1, 199, 199]]
    assert v.num_voxels == 1


def test_empty_cloud():
    v = voxelize(torch.zeros(0, 5), torch.zeros(0, dtype=torch.long), GRID)
    assert v.num_voxels == 0 and v.point2voxel.shape == (0,)
