"""Helpers of the table tests: the smallest synthetic world, and copies of it with edited tables."""

from __future__ import annotations

import json
from pathlib import Path

VERSION = "v1.0-mini"


def write_tiny_world(root: Path) -> Path:
    """1 scene x 2 keyframes, 64x36 images, an 8-beam LiDAR at twice the keyframe rate (~1.5 s, 0.7 MB)."""
    from unim2ae.data.synthetic import CameraConfig, LidarConfig, SyntheticConfig, write_dataset

    cfg = SyntheticConfig(scenes=1, samples_per_scene=2, keyframe_hz=2.0, lidar_hz=4.0,
                          camera=CameraConfig(image_size=(64, 36)), lidar=LidarConfig(azimuth_steps=90, beams=8))
    write_dataset(root, cfg)
    return root


def read_world_tables(root: Path) -> dict[str, list[dict]]:
    return {p.stem: json.loads(p.read_text()) for p in sorted((root / VERSION).glob("*.json"))}


def world_with_tables(src: Path, dst: Path, tables: dict[str, object], raw: dict[str, bytes] | None = None) -> Path:
    """A dataroot at ``dst`` whose tables are ``tables`` (JSON-dumped; ``raw`` overrides bytes per table)
    and whose sensor folders are symlinks to ``src``'s."""
    (dst / VERSION).mkdir(parents=True)
    for name, rows in tables.items():
        (dst / VERSION / f"{name}.json").write_text(json.dumps(rows))
    for name, data in (raw or {}).items():
        (dst / VERSION / f"{name}.json").write_bytes(data)
    for sub in ("samples", "sweeps", "maps"):
        if (src / sub).exists():
            (dst / sub).symlink_to(src / sub)
    return dst
