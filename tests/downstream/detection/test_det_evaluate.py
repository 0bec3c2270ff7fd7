"""Devkit evaluation on chosen scenes: the devkit's own numbers on the real frame, AP 1 on a synthetic scene,
and every bad input named."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from unim2ae.data.nuscenes import NuScenesIndex
from unim2ae.downstream.detection.classes import DETECTION_CLASSES, detection_label
from unim2ae.downstream.detection.evaluate import EvaluationError, evaluate_results
from unim2ae.downstream.detection.outputs import Detections
from unim2ae.downstream.detection.submission import detections_to_submission, write_submission

VERSION = "v1.0-mini"


# ---- helpers ----------------------------------------------------------------------------------
def _tables(root: Path, name: str) -> list[dict]:
    return json.loads((root / VERSION / f"{name}.json").read_text())


def gt_entries_devkit(nusc) -> dict[str, list[dict]]:
    """expected.json's submission, straight from the tables: 10-class GT with points, score 1, GT attribute,
    velocity 0 (global boxes as stored)."""
    from nuscenes.eval.detection.utils import category_to_detection_name

    attrs = {a["token"]: a["name"] for a in nusc.attribute}
    out: dict[str, list[dict]] = {s["token"]: [] for s in nusc.sample}
    for a in nusc.sample_annotation:
        name = category_to_detection_name(a["category_name"])
        if name is None or a["num_lidar_pts"] + a["num_radar_pts"] == 0:
            continue
        out[a["sample_token"]].append({
            "sample_token": a["sample_token"], "translation": a["translation"], "size": a["size"],
            "rotation": a["rotation"], "velocity": [0.0, 0.0], "detection_name": name, "detection_score": 1.0,
            "attribute_name": attrs[a["attribute_tokens"][0]] if a["attribute_tokens"] else "",
        })
    return out


def gt_entries_via_detections(index: NuScenesIndex, velocity: bool, attributes: dict | None = None) -> dict:
    """The index's boxes (key LiDAR frame) as :class:`Detections` through :func:`detections_to_submission`."""
    out = {}
    for k in index.keyframes:
        recs = [b for b in k.boxes if b.class_name is not None and b.num_lidar_pts + b.num_radar_pts > 0]
        rows = [[*b.center, *b.size_lwh, b.yaw, *(np.nan_to_num(b.velocity) if velocity else (0.0, 0.0))]
                for b in recs]
        det = Detections(torch.tensor(rows, dtype=torch.float32).reshape(-1, 9), torch.ones(len(recs)),
                         torch.tensor([detection_label(b.class_name) for b in recs], dtype=torch.int64))
        entries = detections_to_submission(k, det, class_range={})
        if attributes is not None:
            for e, b in zip(entries, recs):
                e["attribute_name"] = attributes[b.token]
        out[k.token] = entries
    return out


def gt_attributes(root: Path) -> dict[str, str]:
    attrs = {a["token"]: a["name"] for a in _tables(root, "attribute")}
    return {a["token"]: attrs[a["attribute_tokens"][0]] if a["attribute_tokens"] else ""
            for a in _tables(root, "sample_annotation")}


# ---- fixtures ---------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def real_nusc(real_frame):
    from nuscenes.nuscenes import NuScenes

    return NuScenes(version=VERSION, dataroot=str(real_frame), verbose=False)


@pytest.fixture(scope="module")
def expected(real_expected) -> dict:
    return real_expected["detection_eval"]


@pytest.fixture(scope="module")
def real_results(real_nusc, tmp_path_factory) -> Path:
    return write_submission(tmp_path_factory.mktemp("det_eval") / "gt.json", gt_entries_devkit(real_nusc))


@pytest.fixture(scope="module")
def synth_world(tmp_path_factory) -> tuple[Path, NuScenesIndex]:
    from unim2ae.data.synthetic import CameraConfig, LidarConfig, SyntheticConfig, write_dataset

    root = tmp_path_factory.mktemp("det_eval_synth") / "dataroot"
    cfg = SyntheticConfig(scenes=1, samples_per_scene=2, seed=3, camera=CameraConfig(image_size=(160, 90)),
                          lidar=LidarConfig(azimuth_steps=180))
    write_dataset(root, cfg)
    return root, NuScenesIndex.build(root, VERSION, use_cache=False)


