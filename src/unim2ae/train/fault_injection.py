"""Test hooks that freeze or fail a run at a chosen place, so a test can SIGKILL it there or see a
write fail part-way.

``UNIM2AE_TEST_PAUSE=<where>@<step>`` (``where`` is ``step`` — inside an optimizer step, after the
backward pass — or ``checkpoint`` — inside a checkpoint write, after the weights file is on disk
but before the training state) makes the process create the file named by
``UNIM2AE_TEST_PAUSE_MARKER`` and then sleep, so the kill lands exactly there. Under torchrun,
``UNIM2AE_TEST_PAUSE_RANK=<r>`` pauses only rank ``r`` (the others run on into the next collective).

``UNIM2AE_TEST_FAIL=checkpoint@<step>`` makes that checkpoint write raise ``OSError(ENOSPC)`` at
the same place (the disk filling up part-way). Both are unset in normal use; each costs one
environment lookup.
"""

from __future__ import annotations

import errno
import os
import time
from pathlib import Path

ENV = "UNIM2AE_TEST_PAUSE"
MARKER_ENV = "UNIM2AE_TEST_PAUSE_MARKER"
RANK_ENV = "UNIM2AE_TEST_PAUSE_RANK"
FAIL_ENV = "UNIM2AE_TEST_FAIL"


def maybe_pause(where: str, step: int) -> None:
    """Sleep (for good) when ``UNIM2AE_TEST_PAUSE`` names this place and step."""
    spec = os.environ.get(ENV)
    if not spec or spec != f"{where}@{step}":
        return
    only = os.environ.get(RANK_ENV)
    if only is not None and only != os.environ.get("RANK", "0"):
        return
    marker = os.environ.get(MARKER_ENV)
    if marker:
        Path(marker).write_text(f"{where}@{step} pid={os.getpid()}\n")
    time.sleep(3600)


def maybe_fail(where: str, step: int, path: str | Path) -> None:
    """Raise ``OSError(ENOSPC)`` on ``path`` when ``UNIM2AE_TEST_FAIL`` names this place and step."""
    if os.environ.get(FAIL_ENV) == f"{where}@{step}":
        raise OSError(errno.ENOSPC, "No space left on device (injected by UNIM2AE_TEST_FAIL)", str(path))
