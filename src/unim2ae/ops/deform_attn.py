"""Multi-level deformable attention sampling, for 2-D feature maps and 3-D volumes (one op).

Per query ``q``, head ``h``: ``out[q, h] = sum_{l, k} A[q, h, l, k] * value_l(loc[q, h, l, k])`` where
``value_l(.)`` is bilinear (2-D) or trilinear (3-D) interpolation with zero padding and the
``align_corners=False`` convention of ``F.grid_sample`` (a normalised coordinate ``t in [0, 1]``
lands at pixel position ``t * size - 0.5``; pixel ``i`` covers ``[i, i + 1)``).

Conventions (those of ``grid_sample``, so the reference is a direct call):
- ``spatial_shapes[l]`` is a level's size, slowest axis first: ``(H, W)`` or ``(D, H, W)``; the level's
  values are flattened in that row-major order (``index = (d * H + y) * W + x``).
- ``sampling_locations[..., :]`` are normalised coordinates, fastest axis first: ``(x, y)`` or
  ``(x, y, z)`` with ``x`` along ``W``. An x-major flattened ``[B, C, X, Y, Z]`` volume (z fastest)
  is passed with shape ``(X, Y, Z)`` and coordinates ``(z, y, x)`` (the official MMIM layout).

Axis names: ``B`` batch, ``S`` flattened keys over all levels, ``Q`` queries, ``H`` heads (``Dh`` per
head), ``Lv`` levels, ``K`` points per level, ``d`` spatial dims (2 or 3).

Two implementations, same signature, selected by ``impl`` in :func:`deform_attn`:
- ``"reference"``: one ``grid_sample`` per level (readable; what the official MSDA does).
- ``"gather"``: explicit gather of the ``2**d`` corner rows (``2**(d-1)`` when an axis has size 1, e.g. a
  ``Z = 1`` volume) of a head-major flattened value tensor, weighted by (attention x interpolation
  weight) and reduced by ``embedding_bag`` (a fused gather + weighted sum); a custom autograd Function
  with its own backward (``index_add`` into the value gradient; the attention and location gradients
  from ``1 + d`` more ``embedding_bag`` sums per sample, with the interpolation weights and their
  separable derivatives, dotted with the output gradient), processed in query chunks of at most
  ``chunk_bytes`` working set (:func:`default_chunk_bytes`: 32 MiB on the CPU, 2 GiB on an accelerator).
  Nothing ``[B*H, Dh, Q, K]``-sized is kept, so memory stays flat in ``Q`` (about 1/3 of the official
  layer at the MMIM size).

A third, ``"fused"`` (:mod:`.deform_attn_fused`), is a C++ CPU kernel of the same computation (corners, gather,
weighting and the backward's scatter in one loop per head), compiled on first use; where it cannot build it
falls back to ``"gather"``.

``impl="auto"`` (:func:`auto_impl`): on the CPU ``"fused"`` when it builds; else ``"gather"`` for large calls
(the paper MMIM layer: the memory win, at about the speed of ``grid_sample``) and ``"reference"`` for small ones
(``grid_sample`` is about 3x faster than the gather path at the tiny sizes; docs/performance.md); on any other
device ``"reference"`` (``grid_sample`` is a native CUDA kernel) until ``benchmarks/gpu_check.py`` measures the
other paths there.
"""

from __future__ import annotations

import functools
import itertools
import math
from dataclasses import dataclass
from typing import Literal

import torch
import torch.nn.functional as F

from unim2ae import debug
from unim2ae.geometry.precision import full_precision

