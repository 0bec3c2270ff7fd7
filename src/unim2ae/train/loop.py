"""The pre-training loop: model-agnostic, resumable, DDP-aware.

Any ``nn.Module`` whose ``forward(batch)`` returns an object with ``.loss`` (scalar tensor) and
``.terms`` (name → scalar tensor) trains here. One optimizer step, top to bottom::

    lr, beta1 = schedule_at(step)                    # pure function of the step
    for each of accum_steps micro-batches:           # DDP syncs gradients only on the last one
        with autocast:  out = model(batch)           # the one autocast context
        scaler.scale(out.loss / accum).backward()
    unscale; grad_norm = clip(35)
    if loss or grad_norm is not finite on any rank:  # NaN/inf guard
        skip the update, log it; abort after max_bad_steps in a row
                                                     # (and fail at the end: no finite step, or more
                                                     #  than max_skipped_fraction of them skipped)
    else:  scaler.step(optimizer); scaler.update()
    log (rank 0);  checkpoint every ckpt_interval steps, at the end, and after a SIGTERM/SIGINT

A skipped step still counts (its data was consumed), so the schedule and the data order stay on the
same grid whether or not a step was skipped, and a resumed run replays exactly.

``--resume`` loads the newest checkpoint that verifies (sizes and sha256 of its files); a damaged
newer one is passed over with a ``resume_fallback`` event and a line on stderr naming it.
"""

from __future__ import annotations

import contextlib
import math
import os
import signal
import threading
import time
import warnings
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import torch
from torch import nn
from torch.nn.parallel import DistributedDataParallel
from torch.utils.data import DataLoader, Dataset

from unim2ae.data.batch import collate
from unim2ae.geometry.precision import native_bf16
from unim2ae.train import checkpoint as ckpt
from unim2ae.train.config import TrainConfig
from unim2ae.train.distributed import (
    DistInfo,
    ResumableSampler,
    SeededSamples,
    all_reduce_mean,
    barrier,
    derive_seed,
    gather_objects,
    get_rng_state,
    init_distributed,
    seed_everything,
    set_rng_state,
    shutdown_distributed,
)
from unim2ae.train.fault_injection import maybe_pause
from unim2ae.train.logging import RunLogger
from unim2ae.train.optim import build_adamw
from unim2ae.train.schedule import schedule_at, set_beta1, set_lr

STATE_FORMAT = 1


class NonFiniteLossError(RuntimeError):
    """Too many consecutive steps had a non-finite loss or gradient norm."""


@dataclass
class TrainState:
    """Position of a run: optimizer steps done, epoch, steps done inside it, bad steps in a row,
    skipped (non-finite) steps in the whole run."""

    step: int = 0
    epoch: int = 0
    step_in_epoch: int = 0
    bad_in_row: int = 0
    skipped: int = 0


@dataclass(frozen=True)
class TrainResult:
    """What :func:`pretrain` returns (rank 0 has the history; other ranks get the same steps)."""

    steps: int
    history: list[dict] = field(default_factory=list)
    checkpoint: Path | None = None
    interrupted: bool = False


@dataclass(frozen=True)
class Amp:
    """Resolved mixed precision: autocast dtype (None = fp32) and whether a GradScaler runs."""

    dtype: torch.dtype | None
    scaler: bool

    @property
    def name(self) -> str:
        return {None: "fp32", torch.bfloat16: "bf16", torch.float16: "fp16"}[self.dtype]


def resolve_amp(mode: str, device: torch.device) -> Amp:
    """``auto``: bf16 on a GPU that supports it natively (compute capability >= 8.0; pre-Ampere GPUs report
    ``is_bf16_supported()`` by slow emulation), fp16 + GradScaler on one that does not, fp32 on CPU.

    Asked for explicitly, both work on the CPU too: ``bf16`` without a scaler, ``fp16`` with
    ``torch.amp.GradScaler("cpu")`` (torch >= 2.3; slow: CPU fp16 kernels are few)."""
    if mode not in ("auto", "bf16", "fp16", "off"):
        raise ValueError(f"train.amp: unknown mode {mode!r}; use auto, bf16, fp16 or off")
    if mode == "off" or (mode == "auto" and device.type != "cuda"):
        return Amp(None, False)
    if mode == "bf16" or (mode == "auto" and native_bf16(device)):
        return Amp(torch.bfloat16, False)
    return Amp(torch.float16, True)


