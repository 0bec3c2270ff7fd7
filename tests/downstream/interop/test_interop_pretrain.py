"""The official pre-training export (``Pretrain/tools/convert.py`` output) -> our UniM2AE / export names.

The official pre-training state dict is built with the official names (Microsoft Swin under
``camera_encoder.backbone.encoder``, the mmcv MMIM layers, ``interop_mirror``'s VFE and SST), renamed the way
``convert.py`` renames it (official-unim2ae §9.1, written out below), then mapped back: every tensor must land on
the UniM2AE tensor it was trained as.
"""

from __future__ import annotations

import dataclasses

import pytest
import torch
from interop_mirror import DynamicVFE, SSTv2, randomized
from torch import nn

from unim2ae.downstream.detection.model import Detector, DetectorConfig, with_camera
from unim2ae.downstream.interop import official_pretrain_export_to_ours
from unim2ae.downstream.interop.convert import PRETRAIN_PREFIXES
from unim2ae.models.unim2ae import UniM2AE
from unim2ae.presets import tiny


class MicrosoftSwin(nn.Module):
    """The pre-training Swin's names (``Pretrain/mmdet3d/models/backbones/swin.py``: Microsoft layout, with the
    ``relative_position_index`` buffer)."""

    def __init__(self, cfg):
        super().__init__()
        w, C = cfg.window_size, cfg.embed_dim
        self.patch_embed = nn.Module()
        self.patch_embed.proj = nn.Conv2d(cfg.in_chans, C, cfg.patch_size, cfg.patch_size)
        self.patch_embed.norm = nn.LayerNorm(C)
        self.layers = nn.ModuleList()
        for i, (depth, heads) in enumerate(zip(cfg.depths, cfg.num_heads)):
            d = C * 2**i
            stage = nn.Module()
            stage.blocks = nn.ModuleList()
            for _ in range(depth):
                b = nn.Module()
                b.norm1, b.norm2 = nn.LayerNorm(d), nn.LayerNorm(d)
                b.attn = nn.Module()
                b.attn.relative_position_bias_table = nn.Parameter(torch.zeros((2 * w - 1) ** 2, heads))
                b.attn.register_buffer("relative_position_index", torch.zeros(w * w, w * w, dtype=torch.long))
                b.attn.qkv, b.attn.proj = nn.Linear(d, 3 * d), nn.Linear(d, d)
                b.mlp = nn.Module()
                b.mlp.fc1, b.mlp.fc2 = nn.Linear(d, int(d * cfg.mlp_ratio)), nn.Linear(int(d * cfg.mlp_ratio), d)
                stage.blocks.append(b)
            if i < len(cfg.depths) - 1:
                stage.downsample = nn.Module()
                stage.downsample.reduction = nn.Linear(4 * d, 2 * d, bias=False)
                stage.downsample.norm = nn.LayerNorm(4 * d)
            self.layers.append(stage)
        self.norm = nn.LayerNorm(C * 2 ** (len(cfg.depths) - 1))


class MMIMEncoder(nn.Module):
    """mmcv DetrTransformerEncoder of BaseTransformerLayers with MultiScaleDeformableAttention3D."""

    def __init__(self, f, levels: int):
        super().__init__()
        d, H, P = f.volume_dim, f.mmim_heads, f.mmim_points
        self.layers = nn.ModuleList()
        for _ in range(f.mmim_layers):
            layer = nn.Module()
            attn = nn.Module()
            attn.sampling_offsets = nn.Linear(d, H * levels * P * 3)
            attn.attention_weights = nn.Linear(d, H * levels * P)
            attn.value_proj, attn.output_proj = nn.Linear(d, d), nn.Linear(d, d)
            layer.attentions = nn.ModuleList([attn])
            ffn = nn.Module()
            ffn.layers = nn.Sequential(nn.Sequential(nn.Linear(d, f.mmim_ffn_dim), nn.ReLU()),
                                       nn.Linear(f.mmim_ffn_dim, d))
            layer.ffns = nn.ModuleList([ffn])
            layer.norms = nn.ModuleList([nn.LayerNorm(d), nn.LayerNorm(d)])
            self.layers.append(layer)


def official_pretraining_state_dict(cfg) -> dict[str, torch.Tensor]:
    lc, f = cfg.lidar, cfg.fusion
    parts = {
        "voxel_encoder.": DynamicVFE(lc.point_features, lc.vfe_channels),
        "backbone.": SSTv2(lc.d_model, lc.num_heads, lc.ffn_dim, lc.encoder_blocks, attached=0),
        "camera_encoder.backbone.encoder.": MicrosoftSwin(cfg.camera),
        "fusion_module.fusion_encoder.": MMIMEncoder(f, 2),
    }
    sd = {p + k: v for p, m in parts.items() for k, v in m.state_dict().items()}
    # tensors convert.py drops
    sd["fusion_module.level_encoding.weight"] = torch.zeros(2, f.volume_dim)
    sd["neck.block_list.0.encoder_list.0.linear1.weight"] = torch.zeros(lc.ffn_dim, lc.d_model)  # the SST decoder
    sd["camera_encoder.backbone.mask_token"] = torch.zeros(1, 1, cfg.camera.embed_dim)
    return randomized(sd)