Impl = Literal["auto", "reference", "gather", "compiled", "fused"]
# Working-set budget of one query chunk, per device type. CPU: 32 MiB, tuned on this 2-core machine (the
# forward needs only corner indices and weights per query, no Dh factor, so its chunks are ~Dh times
# larger; few large ops also suffer least from the thread wake-up stalls of a loaded CPU; the backward's
# chunks are bounded by the scatter rows). An accelerator is launch-bound, not cache-bound: 2 GiB chunks
# make the MMIM layer (160 k queries) one forward and a few backward chunks instead of ~60 and ~470.
DEFAULT_CHUNK_BYTES = 32 * 2**20
DEVICE_CHUNK_BYTES = {"cpu": DEFAULT_CHUNK_BYTES}
ACCELERATOR_CHUNK_BYTES = 2 * 2**30


def default_chunk_bytes(device: torch.device | str) -> int:
    """The gather path's chunk budget on ``device`` (32 MiB on the CPU, 2 GiB on an accelerator)."""
    return DEVICE_CHUNK_BYTES.get(torch.device(device).type, ACCELERATOR_CHUNK_BYTES)


Shapes = tuple[tuple[int, ...], ...]


def static_shapes(spatial_shapes) -> Shapes:
    """The level sizes as a Python tuple: shapes are static, so nothing reads a device tensor back.

    Accepts a tuple/list of per-level sizes or a CPU tensor ``(Lv, d)``; a tensor on an accelerator is
    refused (reading it would synchronise the device on every call)."""
    if isinstance(spatial_shapes, torch.Tensor):
        if spatial_shapes.device.type != "cpu":
            raise ValueError("deform_attn: pass spatial_shapes as a tuple or a CPU tensor (static shapes), "
                             f"not a {spatial_shapes.device.type} tensor")
        spatial_shapes = spatial_shapes.tolist()
    return tuple(tuple(int(n) for n in shape) for shape in spatial_shapes)


def _check(value, shapes: Shapes, level_start, sampling_locations, attention_weights) -> None:
    if value.dim() != 4:
        raise ValueError(f"deform_attn: value must be (B, S, H, Dh), got {tuple(value.shape)}")
    B, S, H, _ = value.shape
    if not shapes or len({len(s) for s in shapes}) != 1 or len(shapes[0]) not in (2, 3):
        raise ValueError(f"deform_attn: spatial_shapes must be (Lv, 2|3), got {shapes}")
    Lv, d = len(shapes), len(shapes[0])
    if level_start.shape != (Lv,):
        raise ValueError(f"deform_attn: level_start must be ({Lv},), got {tuple(level_start.shape)}")
    sizes = [math.prod(s) for s in shapes]
    if sum(sizes) != S:
        raise ValueError(f"deform_attn: levels hold {sum(sizes)} keys but value has S={S}")
    if level_start.device.type == "cpu" or debug.enabled():
        starts = [sum(sizes[:i]) for i in range(Lv)]
        host = level_start if level_start.device.type == "cpu" else level_start.cpu()  # debug only: a sync
        if not torch.equal(host.long(), torch.tensor(starts, dtype=torch.long)):
            raise ValueError(f"deform_attn: level_start {level_start.tolist()} != cumulative sizes {starts}")
    if sampling_locations.dim() != 6 or sampling_locations.shape[0] != B or sampling_locations.shape[2:4] != (H, Lv):
        raise ValueError(
            f"deform_attn: sampling_locations must be (B={B}, Q, H={H}, Lv={Lv}, K, {d}), "
            f"got {tuple(sampling_locations.shape)}"
        )
    if sampling_locations.shape[-1] != d:
        raise ValueError(f"deform_attn: {d}-D levels need {d} coordinates, got {sampling_locations.shape[-1]}")
    if attention_weights.shape != sampling_locations.shape[:-1]:
        raise ValueError(
            f"deform_attn: attention_weights {tuple(attention_weights.shape)} must match "
            f"sampling_locations[..., 0] {tuple(sampling_locations.shape[:-1])}"
        )


