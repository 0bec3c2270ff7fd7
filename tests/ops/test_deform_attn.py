"""Deformable attention: reference vs the gather and fused fast paths vs a hand-written brute force."""

from __future__ import annotations

import itertools
import math

import pytest
import torch

from unim2ae.ops import deform_attn_fused
from unim2ae.ops.deform_attn import (
    deform_attn,
    deform_attn_gather,
    deform_attn_reference,
    level_starts,
)


def deform_attn_fused_impl(value, shapes, starts, loc, attn):
    return deform_attn(value, shapes, starts, loc, attn, impl="fused")


# the fused kernel is compiled on first use (~15 s once per machine); where no C++ toolchain builds it the op
# falls back to the gather path, which these tests would then only re-test, so they say why they skip
needs_fused = pytest.mark.skipif(not deform_attn_fused.available(),
                                 reason=f"fused kernel unavailable: {deform_attn_fused.unavailable_reason()}")
FAST_PATHS = [deform_attn_gather, pytest.param(deform_attn_fused_impl, marks=needs_fused)]

# "3z1": every level one cell deep (a Z = 1 volume), which the gather path handles with 4 corners
SHAPES = {2: [(3, 5), (2, 3)], 3: [(2, 3, 4), (1, 2, 3)], "3z1": [(1, 3, 4), (1, 2, 2)]}


def _inputs(kind, B=2, Q=5, H=2, Dh=3, K=2, dtype=torch.float32, spread=0.3):
    shapes = torch.tensor(SHAPES[kind])
    d = shapes.shape[1]
    starts = level_starts(shapes)
    S = int(shapes.prod(1).sum())
    Lv = shapes.shape[0]
    value = torch.randn(B, S, H, Dh, dtype=dtype)
    # locations partly outside [0, 1] to exercise zero padding
    loc = (torch.rand(B, Q, H, Lv, K, d, dtype=dtype) * (1 + 2 * spread) - spread)
    attn = torch.softmax(torch.randn(B, Q, H, Lv * K, dtype=dtype), -1).view(B, Q, H, Lv, K)
    return value, shapes, starts, loc, attn


def _brute_force(value, shapes, starts, loc, attn):
    """Python loops: interpolate each sample from its 2**d corners by hand (align_corners=False, zeros)."""
    B, S, H, Dh = value.shape
    _, Q, _, Lv, K, d = loc.shape
    out = torch.zeros(B, Q, H, Dh, dtype=value.dtype)
    for b, q, h, lvl, k in itertools.product(range(B), range(Q), range(H), range(Lv), range(K)):
        size_slow_first = shapes[lvl].tolist()
        size_xyz = size_slow_first[::-1]
        pos = [float(loc[b, q, h, lvl, k, a]) * size_xyz[a] - 0.5 for a in range(d)]
        lo = [math.floor(p) for p in pos]
        acc = torch.zeros(Dh, dtype=value.dtype)
        for corner in itertools.product((0, 1), repeat=d):
            ic = [lo[a] + corner[a] for a in range(d)]
            if any(i < 0 or i >= size_xyz[a] for a, i in enumerate(ic)):
                continue
            w = 1.0
            for a in range(d):
                f = pos[a] - lo[a]
                w *= f if corner[a] else 1.0 - f
            flat = 0
            for a in reversed(range(d)):  # slowest axis first: z, y, x
                flat = flat * size_xyz[a] + ic[a]
            acc += w * value[b, int(starts[lvl]) + flat, h]
        out[b, q, h] += attn[b, q, h, lvl, k] * acc
    return out.reshape(B, Q, H * Dh)


@pytest.mark.parametrize("d", [2, 3, "3z1"])
@pytest.mark.parametrize("fn", [deform_attn_reference, *FAST_PATHS])
def test_matches_brute_force(d, fn):
    value, shapes, starts, loc, attn = _inputs(d, dtype=torch.float64)
    torch.testing.assert_close(fn(value, shapes, starts, loc, attn), _brute_force(value, shapes, starts, loc, attn))


