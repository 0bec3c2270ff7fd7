"""``unim2ae finetune``: fine-tune (pre-trained) encoders for 3-D detection; ``--resume RUN_DIR`` continues exactly.

    unim2ae finetune --task detection --modalities lidar --data D --version V --split S --preset paper|tiny
                     --init ENCODERS.safetensors|none --out RUN [--gt-database DIR] [--label-fraction F]
                     [--epochs N | --steps N] [--batch-size B] [--a.b=value ...]
    unim2ae finetune --task detection --modalities both --fuser conv|mmim ... \
                     --init stage1=RUN_L --init encoders=ENCODERS.safetensors --out RUN   # the two-stage recipe
    torchrun --nproc_per_node=8 -m unim2ae finetune ...            # DDP, as pre-training

The loop is the pre-training one (checkpoints, exact resume, DDP, AMP, NaN guard, JSONL/TensorBoard, progress
bar); ``RUN/init.json`` records which pre-trained tensors were loaded, which are missing and which were unused.
"""

from __future__ import annotations

from unim2ae.commands.pretrain import (
    _is_main,
    add_safety_arguments,
    check_out,
    finish,
    normalize_overrides,
    resume_config,
    write_run_files,
)

HELP = "fine-tune for 3-D detection or BEV map segmentation, from pre-training or from scratch"
ACCEPTS_OVERRIDES = True


def add_arguments(parser) -> None:
    from unim2ae.config import PRESETS
    from unim2ae.data.detection.fraction import FRACTION_RESIDUES

    parser.add_argument("--task", choices=("detection", "segmentation"), default=None, help="the downstream task")
    parser.add_argument("--modalities", choices=("lidar", "camera", "both"), default=None,
                        help="input modalities: detection lidar (default: TransFusion-L-SST / UniM2AE-L) or both; "
                        "segmentation camera (default: UniM2AE-C) or both")
    parser.add_argument("--fuser", choices=("conv", "mmim"), default=None,
                        help="with --modalities both: conv = BEVFusion-SST / UniM2AE (default), mmim = UniM2AE w/MMIM")
    parser.add_argument("--data", help="nuScenes-format dataroot")
    parser.add_argument("--version", default=None, help="table folder (default v1.0-mini)")
    parser.add_argument("--split", default=None,
                        help="official split to train on (e.g. train, mini_train); default: all keyframes")
    parser.add_argument("--preset", choices=tuple(PRESETS), default=None,
                        help="detector + data + schedule preset (default paper): "
                        + "; ".join(f"{k} = {v}" for k, v in PRESETS.items()))
    parser.add_argument("--init", action="append", default=None, metavar="[NAME=]PATH|none",
                        help="weight sources (required for a new run; repeatable): encoders=PATH (or a bare PATH) = an "
                        "`unim2ae export` file or a pre-training checkpoint/run directory; stage1=RUN = a LiDAR-only "
                        "detection run (the fusion recipe's second stage); swin=PATH = an ImageNet / nuImages Swin-T "
                        "(Microsoft, timm or mmdet layout); `none` = from scratch")
    parser.add_argument("--gt-database", default=None, metavar="DIR",
                        help="GT database from `unim2ae build-gt-database` (the paper preset pastes objects)")
    parser.add_argument("--label-fraction", type=float, default=None, choices=sorted(FRACTION_RESIDUES),
                        help="train on this fraction of the keyframes (official rule: by timestamp, modulo 5)")
    parser.add_argument("--out", help="run directory (config.yaml, init.json, metrics.jsonl, checkpoints/)")
    length = parser.add_mutually_exclusive_group()
    length.add_argument("--epochs", type=int, default=None, help="run length in epochs")
    length.add_argument("--steps", type=int, default=None, help="run length in optimizer steps")
    parser.add_argument("--batch-size", type=int, default=None, help="samples per process per step")
    parser.add_argument("--resume", metavar="RUN_DIR", default=None,
                        help="continue the fine-tuning run in RUN_DIR from its newest intact checkpoint")
    add_safety_arguments(parser)
    parser.epilog = ("Any other setting is a dotted override, e.g. --train.lr=2e-4 --model.head.num_proposals=100 "
                     "--data.gt_paste_stop_epoch=-1 (see RUN_DIR/config.yaml for the keys).")


