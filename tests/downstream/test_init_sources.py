"""Named --init sources: the two-stage fusion recipe loads the stage-1 LiDAR detector (shape mismatches skipped and
reported, as official) and the pre-trained Swin + MMIM from the export; the fusion presets hold the official
schedules."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from unim2ae.commands.export import parts_of
from unim2ae.downstream import run_config as frc
from unim2ae.downstream.detection.model import Detector, DetectorConfig, with_camera
from unim2ae.downstream.init import InitError, load_sources, parse_sources
from unim2ae.models.unim2ae import UniM2AE
from unim2ae.presets import tiny
from unim2ae.train.checkpoint import save_checkpoint, state_dict_for_saving
from unim2ae.train.export import export_parts


def _perturbed(model):
    with torch.no_grad():
        for p in model.parameters():
            p.add_(torch.randn_like(p))
    return model


@pytest.fixture(scope="module")
def sources(tmp_path_factory):
    torch.manual_seed(0)
    root = tmp_path_factory.mktemp("init_sources")
    pre = _perturbed(UniM2AE(tiny()))
    export = root / "encoders.safetensors"
    export_parts(pre, parts_of(pre), export)
    stage1 = _perturbed(Detector(DetectorConfig.tiny()))
    cfg = dataclasses.replace(frc.run_preset("tiny"), model=DetectorConfig.tiny())
    save_checkpoint(root / "run_l" / "checkpoints", 1, state_dict_for_saving(stage1), {}, frc.dumps(cfg), 1)
    return pre, export, stage1, root / "run_l"


def test_parse_sources():
    assert parse_sources(["a.safetensors"]) == {"encoders": "a.safetensors"}
    assert parse_sources(["stage1=r", "encoders=e"]) == {"stage1": "r", "encoders": "e"}
    for bad in (["x=1"], ["stage1=a", "stage1=b"], ["stage1="]):
        with pytest.raises(InitError):
            parse_sources(bad)


@pytest.mark.parametrize("fuser", ["conv", "mmim"])
def test_two_stage_recipe_loads_stage1_then_the_pretrained_camera_and_mmim(sources, fuser):
    pre, export, stage1, run_l = sources
    model = Detector(with_camera(DetectorConfig.tiny(), fuser))
    fresh = {k: v.clone() for k, v in model.state_dict().items()}
    reports = load_sources(model, [f"stage1={run_l}", f"encoders={export}"], "both", fuser)
    by_name = {r.name: r for r in reports}
    sd, s1, pre_sd = model.state_dict(), stage1.state_dict(), pre.state_dict()
    # stage 1: the whole LiDAR detector where shapes match
    for k in by_name["stage1"].loaded:
        assert torch.equal(sd[k], s1[k]), k
    assert all(k.startswith(("lidar.", "attached.", "decoder.", "head.")) for k in by_name["stage1"].loaded)
    if fuser == "mmim":  # 2-D attached convs vs the MMIM detector's 3-D ones: skipped, BN parameters loaded
        assert by_name["stage1"].skipped == tuple(f"attached.convs.{i}.0.weight" for i in range(3))
        assert "attached.convs.0.1.weight" in by_name["stage1"].loaded  # the BN scale has the same shape
    else:
        assert by_name["stage1"].skipped == ()
    # encoders: the camera (and MMIM), never the LiDAR encoder once stage 1 gave it
    loaded = set(by_name["encoders"].loaded)
    assert loaded and all(k.startswith(("camera.", "mmim.")) for k in loaded)
    assert any(k.startswith("mmim.") for k in loaded) == (fuser == "mmim")
    for k in loaded:
        assert torch.equal(sd[k], pre_sd[k]), k
    # everything else keeps its initialisation (camera neck, view transform, fuser / deblocks)
    touched = loaded | set(by_name["stage1"].loaded)
    for k, v in sd.items():
        if k not in touched:
            assert torch.equal(v, fresh[k]), k


def test_stage1_needs_a_lidar_detector_and_a_fusion_model(sources, tmp_path):
    pre, export, _, run_l = sources
    with pytest.raises(InitError, match="second stage"):
        load_sources(Detector(DetectorConfig.tiny()), [f"stage1={run_l}"], "lidar")
    run_pre = tmp_path / "pre"
    from unim2ae.train import run_config as rc

    save_checkpoint(run_pre / "checkpoints", 1, state_dict_for_saving(pre), {}, rc.dumps(rc.run_preset("tiny")), 1)
    with pytest.raises(InitError, match="LiDAR-only detection"):
        load_sources(Detector(with_camera(DetectorConfig.tiny(), "conv")), [f"stage1={run_pre}"], "both")


def test_fusion_presets_hold_the_official_schedules():
    conv, mmim = frc.run_preset("paper", "both", "conv"), frc.run_preset("paper", "both", "mmim")
    for cfg, lr, epochs, batch in ((conv, 2e-4, 6, 4), (mmim, 1e-4, 10, 2)):
        t = cfg.train
        assert (t.lr, t.epochs, t.batch_size, t.lr_policy, t.momentum_policy) == (lr, epochs, batch, "cosine_epoch",
                                                                                 "cyclic")
        assert (t.warmup_steps, t.warmup_ratio, t.min_lr_ratio) == (500, 0.33333333, 1e-3)
        assert cfg.data.load_images and cfg.data.gt_paste_stop_epoch == -1 and cfg.cbgs
        assert frc.loads(frc.dumps(cfg)) == cfg
    assert conv.model.lidar.grid.grid_size == (720, 720, 1) and conv.model.vtransform.grid.grid_size == (720, 720, 1)
    assert mmim.model.lidar.grid.grid_size == (720, 720, 2) and mmim.model.vtransform.grid.grid_size == (720, 720, 2)
    assert mmim.model.vtransform.keep_z and mmim.model.vtransform.num_depth_bins == 118


def test_swin_source_loads_microsoft_and_mmdet_layouts(tmp_path):
    """--init swin=…: an ImageNet Swin (Microsoft names) lands as is; an mmdet one (nuImages detectors) is renamed
    and its PatchMerging tensors reordered from mmdet's Unfold channel order."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).parent / "interop"))
    from interop_mirror import MicrosoftSwin, official_convert, randomized

    from unim2ae.downstream.interop.transforms import unfold_merge_to_ours

    cfg = with_camera(DetectorConfig.tiny(), "conv")
    microsoft = randomized(MicrosoftSwin(cfg.camera).state_dict(), seed=7)
    path = tmp_path / "swin_imagenet.pth"
    torch.save({"model": microsoft}, path)
    model = Detector(cfg)
    (report,) = load_sources(model, [f"swin={path}"], "both", "conv")
    assert report.name == "swin" and report.kind == "microsoft Swin"
    sd = model.state_dict()
    for k in report.loaded:
        assert torch.equal(sd[k], microsoft[k.removeprefix("camera.")]), k
    # only the downstream out-norms of stages 1 and 2 are new (mmdet norm1 / norm2; norm3 is the Swin's norm)
    assert report.missing == ("camera.norm1.bias", "camera.norm1.weight", "camera.norm2.bias", "camera.norm2.weight")
    # the same Swin under mmdet names, as a nuImages detector stores it
    mmdet = {k.replace("encoders.camera.backbone.", "backbone."): v
             for k, v in official_convert({"camera_encoder.backbone.encoder." + k: v
                                           for k, v in microsoft.items()}).items()}
    mm_path = tmp_path / "swin_nuimages.pth"
    torch.save({"state_dict": mmdet, "meta": {}}, mm_path)
    model = Detector(cfg)
    (report,) = load_sources(model, [f"swin={mm_path}"], "both", "conv")
    assert report.kind == "mmdet Swin" and len(report.loaded) == 80  # all but the 5 derived index buffers
    sd = model.state_dict()
    red = "layers.0.downsample.reduction.weight"
    assert torch.equal(sd[f"camera.{red}"], unfold_merge_to_ours(red, microsoft[red]))
    qkv = "layers.0.blocks.0.attn.qkv.weight"
    assert torch.equal(sd[f"camera.{qkv}"], microsoft[qkv])
    with pytest.raises(InitError, match="no camera encoder"):
        load_sources(Detector(DetectorConfig.tiny()), [f"swin={path}"], "lidar")
