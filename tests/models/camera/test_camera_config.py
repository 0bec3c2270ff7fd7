"""CameraConfig presets and validation."""

from __future__ import annotations

from dataclasses import replace

import pytest

from unim2ae.models.camera.config import CameraConfig


def test_paper_preset_is_the_official_swin_t_setup():
    cfg = CameraConfig.paper()
    assert (cfg.patch_size, cfg.embed_dim, cfg.depths, cfg.num_heads, cfg.window_size) == (
        4, 96, (2, 2, 6, 2), (3, 6, 12, 24), 7)
    assert (cfg.mlp_ratio, cfg.qkv_bias, cfg.norm_eps, cfg.mask_ratio) == (4.0, True, 1e-6, 0.75)
    assert (cfg.decoder_dim, cfg.decoder_depth, cfg.decoder_heads) == (512, 1, 16)
    assert cfg.out_dim == 768 and cfg.stride == 32 and not cfg.shared_mask


def test_tiny_keeps_the_structure():
    cfg = CameraConfig.tiny()
    assert cfg.num_stages == 4 and cfg.stride == 32
    assert replace(CameraConfig.tiny(), window_size=3).window_size == 3


@pytest.mark.parametrize(
    ("overrides", "match"),
    [
        ({"num_heads": (1, 2)}, "same non-zero length"),
        ({"num_heads": (3, 2, 2, 4)}, "not divisible"),
        ({"mask_ratio": 1.0}, "mask_ratio"),
        ({"depths": (1, 0, 1, 1)}, "at least one block"),
        ({"decoder_heads": 3}, "decoder_dim"),
    ],
)
def test_bad_configs_are_rejected(overrides, match):
    with pytest.raises(ValueError, match=match):
        replace(CameraConfig.tiny(), **overrides)
