"""Pinhole camera renderer: ray casting the world with materials, simple shading, sky and haze.

Besides the RGB image it returns a depth buffer (metres along the optical axis) and an object-id
buffer (body ids, see world.py), so tests can check the cameras see what the LiDAR hits.
Pixel ``(u, v)`` covers ``[u, u + 1) x [v, v + 1)`` in the intrinsics' coordinates; its ray goes
through the pixel centre.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import torch

from unim2ae.data.synthetic.materials import (
    CARPARK,
    ROAD,
    SIDEWALK,
    TERRAIN,
    pattern_colour,
    value_noise,
)
from unim2ae.data.synthetic.raycast import GROUND, MISS, Hits, Primitives, cast, clip_edges_near, primitive_corners
from unim2ae.data.synthetic.shadows import shadow_lookup
from unim2ae.data.synthetic.world import World


@dataclass(frozen=True)
class CameraFrame:
    """``rgb (H, W, 3)`` uint8, ``depth (H, W)`` float32 (inf = sky), ``body (H, W)`` int32 ids."""

    rgb: np.ndarray
    depth: np.ndarray
    body: np.ndarray
    silhouette: dict[int, int]  # body -> pixels where any of its primitives is hit (occluded or not)


AMBIENT = 0.55  # light where the sun does not reach (shadowed ground, faces turned away)
NEAR = 0.05  # metres; the near plane used to clip primitives when bounding their pixels


@lru_cache(maxsize=16)
def _camera_rays(k: tuple[float, ...], width: int, height: int) -> tuple[torch.Tensor, np.ndarray]:
    fx, cx, fy, cy = k
    u, v = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
    d = np.stack([(u - cx) / fx, (v - cy) / fy, np.ones_like(u)], -1)
    norm = np.linalg.norm(d, axis=-1, keepdims=True)
    d = (d / norm).reshape(-1, 3)
    return torch.from_numpy(d.astype(np.float32)), (1.0 / norm[..., 0]).astype(np.float32)


def camera_rays(intrinsics: np.ndarray, image_size: tuple[int, int]) -> tuple[torch.Tensor, np.ndarray]:
    """Unit ray directions ``(H*W, 3)`` in the camera frame and the ``(H, W)`` distance -> depth factor."""
    k = (float(intrinsics[0, 0]), float(intrinsics[0, 2]), float(intrinsics[1, 1]), float(intrinsics[1, 2]))
    return _camera_rays(k, int(image_size[0]), int(image_size[1]))


def camera_rects(
    prims: Primitives, cam2global: np.ndarray, intrinsics: np.ndarray, image_size: tuple[int, int], far: float
) -> np.ndarray:
    """``(P, 4)`` pixel rectangles ``[row0, row1, col0, col1)`` that can see each primitive.

    The primitive's corners, clipped at the near plane, are projected; their bounding box (plus one
    pixel) contains the projection of the convex primitive.
    """
    w, h = image_size
    corners = primitive_corners(prims)
    if not len(corners):
        return np.zeros((0, 4), dtype=np.int64)
    pc = (corners - cam2global[:3, 3]) @ cam2global[:3, :3]
    pts, valid = clip_edges_near(pc, NEAR)
    z = np.where(valid, pts[..., 2], 1.0)
    u = np.clip(intrinsics[0, 0] * pts[..., 0] / z + intrinsics[0, 2], -1e6, 1e6)
    v = np.clip(intrinsics[1, 1] * pts[..., 1] / z + intrinsics[1, 2], -1e6, 1e6)
    umin, umax = np.where(valid, u, np.inf).min(1), np.where(valid, u, -np.inf).max(1)
    vmin, vmax = np.where(valid, v, np.inf).min(1), np.where(valid, v, -np.inf).max(1)
    ok = valid.any(1) & (
        np.linalg.norm(pc.mean(1), axis=1) - np.linalg.norm(pc - pc.mean(1, keepdims=True), axis=2).max(1) < far
    )
    umin, umax, vmin, vmax = (np.where(ok, a, 0.0) for a in (umin, umax, vmin, vmax))
    c0 = np.clip(np.floor(umin - 0.5) - 1, 0, w)
    c1 = np.clip(np.floor(umax - 0.5) + 2, 0, w)
    r0 = np.clip(np.floor(vmin - 0.5) - 1, 0, h)
    r1 = np.clip(np.floor(vmax - 0.5) + 2, 0, h)
    rects = np.stack([r0, r1, c0, c1], 1).astype(np.int64)
    rects[~ok] = 0
    return rects


def _shade(
    world: World, hits: Hits, origin: np.ndarray, prims_half: np.ndarray, shadows: list[np.ndarray]
) -> np.ndarray:
    """Linear RGB ``(N, 3)`` of every ray."""
    pal = world.palette
    t = hits.t.numpy()
    prim = hits.prim.numpy()
    dirs = hits.dirs.numpy()
    normal = hits.normal.numpy()
    n = len(t)
    rgb = np.zeros((n, 3), dtype=np.float32)
    sky = prim == MISS
    up = np.clip(dirs[sky, 2], 0, 1)[:, None]
    rgb[sky] = (1 - up**0.6) * pal.sky_horizon + up**0.6 * pal.sky_zenith
    sun = pal.sun.astype(np.float32)
    light = AMBIENT + (1 - AMBIENT) * np.clip(normal @ sun, 0, 1)

    g = prim == GROUND
    if g.any():
        p = origin + dirs[g].astype(np.float64) * t[g, None]
        mat = world.ground.lookup(p[:, 0], p[:, 1])
        col = pal.ground[mat].copy()
        fine = value_noise(p[:, 0], p[:, 1], 0.35, 1)
        coarse = value_noise(p[:, 0], p[:, 1], 4.0, 2)
        rough = np.isin(mat, (ROAD, CARPARK, TERRAIN))
        col *= np.where(rough, 0.8 + 0.25 * fine + 0.15 * coarse, 0.95 + 0.08 * fine)[:, None]
        tiles = (mat == SIDEWALK) & ((np.mod(p[:, 0], 1.2) < 0.05) | (np.mod(p[:, 1], 1.2) < 0.05))
        col[tiles] *= 0.8
        in_shadow = shadow_lookup(shadows, p[:, 0], p[:, 1], origin)
        rgb[g] = col * np.where(in_shadow, AMBIENT, light[g])[:, None]
    o = prim >= 0
    if o.any():
        pi = prim[o]
        col, glass = pattern_colour(
            world.prim_pattern[pi], hits.local.numpy()[o], prims_half[pi], world.prim_color[pi], world.prim_body[pi]
        )
        shade = light[o].copy()
        # glass reflects the sky a little
        shade[glass] = 0.8 + 0.2 * np.clip(normal[o][glass] @ sun, 0, 1)
        rgb[o] = col * shade[:, None]
    hit = ~sky
    fog = (1 - np.exp(-t[hit] / pal.haze)).astype(np.float32)[:, None]
    rgb[hit] = rgb[hit] * (1 - fog) + pal.sky_horizon * fog
    return rgb


def render(
    world: World, cam2global: np.ndarray, intrinsics: np.ndarray, image_size: tuple[int, int], t: float, far: float
) -> CameraFrame:
    """Render the world at scene time ``t`` from a camera at ``cam2global (4, 4)`` (x right, y down, z forward)."""
    w, h = image_size
    dirs, depth_scale = camera_rays(intrinsics, image_size)
    prims = world.primitives_at(t)
    rects = camera_rects(prims, cam2global, intrinsics, image_size, far)
    hits = cast(dirs, (h, w), rects, cam2global, prims, far, ground=world.surface())
    cyl_half = np.stack([prims.cyl_radius, prims.cyl_radius, 0.5 * (prims.cyl_z[:, 1] - prims.cyl_z[:, 0])], 1)
    prims_half = np.concatenate([prims.box_half, cyl_half.reshape(-1, 3)]).astype(np.float32)
    rgb = _shade(world, hits, np.asarray(cam2global[:3, 3], dtype=np.float64), prims_half, world.shadow_polygons(prims))
    srgb = np.clip(rgb, 0, 1) ** (1 / 1.1)
    image = np.round(srgb * 255).astype(np.uint8).reshape(h, w, 3)
    depth = (hits.t.numpy() * depth_scale.reshape(-1)).reshape(h, w).astype(np.float32)
    body = world.body_of(hits.prim.numpy()).reshape(h, w).astype(np.int32)
    silhouette: dict[int, int] = {}
    if len(hits.pair_ray):
        key = np.unique(world.prim_body[hits.pair_prim.numpy()] * (w * h) + hits.pair_ray.numpy())
        bodies, counts = np.unique(key // (w * h), return_counts=True)
        silhouette = {int(b): int(c) for b, c in zip(bodies.tolist(), counts.tolist())}
    return CameraFrame(rgb=image, depth=depth, body=body, silhouette=silhouette)
