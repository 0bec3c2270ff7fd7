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


def test_a_microsoft_swin_t_checkpoint_loads_every_encoder_key():
    sd = _swin_t_checkpoint_from_the_spec()
    model = MaskedSwin(CameraConfig.paper())
    report = load_swin_weights(model, {"model": sd})
    assert report.layout == "microsoft" and report.missing == () and report.unexpected == ()
    assert set(report.loaded) == set(model.state_dict())
    assert all(re.search(r"relative_position_index|attn_mask|^head\.", k) for k in report.ignored)
    own = model.state_dict()
    for key in own:
        assert torch.equal(own[key], sd[key]), key


# ---- timm >= 0.9, written from timm's published SwinTransformer (not from our converter) ---------------
# timm 0.9 builds each stage as SwinTransformerStage(downsample -> blocks): stage 0's downsample is an
# nn.Identity (no keys), stages 1-3 start with PatchMerging(norm = LayerNorm(4 * C_prev), reduction =
# Linear(4 * C_prev -> C, bias=False)); the classifier is ClassifierHead (``head.fc``). timm 0.9.0-0.9.5
# register ``attn.relative_position_index`` (every block) and ``attn_mask`` (shifted blocks whose stage
# is larger than one window) as persistent buffers; from 0.9.6 both are ``persistent=False``.
_TIMM_DIMS, _TIMM_HEADS, _TIMM_DEPTHS, _TIMM_RES = (96, 192, 384, 768), (3, 6, 12, 24), (2, 2, 6, 2), (56, 28, 14, 7)


