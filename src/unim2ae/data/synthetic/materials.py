"""Surface materials: the painted ground raster, colour palettes, LiDAR reflectivity, texture patterns.

Both sensors read the same material: the camera turns it into a colour, the LiDAR into an intensity.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from PIL import Image, ImageDraw

from unim2ae.data.synthetic.maps import SceneMap

# ground materials
TERRAIN, ROAD, SIDEWALK, MARK_WHITE, MARK_YELLOW, CROSSWALK, STOP_LINE, CARPARK = range(8)
GROUND_REFLECT = np.array([14.0, 7.0, 22.0, 90.0, 70.0, 95.0, 95.0, 9.0], dtype=np.float32)

# primitive texture patterns
PLAIN, FACADE, CABIN, BUS, STRIPES, CONE, FOLIAGE, WHEEL = range(8)
GLASS_REFLECT = 4.0


def hash01(ix: np.ndarray, iy: np.ndarray, salt: int) -> np.ndarray:
    """Deterministic integer-lattice hash -> float32 in [0, 1)."""
    h = (ix.astype(np.int64) * 73856093) ^ (iy.astype(np.int64) * 19349663) ^ (salt * 83492791)
    h = h & 0xFFFFFFFF
    h = ((h >> 16) ^ h) * 0x45D9F3B & 0xFFFFFFFF
    h = ((h >> 16) ^ h) * 0x45D9F3B & 0xFFFFFFFF
    h = (h >> 16) ^ h
    return (h & 0xFFFFFF).astype(np.float32) / np.float32(1 << 24)


def value_noise(x: np.ndarray, y: np.ndarray, scale: float, salt: int) -> np.ndarray:
    """Smooth lattice noise in [0, 1) with cells of ``scale`` metres."""
    u, v = x / scale, y / scale
    i, j = np.floor(u), np.floor(v)
    fu, fv = (u - i).astype(np.float32), (v - j).astype(np.float32)
    fu, fv = fu * fu * (3 - 2 * fu), fv * fv * (3 - 2 * fv)
    a, b = hash01(i, j, salt), hash01(i + 1, j, salt)
    c, d = hash01(i, j + 1, salt), hash01(i + 1, j + 1, salt)
    return (a * (1 - fu) + b * fu) * (1 - fv) + (c * (1 - fu) + d * fu) * fv


@dataclass(frozen=True)
class GroundRaster:
    """Ground material per cell: ``material[row, col]`` covers ``x0 + col*res``, ``y0 + row*res``."""

    material: np.ndarray  # (H, W) uint8
    x0: float
    y0: float
    res: float

    def lookup(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        col = np.floor((x - self.x0) / self.res).astype(np.int64)
        row = np.floor((y - self.y0) / self.res).astype(np.int64)
        h, w = self.material.shape
        ok = (col >= 0) & (col < w) & (row >= 0) & (row < h)
        out = np.full(np.shape(x), TERRAIN, dtype=np.uint8)
        out[ok] = self.material[row[ok], col[ok]]
        return out


def paint_ground(scene_map: SceneMap, bounds: tuple[float, float, float, float], res: float) -> GroundRaster:
    """Paint the map's areas and markings into a material raster over ``bounds = (x0, y0, x1, y1)``."""
    x0, y0, x1, y1 = bounds
    w, h = int(np.ceil((x1 - x0) / res)), int(np.ceil((y1 - y0) / res))
    img = Image.new("L", (w, h), TERRAIN)
    draw = ImageDraw.Draw(img)

    def px(coords):
        p = np.asarray(coords)
        return list(zip(((p[:, 0] - x0) / res).tolist(), ((p[:, 1] - y0) / res).tolist()))

    def line(geom, value, width_m, dash=None):
        pts = np.asarray(geom.coords)
        if dash is None:
            draw.line(px(pts), fill=value, width=max(1, int(round(width_m / res))))
            return
        on, off = dash
        length = geom.length
        s = 0.0
        while s < length:
            seg = [geom.interpolate(t) for t in np.linspace(s, min(s + on, length), 4)]
            draw.line(px([(q.x, q.y) for q in seg]), fill=value, width=max(1, int(round(width_m / res))))
            s += on + off

    for poly in scene_map.polygons["walkway"]:
        draw.polygon(px(poly.exterior.coords), fill=SIDEWALK)
    for poly in scene_map.polygons["drivable_area"]:
        draw.polygon(px(poly.exterior.coords), fill=ROAD)
        for ring in poly.interiors:
            draw.polygon(px(ring.coords), fill=TERRAIN)
    for poly in scene_map.polygons["carpark_area"]:
        draw.polygon(px(poly.exterior.coords), fill=CARPARK)
    for geom in scene_map.stall_lines + scene_map.edge_lines:
        line(geom, MARK_WHITE, 0.12)
    for geom in scene_map.dashed:
        line(geom, MARK_WHITE, 0.15, dash=(3.0, 6.0))
    for geom in scene_map.lines["road_divider"]:
        line(geom, MARK_YELLOW, 0.3)
    for poly in scene_map.stripes:
        draw.polygon(px(poly.exterior.coords), fill=CROSSWALK)
    for poly in scene_map.polygons["stop_line"]:
        draw.polygon(px(poly.exterior.coords), fill=STOP_LINE)
    return GroundRaster(np.asarray(img, dtype=np.uint8), float(x0), float(y0), float(res))


