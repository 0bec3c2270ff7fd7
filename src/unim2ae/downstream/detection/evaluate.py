"""nuScenes detection evaluation (mAP, NDS) through nuscenes-devkit, on any chosen scenes.

The devkit's ``DetectionEval`` evaluates official split names only (and custom splits through a
``splits.json`` it reads from inside the dataroot). Here the scenes are chosen by name (an official split
is just its scene list), the ground truth of exactly their samples is built the way the devkit's
``load_gt`` builds it, and the devkit then does the rest unchanged: ``add_center_dist``,
``filter_eval_boxes`` (class range, zero-point boxes, bike racks), ``DetectionEval.evaluate``
(``accumulate`` / ``calc_ap`` / ``calc_tp``) and optionally ``DetectionEval.render``. Nothing of the
installed package is patched.

Bad input is an :class:`EvaluationError` naming the problem: no sample or no annotation in the chosen
scenes (a test split), a results entry with an unknown sample token, class or attribute (the first one
named), samples of the chosen scenes missing from the results.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

from unim2ae.downstream.detection.classes import DETECTION_CLASSES

# devkit TP metric -> the name of its class mean in the nuScenes tables
TP_NAMES: dict[str, str] = {
    "trans_err": "mATE",
    "scale_err": "mASE",
    "orient_err": "mAOE",
    "vel_err": "mAVE",
    "attr_err": "mAAE",
}
_BOX_KEYS = ("translation", "size", "rotation", "velocity", "detection_name", "detection_score", "attribute_name")


class EvaluationError(ValueError):
    """Evaluation input that cannot be evaluated (message says what and where)."""


@dataclass(frozen=True)
class DetectionMetricsSummary:
    """The devkit's metrics of one evaluation.

    Attributes:
        mAP: mean AP over the 10 classes and the distance thresholds.
        NDS: nuScenes detection score.
        class_ap: class -> AP (mean over the distance thresholds).
        tp_errors: devkit TP metric (``trans_err`` ... , :data:`TP_NAMES`) -> mean over classes.
        class_tp_errors: class -> TP metric -> error (NaN where the devkit does not define it).
        num_samples: samples evaluated.
        num_gt_boxes / num_pred_boxes: boxes left after the devkit's filters.
        gt_per_class: class -> GT boxes left after the filters (classes with none omitted).
    """

    mAP: float
    NDS: float
    class_ap: dict[str, float]
    tp_errors: dict[str, float]
    class_tp_errors: dict[str, dict[str, float]]
    num_samples: int
    num_gt_boxes: int
    num_pred_boxes: int
    gt_per_class: dict[str, int]

    def format(self) -> str:
        """The printed report: ``mAP: x``, the five mean TP errors, ``NDS: y``, then one row per class."""
        lines = [f"mAP: {self.mAP:.4f}"]
        lines += [f"{TP_NAMES[k]}: {v:.4f}" for k, v in self.tp_errors.items()]
        lines.append(f"NDS: {self.NDS:.4f}")
        lines.append(f"evaluated {self.num_samples} samples, {self.num_gt_boxes} GT and {self.num_pred_boxes} "
                     "predicted boxes after the devkit's filters")
        lines.append(f"{'class':<22}{'AP':>7}" + "".join(f"{n[1:]:>7}" for n in TP_NAMES.values()))
        for name in DETECTION_CLASSES:
            errs = self.class_tp_errors.get(name, {})
            lines.append(f"{name:<22}{self.class_ap.get(name, math.nan):>7.3f}"
                         + "".join(f"{errs.get(k, math.nan):>7.3f}" for k in TP_NAMES))
        return "\n".join(lines)


# ---- inputs -----------------------------------------------------------------------------------
def load_config(config: str | Path = "detection_cvpr_2019"):
    """A devkit ``DetectionConfig``: a name known to ``config_factory`` or the path of a config JSON."""
    from nuscenes.eval.common.config import config_factory
    from nuscenes.eval.detection.data_classes import DetectionConfig

    path = Path(config)
    if path.suffix == ".json":
        if not path.is_file():
            raise EvaluationError(f"{path}: detection config file not found")
        return DetectionConfig.deserialize(json.loads(path.read_text()))
    try:
        return config_factory(str(config))
    except (AssertionError, FileNotFoundError, ValueError) as e:
        raise EvaluationError(f"unknown devkit detection config {config!r}: {e}") from e


def chosen_scenes(nusc, split: str | None = None, scenes: list[str] | None = None) -> list[str]:
    """Scene names of ``split`` (an official split, devkit ``create_splits_scenes``) or the given names.

    Exactly one of ``split`` / ``scenes`` is given; every name must be a scene of the loaded tables.
    """
    from nuscenes.utils.splits import create_splits_scenes

    if (split is None) == (scenes is None):
        raise EvaluationError("give exactly one of split= or scenes=")
    present = {s["name"] for s in nusc.scene}
    if split is not None:
        official = create_splits_scenes(verbose=False)
        if split not in official:
            raise EvaluationError(f"unknown split {split!r}; official splits: {sorted(official)} (or pass scenes)")
        names = [n for n in official[split] if n in present]
        if not names:
            raise EvaluationError(f"no scene of split {split!r} is in {nusc.dataroot} {nusc.version}")
        return names
    names = list(dict.fromkeys(scenes))
    if not names:
        raise EvaluationError("scenes= is empty")
    unknown = [n for n in names if n not in present]
    if unknown:
        raise EvaluationError(f"scene {unknown[0]!r} is not in {nusc.dataroot} {nusc.version}")
    return names


def scene_sample_tokens(nusc, scene_names: list[str]) -> list[str]:
    """Tokens of every sample of the named scenes, in the tables' order."""
    keep = {s["token"] for s in nusc.scene if s["name"] in set(scene_names)}
    return [s["token"] for s in nusc.sample if s["scene_token"] in keep]