@pytest.mark.parametrize("d", [2, 3, "3z1"])
@pytest.mark.parametrize("fast", FAST_PATHS)
def test_fast_path_matches_reference_outputs_and_grads(d, fast):
    value, shapes, starts, loc, attn = _inputs(d, B=2, Q=7, H=3, Dh=4, K=3)
    grads = []
    for fn in (deform_attn_reference, fast):
        v, lc, a = (t.clone().requires_grad_(True) for t in (value, loc, attn))
        out = fn(v, shapes, starts, lc, a)
        w = torch.randn(out.shape, generator=torch.Generator().manual_seed(1))
        (out * w).sum().backward()
        grads.append((out.detach(), v.grad, lc.grad, a.grad))
    for r, g in zip(*grads):
        torch.testing.assert_close(g, r, rtol=1e-4, atol=1e-5)


def test_gather_chunking_does_not_change_result():
    value, shapes, starts, loc, attn = _inputs(3, B=2, Q=9)
    results = []
    for chunk_bytes in (None, 1, 4000):  # default (one chunk), one query per chunk, 5 queries per chunk
        v, lc, a = (t.clone().requires_grad_(True) for t in (value, loc, attn))
        kw = {} if chunk_bytes is None else {"chunk_bytes": chunk_bytes}
        out = deform_attn_gather(v, shapes, starts, lc, a, **kw)
        (out * torch.linspace(-1, 1, out.numel()).view(out.shape)).sum().backward()  # chunked backward too
        results.append((out.detach(), v.grad, lc.grad, a.grad))
    for other in results[1:]:
        for got, want in zip(other, results[0]):
            torch.testing.assert_close(got, want)


@pytest.mark.parametrize("d", [2, 3, "3z1"])
@pytest.mark.parametrize("fn", [deform_attn_reference, *FAST_PATHS])
def test_gradcheck_float64(d, fn):
    value, shapes, starts, loc, attn = _inputs(d, B=1, Q=2, H=2, Dh=2, K=2, dtype=torch.float64, spread=0.2)
    # keep samples away from integer pixel positions, where bilinear weights have kinks
    size_xyz = shapes.flip(1).double()
    pos = loc * size_xyz[None, None, None, :, None, :] - 0.5
    loc = loc + (0.5 - (pos - pos.floor())) * 0.5 / size_xyz[None, None, None, :, None, :]
    inputs = tuple(t.requires_grad_(True) for t in (value, loc, attn))
    assert torch.autograd.gradcheck(lambda v, lc, a: fn(v, shapes, starts, lc, a), inputs, eps=1e-6, atol=1e-5)


def test_value_outside_is_zero_and_weights_are_linear():
    value, shapes, starts, loc, attn = _inputs(2)
    far = torch.full_like(loc, 3.0)  # every corner outside: zero padding
    assert deform_attn_gather(value, shapes, starts, far, attn).abs().max() == 0
    out1 = deform_attn_gather(value, shapes, starts, loc, attn)
    out2 = deform_attn_gather(value, shapes, starts, loc, 2 * attn)
    torch.testing.assert_close(out2, 2 * out1)


def test_pixel_centre_returns_that_pixel():
    shapes = torch.tensor([[2, 3, 4]])  # D, H, W
    value = torch.randn(1, 24, 1, 2)
    z, y, x = 1, 2, 3
    loc = torch.tensor([(x + 0.5) / 4, (y + 0.5) / 3, (z + 0.5) / 2]).view(1, 1, 1, 1, 1, 3)
    out = deform_attn(value, shapes, level_starts(shapes), loc, torch.ones(1, 1, 1, 1, 1))
    torch.testing.assert_close(out[0, 0], value[0, (z * 3 + y) * 4 + x, 0])


