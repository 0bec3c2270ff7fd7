"""LiDAR -> image projection with a positive-depth mask.

``lidar2img (..., 4, 4)`` maps homogeneous LiDAR points to ``(u*d, v*d, d, 1)``; with all
augmentation folded in (see :mod:`unim2ae.geometry.augmentation`) the pixels land on the
augmented image. Pixel ``(i, j)`` covers ``u in [i, i+1)``, ``v in [j, j+1)``.
"""

from __future__ import annotations

import torch

from unim2ae.geometry.precision import fp32

MIN_DEPTH = 1e-5


@fp32
def project_points(xyz: torch.Tensor, lidar2img: torch.Tensor, min_depth: float = MIN_DEPTH):
    """Project points into one or more cameras.

    Args:
        xyz: ``(..., P, 3)`` points in the LiDAR frame.
        lidar2img: ``(..., 4, 4)``; leading dims broadcast against ``xyz``'s.
    Runs in fp32 even under autocast.

    Returns:
        uv ``(..., P, 2)`` pixels (fp32; meaningless where depth <= min_depth),
        depth ``(..., P)``, front ``(..., P)`` bool = depth > min_depth.
    """
    m = lidar2img.to(device=xyz.device, dtype=torch.float32)
    cam = xyz.float() @ m[..., :3, :3].transpose(-1, -2) + m[..., None, :3, 3]
    depth = cam[..., 2]
    front = depth > min_depth
    uv = cam[..., :2] / depth.clamp(min=min_depth).unsqueeze(-1)
    return uv, depth, front


def in_image(uv: torch.Tensor, front: torch.Tensor, width: int, height: int) -> torch.Tensor:
    """Mask of projections with positive depth inside ``[0, W) x [0, H)``. ``(..., P)`` bool."""
    u, v = uv[..., 0], uv[..., 1]
    return front & (u >= 0) & (u < width) & (v >= 0) & (v < height)


@fp32
def ground_plane_points(xy: torch.Tensor, ego_from_lidar: torch.Tensor) -> torch.Tensor:
    """The points of the ground plane (``z = 0`` of the ego frame) below / above ``xy`` in the LiDAR frame.

    Args:
        xy: ``(..., 2)`` x, y in the (augmented) LiDAR frame.
        ego_from_lidar: ``(4, 4)`` maps (augmented) LiDAR points to the ego frame (``lidar2ego @ inv(lidar_aug)``).
    Runs in fp32 even under autocast (float64 inputs stay float64).

    Returns:
        ``(..., 3)``: ``xy`` with the z that puts each point on the ground.
    """
    m = ego_from_lidar.to(device=xy.device, dtype=torch.float64 if xy.dtype == torch.float64 else torch.float32)
    if abs(float(m[2, 2])) < 1e-6:
        raise ValueError("ground_plane_points: the LiDAR z axis lies in the ground plane (ego_from_lidar[2, 2] = 0)")
    xy = xy.to(m.dtype)
    z = -(m[2, 3] + m[2, 0] * xy[..., 0] + m[2, 1] * xy[..., 1]) / m[2, 2]
    return torch.cat([xy, z.unsqueeze(-1)], dim=-1)
