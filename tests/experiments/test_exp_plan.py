"""The plan of a reproduction: de-duplicated variants and jobs, the same schedule for every variant of a table."""

from __future__ import annotations

import dataclasses
import json

import pytest

from unim2ae.experiments.budgets import ALL_TABLES, BUDGETS
from unim2ae.experiments.runner import ReproduceError, check_budget_folder, make_plan, run_state
from unim2ae.experiments.tables import TABLES
from unim2ae.experiments.variants import VARIANTS


def test_every_table_row_names_a_variant_and_a_budget_fraction():
    for t in TABLES.values():
        assert t.claims, t.name
        for row in t.rows:
            assert row.variant in VARIANTS and row.fraction in BUDGETS["full"].fractions
            assert len(row.marks) == len(t.layout), (t.name, row.label)
            assert set(row.paper) <= set(t.metrics)
        rows = {(t.row_task(r), r.variant) for r in t.runnable_rows}
        for c in t.claims:
            better_task, worse_task = t.claim_tasks(c)
            assert {(better_task, c.better), (worse_task, c.worse)} <= rows, c.text


def test_paper_loss_module_ablation_is_the_module_ablation_with_only_the_loss_changed():
    from unim2ae.experiments.variants import PAPER_LOSS

    base, twin = TABLES["module_ablation"], TABLES["module_ablation_paper_loss"]
    assert len(base.rows) == len(twin.rows) and len(twin.claims) == 2 * len(base.claims)
    for b, t in zip(base.rows, twin.rows):
        assert (t.marks, t.fraction, t.not_applicable, t.paper) == (b.marks, 0.2, b.not_applicable, {})
        vb, vt = VARIANTS[b.variant], VARIANTS[t.variant]
        if not vb.pretrained or not vb.has_lidar:  # scratch and camera-only (no LiDAR loss) are the same row
            assert t.variant == b.variant
        else:  # the same switches + the paper's loss, nothing else
            assert t.variant != b.variant and vt.overrides == (*vb.overrides, *PAPER_LOSS)
    assert VARIANTS["unim2ae_paper_loss"].overrides == PAPER_LOSS
    assert {c.metric for c in twin.claims} == {"NDS", "mAP"} and {c.fraction for c in twin.claims} == {0.2}
    assert len({c.text for c in twin.claims}) == len(twin.claims)  # each claim line names its metric
    assert all(c.better.endswith("_paper_loss") and (c.worse == "scratch" or c.worse.endswith("_paper_loss"))
               for c in twin.claims)


