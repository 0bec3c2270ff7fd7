"""The TransFusion box coder (reference §4.4) in the project's box convention.

A box ``(x, y, z, l, w, h, yaw, vx, vy)`` (``z`` the centre) is coded as the 10 regression channels of the
head, in the order of :meth:`TransFusionOutput.box_code`:

    ``[cx, cy, z, log l, log w, log h, sin yaw, cos yaw, vx, vy]``

with ``cx = (x - x_min) / cell_x`` in feature-cell units of the head's BEV map (cell = voxel × out_size_factor)
and ``z`` in metres. The official coder is the same map on its mmdet3d layout (``log w, log l``, ``sin θ, cos θ``
with ``θ = -yaw - π/2``; it decodes ``z`` to the box bottom); see docs/fidelity.md.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from unim2ae.geometry.voxel_grid import VoxelGrid

CODE_SIZE = 10


@dataclass(frozen=True)
class BoxCoder:
    """Box <-> regression code on the head's BEV map.

    Args:
        grid: the LiDAR voxel grid (its x/y range and voxel size define the map).
        out_size_factor: BEV stride of the head relative to the voxel grid (4 in the paper: 720 -> 180).
        post_center_range: ``(x_min, y_min, z_min, x_max, y_max, z_max)`` in metres; decoded boxes whose centre
            is outside are dropped at inference (inclusive bounds).
    """

    grid: VoxelGrid
    out_size_factor: int
    post_center_range: tuple[float, ...]

    def __post_init__(self) -> None:
        pcr = tuple(float(v) for v in self.post_center_range)
        if len(pcr) != 6 or any(pcr[i] > pcr[i + 3] for i in range(3)):
            raise ValueError(f"BoxCoder: post_center_range must be (x_min, y_min, z_min, x_max, y_max, z_max), "
                             f"got {pcr}")
        object.__setattr__(self, "post_center_range", pcr)
        f = self.out_size_factor
        if not isinstance(f, int) or f < 1:
            raise ValueError(f"BoxCoder: out_size_factor must be a positive int, got {f!r}")
        X, Y, _ = self.grid.grid_size
        if X % f or Y % f:
            raise ValueError(f"BoxCoder: grid {X}x{Y} is not divisible by out_size_factor {f}")

    @property
    def cell_size(self) -> tuple[float, float]:
        """``(cell_x, cell_y)`` in metres: voxel x/y size × out_size_factor."""
        vx, vy, _ = self.grid.voxel_size
        return vx * self.out_size_factor, vy * self.out_size_factor

    @property
    def feature_size(self) -> tuple[int, int]:
        """``(X, Y)`` cells of the head's x-major BEV map."""
        X, Y, _ = self.grid.grid_size
        return X // self.out_size_factor, Y // self.out_size_factor

    def _xy_affine(self, like: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        lo = torch.tensor(self.grid.min_xyz[:2], dtype=torch.float32, device=like.device)
        cell = torch.tensor(self.cell_size, dtype=torch.float32, device=like.device)
        return lo, cell

    def encode(self, boxes: torch.Tensor) -> torch.Tensor:
        """``boxes (M, 9)`` -> ``(M, 10)`` fp32 code ``[cx, cy, z, log l, log w, log h, sin yaw, cos yaw, vx, vy]``."""
        if boxes.dim() != 2 or boxes.shape[1] != 9:
            raise ValueError(f"BoxCoder.encode: expected boxes (M, 9), got shape {tuple(boxes.shape)}")
        with torch.autocast(device_type=boxes.device.type, enabled=False):
            b = boxes.float()
            lo, cell = self._xy_affine(b)
            yaw = b[:, 6:7]
            return torch.cat([(b[:, :2] - lo) / cell, b[:, 2:3], b[:, 3:6].log(), yaw.sin(), yaw.cos(), b[:, 7:9]], 1)

    def decode(self, code: torch.Tensor) -> torch.Tensor:
        """``code (..., 10)`` -> ``boxes (..., 9)`` fp32, ``yaw = atan2(sin, cos)``; the input is not modified."""
        if code.shape[-1] != CODE_SIZE:
            raise ValueError(f"BoxCoder.decode: expected code (..., {CODE_SIZE}), got shape {tuple(code.shape)}")
        with torch.autocast(device_type=code.device.type, enabled=False):
            c = code.float()
            lo, cell = self._xy_affine(c)
            yaw = torch.atan2(c[..., 6:7], c[..., 7:8])
            return torch.cat([c[..., :2] * cell + lo, c[..., 2:3], c[..., 3:6].exp(), yaw, c[..., 8:10]], dim=-1)

    def in_post_center_range(self, boxes: torch.Tensor) -> torch.Tensor:
        """``boxes (..., 9)`` -> ``(...)`` bool: centre (x, y, z) inside ``post_center_range``, bounds included."""
        with torch.autocast(device_type=boxes.device.type, enabled=False):
            r = torch.tensor(self.post_center_range, dtype=torch.float32, device=boxes.device)
            xyz = boxes[..., :3].float()
            return ((xyz >= r[:3]) & (xyz <= r[3:])).all(dim=-1)
