"""Map layers of a scene (global-frame polygons and polylines) and their rasterisation.

They are stored as the devkit's map expansion of the scene's location,
``OUT/maps/expansion/<location>.json`` (see :mod:`unim2ae.data.synthetic.expansion`), which
``NuScenesMap`` reads. ``load_map_layers`` reads the same file back into plain coordinates::

    {"drivable_area": [polygon, ...], ..., "lane_divider": [polyline, ...]}

A polygon is a list of rings ``[[x, y], ...]`` (the first ring is the exterior, the others are holes);
a polyline is a list of points. ``rasterize_layers`` turns them into a BEV raster around any pose (its
own rule: a cell belongs to a polygon when its centre does; independent of the devkit's drawing).
The devkit's semantic-prior PNG (``maps/<token>.png``, 0.1 m/pixel, drivable area and walkways) of
a location is written from the same polygons.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from matplotlib.path import Path as MplPath
from PIL import Image, ImageDraw
from shapely.geometry import LineString, Polygon
from shapely.ops import unary_union

from unim2ae.data.synthetic.layout import Layout, Street

POLYGON_LAYERS = ("drivable_area", "ped_crossing", "walkway", "stop_line", "carpark_area")
LINE_LAYERS = ("road_divider", "lane_divider")
MAP_LAYERS = POLYGON_LAYERS + LINE_LAYERS
EXPANSION_DIR = "expansion"
PRIOR_RESOLUTION = 0.1  # metres per pixel of the devkit semantic-prior PNG (its default)


@dataclass(frozen=True)
class Crosswalk:
    street: int
    s: float
    width: float


@dataclass(frozen=True)
class Carpark:
    street: int
    side: int
    s: float
    length: float
    d_near: float  # |d| of the edge next to the sidewalk
    depth: float


@dataclass(frozen=True)
class SceneMap:
    """Shapely geometry of the map layers (global frame) plus the painted details that are not layers."""

    polygons: dict[str, list[Polygon]]
    lines: dict[str, list[LineString]]
    dashed: list[LineString]  # painted dashed (the lane dividers)
    edge_lines: list[LineString]  # solid white lines at parking strips
    stripes: list[Polygon]  # zebra bars of the crosswalks
    stall_lines: list[LineString]
    crosswalks: list[Crosswalk]  # ``polygons["ped_crossing"][k]`` is ``crosswalks[k]``
    carparks: list[Carpark]  # ``polygons["carpark_area"][k]`` is ``carparks[k]``
    stop_crossing: list[int]  # ``polygons["stop_line"][k]`` stops before crosswalk ``stop_crossing[k]``


def quad_along(street: Street, s0: float, s1: float, d0: float, d1: float, step: float = 1.0) -> Polygon:
    """The band of ``street`` between arc lengths ``s0..s1`` and lateral offsets ``d0..d1``."""
    a = street.line.offset(d0, s0, s1, step)
    b = street.line.offset(d1, s0, s1, step)[::-1]
    return Polygon(np.concatenate([a, b]))


def _road(street: Street) -> Polygon:
    return quad_along(street, 0.0, street.line.length, -street.edge(-1), street.edge(1))


def _point(street: Street, s: float, d: float) -> tuple[float, float]:
    x, y, _ = street.line.pose(s, d)
    return float(x), float(y)


def _parts(geom) -> list:
    if geom.is_empty:
        return []
    return list(geom.geoms) if hasattr(geom, "geoms") else [geom]


def build_map(layout: Layout, rng: np.random.Generator) -> SceneMap:
    """Crosswalks, stop lines, car parks, sidewalks and lane lines of ``layout``."""
    streets = layout.streets
    roads = [_road(st) for st in streets]
    main = streets[0]
    crosswalks: list[Crosswalk] = []
    carparks: list[Carpark] = []
    if layout.kind == "intersection":
        cross = streets[1]
        sc = layout.crossing_s
        crosswalks += [
            Crosswalk(0, sc + cross.edge(-1) + cross.sidewalk_w / 2, 3.0),
            Crosswalk(0, sc - cross.edge(1) - cross.sidewalk_w / 2, 3.0),
        ]
        mid = cross.line.length / 2
        crosswalks += [
            Crosswalk(1, mid + main.edge(1) + main.sidewalk_w / 2, 3.0),
            Crosswalk(1, mid - main.edge(-1) - main.sidewalk_w / 2, 3.0),
        ]
    else:
        for _ in range(int(rng.integers(1, 3))):
            crosswalks.append(
                Crosswalk(0, layout.ego_s0 + float(rng.uniform(15.0, 60.0)), float(rng.uniform(3.0, 4.0)))
            )
        if rng.random() < 0.7:
            side = 1 if rng.random() < 0.5 else -1
            carparks.append(
                Carpark(
                    0,
                    side,
                    layout.ego_s0 + float(rng.uniform(-10.0, 40.0)),
                    32.0,
                    main.edge(side) + main.sidewalk_w,
                    17.0,
                )
            )
    cp_polys = [
        quad_along(
            streets[c.street], c.s - c.length / 2, c.s + c.length / 2, c.side * c.d_near, c.side * (c.d_near + c.depth)
        )
        for c in carparks
    ]
    drivable = unary_union(roads + cp_polys)
    walk_bands = []
    for st in streets:
        for side in (-1, 1):
            e = st.edge(side)
            walk_bands.append(quad_along(st, 0.0, st.line.length, side * e, side * (e + st.sidewalk_w)))
    walkway = unary_union(walk_bands).difference(drivable)

    ped = [
        quad_along(
            streets[c.street],
            c.s - c.width / 2,
            c.s + c.width / 2,
            -streets[c.street].edge(-1),
            streets[c.street].edge(1),
        )
        for c in crosswalks
    ]
    stripes = []
    for c in crosswalks:
        st = streets[c.street]
        for d in np.arange(-st.edge(-1) + 0.3, st.edge(1) - 0.6, 1.0):
            stripes.append(quad_along(st, c.s - c.width / 2, c.s + c.width / 2, d, d + 0.5, step=c.width))
    stops, stop_crossing = [], []
    for ci, c in enumerate(crosswalks):
        st = streets[c.street]
        others = unary_union([r for i, r in enumerate(roads) if i != c.street]) if len(roads) > 1 else None
        for s0, s1, d0, d1 in (
            (c.s - c.width / 2 - 1.4, c.s - c.width / 2 - 1.0, -st.drive_half, 0.0),
            (c.s + c.width / 2 + 1.0, c.s + c.width / 2 + 1.4, 0.0, st.drive_half),
        ):
            poly = quad_along(st, s0, s1, d0, d1, step=0.4)
            if others is not None and others.intersects(poly.centroid):
                continue
            stops.append(poly)
            stop_crossing.append(ci)

    def clipped(street_i: int, d: float) -> list[LineString]:
        line = LineString(streets[street_i].line.offset(d))
        for j, r in enumerate(roads):
            if j != street_i:
                line = line.difference(r)
        return [g for g in _parts(line) if isinstance(g, LineString) and g.length > 0.5]

    road_div, lane_div, edge_lines = [], [], []
    for i, st in enumerate(streets):
        road_div += clipped(i, 0.0)
        if st.lanes > 1:
            lane_div += clipped(i, st.lane_w) + clipped(i, -st.lane_w)
        if st.park_right:
            edge_lines += clipped(i, -st.drive_half)
        if st.park_left:
            edge_lines += clipped(i, st.drive_half)

    stall_lines = []
    for c in carparks:
        st = streets[c.street]
        for k in range(int(c.length // 2.6) + 1):
            s = c.s - c.length / 2 + 0.5 + 2.6 * k
            if s > c.s + c.length / 2 - 0.5:
                break
            for a, b in ((0.5, 5.7), (c.depth - 5.7, c.depth - 0.5)):
                stall_lines.append(
                    LineString([_point(st, s, c.side * (c.d_near + a)), _point(st, s, c.side * (c.d_near + b))])
                )
    return SceneMap(
        polygons={
            "drivable_area": _parts(drivable),
            "ped_crossing": ped,
            "walkway": [g for g in _parts(walkway) if g.area > 0.5],
            "stop_line": stops,
            "carpark_area": cp_polys,
        },
        lines={"road_divider": road_div, "lane_divider": lane_div},
        dashed=lane_div,
        edge_lines=edge_lines,
        stripes=stripes,
        stall_lines=stall_lines,
        crosswalks=crosswalks,
        carparks=carparks,
        stop_crossing=stop_crossing,
    )


def scene_layers(scene_map: SceneMap) -> dict:
    """The ``layers`` dict (plain coordinates, as :func:`load_map_layers` returns) of one scene's map."""
    layers: dict[str, list] = {}
    for name in POLYGON_LAYERS:
        layers[name] = [
            [np.asarray(p.exterior.coords)[:, :2].tolist()]
            + [np.asarray(r.coords)[:, :2].tolist() for r in p.interiors]
            for p in scene_map.polygons[name]
        ]
    for name in LINE_LAYERS:
        layers[name] = [np.asarray(line.coords)[:, :2].tolist() for line in scene_map.lines[name]]
    return layers


