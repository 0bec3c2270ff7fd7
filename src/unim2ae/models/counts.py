"""Parameters per component of a composed model (every model of the project names its parts the same way)."""

from __future__ import annotations

from torch import nn


def parameter_counts(model: nn.Module) -> dict[str, int]:
    """Parameters per top-level module, the LiDAR encoder split into ``lidar.vfe`` and ``lidar.encoder``."""
    counts: dict[str, int] = {}
    for name, p in model.named_parameters():
        parts = name.split(".")
        key = ".".join(parts[:2]) if parts[0] == "lidar" else parts[0]
        counts[key] = counts.get(key, 0) + p.numel()
    return counts
