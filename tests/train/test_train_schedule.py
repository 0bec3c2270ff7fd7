"""Cosine schedule with linear warm-up from 0.1× (mmcv semantics, per iteration)."""

from __future__ import annotations

import math

import pytest

from unim2ae.train.schedule import lr_at

KW = dict(base_lr=2.5e-4, total_steps=10_000, warmup_steps=1000, warmup_ratio=0.1, min_lr_ratio=1e-7)


def _cos(step, total=10_000, base=2.5e-4, min_ratio=1e-7):
    lo = base * min_ratio
    return lo + (base - lo) * 0.5 * (1 + math.cos(math.pi * step / total))


@pytest.mark.parametrize(
    "step, expected",
    [
        (0, 0.1 * 2.5e-4),  # warm-up starts at 0.1 × (cosine(0) = base)
        (500, _cos(500) * 0.55),  # half way through warm-up: 0.1 + 0.9 × 0.5
        (1000, _cos(1000)),  # warm-up over: plain cosine
        (5000, 2.5e-4 * (0.5 + 0.5e-7)),  # half way: mean of base and min
        (10_000, 2.5e-4 * 1e-7),  # the end: min ratio
        (20_000, 2.5e-4 * 1e-7),  # past the end: stays at the minimum
    ],
)
def test_values_at_chosen_steps(step, expected):
    assert lr_at(step, **KW) == pytest.approx(expected, rel=1e-12, abs=1e-20)


def test_monotone_up_in_warmup_and_down_after():
    lrs = [lr_at(s, **KW) for s in range(0, 10_001, 50)]
    peak = lrs.index(max(lrs))
    assert 15 <= peak <= 25  # around step 1000
    assert all(a <= b for a, b in zip(lrs[:peak], lrs[1:peak + 1]))
    assert all(a >= b for a, b in zip(lrs[peak:], lrs[peak + 1:]))


def test_no_warmup_starts_at_base():
    assert lr_at(0, base_lr=1.0, total_steps=10, warmup_steps=0) == 1.0


@pytest.mark.parametrize("bad", [dict(step=-1), dict(total_steps=0), dict(warmup_ratio=1.5)])
def test_bad_arguments(bad):
    kw = {**KW, **bad}
    step = kw.pop("step", 0)
    with pytest.raises(ValueError, match="lr_at"):
        lr_at(step, **kw)