def deform_attn_reference(
    value: torch.Tensor,
    spatial_shapes: torch.Tensor,
    level_start: torch.Tensor,
    sampling_locations: torch.Tensor,
    attention_weights: torch.Tensor,
) -> torch.Tensor:
    """Readable reference: ``grid_sample`` per level, then the attention-weighted sum.

    Args:
        value: ``(B, S, H, Dh)`` keys of all levels, flattened and concatenated.
        spatial_shapes: ``(Lv, d)`` int64, ``(H, W)`` or ``(D, H, W)`` per level.
        level_start: ``(Lv,)`` int64 offset of each level in ``S``.
        sampling_locations: ``(B, Q, H, Lv, K, d)`` normalised ``[0, 1]``, ``(x, y[, z])``.
        attention_weights: ``(B, Q, H, Lv, K)`` (already softmax-normalised by the caller).
    Returns:
        ``(B, Q, H * Dh)``.
    """
    shapes = static_shapes(spatial_shapes)
    _check(value, shapes, level_start, sampling_locations, attention_weights)
    B, S, H, Dh = value.shape
    _, Q, _, Lv, K, d = sampling_locations.shape
    dtype = torch.promote_types(value.dtype, sampling_locations.dtype)
    value, attention_weights = value.to(dtype), attention_weights.to(dtype)
    grids = 2.0 * sampling_locations.to(dtype) - 1.0  # grid_sample wants [-1, 1]
    sampled = []
    start = 0
    for lvl, shape in enumerate(shapes):
        n = math.prod(shape)
        # (B, n, H, Dh) -> (B*H, Dh, *shape)
        v = value[:, start : start + n].permute(0, 2, 3, 1).reshape(B * H, Dh, *shape)
        g = grids[:, :, :, lvl].transpose(1, 2).reshape(B * H, Q, K, d)  # (B*H, Q, K, d)
        if d == 3:
            g = g.unsqueeze(3)  # (B*H, Q, K, 1, 3)
        s = F.grid_sample(v, g, mode="bilinear", padding_mode="zeros", align_corners=False)
        sampled.append(s.reshape(B * H, Dh, Q, K))
        start += n
    stacked = torch.stack(sampled, dim=3)  # (B*H, Dh, Q, Lv, K)
    w = attention_weights.transpose(1, 2).reshape(B * H, 1, Q, Lv, K)
    out = (stacked * w).sum(dim=(3, 4))  # (B*H, Dh, Q)
    return out.view(B, H, Dh, Q).permute(0, 3, 1, 2).reshape(B, Q, H * Dh)


# ---- gather fast path ----------------------------------------------------------------------------


@dataclass
class _Corners:
    """Bilinear/trilinear corners of a chunk of samples, stored corner-major per row.

    ``R = n*H`` rows (query, head); ``M = Lv*K`` samples per row; ``C`` corners (``2**d``, or fewer
    when an axis has size 1 in every level: such an axis has one corner, e.g. ``Z = 1`` volumes gather
    4 corners instead of 8). Inside a row the order of the ``C*M`` terms does not matter to
    ``embedding_bag``, so corners are kept as contiguous ``(R, M)`` planes.
    """

    idx: torch.Tensor  # (R, C*M) int64 rows of the head-major flat value
    w: torch.Tensor  # (R, C*M) interpolation weight (0 where the corner is padding)
    axis_w: list  # d x [w per corner of that axis], each (R, M)
    axis_dw: list  # d x [dw per corner]: derivatives of axis_w w.r.t. the normalised coordinate

    @property
    def corner_bits(self) -> list[tuple[int, ...]]:
        return list(itertools.product(*[range(len(w)) for w in self.axis_w]))

    @property
    def num_corners(self) -> int:
        return len(self.corner_bits)


