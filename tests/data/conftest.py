"""Fixtures of the data tests: the real-frame index, a writable copy of the real frame, an added sweep.

The copy lives in ``tmp_path`` only: tables and the map are copied (small), sensor files are
symlinked, so a test replaces one by unlinking it and writing a broken file in its place.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from unim2ae.data.nuscenes import LIDAR, NuScenesIndex
from unim2ae.geometry.transforms import invert_rigid, rigid_matrix
from unim2ae.geometry.voxel_grid import VoxelGrid

VERSION = "v1.0-mini"


@pytest.fixture(scope="session")
def real_index(real_frame: Path, tmp_path_factory) -> NuScenesIndex:
    return NuScenesIndex.build(real_frame, VERSION, cache_dir=tmp_path_factory.mktemp("index_cache"))


@pytest.fixture(scope="session")
def paper_grid() -> VoxelGrid:
    """The pre-training grid of reference §13 (test data only; modules take it as input)."""
    return VoxelGrid((-50.0, -50.0, -5.0, 50.0, 50.0, 3.0), (0.5, 0.5, 4.0))


def copy_dataroot(src: Path, dst: Path) -> Path:
    """Tables and maps copied, every sensor file symlinked."""
    shutil.copytree(src / VERSION, dst / VERSION)
    shutil.copytree(src / "maps", dst / "maps")
    for f in (src / "samples").rglob("*"):
        if f.is_file():
            target = dst / f.relative_to(src)
            target.parent.mkdir(parents=True, exist_ok=True)
            target.symlink_to(f)
    for p in (dst / VERSION).iterdir():
        p.chmod(0o644)
    return dst


@pytest.fixture
def frame_copy(real_frame: Path, tmp_path: Path) -> Path:
    return copy_dataroot(real_frame, tmp_path / "dataroot")


def add_lidar_sweep(root: Path, delta_pose: np.ndarray, lag_us: int, token: str = "sweep0") -> np.ndarray:
    """Insert one previous LIDAR_TOP sweep before the key frame of the copied dataroot.

    The ego of the sweep sits at ``ego2global_key @ delta_pose``; its ``.pcd.bin`` holds the key
    frame's points seen from there, so ``sweep2lidar`` must map them back onto the key points.
    Returns the expected ``(4, 4)`` sweep -> key LiDAR matrix.
    """
    tables = root / VERSION
    sample_data = json.loads((tables / "sample_data.json").read_text())
    ego_poses = json.loads((tables / "ego_pose.json").read_text())
    calib = {c["token"]: c for c in json.loads((tables / "calibrated_sensor.json").read_text())}
    sensors = {s["token"]: s for s in json.loads((tables / "sensor.json").read_text())}
    key = next(
        sd
        for sd in sample_data
        if sd["is_key_frame"] and sensors[calib[sd["calibrated_sensor_token"]]["sensor_token"]]["channel"] == LIDAR
    )
    key_pose = next(p for p in ego_poses if p["token"] == key["ego_pose_token"])
    cs = calib[key["calibrated_sensor_token"]]
    lidar2ego = rigid_matrix(cs["translation"], cs["rotation"])
    e2g_key = rigid_matrix(key_pose["translation"], key_pose["rotation"])
    e2g_sweep = e2g_key @ delta_pose

    from pyquaternion import Quaternion

    q = Quaternion(matrix=e2g_sweep[:3, :3], atol=1e-6)
    ego_poses.append(
        {
            "token": token,
            "timestamp": key["timestamp"] - lag_us,
            "rotation": [q.w, q.x, q.y, q.z],
            "translation": e2g_sweep[:3, 3].tolist(),
        }
    )
    sweep2lidar = invert_rigid(lidar2ego) @ invert_rigid(e2g_key) @ e2g_sweep @ lidar2ego
    pts = np.fromfile(root / key["filename"], dtype=np.float32).reshape(-1, 5).copy()
    lidar2sweep = invert_rigid(sweep2lidar)
    pts[:, :3] = (pts[:, :3].astype(np.float64) @ lidar2sweep[:3, :3].T + lidar2sweep[:3, 3]).astype(np.float32)
    filename = f"sweeps/{LIDAR}/{token}.pcd.bin"
    (root / filename).parent.mkdir(parents=True, exist_ok=True)
    pts.tofile(root / filename)
    sample_data.append(
        {
            "token": token,
            "sample_token": key["sample_token"],
            "ego_pose_token": token,
            "calibrated_sensor_token": key["calibrated_sensor_token"],
            "timestamp": key["timestamp"] - lag_us,
            "fileformat": "pcd",
            "is_key_frame": False,
            "height": 0,
            "width": 0,
            "filename": filename,
            "prev": "",
            "next": key["token"],
        }
    )
    key["prev"] = token
    (tables / "sample_data.json").write_text(json.dumps(sample_data))
    (tables / "ego_pose.json").write_text(json.dumps(ego_poses))
    return sweep2lidar


def pose(yaw: float, xyz: tuple[float, float, float]) -> np.ndarray:
    """A ``(4, 4)`` rigid transform: rotation ``yaw`` about z, then translation."""
    c, s = np.cos(yaw), np.sin(yaw)
    m = np.eye(4)
    m[:2, :2] = [[c, -s], [s, c]]
    m[:3, 3] = xyz
    return m


@pytest.fixture
def frame_with_sweep(frame_copy: Path) -> tuple[Path, np.ndarray, float]:
    """A copy of the real frame with one sweep 50 ms earlier, the ego 0.6 m behind and turned 0.02 rad."""
    lag_us = 50_000
    expected = add_lidar_sweep(frame_copy, pose(0.02, (-0.6, 0.05, 0.01)), lag_us)
    return frame_copy, expected, lag_us * 1e-6



# ---- the smallest synthetic world (table validation, fuzzing; helpers in table_worlds.py) --------
@pytest.fixture(scope="session")
def tiny_world(tmp_path_factory) -> Path:
    """1 scene x 2 keyframes, 64x36 images, an 8-beam LiDAR at twice the keyframe rate (~1.5 s, 0.7 MB)."""
    from table_worlds import write_tiny_world

    return write_tiny_world(tmp_path_factory.mktemp("tiny_world") / "dataroot")
