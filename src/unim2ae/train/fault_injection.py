"""A test hook that freezes a run at a chosen place so a test can SIGKILL it there.

``UNIM2AE_TEST_PAUSE=<where>@<step>`` (``where`` is ``step`` — inside an optimizer step, after the
backward pass — or ``checkpoint`` — inside a checkpoint write, after the weights file is on disk
but before the training state) makes the process create the file named by
``UNIM2AE_TEST_PAUSE_MARKER`` and then sleep, so the kill lands exactly there. Unset in normal use;
it costs one environment lookup.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

ENV = "UNIM2AE_TEST_PAUSE"
MARKER_ENV = "UNIM2AE_TEST_PAUSE_MARKER"


def maybe_pause(where: str, step: int) -> None:
    """Sleep (for good) when ``UNIM2AE_TEST_PAUSE`` names this place and step."""
    spec = os.environ.get(ENV)
    if not spec or spec != f"{where}@{step}":
        return
    marker = os.environ.get(MARKER_ENV)
    if marker:
        Path(marker).write_text(f"{where}@{step} pid={os.getpid()}\n")
    time.sleep(3600)
