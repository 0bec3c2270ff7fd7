"""Loading standard Swin-T state_dicts (Microsoft layout and timm ≥ 0.9 layout) into the masked Swin."""

from __future__ import annotations

import re

import pytest
import torch
from safetensors.torch import save_file

from unim2ae.models.camera.config import CameraConfig
from unim2ae.models.camera.masking import random_grid_mask
from unim2ae.models.camera.swin import MaskedSwin
from unim2ae.models.camera.weights import detect_layout, load_swin_weights, to_timm_layout

# the key set of Microsoft's swin_tiny_patch4_window7_224.pth, written out by its structure
_BLOCK = ["norm1.weight", "norm1.bias", "attn.relative_position_bias_table", "attn.qkv.weight", "attn.qkv.bias",
          "attn.proj.weight", "attn.proj.bias", "norm2.weight", "norm2.bias", "mlp.fc1.weight", "mlp.fc1.bias",
          "mlp.fc2.weight", "mlp.fc2.bias"]


def _microsoft_swin_t_keys(depths=(2, 2, 6, 2)) -> set[str]:
    keys = {"patch_embed.proj.weight", "patch_embed.proj.bias", "patch_embed.norm.weight",
            "patch_embed.norm.bias", "norm.weight", "norm.bias"}
    for i, d in enumerate(depths):
        keys |= {f"layers.{i}.blocks.{j}.{k}" for j in range(d) for k in _BLOCK}
        if i < len(depths) - 1:
            keys |= {f"layers.{i}.downsample.reduction.weight", f"layers.{i}.downsample.norm.weight",
                     f"layers.{i}.downsample.norm.bias"}
    return keys


def test_parameter_names_are_the_microsoft_swin_t_layout():
    assert set(MaskedSwin(CameraConfig.paper()).state_dict()) == _microsoft_swin_t_keys()


def _checkpoint(model: MaskedSwin, layout: str) -> dict[str, torch.Tensor]:
    sd = {k: v.clone() for k, v in model.state_dict().items()}
    # what real checkpoints carry besides the encoder: buffers and a classifier
    sd["layers.0.blocks.0.attn.relative_position_index"] = torch.zeros(49, 49, dtype=torch.long)
    sd["layers.0.blocks.1.attn_mask"] = torch.zeros(4, 49, 49)
    if layout == "timm":
        sd = to_timm_layout(sd)
        sd["head.fc.weight"], sd["head.fc.bias"] = torch.zeros(10, model.cfg.out_dim), torch.zeros(10)
    else:
        sd["head.weight"], sd["head.bias"] = torch.zeros(10, model.cfg.out_dim), torch.zeros(10)
    return sd


@pytest.mark.parametrize(("layout", "fmt"), [("microsoft", "safetensors"), ("timm", "safetensors"),
                                              ("microsoft", "pth"), ("timm", "pth")])
def test_standard_checkpoint_loads_with_no_missing_key(tmp_path, layout, fmt):
    cfg = CameraConfig.tiny()
    src = MaskedSwin(cfg)
    sd = _checkpoint(src, layout)
    if layout == "timm":
        assert "layers.3.downsample.reduction.weight" in sd and "layers.0.downsample.norm.weight" not in sd
    path = tmp_path / f"swin.{fmt}"
    if fmt == "safetensors":
        save_file(sd, str(path))
    else:
        torch.save({"model": sd, "epoch": 300}, path)  # Microsoft's container
    dst = MaskedSwin(cfg)
    report = load_swin_weights(dst, path)
    assert report.layout == layout
    assert report.missing == () and report.unexpected == ()
    assert set(report.loaded) == set(dst.state_dict())
    assert all(re.search(r"relative_position_index|attn_mask|^head\.", k) for k in report.ignored)
    assert len(report.ignored) == 4
    imgs = torch.randn(2, 3, 64, 128)
    mask = random_grid_mask(2, (2, 4), 0.5, generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(dst(imgs, mask).tokens, src(imgs, mask).tokens, rtol=0, atol=0)


def test_missing_unexpected_and_bad_shapes_are_reported():
    cfg = CameraConfig.tiny()
    model = MaskedSwin(cfg)
    sd = model.state_dict()
    del sd["norm.weight"]
    sd["absolute_pos_embed"] = torch.zeros(1, 8, cfg.embed_dim)
    report = load_swin_weights(MaskedSwin(cfg), sd)
    assert report.missing == ("norm.weight",) and report.unexpected == ("absolute_pos_embed",)
    sd = model.state_dict()
    sd["layers.0.blocks.0.attn.relative_position_bias_table"] = torch.zeros(169, 1)
    with pytest.raises(ValueError, match="relative_position_bias_table has shape"):
        load_swin_weights(MaskedSwin(cfg), sd)
    with pytest.raises(FileNotFoundError, match="does not exist"):
        load_swin_weights(model, "/nonexistent/swin.pth")


def test_prefix_and_layout_detection():
    model = MaskedSwin(CameraConfig.tiny())
    sd = {"backbone." + k: v for k, v in model.state_dict().items()}
    sd["neck.weight"] = torch.zeros(1)
    report = load_swin_weights(MaskedSwin(CameraConfig.tiny()), sd, prefix="backbone.")
    assert report.missing == () and report.ignored == ("neck.weight",)
    assert detect_layout(["layers.0.downsample.norm.weight"], 4) == "microsoft"
    assert detect_layout(["layers.1.downsample.norm.weight", "layers.3.downsample.norm.weight"], 4) == "timm"
