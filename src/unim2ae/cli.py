"""``unim2ae <command>``: one module per command under ``unim2ae.commands``.

Each command module defines ``HELP`` (one line), ``add_arguments(parser)`` and ``run(args) -> int``.
Modules are imported only when their command runs, so ``--help`` stays fast.

:func:`main` is the one error boundary: whatever a command raises ends as one line on stderr and the
exit code of its family (:mod:`unim2ae.errors`, docs/training.md "Exit codes"); ``unim2ae --debug
COMMAND …`` adds the traceback.
"""

from __future__ import annotations

import argparse
import importlib
import sys

# command name -> module under unim2ae.commands (keep sorted)
COMMANDS: dict[str, str] = {
    "build-gt-database": "build_gt_database",
    "check-data": "check_data",
    "demo": "demo",
    "evaluate": "evaluate",
    "export": "export",
    "finetune": "finetune",
    "import-official": "import_official",
    "make-demo-data": "make_demo_data",
    "pretrain": "pretrain",
    "reproduce": "reproduce",
    "visualize": "visualize",
}


def _help_line(module: str) -> str:
    return importlib.import_module(f"unim2ae.commands.{module}").HELP


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="unim2ae",
        description="UniM2AE: multi-modal masked autoencoder pre-training with a unified 3D volume.",
    )
    parser.add_argument("--debug", action="store_true",
                        help="print the traceback of an error (and keep its exit code)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, module in COMMANDS.items():
        mod = importlib.import_module(f"unim2ae.commands.{module}")
        p = sub.add_parser(name, help=mod.HELP, description=mod.HELP)
        mod.add_arguments(p)
        p.set_defaults(_module=mod)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args, extra = parser.parse_known_args(argv)
    if args.command is None:
        parser.print_help()
        return 2
    if "--debug" in extra:  # also accepted after the command: `unim2ae pretrain … --debug`
        extra = [a for a in extra if a != "--debug"]
        args.debug = True
    # commands with ACCEPTS_OVERRIDES take unknown `--a.b=value` arguments as config overrides
    if extra and not getattr(args._module, "ACCEPTS_OVERRIDES", False):
        parser.error(f"unrecognized arguments: {' '.join(extra)}")
    args.overrides = extra
    from unim2ae.errors import report

    try:
        return int(args._module.run(args) or 0)
    except (Exception, KeyboardInterrupt) as e:  # the one error boundary (SystemExit passes: argparse)
        return report(args.command, e, debug=args.debug)


if __name__ == "__main__":
    sys.exit(main())
