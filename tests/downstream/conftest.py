"""Fixtures of the fine-tuning tests: a tiny synthetic dataroot (1 scene x 2 keyframes, 360 azimuth steps)."""

from __future__ import annotations

from pathlib import Path

import pytest

from unim2ae.data.nuscenes import NuScenesIndex
from unim2ae.data.synthetic import CameraConfig, LidarConfig, SyntheticConfig, write_dataset


@pytest.fixture(scope="session")
def ft_synth_root(tmp_path_factory) -> Path:
    cfg = SyntheticConfig(scenes=1, samples_per_scene=2, seed=0, camera=CameraConfig(image_size=(320, 180)),
                          lidar=LidarConfig(azimuth_steps=360))
    root = tmp_path_factory.mktemp("ft_synth") / "dataroot"
    write_dataset(root, cfg)
    return root


@pytest.fixture(scope="session")
def ft_synth_index(ft_synth_root: Path, tmp_path_factory) -> NuScenesIndex:
    return NuScenesIndex.build(ft_synth_root, "v1.0-mini", cache_dir=tmp_path_factory.mktemp("ft_cache"))
