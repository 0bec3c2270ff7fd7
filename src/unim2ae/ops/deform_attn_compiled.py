"""The gather formulation of deformable attention, compiled (``impl="compiled"`` of :func:`deform_attn`).

Same corners, weights and result as the eager ``"gather"`` path (:mod:`unim2ae.ops.deform_attn`), written
as two pure per-chunk functions that ``torch.compile`` (inductor) fuses into a few loops:

- forward: corner indices/weights and the gather-weighted sum ``sum_j w_j * value[idx_j]`` in one
  reduction, no ``(R, C*M, Dh)`` intermediate;
- backward: the value gradient as a fused scatter-add of ``w_j * grad_out[r]`` (no materialised rows, no
  sort), and the corner dot products ``<grad_out[r], value[idx_j]>`` as a fused reduction, from which the
  attention and location gradients follow (separable weights, as in the eager path).

Queries are processed in chunks of a fixed size (the last one padded with zero attention), so each layer
shape compiles once. The first call pays the compile (tens of seconds on a CPU; printed by
``benchmarks/deform_attn.py`` as ``ours_warmup_s``). Without a working compiler (no C++ toolchain for the
CPU backend, or ``torch.compile`` failing), the same pure functions run eagerly, with a warning, once.
``UNIM2AE_COMPILE_BACKEND`` picks the backend (default ``inductor``; the tests use ``eager``, which runs
this file's code through dynamo without code generation, in seconds).
"""

from __future__ import annotations

import os
import warnings

import torch

from unim2ae.ops.deform_attn import (
    Shapes,
    _corner_terms,
    _Corners,
    _single_cell_axes,
    level_tensors,
)

# queries per compiled chunk: large enough that the per-chunk copy of the value gradient (``index_add``
# out of place) is amortised, small enough that what inductor keeps (corner indices, weights) stays ~100 MB
CHUNK_QUERIES = 20000


def _location_grad(corners: _Corners, g: torch.Tensor) -> torch.Tensor:
    """``sum_c g_c * d w_c / d t_a`` per axis ``a`` (``w_c = prod_e axis_w[e][c_e]``).

    g ``(R, C*M)`` -> ``(R, M, d)``."""
    bits_list = corners.corner_bits
    g = g.view(g.shape[0], len(bits_list), -1)
    out = []
    for a in range(len(corners.axis_w)):
        acc = 0
        for k, bits in enumerate(bits_list):
            t = g[:, k] * corners.axis_dw[a][bits[a]]
            for e, c in enumerate(bits):
                if e != a:
                    t = t * corners.axis_w[e][c]
            acc = acc + t
        out.append(acc)
    return torch.stack(out, -1)


def chunk_forward(flat_v, loc, attn, shapes_t, starts_t, base, single: tuple[bool, ...]) -> torch.Tensor:
    """``loc (n, H, Lv, K, d)``, ``attn (n, H, Lv, K)``, base ``(n, H)`` head row offsets -> ``(n*H, Dh)``."""
    n, H, Lv, K, _ = loc.shape
    R, M = n * H, Lv * K
    cs = _corner_terms(loc, shapes_t, starts_t, base, single)
    C = cs.idx.shape[1] // M
    wt = (cs.w.view(R, C, M) * attn.reshape(R, 1, M)).view(R, C * M)
    return (flat_v[cs.idx] * wt[..., None]).sum(1)


def chunk_backward(flat_v, grad_flat, loc, attn, go, shapes_t, starts_t, base, single: tuple[bool, ...]):
    """Returns ``(grad_flat + this chunk's value gradient, grad_attn (R, M), grad_loc (R, M, d))``."""
    n, H, Lv, K, _ = loc.shape
    R, M = n * H, Lv * K
    cs = _corner_terms(loc, shapes_t, starts_t, base, single)
    C = cs.idx.shape[1] // M
    a = attn.reshape(R, 1, M)
    wt = (cs.w.view(R, C, M) * a).view(R, C * M)
    grad_flat = grad_flat.index_add(0, cs.idx.view(-1), (wt[..., None] * go[:, None, :]).view(-1, go.shape[1]))
    gdot = (flat_v[cs.idx] * go[:, None, :]).sum(-1)  # (R, C*M): <grad_out, corner value>
    grad_attn = (gdot * cs.w).view(R, C, M).sum(1)
    grad_loc = _location_grad(cs, gdot) * a.view(R, M, 1)
    return grad_flat, grad_attn, grad_loc


_COMPILED: dict[str, object] = {}
_FAILED: list[str] = []


