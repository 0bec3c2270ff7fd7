"""BEV pooling: the official truncation cell rule, fast == dense reference == a per-point loop (outputs and
gradients), gradcheck in float64, the fused lift-splat equals pooling the materialised outer product, layouts."""

from __future__ import annotations

import pytest
import torch

from unim2ae.downstream.camera.bev_pool import (
    DROPPED,
    bev_pool,
    bev_pool_fast,
    bev_pool_reference,
    frustum_cells,
    lift_splat,
)
from unim2ae.geometry.voxel_grid import VoxelGrid

# 4 x 3 x 2 cells of 0.5 x 1 x 2 m over x [-1, 1), y [0, 3), z [-2, 2)
GRID = VoxelGrid((-1.0, 0.0, -2.0, 1.0, 3.0, 2.0), (0.5, 1.0, 2.0))


def loop_pool(feats: torch.Tensor, cells: torch.Tensor, grid: VoxelGrid) -> torch.Tensor:
    """Brute force: every point on its own, ``[B, C, X, Y, Z]``."""
    X, Y, Z = grid.grid_size
    B, C = feats.shape[0], feats.shape[-1]
    out = torch.zeros(B, C, X, Y, Z, dtype=torch.float64)
    flat_f, flat_c = feats.reshape(B, -1, C), cells.reshape(B, -1)
    for b in range(B):
        for p in range(flat_c.shape[1]):
            c = int(flat_c[b, p])
            if c != DROPPED:
                out[b, :, c // (Y * Z), (c // Z) % Y, c % Z] += flat_f[b, p].double()
    return out


def random_case(B=2, N=2, D=3, fh=2, fw=3, C=4, dtype=torch.float32, seed=0):
    g = torch.Generator().manual_seed(seed)
    lo, hi = torch.tensor(GRID.min_xyz), torch.tensor(GRID.max_xyz)
    # points over the grid and 30 % beyond each face, so some are dropped and some are within a cell below
    xyz = lo - 0.3 * (hi - lo) + 1.6 * (hi - lo) * torch.rand(B, N, D, fh, fw, 3, generator=g)
    feats = torch.randn(B, N, D, fh, fw, C, generator=g, dtype=dtype)
    return feats, frustum_cells(xyz, GRID), xyz


def test_cell_rule_truncates_toward_zero_and_drops_outside():
    pts = torch.tensor([
        [-1.0, 0.0, -2.0],     # the lower corner -> cell (0, 0, 0)
        [-1.2, -0.9, -3.9],    # within one cell below every lower bound: trunc -> (0, 0, 0) (official, §13.6)
        [-1.51, 0.5, 0.0],     # more than one cell below in x -> dropped
        [0.99, 2.99, 1.99],    # the upper corner cell (3, 2, 1)
        [1.0, 1.0, 0.0],       # on the upper x face -> dropped
        [0.1, 1.5, -0.5],      # (2, 1, 0)
        [float("nan"), 1.0, 0.0],
        [1e30, 1.0, 0.0],
    ])
    X, Y, Z = GRID.grid_size
    assert (X, Y, Z) == (4, 3, 2)
    flat = lambda ix, iy, iz: (ix * Y + iy) * Z + iz  # noqa: E731  (x-major)
    want = [flat(0, 0, 0), flat(0, 0, 0), DROPPED, flat(3, 2, 1), DROPPED, flat(2, 1, 0), DROPPED, DROPPED]
    assert frustum_cells(pts, GRID).tolist() == want
    with torch.autocast("cpu", dtype=torch.bfloat16):
        assert frustum_cells(pts, GRID).tolist() == want


@pytest.mark.parametrize("keep_z", [False, True])
def test_fast_equals_reference_equals_loop(keep_z):
    feats, cells, _ = random_case()
    assert bool((cells == DROPPED).any()) and bool((cells != DROPPED).any())
    want = loop_pool(feats, cells, GRID)  # [B, C, X, Y, Z]
    if not keep_z:  # channel z * C + c
        B, C, X, Y, Z = want.shape
        want = want.permute(0, 4, 1, 2, 3).reshape(B, Z * C, X, Y)
    for impl in ("reference", "fast"):
        got = bev_pool(feats, cells, GRID, keep_z, impl=impl)
        assert got.dtype == torch.float32
        torch.testing.assert_close(got.double(), want, atol=1e-5, rtol=1e-5)


def test_gradients_fast_equal_reference():
    feats, cells, _ = random_case(seed=1)
    w = torch.randn(2, 4 * 2, 4, 3)
    grads = []
    for fn in (bev_pool_reference, bev_pool_fast):
        f = feats.clone().requires_grad_(True)
        (fn(f, cells, GRID) * w).sum().backward()
        grads.append(f.grad)
    torch.testing.assert_close(grads[0], grads[1])
    assert bool((grads[1][cells == DROPPED] == 0).all()) and bool((grads[1][cells != DROPPED] != 0).any())


def test_gradcheck_float64():
    feats, cells, _ = random_case(B=1, N=2, D=2, fh=2, fw=2, C=2, dtype=torch.float64, seed=2)
    f = feats.requires_grad_(True)
    assert torch.autograd.gradcheck(lambda x: bev_pool_fast(x, cells, GRID, True), (f,))
    assert torch.autograd.gradcheck(lambda x: bev_pool_reference(x, cells, GRID, True), (f,))
    depth = torch.rand(1, 2, 2, 2, 2, dtype=torch.float64, requires_grad=True)
    ctx = torch.randn(1, 2, 2, 2, 3, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda d, c: lift_splat(d, c, cells, GRID, False, 1), (depth, ctx))


@pytest.mark.parametrize("chunk", [1, 2, None])
def test_lift_splat_equals_pooling_the_outer_product(chunk):
    _, cells, _ = random_case(D=5, seed=3)
    depth = torch.rand(2, 2, 5, 2, 3).softmax(2).requires_grad_(True)
    ctx = torch.randn(2, 2, 2, 3, 4, requires_grad=True)
    w = torch.randn(2, 4, 4, 3, 2)
    fused = lift_splat(depth, ctx, cells, GRID, keep_z=True, depth_chunk=chunk)
    g_fused = torch.autograd.grad((fused * w).sum(), (depth, ctx))
    plain = bev_pool_reference(depth[..., None] * ctx[:, :, None], cells, GRID, keep_z=True)
    g_plain = torch.autograd.grad((plain * w).sum(), (depth, ctx))
    torch.testing.assert_close(fused, plain)
    for a, b in zip(g_fused, g_plain):
        torch.testing.assert_close(a, b)


def test_low_precision_inputs_accumulate_in_fp32():
    cells = torch.zeros(1, 1, 1, 1, 4096, dtype=torch.long)  # 4096 points in cell 0
    feats = torch.full((1, 1, 1, 1, 4096, 1), 1.0, dtype=torch.bfloat16)
    out = bev_pool_fast(feats, cells, GRID)
    assert out.dtype == torch.float32 and float(out[0, 0, 0, 0]) == 4096.0  # bf16 sums stall at 256


def test_bad_inputs_raise():
    feats, cells, _ = random_case()
    with pytest.raises(ValueError, match="cells"):
        bev_pool_fast(feats, cells[..., :2], GRID)
    with pytest.raises(ValueError, match="int64"):
        bev_pool_fast(feats, cells.int(), GRID)
    with pytest.raises(ValueError, match="impl"):
        bev_pool(feats, cells, GRID, impl="cuda")
    with pytest.raises(ValueError, match="depth_chunk"):
        lift_splat(feats[..., 0], feats[:, :, 0], cells, GRID, depth_chunk=0)
