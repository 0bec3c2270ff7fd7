"""The fused CPU kernel of deformable attention (``impl="fused"`` of :func:`unim2ae.ops.deform_attn.deform_attn`).

``csrc/deform_attn_cpu.cpp``: one C++ loop per (batch, head) that computes each sample's corners and weights,
gathers and sums (forward) or takes the corner dot products and accumulates the value gradient (backward), with
nothing materialised between the steps -- the fusion eager PyTorch cannot express (docs/performance.md, "MMIM
deformable attention"). Same conventions and results as the ``grid_sample`` reference; fp32 and fp64 (other
dtypes are computed in fp32).

The kernel is compiled on first use with the C++ toolchain PyTorch's extension loader finds (``g++``/``c++`` and
``ninja``), into PyTorch's extension cache (``$TORCH_EXTENSIONS_DIR``, by default
``~/.cache/torch_extensions``; about 15 s once on this 2-core machine, then loaded in milliseconds).
:func:`available` says whether it built; when it cannot (no compiler, ``UNIM2AE_NO_FUSED=1``), the op falls back
to the eager ``gather`` path with one warning, so a machine without a toolchain runs the same model, slower.
"""

from __future__ import annotations

import functools
import os
import warnings
from pathlib import Path

import torch

SOURCE = Path(__file__).with_name("csrc") / "deform_attn_cpu.cpp"
DISABLE_ENV = "UNIM2AE_NO_FUSED"


@functools.lru_cache(maxsize=1)
def _load() -> str:
    """Build (or find in the cache) and load the kernel; ``""`` when loaded, else why not."""
    if os.environ.get(DISABLE_ENV, "") not in ("", "0"):
        return f"disabled by {DISABLE_ENV}"
    if not SOURCE.is_file():
        return f"kernel source missing: {SOURCE}"
    try:
        from torch.utils import cpp_extension

        # -march=native: built on the machine that runs it; -fopenmp: at::parallel_for over (batch, head) uses the
        # OpenMP runtime torch has already loaded (libgomp.so.1)
        cpp_extension.load(name="unim2ae_deform_attn_cpu", sources=[str(SOURCE)], is_python_module=False,
                           extra_cflags=["-O3", "-march=native", "-fopenmp"], extra_ldflags=["-fopenmp"],
                           verbose=False)
    except Exception as e:  # no compiler, no ninja, a failed build: the eager path still runs
        lines = str(e).strip().splitlines()
        errors = [ln.strip() for ln in lines if "error" in ln.lower()]
        return f"{type(e).__name__}: {(errors or lines or [''])[0]}"
    _register_fakes()
    return ""


def _register_fakes() -> None:
    """Shape functions of the two ops, so that ``torch.compile`` (``--train.compile``) can trace through them."""
    @torch.library.register_fake("unim2ae_deform_attn::forward")
    def _forward(value, spatial_shapes, level_start, loc, attn):
        B, H, _, Dh = value.shape
        return value.new_empty(B, loc.shape[1], H, Dh)

    @torch.library.register_fake("unim2ae_deform_attn::backward")
    def _backward(value, spatial_shapes, level_start, loc, attn, grad_out, need_value, need_loc, need_attn):
        none = value.new_empty(0)
        return (torch.empty_like(value) if need_value else none, torch.empty_like(loc) if need_loc else none,
                torch.empty_like(attn) if need_attn else none)


def available() -> bool:
    """Whether the fused kernel is built and loaded (builds it on the first call)."""
    return _load() == ""


def unavailable_reason() -> str:
    """Why the kernel is not available (``""`` when it is)."""
    return _load()


@functools.lru_cache(maxsize=1)
def _warn_fallback() -> None:
    warnings.warn(f"deform_attn: the fused CPU kernel is not available ({_load()}); using the eager gather path",
                  RuntimeWarning, stacklevel=3)


class _FusedDeformAttn(torch.autograd.Function):
    @staticmethod
    def forward(ctx, value, spatial_shapes, level_start, loc, attn):
        heads_first = value.permute(0, 2, 1, 3).contiguous()  # (B, H, S, Dh): the kernel's layout
        out = torch.ops.unim2ae_deform_attn.forward(heads_first, spatial_shapes, level_start, loc, attn)
        ctx.save_for_backward(heads_first, spatial_shapes, level_start, loc, attn)
        B, Q, H, Dh = out.shape
        return out.view(B, Q, H * Dh)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_out):
        heads_first, spatial_shapes, level_start, loc, attn = ctx.saved_tensors
        need_v, _, _, need_loc, need_attn = ctx.needs_input_grad
        gv, gl, ga = torch.ops.unim2ae_deform_attn.backward(
            heads_first, spatial_shapes, level_start, loc, attn, grad_out.contiguous(), need_v, need_loc, need_attn)
        gv = gv.permute(0, 2, 1, 3) if need_v else None  # back to (B, S, H, Dh)
        return gv, None, None, gl if need_loc else None, ga if need_attn else None


def deform_attn_fused(value: torch.Tensor, shapes, sampling_locations: torch.Tensor,
                      attention_weights: torch.Tensor) -> torch.Tensor:
    """The fused kernel; inputs already checked (static ``shapes``) and of one dtype. ``(B, Q, H * Dh)``.

    Falls back to :func:`unim2ae.ops.deform_attn.deform_attn_gather` (one warning) when the kernel is not
    available or a tensor is not on the CPU."""
    from unim2ae.ops.deform_attn import deform_attn_gather, level_tensors

    if value.device.type != "cpu" or not available():
        if value.device.type == "cpu":
            _warn_fallback()
        return deform_attn_gather(value, shapes, level_tensors(shapes, value.device)[1], sampling_locations,
                                  attention_weights)
    dtype = value.dtype
    work = dtype if dtype in (torch.float32, torch.float64) else torch.float32
    sizes, starts, _ = level_tensors(shapes, torch.device("cpu"))
    out = _FusedDeformAttn.apply(value.to(work).contiguous(), sizes, starts, sampling_locations.to(work).contiguous(),
                                 attention_weights.to(work).contiguous())
    return out.to(dtype)
