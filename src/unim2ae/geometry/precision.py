"""Geometry runs in fp32 whatever autocast says (official ``@force_fp32``).

Autocast lowers matmuls to bf16/fp16; a ``lidar2img`` product in bf16 moves pixels by several pixels and
cells into the wrong stride-32 cell. :func:`full_precision` (a context manager and a decorator) turns
autocast off for CPU and CUDA inside the block; callers still cast their inputs with ``.float()``.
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