def test_lidar_width_table_gives_its_shape_to_pretraining_finetuning_and_probe(tmp_path, monkeypatch):
    from unim2ae.experiments.runner import FinetuneJob, Reproduction
    from unim2ae.experiments.tasks import TASKS, Source, lidar_detector_overrides
    from unim2ae.experiments.variants import LIDAR_WIDTH_64, random_twin

    wide, scratch = VARIANTS["unim2ae_paper_loss_lidar64"], VARIANTS["scratch_lidar64"]
    base = VARIANTS["unim2ae_paper_loss"]
    # the same pre-training switches, only the model's shape changed
    assert (wide.overrides, wide.model_overrides) == (base.overrides, LIDAR_WIDTH_64) and not base.model_overrides
    assert not scratch.pretrained and scratch.model_overrides == LIDAR_WIDTH_64
    assert [random_twin(v) for v in (wide, base, scratch)] == ["scratch_lidar64", "scratch", "scratch_lidar64"]
    with pytest.raises(ValueError, match="no scratch variant"):
        random_twin(dataclasses.replace(base, name="odd", model_overrides=("model.lidar.d_model=48",)))
    # the LiDAR-only detector's BEV decoder follows the LiDAR width; the fusion detector's reads the fused channels
    assert lidar_detector_overrides(LIDAR_WIDTH_64) == (*LIDAR_WIDTH_64, "model.bev.in_channels=64")
    assert lidar_detector_overrides((*LIDAR_WIDTH_64, "model.bev.in_channels=7"))[-1] == "model.bev.in_channels=7"
    assert lidar_detector_overrides(()) == ()
    assert TASKS["detection_fusion"].model_overrides(LIDAR_WIDTH_64) == LIDAR_WIDTH_64
    assert TASKS["segmentation_fusion"].model_overrides(LIDAR_WIDTH_64) == LIDAR_WIDTH_64

    # two-stage fusion detection starts from the LiDAR detector of the same shape; a camera-only pre-training of a
    # shape without a scratch model has no stage 1 to start from
    from unim2ae.experiments.runner import stage1_job

    assert stage1_job(FinetuneJob("detection_fusion", wide.name, 1.0, 0)).variant == wide.name
    odd = dataclasses.replace(VARIANTS["camera_only"], name="camera_odd", model_overrides=("model.lidar.d_model=48",))
    monkeypatch.setitem(VARIANTS, odd.name, odd)
    with pytest.raises(ValueError, match="no scratch variant"):
        stage1_job(FinetuneJob("detection_fusion", odd.name, 1.0, 0))

    plan = make_plan(BUDGETS["cpu"], ["lidar_width"], seeds=3, pretrain_seeds=3)
    assert plan.pretrain == ("unim2ae_paper_loss", "unim2ae_paper_loss_lidar64")
    assert {(j.variant, j.fraction) for j in plan.finetune} == {
        (v, 0.2) for v in ("scratch", "unim2ae_paper_loss", "scratch_lidar64", "unim2ae_paper_loss_lidar64")}
    # a random encoder of each shape is probed, each pre-training compared with the one of its shape
    assert [j.variant for j in plan.probe_jobs(BUDGETS["cpu"], 3)] == [
        "scratch", "scratch_lidar64", "unim2ae_paper_loss", "unim2ae_paper_loss_lidar64"]

    # the commands: the pre-training and the fine-tuning both get the shape (and only the wide variants do)
    src = Source(str(tmp_path / "train"), "v1.0-mini")
    rep = Reproduction(BUDGETS["cpu"], tmp_path, src, src, log=lambda _: None)
    calls = []
    rep._main = lambda argv, what: calls.append(argv)  # record, train nothing

    def fake_train(kind, run, new, length, target):
        calls.append([kind, *new])
        rep.actions.append((str(run), "new"))
        return "new"

    rep._train = fake_train
    rep.ensure_pretrain("unim2ae_paper_loss_lidar64")
    rep.ensure_pretrain("unim2ae_paper_loss")
    rep.ensure_finetune(FinetuneJob("detection", "scratch_lidar64", 0.2, 0))
    rep.ensure_finetune(FinetuneJob("detection", "scratch", 0.2, 0))
    shape = [f"--{o}" for o in LIDAR_WIDTH_64]
    wide_pre, narrow_pre, wide_ft, narrow_ft = (c for c in calls if c[0] in ("pretrain", "finetune"))
    assert set(shape) <= set(wide_pre) and "--model.bev.in_channels=64" not in wide_pre
    assert set(shape) | {"--model.bev.in_channels=64"} <= set(wide_ft) and "--init" in wide_ft
    assert not any(a.startswith("--model.lidar.d_model") or a.startswith("--model.bev") for a in narrow_pre + narrow_ft)


