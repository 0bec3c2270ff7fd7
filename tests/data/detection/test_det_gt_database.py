"""GT database: build on a synthetic dataroot, round trip, bad files named; ObjectSample paste rules."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

from unim2ae.cli import main
from unim2ae.data.detection.box_ops import bev_overlap, points_in_boxes
from unim2ae.data.detection.config import official_base
from unim2ae.data.detection.gt_database import (
    GTDatabase,
    ObjectSampler,
    build_gt_database,
    drop_colliding,
    load_gt_database,
    save_gt_database,
)
from unim2ae.data.errors import DataError
from unim2ae.downstream.detection.classes import DETECTION_CLASSES, detection_label


@pytest.fixture(scope="module")
def synth_db(det_synth_index):
    cfg = replace(official_base(), num_sweeps=10, random_sweeps=False, pad_empty_sweeps=False)
    return build_gt_database(det_synth_index.keyframes, cfg)


def test_database_holds_every_valid_box_and_its_points(synth_db, det_synth_index):
    valid = [(kf, b) for kf in det_synth_index.keyframes for b in kf.boxes
             if b.num_lidar_pts + b.num_radar_pts > 0 and detection_label(b.class_name) >= 0]
    assert len(synth_db) == len(valid) > 0
    assert [t.decode() for t in synth_db.box_tokens] == [b.token for _, b in valid]
    np.testing.assert_array_equal(synth_db.labels, [detection_label(b.class_name) for _, b in valid])
    for k in range(len(synth_db)):
        pts = synth_db.object_points(k)
        assert points_in_boxes(pts[:, :3], synth_db.boxes[k : k + 1].astype(np.float64)).all()
    # with all sweeps an object has at least its key-frame points (num_lidar_pts counts the key frame)
    key_pts = np.array([b.num_lidar_pts for _, b in valid])
    assert (synth_db.num_points >= key_pts).mean() > 0.9 and synth_db.num_points.sum() > key_pts.sum()
    assert synth_db.meta["per_class"] == {c: int((synth_db.labels == i).sum()) for i, c in enumerate(DETECTION_CLASSES)}


def test_round_trip_and_bad_files_are_named(synth_db, tmp_path):
    folder = save_gt_database(tmp_path / "db", synth_db)
    back = load_gt_database(folder)
    for name in ("points", "offsets", "boxes", "labels", "frame_tokens", "box_tokens"):
        np.testing.assert_array_equal(np.asarray(getattr(back, name)), getattr(synth_db, name))
    assert back.meta == json.loads(json.dumps(synth_db.meta))

    meta = json.loads((folder / "meta.json").read_text())
    (folder / "meta.json").write_text(json.dumps({**meta, "num_objects": meta["num_objects"] + 1}))
    with pytest.raises(DataError, match="objects.npz"):
        load_gt_database(folder)
    (folder / "meta.json").write_text(json.dumps({**meta, "format": 99}))
    with pytest.raises(DataError, match="meta.json.*format"):
        load_gt_database(folder)
    (folder / "meta.json").write_text(json.dumps(meta))
    np.save(folder / "points.npy", np.zeros((3, 5), np.float32))
    with pytest.raises(DataError, match="points.npy"):
        load_gt_database(folder)
    (folder / "points.npy").unlink()
    with pytest.raises(DataError, match="points.npy.*missing"):
        load_gt_database(folder)


def test_build_gt_database_command(det_synth_root, tmp_path, capsys):
    out = tmp_path / "cmd_db"
    rc = main(["build-gt-database", "--data", str(det_synth_root), "--version", "v1.0-mini", "--split", "all",
               "--out", str(out), "--cache-dir", str(tmp_path / "cache")])
    assert rc == 0
    db = load_gt_database(out)
    assert len(db) > 0 and db.meta["split"] == "all" and db.meta["num_sweeps"] == 10
    # the synthetic scenes are in no official split: nothing to build from
    assert main(["build-gt-database", "--data", str(det_synth_root), "--version", "v1.0-mini", "--split", "train",
                 "--out", str(tmp_path / "none"), "--cache-dir", str(tmp_path / "cache")]) == 1
    assert "no keyframe" in capsys.readouterr().out


# ---- paste ----------------------------------------------------------------------------------------
def box(x, y, length=4.0, width=2.0, yaw=0.0):
    return [x, y, 0.0, length, width, 1.5, yaw, 0.0, 0.0]


def test_drop_colliding_follows_the_official_rule():
    existing = np.array([box(0, 0)])
    cands = np.array([box(0.5, 0.5),     # hits the existing box: dropped
                      box(10, 0),        # collides with the next one (still present): dropped
                      box(11, 0.5),      # its blocker is gone: accepted
                      box(20, 0)])       # free
    assert drop_colliding(existing, cands).tolist() == [False, False, True, True]


def toy_database(rng, n_per_class=6, points_per_object=8):
    """Objects laid out on a grid far apart (no two collide), ``points_per_object`` points each, one sparse."""
    boxes, labels, chunks = [], [], []
    for label in range(len(DETECTION_CLASSES)):
        for j in range(n_per_class):
            b = np.array(box(-40 + 8 * label, -40 + 8 * j, yaw=rng.uniform(-np.pi, np.pi)), dtype=np.float32)
            n = 3 if j == 0 else points_per_object  # object 0 of each class is below min_points
            local = rng.uniform(-0.45, 0.45, (n, 3)) * b[3:6]
            c, s = np.cos(b[6]), np.sin(b[6])
            rel = np.stack([c * local[:, 0] - s * local[:, 1], s * local[:, 0] + c * local[:, 1], local[:, 2]], 1)
            chunks.append(np.concatenate([rel, np.full((n, 2), label)], 1).astype(np.float32))
            boxes.append(b)
            labels.append(label)
    offsets = np.concatenate([[0], np.cumsum([len(c) for c in chunks])])
    k = len(labels)
    return GTDatabase(np.concatenate(chunks), offsets, np.stack(boxes), np.array(labels), np.array([b"f"] * k),
                      np.array([b"b"] * k), {"num_objects": k})


def test_paste_collision_free_points_inside_and_deterministic():
    rng = np.random.default_rng(0)
    db = toy_database(rng)
    sampler = ObjectSampler(db, min_points=5, seed=0)
    # the scene: a car on top of some database objects, and points everywhere
    gt = np.array([box(-40, -40, 12, 30), box(0, 0)])
    gt_labels = np.array([0, -1])
    scene = np.concatenate([rng.uniform(-45, 45, (4000, 3)), np.zeros((4000, 2))], 1).astype(np.float32)
    scene[:, 2] = rng.uniform(-0.7, 0.7, 4000)
    pts, boxes, labels = sampler.paste(scene, gt, gt_labels, epoch=0, key=3)
    new = boxes[len(gt):]
    assert len(new) > 0 and np.array_equal(boxes[: len(gt)], gt) and np.array_equal(labels[: len(gt)], gt_labels)
    overlap = bev_overlap(boxes, boxes)
    np.fill_diagonal(overlap, False)
    assert not overlap.any()
    # per class at most its group minus the GT of that class, never an object below min_points
    groups = dict(sampler.groups)
    for label in range(10):
        assert (labels[len(gt):] == label).sum() <= groups[label] - (gt_labels == label).sum()
    # the pasted points come first and are inside their boxes; no scene point is left inside a pasted box
    counts = [db.num_points[np.flatnonzero((db.boxes == b.astype(np.float32)).all(1))[0]] for b in new]
    head = pts[: sum(counts)]
    inside_new = points_in_boxes(head[:, :3], new)
    assert inside_new.any(axis=1).all() and min(counts) >= 5
    tail = pts[sum(counts):]
    assert not points_in_boxes(tail[:, :3], new).any()
    assert len(tail) == (~points_in_boxes(scene[:, :3], new).any(1)).sum()
    # a pure function of (epoch, key); another key or epoch draws other objects
    again = ObjectSampler(db, min_points=5, seed=0).paste(scene, gt, gt_labels, epoch=0, key=3)
    np.testing.assert_array_equal(again[1], boxes)
    np.testing.assert_array_equal(again[0], pts)
    other = sampler.paste(scene, gt, gt_labels, epoch=1, key=3)[1]
    assert not np.array_equal(other, boxes)


def test_sampler_cycles_through_each_class():
    db = toy_database(np.random.default_rng(1), n_per_class=9)
    sampler = ObjectSampler(db, sample_groups=(("car", 2),), min_points=5, seed=0)
    pool = set(sampler.pools[0].tolist())
    assert len(pool) == 8  # object 0 has 3 points
    seen = [tuple(sampler.draw(0, 2, 2, epoch=0, key=k)) for k in range(4)]  # 4 keys x 2 = the whole pool once
    assert sorted(i for s in seen for i in s) == sorted(pool)
    with pytest.raises(ValueError, match="sample_groups"):
        ObjectSampler(db, sample_groups=(("animal", 2),))
