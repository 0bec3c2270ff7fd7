"""Distributed plumbing for ``torchrun`` (no launcher of our own), seeds and a resumable sampler.

``torchrun --nproc_per_node=N -m unim2ae pretrain …`` sets ``RANK``, ``WORLD_SIZE``, ``LOCAL_RANK``,
``MASTER_ADDR`` and ``MASTER_PORT``; :func:`init_distributed` reads them and starts the process group
(NCCL on GPU, gloo on CPU). Without them everything runs in one process.

A process that dies (or hangs) makes the others' next collective fail — at once when its sockets
close, at the latest after ``TrainConfig.dist_timeout_s`` (passed to ``init_process_group``) — and
that failure is raised as :class:`PeerLostError` (exit code 7), never a hang.

Reproducibility rests on two rules:

- the data order is a pure function of ``(seed, epoch)`` (:class:`ResumableSampler`), and each
  sample's augmentation is drawn under an RNG seeded by ``(seed, epoch, index)``
  (:class:`SeededSamples`), so neither depends on worker count, prefetching or where a run resumed;
- the model's own randomness (masking, dropout) uses the global torch RNG of each rank, seeded by
  ``(seed, rank)`` and saved in every checkpoint (:func:`get_rng_state` / :func:`set_rng_state`).
"""

from __future__ import annotations

import contextlib
import datetime
import os
import random
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
import torch
import torch.distributed as dist
from torch.utils.data import Dataset, Sampler

from unim2ae.config import ConfigError


class PeerLostError(RuntimeError):
    """A collective failed or timed out: another process of the run died or stopped answering."""


@dataclass(frozen=True)
class DistInfo:
    """Where this process sits. ``initialized`` is True when we started the process group."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    device: torch.device = torch.device("cpu")
    initialized: bool = False

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        return self.world_size > 1


def resolve_device(name: str, local_rank: int = 0) -> torch.device:
    """``auto`` → ``cuda:local_rank`` when CUDA is available, else CPU."""
    if name == "cpu":
        return torch.device("cpu")
    if name in ("cuda", "auto") and torch.cuda.is_available():
        return torch.device("cuda", local_rank)
    if name == "cuda":
        raise RuntimeError("train.device=cuda but torch.cuda.is_available() is False")
    return torch.device("cpu")


def init_distributed(device: str = "auto", timeout_s: float = 1800.0) -> DistInfo:
    """Read the torchrun environment; start the process group when ``WORLD_SIZE > 1``.

    ``timeout_s`` bounds every collective (``init_process_group(timeout=...)``)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    dev = resolve_device(device, local_rank)
    if world <= 1:
        return DistInfo(device=dev)
    if dev.type == "cuda":
        torch.cuda.set_device(dev)
    started = False
    if not dist.is_initialized():
        backend = "nccl" if dev.type == "cuda" else "gloo"
        kwargs = {"device_id": dev} if dev.type == "cuda" else {}
        with _collective("starting the process group"):
            dist.init_process_group(backend=backend, init_method="env://",
                                    timeout=datetime.timedelta(seconds=timeout_s), **kwargs)
        started = True
    return DistInfo(rank=dist.get_rank(), world_size=dist.get_world_size(), local_rank=local_rank,
                    device=dev, initialized=started)


def shutdown_distributed(info: DistInfo) -> None:
    """Destroy the process group if :func:`init_distributed` started it."""
    if info.initialized and dist.is_initialized():
        dist.destroy_process_group()


@contextlib.contextmanager
def _collective(what: str):
    """Turn the backend's error for a lost or silent peer (gloo: connection closed, timeout) into
    :class:`PeerLostError`."""
    try:
        yield
    except (RuntimeError, ConnectionError, TimeoutError) as e:
        rank = os.environ.get("RANK", "?")
        first = str(e).strip().splitlines()[0][:300] if str(e).strip() else type(e).__name__
        raise PeerLostError(
            f"rank {rank}: {what} failed, another process of the run died or stopped answering ({first}); "
            "the run stopped; continue it with --resume RUN_DIR from its last checkpoint") from e