def test_smoke_plan_shares_runs_between_tables():
    plan = make_plan(BUDGETS["smoke"], ALL_TABLES, seeds=1)
    # unim2ae is also the 75/70 masking row and the 2-z row; cl_bev is also the 1-z row; camera-only transfers nothing
    assert sorted(plan.pretrain) == sorted(set(VARIANTS) - {"scratch", "scratch_lidar64", "camera_only"})
    # LiDAR detection: 10 variants + scratch at 100 %, + 2 at 20 %, + the paper-loss UniM2AE at 20 and 100 %; fusion
    # detection: scratch and UniM2AE with each fuser; segmentation: scratch, UniM2AE and the paper-loss UniM2AE with
    # each of the three models; the module ablation with the paper's loss: its three new variants at 20 %; the
    # LiDAR width: scratch and the paper-loss UniM2AE at width 64, 20 %
    assert len(plan.finetune) == len(set(plan.finetune)) == 12 + 2 + 4 + 9 + 3 + 2
    assert {j.fraction for j in plan.finetune} == {0.2, 1.0}
    new = [j for j in plan.finetune if j.task != "detection"]
    assert sorted((j.task, j.variant) for j in new) == sorted([
        ("detection_fusion", "scratch"), ("detection_fusion", "unim2ae"), ("detection_mmim", "scratch"),
        ("detection_mmim", "unim2ae"),
        ("segmentation_camera", "scratch"), ("segmentation_camera", "unim2ae"), ("segmentation_fusion", "scratch"),
        ("segmentation_fusion", "unim2ae"), ("segmentation_mmim", "scratch"), ("segmentation_mmim", "unim2ae"),
        ("segmentation_fusion", "unim2ae_paper_loss"), ("segmentation_camera", "unim2ae_paper_loss"),
        ("segmentation_mmim", "unim2ae_paper_loss")])
    assert all(j.fraction == 1.0 and j.seed == 0 for j in new)


def test_fusion_detection_plans_its_stage1_run_first():
    from unim2ae.experiments.runner import FinetuneJob, stage1_job

    plan = make_plan(BUDGETS["smoke"], ("detection_fusion",), seeds=2)
    assert plan.pretrain == ("unim2ae",)
    order = {j: k for k, j in enumerate(plan.finetune)}
    fusion = [j for j in plan.finetune if j.task != "detection"]
    assert len(fusion) == 4 * 2 and len(plan.finetune) == 6 * 2  # + the LiDAR detectors of scratch and UniM2AE
    for j in fusion:
        first = stage1_job(j)
        assert first == FinetuneJob("detection", j.variant, j.fraction, j.seed) and order[first] < order[j]
    # --jobs: a fusion run waits for its stage 1 and for the pre-training of its variant; scratch waits for nothing
    from unim2ae.experiments.parallel import PretrainJob, dependencies

    pre = PretrainJob("unim2ae")
    graph = dependencies([pre], plan.finetune)
    assert list(graph)[0] == pre and graph[pre] == frozenset()  # the pre-training is the first to start
    for j in plan.finetune:
        expected = {stage1_job(j)} - {None} | ({pre} if j.variant != "scratch" else set())
        assert graph[j] == expected, j
    assert graph[FinetuneJob("detection", "scratch", 1.0, 0)] == frozenset()
    fusion_1 = FinetuneJob("detection_fusion", "unim2ae", 1.0, 1)
    assert graph[fusion_1] == {pre, FinetuneJob("detection", "unim2ae", 1.0, 1)}
    assert dependencies([], plan.finetune)[FinetuneJob("detection", "unim2ae", 1.0, 0)] == frozenset()  # complete
    # the probes: the random encoder's waits for nothing, a pre-trained one's for its first pre-training; they
    # start after the pre-trainings and before the fine-tunings
    from unim2ae.experiments.parallel import ProbeJob

    probes = plan.probe_jobs(BUDGETS["smoke"], seeds=2)
    assert probes == (ProbeJob("scratch", 2), ProbeJob("unim2ae", 2))
    graph = dependencies([pre, PretrainJob("unim2ae", 1)], plan.finetune, probes)
    assert graph[probes[0]] == frozenset() and graph[probes[1]] == {pre}
    assert list(graph)[2:4] == list(probes)
    assert plan.probe_jobs(BUDGETS["full"], seeds=2) == ()  # a budget that writes commands probes nothing
    # a plan with a segmentation run also probes the same encoders for the map layers, in their own files
    seg = make_plan(BUDGETS["smoke"], ["segmentation"], seeds=1)
    # (LiDAR encoders), and the camera encoders for the map read on the ground (camera_map)
    assert seg.probe_jobs(BUDGETS["smoke"], seeds=1) == (
        ProbeJob("scratch", 1), ProbeJob("unim2ae", 1), ProbeJob("scratch", 1, "map"), ProbeJob("unim2ae", 1, "map"),
        ProbeJob("scratch", 1, "camera_map"), ProbeJob("unim2ae", 1, "camera_map"))
    assert ProbeJob("unim2ae", 1, "map").rel_dir == "probe/map/unim2ae.json"
    assert ProbeJob("unim2ae", 1, "camera_map").rel_dir == "probe/camera_map/unim2ae.json"
    # a pre-training without a camera encoder has no camera probe, one without a LiDAR encoder no LiDAR probe
    mixed = dataclasses.replace(seg, pretrain=("lidar_only", "camera_only"))
    assert mixed.probe_jobs(BUDGETS["smoke"], seeds=1) == (
        ProbeJob("scratch", 1), ProbeJob("lidar_only", 1), ProbeJob("scratch", 1, "map"),
        ProbeJob("lidar_only", 1, "map"), ProbeJob("scratch", 1, "camera_map"),
        ProbeJob("camera_only", 1, "camera_map"))
    assert ProbeJob("unim2ae", 1).rel_dir == "probe/unim2ae.json"
    map_graph = dependencies([pre], seg.finetune, seg.probe_jobs(BUDGETS["smoke"], seeds=1))
    assert map_graph[ProbeJob("unim2ae", 1, "map")] == {pre} and map_graph[ProbeJob("scratch", 1, "map")] == set()
    assert stage1_job(FinetuneJob("detection_fusion", "camera_only", 1.0, 0)).variant == "scratch"
    assert stage1_job(FinetuneJob("segmentation_fusion", "unim2ae", 1.0, 0)) is None
    # a camera-only segmentation table needs only the one pre-training that has a camera encoder
    seg = make_plan(BUDGETS["full"], ("segmentation",), seeds=1)
    assert seg.pretrain == ("unim2ae",) and {j.task for j in seg.finetune} == {
        "segmentation_camera", "segmentation_fusion", "segmentation_mmim"}


