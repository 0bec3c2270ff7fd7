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


def _swin_t_checkpoint_from_the_spec() -> dict[str, torch.Tensor]:
    """A swin_tiny_patch4_window7_224 state_dict built from Swin-T's definition (not from our model):
    every tensor is filled with its own index so a mis-routed copy shows."""
    dims, heads, depths = (96, 192, 384, 768), (3, 6, 12, 24), (2, 2, 6, 2)
    shapes = {"patch_embed.proj.weight": (96, 3, 4, 4), "patch_embed.proj.bias": (96,),
              "patch_embed.norm.weight": (96,), "patch_embed.norm.bias": (96,),
              "norm.weight": (768,), "norm.bias": (768,), "head.weight": (1000, 768), "head.bias": (1000,)}
    for i, (c, h, d) in enumerate(zip(dims, heads, depths)):
        for j in range(d):
            b = f"layers.{i}.blocks.{j}."
            shapes |= {b + "norm1.weight": (c,), b + "norm1.bias": (c,), b + "norm2.weight": (c,),
                       b + "norm2.bias": (c,), b + "attn.relative_position_bias_table": (169, h),
                       b + "attn.relative_position_index": (49, 49), b + "attn.qkv.weight": (3 * c, c),
                       b + "attn.qkv.bias": (3 * c,), b + "attn.proj.weight": (c, c), b + "attn.proj.bias": (c,),
                       b + "mlp.fc1.weight": (4 * c, c), b + "mlp.fc1.bias": (4 * c,),
                       b + "mlp.fc2.weight": (c, 4 * c), b + "mlp.fc2.bias": (c,)}
            if j % 2 and i < 3:
                shapes[b + "attn_mask"] = (max(1, (56 // 2**i // 7) ** 2), 49, 49)
        if i < 3:
            shapes |= {f"layers.{i}.downsample.reduction.weight": (2 * c, 4 * c),
                       f"layers.{i}.downsample.norm.weight": (4 * c,), f"layers.{i}.downsample.norm.bias": (4 * c,)}
    return {k: torch.full(s, float(n)) for n, (k, s) in enumerate(sorted(shapes.items()))}


@pytest.mark.parametrize("layout", ["microsoft", "timm"])
def test_a_swin_t_checkpoint_of_the_standard_layout_loads_every_encoder_key(layout):
    sd = _swin_t_checkpoint_from_the_spec()
    if layout == "timm":
        sd = to_timm_layout(sd)
        sd["head.fc.weight"], sd["head.fc.bias"] = sd.pop("head.weight"), sd.pop("head.bias")
    model = MaskedSwin(CameraConfig.paper())
    report = load_swin_weights(model, {"model": sd})
    assert report.layout == layout and report.missing == () and report.unexpected == ()
    assert set(report.loaded) == set(model.state_dict())
    assert all(re.search(r"relative_position_index|attn_mask|^head\.", k) for k in report.ignored)
    own = model.state_dict()
    for key in own:
        src = key if layout == "microsoft" else next(iter(to_timm_layout({key: own[key]})))
        assert torch.equal(own[key], sd[src]), key


class _NotATensor:
    """Pickled by reference: a ``weights_only=True`` load refuses it."""


def test_pth_is_read_with_weights_only(tmp_path):
    model = MaskedSwin(CameraConfig.tiny())
    path = tmp_path / "swin.pth"
    torch.save({"model": model.state_dict(), "extra": _NotATensor()}, path)
    with pytest.raises(Exception, match="[Ww]eights only"):
        load_swin_weights(MaskedSwin(CameraConfig.tiny()), path)
