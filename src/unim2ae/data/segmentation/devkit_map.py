"""The devkit's ``NuScenesMap``, made to work under Shapely 2 without patching the installed package.

``NuScenesMapExplorer.mask_for_lines`` (nuscenes-devkit 1.2.0, ``map_api.py``) iterates ``for line in
lines`` when a divider clipped to the patch is a ``MultiLineString`` (a line that leaves and re-enters
the patch); Shapely 2 geometries are not iterable, so it raises ``TypeError: 'MultiLineString' object is
not iterable``. A clip can also return a ``GeometryCollection`` (a polygon touching the patch edge along
a line, a line touching it at a point), which neither ``mask_for_lines`` nor ``mask_for_polygons``
handles. :class:`DevkitMap` swaps in an explorer whose two static methods explode the geometry into its
``LineString`` / ``Polygon`` parts and hand each to the devkit's own drawing code (``cv2.polylines``
thickness 2 with truncated vertices, ``cv2.fillPoly`` with rounded ones), so pixels are exactly the
devkit's. Parts of lower dimension (points of a line clip, lines of a polygon clip) draw nothing.

``load_map`` opens ``dataroot/maps/expansion/<location>.json`` with a clear error when the map
expansion is missing (it is a separate download of nuScenes).
"""

from __future__ import annotations

from pathlib import Path

from nuscenes.map_expansion.map_api import NuScenesMap, NuScenesMapExplorer
from shapely.geometry import LineString, MultiPolygon, Polygon

from unim2ae.data.errors import DataError

DOWNLOAD_HINT = (
    "it is the nuScenes 'Map expansion pack' (https://www.nuscenes.org/download, v1.3); unpack it so that "
    "maps/expansion/<location>.json lies under the dataroot"
)
# NuScenesMap asserts the map name is one of these (nuscenes.map_expansion.map_api.locations).
NUSCENES_LOCATIONS = ("singapore-onenorth", "singapore-hollandvillage", "singapore-queenstown", "boston-seaport")


def geometry_parts(geom, kind: type) -> list:
    """The non-empty parts of ``geom`` that are ``kind`` (``LineString`` or ``Polygon``), recursively."""
    if geom is None or geom.is_empty:
        return []
    if isinstance(geom, kind):
        return [geom]
    if hasattr(geom, "geoms"):
        return [p for g in geom.geoms for p in geometry_parts(g, kind)]
    return []


def expansion_path(dataroot: str | Path, location: str) -> Path:
    """Where the devkit reads the map expansion of ``location``."""
    return Path(dataroot) / "maps" / "expansion" / f"{location}.json"


class Shapely2Explorer(NuScenesMapExplorer):
    """``NuScenesMapExplorer`` whose mask drawing accepts any clipped geometry (drawn by the devkit).

    It also memoises ``extract_polygon`` / ``extract_line`` per token (the devkit rebuilds every
    polygon of the layer from its node records on every ``get_map_mask`` call; the map is immutable).
    """

    def __init__(self, map_api):
        super().__init__(map_api)
        self._polygons: dict[str, Polygon] = {}
        self._lines: dict[str, LineString] = {}

    def extract_polygon(self, polygon_token: str) -> Polygon:
        if polygon_token not in self._polygons:
            self._polygons[polygon_token] = super().extract_polygon(polygon_token)
        return self._polygons[polygon_token]

    def extract_line(self, line_token: str) -> LineString:
        if line_token not in self._lines:
            self._lines[line_token] = super().extract_line(line_token)
        return self._lines[line_token]

    @staticmethod
    def mask_for_lines(lines, mask):
        for line in geometry_parts(lines, LineString):
            NuScenesMapExplorer.mask_for_lines(line, mask)
        return mask

    @staticmethod
    def mask_for_polygons(polygons, mask):
        parts = geometry_parts(polygons, Polygon)
        if parts:
            NuScenesMapExplorer.mask_for_polygons(MultiPolygon(parts), mask)
        return mask


class DevkitMap(NuScenesMap):
    """``NuScenesMap`` with :class:`Shapely2Explorer` (every other method is the devkit's)."""

    def __init__(self, dataroot: str, map_name: str):
        super().__init__(dataroot=dataroot, map_name=map_name)
        self.explorer = Shapely2Explorer(self)


def load_map(dataroot: str | Path, location: str) -> DevkitMap:
    """``NuScenesMap(dataroot, location)`` with the Shapely-2-safe explorer (a :class:`DevkitMap`).

    Raises:
        DataError: ``location`` is not a nuScenes map name, or its map expansion file is missing.
    """
    if location not in NUSCENES_LOCATIONS:
        raise DataError(None, f"map location {location!r} is not one of the nuScenes maps {list(NUSCENES_LOCATIONS)}")
    path = expansion_path(dataroot, location)
    if not path.is_file():
        raise DataError(path, f"the map expansion of {location!r} is missing: {DOWNLOAD_HINT}")
    return DevkitMap(str(dataroot), location)