def _backend() -> str:
    return os.environ.get("UNIM2AE_COMPILE_BACKEND", "inductor")


def _run(name: str, fn, *args):
    """``fn`` compiled (once per backend), or eagerly after a compile failure (warned once)."""
    if not _FAILED:
        key = f"{name}:{_backend()}"
        if key not in _COMPILED:
            _COMPILED[key] = torch.compile(fn, backend=_backend(), dynamic=False)
        try:
            return _COMPILED[key](*args)
        except Exception as err:  # no C++ compiler, an unsupported platform, an inductor bug: run eagerly
            _FAILED.append(f"{type(err).__name__}: {err}")
            warnings.warn(f"deform_attn impl='compiled': torch.compile failed ({_FAILED[0][:200]}); "
                          "running the same code eagerly", RuntimeWarning, stacklevel=3)
    return fn(*args)


def compile_failed() -> bool:
    """Whether the compiled path fell back to eager execution (a compile failed in this process)."""
    return bool(_FAILED)


def _padded(x: torch.Tensor, q0: int, q1: int, size: int) -> torch.Tensor:
    """``x[q0:q1]`` padded with zeros to ``size`` rows (a fixed chunk shape: one compile per layer shape)."""
    part = x[q0:q1]
    if q1 - q0 == size:
        return part
    return torch.cat([part, part.new_zeros(size - (q1 - q0), *part.shape[1:])])


class _CompiledDeformAttn(torch.autograd.Function):
    @staticmethod
    def forward(ctx, value, loc, attn, shapes):
        B, S, H, Dh = value.shape
        _, Q, _, Lv, K, d = loc.shape
        single = _single_cell_axes(shapes)
        shapes_t, starts_t, _ = level_tensors(shapes, value.device)
        flat_v = value.permute(0, 2, 1, 3).reshape(B * H * S, Dh)
        size = min(Q, CHUNK_QUERIES)
        heads = torch.arange(H, device=value.device)
        out = value.new_empty(B, Q, H, Dh)
        for b in range(B):
            base = ((b * H + heads) * S).expand(size, H)
            for q0 in range(0, Q, size):
                q1 = min(Q, q0 + size)
                o = _run("fwd", chunk_forward, flat_v, _padded(loc[b], q0, q1, size), _padded(attn[b], q0, q1, size),
                         shapes_t, starts_t, base, single)
                out[b, q0:q1] = o.view(size, H, Dh)[: q1 - q0]
        ctx.save_for_backward(value, loc, attn)
        ctx.shapes = shapes
        return out.reshape(B, Q, H * Dh)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_out):
        value, loc, attn = ctx.saved_tensors
        B, S, H, Dh = value.shape
        _, Q, _, Lv, K, d = loc.shape
        shapes = ctx.shapes
        single = _single_cell_axes(shapes)
        shapes_t, starts_t, _ = level_tensors(shapes, value.device)
        flat_v = value.permute(0, 2, 1, 3).reshape(B * H * S, Dh)
        grad_out = grad_out.reshape(B, Q, H, Dh)
        grad_flat = torch.zeros_like(flat_v)
        grad_loc, grad_attn = torch.zeros_like(loc), torch.zeros_like(attn)
        size = min(Q, CHUNK_QUERIES)
        heads = torch.arange(H, device=value.device)
        for b in range(B):
            base = ((b * H + heads) * S).expand(size, H)
            for q0 in range(0, Q, size):
                q1, n = min(Q, q0 + size), min(Q, q0 + size) - q0
                go = _padded(grad_out[b], q0, q1, size).reshape(size * H, Dh)
                grad_flat, ga, gl = _run("bwd", chunk_backward, flat_v, grad_flat, _padded(loc[b], q0, q1, size),
                                         _padded(attn[b], q0, q1, size), go, shapes_t, starts_t, base, single)
                grad_attn[b, q0:q1] = ga.view(size, H, Lv, K)[:n]
                grad_loc[b, q0:q1] = gl.view(size, H, Lv, K, d)[:n]
        grad_value = grad_flat.view(B, H, S, Dh).permute(0, 2, 1, 3)
        return grad_value, grad_loc, grad_attn, None


def deform_attn_compiled(value, shapes: Shapes, loc, attn) -> torch.Tensor:
    """``value (B, S, H, Dh)``, static ``shapes``, ``loc (B, Q, H, Lv, K, d)``, ``attn (B, Q, H, Lv, K)``, all
    of one dtype and checked by the caller -> ``(B, Q, H * Dh)``."""
    return _CompiledDeformAttn.apply(value.contiguous(), loc.contiguous(), attn.contiguous(), shapes)
