"""Initialise the masked Swin from a standard Swin state_dict (Microsoft or timm layout).

Canonical layout (ours, = Microsoft ``swin_tiny_patch4_window7_224.pth``): the patch merging of
stage ``i`` is ``layers.{i}.downsample.*`` at the *end* of stage ``i``. timm ≥ 0.9 moved it to the
*start* of the next stage, so its ``layers.{i}.downsample.*`` is our ``layers.{i-1}.downsample.*``
(and its classifier is ``head.fc.*``). Both use the same 2×2 concatenation order, so no weight is
permuted. Buffers (``relative_position_index``, ``attn_mask``) and the classifier (``head.*``) are
ignored; everything else that does not map onto the encoder is reported as unexpected.
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import nn

_DOWNSAMPLE = re.compile(r"^layers\.(\d+)\.downsample\.(.+)$")
_BUFFER_SUFFIXES = ("relative_position_index", "attn_mask")


@dataclass(frozen=True)
class LoadReport:
    """What a load did. ``layout`` is ``"microsoft"`` or ``"timm"``; keys are canonical names."""

    source: str
    layout: str
    loaded: tuple[str, ...]
    missing: tuple[str, ...]
    unexpected: tuple[str, ...]
    ignored: tuple[str, ...]


# ---- pure key mapping ---------------------------------------------------------------------------------
def read_state_dict(path: str | Path) -> dict[str, torch.Tensor]:
    """Read a ``.safetensors`` file, or a torch pickle with ``weights_only=True``; unwrap ``model`` /
    ``state_dict`` containers."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"Swin weights: {path} does not exist")
    if path.suffix == ".safetensors":
        from safetensors.torch import load_file

        return load_file(str(path), device="cpu")
    obj = torch.load(path, map_location="cpu", weights_only=True)
    return unwrap_state_dict(obj, str(path))


def unwrap_state_dict(obj: object, source: str = "<state_dict>") -> dict[str, torch.Tensor]:
    """Take the tensor dict out of ``{"model": ...}`` / ``{"state_dict": ...}`` checkpoint containers."""
    for _ in range(2):
        if isinstance(obj, Mapping):
            for container in ("model", "state_dict"):
                if container in obj and isinstance(obj[container], Mapping):
                    obj = obj[container]
                    break
    if not isinstance(obj, Mapping):
        raise ValueError(f"Swin weights: {source} holds a {type(obj).__name__}, not a state_dict")
    bad = [k for k, v in obj.items() if not isinstance(v, torch.Tensor)]
    if bad:
        raise ValueError(f"Swin weights: {source} has non-tensor entries {bad[:5]} (not a state_dict)")
    return dict(obj)


def detect_layout(keys: list[str], num_stages: int) -> str:
    """``"timm"`` when merging sits at the start of stages 1.. (no ``layers.0.downsample``, or a
    ``layers.{last}.downsample``, or a ``head.fc`` classifier); otherwise ``"microsoft"``."""
    stages = {int(m.group(1)) for k in keys if (m := _DOWNSAMPLE.match(k))}
    if 0 in stages and num_stages - 1 in stages:
        raise ValueError(f"Swin weights: downsample keys in stages {sorted(stages)} fit neither layout")
    if num_stages - 1 in stages or (stages and 0 not in stages) or any(k.startswith("head.fc.") for k in keys):
        return "timm"
    return "microsoft"


def canonical_key(key: str, layout: str) -> str | None:
    """Our name of a checkpoint key, or None for keys that are ignored (buffers, classifier)."""
    if key.startswith("head.") or key.rsplit(".", 1)[-1] in _BUFFER_SUFFIXES:
        return None
    m = _DOWNSAMPLE.match(key)
    if m and layout == "timm":
        return f"layers.{int(m.group(1)) - 1}.downsample.{m.group(2)}"
    return key


def canonical_state_dict(
    state_dict: Mapping[str, torch.Tensor], num_stages: int, prefix: str = ""
) -> tuple[dict[str, torch.Tensor], str, tuple[str, ...]]:
    """Rename a Swin state_dict to the canonical layout.

    Args:
        state_dict: checkpoint tensors; prefix: only keys under it are read (e.g. ``"backbone."``).
    Returns:
        (renamed dict, detected layout, ignored original keys)
    """
    keys = [k[len(prefix):] for k in state_dict if k.startswith(prefix)]
    layout = detect_layout(keys, num_stages)
    out: dict[str, torch.Tensor] = {}
    ignored = [k for k in state_dict if not k.startswith(prefix)]
    for key in keys:
        new = canonical_key(key, layout)
        if new is None:
            ignored.append(prefix + key)
            continue
        if new in out:
            raise ValueError(f"Swin weights: two checkpoint keys map to {new}")
        out[new] = state_dict[prefix + key]
    return out, layout, tuple(ignored)


def to_timm_layout(state_dict: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Canonical (Microsoft) names → timm ≥ 0.9 names (merging moved to the next stage)."""
    out = {}
    for key, value in state_dict.items():
        m = _DOWNSAMPLE.match(key)
        out[f"layers.{int(m.group(1)) + 1}.downsample.{m.group(2)}" if m else key] = value
    return out


# ---- loading ----------------------------------------------------------------------------------------------
def load_swin_weights(
    encoder: nn.Module, source: str | Path | Mapping[str, torch.Tensor], prefix: str = ""
) -> LoadReport:
    """Copy a standard Swin state_dict into ``encoder`` (a ``MaskedSwin``) and report what happened.

    Args:
        encoder: the masked Swin (its ``cfg.num_stages`` decides the layout detection).
        source: a ``.safetensors`` / ``.pth`` path or an in-memory state_dict.
        prefix: read only keys under this prefix (stripped), e.g. ``"backbone."``.
    Raises:
        ValueError naming the source and the key when a tensor's shape does not match.
    """
    name = str(source) if isinstance(source, (str, Path)) else "<state_dict>"
    raw = read_state_dict(source) if isinstance(source, (str, Path)) else unwrap_state_dict(source, name)
    mapped, layout, ignored = canonical_state_dict(raw, encoder.cfg.num_stages, prefix)
    own = encoder.state_dict()
    for key, value in mapped.items():
        if key in own and own[key].shape != value.shape:
            raise ValueError(
                f"Swin weights: {name} key {key} has shape {tuple(value.shape)}, the encoder expects "
                f"{tuple(own[key].shape)} (different window size, width or heads?)"
            )
    usable = {k: v for k, v in mapped.items() if k in own}
    result = encoder.load_state_dict(usable, strict=False)
    return LoadReport(
        source=name,
        layout=layout,
        loaded=tuple(sorted(usable)),
        missing=tuple(sorted(result.missing_keys)),
        unexpected=tuple(sorted(k for k in mapped if k not in own)),
        ignored=ignored,
    )