def _corner_terms(loc: torch.Tensor, shapes: torch.Tensor, starts: torch.Tensor, head_base: torch.Tensor,
                  single: tuple[bool, ...]) -> _Corners:
    """Corner indices and weights: per axis ``i0 = floor(p)``, ``i0 + 1`` (``p = t * size - 0.5``), weights
    ``1 - f``, ``f``; out-of-range corners get weight 0 and a clamped (harmless) index.

    Args:
        loc: ``(n, H, Lv, K, d)`` normalised locations, ``(x, y[, z])``.
        shapes: ``(Lv, d)`` sizes slowest-first; starts ``(Lv,)``; head_base ``(n, H)`` = ``(b*H + h) * S``.
        single: per axis ``(x, y[, z])``, whether it has one cell in every level (static, from the shapes).
    """
    n, H, Lv, K, d = loc.shape
    R, M = n * H, Lv * K
    planes = loc.reshape(R, Lv, K, d).permute(3, 0, 1, 2)  # (d, R, Lv, K)
    sizes = shapes.flip(1).t()  # (d, Lv) int64, (x, y, z) order
    strides = torch.cumprod(torch.cat([torch.ones_like(sizes[:1]), sizes[:-1]], 0), 0)
    offset = head_base.reshape(R, 1, 1) + starts.view(1, Lv, 1)
    axis_w, axis_dw, axis_idx = [], [], []
    for a in range(d):
        size = sizes[a].view(1, Lv, 1)
        size_f = size.to(loc.dtype)
        pos = planes[a] * size_f - 0.5
        i0f = torch.floor(pos)
        frac = pos - i0f
        i0 = i0f.long()
        v0 = ((i0 >= 0) & (i0 < size)).to(loc.dtype)
        v1 = ((i0 >= -1) & (i0 < size - 1)).to(loc.dtype)
        w0, w1 = ((1.0 - frac) * v0).reshape(R, M), (frac * v1).reshape(R, M)
        d0, d1 = (-size_f * v0).reshape(R, M), (size_f * v1).reshape(R, M)
        if single[a]:
            # one cell along this axis: at most one of the two corners is inside, and it is cell 0
            axis_w.append([w0 + w1])
            axis_dw.append([d0 + d1])
            axis_idx.append([torch.zeros_like(i0)])
            continue
        st = strides[a].view(1, Lv, 1)
        axis_w.append([w0, w1])
        axis_dw.append([d0, d1])
        axis_idx.append([(i0.clamp(0, None).minimum(size - 1) * st), ((i0 + 1).clamp(0, None).minimum(size - 1) * st)])
    idx, w = [], []
    for bits in itertools.product(*[range(len(aw)) for aw in axis_w]):
        i = offset.expand(R, Lv, K)
        wc = axis_w[0][bits[0]]
        for a, c in enumerate(bits):
            i = i + axis_idx[a][c]
            if a:
                wc = wc * axis_w[a][c]
        idx.append(i.reshape(R, M))
        w.append(wc)
    return _Corners(torch.cat(idx, 1), torch.cat(w, 1), axis_w, axis_dw)


def _sample_sums(corners: _Corners, flat_v: torch.Tensor, go: torch.Tensor, need_loc: bool) -> torch.Tensor:
    """Per sample, ``<go[r], sum_c u_c value[idx_c]>`` for ``u = w`` (the interpolated sample: gives the
    attention gradient) and, with ``need_loc``, ``u = d w / d t_a`` per axis (the location gradient).

    One ``embedding_bag`` (fused gather + weighted sum; the fast kernel of the forward) over bags of the
    ``C`` corners of each sample and kind, then one small batched dot with ``go``: no per-corner dot
    products (``(R, C*M)`` BLAS calls of ``Dh`` elements) and no ``(R, C*M, Dh)`` intermediate.

    Args: flat_v ``(B*H*S, Dh)``; go ``(R, Dh)``. Returns ``(R, M, 1 + d)`` (``(R, M, 1)`` without loc).
    """
    bits_list = corners.corner_bits
    C = len(bits_list)
    R, M = corners.axis_w[0][0].shape
    kinds = [corners.w.view(R, C, M)]
    if need_loc:
        for a in range(len(corners.axis_w)):
            planes = []
            for bits in bits_list:
                t = corners.axis_dw[a][bits[a]]
                for e, c in enumerate(bits):
                    if e != a:
                        t = t * corners.axis_w[e][c]
                planes.append(t)
            kinds.append(torch.stack(planes, 1))  # (R, C, M)
    k = len(kinds)
    weights = torch.stack(kinds, 1).permute(0, 3, 1, 2).reshape(R * M * k, C)  # bags (r, m, kind) of C corners
    idx = corners.idx.view(R, C, M).permute(0, 2, 1)[:, :, None, :].expand(R, M, k, C).reshape(R * M * k, C)
    sums = F.embedding_bag(idx, flat_v, per_sample_weights=weights, mode="sum")  # (R*M*k, Dh)
    return torch.bmm(sums.view(R, M * k, -1), go[:, :, None]).view(R, M, k)


