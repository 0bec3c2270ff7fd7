"""The nuScenes map expansion of a location (``OUT/maps/expansion/<location>.json``), devkit schema.

``nuscenes.map_expansion.map_api.NuScenesMap(dataroot, location)`` reads it through the same code as
the real expansion pack (version ``1.3``). Geometry lives in three tables that the layers point into:

- ``node``: ``{token, x, y}`` (global metres, rounded to the millimetre);
- ``line``: ``{token, node_tokens}``;
- ``polygon``: ``{token, exterior_node_tokens, holes: [{node_tokens}]}`` (the closing vertex is not
  repeated).

Layer records (one per geometry unless stated): ``drivable_area`` (one per scene, ``polygon_tokens`` =
the parts of its road surface), ``ped_crossing``, ``walkway``, ``stop_line`` (``PED_CROSSING`` stop
lines naming their crosswalk), ``carpark_area`` (``orientation`` = heading of the strip),
``road_divider``, ``lane_divider`` (``lane_divider_segments`` = its nodes, type ``NIL``). The layers
the synthetic world has no geometry for (``road_segment``, ``road_block``, ``lane``,
``traffic_light``, ``lane_connector``, ``arcline_path_3``, ``connectivity``) are present and empty.

Polygons are snapped to the millimetre grid with ``shapely.set_precision`` before they are written,
so the stored polygons are valid (the devkit skips invalid ones of every layer but drivable_area).
"""

from __future__ import annotations

import numpy as np
import shapely
from shapely.geometry import LineString, Polygon

from unim2ae.data.synthetic.maps import SceneMap
from unim2ae.data.synthetic.tables import token

EXPANSION_VERSION = "1.3"
GRID = 0.001  # metres: coordinates are stored on this grid


class _Tables:
    """Accumulates the node / line / polygon tables with deterministic tokens."""

    def __init__(self, seed: int, scene: int):
        self.seed, self.scene = seed, scene
        self.node: list[dict] = []
        self.line: list[dict] = []
        self.polygon: list[dict] = []
        self._count = 0

    def token(self, kind: str) -> str:
        self._count += 1
        return token(self.seed, "map_expansion", self.scene, kind, self._count)

    def nodes(self, coords) -> list[str]:
        out = []
        for x, y in np.asarray(coords, dtype=np.float64)[:, :2]:
            t = self.token("node")
            self.node.append({"token": t, "x": round(float(x), 3), "y": round(float(y), 3)})
            out.append(t)
        return out

    def add_polygon(self, poly: Polygon) -> str:
        t = self.token("polygon")
        self.polygon.append(
            {
                "token": t,
                "exterior_node_tokens": self.nodes(poly.exterior.coords[:-1]),
                "holes": [{"node_tokens": self.nodes(r.coords[:-1])} for r in poly.interiors],
            }
        )
        return t

    def add_line(self, line: LineString) -> tuple[str, list[str]]:
        t = self.token("line")
        nodes = self.nodes(line.coords)
        self.line.append({"token": t, "node_tokens": nodes})
        return t, nodes


def snapped_parts(poly: Polygon) -> list[Polygon]:
    """``poly`` on the millimetre grid as valid polygons (snapping may split or drop slivers)."""
    g = shapely.set_precision(poly, GRID)
    parts = list(g.geoms) if hasattr(g, "geoms") else [g]
    return [p for p in parts if isinstance(p, Polygon) and not p.is_empty and p.area > 0]


def expansion_json(location: str, scenes: list[tuple[int, SceneMap]], canvas_edge: tuple[float, float], seed: int):
    """The map expansion document of ``location`` holding the maps of ``scenes`` ``[(index, map)]``."""
    doc: dict = {"version": EXPANSION_VERSION, "canvas_edge": [float(canvas_edge[0]), float(canvas_edge[1])]}
    layers: dict[str, list] = {
        name: []
        for name in (
            "drivable_area",
            "road_segment",
            "road_block",
            "lane",
            "ped_crossing",
            "walkway",
            "stop_line",
            "carpark_area",
            "road_divider",
            "lane_divider",
            "traffic_light",
            "lane_connector",
        )
    }
    nodes, lines, polygons = [], [], []
    for index, smap in scenes:
        tb = _Tables(seed, index)
        drivable = [tb.add_polygon(p) for poly in smap.polygons["drivable_area"] for p in snapped_parts(poly)]
        layers["drivable_area"].append({"token": tb.token("drivable_area"), "polygon_tokens": drivable})
        crossing_tokens = []
        for poly in smap.polygons["ped_crossing"]:
            t = tb.token("ped_crossing")
            crossing_tokens.append(t)
            for p in snapped_parts(poly):
                layers["ped_crossing"].append(
                    {"token": t, "polygon_token": tb.add_polygon(p), "road_segment_token": ""}
                )
                t = tb.token("ped_crossing")
        for poly in smap.polygons["walkway"]:
            for p in snapped_parts(poly):
                layers["walkway"].append({"token": tb.token("walkway"), "polygon_token": tb.add_polygon(p)})
        for poly, ci in zip(smap.polygons["stop_line"], smap.stop_crossing):
            for p in snapped_parts(poly):
                layers["stop_line"].append(
                    {
                        "token": tb.token("stop_line"),
                        "polygon_token": tb.add_polygon(p),
                        "stop_line_type": "PED_CROSSING",
                        "ped_crossing_tokens": [crossing_tokens[ci]],
                        "traffic_light_tokens": [],
                        "road_block_token": "",
                    }
                )
        for poly in smap.polygons["carpark_area"]:
            (x0, y0), (x1, y1) = poly.exterior.coords[0], poly.exterior.coords[1]
            for p in snapped_parts(poly):
                layers["carpark_area"].append(
                    {
                        "token": tb.token("carpark_area"),
                        "polygon_token": tb.add_polygon(p),
                        "orientation": round(float(np.arctan2(y1 - y0, x1 - x0)), 6),
                        "road_block_token": "",
                    }
                )
        for line in smap.lines["road_divider"]:
            lt, _ = tb.add_line(line)
            layers["road_divider"].append(
                {"token": tb.token("road_divider"), "line_token": lt, "road_segment_token": ""}
            )
        for line in smap.lines["lane_divider"]:
            lt, nt = tb.add_line(line)
            layers["lane_divider"].append(
                {
                    "token": tb.token("lane_divider"),
                    "line_token": lt,
                    "lane_divider_segments": [{"node_token": n, "segment_type": "NIL"} for n in nt],
                }
            )
        nodes += tb.node
        lines += tb.line
        polygons += tb.polygon
    doc.update({"polygon": polygons, "line": lines, "node": nodes})
    doc.update(layers)
    doc.update({"arcline_path_3": {}, "connectivity": {}})
    return doc
