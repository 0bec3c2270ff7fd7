"""Masked Swin-T over the visible tokens only (GreenMIM-style), with Swin-T parameter names.

Only visible tokens enter the encoder, at every stage. Tokens are kept as one ragged list
``x (L, C)`` over all images with integer coordinates ``coords_nyx (L, 3)`` = (image, row, col) in
raster order (image-major). Window attention runs over the visible tokens of each window through
the shared ragged op (``unim2ae.ops.window_attention``), with Swin's relative-position bias.
Shifted windows follow the official rule: window id ``(c + (ws − shift) % ws) // ws``, shift
``ws // 2`` on odd blocks, no cyclic roll; a stage whose grid is not larger than the window uses one
window of ``min(h, w)`` and no shift (as Swin). Patch merging gathers each token's own 2×2 block
through an explicit 2-D index map (fix of official bug §10.1). Drop-path (``cfg.drop_path``, training
only) drops a block's residual branches per image, at rates linearly spaced over all blocks (mmdet).

Parameter names follow the Microsoft Swin layout: ``patch_embed.proj``, ``patch_embed.norm``,
``layers.{i}.blocks.{j}.{norm1,attn.qkv,attn.proj,attn.relative_position_bias_table,norm2,mlp.fc1,mlp.fc2}``,
``layers.{i}.downsample.{norm,reduction}`` (end of stage ``i``), ``norm``; with ``cfg.out_stages`` also
``norm{s}`` for each requested stage but the last (mmdet's ``norm1``, ``norm2``; its ``norm3`` is ``norm``).

Axis names: ``N`` images (``B·Ncam``), ``L`` visible tokens (all images), ``C`` channels, ``H`` heads,
``h, w`` a stage grid.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn
from torch.utils.checkpoint import checkpoint

from unim2ae import debug
from unim2ae.models.camera.config import CameraConfig
from unim2ae.models.camera.masking import upsample_mask
from unim2ae.ops.window_attention import WindowPlan, plan_windows, window_attention, window_ids


# ---- pure index math -------------------------------------------------------------------------------
def stage_window(grid_hw: tuple[int, int], window: int, shift: int) -> tuple[int, int]:
    """Effective ``(window, shift)`` on a stage grid: one window of ``min(h, w)``, no shift, when the
    grid is not larger than the window (Swin's rule)."""
    side = min(grid_hw)
    if side <= window:
        return side, 0
    return window, shift


def default_buckets(window: int) -> tuple[int, ...]:
    """Padding lengths for windows of up to ``window²`` visible tokens (quarter, half, full)."""
    full = window * window
    return tuple(sorted({max(1, full // 4), max(1, full // 2), full}))


def relative_position_index(coords_yx: torch.Tensor, token_index: torch.Tensor, table_window: int) -> torch.Tensor:
    """Index into a ``(2·table_window − 1)²`` relative-position table for every query/key pair.

    Swin's convention: offset = query − key per axis, index = (dy + w − 1)·(2w − 1) + (dx + w − 1).

    Args:
        coords_yx (L, 2) int64 token coordinates on the stage grid.
        token_index (n, T) int64 tokens of each padded window (−1 = padding, any index returned there).
        table_window: the window size the table was built for (offsets must lie in ±(w − 1)).
    Returns:
        (n, T, T) int64.
    """
    yx = coords_yx[token_index.clamp(min=0)]  # (n, T, 2)
    rel = yx[:, :, None, :] - yx[:, None, :, :] + (table_window - 1)  # (n, T, T, 2)
    return (rel[..., 0] * (2 * table_window - 1) + rel[..., 1]).clamp(0, (2 * table_window - 1) ** 2 - 1)


def merge_children(
    coords_nyx: torch.Tensor, num_images: int, grid_hw: tuple[int, int]
) -> tuple[torch.Tensor, torch.Tensor]:
    """Tokens of the next (half-resolution) stage and the indices of their 2×2 children.

    Through an explicit 2-D index map (correct for any ``h ≠ w``; official bug §10.1 used a raster
    key ``r·H + c``). Children order is official Swin's ``[(0,0), (1,0), (0,1), (1,1)]`` as (row, col).

    Args:
        coords_nyx (L, 3) int64 visible tokens (image, row, col) in raster order; grid_hw ``(h, w)``.
    Returns:
        coords_next (L', 3) int64 in raster order, children (L', 4) int64 indices into ``coords_nyx``.
    """
    h, w = grid_hw
    if h % 2 or w % 2:
        raise ValueError(f"patch merging needs an even grid, got {h}×{w}")
    index_map = torch.full((num_images, h, w), -1, dtype=torch.long, device=coords_nyx.device)
    n, y, x = coords_nyx.unbind(1)
    index_map[n, y, x] = torch.arange(coords_nyx.shape[0], device=coords_nyx.device)
    # parents = tokens at the top-left of their block; raster order is kept by the filter
    top_left = (y % 2 == 0) & (x % 2 == 0)
    L = coords_nyx.shape[0]
    # shapes only: a visible token outside a complete block leaves the count short (no host sync)
    if L % 4:
        raise ValueError("patch merging: some visible tokens belong to no complete 2×2 block")
    if debug.enabled() and int(top_left.sum()) * 4 != L:  # a value check: a host sync
        raise ValueError("patch merging: some visible tokens belong to no complete 2×2 block")
    # complete blocks: exactly L / 4 parents; a stable sort lists them in raster order without the
    # data-dependent size (host sync) of boolean indexing
    parents = torch.argsort((~top_left).to(torch.int8), stable=True)[: L // 4]
    pn, py, px = n[parents], y[parents], x[parents]
    children = torch.stack(
        [index_map[pn, py, px], index_map[pn, py + 1, px], index_map[pn, py, px + 1], index_map[pn, py + 1, px + 1]],
        dim=1,
    )
    if debug.enabled() and children.numel() and bool((children < 0).any()):  # a value check: a host sync
        raise ValueError("patch merging: a 2×2 block is only partly visible (the mask must live on the final grid)")
    return torch.stack([pn, py // 2, px // 2], dim=1), children


def drop_path_rates(drop_path: float, depths: tuple[int, ...]) -> tuple[tuple[float, ...], ...]:
    """Per-stage, per-block stochastic-depth rates: ``linspace(0, drop_path, sum(depths))`` split by stage
    (mmdet / timm Swin: 0 at the first block, ``drop_path`` at the last)."""
    rates = torch.linspace(0.0, drop_path, sum(depths), dtype=torch.float64).tolist()
    bounds = [sum(depths[:i]) for i in range(len(depths) + 1)]
    return tuple(tuple(rates[a:b]) for a, b in zip(bounds[:-1], bounds[1:]))


def drop_path_tokens(x: torch.Tensor, image: torch.Tensor, num_images: int, rate: float) -> torch.Tensor:
    """Stochastic depth on ragged tokens: each image's branch is zeroed with probability ``rate``, else
    scaled by ``1 / (1 − rate)`` (expectation kept), one draw per image (timm/mmdet ``DropPath`` per sample).

    Args:
        x (L, C) a residual branch's output; image (L,) int64 the image of each token.
    Returns:
        (L, C), a new tensor (``x`` itself when ``rate`` is 0).
    """
    if rate <= 0.0:
        return x
    keep = 1.0 - rate
    scale = torch.empty(num_images, dtype=x.dtype, device=x.device).bernoulli_(keep).div_(keep)
    return x * scale.index_select(0, image)[:, None]


# ---- modules, leaf to root ---------------------------------------------------------------------------
@dataclass(frozen=True)
class CameraEncoding:
    """Output of the masked Swin.

    Attributes:
        tokens (N, L_vis, C) visible final-stage tokens after the final LayerNorm, raster order.
        mask (N, h·w) bool, True = removed.
        grid_hw: ``(h, w)`` the final-stage grid (8×22 for 256×704).
        features: one dense ``(N, C_s, h_s, w_s)`` map per ``cfg.out_stages`` stage ``s`` (stride
            ``patch · 2^s``), the stage's output before its patch merging, after its own LayerNorm;
            zeros at removed cells. Empty when ``out_stages`` is ``()``.
    """

    tokens: torch.Tensor
    mask: torch.Tensor
    grid_hw: tuple[int, int]
    features: tuple[torch.Tensor, ...] = ()


def tokens_to_dense(
    x: torch.Tensor, coords_nyx: torch.Tensor, num_images: int, grid_hw: tuple[int, int]
) -> torch.Tensor:
    """Visible tokens onto their stage grid, zeros at removed cells.

    Args: x (L, C) tokens, coords_nyx (L, 3) int64 (image, row, col). Returns (N, C, h, w)."""
    h, w = grid_hw
    n, y, col = coords_nyx.unbind(1)
    flat = (n * h + y) * w + col
    dense = x.new_zeros(num_images * h * w, x.shape[1]).index_copy(0, flat, x)
    return dense.view(num_images, h, w, -1).permute(0, 3, 1, 2)


@dataclass(frozen=True)
class StageLayout:
    """Visible tokens of one stage and their window plans (built once, reused by every block).

    ``rel_index[k][b]`` is the flattened relative-position index (n·T·T,) of bucket ``b`` of
    ``plans[k]`` (k = 0 regular, 1 shifted), shared by every block of the stage.
    """

    coords_nyx: torch.Tensor  # (L, 3) int64
    grid_hw: tuple[int, int]
    plans: tuple[WindowPlan, WindowPlan]  # (regular, shifted)
    rel_index: tuple[tuple[torch.Tensor, ...], tuple[torch.Tensor, ...]]
    num_images: int


class PatchEmbed(nn.Module):
    """4×4 patches → ``embed_dim`` on the visible patches only, then LayerNorm.

    The weight is a Conv2d (Swin's ``patch_embed.proj``); since stride = kernel the conv is a linear
    map of each patch, applied here to gathered visible patches (masked pixels never enter).
    """

    def __init__(self, in_chans: int, dim: int, patch: int, eps: float) -> None:
        super().__init__()
        self.patch = patch
        self.proj = nn.Conv2d(in_chans, dim, kernel_size=patch, stride=patch)
        self.norm = nn.LayerNorm(dim, eps=eps)

    def forward(self, imgs: torch.Tensor, coords_nyx: torch.Tensor) -> torch.Tensor:
        """imgs (N, Cin, H, W), coords_nyx (L, 3) on the H/p × W/p grid → (L, C)."""
        n, c, hh, ww = imgs.shape
        p = self.patch
        patches = imgs.reshape(n, c, hh // p, p, ww // p, p).permute(0, 2, 4, 1, 3, 5)  # (N, h, w, Cin, p, p)
        picked = patches[coords_nyx[:, 0], coords_nyx[:, 1], coords_nyx[:, 2]].reshape(-1, c * p * p)
        return self.norm(F.linear(picked, self.proj.weight.flatten(1), self.proj.bias))


class Mlp(nn.Module):
    def __init__(self, dim: int, hidden: int) -> None:
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(hidden, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(self.act(self.fc1(x)))


class WindowAttention(nn.Module):
    """Multi-head self-attention inside windows of visible tokens, with relative-position bias."""

    def __init__(self, dim: int, num_heads: int, window: int, qkv_bias: bool) -> None:
        super().__init__()
        self.num_heads = num_heads
        self.window = window
        self.qkv = nn.Linear(dim, 3 * dim, bias=qkv_bias)
        self.proj = nn.Linear(dim, dim)
        self.relative_position_bias_table = nn.Parameter(torch.zeros((2 * window - 1) ** 2, num_heads))
        nn.init.trunc_normal_(self.relative_position_bias_table, std=0.02)

    def forward(
        self, x: torch.Tensor, coords_yx: torch.Tensor, plan: WindowPlan, rel_index: tuple[torch.Tensor, ...] = ()
    ) -> torch.Tensor:
        """x (L, C), coords_yx (L, 2) stage-grid coordinates; ``rel_index`` optional precomputed
        flattened indices per bucket of ``plan`` → (L, C)."""
        L, C = x.shape
        q, k, v = self.qkv(x).view(L, 3, self.num_heads, C // self.num_heads).unbind(1)  # each (L, H, Dh)
        known = {id(b.token_index): ri for b, ri in zip(plan.buckets, rel_index)}

        def bias_fn(token_index: torch.Tensor) -> torch.Tensor:
            n, T = token_index.shape
            flat = known.get(id(token_index))
            if flat is None:
                flat = relative_position_index(coords_yx, token_index, self.window).flatten()
            # index_select: its backward (index_add) is much cheaper on CPU than advanced indexing's
            bias = self.relative_position_bias_table.index_select(0, flat).view(n, T, T, -1)
            return bias.permute(0, 3, 1, 2)  # (n, H, T, T)

        out = window_attention(q, k, v, plan, bias_fn=bias_fn)  # (L, H, Dh)
        return self.proj(out.reshape(L, C))


class SwinBlock(nn.Module):
    """Pre-norm Swin block: x + W-MSA(LN(x)), then x + MLP(LN(x)); ``shifted`` picks the layout.

    ``drop_path``: in training, each residual branch is dropped per image with this probability
    (:func:`drop_path_tokens`); an identity in eval mode."""

    def __init__(self, dim: int, num_heads: int, window: int, mlp_ratio: float, qkv_bias: bool, eps: float,
                 shifted: bool, drop_path: float = 0.0) -> None:
        super().__init__()
        self.shifted = shifted
        self.drop_path = float(drop_path)
        self.norm1 = nn.LayerNorm(dim, eps=eps)
        self.attn = WindowAttention(dim, num_heads, window, qkv_bias)
        self.norm2 = nn.LayerNorm(dim, eps=eps)
        self.mlp = Mlp(dim, int(dim * mlp_ratio))

    def forward(self, x: torch.Tensor, layout: StageLayout) -> torch.Tensor:
        k = 1 if self.shifted else 0
        rate = self.drop_path if self.training else 0.0
        image = layout.coords_nyx[:, 0]
        branch = self.attn(self.norm1(x), layout.coords_nyx[:, 1:], layout.plans[k], layout.rel_index[k])
        x = x + drop_path_tokens(branch, image, layout.num_images, rate)
        return x + drop_path_tokens(self.mlp(self.norm2(x)), image, layout.num_images, rate)


class PatchMerging(nn.Module):
    """Concatenate each token's own 2×2 block ``[(0,0),(1,0),(0,1),(1,1)]`` → LN(4C) → Linear(4C→2C)."""

    def __init__(self, dim: int, eps: float) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(4 * dim, eps=eps)
        self.reduction = nn.Linear(4 * dim, 2 * dim, bias=False)

    def forward(self, x: torch.Tensor, children: torch.Tensor) -> torch.Tensor:
        """x (L, C), children (L', 4) → (L', 2C)."""
        gathered = x.index_select(0, children.flatten()).view(children.shape[0], 4 * x.shape[1])
        return self.reduction(self.norm(gathered))


class SwinStage(nn.Module):
    """Swin's ``BasicLayer``: ``blocks`` then (except the last stage) ``downsample``."""

    def __init__(self, cfg: CameraConfig, stage: int) -> None:
        super().__init__()
        dim = cfg.stage_dim(stage)
        rates = drop_path_rates(cfg.drop_path, cfg.depths)[stage]
        self.blocks = nn.ModuleList(
            SwinBlock(dim, cfg.num_heads[stage], cfg.window_size, cfg.mlp_ratio, cfg.qkv_bias, cfg.norm_eps,
                      shifted=j % 2 == 1, drop_path=rates[j])
            for j in range(cfg.depths[stage])
        )
        self.downsample = PatchMerging(dim, cfg.norm_eps) if stage < cfg.num_stages - 1 else None


class MaskedSwin(nn.Module):
    """Swin-T encoder over visible tokens: ``forward(imgs, mask) → CameraEncoding``."""

    def __init__(self, cfg: CameraConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.patch_embed = PatchEmbed(cfg.in_chans, cfg.embed_dim, cfg.patch_size, cfg.norm_eps)
        self.layers = nn.ModuleList(SwinStage(cfg, i) for i in range(cfg.num_stages))
        self.norm = nn.LayerNorm(cfg.out_dim, eps=cfg.norm_eps)
        # one LayerNorm per requested earlier stage, named as mmdet's out_indices norms; the last stage's map is
        # the final tokens, normalised by ``norm`` (see :meth:`out_norm`)
        for stage in cfg.out_stages:
            if stage < cfg.num_stages - 1:
                self.add_module(f"norm{stage}", nn.LayerNorm(cfg.stage_dim(stage), eps=cfg.norm_eps))
        self.reset_parameters()

    def out_norm(self, stage: int) -> nn.LayerNorm:
        """The LayerNorm of stage ``stage``'s dense output: ``norm{stage}``, or the final ``norm`` for the last stage.

        An mmdet Swin-T checkpoint (``out_indices=(1, 2, 3)``) maps as ``backbone.norm1 -> norm1``,
        ``backbone.norm2 -> norm2`` and ``backbone.norm3 -> norm`` (mmdet has no separate final norm)."""
        return self.norm if stage == self.cfg.num_stages - 1 else getattr(self, f"norm{stage}")

    def reset_parameters(self) -> None:
        """MAE-style init: Xavier-uniform Linears (and the patch conv viewed as a Linear), zero bias,
        LayerNorm (1, 0); relative-position tables stay trunc-normal(0.02)."""
        for m in self.modules():
            if isinstance(m, nn.Linear):
                nn.init.xavier_uniform_(m.weight)
                if m.bias is not None:
                    nn.init.zeros_(m.bias)
            elif isinstance(m, nn.LayerNorm):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)
        w = self.patch_embed.proj.weight
        nn.init.xavier_uniform_(w.view(w.shape[0], -1))
        nn.init.zeros_(self.patch_embed.proj.bias)

    def grid_hw(self, image_hw: tuple[int, int]) -> tuple[int, int]:
        """Final-stage grid of an image size (8×22 for 256×704); the size must divide by the stride."""
        s = self.cfg.stride
        if image_hw[0] % s or image_hw[1] % s:
            raise ValueError(f"MaskedSwin: image size {tuple(image_hw)} is not divisible by the stride {s}")
        return image_hw[0] // s, image_hw[1] // s

    def _layout(self, coords_nyx: torch.Tensor, num_images: int, grid_hw: tuple[int, int]) -> StageLayout:
        cfg = self.cfg
        plans, rel = [], []
        for shift in (0, cfg.window_size // 2):
            ws, sh = stage_window(grid_hw, cfg.window_size, shift)
            ids = window_ids(coords_nyx, (ws, ws), (sh, sh), grid_shape=grid_hw)
            plan = plan_windows(ids, cfg.attn_buckets or default_buckets(ws))
            plans.append(plan)
            rel.append(tuple(
                relative_position_index(coords_nyx[:, 1:], b.token_index, cfg.window_size).flatten()
                for b in plan.buckets
            ))
        return StageLayout(coords_nyx, grid_hw, (plans[0], plans[1]), (rel[0], rel[1]), num_images)

    def forward(self, imgs: torch.Tensor, mask: torch.Tensor | None = None) -> CameraEncoding:
        """Encode the visible parts of the images.

        Args:
            imgs (N, Cin, H, W) ImageNet-normalised; mask (N, h·w) bool on the final grid, True =
                removed (None = nothing removed).
        Returns:
            CameraEncoding with tokens (N, L_vis, out_dim).
        """
        cfg = self.cfg
        if imgs.dim() != 4 or imgs.shape[1] != cfg.in_chans:
            raise ValueError(f"MaskedSwin: images must be (N, {cfg.in_chans}, H, W), got {tuple(imgs.shape)}")
        n = imgs.shape[0]
        grid = self.grid_hw((imgs.shape[2], imgs.shape[3]))
        if mask is None:
            mask = torch.zeros(n, grid[0] * grid[1], dtype=torch.bool, device=imgs.device)
        if mask.shape != (n, grid[0] * grid[1]) or mask.dtype != torch.bool:
            raise ValueError(f"MaskedSwin: mask must be bool ({n}, {grid[0] * grid[1]}), got "
                             f"{mask.dtype} {tuple(mask.shape)}")
        if debug.enabled():  # value checks read the mask back to the host: only when asked for
            l_vis = (~mask).sum(1)
            if bool((l_vis != l_vis[0]).any()) or int(l_vis[0]) == 0:
                raise ValueError(
                    f"MaskedSwin: every image must keep the same non-zero number of cells, got {l_vis.tolist()}"
                )

        factor = 2 ** (cfg.num_stages - 1)
        stage_grid = (grid[0] * factor, grid[1] * factor)
        # the one unavoidable sync of the layout: nonzero has a data-dependent length (docs/performance.md)
        coords = torch.nonzero(~upsample_mask(mask, grid, factor))  # (L, 3) raster order, image-major
        kept = coords.shape[0] // factor**2  # visible final-grid cells, all images (a shape: no further sync)
        if kept == 0 or kept % n:  # unequal counts that still divide are caught under debug only
            raise ValueError(f"MaskedSwin: every image must keep the same non-zero number of cells, "
                             f"got {kept} visible cells over {n} images")
        x = self.patch_embed(imgs, coords)
        features = []
        for i, stage in enumerate(self.layers):
            layout = self._layout(coords, n, stage_grid)
            for block in stage.blocks:
                if cfg.checkpoint and self.training and torch.is_grad_enabled():
                    x = checkpoint(block, x, layout, use_reentrant=False)
                else:
                    x = block(x, layout)
            if i in cfg.out_stages:
                features.append(tokens_to_dense(self.out_norm(i)(x), coords, n, stage_grid))
            if stage.downsample is not None:
                coords, children = merge_children(coords, n, stage_grid)
                x = stage.downsample(x, children)
                stage_grid = (stage_grid[0] // 2, stage_grid[1] // 2)
        x = self.norm(x)  # the last stage's map, when requested, is this too (same values)
        return CameraEncoding(tokens=x.view(n, x.shape[0] // n, cfg.out_dim), mask=mask, grid_hw=grid,
                              features=tuple(features))
