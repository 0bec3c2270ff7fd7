"""``unim2ae evaluate --task detection --results FILE.json --data D --version V (--split S | --scenes a,b) --out DIR``.

Evaluates an existing nuScenes detection submission with nuscenes-devkit (mAP, NDS, per-class AP and TP
errors) on an official split or on named scenes (any scene of the tables, e.g. a synthetic world), and
writes the devkit's ``metrics_summary.json`` / ``metrics_details.json`` (and with ``--plots`` its PR / TP
curves) under ``--out``. For now the results file is required: evaluating a checkpoint directly is a
separate branch of :func:`run` still to come.
"""

from __future__ import annotations

HELP = "evaluate a nuScenes detection results JSON with nuscenes-devkit (mAP, NDS) on a split or named scenes"

TASKS = ("detection",)


def add_arguments(parser) -> None:
    parser.add_argument("--task", choices=TASKS, default="detection", help="what to evaluate (detection)")
    parser.add_argument("--results", required=True,
                        help="submission JSON in the devkit layout (required: evaluating a checkpoint is not "
                             "supported yet)")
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


def run(args) -> int:
    # one branch per input kind; --results is the only one so far (a checkpoint branch comes later)
    return run_results(args)
