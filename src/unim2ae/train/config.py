"""``TrainConfig``: everything about *how* pre-training runs (not what the model is).

Numbers default to the official pre-training setup (reference §7): AdamW lr 2.5e-4 (the paper's
text says 2.5e-5, docs/fidelity.md T1), betas (0.95, 0.99), weight decay 1e-3 on every parameter,
cosine with a 1000-iteration linear warm-up from 0.1×, min ratio 1e-7, grad-norm clip 35, 200 epochs,
2 samples per GPU (8 GPUs → global batch 16), checkpoints kept 5 deep.
"""

from __future__ import annotations

import dataclasses
import typing
from dataclasses import dataclass
from typing import Literal

from unim2ae.config import ConfigError, preset_of

AmpMode = Literal["auto", "bf16", "fp16", "off"]
LrPolicy = Literal["cosine", "cyclic", "cosine_epoch"]
MomentumPolicy = Literal["constant", "cyclic"]


@dataclass(frozen=True)
class TrainConfig:
    """How a pre-training run is driven.

    Attributes:
        epochs: run length in epochs (used when ``steps`` is 0).
        steps: run length in optimizer steps; 0 means "derive from ``epochs``".
        batch_size: samples per process per micro-batch (global batch = batch × world × accum).
        accum_steps: micro-batches accumulated per optimizer step.
        lr, weight_decay, betas, eps: AdamW.
        exempt_norm_bias_embed: no weight decay for biases, norms, embeddings, tokens (official: off).
        no_decay_keys: no weight decay for every parameter whose full name contains one of these substrings
            (mmcv ``paramwise_cfg.custom_keys`` with ``decay_mult 0``; official segmentation:
            ``absolute_pos_embed``, ``relative_position_bias_table``).
        warmup_steps, warmup_ratio, min_lr_ratio: the warm-up and end of the ``cosine`` and
            ``cosine_epoch`` policies (:func:`unim2ae.train.schedule.lr_at`, ``cosine_epoch_lr_at``;
            official fine-tuning ``cosine_epoch``: 500, 1/3, 1e-3); ``cyclic`` has no warm-up.
        lr_policy: ``cosine`` (per iteration over the whole run; pre-training), ``cyclic`` (mmcv
            one-cycle by iteration) or ``cosine_epoch`` (mmcv CosineAnnealing by epoch), see
            :func:`unim2ae.train.schedule.schedule_at`.
        momentum_policy: ``constant`` (β1 stays ``betas[0]``; pre-training) or ``cyclic`` (mmcv
            CyclicMomentum: β1 → β1·r0 → β1·r1; β2 untouched), independent of ``lr_policy``.
        cyclic_lr_target_ratio: ``cyclic`` lr (peak, end) as multiples of ``lr`` (official (10, 1e-4)).
        cyclic_momentum_target_ratio: cyclic β1 (trough, end) as multiples of ``betas[0]``
            (official (0.85/0.95, 1)).
        cyclic_step_ratio_up: both cyclic policies rise/fall for ``int(ratio · steps)`` steps first (0.4).
        clip_grad_norm: max L2 norm of all gradients; 0 disables clipping (the norm is still logged).
        amp: ``auto`` = bf16 on GPUs that support it, else fp16 with a GradScaler; fp32 on CPU.
        loss_scale_init: initial GradScaler scale for fp16 (official: a static 32).
        max_bad_steps: abort after this many non-finite steps in a row (each one is skipped).
        max_skipped_fraction: a run that ends (or stops at ``stop_at``) having skipped more than this
            fraction of its steps as non-finite, or with no finite step at all, fails with
            ``NonFiniteLossError`` (exit code 5) instead of succeeding; 1.0 keeps only the second rule.
        ckpt_interval: optimizer steps between checkpoints (one is always written at the end).
        keep_last: checkpoints kept on disk (older ones are deleted).
        log_interval: optimizer steps between JSONL/TensorBoard records.
        num_workers, pin_memory, persistent_workers, prefetch_factor: the DataLoader.
        shuffle: shuffle the data each epoch (deterministic permutation from ``seed`` and the epoch).
        seed: seeds the model RNG (per rank), the data order and the per-sample augmentation.
        device: ``auto`` (CUDA when available), ``cpu``, ``cuda``.
        find_unused_parameters: passed to DDP.
        dist_timeout_s: ``init_process_group(timeout=...)``: a collective that waits longer than this
            for another process (dead, hung) fails, and the run exits with a clear message.
        deterministic: ``torch.use_deterministic_algorithms`` (warn-only) — ``auto``: on for CPU runs
            (e.g. advanced-indexing backward sums in a thread-dependent order otherwise), off on GPUs
            where it costs speed; ``on`` (also spelled ``true``) everywhere, with cuDNN's deterministic
            kernels, no cuDNN autotuning and a fixed cuBLAS workspace (docs/training.md, "Exact resume
            on GPUs").
        compile: wrap the model in ``torch.compile`` (off by default); when no compiler works here the
            run warns once and continues eagerly.
        sync_batchnorm: under DDP on GPUs, BatchNorm layers become SyncBatchNorm (the official VFE uses
            naiveSyncBN1d); torch has no CPU SyncBatchNorm, so gloo runs keep per-process statistics.
        progress: show a progress bar (rank 0 only).
    """

    epochs: int = 200
    steps: int = 0
    batch_size: int = 2
    accum_steps: int = 1
    lr: float = 2.5e-4
    weight_decay: float = 1e-3
    betas: tuple[float, float] = (0.95, 0.99)
    eps: float = 1e-8
    exempt_norm_bias_embed: bool = False
    no_decay_keys: tuple[str, ...] = ()
    warmup_steps: int = 1000
    warmup_ratio: float = 0.1
    min_lr_ratio: float = 1e-7
    lr_policy: LrPolicy = "cosine"
    momentum_policy: MomentumPolicy = "constant"
    cyclic_lr_target_ratio: tuple[float, float] = (10.0, 1e-4)
    cyclic_momentum_target_ratio: tuple[float, float] = (0.85 / 0.95, 1.0)
    cyclic_step_ratio_up: float = 0.4
    clip_grad_norm: float = 35.0
    amp: AmpMode = "auto"
    loss_scale_init: float = 32.0
    max_bad_steps: int = 5
    max_skipped_fraction: float = 0.2
    ckpt_interval: int = 1000
    keep_last: int = 5
    log_interval: int = 50
    num_workers: int = 4
    pin_memory: bool = True
    persistent_workers: bool = True
    prefetch_factor: int = 2
    shuffle: bool = True
    seed: int = 0
    device: Literal["auto", "cpu", "cuda"] = "auto"
    find_unused_parameters: bool = False
    dist_timeout_s: float = 1800.0
    sync_batchnorm: bool = True
    deterministic: Literal["auto", "on", "off"] = "auto"
    progress: bool = True
    compile: bool = False

    def __post_init__(self) -> None:
        positive = ("epochs", "batch_size", "accum_steps", "ckpt_interval", "keep_last", "log_interval",
                    "max_bad_steps", "prefetch_factor")
        for name in positive:
            if getattr(self, name) < 1:
                raise ConfigError(f"train.{name} must be >= 1, got {getattr(self, name)}")
        for name in ("steps", "warmup_steps", "num_workers", "clip_grad_norm", "weight_decay"):
            if getattr(self, name) < 0:
                raise ConfigError(f"train.{name} must be >= 0, got {getattr(self, name)}")
        if not 0.0 <= self.max_skipped_fraction <= 1.0:
            raise ConfigError(f"train.max_skipped_fraction must lie in [0, 1], got {self.max_skipped_fraction}")
        if not self.dist_timeout_s > 0:
            raise ConfigError(f"train.dist_timeout_s must be > 0, got {self.dist_timeout_s}")
        if not self.lr > 0:
            raise ConfigError(f"train.lr must be > 0, got {self.lr}")
        if not (0.0 <= self.warmup_ratio <= 1.0 and 0.0 <= self.min_lr_ratio <= 1.0):
            raise ConfigError("train.warmup_ratio and train.min_lr_ratio must lie in [0, 1]")
        self._check_schedule()

    def _check_schedule(self) -> None:
        for name, allowed in (("lr_policy", LrPolicy), ("momentum_policy", MomentumPolicy)):
            if getattr(self, name) not in typing.get_args(allowed):
                raise ConfigError(f"train.{name}: {getattr(self, name)!r} is not one of {typing.get_args(allowed)}")
        if not 0.0 <= self.cyclic_step_ratio_up < 1.0:
            raise ConfigError(f"train.cyclic_step_ratio_up must lie in [0, 1), got {self.cyclic_step_ratio_up}")
        for name in ("cyclic_lr_target_ratio", "cyclic_momentum_target_ratio"):
            ratio = getattr(self, name)
            if len(ratio) != 2 or not all(r > 0 for r in ratio):
                raise ConfigError(f"train.{name} must be two numbers > 0, got {ratio}")
        if not all(0.0 <= self.betas[0] * r < 1.0 for r in self.cyclic_momentum_target_ratio):
            raise ConfigError(f"train.cyclic_momentum_target_ratio {self.cyclic_momentum_target_ratio} takes "
                              f"beta1 = {self.betas[0]} outside [0, 1)")

    @classmethod
    def paper(cls) -> TrainConfig:
        """The official schedule (reference §7)."""
        return cls()

    @classmethod
    def tiny(cls) -> TrainConfig:
        """A few-minute CPU run that visibly learns."""
        return cls(
            epochs=30, batch_size=2, lr=1e-3, warmup_steps=10, ckpt_interval=50, keep_last=2,
            log_interval=1, num_workers=0, pin_memory=False, persistent_workers=False, device="cpu",
        )


def train_preset(name: str) -> TrainConfig:
    """The training preset ``name`` (:data:`unim2ae.config.PRESETS`); unknown names are an error."""
    return preset_of(TrainConfig, name)


def with_length(cfg: TrainConfig, *, epochs: int | None = None, steps: int | None = None) -> TrainConfig:
    """Return ``cfg`` with the run length set by epochs or by steps (not both); each must be >= 1.

    (``TrainConfig.steps == 0`` means "derive from epochs" inside a config; on the command line a zero
    or negative length is an error, never a silent "the preset's length".)
    """
    if epochs is not None and steps is not None:
        raise ConfigError("give --epochs or --steps, not both")
    for flag, value in (("--epochs", epochs), ("--steps", steps)):
        if value is not None and value < 1:
            raise ConfigError(f"{flag} must be >= 1, got {value} (leave it out for the preset's length)")
    if epochs is not None:
        return dataclasses.replace(cfg, epochs=epochs, steps=0)
    if steps is not None:
        return dataclasses.replace(cfg, steps=steps)
    return cfg