def total_steps_of(cfg: TrainConfig, steps_per_epoch: int) -> int:
    """Optimizer steps of the run: ``cfg.steps`` if set, else ``epochs × steps_per_epoch``."""
    return cfg.steps if cfg.steps > 0 else cfg.epochs * steps_per_epoch


def _terms_of(out) -> dict[str, torch.Tensor]:
    terms = getattr(out, "terms", None) or {}
    return {k: terms[k].detach().float().reshape(()) for k in sorted(terms)}


class _Trainer:
    """Holds the objects of one run; :meth:`run` is the loop."""

    def __init__(self, model: nn.Module, dataset: Dataset, cfg: TrainConfig, run_dir: Path,
                 config_yaml: str, collate_fn: Callable, info: DistInfo) -> None:
        self.cfg, self.run_dir, self.config_yaml, self.info = cfg, run_dir, config_yaml, info
        self.device = info.device
        if info.distributed and cfg.sync_batchnorm and self.device.type == "cuda":
            model = nn.SyncBatchNorm.convert_sync_batchnorm(model)  # same parameter names
        self.model = model.to(self.device)
        self.optimizer = build_adamw(self.model, cfg.lr, cfg.weight_decay, cfg.betas, cfg.eps,
                                     cfg.exempt_norm_bias_embed, cfg.no_decay_keys)
        self.amp = resolve_amp(cfg.amp, self.device)
        self.scaler = torch.amp.GradScaler(self.device.type, init_scale=cfg.loss_scale_init,
                                           enabled=self.amp.scaler)
        self.sampler = ResumableSampler(len(dataset), cfg.batch_size, info.world_size, info.rank,
                                        cfg.accum_steps, cfg.shuffle, cfg.seed)
        self.total_steps = total_steps_of(cfg, self.sampler.steps_per_epoch)
        workers = cfg.num_workers
        self.loader = DataLoader(
            SeededSamples(dataset, cfg.seed), batch_size=cfg.batch_size, sampler=self.sampler,
            num_workers=workers, collate_fn=collate_fn, drop_last=True,
            pin_memory=cfg.pin_memory and self.device.type == "cuda",
            persistent_workers=cfg.persistent_workers and workers > 0,
            prefetch_factor=cfg.prefetch_factor if workers > 0 else None,
            # its own generator: each iter() draws a base seed, which must not advance the model's RNG
            generator=torch.Generator().manual_seed(cfg.seed),
        )
        self.params = [p for p in model.parameters() if p.requires_grad]
        self.state = TrainState()
        self.stop_requested = False  # set by the SIGTERM/SIGINT handler
        self.stop_agreed = False
        self.ddp = None
        if info.distributed:
            self.ddp = DistributedDataParallel(
                model, device_ids=[self.device.index] if self.device.type == "cuda" else None,
                find_unused_parameters=cfg.find_unused_parameters)
        # what the step calls: DDP (or the model), compiled under train.compile when a compiler works
        self.net = self.ddp if self.ddp is not None else self.model
        if cfg.compile:
            self.net = compile_or_eager(self.net)

    # ------------------------------------------------------------------------------ checkpoints
    def save(self) -> Path | None:
        rngs = gather_objects(get_rng_state(self.device), self.info)  # every rank's RNG (own GPU only), by rank
        path = None
        if self.info.is_main:
            state = {
                "format": STATE_FORMAT,
                "step": self.state.step,
                "epoch": self.state.epoch,
                "step_in_epoch": self.state.step_in_epoch,
                "bad_in_row": self.state.bad_in_row,
                "skipped": self.state.skipped,
                "total_steps": self.total_steps,
                "world_size": self.info.world_size,
                "optimizer": self.optimizer.state_dict(),
                "scaler": self.scaler.state_dict(),
                "rng": rngs,
            }
            path = ckpt.save_checkpoint(self.run_dir / "checkpoints", self.state.step,
                                        ckpt.state_dict_for_saving(self.model), state,
                                        self.config_yaml, self.cfg.keep_last)
        barrier(self.info)
        return path

    def restore(self, c: ckpt.Checkpoint) -> None:
        s = c.state
        if s.get("format") != STATE_FORMAT:
            raise ckpt.CheckpointError(f"{c.path}: training state format {s.get('format')!r}")
        if s["world_size"] != self.info.world_size:
            raise ckpt.CheckpointError(
                f"{c.path}: written by {s['world_size']} processes, resumed with {self.info.world_size}; "
                "exact resume needs the same world size")
        ckpt.load_weights(self.model, c.weights, c.path)
        self.optimizer.load_state_dict(s["optimizer"])
        self.scaler.load_state_dict(s["scaler"])
        set_rng_state(s["rng"][self.info.rank], self.device)
        self.state = TrainState(step=s["step"], epoch=s["epoch"], step_in_epoch=s["step_in_epoch"],
                                bad_in_row=s["bad_in_row"], skipped=s.get("skipped", 0))

    # ------------------------------------------------------------------------------------ step
    def step(self, batches: Iterator) -> dict:
        cfg, st = self.cfg, self.state
        lr, beta1 = schedule_at(cfg, st.step, total_steps=self.total_steps,
                                steps_per_epoch=self.sampler.steps_per_epoch)
        set_lr(self.optimizer, lr)
        if beta1 is not None:
            set_beta1(self.optimizer, beta1)
        self.optimizer.zero_grad(set_to_none=True)
        net = self.net
        loss_sum, terms_sum, data_s = torch.zeros((), device=self.device), {}, 0.0
        t0 = time.perf_counter()
        for k in range(cfg.accum_steps):
            td = time.perf_counter()
            batch = next(batches).to(self.device, non_blocking=True)
            data_s += time.perf_counter() - td
            last = k == cfg.accum_steps - 1
            sync = contextlib.nullcontext() if (self.ddp is None or last) else self.ddp.no_sync()
            with sync:
                with torch.autocast(self.device.type, dtype=self.amp.dtype or torch.float32,
                                    enabled=self.amp.dtype is not None):
                    out = net(batch)
                loss = out.loss.float()
                self.scaler.scale(loss / cfg.accum_steps).backward()
            loss_sum = loss_sum + loss.detach()
            for name, v in _terms_of(out).items():
                terms_sum[name] = terms_sum.get(name, 0.0) + v
        maybe_pause("step", st.step + 1)
        self.scaler.unscale_(self.optimizer)
        max_norm = cfg.clip_grad_norm if cfg.clip_grad_norm > 0 else math.inf
        grad_norm = torch.nn.utils.clip_grad_norm_(self.params, max_norm).float()
        names = list(terms_sum)
        stop = torch.tensor(float(self.stop_requested), device=self.device)
        stats = torch.stack([loss_sum / cfg.accum_steps, *[terms_sum[n] / cfg.accum_steps for n in names], stop])
        stats = all_reduce_mean(stats.to(self.device), self.info).tolist()
        self.stop_agreed = stats.pop() > 0  # any rank got SIGTERM/SIGINT → all stop after this step
        loss_value, gn = stats[0], float(grad_norm)
        bad = not (math.isfinite(loss_value) and math.isfinite(gn))
        scale = float(self.scaler.get_scale()) if self.amp.scaler else 1.0
        if bad:
            self.optimizer.zero_grad(set_to_none=True)
            if self.amp.scaler:
                self.scaler.update()  # lowers the scale after an fp16 overflow
            st.bad_in_row += 1
            st.skipped += 1
        else:
            self.scaler.step(self.optimizer)
            self.scaler.update()
            st.bad_in_row = 0
        dt = time.perf_counter() - t0
        samples = cfg.batch_size * cfg.accum_steps * self.info.world_size
        record = {"step": st.step + 1, "epoch": st.epoch, "lr": lr, "loss": loss_value, "grad_norm": gn,
                  **{f"terms/{n}": v for n, v in zip(names, stats[1:])},
                  "samples_per_s": samples / dt if dt > 0 else float("nan"), "step_s": dt,
                  "data_s": data_s, "skipped": bad}
        if self.amp.scaler:
            record["loss_scale"] = scale
        if beta1 is not None:
            record["beta1"] = beta1
        return record

    def check_skipped(self, logger: RunLogger) -> None:
        """Fail a run that ends with no finite step, or with more than ``max_skipped_fraction`` skipped."""
        st, frac = self.state, self.cfg.max_skipped_fraction
        if st.step == 0:
            return
        if st.skipped >= st.step or st.skipped > frac * st.step:
            why = ("no step had a finite loss and gradient norm" if st.skipped >= st.step else
                   f"{st.skipped} of {st.step} steps were skipped as non-finite, more than "
                   f"train.max_skipped_fraction={frac}")
            logger.event("abort", step=st.step, reason=why)
            raise NonFiniteLossError(
                f"step {st.step}: {why}; the data or the settings do not train (check-data, a lower "
                f"train.lr, train.amp); checkpoints are under {self.run_dir / 'checkpoints'}")

    # ------------------------------------------------------------------------------------- run
    def run(self, stop_at: int | None, logger: RunLogger) -> TrainResult:
        cfg, st = self.cfg, self.state
        end = self.total_steps if stop_at is None else min(stop_at, self.total_steps)
        history: list[dict] = []
        last_ckpt = None
        if st.step == 0 and self.info.is_main:
            logger.event("start", total_steps=self.total_steps, steps_per_epoch=self.sampler.steps_per_epoch,
                         world_size=self.info.world_size, amp=self.amp.name, device=str(self.device))
        self.model.train()
        while st.step < end:
            if st.step_in_epoch >= self.sampler.steps_per_epoch:
                st.epoch, st.step_in_epoch = st.epoch + 1, 0
            self.sampler.set_position(st.epoch, st.step_in_epoch)
            batches = iter(self.loader)
            while st.step < end and st.step_in_epoch < self.sampler.steps_per_epoch:
                record = self.step(batches)
                st.step += 1
                st.step_in_epoch += 1
                write = record["skipped"] or st.step % cfg.log_interval == 0 or st.step == end
                logger.log_step(record, write)
                if write:
                    history.append(record)
                if record["skipped"]:
                    logger.event("skipped_step", step=st.step, loss=record["loss"], grad_norm=record["grad_norm"],
                                 in_a_row=st.bad_in_row)
                    if st.bad_in_row >= cfg.max_bad_steps:
                        logger.event("abort", step=st.step, reason=f"{st.bad_in_row} non-finite steps in a row")
                        raise NonFiniteLossError(
                            f"step {st.step}: {st.bad_in_row} consecutive steps with a non-finite loss or "
                            f"gradient norm (loss={record['loss']}, grad_norm={record['grad_norm']}); "
                            f"the last good checkpoint is under {self.run_dir / 'checkpoints'}")
                if st.step % cfg.ckpt_interval == 0 or st.step == end or self.stop_agreed:
                    last_ckpt = self.save()
                    logger.event("checkpoint", step=st.step, path=str(last_ckpt))
                if self.stop_agreed:
                    logger.event("interrupted", step=st.step)
                    return TrainResult(steps=st.step, history=history, checkpoint=last_ckpt, interrupted=True)
            del batches
        self.check_skipped(logger)
        if st.step >= self.total_steps:
            logger.event("done", step=st.step)
        return TrainResult(steps=st.step, history=history, checkpoint=last_ckpt)


