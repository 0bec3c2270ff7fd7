"""The FULL official pre-training checkpoint -> :class:`UniM2AE`: every module maps (SST decoder and its mask
token, reconstruction heads with the occupancy class flipped, VolumeTransform with its queries reordered, MMIM with
its level encoding, the volume -> image projection, the camera decoder), and ``unim2ae import-official`` turns it
into a pre-training run directory and an export.

The official-layout state dict comes from ``interop_mirror.OfficialPretrainUniM2AE`` (official names, tiny sizes).
"""

from __future__ import annotations

import json

import pytest
import torch
import torch.nn.functional as F
from interop_mirror import OfficialPretrainUniM2AE, randomized

from unim2ae.cli import main
from unim2ae.downstream.interop import PRETRAIN_FULL_LAYOUT, detect_layout, official_pretrain_to_ours
from unim2ae.models.unim2ae import UniM2AE
from unim2ae.presets import tiny
from unim2ae.train.checkpoint import load_checkpoint
from unim2ae.train.export import read_manifest


def official_state_dict(model: UniM2AE, seed: int = 0) -> dict[str, torch.Tensor]:
    official = OfficialPretrainUniM2AE(model.cfg, model.camera_to_volume.queries.num_embeddings, decoder_tokens=12)
    return randomized(official.state_dict(), seed)


@pytest.fixture(scope="module")
def mapped_full():
    torch.manual_seed(0)
    model = UniM2AE(tiny())
    sd = official_state_dict(model)
    mapped, report = official_pretrain_to_ours(sd, model)
    model.load_state_dict(mapped, strict=True)
    return model, sd, report


def test_every_module_maps_and_only_derived_or_unused_tensors_are_ignored(mapped_full):
    model, sd, report = mapped_full
    assert detect_layout(sd) == PRETRAIN_FULL_LAYOUT
    assert report.unmapped == () and report.missing == ()
    ignored = {k for k, _ in report.ignored}
    assert ignored == {k for k in sd if k.endswith("relative_position_index")} | {
        "camera_decoder.mask_token", "camera_decoder.decoder_pos_embed"}
    own, transformed = model.state_dict(), dict(report.transformed)
    assert {k.rsplit(".", 1)[0] for k in transformed} == {
        "camera_grid", "camera_to_volume.queries", "lidar_heads.occupancy", "lidar_heads.num_points",
        "lidar_heads.points"}
    for off, ours in report.mapped:
        if ours not in transformed:
            assert torch.equal(own[ours], sd[off]), (off, ours)
    pairs = dict(report.mapped)
    spot = {  # one per module family
        "neck.block_list.0.encoder_list.1.win_attn.self_attn.in_proj_weight":
            "lidar_decoder.blocks.0.layers.1.self_attn.in_proj_weight",
        "neck.mask_token": "lidar_decoder.mask_token",
        "deblock_lidar.1.bias": "lidar_to_volume.norm.bias",
        "camera_encoder.backbone.encoder.layers.1.downsample.reduction.weight":
            "camera.layers.1.downsample.reduction.weight",  # pre-training order = ours: copied as is
        "camera_encoder.vtransform.volume_encoder.layers.0.attentions.0.deformable_attention.sampling_offsets.bias":
            "camera_to_volume.layers.0.cross_attn.attn.sampling_offsets.bias",
        "camera_encoder.vtransform.volume_encoder.layers.0.attentions.0.output_proj.weight":
            "camera_to_volume.layers.0.cross_attn.attn.output_proj.weight",
        "camera_encoder.vtransform.volume_encoder.layers.0.deblock.1.0.weight":
            "camera_to_volume.layers.0.conv.3.weight",
        "camera_encoder.vtransform.volume_encoder.layers.0.deblock.1.1.bias": "camera_to_volume.layers.0.conv.4.bias",
        "camera_encoder.vtransform.deblock_camera.3.weight": "camera_to_volume.deblock.3.weight",
        "camera_encoder.vtransform.cams_embeds": "camera_to_volume.cams_embeds",
        "fusion_module.level_encoding.weight": "mmim.level_encoding.weight",
        "fusion_module.fusion_encoder.layers.0.norms.0.weight": "mmim.layers.0.norm1.weight",
        "fusion_module.proj_cam_downsample.weight": "volume_to_image.proj.weight",
        "camera_decoder.decoder_blocks.0.mlp.fc2.bias": "camera_decoder.blocks.0.mlp.fc2.bias",
        "camera_decoder.decoder_pred.weight": "camera_decoder.pred.weight",
    }
    for off, ours in spot.items():
        assert pairs[off] == ours