def official_convert(pre: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """What ``convert.py`` does (official-unim2ae §9.1), written out: prefixes, ``layers.`` -> ``stages.``,
    ``.attn.`` -> ``.attn.w_msa.``, ``patch_embed.proj`` -> ``projection``, ``mlp.fc1/fc2`` -> ``ffn.layers.0.0/1``;
    PatchMerging tensors copied as they are."""
    out = {}
    for k, v in pre.items():
        if k.startswith(("backbone.block_list", "voxel_encoder.")):
            out["encoders.lidar." + k] = v
        elif k.startswith("camera_encoder.backbone.encoder."):
            key = k.removeprefix("camera_encoder.backbone.encoder.")
            if key.startswith("layers."):
                key = "stages." + key.removeprefix("layers.").replace(".attn.", ".attn.w_msa.")
            key = key.replace("patch_embed.proj.", "patch_embed.projection.")
            key = key.replace("mlp.fc1.", "ffn.layers.0.0.").replace("mlp.fc2.", "ffn.layers.1.")
            out["encoders.camera.backbone." + key] = v
        elif k.startswith("fusion_module.fusion_encoder."):
            out["fuser." + k.removeprefix("fusion_module.fusion_encoder.")] = v
    return out


@pytest.fixture(scope="module")
def export():
    return official_convert(official_pretraining_state_dict(tiny()))


def test_the_export_maps_onto_the_pretraining_model_tensor_for_tensor(export):
    model = UniM2AE(tiny())
    own = {k: v for k, v in model.state_dict().items() if k.startswith(PRETRAIN_PREFIXES)}
    mapped, report = official_pretrain_export_to_ours(export, model)
    assert report.missing == ("mmim.level_encoding.weight",)  # never exported
    assert report.unmapped == ()
    assert [k for k, _ in report.ignored] == sorted(k for k in export if k.endswith("relative_position_index"))
    assert set(mapped) == set(own) - {"mmim.level_encoding.weight"}
    assert report.transformed == ()  # the export's merge tensors are in the pre-training (= our) order
    model.load_state_dict(mapped, strict=False)
    pairs = dict(report.mapped)
    spot = {
        "encoders.camera.backbone.stages.1.blocks.0.attn.w_msa.qkv.weight": "camera.layers.1.blocks.0.attn.qkv.weight",
        "encoders.camera.backbone.stages.2.blocks.1.ffn.layers.0.0.bias": "camera.layers.2.blocks.1.mlp.fc1.bias",
        "encoders.camera.backbone.stages.0.blocks.0.ffn.layers.1.weight": "camera.layers.0.blocks.0.mlp.fc2.weight",
        "encoders.camera.backbone.stages.0.blocks.0.attn.w_msa.relative_position_bias_table":
            "camera.layers.0.blocks.0.attn.relative_position_bias_table",
        "encoders.camera.backbone.stages.2.downsample.reduction.weight": "camera.layers.2.downsample.reduction.weight",
        "encoders.camera.backbone.patch_embed.projection.weight": "camera.patch_embed.proj.weight",
        "encoders.camera.backbone.norm.bias": "camera.norm.bias",
        "fuser.layers.0.attentions.0.sampling_offsets.bias": "mmim.layers.0.self_attn.sampling_offsets.bias",
        "fuser.layers.0.ffns.0.layers.1.weight": "mmim.layers.0.ffn.3.weight",
        "fuser.layers.0.norms.1.weight": "mmim.layers.0.norm2.weight",
        "encoders.lidar.voxel_encoder.vfe_layers.1.norm.running_mean": "lidar.vfe.vfe_layers.1.1.running_mean",
        "encoders.lidar.backbone.block_list.0.encoder_list.1.win_attn.self_attn.in_proj_bias":
            "lidar.encoder.blocks.0.layers.1.self_attn.in_proj_bias",
    }
    for off, ours in spot.items():
        assert pairs[off] == ours
    after = model.state_dict()
    for off, ours in report.mapped:
        assert torch.equal(after[ours], export[off]), (off, ours)


def test_without_a_model_every_tensor_is_returned_and_the_level_encoding_reported(export):
    mapped, report = official_pretrain_export_to_ours(export)
    assert len(mapped) == len(export) - len(report.ignored)
    assert report.missing == ("mmim.level_encoding.weight",)
    lidar_only = {k: v for k, v in export.items() if k.startswith("encoders.lidar.")}  # -lidar-only-pre.pth
    _, report = official_pretrain_export_to_ours(lidar_only)
    assert report.missing == () and len(report.mapped) == len(lidar_only)


def test_into_the_detectors(export):
    lidar_only = Detector(DetectorConfig.tiny())
    mapped, report = official_pretrain_export_to_ours(export, lidar_only)
    assert {k.split(".")[0] + "." + k.split(".")[1] for k in mapped} == {"lidar.vfe", "lidar.encoder"}
    assert report.missing == ()
    assert sorted(report.unmapped) == sorted(k for k in export if k.startswith(("encoders.camera.", "fuser."))
                                             and not k.endswith("relative_position_index"))
    mmim = Detector(with_camera(dataclasses.replace(DetectorConfig.tiny(), camera=tiny().camera.__class__(
        **{**dataclasses.asdict(tiny().camera), "out_stages": (1, 2, 3)}), fusion=tiny().fusion), "mmim"))
    _, report = official_pretrain_export_to_ours(export, mmim)
    # fresh as in the official fine-tuning: the out-norms of stages 1, 2 and the level encoding
    assert report.missing == ("camera.norm1.bias", "camera.norm1.weight", "camera.norm2.bias", "camera.norm2.weight",
                              "mmim.level_encoding.weight")
    assert report.unmapped == ()