@contextlib.contextmanager
def _stop_on_signals(trainer: _Trainer):
    """SIGTERM/SIGINT (e.g. a cluster pre-empting the job) → finish the step, checkpoint, return."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum, frame):
        if trainer.stop_requested:  # a second signal: stop now
            raise KeyboardInterrupt
        trainer.stop_requested = True

    previous = {sig: signal.signal(sig, handler) for sig in (signal.SIGTERM, signal.SIGINT)}
    try:
        yield
    finally:
        for sig, h in previous.items():
            signal.signal(sig, h)


def compile_or_eager(net: nn.Module) -> nn.Module:
    """``torch.compile(net)`` when a compiler works in this environment, else ``net`` with one warning.

    ``torch.compile`` is lazy: a missing C compiler or an unsupported platform shows only at the
    first call, so a two-element function is compiled and run here first. Random ops inside compiled
    graphs draw from the eager generators (inductor ``fallback_random``), so masks and dropout are
    the eager run's and the saved RNG states still replay on resume."""
    try:
        import torch._inductor.config as inductor_config

        inductor_config.fallback_random = True
        probe = torch.compile(lambda x: x * 2.0 + 1.0, dynamic=False)
        if not torch.equal(probe(torch.ones(2)), torch.full((2,), 3.0)):
            raise RuntimeError("the compiled probe computed a wrong result")
    except Exception as e:  # any backend failure: keep training, eagerly
        first = (str(e).strip().splitlines() or [type(e).__name__])[0][:200]
        warnings.warn(f"train.compile=true but torch.compile does not work here ({type(e).__name__}: {first}); "
                      "training without it", RuntimeWarning, stacklevel=2)
        return net
    return torch.compile(net)


