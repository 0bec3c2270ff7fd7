"""``unim2ae evaluate (--checkpoint RUN | --task detection --results FILE.json) --data D --version V
(--split S | --scenes a,b) --out DIR``.

``--checkpoint`` runs a fine-tuned detector (a run directory: its newest checkpoint, or a ``step_*``
directory) over the chosen keyframes in the test setting, writes the devkit submission
``DIR/results_nusc.json`` (LiDAR -> ego -> global boxes), then evaluates it; ``--results`` evaluates an
existing submission. Evaluation is nuscenes-devkit's ``DetectionEval`` (mAP, NDS, per-class AP and TP errors)
on an official split or on named scenes (any scene of the tables, e.g. a synthetic world); the devkit's
``metrics_summary.json`` / ``metrics_details.json`` (and with ``--plots`` its PR / TP curves) go under ``--out``.

A checkpoint that is missing, damaged (its sha256 differs) or does not fit the model is a ``CheckpointError``
(exit code 4, from the boundary in :func:`unim2ae.cli.main`), never a result.
"""

from __future__ import annotations

HELP = "evaluate a nuScenes detection results JSON with nuscenes-devkit (mAP, NDS) on a split or named scenes"

TASKS = ("detection", "segmentation")


def add_arguments(parser) -> None:
    parser.add_argument("--task", choices=TASKS, default="detection",
                        help="what a --results file holds (detection); a --checkpoint's task is read from its config")
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument("--checkpoint", help="fine-tuning run directory (its newest checkpoint) or step_* directory")
    source.add_argument("--results", help="an existing submission JSON in the devkit layout")
    parser.add_argument("--data", required=True, help="nuScenes-format dataroot (holds the version folder)")
    parser.add_argument("--version", default="v1.0-trainval", help="table folder, e.g. v1.0-trainval, v1.0-mini")
    which = parser.add_mutually_exclusive_group(required=True)
    which.add_argument("--split", help="an official split: val, mini_val, mini_train, train, ...")
    which.add_argument("--scenes", help="comma-separated scene names (any scene of the tables)")
    parser.add_argument("--out", required=True, help="output folder for metrics_summary.json (and plots/)")
    parser.add_argument("--config", default="detection_cvpr_2019", help="devkit detection config name or JSON path")
    parser.add_argument("--plots", action="store_true", help="also render the devkit's PR and TP curves (PDF)")


def scene_list(text: str | None) -> list[str] | None:
    """``"a, b,c"`` -> ``["a", "b", "c"]``; None stays None."""
    if text is None:
        return None
    return [s.strip() for s in text.split(",") if s.strip()]


def run_results(args) -> int:
    """Evaluate ``args.results`` (a submission file) and print the metrics."""
    from unim2ae.downstream.detection.evaluate import EvaluationError, evaluate_results

    try:
        summary = evaluate_results(
            args.results, args.data, args.version, split=args.split, scenes=scene_list(args.scenes),
            out_dir=args.out, config=args.config, plots=args.plots,
        )
    except EvaluationError as e:
        print(f"evaluate: FAILED: {e}")
        return 1
    print(summary.format())
    print(f"metrics written to {args.out}/metrics_summary.json")
    return 0


