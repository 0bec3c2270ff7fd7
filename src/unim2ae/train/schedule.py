"""Learning-rate schedule: cosine annealing with a linear warm-up, as a pure function of the step.

The official code uses mmcv's ``CosineAnnealing`` with ``warmup='linear'``, ``warmup_ratio=0.1``,
``warmup_iters=1000`` and ``min_lr_ratio=1e-7``. Its semantics, reproduced here:

- the cosine runs over the *whole* run, from ``base_lr`` at step 0 to ``min_lr_ratio * base_lr`` at the
  last step (warm-up overlaps its beginning, it is not appended);
- during warm-up the cosine value is multiplied by ``warmup_ratio + (1 - warmup_ratio) * step / warmup``,
  so the first step uses ``0.1 ×`` and step ``warmup_steps`` uses the plain cosine value.

mmcv steps the cosine once per epoch; we step it every iteration (docs/fidelity.md, T2), so the
schedule depends only on the optimizer step and resuming needs nothing but the step.

Fine-tuning uses two more mmcv policies (reference official-downstream §8.2), also pure functions:

- ``cyclic`` (:func:`cyclic_lr_at`, CyclicLrUpdaterHook, one cycle, by iteration): a cosine up from
  ``base_lr`` to ``10 × base_lr`` over the first ``int(0.4 T)`` steps, then a cosine down to
  ``1e-4 × base_lr`` at step ``T``; :func:`cyclic_momentum_at` (CyclicMomentumUpdaterHook) moves
  AdamW's β1 the opposite way, ``β1 → β1 · 0.85/0.95 → β1`` (β2 is left alone);
- ``cosine_epoch`` (:func:`cosine_epoch_lr_at`, CosineAnnealing by epoch): the lr is constant
  within an epoch, ``cos``-annealed from ``base_lr`` (epoch 0) towards ``min_lr_ratio × base_lr``
  (reached at epoch ``E``, i.e. never used), with a per-iteration linear warm-up on top.

:func:`schedule_at` picks the policies a :class:`~unim2ae.train.config.TrainConfig` names.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import torch

if TYPE_CHECKING:
    from unim2ae.train.config import TrainConfig

# mmcv CyclicLrUpdaterHook / CyclicMomentumUpdaterHook defaults (official-downstream §8.2)
CYCLIC_LR_TARGET_RATIO = (10.0, 1e-4)
CYCLIC_MOMENTUM_TARGET_RATIO = (0.85 / 0.95, 1.0)
CYCLIC_STEP_RATIO_UP = 0.4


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


def set_beta1(optimizer: torch.optim.Optimizer, beta1: float) -> None:
    """Set every param group's first Adam moment coefficient to ``beta1``; each group keeps its β2.

    (The optimizer has no per-group momentum scale, unlike ``lr_scale``: every group gets ``beta1``.)
    """
    for group in optimizer.param_groups:
        group["betas"] = (beta1, group["betas"][1])


def annealing_cos(start: float, end: float, factor: float) -> float:
    """``end + ½ (start − end)(1 + cos π·factor)``: ``start`` at factor 0, ``end`` at factor 1."""
    return end + 0.5 * (start - end) * (1.0 + math.cos(math.pi * factor))


def _one_cycle(step: int, base: float, total_steps: int, target_ratio: tuple[float, float],
               step_ratio_up: float, where: str) -> float:
    """One mmcv cycle: ``base → base·r0`` over ``int(step_ratio_up·T)`` steps, then ``→ base·r1`` at T."""
    if step < 0:
        raise ValueError(f"{where}: step must be >= 0, got {step}")
    if total_steps <= 0:
        raise ValueError(f"{where}: total_steps must be > 0, got {total_steps}")
    if not 0.0 <= step_ratio_up < 1.0:
        raise ValueError(f"{where}: step_ratio_up must lie in [0, 1), got {step_ratio_up}")
    if len(target_ratio) != 2 or not all(r > 0 for r in target_ratio):
        raise ValueError(f"{where}: target_ratio must be two positive numbers, got {target_ratio}")
    up = int(step_ratio_up * total_steps)  # mmcv: int(0.4 · max_iters)
    peak, end = base * target_ratio[0], base * target_ratio[1]
    if step < up:
        return annealing_cos(base, peak, step / up)
    # mmcv would start a second cycle at step T (iteration modulo T); past the end we hold the end value
    return annealing_cos(peak, end, min(step - up, total_steps - up) / (total_steps - up))


def cyclic_lr_at(
    step: int,
    *,
    base_lr: float,
    total_steps: int,
    target_ratio: tuple[float, float] = CYCLIC_LR_TARGET_RATIO,
    step_ratio_up: float = CYCLIC_STEP_RATIO_UP,
) -> float:
    """Learning rate of optimizer step ``step`` (0-based) under mmcv's ``cyclic`` policy.

    Args:
        step: optimizer step, ``0 <= step``; steps past ``total_steps`` keep the final value.
        base_lr: the lr at step 0.
        total_steps: number of optimizer steps of the run ``T`` (> 0).
        target_ratio: (peak, end) as multiples of ``base_lr``; official (10, 1e-4).
        step_ratio_up: the rising part lasts ``int(step_ratio_up · T)`` steps; official 0.4.
    """
    return _one_cycle(step, base_lr, total_steps, tuple(target_ratio), step_ratio_up, "cyclic_lr_at")


def cyclic_momentum_at(
    step: int,
    *,
    base_beta1: float,
    total_steps: int,
    target_ratio: tuple[float, float] = CYCLIC_MOMENTUM_TARGET_RATIO,
    step_ratio_up: float = CYCLIC_STEP_RATIO_UP,
) -> float:
    """AdamW β1 of optimizer step ``step`` under mmcv's ``cyclic`` momentum policy.

    Same cycle shape as :func:`cyclic_lr_at` (they peak/trough together): official ``target_ratio``
    (0.85/0.95, 1) takes β1 from ``base_beta1`` down to ``base_beta1 · 0.85/0.95`` and back.
    """
    beta1 = _one_cycle(step, base_beta1, total_steps, tuple(target_ratio), step_ratio_up, "cyclic_momentum_at")
    if not 0.0 <= beta1 < 1.0:
        raise ValueError(f"cyclic_momentum_at: beta1 {beta1} outside [0, 1) "
                         f"(base_beta1={base_beta1}, target_ratio={target_ratio})")
    return beta1


def cosine_epoch_lr_at(
    step: int,
    *,
    base_lr: float,
    steps_per_epoch: int,
    epochs: int,
    warmup_steps: int = 500,
    warmup_ratio: float = 1.0 / 3.0,
    min_lr_ratio: float = 1e-3,
) -> float:
    """Learning rate of optimizer step ``step`` under mmcv ``CosineAnnealing`` by epoch + linear warm-up.

    Epoch ``e = step // steps_per_epoch`` uses ``annealing_cos(base_lr, min_lr_ratio·base_lr, e/epochs)``;
    for ``step < warmup_steps`` that is multiplied by ``1 − (1 − step/warmup_steps)(1 − warmup_ratio)``.

    Args:
        step: optimizer step, ``0 <= step``; steps past the last epoch keep the last epoch's value.
        base_lr: peak learning rate.
        steps_per_epoch: optimizer steps per epoch (> 0).
        epochs: epochs of the run ``E`` (> 0).
        warmup_steps: linear warm-up length in steps (0 disables it); official 500.
        warmup_ratio: warm-up starts at ``warmup_ratio ×`` the epoch value; official 1/3.
        min_lr_ratio: the cosine's target at epoch ``E``; official 1e-3.
    """
    if step < 0:
        raise ValueError(f"cosine_epoch_lr_at: step must be >= 0, got {step}")
    if steps_per_epoch <= 0 or epochs <= 0:
        raise ValueError(f"cosine_epoch_lr_at: steps_per_epoch and epochs must be > 0, got "
                         f"{steps_per_epoch}, {epochs}")
    if warmup_steps < 0 or not 0.0 <= warmup_ratio <= 1.0 or not 0.0 <= min_lr_ratio <= 1.0:
        raise ValueError(
            f"cosine_epoch_lr_at: bad warm-up/min settings warmup_steps={warmup_steps} "
            f"warmup_ratio={warmup_ratio} min_lr_ratio={min_lr_ratio}"
        )
    epoch = min(step // steps_per_epoch, epochs - 1)
    lr = annealing_cos(base_lr, base_lr * min_lr_ratio, epoch / epochs)
    if step < warmup_steps:
        lr *= 1.0 - (1.0 - step / warmup_steps) * (1.0 - warmup_ratio)
    return lr


def schedule_at(cfg: TrainConfig, step: int, *, total_steps: int, steps_per_epoch: int) -> tuple[float, float | None]:
    """``(lr, beta1)`` of optimizer step ``step`` for the policies ``cfg`` names.

    ``beta1`` is None under ``momentum_policy="constant"`` (the optimizer keeps ``cfg.betas[0]``).
    Depends only on the step and the run's length, so a resumed run replays the same values.

    Args:
        cfg: ``lr_policy``, ``momentum_policy`` and their numbers.
        step: optimizer step (0-based).
        total_steps: optimizer steps of the run.
        steps_per_epoch: optimizer steps per epoch (``cosine_epoch``: the run has
            ``ceil(total_steps / steps_per_epoch)`` epochs).
    """
    if cfg.lr_policy == "cosine":
        lr = lr_at(step, base_lr=cfg.lr, total_steps=total_steps, warmup_steps=cfg.warmup_steps,
                   warmup_ratio=cfg.warmup_ratio, min_lr_ratio=cfg.min_lr_ratio)
    elif cfg.lr_policy == "cyclic":
        lr = cyclic_lr_at(step, base_lr=cfg.lr, total_steps=total_steps, target_ratio=cfg.cyclic_lr_target_ratio,
                          step_ratio_up=cfg.cyclic_step_ratio_up)
    elif cfg.lr_policy == "cosine_epoch":
        lr = cosine_epoch_lr_at(step, base_lr=cfg.lr, steps_per_epoch=steps_per_epoch,
                                epochs=math.ceil(total_steps / steps_per_epoch), warmup_steps=cfg.warmup_steps,
                                warmup_ratio=cfg.warmup_ratio, min_lr_ratio=cfg.min_lr_ratio)
    else:
        raise ValueError(f"schedule_at: unknown lr_policy {cfg.lr_policy!r}")
    if cfg.momentum_policy == "constant":
        return lr, None
    if cfg.momentum_policy == "cyclic":
        return lr, cyclic_momentum_at(step, base_beta1=cfg.betas[0], total_steps=total_steps,
                                      target_ratio=cfg.cyclic_momentum_target_ratio,
                                      step_ratio_up=cfg.cyclic_step_ratio_up)
    raise ValueError(f"schedule_at: unknown momentum_policy {cfg.momentum_policy!r}")
