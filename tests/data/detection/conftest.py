"""Fixtures of the detection-data tests: a tiny synthetic dataroot (1 scene x 2 keyframes) and its index."""

from __future__ import annotations

from pathlib import Path

import pytest

from unim2ae.data.nuscenes import NuScenesIndex
from unim2ae.data.synthetic import CameraConfig, LidarConfig, SyntheticConfig, write_dataset
from unim2ae.geometry.voxel_grid import VoxelGrid


@pytest.fixture(scope="session")
def det_synth_root(tmp_path_factory) -> Path:
    cfg = SyntheticConfig(
        scenes=1, samples_per_scene=2, seed=0, camera=CameraConfig(image_size=(320, 180)),
        lidar=LidarConfig(azimuth_steps=360),
    )
    root = tmp_path_factory.mktemp("det_synth") / "dataroot"
    write_dataset(root, cfg)
    return root


@pytest.fixture(scope="session")
def det_synth_index(det_synth_root: Path, tmp_path_factory) -> NuScenesIndex:
    return NuScenesIndex.build(det_synth_root, "v1.0-mini", cache_dir=tmp_path_factory.mktemp("det_cache"))


@pytest.fixture(scope="session")
def det_grid() -> VoxelGrid:
    """The detector grid of the paper (reference §1.3), test data only."""
    return VoxelGrid((-54.0, -54.0, -5.0, 54.0, 54.0, 3.0), (0.15, 0.15, 8.0))
