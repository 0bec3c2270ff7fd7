"""``unim2ae evaluate (--checkpoint RUN | --task detection --results FILE.json) --data D --version V
(--split S | --scenes a,b) --out DIR``.

``--checkpoint`` runs a fine-tuned detector (a run directory: its newest checkpoint, or a ``step_*``
directory) over the chosen keyframes in the test setting, writes the devkit submission
``DIR/results_nusc.json`` (LiDAR -> ego -> global boxes), then evaluates it; ``--results`` evaluates an
existing submission. Evaluation is nuscenes-devkit's ``DetectionEval`` (mAP, NDS, per-class AP and TP errors)
on an official split or on named scenes (any scene of the tables, e.g. a synthetic world); the devkit's
``metrics_summary.json`` / ``metrics_details.json`` (and with ``--plots`` its PR / TP curves) go under ``--out``.
"""

from __future__ import annotations

HELP = "evaluate a nuScenes detection results JSON with nuscenes-devkit (mAP, NDS) on a split or named scenes"

TASKS = ("detection",)


def add_arguments(parser) -> None:
    parser.add_argument("--task", choices=TASKS, default="detection", help="what to evaluate (detection)")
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


def run_checkpoint(args) -> int:
    """Detect on the chosen keyframes with the checkpoint, write ``OUT/results_nusc.json``, evaluate it."""
    from pathlib import Path

    from unim2ae.config import ConfigError
    from unim2ae.data.errors import DataError
    from unim2ae.downstream.detection.inference import load_detector, predict, write_predictions
    from unim2ae.train.checkpoint import CheckpointError
    from unim2ae.train.run_config import DataSource, open_index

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
    except (ConfigError, CheckpointError, DataError, KeyError, ValueError) as e:
        print(f"evaluate: FAILED: {e}")
        return 1
    print(f"evaluate: checkpoint {c.path} (step {c.step}, task {cfg.task}): "
          f"{sum(len(d.boxes) for d in detections)} boxes on {len(keyframes)} keyframes -> {results}")
    args.results = str(results)
    return run_results(args)


def run(args) -> int:
    return run_checkpoint(args) if args.checkpoint else run_results(args)
