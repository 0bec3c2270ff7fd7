"""Checkpoints: weights as safetensors, the run config, the full training state; atomic; last K kept.

Layout (one directory per checkpoint, named by the optimizer steps done)::

    RUN_DIR/checkpoints/step_00000120/
        model.safetensors   weights (the run config is also in its metadata)
        train_state.pt      optimizer, GradScaler, schedule position, per-rank RNG states, data position
        config.yaml         the resolved run config
        meta.json           step, each file's size and sha256, versions — written last inside the directory

The directory is assembled as ``.tmp-step_…`` (every file fsync'ed), then committed with one
``os.replace`` and an fsync of the parent, so a ``step_*`` directory is always complete: a crash or
SIGKILL leaves at most a ``.tmp-*`` directory, which is ignored and cleaned up; a write that fails
part-way (disk full) removes its ``.tmp-*`` and leaves the previous checkpoints as they were.
Loading verifies each file it reads against the size and sha256 in ``meta.json`` (a damaged byte
anywhere is a :class:`CheckpointError` naming the file) and never unpickles arbitrary objects:
safetensors for weights, ``torch.load(weights_only=True)`` for the state, unless the caller passes
``trust_pickle=True`` (the CLI's ``--trust-pickle``). :func:`load_latest_intact` is the resume
path: the newest checkpoint that verifies, with the reasons the newer ones were passed over.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import pickle
import re
import shutil
from dataclasses import dataclass
from pathlib import Path

import safetensors.torch
import torch

from unim2ae.train.fault_injection import maybe_fail, maybe_pause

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
    try:
        with open(tmp, mode) as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)  # IsADirectoryError when `path` is a directory: nothing is left behind
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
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
    try:
        _write_files(tmp, step, weights, state, config_yaml)
    except BaseException:  # disk full, permission, … : the previous checkpoints stay as they were
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    if final.exists():  # re-saving the same step (e.g. a resumed run that ends where it started)
        _remove(final)
    os.replace(tmp, final)
    _fsync_dir(root)
    for old in list_checkpoints(root)[:-keep_last]:
        _remove(old)
    return final


def sha256_of(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _write_files(tmp: Path, step: int, weights: dict[str, torch.Tensor], state: dict, config_yaml: str) -> None:
    meta_data = {"format": FORMAT, "step": str(step), "config": config_yaml}
    safetensors.torch.save_file(weights, str(tmp / WEIGHTS), metadata=meta_data)
    maybe_pause("checkpoint", step)
    maybe_fail("checkpoint", step, tmp / STATE)
    torch.save(state, tmp / STATE)
    (tmp / CONFIG).write_text(config_yaml)
    names = (WEIGHTS, STATE, CONFIG)
    for name in names:
        _fsync_file(tmp / name)
    sizes = {name: (tmp / name).stat().st_size for name in names}
    hashes = {name: sha256_of(tmp / name) for name in names}  # read back: what is on the disk
    meta = {"format": FORMAT, "step": step, "files": sizes, "sha256": hashes, "torch": torch.__version__}
    (tmp / META).write_text(json.dumps(meta, indent=1))
    _fsync_file(tmp / META)
    _fsync_dir(tmp)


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


def _read_meta(path: Path) -> dict:
    try:
        meta = json.loads((path / META).read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise CheckpointError(f"{path / META}: unreadable ({e})") from e
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        got = meta.get("format") if isinstance(meta, dict) else meta
        raise CheckpointError(f"{path / META}: format {got!r}, expected {FORMAT!r}")
    if not isinstance(meta.get("files"), dict) or not isinstance(meta.get("step"), int):
        raise CheckpointError(f"{path / META}: damaged (no file list or step)")
    return meta


def _verified_bytes(path: Path, name: str, meta: dict) -> bytes:
    """The bytes of ``path/name`` after checking them against the size and sha256 in ``meta``."""
    f = path / name
    size = meta["files"].get(name)
    if size is None:
        raise CheckpointError(f"{path / META}: no entry for {name}")
    if not f.is_file() or f.stat().st_size != size:
        raise CheckpointError(f"{f}: missing or truncated (expected {size} bytes)")
    try:
        data = f.read_bytes()
    except OSError as e:
        raise CheckpointError(f"{f}: unreadable ({e.strerror or e})") from e
    want = (meta.get("sha256") or {}).get(name)  # checkpoints written before hashes: sizes only
    if want is not None and hashlib.sha256(data).hexdigest() != want:
        raise CheckpointError(f"{f}: damaged (sha256 differs from {META}); the file was modified or corrupted")
    return data


def _load_state(f: Path, data: bytes, trust_pickle: bool) -> dict:
    try:
        state = torch.load(io.BytesIO(data), map_location="cpu", weights_only=not trust_pickle)
    except pickle.UnpicklingError:  # torch's text advises weights_only=False; we never print that advice
        raise CheckpointError(
            f"{f}: holds Python objects other than tensors and plain containers; refusing to unpickle it "
            "(pass --trust-pickle only for a file you trust)") from None
    except Exception as e:  # a corrupt zip / pickle stream
        raise CheckpointError(f"{f}: not a readable training state ({type(e).__name__})") from None
    if not isinstance(state, dict):
        raise CheckpointError(f"{f}: not a training state (a {type(state).__name__})")
    return state


def load_checkpoint(path: str | Path, with_state: bool = True, trust_pickle: bool = False) -> Checkpoint:
    """Load a checkpoint (see :func:`resolve_checkpoint` for what ``path`` may be); verify its files.

    Every file read is checked against the size and sha256 in ``meta.json``; any damage, a file that
    does not parse, or (without ``trust_pickle``) a training state that needs unpickling is a
    :class:`CheckpointError` naming the file.
    """
    path = resolve_checkpoint(path)
    meta = _read_meta(path)
    raw = _verified_bytes(path, WEIGHTS, meta)
    try:
        weights = safetensors.torch.load(raw)
    except Exception as e:  # safetensors raises its own error types for a damaged header
        raise CheckpointError(f"{path / WEIGHTS}: not a readable safetensors file ({e})") from None
    state = _load_state(path / STATE, _verified_bytes(path, STATE, meta), trust_pickle) if with_state else {}
    try:
        config_yaml = _verified_bytes(path, CONFIG, meta).decode()
    except UnicodeDecodeError as e:
        raise CheckpointError(f"{path / CONFIG}: not text ({e})") from None
    return Checkpoint(path=path, step=int(meta["step"]), weights=weights, state=state, config_yaml=config_yaml)


def load_latest_intact(root: str | Path, trust_pickle: bool = False) -> tuple[Checkpoint | None, list[str]]:
    """The newest checkpoint under ``root`` (a ``checkpoints/`` folder) that loads and verifies.

    Returns ``(checkpoint or None, reasons)``: one line per newer checkpoint passed over (damaged),
    newest first, so the caller can say why it resumes from an older step.
    """
    skipped = []
    for path in reversed(list_checkpoints(root)):
        try:
            return load_checkpoint(path, trust_pickle=trust_pickle), skipped
        except CheckpointError as e:
            skipped.append(str(e))
    return None, skipped


def load_weights(model: torch.nn.Module, weights: dict[str, torch.Tensor], where: str | Path = "") -> None:
    """``load_state_dict(strict=True)`` with an error that names the checkpoint and the keys."""
    missing, unexpected = model.load_state_dict(weights, strict=False)
    if missing or unexpected:
        raise CheckpointError(
            f"{where}: weights do not fit the model: missing {missing[:10]}{'…' if len(missing) > 10 else ''}, "
            f"unexpected {unexpected[:10]}{'…' if len(unexpected) > 10 else ''}"
        )