def test_bad_shapes_are_rejected():
    value, shapes, starts, loc, attn = _inputs(2)
    with pytest.raises(ValueError, match="S="):
        deform_attn(value[:, 1:], shapes, starts, loc, attn)
    with pytest.raises(ValueError, match="coordinates"):
        deform_attn(value, shapes, starts, loc[..., :1].expand(*loc.shape[:-1], 3), attn)
    with pytest.raises(ValueError, match="impl"):
        deform_attn(value, shapes, starts, loc, attn, impl="cuda")


def test_chunk_budget_follows_the_device():
    from unim2ae.ops.deform_attn import ACCELERATOR_CHUNK_BYTES, DEFAULT_CHUNK_BYTES, default_chunk_bytes

    assert default_chunk_bytes("cpu") == DEFAULT_CHUNK_BYTES == 32 * 2**20
    # any accelerator index: the type decides (cuda:1 is a CUDA device too)
    assert default_chunk_bytes("cuda:1") == default_chunk_bytes(torch.device("cuda")) == ACCELERATOR_CHUNK_BYTES
    assert ACCELERATOR_CHUNK_BYTES > 32 * DEFAULT_CHUNK_BYTES


@pytest.mark.parametrize("d", [3, "3z1"])
def test_compiled_path_code_matches_reference_and_falls_back_without_a_compiler(monkeypatch, d):
    # the compiled path's own code (fixed-size padded chunks, fused-form gradients) run eagerly, as it
    # runs where torch.compile fails; dynamo + inductor on it are checked at full size by
    # benchmarks/deform_attn.py --impl compiled (a compile takes minutes here, too long for a test)
    from unim2ae.ops import deform_attn_compiled

    def no_compiler(fn, **kwargs):
        def fail(*args):
            raise RuntimeError("no C++ compiler found")
        return fail

    monkeypatch.setattr(torch, "compile", no_compiler)
    monkeypatch.setattr(deform_attn_compiled, "_COMPILED", {})
    monkeypatch.setattr(deform_attn_compiled, "_FAILED", [])
    monkeypatch.setattr(deform_attn_compiled, "CHUNK_QUERIES", 4)  # 7 queries: a full and a padded chunk
    value, shapes, starts, loc, attn = _inputs(d, B=2, Q=7, H=3, Dh=4, K=3)
    grads = []
    for impl in ("reference", "compiled"):
        v, lc, a = (t.clone().requires_grad_(True) for t in (value, loc, attn))
        if impl == "compiled":
            with pytest.warns(RuntimeWarning, match="eagerly"):
                out = deform_attn(v, shapes, starts, lc, a, impl=impl)
        else:
            out = deform_attn(v, shapes, starts, lc, a, impl=impl)
        (out * torch.randn(out.shape, generator=torch.Generator().manual_seed(1))).sum().backward()
        grads.append((out.detach(), v.grad, lc.grad, a.grad))
    assert deform_attn_compiled.compile_failed()
    for r, g in zip(*grads):
        torch.testing.assert_close(g, r, rtol=1e-4, atol=1e-5)


def test_auto_impl_takes_fused_on_the_cpu_else_gather_only_for_large_calls(monkeypatch):
    from unim2ae.ops.deform_attn import AUTO_GATHER_BYTES, auto_impl

    cpu, cuda = torch.device("cpu"), torch.device("cuda")
    full_mmim = 1 * 160_000 * 8 * 2 * 4 * 24 * 4  # B Q H Lv K Dh fp32: the paper MMIM layer's sampled values
    tiny = 2 * 2048 * 4 * 2 * 4 * 8 * 4  # a tiny-preset layer
    assert auto_impl(cuda, full_mmim) == "reference"
    monkeypatch.setattr(deform_attn_fused, "available", lambda: True)
    assert auto_impl(cpu, full_mmim) == "fused" and auto_impl(cpu, tiny) == "fused"
    monkeypatch.setattr(deform_attn_fused, "available", lambda: False)  # no toolchain: size decides
    assert full_mmim >= AUTO_GATHER_BYTES and auto_impl(cpu, full_mmim) == "gather"
    assert auto_impl(cpu, tiny) == "reference"