def test_heads_predict_what_the_official_ones_do_with_the_occupancy_class_flipped(mapped_full):
    model, sd, _ = mapped_full
    V = model.cfg.fusion.volume_dim
    feats = torch.randn(40, V)
    x = feats.T[None]  # the official head's 1x1 Conv1d on (1, C, N)
    conv = {n: F.conv1d(x, sd[f"bbox_head.conv_{n}.weight"], sd[f"bbox_head.conv_{n}.bias"])[0].T
            for n in ("occupied", "num_points", "chamfer")}
    heads = model.lidar_heads
    torch.testing.assert_close(heads.occupancy(feats)[:, 0], -conv["occupied"][:, 0])
    torch.testing.assert_close(torch.sigmoid(heads.occupancy(feats)), 1 - torch.sigmoid(conv["occupied"]))
    torch.testing.assert_close(heads.num_points(feats), conv["num_points"])
    torch.testing.assert_close(heads.points(feats), conv["chamfer"])


def test_volume_queries_are_reordered_from_z_major_to_x_major(mapped_full):
    model, sd, _ = mapped_full
    X, Y, Z = model.camera_to_volume.camera_grid.grid_size
    ours, theirs = model.camera_to_volume.queries.weight, sd["camera_encoder.vtransform.volume_embedding.weight"]
    for ix, iy, iz in [(0, 0, 0), (X - 1, 0, Z - 1), (1, Y - 1, 0), (X // 2, Y // 3, Z - 1)]:
        assert torch.equal(ours[(ix * Y + iy) * Z + iz], theirs[(iz * Y + iy) * X + ix])
    assert torch.equal(model.camera_grid.mask_token, sd["camera_encoder.vtransform.mask_token"].flatten())


def test_import_official_full_checkpoint_to_a_run_and_an_export(tmp_path, mapped_full, capsys):
    model, _, _ = mapped_full
    sd = official_state_dict(model, seed=4)
    src = tmp_path / "epoch_200.pth"
    torch.save({"meta": {"epoch": 200}, "state_dict": sd}, src)
    run = tmp_path / "pre_run"
    assert main(["import-official", str(src), "--out", str(run), "--preset", "tiny"]) == 0
    report = json.loads((run / "import.json").read_text())
    assert report["layout"] == PRETRAIN_FULL_LAYOUT and report["unmapped"] == [] and report["missing"] == []
    ck = load_checkpoint(run / "checkpoints" / next((run / "checkpoints").iterdir()).name, with_state=False)
    fresh = UniM2AE(tiny())
    want, _ = official_pretrain_to_ours(sd, fresh)
    assert set(ck.weights) == set(fresh.state_dict())
    assert all(torch.equal(ck.weights[k], v) for k, v in want.items())
    fresh.load_state_dict(ck.weights, strict=True)  # what visualize / export do
    capsys.readouterr()
    assert main(["export", "--checkpoint", str(run), "--out", str(tmp_path / "from_run.safetensors")]) == 0
    out = tmp_path / "direct.safetensors"
    assert main(["import-official", str(src), "--out", str(out), "--preset", "tiny"]) == 0
    assert set(read_manifest(out)["parts"]) == set(read_manifest(tmp_path / "from_run.safetensors")["parts"])
    assert main(["import-official", str(src), "--out", str(run), "--preset", "tiny"]) == 1  # a run is there
