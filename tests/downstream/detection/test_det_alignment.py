"""Camera and LiDAR meet in the same BEV cells under every training augmentation: on a synthetic keyframe with the
fusion pipeline (global rotation / scale / translation / flips of both axes, per-camera resize / crop / flip /
rotation), each object's LiDAR points and the camera frustum points lifted at those points' pixels and depths land
in the same cells of the fusion detector's camera grid."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from unim2ae.data.detection.box_ops import points_in_boxes
from unim2ae.data.detection.config import DetectionDataConfig
from unim2ae.data.detection.dataset import DetectionDataset
from unim2ae.downstream.camera.bev_pool import DROPPED, frustum_cells
from unim2ae.downstream.camera.frustum import frustum_to_lidar
from unim2ae.downstream.detection.model import DetectorConfig, with_camera
from unim2ae.geometry.projection import in_image, project_points


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_object_points_and_their_camera_lift_share_bev_cells(ft_synth_index, seed):
    cfg = with_camera(DetectorConfig.tiny(), "conv")
    data = dataclasses.replace(DetectionDataConfig.fusion(), base=dataclasses.replace(
        DetectionDataConfig.tiny().base, rot_lim_deg=(-5.4, 5.4)).for_source_width(320))
    data = dataclasses.replace(data, flip_x_prob=0.5, flip_y_prob=0.5)
    ds = DetectionDataset(ft_synth_index.keyframes, data, cfg.lidar.grid, train=True, seed=seed)
    s = ds[0]
    assert not torch.allclose(s.lidar_aug, torch.eye(4))  # augmented
    inside = torch.from_numpy(points_in_boxes(s.points[:, :3].numpy(), s.boxes.numpy())).any(1)
    xyz = s.points[inside, :3]
    assert xyz.shape[0] > 50
    grid = cfg.vtransform.grid
    H, W = data.base.image_size
    checked = 0
    for cam in range(s.lidar2img.shape[0]):
        uv, depth, front = project_points(xyz, s.lidar2img[cam])
        ok = in_image(uv, front, W, H)
        if not ok.any():
            continue
        uvd = torch.cat([uv[ok], depth[ok, None]], 1).view(-1, 1, 1, 3)  # as a (D, fH, fW, 3) frustum
        lifted = frustum_to_lidar(uvd, s.lidar2img[cam].view(1, 1, 4, 4))[0, 0, :, 0, 0]
        torch.testing.assert_close(lifted, xyz[ok], atol=2e-3, rtol=0)
        cam_cells, lidar_cells = frustum_cells(lifted, grid), frustum_cells(xyz[ok], grid)
        keep = lidar_cells != DROPPED
        assert (cam_cells[keep] == lidar_cells[keep]).float().mean() > 0.99
        checked += int(keep.sum())
    assert checked > 50
