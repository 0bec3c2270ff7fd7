"""Shared device / precision / timing helpers of the benchmark scripts (imported as a sibling module).

Every benchmark takes ``--device`` (any ``torch.device`` string: ``cpu``, ``cuda``, ``cuda:1``) and ``--amp``
(``off``, ``bf16``, ``fp16``): :func:`add_device_args`. Device tests go by ``torch.device(x).type``, so
``cuda:1`` synchronises and reports peak memory like ``cuda``; every timed region is bracketed by
:func:`sync` (``torch.cuda.synchronize(device)``), peak memory is ``torch.cuda.max_memory_allocated(device)``.
"""

from __future__ import annotations

import argparse
import contextlib
import time
from collections.abc import Callable

import torch

AMP_DTYPES = {"off": None, "bf16": torch.bfloat16, "fp16": torch.float16}


def add_device_args(parser: argparse.ArgumentParser, default: str | None = None) -> None:
    """``--device`` (default: ``cuda`` when available, else ``cpu``) and ``--amp off|bf16|fp16``."""
    parser.add_argument("--device", default=default or ("cuda" if torch.cuda.is_available() else "cpu"),
                        help="torch device: cpu, cuda, cuda:1, ...")
    parser.add_argument("--amp", choices=tuple(AMP_DTYPES), default="off",
                        help="autocast dtype around the timed model step (off = fp32)")


def is_cuda(device) -> bool:
    return torch.device(device).type == "cuda"


def sync(device) -> None:
    """Wait for the device's queued work (no-op on the CPU)."""
    if is_cuda(device):
        torch.cuda.synchronize(torch.device(device))


def autocast(device, amp: str):
    """The autocast context of ``--amp`` on ``device`` (a null context for ``off``)."""
    dtype = AMP_DTYPES[amp]
    if dtype is None:
        return contextlib.nullcontext()
    return torch.autocast(device_type=torch.device(device).type, dtype=dtype)


def reset_peak(device) -> int:
    """Reset the CUDA peak statistics; returns the bytes allocated now (0 on the CPU)."""
    if not is_cuda(device):
        return 0
    sync(device)
    torch.cuda.reset_peak_memory_stats(torch.device(device))
    return torch.cuda.memory_allocated(torch.device(device))


def peak_mib(device, base: int = 0) -> float:
    """CUDA peak allocated since :func:`reset_peak`, above ``base`` (MiB); NaN on the CPU."""
    if not is_cuda(device):
        return float("nan")
    sync(device)
    return (torch.cuda.max_memory_allocated(torch.device(device)) - base) / 2**20


def timed(fn: Callable[[], object], device) -> tuple[object, float]:
    """``(fn(), seconds)`` with the device synchronised before and after."""
    sync(device)
    t = time.perf_counter()
    out = fn()
    sync(device)
    return out, time.perf_counter() - t


def best_time(fn: Callable[[], object], repeats: int, device) -> float:
    """Best wall-clock seconds of ``repeats`` calls of ``fn`` (device work is synchronised around each)."""
    return min(timed(fn, device)[1] for _ in range(max(1, repeats)))
