"""The ops on a CUDA device against the CPU (``pytest -m cuda``, run by benchmarks/gpu_check.py).

Skipped where no CUDA device is present (this CPU machine); every assertion compares device results with
the CPU implementation, so they fail on a wrong kernel, a dtype slip or a host/device mix-up.
"""

from __future__ import annotations

import pytest
import torch
from test_deform_attn import _inputs

from unim2ae.geometry.precision import auto_amp_dtype, native_bf16
from unim2ae.ops.deform_attn import deform_attn
from unim2ae.ops.window_attention import plan_windows, window_attention

pytestmark = [pytest.mark.cuda, pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")]
DEV = "cuda"


@pytest.mark.parametrize("impl", ["reference", "gather", "compiled"])
@pytest.mark.parametrize("d", [2, 3, "3z1"])
def test_deform_attn_on_cuda_matches_cpu(impl, d, monkeypatch):
    # the compiled path's code through dynamo only (inductor is timed and checked at full size by
    # benchmarks/deform_attn.py --impl compiled in gpu_check.py)
    monkeypatch.setenv("UNIM2AE_COMPILE_BACKEND", "eager")
    value, shapes, starts, loc, attn = _inputs(d, B=2, Q=7, H=3, Dh=4, K=3)
    results = []
    for device, name in (("cpu", "reference"), (DEV, impl)):
        v, lc, a = (t.to(device).requires_grad_(True) for t in (value, loc, attn))
        out = deform_attn(v, shapes, starts, lc, a, impl=name)
        (out * torch.linspace(-1, 1, out.numel(), device=device).view(out.shape)).sum().backward()
        results.append([t.detach().cpu() for t in (out, v.grad, lc.grad, a.grad)])
    for got, want in zip(results[1], results[0]):
        torch.testing.assert_close(got, want, rtol=1e-4, atol=1e-5)


def test_window_attention_on_cuda_matches_cpu():
    g = torch.Generator().manual_seed(0)
    ids = torch.randint(0, 9, (50,), generator=g)
    q, k, v = (torch.randn(50, 2, 4, generator=g) for _ in range(3))
    want = window_attention(q, k, v, plan_windows(ids, (4, 8)))
    got = window_attention(q.to(DEV), k.to(DEV), v.to(DEV), plan_windows(ids.to(DEV), (4, 8)))
    torch.testing.assert_close(got.cpu(), want, rtol=1e-4, atol=1e-5)


def test_amp_auto_on_this_gpu():
    cap = torch.cuda.get_device_capability(DEV)
    dtype, scaler = auto_amp_dtype("cuda", cap)
    assert (dtype == torch.bfloat16) == native_bf16(DEV) == (cap >= (8, 0))
    assert scaler == (dtype == torch.float16)