def barrier(info: DistInfo) -> None:
    if info.distributed:
        with _collective("a barrier"):
            dist.barrier()


def all_reduce_mean(x: torch.Tensor, info: DistInfo) -> torch.Tensor:
    """Mean of ``x`` over ranks (NaN/inf on any rank propagate to all)."""
    if info.distributed:
        x = x.clone()
        with _collective("an all-reduce"):
            dist.all_reduce(x, op=dist.ReduceOp.SUM)
        x /= info.world_size
    return x


def gather_objects(obj, info: DistInfo) -> list:
    """Every rank's ``obj`` (a list ordered by rank) on every rank; ``[obj]`` single-process."""
    if not info.distributed:
        return [obj]
    out = [None] * info.world_size
    with _collective("gathering the RNG states"):
        dist.all_gather_object(out, obj)
    return out


# ---------------------------------------------------------------------------------------------- seeds


def derive_seed(*parts: int) -> int:
    """A 63-bit seed from integers, well mixed (numpy SeedSequence); the same parts → the same seed."""
    state = np.random.SeedSequence([int(p) for p in parts]).generate_state(2, dtype=np.uint32)
    return int((int(state[0]) << 31) ^ int(state[1])) & ((1 << 63) - 1)


def seed_everything(seed: int) -> None:
    """Seed torch (all devices), numpy's and Python's global RNGs."""
    torch.manual_seed(seed)
    np.random.seed(seed % (1 << 32))
    random.seed(seed)


def get_rng_state(device: torch.device | None = None) -> dict:
    """This process's global RNG states as tensors and scalars (loadable with ``weights_only=True``).

    ``cuda`` holds the generator state of this process's own GPU ``device`` only (None on a CPU run),
    so a checkpoint resumes on a machine with fewer (or differently numbered) visible GPUs."""
    np_kind, np_keys, np_pos, np_has_gauss, np_gauss = np.random.get_state()
    py_version, py_state, py_gauss = random.getstate()
    state = {
        "torch": torch.get_rng_state(),
        "numpy_keys": torch.from_numpy(np.asarray(np_keys, dtype=np.int64)),
        "numpy_pos": int(np_pos),
        "numpy_has_gauss": int(np_has_gauss),
        "numpy_gauss": float(np_gauss),
        "python_version": int(py_version),
        "python_state": torch.tensor(py_state, dtype=torch.int64),
        "python_gauss": py_gauss,
        "cuda": None,
    }
    assert np_kind == "MT19937"
    if device is not None and device.type == "cuda" and torch.cuda.is_initialized():
        state["cuda"] = torch.cuda.get_rng_state(device)
    return state


def set_rng_state(state: dict, device: torch.device | None = None) -> None:
    """Inverse of :func:`get_rng_state`: the CUDA state goes to this process's own ``device``.

    (Checkpoints written before per-device states hold a list of every visible GPU's state: the
    entry of this device's index is used when there is one.)"""
    torch.set_rng_state(state["torch"])
    np.random.set_state(("MT19937", state["numpy_keys"].numpy().astype(np.uint32), state["numpy_pos"],
                         state["numpy_has_gauss"], state["numpy_gauss"]))
    random.setstate((state["python_version"], tuple(int(v) for v in state["python_state"].tolist()),
                     state["python_gauss"]))
    cuda = state.get("cuda")
    if isinstance(cuda, (list, tuple)):  # the old layout: every visible GPU's state
        index = (device.index or 0) if device is not None and device.type == "cuda" else None
        cuda = cuda[index] if index is not None and index < len(cuda) else None
    if cuda is not None and device is not None and device.type == "cuda":
        torch.cuda.set_rng_state(cuda, device)


# ------------------------------------------------------------------------------------------- sampling