def _timm_swin_t_shapes(persistent_buffers: bool) -> dict[str, tuple[tuple[int, ...], torch.dtype]]:
    f, i64 = torch.float32, torch.int64
    shapes = {"patch_embed.proj.weight": ((96, 3, 4, 4), f), "patch_embed.proj.bias": ((96,), f),
              "patch_embed.norm.weight": ((96,), f), "patch_embed.norm.bias": ((96,), f),
              "norm.weight": ((768,), f), "norm.bias": ((768,), f),
              "head.fc.weight": ((1000, 768), f), "head.fc.bias": ((1000,), f)}
    for s, (c, h, d, res) in enumerate(zip(_TIMM_DIMS, _TIMM_HEADS, _TIMM_DEPTHS, _TIMM_RES)):
        if s > 0:
            c_in = _TIMM_DIMS[s - 1]
            shapes |= {f"layers.{s}.downsample.norm.weight": ((4 * c_in,), f),
                       f"layers.{s}.downsample.norm.bias": ((4 * c_in,), f),
                       f"layers.{s}.downsample.reduction.weight": ((c, 4 * c_in), f)}
        for j in range(d):
            b = f"layers.{s}.blocks.{j}."
            shapes |= {b + "norm1.weight": ((c,), f), b + "norm1.bias": ((c,), f),
                       b + "attn.relative_position_bias_table": ((13 * 13, h), f),
                       b + "attn.qkv.weight": ((3 * c, c), f), b + "attn.qkv.bias": ((3 * c,), f),
                       b + "attn.proj.weight": ((c, c), f), b + "attn.proj.bias": ((c,), f),
                       b + "norm2.weight": ((c,), f), b + "norm2.bias": ((c,), f),
                       b + "mlp.fc1.weight": ((4 * c, c), f), b + "mlp.fc1.bias": ((4 * c,), f),
                       b + "mlp.fc2.weight": ((c, 4 * c), f), b + "mlp.fc2.bias": ((c,), f)}
            if persistent_buffers:
                shapes[b + "attn.relative_position_index"] = ((49, 49), i64)
                if j % 2 and res > 7:  # a 7x7 stage is one window: no shift, attn_mask None (not stored)
                    shapes[b + "attn_mask"] = (((res // 7) ** 2, 49, 49), f)
    return shapes


def _our_name_of_timm_key(key: str) -> str | None:
    """Hand-written expectation: timm's stage-s merging is our stage s-1's; head and buffers are dropped."""
    if key.startswith("head.") or key.endswith(("relative_position_index", "attn_mask")):
        return None
    m = re.match(r"^layers\.(\d)\.downsample\.(.+)$", key)
    return f"layers.{int(m.group(1)) - 1}.downsample.{m.group(2)}" if m else key


@pytest.mark.parametrize("persistent_buffers", [False, True], ids=["timm>=0.9.6", "timm0.9.0-0.9.5"])
def test_a_timm_swin_t_state_dict_lands_in_the_right_parameters(persistent_buffers):
    gen = torch.Generator().manual_seed(0)
    sd = {}
    for key, (shape, dtype) in _timm_swin_t_shapes(persistent_buffers).items():
        sd[key] = (torch.randint(0, 169, shape, generator=gen) if dtype == torch.int64
                   else torch.randn(shape, generator=gen))
    assert not any(k.startswith("layers.0.downsample.") for k in sd)  # timm >= 0.9: nothing merges before stage 0
    model = MaskedSwin(CameraConfig.paper())
    report = load_swin_weights(model, sd)
    assert report.layout == "timm" and report.missing == () and report.unexpected == ()
    expected = {k: _our_name_of_timm_key(k) for k in sd}
    assert set(report.ignored) == {k for k, ours in expected.items() if ours is None}
    own = model.state_dict()
    assert set(own) == {ours for ours in expected.values() if ours is not None} == set(report.loaded)
    for key, ours in expected.items():
        if ours is not None:
            assert torch.equal(own[ours], sd[key]), (key, ours)
    # the converter (used by the round-trip tests above) agrees with the published names
    converted = to_timm_layout(own)
    assert set(converted) == {k for k, ours in expected.items() if ours is not None}


def _timm_patch_merging(x: torch.Tensor, norm_w, norm_b, reduction_w, eps: float) -> torch.Tensor:
    """timm >= 0.9 ``PatchMerging.forward`` on ``x (B, H, W, C)``: its published reshape/permute order."""
    b, h, w, c = x.shape
    x = x.reshape(b, h // 2, 2, w // 2, 2, c).permute(0, 1, 3, 4, 2, 5).flatten(3)
    return torch.nn.functional.linear(torch.nn.functional.layer_norm(x, (4 * c,), norm_w, norm_b, eps), reduction_w)


def test_timm_patch_merging_weights_need_no_channel_permutation():
    """The loader copies merging weights unpermuted: timm's 2x2 order equals the model's
    ``[(0,0), (1,0), (0,1), (1,1)]`` (row, col) concatenation, so a loaded merging computes timm's output."""
    gen = torch.Generator().manual_seed(1)
    sd = {k: torch.randn(shape, generator=gen, dtype=torch.float64)
          for k, (shape, dtype) in _timm_swin_t_shapes(False).items() if dtype != torch.int64}
    model = MaskedSwin(CameraConfig.paper()).double()
    load_swin_weights(model, sd)
    for s in (1, 2, 3):
        c = _TIMM_DIMS[s - 1]
        merge = model.layers[s - 1].downsample
        x = torch.randn(2, 4, 6, c, generator=gen, dtype=torch.float64)
        cat = torch.cat([x[:, 0::2, 0::2], x[:, 1::2, 0::2], x[:, 0::2, 1::2], x[:, 1::2, 1::2]], dim=-1)
        w = [sd[f"layers.{s}.downsample.{n}"] for n in ("norm.weight", "norm.bias", "reduction.weight")]
        timm = _timm_patch_merging(x, *w, eps=merge.norm.eps)
        torch.testing.assert_close(merge.reduction(merge.norm(cat)), timm, rtol=1e-12, atol=1e-12)
        swapped = torch.cat([x[:, 0::2, 0::2], x[:, 0::2, 1::2], x[:, 1::2, 0::2], x[:, 1::2, 1::2]], dim=-1)
        assert not torch.allclose(merge.reduction(merge.norm(swapped)), timm)  # the order matters


class _NotATensor:
    """Pickled by reference: a ``weights_only=True`` load refuses it."""


def test_pth_is_read_with_weights_only(tmp_path):
    model = MaskedSwin(CameraConfig.tiny())
    path = tmp_path / "swin.pth"
    torch.save({"model": model.state_dict(), "extra": _NotATensor()}, path)
    with pytest.raises(Exception, match="[Ww]eights only"):
        load_swin_weights(MaskedSwin(CameraConfig.tiny()), path)
