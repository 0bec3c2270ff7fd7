"""Shared timing helper for the benchmark scripts (imported as a sibling module)."""

from __future__ import annotations

import time
from collections.abc import Callable

import torch


def best_time(fn: Callable[[], object], repeats: int, device: str) -> float:
    """Best wall-clock seconds of ``repeats`` calls of ``fn`` (CUDA work is synchronised around each)."""
    best = float("inf")
    for _ in range(max(1, repeats)):
        if device.startswith("cuda"):
            torch.cuda.synchronize()
        t = time.perf_counter()
        fn()
        if device.startswith("cuda"):
            torch.cuda.synchronize()
        best = min(best, time.perf_counter() - t)
    return best