@dataclass(frozen=True)
class Palette:
    """Per-scene colours (linear RGB in [0, 1]) and lighting."""

    ground: np.ndarray  # (8, 3) per ground material
    sky_horizon: np.ndarray  # (3,)
    sky_zenith: np.ndarray  # (3,)
    sun: np.ndarray  # (3,) unit vector towards the sun
    haze: float  # metres; visibility distance of the haze


def make_palette(rng: np.random.Generator) -> Palette:
    grass = np.array([0.30, 0.42, 0.20]) if rng.random() < 0.6 else np.array([0.46, 0.39, 0.29])
    asphalt = np.full(3, rng.uniform(0.20, 0.30)) + rng.uniform(-0.015, 0.015, 3)
    walk = np.full(3, rng.uniform(0.55, 0.70)) + np.array([0.02, 0.01, -0.02])
    ground = np.stack(
        [
            grass * rng.uniform(0.85, 1.15),
            asphalt,
            walk,
            np.array([0.92, 0.92, 0.90]),
            np.array([0.88, 0.72, 0.18]),
            np.array([0.93, 0.93, 0.92]),
            np.array([0.93, 0.93, 0.92]),
            asphalt * 0.85,
        ]
    )
    overcast = rng.random() < 0.35
    horizon = np.array([0.80, 0.82, 0.84]) if overcast else np.array([0.72, 0.80, 0.90])
    zenith = np.array([0.62, 0.64, 0.68]) if overcast else np.array([0.30, 0.50, 0.85])
    el, az = np.radians(rng.uniform(25, 65)), rng.uniform(-np.pi, np.pi)
    sun = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    return Palette(ground.astype(np.float32), horizon, zenith, sun, float(rng.uniform(250.0, 700.0)))


def pattern_colour(
    pattern: np.ndarray, local: np.ndarray, half: np.ndarray, base: np.ndarray, salt: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Colour ``(N, 3)`` and glass mask ``(N,)`` of primitive surface points.

    Args:
        pattern (N,) texture id; local (N, 3) box-normalised hit point (see raycast.Hits.local);
        half (N, 3) box half extents (cylinders: radius, radius, half height); base (N, 3) colour;
        salt (N,) int per primitive, varies windows between buildings.
    """
    col = base.copy()
    glass = np.zeros(len(pattern), dtype=bool)
    if not len(pattern):
        return col, glass
    lx, ly, lz = local[:, 0], local[:, 1], local[:, 2]
    z = (lz + 1) * half[:, 2]  # height above the primitive's bottom
    on_x = np.abs(lx) > 0.999
    on_y = np.abs(ly) > 0.999
    side = (on_x | on_y) & (np.abs(lz) < 0.999)
    along = np.where(on_x, ly * half[:, 1], lx * half[:, 0])

    m = pattern == FACADE
    if m.any():
        u, v = along[m] / 3.0, z[m] / 3.2
        win = side[m] & (np.mod(u, 1) > 0.22) & (np.mod(u, 1) < 0.78) & (np.mod(v, 1) > 0.3) & (np.mod(v, 1) < 0.8)
        win &= z[m] > 1.0
        lit = hash01(np.floor(u), np.floor(v) + 97 * salt[m], 3)
        glass_col = np.stack([0.20 + 0.5 * (lit > 0.85), 0.25 + 0.4 * (lit > 0.85), 0.32 + 0.1 * lit], 1)
        col[m] = np.where(win[:, None], glass_col, col[m] * (0.9 + 0.1 * hash01(np.floor(v), salt[m], 5))[:, None])
        glass[np.flatnonzero(m)[win]] = True
    m = pattern == CABIN
    if m.any():
        frac = (lz[m] + 1) / 2
        win = side[m] & (frac > 0.15) & (frac < 0.92)
        col[m] = np.where(win[:, None], np.array([0.08, 0.10, 0.13]), col[m])
        glass[np.flatnonzero(m)[win]] = True
    m = pattern == BUS
    if m.any():
        frac = (lz[m] + 1) / 2
        win = side[m] & (frac > 0.55) & (frac < 0.88) & (np.mod(along[m] / 1.6, 1) > 0.1)
        col[m] = np.where(win[:, None], np.array([0.10, 0.12, 0.15]), col[m])
        glass[np.flatnonzero(m)[win]] = True
    m = pattern == STRIPES
    if m.any():
        band = np.mod((lx[m] * half[m, 0] + z[m]) / 0.5, 2.0) < 1.0
        col[m] = np.where(band[:, None], np.array([0.85, 0.12, 0.10]), np.array([0.92, 0.92, 0.90]))
    m = pattern == CONE
    if m.any():
        frac = lz[m]  # cylinders store the height fraction in local z
        band = (frac > 0.45) & (frac < 0.7)
        col[m] = np.where(band[:, None], np.array([0.95, 0.95, 0.95]), col[m])
    m = pattern == FOLIAGE
    if m.any():
        ang = np.arctan2(ly[m], lx[m])
        n = hash01(np.floor(ang * 6), np.floor(lz[m] * 14) + 31 * salt[m], 9)
        col[m] = col[m] * (0.75 + 0.45 * n)[:, None]
    return col, glass
