"""amp=auto picks bf16 only on GPUs with native bf16 (compute capability >= 8.0), else fp16 + GradScaler."""

from __future__ import annotations

import torch

from unim2ae.geometry.precision import auto_amp_dtype, bf16_is_native, native_bf16


def test_bf16_only_from_ampere():
    # V100 (7.0) and T4 (7.5) report torch.cuda.is_bf16_supported() by emulation: not native
    assert [bf16_is_native(c) for c in [(6, 1), (7, 0), (7, 5), (8, 0), (8, 6), (9, 0)]] == [False] * 3 + [True] * 3
    assert not bf16_is_native(None)


def test_auto_dtype_per_device():
    assert auto_amp_dtype("cpu") == (None, False)
    assert auto_amp_dtype("cuda", (7, 5)) == (torch.float16, True)
    assert auto_amp_dtype("cuda", (8, 0)) == (torch.bfloat16, False)
    assert not native_bf16("cpu")