# ---- the devkit's numbers -----------------------------------------------------------------------
def _assert_expected(summary, expected, orient_atol=1e-9, atol=1e-9):
    assert summary.num_gt_boxes == expected["gt_boxes_after_filter"]
    assert summary.gt_per_class == expected["gt_per_class_after_filter"]
    assert summary.mAP == pytest.approx(expected["mAP"], abs=atol)
    for name, ap in expected["per_class_AP"].items():
        assert summary.class_ap[name] == pytest.approx(ap, abs=atol), name
    for name, err in expected["tp_errors"].items():
        tol = orient_atol if name == "orient_err" else atol
        assert summary.tp_errors[name] == pytest.approx(err, abs=tol), name


def test_real_frame_gt_as_predictions_gives_the_devkit_numbers(real_frame, real_nusc, real_results, expected,
                                                                 tmp_path):
    s = evaluate_results(real_results, real_frame, VERSION, split=expected["eval_set"], out_dir=tmp_path,
                         nusc=real_nusc)
    _assert_expected(s, expected)
    assert s.NDS == pytest.approx(expected["NDS"], abs=1e-6)
    assert s.num_samples == 1 and s.num_pred_boxes == expected["gt_boxes_after_filter"]
    written = json.loads((tmp_path / "metrics_summary.json").read_text())
    assert written["mean_ap"] == pytest.approx(expected["mAP"]) and written["meta"]["use_lidar"] is True
    assert (tmp_path / "metrics_details.json").is_file()
    # the same samples chosen by scene name give the same metrics
    scene = real_nusc.scene[0]["name"]
    by_name = evaluate_results(real_results, real_frame, VERSION, scenes=[scene], nusc=real_nusc)
    assert (by_name.mAP, by_name.NDS, by_name.class_ap, by_name.gt_per_class) == (s.mAP, s.NDS, s.class_ap,
                                                                                  s.gt_per_class)


def test_real_frame_index_boxes_through_the_submission_give_the_devkit_numbers(real_frame, real_nusc, expected,
                                                                                tmp_path):
    """Key LiDAR frame -> global through detections_to_submission. The project box keeps only the LiDAR-frame
    yaw (the annotation's tiny pitch/roll there is dropped, as in the official code): AOE moves by < 1e-3."""
    index = NuScenesIndex.build(real_frame, VERSION, cache_dir=tmp_path / "cache")
    path = write_submission(tmp_path / "r.json",
                            gt_entries_via_detections(index, velocity=False, attributes=gt_attributes(real_frame)))
    s = evaluate_results(path, real_frame, VERSION, split=expected["eval_set"], nusc=real_nusc)
    _assert_expected(s, expected, orient_atol=1e-3, atol=1e-5)
    assert s.NDS == pytest.approx(expected["NDS"], abs=1e-4)


def test_synthetic_scene_gt_as_predictions_gives_ap_one(synth_world, tmp_path):
    root, index = synth_world
    scene = index.scene_names[0]
    path = write_submission(tmp_path / "r.json", gt_entries_via_detections(index, velocity=True))
    s = evaluate_results(path, root, VERSION, scenes=[scene])
    assert s.num_samples == 2 and len(s.gt_per_class) >= 2
    for name in DETECTION_CLASSES:
        assert s.class_ap[name] == pytest.approx(1.0 if name in s.gt_per_class else 0.0, abs=1e-12), name
    for name in s.gt_per_class:
        errs = s.class_tp_errors[name]
        assert errs["trans_err"] < 1e-4 and errs["scale_err"] < 1e-5, name
        if name != "traffic_cone":
            # the synthetic LiDAR is tilted ~1.4 deg: its yaw-only boxes come back ~1e-4 rad off in global yaw
            assert errs["orient_err"] < 1e-3, name

    # every box moved 3 m along x: no match at the 0.5, 1 and 2 m thresholds (no TP for the TP errors), a match at
    # 4 m unless the moved box left the class range: AP at most (0 + 0 + 0 + 1) / 4
    shifted = json.loads(path.read_text())
    for entries in shifted["results"].values():
        for e in entries:
            e["translation"][0] += 3.0
    (tmp_path / "shifted.json").write_text(json.dumps(shifted))
    s = evaluate_results(tmp_path / "shifted.json", root, VERSION, scenes=[scene])
    for name in s.gt_per_class:
        assert 0.2 < s.class_ap[name] <= 0.25 + 1e-12, name
        assert s.class_tp_errors[name]["trans_err"] == 1.0, name
    assert s.mAP <= 0.25 * len(s.gt_per_class) / len(DETECTION_CLASSES) + 1e-12


