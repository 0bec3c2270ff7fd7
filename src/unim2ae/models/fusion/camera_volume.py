"""Camera tokens -> 3-D volume (reference §4.2): spatial cross-attention from learned volume queries.

Geometry, with the official bugs §10.3 fixed:
- reference points are the query cells' centres (or ``A`` z-anchors evenly spaced in each pillar),
  projected into every camera with the sample's own ``lidar2img`` (image augmentation and inverse
  LiDAR augmentation folded in), and normalised by the true image width and height (the stride-32
  feature map covers the image exactly, so ``u / W`` is also the feature-map coordinate);
- a camera is hit where some anchor has depth > 0 and lands inside the image, decided per sample;
- the attention output is averaged over the hit cameras; a query no camera sees gets zero.

Axis names: ``B`` batch, ``Ncam`` cameras, ``Q`` queries (``Xc*Yc*Zc``, x-major), ``A`` anchors,
``h, w`` feature-map grid, ``D`` query width, ``C_vol`` volume width.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from unim2ae.geometry.projection import in_image, project_points
from unim2ae.geometry.voxel_grid import VoxelGrid
from unim2ae.models.fusion.config import FusionConfig
from unim2ae.models.fusion.deformable import DeformableAttention
from unim2ae.models.fusion.to_tokens import feature_stride
from unim2ae.ops.scatter import accumulation_dtype
from unim2ae.ops.volume_conv import VolumeConv3d, VolumeConvTranspose3d


# ---- geometry ----------------------------------------------------------------------------------
def query_anchors(grid: VoxelGrid, num_anchors: int, device=None) -> torch.Tensor:
    """Metric reference points of every query cell: ``(Q, A, 3)`` (x, y, z), cells x-major.

    ``A = 1`` is the cell centre (official: the 8 m pillar's centre, z = -1 m); otherwise the anchors
    are the centres of ``A`` equal slices of the cell along z.
    """
    return grid.pillar_anchors(num_anchors, device)


@dataclass(frozen=True)
class CameraHits:
    """Reference points of every query in every camera.

    Attributes:
        uv_norm: ``(B, Ncam, Q, A, 2)`` image coordinates divided by ``(W, H)`` (meaningless where not hit).
        hit: ``(B, Ncam, Q)`` bool: some anchor has depth > 0 and lies inside the image.
    """

    uv_norm: torch.Tensor
    hit: torch.Tensor


def project_anchors(anchors: torch.Tensor, lidar2img: torch.Tensor, image_hw: tuple[int, int]) -> CameraHits:
    """``anchors (Q, A, 3)``, ``lidar2img (B, Ncam, 4, 4)``, ``image_hw (H, W)`` -> :class:`CameraHits`."""
    Q, A, _ = anchors.shape
    H, W = image_hw
    uv, _, front = project_points(anchors.reshape(1, 1, Q * A, 3), lidar2img)  # (B, Ncam, Q*A, 2)
    inside = in_image(uv, front, W, H).view(*lidar2img.shape[:2], Q, A)
    scale = torch.tensor([W, H], dtype=uv.dtype, device=uv.device)
    return CameraHits((uv / scale).view(*lidar2img.shape[:2], Q, A, 2), inside.any(-1))


def rebatch_hits(hit: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Per (sample, camera) row, the indices of its hit queries padded to the largest count.

    Args: hit ``(R, Q)`` bool. Returns ``index (R, M)`` int64 (padding points at query 0) and
    ``valid (R, M)`` bool, with ``M`` = the largest number of hits in a row (at least 1).
    """
    counts = hit.sum(1)
    M = max(int(counts.max()) if hit.numel() else 0, 1)
    order = torch.argsort((~hit).to(torch.int8), dim=1, stable=True)[:, :M]  # hit queries first, in order
    valid = torch.arange(M, device=hit.device)[None, :] < counts[:, None]
    return torch.where(valid, order, torch.zeros_like(order)), valid


# ---- modules -----------------------------------------------------------------------------------
class SpatialCrossAttention(nn.Module):
    """Deformable attention from volume queries into the cameras that see them, mean over hit cameras."""

    def __init__(self, dim: int, heads: int, points: int, dropout: float, impl: str):
        super().__init__()
        self.attn = DeformableAttention(dim, heads, levels=1, points=points, ndim=2, impl=impl)
        self.dropout = nn.Dropout(dropout)

    def forward(self, query: torch.Tensor, keys: torch.Tensor, hits: CameraHits, map_hw: tuple[int, int]):
        """query ``(B, Q, D)``; keys ``(B, Ncam, h*w, D)``; hits for the same ``B, Ncam, Q`` -> ``(B, Q, D)``."""
        B, Q, D = query.shape
        Ncam = keys.shape[1]
        R = B * Ncam
        index, valid = rebatch_hits(hits.hit.reshape(R, Q))
        M = index.shape[1]
        b_of_row = torch.arange(B, device=query.device).repeat_interleave(Ncam)
        q_rows = query[b_of_row[:, None], index]  # (R, M, D)
        A = hits.uv_norm.shape[3]
        ref = torch.gather(hits.uv_norm.reshape(R, Q, A * 2), 1, index[..., None].expand(R, M, A * 2))
        shapes = (tuple(map_hw),)  # static: a tuple, never a device tensor
        out = self.attn(q_rows, keys.reshape(R, -1, D), ref.view(R, M, A, 2), shapes)  # (R, M, D)
        out = out * valid[..., None]
        # accumulate in fp32 (under autocast ``out`` is bf16/fp16 while the queries are fp32), cast once
        acc = accumulation_dtype(out.dtype)
        rows = (b_of_row[:, None] * Q + index).reshape(-1)
        total = torch.zeros(B * Q, D, dtype=acc, device=out.device).index_add(0, rows, out.reshape(-1, D).to(acc))
        count = hits.hit.sum(1).reshape(B * Q, 1).clamp(min=1).to(acc)
        return query + self.dropout((total / count).to(out.dtype).view(B, Q, D))


class VolumeLayer(nn.Module):
    """``cross_attn -> norm -> ffn -> norm -> 2 x (Conv3d + GN + ReLU)`` with residuals (official order)."""

    def __init__(self, cfg: FusionConfig):
        super().__init__()
        D = cfg.camera_dim
        self.cross_attn = SpatialCrossAttention(D, cfg.camera_heads, cfg.camera_points, cfg.camera_dropout,
                                                cfg.deform_impl)
        self.norm1 = nn.LayerNorm(D)
        self.ffn = nn.Sequential(
            nn.Linear(D, cfg.camera_ffn_dim), nn.ReLU(inplace=True), nn.Dropout(cfg.camera_dropout),
            nn.Linear(cfg.camera_ffn_dim, D), nn.Dropout(cfg.camera_dropout),
        )
        self.norm2 = nn.LayerNorm(D)
        self.conv = nn.Sequential(*[
            m for _ in range(2)
            for m in (VolumeConv3d(D, D, 3, padding=1, bias=False), nn.GroupNorm(cfg.norm_groups, D), nn.ReLU(True))
        ])

    def forward(self, x, keys, hits, map_hw, grid_xyz):
        """x ``(B, Q, D)`` queries (x-major cells of ``grid_xyz``) -> ``(B, Q, D)``."""
        x = self.norm1(self.cross_attn(x, keys, hits, map_hw))
        x = self.norm2(x + self.ffn(x))
        B, Q, D = x.shape
        vol = x.transpose(1, 2).reshape(B, D, *grid_xyz)
        vol = vol + self.conv(vol)
        return vol.flatten(2).transpose(1, 2)


class CameraToVolume(nn.Module):
    """``forward(grid (B*Ncam, C_cam, h, w), lidar2img (B, Ncam, 4, 4), image_hw) -> [B, C_vol, X, Y, Z]``.

    ``grid`` is the camera encoder's full stride-32 grid (visible tokens + mask tokens); the output
    has the fusion volume's shape (the camera query grid upsampled by a learned transposed conv).
    """

    def __init__(self, cfg: FusionConfig, in_dim: int, volume_grid: VoxelGrid, camera_grid: VoxelGrid):
        super().__init__()
        D = cfg.camera_dim
        self.cfg, self.volume_grid, self.camera_grid = cfg, volume_grid, camera_grid
        up = tuple(v // c for v, c in zip(volume_grid.grid_size, camera_grid.grid_size))
        if tuple(c * u for c, u in zip(camera_grid.grid_size, up)) != volume_grid.grid_size:
            raise ValueError(f"CameraToVolume: camera grid {camera_grid.grid_size} does not divide the volume "
                             f"{volume_grid.grid_size}")
        self.transfer = nn.Sequential(nn.Conv2d(in_dim, D, 1), nn.ReLU(inplace=True))
        self.cams_embeds = nn.Parameter(torch.randn(cfg.num_cameras, D))
        self.level_embeds = nn.Parameter(torch.randn(1, D))
        self.queries = nn.Embedding(camera_grid.num_cells, D)  # N(0, 1) as official
        self.layers = nn.ModuleList(VolumeLayer(cfg) for _ in range(cfg.camera_layers))
        self.deblock = nn.Sequential(
            VolumeConvTranspose3d(D, D, kernel_size=up, stride=up, bias=False), nn.GroupNorm(cfg.norm_groups, D),
            nn.ReLU(inplace=True),
            VolumeConv3d(D, cfg.volume_dim, 3, padding=1, bias=False), nn.GroupNorm(cfg.norm_groups, cfg.volume_dim),
            nn.ReLU(inplace=True),
        )
        self.register_buffer("anchors", query_anchors(camera_grid, cfg.camera_z_anchors), persistent=False)
        self._init_weights()

    def _init_weights(self) -> None:
        # official: Xavier-uniform on every encoder weight with dim > 1, then the MSDA init
        for layer in self.layers:
            for p in layer.parameters():
                if p.dim() > 1:
                    nn.init.xavier_uniform_(p)
            layer.cross_attn.attn.reset_parameters()

    def hits(self, lidar2img: torch.Tensor, image_hw: tuple[int, int]) -> CameraHits:
        return project_anchors(self.anchors, lidar2img, image_hw)

    def forward(self, grid: torch.Tensor, lidar2img: torch.Tensor, image_hw: tuple[int, int]) -> torch.Tensor:
        B, Ncam = lidar2img.shape[:2]
        if Ncam != self.cfg.num_cameras or grid.shape[0] != B * Ncam:
            raise ValueError(f"CameraToVolume: {grid.shape[0]} feature maps and lidar2img {tuple(lidar2img.shape)} "
                             f"for a model built for {self.cfg.num_cameras} cameras")
        h, w = grid.shape[-2:]
        # the reference points are normalised by the image's (W, H); they address the feature map only
        # when it covers the image exactly (stride = H / h = W / w)
        feature_stride(image_hw, (h, w))
        keys = self.transfer(grid).flatten(2).transpose(1, 2).reshape(B, Ncam, h * w, -1)
        keys = keys + self.cams_embeds[None, :, None, :] + self.level_embeds[None, :, None, :]
        hits = self.hits(lidar2img, image_hw)
        x = self.queries.weight[None].expand(B, -1, -1)
        for layer in self.layers:
            x = layer(x, keys, hits, (h, w), self.camera_grid.grid_size)
        vol = x.transpose(1, 2).reshape(B, -1, *self.camera_grid.grid_size)
        return self.deblock(vol)
