"""Exit codes of ``unim2ae`` and the one error boundary every command runs inside.

Each error family a user can cause has its own exit code (docs/training.md, "Exit codes"); the
project's exceptions carry the file (and table, row, field where it applies) in their message, so
the boundary prints one line and returns the family's code. A traceback is printed only under the
global ``--debug``. An exception of no known family is a bug: one line, a hint to rerun with
``--debug``, and :data:`EXIT_INTERNAL`.

The families are matched by class (looked up in ``sys.modules`` only, so classifying an error never
imports torch or the data stack).
"""

from __future__ import annotations

import errno
import sys
import traceback

EXIT_OK = 0
EXIT_FAILED = 1  # the command ran and its verdict is negative (check-data problems, evaluation failed)
EXIT_USAGE = 2  # a bad option, override, preset or config file; an --out that would lose work
EXIT_DATA = 3  # the dataroot: tables, sensor files, implausible values
EXIT_CHECKPOINT = 4  # a checkpoint or export file: missing, damaged (hash mismatch), does not fit
EXIT_NONFINITE = 5  # training produced no usable (finite) steps
EXIT_FILESYSTEM = 6  # an OSError on a named path: permission, is-a-directory, disk full
EXIT_DISTRIBUTED = 7  # another process of a torchrun job died or stopped answering (timeout)
EXIT_INTERNAL = 70  # an unexpected exception: a bug (rerun with --debug, please report)
EXIT_INTERRUPTED = 130  # SIGINT/SIGTERM: a run stopped (after checkpointing); resume with --resume

# (module, class name) -> (exit code, family label); the first match in MRO order wins
FAMILIES: dict[tuple[str, str], tuple[int, str]] = {
    ("unim2ae.config", "ConfigError"): (EXIT_USAGE, "config"),
    ("unim2ae.downstream.init", "InitError"): (EXIT_USAGE, "config"),
    ("unim2ae.downstream.interop.rules", "InteropError"): (EXIT_CHECKPOINT, "weights"),
    ("unim2ae.data.errors", "DataError"): (EXIT_DATA, "data"),
    ("unim2ae.train.checkpoint", "CheckpointError"): (EXIT_CHECKPOINT, "checkpoint"),
    ("unim2ae.train.export", "ExportError"): (EXIT_CHECKPOINT, "export"),
    ("unim2ae.train.loop", "NonFiniteLossError"): (EXIT_NONFINITE, "non-finite training"),
    ("unim2ae.train.distributed", "PeerLostError"): (EXIT_DISTRIBUTED, "distributed"),
    ("unim2ae.downstream.detection.evaluate", "EvaluationError"): (EXIT_FAILED, "evaluation"),
    ("unim2ae.experiments.runner", "ReproduceError"): (EXIT_FAILED, "reproduce"),
}


def classify(exc: BaseException) -> tuple[int, str]:
    """``(exit code, family)`` of ``exc``; ``(EXIT_INTERNAL, "internal")`` for an unknown exception."""
    if isinstance(exc, KeyboardInterrupt):
        return EXIT_INTERRUPTED, "interrupted"
    for cls in type(exc).__mro__:
        hit = FAMILIES.get((cls.__module__, cls.__name__))
        if hit is not None:
            return hit
    if isinstance(exc, OSError) and (exc.filename is not None or exc.errno in (errno.ENOSPC, errno.EDQUOT)):
        return EXIT_FILESYSTEM, "file system"
    return EXIT_INTERNAL, "internal"


def message_of(exc: BaseException) -> str:
    """One line for the user: the project's message, or the path and reason of an OSError."""
    if isinstance(exc, KeyboardInterrupt):
        return "interrupted"
    if isinstance(exc, OSError) and exc.filename is not None:
        where = str(exc.filename) + (f" -> {exc.filename2}" if exc.filename2 is not None else "")
        return f"{where}: {exc.strerror or exc}"
    return str(exc) or type(exc).__name__


def report(command: str, exc: BaseException, debug: bool = False) -> int:
    """Print ``exc`` as ``unim2ae COMMAND: error: …`` on stderr (a traceback under ``debug``); its code."""
    code, family = classify(exc)
    if debug:
        traceback.print_exception(exc, file=sys.stderr)
    text = message_of(exc).strip()  # a DataError listing every table problem keeps one problem per line
    if code == EXIT_INTERNAL:
        hint = "" if debug else "; rerun with --debug for the traceback and please report it"
        print(f"unim2ae {command}: internal error: {type(exc).__name__}: {text}{hint}", file=sys.stderr)
    elif code == EXIT_INTERRUPTED:
        print(f"unim2ae {command}: interrupted", file=sys.stderr)
    else:
        print(f"unim2ae {command}: error ({family}): {text}", file=sys.stderr)
    return code
