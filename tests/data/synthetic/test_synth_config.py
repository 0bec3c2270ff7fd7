"""The defaults meet the dataset spec (checked on the config, nothing big is rendered)."""

from __future__ import annotations

import numpy as np
import pytest

from unim2ae.data.synthetic import DEMO_IMAGE_SIZE, CameraConfig, LidarConfig, SyntheticConfig
from unim2ae.data.synthetic.lidar import beam_elevations
from unim2ae.data.synthetic.rig import CAMERAS, LIDAR, RIG_IMAGE_SIZE
from unim2ae.geometry.transforms import quaternion_to_matrix

NUSCENES_CAMERAS = {"CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT"}


def test_default_lidar_is_a_32_beam_spinning_sensor():
    cfg = SyntheticConfig()
    el = np.degrees(beam_elevations(cfg.lidar))
    assert cfg.lidar.beams == 32 and len(el) == 32
    assert cfg.lidar.azimuth_steps >= 1000
    assert -31.0 <= el.min() <= -29.5 and 9.5 <= el.max() <= 11.0
    assert np.all(np.diff(el) > 0)
    assert cfg.lidar.max_range <= 70.0
    assert 0 < cfg.lidar.range_noise_std <= cfg.lidar.range_noise_clip <= 0.03
    assert 0 < cfg.lidar.drop_prob <= 0.05 and cfg.lidar.drop_prob + cfg.lidar.drop_far <= 0.2


def test_default_timeline_is_20hz_sweeps_between_2hz_keyframes():
    cfg = SyntheticConfig()
    assert cfg.scenes >= 2 and cfg.samples_per_scene >= 10
    assert cfg.sweeps_per_keyframe == 9
    timeline = cfg.lidar_timeline()
    keys = [(off, k) for off, k in timeline if k is not None]
    assert len(keys) == cfg.samples_per_scene
    assert np.all(np.diff([off for off, _ in timeline]) == 50_000)
    assert np.all(np.diff([off for off, _ in keys]) == 500_000)
    assert timeline[9][1] == 0  # 9 sweeps precede the first keyframe too


def test_default_cameras_are_the_nuscenes_rig_at_full_resolution():
    assert SyntheticConfig().camera.image_size == (1600, 900) == RIG_IMAGE_SIZE
    assert {c.channel for c in CAMERAS} == NUSCENES_CAMERAS
    assert DEMO_IMAGE_SIZE[0] < 1600
    for cam in (*CAMERAS, LIDAR):
        assert abs(np.linalg.norm(cam.rotation) - 1) < 1e-12
        r = quaternion_to_matrix(cam.rotation)
        np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-12)
    for cam in CAMERAS:
        # optical axis (camera +z) is horizontal in the ego frame, cameras look all around
        axis = quaternion_to_matrix(cam.rotation)[:, 2]
        assert abs(axis[2]) < 0.05
        assert -45 < cam.time_offset_us / 1000 <= 0
    k_full = CAMERAS[0].intrinsics((1600, 900))
    k_half = CAMERAS[0].intrinsics((800, 450))
    np.testing.assert_allclose(k_half[:2], k_full[:2] / 2)


def test_bad_configs_are_rejected():
    with pytest.raises(ValueError, match="integer"):
        SyntheticConfig(lidar_hz=20.0, keyframe_hz=3.0)
    with pytest.raises(ValueError, match="scene"):
        SyntheticConfig(scenes=0)
    with pytest.raises(ValueError, match="elevation"):
        LidarConfig(elevation_min_deg=10.0, elevation_max_deg=-30.0)
    with pytest.raises(ValueError, match="drop"):
        LidarConfig(drop_prob=0.6, drop_far=0.5)
    with pytest.raises(ValueError, match="16x16"):
        CameraConfig(image_size=(8, 8))
