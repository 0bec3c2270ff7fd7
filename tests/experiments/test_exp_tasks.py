"""The downstream tasks of ``unim2ae reproduce``: metrics read from hand-written evaluation files, the command lines
of each task (fusion: two-stage; segmentation: no GT database, no devkit config), what transfers from each variant,
and claims across two tasks."""

from __future__ import annotations

import json
import math

import pytest

from unim2ae.data.segmentation.rasters import SEG_CLASSES
from unim2ae.downstream.detection.classes import DETECTION_CLASSES
from unim2ae.experiments.report import claim_verdict
from unim2ae.experiments.tables import SEG_CLASS_METRICS, TABLES
from unim2ae.experiments.tasks import TASKS, Source, variant_parts
from unim2ae.experiments.variants import VARIANTS, variant

TRAIN = Source("/d/train", "v1.0-mini")
VAL = Source("/d/val", "v1.0-mini", scenes=("scene-a", "scene-b"))


def _init_sources(args: list[str]) -> list[str]:
    return [args[i + 1] for i, a in enumerate(args) if a == "--init"]


def _detection_summary(tmp_path, mean_ap: float, nds: float) -> None:
    tp = {"trans_err": 0.25, "scale_err": 0.5, "orient_err": 1.0, "vel_err": 0.125, "attr_err": 0.75}
    aps = {c: k / 10 for k, c in enumerate(DETECTION_CLASSES)}
    (tmp_path / "metrics_summary.json").write_text(json.dumps(
        {"mean_ap": mean_ap, "nd_score": nds, "tp_errors": tp, "mean_dist_aps": aps}))


@pytest.mark.parametrize("name", ["detection", "detection_fusion", "detection_mmim"])
def test_detection_tasks_read_the_devkit_summary_in_percent(tmp_path, name):
    _detection_summary(tmp_path, 0.5, 0.625)
    m = TASKS[name].read_metrics(tmp_path)
    assert m["mAP"] == 50.0 and m["NDS"] == 62.5
    assert (m["mATE"], m["mASE"], m["mAOE"], m["mAVE"], m["mAAE"]) == (25.0, 50.0, 100.0, 12.5, 75.0)
    assert [m[f"AP_{c}"] for c in DETECTION_CLASSES] == pytest.approx([10.0 * k for k in range(10)])
    assert set(m) == set(TASKS[name].metrics)


@pytest.mark.parametrize("name", ["segmentation_camera", "segmentation_fusion", "segmentation_mmim"])
def test_segmentation_tasks_read_miou_and_class_ious_in_percent(tmp_path, name):
    ious = {c: (k + 1) / 8 for k, c in enumerate(SEG_CLASSES)}
    summary = {"task": "segmentation", "step": 3, "samples": 2, "mIoU": sum(ious.values()) / 6,
               **{f"{c}/iou@max": v for c, v in ious.items()},
               **{f"{c}/iou@0.35": 0.0 for c in SEG_CLASSES}, "mean/iou@max": sum(ious.values()) / 6}
    (tmp_path / "metrics_summary.json").write_text(json.dumps(summary))
    m = TASKS[name].read_metrics(tmp_path)
    assert set(m) == set(TASKS[name].metrics) == {"mIoU", *SEG_CLASS_METRICS}
    assert m["mIoU"] == pytest.approx(100 * 21 / 48)
    assert [m[f"IoU_{c}"] for c in SEG_CLASSES] == pytest.approx([12.5 * (k + 1) for k in range(6)])
    # a class the file lacks is NaN, not a crash and not a zero
    del summary["divider/iou@max"]
    (tmp_path / "metrics_summary.json").write_text(json.dumps(summary))
    assert math.isnan(TASKS[name].read_metrics(tmp_path)["IoU_divider"])


def test_fusion_detection_is_two_stage_with_the_export_for_the_camera():
    task = TASKS["detection_fusion"]
    args = task.finetune_args(train=TRAIN, preset="tiny", init="/x/enc.safetensors", fraction=1.0, seed=2,
                              gt_database="/gt", stage1="/runs/det")
    assert args[args.index("--task") + 1] == "detection" and args[args.index("--modalities") + 1] == "both"
    assert args[args.index("--fuser") + 1] == "conv" and "--train.seed=2" in args
    assert _init_sources(args) == ["stage1=/runs/det", "encoders=/x/enc.safetensors"]
    assert "--gt-database" not in args  # the fusion presets never paste objects
    scratch = task.finetune_args(train=TRAIN, preset="tiny", init="", fraction=1.0, seed=0, stage1="/runs/det")
    assert _init_sources(scratch) == ["stage1=/runs/det"]
    mmim = TASKS["detection_mmim"].finetune_args(train=TRAIN, preset="paper", init="", fraction=0.2, seed=0)
    assert mmim[mmim.index("--fuser") + 1] == "mmim" and _init_sources(mmim) == ["none"]
    lidar = TASKS["detection"].finetune_args(train=TRAIN, preset="paper", init="/e", fraction=0.2, seed=0,
                                             gt_database="/gt")
    assert "--fuser" not in lidar and lidar[lidar.index("--gt-database") + 1] == "/gt"
    assert lidar[lidar.index("--label-fraction") + 1] == "0.2"


