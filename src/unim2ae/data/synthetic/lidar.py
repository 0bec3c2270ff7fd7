"""The spinning LiDAR: ray directions of one sweep and a ray-cast scan of the world.

The sensor frame is nuScenes LIDAR_TOP's (x right, y forward, z up for the rig's mounting); azimuth
is measured from the sensor's +x axis. A sweep is taken at one instant (no rolling motion within it).
Each point is ``(x, y, z, intensity, ring)`` float32 in the sensor frame; ``ring`` 0 is the lowest beam.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import torch

from unim2ae.data.synthetic.config import LidarConfig
from unim2ae.data.synthetic.materials import GROUND_REFLECT
from unim2ae.data.synthetic.raycast import GROUND, Primitives, cast, primitive_corners
from unim2ae.data.synthetic.world import World


def beam_elevations(cfg: LidarConfig) -> np.ndarray:
    """``(beams,)`` elevation angles in radians, lowest first."""
    return np.radians(np.linspace(cfg.elevation_min_deg, cfg.elevation_max_deg, cfg.beams))


@lru_cache(maxsize=4)
def lidar_rays(cfg: LidarConfig) -> torch.Tensor:
    """Unit directions ``(beams * azimuth_steps, 3)`` of one sweep, row-major (ray = beam * A + step)."""
    el = beam_elevations(cfg)[:, None]
    az = (2 * np.pi * np.arange(cfg.azimuth_steps) / cfg.azimuth_steps)[None]
    dirs = np.stack(np.broadcast_arrays(np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)), -1)
    return torch.from_numpy(dirs.reshape(-1, 3).astype(np.float32))


def lidar_rects(prims: Primitives, sensor2global: np.ndarray, cfg: LidarConfig) -> np.ndarray:
    """``(P, 4)`` ``[beam0, beam1, step0, step1)`` per primitive (steps wrap modulo azimuth_steps).

    Azimuth bounds come from the corners (exact for a convex body beside the spin axis); elevation
    bounds from the corners' heights over the nearest/farthest horizontal distance (conservative).
    """
    corners = primitive_corners(prims)
    if not len(corners):
        return np.zeros((0, 4), dtype=np.int64)
    pc = (corners - sensor2global[:3, 3]) @ sensor2global[:3, :3]
    centre = pc.mean(1)
    rad = np.linalg.norm(pc - centre[:, None], axis=2).max(1)
    rho = np.hypot(centre[:, 0], centre[:, 1])
    dmin, dmax = np.maximum(rho - rad, 0.0), rho + rad
    zmax, zmin = pc[..., 2].max(1), pc[..., 2].min(1)
    el_hi = np.where(zmax > 0, np.arctan2(zmax, dmin), np.arctan2(zmax, dmax))
    el_lo = np.where(zmin < 0, np.arctan2(zmin, dmin), np.arctan2(zmin, dmax))
    el = beam_elevations(cfg)
    b0 = np.searchsorted(el, el_lo - 1e-6, side="left")
    b1 = np.searchsorted(el, el_hi + 1e-6, side="right")
    a_c = np.arctan2(centre[:, 1], centre[:, 0])
    rel = np.mod(np.arctan2(pc[..., 1], pc[..., 0]) - a_c[:, None] + np.pi, 2 * np.pi) - np.pi
    amin, amax = rel.min(1), rel.max(1)
    steps = cfg.azimuth_steps
    step = 2 * np.pi / steps
    s0 = np.floor((a_c + amin) / step).astype(np.int64) - 1
    s1 = np.ceil((a_c + amax) / step).astype(np.int64) + 2
    full = (dmin <= 0) | (amax - amin > np.pi)
    s0 = np.where(full, 0, s0)
    s1 = np.where(full, steps, np.minimum(s1, s0 + steps))
    out = np.stack([b0, b1, s0, s1], 1).astype(np.int64)
    out[np.linalg.norm(centre, axis=1) - rad > cfg.max_range] = 0
    return out


@dataclass(frozen=True)
class LidarScan:
    """One sweep. ``points (P, 5)`` float32 sensor frame; ``body (P,)`` int64 (see world.py);
    ``prim (P,)`` int64 raycast primitive index; ``ray (P,)`` int64 index into the ray grid."""

    points: np.ndarray
    body: np.ndarray
    prim: np.ndarray
    ray: np.ndarray


def noise_rng(seed: int, scene: int, timestamp_us: int) -> np.random.Generator:
    """The range-noise generator of one sweep (a function of its identity, so a scan can be replayed)."""
    return np.random.default_rng([seed, scene, 23, timestamp_us])


def scan(world: World, sensor2global: np.ndarray, t: float, cfg: LidarConfig, rng: np.random.Generator) -> LidarScan:
    """Ray-cast one sweep of the LiDAR at pose ``sensor2global (4, 4)`` at scene time ``t``."""
    dirs_s = lidar_rays(cfg)
    prims = world.primitives_at(t)
    rects = lidar_rects(prims, sensor2global, cfg)
    hits = cast(dirs_s, (cfg.beams, cfg.azimuth_steps), rects, sensor2global, prims, cfg.max_range, wrap_cols=True,
                ground=world.surface())
    n = dirs_s.shape[0]
    beams, steps = cfg.beams, cfg.azimuth_steps
    # firing order: azimuth step major, beams within a step
    order = np.arange(n).reshape(beams, steps).T.reshape(-1)
    t_ray = hits.t.numpy()[order]
    prim = hits.prim.numpy()[order]
    noise = np.clip(rng.normal(0.0, cfg.range_noise_std, n), -cfg.range_noise_clip, cfg.range_noise_clip)
    # lost returns: a base rate growing with range (weak far echoes)
    keep = (
        rng.random(n)
        >= cfg.drop_prob + cfg.drop_far * np.minimum(np.nan_to_num(t_ray, posinf=0.0) / cfg.max_range, 1.0) ** 2
    )
    ok = np.isfinite(t_ray) & (t_ray >= cfg.min_range) & keep
    ray = order[ok]
    rng_m = (t_ray + noise)[ok]
    dirs = dirs_s.numpy()[ray].astype(np.float64)
    xyz = dirs * rng_m[:, None]
    prim = prim[ok]
    # intensity: material reflectivity, falling with incidence angle
    normal = hits.normal.numpy()[ray]
    wdir = hits.dirs.numpy()[ray]
    cos_inc = np.abs((normal * wdir).sum(1))
    reflect = np.where(prim >= 0, world.prim_reflect[np.maximum(prim, 0)], 0.0).astype(np.float32)
    g = prim == GROUND
    if g.any():
        hit = sensor2global[:3, 3] + wdir[g].astype(np.float64) * rng_m[g, None]
        reflect[g] = GROUND_REFLECT[world.ground.lookup(hit[:, 0], hit[:, 1])]
    intensity = np.clip(np.round(reflect * (0.35 + 0.65 * cos_inc)), 0, 255)
    ring = (ray // steps).astype(np.float32)
    points = np.concatenate([xyz, intensity[:, None], ring[:, None]], 1).astype(np.float32)
    return LidarScan(points=points, body=world.body_of(prim), prim=prim, ray=ray)
