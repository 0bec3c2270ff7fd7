"""Configuration of the unified 3-D volume: token -> volume (both modalities), MMIM, volume -> token.

No grid numbers live here: the fusion volume is the LiDAR :class:`VoxelGrid` (optionally with another
number of z layers, the paper's "z-axis layers" ablation) and the camera query grid is that volume
scaled by ``camera_grid_scale`` (official: 1 m x 1 m x 8 m pillars = the 0.5 x 0.5 x 4 m grid x 2).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from unim2ae.data.nuscenes import CAMERAS
from unim2ae.geometry.voxel_grid import VoxelGrid


@dataclass(frozen=True)
class FusionConfig:
    """Defaults = the official configuration (reference §4-§6, §13).

    Attributes:
        volume_dim: channels of both modality volumes and the MMIM width (official 192; paper text 128).
        volume_z: z layers of the volume; ``None`` = the LiDAR grid's (2). ``1`` = a BEV interaction space.
        norm_groups: GroupNorm groups of every volume conv.
        camera_grid_scale: camera query grid = volume grid with voxels this many times larger.
        camera_dim / camera_layers / camera_heads / camera_points / camera_ffn_dim / camera_dropout:
            the VolumeTransform (spatial cross-attention encoder).
        camera_z_anchors: reference points per query along its pillar (official 1 = the cell centre).
        num_cameras: cameras per sample (size of the learned camera embedding; checked against the input).
        mmim: run the interaction module (``False`` = the volumes go straight to the token projections).
        mmim_mode: ``"levels"`` (official: the two volumes are the two levels of one 3-D deformable
            self-attention) or ``"channel_concat"`` (paper text: one volume of ``2 * volume_dim``).
        mmim_layers / mmim_heads / mmim_points / mmim_ffn_dim / mmim_dropout: MMIM transformer.
        pos_temperature: sine position embedding temperature.
        deform_impl: implementation of :func:`unim2ae.ops.deform_attn.deform_attn`.
    """

    volume_dim: int = 192
    volume_z: int | None = None
    norm_groups: int = 16
    camera_grid_scale: tuple[int, int, int] = (2, 2, 2)
    camera_dim: int = 256
    camera_layers: int = 6
    camera_heads: int = 8
    camera_points: int = 4
    camera_ffn_dim: int = 512
    camera_dropout: float = 0.1
    camera_z_anchors: int = 1
    num_cameras: int = len(CAMERAS)  # the nuScenes rig (unim2ae.data.nuscenes.CAMERAS)
    mmim: bool = True
    mmim_mode: Literal["levels", "channel_concat"] = "levels"
    mmim_layers: int = 3
    mmim_heads: int = 8
    mmim_points: int = 4
    mmim_ffn_dim: int = 768
    mmim_dropout: float = 0.0
    pos_temperature: float = 10000.0
    deform_impl: Literal["auto", "reference", "gather", "compiled", "fused"] = "auto"

    def __post_init__(self) -> None:
        object.__setattr__(self, "camera_grid_scale", tuple(int(s) for s in self.camera_grid_scale))
        mmim_width = self.volume_dim * (2 if self.mmim_mode == "channel_concat" else 1)
        checks = [
            (self.volume_dim % 6 == 0, f"volume_dim {self.volume_dim} must be divisible by 6 (3-D sin/cos PE)"),
            (mmim_width % self.mmim_heads == 0, f"MMIM width {mmim_width} not divisible by {self.mmim_heads} heads"),
            (self.camera_dim % self.camera_heads == 0, f"camera_dim not divisible by {self.camera_heads} heads"),
            (self.camera_dim % self.norm_groups == 0, f"camera_dim not divisible by {self.norm_groups} groups"),
            (self.volume_dim % self.norm_groups == 0, f"volume_dim not divisible by {self.norm_groups} groups"),
            (self.camera_points % self.camera_z_anchors == 0, "camera_points must be a multiple of camera_z_anchors"),
            (all(s >= 1 for s in self.camera_grid_scale), f"camera_grid_scale {self.camera_grid_scale} must be >= 1"),
            (self.volume_z is None or self.volume_z >= 1, f"volume_z {self.volume_z} must be >= 1"),
            (self.num_cameras >= 1, "num_cameras must be >= 1"),
        ]
        for ok, msg in checks:
            if not ok:
                raise ValueError(f"FusionConfig: {msg}")

    # ---- derived geometry (from the LiDAR grid, never restated) -------------------------------
    def volume_grid(self, lidar_grid: VoxelGrid) -> VoxelGrid:
        """The fusion volume: the LiDAR grid, with ``volume_z`` layers when set."""
        if self.volume_z is None:
            return lidar_grid
        z0, z1 = lidar_grid.point_cloud_range[2], lidar_grid.point_cloud_range[5]
        vx, vy, _ = lidar_grid.voxel_size
        return VoxelGrid(lidar_grid.point_cloud_range, (vx, vy, (z1 - z0) / self.volume_z))

    def camera_grid(self, lidar_grid: VoxelGrid) -> VoxelGrid:
        """The camera query grid (official 100 x 100 x 1 for the 200 x 200 x 2 volume)."""
        return self.volume_grid(lidar_grid).scaled(tuple(float(s) for s in self.camera_grid_scale))

    # ---- presets -------------------------------------------------------------------------------
    @classmethod
    def paper(cls) -> FusionConfig:
        """The official configuration (reference §13)."""
        return cls()

    @classmethod
    def tiny(cls) -> FusionConfig:
        """Every component present (6 -> 1 SCA layers, 3 -> 1 MMIM layers), CPU-test sized."""
        return cls(
            volume_dim=24,
            norm_groups=4,
            camera_dim=16,
            camera_layers=1,
            camera_heads=2,
            camera_points=2,
            camera_ffn_dim=32,
            mmim_layers=1,
            mmim_heads=4,
            mmim_points=2,
            mmim_ffn_dim=48,
        )
