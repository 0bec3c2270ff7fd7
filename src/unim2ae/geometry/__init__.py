"""Pure geometry (no nn.Module): voxel grid, rigid transforms, projection, augmentation matrices."""

from unim2ae.geometry.augmentation import fold_lidar2img, image_aug_matrix, lidar_aug_matrix
from unim2ae.geometry.projection import in_image, project_points
from unim2ae.geometry.transforms import invert_rigid, quaternion_to_matrix, rigid_matrix, transform_points
from unim2ae.geometry.voxel_grid import VoxelGrid

__all__ = [
    "VoxelGrid",
    "fold_lidar2img",
    "image_aug_matrix",
    "in_image",
    "invert_rigid",
    "lidar_aug_matrix",
    "project_points",
    "quaternion_to_matrix",
    "rigid_matrix",
    "transform_points",
]