def test_segmentation_commands_ignore_detection_only_options(tmp_path):
    task = TASKS["segmentation_fusion"]
    args = task.finetune_args(train=Source("/d", "v1.0-trainval", split="train"), preset="paper", init="/e",
                              fraction=1.0, seed=0, gt_database="/gt", stage1="/runs/det")
    assert args[:6] == ["--task", "segmentation", "--modalities", "both", "--fuser", "conv"]
    assert "--gt-database" not in args and _init_sources(args) == ["encoders=/e"]
    assert args[args.index("--split") + 1] == "train" and args[args.index("--preset") + 1] == "paper"
    camera = TASKS["segmentation_camera"].finetune_args(train=TRAIN, preset="tiny", init="", fraction=1.0, seed=0)
    assert "--fuser" not in camera and camera[camera.index("--modalities") + 1] == "camera"
    assert task.write_eval_config(tmp_path / "cfg.json", 25.0) == "" and not (tmp_path / "cfg.json").exists()
    ev = task.evaluate_args(tmp_path, VAL, tmp_path / "eval", "/some/devkit.json")
    assert "--config" not in ev and ev[ev.index("--scenes") + 1] == "scene-a,scene-b"
    assert task.keeps_override("train.lr=0.0002") and task.keeps_override("model.lidar.encoder_blocks=2")
    assert not task.keeps_override("model.head.num_proposals=50")  # the detection head has no place here
    assert TASKS["detection"].keeps_override("model.head.num_proposals=50")


def test_what_transfers_from_each_variant():
    assert variant_parts(variant("scratch")) == frozenset()
    assert variant_parts(variant("lidar_only")) == {"lidar"}
    assert variant_parts(variant("camera_only")) == {"camera"}
    assert variant_parts(variant("cl_volume_no_mmim")) == {"lidar", "camera"}
    assert variant_parts(variant("unim2ae")) == {"lidar", "camera", "mmim"}
    fusion, mmim, seg_c = TASKS["detection_fusion"], TASKS["detection_mmim"], TASKS["segmentation_camera"]
    # two-stage: the LiDAR encoder arrives through stage 1, so the export is read only for the camera (and MMIM)
    assert fusion.loads_export(variant("unim2ae")) and not fusion.loads_export(variant("lidar_only"))
    assert fusion.transfers(variant("lidar_only")) == {"lidar"} and fusion.loads_export(variant("camera_only"))
    assert fusion.stage1_variant(variant("camera_only")) == "scratch"  # no LiDAR detector of its own
    assert mmim.transfers(variant("unim2ae")) == {"lidar", "camera", "mmim"}
    assert mmim.transfers(variant("cl_volume_no_mmim")) == {"lidar", "camera"}
    assert seg_c.transfers(variant("lidar_only")) == frozenset() and not seg_c.loads_export(variant("lidar_only"))
    assert TASKS["segmentation_fusion"].loads_export(variant("lidar_only"))


def test_rows_are_not_applicable_exactly_where_nothing_transfers():
    for t in TABLES.values():
        for row in t.rows:
            v = VARIANTS[row.variant]
            nothing = v.pretrained and not TASKS[t.row_task(row)].transfers(v)
            assert bool(row.not_applicable) == nothing, (t.name, row.label)


def _row(task, v, seed, **metrics):
    return {"task": task, "variant": v, "fraction": 1.0, "seed": seed, **metrics}


def test_a_claim_across_two_tasks_pairs_their_rows_by_seed():
    table = TABLES["segmentation"]
    claim = next(c for c in table.claims if c.better_task == "segmentation_mmim")
    rows = [_row("segmentation_mmim", "unim2ae", s, mIoU=20.0 + s) for s in range(3)]
    rows += [_row("segmentation_fusion", "scratch", s, mIoU=10.0 + 2 * s) for s in range(3)]
    rows += [_row("segmentation_camera", "scratch", s, mIoU=90.0) for s in range(3)]  # another task: not the baseline
    v = claim_verdict(table, claim, rows)
    assert v.claim is claim and v.diffs == (10.0, 9.0, 8.0) and v.status == "holds"
    same = next(c for c in table.claims if c.metric == "mIoU" and not c.better_task)  # camera only, one task
    rows += [_row("segmentation_camera", "unim2ae", s, mIoU=80.0) for s in range(3)]
    assert claim_verdict(table, same, rows).diffs == (-10.0, -10.0, -10.0)
    assert claim_verdict(table, same, rows).status == "does not hold"


@pytest.mark.parametrize("table_name, task", [("segmentation", "segmentation_mmim"),
                                              ("detection_fusion", "detection_mmim")])
def test_the_mmim_control_claim_pairs_the_pretrained_mmim_with_the_mmim_fuser_from_scratch(table_name, task):
    table = TABLES[table_name]
    control = next(c for c in table.claims if c.better_task == task and c.worse_task == task)
    assert (control.better, control.worse) == ("unim2ae", "scratch")
    assert any(table.row_task(r) == task and r.variant == "scratch" for r in table.runnable_rows)
    m = control.metric
    rows = [_row(task, "unim2ae", s, **{m: 20.0 + s}) for s in range(3)]
    rows += [_row(task, "scratch", s, **{m: 25.0}) for s in range(3)]  # the MMIM fuser from scratch: the baseline
    rows += [_row(table.task, "scratch", s, **{m: 0.0}) for s in range(3)]  # scratch of the table's own task: not it
    v = claim_verdict(table, control, rows)
    assert v.diffs == (-5.0, -4.0, -3.0) and v.status != "holds"
