"""``unim2ae pretrain``: pre-train UniM2AE; ``--resume RUN_DIR`` continues a run exactly.

    unim2ae pretrain --data DATAROOT --version V --preset paper|tiny --out RUN_DIR
                     [--epochs N | --steps N] [--batch-size B] [--split S] [--a.b=value ...]
    torchrun --nproc_per_node=8 -m unim2ae pretrain ...          # DDP (see docs/training.md)
"""

from __future__ import annotations

import os

HELP = "pre-train UniM2AE (single process or under torchrun); --resume RUN_DIR continues exactly"
ACCEPTS_OVERRIDES = True  # unknown `--a.b=value` arguments are config overrides


def add_arguments(parser) -> None:
    from unim2ae.config import PRESETS

    parser.add_argument("--data", help="nuScenes-format dataroot")
    parser.add_argument("--version", default=None, help="table folder (default v1.0-mini)")
    parser.add_argument("--split", default=None, help="official split (e.g. train, mini_train); default: all keyframes")
    parser.add_argument("--preset", choices=tuple(PRESETS), default=None,
                        help="model + data + training preset (default paper): "
                        + "; ".join(f"{k} = {v}" for k, v in PRESETS.items()))
    parser.add_argument("--out", help="run directory (config.yaml, metrics.jsonl, checkpoints/)")
    length = parser.add_mutually_exclusive_group()
    length.add_argument("--epochs", type=int, default=None, help="run length in epochs")
    length.add_argument("--steps", type=int, default=None, help="run length in optimizer steps")
    parser.add_argument("--batch-size", type=int, default=None, help="samples per process per step")
    parser.add_argument("--resume", metavar="RUN_DIR", default=None,
                        help="continue the run in RUN_DIR from its newest intact checkpoint (its config.yaml is used)")
    add_safety_arguments(parser)
    parser.epilog = ("Any other setting is a dotted override, e.g. --train.lr=1e-4 --train.accum_steps=4 "
                     "--model.lidar.mask_ratio=0.6 --data.num_sweeps=4 (see RUN_DIR/config.yaml for the keys).")


def add_safety_arguments(parser) -> None:
    """``--overwrite``, ``--trust-pickle`` and ``--skip-bad-samples`` (shared with ``finetune``)."""
    parser.add_argument("--overwrite", action="store_true",
                        help="let a new run replace the run files (config.yaml, metrics.jsonl, checkpoints/ ...) in a "
                        "non-empty --out; without it a non-empty --out is refused")
    parser.add_argument("--trust-pickle", action="store_true",
                        help="let --resume load a training state that needs unpickling (only for files you trust)")
    parser.add_argument("--skip-bad-samples", metavar="FILE", default=None,
                        help="leave out the samples listed in FILE (one sample token per line, e.g. from "
                        "`unim2ae check-data --bad-samples-out`); the count left out is printed")


def normalize_overrides(extra: list[str]) -> list[str]:
    """``["--a.b=1", "--c.d", "2"]`` → ``["a.b=1", "c.d=2"]``; anything else is an error."""
    from unim2ae.config import ConfigError

    out, i = [], 0
    while i < len(extra):
        item = extra[i]
        if not item.startswith("--") or "." not in item.split("=", 1)[0]:
            raise ConfigError(f"unrecognized argument {item!r} (overrides look like --section.key=value)")
        if "=" in item:
            out.append(item[2:])
            i += 1
        elif i + 1 < len(extra) and not extra[i + 1].startswith("--"):
            out.append(f"{item[2:]}={extra[i + 1]}")
            i += 2
        else:
            raise ConfigError(f"override {item!r} has no value")
    return out


def resume_config(args, load, frozen: tuple[str, ...], overrides: list[str]):
    """``--resume RUN_DIR``: the run's own config (``load(RUN_DIR/config.yaml)``), a moved ``--data``, a new length
    and the overrides; the ``frozen`` options cannot change. Returns ``(cfg, run_dir)``."""
    import dataclasses
    from pathlib import Path

    from unim2ae.config import ConfigError, apply_overrides
    from unim2ae.train.checkpoint import latest_checkpoint
    from unim2ae.train.config import with_length

    run_dir = Path(args.resume)
    if args.out and Path(args.out).resolve() != run_dir.resolve():
        raise ConfigError("--resume RUN_DIR continues RUN_DIR; do not give another --out")
    for name in frozen:
        if getattr(args, name) is not None:
            flag = "--" + name.replace("_", "-")
            raise ConfigError(f"{flag} cannot change on --resume (it is in {run_dir}/config.yaml)")
    cfg = load(run_dir / "config.yaml")
    if args.data:  # the dataset moved
        cfg = dataclasses.replace(cfg, source=dataclasses.replace(cfg.source, root=str(args.data)))
    cfg = dataclasses.replace(cfg, train=with_length(cfg.train, epochs=args.epochs, steps=args.steps))
    cfg = apply_overrides(cfg, overrides)
    if latest_checkpoint(run_dir / "checkpoints") is None:
        raise ConfigError(f"{run_dir}: nothing to resume (no checkpoint under {run_dir / 'checkpoints'})")
    return cfg, run_dir


