"""The camera map probe: image features sampled on the ground under each BEV cell (:mod:`.probe_camera`)."""

import pytest
import torch

from unim2ae.experiments.probe import ProbeConfig, fit_and_score, raster_grid
from unim2ae.experiments.probe_camera import camera_features, ground_features, sample_at
from unim2ae.geometry.voxel_grid import VoxelGrid


def _ramp(n: int, stride: int, W: int = 64, H: int = 32) -> torch.Tensor:
    """``(n, 2, H/stride, W/stride)``: channel 0 the u, channel 1 the v of each feature cell's centre."""
    h, w = H // stride, W // stride
    u = (torch.arange(w) + 0.5) * stride
    v = (torch.arange(h) + 0.5) * stride
    return torch.stack([u.expand(h, w), v[:, None].expand(h, w)]).expand(n, 2, h, w).clone()


def test_sample_at_reads_each_scale_at_the_pixel_and_averages_the_cameras_that_see_it():
    uv = torch.tensor([[[20.0, 10.0], [40.5, 17.25], [3.0, 3.0]],
                       [[0.0, 0.0], [40.5, 17.25], [3.0, 3.0]]])  # [2 cameras, 3 points, 2]
    seen = torch.tensor([[True, True, False], [False, True, False]])
    second = _ramp(2, 4)
    second[1] += 100.0  # camera 1 reads u + 100, v + 100
    feats, count = sample_at((_ramp(2, 4), second), uv, seen, (64, 32))
    assert feats.shape == (3, 4) and count.tolist() == [1, 2, 0]
    assert torch.allclose(feats[0], torch.tensor([20.0, 10.0, 20.0, 10.0]))  # one camera, both scales: the pixel
    assert torch.allclose(feats[1], torch.tensor([40.5, 17.25, 90.5, 67.25]))  # the mean of the two cameras
    assert torch.equal(feats[2], torch.zeros(4))  # seen by none


def test_sample_at_agrees_across_strides_on_a_linear_image():
    uv = torch.tensor([[[13.3, 9.1], [50.0, 20.0]]])
    seen = torch.ones(1, 2, dtype=torch.bool)
    fine, _ = sample_at((_ramp(1, 4),), uv, seen, (64, 32))
    coarse, _ = sample_at((_ramp(1, 8),), uv, seen, (64, 32))
    assert torch.allclose(fine, coarse) and torch.allclose(fine, uv[0])


@pytest.fixture(scope="module")
def synthetic_frame(tmp_path_factory):
    """One synthetic keyframe of the test pipeline: (segmentation config, dataset, map ground truth)."""
    from unim2ae.data.segmentation import MapGroundTruth
    from unim2ae.data.synthetic import CameraConfig, LidarConfig, SyntheticConfig, write_dataset
    from unim2ae.downstream.run_config import build_segmentation_dataset, resolve_segmentation
    from unim2ae.train.run_config import DataSource

    root = tmp_path_factory.mktemp("camera_probe") / "dataroot"
    write_dataset(root, SyntheticConfig(scenes=1, samples_per_scene=2, seed=0,
                                        camera=CameraConfig(image_size=(320, 180)),
                                        lidar=LidarConfig(azimuth_steps=360)))
    cfg = resolve_segmentation("tiny", DataSource(str(root), "v1.0-mini", ""), modalities="camera", source_width=320)
    truth = MapGroundTruth(str(root), "v1.0-mini", grid=raster_grid(cfg.model.lidar.grid))
    return cfg, build_segmentation_dataset(cfg, train=False), truth


def test_the_image_read_on_the_ground_is_bright_on_painted_cells_and_dark_on_bare_road(synthetic_frame):
    """The network's input image itself as the feature map: the world paints walkways and crossings brighter than
    asphalt, so on the x-major BEV grid their cells read brighter than the road's; the same features with the
    BEV axes swapped lose most of that contrast (the axes are not interchangeable)."""
    from unim2ae.data.batch import collate
    from unim2ae.data.segmentation import SEG_CLASSES

    cfg, dataset, truth = synthetic_frame
    batch = collate([dataset[0]])
    keyframe = dataset.keyframes[0]
    H, W = batch.images.shape[-2:]
    lidar_aug = batch.lidar_aug[0].double()
    ego_from_lidar = torch.tensor(keyframe.lidar2ego, dtype=torch.float64) @ torch.linalg.inv(lidar_aug)
    images = batch.images[0].clone()
    feats = ground_features((images,), batch.lidar2img[0], ego_from_lidar, cfg.model.lidar.grid, (int(W), int(H)))
    assert torch.equal(images, batch.images[0])  # the input is not touched
    assert feats.shape == (3, *cfg.model.lidar.grid.grid_size[:2])
    masks = torch.from_numpy(truth.masks(keyframe, lidar_aug.numpy()).copy())
    seen = feats.abs().sum(0) > 0
    assert seen.float().mean() > 0.8  # six cameras all round see most of the ground

    def contrast(f):
        bright = f.mean(0)
        road = masks[SEG_CLASSES.index("drivable_area")] & ~masks[1:].any(0) & seen
        paint = (masks[SEG_CLASSES.index("walkway")] | masks[SEG_CLASSES.index("ped_crossing")]) & seen
        assert road.sum() > 500 and paint.sum() > 500
        return float(bright[paint].mean() - bright[road].mean())

    assert contrast(feats) > 0.4
    assert contrast(feats.transpose(1, 2)) < contrast(feats) / 2


def test_camera_probe_learns_the_map_from_the_image_on_the_ground(synthetic_frame):
    """The raw image as a stand-in encoder, probed like the Swin: the linear probe separates road from walkway
    on the held-out keyframe well above chance."""
    from unim2ae.data.segmentation import SEG_CLASSES

    cfg, dataset, truth = synthetic_frame

    class Images(torch.nn.Module):
        def forward(self, images):
            return type("Out", (), {"features": (images,)})()

    stand_in = torch.nn.Module()
    stand_in.camera = Images()
    x, y = camera_features(stand_in, dataset, cfg.model.lidar.grid, truth)
    assert x.shape == (2, 3, 128, 128) and y.shape == (2, 6, 128, 128) and y.dtype == torch.bool
    res = fit_and_score(x[:1], y[:1], x[1:], y[1:], "pixels", 1, ProbeConfig(steps=150), "camera_map")
    linear = next(r for r in res if r.probe == "linear")
    assert linear.target == "camera_map" and len(linear.class_iou) == len(SEG_CLASSES)
    assert linear.class_iou[SEG_CLASSES.index("drivable_area")] > 50.0
    assert linear.class_iou[SEG_CLASSES.index("walkway")] > 30.0


def test_camera_probe_refuses_rasters_of_another_grid(synthetic_frame):
    cfg, dataset, truth = synthetic_frame
    other = VoxelGrid(point_cloud_range=(-8.0, -8.0, -5.0, 8.0, 8.0, 3.0), voxel_size=(0.5, 0.5, 8.0))
    with pytest.raises(ValueError, match="raster_grid"):
        camera_features(torch.nn.Module(), dataset, other, truth)


def test_unknown_probe_target_is_refused():
    x = torch.zeros(1, 2, 4, 4)
    with pytest.raises(ValueError, match="unknown probe target"):
        fit_and_score(x, torch.zeros(1, 4, 4, dtype=torch.bool), x, torch.zeros(1, 4, 4, dtype=torch.bool),
                      "v", 1, ProbeConfig(steps=1), "lanes")
