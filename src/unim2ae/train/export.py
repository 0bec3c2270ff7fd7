"""Export the transferable parts of a pre-trained model as one ``.safetensors`` + a JSON manifest.

The file holds the parameters and buffers of the chosen sub-modules under their names in the full
model (``lidar.vfe.…``), so it loads into a freshly built model with no renaming. Its metadata key
``unim2ae_export`` is a JSON manifest: for each part, the module path, its class, its tensor names
and parameter count, plus the run config that made it; the same manifest is written beside the file
as ``FILE.json`` for people. :func:`load_part` loads one part into a freshly built module (strict: no
missing, no unexpected keys); :func:`load_into` loads every part into a full model.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path

import safetensors
import safetensors.torch
import torch
from torch import nn

from unim2ae.train.checkpoint import write_atomic

FORMAT = "unim2ae-export/1"
META_KEY = "unim2ae_export"


class ExportError(RuntimeError):
    """An export file is missing a part or does not fit a module; the message names the file."""


def _submodule(model: nn.Module, path: str) -> nn.Module:
    try:
        return model.get_submodule(path)
    except AttributeError as e:
        raise ExportError(f"model {type(model).__name__} has no sub-module {path!r}") from e


def export_parts(model: nn.Module, parts: Mapping[str, str], path: str | Path, config: dict | None = None,
                 info: dict | None = None) -> dict:
    """Write ``parts`` (name → sub-module path in ``model``) of ``model`` to ``path``; return the manifest.

    Args:
        model: the (pre-trained) model.
        parts: e.g. ``{"lidar_encoder": "lidar.encoder", "mmim": "fusion.mmim"}``; paths must not overlap.
        path: output ``.safetensors`` (written atomically).
        config: the run config (plain dict) recorded in the manifest.
        info: anything else worth recording (e.g. the source checkpoint and step).
    """
    path = Path(path)
    tensors: dict[str, torch.Tensor] = {}
    manifest: dict = {"format": FORMAT, "parts": {}, "info": info or {}, "config": config or {}}
    for name, mod_path in parts.items():
        module = _submodule(model, mod_path)
        sd = module.state_dict()
        if not sd:
            raise ExportError(f"part {name!r} ({mod_path}) has no parameters or buffers")
        keys = []
        for k, v in sd.items():
            full = f"{mod_path}.{k}"
            if full in tensors:
                raise ExportError(f"part {name!r}: {full} is already in another part (overlapping paths)")
            tensors[full] = v.detach().to("cpu", copy=True).contiguous()
            keys.append(k)
        manifest["parts"][name] = {
            "module": mod_path,
            "class": f"{type(module).__module__}.{type(module).__qualname__}",
            "keys": keys,
            "num_params": int(sum(p.numel() for p in module.parameters())),
        }
    text = json.dumps(manifest, indent=1, sort_keys=False)
    data = safetensors.torch.save(tensors, metadata={META_KEY: text, "format": FORMAT})
    path.parent.mkdir(parents=True, exist_ok=True)
    write_atomic(path, data)
    write_atomic(path.with_suffix(".json"), text + "\n")
    return manifest


def read_manifest(path: str | Path) -> dict:
    """The manifest stored inside an export file."""
    path = Path(path)
    if not path.is_file():
        raise ExportError(f"{path}: no such export file")
    try:
        with safetensors.safe_open(str(path), framework="pt") as f:
            meta = f.metadata() or {}
    except (safetensors.SafetensorError, OSError) as e:
        raise ExportError(f"{path}: not a readable safetensors file ({e})") from e
    if meta.get("format") != FORMAT or META_KEY not in meta:
        raise ExportError(f"{path}: not a unim2ae export (format {meta.get('format')!r})")
    return json.loads(meta[META_KEY])


def load_part(module: nn.Module, path: str | Path, part: str) -> None:
    """Load part ``part`` of the export at ``path`` into ``module`` (strict)."""
    path = Path(path)
    manifest = read_manifest(path)
    if part not in manifest["parts"]:
        raise ExportError(f"{path}: no part {part!r}; parts: {sorted(manifest['parts'])}")
    info = manifest["parts"][part]
    prefix = info["module"] + "."
    with safetensors.safe_open(str(path), framework="pt") as f:
        sd = {k: f.get_tensor(prefix + k) for k in info["keys"]}
    missing, unexpected = module.load_state_dict(sd, strict=False)
    if missing or unexpected:
        raise ExportError(f"{path}: part {part!r} does not fit {type(module).__name__}: missing {missing}, "
                          f"unexpected {unexpected}")


def load_into(model: nn.Module, path: str | Path, parts: list[str] | None = None) -> list[str]:
    """Load every part (or ``parts``) of the export into the matching sub-modules of ``model``."""
    manifest = read_manifest(path)
    names = list(manifest["parts"]) if parts is None else parts
    for name in names:
        load_part(_submodule(model, manifest["parts"].get(name, {}).get("module", name)), path, name)
    return names
