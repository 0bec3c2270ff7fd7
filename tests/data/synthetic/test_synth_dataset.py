"""The written dataroot: devkit tables, sensor files that replay the world, cross-sensor consistency."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from nuscenes.utils.geometry_utils import points_in_box

from unim2ae.data.nuscenes import CAMERAS, CATEGORY_TO_CLASS, CLASSES, NuScenesIndex
from unim2ae.data.synthetic.camera import render
from unim2ae.data.synthetic.lidar import LidarScan, beam_elevations, noise_rng, scan
from unim2ae.data.synthetic.materials import CROSSWALK, MARK_WHITE, ROAD, STOP_LINE
from unim2ae.data.synthetic.placement import build_world
from unim2ae.data.synthetic.raycast import GROUND
from unim2ae.data.synthetic.tables import TABLES
from unim2ae.data.synthetic.writer import encode_jpeg, scene_start_us
from unim2ae.geometry.transforms import rigid_matrix

VERSION = "v1.0-mini"


@pytest.fixture(scope="module")
def world(synth_cfg):
    return build_world(synth_cfg, 0)


def _sensor2global(nusc, sd: dict) -> np.ndarray:
    cs = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
    ep = nusc.get("ego_pose", sd["ego_pose_token"])
    return rigid_matrix(ep["translation"], ep["rotation"]) @ rigid_matrix(cs["translation"], cs["rotation"])


def _replay(nusc, sd: dict, world, cfg) -> tuple[np.ndarray, LidarScan]:
    """The file's points and the same sweep re-simulated from the tables' pose (labels per point)."""
    points = np.fromfile(Path(nusc.dataroot) / sd["filename"], dtype=np.float32).reshape(-1, 5)
    t = (sd["timestamp"] - scene_start_us(0)) / 1e6
    sweep = scan(world, _sensor2global(nusc, sd), t, cfg.lidar, noise_rng(cfg.seed, 0, sd["timestamp"]))
    np.testing.assert_array_equal(points, sweep.points)
    return points, sweep


def _lidar_chain(nusc) -> list[dict]:
    sd = nusc.get("sample_data", nusc.sample[-1]["data"]["LIDAR_TOP"])
    chain = [sd]
    while chain[-1]["prev"]:
        chain.append(nusc.get("sample_data", chain[-1]["prev"]))
    return chain[::-1]


def test_tables_load_through_the_devkit(synth_root, synth_nusc, synth_cfg):
    for name in TABLES:
        assert isinstance(json.loads((synth_root / VERSION / f"{name}.json").read_text()), list)
    nusc = synth_nusc
    assert len(nusc.scene) == 1 and len(nusc.sample) == synth_cfg.samples_per_scene
    for sample in nusc.sample:
        assert set(sample["data"]) == {"LIDAR_TOP", *CAMERAS}
        assert len(sample["anns"]) == len(nusc.instance)
    chain = _lidar_chain(nusc)
    assert len(chain) == (synth_cfg.sweeps_per_keyframe + 1) * synth_cfg.samples_per_scene
    assert [sd["is_key_frame"] for sd in chain].count(True) == synth_cfg.samples_per_scene
    assert not chain[0]["is_key_frame"] and chain[synth_cfg.sweeps_per_keyframe]["is_key_frame"]
    assert np.all(np.diff([sd["timestamp"] for sd in chain]) == 50_000)
    for sd in chain:
        assert sd["filename"].startswith("samples/" if sd["is_key_frame"] else "sweeps/")
        assert (synth_root / sd["filename"]).stat().st_size % 20 == 0
    for inst in nusc.instance:
        ann, n = nusc.get("sample_annotation", inst["first_annotation_token"]), 1
        while ann["next"]:
            ann, n = nusc.get("sample_annotation", ann["next"]), n + 1
        assert ann["token"] == inst["last_annotation_token"] and n == inst["nbr_annotations"]
    names = {nusc.get("category", i["category_token"])["name"] for i in nusc.instance}
    assert {CATEGORY_TO_CLASS[n] for n in names} == set(CLASSES)
    for m in nusc.map:
        assert (synth_root / m["filename"]).is_file()
    # one ego_pose per sample_data (same timestamp), one calibrated_sensor per sensor (one scene here)
    assert len({sd["ego_pose_token"] for sd in nusc.sample_data}) == len(nusc.sample_data) == len(nusc.ego_pose)
    assert all(nusc.get("ego_pose", sd["ego_pose_token"])["timestamp"] == sd["timestamp"] for sd in nusc.sample_data)
    assert len(nusc.sensor) == 1 + len(CAMERAS) == len(nusc.calibrated_sensor)
    assert {c["sensor_token"] for c in nusc.calibrated_sensor} == {s["token"] for s in nusc.sensor}
    # a moving object has a devkit velocity, a parked one none
    speeds = [np.linalg.norm(nusc.box_velocity(a["token"])[:2]) for a in nusc.sample_annotation]
    assert max(speeds) > 2.0 and min(speeds) < 1e-6


def test_ego_moves_between_sweeps(synth_nusc):
    xy = np.array(
        [synth_nusc.get("ego_pose", sd["ego_pose_token"])["translation"][:2] for sd in _lidar_chain(synth_nusc)]
    )
    steps = np.linalg.norm(np.diff(xy, axis=0), axis=1)
    assert np.all(steps > 0.1) and np.all(steps < 1.0)


def _sdf(world, prim: np.ndarray, p: np.ndarray, t: float) -> np.ndarray:
    """Distance of points to the surface of the primitive they hit (ground for -1)."""
    prims = world.primitives_at(t)
    out = np.abs(p[:, 2]).astype(np.float64)
    nb = prims.num_boxes
    b = (prim >= 0) & (prim < nb)
    if b.any():
        c, h, yaw = prims.box_center[prim[b]], prims.box_half[prim[b]], prims.box_yaw[prim[b]]
        d = p[b] - c
        lx = np.cos(yaw) * d[:, 0] + np.sin(yaw) * d[:, 1]
        ly = -np.sin(yaw) * d[:, 0] + np.cos(yaw) * d[:, 1]
        q = np.abs(np.stack([lx, ly, d[:, 2]], 1)) - h
        out[b] = np.abs(np.linalg.norm(np.maximum(q, 0), axis=1) + np.minimum(q.max(1), 0))
    cyl = prim >= nb
    if cyl.any():
        j = prim[cyl] - nb
        radial = np.hypot(*(p[cyl, :2] - prims.cyl_center[j]).T) - prims.cyl_radius[j]
        vert = np.maximum(prims.cyl_z[j, 0] - p[cyl, 2], p[cyl, 2] - prims.cyl_z[j, 1])
        q = np.stack([radial, vert], 1)
        out[cyl] = np.abs(np.linalg.norm(np.maximum(q, 0), axis=1) + np.minimum(q.max(1), 0))
    return out


def test_static_returns_of_every_sweep_lie_on_the_same_surfaces(synth_nusc, world, synth_cfg):
    """Moved into the global frame with the tables' poses, static returns of all sweeps sit on the
    static surfaces they hit (within the range noise), so consecutive sweeps coincide."""
    seen_before = None
    for sd in _lidar_chain(synth_nusc):
        points, sweep = _replay(synth_nusc, sd, world, synth_cfg)
        s2g = _sensor2global(synth_nusc, sd)
        xyz = points[:, :3].astype(np.float64) @ s2g[:3, :3].T + s2g[:3, 3]
        static = world.is_static_body(sweep.body)
        assert static.mean() > 0.5
        t = (sd["timestamp"] - scene_start_us(0)) / 1e6
        dist = _sdf(world, sweep.prim[static], xyz[static], t)
        assert dist.max() <= 0.05, dist.max()
        assert dist.max() <= synth_cfg.lidar.range_noise_clip + 1e-3
        prims = set(np.unique(sweep.prim[static & (sweep.prim >= 0)]).tolist())
        if seen_before is not None:
            assert len(prims & seen_before) >= 0.8 * min(len(prims), len(seen_before))
        seen_before = prims


def test_ring_is_the_beam_and_intensity_follows_the_material(synth_nusc, world, synth_cfg):
    """The file's 5th value is the beam (its elevation), the 4th the material's reflectivity."""
    sd = synth_nusc.get("sample_data", synth_nusc.sample[0]["data"]["LIDAR_TOP"])
    points, sweep = _replay(synth_nusc, sd, world, synth_cfg)
    ring = points[:, 4].astype(np.int64)
    assert np.array_equal(ring, points[:, 4]) and set(ring.tolist()) == set(range(synth_cfg.lidar.beams))
    xyz = points[:, :3].astype(np.float64)
    elevation = np.arctan2(xyz[:, 2], np.hypot(xyz[:, 0], xyz[:, 1]))
    assert np.abs(elevation - beam_elevations(synth_cfg.lidar)[ring]).max() < 1e-4
    intensity = points[:, 3]
    assert intensity.min() >= 0 and intensity.max() <= 255 and np.array_equal(intensity, np.round(intensity))
    ground = sweep.prim == GROUND
    s2g = _sensor2global(synth_nusc, sd)
    g_xy = xyz[ground] @ s2g[:2, :3].T + s2g[:2, 3]
    material = world.ground.lookup(g_xy[:, 0], g_xy[:, 1])
    paint = np.isin(material, (MARK_WHITE, CROSSWALK, STOP_LINE))
    asphalt = material == ROAD
    assert paint.sum() >= 20 and asphalt.sum() >= 200
    assert intensity[ground][paint].mean() > 4 * intensity[ground][asphalt].mean()


def test_boxes_contain_their_returns_and_num_lidar_pts_matches(synth_nusc, world, synth_cfg):
    for sample in synth_nusc.sample:
        sd = synth_nusc.get("sample_data", sample["data"]["LIDAR_TOP"])
        points, sweep = _replay(synth_nusc, sd, world, synth_cfg)
        _, boxes, _ = synth_nusc.get_sample_data(sd["token"])
        by_token = {b.token: b for b in boxes}
        total = 0
        for ann_token in sample["anns"]:
            ann = synth_nusc.get("sample_annotation", ann_token)
            k = int(ann["instance_token"] == "") or [i["token"] for i in synth_nusc.instance].index(
                ann["instance_token"]
            )
            inside = points_in_box(by_token[ann_token], points[:, :3].T)
            own = sweep.body == world.first_object_body + k
            assert inside.sum() == ann["num_lidar_pts"], (ann["category_name"], inside.sum(), ann["num_lidar_pts"])
            assert np.all(inside[own]), ann["category_name"]  # its own returns are inside
            assert own.sum() == ann["num_lidar_pts"]  # and nothing else is
            total += own.sum()
        assert total > 100


def test_lidar_returns_land_on_the_same_object_in_every_camera(synth_root, synth_nusc, world, synth_cfg):
    """Key LiDAR points projected with the index's lidar2img hit pixels of the same body in the
    renderer's id buffer, where the camera sees them (not hidden behind something nearer); the
    renderer, driven by the tables' poses, reproduces the written JPEGs."""
    index = NuScenesIndex.build(synth_root, VERSION, use_cache=False)
    agree = compared = in_image = 0
    for key in index.keyframes:
        sample = synth_nusc.get("sample", key.token)
        sd = synth_nusc.get("sample_data", sample["data"]["LIDAR_TOP"])
        points, sweep = _replay(synth_nusc, sd, world, synth_cfg)
        hom = np.concatenate([points[:, :3], np.ones((len(points), 1), np.float32)], 1).astype(np.float64)
        for cam in key.cameras:
            cam_sd = synth_nusc.get("sample_data", cam.token)
            t = (cam_sd["timestamp"] - scene_start_us(0)) / 1e6
            frame = render(
                world,
                _sensor2global(synth_nusc, cam_sd),
                cam.intrinsics,
                (cam.width, cam.height),
                t,
                synth_cfg.camera.far,
            )
            # the image on disk is this rendering, byte for byte (the tables describe the written pixels)
            assert Path(cam.path).read_bytes() == encode_jpeg(frame.rgb, synth_cfg.camera.jpeg_quality)
            uvd = hom @ cam.lidar2img.T
            d = uvd[:, 2]
            with np.errstate(divide="ignore", invalid="ignore"):
                u, v = uvd[:, 0] / d, uvd[:, 1] / d
            ok = (d > 0.5) & (u >= 0) & (u < cam.width) & (v >= 0) & (v < cam.height)
            ui, vi = u[ok].astype(int), v[ok].astype(int)
            depth = frame.depth[vi, ui]
            unoccluded = depth >= d[ok] - (0.15 + 0.02 * d[ok])
            in_image += ok.sum()
            compared += unoccluded.sum()
            agree += (frame.body[vi, ui][unoccluded] == sweep.body[ok][unoccluded]).sum()
    assert in_image > 1000
    assert compared >= 0.8 * in_image, (compared, in_image)
    assert agree >= 0.95 * compared, (agree, compared)


