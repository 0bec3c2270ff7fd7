"""A tiny synthetic dataroot shared by the synthetic-world tests (1 scene x 2 keyframes, small images)."""

from __future__ import annotations

from pathlib import Path

import pytest

from unim2ae.data.synthetic import CameraConfig, LidarConfig, SyntheticConfig, write_dataset


def tiny_config(seed: int = 0) -> SyntheticConfig:
    return SyntheticConfig(
        scenes=1,
        samples_per_scene=2,
        seed=seed,
        camera=CameraConfig(image_size=(320, 180)),
        lidar=LidarConfig(azimuth_steps=360),
    )


@pytest.fixture(scope="session")
def synth_cfg() -> SyntheticConfig:
    return tiny_config()


@pytest.fixture(scope="session")
def synth_root(synth_cfg: SyntheticConfig, tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("synth") / "dataroot"
    write_dataset(root, synth_cfg)
    return root


@pytest.fixture(scope="session")
def synth_nusc(synth_root: Path):
    from nuscenes.nuscenes import NuScenes

    return NuScenes(version="v1.0-mini", dataroot=str(synth_root), verbose=False)
