"""The rule engine, the mmdet PatchMerging reorder, the fine-tuned Swin of a fusion checkpoint, and loading files."""

from __future__ import annotations

import dataclasses
import fractions

import pytest
import torch
import torch.nn.functional as F
from interop_mirror import OfficialBEVFusionSST, OfficialTransFusionLSST, randomized

from unim2ae.downstream.detection.model import Detector, DetectorConfig, with_camera
from unim2ae.downstream.interop import (
    DETECTOR_LAYOUT,
    PRETRAIN_LAYOUT,
    InteropError,
    KeyRule,
    detect_layout,
    load_official,
    official_detector_state_dict_to_ours,
)
from unim2ae.downstream.interop.rules import LINEAR, apply_rules
from unim2ae.downstream.interop.transforms import unfold_merge_to_ours
from unim2ae.models.camera.swin import PatchMerging, merge_children


def test_rules_refuse_ambiguity_collisions_and_silent_ignores():
    with pytest.raises(ValueError, match="needs a note"):
        KeyRule("a.{i}", None, LINEAR)
    two = (KeyRule("a.{i}", "x.{i}", LINEAR), KeyRule("a.0", "y", LINEAR))
    with pytest.raises(InteropError, match="matches 2 rules"):
        apply_rules({"a.0.weight": torch.zeros(1)}, two)
    onto_one = (KeyRule("a.{i}", "x", LINEAR),)
    with pytest.raises(InteropError, match="both map to x.weight"):
        apply_rules({"a.0.weight": torch.zeros(1), "a.1.weight": torch.zeros(1)}, onto_one)
    m = apply_rules({"a.0.weight": torch.zeros(1), "a.0.scale": torch.zeros(1), "a.b.weight": torch.zeros(1)},
                    (KeyRule("a.{i}", "x.{i}", LINEAR),))
    assert list(m.tensors) == ["x.0.weight"] and m.unmatched == ("a.0.scale", "a.b.weight")


def test_unfold_reorder_makes_our_merge_equal_mmdets():
    """mmdet merges a 2x2 block with nn.Unfold (channel c * 4 + 2 * row + col); with the reordered tensors our
    PatchMerging on the same image gives the same output."""
    torch.manual_seed(0)
    C, H, W = 3, 4, 6
    norm_w, norm_b, red = torch.randn(4 * C), torch.randn(4 * C), torch.randn(2 * C, 4 * C)
    img = torch.randn(1, C, H, W)
    unfolded = F.unfold(img, kernel_size=2, stride=2).transpose(1, 2)[0]  # (H/2 * W/2, 4C), raster order
    want = F.linear(F.layer_norm(unfolded, (4 * C,), norm_w, norm_b, eps=1e-5), red)
    ours = PatchMerging(C, eps=1e-5)
    with torch.no_grad():
        ours.norm.weight.copy_(unfold_merge_to_ours("weight", norm_w))
        ours.norm.bias.copy_(unfold_merge_to_ours("bias", norm_b))
        ours.reduction.weight.copy_(unfold_merge_to_ours("weight", red))
    ys, xs = torch.meshgrid(torch.arange(H), torch.arange(W), indexing="ij")
    coords = torch.stack([torch.zeros(H * W, dtype=torch.long), ys.flatten(), xs.flatten()], 1)
    tokens = img[0].flatten(1).T  # (H * W, C), raster order
    _, children = merge_children(coords, 1, (H, W))
    torch.testing.assert_close(ours(tokens, children), want)
    # and without the reorder it would not be
    with torch.no_grad():
        ours.reduction.weight.copy_(red)
    assert not torch.allclose(ours(tokens, children), want, atol=1e-3)


def fusion_cfg() -> DetectorConfig:
    return with_camera(DetectorConfig.tiny(), "conv")