def load_ground_truth(nusc, sample_tokens: list[str]):
    """Devkit ``EvalBoxes`` of the GT of ``sample_tokens``, built exactly as ``load_gt`` builds it.

    Detection class from the category (devkit mapping), the one attribute or ``''``, the devkit's
    global ``box_velocity``, ``num_pts`` = LiDAR + radar points, score -1.
    """
    from nuscenes.eval.common.data_classes import EvalBoxes
    from nuscenes.eval.detection.data_classes import DetectionBox
    from nuscenes.eval.detection.utils import category_to_detection_name

    attribute_name = {a["token"]: a["name"] for a in nusc.attribute}
    gt = EvalBoxes()
    for token in sample_tokens:
        boxes = []
        for ann_token in nusc.get("sample", token)["anns"]:
            ann = nusc.get("sample_annotation", ann_token)
            name = category_to_detection_name(ann["category_name"])
            if name is None:
                continue
            if len(ann["attribute_tokens"]) > 1:
                raise EvaluationError(f"annotation {ann_token} has {len(ann['attribute_tokens'])} attributes (max 1)")
            attr = attribute_name[ann["attribute_tokens"][0]] if ann["attribute_tokens"] else ""
            boxes.append(DetectionBox(
                sample_token=token,
                translation=ann["translation"],
                size=ann["size"],
                rotation=ann["rotation"],
                velocity=nusc.box_velocity(ann_token)[:2],
                num_pts=ann["num_lidar_pts"] + ann["num_radar_pts"],
                detection_name=name,
                detection_score=-1.0,
                attribute_name=attr,
            ))
        gt.add_boxes(token, boxes)
    return gt


