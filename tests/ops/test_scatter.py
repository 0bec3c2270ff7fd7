"""Per-voxel max/mean vs loops (outputs and gradients), gradcheck, dense volume round trip."""

from __future__ import annotations

import pytest
import torch

from unim2ae import debug
from unim2ae.ops.scatter import (
    gather_from_volume,
    scatter_max,
    scatter_max_reference,
    scatter_mean,
    scatter_mean_reference,
    scatter_mean_to_volume,
    scatter_to_volume,
)


@pytest.mark.parametrize("fast,ref", [(scatter_max, scatter_max_reference), (scatter_mean, scatter_mean_reference)])
def test_fast_matches_reference(fast, ref):
    g = torch.Generator().manual_seed(0)
    vals = torch.randn(200, 6, generator=g)
    index = torch.randint(0, 40, (200,), generator=g)
    index[index == 7] = 8  # group 7 empty -> zeros
    outs = []
    for fn in (fast, ref):
        x = vals.clone().requires_grad_()
        out = fn(x, index, 41)
        (out * torch.linspace(-1, 1, out.numel()).view_as(out)).sum().backward()
        outs.append((out.detach(), x.grad))
    torch.testing.assert_close(outs[0][0], outs[1][0])
    torch.testing.assert_close(outs[0][1], outs[1][1])
    assert torch.equal(outs[0][0][7], torch.zeros(6)) and torch.equal(outs[0][0][40], torch.zeros(6))


def test_gradcheck_float64():
    g = torch.Generator().manual_seed(1)
    vals = torch.randn(30, 3, generator=g, dtype=torch.float64, requires_grad=True)
    index = torch.randint(0, 6, (30,), generator=g)
    assert torch.autograd.gradcheck(lambda v: scatter_max(v, index, 6), (vals,))
    assert torch.autograd.gradcheck(lambda v: scatter_mean(v, index, 6), (vals,))


def test_bad_index():
    with debug.checks(), pytest.raises(ValueError):
        scatter_max(torch.zeros(3, 2), torch.tensor([0, 1, 5]), 3)


def test_volume_round_trip_and_layout():
    X, Y, Z = 5, 4, 2
    cells = torch.randperm(2 * X * Y * Z)[:17]
    x, y, z, b = cells % X, (cells // X) % Y, (cells // (X * Y)) % Z, cells // (X * Y * Z)
    coords = torch.stack([b, z, y, x], 1)
    feats = torch.randn(17, 3, requires_grad=True)
    vol = scatter_to_volume(feats, coords, (X, Y, Z), batch_size=3)
    assert vol.shape == (3, 3, X, Y, Z)
    for i in range(17):
        assert torch.equal(vol[b[i], :, x[i], y[i], z[i]], feats[i].detach())
    assert int((vol.abs().sum(1) > 0).sum()) == 17  # zeros elsewhere
    torch.testing.assert_close(gather_from_volume(vol, coords), feats)
    gather_from_volume(vol, coords).sum().backward()
    assert torch.equal(feats.grad, torch.ones(17, 3))
    with debug.checks(), pytest.raises(ValueError, match="outside"):  # a host sync: debug checks only
        scatter_to_volume(feats, coords + torch.tensor([0, 0, 0, X]), (X, Y, Z), 3)


def test_scatter_max_ties_share_the_gradient_evenly():
    # group 0: column 0 is a three-way tie, column 1 a two-way tie; group 1 a single row
    vals = torch.tensor([[1.0, 2.0], [1.0, 0.0], [1.0, 2.0], [3.0, -1.0]], requires_grad=True)
    out = scatter_max(vals, torch.tensor([0, 0, 0, 1]), 2)
    assert out.tolist() == [[1.0, 2.0], [3.0, -1.0]]
    out.sum().backward()
    torch.testing.assert_close(vals.grad, torch.tensor([[1 / 3, 0.5], [1 / 3, 0.0], [1 / 3, 0.5], [1.0, 1.0]]))


def test_volume_moves_gradcheck_float64():
    X, Y, Z = 3, 2, 2
    cells = torch.randperm(2 * X * Y * Z, generator=torch.Generator().manual_seed(2))[:7]
    coords = torch.stack([cells // (X * Y * Z), (cells // (X * Y)) % Z, (cells // X) % Y, cells % X], 1)
    feats = torch.randn(7, 2, dtype=torch.float64, requires_grad=True)
    vol = torch.randn(2, 2, X, Y, Z, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda f: scatter_to_volume(f, coords, (X, Y, Z), 2), (feats,))
    assert torch.autograd.gradcheck(lambda v: gather_from_volume(v, coords), (vol,))


def test_scatter_means_accumulate_in_fp32_under_bf16():
    # 4096 rows of 1 + 2^-9 land in one group: a bf16 running sum stalls at 256 + ..., an fp32 one does not
    vals = torch.full((4096, 2), 1 + 2**-7, dtype=torch.bfloat16)
    index = torch.zeros(4096, dtype=torch.long)
    out = scatter_mean(vals, index, 1)
    assert out.dtype == torch.bfloat16 and out[0, 0] == vals[0, 0]
    coords = torch.zeros(4096, 4, dtype=torch.long)
    vol = scatter_mean_to_volume(vals, coords, (2, 2, 1), 1)
    assert vol.dtype == torch.bfloat16 and vol[0, 0, 0, 0, 0] == vals[0, 0] and vol[0, 0, 1, 1, 0] == 0
