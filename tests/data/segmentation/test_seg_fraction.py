"""Label fractions for segmentation: the training keyframes are the detection rule's (by timestamp, index mod 5)."""

from __future__ import annotations

import dataclasses

import pytest

from unim2ae.data.detection.config import DetectionDataConfig
from unim2ae.data.detection.dataset import timestamps_of
from unim2ae.data.detection.fraction import label_fraction_rows
from unim2ae.data.nuscenes import NuScenesIndex
from unim2ae.data.segmentation import MapGroundTruth
from unim2ae.data.segmentation.dataset import SegmentationDataset
from unim2ae.data.synthetic import CameraConfig, LidarConfig, SyntheticConfig, write_dataset
from unim2ae.geometry.voxel_grid import VoxelGrid


@pytest.fixture(scope="module")
def five_keyframes(tmp_path_factory):
    root = tmp_path_factory.mktemp("seg_fraction") / "dataroot"
    cfg = SyntheticConfig(scenes=1, samples_per_scene=5, seed=3, camera=CameraConfig(image_size=(320, 180)),
                          lidar=LidarConfig(azimuth_steps=180))
    write_dataset(root, cfg)
    return root, NuScenesIndex.build(root, "v1.0-mini", cache_dir=tmp_path_factory.mktemp("seg_fraction_cache"))


def test_label_fraction_keeps_the_detection_rule_keyframes(five_keyframes):
    seg_root, index = five_keyframes
    grid = VoxelGrid((-25.6, -25.6, -5.0, 25.6, 25.6, 3.0), (0.4, 0.4, 8.0))
    gt = MapGroundTruth(seg_root, "v1.0-mini")
    keyframes = index.keyframes
    cfg = dataclasses.replace(DetectionDataConfig.tiny(), load_images=False, label_fraction=0.2)
    train = SegmentationDataset(keyframes, cfg, grid, gt, train=True)
    rows = label_fraction_rows(timestamps_of(keyframes), 0.2)
    assert 0 < len(train) == len(rows) < len(keyframes)
    assert [k.token for k in train.keyframes] == [keyframes[int(i)].token for i in rows]
    assert len(SegmentationDataset(keyframes, cfg, grid, gt, train=False)) == len(keyframes)  # evaluation: all