def test_plots_call_the_devkit_render_on_the_evaluated_metrics(real_frame, real_nusc, real_results, tmp_path,
                                                                monkeypatch):
    """Wiring only: the devkit's render takes ~15 s (25 PDFs); the CLI test renders them for real (slow)."""
    from nuscenes.eval.detection.evaluate import DetectionEval

    seen = []
    monkeypatch.setattr(DetectionEval, "render", lambda self, metrics, md: seen.append((self.plot_dir, metrics, md)))
    s = evaluate_results(real_results, real_frame, VERSION, split="mini_train", out_dir=tmp_path, plots=True,
                         nusc=real_nusc)
    (plot_dir, metrics, md), = seen
    assert Path(plot_dir) == tmp_path / "plots" and Path(plot_dir).is_dir()
    assert metrics.mean_ap == s.mAP and len(md.md) == len(DETECTION_CLASSES) * 4
    seen.clear()
    evaluate_results(real_results, real_frame, VERSION, split="mini_train", out_dir=tmp_path, nusc=real_nusc)
    assert not seen
    with pytest.raises(EvaluationError, match="out_dir"):
        evaluate_results(real_results, real_frame, VERSION, split="mini_train", plots=True, nusc=real_nusc)


# ---- bad input ----------------------------------------------------------------------------------
def _edit(results: Path, tmp_path: Path, fn) -> Path:
    data = json.loads(results.read_text())
    fn(data)
    out = tmp_path / "edited.json"
    out.write_text(json.dumps(data))
    return out


def test_unknown_sample_token_is_named(real_frame, real_nusc, real_results, tmp_path):
    path = _edit(real_results, tmp_path, lambda d: d["results"].update({"not-a-sample": []}))
    with pytest.raises(EvaluationError, match="unknown sample token 'not-a-sample'"):
        evaluate_results(path, real_frame, VERSION, split="mini_train", nusc=real_nusc)


def test_unknown_class_is_named_with_its_entry(real_frame, real_nusc, real_results, tmp_path):
    def bad(d):
        token = next(iter(d["results"]))
        d["results"][token][2]["detection_name"] = "tram"

    path = _edit(real_results, tmp_path, bad)
    with pytest.raises(EvaluationError, match=r"\]\[2\] has unknown class 'tram'"):
        evaluate_results(path, real_frame, VERSION, split="mini_train", nusc=real_nusc)


def test_malformed_box_is_named(real_frame, real_nusc, real_results, tmp_path):
    def bad(d):
        token = next(iter(d["results"]))
        d["results"][token][0]["translation"] = [1.0, 2.0]

    path = _edit(real_results, tmp_path, bad)
    with pytest.raises(EvaluationError, match=r"\]\[0\]: .*Translation must have 3"):
        evaluate_results(path, real_frame, VERSION, split="mini_train", nusc=real_nusc)


def test_missing_samples_are_reported(real_frame, real_nusc, real_results, tmp_path):
    path = _edit(real_results, tmp_path, lambda d: d["results"].clear())
    token = real_nusc.sample[0]["token"]
    with pytest.raises(EvaluationError, match=f"1 of the 1 samples .* no entry in the results \\(first: {token}\\)"):
        evaluate_results(path, real_frame, VERSION, split="mini_train", nusc=real_nusc)


def test_split_without_scenes_or_unknown_scene_is_refused(real_frame, real_nusc, real_results):
    with pytest.raises(EvaluationError, match="no scene of split 'mini_val'"):
        evaluate_results(real_results, real_frame, VERSION, split="mini_val", nusc=real_nusc)
    with pytest.raises(EvaluationError, match="scene 'scene-9999' is not in"):
        evaluate_results(real_results, real_frame, VERSION, scenes=["scene-9999"], nusc=real_nusc)
    with pytest.raises(EvaluationError, match="exactly one"):
        evaluate_results(real_results, real_frame, VERSION, nusc=real_nusc)


def test_split_without_annotations_evaluates_nothing(real_frame, real_results, tmp_path):
    """A test-set-like dataroot: the tables without annotations."""
    root = tmp_path / "dataroot"
    shutil.copytree(real_frame / VERSION, root / VERSION)
    (root / "maps").symlink_to(real_frame / "maps")  # the devkit loads the map masks with the tables
    (root / VERSION / "sample_annotation.json").write_text("[]")
    scene = _tables(root, "scene")[0]["name"]
    with pytest.raises(EvaluationError, match="no annotated box .* nothing to evaluate"):
        evaluate_results(real_results, root, VERSION, scenes=[scene])
