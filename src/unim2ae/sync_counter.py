"""Count the calls that would make the host wait for an accelerator (a CPU-testable sync budget).

On a GPU, reading a value back (``.item()``, ``.tolist()``, ``bool(t)``, ``int(t)``), a data-dependent output
size (``nonzero``, ``unique``, boolean-mask indexing, ``repeat_interleave`` without ``output_size``) and a
device -> host copy (``.cpu()``, ``.numpy()``, ``.to("cpu")``) each block the host until the queued kernels
have run. :func:`count_syncs` patches those entry points on ``torch`` / ``torch.Tensor`` for the duration of
a block and counts the calls, whatever device the tensors are on, so a CPU test can bound how many syncs a
step *would* make on a GPU (an upper bound: a read of a tensor that would live on the host there counts too)::

    with count_syncs() as syncs:
        model(batch).loss.backward()
    assert syncs.total <= BUDGET, syncs.by_name

Nested calls count once (``Tensor.unique`` calling ``torch.unique`` is one sync). Not thread-safe beyond
the GIL; meant for tests and benchmarks, never for training.
"""

from __future__ import annotations

import collections
import contextlib
import functools
import traceback
from collections.abc import Iterator
from dataclasses import dataclass, field

import torch

# (owner, attribute) of every patched entry point; the name counted is "<owner>.<attribute>"
_METHODS = ("item", "tolist", "__bool__", "__int__", "__float__", "__index__", "nonzero", "unique",
            "unique_consecutive", "cpu", "numpy", "masked_select", "argwhere")
_FUNCTIONS = ("nonzero", "unique", "unique_consecutive", "masked_select", "argwhere")


@dataclass
class SyncCount:
    """Counts per entry point (``by_name``) and, when ``where`` was asked for, per calling source line."""

    by_name: collections.Counter = field(default_factory=collections.Counter)
    by_site: collections.Counter = field(default_factory=collections.Counter)

    @property
    def total(self) -> int:
        return sum(self.by_name.values())


def _is_mask(index) -> bool:
    if isinstance(index, torch.Tensor):
        return index.dtype in (torch.bool, torch.uint8)
    if isinstance(index, (tuple, list)):
        return any(_is_mask(i) for i in index)
    return False


def _to_host(args, kwargs) -> bool:
    target = kwargs.get("device", args[0] if args else None)
    if isinstance(target, (str, torch.device)):
        return torch.device(target).type == "cpu"
    return False


def _unsized_repeat(args, kwargs) -> bool:
    """``repeat_interleave`` by a tensor of repeats without ``output_size`` (or of the repeats alone)."""
    if "output_size" in kwargs:
        return False
    repeats = args[1] if len(args) > 1 else kwargs.get("repeats")
    return len(args) == 1 and "repeats" not in kwargs or isinstance(repeats, torch.Tensor)


@contextlib.contextmanager
def count_syncs(where: bool = False) -> Iterator[SyncCount]:
    """Patch the synchronising entry points inside the block and count their calls.

    Args:
        where: also record the innermost ``unim2ae`` source line of each call in ``by_site`` (slower).
    """
    count = SyncCount()
    depth = [0]
    saved: list[tuple[object, str, object]] = []

    def record(name: str) -> None:
        count.by_name[name] += 1
        if where:
            frames = [f for f in traceback.extract_stack()[:-2] if "unim2ae" in f.filename
                      and not f.filename.endswith("sync_counter.py")]
            site = f"{frames[-1].filename.rsplit('src/', 1)[-1]}:{frames[-1].lineno}" if frames else "<outside>"
            count.by_site[f"{name} @ {site}"] += 1

    def wrap(owner, attr: str, name: str, condition=None):
        original = getattr(owner, attr)
        own = attr in vars(owner)  # inherited attributes are deleted again on exit, not re-set

        @functools.wraps(original)
        def wrapper(*args, **kwargs):
            if depth[0] == 0 and (condition is None or condition(args, kwargs)):
                record(name)
            depth[0] += 1
            try:
                return original(*args, **kwargs)
            finally:
                depth[0] -= 1

        saved.append((owner, attr, original if own else None))
        setattr(owner, attr, wrapper)

    try:
        for attr in _METHODS:
            wrap(torch.Tensor, attr, f"Tensor.{attr}")
        for attr in _FUNCTIONS:
            wrap(torch, attr, f"torch.{attr}")
        wrap(torch.Tensor, "__getitem__", "Tensor[mask]", lambda a, k: _is_mask(a[1]))
        wrap(torch.Tensor, "__setitem__", "Tensor[mask]=", lambda a, k: _is_mask(a[1]))
        wrap(torch.Tensor, "to", "Tensor.to(cpu)", lambda a, k: _to_host(a[1:], k))
        wrap(torch.Tensor, "repeat_interleave", "Tensor.repeat_interleave", _unsized_repeat)
        wrap(torch, "repeat_interleave", "torch.repeat_interleave", _unsized_repeat)
        wrap(torch, "where", "torch.where(cond)", lambda a, k: len(a) + len(k) == 1)
        yield count
    finally:
        for owner, attr, original in reversed(saved):
            if original is None:
                delattr(owner, attr)
            else:
                setattr(owner, attr, original)