def map_json_path(dataroot: Path, location: str) -> Path:
    """``dataroot/maps/expansion/<location>.json`` (where the devkit's ``NuScenesMap`` looks)."""
    return Path(dataroot) / "maps" / EXPANSION_DIR / f"{location}.json"


def load_map_layers(dataroot: Path, location: str) -> dict:
    """The ``layers`` dict of a location, read from its map expansion (global metres).

    A clear error names the file when it is missing or lacks a layer.
    """
    path = map_json_path(dataroot, location)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no map expansion for location {location!r}")
    doc = json.loads(path.read_text())
    missing = [n for n in (*MAP_LAYERS, "node", "line", "polygon") if n not in doc]
    if missing:
        raise ValueError(f"{path}: map layers {missing} are missing")
    xy = {n["token"]: [n["x"], n["y"]] for n in doc["node"]}
    polygons = {p["token"]: p for p in doc["polygon"]}
    lines = {rec["token"]: rec["node_tokens"] for rec in doc["line"]}

    def rings(token: str) -> list:
        p = polygons[token]
        return [[xy[t] for t in p["exterior_node_tokens"]]] + [[xy[t] for t in h["node_tokens"]] for h in p["holes"]]

    layers: dict[str, list] = {}
    for name in POLYGON_LAYERS:
        if name == "drivable_area":
            layers[name] = [rings(t) for rec in doc[name] for t in rec["polygon_tokens"]]
        else:
            layers[name] = [rings(rec["polygon_token"]) for rec in doc[name]]
    for name in LINE_LAYERS:
        layers[name] = [[xy[t] for t in lines[rec["line_token"]]] for rec in doc[name]]
    return layers


