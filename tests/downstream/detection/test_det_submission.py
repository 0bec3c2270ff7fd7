"""Detections -> devkit submission: frames against the devkit's Box transforms and the real frame, attributes."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from unim2ae.data.nuscenes import NuScenesIndex
from unim2ae.data.records import KeyframeRecord
from unim2ae.downstream.detection.classes import DETECTION_CLASSES, detection_label
from unim2ae.downstream.detection.outputs import Detections
from unim2ae.downstream.detection.submission import (
    detections_to_submission,
    global_boxes_to_lidar,
    lidar_boxes_to_global,
    official_attribute,
    write_submission,
)
from unim2ae.geometry.transforms import rigid_matrix

VERSION = "v1.0-mini"


@pytest.fixture(scope="module")
def real_keyframe(real_frame, tmp_path_factory) -> KeyframeRecord:
    index = NuScenesIndex.build(real_frame, VERSION, cache_dir=tmp_path_factory.mktemp("det_sub_cache"))
    return index.keyframes[0]


def _pose_pair() -> tuple[np.ndarray, np.ndarray]:
    """A tilted LiDAR mount and an ego pose with pitch and roll (so nothing is only a z rotation)."""
    from pyquaternion import Quaternion

    q_l = Quaternion(axis=[0.1, -0.2, 1.0], angle=-1.5)
    q_e = Quaternion(axis=[0.05, 0.03, 1.0], angle=2.4)
    return rigid_matrix([0.9, 0.1, 1.8], q_l.elements), rigid_matrix([412.0, 1180.0, 0.4], q_e.elements)


def test_lidar_to_global_matches_devkit_box_transforms():
    """The official chain: devkit Box in the LiDAR frame, rotate/translate by lidar2ego then ego2global."""
    from nuscenes.utils.data_classes import Box
    from pyquaternion import Quaternion

    lidar2ego, ego2global = _pose_pair()
    boxes = np.array([[12.0, -3.0, -0.7, 4.6, 1.9, 1.6, 0.8, 3.0, -1.0],
                      [-20.0, 7.5, 0.2, 0.6, 0.7, 1.8, -2.9, 0.0, 0.4]])
    t, size, rot, vel = lidar_boxes_to_global(boxes, lidar2ego, ego2global)
    for i, b in enumerate(boxes):
        box = Box(b[:3], [b[4], b[3], b[5]], Quaternion(axis=[0, 0, 1], angle=b[6]), velocity=(b[7], b[8], 0.0))
        for m in (lidar2ego, ego2global):
            box.rotate(Quaternion(matrix=m[:3, :3], atol=1e-6))
            box.translate(m[:3, 3])
        np.testing.assert_allclose(t[i], box.center, atol=1e-9)
        np.testing.assert_allclose(size[i], box.wlh, atol=1e-12)
        # q and -q are one rotation
        assert abs(abs(np.dot(rot[i], box.orientation.elements)) - 1) < 1e-12
        np.testing.assert_allclose(vel[i], box.velocity[:2], atol=1e-9)


def test_known_box_lidar_global_lidar_round_trip():
    lidar2ego, ego2global = _pose_pair()
    boxes = np.array([[12.0, -3.0, -0.7, 4.6, 1.9, 1.6, 0.8, 3.0, -1.0],
                      [30.0, 25.0, 1.0, 10.0, 2.5, 3.5, math.pi - 0.01, -5.0, 2.0]])
    t, size, rot, vel = lidar_boxes_to_global(torch.tensor(boxes), lidar2ego, ego2global)
    back = global_boxes_to_lidar(t, size, rot, vel, lidar2ego, ego2global)
    np.testing.assert_allclose(back, boxes, atol=1e-9)
    # the pose moved the box: the global numbers differ from the LiDAR ones
    assert np.abs(t - boxes[:, :3]).min() > 0.1


def test_real_frame_annotations_come_back_as_the_index_boxes(real_frame, real_keyframe):
    """The tables' global annotations, taken to the LiDAR frame, are the index's boxes (centre, l w h, yaw)."""
    anns = {a["token"]: a for a in json.loads((real_frame / VERSION / "sample_annotation.json").read_text())}
    recs = [b for b in real_keyframe.boxes if b.class_name is not None]
    a = [anns[b.token] for b in recs]
    back = global_boxes_to_lidar([x["translation"] for x in a], [x["size"] for x in a], [x["rotation"] for x in a],
                                 np.zeros((len(a), 2)), real_keyframe.lidar2ego, real_keyframe.ego2global)
    np.testing.assert_allclose(back[:, :3], [b.center for b in recs], atol=1e-6)
    np.testing.assert_allclose(back[:, 3:6], [b.size_lwh for b in recs], atol=1e-9)
    dyaw = np.angle(np.exp(1j * (back[:, 6] - np.array([b.yaw for b in recs]))))
    assert np.abs(dyaw).max() < 1e-3  # the LiDAR is tilted against global: the heading projection differs slightly


def _det(rows, labels, scores=None) -> Detections:
    boxes = torch.tensor(rows, dtype=torch.float32).reshape(-1, 9)
    scores = torch.full((len(boxes),), 0.5) if scores is None else torch.tensor(scores)
    return Detections(boxes, scores, torch.tensor(labels, dtype=torch.int64))


def test_detections_to_submission_fields_and_range_drop(real_keyframe):
    k = real_keyframe
    car, ped = detection_label("car"), detection_label("pedestrian")
    # ego-frame distance ~45 m: inside the car range (50 m), outside the pedestrian range (40 m)
    far_lidar = (np.linalg.inv(k.lidar2ego) @ np.array([45.0, 0.0, 0.0, 1.0]))[:3]
    rows = [[*far_lidar, 4.5, 1.9, 1.6, 0.3, 1.0, 0.0], [*far_lidar, 0.7, 0.6, 1.7, 0.0, 0.0, 0.0],
            [5.0, 2.0, -1.0, 4.5, 1.9, 1.6, -1.0, 0.0, 0.1]]
    det = _det(rows, [car, ped, car], scores=[0.9, 0.8, 0.7])
    before = det.boxes.clone()
    out = detections_to_submission(k, det)
    assert torch.equal(det.boxes, before)  # input untouched
    assert [e["detection_name"] for e in out] == ["car", "car"]
    assert [e["detection_score"] for e in out] == pytest.approx([0.9, 0.7])
    assert all(type(e["detection_score"]) is float for e in out)  # the devkit asserts a float
    assert [e["attribute_name"] for e in out] == ["vehicle.moving", "vehicle.parked"]
    assert out[0]["size"] == pytest.approx([1.9, 4.5, 1.6])
    assert all(e["sample_token"] == k.token for e in out)
    t, _, rot, vel = lidar_boxes_to_global(det.boxes[[0, 2]], k.lidar2ego, k.ego2global)
    np.testing.assert_allclose([e["translation"] for e in out], t)
    np.testing.assert_allclose([e["rotation"] for e in out], rot)
    np.testing.assert_allclose([e["velocity"] for e in out], vel)
    # no range: every box is kept
    assert len(detections_to_submission(k, det, class_range={})) == 3


def test_detections_to_submission_is_float64_under_autocast(real_keyframe):
    det = _det([[5.123456, 2.0, -1.0, 4.5, 1.9, 1.6, -1.0, 0.0, 0.1]], [0])
    with torch.autocast("cpu", dtype=torch.bfloat16):
        inside = detections_to_submission(real_keyframe, det)
    assert inside == detections_to_submission(real_keyframe, det)
    assert all(type(v) is float for v in inside[0]["translation"])


def test_detections_to_submission_rejects_bad_detections(real_keyframe):
    with pytest.raises(ValueError, match="labels"):
        detections_to_submission(real_keyframe, _det([[0.0] * 9], [len(DETECTION_CLASSES)]))
    with pytest.raises(ValueError, match="non-finite"):
        detections_to_submission(real_keyframe, _det([[float("nan")] + [1.0] * 8], [0]))
    with pytest.raises(ValueError, match=r"\(M, 9\)"):
        detections_to_submission(real_keyframe, Detections(torch.zeros(2, 7), torch.zeros(2), torch.zeros(2).long()))


@pytest.mark.parametrize(
    ("name", "speed", "attr"),
    [
        ("car", 0.3, "vehicle.moving"), ("car", 0.2, "vehicle.parked"), ("bus", 1.0, "vehicle.moving"),
        ("bus", 0.0, "vehicle.stopped"), ("trailer", 0.0, "vehicle.parked"), ("bicycle", 2.0, "cycle.with_rider"),
        ("motorcycle", 0.1, "cycle.without_rider"), ("pedestrian", 1.0, "pedestrian.moving"),
        ("pedestrian", 0.1, "pedestrian.standing"), ("barrier", 3.0, ""), ("traffic_cone", 0.0, ""),
        ("construction_vehicle", 0.5, "vehicle.moving"), ("truck", float("nan"), "vehicle.parked"),
    ],
)
def test_official_attribute_rule(name, speed, attr):
    assert official_attribute(name, speed) == attr


def test_write_submission_layout_and_checks(tmp_path, real_keyframe):
    entries = detections_to_submission(real_keyframe, _det([[5.0, 2.0, -1.0, 4.5, 1.9, 1.6, -1.0, 0.0, 0.1]], [0]))
    path = write_submission(tmp_path / "sub" / "results.json", {real_keyframe.token: entries})
    data = json.loads(path.read_text())
    assert data["meta"] == {"use_camera": False, "use_lidar": True, "use_radar": False, "use_map": False,
                            "use_external": False}
    assert data["results"][real_keyframe.token] == entries
    with pytest.raises(ValueError, match="meta"):
        write_submission(tmp_path / "x.json", {}, meta={"use_lidar": True})
    with pytest.raises(ValueError, match="holds a box of sample"):
        write_submission(tmp_path / "x.json", {"other": entries})
