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
from interop_mirror import DynamicVFE, MicrosoftSwin, MMIMEncoder, SSTv2, official_convert, randomized

from unim2ae.downstream.detection.model import Detector, DetectorConfig, with_camera
from unim2ae.downstream.interop import official_pretrain_export_to_ours
from unim2ae.downstream.interop.convert import PRETRAIN_PREFIXES
from unim2ae.models.unim2ae import UniM2AE
from unim2ae.presets import tiny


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