def _single_cell_axes(shapes: Shapes) -> tuple[bool, ...]:
    """Per axis, fastest first ``(x, y[, z])``: True where every level has one cell along it."""
    d = len(shapes[0])
    return tuple(all(s[d - 1 - a] == 1 for s in shapes) for a in range(d))


def _num_corners(shapes: Shapes) -> int:
    """Corners per sample: 2 per axis, 1 for an axis of size 1 in every level."""
    return 2 ** sum(not one for one in _single_cell_axes(shapes))


def _chunks(B: int, Q: int, per_query_bytes: int, chunk_bytes: int):
    """Yield ``(b, q0, q1)`` query ranges whose working set (``per_query_bytes`` each) fits ``chunk_bytes``."""
    step = max(1, chunk_bytes // max(1, per_query_bytes))
    for b in range(B):
        for q0 in range(0, Q, step):
            yield b, q0, min(Q, q0 + step)


class _GatherDeformAttn(torch.autograd.Function):
    @staticmethod
    def forward(ctx, value, spatial_shapes, level_start, loc, attn, chunk_bytes, shapes):
        B, S, H, Dh = value.shape
        _, Q, _, Lv, K, d = loc.shape
        C, M, single = _num_corners(shapes), Lv * K, _single_cell_axes(shapes)
        flat_v = value.permute(0, 2, 1, 3).reshape(B * H * S, Dh)  # head-major rows
        out = value.new_empty(B, Q, H, Dh)
        heads = torch.arange(H, device=value.device)
        # forward working set per query: corner indices (int64) + weights, H * C * M each (no Dh factor)
        for b, q0, q1 in _chunks(B, Q, H * C * M * (8 + value.element_size()), chunk_bytes):
            n = q1 - q0
            base = ((b * H + heads) * S).expand(n, H)
            cs = _corner_terms(loc[b, q0:q1], spatial_shapes, level_start, base, single)
            wt = (cs.w.view(n * H, C, M) * attn[b, q0:q1].reshape(n * H, 1, M)).view(n * H, C * M)
            # fused gather + weighted sum, no (n*H, C*M, Dh) intermediate
            out[b, q0:q1] = F.embedding_bag(cs.idx, flat_v, per_sample_weights=wt, mode="sum").view(n, H, Dh)
        ctx.save_for_backward(value, spatial_shapes, level_start, loc, attn)
        ctx.chunk_bytes, ctx.shapes = chunk_bytes, shapes
        return out.reshape(B, Q, H * Dh)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_out):
        value, spatial_shapes, level_start, loc, attn = ctx.saved_tensors
        B, S, H, Dh = value.shape
        _, Q, _, Lv, K, d = loc.shape
        C, M, single = _num_corners(ctx.shapes), Lv * K, _single_cell_axes(ctx.shapes)
        need_v, _, _, need_loc, need_attn, _, _ = ctx.needs_input_grad
        flat_v = value.permute(0, 2, 1, 3).reshape(B * H * S, Dh)
        grad_out = grad_out.reshape(B, Q, H, Dh)
        grad_flat = torch.zeros_like(flat_v) if need_v else None
        grad_loc = torch.zeros_like(loc) if need_loc else None
        grad_attn = torch.zeros_like(attn) if need_attn else None
        heads = torch.arange(H, device=value.device)
        # backward: the (n*H*C*M, Dh) rows scattered into the value gradient dominate
        for b, q0, q1 in _chunks(B, Q, H * C * M * Dh * value.element_size(), ctx.chunk_bytes):
            n, R = q1 - q0, (q1 - q0) * H
            base = ((b * H + heads) * S).expand(n, H)
            cs = _corner_terms(loc[b, q0:q1], spatial_shapes, level_start, base, single)
            a = attn[b, q0:q1].reshape(R, 1, M)
            go = grad_out[b, q0:q1].reshape(R, Dh)
            if need_v:
                wt = (cs.w.view(R, C, M) * a).view(R, C * M)
                grad_flat.index_add_(0, cs.idx.view(-1), (wt[..., None] * go[:, None, :]).view(-1, Dh))
            if need_loc or need_attn:
                sums = _sample_sums(cs, flat_v, go, need_loc)  # (R, M, 1 + d)
                if need_attn:
                    grad_attn[b, q0:q1] = sums[..., 0].reshape(n, H, Lv, K)
                if need_loc:
                    grad_loc[b, q0:q1] = (sums[..., 1:] * a.view(R, M, 1)).view(n, H, Lv, K, d)
        grad_value = grad_flat.view(B, H, S, Dh).permute(0, 2, 1, 3) if need_v else None
        return grad_value, None, None, grad_loc, grad_attn, None, None


