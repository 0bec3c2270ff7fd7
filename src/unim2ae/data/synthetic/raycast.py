"""Vectorised ray casting against the world's primitives: the ground, yaw boxes, vertical cylinders.

All rays of one sensor frame share one origin, so casting is done in a world-aligned frame centred on
that origin (float32 stays exact to micrometres at hundreds of metres from the global origin).
Culling: each sensor bounds, per primitive, the rectangle of its ray grid that can hit it (the
camera projects the primitive's corners, clipped at the near plane; the LiDAR bounds azimuth and
elevation); only those (ray, primitive) pairs get the exact test. Cost follows the rays a primitive
covers, not rays x primitives.

The ground is the plane z = 0, or (:class:`RaisedGround`) that plane with flat slabs of one height over the
cells a mask marks (raised walkways), found by marching each ray between the slabs' top and the plane.

Primitive index convention: boxes are ``0..B-1``, cylinders ``B..B+C-1``; ``GROUND = -1``, ``MISS = -2``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch

GROUND = -1
MISS = -2
_EPS_T = 1e-4


@dataclass(frozen=True)
class Primitives:
    """The world's solid geometry at one instant, global frame, float64.

    Args:
        box_center (B, 3), box_half (B, 3) half extents along the box's (length, width, height) axes,
        box_yaw (B,) rotation about +z; cyl_center (C, 2) xy, cyl_radius (C,), cyl_z (C, 2) bottom/top.
    """

    box_center: np.ndarray
    box_half: np.ndarray
    box_yaw: np.ndarray
    cyl_center: np.ndarray
    cyl_radius: np.ndarray
    cyl_z: np.ndarray

    @property
    def num_boxes(self) -> int:
        return len(self.box_center)

    @property
    def num(self) -> int:
        return len(self.box_center) + len(self.cyl_center)


_EDGES = np.array([[0, 1], [2, 3], [4, 5], [6, 7], [0, 2], [1, 3], [4, 6], [5, 7], [0, 4], [1, 5], [2, 6], [3, 7]])


def primitive_corners(prims: Primitives) -> np.ndarray:
    """``(P, 8, 3)`` corners of every box and of every cylinder's bounding box (global frame).

    Corner ``k`` has signs ``(+-x, +-y, +-z)`` from the bits of ``k`` (bit 2: x, bit 1: y, bit 0: z).
    """
    signs = np.array([[(k >> 2) & 1, (k >> 1) & 1, k & 1] for k in range(8)], dtype=np.float64) * 2 - 1
    c, s = np.cos(prims.box_yaw), np.sin(prims.box_yaw)
    local = signs[None] * prims.box_half[:, None]  # (B, 8, 3)
    box = np.stack(
        [
            prims.box_center[:, None, 0] + c[:, None] * local[..., 0] - s[:, None] * local[..., 1],
            prims.box_center[:, None, 1] + s[:, None] * local[..., 0] + c[:, None] * local[..., 1],
            prims.box_center[:, None, 2] + local[..., 2],
        ],
        -1,
    )
    r = prims.cyl_radius[:, None]
    zmid = prims.cyl_z.mean(1)[:, None]
    zh = 0.5 * (prims.cyl_z[:, 1] - prims.cyl_z[:, 0])[:, None]
    cyl = np.stack(
        [
            prims.cyl_center[:, None, 0] + signs[None, :, 0] * r,
            prims.cyl_center[:, None, 1] + signs[None, :, 1] * r,
            zmid + signs[None, :, 2] * zh,
        ],
        -1,
    )
    return np.concatenate([box.reshape(-1, 8, 3), cyl.reshape(-1, 8, 3)], 0)


def clip_edges_near(pc: np.ndarray, near: float) -> tuple[np.ndarray, np.ndarray]:
    """Corners ``(P, 8, 3)`` (z = depth) -> points ``(P, 20, 3)`` of the box clipped to ``z >= near``.

    Returns the in-front corners plus every edge's crossing of the near plane, and a validity mask.
    """
    a, b = pc[:, _EDGES[:, 0]], pc[:, _EDGES[:, 1]]
    za, zb = a[..., 2], b[..., 2]
    cross = (za >= near) != (zb >= near)
    with np.errstate(divide="ignore", invalid="ignore"):
        alpha = np.where(cross, (near - za) / np.where(cross, zb - za, 1.0), 0.0)
    q = a + alpha[..., None] * (b - a)
    q[..., 2] = np.where(cross, near, q[..., 2])
    pts = np.concatenate([pc, q], 1)
    valid = np.concatenate([pc[..., 2] >= near, cross], 1)
    return pts, valid


@dataclass(frozen=True)
class RaisedGround:
    """The plane z = 0 with slabs ``height`` m high over the global ``(x, y)`` where ``raised(x, y)`` is true.

    ``raised`` maps arrays ``x, y (K,)`` to a bool ``(K,)`` mask; ``step`` (m) is the horizontal spacing at which
    a ray is sampled between the slabs' top and the plane (the mask's resolution: no slab narrower is skipped),
    at most ``max_samples`` per ray (a coarser step beyond: only far, grazing camera rays reach it).
    """

    height: float
    raised: Callable[[np.ndarray, np.ndarray], np.ndarray]
    step: float
    max_samples: int = 256
    refine: int = 10  # bisection steps on a slab's side: step / 2**refine

    def __post_init__(self):
        if not self.height > 0 or not self.step > 0 or self.max_samples < 1:
            raise ValueError(f"a raised ground needs height > 0, step > 0 and max_samples >= 1, got {self}")


def raised_ground_hits(
    origin: np.ndarray, dirs: np.ndarray, ground: RaisedGround, t_max: np.ndarray | float = np.inf
) -> tuple[np.ndarray, np.ndarray]:
    """Distance ``t (N,)`` (inf: no hit) and normal ``(N, 3)`` of unit rays ``dirs (N, 3)`` from ``origin (3,)``
    (global frame, float64) on a :class:`RaisedGround`; rays that reach the slabs' height only beyond ``t_max``
    (scalar or ``(N,)``: the range, or a nearer hit the caller has) are not traced (inf).

    A ray whose point at the slabs' height is raised hits a slab's top (normal +z). Otherwise it is sampled every
    ``step`` metres (horizontally) down to the plane; at the first raised sample it has entered a slab through its
    side, the crossing is refined by bisection and the normal is the mask's horizontal gradient there (pointing
    out of the slab; the ray's reverse where the gradient vanishes). A ray that meets no slab hits the plane.
    """
    origin = np.asarray(origin, dtype=np.float64)
    dirs = np.asarray(dirs, dtype=np.float64)
    n, h = len(dirs), float(ground.height)
    if origin[2] <= h:
        raise ValueError(f"a sensor at z = {origin[2]:.3f} m is not above the raised ground ({h} m)")
    t_out = np.full(n, np.inf)
    normal = np.zeros((n, 3))
    normal[:, 2] = 1.0
    down = dirs[:, 2] < -1e-9
    t_top = np.where(down, (h - origin[2]) / np.where(down, dirs[:, 2], -1.0), np.inf)
    idx = np.nonzero(down & (t_top < np.broadcast_to(t_max, (n,))))[0]
    d = dirs[idx]
    t_top, t_base = t_top[idx], -origin[2] / d[:, 2]
    intervals = np.clip(np.ceil((t_base - t_top) * np.hypot(d[:, 0], d[:, 1]) / ground.step), 1,
                        ground.max_samples).astype(np.int64)
    chunk = np.cumsum(intervals + 1) // _SAMPLES_PER_CHUNK  # bounded memory: about that many samples at a time
    for c in np.unique(chunk):
        rows = np.nonzero(chunk == c)[0]
        t_out[idx[rows]], normal[idx[rows]] = _slab_hits(origin, d[rows], t_top[rows], t_base[rows], intervals[rows],
                                                         ground)
    return t_out, normal


_SAMPLES_PER_CHUNK = 1 << 22


def _slab_hits(origin, d, t_top, t_base, intervals, ground: RaisedGround) -> tuple[np.ndarray, np.ndarray]:
    """:func:`raised_ground_hits` of ``K`` downward rays ``d (K, 3)`` sampled ``intervals + 1`` times each from
    ``t_top`` (the slabs' height) to ``t_base`` (the plane)."""
    count = intervals + 1  # samples k = 0 (the top plane) .. intervals (the base plane)
    ray = np.repeat(np.arange(len(d)), count)
    k = np.arange(int(count.sum())) - np.repeat(np.cumsum(count) - count, count)
    ts = t_top[ray] + (t_base - t_top)[ray] * (k / intervals[ray])

    def up(t, rows):
        p = origin[:2] + d[rows, :2] * t[:, None]
        return np.asarray(ground.raised(p[:, 0], p[:, 1]), dtype=bool)

    hit = up(ts, ray)
    first_ray, at = np.unique(ray[hit], return_index=True)  # the first raised sample of each ray that has one
    first_k = k[hit][at]
    t = t_base.copy()
    normal = np.zeros((len(d), 3))
    normal[:, 2] = 1.0
    t[first_ray[first_k == 0]] = t_top[first_ray[first_k == 0]]
    side = first_ray[first_k > 0]
    if len(side):
        kk = first_k[first_k > 0]
        lo = t_top[side] + (t_base - t_top)[side] * ((kk - 1) / intervals[side])
        hi = t_top[side] + (t_base - t_top)[side] * (kk / intervals[side])
        for _ in range(ground.refine):
            mid = 0.5 * (lo + hi)
            inside = up(mid, side)
            hi, lo = np.where(inside, mid, hi), np.where(inside, lo, mid)
        t[side] = hi
        p = origin[:2] + d[side, :2] * hi[:, None]
        e = 2.0 * ground.step
        gx = ground.raised(p[:, 0] - e, p[:, 1]).astype(np.float64) - ground.raised(p[:, 0] + e, p[:, 1])
        gy = ground.raised(p[:, 0], p[:, 1] - e).astype(np.float64) - ground.raised(p[:, 0], p[:, 1] + e)
        g = np.stack([gx, gy], 1)
        flat = np.hypot(gx, gy) < 0.5
        g[flat] = -d[side][flat, :2]
        g /= np.linalg.norm(g, axis=1, keepdims=True).clip(min=1e-12)
        normal[side] = np.concatenate([g, np.zeros((len(side), 1))], 1)
    return t, normal


@dataclass(frozen=True)
class Hits:
    """Nearest hit per ray (world-aligned frame; ``t`` is the distance along the unit ray).

    Args:
        t (N,) float32, inf where missed; prim (N,) int64 (GROUND, MISS or a primitive index);
        normal (N, 3) float32 world frame; local (N, 3) float32 pattern coordinates (box: hit / half
        extent in [-1, 1]; cylinder: (cos, sin) of the hit angle and height fraction); dirs (N, 3)
        world-frame ray directions; pair_ray, pair_prim (K,) every (ray, primitive) that intersects,
        occluded or not (for visibility fractions).
    """

    t: torch.Tensor
    prim: torch.Tensor
    normal: torch.Tensor
    local: torch.Tensor
    dirs: torch.Tensor
    pair_ray: torch.Tensor
    pair_prim: torch.Tensor


def _ray_box(d, c, h, yaw):
    """Rays from the origin with directions ``d (K, 3)`` vs yaw boxes centred at ``c (K, 3)``."""
    cs, sn = torch.cos(yaw), torch.sin(yaw)
    ox, oy, oz = -c[:, 0], -c[:, 1], -c[:, 2]
    lo = torch.stack([cs * ox + sn * oy, -sn * ox + cs * oy, oz], 1)
    ld = torch.stack([cs * d[:, 0] + sn * d[:, 1], -sn * d[:, 0] + cs * d[:, 1], d[:, 2]], 1)
    ld_safe = torch.where(ld.abs() < 1e-9, torch.full_like(ld, 1e-9), ld)
    inv = 1.0 / ld_safe
    t1 = (-h - lo) * inv
    t2 = (h - lo) * inv
    tnear, axis = torch.minimum(t1, t2).max(1)
    tfar = torch.maximum(t1, t2).min(1).values
    ok = (tnear <= tfar) & (tnear > _EPS_T)
    ln = torch.zeros_like(ld)
    ln.scatter_(1, axis[:, None], -torch.sign(ld_safe.gather(1, axis[:, None])))
    normal = torch.stack([cs * ln[:, 0] - sn * ln[:, 1], sn * ln[:, 0] + cs * ln[:, 1], ln[:, 2]], 1)
    local = ((lo + tnear[:, None] * ld) / h).clamp(-1, 1)
    return torch.where(ok, tnear, torch.full_like(tnear, np.inf)), normal, local


def _ray_cylinder(d, cxy, r, z):
    """Rays from the origin vs vertical capped cylinders (axis at ``cxy (K, 2)``, ``z (K, 2)``)."""
    ox, oy = -cxy[:, 0], -cxy[:, 1]
    dx, dy, dz = d[:, 0], d[:, 1], d[:, 2]
    a = dx * dx + dy * dy
    b = 2 * (ox * dx + oy * dy)
    cc = ox * ox + oy * oy - r * r
    disc = b * b - 4 * a * cc
    a_safe = a.clamp(min=1e-12)
    ts = (-b - torch.sqrt(disc.clamp(min=0))) / (2 * a_safe)
    zs = ts * dz
    inf = torch.full_like(ts, np.inf)
    side = torch.where((disc >= 0) & (a > 1e-12) & (ts > _EPS_T) & (zs >= z[:, 0]) & (zs <= z[:, 1]), ts, inf)
    dz_safe = torch.where(dz.abs() < 1e-9, torch.full_like(dz, 1e-9), dz)

    def cap(zc):
        tc = zc / dz_safe
        px, py = ox + tc * dx, oy + tc * dy
        return torch.where((tc > _EPS_T) & (px * px + py * py <= r * r), tc, inf)

    top, bottom = cap(z[:, 1]), cap(z[:, 0])
    t = torch.minimum(side, torch.minimum(top, bottom))
    px, py = ox + t * dx, oy + t * dy
    rad = torch.sqrt(px * px + py * py).clamp(min=1e-9)
    is_side = t == side
    nz = torch.where(t == top, 1.0, -1.0)
    normal = torch.stack(
        [torch.where(is_side, px / rad, 0.0), torch.where(is_side, py / rad, 0.0), torch.where(is_side, 0.0, nz)], 1
    )
    frac = ((t * dz - z[:, 0]) / (z[:, 1] - z[:, 0]).clamp(min=1e-9)).clamp(0, 1)
    local = torch.stack([px / rad, py / rad, torch.where(torch.isfinite(frac), frac, 0.0)], 1)
    return t, normal, local


def cast(
    dirs: torch.Tensor,
    grid_shape: tuple[int, int],
    rects: np.ndarray,
    sensor2global: np.ndarray,
    prims: Primitives,
    max_range: float,
    wrap_cols: bool = False,
    ground: RaisedGround | None = None,
) -> Hits:
    """Nearest hit of every ray of a sensor at ``sensor2global (4, 4)`` in the world ``prims``.

    Args:
        dirs (N, 3) float32 unit directions in the sensor frame, ``N = H * W`` row-major for
        ``grid_shape = (H, W)``; rects (P, 4) int64 ``[row0, row1, col0, col1)`` per primitive: the
        only rays that can hit it (a conservative bound the sensor computes; ``col`` wraps modulo W
        when ``wrap_cols``). Hits beyond ``max_range`` are misses. The ground is the plane z = 0, or ``ground``.
    """
    h, w = grid_shape
    rot = torch.from_numpy(np.asarray(sensor2global[:3, :3], dtype=np.float32))
    origin = np.asarray(sensor2global[:3, 3], dtype=np.float64)
    dirs = dirs @ rot.T  # (N, 3) world-aligned
    n = dirs.shape[0]
    t_best = torch.full((n,), np.inf)
    prim_best = torch.full((n,), MISS, dtype=torch.int64)
    normal = torch.zeros((n, 3))
    local = torch.zeros((n, 3))
    pair_ray = torch.zeros(0, dtype=torch.int64)
    pair_prim = torch.zeros(0, dtype=torch.int64)

    rects = torch.from_numpy(np.asarray(rects, dtype=np.int64).reshape(-1, 4))
    rh = (rects[:, 1] - rects[:, 0]).clamp(min=0)
    rw = (rects[:, 3] - rects[:, 2]).clamp(min=0, max=w)
    counts = rh * rw
    if prims.num and int(counts.sum()):
        pid = torch.repeat_interleave(torch.arange(len(rects)), counts)
        starts = torch.cumsum(counts, 0) - counts
        loc = torch.arange(int(counts.sum())) - starts[pid]
        width = rw[pid]
        row = rects[pid, 0] + loc // width
        col = rects[pid, 2] + loc % width
        if wrap_cols:
            col = col % w
        ray, prim = row * w + col, pid
        nb = prims.num_boxes
        t_pair = torch.full(ray.shape, np.inf)
        n_pair = torch.zeros((len(ray), 3))
        l_pair = torch.zeros((len(ray), 3))
        isb = prim < nb
        if isb.any():
            pb = prim[isb]
            t_b, n_b, l_b = _ray_box(
                dirs[ray[isb]],
                torch.from_numpy((prims.box_center - origin).astype(np.float32))[pb],
                torch.from_numpy(prims.box_half.astype(np.float32))[pb],
                torch.from_numpy(prims.box_yaw.astype(np.float32))[pb],
            )
            t_pair[isb], n_pair[isb], l_pair[isb] = t_b, n_b, l_b
        isc = ~isb
        if isc.any():
            pc = prim[isc] - nb
            cxy = torch.from_numpy((prims.cyl_center - origin[:2]).astype(np.float32))[pc]
            cz = torch.from_numpy((prims.cyl_z - origin[2]).astype(np.float32))[pc]
            rr = torch.from_numpy(prims.cyl_radius.astype(np.float32))[pc]
            t_c, n_c, l_c = _ray_cylinder(dirs[ray[isc]], cxy, rr, cz)
            t_pair[isc], n_pair[isc], l_pair[isc] = t_c, n_c, l_c
        hit = torch.isfinite(t_pair)
        ray, prim, t_pair, n_pair, l_pair = ray[hit], prim[hit], t_pair[hit], n_pair[hit], l_pair[hit]
        pair_ray, pair_prim = ray, prim
        if len(ray):
            t_best.scatter_reduce_(0, ray, t_pair, reduce="amin")
            win = t_pair == t_best[ray]
            big = len(ray)
            best_pair = torch.full((n,), big, dtype=torch.int64)
            best_pair.scatter_reduce_(0, ray[win], torch.arange(big)[win], reduce="amin")
            has = best_pair < big
            bp = best_pair[has]
            prim_best[has] = prim[bp]
            normal[has] = n_pair[bp]
            local[has] = l_pair[bp]

    if ground is None:  # the ground plane z = 0
        oz = float(origin[2])
        dz = dirs[:, 2]
        t_g = torch.where(dz < -1e-9, -oz / dz.clamp(max=-1e-9), torch.full_like(dz, np.inf))
        n_g = torch.tensor([0.0, 0.0, 1.0]).expand(n, 3)
    else:
        t64, n64 = raised_ground_hits(origin, dirs.numpy(), ground, np.minimum(t_best.numpy(), max_range))
        t_g, n_g = torch.from_numpy(t64.astype(np.float32)), torch.from_numpy(n64.astype(np.float32))
    g = t_g < t_best
    t_best = torch.where(g, t_g, t_best)
    prim_best = torch.where(g, torch.full_like(prim_best, GROUND), prim_best)
    normal[g] = n_g[g]
    local[g] = 0.0
    far = t_best > max_range
    t_best = torch.where(far, torch.full_like(t_best, np.inf), t_best)
    prim_best = torch.where(far, torch.full_like(prim_best, MISS), prim_best)
    return Hits(t=t_best, prim=prim_best, normal=normal, local=local, dirs=dirs, pair_ray=pair_ray, pair_prim=pair_prim)
