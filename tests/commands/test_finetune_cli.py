"""``unim2ae finetune / evaluate --checkpoint / visualize`` for detection, end to end on the tiny preset and a tiny
synthetic dataroot, initialised from a pre-training export."""

from __future__ import annotations

import json
import math
import shutil

import pytest
import torch

from unim2ae.cli import main
from unim2ae.commands.export import parts_of
from unim2ae.downstream import run_config as frc
from unim2ae.models.unim2ae import UniM2AE
from unim2ae.presets import tiny
from unim2ae.train.checkpoint import list_checkpoints, load_checkpoint
from unim2ae.train.export import export_parts
from unim2ae.train.logging import read_metrics


@pytest.fixture(scope="module")
def det_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("det_demo") / "data"
    assert main(["make-demo-data", str(root), "--scenes", "1", "--samples-per-scene", "2", "--seed", "0",
                 "--image-size", "352", "198", "--azimuth-steps", "256", "--quiet"]) == 0
    return root


@pytest.fixture(scope="module")
def encoders(tmp_path_factory):
    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("export") / "encoders.safetensors"
    model = UniM2AE(tiny())
    export_parts(model, parts_of(model), path)
    return path


def _losses(run):
    return {r["step"]: r["loss"] for r in read_metrics(run) if "loss" in r}


