"""Geometry runs in fp32 whatever autocast says (official ``@force_fp32``).

Autocast lowers matmuls to bf16/fp16; a ``lidar2img`` product in bf16 moves pixels by several pixels and
cells into the wrong stride-32 cell. :func:`full_precision` (a context manager and a decorator) turns
autocast off for CPU and CUDA inside the block; callers still cast their inputs with ``.float()``.

Which half precision to autocast to (``amp=auto``): bf16 only where the GPU runs it natively (compute
capability >= 8.0), else fp16 with a GradScaler (:func:`auto_amp_dtype`, :func:`native_bf16`).
"""

from __future__ import annotations

import contextlib
import functools

import torch


@contextlib.contextmanager
def full_precision():
    """Autocast off (CPU and, when present, CUDA) inside the block."""
    with contextlib.ExitStack() as stack:
        stack.enter_context(torch.autocast(device_type="cpu", enabled=False))
        if torch.cuda.is_available():
            stack.enter_context(torch.autocast(device_type="cuda", enabled=False))
        yield


def fp32(fn):
    """Decorator: run ``fn`` under :func:`full_precision`."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        with full_precision():
            return fn(*args, **kwargs)

    return wrapper


# ---- which half precision a device runs natively --------------------------------------------------------
def bf16_is_native(capability: tuple[int, int] | None) -> bool:
    """bf16 tensor cores exist from CUDA compute capability 8.0 (Ampere); ``None`` = not a CUDA device.

    ``torch.cuda.is_bf16_supported()`` is True on pre-Ampere GPUs too (V100 7.0, T4 7.5) because bf16 is
    *emulated* there, several times slower than fp16: it must not pick the autocast dtype.
    """
    return capability is not None and tuple(capability) >= (8, 0)


def native_bf16(device: torch.device | str) -> bool:
    """Whether ``device`` runs bf16 natively (a CUDA device of compute capability >= 8.0)."""
    device = torch.device(device)
    if device.type != "cuda" or not torch.cuda.is_available():
        return False
    return bf16_is_native(torch.cuda.get_device_capability(device))


def auto_amp_dtype(device_type: str, capability: tuple[int, int] | None = None) -> tuple[torch.dtype | None, bool]:
    """``(autocast dtype, GradScaler needed)`` of ``amp=auto``: fp32 off CUDA, bf16 where native (no
    scaler), else fp16 with a GradScaler. Pure: pass ``torch.cuda.get_device_capability(device)``."""
    if device_type != "cuda":
        return None, False
    return (torch.bfloat16, False) if bf16_is_native(capability) else (torch.float16, True)