def deform_attn_gather(
    value: torch.Tensor,
    spatial_shapes: torch.Tensor,
    level_start: torch.Tensor,
    sampling_locations: torch.Tensor,
    attention_weights: torch.Tensor,
    chunk_bytes: int | None = None,
) -> torch.Tensor:
    """Fast path, same signature and result as :func:`deform_attn_reference` (see module doc).

    ``chunk_bytes`` bounds one query chunk's working set; None = :func:`default_chunk_bytes` of the device.
    """
    shapes = static_shapes(spatial_shapes)
    _check(value, shapes, level_start, sampling_locations, attention_weights)
    dtype = torch.promote_types(value.dtype, sampling_locations.dtype)
    return _GatherDeformAttn.apply(
        value.to(dtype).contiguous(),
        *level_tensors(shapes, value.device)[:2],  # made once per (shapes, device): no per-call copy
        sampling_locations.to(dtype).contiguous(),
        attention_weights.to(dtype).contiguous(),
        int(default_chunk_bytes(value.device) if chunk_bytes is None else chunk_bytes),
        shapes,
    )


def _checked_core(core, value, spatial_shapes, level_start, sampling_locations, attention_weights) -> torch.Tensor:
    """Check the inputs, promote them to one dtype and call ``core(value, shapes, locations, weights)``."""
    shapes = static_shapes(spatial_shapes)
    _check(value, shapes, level_start, sampling_locations, attention_weights)
    dtype = torch.promote_types(value.dtype, sampling_locations.dtype)
    return core(value.to(dtype), shapes, sampling_locations.to(dtype), attention_weights.to(dtype))


def _compiled(*args) -> torch.Tensor:
    """``impl="compiled"``: the gather formulation through ``torch.compile`` (:mod:`.deform_attn_compiled`)."""
    from unim2ae.ops.deform_attn_compiled import deform_attn_compiled

    return _checked_core(deform_attn_compiled, *args)


def _fused(*args) -> torch.Tensor:
    """``impl="fused"``: the C++ CPU kernel (:mod:`.deform_attn_fused`; the gather path where it cannot build)."""
    from unim2ae.ops.deform_attn_fused import deform_attn_fused

    return _checked_core(deform_attn_fused, *args)


