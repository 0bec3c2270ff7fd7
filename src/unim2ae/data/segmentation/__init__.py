"""BEV map-segmentation ground truth: rasters of the nuScenes map expansion through the devkit's
``NuScenesMap.get_map_mask`` (Shapely-2-safe), per sample and augmentation, cached (docs/segmentation.md)."""

from unim2ae.data.segmentation.cache import MapRasterCache, raster_key
from unim2ae.data.segmentation.devkit_map import DevkitMap, load_map
from unim2ae.data.segmentation.ground_truth import MapGroundTruth, scene_locations
from unim2ae.data.segmentation.rasters import SEG_CLASSES, MapGrid, devkit_to_xmajor, map_masks, map_patch, split_flips

__all__ = [
    "DevkitMap",
    "MapGrid",
    "MapGroundTruth",
    "MapRasterCache",
    "SEG_CLASSES",
    "devkit_to_xmajor",
    "load_map",
    "map_masks",
    "map_patch",
    "raster_key",
    "scene_locations",
    "split_flips",
]
