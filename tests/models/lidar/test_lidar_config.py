"""LidarConfig presets, derived grid, validation and YAML round trip."""

from __future__ import annotations

import dataclasses

import pytest

from unim2ae.config import dump_yaml, from_dict, load_yaml, to_dict
from unim2ae.models.lidar import LidarConfig


def test_presets_and_grid(tmp_path):
    paper, tiny = LidarConfig.paper(), LidarConfig.tiny()
    assert paper.grid.grid_size == (200, 200, 2)
    assert (paper.d_model, paper.num_heads, paper.ffn_dim, paper.encoder_blocks, paper.decoder_blocks) == (
        128,
        8,
        256,
        8,
        6,
    )
    assert (paper.window_shape, paper.window_shift, paper.buckets) == ((16, 16, 1), (8, 8, 0), (30, 60, 100, 200, 256))
    assert tiny.grid.grid_size == (64, 64, 2)
    for cfg in (paper, tiny):
        assert from_dict(LidarConfig, to_dict(cfg)) == cfg
        dump_yaml(cfg, tmp_path / "c.yaml")
        assert load_yaml(LidarConfig, tmp_path / "c.yaml") == cfg


@pytest.mark.parametrize(
    "change",
    [
        {"num_heads": 7},
        {"mask_ratio": 1.0},
        {"vfe_channels": (64, 96)},
        {"window_shift": (16, 8, 0)},
        {"voxel_size": (0.3, 0.5, 4.0)},
    ],
)
def test_invalid_configs_are_rejected(change):
    with pytest.raises(ValueError):
        dataclasses.replace(LidarConfig.paper(), **change)


def test_paper_ground_truth_masking_and_head_settings():
    cfg = LidarConfig.paper()
    assert (cfg.point_features, cfg.vfe_channels, cfg.max_points_per_voxel) == (5, (64, 128), 100)
    assert (cfg.mask_ratio, cfg.mask_mode, cfg.fake_ratio, cfg.num_chamfer_points) == (0.7, "bernoulli", 0.1, 10)
    assert cfg.voxel_size == (0.5, 0.5, 4.0) and cfg.point_cloud_range == (-50.0, -50.0, -5.0, 50.0, 50.0, 3.0)