def set_deterministic(on: bool, device: torch.device) -> Callable[[], None]:
    """Deterministic kernels for bit-exact replays (warn-only: an op with no deterministic kernel
    warns once and runs anyway); returns a function that restores the previous settings.

    On GPUs also cuDNN's deterministic algorithms, no cuDNN autotuning, and a fixed cuBLAS workspace
    (``CUBLAS_WORKSPACE_CONFIG=:4096:8`` when unset; it binds from the first cuBLAS call on)."""
    saved = (torch.are_deterministic_algorithms_enabled(), torch.is_deterministic_algorithms_warn_only_enabled(),
             torch.backends.cudnn.deterministic, torch.backends.cudnn.benchmark)
    if on:
        torch.use_deterministic_algorithms(True, warn_only=True)
        if device.type == "cuda":
            torch.backends.cudnn.deterministic, torch.backends.cudnn.benchmark = True, False
            os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")

    def restore() -> None:
        torch.use_deterministic_algorithms(saved[0], warn_only=saved[1])
        torch.backends.cudnn.deterministic, torch.backends.cudnn.benchmark = saved[2], saved[3]

    return restore


def pretrain(
    model: nn.Module,
    dataset: Dataset,
    cfg: TrainConfig,
    run_dir: str | Path,
    *,
    config_yaml: str = "",
    collate_fn: Callable = collate,
    resume: bool = False,
    stop_at: int | None = None,
    dist_info: DistInfo | None = None,
    trust_pickle: bool = False,
) -> TrainResult:
    """Train ``model`` on ``dataset`` as ``cfg`` says; checkpoints and metrics go to ``run_dir``.

    Args:
        model: returns ``.loss`` and ``.terms`` from ``forward(batch)``; built fresh (resume loads into it).
        dataset: ``dataset[i]`` → one sample for ``collate_fn``.
        cfg: the training settings.
        run_dir: the run directory (``checkpoints/``, ``metrics.jsonl``, ``tb/``).
        config_yaml: the resolved run config, stored in every checkpoint.
        resume: continue from the newest intact checkpoint in ``run_dir`` (error if there is none).
        stop_at: stop (with a checkpoint) after this many steps — the schedule still spans the whole run.
        dist_info: where this process sits; default: read the torchrun environment.
        trust_pickle: let a training state that needs unpickling load (only for files you trust).

    Raises:
        NonFiniteLossError: ``max_bad_steps`` non-finite steps in a row, or a run that ends with no
            finite step or more than ``max_skipped_fraction`` of its steps skipped.
        CheckpointError: ``resume`` and no checkpoint verifies.
        PeerLostError: under torchrun, another process died or timed out.
    """
    run_dir = Path(run_dir)
    own_dist = dist_info is None
    info = dist_info if dist_info is not None else init_distributed(cfg.device, cfg.dist_timeout_s)
    restore_determinism = set_deterministic(
        cfg.deterministic == "on" or (cfg.deterministic == "auto" and info.device.type == "cpu"), info.device)
    try:
        seed_everything(derive_seed(cfg.seed, info.rank, 0x0DE1))
        trainer = _Trainer(model, dataset, cfg, run_dir, config_yaml, collate_fn, info)
        skipped: list[str] = []
        if resume:
            found, skipped = ckpt.load_latest_intact(run_dir / "checkpoints", trust_pickle=trust_pickle)
            if found is None:
                why = "".join(f"\n  {r}" for r in skipped)
                raise ckpt.CheckpointError(
                    f"{run_dir}: --resume but no checkpoint under {run_dir / 'checkpoints'} "
                    f"({'none verifies' if skipped else 'none there'}){why}")
            trainer.restore(found)
        logger = RunLogger(run_dir, trainer.total_steps, trainer.state.step, enabled=info.is_main,
                           progress=cfg.progress)
        try:
            if resume and info.is_main:
                for reason in skipped:
                    logger.event("resume_fallback", damaged=reason, resuming_from=str(found.path))
                logger.event("resume", step=trainer.state.step, path=str(found.path))
            with _stop_on_signals(trainer):
                return trainer.run(stop_at, logger)
        finally:
            logger.close()
    finally:
        restore_determinism()
        if own_dist:
            shutdown_distributed(info)
