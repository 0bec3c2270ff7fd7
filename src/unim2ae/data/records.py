"""Typed records of one indexed keyframe (frozen dataclasses; matrices are read-only float64 arrays).

Conventions (frames, box encoding) are described in :mod:`unim2ae.data.nuscenes`. Paths are absolute.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from unim2ae.geometry.transforms import intrinsics_4x4


def frozen_array(a, shape: tuple[int, ...]) -> np.ndarray:
    """A read-only float64 copy of ``a`` reshaped to ``shape`` (records must not be mutated)."""
    out = np.array(a, dtype=np.float64).reshape(shape)
    out.flags.writeable = False
    return out


@dataclass(frozen=True, eq=False)
class SweepRecord:
    """One previous (non-key) LiDAR frame of a keyframe.

    Attributes:
        path: absolute path of the ``.pcd.bin``.
        sweep2lidar: ``(4, 4)`` float64, sweep LiDAR -> key LiDAR.
        time_lag: ``t_key - t_sweep`` in seconds (>= 0).
    """

    token: str
    path: str
    timestamp_us: int
    sweep2lidar: np.ndarray
    time_lag: float


@dataclass(frozen=True, eq=False)
class CameraRecord:
    """One camera image of a keyframe, calibrated against the key LiDAR.

    Attributes:
        intrinsics: ``(3, 3)`` float64 camera matrix of the original ``width x height`` image.
        lidar2cam: ``(4, 4)`` float64 key LiDAR -> camera (ego motion between timestamps included).
    """

    name: str
    token: str
    path: str
    timestamp_us: int
    width: int
    height: int
    intrinsics: np.ndarray
    lidar2cam: np.ndarray

    @property
    def lidar2img(self) -> np.ndarray:
        """``(4, 4)`` un-augmented LiDAR -> ``(u*d, v*d, d, 1)`` on the original image."""
        return intrinsics_4x4(self.intrinsics) @ self.lidar2cam


@dataclass(frozen=True, eq=False)
class BoxRecord:
    """One annotated box in the key LiDAR frame (conventions in the module docstring)."""

    token: str
    category_name: str
    class_name: str | None
    label: int
    center: np.ndarray
    size_lwh: np.ndarray
    yaw: float
    velocity: np.ndarray
    num_lidar_pts: int
    num_radar_pts: int


@dataclass(frozen=True, eq=False)
class KeyframeRecord:
    """One keyframe (nuScenes ``sample``): key LiDAR, sweeps (most recent first), cameras, boxes.

    ``cameras`` follows :data:`CAMERAS`; ``sweeps`` holds at most the index's ``max_sweeps``.
    """

    token: str
    scene_token: str
    scene_name: str
    timestamp_us: int
    lidar_token: str
    lidar_path: str
    lidar2ego: np.ndarray
    ego2global: np.ndarray
    sweeps: tuple[SweepRecord, ...]
    cameras: tuple[CameraRecord, ...]
    boxes: tuple[BoxRecord, ...]

    def camera(self, name: str) -> CameraRecord:
        for cam in self.cameras:
            if cam.name == name:
                return cam
        raise KeyError(f"keyframe {self.token} has no camera {name}")