def _is_main() -> bool:
    return int(os.environ.get("RANK", "0")) == 0


def check_out(args):
    """The ``--out`` of a new run, checked (and with ``--overwrite`` cleared) by rank 0 only: the other ranks
    would otherwise see the ``config.yaml`` rank 0 has just written."""
    from pathlib import Path

    from unim2ae.train.run_dir import check_out as check

    if getattr(args, "overwrite", False) and args.resume:
        from unim2ae.config import ConfigError

        raise ConfigError("--overwrite starts a new run; it does not go with --resume")
    return check(args.out, overwrite=getattr(args, "overwrite", False)) if _is_main() else Path(args.out)


def write_run_files(args, run_dir, text: str) -> None:
    """Rank 0: (``--overwrite``: remove the previous run's files, then) create ``run_dir`` and its config.yaml."""
    from unim2ae.train.checkpoint import write_atomic
    from unim2ae.train.run_dir import clear_run_files

    if getattr(args, "overwrite", False) and not args.resume:
        removed = clear_run_files(run_dir)
        if removed:
            name = getattr(args, "command", "pretrain")
            print(f"{name}: --overwrite: removed the previous run's {', '.join(removed)} from {run_dir}")
    run_dir.mkdir(parents=True, exist_ok=True)
    write_atomic(run_dir / "config.yaml", text)


def finish(args, result) -> int:
    """Print how the run ended; 0 when done, EXIT_INTERRUPTED when a signal stopped it (after a checkpoint)."""
    from unim2ae.errors import EXIT_INTERRUPTED

    if _is_main():
        last = result.history[-1] if result.history else {}
        state = "interrupted" if result.interrupted else "done"
        hint = ""
        if result.interrupted and result.checkpoint is not None:
            hint = f" (continue with --resume {result.checkpoint.parents[1]})"
        name = getattr(args, "command", "pretrain")
        print(f"{name}: {state} at step {result.steps}; last loss {last.get('loss', float('nan')):.4f}; "
              f"checkpoint {result.checkpoint}{hint}")
    return EXIT_INTERRUPTED if result.interrupted else 0


def prepare(args):
    """Resolve the run config and the run directory; returns ``(cfg, run_dir, resume, index)``."""

    from unim2ae.config import ConfigError
    from unim2ae.train import run_config as rc

    overrides = normalize_overrides(getattr(args, "overrides", []) or [])
    if args.resume:
        cfg, run_dir = resume_config(args, rc.load, ("preset", "version", "split", "batch_size"), overrides)
        return cfg, run_dir, True, None
    if not args.data or not args.out:
        raise ConfigError("give --data DATAROOT and --out RUN_DIR (or --resume RUN_DIR)")
    run_dir = check_out(args)
    source = rc.DataSource(root=str(args.data), version=args.version or "v1.0-mini", split=args.split or "",
                           skip_samples=str(args.skip_bad_samples or ""))
    index = rc.open_index(source)
    cfg = rc.resolve(args.preset or "paper", source, source_width=rc.source_width(index), epochs=args.epochs,
                     steps=args.steps, batch_size=args.batch_size, overrides=overrides)
    return cfg, run_dir, False, index


def run(args) -> int:
    """Errors propagate to the one boundary in :func:`unim2ae.cli.main` (exit codes: docs/training.md)."""
    from unim2ae.train import run_config as rc
    from unim2ae.train.loop import pretrain

    cfg, run_dir, resume, index = prepare(args)
    dataset = rc.build_dataset(cfg, train=True, index=index)
    model = rc.build_model(cfg)
    text = rc.dumps(cfg)
    if _is_main():
        write_run_files(args, run_dir, text)
        verb = "resuming" if resume else "starting"
        print(f"pretrain: {verb} {run_dir} (preset {cfg.preset}, {len(dataset)} samples, "
              f"{sum(p.numel() for p in model.parameters()):,} parameters)")
    result = pretrain(model, dataset, cfg.train, run_dir, config_yaml=text, resume=resume,
                      trust_pickle=getattr(args, "trust_pickle", False))
    return finish(args, result)
