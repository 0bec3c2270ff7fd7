"""``unim2ae reproduce --budget smoke|cpu|full --out DIR [--data D] [--only TABLE ...] [--seeds N]
[--pretrain-seeds N] [--pretrain-steps N] [--pretrain-scenes N] [--walkway-height M] [--jobs N]``.

The paper's tables as one command (docs/reproduce.md): every pre-training variant and fine-tuning run is an
ordinary run directory under DIR, skipped when complete and resumed when not; DIR/results.csv and DIR/report.md
hold the numbers beside the paper's, with one line per claim. ``full`` writes the torchrun commands to
DIR/commands.sh and reports whatever runs are complete.
"""

from __future__ import annotations

HELP = "run the paper's tables (pre-training variants -> fine-tuning -> evaluation) and report them beside the paper's"


def add_arguments(parser) -> None:
    from unim2ae.experiments.budgets import BUDGETS
    from unim2ae.experiments.tables import TABLES

    parser.add_argument("--budget", choices=tuple(BUDGETS), required=True,
                        help="smoke: the machinery in minutes; cpu: the miniature (about an hour on 2 cores with "
                        "--jobs 2); full: the paper protocol on nuScenes (writes the torchrun commands)")
    parser.add_argument("--out", required=True, help="output folder (run directories, results.csv, report.md)")
    parser.add_argument("--data", default=None,
                        help="smoke/cpu: a folder with train/ and val/ synthetic dataroots (default: written under "
                        "OUT/data); full: the nuScenes dataroot")
    parser.add_argument("--only", nargs="+", choices=tuple(TABLES), default=None, metavar="TABLE",
                        help=f"tables to run (default: the budget's set); known: {', '.join(TABLES)}")
    parser.add_argument("--seeds", type=int, default=None, help="fine-tuning seeds per row (default: the budget's)")
    parser.add_argument("--pretrain-seeds", type=int, default=1,
                        help="pre-trainings per variant (train.seed 0..N-1); fine-tuning seed k starts from "
                        "pre-training k mod N, so the spread over seeds includes the pre-training's (default 1)")
    parser.add_argument("--pretrain-steps", type=int, default=None,
                        help="pre-training steps of every variant instead of the budget's (a changed budget: OUT "
                        "must be a folder of its own)")
    parser.add_argument("--pretrain-scenes", type=int, default=None,
                        help="smoke/cpu: pre-train on this many synthetic scenes of the train world's seed, the "
                        "fine-tuning scenes first and unlabelled ones after (written beside train/; a changed "
                        "budget: OUT must be a folder of its own)")
    parser.add_argument("--walkway-height", type=float, default=None, metavar="M",
                        help="smoke/cpu: a synthetic world whose walkways are raised M metres above the road (a map "
                        "with geometry, not only paint; a changed budget: OUT and --data must be folders of its own)")
    parser.add_argument("--jobs", type=int, default=1,
                        help="runs side by side in this many processes, the torch threads shared among them, each "
                        "started once the runs it needs are complete (smoke/cpu; default 1: one after another)")
    parser.add_argument("--report-only", action="store_true",
                        help="train nothing: evaluate and report the runs that are complete, list the others")


def run(args) -> int:
    """Errors reach the CLI's error boundary (stderr, the family's exit code): a run that fails or a folder of
    another budget is a ReproduceError (1); a bad value or a --data folder that is not a synthetic world is a
    usage error (2)."""
    from unim2ae.config import ConfigError
    from unim2ae.experiments.pipeline import reproduce

    try:
        outcome = reproduce(args.budget, args.out, data=args.data, only=args.only or (), seeds=args.seeds,
                            pretrain_seeds=args.pretrain_seeds, pretrain_steps=args.pretrain_steps,
                            pretrain_scenes=args.pretrain_scenes, walkway_height=args.walkway_height,
                            report_only=args.report_only, jobs=args.jobs)
    except (ValueError, FileNotFoundError) as e:
        if isinstance(e, ConfigError):
            raise
        raise ConfigError(f"reproduce: {e}") from e
    print(f"reproduce: {len(outcome.rows)} fine-tuning runs reported in {outcome.report}")
    return 0
