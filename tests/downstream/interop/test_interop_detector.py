"""Official TransFusion-L-SST / BEVFusion-SST checkpoints -> Detector: every tensor lands where it should, the
converted box code decodes to the same boxes as the official coder, and unknown / missing / misfit keys are reported.

The official-layout state dicts come from ``interop_mirror`` (the official module trees, official names) sized by a
small config; ``official_transfusion_l_sst_paper.json`` holds the names and shapes at the paper size.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import pytest
import torch
from interop_mirror import OfficialTransFusionLSST, randomized

from unim2ae.downstream.bev import BEVDecoderConfig
from unim2ae.downstream.detection.classes import DETECTION_CLASSES
from unim2ae.downstream.detection.model import Detector, DetectorConfig
from unim2ae.downstream.interop import InteropError, official_detector_state_dict_to_ours
from unim2ae.downstream.interop.tables import OFFICIAL_OBJECT_CLASSES
from unim2ae.models.lidar.sst import SSTLayer

MANIFEST = Path(__file__).with_name("official_transfusion_l_sst_paper.json")


def small_config() -> DetectorConfig:
    """Tiny, with 2 SST blocks and a 3-conv SECOND stage so that every index rule is exercised."""
    cfg = DetectorConfig.tiny()
    bev = dataclasses.replace(BEVDecoderConfig.tiny(), layer_nums=(2, 1, 1), bn_momentum=0.1)
    return dataclasses.replace(cfg, lidar=dataclasses.replace(cfg.lidar, encoder_blocks=2), bev=bev)


@pytest.fixture(scope="module")
def setup():
    torch.manual_seed(0)
    cfg = small_config()
    official = OfficialTransFusionLSST(cfg).eval()
    sd = randomized(official.state_dict())
    official.load_state_dict(sd)
    model = Detector(cfg).eval()
    mapped, report = official_detector_state_dict_to_ours(sd, model)
    model.load_state_dict(mapped, strict=True)
    return cfg, official, sd, model, mapped, report


# ---- (i) every tensor lands where it should -------------------------------------------------------------
def test_every_official_tensor_lands_once_and_fills_the_model(setup):
    _, _, sd, model, mapped, report = setup
    assert report.unmapped == () and report.missing == () and report.ignored == ()
    assert sorted(o for o, _ in report.mapped) == sorted(sd)
    assert sorted(k for _, k in report.mapped) == sorted(model.state_dict())
    own = model.state_dict()
    transformed = dict(report.transformed)
    for off, ours in report.mapped:
        if ours in transformed:
            continue
        assert torch.equal(own[ours], sd[off]), (off, ours)
    assert sorted(transformed) == [f"head.prediction_heads.0.heads.{h}.3.{t}" for h in ("dim", "rot")
                                   for t in ("bias", "weight")]


# hand-written: one pair per rule (official name from the official module tree -> our module)
SPOT_CHECKS = [
    ("encoders.lidar.voxel_encoder.vfe_layers.0.linear.weight", "lidar.vfe.vfe_layers.0.0.weight"),
    ("encoders.lidar.voxel_encoder.vfe_layers.1.norm.running_var", "lidar.vfe.vfe_layers.1.1.running_var"),
    ("encoders.lidar.backbone.block_list.1.encoder_list.0.win_attn.self_attn.in_proj_weight",
     "lidar.encoder.blocks.1.layers.0.self_attn.in_proj_weight"),
    ("encoders.lidar.backbone.block_list.0.encoder_list.1.win_attn.self_attn.out_proj.bias",
     "lidar.encoder.blocks.0.layers.1.self_attn.out_proj.bias"),
    ("encoders.lidar.backbone.block_list.1.encoder_list.1.linear2.weight",
     "lidar.encoder.blocks.1.layers.1.linear2.weight"),
    ("encoders.lidar.backbone.block_list.0.encoder_list.0.norm2.bias", "lidar.encoder.blocks.0.layers.0.norm2.bias"),
    ("encoders.lidar.backbone.conv_layer.2.0.weight", "attached.convs.2.0.weight"),
    ("encoders.lidar.backbone.conv_layer.0.1.num_batches_tracked", "attached.convs.0.1.num_batches_tracked"),
    ("decoder.backbone.blocks.0.0.weight", "decoder.backbone.blocks.0.0.0.weight"),
    ("decoder.backbone.blocks.0.4.running_mean", "decoder.backbone.blocks.0.1.1.running_mean"),
    ("decoder.backbone.blocks.0.6.weight", "decoder.backbone.blocks.0.2.0.weight"),
    ("decoder.backbone.blocks.2.3.weight", "decoder.backbone.blocks.2.1.0.weight"),
    ("decoder.neck.deblocks.2.0.weight", "decoder.neck.deblocks.2.0.weight"),
    ("decoder.neck.deblocks.0.1.bias", "decoder.neck.deblocks.0.1.bias"),
    ("heads.object.shared_conv.bias", "head.shared_conv.bias"),
    ("heads.object.heatmap_head.0.conv.weight", "head.heatmap_head.0.weight"),
    ("heads.object.heatmap_head.0.bn.running_var", "head.heatmap_head.1.running_var"),
    ("heads.object.heatmap_head.1.bias", "head.heatmap_head.3.bias"),
    ("heads.object.class_encoding.weight", "head.class_encoding.weight"),
    ("heads.object.decoder.0.multihead_attn.in_proj_bias", "head.decoder.0.multihead_attn.in_proj_bias"),
    ("heads.object.decoder.0.norm3.weight", "head.decoder.0.norm3.weight"),
    ("heads.object.decoder.0.cross_posembed.position_embedding_head.1.weight",
     "head.decoder.0.cross_posembed.position_embedding_head.1.weight"),
    ("heads.object.decoder.0.self_posembed.position_embedding_head.3.bias",
     "head.decoder.0.self_posembed.position_embedding_head.3.bias"),
    ("heads.object.prediction_heads.0.center.0.conv.weight", "head.prediction_heads.0.heads.center.0.weight"),
    ("heads.object.prediction_heads.0.vel.0.bn.running_mean", "head.prediction_heads.0.heads.vel.1.running_mean"),
    ("heads.object.prediction_heads.0.heatmap.1.bias", "head.prediction_heads.0.heads.heatmap.3.bias"),
]


def test_spot_checks_one_pair_per_rule(setup):
    _, _, sd, model, _, report = setup
    pairs = dict(report.mapped)
    own = model.state_dict()
    for off, ours in SPOT_CHECKS:
        assert pairs[off] == ours
        assert torch.equal(own[ours], sd[off])


def test_box_code_rows_are_permuted_and_negated(setup):
    _, _, sd, model, _, _ = setup
    own, p = model.state_dict(), "heads.object.prediction_heads.0"
    for t in ("weight", "bias"):
        off_dim, off_rot = sd[f"{p}.dim.1.{t}"], sd[f"{p}.rot.1.{t}"]
        torch.testing.assert_close(own[f"head.prediction_heads.0.heads.dim.3.{t}"], off_dim[[1, 0, 2]], rtol=0, atol=0)
        torch.testing.assert_close(own[f"head.prediction_heads.0.heads.rot.3.{t}"], -off_rot[[1, 0]], rtol=0, atol=0)
    assert OFFICIAL_OBJECT_CLASSES == DETECTION_CLASSES  # so the heatmap channels need no permutation


# ---- functional checks on random inputs -------------------------------------------------------------------
def test_bev_decoder_equals_the_official_second_fpn(setup):
    cfg, official, _, model, _, _ = setup
    x = torch.randn(2, cfg.bev.in_channels, 32, 32)
    dec = official.decoder
    torch.testing.assert_close(model.decoder(x), dec["neck"](dec["backbone"](x)))


def test_vfe_layers_and_sst_layer_equal_the_official(setup):
    cfg, official, _, model, _, _ = setup
    for ours, off in zip(model.lidar.vfe.vfe_layers, official.encoders["lidar"]["voxel_encoder"].vfe_layers):
        x = torch.randn(50, off.linear.in_features)
        torch.testing.assert_close(ours(x), off(x))
    # all tokens in one shift-0 window: our windowed layer == the official layer on that window
    wx, wy, _ = cfg.lidar.window_shape
    ix, iy = torch.meshgrid(torch.arange(wx), torch.arange(wy), indexing="ij")
    keep = torch.randperm(wx * wy)[:20]
    coords = torch.stack([torch.zeros(20, dtype=torch.long), torch.zeros(20, dtype=torch.long),
                          iy.flatten()[keep], ix.flatten()[keep]], 1)  # (b, z, y, x)
    layout = model.lidar.encoder.layouts(coords)[0]
    x = torch.randn(20, cfg.lidar.d_model)
    for i in range(cfg.lidar.encoder_blocks):
        for j in range(2):
            ours: SSTLayer = model.lidar.encoder.blocks[i].layers[j]
            off = official.encoders["lidar"]["backbone"].block_list[i].encoder_list[j]
            torch.testing.assert_close(ours(x, layout), off(x, layout.pos), atol=1e-5, rtol=1e-5)


def test_head_decoder_layer_equals_the_official(setup):
    cfg, official, _, model, _, _ = setup
    d, Q, P = cfg.head.hidden_channel, 7, 30
    q, k = torch.randn(2, d, Q), torch.randn(2, d, P)
    qp, kp = torch.rand(2, Q, 2) * 30, torch.rand(2, P, 2) * 30
    off = official.heads["object"].decoder[0]
    torch.testing.assert_close(model.head.decoder[0](q, k, qp, kp), off(q, k, qp, kp), atol=1e-5, rtol=1e-5)


def official_decode_to_our_convention(out: dict[str, torch.Tensor], lo: float, cell: float) -> torch.Tensor:
    """The official TransFusion coder (official-downstream §4.4) written out, then mmdet3d 0.x -> our box convention
    (docs/data.md): z bottom -> centre, (w, l) -> (l, w), θ -> yaw = -θ - π/2. ``out`` values ``[B, n, Q]``; in
    float64, so that the bottom -> centre round trip adds no rounding of its own."""
    out = {k: v.double() for k, v in out.items()}
    cx, cy = out["center"][:, 0] * cell + lo, out["center"][:, 1] * cell + lo
    w, length, h = out["dim"].exp().unbind(1)
    z_bottom = out["height"][:, 0] - h / 2
    theta = torch.atan2(out["rot"][:, 0], out["rot"][:, 1])
    vx, vy = out["vel"].unbind(1)
    return torch.stack([cx, cy, z_bottom + h / 2, length, w, h, -theta - math.pi / 2, vx, vy], -1)  # (B, Q, 9)


def test_mapped_heads_decode_to_the_official_boxes(setup):
    cfg, _, sd, _, _, _ = setup
    # final convs scaled down so that exp(log size) stays finite on random weights
    sd = {k: v * 0.2 if ".prediction_heads." in k and ".1." in k else v for k, v in sd.items()}
    official, model = OfficialTransFusionLSST(cfg).eval(), Detector(cfg).eval()
    official.load_state_dict(sd)
    model.load_state_dict(official_detector_state_dict_to_ours(sd, model)[0], strict=True)
    x = torch.randn(3, cfg.head.hidden_channel, 40)  # decoder-layer outputs, 40 queries
    ours = model.head.prediction_heads[0](x)
    theirs = official.heads["object"].prediction_heads[0](x)
    torch.testing.assert_close(ours["heatmap"], theirs["heatmap"])  # same class order
    code = torch.cat([ours[n] for n in ("center", "height", "dim", "rot", "vel")], 1).transpose(1, 2)
    got = model.coder.decode(code)  # (B, Q, 9)
    lo, cell = cfg.lidar.grid.min_xyz[0], model.coder.cell_size[0]
    want = official_decode_to_our_convention(theirs, lo, cell)
    torch.testing.assert_close(got[..., :6].double(), want[..., :6], atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(got[..., 7:].double(), want[..., 7:])
    dyaw = torch.remainder(got[..., 6] - want[..., 6] + math.pi, 2 * math.pi) - math.pi
    assert dyaw.abs().max() < 1e-5


# ---- (iii) unknown and missing keys, (iv) misfits ------------------------------------------------------------
def test_unknown_and_missing_keys_are_reported(setup):
    _, _, sd, model, _, _ = setup
    sd = dict(sd)
    extra = {
        "encoders.lidar.backbone.linear0.weight": torch.zeros(3, 3),  # the unused SSTv2 input projection
        "encoders.camera.backbone.stages.0.blocks.0.norm1.weight": torch.zeros(96),  # a BEVFusion-SST camera
        "fuser.0.weight": torch.zeros(128, 208, 3, 3),  # ConvFuser
        "decoder.backbone.blocks.0.2.weight": torch.zeros(1),  # a ReLU slot holds nothing: no rule maps it
    }
    sd.update(extra)
    del sd["heads.object.heatmap_head.0.bn.num_batches_tracked"]
    del sd["encoders.lidar.backbone.block_list.1.encoder_list.0.norm1.weight"]
    mapped, report = official_detector_state_dict_to_ours(sd, model)
    assert report.unmapped == tuple(sorted(extra))
    assert report.missing == ("head.heatmap_head.1.num_batches_tracked", "lidar.encoder.blocks.1.layers.0.norm1.weight")
    assert set(mapped) == set(model.state_dict()) - set(report.missing)
    with pytest.raises(RuntimeError, match="Missing key"):
        Detector(small_config()).load_state_dict(mapped, strict=True)


def test_a_shape_mismatch_names_both_keys(setup):
    _, _, sd, model, _, _ = setup
    sd = dict(sd)
    # the MMIM detector's attached convs are Conv3d: [C, C, 3, 3, 3]
    w = sd["encoders.lidar.backbone.conv_layer.1.0.weight"]
    sd["encoders.lidar.backbone.conv_layer.1.0.weight"] = w[..., None].expand(*w.shape, 3)
    with pytest.raises(InteropError, match=r"conv_layer\.1\.0\.weight .*attached\.convs\.1\.0\.weight"):
        official_detector_state_dict_to_ours(sd, model)


def test_the_paper_manifest_matches_the_mirror_and_maps_completely():
    """Names and shapes at the paper size (committed; regenerate with ``python
    tests/downstream/interop/interop_mirror.py``) equal the mirror's, and map onto the paper Detector with nothing
    left over either way."""
    manifest = json.loads(MANIFEST.read_text())
    cfg = DetectorConfig.paper()
    with torch.device("meta"):
        mirror = OfficialTransFusionLSST(cfg).state_dict()
        model = Detector(cfg)
    assert {k: list(v.shape) for k, v in mirror.items()} == manifest
    sd = {k: torch.empty(s, device="meta") for k, s in manifest.items()}
    _, report = official_detector_state_dict_to_ours(sd, model)
    assert report.unmapped == () and report.missing == ()
    params = sum(math.prod(s) for k, s in manifest.items() if not k.endswith(("running_mean", "running_var",
                                                                               "num_batches_tracked")))
    assert params == sum(p.numel() for p in model.parameters())
