"""The official algorithms of the UniM2AE pre-training step, as benchmark-only substitutes.

``official_ops()`` is a context manager that swaps the project's op entry points, inside this
process only, for the algorithms the official code runs (reference: /work/shared/reference/
official-unim2ae.md §2.3-2.7, §3.1, §4.2, §5). Each computes the same function as the op it replaces
(the benchmark asserts the loss matches), only the algorithm differs:

- deformable attention (MMIM 3-D and SCA 2-D): one ``F.grid_sample`` per level over ``[B*H, Dh, ...]``
  and an attention-weighted sum (``deform_attn_reference``, the port of the official MSDA);
- SST window attention: windows grouped into drop levels by token count (30, 60, 100, 200, 256), each
  level gathered into a zero-padded ``[T, n_win, C]`` tensor and run through the multi-head attention
  of ``nn.MultiheadAttention`` (``need_weights=True``, the default the official call keeps) with a
  ``key_padding_mask``, output projection per level, then written back per token;
- masked Swin window attention: GreenMIM grouping. Per image and layout, windows of visible tokens are
  packed into groups of at most ``window²`` tokens by repeated subset-sum (knapsack) dynamic programming
  in Python, once per stage layout and shift (as GreenMIM's ``BasicLayer``); a stage with at most
  ``2·window²`` visible tokens per image is one group ("masking" mode). Each group is padded to the
  longest group and attends with an explicit softmax over ``q·kᵀ·scale + mask``, where the mask is the
  relative-position bias inside a window and ``-100`` across windows and at padding;
- Chamfer: the full ``(V, K, M, 3)`` difference tensor, squared and summed, padded targets set to
  ``+inf``, minimum over each direction.
"""

from __future__ import annotations

import contextlib
import math

import torch
import torch.nn.functional as F

from unim2ae.models.camera import swin as swin_mod
from unim2ae.models.fusion import deformable as deformable_mod
from unim2ae.models.lidar import losses as lidar_losses_mod
from unim2ae.models.lidar import sst as sst_mod
from unim2ae.ops.chamfer import ChamferDistances, _valid
from unim2ae.ops.deform_attn import deform_attn_reference

CROSS_WINDOW = -100.0  # GreenMIM's additive mask between windows (and at padding)


# ---- deformable attention ---------------------------------------------------------------------------
def deform_attn_official(value, spatial_shapes, level_start, sampling_locations, attention_weights, impl=None):
    """The official MSDA sampling: ``grid_sample`` per level (``impl`` is ignored)."""
    return deform_attn_reference(value, spatial_shapes, level_start, sampling_locations, attention_weights)


# ---- SST: drop levels + nn.MultiheadAttention with key padding --------------------------------------------
def sst_attention_official(self, x: torch.Tensor, pos: torch.Tensor, plan) -> torch.Tensor:
    """``WindowSelfAttention.forward`` the official way: ``x, pos (L, C)`` -> ``(L, C)``."""
    L, C = x.shape
    qk_in = x + pos.to(x.dtype)
    out = x.new_zeros(L, C)
    for bucket in plan.buckets:  # one drop level
        n, T = bucket.token_index.shape
        pad = bucket.key_padding  # (n, T)
        idx = bucket.token_index.clamp(min=0)
        keep = (~pad)[..., None].to(x.dtype)
        q = (qk_in[idx] * keep).transpose(0, 1)  # (T, n, C), zero-padded as flat2window
        v = (x[idx] * keep).transpose(0, 1)
        o, _ = F.multi_head_attention_forward(
            q, q, v, C, self.num_heads, self.in_proj_weight, self.in_proj_bias, None, None, False,
            self.dropout, self.out_proj.weight, self.out_proj.bias, training=self.training,
            key_padding_mask=pad, need_weights=True,
        )
        o = o.transpose(0, 1)  # (n, T, C)
        real = ~pad
        out = out.index_put((bucket.token_index[real],), o[real])  # window2flat
    return out


# ---- Swin: GreenMIM grouping --------------------------------------------------------------------------
def knapsack(capacity: int, weights: list[int]) -> list[int]:
    """Indices of a subset of ``weights`` with the largest sum ``<= capacity`` (0/1 knapsack, value = weight),
    by the textbook ``O(n * capacity)`` table in plain Python."""
    n = len(weights)
    table = [[0] * (capacity + 1) for _ in range(n + 1)]
    for i in range(1, n + 1):
        wi, prev, cur = weights[i - 1], table[i - 1], table[i]
        for w in range(capacity + 1):
            best = prev[w]
            if wi <= w and prev[w - wi] + wi > best:
                best = prev[w - wi] + wi
            cur[w] = best
    chosen, w = [], capacity
    for i in range(n, 0, -1):
        if table[i][w] != table[i - 1][w]:
            chosen.append(i - 1)
            w -= weights[i - 1]
    return chosen[::-1]


def group_windows(capacity: int, counts: list[int]) -> list[list[int]]:
    """GreenMIM's greedy grouping: solve the knapsack on the windows left, take its subset as a group, repeat."""
    left = list(range(len(counts)))
    groups = []
    while left:
        pick = knapsack(capacity, [counts[i] for i in left])
        if not pick:  # a window larger than the capacity forms its own group
            pick = [0]
        groups.append([left[i] for i in pick])
        chosen = set(pick)
        left = [w for j, w in enumerate(left) if j not in chosen]
    return groups


