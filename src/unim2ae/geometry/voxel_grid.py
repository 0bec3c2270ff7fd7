"""The single source of voxel geometry: range, voxel size, grid shape, point <-> voxel maps.

Axis names: ``P`` points, ``V`` voxels, ``B`` batch, ``X, Y, Z`` grid axes.
Coordinates are stored as ``(b, z, y, x)`` (``coords_bzyx``) as in the official code; dense
volumes are ``[B, C, X, Y, Z]``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from unim2ae.ops.scatter import cell_reference_points


@dataclass(frozen=True)
class VoxelGrid:
    """An axis-aligned voxel grid in the (key) LiDAR frame.

    Args:
        point_cloud_range: ``(x_min, y_min, z_min, x_max, y_max, z_max)`` in metres.
        voxel_size: ``(vx, vy, vz)`` in metres; each extent must be a whole number of voxels.
    """

    point_cloud_range: tuple[float, float, float, float, float, float]
    voxel_size: tuple[float, float, float]

    def __post_init__(self) -> None:
        r, v = tuple(map(float, self.point_cloud_range)), tuple(map(float, self.voxel_size))
        if len(r) != 6 or len(v) != 3:
            raise ValueError(f"VoxelGrid needs a 6-value range and a 3-value voxel size, got {r}, {v}")
        object.__setattr__(self, "point_cloud_range", r)
        object.__setattr__(self, "voxel_size", v)
        for axis in range(3):
            extent = r[axis + 3] - r[axis]
            if v[axis] <= 0 or extent <= 0:
                raise ValueError(f"VoxelGrid axis {'xyz'[axis]}: extent {extent} and voxel {v[axis]} must be > 0")
            n = extent / v[axis]
            if abs(n - round(n)) > 1e-6:
                raise ValueError(
                    f"VoxelGrid axis {'xyz'[axis]}: extent {extent} m is not a whole number of {v[axis]} m voxels"
                )

    # ---- derived numbers -------------------------------------------------------------------
    @property
    def grid_size(self) -> tuple[int, int, int]:
        """``(X, Y, Z)`` number of voxels per axis."""
        r, v = self.point_cloud_range, self.voxel_size
        return tuple(int(round((r[i + 3] - r[i]) / v[i])) for i in range(3))  # type: ignore[return-value]

    @property
    def num_cells(self) -> int:
        return math.prod(self.grid_size)

    @property
    def min_xyz(self) -> tuple[float, float, float]:
        return self.point_cloud_range[:3]  # type: ignore[return-value]

    @property
    def max_xyz(self) -> tuple[float, float, float]:
        return self.point_cloud_range[3:]  # type: ignore[return-value]

    def scaled(self, factor_xyz: tuple[float, float, float]) -> VoxelGrid:
        """The same range with voxels ``factor`` times larger per axis (e.g. the 1 m camera volume)."""
        return VoxelGrid(self.point_cloud_range, tuple(v * f for v, f in zip(self.voxel_size, factor_xyz)))

    # ---- point -> voxel ----------------------------------------------------------------------
    def _tensors(self, like: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        lo = torch.tensor(self.min_xyz, dtype=torch.float32, device=like.device)
        vs = torch.tensor(self.voxel_size, dtype=torch.float32, device=like.device)
        return lo, vs

    def in_range(self, xyz: torch.Tensor) -> torch.Tensor:
        """Mask of points inside the half-open range ``[min, max)``. ``xyz (P, 3)`` -> ``(P,)`` bool."""
        lo = torch.tensor(self.min_xyz, dtype=xyz.dtype, device=xyz.device)
        hi = torch.tensor(self.max_xyz, dtype=xyz.dtype, device=xyz.device)
        return ((xyz >= lo) & (xyz < hi)).all(dim=-1)

    def coords_xyz(self, xyz: torch.Tensor) -> torch.Tensor:
        """Integer voxel index per point (fp32 math). ``xyz (P, 3)`` -> ``(P, 3)`` int64 in (x, y, z).

        Points outside the range get indices outside ``[0, grid)``; use :meth:`in_range` first. An in-range
        point just below the max face can round up to index ``n`` in fp32 (``(49.999996 + 50) / 0.5 == 200``);
        it belongs to the last cell, so in-range points are clamped to ``n - 1``.
        """
        lo, vs = self._tensors(xyz)
        c = torch.floor((xyz.float() - lo) / vs).long()
        top = torch.tensor(self.grid_size, device=xyz.device) - 1
        return torch.where(self.in_range(xyz).unsqueeze(-1), torch.minimum(c, top), c)

    def coords_bzyx(self, xyz: torch.Tensor, batch_idx: torch.Tensor) -> torch.Tensor:
        """``xyz (P, 3)``, ``batch_idx (P,)`` -> ``(P, 4)`` int64 ``(b, z, y, x)``; range-check first."""
        c = self.coords_xyz(xyz)
        return torch.stack([batch_idx.long(), c[:, 2], c[:, 1], c[:, 0]], dim=1)

    def linear_index(self, coords_bzyx: torch.Tensor) -> torch.Tensor:
        """Flat cell id ``b*Z*Y*X + z*Y*X + y*X + x`` (the official order). ``(V, 4)`` -> ``(V,)``."""
        X, Y, Z = self.grid_size
        b, z, y, x = coords_bzyx.long().unbind(-1)
        return ((b * Z + z) * Y + y) * X + x

    def unlinear_index(self, index: torch.Tensor) -> torch.Tensor:
        """Inverse of :meth:`linear_index`. ``(V,)`` -> ``(V, 4)`` ``(b, z, y, x)``."""
        X, Y, Z = self.grid_size
        index = index.long()
        x = index % X
        y = (index // X) % Y
        z = (index // (X * Y)) % Z
        b = index // (X * Y * Z)
        return torch.stack([b, z, y, x], dim=-1)

    # ---- voxel -> metric -----------------------------------------------------------------------
    def voxel_centers(self, coords_bzyx: torch.Tensor) -> torch.Tensor:
        """Metric centre of each voxel. ``(V, 4)`` (b, z, y, x) -> ``(V, 3)`` fp32 (x, y, z)."""
        lo, vs = self._tensors(coords_bzyx)
        xyz_idx = coords_bzyx[:, [3, 2, 1]].float()
        return (xyz_idx + 0.5) * vs + lo

    def cells_of_voxels(self, coords_bzyx: torch.Tensor, voxel_grid: VoxelGrid) -> torch.Tensor:
        """The cell of this grid holding the centre of each voxel of ``voxel_grid`` (same range, e.g. the fusion
        volume vs the LiDAR voxels). ``(V, 4)`` (b, z, y, x) -> ``(V, 4)`` int64; identity when the grids agree."""
        if voxel_grid == self:
            return coords_bzyx.long()
        return self.coords_bzyx(voxel_grid.voxel_centers(coords_bzyx), coords_bzyx[:, 0])

    def voxel_offsets(self, xyz: torch.Tensor, coords_bzyx: torch.Tensor) -> torch.Tensor:
        """Points relative to their voxel's centre in half-voxel units (``[-1, 1]`` inside the voxel).
        ``xyz (..., 3)`` metric, ``coords_bzyx (..., 4)`` -> ``(..., 3)`` fp32."""
        half = torch.tensor(self.voxel_size, dtype=torch.float32, device=xyz.device) / 2
        return (xyz.float() - self.voxel_centers(coords_bzyx.reshape(-1, 4)).view(*coords_bzyx.shape[:-1], 3)) / half

    def offsets_to_xyz(self, offsets: torch.Tensor, coords_bzyx: torch.Tensor) -> torch.Tensor:
        """Inverse of :meth:`voxel_offsets`. ``offsets (V, K, 3)`` (or ``(V, 3)``), ``coords_bzyx (V, 4)`` ->
        metric points of the same shape, fp32."""
        half = torch.tensor(self.voxel_size, dtype=torch.float32, device=offsets.device) / 2
        centres = self.voxel_centers(coords_bzyx)
        if offsets.dim() == 3:
            centres = centres[:, None, :]
        return centres + offsets.float() * half

    def dense_centers(self, device: torch.device | str | None = None) -> torch.Tensor:
        """Metric centres of every cell, ``[X, Y, Z, 3]`` fp32 (x, y, z), indexed like a dense volume."""
        X, Y, Z = self.grid_size
        axes = [torch.arange(n, device=device, dtype=torch.float32) for n in (X, Y, Z)]
        gx, gy, gz = torch.meshgrid(*axes, indexing="ij")
        idx = torch.stack([gx, gy, gz], dim=-1)
        lo = torch.tensor(self.min_xyz, dtype=torch.float32, device=device)
        vs = torch.tensor(self.voxel_size, dtype=torch.float32, device=device)
        return (idx + 0.5) * vs + lo

    def pillar_anchors(self, num_anchors: int, device: torch.device | str | None = None) -> torch.Tensor:
        """Metric reference points of every cell, ``(X*Y*Z, A, 3)`` fp32 (x, y, z), cells x-major: ``A = 1`` is the
        cell centre, otherwise the centres of ``A`` equal slices of the cell along z (BEVFormer's z-anchors)."""
        centres = self.dense_centers(device).reshape(-1, 3)
        dz = (torch.arange(num_anchors, dtype=torch.float32, device=device) + 0.5) / num_anchors - 0.5
        anchors = centres[:, None, :].repeat(1, num_anchors, 1)
        anchors[..., 2] += dz * self.voxel_size[2]
        return anchors

    def reference_points(self, device: torch.device | str | None = None) -> torch.Tensor:
        """Normalised cell centres ``(i + 0.5) / N`` in ``[0, 1]``, ``[X, Y, Z, 3]`` (x, y, z)."""
        return cell_reference_points(self.grid_size, device)

    def normalize(self, xyz: torch.Tensor) -> torch.Tensor:
        """Metric ``(..., 3)`` -> range-normalised ``[0, 1]`` per axis."""
        lo = torch.tensor(self.min_xyz, dtype=torch.float32, device=xyz.device)
        hi = torch.tensor(self.max_xyz, dtype=torch.float32, device=xyz.device)
        return (xyz.float() - lo) / (hi - lo)

    def denormalize(self, uvw: torch.Tensor) -> torch.Tensor:
        """Range-normalised ``(..., 3)`` in ``[0, 1]`` -> metric (x, y, z)."""
        lo = torch.tensor(self.min_xyz, dtype=torch.float32, device=uvw.device)
        hi = torch.tensor(self.max_xyz, dtype=torch.float32, device=uvw.device)
        return uvw.float() * (hi - lo) + lo
