"""``unim2ae evaluate --task detection --results ...`` on the real frame: metrics printed and written, bad input
exits non-zero with the reason."""

from __future__ import annotations

import json

import pytest

from unim2ae.cli import main

VERSION = "v1.0-mini"


@pytest.fixture(scope="module")
def gt_results(real_frame, tmp_path_factory):
    """The real frame's annotations as a submission (score 1, GT attribute, velocity 0; the expected.json recipe)."""
    from nuscenes.eval.detection.utils import category_to_detection_name
    from nuscenes.nuscenes import NuScenes

    nusc = NuScenes(version=VERSION, dataroot=str(real_frame), verbose=False)
    attrs = {a["token"]: a["name"] for a in nusc.attribute}
    results = {s["token"]: [] for s in nusc.sample}
    for a in nusc.sample_annotation:
        name = category_to_detection_name(a["category_name"])
        if name is not None and a["num_lidar_pts"] + a["num_radar_pts"] > 0:
            results[a["sample_token"]].append({
                "sample_token": a["sample_token"], "translation": a["translation"], "size": a["size"],
                "rotation": a["rotation"], "velocity": [0.0, 0.0], "detection_name": name, "detection_score": 1.0,
                "attribute_name": attrs[a["attribute_tokens"][0]] if a["attribute_tokens"] else "",
            })
    path = tmp_path_factory.mktemp("eval_cli") / "results.json"
    path.write_text(json.dumps({"meta": {"use_camera": False, "use_lidar": True, "use_radar": False,
                                         "use_map": False, "use_external": False}, "results": results}))
    return path, nusc.scene[0]["name"]


def _args(results, real_frame, out, *which):
    return ["evaluate", "--task", "detection", "--results", str(results), "--data", str(real_frame),
            "--version", VERSION, *which, "--out", str(out)]


def test_evaluate_prints_and_writes_the_metrics(gt_results, real_frame, real_expected, tmp_path, capsys):
    results, scene = gt_results
    expected = real_expected["detection_eval"]
    assert main(_args(results, real_frame, tmp_path / "a", "--split", "mini_train")) == 0
    text = capsys.readouterr().out
    assert "mAP: 0.5000" in text and f"NDS: {expected['NDS']:.4f}" in text and "mAAE: 0.6250" in text
    assert any(line.split()[:2] == ["pedestrian", "1.000"] for line in text.splitlines())
    summary = json.loads((tmp_path / "a" / "metrics_summary.json").read_text())
    assert summary["nd_score"] == pytest.approx(expected["NDS"], abs=1e-6)
    assert summary["eval_scenes"] == [scene]
    assert not (tmp_path / "a" / "plots").exists()
    # by scene name: the same numbers
    assert main(_args(results, real_frame, tmp_path / "b", "--scenes", f" {scene} ,")) == 0
    assert f"NDS: {expected['NDS']:.4f}" in capsys.readouterr().out


def test_bad_input_exits_non_zero_with_the_reason(gt_results, real_frame, tmp_path, capsys):
    results, _ = gt_results
    data = json.loads(results.read_text())
    data["results"]["no-such-sample"] = []
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(data))
    assert main(_args(bad, real_frame, tmp_path / "o", "--split", "mini_train")) == 1
    assert "FAILED" in (out := capsys.readouterr().out) and "'no-such-sample'" in out
    assert main(_args(results, real_frame, tmp_path / "o", "--scenes", "scene-9999")) == 1
    assert "scene 'scene-9999' is not in" in capsys.readouterr().out
    assert main(_args(tmp_path / "missing.json", real_frame, tmp_path / "o", "--split", "mini_train")) == 1
    assert "cannot read the results JSON" in capsys.readouterr().out


def test_arguments_need_results_or_a_checkpoint_and_exactly_one_of_split_or_scenes(real_frame, tmp_path, capsys):
    with pytest.raises(SystemExit):
        main(["evaluate", "--data", str(real_frame), "--split", "mini_train", "--out", str(tmp_path)])
    with pytest.raises(SystemExit):
        main(_args(tmp_path / "r.json", real_frame, tmp_path, "--split", "mini_train", "--scenes", "a"))
    with pytest.raises(SystemExit):
        main(_args(tmp_path / "r.json", real_frame, tmp_path))
    capsys.readouterr()
    with pytest.raises(SystemExit):
        main(["evaluate", "--help"])
    with pytest.raises(SystemExit):  # --results and --checkpoint are alternatives
        main([*_args(tmp_path / "r.json", real_frame, tmp_path, "--split", "mini_train"), "--checkpoint", "x"])
    capsys.readouterr()
    with pytest.raises(SystemExit):
        main(["evaluate", "--help"])
    assert "--checkpoint" in capsys.readouterr().out


@pytest.mark.slow
@pytest.mark.filterwarnings("ignore:Attempting to set identical low and high ylims")  # devkit, empty classes
def test_plots_writes_the_devkit_curves(gt_results, real_frame, tmp_path, capsys):
    """The devkit's 25 PDFs (~15 s on a loaded 2-core machine)."""
    results, _ = gt_results
    assert main([*_args(results, real_frame, tmp_path, "--split", "mini_train"), "--plots"]) == 0
    pdfs = {p.name for p in (tmp_path / "plots").glob("*.pdf")}
    assert {"summary.pdf", "car_pr.pdf", "car_tp.pdf", "dist_pr_2.0.pdf"} <= pdfs and len(pdfs) == 25
