"""A synthetic driving world written as a genuine nuScenes-format dataroot (see docs/synthetic.md).

``write_dataset(out, SyntheticConfig(...))`` builds scenes (straight, curved or intersection roads
with lanes, markings, crosswalks, sidewalks, curbs, buildings, poles, trees, walls and objects of the
10 detection classes), ray-casts a 32-beam LiDAR and six cameras through the same primitives, and
writes the 13 tables, sensor files and map layers that ``NuScenes(version, dataroot)`` loads.
"""

from unim2ae.data.synthetic.config import DEMO_IMAGE_SIZE, CameraConfig, LidarConfig, SyntheticConfig
from unim2ae.data.synthetic.maps import MAP_LAYERS, load_map_layers, rasterize_layers, scene_location
from unim2ae.data.synthetic.writer import DatasetSummary, write_dataset

__all__ = [
    "DEMO_IMAGE_SIZE",
    "CameraConfig",
    "DatasetSummary",
    "MAP_LAYERS",
    "LidarConfig",
    "SyntheticConfig",
    "load_map_layers",
    "rasterize_layers",
    "scene_location",
    "write_dataset",
]