def load_results(path: str | Path, nusc, sample_tokens: list[str], max_boxes_per_sample: int):
    """Read a submission JSON, check every entry, and keep the samples in ``sample_tokens``.

    Returns:
        ``(EvalBoxes of the chosen samples, meta dict)``.
    Raises:
        EvaluationError: unreadable file, no ``results`` / ``meta``, the first entry with an unknown sample
            token, class or attribute or a malformed field, too many boxes in a sample, or samples of the
            chosen scenes missing from the results.
    """
    from nuscenes.eval.common.data_classes import EvalBoxes
    from nuscenes.eval.detection.constants import ATTRIBUTE_NAMES, DETECTION_NAMES
    from nuscenes.eval.detection.data_classes import DetectionBox

    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise EvaluationError(f"{path}: cannot read the results JSON: {e}") from e
    if not isinstance(data, dict) or not isinstance(data.get("results"), dict) or "meta" not in data:
        raise EvaluationError(f"{path}: not a nuScenes submission (needs a 'results' dict and a 'meta' block)")
    known = {s["token"] for s in nusc.sample}
    for token, entries in data["results"].items():
        if token not in known:
            raise EvaluationError(f"{path}: results hold unknown sample token {token!r} "
                                  f"(not a sample of {nusc.dataroot} {nusc.version})")
        if not isinstance(entries, list):
            raise EvaluationError(f"{path}: results[{token!r}] must be a list of boxes")
        if len(entries) > max_boxes_per_sample:
            raise EvaluationError(f"{path}: sample {token} has {len(entries)} boxes (max {max_boxes_per_sample})")
        for i, e in enumerate(entries):
            where = f"{path}: results[{token!r}][{i}]"
            missing = [k for k in _BOX_KEYS if k not in e]
            if missing:
                raise EvaluationError(f"{where} lacks {missing}")
            if e["detection_name"] not in DETECTION_NAMES:
                raise EvaluationError(f"{where} has unknown class {e['detection_name']!r}; known: {DETECTION_CLASSES}")
            if e["attribute_name"] not in ATTRIBUTE_NAMES and e["attribute_name"] != "":
                raise EvaluationError(f"{where} has unknown attribute {e['attribute_name']!r}")
            if e.get("sample_token", token) != token:
                raise EvaluationError(f"{where} names sample {e['sample_token']!r}")
    missing = [t for t in sample_tokens if t not in data["results"]]
    if missing:
        raise EvaluationError(f"{path}: {len(missing)} of the {len(sample_tokens)} samples to evaluate have no "
                              f"entry in the results (first: {missing[0]}); give every sample, [] for none")
    pred = EvalBoxes()
    for token in sample_tokens:
        boxes = []
        for i, e in enumerate(data["results"][token]):
            try:
                boxes.append(DetectionBox.deserialize({**e, "sample_token": token}))
            except (AssertionError, TypeError, ValueError) as err:
                raise EvaluationError(f"{path}: results[{token!r}][{i}]: {err}") from err
        pred.add_boxes(token, boxes)
    return pred, data["meta"]


# ---- evaluation -------------------------------------------------------------------------------
def _devkit_eval_class():
    from nuscenes.eval.common.loaders import add_center_dist, filter_eval_boxes
    from nuscenes.eval.detection.evaluate import DetectionEval

    class ChosenSamplesEval(DetectionEval):
        """``DetectionEval`` over given GT / prediction boxes; ``evaluate`` and ``render`` are the devkit's."""

        def __init__(self, nusc, config, gt_boxes, pred_boxes, meta, output_dir: str, verbose: bool = False):
            self.nusc, self.cfg, self.meta, self.verbose = nusc, config, meta, verbose
            self.result_path, self.eval_set = None, None
            self.output_dir = output_dir
            self.plot_dir = str(Path(output_dir) / "plots")
            gt_boxes, pred_boxes = add_center_dist(nusc, gt_boxes), add_center_dist(nusc, pred_boxes)
            self.gt_boxes = filter_eval_boxes(nusc, gt_boxes, config.class_range, verbose=verbose)
            # the devkit's filter cannot tell the box type of a prediction set without boxes: nothing to filter
            if any(len(b) for b in pred_boxes.boxes.values()):
                pred_boxes = filter_eval_boxes(nusc, pred_boxes, config.class_range, verbose=verbose)
            self.pred_boxes = pred_boxes
            self.sample_tokens = self.gt_boxes.sample_tokens

    return ChosenSamplesEval


