"""LiDAR branch: voxelize -> DynamicVFE -> mask (+ fake voxels) -> SST encoder -> SST decoder -> heads."""

from unim2ae.models.lidar.branch import LidarBranch, LidarBranchOutput, LidarDecoderOutput
from unim2ae.models.lidar.config import LidarConfig
from unim2ae.models.lidar.heads import LidarHeads, LidarPredictions
from unim2ae.models.lidar.losses import LIDAR_LOSS_NAMES, lidar_losses
from unim2ae.models.lidar.targets import VoxelTargets

__all__ = [
    "LIDAR_LOSS_NAMES",
    "LidarBranch",
    "LidarBranchOutput",
    "LidarConfig",
    "LidarDecoderOutput",
    "LidarHeads",
    "LidarPredictions",
    "VoxelTargets",
    "lidar_losses",
]