def test_a_fine_tuned_swin_maps_into_the_fusion_detector_with_the_merge_reordered():
    cfg = fusion_cfg()
    model = Detector(cfg)
    sd = randomized(OfficialBEVFusionSST(cfg).state_dict())
    mapped, report = official_detector_state_dict_to_ours(sd, model)
    assert {k for k in model.state_dict() if k.startswith("camera.")} <= set(mapped)
    assert report.unmapped == () and report.missing == ()
    merges = sorted(k for k, _ in report.transformed if ".downsample." in k)
    assert len(merges) == 3 * (cfg.camera.num_stages - 1)
    pairs = {ours: off for off, ours in report.mapped}
    k = "camera.layers.0.downsample.reduction.weight"
    torch.testing.assert_close(mapped[k], unfold_merge_to_ours("weight", sd[pairs[k]]), rtol=0, atol=0)
    assert pairs["camera.norm.weight"] == "encoders.camera.backbone.norm3.weight"
    assert pairs["camera.norm1.bias"] == "encoders.camera.backbone.norm1.bias"
    # the same checkpoint into the LiDAR-only detector: its camera path and fuser are reported unmapped
    _, report = official_detector_state_dict_to_ours(sd, Detector(DetectorConfig.tiny()))
    assert report.missing == () and {k.split(".")[0] for k in report.unmapped} == {"encoders", "fuser"}
    assert all(k.startswith(("encoders.camera.", "fuser.")) for k in report.unmapped)


# ---- files ---------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def official_ckpt(tmp_path_factory):
    cfg = DetectorConfig.tiny()
    sd = randomized(OfficialTransFusionLSST(cfg).state_dict(), seed=3)
    path = tmp_path_factory.mktemp("official") / "transfusion_l_sst.pth"
    torch.save({"meta": {"epoch": 20, "config": "model: ...", "CLASSES": ["car"]}, "state_dict": sd}, path)
    return cfg, sd, path


def test_load_official_reads_an_mmcv_checkpoint(official_ckpt):
    cfg, sd, path = official_ckpt
    model = Detector(cfg)
    report = load_official(model, path, strict=True)
    assert report.layout == DETECTOR_LAYOUT and report.source == str(path) and len(report.mapped) == len(sd)
    own = model.state_dict()
    assert torch.equal(own["head.shared_conv.weight"], sd["heads.object.shared_conv.weight"])
    assert '"missing": []' in report.to_json() and "0 tensors mapped" not in report.summary()


def test_load_official_refuses_pickled_objects_unless_trusted(tmp_path, official_ckpt):
    cfg, sd, _ = official_ckpt
    path = tmp_path / "with_objects.pth"
    torch.save({"meta": {"best": fractions.Fraction(1, 3)}, "state_dict": sd}, path)
    with pytest.raises(InteropError, match="trust_pickle"):
        load_official(Detector(cfg), path)
    assert load_official(Detector(cfg), path, trust_pickle=True).missing == ()


def test_load_official_bad_inputs(tmp_path, official_ckpt):
    cfg, sd, _ = official_ckpt
    with pytest.raises(InteropError, match="no such checkpoint"):
        load_official(Detector(cfg), tmp_path / "absent.pth")
    other = tmp_path / "other.pth"
    torch.save({"state_dict": {"backbone.conv1.weight": torch.zeros(1)}}, other)
    with pytest.raises(InteropError, match="not an official UniM²AE checkpoint"):
        load_official(Detector(cfg), other)
    partial = tmp_path / "partial.pth"
    torch.save({k: v for k, v in sd.items() if not k.startswith("heads.")} | {"decoder.x.weight": torch.zeros(1)},
               partial)
    with pytest.raises(InteropError, match="have no source"):
        load_official(Detector(cfg), partial, strict=True)
    wider = dataclasses.replace(cfg, head=dataclasses.replace(cfg.head, head_conv=8))
    with pytest.raises(InteropError, match="do not fit"):
        load_official(Detector(wider), official_ckpt[2])
    assert detect_layout(["encoders.lidar.backbone.block_list.0.x", "fuser.layers.0.y"]) == PRETRAIN_LAYOUT