def prepare(args):
    """Resolve the run config and directory; returns ``(cfg, run_dir, resume, index)``."""
    from pathlib import Path

    from unim2ae.config import ConfigError
    from unim2ae.downstream import run_config as frc
    from unim2ae.train import run_config as rc

    overrides = normalize_overrides(getattr(args, "overrides", []) or [])
    if args.resume:
        frozen = ("preset", "version", "split", "batch_size", "init", "label_fraction", "gt_database", "modalities",
                  "fuser")
        cfg, run_dir = resume_config(args, frc.load_any, frozen, overrides)
        return cfg, run_dir, True, None
    if args.task is None:
        raise ConfigError("give --task detection")
    if not args.data or not args.out:
        raise ConfigError("give --data DATAROOT and --out RUN_DIR (or --resume RUN_DIR)")
    if args.init is None:
        raise ConfigError("give --init ENCODERS.safetensors (or a pre-training run) or --init none (from scratch)")
    run_dir = check_out(args)
    segmentation = args.task == "segmentation"
    modalities = args.modalities or ("camera" if segmentation else "lidar")
    if modalities not in (("camera", "both") if segmentation else ("lidar", "both")):
        raise ConfigError(f"--modalities {modalities} does not exist for {args.task}")
    if args.fuser is not None and modalities != "both":
        raise ConfigError("--fuser needs --modalities both")
    if [s.lower() for s in args.init] == ["none"]:
        init: tuple[str, ...] = ()
    else:
        from unim2ae.downstream.init import parse_sources

        init = tuple(f"{k}={Path(v).resolve()}" for k, v in parse_sources(args.init).items())
    source = rc.DataSource(root=str(args.data), version=args.version or "v1.0-mini", split=args.split or "",
                           skip_samples=str(args.skip_bad_samples or ""))
    index = rc.open_index(source)
    if segmentation:
        if args.gt_database:
            raise ConfigError("--gt-database is a detection option (segmentation never pastes objects)")
        cfg = frc.resolve_segmentation(args.preset or "paper", source, modalities=modalities,
                                       fuser=args.fuser or "conv", init=init, source_width=rc.source_width(index),
                                       label_fraction=args.label_fraction, epochs=args.epochs, steps=args.steps,
                                       batch_size=args.batch_size, overrides=overrides)
        return cfg, run_dir, False, index
    cfg = frc.resolve(args.preset or "paper", source, modalities=modalities, fuser=args.fuser or "conv",
                      init=init, gt_database=args.gt_database or "",
                      source_width=rc.source_width(index), label_fraction=args.label_fraction, epochs=args.epochs,
                      steps=args.steps, batch_size=args.batch_size, overrides=overrides)
    return cfg, run_dir, False, index


def run(args) -> int:
    """Errors propagate to the one boundary in :func:`unim2ae.cli.main` (exit codes: docs/training.md)."""
    from unim2ae.downstream import run_config as frc
    from unim2ae.downstream.init import load_sources, report_json
    from unim2ae.train.checkpoint import write_atomic
    from unim2ae.train.loop import pretrain

    cfg, run_dir, resume, index = prepare(args)
    if cfg.task == "segmentation":
        dataset = frc.build_segmentation_dataset(cfg, train=True, index=index)
        model = frc.build_segmenter(cfg)
    else:
        dataset = frc.build_dataset(cfg, train=True, index=index)
        model = frc.build_model(cfg)
    m = cfg.model
    reports = load_sources(model, cfg.init, m.modalities, m.fuser) if (cfg.init and not resume) else None
    text = frc.dumps(cfg)
    if _is_main():
        write_run_files(args, run_dir, text)
        if reports is not None:
            write_atomic(run_dir / "init.json", report_json(reports) + "\n")
            for report in reports:
                print(report.summary())
        elif not resume:
            print("finetune: no --init: every parameter starts from its initialisation (scratch)")
        verb = "resuming" if resume else "starting"
        kind = cfg.model.modalities if cfg.model.modalities != "both" else f"camera + lidar, {cfg.model.fuser} fuser"
        print(f"finetune: {verb} {run_dir} (task {cfg.task}, {kind}, preset {cfg.preset}, "
              f"{len(dataset)} samples/epoch, {sum(p.numel() for p in model.parameters()):,} parameters)")
    result = pretrain(model, dataset, cfg.train, run_dir, config_yaml=text, resume=resume,
                      trust_pickle=getattr(args, "trust_pickle", False))
    return finish(args, result)
