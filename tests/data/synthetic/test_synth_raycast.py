"""Ray casting against boxes, cylinders and the ground: brute force, culling, corner clipping."""

from __future__ import annotations

import numpy as np
import torch

from unim2ae.data.synthetic.camera import camera_rays, camera_rects
from unim2ae.data.synthetic.config import LidarConfig
from unim2ae.data.synthetic.lidar import lidar_rays, lidar_rects
from unim2ae.data.synthetic.placement import build_world
from unim2ae.data.synthetic.raycast import GROUND, MISS, Primitives, cast, primitive_corners
from unim2ae.data.synthetic.rig import CAMERAS, LIDAR
from unim2ae.geometry.transforms import rigid_matrix


def _prims(boxes=(), cyls=()) -> Primitives:
    b = np.array(boxes, dtype=np.float64).reshape(-1, 7)
    c = np.array(cyls, dtype=np.float64).reshape(-1, 5)
    return Primitives(b[:, :3], b[:, 3:6], b[:, 6], c[:, :2], c[:, 2], c[:, 3:5])


def _inside(prims: Primitives, p: np.ndarray) -> np.ndarray:
    """(K, P) point-in-primitive by direct coordinate checks (the brute-force reference)."""
    out = []
    for c, h, yaw in zip(prims.box_center, prims.box_half, prims.box_yaw):
        d = p - c
        lx = np.cos(yaw) * d[:, 0] + np.sin(yaw) * d[:, 1]
        ly = -np.sin(yaw) * d[:, 0] + np.cos(yaw) * d[:, 1]
        out.append((np.abs(lx) <= h[0]) & (np.abs(ly) <= h[1]) & (np.abs(d[:, 2]) <= h[2]))
    for c, r, z in zip(prims.cyl_center, prims.cyl_radius, prims.cyl_z):
        out.append((np.hypot(p[:, 0] - c[0], p[:, 1] - c[1]) <= r) & (p[:, 2] >= z[0]) & (p[:, 2] <= z[1]))
    return np.stack(out, 1)


def _full_rects(prims: Primitives, h: int, w: int) -> np.ndarray:
    return np.tile(np.array([[0, h, 0, w]]), (prims.num, 1))


def test_cast_matches_ray_marching():
    """First hit distance equals the first inside sample of a fine march along each ray."""
    rng = np.random.default_rng(0)
    prims = _prims(
        boxes=[(6, 1, 1.0, 1.5, 0.8, 1.0, 0.4), (3, -4, 0.5, 0.5, 2.0, 0.5, -1.1)],
        cyls=[(-5, 2, 0.6, 0.0, 3.0), (0, 7, 1.5, 2.0, 3.0)],
    )
    origin = np.array([0.0, 0.0, 1.7])
    dirs = rng.normal(size=(400, 3))
    dirs[:, 2] = np.abs(dirs[:, 2]) * -0.3
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    s2g = np.eye(4)
    s2g[:3, 3] = origin
    hits = cast(torch.from_numpy(dirs.astype(np.float32)), (1, 400), _full_rects(prims, 1, 400), s2g, prims, 50.0)
    ts = np.arange(0.0, 50.0, 0.002)
    for i in range(len(dirs)):
        p = origin + ts[:, None] * dirs[i]
        inside = _inside(prims, p).any(1) | (p[:, 2] <= 0)
        first = ts[np.argmax(inside)] if inside.any() else np.inf
        got = float(hits.t[i])
        if np.isinf(first):
            assert hits.prim[i] == MISS
        else:
            assert abs(got - first) < 0.003, (i, got, first)
        if hits.prim[i] == GROUND:
            assert abs(origin[2] + got * dirs[i, 2]) < 1e-4


def test_normals_are_unit_and_face_the_ray():
    prims = _prims(boxes=[(5, 0, 1, 1, 1, 1, 0.3)], cyls=[(0, 5, 0.5, 0, 2)])
    dirs, _ = camera_rays(np.array([[50.0, 0, 32], [0, 50, 32], [0, 0, 1]]), (64, 64))
    for yaw in (0.0, np.pi / 2, 2.0):
        s2g = rigid_matrix([0, 0, 1.0], [np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)]) @ rigid_matrix(
            [0, 0, 0], [0.5, -0.5, 0.5, -0.5]
        )
        hits = cast(dirs, (64, 64), _full_rects(prims, 64, 64), s2g, prims, 100.0)
        hit = hits.prim != MISS
        n = hits.normal[hit]
        assert torch.allclose(n.norm(dim=1), torch.ones(len(n)), atol=1e-5)
        assert ((n * hits.dirs[hit]).sum(1) < 1e-6).all()


def _culling_agrees(hits_fast, hits_full):
    assert torch.equal(hits_fast.prim, hits_full.prim)
    ok = torch.isfinite(hits_full.t)
    assert torch.equal(hits_fast.t[ok], hits_full.t[ok])


def test_camera_and_lidar_culling_is_conservative(synth_cfg):
    """The per-primitive ray rectangles never drop a hit: same result as testing every ray."""
    world = build_world(synth_cfg, 0)
    t = 0.3
    prims = world.primitives_at(t)
    x, y, yaw = world.ego_pose(t)
    e2g = rigid_matrix([float(x), float(y), 0.0], [np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)])
    size = (48, 27)
    for cam in CAMERAS:
        k = cam.intrinsics(size)
        c2g = e2g @ cam.sensor2ego()
        dirs, _ = camera_rays(k, size)
        fast = cast(dirs, (27, 48), camera_rects(prims, c2g, k, size, 250.0), c2g, prims, 250.0)
        full = cast(dirs, (27, 48), _full_rects(prims, 27, 48), c2g, prims, 250.0)
        _culling_agrees(fast, full)
    cfg = LidarConfig(azimuth_steps=90)
    s2g = e2g @ LIDAR.sensor2ego()
    dirs = lidar_rays(cfg)
    shape = (cfg.beams, cfg.azimuth_steps)
    fast = cast(dirs, shape, lidar_rects(prims, s2g, cfg), s2g, prims, cfg.max_range, wrap_cols=True)
    full = cast(dirs, shape, _full_rects(prims, *shape), s2g, prims, cfg.max_range)
    _culling_agrees(fast, full)
    assert (fast.prim >= 0).sum() > 100  # the scan does hit structure and objects


def test_corners_enclose_primitives():
    prims = _prims(boxes=[(1, 2, 3, 1, 2, 0.5, 0.7)], cyls=[(4, 5, 0.3, 1.0, 2.0)])
    corners = primitive_corners(prims)
    assert corners.shape == (2, 8, 3)
    d = corners[0] - prims.box_center[0]
    yaw = prims.box_yaw[0]
    local = np.stack(
        [np.cos(yaw) * d[:, 0] + np.sin(yaw) * d[:, 1], -np.sin(yaw) * d[:, 0] + np.cos(yaw) * d[:, 1], d[:, 2]], 1
    )
    np.testing.assert_allclose(np.abs(local), np.broadcast_to(prims.box_half[0], (8, 3)), atol=1e-12)
    assert len({tuple(np.sign(r)) for r in local}) == 8
    np.testing.assert_allclose(corners[1].min(0), [3.7, 4.7, 1.0])
    np.testing.assert_allclose(corners[1].max(0), [4.3, 5.3, 2.0])
