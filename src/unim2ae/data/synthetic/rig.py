"""The sensor rig: nuScenes-like extrinsics (ego frame) and 1600x900 intrinsics, as plain numbers.

Values are the nuScenes rig (vehicle n015) rounded; the generator never reads any nuScenes file.
``time_offset_us`` is when each camera fires relative to the LiDAR keyframe (nuScenes cameras fire as
the spinning LiDAR sweeps past them), so ``lidar2img`` must compensate ego motion between timestamps.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from unim2ae.geometry.transforms import rigid_matrix

RIG_IMAGE_SIZE = (1600, 900)  # (width, height) the intrinsics below belong to


@dataclass(frozen=True)
class SensorSpec:
    channel: str
    modality: str  # "lidar" | "camera"
    translation: tuple[float, float, float]  # sensor origin in the ego frame (m)
    rotation: tuple[float, float, float, float]  # sensor -> ego, quaternion (w, x, y, z), unit norm
    focal: float = 0.0  # fx = fy at RIG_IMAGE_SIZE (cameras only)
    principal: tuple[float, float] = (0.0, 0.0)  # (cx, cy) at RIG_IMAGE_SIZE
    time_offset_us: int = 0

    def sensor2ego(self) -> np.ndarray:
        return rigid_matrix(self.translation, self.rotation)

    def intrinsics(self, image_size: tuple[int, int]) -> np.ndarray:
        """(3, 3) camera matrix for ``image_size = (W, H)`` (pixel edges at integers, scaled per axis)."""
        if self.modality != "camera":
            raise ValueError(f"{self.channel} has no intrinsics")
        sx = image_size[0] / RIG_IMAGE_SIZE[0]
        sy = image_size[1] / RIG_IMAGE_SIZE[1]
        return np.array(
            [
                [self.focal * sx, 0.0, self.principal[0] * sx],
                [0.0, self.focal * sy, self.principal[1] * sy],
                [0, 0, 1.0],
            ]
        )


def _unit(q: tuple[float, float, float, float]) -> tuple[float, float, float, float]:
    a = np.asarray(q, dtype=np.float64)
    a = a / np.linalg.norm(a)
    return tuple(float(v) for v in a)


LIDAR = SensorSpec("LIDAR_TOP", "lidar", (0.944, 0.0, 1.840), _unit((0.7078, -0.0065, 0.0106, -0.7063)))

CAMERAS: tuple[SensorSpec, ...] = (
    SensorSpec(
        "CAM_FRONT",
        "camera",
        (1.701, 0.016, 1.511),
        _unit((0.4998, -0.5030, 0.4998, -0.4974)),
        1266.4,
        (816.3, 491.5),
        -35_500,
    ),
    SensorSpec(
        "CAM_FRONT_RIGHT",
        "camera",
        (1.551, -0.493, 1.496),
        _unit((0.2060, -0.2027, 0.6825, -0.6714)),
        1260.8,
        (808.0, 495.3),
        -27_600,
    ),
    SensorSpec(
        "CAM_FRONT_LEFT",
        "camera",
        (1.524, 0.495, 1.509),
        _unit((0.6757, -0.6736, 0.2121, -0.2112)),
        1272.6,
        (826.6, 479.8),
        -43_100,
    ),
    SensorSpec(
        "CAM_BACK",
        "camera",
        (0.028, 0.003, 1.579),
        _unit((0.5038, -0.4974, -0.4942, 0.5045)),
        809.2,
        (829.2, 481.8),
        -10_400,
    ),
    SensorSpec(
        "CAM_BACK_LEFT",
        "camera",
        (1.036, 0.485, 1.591),
        _unit((0.6924, -0.7032, -0.1165, 0.1120)),
        1256.7,
        (792.1, 492.8),
        -500,
    ),
    SensorSpec(
        "CAM_BACK_RIGHT",
        "camera",
        (1.015, -0.481, 1.562),
        _unit((0.1228, -0.1324, -0.7004, 0.6905)),
        1259.5,
        (807.3, 501.2),
        -20_100,
    ),
)

SENSORS: tuple[SensorSpec, ...] = (*CAMERAS, LIDAR)

# The ego vehicle's own footprint (ego frame: x forward from the rear axle), kept free of objects.
EGO_BOX_CENTER = (1.4, 0.0)
EGO_BOX_HALF = (2.6, 1.05)
