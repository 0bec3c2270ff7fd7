"""Frustum geometry of the lift-splat camera path (official-downstream §5.4 c).

A frustum point ``(u, v, d)`` is a pixel ``(u, v)`` of the *augmented* network image at camera depth ``d``.
The sample's folded ``lidar2img`` maps an augmented LiDAR point ``p`` to ``(u*d, v*d, d, 1)`` (image resize,
crop, flip, rotation and the inverse global LiDAR augmentation all folded in; docs/data.md), so the frustum
point's position in the augmented LiDAR frame is ``inv(lidar2img) @ (u*d, v*d, d, 1)``. That one inverse
replaces the official chain (``inv(img_aug)``, ``inv(K)``, camera -> LiDAR, ``lidar_aug``) and touches no
input in place (the official code shifts the caller's points, §13.4).

Pixel grid as official: ``u = linspace(0, W - 1, fW)``, ``v = linspace(0, H - 1, fH)`` (not cell centres),
depths ``d = arange(d_min, d_max, d_step)`` (``1.0, 1.5, ..., 59.5``: D = 118 for ``(1, 60, 0.5)``).

Axis names: ``B`` batch, ``N`` cameras, ``D`` depth bins, ``fH, fW`` feature rows / columns.
Everything here runs in fp32 under autocast (:func:`unim2ae.geometry.precision.full_precision`).
"""

from __future__ import annotations

import math

import torch

from unim2ae.geometry.precision import fp32


def depth_bins(dbound: tuple[float, float, float]) -> torch.Tensor:
    """Bin depths ``arange(d_min, d_max, d_step)`` as ``(D,)`` fp32 (``torch.arange`` length rule)."""
    lo, hi, step = map(float, dbound)
    if step <= 0 or hi <= lo:
        raise ValueError(f"depth_bins: dbound (min, max, step) must have max > min and step > 0, got {dbound}")
    n = math.ceil((hi - lo) / step - 1e-9)
    return lo + step * torch.arange(n, dtype=torch.float64).float()


def num_depth_bins(dbound: tuple[float, float, float]) -> int:
    """``D`` of :func:`depth_bins`."""
    return int(depth_bins(dbound).numel())


@fp32
def frustum(
    image_hw: tuple[int, int], feature_hw: tuple[int, int], dbound: tuple[float, float, float],
    device: torch.device | str | None = None,
) -> torch.Tensor:
    """The frustum of one camera: ``(D, fH, fW, 3)`` fp32 ``(u, v, d)`` in augmented-image pixels and metres.

    Args:
        image_hw: ``(H, W)`` network image size; feature_hw: ``(fH, fW)`` the feature map it is sampled at.
        dbound: ``(d_min, d_max, d_step)`` metres.
    """
    (H, W), (fh, fw) = image_hw, feature_hw
    if min(H, W, fh, fw) < 1:
        raise ValueError(f"frustum: image_hw {image_hw} and feature_hw {feature_hw} must be positive")
    d = depth_bins(dbound).to(device)
    v = torch.linspace(0, H - 1, fh, dtype=torch.float32, device=device)
    u = torch.linspace(0, W - 1, fw, dtype=torch.float32, device=device)
    dd, vv, uu = torch.meshgrid(d, v, u, indexing="ij")
    return torch.stack([uu, vv, dd], dim=-1)


@fp32
def frustum_to_lidar(frustum_uvd: torch.Tensor, lidar2img: torch.Tensor) -> torch.Tensor:
    """Frustum points in the augmented LiDAR frame of each sample and camera.

    Args:
        frustum_uvd: ``(D, fH, fW, 3)`` ``(u, v, d)`` from :func:`frustum`.
        lidar2img: ``(B, N, 4, 4)`` folded projection (augmented LiDAR -> augmented image, homogeneous
            ``(u*d, v*d, d, 1)``); inverted in float64.

    Returns:
        ``(B, N, D, fH, fW, 3)`` fp32 ``(x, y, z)`` metres.
    """
    if frustum_uvd.dim() != 4 or frustum_uvd.shape[-1] != 3:
        raise ValueError(f"frustum_to_lidar: frustum must be (D, fH, fW, 3), got {tuple(frustum_uvd.shape)}")
    if lidar2img.dim() != 4 or lidar2img.shape[-2:] != (4, 4):
        raise ValueError(f"frustum_to_lidar: lidar2img must be (B, N, 4, 4), got {tuple(lidar2img.shape)}")
    img2lidar = torch.linalg.inv(lidar2img.double()).float()  # (B, N, 4, 4)
    f = frustum_uvd.to(device=lidar2img.device, dtype=torch.float32)
    d = f[..., 2:3]
    cam = torch.cat([f[..., :2] * d, d], dim=-1)  # (D, fH, fW, 3) = (u*d, v*d, d)
    xyz = torch.einsum("bnij,dhwj->bndhwi", img2lidar[..., :3, :3], cam)  # one (B*N*3, 3) @ (3, D*fH*fW) product
    return xyz + img2lidar[:, :, None, None, None, :3, 3]
