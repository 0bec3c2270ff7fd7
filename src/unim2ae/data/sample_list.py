"""Lists of sample tokens to leave out of training (``--skip-bad-samples``), never silently.

A list file holds one sample token per line; blank lines and ``#`` comments are ignored, and the
first whitespace-separated word of a line is the token (so ``unim2ae check-data --bad-samples-out``
can write the problem after it). Excluding logs how many keyframes were left out and how many listed
tokens are not in the dataroot.
"""

from __future__ import annotations

import logging
from collections.abc import Iterable
from pathlib import Path

import numpy as np

from unim2ae.data.errors import DataError

log = logging.getLogger("unim2ae.data")


def read_sample_list(path: str | Path) -> tuple[str, ...]:
    """The tokens of a sample-list file, in file order, without duplicates.

    Raises:
        DataError: the file is missing or unreadable, or holds no token.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as e:
        raise DataError(path, f"cannot read the sample list: {getattr(e, 'strerror', None) or e}") from e
    tokens = [line.split("#", 1)[0].split() for line in text.splitlines()]
    out = tuple(dict.fromkeys(words[0] for words in tokens if words))
    if not out:
        raise DataError(path, "the sample list holds no token (one sample token per line)")
    return out


def exclude_samples(keyframes, skip: Iterable[str], where: str = ""):
    """The view of ``keyframes`` (a :class:`~unim2ae.data.index_table.KeyframeTable`) without the
    samples in ``skip``; logs the count once (and the listed tokens it does not hold)."""
    skip = set(skip)
    tokens = keyframes.tokens
    keep = np.array([t not in skip for t in tokens], dtype=bool)
    left_out = int((~keep).sum())
    unknown = len(skip - set(tokens))
    prefix = f"{where}: " if where else ""
    log.warning(
        "%sskipping %d of %d keyframes listed as bad samples%s",
        prefix,
        left_out,
        len(tokens),
        f" ({unknown} listed token(s) are not among them)" if unknown else "",
    )
    return keyframes.where(keep)