def _count(boxes) -> tuple[int, dict[str, int]]:
    per_class: dict[str, int] = {}
    for sample_boxes in boxes.boxes.values():
        for b in sample_boxes:
            per_class[b.detection_name] = per_class.get(b.detection_name, 0) + 1
    return sum(per_class.values()), per_class


def evaluate_results(
    results_json: str | Path,
    dataroot: str | Path,
    version: str,
    split: str | None = None,
    scenes: list[str] | None = None,
    out_dir: str | Path | None = None,
    config: str | Path = "detection_cvpr_2019",
    plots: bool = False,
    nusc=None,
    verbose: bool = False,
) -> DetectionMetricsSummary:
    """Evaluate a submission JSON on the samples of ``split`` or of ``scenes`` (exactly one of them).

    Args:
        results_json: the submission (:func:`~unim2ae.downstream.detection.submission.write_submission`).
        dataroot, version: the nuScenes-format tables (``version`` e.g. ``v1.0-trainval``).
        out_dir: where ``metrics_summary.json`` / ``metrics_details.json`` (devkit layout) and, with
            ``plots``, the devkit's PR / TP curves (``plots/*.pdf``) go; None writes nothing.
        config: devkit detection config name or JSON path.
        nusc: an already loaded ``NuScenes`` of ``dataroot`` / ``version`` (skips loading the tables).
    Raises:
        EvaluationError: see the module docstring.
    """
    if plots and out_dir is None:
        raise EvaluationError("plots need an out_dir")
    cfg = load_config(config)
    if nusc is None:
        from nuscenes.nuscenes import NuScenes

        try:
            nusc = NuScenes(version=version, dataroot=str(dataroot), verbose=False)
        except (AssertionError, FileNotFoundError, KeyError, json.JSONDecodeError) as e:
            raise EvaluationError(f"{dataroot} {version}: nuscenes-devkit cannot load the tables: {e}") from e
    names = chosen_scenes(nusc, split, scenes)
    what = f"split {split!r}" if split is not None else f"scenes {names}"
    tokens = scene_sample_tokens(nusc, names)
    if not tokens:
        raise EvaluationError(f"{what} of {nusc.dataroot} {nusc.version} holds no sample: nothing to evaluate")
    gt = load_ground_truth(nusc, tokens)
    if not any(len(b) for b in gt.boxes.values()):
        raise EvaluationError(f"{what} of {nusc.dataroot} {nusc.version} has no annotated box of the 10 detection "
                              "classes (a test split has no annotations): nothing to evaluate")
    pred, meta = load_results(results_json, nusc, tokens, cfg.max_boxes_per_sample)

    ev = _devkit_eval_class()(nusc, cfg, gt, pred, meta, str(out_dir or "."), verbose=verbose)
    metrics, metric_data = ev.evaluate()
    if out_dir is not None:
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        if plots:
            Path(ev.plot_dir).mkdir(parents=True, exist_ok=True)
            ev.render(metrics, metric_data)
        serial = metrics.serialize()
        serial["meta"] = dict(meta)
        serial["eval_scenes"] = names
        (out / "metrics_summary.json").write_text(json.dumps(serial, indent=2))
        (out / "metrics_details.json").write_text(json.dumps(metric_data.serialize(), indent=2))
    serial = metrics.serialize()
    num_gt, gt_per_class = _count(ev.gt_boxes)
    num_pred, _ = _count(ev.pred_boxes)
    return DetectionMetricsSummary(
        mAP=float(serial["mean_ap"]),
        NDS=float(serial["nd_score"]),
        class_ap={k: float(v) for k, v in serial["mean_dist_aps"].items()},
        tp_errors={k: float(v) for k, v in serial["tp_errors"].items()},
        class_tp_errors={c: {k: float(v) for k, v in d.items()} for c, d in serial["label_tp_errors"].items()},
        num_samples=len(tokens),
        num_gt_boxes=num_gt,
        num_pred_boxes=num_pred,
        gt_per_class=gt_per_class,
    )