def run_segmentation_checkpoint(args, ck) -> int:
    """BEV map segmentation: predict every chosen keyframe (test pipeline), pool TP / FP / FN per class and threshold
    (official ``evaluate_map``), print IoU@max per class and the mIoU, write ``OUT/metrics_summary.json``."""
    import dataclasses
    import json
    from pathlib import Path

    import torch

    from unim2ae.config import ConfigError
    from unim2ae.data.batch import collate
    from unim2ae.data.errors import DataError
    from unim2ae.downstream import run_config as frc
    from unim2ae.downstream.segmentation.metrics import MapIoU
    from unim2ae.train.checkpoint import load_weights
    from unim2ae.train.run_config import DataSource, open_index

    try:
        cfg = frc.loads_any(ck.config_yaml, f"{ck.path}/config.yaml")
        source = DataSource(root=str(args.data), version=args.version, max_sweeps=cfg.source.max_sweeps,
                            cache_dir=cfg.source.cache_dir)
        cfg = dataclasses.replace(cfg, source=source)
        index = open_index(source)
        keyframes = index.select(split=args.split, scenes=scene_list(args.scenes))
        if len(keyframes) == 0:
            print(f"evaluate: FAILED: no keyframe of {args.data} ({args.version}) in the chosen split / scenes")
            return 1
        from unim2ae.data.segmentation import MapGroundTruth
        from unim2ae.data.segmentation.dataset import SegmentationDataset

        gt = MapGroundTruth(source.root, source.version, grid=cfg.model.output_grid)
        dataset = SegmentationDataset(keyframes, cfg.data, cfg.model.lidar.grid, gt, train=False, seed=cfg.train.seed)
        model = frc.build_segmenter(cfg)
        load_weights(model, ck.weights, ck.path)
        model.eval()
        metric = MapIoU(cfg.model.classes)
        with torch.no_grad():
            for i in range(len(dataset)):
                batch = collate([dataset[i]])
                metric.update(model.predict(batch), batch.masks)
        result = metric.compute()
    except (ConfigError, DataError, KeyError, ValueError) as e:
        print(f"evaluate: FAILED: {e}")
        return 1
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    summary = {"task": "segmentation", "checkpoint": str(ck.path), "step": ck.step, "samples": len(dataset),
               "mIoU": result.miou, **result.as_dict()}
    (out / "metrics_summary.json").write_text(json.dumps(summary, indent=1) + "\n")
    print(f"evaluate: checkpoint {ck.path} (step {ck.step}, task segmentation) on {len(dataset)} keyframes")
    print(f"mIoU: {result.miou:.4f}")
    for k, name in enumerate(result.classes):
        print(f"{name:<15} IoU@max {float(result.best[k]):.4f} (threshold {result.best_threshold[k]:.2f})")
    print(f"metrics written to {out}/metrics_summary.json")
    return 0


def run_checkpoint(args) -> int:
    """Detect on the chosen keyframes with the checkpoint, write ``OUT/results_nusc.json``, evaluate it."""
    from pathlib import Path

    import yaml

    from unim2ae.config import ConfigError
    from unim2ae.data.errors import DataError
    from unim2ae.downstream.detection.inference import load_detector, predict, write_predictions
    from unim2ae.train.checkpoint import load_checkpoint
    from unim2ae.train.run_config import DataSource, open_index

    try:
        ck = load_checkpoint(args.checkpoint, with_state=False)
        meta = yaml.safe_load(ck.config_yaml)
    except yaml.YAMLError as e:
        print(f"evaluate: FAILED: {e}")
        return 1
    if isinstance(meta, dict) and meta.get("task") == "segmentation":
        return run_segmentation_checkpoint(args, ck)
    try:
        cfg, model, c = load_detector(args.checkpoint)
        source = DataSource(root=str(args.data), version=args.version, max_sweeps=cfg.source.max_sweeps,
                            cache_dir=cfg.source.cache_dir)
        index = open_index(source)
        keyframes = index.select(split=args.split, scenes=scene_list(args.scenes))
        if len(keyframes) == 0:
            print(f"evaluate: FAILED: no keyframe of {args.data} ({args.version}) in "
                  f"{'split ' + args.split if args.split else 'scenes ' + args.scenes}")
            return 1
        from unim2ae.data.detection.dataset import DetectionDataset

        dataset = DetectionDataset(keyframes, cfg.data, cfg.model.lidar.grid, train=False, seed=cfg.train.seed)
        device = "cuda" if cfg.train.device != "cpu" and __import__("torch").cuda.is_available() else "cpu"
        detections = predict(model, dataset, device=device, progress=cfg.train.progress)
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        results = write_predictions(out / "results_nusc.json", keyframes, detections)
    except (ConfigError, DataError, KeyError, ValueError) as e:
        print(f"evaluate: FAILED: {e}")
        return 1
    print(f"evaluate: checkpoint {c.path} (step {c.step}, task {cfg.task}): "
          f"{sum(len(d.boxes) for d in detections)} boxes on {len(keyframes)} keyframes -> {results}")
    args.results = str(results)
    return run_results(args)


def run(args) -> int:
    return run_checkpoint(args) if args.checkpoint else run_results(args)
