"""``unim2ae reproduce --budget smoke`` end to end on a tiny synthetic world; a rerun skips every finished run;
an interrupted fine-tuning run is resumed (not restarted) and lands on the same losses."""

from __future__ import annotations

import csv
import dataclasses
import shutil

import pytest

from unim2ae.cli import main
from unim2ae.experiments.budgets import BUDGETS
from unim2ae.experiments.pipeline import reproduce
from unim2ae.experiments.probe import read_results
from unim2ae.experiments.runner import FinetuneJob, Reproduction, checkpoint_step, training_records
from unim2ae.experiments.tables import TABLES
from unim2ae.experiments.tasks import TASKS
from unim2ae.experiments.variants import VARIANTS
from unim2ae.experiments.world import sources


@pytest.fixture(scope="module")
def smoke(tmp_path_factory):
    out = tmp_path_factory.mktemp("reproduce") / "smoke"
    assert main(["reproduce", "--budget", "smoke", "--out", str(out)]) == 0
    return out


def _metrics_files(out):
    return {p: p.read_bytes() for p in sorted(out.rglob("metrics.jsonl"))}


@pytest.mark.slow
def test_smoke_reports_every_table_from_complete_rows(smoke):
    text = (smoke / "report.md").read_text()
    for t in TABLES.values():
        assert t.title in text, t.name
        for c in t.claims:
            assert c.text in text
    assert "budget: **smoke**" in text and "seeds: 1" in text and "wall time" in text
    assert "n/a: no LiDAR encoder" in text  # camera-only pre-training cannot feed the LiDAR detector
    for png in ("data_efficiency.png", "curves_detection.png", "curves_pretrain.png", "curves_detection_fusion.png",
                "curves_segmentation.png"):
        assert (smoke / png).stat().st_size > 5_000 and f"]({png})" in text
    with open(smoke / "results.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 32
    by_task = {}
    for r in rows:
        by_task.setdefault(r["task"], []).append(r["variant"])
        assert r["seed"] == "0" and float(r["fraction"]) in (0.2, 1.0)
        for m in TASKS[r["task"]].metrics:
            assert r[m] != "" and 0.0 <= float(r[m]) <= 100.0, (r["run"], m)
        assert int(r["finetune_steps"]) == 1
        assert int(r["pretrain_steps"]) == (1 if VARIANTS[r["variant"]].pretrained else 0)
    # 12 + the paper-loss UniM2AE (lidar_loss) at 20 and 100 % + the module ablation's paper-loss variants at 20 %
    # + scratch and the paper-loss UniM2AE at LiDAR width 64 (lidar_width) at 20 %
    assert len(by_task["detection"]) == 19
    for task, variants in (("detection_fusion", ["scratch", "unim2ae"]), ("detection_mmim", ["scratch", "unim2ae"]),
                           ("segmentation_camera", ["scratch", "unim2ae", "unim2ae_paper_loss"]),
                           ("segmentation_fusion", ["scratch", "unim2ae", "unim2ae_paper_loss"]),
                           ("segmentation_mmim", ["scratch", "unim2ae", "unim2ae_paper_loss"])):
        assert sorted(by_task[task]) == variants, task
    # every row of the new tables has a number in each metric cell (none left as a dash)
    for t in (TABLES["detection_fusion"], TABLES["segmentation"], TABLES["lidar_loss"],
              TABLES["lidar_loss_segmentation"], TABLES["module_ablation_paper_loss"], TABLES["lidar_width"]):
        section = text.split(f"### {t.title}")[1].split("Claims")[0]
        for row in t.runnable_rows:
            line = next(s for s in section.splitlines() if s.startswith(f"| {' | '.join(row.marks)} |"))
            assert "\u2014 /" not in line and line.rstrip().endswith("| 1 |"), line
    # the fusion detectors started from their stage-1 LiDAR detector and (UniM2AE) the export's camera encoder
    import json

    init = json.loads((smoke / "detection_fusion/unim2ae/f100/seed0/init.json").read_text())
    assert set(init) == {"stage1", "encoders"}
    assert init["stage1"]["source"].endswith("detection/unim2ae/f100/seed0")
    assert init["encoders"]["loaded"] and all(k.startswith("camera.") for k in init["encoders"]["loaded"])
    mmim = json.loads((smoke / "detection_mmim/unim2ae/f100/seed0/init.json").read_text())
    assert any(k.startswith("mmim.") for k in mmim["encoders"]["loaded"])
    assert set(json.loads((smoke / "detection_fusion/scratch/f100/seed0/init.json").read_text())) == {"stage1"}
    # the wide export loads into the wide detector (an export of another shape would not)
    wide = json.loads((smoke / "detection/unim2ae_paper_loss_lidar64/f020/seed0/init.json").read_text())
    assert wide["encoders"]["loaded"] and all(k.startswith("lidar.") for k in wide["encoders"]["loaded"])
    seg = json.loads((smoke / "segmentation_camera/unim2ae/f100/seed0/init.json").read_text())
    assert seg["encoders"]["loaded"] and all(k.startswith("camera.") for k in seg["encoders"]["loaded"])
    # the claims are computed (one seed: never a verdict)
    assert "not enough seeds" in text and "holds," not in text
    # the frozen probe: the random encoder and every pre-training with a LiDAR encoder, both probe kinds
    assert "Frozen probe" in text and "> random encoder (linear probe, held-out IoU): not enough seeds" in text
    assert "LiDAR width 64 > random encoder of its shape (conv probe, held-out IoU): not enough seeds" in text
    from unim2ae.experiments.probe import read_results
    from unim2ae.experiments.variants import variant

    probed = {p.stem for p in (smoke / "probe").glob("*.json")}
    assert "scratch" in probed and "camera_only" not in probed
    # a random encoder of each model shape (the LiDAR width table's is twice as wide)
    assert probed == {"scratch", "scratch_lidar64"} | {v.name for v in map(variant, {r["variant"] for r in rows})
                                                       if v.pretrained and v.has_lidar}
    for name in probed:
        res = read_results(smoke / "probe" / f"{name}.json")
        assert {(r.probe, r.seed) for r in res} == {("linear", 0), ("conv", 0)}
        assert all(0.0 <= r.val_iou <= 100.0 for r in res)
    # the plan has segmentation runs, so the same encoders are probed for the six map classes too
    assert {p.stem for p in (smoke / "probe" / "map").glob("*.json")} == probed
    for name in probed:
        res = read_results(smoke / "probe" / "map" / f"{name}.json")
        assert {(r.probe, r.seed, r.target) for r in res} == {("linear", 0, "map"), ("conv", 0, "map")}
        assert all(len(r.class_iou) == 6 and 0.0 <= r.val_iou <= 100.0 for r in res)
    assert "### Frozen probe: BEV map layers" in text and "| drivable_area |" in text
    # and every probed camera encoder (the random one, each pre-training with a camera) for the map on the ground
    cameras = {p.stem for p in (smoke / "probe" / "camera_map").glob("*.json")}
    assert cameras == {"scratch", "scratch_lidar64"} | {v.name for v in map(variant, {r["variant"] for r in rows})
                                                        if v.pretrained and "model.modalities=lidar" not in v.overrides}
    for name in cameras:
        res = read_results(smoke / "probe" / "camera_map" / f"{name}.json")
        assert {(r.probe, r.seed, r.target) for r in res} == {("linear", 0, "camera_map"), ("conv", 0, "camera_map")}
        assert all(len(r.class_iou) == 6 and 0.0 <= r.val_iou <= 100.0 for r in res)
    assert "### Frozen probe: BEV map layers from the frozen camera encoder" in text
    assert "> random encoder (conv probe, held-out mIoU): not enough seeds" in text


@pytest.mark.slow
def test_smoke_rerun_skips_every_finished_run(smoke):
    before = _metrics_files(smoke)
    outcome = reproduce("smoke", smoke, log=lambda _: None)
    assert outcome.actions and {state for _, state in outcome.actions} == {"complete"}
    assert _metrics_files(smoke) == before  # no new step anywhere
    assert len(outcome.rows) == 32 and outcome.commands == ()


@pytest.mark.slow
def test_interrupted_finetuning_is_resumed(smoke, tmp_path):
    # the detection length comes from task_finetune_steps, not finetune_steps
    budget = dataclasses.replace(BUDGETS["smoke"], finetune_steps=1, task_finetune_steps=(("detection", 2),))
    train, val = sources(budget, tmp_path, str(smoke / "data"), log=lambda _: None)
    job = FinetuneJob("detection", "scratch", 1.0, 0)
    first = Reproduction(budget, tmp_path, train, val, log=lambda _: None)
    metrics = first.ensure_finetune(job)
    run = first.finetune_dir(job)
    assert metrics is not None and checkpoint_step(run) == 2 and first.actions == [(job.rel_dir, "new")]
    losses = {r["step"]: r["loss"] for r in training_records(run)}
    shutil.rmtree(run / "checkpoints" / "step_00000002")  # as if killed between the two checkpoints

    again = Reproduction(budget, tmp_path, train, val, log=lambda _: None)
    assert again.ensure_finetune(job) is not None
    assert again.actions == [(job.rel_dir, "partial")]
    assert checkpoint_step(run) == 2
    assert {r["step"]: r["loss"] for r in training_records(run)} == losses  # exact resume, not a restart
    from unim2ae.train.logging import read_metrics

    assert [r["step"] for r in read_metrics(run) if r.get("event") == "resume"] == [1]


@pytest.mark.slow
def test_run_stopped_before_its_first_checkpoint_is_restarted(smoke, tmp_path):
    budget = dataclasses.replace(BUDGETS["smoke"], finetune_steps=1)
    train, val = sources(budget, tmp_path, str(smoke / "data"), log=lambda _: None)
    job = FinetuneJob("detection", "scratch", 1.0, 0)
    rep = Reproduction(budget, tmp_path, train, val, log=lambda _: None)
    run = rep.finetune_dir(job)
    run.mkdir(parents=True)
    (run / "config.yaml").write_text("task: detection\n")  # what a run killed before step 1 leaves
    (run / "metrics.jsonl").write_text('{"event": "start"}\n')
    assert rep.ensure_finetune(job) is not None and rep.actions == [(job.rel_dir, "new")]
    assert checkpoint_step(run) == 1


@pytest.mark.slow
def test_jobs_run_the_pretraining_and_finetunings_in_worker_processes_with_the_same_result(smoke, tmp_path):
    out = tmp_path / "parallel"
    shutil.copytree(smoke, out)
    jobs = [FinetuneJob("detection", "scratch", 1.0, 0), FinetuneJob("detection", "unim2ae", 1.0, 0)]
    for rel in ("pretrain/unim2ae", *(j.rel_dir for j in jobs)):
        shutil.rmtree(out / rel)
    outcome = reproduce("smoke", out, data=str(smoke / "data"), only=["detection"], jobs=2, log=lambda _: None)
    states = dict(outcome.actions)
    assert states["pretrain/unim2ae"] == "new" and all(states[j.rel_dir] == "new" for j in jobs)
    assert (out / "pretrain/unim2ae/encoders.safetensors").is_file()  # exported in its worker
    # the probe of the new export was made in a worker too (the random encoder's was current and kept)
    assert states["probe/unim2ae.json"] == "new" and states["probe/scratch.json"] == "complete"
    probed = {(r.variant, r.probe, r.seed): r.val_iou for r in read_results(smoke / "probe/unim2ae.json")}
    assert {(r.variant, r.probe, r.seed): r.val_iou for r in read_results(out / "probe/unim2ae.json")} == \
        pytest.approx(probed, abs=1e-3)
    with open(smoke / "results.csv", newline="") as f:
        before = {r["run"]: r for r in csv.DictReader(f)}
    rows = {r["run"]: r for r in outcome.rows}
    assert set(rows) == {j.rel_dir for j in jobs}
    for job in jobs:  # the same run as the sequential path made: same step, same loss, evaluated
        r, ref = rows[job.rel_dir], before[job.rel_dir]
        assert r["finetune_steps"] == 1 and (out / job.rel_dir / "eval" / "metrics_summary.json").is_file()
        assert r["final_loss"] == pytest.approx(float(ref["final_loss"]), rel=1e-4)
    with pytest.raises(ValueError, match="--jobs must be >= 1"):
        reproduce("smoke", out, data=str(smoke / "data"), only=["detection"], jobs=0, log=lambda _: None)


def test_report_only_trains_nothing_and_lists_what_is_missing(smoke, tmp_path):
    # a copy of the finished smoke folder with one fine-tuning run and one probe removed
    out = tmp_path / "partial"
    shutil.copytree(smoke, out)
    job = FinetuneJob("detection", "unim2ae", 1.0, 0)
    shutil.rmtree(out / job.rel_dir)
    (out / "probe" / "scratch.json").unlink()
    before = _metrics_files(out)
    outcome = reproduce("smoke", out, data=str(smoke / "data"), report_only=True, log=lambda _: None)
    assert _metrics_files(out) == before and not (out / job.rel_dir).exists()  # nothing trained
    assert (job.rel_dir, "new") in outcome.actions
    assert len(outcome.rows) == 31  # every complete run is still reported
    text = (out / "report.md").read_text()
    assert "Not complete yet" in text and f"# not complete: {job.rel_dir} (new)" in text
    assert "# not complete: probe/scratch.json (frozen probe)" in text
    assert "unim2ae reproduce --budget smoke --out" in text


def test_pretrain_seeds_add_pretrainings_and_runs_beside_the_existing_ones(smoke, tmp_path):
    import json

    from safetensors.torch import load_file

    out = tmp_path / "pseeds"
    shutil.copytree(smoke, out)
    outcome = reproduce("smoke", out, data=str(smoke / "data"), only=["detection"], seeds=2, pretrain_seeds=2,
                        log=lambda _: None)
    states = dict(outcome.actions)
    assert states["pretrain/unim2ae"] == "complete" and states["pretrain/unim2ae_pre1"] == "new"
    assert states["detection/unim2ae/f100/seed0"] == "complete"  # seed 0 keeps the first pre-training's run
    assert states["detection/unim2ae/f100/seed1_pre1"] == "new" and states["detection/scratch/f100/seed1"] == "new"
    cfg = (out / "pretrain/unim2ae_pre1/config.yaml").read_text()
    assert "seed: 1" in cfg and "seed: 1" not in (out / "pretrain/unim2ae/config.yaml").read_text()
    a = load_file(out / "pretrain/unim2ae/encoders.safetensors")
    b = load_file(out / "pretrain/unim2ae_pre1/encoders.safetensors")
    assert any(not (a[k] == b[k]).all() for k in a)  # another initialisation: another encoder
    init = json.loads((out / "detection/unim2ae/f100/seed1_pre1/init.json").read_text())
    assert init["encoders"]["source"].endswith("pretrain/unim2ae_pre1/encoders.safetensors")
    rows = {r["run"]: r for r in outcome.rows}
    assert rows["detection/unim2ae/f100/seed1_pre1"]["pretrain_seed"] == 1
    assert rows["detection/unim2ae/f100/seed0"]["pretrain_seed"] == 0
    assert "detection/unim2ae/f100/seed1" not in rows  # the run from pre-training 0 is not this plan's
    assert "2 pre-trainings per variant" in (out / "report.md").read_text()
    with pytest.raises(ValueError, match="--pretrain-seeds must be >= 1"):
        reproduce("smoke", out, data=str(smoke / "data"), only=["detection"], pretrain_seeds=0, log=lambda _: None)