def scene_location(dataroot: Path, scene_name: str, version: str = "v1.0-mini") -> str:
    """The map location of a scene (``scene -> log -> location`` in the tables)."""
    tables = Path(dataroot) / version
    scenes = {r["name"]: r for r in json.loads((tables / "scene.json").read_text())}
    if scene_name not in scenes:
        raise KeyError(f"{tables / 'scene.json'}: no scene named {scene_name!r}")
    logs = {r["token"]: r for r in json.loads((tables / "log.json").read_text())}
    return logs[scenes[scene_name]["log_token"]]["location"]


def rasterize_layers(
    layers: dict,
    frame2global: np.ndarray,
    x_range: tuple[float, float],
    y_range: tuple[float, float],
    resolution: float,
    names: tuple[str, ...] = MAP_LAYERS,
    line_width: float = 0.5,
) -> np.ndarray:
    """BEV masks ``(L, X, Y)`` bool of map ``layers`` around a pose.

    Cell ``[l, i, j]`` is centred at ``x = x_range[0] + (i + 0.5) * resolution``, ``y = y_range[0] +
    (j + 0.5) * resolution`` in the frame given by ``frame2global (4, 4)`` (e.g. ego or LiDAR pose).
    Line layers are drawn ``line_width`` metres wide.
    """
    nx = int(round((x_range[1] - x_range[0]) / resolution))
    ny = int(round((y_range[1] - y_range[0]) / resolution))
    if nx <= 0 or ny <= 0:
        raise ValueError(f"empty BEV raster for ranges {x_range}, {y_range}")
    g2f = np.linalg.inv(np.asarray(frame2global, dtype=np.float64))
    out = np.zeros((len(names), nx, ny), dtype=bool)

    def to_px(points) -> list[tuple[float, float]]:
        p = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        q = p @ g2f[:2, :2].T + g2f[:2, 3]  # z of map geometry is 0
        col = (q[:, 1] - y_range[0]) / resolution - 0.5
        row = (q[:, 0] - x_range[0]) / resolution - 0.5
        return list(zip(col.tolist(), row.tolist()))

    gx = x_range[0] + (np.arange(nx) + 0.5) * resolution
    gy = y_range[0] + (np.arange(ny) + 0.5) * resolution
    for li, name in enumerate(names):
        if name not in layers:
            raise ValueError(f"unknown map layer {name!r}; have {sorted(layers)}")
        if name in LINE_LAYERS:
            img = Image.new("L", (ny, nx), 0)
            draw = ImageDraw.Draw(img)
            width = max(1, int(round(line_width / resolution)))
            for line in layers[name]:
                draw.line(to_px(line), fill=1, width=width)
            out[li] = np.asarray(img, dtype=bool)
            continue
        for poly in layers[name]:
            # a cell belongs to a polygon when its centre does (shared edges are not drawn twice)
            rings = [np.asarray(r, dtype=np.float64) @ g2f[:2, :2].T + g2f[:2, 3] for r in poly]
            lo, hi = rings[0].min(0), rings[0].max(0)
            ix = np.flatnonzero((gx >= lo[0]) & (gx <= hi[0]))
            iy = np.flatnonzero((gy >= lo[1]) & (gy <= hi[1]))
            if not len(ix) or not len(iy):
                continue
            cx, cy = np.meshgrid(gx[ix], gy[iy], indexing="ij")
            centres = np.stack([cx.ravel(), cy.ravel()], 1)
            inside = MplPath(rings[0]).contains_points(centres)
            for hole in rings[1:]:
                inside &= ~MplPath(hole).contains_points(centres)
            block = out[li, ix[0] : ix[-1] + 1, iy[0] : iy[-1] + 1]
            block |= inside.reshape(len(ix), len(iy))
    return out


def semantic_prior_png(scene_maps: list[SceneMap], extent: tuple[float, float]) -> Image.Image:
    """The devkit ``MapMask`` image of a location (all its scenes): drivable area and walkways = 255,
    global origin at the bottom left, ``extent`` metres wide and high."""
    w = int(np.ceil(extent[0] / PRIOR_RESOLUTION))
    h = int(np.ceil(extent[1] / PRIOR_RESOLUTION))
    img = Image.new("L", (w, h), 0)
    draw = ImageDraw.Draw(img)

    def px(coords):
        p = np.asarray(coords)
        return list(zip((p[:, 0] / PRIOR_RESOLUTION).tolist(), (h - p[:, 1] / PRIOR_RESOLUTION).tolist()))

    for scene_map in scene_maps:
        for name in ("drivable_area", "walkway"):
            for poly in scene_map.polygons[name]:
                draw.polygon(px(poly.exterior.coords), fill=255)
    return img
