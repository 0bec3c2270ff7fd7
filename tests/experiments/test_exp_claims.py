"""The claim lines: computed from results.csv rows, paired by seed; holds / does not hold / not enough seeds."""

from __future__ import annotations

import pytest

from unim2ae.experiments.claims import judge, paired_differences
from unim2ae.experiments.report import read_results, write_results
from unim2ae.experiments.tables import Claim

CLAIM = Claim("pre-trained > scratch at 20 % labels", "unim2ae", "scratch", "NDS", 0.2)


def _rows(pairs, fraction=0.2, task="detection"):
    rows = []
    for seed, (pre, scratch) in enumerate(pairs):
        for v, nds in (("unim2ae", pre), ("scratch", scratch)):
            rows.append({"run": f"{task}/{v}/f{round(fraction * 100):03d}/seed{seed}", "task": task, "variant": v,
                         "fraction": fraction, "seed": seed, "NDS": nds, "mAP": 0.0})
    return rows


def test_claim_holds_when_every_seed_gains(tmp_path):
    path = tmp_path / "results.csv"
    write_results(path, _rows([(12.0, 9.0), (11.0, 8.5), (13.0, 9.5)]))
    v = judge(CLAIM, read_results(path), "detection")  # through the CSV, as the report does
    assert v.status == "holds"
    assert v.diffs == pytest.approx((3.0, 2.5, 3.5))
    assert v.mean == pytest.approx(3.0) and v.std == pytest.approx(0.5)
    assert v.line == "pre-trained > scratch at 20 % labels: holds, +3.0 \u00b1 0.5 NDS over 3 seeds"


def test_claim_does_not_hold_reversed_or_within_noise():
    reversed_ = judge(CLAIM, _rows([(8.0, 9.0), (7.5, 9.0), (8.2, 9.1)]), "detection")
    assert reversed_.status == "does not hold" and "reversed" in reversed_.line and reversed_.mean < 0
    noisy = judge(CLAIM, _rows([(10.0, 9.0), (8.0, 9.5), (11.0, 9.6)]), "detection")  # mean +0.3, std 1.6
    assert noisy.status == "does not hold" and "within seed noise" in noisy.line
    assert "does not hold at this scale" in noisy.line


def test_claim_needs_two_paired_seeds():
    one = judge(CLAIM, _rows([(12.0, 9.0)]), "detection")
    assert one.status == "not enough seeds" and "+3.0 NDS over 1 seed" in one.line
    # seeds pair only with the same seed: scratch seed 1 without its pre-trained twin does not count
    rows = _rows([(12.0, 9.0)]) + [{"task": "detection", "variant": "scratch", "fraction": 0.2, "seed": 1, "NDS": 1.0}]
    assert paired_differences(CLAIM, rows, "detection") == (3.0,)


def test_claim_ignores_other_fractions_tasks_and_missing_values():
    rows = _rows([(12.0, 9.0), (11.0, 8.0)], fraction=1.0) + _rows([(12.0, 9.0), (11.0, 8.0)], task="segmentation")
    assert judge(CLAIM, rows, "detection").status == "not run"
    rows = _rows([(12.0, 9.0), (float("nan"), 8.0)])
    assert judge(CLAIM, rows, "detection").status == "not enough seeds"


def test_results_csv_merges_by_run(tmp_path):
    path = tmp_path / "results.csv"
    write_results(path, _rows([(12.0, 9.0)]))
    merged = write_results(path, _rows([(20.0, 9.0), (1.0, 2.0)]))
    assert len(merged) == 4
    back = {r["run"]: r for r in read_results(path)}
    assert back["detection/unim2ae/f020/seed0"]["NDS"] == 20.0 and back["detection/scratch/f020/seed1"]["seed"] == 1


def test_results_csv_rows_without_a_pretrain_seed_started_from_the_first_pretraining(tmp_path):
    path = tmp_path / "results.csv"
    write_results(path, _rows([(12.0, 9.0)]))  # rows of a file written before the column existed
    new = {"run": "detection/unim2ae/f020/seed1_pre1", "task": "detection", "variant": "unim2ae", "fraction": 0.2,
           "seed": 1, "pretrain_seed": 1, "NDS": 5.0}
    write_results(path, [new])
    back = {r["run"]: r for r in read_results(path)}
    assert back["detection/unim2ae/f020/seed0"]["pretrain_seed"] == 0
    assert back["detection/unim2ae/f020/seed1_pre1"]["pretrain_seed"] == 1


