"""Raised walkways: the ray caster's slab ground against a brute-force march, and a world written with them."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from unim2ae.cli import main
from unim2ae.data.synthetic import CameraConfig, LidarConfig, SyntheticConfig
from unim2ae.data.synthetic.lidar import noise_rng, scan
from unim2ae.data.synthetic.materials import SIDEWALK
from unim2ae.data.synthetic.objects import BOX_BOTTOM
from unim2ae.data.synthetic.placement import build_world
from unim2ae.data.synthetic.raycast import GROUND, Primitives, RaisedGround, cast, raised_ground_hits
from unim2ae.data.synthetic.rig import LIDAR
from unim2ae.data.synthetic.writer import ego_record, generator_record
from unim2ae.geometry.transforms import rigid_matrix

H = 0.15


def _stripes(x, y):
    """Slabs: x in [4, 4.3) (narrower than a grazing ray's span at the slab height), [8, 11), and a disc."""
    x, y = np.asarray(x), np.asarray(y)
    return ((x >= 4) & (x < 4.3)) | ((x >= 8) & (x < 11)) | (np.hypot(x + 6, y - 3) < 2)


def _march(origin, d, t_max=40.0, dt=5e-4):
    """First point of a fine march along the ray below the surface (the slabs' top or the plane)."""
    ts = np.arange(dt, t_max, dt)
    p = origin + ts[:, None] * d
    below = (p[:, 2] <= 0) | ((p[:, 2] <= H) & _stripes(p[:, 0], p[:, 1]))
    return ts[np.argmax(below)] if below.any() else np.inf


def test_raised_ground_matches_a_fine_march():
    rng = np.random.default_rng(3)
    origin = np.array([0.3, 0.2, 1.84])
    d = rng.normal(size=(300, 3))
    d[:, 2] = -np.abs(d[:, 2]) * rng.uniform(0.03, 0.6, 300)  # many grazing rays
    d[:5] = [[1, 0, 0.2], [0, 0, -1], [1, 0, -0.05], [-1, 0.4, -0.12], [1, 0.01, -0.13]]  # up, down, grazing
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    ground = RaisedGround(H, _stripes, step=0.01)
    t, n = raised_ground_hits(origin, d, ground)
    kinds = set()
    for i in range(len(d)):
        ref = _march(origin, d[i])
        if np.isinf(ref):
            assert np.isinf(t[i]) or t[i] >= 40, i
            continue
        assert abs(t[i] - ref) < 2e-3, (i, t[i], ref)
        z = origin[2] + t[i] * d[i, 2]
        kinds.add("top" if abs(z - H) < 1e-6 else "plane" if abs(z) < 1e-6 else "side")
        if 1e-6 < z < H - 1e-6:  # a slab's side: horizontal normal facing the ray
            assert abs(n[i, 2]) < 1e-9 and float(n[i] @ d[i]) < 0, (i, n[i])
        else:
            assert np.allclose(n[i], [0, 0, 1])
    assert kinds == {"top", "plane", "side"}
    assert np.isinf(t[0])


def test_chunks_and_the_trace_limit_change_nothing_they_should_not(monkeypatch):
    from unim2ae.data.synthetic import raycast

    rng = np.random.default_rng(5)
    origin = np.array([0.0, 0.0, 1.5])
    d = rng.normal(size=(200, 3))
    d[:, 2] = -np.abs(d[:, 2]) * 0.2
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    ground = RaisedGround(H, _stripes, step=0.02)
    t, n = raised_ground_hits(origin, d, ground)
    monkeypatch.setattr(raycast, "_SAMPLES_PER_CHUNK", 64)  # many chunks of a few rays
    t2, n2 = raised_ground_hits(origin, d, ground)
    assert np.array_equal(t, t2) and np.array_equal(n, n2)
    limit = np.where(np.arange(200) % 2 == 0, 1.0, np.inf)  # every other ray has a hit 1 m away
    t3, _ = raised_ground_hits(origin, d, ground, limit)
    assert np.isinf(t3[::2]).all() and np.array_equal(t3[1::2], t[1::2])


def test_the_side_normal_is_the_slab_face():
    ground = RaisedGround(H, lambda x, y: np.asarray(x) >= 5.0, step=0.05)
    ray = np.array([[1.0, 0.3, -0.19]]) / np.linalg.norm([1, 0.3, -0.19])
    t, n = raised_ground_hits(np.array([0.0, 0.0, 1.0]), ray, ground)
    assert 0 < 1.0 + t[0] * ray[0, 2] < H
    assert np.allclose(n[0], [-1, 0, 0])  # the face x = 5 looks back along -x, whatever the ray's yaw


def test_a_sensor_below_the_slabs_is_refused():
    with pytest.raises(ValueError, match="not above the raised ground"):
        raised_ground_hits(np.array([0.0, 0.0, 0.1]), np.array([[1.0, 0.0, -0.1]]), RaisedGround(H, _stripes, 0.05))
    with pytest.raises(ValueError, match="height > 0"):
        RaisedGround(0.0, _stripes, 0.05)


def test_cast_over_a_ground_without_slabs_is_the_flat_cast():
    empty = Primitives(*(np.zeros((0, k)) for k in (3, 3)), np.zeros(0), np.zeros((0, 2)), np.zeros(0),
                       np.zeros((0, 2)))
    dirs = torch.nn.functional.normalize(torch.randn(500, 3, generator=torch.Generator().manual_seed(0)), dim=1)
    s2g = rigid_matrix([1.0, 2.0, 1.7], [1, 0, 0, 0])
    rects = np.zeros((0, 4), dtype=np.int64)
    flat = cast(dirs, (1, 500), rects, s2g, empty, 60.0)
    nothing = RaisedGround(H, lambda x, y: np.zeros(len(x), bool), 0.05)
    none = cast(dirs, (1, 500), rects, s2g, empty, 60.0, ground=nothing)
    assert torch.equal(flat.prim, none.prim) and (flat.prim == GROUND).sum() > 100
    ok = torch.isfinite(flat.t)
    assert torch.allclose(flat.t[ok], none.t[ok], rtol=1e-6) and torch.equal(flat.normal[ok], none.normal[ok])


def _cfg(height: float) -> SyntheticConfig:
    return SyntheticConfig(scenes=1, samples_per_scene=2, seed=0, camera=CameraConfig(image_size=(160, 90)),
                           lidar=LidarConfig(azimuth_steps=512), walkway_height=height)


@pytest.fixture(scope="module")
def worlds():
    return build_world(_cfg(0.0), 0), build_world(_cfg(H), 0)


def test_lidar_sees_the_walkways_raised(worlds):
    flat, raised = worlds
    assert flat.surface() is None and raised.surface().height == H
    s2g = rigid_matrix(*ego_record(raised, 0.0)) @ LIDAR.sensor2ego()
    z_walk = {}
    for name, world in (("flat", flat), ("raised", raised)):
        sweep = scan(world, s2g, 0.0, _cfg(world.walkway_height).lidar, noise_rng(0, 0, 0))
        g = sweep.prim == GROUND
        xyz = sweep.points[g, :3].astype(np.float64) @ s2g[:3, :3].T + s2g[:3, 3]
        walk = world.ground.lookup(xyz[:, 0], xyz[:, 1]) == SIDEWALK
        assert walk.sum() > 50 and (~walk).sum() > 500
        z_walk[name] = np.median(xyz[walk, 2])
        assert np.abs(np.median(xyz[~walk, 2])) < 0.01
    assert abs(z_walk["flat"]) < 0.01 and abs(z_walk["raised"] - H) < 0.01


def test_objects_on_a_walkway_stand_on_it(worlds):
    flat, raised = worlds
    c0, lwh, _ = flat.object_boxes(0.0)
    c1, lwh1, _ = raised.object_boxes(0.0)
    assert np.array_equal(lwh, lwh1) and np.array_equal(c0[:, :2], c1[:, :2])
    on = raised.ground.lookup(c1[:, 0], c1[:, 1]) == SIDEWALK
    assert on.any() and (~on).any()
    assert np.allclose(c1[on, 2] - c0[on, 2], H) and np.array_equal(c1[~on, 2], c0[~on, 2])
    assert np.allclose(c1[on, 2] - lwh[on, 2] / 2, BOX_BOTTOM + H)
    p0, p1 = flat.primitives_at(0.0), raised.primitives_at(0.0)
    nb, nc = len(flat.statics.box_center), len(flat.statics.cyl_center)
    assert np.array_equal(p0.box_center[:nb], p1.box_center[:nb])  # the static structure does not move
    assert np.array_equal(p0.cyl_z[:nc], p1.cyl_z[:nc])
    lift = np.r_[p1.box_center[nb:, 2] - p0.box_center[nb:, 2], (p1.cyl_z[nc:] - p0.cyl_z[nc:]).ravel()]
    assert set(np.round(lift, 9)) == {0.0, H}  # every part of an object is lifted with it


def test_make_demo_data_records_the_walkway_height(tmp_path, capsys):
    out = tmp_path / "raised"
    argv = ["make-demo-data", str(out), "--scenes", "1", "--samples-per-scene", "1", "--image-size", "64", "36",
            "--azimuth-steps", "64", "--walkway-height", "0.2", "--quiet"]
    assert main(argv) == 0
    record = generator_record(out)
    assert record["walkway_height"] == 0.2 and record["seed"] == 0 and record["image_size"] == [64, 36]
    assert json.loads((out / "synthetic.json").read_text()) == record
    assert generator_record(tmp_path) == {}
    assert main(argv[:-3] + ["--walkway-height", "1.5", "--quiet"]) == 2
    assert "walkway_height must be in [0, 1)" in capsys.readouterr().out