class ResumableSampler(Sampler):
    """Per-rank sample order: a deterministic per-epoch permutation cut into global micro-batches.

    Global micro-batch ``m`` of an epoch is ``perm[m·B·W : (m+1)·B·W]``; rank ``r`` takes the ``r``-th
    block of ``B`` in it, so one process with batch ``B·W`` sees the same samples per step as ``W``
    processes with batch ``B``. An epoch holds ``steps_per_epoch`` whole optimizer steps (the tail that
    does not fill one is dropped). :meth:`set_position` skips the steps already taken on resume.
    Yields ``(epoch, index)`` pairs for :class:`SeededSamples`.

    Args:
        num_samples: dataset length.
        batch_size: samples per rank per micro-batch ``B``.
        world_size, rank: ``W`` and this rank.
        accum_steps: micro-batches per optimizer step.
        shuffle: permute per epoch (else the natural order).
        seed: permutation seed (with the epoch).
    """

    def __init__(self, num_samples: int, batch_size: int, world_size: int = 1, rank: int = 0,
                 accum_steps: int = 1, shuffle: bool = True, seed: int = 0) -> None:
        self.num_samples = num_samples
        self.batch_size = batch_size
        self.world_size = world_size
        self.rank = rank
        self.accum_steps = accum_steps
        self.shuffle = shuffle
        self.seed = seed
        per_step = batch_size * world_size * accum_steps
        self.steps_per_epoch = num_samples // per_step
        if self.steps_per_epoch == 0:
            raise ConfigError(  # a batch too large for the data: the user's choice, exit code 2
                f"dataset has {num_samples} samples, fewer than one optimizer step needs "
                f"(batch {batch_size} × world {world_size} × accum {accum_steps} = {per_step})"
            )
        self.epoch = 0
        self.start_step = 0

    def set_position(self, epoch: int, step_in_epoch: int) -> None:
        """Next iteration yields epoch ``epoch`` starting at optimizer step ``step_in_epoch``."""
        if not 0 <= step_in_epoch <= self.steps_per_epoch:
            raise ValueError(f"step_in_epoch {step_in_epoch} outside [0, {self.steps_per_epoch}]")
        self.epoch = epoch
        self.start_step = step_in_epoch

    def permutation(self, epoch: int) -> torch.Tensor:
        """``(num_samples,)`` int64, the global order of epoch ``epoch``."""
        if not self.shuffle:
            return torch.arange(self.num_samples)
        g = torch.Generator().manual_seed(derive_seed(self.seed, epoch, 0x5A3D))
        return torch.randperm(self.num_samples, generator=g)

    def __iter__(self) -> Iterator[tuple[int, int]]:
        perm = self.permutation(self.epoch)
        b, w = self.batch_size, self.world_size
        for m in range(self.start_step * self.accum_steps, self.steps_per_epoch * self.accum_steps):
            start = (m * w + self.rank) * b
            for i in perm[start:start + b].tolist():
                yield self.epoch, i

    def __len__(self) -> int:
        return (self.steps_per_epoch - self.start_step) * self.accum_steps * self.batch_size


class SeededSamples(Dataset):
    """``wrapped[(epoch, i)] = dataset[i]`` computed under global RNGs seeded by ``(seed, epoch, i)``.

    A dataset with ``set_epoch(epoch)`` gets it called first (it runs in the worker that loads the
    sample, so persistent workers see the right epoch). The caller's RNG states are restored
    afterwards, so with ``num_workers=0`` the model's random stream is untouched. A dataset that draws
    its augmentation from ``torch``/``numpy``/``random`` global RNGs thus becomes a pure function of
    ``(seed, epoch, i)``.
    """

    def __init__(self, dataset: Dataset, seed: int) -> None:
        self.dataset = dataset
        self.seed = seed

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, key: tuple[int, int]):
        epoch, index = key
        # CPU generators only: augmentation runs on the CPU, and CUDA states are costly to swap.
        saved = torch.get_rng_state(), np.random.get_state(), random.getstate()
        seed = derive_seed(self.seed, epoch, index)
        try:
            torch.default_generator.manual_seed(seed)
            np.random.seed(seed % (1 << 32))
            random.seed(seed)
            if hasattr(self.dataset, "set_epoch"):  # datasets with their own (seed, epoch, index) RNG
                self.dataset.set_epoch(epoch)
            return self.dataset[index]
        finally:
            torch.set_rng_state(saved[0])
            np.random.set_state(saved[1])
            random.setstate(saved[2])