@pytest.mark.slow
def test_finetune_from_an_export_resume_evaluate_visualize(det_root, encoders, tmp_path, capsys):
    run = tmp_path / "run"
    args = ["finetune", "--task", "detection", "--data", str(det_root), "--preset", "tiny", "--init", str(encoders),
            "--out", str(run), "--steps", "2", "--batch-size", "1", "--train.ckpt_interval=1",
            "--train.progress", "false"]
    assert main(args) == 0
    printed = capsys.readouterr().out
    assert "tensors loaded" in printed and "lidar.encoder, lidar.vfe" in printed
    cfg = frc.load(run / "config.yaml")
    assert cfg.task == "detection" and cfg.preset == "tiny" and cfg.init == (f"encoders={encoders.resolve()}",)
    assert cfg.train.lr_policy == "cyclic" and cfg.train.momentum_policy == "cyclic"
    assert cfg.data.base.resize_lim[0] > frc.run_preset("tiny").data.base.resize_lim[0]  # 352-px images
    init = json.loads((run / "init.json").read_text())["encoders"]
    assert init["kind"] == "export" and init["missing"] == []
    assert {k.split(".")[0] + "." + k.split(".")[1] for k in init["loaded"]} == {"lidar.vfe", "lidar.encoder"}
    recs = [r for r in read_metrics(run) if "loss" in r]
    assert [r["step"] for r in recs] == [1, 2] and all(math.isfinite(r["loss"]) for r in recs)
    assert {"terms/det_heatmap", "terms/det_cls", "terms/det_bbox", "beta1"} <= set(recs[0])

    # the same directory is refused; a resumed run continues bit-exactly
    assert main(args) == 2
    again = tmp_path / "again"
    shutil.copytree(run, again)
    shutil.rmtree(again / "checkpoints" / "step_00000002")
    assert main(["finetune", "--resume", str(again)]) == 0
    assert _losses(again) == _losses(run)
    a, b = load_checkpoint(run), load_checkpoint(again)
    assert b.step == 2 and all(torch.equal(a.weights[k], b.weights[k]) for k in a.weights)
    assert main(["finetune", "--resume", str(again), "--init", str(encoders)]) == 2  # cannot change on resume

    # evaluate the checkpoint on the scene through the devkit
    scene = json.loads((det_root / "v1.0-mini" / "scene.json").read_text())[0]["name"]
    out = tmp_path / "eval"
    capsys.readouterr()
    assert main(["evaluate", "--checkpoint", str(run), "--data", str(det_root), "--version", "v1.0-mini",
                 "--scenes", scene, "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "mAP:" in printed and "NDS:" in printed
    summary = json.loads((out / "metrics_summary.json").read_text())
    assert 0.0 <= summary["mean_ap"] <= 1.0
    results = json.loads((out / "results_nusc.json").read_text())["results"]
    samples = json.loads((det_root / "v1.0-mini" / "sample.json").read_text())
    assert set(results) == {s["token"] for s in samples}

    # pictures: boxes over the points and in the six cameras
    viz = tmp_path / "viz"
    assert main(["visualize", "--checkpoint", str(run), "--out", str(viz), "--score-threshold", "0"]) == 0
    for name in ("det_bev_0.png", "det_cam_0.png", "loss_curve.png"):
        assert (viz / name).stat().st_size > 10_000, name
    assert [p.name for p in list_checkpoints(run / "checkpoints")] == ["step_00000001", "step_00000002"]


def test_finetune_bad_inputs_are_refused(det_root, encoders, tmp_path, capsys):
    base = ["finetune", "--task", "detection", "--data", str(det_root), "--preset", "tiny", "--out",
            str(tmp_path / "r"), "--steps", "1"]
    assert main(base) == 2
    assert "--init none" in capsys.readouterr().err
    assert main(["finetune", "--data", str(det_root), "--init", "none", "--out", str(tmp_path / "r")]) == 2
    assert "--task detection" in capsys.readouterr().err
    assert main(base + ["--init", str(tmp_path / "nothing.safetensors")]) == 2
    assert "no such export file" in capsys.readouterr().err
    not_export = tmp_path / "x.safetensors"
    not_export.write_bytes(b"garbage")
    assert main(base + ["--init", str(not_export)]) == 2
    assert "not a unim2ae export" in capsys.readouterr().err
    # the paper preset pastes GT objects: without a database it says how to get one
    assert main(["finetune", "--task", "detection", "--data", str(det_root), "--preset", "paper", "--init", "none",
                 "--out", str(tmp_path / "p"), "--steps", "1"]) == 2
    assert "build-gt-database" in capsys.readouterr().err


@pytest.mark.slow
def test_two_stage_fusion_recipe_through_the_cli(det_root, encoders, tmp_path, capsys):
    """Stage 1: the LiDAR-only detector; stage 2: UniM2AE w/MMIM from it plus the pre-trained Swin and MMIM."""
    common = ["--task", "detection", "--data", str(det_root), "--preset", "tiny", "--steps", "1", "--batch-size", "1",
              "--train.progress", "false"]
    stage1 = tmp_path / "stage1"
    assert main(["finetune", *common, "--init", str(encoders), "--out", str(stage1)]) == 0
    run = tmp_path / "stage2"
    capsys.readouterr()
    assert main(["finetune", *common, "--modalities", "both", "--fuser", "mmim", "--init", f"stage1={stage1}",
                 "--init", f"encoders={encoders}", "--out", str(run)]) == 0
    printed = capsys.readouterr().out
    assert "init stage1 from stage-1 detector" in printed and "init encoders from export" in printed
    assert "camera + lidar, mmim fuser" in printed
    init = json.loads((run / "init.json").read_text())
    assert set(init) == {"stage1", "encoders"}
    assert {k.split(".")[0] for k in init["encoders"]["loaded"]} == {"camera", "mmim"}
    assert init["stage1"]["skipped"] == [f"attached.convs.{i}.0.weight" for i in range(3)]
    cfg = frc.load(run / "config.yaml")
    assert cfg.model.modalities == "both" and cfg.model.fuser == "mmim" and cfg.data.load_images
    recs = [r for r in read_metrics(run) if "loss" in r]
    assert len(recs) == 1 and math.isfinite(recs[0]["loss"])
    # --fuser without --modalities both, and stage1 for a LiDAR-only run, are refused
    assert main(["finetune", *common, "--fuser", "mmim", "--init", "none", "--out", str(tmp_path / "x")]) == 2
    assert main(["finetune", *common, "--init", f"stage1={stage1}", "--out", str(tmp_path / "y")]) == 2
    assert "second stage" in capsys.readouterr().err


@pytest.mark.slow
def test_segmentation_finetune_and_evaluate(det_root, encoders, tmp_path, capsys):
    """Camera-only BEV map segmentation from the pre-trained Swin, then mIoU through the map expansion rasters."""
    run = tmp_path / "seg"
    assert main(["finetune", "--task", "segmentation", "--data", str(det_root), "--preset", "tiny", "--init",
                 str(encoders), "--out", str(run), "--steps", "2", "--batch-size", "1",
                 "--train.progress", "false"]) == 0
    printed = capsys.readouterr().out
    assert "init encoders from export" in printed and "(task segmentation, camera" in printed
    init = json.loads((run / "init.json").read_text())["encoders"]
    assert init["loaded"] and all(k.startswith("camera.") for k in init["loaded"])
    cfg = frc.load_any(run / "config.yaml")
    assert cfg.task == "segmentation" and cfg.model.modalities == "camera"
    recs = [r for r in read_metrics(run) if "loss" in r]
    assert len(recs) == 2 and {f"terms/seg_{c}" for c in cfg.model.classes} <= set(recs[0])
    scene = json.loads((det_root / "v1.0-mini" / "scene.json").read_text())[0]["name"]
    out = tmp_path / "eval"
    assert main(["evaluate", "--checkpoint", str(run), "--data", str(det_root), "--version", "v1.0-mini",
                 "--scenes", scene, "--out", str(out)]) == 0
    summary = json.loads((out / "metrics_summary.json").read_text())
    assert summary["task"] == "segmentation" and 0.0 <= summary["mIoU"] <= 1.0
    assert "drivable_area/iou@max" in summary and summary["samples"] == 2
    assert "mIoU:" in capsys.readouterr().out
    assert main(["finetune", "--task", "segmentation", "--modalities", "lidar", "--data", str(det_root),
                 "--init", "none", "--out", str(tmp_path / "x")]) == 2
