"""Value checks that need a host synchronisation (``bool(tensor.all())``) run only when asked for.

Hot forward paths never read tensor values back to the host by default; static shapes travel as Python
tuples and inputs are validated at the data boundary. ``UNIM2AE_DEBUG=1`` in the environment, or
``with unim2ae.debug.checks():``, turns the extra in-graph checks on (index ranges, finite values).
"""

from __future__ import annotations

import contextlib
import os

_enabled = os.environ.get("UNIM2AE_DEBUG", "") == "1"


def enabled() -> bool:
    return _enabled


@contextlib.contextmanager
def checks(on: bool = True):
    """Enable (or disable) the debug value checks inside the block."""
    global _enabled
    before, _enabled = _enabled, on
    try:
        yield
    finally:
        _enabled = before