def test_cpu_default_plan_is_seeds_times_fractions():
    plan = make_plan(BUDGETS["cpu"], BUDGETS["cpu"].default_tables, seeds=3)
    assert plan.pretrain == ("unim2ae",)
    assert len(plan.finetune) == 2 * len(BUDGETS["cpu"].fractions) * 3  # scratch and UniM2AE, each fraction, 3 seeds
    assert {j.seed for j in plan.finetune} == {0, 1, 2}
    assert {j.fraction for j in plan.finetune} == set(BUDGETS["cpu"].fractions) == {0.2, 1.0}


def test_task_finetune_steps_override_only_their_task():
    cpu = BUDGETS["cpu"]
    # detection was measured to need 960 steps (docs/reproduce.md); segmentation keeps the budget's 480
    assert cpu.finetune_steps_for("detection") == 960
    assert cpu.finetune_steps_for("segmentation_fusion") == cpu.finetune_steps == 480
    with pytest.raises(ValueError, match="unknown task 'detections'"):
        dataclasses.replace(cpu, task_finetune_steps=(("detections", 10),))
    with pytest.raises(ValueError, match="must be > 0"):
        dataclasses.replace(cpu, task_finetune_steps=(("detection", 0),))


def test_with_pretraining_changes_only_the_pretraining_and_refuses_bad_values():
    from unim2ae.experiments.budgets import with_pretraining

    cpu = BUDGETS["cpu"]
    assert with_pretraining(cpu) == cpu
    longer = with_pretraining(cpu, steps=1200, scenes=24)
    assert longer.pretrain_steps == 1200 and longer.world.pretrain_scenes == 24
    assert dataclasses.replace(longer, pretrain_steps=cpu.pretrain_steps, world=cpu.world) == cpu
    assert with_pretraining(cpu, scenes=cpu.world.train_scenes) == cpu  # the train scenes alone: unchanged
    with pytest.raises(ValueError, match="--pretrain-steps must be >= 1"):
        with_pretraining(cpu, steps=0)
    with pytest.raises(ValueError, match="must be >= the 6 train scenes"):
        with_pretraining(cpu, scenes=5)
    with pytest.raises(ValueError, match="needs a synthetic world"):
        with_pretraining(BUDGETS["full"], scenes=100)


