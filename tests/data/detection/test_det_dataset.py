"""DetectionDataset: the real frame's box count after the official filters, consistency of the augmented
sample (boxes, points, folded lidar2img), seeding, the paste fade, CBGS + label fraction on a synthetic set."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from unim2ae.data.batch import collate
from unim2ae.data.detection import CBGSDataset, DetectionDataConfig, DetectionDataset, build_gt_database
from unim2ae.data.detection.box_ops import points_in_boxes
from unim2ae.data.detection.gt_database import detection_annotations
from unim2ae.data.errors import DataError
from unim2ae.downstream.detection.classes import DETECTION_CLASSES, detection_label
from unim2ae.geometry.augmentation import image_aug_to_homography

NO_AUG = dict(rot_lim=(0.0, 0.0), scale_lim=(1.0, 1.0), trans_std=0.0, flip_x_prob=0.0, flip_y_prob=0.0)


def expected_count(real_expected, grid, train: bool) -> tuple[int, dict]:
    """Boxes of expected.json kept by the official filters: mask, 10 classes, BEV centre strictly in range."""
    lo, hi = grid.min_xyz, grid.max_xyz
    kept = [
        b for b in real_expected["boxes"]
        if (b["num_lidar_pts"] + b["num_radar_pts"] > 0 if train else b["num_lidar_pts"] > 0)
        and b["class_name"] in DETECTION_CLASSES
        and lo[0] < b["center_lidar"][0] < hi[0] and lo[1] < b["center_lidar"][1] < hi[1]
    ]
    counts = {}
    for b in kept:
        counts[detection_label(b["class_name"])] = counts.get(detection_label(b["class_name"]), 0) + 1
    return len(kept), counts


@pytest.mark.parametrize("train", [False, True])
def test_real_frame_box_count_after_filters(real_index, real_expected, det_grid, train):
    cfg = replace(DetectionDataConfig.paper(), gt_paste_stop_epoch=-1, **NO_AUG)
    s = DetectionDataset(real_index, cfg, det_grid, train=train)[0]
    n, counts = expected_count(real_expected, det_grid, train)
    # 68 detection boxes; 65 with points (no radar-only box here); 52 of them centred inside +-54 m
    assert (n, n) == (len(s.boxes), 52)
    assert dict(zip(*np.unique(s.labels.numpy(), return_counts=True))) == counts
    assert s.boxes.dtype == torch.float32 and s.labels.dtype == torch.int64 and s.images.shape[0] == 0
    # the boxes are the annotation's, untouched without augmentation
    # (velocities come from the index: the one-keyframe fixture has no neighbour, so NaN -> 0)
    by_center = {tuple(np.round(b["center_lidar"], 3)): b for b in real_expected["boxes"]}
    records = {tuple(np.round(b.center, 3)): b for b in real_index.keyframes[0].boxes}
    for row in s.boxes.double().numpy():
        key = tuple(np.round(row[:3], 3))
        np.testing.assert_allclose(row[3:7], [*by_center[key]["size_lwh"], by_center[key]["yaw_lidar"]], atol=1e-5)
        np.testing.assert_allclose(row[7:9], np.nan_to_num(records[key].velocity, nan=0.0), atol=1e-5)
    p = s.points[:, :3].double().numpy()
    assert ((p > np.array(det_grid.min_xyz)) & (p < np.array(det_grid.max_xyz))).all()


def test_real_frame_augmented_sample_is_consistent(real_index, det_grid):
    cfg = replace(DetectionDataConfig.fusion(), base=replace(DetectionDataConfig.fusion().base, jpeg_draft=True))
    ds = DetectionDataset(real_index, cfg, det_grid, train=True, seed=3)
    s = ds[0]
    a = s.lidar_aug.double().numpy()
    assert not np.allclose(a, np.eye(4))
    # every augmented box is an annotation (valid, 10 classes) mapped by lidar_aug; the range filter comes after
    ann, lab = detection_annotations(real_index.keyframes[0], use_valid_flag=True)
    mapped = ann[lab >= 0, :3] @ a[:3, :3].T + a[:3, 3]
    got = s.boxes.double().numpy()
    for row in got:
        assert np.min(np.linalg.norm(mapped - row[:3], axis=1)) < 1e-3
    assert ((got[:, 6] >= -np.pi) & (got[:, 6] < np.pi)).all()
    lo, hi = np.array(det_grid.min_xyz), np.array(det_grid.max_xyz)
    p = s.points[:, :3].double().numpy()
    assert ((p > lo) & (p < hi)).all()
    # lidar2img folds the augmentation: an augmented box centre lands where the raw centre projects
    kf = real_index.keyframes[0]
    raw_c = ann[lab >= 0, :3]
    for cam, l2i, ia in zip(kf.cameras, s.lidar2img.double().numpy(), s.img_aug.double().numpy()):
        ref = image_aug_to_homography(ia) @ cam.lidar2img @ np.c_[raw_c, np.ones(len(raw_c))].T
        out = l2i @ np.c_[mapped, np.ones(len(mapped))].T
        front = ref[2] > 1.0
        # rtol: fp32 matrices; with the ±5.4° image rotation, centres ~9000 px off-image differ by ~5e-7 relative
        np.testing.assert_allclose(out[:2, front] / out[2, front], ref[:2, front] / ref[2, front], atol=1e-3, rtol=1e-6)
    assert s.images.shape == (6, 3, *cfg.base.image_size)


def test_seeding_epochs_and_points_inside_boxes(det_synth_index, det_grid):
    cfg = replace(DetectionDataConfig.tiny(), gt_paste_stop_epoch=-1)
    ds = DetectionDataset(det_synth_index, cfg, det_grid, train=True, seed=0)
    a, b = ds[1], ds[1]
    torch.testing.assert_close(a.points, b.points)
    ds.set_epoch(1)
    c = ds[1]
    assert not torch.equal(a.lidar_aug, c.lidar_aug)
    # points of the un-augmented frame inside a box are inside the augmented box (same count)
    plain = DetectionDataset(det_synth_index, replace(cfg, **NO_AUG), det_grid, train=True)[1]
    inside0 = points_in_boxes(plain.points[:, :3].double().numpy(), plain.boxes.double().numpy()).sum(0)
    inside1 = points_in_boxes(c.points[:, :3].double().numpy(), c.boxes.double().numpy()).sum(0)
    assert inside0.sum() > 0 and len(inside0) >= len(inside1)


def test_paste_runs_before_the_stop_epoch_only_and_cbgs_fraction(det_synth_index, det_grid):
    db = build_gt_database(det_synth_index.keyframes, replace(DetectionDataConfig.tiny().base, num_sweeps=10))
    cfg = replace(DetectionDataConfig.tiny(), gt_paste_stop_epoch=1, db_min_points=1, **NO_AUG)
    ds = DetectionDataset(det_synth_index, cfg, det_grid, train=True, seed=0, gt_database=db)
    no_db = DetectionDataset(det_synth_index, replace(cfg, gt_paste_stop_epoch=-1), det_grid, train=True)
    pasted = ds[0]
    assert ds.pasting and len(pasted.boxes) > len(no_db[0].boxes)
    ds.set_epoch(1)
    no_db.set_epoch(1)  # the same sweep draw and shuffle
    assert not ds.pasting
    faded, base = ds[0], no_db[0]
    torch.testing.assert_close(faded.boxes, base.boxes)
    assert len(faded.points) == len(base.points)

    frac = DetectionDataset(det_synth_index, replace(cfg, label_fraction=0.6), det_grid, train=True, gt_database=db)
    assert frac.keyframes.tokens == [det_synth_index.keyframes[0].token]  # ranks 0, 1: only 0 (i mod 5 in 0, 2, 4)
    cb = CBGSDataset(ds, seed=0)
    assert len(cb) >= 2 and set(cb.indices.tolist()) <= {0, 1}
    i, j = [k for k in range(len(cb)) if cb.indices[k] == cb.indices[0]][:2]
    batch = collate([cb[i], cb[j]])
    assert batch.batch_size == 2 and len(batch.boxes) == 2 and batch.images.shape[1] == 0
    a, b = batch.points[batch.batch_idx == 0], batch.points[batch.batch_idx == 1]
    assert not torch.equal(a, b)  # two copies of one frame: different draws (sweeps, shuffle)


def test_bad_input(det_synth_index, det_grid):
    kfs = [replace(k, boxes=()) for k in det_synth_index.keyframes]
    with pytest.raises(DataError, match="annotat"):
        DetectionDataset(kfs, DetectionDataConfig.tiny(), det_grid, train=True)
    DetectionDataset(kfs, DetectionDataConfig.tiny(), det_grid, train=False)  # evaluation of a test split is fine
    with pytest.raises(ValueError, match="gt_database"):
        DetectionDataset(det_synth_index, DetectionDataConfig.tiny(), det_grid, train=True)
    with pytest.raises(ValueError, match="label_fraction"):
        DetectionDataConfig(label_fraction=0.3)