@needs_fused
def test_fused_under_bf16_autocast_and_bf16_inputs_runs_in_fp32():
    value, shapes, starts, loc, attn = _inputs(3, Q=6)
    want = deform_attn_reference(value, shapes, starts, loc, attn)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        got = deform_attn(value, shapes, starts, loc, attn, impl="fused")
    assert got.dtype == torch.float32
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-6)
    half = deform_attn(value.bfloat16(), shapes, starts, loc.bfloat16(), attn.bfloat16(), impl="fused")
    assert half.dtype == torch.bfloat16  # computed in fp32 from the bf16 inputs, returned in their dtype
    rounded = [t.bfloat16().float() for t in (value, loc, attn)]
    ref = deform_attn_reference(rounded[0], shapes, starts, rounded[1], rounded[2])
    torch.testing.assert_close(half.float(), ref, rtol=1e-2, atol=1e-2)


@needs_fused
def test_fused_does_not_touch_its_inputs_and_only_computes_the_gradients_asked_for():
    value, shapes, starts, loc, attn = _inputs(2, Q=6)
    copies = [t.clone() for t in (value, loc, attn)]
    v = value.clone().requires_grad_(True)
    out = deform_attn(v, shapes, starts, loc, attn, impl="fused")  # only the value needs a gradient
    out.square().sum().backward()
    ref_v = value.clone().requires_grad_(True)
    deform_attn_reference(ref_v, shapes, starts, loc, attn).square().sum().backward()
    torch.testing.assert_close(v.grad, ref_v.grad, rtol=1e-4, atol=1e-5)
    for t, c in zip((value, loc, attn), copies):
        assert torch.equal(t, c)


def test_fused_falls_back_to_gather_with_a_warning_when_it_cannot_build(monkeypatch):
    monkeypatch.setenv(deform_attn_fused.DISABLE_ENV, "1")
    deform_attn_fused._load.cache_clear()
    deform_attn_fused._warn_fallback.cache_clear()
    try:
        assert not deform_attn_fused.available()
        assert deform_attn_fused.DISABLE_ENV in deform_attn_fused.unavailable_reason()
        value, shapes, starts, loc, attn = _inputs(3)
        with pytest.warns(RuntimeWarning, match="gather path"):
            got = deform_attn(value, shapes, starts, loc, attn, impl="fused")
        torch.testing.assert_close(got, deform_attn_gather(value, shapes, starts, loc, attn))
    finally:
        monkeypatch.delenv(deform_attn_fused.DISABLE_ENV)
        deform_attn_fused._load.cache_clear()
        deform_attn_fused._warn_fallback.cache_clear()


@needs_fused
def test_fused_op_refuses_shapes_that_would_read_out_of_bounds():
    from unim2ae.ops.deform_attn import level_tensors

    value, shapes, starts, loc, attn = _inputs(3)
    shapes_t = tuple(map(tuple, shapes.tolist()))
    sizes, level_start, _ = level_tensors(shapes_t, torch.device("cpu"))
    heads_first = value.permute(0, 2, 1, 3).contiguous()
    op = torch.ops.unim2ae_deform_attn.forward
    assert op(heads_first, sizes, level_start, loc, attn).shape == (2, 5, 2, 3)
    with pytest.raises(RuntimeError, match="outside value's S"):
        op(heads_first[:, :, :-1].contiguous(), sizes, level_start, loc, attn)  # one key short
    with pytest.raises(RuntimeError, match="value's B and H"):
        op(heads_first[:, :1].contiguous(), sizes, level_start, loc, attn)  # one head short
    with pytest.raises(RuntimeError, match="weights"):
        op(heads_first, sizes, level_start, loc, attn[:, :, :, :, :1].contiguous())
