"""The sparse LiDAR depth image of DepthLSS (official-downstream §5.4 a).

Each (augmented) point is projected with the sample's folded ``lidar2img`` (``unim2ae.geometry.project_points``,
fp32): pixel ``(row, col) = (trunc(v), trunc(u))`` of the augmented image gets the point's camera depth.
Nothing is mutated (the official code shifts the caller's points in place, §13.4). Points need a depth above
``MIN_DEPTH`` and a pixel inside the image. Where several points hit one pixel the nearest wins (the official
assignment keeps an unspecified one of them: the last on CPU, any on CUDA); empty pixels are 0.

Axis names: ``P`` points, ``B`` batch, ``N`` cameras, ``H, W`` network image size.
"""

from __future__ import annotations

import torch

from unim2ae.geometry.precision import fp32
from unim2ae.geometry.projection import in_image, project_points


@fp32
def sparse_depth_image(
    xyz: torch.Tensor, batch_idx: torch.Tensor, lidar2img: torch.Tensor, image_hw: tuple[int, int]
) -> torch.Tensor:
    """Project every point into every camera of its sample.

    Args:
        xyz: ``(P, 3)`` points in the augmented LiDAR frame (``Batch.points[:, :3]``); batch_idx: ``(P,)`` int64.
        lidar2img: ``(B, N, 4, 4)`` folded projections; image_hw: ``(H, W)``.

    Returns:
        ``(B, N, 1, H, W)`` fp32 depth in metres, 0 where no point projects.
    """
    if xyz.dim() != 2 or xyz.shape[1] != 3 or batch_idx.shape != xyz.shape[:1]:
        raise ValueError(f"sparse_depth_image: xyz must be (P, 3) and batch_idx (P,), got {tuple(xyz.shape)}, "
                         f"{tuple(batch_idx.shape)}")
    if lidar2img.dim() != 4 or lidar2img.shape[-2:] != (4, 4):
        raise ValueError(f"sparse_depth_image: lidar2img must be (B, N, 4, 4), got {tuple(lidar2img.shape)}")
    B, N = lidar2img.shape[:2]
    H, W = image_hw
    # every point into every camera of every sample (B * N * P projections, no per-sample split / host sync),
    # then keep each point's own sample
    uv, depth, front = project_points(xyz[None, None], lidar2img)  # (B, N, P, 2), (B, N, P), (B, N, P)
    sample = torch.arange(B, device=xyz.device).view(B, 1, 1)
    ok = in_image(uv, front, W, H) & (batch_idx.to(xyz.device).long().view(1, 1, -1) == sample)
    col = uv[..., 0].clamp(0, W - 1).long()  # trunc == floor for u >= 0
    row = uv[..., 1].clamp(0, H - 1).long()
    cam = torch.arange(N, device=xyz.device).view(1, N, 1)
    flat = ((sample * N + cam) * H + row) * W + col  # (B, N, P) pixel of the (B, N, H, W) image
    spare = B * N * H * W
    flat = torch.where(ok, flat, torch.full_like(flat, spare))
    out = depth.new_zeros(spare + 1)
    out = out.scatter_reduce(0, flat.reshape(-1), depth.reshape(-1), reduce="amin", include_self=False)
    return out[:-1].view(B, N, 1, H, W)
