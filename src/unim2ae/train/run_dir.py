"""The ``--out RUN_DIR`` rule: a new run never writes into a directory holding other work.

A new run's directory must be absent or empty; with ``--overwrite`` any directory is accepted and
the run files in it (:data:`RUN_FILES`) are removed first (other files stay). Anything else is
refused with a
:class:`~unim2ae.config.ConfigError` that says what is there and what to do. A directory holding a
checkpoint is continued with ``--resume``; one holding a ``config.yaml`` or ``metrics.jsonl`` but no
checkpoint cannot be resumed, and is never overwritten or appended to silently.
"""

from __future__ import annotations

import shutil
from pathlib import Path

from unim2ae.config import ConfigError

# what a run writes into its directory (removed by --overwrite; nothing else is touched)
RUN_FILES = ("config.yaml", "metrics.jsonl", "init.json", "checkpoints", "tb")


def check_out(run_dir: str | Path, overwrite: bool = False) -> Path:
    """Check that a new run may write into ``run_dir``; returns it as a Path (nothing is removed here:
    :func:`clear_run_files` does that once the run's config and data have resolved).

    Raises:
        ConfigError: ``run_dir`` is a file; or, without ``overwrite``, it is not empty (a run with a
            checkpoint is pointed to ``--resume``).
    """
    from unim2ae.train.checkpoint import latest_checkpoint

    run_dir = Path(run_dir)
    if run_dir.exists() and not run_dir.is_dir():
        raise ConfigError(f"{run_dir}: --out must be a directory, and this is a file")
    if not run_dir.exists():
        return run_dir
    entries = sorted(p.name for p in run_dir.iterdir())
    if not entries:
        return run_dir
    if not overwrite:
        if latest_checkpoint(run_dir / "checkpoints") is not None:
            raise ConfigError(f"{run_dir} already holds a run; continue it with --resume {run_dir}, choose another "
                              "--out, or pass --overwrite to replace it")
        shown = ", ".join(entries[:5]) + (" …" if len(entries) > 5 else "")
        raise ConfigError(f"{run_dir}: --out is not empty ({shown}) and holds no checkpoint, so it cannot be "
                          "resumed; choose another --out, or pass --overwrite to replace the run files in it")
    return run_dir


def clear_run_files(run_dir: str | Path) -> list[str]:
    """Remove the :data:`RUN_FILES` of a previous run from ``run_dir`` (``--overwrite``); their names."""
    removed = []
    for name in RUN_FILES:
        path = Path(run_dir) / name
        if path.is_dir():
            shutil.rmtree(path)
        elif path.exists():
            path.unlink()
        else:
            continue
        removed.append(name)
    return removed
