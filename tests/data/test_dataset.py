"""PretrainDataset on the real frame: outputs, filters, sweeps, boxes and the folded lidar2img."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch
from PIL import Image

from unim2ae.data.batch import collate
from unim2ae.data.config import DataConfig
from unim2ae.data.dataset import (
    PretrainDataset,
    box_array,
    data_range,
    in_data_range,
    load_multisweep,
    sweep_choice,
)
from unim2ae.data.loading import load_points
from unim2ae.data.nuscenes import NuScenesIndex
from unim2ae.data.transforms import transform_boxes, transform_xyz
from unim2ae.geometry.augmentation import image_aug_to_homography
from unim2ae.geometry.projection import in_image, project_points
from unim2ae.geometry.voxel_grid import VoxelGrid

SEEDS = (1, 2)  # together: LiDAR flip on and off, image flips on and off


@pytest.fixture(scope="module")
def test_sample(real_index, paper_grid):
    return PretrainDataset(real_index, DataConfig.paper(), paper_grid, train=False)[0]


def test_test_mode_outputs(real_index, paper_grid, test_sample):
    s = test_sample
    k = real_index.keyframes[0]
    cfg = DataConfig.paper()
    assert s.token == k.token
    assert s.points.dtype == torch.float32 and s.points.shape[1] == 5 and torch.isfinite(s.points).all()
    assert s.images.shape == (len(k.cameras), 3, *cfg.image_size) and torch.isfinite(s.images).all()
    assert s.lidar2img.shape == s.img_aug.shape == (len(k.cameras), 4, 4)
    torch.testing.assert_close(s.lidar_aug, torch.eye(4))
    for c, cam in enumerate(k.cameras):
        expect = image_aug_to_homography(s.img_aug[c].double().numpy()) @ cam.lidar2img
        np.testing.assert_allclose(s.lidar2img[c].double().numpy(), expect, rtol=1e-6, atol=1e-3)
    # no sweeps in the fixture: every point is the key frame, dt = 0, raw intensity kept
    assert (s.points[:, 4] == 0).all()
    assert s.points[:, 3].max() > 1.0  # raw 0-255 intensity, not normalised
    again = PretrainDataset(real_index, DataConfig.paper(), paper_grid, train=False)[0]
    torch.testing.assert_close(again.points, s.points)
    torch.testing.assert_close(again.images, s.images)


def test_close_and_range_filters(real_index, paper_grid, test_sample):
    pts = test_sample.points.numpy()
    cfg = DataConfig.paper()
    close = (np.abs(pts[:, 0]) < cfg.close_radius) & (np.abs(pts[:, 1]) < cfg.close_radius)
    assert not close.any()
    lo, hi = data_range(paper_grid, cfg.range_margin)
    np.testing.assert_allclose(lo, np.array(paper_grid.min_xyz) + cfg.range_margin)
    assert in_data_range(pts[:, :3], lo, hi).all()
    # brute force: the raw cloud minus the close square minus what is outside the data range
    raw = load_points(real_index.keyframes[0].lidar_path)
    keep = ~((np.abs(raw[:, 0]) < 2.0) & (np.abs(raw[:, 1]) < 2.0))
    keep &= ((raw[:, :3] > lo) & (raw[:, :3] < hi)).all(axis=1)
    assert len(pts) == int(keep.sum()) < len(raw)


def test_range_filter_follows_the_grid(real_index):
    small = VoxelGrid((-20.0, -10.0, -3.0, 20.0, 10.0, 1.0), (0.5, 0.5, 4.0))
    s = PretrainDataset(real_index, DataConfig.paper(), small, train=False)[0]
    xyz = s.points[:, :3]
    assert (xyz[:, 0].abs() < 19.95).all() and (xyz[:, 1].abs() < 9.95).all()
    assert (xyz[:, 2] > -2.95).all() and (xyz[:, 2] < 0.95).all()
    assert xyz[:, 0].abs().max() > 19.0  # the filter, not the data, sets the bound
    assert small.in_range(xyz).all()


def test_train_mode_reproducible_per_seed_epoch_index(real_index, paper_grid):
    cfg = DataConfig.tiny()
    a = PretrainDataset(real_index, cfg, paper_grid, train=True, seed=3)
    b = PretrainDataset(real_index, cfg, paper_grid, train=True, seed=3)
    sa, sb = a[0], b[0]
    torch.testing.assert_close(sa.points, sb.points)
    torch.testing.assert_close(sa.images, sb.images)
    torch.testing.assert_close(sa.lidar2img, sb.lidar2img)
    assert sa.images.shape[-2:] == cfg.image_size
    b.set_epoch(1)
    assert not torch.equal(b[0].lidar_aug, sa.lidar_aug)
    c = PretrainDataset(real_index, cfg, paper_grid, train=True, seed=4)
    assert not torch.equal(c[0].lidar_aug, sa.lidar_aug)


@pytest.mark.parametrize("seed", SEEDS)
def test_augmented_projection_matches_image_transform(real_index, paper_grid, seed):
    """Projecting augmented points with the folded lidar2img == image-transforming the raw projection."""
    cfg = replace(DataConfig.paper(), shuffle_points=False)
    ds = PretrainDataset(real_index, cfg, paper_grid, train=True, seed=seed)
    s = ds[0]
    k = real_index.keyframes[0]
    assert not torch.equal(s.lidar_aug, torch.eye(4))

    # lidar_aug is what was applied to the points
    raw = load_multisweep(k, cfg, None)
    moved = transform_xyz(raw, s.lidar_aug.double().numpy())
    keep = in_data_range(moved[:, :3], ds.range_lo, ds.range_hi)
    np.testing.assert_allclose(s.points.numpy(), moved[keep], atol=1e-4)
    raw_xyz = torch.from_numpy(raw[keep, :3])

    fh, fw = cfg.image_size
    for c, cam in enumerate(k.cameras):
        uv_raw, depth_raw, front_raw = project_points(raw_xyz, torch.from_numpy(cam.lidar2img))
        a = s.img_aug[c].double()
        expected = uv_raw.double() @ a[:2, :2].T + a[:2, 3]
        uv, depth, front = project_points(s.points[:, :3], s.lidar2img[c])
        assert torch.equal(front, front_raw), cam.name
        torch.testing.assert_close(depth, depth_raw * 1.0, rtol=1e-4, atol=1e-3)
        hit = in_image(expected.float(), front_raw, fw, fh)
        assert hit.sum() > 100, cam.name
        err = (uv.double() - expected)[hit].abs().max()
        assert err <= 0.5, (cam.name, float(err))


@pytest.mark.parametrize("seed", SEEDS)
def test_projected_points_see_the_same_colour(real_index, paper_grid, seed):
    """Pixel content: the augmented image at the folded projection shows what the original image shows
    at the raw projection; dropping inv(lidar_aug) (the official bug, reference §10.3) does not."""
    cfg = replace(DataConfig.paper(), shuffle_points=False)
    ds = PretrainDataset(real_index, cfg, paper_grid, train=True, seed=seed)
    s = ds[0]
    k = real_index.keyframes[0]
    raw = load_multisweep(k, cfg, None)
    keep = in_data_range(transform_xyz(raw, s.lidar_aug.double().numpy())[:, :3], ds.range_lo, ds.range_hi)
    raw_xyz = torch.from_numpy(raw[keep, :3])
    mean = torch.tensor(cfg.mean).view(3, 1, 1)
    std = torch.tensor(cfg.std).view(3, 1, 1)
    fh, fw = cfg.image_size

    def colours(img_hwc, uv, mask):
        ij = uv[mask].floor().long()
        return img_hwc[ij[:, 1], ij[:, 0]].float()

    for c, cam in enumerate(k.cameras):
        full = torch.from_numpy(np.array(Image.open(cam.path).convert("RGB")))
        aug_img = ((s.images[c] * std + mean) * 255).permute(1, 2, 0)
        uv, _, front = project_points(s.points[:, :3], s.lidar2img[c])
        uv_raw, _, front_raw = project_points(raw_xyz, torch.from_numpy(cam.lidar2img))
        a = s.img_aug[c].double()
        uv_expected = (uv_raw.double() @ a[:2, :2].T + a[:2, 3]).float()
        # keep points well inside both images, away from the borders
        inner = in_image(uv, front, fw, fh) & (uv[:, 0] > 2) & (uv[:, 0] < fw - 2) & (uv[:, 1] > 2)
        inner &= (uv[:, 1] < fh - 2) & in_image(uv_expected, front_raw, fw, fh)
        truth = colours(full, uv_raw, inner)
        good = (colours(aug_img, uv, inner) - truth).abs().mean()
        wrong_m = image_aug_to_homography(a.numpy()) @ cam.lidar2img  # no inv(lidar_aug)
        uv_w, _, front_w = project_points(s.points[:, :3], torch.from_numpy(wrong_m))
        both = inner & in_image(uv_w, front_w, fw, fh)
        if both.sum() > 50:
            bad = (colours(aug_img, uv_w, both) - colours(full, uv_raw, both)).abs().mean()
            assert good < 0.5 * bad, (cam.name, float(good), float(bad))
        assert good < 6.0, (cam.name, float(good))


def test_boxes_test_mode(real_index, real_expected, test_sample):
    s = test_sample
    exp = [b for b in real_expected["boxes"] if b["label"] >= 0 and b["num_lidar_pts"] > 0]
    lo, hi = data_range(VoxelGrid((-50.0, -50.0, -5.0, 50.0, 50.0, 3.0), (0.5, 0.5, 4.0)), 0.05)
    exp = [b for b in exp if lo[0] < b["center_lidar"][0] < hi[0] and lo[1] < b["center_lidar"][1] < hi[1]]
    assert 0 < len(exp) < real_expected["num_boxes_detection_classes"]
    assert s.boxes.shape == (len(exp), 9) and s.labels.shape == (len(exp),)
    assert s.labels.tolist() == [b["label"] for b in exp]
    np.testing.assert_allclose(s.boxes[:, :3].numpy(), [b["center_lidar"] for b in exp], atol=1e-4)
    np.testing.assert_allclose(s.boxes[:, 3:6].numpy(), [b["size_lwh"] for b in exp], atol=1e-5)
    assert torch.isfinite(s.boxes).all()  # unknown velocity became 0
    assert (s.boxes[:, 7:] == 0).all()


@pytest.mark.parametrize("seed", SEEDS)
def test_boxes_follow_the_lidar_aug(real_index, paper_grid, seed):
    aug = PretrainDataset(real_index, DataConfig.paper(), paper_grid, train=True, seed=seed)[0]
    boxes, labels = box_array(real_index.keyframes[0])
    valid = (labels >= 0) & np.array([b.num_lidar_pts > 0 for b in real_index.keyframes[0].boxes])
    moved = transform_boxes(boxes[valid], aug.lidar_aug.double().numpy())
    lo, hi = data_range(paper_grid, DataConfig.paper().range_margin)
    keep = in_data_range(moved[:, :2], lo[:2], hi[:2])
    np.testing.assert_allclose(aug.boxes.numpy(), moved[keep], atol=1e-4)
    assert aug.labels.tolist() == labels[valid][keep].tolist()


def test_no_sweeps_is_valid_and_padding_repeats_the_key(real_index, paper_grid, test_sample):
    padded = replace(DataConfig.paper(), pad_empty_sweeps=True)
    s = PretrainDataset(real_index, padded, paper_grid, train=False)[0]
    assert len(s.points) == (padded.num_sweeps + 1) * len(test_sample.points)
    assert (s.points[:, 4] == 0).all()


def test_sweeps_get_their_time_lag(frame_with_sweep, tmp_path, paper_grid):
    root, _, lag = frame_with_sweep
    index = NuScenesIndex.build(root, "v1.0-mini", cache_dir=tmp_path)
    cfg = DataConfig.paper()
    s = PretrainDataset(index, cfg, paper_grid, train=False)[0]
    dts = torch.unique(s.points[:, 4])
    torch.testing.assert_close(dts, torch.tensor([0.0, lag]))
    key_only = PretrainDataset(index, replace(cfg, num_sweeps=0), paper_grid, train=False)[0]
    assert len(key_only.points) == int((s.points[:, 4] == 0).sum())
    # the sweep holds the same scene seen 0.6 m back: moved into the key frame, it overlays the key points
    sweep_pts = s.points[s.points[:, 4] > 0, :3]
    key_pts = key_only.points[:, :3]
    assert abs(len(sweep_pts) - len(key_pts)) < 0.01 * len(key_pts)
    far = sweep_pts[sweep_pts[:, :2].norm(dim=1) > 5][:200].double()
    d = torch.cdist(far, key_pts.double(), compute_mode="donot_use_mm_for_euclid_dist").min(dim=1).values
    assert d.max() < 1e-3


def test_collate_two_samples(real_index, paper_grid):
    ds = PretrainDataset(real_index, DataConfig.tiny(), paper_grid, train=True)
    a = ds[0]
    ds.set_epoch(1)
    b = ds[0]
    batch = collate([a, b])
    assert batch.images.shape == (2, 6, 3, *DataConfig.tiny().image_size)
    assert batch.points.shape[0] == len(a.points) + len(b.points)
    assert batch.batch_idx.tolist() == [0] * len(a.points) + [1] * len(b.points)
    assert len(batch.boxes) == 2 and batch.tokens == [a.token, b.token]


def test_sweep_choice():
    cfg = DataConfig.paper()  # 9 sweeps, the most recent ones (official pre-training)
    assert sweep_choice(10, cfg, np.random.default_rng(0)) == list(range(9))
    assert sweep_choice(4, cfg, np.random.default_rng(0)) == [0, 1, 2, 3]
    rand = replace(cfg, random_sweeps=True)
    picks = [tuple(sweep_choice(10, rand, np.random.default_rng(s))) for s in range(20)]
    assert all(len(set(p)) == 9 and max(p) <= 9 for p in picks) and len(set(picks)) > 1
    assert sweep_choice(10, rand, None) == list(range(9))  # test mode
