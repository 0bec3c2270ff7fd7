"""Sun shadows on the ground: every primitive's shadow polygon, rasterised around a camera per frame.

A point ``p`` casts its shadow at ``p_xy - p_z * sun_xy / sun_z`` (``sun`` points towards the sun).
A box's shadow is the convex hull of its projected corners; a vertical cylinder's is its projected
axis buffered by the radius. Only the ground is shadowed (object surfaces keep Lambert shading).
"""

from __future__ import annotations

import numpy as np
from PIL import Image, ImageDraw
from shapely.geometry import LineString, MultiPoint

from unim2ae.data.synthetic.raycast import Primitives, primitive_corners

SHADOW_RES = 0.05  # metres per cell of the per-frame shadow raster
SHADOW_RANGE = 60.0  # metres around the camera where ground shadows are drawn


def shadow_polygons(prims: Primitives, sun: np.ndarray, index: np.ndarray | None = None) -> list[np.ndarray]:
    """Ground shadow outlines ``(K, 2)`` of the primitives ``index`` (all when None)."""
    off = np.asarray(sun[:2], dtype=np.float64) / max(float(sun[2]), 1e-3)
    idx = np.arange(prims.num) if index is None else np.asarray(index)
    corners = primitive_corners(prims)
    nb = prims.num_boxes
    out = []
    for p in idx.tolist():
        if p < nb:
            c = corners[p]
            xy = c[:, :2] - c[:, 2:3] * off
            hull = MultiPoint([tuple(q) for q in xy]).convex_hull
        else:
            j = p - nb
            cx, cy = prims.cyl_center[j]
            z0, z1 = prims.cyl_z[j]
            a, b = (cx - z0 * off[0], cy - z0 * off[1]), (cx - z1 * off[0], cy - z1 * off[1])
            hull = LineString([a, b]).buffer(float(prims.cyl_radius[j]), quad_segs=4)
        if hull.geom_type == "Polygon" and hull.area > 1e-6:
            out.append(np.asarray(hull.exterior.coords))
    return out


def shadow_lookup(polygons: list[np.ndarray], x: np.ndarray, y: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """``(N,)`` bool: ground points ``(x, y)`` inside any shadow, within ``SHADOW_RANGE`` of ``centre``."""
    inside = np.zeros(len(x), dtype=bool)
    near = (np.abs(x - centre[0]) < SHADOW_RANGE) & (np.abs(y - centre[1]) < SHADOW_RANGE)
    if not near.any() or not polygons:
        return inside
    x0, y0 = centre[0] - SHADOW_RANGE, centre[1] - SHADOW_RANGE
    n = int(np.ceil(2 * SHADOW_RANGE / SHADOW_RES))
    img = Image.new("L", (n, n), 0)
    draw = ImageDraw.Draw(img)
    for poly in polygons:
        lo, hi = poly.min(0), poly.max(0)
        if hi[0] < x0 or hi[1] < y0 or lo[0] > x0 + 2 * SHADOW_RANGE or lo[1] > y0 + 2 * SHADOW_RANGE:
            continue
        draw.polygon(
            list(zip(((poly[:, 0] - x0) / SHADOW_RES).tolist(), ((poly[:, 1] - y0) / SHADOW_RES).tolist())), fill=1
        )
    mask = np.asarray(img, dtype=bool)
    col = np.clip(((x[near] - x0) / SHADOW_RES).astype(np.int64), 0, n - 1)
    row = np.clip(((y[near] - y0) / SHADOW_RES).astype(np.int64), 0, n - 1)
    inside[near] = mask[row, col]
    return inside