def test_budget_folder_refuses_another_budget(tmp_path):
    check_budget_folder(tmp_path, BUDGETS["smoke"])
    check_budget_folder(tmp_path, BUDGETS["smoke"])  # the same budget again is fine
    assert json.loads((tmp_path / "budget.json").read_text())["name"] == "smoke"
    with pytest.raises(ReproduceError, match="another --out"):
        check_budget_folder(tmp_path, BUDGETS["cpu"])


def test_run_state_of_an_empty_folder_is_new(tmp_path):
    assert run_state(tmp_path / "nothing") == "new"


def test_eval_config_caps_every_class_range(tmp_path):
    import json

    from unim2ae.experiments.tasks import TASKS, Source

    task = TASKS["detection"]
    path = task.write_eval_config(tmp_path / "eval.json", 25.0)
    ranges = json.loads(open(path).read())["class_range"]
    assert len(ranges) == 10 and all(v == 25.0 for v in ranges.values())  # devkit: 30 .. 50 m, all above 25
    from nuscenes.eval.common.config import config_factory

    assert task.write_eval_config(tmp_path / "wide.json", 1000.0) and json.loads(
        (tmp_path / "wide.json").read_text())["class_range"] == config_factory("detection_cvpr_2019").serialize()[
        "class_range"]  # a cap above every range changes nothing
    args = task.evaluate_args(tmp_path, Source("D", "v1.0-mini", split="val"), tmp_path / "e", path)
    assert args[args.index("--config") + 1] == path
    assert "--config" not in task.evaluate_args(tmp_path, Source("D", "v1.0-mini", split="val"), tmp_path / "e")


def test_reproduce_errors_reach_the_cli_error_boundary(tmp_path, capsys):
    from unim2ae.cli import main

    out = tmp_path / "out"
    check_budget_folder(out, BUDGETS["smoke"])
    assert main(["reproduce", "--budget", "cpu", "--out", str(out)]) == 1  # a folder of another budget
    err = capsys.readouterr().err
    assert "budget.json" in err or "another --out" in err
    assert main(["reproduce", "--budget", "smoke", "--out", str(tmp_path / "o2"), "--seeds", "0"]) == 2
    assert "--seeds" in capsys.readouterr().err
    assert main(["reproduce", "--budget", "smoke", "--out", str(tmp_path / "o2"), "--pretrain-scenes", "0"]) == 2
    assert "--pretrain-scenes must be >= the 1 train scenes" in capsys.readouterr().err
    assert not (tmp_path / "o2").exists()  # refused before any work
    bad = tmp_path / "notaworld"
    bad.mkdir()
    assert main(["reproduce", "--budget", "smoke", "--out", str(tmp_path / "o3"), "--data", str(bad)]) == 2
    assert "train/v1.0-mini" in capsys.readouterr().err


def test_a_run_that_fails_in_a_worker_is_a_reproduce_error_naming_it(tmp_path):
    from unim2ae.experiments.parallel import PretrainJob, run_jobs
    from unim2ae.experiments.runner import FinetuneJob, Reproduction
    from unim2ae.experiments.tasks import Source

    world = Source(str(tmp_path), "v1.0-mini")
    rep = Reproduction(BUDGETS["smoke"], tmp_path, world, world)
    bad = PretrainJob("no_such_variant")  # fails inside the worker, before any training
    after = FinetuneJob("detection", "scratch", 1.0, 0)  # ready too, but the one worker takes the pre-training first
    with pytest.raises(ReproduceError, match=r"pretrain/no_such_variant: ValueError: unknown pre-training variant"
                       r"(.|\n)*not started: detection/scratch/f100/seed0"):
        run_jobs(rep, [bad], [after], workers=1, threads=1, log=lambda _: None)
    assert not (tmp_path / after.rel_dir).exists()
    with pytest.raises(ValueError, match="must be >= 1"):
        run_jobs(rep, [bad], [], workers=0, threads=1)


