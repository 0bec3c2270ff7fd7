"""Ragged window attention: the one op shared by the LiDAR SST and the masked camera Swin.

Tokens carry an integer window id. ``plan_windows`` groups them by id, puts every window into the
smallest "bucket" (padded length, SST's drop levels) that holds it, and records, per bucket, the
token index of every slot (``-1`` = padding). ``window_attention`` then runs one
``scaled_dot_product_attention`` per bucket with a key-padding mask and an optional additive
bias (Swin's relative-position bias) and writes the results back in the input token order.
Nothing is ever dropped: a window larger than the largest bucket gets an extra bucket padded to
its own size.

``window_attention_reference`` is the readable per-window loop with the same signature.

Axis names: ``L`` tokens, ``H`` heads, ``Dh`` head dim, ``D`` coordinate columns (batch first),
``n`` windows in a bucket, ``T`` bucket length.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from unim2ae import debug

DEFAULT_BUCKETS: tuple[int, ...] = (30, 60, 100, 200, 256)

BiasFn = Callable[[torch.Tensor], "torch.Tensor | None"]


# ---- window ids from integer coordinates (pure index math) -------------------------------------
def window_coords(
    coords: torch.Tensor, window_shape: Sequence[int], shift: Sequence[int]
) -> tuple[torch.Tensor, torch.Tensor]:
    """Window coordinate and in-window position of each token.

    A token at ``c`` (per spatial axis) lands in window ``(c + (ws - shift) % ws) // ws`` at in-window
    position ``(c + (ws - shift) % ws) % ws``. This is the official masked-Swin rule (shift 3 for
    7x7 windows, no cyclic roll) and gives the same partition and in-window positions as SST's
    offsets (16 for shift 0, 8 for shift 8 on 16x16 windows; window labels differ by a constant).

    Args:
        coords: ``(L, D)`` int64, column 0 the batch index, then the spatial axes in any order.
        window_shape: ``D - 1`` window sizes, in the same axis order as ``coords[:, 1:]``.
        shift: ``D - 1`` shifts (``0 <= shift < ws``), same order.

    Returns:
        ``win (L, D - 1)`` int64 window coordinate, ``pos (L, D - 1)`` int64 in-window position.
    """
    nd = coords.shape[1] - 1
    if len(window_shape) != nd or len(shift) != nd:
        raise ValueError(f"window_coords: coords have {nd} spatial axes, got window {window_shape}, shift {shift}")
    ws = torch.tensor(list(window_shape), dtype=torch.long, device=coords.device)
    offset = torch.tensor([(w - s) % w for w, s in zip(window_shape, shift)], dtype=torch.long, device=coords.device)
    shifted = coords[:, 1:].long() + offset
    return shifted // ws, shifted % ws


def window_ids(
    coords: torch.Tensor,
    window_shape: Sequence[int],
    shift: Sequence[int],
    grid_shape: Sequence[int] | None = None,
) -> torch.Tensor:
    """One int64 id per token, unique per (sample, window).

    Args:
        coords: ``(L, D)`` int64 ``(b, ...)``; window_shape / shift: as in :func:`window_coords`.
        grid_shape: optional ``D - 1`` grid extents (same order) to fix the id layout independently of
            the data; without it the radix per axis is taken from the largest window coordinate.

    Returns:
        ``(L,)`` int64 ids (``b * n_win_per_sample + raster index of the window``).
    """
    win, _ = window_coords(coords, window_shape, shift)
    if grid_shape is not None:
        # (c + offset) // ws <= (g - 1 + ws - 1) // ws
        radix = [(g - 1 + w - 1) // w + 1 for g, w in zip(grid_shape, window_shape)]
        if debug.enabled() and win.numel() and bool((win >= torch.tensor(radix, device=win.device)).any()):
            raise ValueError(f"window_ids: coordinates outside grid_shape {tuple(grid_shape)}")
    else:
        radix = [int(win[:, a].max()) + 1 if win.numel() else 1 for a in range(win.shape[1])]
    flat = coords[:, 0].long()
    for a, r in enumerate(radix):
        flat = flat * r + win[:, a]
    return flat


# ---- the plan ------------------------------------------------------------------------------------
@dataclass(frozen=True)
class WindowBucket:
    """Windows padded to one common length.

    Attributes:
        token_index: ``(n, T)`` int64 token index per slot, ``-1`` for padding (real tokens first).
        key_padding: ``(n, T)`` bool, True where the slot is padding.
        window_id: ``(n,)`` int64 the id of each window.
        real_slots: ``(R,)`` int64 flat (row-major) positions of the real slots in ``(n * T)``; built with
            the plan so attention never computes it (a data-dependent size: a host sync per call).
    """

    token_index: torch.Tensor
    key_padding: torch.Tensor
    window_id: torch.Tensor
    real_slots: torch.Tensor

    @property
    def length(self) -> int:
        return int(self.token_index.shape[1])

    @property
    def num_windows(self) -> int:
        return int(self.token_index.shape[0])


@dataclass(frozen=True)
class WindowPlan:
    """Windows of one token set and layout, built once and reused by every layer with that layout.

    Attributes:
        num_tokens: ``L``.
        buckets: the non-empty buckets, in increasing length; an over-size bucket (if any) is last.
        restore: ``(L,)`` int64; concatenating every bucket's real slots (row-major) and indexing
            with ``restore`` gives back the input token order.
    """

    num_tokens: int
    buckets: tuple[WindowBucket, ...]
    restore: torch.Tensor

    @property
    def num_windows(self) -> int:
        return sum(b.num_windows for b in self.buckets)


@functools.lru_cache(maxsize=64)
def _bucket_bounds(sizes: tuple[int, ...], device: torch.device) -> torch.Tensor:
    """The bucket lengths as a device tensor, made once per (sizes, device): no per-call host copy."""
    return torch.tensor(sizes, dtype=torch.long, device=device)


def plan_windows(window_id: torch.Tensor, buckets: Sequence[int] = DEFAULT_BUCKETS) -> WindowPlan:
    """Group tokens by window id and bucket the windows by token count.

    Args:
        window_id: ``(L,)`` int64, equal for tokens of the same (sample, window).
        buckets: increasing bucket lengths; a window of ``k`` tokens goes to the smallest bucket
            ``>= k``; windows above ``buckets[-1]`` go to one extra bucket padded to their max size.

    Returns:
        a :class:`WindowPlan`.
    """
    if window_id.dim() != 1:
        raise ValueError(f"plan_windows: window_id must be (L,), got {tuple(window_id.shape)}")
    sizes = tuple(int(b) for b in buckets)
    if not sizes or any(b <= 0 for b in sizes) or sorted(set(sizes)) != list(sizes):
        raise ValueError(f"plan_windows: buckets must be positive and strictly increasing, got {tuple(buckets)}")
    device = window_id.device
    L = int(window_id.numel())
    if L == 0:
        return WindowPlan(0, (), torch.zeros(0, dtype=torch.long, device=device))

    uniq, inverse, counts = torch.unique(window_id, return_inverse=True, return_counts=True)
    order = torch.argsort(inverse, stable=True)  # tokens grouped by window, input order inside
    start = torch.cumsum(counts, 0) - counts
    slot = torch.arange(L, device=device) - start[inverse[order]]  # in-window slot of order[i]

    # bucket level per window (== len(sizes) for over-size windows); the bucket lengths are host constants
    level = torch.searchsorted(_bucket_bounds(sizes, device), counts)
    token_level = level[inverse[order]]
    # the one host read of the plan: windows and tokens per level and the largest window (an over-size
    # bucket's length); everything else is sliced from level-sorted orders with these host sizes
    nl = len(sizes) + 1
    win_per_level = torch.bincount(level, minlength=nl)
    tok_per_level = torch.zeros(nl, dtype=counts.dtype, device=device).index_add_(0, level, counts)
    host = torch.cat([win_per_level, tok_per_level, counts.max().view(1)]).tolist()
    n_win, n_tok, max_count = host[:nl], host[nl : 2 * nl], host[-1]
    # stable sorts keep window order (and so row-major slot order) inside each level
    win_order = torch.argsort(level, stable=True)
    tok_order = torch.argsort(token_level, stable=True)
    win_start = torch.cumsum(win_per_level, 0) - win_per_level
    row_of_window = torch.empty_like(level)
    row_of_window[win_order] = torch.arange(level.numel(), device=device) - win_start[level[win_order]]

    out: list[WindowBucket] = []
    concat_tokens: list[torch.Tensor] = []
    w0 = t0 = 0
    for lv in range(nl):
        n, m = n_win[lv], n_tok[lv]
        if n == 0:
            continue
        T = sizes[lv] if lv < len(sizes) else max_count
        sel = tok_order[t0 : t0 + m]  # positions in ``order`` of this level's tokens, window-major
        toks = order[sel]
        real = row_of_window[inverse[toks]] * T + slot[sel]
        token_index = torch.full((n * T,), -1, dtype=torch.long, device=device).index_put((real,), toks)
        token_index = token_index.view(n, T)
        out.append(WindowBucket(token_index, token_index < 0, uniq[win_order[w0 : w0 + n]], real))
        concat_tokens.append(toks)  # == token_index[~key_padding] (row-major)
        w0, t0 = w0 + n, t0 + m
    flat = torch.cat(concat_tokens)
    restore = torch.empty_like(flat)
    restore[flat] = torch.arange(L, device=device)
    return WindowPlan(L, tuple(out), restore)


def _check(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, plan: WindowPlan) -> None:
    if q.dim() != 3 or q.shape != k.shape or q.shape[:2] != v.shape[:2]:
        raise ValueError(f"window_attention: q, k, v must be (L, H, Dh), got {q.shape}, {k.shape}, {v.shape}")
    if q.shape[0] != plan.num_tokens:
        raise ValueError(f"window_attention: {q.shape[0]} tokens but the plan was built for {plan.num_tokens}")


def _bias_for(bias_fn: BiasFn | None, token_index: torch.Tensor, H: int) -> torch.Tensor | None:
    if bias_fn is None:
        return None
    bias = bias_fn(token_index)
    if bias is None:
        return None
    n, T = token_index.shape
    if bias.shape != (n, H, T, T) and bias.dim() == 4 and bias.shape[-2:] == (T, T):
        bias = bias.expand(n, H, T, T)
    if bias.shape != (n, H, T, T):
        raise ValueError(f"window_attention: bias_fn returned {tuple(bias.shape)}, expected {(n, H, T, T)}")
    return bias


# ---- fast path -------------------------------------------------------------------------------------
def window_attention(
    q: torch.Tensor,
    k: torch.Tensor,
    v: torch.Tensor,
    plan: WindowPlan,
    bias_fn: BiasFn | None = None,
    dropout_p: float = 0.0,
) -> torch.Tensor:
    """Softmax attention inside each window, batched per bucket with SDPA.

    Args:
        q, k: ``(L, H, Dh)``; v: ``(L, H, Dv)``; already projected (scale ``1/sqrt(Dh)`` applied here).
        plan: from :func:`plan_windows` on the same ``L`` tokens.
        bias_fn: ``token_index (n, T) int64 (-1 = padding) -> (n, H, T, T)`` additive bias or None.
        dropout_p: attention-probability dropout (pass 0 at eval).

    Returns:
        ``(L, H, Dv)`` in the input token order.
    """
    _check(q, k, v, plan)
    L, H, _ = q.shape
    if L == 0:
        return v.new_zeros(v.shape)
    outs = []
    # index_select, not x[idx]: the same values, and its backward (index_add) is cheaper on CPU and
    # does not depend on the thread order when an index repeats (padding slots all read token 0)
    for bucket in plan.buckets:
        n, T = bucket.token_index.shape
        idx = bucket.token_index.clamp(min=0).flatten()  # padding gathers token 0; masked out below
        qb = q.index_select(0, idx).view(n, T, H, -1).transpose(1, 2)  # (n, H, T, Dh)
        kb = k.index_select(0, idx).view(n, T, H, -1).transpose(1, 2)
        vb = v.index_select(0, idx).view(n, T, H, -1).transpose(1, 2)
        pad_key = bucket.key_padding[:, None, None, :]  # (n, 1, 1, T)
        bias = _bias_for(bias_fn, bucket.token_index, H)
        if bias is None:
            mask = ~pad_key  # True = take part
        else:
            mask = bias.to(q.dtype).masked_fill(pad_key, float("-inf"))
        ob = F.scaled_dot_product_attention(qb, kb, vb, attn_mask=mask, dropout_p=dropout_p)
        real = bucket.real_slots  # row-major, as plan.restore expects
        outs.append(ob.transpose(1, 2).reshape(n * T, H, -1).index_select(0, real))  # (real slots, H, Dv)
    return torch.cat(outs).index_select(0, plan.restore)


# ---- reference -------------------------------------------------------------------------------------
def window_attention_reference(
    q: torch.Tensor,
    k: torch.Tensor,
    v: torch.Tensor,
    plan: WindowPlan,
    bias_fn: BiasFn | None = None,
    dropout_p: float = 0.0,
) -> torch.Tensor:
    """Same contract as :func:`window_attention`; one window at a time, plain softmax, no padding.

    ``bias_fn`` is called per window with its unpadded ``(1, k)`` token index.
    """
    _check(q, k, v, plan)
    H = q.shape[1]
    scale = 1.0 / math.sqrt(q.shape[-1])
    rows, outs = [], []
    for bucket in plan.buckets:
        for row in bucket.token_index:
            idx = row[row >= 0]
            qw, kw, vw = q[idx].transpose(0, 1), k[idx].transpose(0, 1), v[idx].transpose(0, 1)  # (H, k, Dh)
            logits = qw @ kw.transpose(-1, -2) * scale
            bias = _bias_for(bias_fn, idx[None], H)
            if bias is not None:
                logits = logits + bias[0].to(logits.dtype)
            attn = torch.softmax(logits, dim=-1)
            if dropout_p > 0:
                attn = F.dropout(attn, p=dropout_p)
            rows.append(idx)
            outs.append((attn @ vw).transpose(0, 1))
    if not rows:
        return v.new_zeros(v.shape)
    order = torch.cat(rows)
    inverse = torch.empty_like(order)
    inverse[order] = torch.arange(len(order), device=order.device)
    return torch.cat(outs)[inverse]
