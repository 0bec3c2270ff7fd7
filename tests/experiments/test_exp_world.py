"""The data of a reproduction: a pre-training world of more scenes begins with the fine-tuning scenes, the
pre-trainings read it and the fine-tunings do not, a world with raised walkways is written and checked, and a
folder records the changed budget."""

from __future__ import annotations

import dataclasses
import json
import shutil

import pytest

from unim2ae.data.synthetic.writer import generator_record
from unim2ae.experiments.budgets import BUDGETS, with_pretraining, with_walkway_height
from unim2ae.experiments.pipeline import reproduce
from unim2ae.experiments.runner import FinetuneJob, ReproduceError, Reproduction, check_budget_folder
from unim2ae.experiments.world import pretrain_source, scene_tokens, sources


@pytest.fixture(scope="module")
def out(tmp_path_factory):
    """A smoke folder pre-training on 2 scenes (1 train + 1 unlabelled), 5 steps; nothing trained."""
    out = tmp_path_factory.mktemp("world") / "out"
    reproduce("smoke", out, only=("detection",), pretrain_steps=5, pretrain_scenes=2, report_only=True,
              log=lambda _: None)
    return out


def test_pretraining_world_begins_with_the_train_scenes(out):
    train, pre = out / "data" / "train", out / "data" / "pretrain_2"
    mine, theirs = scene_tokens(train), scene_tokens(pre)
    assert len(mine) == 1 and len(theirs) == 2
    assert theirs[0] == mine[0] and theirs[1] not in mine  # the fine-tuning scene first, then an unlabelled one
    lidar = sorted(p.name for p in (train / "samples" / "LIDAR_TOP").iterdir())
    assert lidar and all((pre / "samples" / "LIDAR_TOP" / n).read_bytes()
                         == (train / "samples" / "LIDAR_TOP" / n).read_bytes() for n in lidar)  # the same sweeps


def test_a_pretraining_world_of_another_seed_is_refused(out, tmp_path):
    data = tmp_path / "data"
    shutil.copytree(out / "data", data)
    budget = with_pretraining(BUDGETS["smoke"], scenes=2)
    train, _ = sources(budget, tmp_path, str(data), log=lambda _: None)
    (data / "pretrain_2").rename(data / "kept")
    (data / "val").rename(data / "pretrain_2")  # another seed's scenes where the pre-training world should be
    with pytest.raises(ValueError, match="first 1 scenes are not the train scenes"):
        pretrain_source(budget, tmp_path, str(data), train, log=lambda _: None)
    assert pretrain_source(BUDGETS["smoke"], tmp_path, str(data), train) is train  # no extra scenes: train itself


def test_pretrainings_read_the_pretraining_world_and_fine_tunings_the_train_one(out):
    budget = dataclasses.replace(with_pretraining(BUDGETS["smoke"], scenes=2), torchrun="torchrun -m unim2ae")
    train, val = sources(budget, out, None, log=lambda _: None)
    pre = pretrain_source(budget, out, None, train, log=lambda _: None)
    rep = Reproduction(budget, out / "cmds", train, val, pretrain_data=pre, log=lambda _: None)
    rep.ensure_pretrain("unim2ae")
    rep.ensure_finetune(FinetuneJob("detection", "unim2ae", 1.0, 0))
    # written, not run: pre-train, export, fine-tune, evaluate
    (pretrain_cmd,) = (c for c in rep.commands if " pretrain " in c)
    (finetune_cmd,) = (c for c in rep.commands if " finetune " in c)
    assert f"--data {pre.root} " in pretrain_cmd and pre.root.endswith("pretrain_2")
    assert f"--data {train.root} " in finetune_cmd and pre.root not in finetune_cmd


def test_the_folder_records_the_changed_pretraining(out):
    recorded = json.loads((out / "budget.json").read_text())
    assert recorded["pretrain_steps"] == 5 and recorded["world"]["pretrain_scenes"] == 2
    report = (out / "report.md").read_text()
    assert "pre-training 5 steps" in report and "2 scenes: the 1 train scenes and 1 unlabelled ones" in report
    again = (out / "commands.sh").read_text().splitlines()[-1]
    assert again.endswith("--only detection --pretrain-steps 5 --pretrain-scenes 2")
    with pytest.raises(ReproduceError, match="another --out"):  # the budget's own pre-training is another budget
        reproduce("smoke", out, only=("detection",), report_only=True, log=lambda _: None)


def test_a_folder_recorded_before_a_budget_field_existed_still_matches(tmp_path):
    smoke = BUDGETS["smoke"]
    check_budget_folder(tmp_path, smoke)
    old = json.loads((tmp_path / "budget.json").read_text())
    del old["world"]["pretrain_scenes"]  # budget.json as written before World.pretrain_scenes
    (tmp_path / "budget.json").write_text(json.dumps(old))
    check_budget_folder(tmp_path, smoke)
    with pytest.raises(ReproduceError, match="another --out"):
        check_budget_folder(tmp_path, with_pretraining(smoke, scenes=3))


def test_a_world_with_raised_walkways_is_written_recorded_and_checked(out, tmp_path):
    raised = tmp_path / "raised"
    reproduce("smoke", raised, only=("detection",), walkway_height=0.15, report_only=True, log=lambda _: None)
    for part in ("train", "val"):
        assert generator_record(raised / "data" / part)["walkway_height"] == 0.15
    assert json.loads((raised / "budget.json").read_text())["world"]["walkway_height"] == 0.15
    assert "walkways raised 0.15 m above the road" in (raised / "report.md").read_text()
    assert (raised / "commands.sh").read_text().splitlines()[-1].endswith("--only detection --walkway-height 0.15")
    flat_train = out / "data" / "train"
    assert generator_record(flat_train)["walkway_height"] == 0.0
    # the same scenes, only the ground differs: so do the sweeps
    sweep = sorted((flat_train / "samples" / "LIDAR_TOP").iterdir())[0].name
    assert (raised / "data" / "train" / "samples" / "LIDAR_TOP" / sweep).read_bytes() != (
        flat_train / "samples" / "LIDAR_TOP" / sweep).read_bytes()
    budget = with_walkway_height(BUDGETS["smoke"], 0.15)
    with pytest.raises(ValueError, match="walkways raised 0.0 m, this budget 0.15 m"):
        sources(budget, tmp_path / "x", str(out / "data"), log=lambda _: None)  # a flat world as --data
    with pytest.raises(ValueError, match="walkways raised 0.15 m, this budget 0.0 m"):
        sources(BUDGETS["smoke"], tmp_path / "x", str(raised / "data"), log=lambda _: None)
    with pytest.raises(ReproduceError, match="another --out"):
        reproduce("smoke", raised, only=("detection",), report_only=True, log=lambda _: None)
    with pytest.raises(ValueError, match="needs a synthetic world"):
        with_walkway_height(BUDGETS["full"], 0.15)
    assert with_walkway_height(BUDGETS["smoke"], None) is BUDGETS["smoke"]