class _SwinGroups:
    """The groups of one Swin layout: token index ``(G, T)`` (-1 padding) and window label ``(G, T)``."""

    def __init__(self, plan, image: torch.Tensor, window: int, num_images: int) -> None:
        capacity = window * window
        windows = []  # (image, window id, token indices)
        for bucket in plan.buckets:
            for row, wid in zip(bucket.token_index.tolist(), bucket.window_id.tolist()):
                toks = [t for t in row if t >= 0]
                windows.append((int(image[toks[0]]), wid, toks))
        windows.sort(key=lambda w: (w[0], w[1]))
        per_image: dict[int, list] = {}
        for w in windows:
            per_image.setdefault(w[0], []).append(w)
        cache: dict[tuple[int, ...], list[list[int]]] = {}
        rows, labels = [], []
        for wins in per_image.values():
            counts = [len(w[2]) for w in wins]
            if sum(counts) <= 2 * capacity:  # "masking" mode: the whole image is one group
                groups = [list(range(len(wins)))]
            else:
                key = tuple(counts)
                if key not in cache:
                    cache[key] = group_windows(capacity, counts)
                groups = cache[key]
            for g in groups:
                rows.append([t for i in g for t in wins[i][2]])
                labels.append([i for i in g for _ in wins[i][2]])
        T = max(len(r) for r in rows)
        self.token_index = torch.tensor([r + [-1] * (T - len(r)) for r in rows], dtype=torch.long)
        self.label = torch.tensor([lb + [-1] * (T - len(lb)) for lb in labels], dtype=torch.long)


# keyed by id(plan); each entry keeps its plan alive so an id is never reused while cached
_LAYOUT_IMAGES: dict[int, tuple[object, torch.Tensor, int]] = {}
_GROUPS: dict[int, _SwinGroups] = {}


def _layout_official(self, coords_nyx, num_images, grid_hw):
    layout = _ORIGINAL["swin_layout"](self, coords_nyx, num_images, grid_hw)
    for plan in layout.plans:
        _LAYOUT_IMAGES[id(plan)] = (plan, coords_nyx[:, 0], num_images)
    return layout


def swin_attention_official(self, x, coords_yx, plan, rel_index=()):
    """``WindowAttention.forward`` with GreenMIM's group attention: ``x (L, C)`` -> ``(L, C)``."""
    L, C = x.shape
    H = self.num_heads
    groups = _GROUPS.get(id(plan))
    if groups is None:
        _, image, n_img = _LAYOUT_IMAGES[id(plan)]
        groups = _GROUPS[id(plan)] = _SwinGroups(plan, image, self.window, n_img)
    tok, lab = groups.token_index.to(x.device), groups.label.to(x.device)
    G, T = tok.shape
    pad = tok < 0
    qkv = self.qkv(x).view(L, 3, H, C // H)
    grouped = qkv[tok.clamp(min=0)] * (~pad)[:, :, None, None, None].to(x.dtype)  # (G, T, 3, H, Dh)
    q, k, v = grouped.permute(2, 0, 3, 1, 4).unbind(0)  # each (G, H, T, Dh)
    scale = 1.0 / math.sqrt(C // H)
    attn = (q * scale) @ k.transpose(-2, -1)  # (G, H, T, T)
    rel = swin_mod.relative_position_index(coords_yx, tok, self.window)  # (G, T, T)
    bias = self.relative_position_bias_table[rel.flatten()].view(G, T, T, H).permute(0, 3, 1, 2)
    same = (lab[:, :, None] == lab[:, None, :]) & ~pad[:, None, :]  # (G, T, T)
    mask = torch.where(same[:, None], bias, torch.full_like(bias, CROSS_WINDOW))
    attn = (attn + mask).softmax(-1)
    o = (attn @ v).transpose(1, 2).reshape(G, T, C)  # (G, T, C)
    real = ~pad
    out = x.new_zeros(L, C).index_put((tok[real],), o[real])
    return self.proj(out)


# ---- Chamfer on the full difference tensor ------------------------------------------------------------
def chamfer_distance_official(src, dst, src_padding=None, dst_padding=None) -> ChamferDistances:
    """``(N, K, 3)`` vs ``(N, M, 3)``: the ``(N, K, M, 3)`` differences, padded slots at ``+inf``."""
    sv, dv = _valid(src, src_padding), _valid(dst, dst_padding)
    d = (src[:, :, None, :] - dst[:, None, :, :]).pow(2).sum(-1)  # (N, K, M)
    inf = torch.tensor(float("inf"), dtype=d.dtype, device=d.device)
    s2d = torch.where(dv[:, None, :], d, inf).min(dim=2).values
    d2s = torch.where(sv[:, :, None], d, inf).min(dim=1).values
    has_dst, has_src = dv.any(1, keepdim=True), sv.any(1, keepdim=True)
    s2d = torch.where(sv & has_dst, s2d, torch.zeros_like(s2d))
    d2s = torch.where(dv & has_src, d2s, torch.zeros_like(d2s))
    return ChamferDistances(s2d, d2s, sv & has_dst, dv & has_src)


_ORIGINAL: dict[str, object] = {}


@contextlib.contextmanager
def official_ops():
    """Swap in the official algorithms for the duration of the block (this process only)."""
    patches = [
        (deformable_mod, "deform_attn", deform_attn_official),
        (sst_mod.WindowSelfAttention, "forward", sst_attention_official),
        (swin_mod.WindowAttention, "forward", swin_attention_official),
        (swin_mod.MaskedSwin, "_layout", _layout_official),
        (lidar_losses_mod, "chamfer_distance", chamfer_distance_official),
    ]
    saved = [(obj, name, getattr(obj, name)) for obj, name, _ in patches]
    _ORIGINAL["swin_layout"] = swin_mod.MaskedSwin._layout
    try:
        for obj, name, fn in patches:
            setattr(obj, name, fn)
        yield
    finally:
        for obj, name, fn in saved:
            setattr(obj, name, fn)
        _LAYOUT_IMAGES.clear()
        _GROUPS.clear()
