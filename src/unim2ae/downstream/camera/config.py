"""Configuration of the lift-splat view transforms (official-downstream §5.4, §6, §7.1).

The numbers of each official setting are stated once, here, in the presets; modules read them from the config
and the grid from its :class:`~unim2ae.geometry.VoxelGrid`. A grid is ``xbound`` x ``ybound`` x ``zbound`` of the
official config: range ``(x_lo, y_lo, z_lo, x_hi, y_hi, z_hi)``, voxel ``(x_step, y_step, z_step)``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from unim2ae.downstream.camera.frustum import num_depth_bins
from unim2ae.geometry.voxel_grid import VoxelGrid


def paper_camera_grid() -> VoxelGrid:
    """bevfusion_sst: x, y ``[-54, 54]`` by 0.15 m (720 x 720), z ``[-10, 10]`` as one 20 m bin."""
    return VoxelGrid((-54.0, -54.0, -10.0, 54.0, 54.0, 10.0), (0.15, 0.15, 20.0))


@dataclass(frozen=True)
class LSSConfig:
    """One view transform.

    Attributes:
        in_channels: image feature width (the FPN output, 256); out_channels: ``C`` context channels (80).
        image_size / feature_size: ``(H, W)`` network image and ``(fH, fW)`` feature map (stride 8).
        dbound: ``(d_min, d_max, d_step)`` metres -> ``D`` depth bins.
        grid: the cell grid of the pooling (``xbound, ybound, zbound``).
        keep_z: output ``[B, C, X, Y, Z]`` instead of ``[B, Z * C, X, Y]``.
        downsample: 1 (identity) or 2 (three 3x3 conv-BN-ReLU, the middle one strided; Conv3d when ``keep_z``).
        dtransform_channels: the LiDAR depth image stack of DepthLSS (1 -> 8 -> 32 -> 64).
        depth_chunk: depth bins per pooling step (memory; the numbers do not depend on it).
        bn_momentum: BatchNorm momentum (PyTorch and official default 0.1).
    """

    in_channels: int = 256
    out_channels: int = 80
    image_size: tuple[int, int] = (256, 704)
    feature_size: tuple[int, int] = (32, 88)
    dbound: tuple[float, float, float] = (1.0, 60.0, 0.5)
    grid: VoxelGrid = field(default_factory=paper_camera_grid)
    keep_z: bool = False
    downsample: int = 1
    dtransform_channels: tuple[int, int, int] = (8, 32, 64)
    depth_chunk: int | None = 16
    bn_momentum: float = 0.1

    def __post_init__(self) -> None:
        if self.downsample not in (1, 2):
            raise ValueError(f"LSSConfig: downsample must be 1 or 2 (official), got {self.downsample}")
        if self.downsample == 2 and any(n % 2 for n in self.grid.grid_size[:2]):
            raise ValueError(f"LSSConfig: downsample 2 needs an even BEV grid, got {self.grid.grid_size}")
        if min(self.in_channels, self.out_channels, *self.image_size, *self.feature_size) < 1:
            raise ValueError(f"LSSConfig: channels and sizes must be positive, got {self}")
        num_depth_bins(self.dbound)  # validates dbound

    @property
    def num_depth_bins(self) -> int:
        """``D``: 118 for ``(1, 60, 0.5)``."""
        return num_depth_bins(self.dbound)

    @property
    def bev_channels(self) -> int:
        """Channels of the output: ``C`` with ``keep_z``, else ``Z * C``."""
        return self.out_channels * (1 if self.keep_z else self.grid.grid_size[2])

    # ---- presets -------------------------------------------------------------------------------------------
    @classmethod
    def paper(cls) -> LSSConfig:
        """DepthLSSTransform of BEVFusion-SST (``bevfusion_sst.yaml``): 256 -> 80, D = 118, 720 x 720 x 1."""
        return cls()

    @classmethod
    def mmim(cls) -> LSSConfig:
        """DepthLSSTransform of UniM²AE w/MMIM detection: zbound ``[-10, 10, 10]`` (2 bins), ``keep_z``."""
        g = paper_camera_grid()
        return cls(grid=VoxelGrid(g.point_cloud_range, (*g.voxel_size[:2], 10.0)), keep_z=True)

    @classmethod
    def segmentation_camera(cls) -> LSSConfig:
        """LSSTransform of the camera-only segmentation model (``camera-bev256d2.yaml``): x, y ``[-51.2, 51.2]``
        by 0.4 m (256 x 256), one 20 m z bin, downsample 2 -> ``[B, 80, 128, 128]``."""
        return cls(grid=VoxelGrid((-51.2, -51.2, -10.0, 51.2, 51.2, 10.0), (0.4, 0.4, 20.0)), downsample=2)

    @classmethod
    def tiny(cls) -> LSSConfig:
        """CPU-sized, matching the tiny data and LiDAR detector: 128 x 352 images (16 x 44 features), 8 depth bins
        of 5 m (1 ... 36 m), 16 -> 8 channels, 0.4 m cells over +-25.6 m (128 x 128 x 1); official strides."""
        return cls(
            in_channels=16, out_channels=8, image_size=(128, 352), feature_size=(16, 44), dbound=(1.0, 41.0, 5.0),
            grid=VoxelGrid((-25.6, -25.6, -10.0, 25.6, 25.6, 10.0), (0.4, 0.4, 20.0)),
            dtransform_channels=(4, 8, 8), depth_chunk=4,
        )