def test_map_probe_section_reports_the_mean_and_each_class_and_judges_against_the_random_encoder():
    from unim2ae.experiments.budgets import BUDGETS
    from unim2ae.experiments.probe import ProbeResult
    from unim2ae.experiments.report import render_probes

    nan = float("nan")

    def res(name, kind, seed, miou, classes, target="map"):
        return ProbeResult(name, kind, seed, miou, miou + 5, 4.0, target, classes)

    probes = [res("scratch", k, s, 20.0 + s, (50.0, 10.0, 30.0, nan, 0.0, 30.0 + s)) for k in ("linear", "conv")
              for s in range(3)]
    probes += [res("unim2ae", k, s, 25.0 + 2 * s, (60.0, 10.0, 30.0, nan, 0.0, 50.0)) for k in ("linear", "conv")
               for s in range(3)]
    probes += [ProbeResult("scratch", k, 0, 9.0, 9.0) for k in ("linear", "conv")]  # an object probe beside them
    text = render_probes(probes, BUDGETS["cpu"])
    objects, maps = text.split("### Frozen probe: BEV map layers")
    assert "BEV object occupancy" in objects and "| 9.0 (9.0) |" in objects and "map" not in objects.split("\n")[0]
    table = maps.split("| encoder | probe |")[1]
    scratch_conv = next(line for line in table.splitlines() if line.startswith("| Random (scratch) | conv |"))
    # per class: the mean over probe seeds; a class that was never there nor predicted is a dash
    assert scratch_conv.split("|")[3:9] == [" 50.0 ", " 10.0 ", " 30.0 ", " — ", " 0.0 ", " 31.0 "]
    # the mean IoU per encoder, mean +- std over the probe seeds, and the paired claim (+5, +6, +7: holds)
    assert "| 21.0 ± 1.0 (26.0) |" in maps and "| 27.0 ± 2.0 (32.0) |" in maps
    assert "> random encoder (conv probe, held-out mIoU): holds, +6.0 ± 1.0 IoU over 3 seeds" in maps


def test_camera_map_probe_has_its_own_section_naming_the_camera_encoder():
    from unim2ae.experiments.budgets import BUDGETS
    from unim2ae.experiments.probe import ProbeResult
    from unim2ae.experiments.report import render_probes

    classes = (50.0, 10.0, 30.0, 5.0, 0.0, 20.0)
    probes = [ProbeResult(n, k, s, m + s, m, 10.0, target, classes) for n, m in (("scratch", 20.0), ("unim2ae", 18.0))
              for k in ("linear", "conv") for s in range(3) for target in ("map", "camera_map")]
    text = render_probes(probes, BUDGETS["cpu"])
    lidar, camera = text.split("### Frozen probe: BEV map layers from the frozen camera encoder")
    assert "### Frozen probe: BEV map layers from the frozen LiDAR encoder" in lidar
    assert "sampled on the ground" in camera and "sampled on the ground" not in lidar
    assert "| camera_map |" not in camera and "| drivable_area |" in camera
    # the pre-trained encoder is 2 below the random one for every seed: reversed, in the camera section too
    claim = "> random encoder (conv probe, held-out mIoU): does not hold at this scale (reversed), -2.0 ± 0.0 IoU"
    assert claim + " over 3 seeds" in camera


def test_probe_of_a_wider_encoder_is_judged_against_the_random_encoder_of_its_width():
    from unim2ae.experiments.budgets import BUDGETS
    from unim2ae.experiments.probe import ProbeResult
    from unim2ae.experiments.report import render_probes

    iou = {"scratch": 10.0, "scratch_lidar64": 20.0, "unim2ae_paper_loss": 11.0, "unim2ae_paper_loss_lidar64": 22.0}
    probes = [ProbeResult(n, k, s, v + s, v, 4.0) for n, v in iou.items() for k in ("linear", "conv") for s in range(3)]
    text = render_probes(probes, BUDGETS["cpu"])
    # +2 over the wide random encoder (not +12 over the narrow one), +1 for the preset's width over its own
    assert ("LiDAR width 64 > random encoder of its shape (conv probe, held-out IoU): holds, +2.0 ± 0.0 IoU over 3 "
            "seeds") in text
    assert "(no point-count term) > random encoder (conv probe, held-out IoU): holds, +1.0 ± 0.0 IoU" in text
    assert "+12.0" not in text and sum("> random encoder" in line for line in text.splitlines()) == 4