def test_index_reads_every_keyframe(synth_root, synth_nusc, synth_cfg):
    index = NuScenesIndex.build(synth_root, VERSION, use_cache=False)
    assert len(index) == synth_cfg.samples_per_scene
    first, second = index.keyframes
    assert (
        len(first.sweeps) == synth_cfg.sweeps_per_keyframe and len(second.sweeps) == synth_cfg.sweeps_per_keyframe + 1
    )
    assert [c.name for c in first.cameras] == list(CAMERAS)
    assert all((c.width, c.height) == synth_cfg.camera.image_size for c in first.cameras)
    assert len(first.boxes) == len(synth_nusc.instance)
    assert {b.class_name for b in first.boxes} == set(CLASSES)
    assert all(b.label >= 0 for b in first.boxes)


def test_check_data_passes(synth_root, capsys):
    from unim2ae.cli import main

    assert main(["check-data", str(synth_root), "--no-cache"]) == 0
    assert "check-data: OK" in capsys.readouterr().out


def test_annotated_motion_matches_the_world(synth_nusc, world):
    """Devkit velocities (from consecutive annotations) equal the objects' simulated speeds."""
    order = [i["token"] for i in synth_nusc.instance]
    checked = 0
    for ann in synth_nusc.sample_annotation:
        obj = world.objects[order.index(ann["instance_token"])]
        v = np.linalg.norm(synth_nusc.box_velocity(ann["token"])[:2])
        traj = obj.trajectory
        speed = traj.speed if traj.kind == "path" else float(np.hypot(traj.vx, traj.vy))
        if not traj.moving:
            assert v < 1e-6
            continue
        assert abs(v - speed) <= 0.05 * speed + 1e-3, (obj.name, v, speed)
        checked += 1
    assert checked >= 10


def test_visibility_levels_follow_what_the_cameras_see(synth_nusc):
    """Levels come from id-buffer pixel counts: objects seen well by the LiDAR are mostly visible too."""
    levels = [a["visibility_token"] for a in synth_nusc.sample_annotation]
    assert set(levels) <= {"1", "2", "3", "4"} and len(set(levels)) >= 2
    dense = [a["visibility_token"] for a in synth_nusc.sample_annotation if a["num_lidar_pts"] >= 20]
    assert dense and np.mean([v in ("3", "4") for v in dense]) >= 0.6
