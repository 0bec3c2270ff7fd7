"""LiDAR parts: the encoder (voxelize -> DynamicVFE -> optional masking with fake voxels -> SST encoder), and
the pre-training SST decoder, heads, targets and losses that ``UniM2AE`` composes around it."""

from unim2ae.models.lidar.config import LidarConfig
from unim2ae.models.lidar.encoder import LidarEncoder, LidarTokens, LidarVoxels
from unim2ae.models.lidar.heads import LidarHeads, LidarPredictions
from unim2ae.models.lidar.losses import LIDAR_LOSS_NAMES, lidar_losses
from unim2ae.models.lidar.sst import SSTDecoder, SSTEncoder
from unim2ae.models.lidar.targets import VoxelTargets

__all__ = [
    "LIDAR_LOSS_NAMES",
    "LidarConfig",
    "LidarEncoder",
    "LidarHeads",
    "LidarPredictions",
    "LidarTokens",
    "LidarVoxels",
    "SSTDecoder",
    "SSTEncoder",
    "VoxelTargets",
    "lidar_losses",
]
