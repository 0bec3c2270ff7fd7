"""LiDAR branch configuration (voxels -> DynamicVFE -> masking -> SST encoder/decoder -> heads).

Window shapes and shifts are given in (x, y, z) as in the official config. The grid (range and voxel
size) lives only here and in :class:`VoxelGrid`; modules read it from ``cfg.grid``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from unim2ae.data.batch import POINT_FEATURES
from unim2ae.geometry.voxel_grid import VoxelGrid
from unim2ae.ops.window_attention import DEFAULT_BUCKETS


@dataclass(frozen=True)
class LidarConfig:
    # geometry
    point_cloud_range: tuple[float, float, float, float, float, float] = (-50.0, -50.0, -5.0, 50.0, 50.0, 3.0)
    voxel_size: tuple[float, float, float] = (0.5, 0.5, 4.0)
    crop_to_range: bool = True  # drop points outside the range before voxelizing (explicit, counted)
    # DynamicVFE
    point_features: int = len(POINT_FEATURES)  # x, y, z, intensity, dt (unim2ae.data.batch)
    vfe_channels: tuple[int, ...] = (64, 128)
    bn_eps: float = 1e-3
    bn_momentum: float = 0.01
    # ground truth and masking
    max_points_per_voxel: int = 100
    mask_ratio: float = 0.7
    mask_mode: Literal["bernoulli", "exact"] = "bernoulli"
    fake_ratio: float = 0.1
    # SST
    d_model: int = 128
    num_heads: int = 8
    ffn_dim: int = 256
    dropout: float = 0.0
    encoder_blocks: int = 8  # each block = (shift 0, shift 1) layers
    decoder_blocks: int = 6
    window_shape: tuple[int, int, int] = (16, 16, 1)
    window_shift: tuple[int, int, int] = (8, 8, 0)
    buckets: tuple[int, ...] = DEFAULT_BUCKETS  # SST's padding levels (unim2ae.ops.window_attention)
    # at most this many voxels per window (shift 0, then shift 1 on the survivors), a random subset, in
    # training / in eval; 0 = keep every voxel (pre-training). Official fine-tuning drop_info: 250 / 256.
    max_window_tokens: tuple[int, int] = (0, 0)
    pos_temperature: float = 10000.0
    # heads
    num_chamfer_points: int = 10
    occupancy_prior: float = 0.99  # P(real voxel) at init; mirrors the official 0.01 prior on "fake"

    def __post_init__(self) -> None:
        if self.d_model % self.num_heads:
            raise ValueError(f"LidarConfig: d_model {self.d_model} not divisible by num_heads {self.num_heads}")
        if not 0.0 <= self.mask_ratio < 1.0:
            raise ValueError(f"LidarConfig: mask_ratio {self.mask_ratio} must be in [0, 1)")
        if self.fake_ratio < 0:
            raise ValueError(f"LidarConfig: fake_ratio {self.fake_ratio} must be >= 0")
        if self.vfe_channels[-1] != self.d_model:
            raise ValueError(f"LidarConfig: last vfe channel {self.vfe_channels[-1]} must equal d_model {self.d_model}")
        for w, s in zip(self.window_shape, self.window_shift):
            if not 0 <= s < w:
                raise ValueError(f"LidarConfig: shift {self.window_shift} must lie in [0, window {self.window_shape})")
        _ = self.grid  # validates range / voxel size

    @property
    def grid(self) -> VoxelGrid:
        return VoxelGrid(self.point_cloud_range, self.voxel_size)

    @classmethod
    def paper(cls) -> LidarConfig:
        """The official pre-training settings (reference §2, §13)."""
        return cls()

    @classmethod
    def tiny(cls) -> LidarConfig:
        """A CPU-sized model on a 32 m x 32 m crop (64 x 64 x 2 voxels) for tests and demos."""
        return cls(
            point_cloud_range=(-16.0, -16.0, -5.0, 16.0, 16.0, 3.0),
            vfe_channels=(16, 32),
            d_model=32,
            num_heads=4,
            ffn_dim=64,
            encoder_blocks=1,
            decoder_blocks=1,
            window_shape=(8, 8, 1),
            window_shift=(4, 4, 0),
            buckets=(8, 16, 32, 64),
            max_points_per_voxel=32,
        )
