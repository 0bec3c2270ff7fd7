"""Map rasters per sample of a dataroot: scene -> location -> ``NuScenesMap`` -> cached raster.

``MapGroundTruth(dataroot).masks(keyframe, lidar_aug, flips)`` is what a segmentation dataset calls
per item (in its DataLoader workers): ``(6, X, Y)`` bool, x-major, in ``SEG_CLASSES`` order. Maps are
loaded once per location per process; the location of a scene comes from the ``scene`` and ``log``
tables (``log.location``).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from unim2ae.data.errors import DataError
from unim2ae.data.records import KeyframeRecord
from unim2ae.data.segmentation.cache import MapRasterCache, raster_key
from unim2ae.data.segmentation.devkit_map import load_map
from unim2ae.data.segmentation.rasters import OFFICIAL_GRID, SEG_CLASSES, MapGrid, map_masks


def scene_locations(dataroot: str | Path, version: str) -> dict[str, str]:
    """``{scene_token: location}`` from ``<dataroot>/<version>/{scene,log}.json``."""
    tables = Path(dataroot) / version
    for name in ("scene", "log"):
        if not (tables / f"{name}.json").is_file():
            raise DataError(tables / f"{name}.json", "table missing (needed for the map location of each scene)")
    logs = {r["token"]: r["location"] for r in json.loads((tables / "log.json").read_text())}
    out = {}
    for scene in json.loads((tables / "scene.json").read_text()):
        if scene["log_token"] not in logs:
            raise DataError(tables / "scene.json", f"scene {scene['name']} names an unknown log {scene['log_token']}")
        out[scene["token"]] = logs[scene["log_token"]]
    return out


class MapGroundTruth:
    """BEV map ground truth of the keyframes of one dataroot.

    Args:
        dataroot: nuScenes-format dataroot with ``maps/expansion/<location>.json``.
        version: table folder (``v1.0-trainval``, ``v1.0-mini``).
        grid: the raster (default: the official 200 x 200 x 0.5 m).
        cache: a :class:`MapRasterCache` (default ``None``: a fresh in-memory one; ``MapRasterCache(max_items=0)``
            without ``directory`` caches nothing).
    """

    def __init__(
        self,
        dataroot: str | Path,
        version: str = "v1.0-mini",
        grid: MapGrid = OFFICIAL_GRID,
        cache: MapRasterCache | None = None,
    ):
        self.dataroot = Path(dataroot)
        self.grid = grid
        self.locations = scene_locations(dataroot, version)
        self.cache = MapRasterCache() if cache is None else cache
        self._maps: dict[str, object] = {}

    def location(self, keyframe: KeyframeRecord) -> str:
        if keyframe.scene_token not in self.locations:
            raise DataError(
                self.dataroot, f"keyframe {keyframe.token}: scene {keyframe.scene_token} is not in the tables"
            )
        return self.locations[keyframe.scene_token]

    def nusc_map(self, location: str):
        """The (per-process) ``NuScenesMap`` of ``location``; a missing expansion is a DataError."""
        if location not in self._maps:
            self._maps[location] = load_map(self.dataroot, location)
        return self._maps[location]

    def masks(
        self, keyframe: KeyframeRecord, lidar_aug: np.ndarray | None = None, flips: tuple[bool, bool] | None = None
    ) -> np.ndarray:
        """``(6, X, Y)`` bool rasters of ``keyframe`` under ``lidar_aug`` (see :func:`map_masks`)."""
        location = self.location(keyframe)
        shape = (len(SEG_CLASSES), *self.grid.shape)
        key = raster_key(keyframe.token, location, lidar_aug, flips, self.grid)
        hit = self.cache.get(key, shape)
        if hit is not None:
            return hit
        out = map_masks(self.nusc_map(location), keyframe.ego2global @ keyframe.lidar2ego, lidar_aug, flips, self.grid)
        self.cache.put(key, out)
        return out
