"""Ragged window attention: plan invariants, fast vs per-window reference, gradcheck."""

from __future__ import annotations

import pytest
import torch

from unim2ae.ops.window_attention import (
    plan_windows,
    window_attention,
    window_attention_reference,
    window_coords,
    window_ids,
)


def _random_coords(n: int, batch: int, grid_zyx: tuple[int, int, int], gen: torch.Generator) -> torch.Tensor:
    """Unique random (b, z, y, x) cells."""
    Z, Y, X = grid_zyx
    cells = torch.randperm(batch * Z * Y * X, generator=gen)[:n]
    x = cells % X
    y = (cells // X) % Y
    z = (cells // (X * Y)) % Z
    b = cells // (X * Y * Z)
    return torch.stack([b, z, y, x], 1)


class RelBias(torch.nn.Module):
    """A Swin-like learned relative-position bias over in-window (y, x), for testing bias_fn."""

    def __init__(self, pos_yx: torch.Tensor, ws: int, heads: int, dtype=torch.float32):
        super().__init__()
        self.pos = pos_yx
        self.ws = ws
        self.table = torch.nn.Parameter(torch.randn((2 * ws - 1) ** 2, heads, dtype=dtype))

    def forward(self, token_index: torch.Tensor) -> torch.Tensor:
        p = self.pos[token_index.clamp(min=0)]  # (n, T, 2)
        rel = p[:, :, None, :] - p[:, None, :, :] + self.ws - 1  # (n, T, T, 2)
        flat = rel[..., 0] * (2 * self.ws - 1) + rel[..., 1]
        return self.table[flat].permute(0, 3, 1, 2)  # (n, H, T, T)


def test_window_coords_match_official_rules():
    gen = torch.Generator().manual_seed(1)
    c = _random_coords(300, 2, (2, 40, 40), gen)
    # SST official: shift 0 offsets by the window (16), shift 1 by half (8); z window 1
    for shift, off in (((0, 0, 0), 16), ((0, 8, 8), 8)):
        win, pos = window_coords(c, (1, 16, 16), shift)
        assert torch.equal(pos[:, 1:], (c[:, 2:] + off) % 16)
        expected = (c[:, 2:] + off) // 16
        assert torch.equal(win[:, 1:] - win[:, 1:].min(0).values, expected - expected.min(0).values)
        assert torch.equal(win[:, 0], c[:, 1]) and bool((pos[:, 0] == 0).all())
    # Swin official: id = (coord + (ws - shift) % ws) // ws
    c2 = c[:, [0, 2, 3]]
    for s in (0, 3):
        win, pos = window_coords(c2, (7, 7), (s, s))
        assert torch.equal(win, (c2[:, 1:] + (7 - s) % 7) // 7)
        assert torch.equal(pos, (c2[:, 1:] + (7 - s) % 7) % 7)


def test_window_ids_unique_per_sample_and_window():
    gen = torch.Generator().manual_seed(2)
    c = _random_coords(500, 3, (2, 30, 30), gen)
    for grid in (None, (2, 30, 30)):
        ids = window_ids(c, (1, 16, 16), (0, 8, 8), grid)
        win, _ = window_coords(c, (1, 16, 16), (0, 8, 8))
        key = torch.cat([c[:, :1], win], 1)
        _, inv_key = torch.unique(key, dim=0, return_inverse=True)
        _, inv_id = torch.unique(ids, return_inverse=True)
        # same partition: a bijection between the two labellings
        pairs = torch.unique(torch.stack([inv_key, inv_id], 1), dim=0)
        assert pairs.shape[0] == int(inv_key.max()) + 1 == int(inv_id.max()) + 1


def test_plan_buckets_every_token_once_and_smallest_bucket():
    # windows of sizes 1, 3, 4, 5, 9, 12 with buckets (3, 5, 8): 12 and 9 go to an over-size bucket
    sizes = [1, 3, 4, 5, 9, 12]
    ids = torch.cat([torch.full((s,), 100 + 7 * i) for i, s in enumerate(sizes)])
    perm = torch.randperm(len(ids))
    ids = ids[perm]
    plan = plan_windows(ids, buckets=(3, 5, 8))
    assert [b.length for b in plan.buckets] == [3, 5, 12]
    seen = torch.cat([b.token_index[b.token_index >= 0] for b in plan.buckets])
    assert torch.equal(torch.sort(seen).values, torch.arange(len(ids)))
    for b in plan.buckets:
        n_real = (~b.key_padding).sum(1)
        assert torch.equal(b.key_padding, b.token_index < 0)
        for row, wid, k in zip(b.token_index, b.window_id, n_real):
            assert bool((ids[row[row >= 0]] == wid).all())
            assert int((ids == wid).sum()) == int(k)
            # real tokens first, then padding
            assert bool((row[: int(k)] >= 0).all()) and bool((row[int(k) :] < 0).all())
    assert plan.num_windows == len(sizes)
    assert sorted(int(k) for b in plan.buckets for k in (~b.key_padding).sum(1)) == sorted(sizes)
    sizes_in = {b.length: sorted(int(k) for k in (~b.key_padding).sum(1)) for b in plan.buckets}
    assert sizes_in == {3: [1, 3], 5: [4, 5], 12: [9, 12]}


def _case(dtype, heads=2, dh=4, seed=0, ws=4, shift=2, grid=(13, 11)):
    """Sparse cells on 2 samples of a (Y, X) grid (not a multiple of the window: ragged edge windows),
    with occupancy growing along x so window sizes vary from 1 to ws*ws."""
    gen = torch.Generator().manual_seed(seed)
    Y, X = grid
    b, y, x = torch.meshgrid(torch.arange(2), torch.arange(Y), torch.arange(X), indexing="ij")
    keep = torch.rand(b.shape, generator=gen) < (x.float() + 1) / X
    c = torch.stack([b[keep], torch.zeros_like(b[keep]), y[keep], x[keep]], 1)
    c = c[torch.randperm(len(c), generator=gen)]
    ids = window_ids(c, (1, ws, ws), (0, shift, shift))
    _, pos = window_coords(c, (1, ws, ws), (0, shift, shift))
    n = len(c)
    q, k, v = (torch.randn(n, heads, dh, generator=gen, dtype=dtype) for _ in range(3))
    return c, ids, pos[:, 1:], q, k, v


def _spread_buckets(ids: torch.Tensor, n_levels: int = 4) -> tuple[int, ...]:
    """Buckets taken from the window-size distribution, the largest below the max (forces overflow)."""
    counts = torch.unique(torch.unique(ids, return_counts=True)[1])
    assert len(counts) > n_levels
    picks = torch.linspace(0, len(counts) - 2, n_levels).round().long()
    return tuple(int(counts[i]) for i in picks)


@pytest.mark.parametrize("shift", [0, 2])
@pytest.mark.parametrize("with_bias", [False, True])
def test_fast_matches_reference_outputs_and_grads(shift, with_bias):
    _, ids, pos, q, k, v = _case(torch.float32, shift=shift)
    # buckets chosen so every level is populated and 16-token windows overflow
    buckets = _spread_buckets(ids)
    plan = plan_windows(ids, buckets=buckets)
    assert len(plan.buckets) == len(buckets) + 1 and plan.buckets[-1].length > buckets[-1]
    bias_mod = RelBias(pos, 4, q.shape[1]) if with_bias else None
    results = []
    for fn in (window_attention, window_attention_reference):
        qq, kk, vv = (t.clone().requires_grad_() for t in (q, k, v))
        if bias_mod is not None:
            bias_mod.zero_grad()
        out = fn(qq, kk, vv, plan, bias_fn=bias_mod)
        w = torch.linspace(-1, 1, out.numel()).view_as(out)
        (out * w).sum().backward()
        g_bias = bias_mod.table.grad.clone() if bias_mod is not None else None
        results.append((out.detach(), qq.grad, kk.grad, vv.grad, g_bias))
    fast, ref = results
    for a, b in zip(fast[:4], ref[:4]):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5)
    if with_bias:
        torch.testing.assert_close(fast[4], ref[4], rtol=1e-5, atol=1e-5)
        assert fast[4].abs().sum() > 0


def test_attention_stays_inside_windows():
    """Changing tokens of one window leaves every other window's output unchanged."""
    _, ids, _, q, k, v = _case(torch.float32)
    plan = plan_windows(ids)
    out = window_attention(q, k, v, plan)
    target = ids == ids[0]
    v2 = v.clone()
    v2[target] += 10.0
    out2 = window_attention(q, k, v2, plan)
    assert torch.equal(out[~target], out2[~target])
    assert not torch.allclose(out[target], out2[target])


def test_default_buckets_with_oversize_window_never_drop():
    # one 300-token window (> 256) plus small ones
    ids = torch.cat([torch.zeros(300, dtype=torch.long), torch.arange(1, 41).repeat_interleave(3)])
    ids = ids[torch.randperm(len(ids))]
    plan = plan_windows(ids)
    assert plan.buckets[-1].length == 300
    q, k, v = (torch.randn(len(ids), 1, 3) for _ in range(3))
    torch.testing.assert_close(
        window_attention(q, k, v, plan), window_attention_reference(q, k, v, plan), rtol=1e-5, atol=1e-5
    )


def test_gradcheck_float64():
    _, ids, pos, q, k, v = _case(torch.float64, heads=2, dh=3, seed=3, grid=(6, 5))
    plan = plan_windows(ids, buckets=_spread_buckets(ids, 2))
    assert len(plan.buckets) == 3
    ws = 4
    table = torch.randn((2 * ws - 1) ** 2, 2, dtype=torch.float64, requires_grad=True)

    def f(qq, kk, vv, tab):
        def bias_fn(token_index):
            p = pos[token_index.clamp(min=0)]
            rel = p[:, :, None, :] - p[:, None, :, :] + ws - 1
            return tab[rel[..., 0] * (2 * ws - 1) + rel[..., 1]].permute(0, 3, 1, 2)

        return window_attention(qq, kk, vv, plan, bias_fn=bias_fn)

    qq, kk, vv = (t.clone().requires_grad_() for t in (q, k, v))
    assert torch.autograd.gradcheck(f, (qq, kk, vv, table))
    assert torch.autograd.gradcheck(lambda a, b, c: window_attention_reference(a, b, c, plan), (qq, kk, vv))


def test_empty_and_bad_inputs():
    plan = plan_windows(torch.zeros(0, dtype=torch.long))
    z = torch.zeros(0, 2, 4)
    assert window_attention(z, z, z, plan).shape == (0, 2, 4)
    with pytest.raises(ValueError):
        plan_windows(torch.zeros(3, dtype=torch.long), buckets=(5, 3))
    plan = plan_windows(torch.zeros(3, dtype=torch.long))
    with pytest.raises(ValueError):
        window_attention(torch.zeros(4, 1, 2), torch.zeros(4, 1, 2), torch.zeros(4, 1, 2), plan)


@pytest.mark.parametrize("shift", [(0, 0, 0), (0, 8, 8)])
def test_sst_windows_with_the_default_buckets_match_the_loop(shift):
    """SST's own layout: 16 x 16 x 1 windows, shifts (0, 0) and (8, 8), drop levels 30/60/100/200/256;
    occupancy grows along x and is lower in the upper z slice, so every level is populated."""
    gen = torch.Generator().manual_seed(7)
    Z, Y, X = 2, 48, 48
    z, y, x = torch.meshgrid(torch.arange(Z), torch.arange(Y), torch.arange(X), indexing="ij")
    density = (x.float() + 1) / X * torch.where(z == 0, 1.0, 0.3)
    keep = torch.rand(z.shape, generator=gen) < density
    c = torch.stack([torch.zeros_like(z[keep]), z[keep], y[keep], x[keep]], 1)
    c = c[torch.randperm(len(c), generator=gen)]
    plan = plan_windows(window_ids(c, (1, 16, 16), shift, (Z, Y, X)))
    lengths = [b.length for b in plan.buckets]
    if shift == (0, 0, 0):
        assert lengths == [30, 60, 100, 200, 256]
    assert set(lengths) <= {30, 60, 100, 200, 256}  # a 16 x 16 x 1 window never overflows
    q, k, v = (torch.randn(len(c), 2, 4, generator=gen) for _ in range(3))
    results = []
    for fn in (window_attention, window_attention_reference):
        qq, kk, vv = (t.clone().requires_grad_() for t in (q, k, v))
        out = fn(qq, kk, vv, plan)
        (out * torch.linspace(-1, 1, out.numel()).view_as(out)).sum().backward()
        results.append((out.detach(), qq.grad, kk.grad, vv.grad))
    for a, b in zip(*results):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5)
