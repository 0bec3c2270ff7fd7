"""The camera path of the fusion detectors and the segmentation models (official-downstream §5.3-§5.4, §7.1):
FPN neck, frustum geometry, BEV pooling, sparse depth image, (Depth)LSS view transforms."""

from unim2ae.downstream.camera.bev_pool import bev_pool, bev_pool_fast, bev_pool_reference, frustum_cells, lift_splat
from unim2ae.downstream.camera.config import LSSConfig
from unim2ae.downstream.camera.depth_image import sparse_depth_image
from unim2ae.downstream.camera.depth_lss import DepthLSSTransform
from unim2ae.downstream.camera.fpn import GeneralizedLSSFPN
from unim2ae.downstream.camera.frustum import depth_bins, frustum, frustum_to_lidar
from unim2ae.downstream.camera.lss import LSSTransform

__all__ = [
    "DepthLSSTransform",
    "GeneralizedLSSFPN",
    "LSSConfig",
    "LSSTransform",
    "bev_pool",
    "bev_pool_fast",
    "bev_pool_reference",
    "depth_bins",
    "frustum",
    "frustum_cells",
    "frustum_to_lidar",
    "lift_splat",
    "sparse_depth_image",
]
