"""Initialise a fine-tuning model from pre-training: an export file or a pre-training checkpoint.

Parameter names are shared with :class:`~unim2ae.models.unim2ae.UniM2AE` (``lidar.vfe.*``, ``lidar.encoder.*``), so
loading is a name match — no key renaming. Every tensor of the model under the transferred prefixes is either
loaded or reported missing; every source tensor the model has no place for is reported unused; a tensor whose
shape differs is an error naming it (the SST/VFE weights do not depend on the grid, so a pre-training on
0.5 m voxels loads into 0.15 m pillars).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import nn

# what pre-training transfers into the LiDAR-only detector (official convert.py: the VFE and the SST encoder)
LIDAR_PREFIXES: tuple[str, ...] = ("lidar.vfe.", "lidar.encoder.")


class InitError(ValueError):
    """The ``--init`` source is not a pre-training export/checkpoint, or does not fit; names the file."""


@dataclass(frozen=True)
class InitReport:
    """What :func:`load_pretrained` did. Key tuples are sorted."""

    source: str
    kind: str  # "export" | "pretraining checkpoint"
    loaded: tuple[str, ...]
    missing: tuple[str, ...]
    unused: tuple[str, ...]

    def summary(self) -> str:
        def head(keys: tuple[str, ...]) -> str:
            return ", ".join(keys[:6]) + (", …" if len(keys) > 6 else "")

        lines = [f"init from {self.kind} {self.source}: {len(self.loaded)} tensors loaded"]
        groups = sorted({".".join(k.split(".")[:2]) for k in self.loaded})
        lines.append(f"  loaded: {', '.join(groups)}")
        lines.append(f"  missing ({len(self.missing)}): {head(self.missing) or '-'}")
        lines.append(f"  unused in the source ({len(self.unused)}): {head(self.unused) or '-'}")
        return "\n".join(lines)


def read_pretrained(path: str | Path) -> tuple[dict[str, torch.Tensor], str]:
    """The tensors of a pre-training export (``.safetensors``) or checkpoint (a run or ``step_*`` directory)."""
    from unim2ae.train import checkpoint as ckpt
    from unim2ae.train.export import ExportError, read_manifest

    path = Path(path)
    if path.is_file():
        try:
            read_manifest(path)
        except (ExportError, OSError, ValueError) as e:
            raise InitError(f"{path}: not a unim2ae export ({e})") from e
        import safetensors.torch

        return safetensors.torch.load_file(str(path), device="cpu"), "export"
    if not path.exists():
        raise InitError(f"{path}: no such export file or checkpoint directory")
    try:
        c = ckpt.load_checkpoint(path, with_state=False)
    except ckpt.CheckpointError as e:
        raise InitError(f"{path}: {e}") from e
    import yaml

    config = yaml.safe_load(c.config_yaml) or {}
    task = config.get("task", "pretrain") if isinstance(config, dict) else "pretrain"
    if task != "pretrain":
        raise InitError(f"{c.path}: a {task} fine-tuning checkpoint, not a pre-training one; --init takes a "
                        "pre-training export or checkpoint (continue a fine-tuning run with --resume)")
    return c.weights, "pretraining checkpoint"


def load_pretrained(model: nn.Module, path: str | Path, prefixes: tuple[str, ...] = LIDAR_PREFIXES) -> InitReport:
    """Copy every source tensor whose name and shape match a tensor of ``model`` under ``prefixes``."""
    source, kind = read_pretrained(path)
    own = model.state_dict()
    wanted = {k for k in own if k.startswith(prefixes)}
    loaded, mismatched = {}, []
    for k, v in source.items():
        if k not in wanted:
            continue
        if tuple(v.shape) != tuple(own[k].shape):
            mismatched.append(f"{k}: source {tuple(v.shape)} vs model {tuple(own[k].shape)}")
        else:
            loaded[k] = v
    if mismatched:
        raise InitError(f"{path}: {len(mismatched)} tensors do not fit the model (e.g. a different width): "
                        + "; ".join(mismatched[:5]))
    if not loaded:
        raise InitError(f"{path}: holds none of the model's {', '.join(p + '*' for p in prefixes)} tensors "
                        f"(its keys start with {sorted({k.split('.')[0] for k in source})})")
    with torch.no_grad():
        for k, v in loaded.items():
            own[k].copy_(v)  # state_dict tensors share storage with the parameters and buffers
    return InitReport(
        source=str(path),
        kind=kind,
        loaded=tuple(sorted(loaded)),
        missing=tuple(sorted(wanted - set(loaded))),
        unused=tuple(sorted(set(source) - set(loaded))),
    )


def report_json(report: InitReport) -> str:
    """The report as JSON (written to ``RUN_DIR/init.json``)."""
    return json.dumps({"source": report.source, "kind": report.kind, "loaded": list(report.loaded),
                       "missing": list(report.missing), "unused": list(report.unused)}, indent=1)
