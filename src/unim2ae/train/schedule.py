"""Learning-rate schedule: cosine annealing with a linear warm-up, as a pure function of the step.

The official code uses mmcv's ``CosineAnnealing`` with ``warmup='linear'``, ``warmup_ratio=0.1``,
``warmup_iters=1000`` and ``min_lr_ratio=1e-7``. Its semantics, reproduced here:

- the cosine runs over the *whole* run, from ``base_lr`` at step 0 to ``min_lr_ratio * base_lr`` at the
  last step (warm-up overlaps its beginning, it is not appended);
- during warm-up the cosine value is multiplied by ``warmup_ratio + (1 - warmup_ratio) * step / warmup``,
  so the first step uses ``0.1 ×`` and step ``warmup_steps`` uses the plain cosine value.

mmcv steps the cosine once per epoch; we step it every iteration (docs/fidelity.md, T2), so the
schedule depends only on the optimizer step and resuming needs nothing but the step.
"""

from __future__ import annotations

import math

import torch


def lr_at(
    step: int,
    *,
    base_lr: float,
    total_steps: int,
    warmup_steps: int = 1000,
    warmup_ratio: float = 0.1,
    min_lr_ratio: float = 1e-7,
) -> float:
    """Learning rate of optimizer step ``step`` (0-based).

    Args:
        step: optimizer step, ``0 <= step``; steps past ``total_steps`` keep the minimum.
        base_lr: peak learning rate.
        total_steps: number of optimizer steps of the run (> 0).
        warmup_steps: linear warm-up length (0 disables it).
        warmup_ratio: warm-up starts at ``warmup_ratio × cosine(step)``.
        min_lr_ratio: the cosine ends at ``min_lr_ratio × base_lr``.
    """
    if step < 0:
        raise ValueError(f"lr_at: step must be >= 0, got {step}")
    if total_steps <= 0:
        raise ValueError(f"lr_at: total_steps must be > 0, got {total_steps}")
    if warmup_steps < 0 or not 0.0 <= warmup_ratio <= 1.0 or not 0.0 <= min_lr_ratio <= 1.0:
        raise ValueError(
            f"lr_at: bad warm-up/min settings warmup_steps={warmup_steps} "
            f"warmup_ratio={warmup_ratio} min_lr_ratio={min_lr_ratio}"
        )
    min_lr = base_lr * min_lr_ratio
    progress = min(step, total_steps) / total_steps
    lr = min_lr + (base_lr - min_lr) * 0.5 * (1.0 + math.cos(math.pi * progress))
    if step < warmup_steps:
        lr *= warmup_ratio + (1.0 - warmup_ratio) * step / warmup_steps
    return lr


def set_lr(optimizer: torch.optim.Optimizer, lr: float) -> None:
    """Set every param group's lr to ``lr × group['lr_scale']`` (scale defaults to 1)."""
    for group in optimizer.param_groups:
        group["lr"] = lr * group.get("lr_scale", 1.0)
