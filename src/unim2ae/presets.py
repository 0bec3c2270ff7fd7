"""Named presets of the whole pre-training model.

- ``paper``: the official configuration (reference §13): 200 x 200 x 2 volume of 0.5 x 0.5 x 4 m,
  SST 128-d (8 + 6 blocks), Swin-T, VolumeTransform 100 x 100 x 1 at 256-d (6 layers), MMIM 192-d
  (3 layers, 2 levels), camera decoder 512-d.
- ``tiny``: the same structure with every component present, sized for CPU tests and demos
  (64 x 64 x 2 LiDAR grid over 32 m, tiny Swin, 1 SCA layer, 1 MMIM layer).

The ablations of the paper are overrides: ``modalities=lidar|camera``, ``fusion.mmim=false``,
``fusion.volume_z=1`` (BEV; with ``fusion.camera_grid_scale=[2,2,1]``).
"""

from __future__ import annotations

import dataclasses

from unim2ae.config import PRESETS, check_preset, preset_of
from unim2ae.models.camera.config import CameraConfig
from unim2ae.models.fusion.config import FusionConfig
from unim2ae.models.lidar.config import LidarConfig
from unim2ae.models.unim2ae import UniM2AEConfig

__all__ = ["PRESETS", "bev", "paper", "preset", "tiny"]


def preset(name: str) -> UniM2AEConfig:
    """The model preset ``name`` (:data:`unim2ae.config.PRESETS`): every branch's preset of that name.
    Unknown names raise :class:`~unim2ae.config.UnknownPresetError` listing the known ones."""
    check_preset(name, "model")
    return UniM2AEConfig(
        lidar=preset_of(LidarConfig, name), camera=preset_of(CameraConfig, name), fusion=preset_of(FusionConfig, name)
    )


def paper() -> UniM2AEConfig:
    return preset("paper")


def tiny() -> UniM2AEConfig:
    return preset("tiny")


def bev(cfg: UniM2AEConfig) -> UniM2AEConfig:
    """The paper's BEV ablation: one z layer in the volume (and camera queries 1 layer tall)."""
    sx, sy, _ = cfg.fusion.camera_grid_scale
    fusion = dataclasses.replace(cfg.fusion, volume_z=1, camera_grid_scale=(sx, sy, 1))
    return dataclasses.replace(cfg, fusion=fusion)
