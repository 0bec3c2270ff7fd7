"""Fused volume -> modality tokens (reference §6; paper §3.3.3), with bug §10.4 fixed.

- LiDAR: read the fused LiDAR volume at every decoder voxel (the cell containing its centre).
- Camera: project every volume cell centre into every camera with the sample's ``lidar2img``
  (augmentation included), keep positive depth inside the image, and average the features landing
  in each stride-``s`` cell of the feature grid (``s = H / h``). This replaces the official
  "scatter one pixel per LiDAR voxel onto a 256 x 704 canvas, last write wins, bicubic x 1/32"
  which keeps ~2 % of the scattered pixels. Then a 1x1 conv to the encoder width, added to the
  encoder's full grid, ReLU (official ``cam_pred = ReLU(proj + camera_x)``).

Axis names: ``B`` batch, ``Ncam`` cameras, ``N`` decoder voxels, ``h, w`` feature grid, ``C`` channels.
"""

from __future__ import annotations

import torch
from torch import nn

from unim2ae.geometry.projection import in_image, project_points
from unim2ae.geometry.voxel_grid import VoxelGrid
from unim2ae.ops.scatter import accumulation_dtype, gather_from_volume


def volume_to_voxels(
    volume: torch.Tensor, coords_bzyx: torch.Tensor, voxel_grid: VoxelGrid, volume_grid: VoxelGrid
) -> torch.Tensor:
    """``volume [B, C, X, Y, Z]`` at the decoder voxels ``coords_bzyx (N, 4)`` -> ``(N, C)``."""
    return gather_from_volume(volume, volume_grid.cells_of_voxels(coords_bzyx, voxel_grid))


def cell_of_pixel(uv: torch.Tensor, stride: int, grid_hw: tuple[int, int]) -> torch.Tensor:
    """Raster index ``row * w + col`` of the stride-``stride`` cell holding each pixel. ``(..., 2)`` -> ``(...)``."""
    h, w = grid_hw
    col = torch.div(uv[..., 0], stride, rounding_mode="floor").long().clamp(0, w - 1)
    row = torch.div(uv[..., 1], stride, rounding_mode="floor").long().clamp(0, h - 1)
    return row * w + col


def feature_stride(image_hw: tuple[int, int], grid_hw: tuple[int, int]) -> int:
    """Pixels per feature cell; the image must be an exact multiple of the grid."""
    (H, W), (h, w) = image_hw, grid_hw
    if H % h or W % w or H // h != W // w:
        raise ValueError(f"feature grid {grid_hw} is not a uniform stride of the image {image_hw}")
    return H // h


def volume_to_image(
    volume: torch.Tensor,
    volume_grid: VoxelGrid,
    lidar2img: torch.Tensor,
    image_hw: tuple[int, int],
    grid_hw: tuple[int, int],
) -> tuple[torch.Tensor, torch.Tensor]:
    """Average the volume cells that project into each feature cell of each camera.

    Args:
        volume: ``[B, C, X, Y, Z]``; lidar2img ``(B, Ncam, 4, 4)``; image_hw ``(H, W)``; grid_hw ``(h, w)``.
    Returns:
        features ``(B*Ncam, C, h, w)`` (zeros where no cell lands) and counts ``(B*Ncam, h, w)``.
    """
    B, C, X, Y, Z = volume.shape
    Ncam = lidar2img.shape[1]
    (H, W), (h, w) = image_hw, grid_hw
    stride = feature_stride(image_hw, grid_hw)
    centres = volume_grid.dense_centers(volume.device).reshape(1, 1, -1, 3)  # x-major, like the volume
    uv, _, front = project_points(centres, lidar2img)  # (B, Ncam, XYZ, 2)
    ok = in_image(uv, front, W, H)
    b, cam, cell = ok.nonzero(as_tuple=True)
    target = (b * Ncam + cam) * (h * w) + cell_of_pixel(uv[b, cam, cell], stride, grid_hw)
    feats = volume.flatten(2).transpose(1, 2)[b, cell]  # (hits, C)
    n = B * Ncam * h * w
    acc = accumulation_dtype(feats.dtype)  # sums in fp32 under autocast, cast once
    total = torch.zeros(n, C, dtype=acc, device=feats.device).index_add(0, target, feats.to(acc))
    count = torch.bincount(target, minlength=n)
    mean = (total / count.clamp(min=1).to(acc)[:, None]).to(feats.dtype)
    return mean.view(B * Ncam, h, w, C).permute(0, 3, 1, 2), count.view(B * Ncam, h, w)


class VolumeToImage(nn.Module):
    """``forward(volume, lidar2img, image_hw, encoder_grid (B*Ncam, C_enc, h, w)) -> (B*Ncam, C_enc, h, w)``."""

    def __init__(self, volume_dim: int, encoder_dim: int, volume_grid: VoxelGrid):
        super().__init__()
        self.volume_grid = volume_grid
        self.proj = nn.Conv2d(volume_dim, encoder_dim, 1)

    def forward(self, volume, lidar2img, image_hw, encoder_grid):
        feats, _ = volume_to_image(volume, self.volume_grid, lidar2img, image_hw, tuple(encoder_grid.shape[-2:]))
        return torch.relu(self.proj(feats) + encoder_grid)
