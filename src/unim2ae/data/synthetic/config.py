"""Configuration of the synthetic world generator (frozen dataclasses, no magic numbers elsewhere).

The defaults are the spec of the written dataset: a 32-beam spinning LiDAR like nuScenes LIDAR_TOP
(-30.67°..+10.67°, 1084 azimuth steps per 20 Hz sweep, returns up to 70 m) and six 1600x900 cameras.
``DEMO_IMAGE_SIZE`` is the smaller image size the demo and the benchmark use to stay fast on a CPU.
"""

from __future__ import annotations

from dataclasses import dataclass, field

# (width, height) of the demo images: half the nuScenes resolution, intrinsics scaled to match.
DEMO_IMAGE_SIZE = (800, 450)


@dataclass(frozen=True)
class LidarConfig:
    """Spinning LiDAR: ``beams`` rings evenly spaced in elevation, ``azimuth_steps`` columns per sweep."""

    beams: int = 32
    elevation_min_deg: float = -30.67
    elevation_max_deg: float = 10.67
    azimuth_steps: int = 1084
    max_range: float = 70.0
    min_range: float = 0.5
    range_noise_std: float = 0.01  # metres, Gaussian along the ray
    range_noise_clip: float = 0.02  # noise is clipped to +-this (boxes keep a larger margin)
    drop_prob: float = 0.02  # returns lost at any range
    drop_far: float = 0.10  # extra loss at max_range, growing with (range / max_range)^2

    def __post_init__(self):
        if self.beams < 1 or self.azimuth_steps < 8:
            raise ValueError(f"LiDAR needs >= 1 beam and >= 8 azimuth steps, got {self.beams}, {self.azimuth_steps}")
        if not self.elevation_min_deg < self.elevation_max_deg:
            raise ValueError("LiDAR elevation_min_deg must be below elevation_max_deg")
        if not 0 < self.min_range < self.max_range:
            raise ValueError("LiDAR needs 0 < min_range < max_range")
        if not (0 <= self.drop_prob and 0 <= self.drop_far and self.drop_prob + self.drop_far < 1):
            raise ValueError("LiDAR drop probabilities must be >= 0 and sum below 1")


@dataclass(frozen=True)
class CameraConfig:
    """Pinhole cameras of the rig; intrinsics are the rig's 1600x900 ones scaled to ``image_size``."""

    image_size: tuple[int, int] = (1600, 900)  # (width, height)
    jpeg_quality: int = 90
    far: float = 250.0  # rays beyond this see sky/haze

    def __post_init__(self):
        w, h = self.image_size
        if w < 16 or h < 16:
            raise ValueError(f"image size must be at least 16x16, got {w}x{h}")
        if not 1 <= self.jpeg_quality <= 100:
            raise ValueError("jpeg_quality must be in 1..100")


@dataclass(frozen=True)
class SyntheticConfig:
    """What ``unim2ae make-demo-data`` writes: ``scenes`` x ``samples_per_scene`` keyframes."""

    scenes: int = 2
    samples_per_scene: int = 10
    seed: int = 0
    keyframe_hz: float = 2.0
    lidar_hz: float = 20.0
    version: str = "v1.0-mini"
    walkway_height: float = 0.0  # m: 0 = one flat ground; > 0 raises the walkways into slabs above the road
    lidar: LidarConfig = field(default_factory=LidarConfig)
    camera: CameraConfig = field(default_factory=CameraConfig)

    def __post_init__(self):
        if self.scenes < 1 or self.samples_per_scene < 1:
            raise ValueError("need at least one scene and one sample per scene")
        if not 0.0 <= self.walkway_height < 1.0:
            raise ValueError(f"walkway_height must be in [0, 1) m, got {self.walkway_height}")
        ratio = self.lidar_hz / self.keyframe_hz
        if abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
            raise ValueError(f"lidar_hz / keyframe_hz must be a positive integer, got {ratio}")

    @property
    def sweep_period_us(self) -> int:
        return round(1e6 / self.lidar_hz)

    def lidar_timeline(self) -> list[tuple[int, int | None]]:
        """``(offset_us, keyframe_index or None)`` of every LiDAR sweep of a scene, in time order.

        Every keyframe is preceded by ``sweeps_per_keyframe`` sweeps (also the first keyframe).
        """
        per = self.sweeps_per_keyframe + 1
        return [
            (i * self.sweep_period_us, i // per if i % per == per - 1 else None)
            for i in range(per * self.samples_per_scene)
        ]

    @property
    def duration_s(self) -> float:
        """Seconds from a scene's first sweep to its last keyframe."""
        return self.lidar_timeline()[-1][0] / 1e6

    @property
    def sweeps_per_keyframe(self) -> int:
        """LiDAR sweeps between two keyframes (9 at 20 Hz / 2 Hz), excluding the keyframe itself."""
        return round(self.lidar_hz / self.keyframe_hz) - 1
