"""Fusion: token -> unified 3-D volume (LiDAR scatter, camera spatial cross-attention), MMIM, volume -> tokens."""

from unim2ae.models.fusion.camera_volume import CameraToVolume, SpatialCrossAttention
from unim2ae.models.fusion.config import FusionConfig
from unim2ae.models.fusion.deformable import DeformableAttention
from unim2ae.models.fusion.lidar_volume import LidarToVolume
from unim2ae.models.fusion.mmim import MMIM
from unim2ae.models.fusion.to_tokens import VolumeToImage, volume_to_image, volume_to_voxels

__all__ = [
    "MMIM",
    "CameraToVolume",
    "DeformableAttention",
    "FusionConfig",
    "LidarToVolume",
    "SpatialCrossAttention",
    "VolumeToImage",
    "volume_to_image",
    "volume_to_voxels",
]