def deform_attn(
    value: torch.Tensor,
    spatial_shapes: torch.Tensor,
    level_start: torch.Tensor,
    sampling_locations: torch.Tensor,
    attention_weights: torch.Tensor,
    impl: Impl = "auto",
) -> torch.Tensor:
    """Multi-level deformable attention sampling; ``impl`` picks the implementation (the one place).

    ``"auto"`` decides by device and size (:func:`auto_impl`): on the CPU the fused kernel when it builds, else
    ``"gather"`` when the reference would materialise at least :data:`AUTO_GATHER_BYTES` of sampled values and
    the ``grid_sample`` reference below that; the reference on any other device until a GPU benchmark shows
    otherwise.
    The sampling runs in fp32 whatever autocast says (locations and interpolation weights: in bf16 a
    200-cell axis steps a whole cell); the result has the promoted dtype of ``value`` and the locations.
    Shapes as in :func:`deform_attn_reference` (``spatial_shapes`` a tuple or a CPU tensor); returns
    ``(B, Q, H * Dh)``.
    """
    if impl == "auto":
        B, Q, H, Lv, K = sampling_locations.shape[:5]
        impl = auto_impl(value.device, B * Q * H * Lv * K * value.shape[-1] * value.element_size())
    fn = {"reference": deform_attn_reference, "gather": deform_attn_gather, "compiled": _compiled,
          "fused": _fused}.get(impl)
    if fn is None:
        raise ValueError(f"deform_attn: unknown impl {impl!r}; use one of auto, reference, gather, compiled, fused")
    with full_precision():
        return fn(value, spatial_shapes, level_start, sampling_locations, attention_weights)


# the size of the reference's sampled values (B, Q, H, Lv, K, Dh) from which ``auto`` takes the gather path on the
# CPU: the MMIM layer of the paper preset (~1 GB) is above it, the tiny preset's layers (a few MB) far below
AUTO_GATHER_BYTES = 256 * 2**20


def auto_impl(device: torch.device, sampled_bytes: int = AUTO_GATHER_BYTES) -> str:
    """The implementation ``impl="auto"`` picks on ``device`` for a call whose reference would materialise
    ``sampled_bytes`` of sampled values: on the CPU the fused C++ kernel (:mod:`.deform_attn_fused`) whenever it
    builds (the fastest at every size measured: 3.7x ``grid_sample`` at the tiny preset's size, 3.6x the official
    layer at the MMIM size); without it ``"gather"`` from :data:`AUTO_GATHER_BYTES` up (memory) and the
    ``grid_sample`` reference below; on any other device the reference (native there)."""
    if device.type != "cpu":
        return "reference"
    from unim2ae.ops import deform_attn_fused

    if deform_attn_fused.available():
        return "fused"
    return "gather" if sampled_bytes >= AUTO_GATHER_BYTES else "reference"


@functools.lru_cache(maxsize=256)
def level_tensors(shapes: Shapes, device: torch.device) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Device constants of static level shapes, built once per ``(shapes, device)`` (a host -> device copy
    per call would synchronise a GPU): ``(Lv, d)`` int64 sizes slowest axis first, ``(Lv,)`` int64 level
    starts, ``(Lv, d)`` fp32 sizes fastest axis first (the coordinates' order). Treat them as read-only."""
    sizes = [math.prod(s) for s in shapes]
    return (torch.tensor(shapes, dtype=torch.long, device=device),
            torch.tensor([sum(sizes[:i]) for i in range(len(sizes))], dtype=torch.long, device=device),
            torch.tensor([s[::-1] for s in shapes], dtype=torch.float32, device=device))


def level_starts(spatial_shapes) -> torch.Tensor:
    """``(Lv, d)`` sizes (tuple or CPU tensor) -> ``(Lv,)`` int64 CPU offsets of each level in the key axis."""
    sizes = [math.prod(s) for s in static_shapes(spatial_shapes)]
    return torch.tensor([sum(sizes[:i]) for i in range(len(sizes))], dtype=torch.long)