def test_jobs_is_refused_for_a_budget_that_writes_commands(tmp_path):
    from unim2ae.experiments.pipeline import reproduce

    with pytest.raises(ValueError, match="--jobs runs in-process budgets"):
        reproduce("full", tmp_path / "out", data=str(tmp_path), jobs=2, log=lambda _: None)
    assert not (tmp_path / "out").exists()  # refused before any work


def test_lidar_loss_table_adds_one_pretraining_and_shares_the_other_runs():
    cpu = BUDGETS["cpu"]
    base = make_plan(cpu, ("detection", "data_efficiency"), seeds=3)
    plan = make_plan(cpu, ("detection", "data_efficiency", "lidar_loss"), seeds=3)
    assert plan.pretrain == ("unim2ae", "unim2ae_paper_loss")
    # the scratch and official-loss runs are the data-efficiency table's; only the paper-loss ones are new
    new = [j for j in plan.finetune if j not in base.finetune]
    assert {j.variant for j in new} == {"unim2ae_paper_loss"} and len(new) == 2 * 3
    from unim2ae.experiments.variants import variant
    assert variant("unim2ae_paper_loss").overrides == ("model.loss_weights.lidar_num_points=0",)


def test_pretrain_seeds_pair_each_finetuning_seed_with_its_own_pretraining():
    from unim2ae.experiments.runner import FinetuneJob, pretrain_name, stage1_job

    cpu = BUDGETS["cpu"]
    one = make_plan(cpu, cpu.default_tables, seeds=3)
    assert one.pretrain_seeds == 1 and {j.pretrain_seed for j in one.finetune} == {0}
    # one pre-training per variant keeps the run directories of earlier reproductions
    assert "detection/unim2ae/f020/seed2" in {j.rel_dir for j in one.finetune}
    three = make_plan(cpu, cpu.default_tables, seeds=3, pretrain_seeds=3)
    assert three.pretrain_seeds == 3 and three.pretrain == one.pretrain
    for j in three.finetune:
        assert j.pretrain_seed == (j.seed if j.variant == "unim2ae" else 0)
    dirs = {j.rel_dir for j in three.finetune}
    assert {"detection/unim2ae/f020/seed0", "detection/unim2ae/f020/seed1_pre1", "detection/unim2ae/f020/seed2_pre2",
            "detection/scratch/f020/seed2"} <= dirs
    assert pretrain_name("unim2ae", 0) == "unim2ae" and pretrain_name("unim2ae", 2) == "unim2ae_pre2"
    assert [j.rel_dir for j in three.pretrain_jobs] == ["pretrain/unim2ae", "pretrain/unim2ae_pre1",
                                                        "pretrain/unim2ae_pre2"]  # every pre-training a seed uses
    assert [j.rel_dir for j in one.pretrain_jobs] == ["pretrain/unim2ae"]
    # a fusion run starts from the LiDAR detector of its own pre-training
    fusion = make_plan(BUDGETS["smoke"], ("detection_fusion",), seeds=2, pretrain_seeds=2)
    job = FinetuneJob("detection_fusion", "unim2ae", 1.0, 1, 1)
    assert job in fusion.finetune and stage1_job(job) == FinetuneJob("detection", "unim2ae", 1.0, 1, 1)
    assert stage1_job(FinetuneJob("detection_fusion", "camera_only", 1.0, 1, 1)).pretrain_seed == 0  # scratch
    # more pre-trainings than seeds: only those a seed uses
    assert make_plan(cpu, ("detection",), seeds=2, pretrain_seeds=5).pretrain_seeds == 2
    with pytest.raises(ValueError, match="--pretrain-seeds must be >= 1"):
        make_plan(cpu, ("detection",), seeds=2, pretrain_seeds=0)
