"""Checkpoints: weights as safetensors, the run config, the full training state; atomic; last K kept.

Layout (one directory per checkpoint, named by the optimizer steps done)::

    RUN_DIR/checkpoints/step_00000120/
        model.safetensors   weights (the run config is also in its metadata)
        train_state.pt      optimizer, GradScaler, schedule position, per-rank RNG states, data position
        config.yaml         the resolved run config
        meta.json           step, file sizes, versions — written last inside the directory

The directory is assembled as ``.tmp-step_…`` (every file fsync'ed), then committed with one
``os.replace`` and an fsync of the parent, so a ``step_*`` directory is always complete: a crash or
SIGKILL leaves at most a ``.tmp-*`` directory, which is ignored and cleaned up. Loading never
unpickles arbitrary objects: safetensors for weights, ``torch.load(weights_only=True)`` for the state.
"""

from __future__ import annotations

import json
import os
import re
import shutil
from dataclasses import dataclass
from pathlib import Path

import safetensors.torch
import torch

from unim2ae.train.fault_injection import maybe_pause

FORMAT = "unim2ae-checkpoint/1"
_NAME = re.compile(r"^step_(\d{8})$")
WEIGHTS, STATE, CONFIG, META = "model.safetensors", "train_state.pt", "config.yaml", "meta.json"


class CheckpointError(RuntimeError):
    """A checkpoint is missing, incomplete or does not fit; the message names the path."""


@dataclass(frozen=True)
class Checkpoint:
    """A loaded checkpoint: ``weights`` (name → CPU tensor), ``state`` (training state), config text."""

    path: Path
    step: int
    weights: dict[str, torch.Tensor]
    state: dict
    config_yaml: str


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _fsync_file(path: Path) -> None:
    with open(path, "rb+") as f:
        os.fsync(f.fileno())


def write_atomic(path: str | Path, data: bytes | str) -> None:
    """Write ``data`` to ``path`` via a temporary file in the same directory, fsync, ``os.replace``."""
    path = Path(path)
    tmp = path.with_name(f".tmp-{path.name}-{os.getpid()}")
    mode = "wb" if isinstance(data, bytes) else "w"
    with open(tmp, mode) as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    _fsync_dir(path.parent)


def state_dict_for_saving(model: torch.nn.Module) -> dict[str, torch.Tensor]:
    """CPU, contiguous, unshared copies of ``model.state_dict()`` (safetensors refuses shared memory)."""
    return {k: v.detach().to("cpu", copy=True).contiguous() for k, v in model.state_dict().items()}


def checkpoint_name(step: int) -> str:
    return f"step_{step:08d}"


def list_checkpoints(root: str | Path) -> list[Path]:
    """Complete checkpoints under ``root`` (a ``checkpoints/`` folder), oldest first."""
    root = Path(root)
    if not root.is_dir():
        return []
    found = [(int(m.group(1)), p) for p in root.iterdir() if p.is_dir() and (m := _NAME.match(p.name))]
    return [p for _, p in sorted(found)]


def latest_checkpoint(root: str | Path) -> Path | None:
    ckpts = list_checkpoints(root)
    return ckpts[-1] if ckpts else None


def _remove(path: Path) -> None:
    """Delete a checkpoint directory: rename it out of the ``step_*`` namespace first."""
    trash = path.with_name(f".trash-{path.name}-{os.getpid()}")
    os.replace(path, trash)
    shutil.rmtree(trash)


def save_checkpoint(
    root: str | Path,
    step: int,
    weights: dict[str, torch.Tensor],
    state: dict,
    config_yaml: str,
    keep_last: int,
) -> Path:
    """Write checkpoint ``step`` atomically under ``root``; delete all but the newest ``keep_last``.

    Args:
        root: the run's ``checkpoints/`` folder (created if missing).
        step: optimizer steps done.
        weights: name → tensor (see :func:`state_dict_for_saving`).
        state: training state of plain containers, tensors and scalars.
        config_yaml: the resolved run config as YAML text.
        keep_last: number of checkpoints to keep (>= 1).
    """
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    for stale in root.glob(".tmp-*"):
        shutil.rmtree(stale, ignore_errors=True)
    final = root / checkpoint_name(step)
    tmp = root / f".tmp-{final.name}-{os.getpid()}"
    tmp.mkdir()
    meta_data = {"format": FORMAT, "step": str(step), "config": config_yaml}
    safetensors.torch.save_file(weights, str(tmp / WEIGHTS), metadata=meta_data)
    maybe_pause("checkpoint", step)
    torch.save(state, tmp / STATE)
    (tmp / CONFIG).write_text(config_yaml)
    sizes = {name: (tmp / name).stat().st_size for name in (WEIGHTS, STATE, CONFIG)}
    meta = {"format": FORMAT, "step": step, "files": sizes, "torch": torch.__version__}
    (tmp / META).write_text(json.dumps(meta, indent=1))
    for name in (WEIGHTS, STATE, CONFIG, META):
        _fsync_file(tmp / name)
    _fsync_dir(tmp)
    if final.exists():  # re-saving the same step (e.g. a resumed run that ends where it started)
        _remove(final)
    os.replace(tmp, final)
    _fsync_dir(root)
    for old in list_checkpoints(root)[:-keep_last]:
        _remove(old)
    return final


def resolve_checkpoint(path: str | Path) -> Path:
    """Accept a checkpoint directory, a ``checkpoints/`` folder or a run directory (→ the newest)."""
    path = Path(path)
    if (path / META).is_file():
        return path
    for root in (path / "checkpoints", path):
        latest = latest_checkpoint(root)
        if latest is not None:
            return latest
    raise CheckpointError(f"{path}: no checkpoint found (expected a step_* directory with {META})")


def load_checkpoint(path: str | Path, with_state: bool = True) -> Checkpoint:
    """Load a checkpoint (see :func:`resolve_checkpoint` for what ``path`` may be); verify its files."""
    path = resolve_checkpoint(path)
    try:
        meta = json.loads((path / META).read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise CheckpointError(f"{path / META}: unreadable ({e})") from e
    if meta.get("format") != FORMAT:
        raise CheckpointError(f"{path / META}: format {meta.get('format')!r}, expected {FORMAT!r}")
    for name, size in meta["files"].items():
        f = path / name
        if not f.is_file() or f.stat().st_size != size:
            raise CheckpointError(f"{f}: missing or truncated (expected {size} bytes)")
    weights = safetensors.torch.load_file(str(path / WEIGHTS), device="cpu")
    state = torch.load(path / STATE, map_location="cpu", weights_only=True) if with_state else {}
    return Checkpoint(path=path, step=int(meta["step"]), weights=weights, state=state,
                      config_yaml=(path / CONFIG).read_text())


def load_weights(model: torch.nn.Module, weights: dict[str, torch.Tensor], where: str | Path = "") -> None:
    """``load_state_dict(strict=True)`` with an error that names the checkpoint and the keys."""
    missing, unexpected = model.load_state_dict(weights, strict=False)
    if missing or unexpected:
        raise CheckpointError(
            f"{where}: weights do not fit the model: missing {missing[:10]}{'…' if len(missing) > 10 else ''}, "
            f"unexpected {unexpected[:10]}{'…' if len(unexpected) > 10 else ''}"
        )
