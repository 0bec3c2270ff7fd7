"""Gaussian heatmap targets of the TransFusion head (reference §4.5, §13.6).

Every GT box puts a Gaussian peak of 1 at its centre cell of its class's map; maps are x-major
``(K, X, Y)``: the peak of a box at cell ``(ix, iy)`` is ``heat[label, ix, iy]``.
"""

from __future__ import annotations

import math
from functools import lru_cache

import torch

from unim2ae.downstream.detection.box_coder import BoxCoder


def gaussian_radius(height, width, min_overlap: float):
    """Gaussian radius (cells) of a ``height × width`` box, exactly as the official code computes it.

    This is the CornerNet radius with the official code's slips kept on purpose, because they set the paper's
    targets: each of the three quadratic roots is divided by 2 instead of by ``2a`` (``a = 1, 4, 4·o``), so the
    second and third radii are 4× and ``4·o``× too large; the third (usually the minimum) is then ``(b3 + √(b3² −
    16·o·c3)) / 2``. The formula is symmetric in ``height`` and ``width``.

    Args:
        height, width: box sizes in cells (floats or tensors of one shape; the official passes ``(l', w')``).
        min_overlap: the IoU the radius is meant to keep (0.1 for TransFusion).
    Returns:
        The radius (float, or a tensor of the inputs' shape), before the caller's ``int`` and minimum.
    """
    sqrt = torch.sqrt if isinstance(height, torch.Tensor) or isinstance(width, torch.Tensor) else math.sqrt
    o = min_overlap
    b1 = height + width
    c1 = width * height * (1 - o) / (1 + o)
    r1 = (b1 + sqrt(b1**2 - 4 * c1)) / 2
    b2 = 2 * (height + width)
    c2 = (1 - o) * width * height
    r2 = (b2 + sqrt(b2**2 - 16 * c2)) / 2
    b3 = -2 * o * (height + width)
    c3 = (o - 1) * width * height
    r3 = (b3 + sqrt(b3**2 - 16 * o * c3)) / 2
    if sqrt is math.sqrt:
        return min(r1, r2, r3)
    return torch.minimum(torch.minimum(torch.as_tensor(r1), torch.as_tensor(r2)), torch.as_tensor(r3))


@lru_cache(maxsize=64)
def _kernel(radius: int) -> torch.Tensor:
    """``(2r+1, 2r+1)`` fp32 Gaussian, peak 1, ``sigma = (2r+1)/6``; computed in fp64 like the official numpy."""
    d = 2 * radius + 1
    sigma = d / 6
    i = torch.arange(-radius, radius + 1, dtype=torch.float64)
    g = torch.exp(-(i[:, None] ** 2 + i[None, :] ** 2) / (2 * sigma * sigma))
    g[g < torch.finfo(torch.float64).eps * g.max()] = 0
    return g.float()


def _draw_into(heat: torch.Tensor, ix: int, iy: int, radius: int) -> None:
    """Max-combine the Gaussian centred at cell ``(ix, iy)`` into ``heat (X, Y)`` in place, clipped at the borders."""
    X, Y = heat.shape
    x0, x1 = max(ix - radius, 0), min(ix + radius + 1, X)
    y0, y1 = max(iy - radius, 0), min(iy + radius + 1, Y)
    if x0 >= x1 or y0 >= y1:
        return  # entirely outside the map
    k = _kernel(radius).to(heat.device)
    patch = k[x0 - ix + radius : x1 - ix + radius, y0 - iy + radius : y1 - iy + radius]
    heat[x0:x1, y0:y1] = torch.maximum(heat[x0:x1, y0:y1], patch)


def draw_gaussian(heat: torch.Tensor, center_xy: tuple[int, int], radius: int) -> torch.Tensor:
    """A copy of ``heat (X, Y)`` (x-major) with a Gaussian of ``radius`` drawn at cell ``center_xy = (ix, iy)``.

    Diameter ``2r + 1``, ``sigma = d / 6``, peak 1 at ``[ix, iy]``, values below ``eps · max`` zeroed; the part
    outside the map is dropped (a centre off the map still draws its overlapping part); combined with ``max``.
    """
    if heat.dim() != 2:
        raise ValueError(f"draw_gaussian: expected heat (X, Y), got shape {tuple(heat.shape)}")
    if radius < 0:
        raise ValueError(f"draw_gaussian: radius must be >= 0, got {radius}")
    out = heat.clone()
    _draw_into(out, int(center_xy[0]), int(center_xy[1]), int(radius))
    return out


def heatmap_targets(
    boxes: torch.Tensor,
    labels: torch.Tensor,
    coder: BoxCoder,
    num_classes: int,
    min_radius: int = 2,
    overlap: float = 0.1,
) -> torch.Tensor:
    """Dense Gaussian heatmap targets of one sample (official §4.5).

    Sizes in cells ``w' = w / voxel_x / factor``, ``l' = l / voxel_y / factor``; boxes with a non-positive size are
    skipped; radius ``max(min_radius, int(gaussian_radius(l', w', overlap)))``; centre cell
    ``ix = int((x - x_min) / voxel_x / factor)`` (truncation toward zero, as official), likewise ``iy``.

    Args:
        boxes: ``(M, 9)`` GT boxes (project convention, z the centre). labels: ``(M,)`` int in ``[0, num_classes)``.
        coder: gives the grid, the stride and the map size ``(X, Y)``.
    Returns:
        ``(num_classes, X, Y)`` fp32, x-major: a box at cell ``(ix, iy)`` peaks at ``[label, ix, iy] = 1``.
    """
    if boxes.dim() != 2 or boxes.shape[1] != 9 or labels.shape != boxes.shape[:1]:
        raise ValueError(
            f"heatmap_targets: expected boxes (M, 9) and labels (M,), got {tuple(boxes.shape)}, {tuple(labels.shape)}"
        )
    X, Y = coder.feature_size
    heat = torch.zeros(num_classes, X, Y, dtype=torch.float32, device=boxes.device)
    if boxes.shape[0] == 0:
        return heat
    with torch.autocast(device_type=boxes.device.type, enabled=False):
        b = boxes.detach().float()
        (vx, vy, _), f = coder.grid.voxel_size, coder.out_size_factor
        x_min, y_min, _ = coder.grid.min_xyz
        w = b[:, 4] / vx / f
        l = b[:, 3] / vy / f
        radius = gaussian_radius(l, w, overlap).nan_to_num(0.0).to(torch.int64).clamp_min(min_radius)
        ix = ((b[:, 0] - x_min) / vx / f).to(torch.int64)
        iy = ((b[:, 1] - y_min) / vy / f).to(torch.int64)
        drawn = (w > 0) & (l > 0)
        rows = torch.stack([labels.to(torch.int64), ix, iy, radius, drawn.to(torch.int64)], dim=1).tolist()
    for label, cx, cy, r, ok in rows:  # one host copy above; M small pastes here
        if not 0 <= label < num_classes:
            raise ValueError(f"heatmap_targets: label {label} outside [0, {num_classes})")
        if ok:
            _draw_into(heat[label], cx, cy, r)
    return heat
