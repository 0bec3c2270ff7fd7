"""Detections -> the nuScenes detection submission (devkit JSON): key LiDAR frame -> ego -> global.

Axis names: ``M`` boxes of one sample. Boxes follow the project convention (``(M, 9)``
``(x, y, z, l, w, h, yaw, vx, vy)``, centre z, yaw counter-clockwise from +x in the key LiDAR frame); the
devkit wants, per box, the global ``translation`` (centre), ``size`` ``[w, l, h]``, ``rotation`` quaternion
``(w, x, y, z)``, global ``velocity`` ``(vx, vy)``, ``detection_name``, ``detection_score`` and
``attribute_name``.

Official behaviour reproduced (reference §11): boxes whose ego-frame BEV radius exceeds their class range
(the devkit config's ``class_range``) are dropped before the global transform, and the attribute is mmdet3d's
rule from the speed (:func:`official_attribute`). Pure numpy in float64 (torch inputs are detached and copied,
never modified).
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping
from pathlib import Path

import numpy as np
import torch

from unim2ae.data.records import KeyframeRecord
from unim2ae.downstream.detection.classes import DETECTION_CLASSES, NUM_CLASSES
from unim2ae.downstream.detection.outputs import Detections
from unim2ae.geometry.transforms import invert_rigid

# mmdet3d NuScenesDataset.DefaultAttribute: the attribute of a class when the speed rule does not decide.
DEFAULT_ATTRIBUTE: dict[str, str] = {
    "car": "vehicle.parked",
    "truck": "vehicle.parked",
    "construction_vehicle": "vehicle.parked",
    "bus": "vehicle.moving",
    "trailer": "vehicle.parked",
    "barrier": "",
    "motorcycle": "cycle.without_rider",
    "bicycle": "cycle.without_rider",
    "pedestrian": "pedestrian.moving",
    "traffic_cone": "",
}
MOVING_SPEED = 0.2  # m/s; strictly above it a box counts as moving (official rule)
_VEHICLES = ("car", "construction_vehicle", "bus", "truck", "trailer")
_CYCLES = ("bicycle", "motorcycle")
# The devkit's meta block: which inputs the method used.
META_KEYS = ("use_camera", "use_lidar", "use_radar", "use_map", "use_external")
LIDAR_ONLY_META: dict[str, bool] = {
    "use_camera": False, "use_lidar": True, "use_radar": False, "use_map": False, "use_external": False,
}


def official_attribute(class_name: str, speed: float) -> str:
    """mmdet3d's attribute for a predicted box of ``class_name`` moving at ``speed`` m/s.

    Moving (``speed > 0.2``): vehicles ``vehicle.moving``, cycles ``cycle.with_rider``, others their default.
    Not moving: pedestrian ``pedestrian.standing``, bus ``vehicle.stopped``, others their default
    (:data:`DEFAULT_ATTRIBUTE`). A NaN speed counts as not moving.
    """
    if class_name not in DEFAULT_ATTRIBUTE:
        raise ValueError(f"unknown detection class {class_name!r}; known: {DETECTION_CLASSES}")
    if speed > MOVING_SPEED:
        if class_name in _VEHICLES:
            return "vehicle.moving"
        if class_name in _CYCLES:
            return "cycle.with_rider"
    else:
        if class_name == "pedestrian":
            return "pedestrian.standing"
        if class_name == "bus":
            return "vehicle.stopped"
    return DEFAULT_ATTRIBUTE[class_name]


def devkit_class_range(config: str = "detection_cvpr_2019") -> dict[str, float]:
    """Class name -> evaluation radius in metres, from the devkit's detection config."""
    from nuscenes.eval.common.config import config_factory

    return {k: float(v) for k, v in config_factory(config).class_range.items()}


# ---- frames -----------------------------------------------------------------------------------
def _quaternion_wxyz(rot: np.ndarray) -> np.ndarray:
    from pyquaternion import Quaternion

    q = Quaternion(matrix=np.asarray(rot, dtype=np.float64), atol=1e-6)
    return np.array([q.w, q.x, q.y, q.z])


def _check_pose(name: str, m: np.ndarray) -> np.ndarray:
    m = np.asarray(m, dtype=np.float64)
    if m.shape != (4, 4) or not np.isfinite(m).all():
        raise ValueError(f"{name} must be a finite (4, 4) matrix, got shape {m.shape}")
    return m


def _check_boxes(boxes) -> np.ndarray:
    if isinstance(boxes, torch.Tensor):
        boxes = boxes.detach().to("cpu", torch.float64).numpy()
    boxes = np.array(boxes, dtype=np.float64)  # a copy: the input is never touched
    if boxes.ndim != 2 or boxes.shape[1] != 9:
        raise ValueError(f"boxes must be (M, 9) (x, y, z, l, w, h, yaw, vx, vy), got shape {boxes.shape}")
    return boxes


def lidar_boxes_to_global(
    boxes, lidar2ego: np.ndarray, ego2global: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Key-LiDAR boxes -> global devkit fields.

    Args:
        boxes: ``(M, 9)`` ``(x, y, z, l, w, h, yaw, vx, vy)`` in the key LiDAR frame (numpy or torch).
        lidar2ego, ego2global: ``(4, 4)`` float64 rigid transforms of the key LiDAR sweep.
    Returns:
        translation ``(M, 3)`` global box centres, size ``(M, 3)`` ``[w, l, h]``, rotation ``(M, 4)``
        quaternions ``(w, x, y, z)`` (box -> global), velocity ``(M, 2)`` global ``(vx, vy)``; float64.
    """
    boxes = _check_boxes(boxes)
    lidar2global = _check_pose("ego2global", ego2global) @ _check_pose("lidar2ego", lidar2ego)
    r = lidar2global[:3, :3]
    translation = boxes[:, :3] @ r.T + lidar2global[:3, 3]
    size_wlh = boxes[:, [4, 3, 5]]
    # q_global = q_lidar2global * q_yaw, q_yaw = (cos yaw/2, 0, 0, sin yaw/2): the Hamilton product, vectorised
    w1, x1, y1, z1 = _quaternion_wxyz(r)
    c, s = np.cos(boxes[:, 6] / 2), np.sin(boxes[:, 6] / 2)
    rotation = np.stack([w1 * c - z1 * s, x1 * c + y1 * s, y1 * c - x1 * s, w1 * s + z1 * c], axis=1)
    # velocity is a direction: rotate (vx, vy, 0) only, keep the global (vx, vy)
    v = np.concatenate([boxes[:, 7:9], np.zeros((len(boxes), 1))], axis=1)
    velocity = (v @ r.T)[:, :2]
    return translation, size_wlh, rotation, velocity


def global_boxes_to_lidar(
    translation, size_wlh, rotation_wxyz, velocity, lidar2ego: np.ndarray, ego2global: np.ndarray
) -> np.ndarray:
    """The inverse of :func:`lidar_boxes_to_global`: devkit fields -> ``(M, 9)`` float64 key-LiDAR boxes.

    Args:
        translation ``(M, 3)``, size_wlh ``(M, 3)``, rotation_wxyz ``(M, 4)``, velocity ``(M, 2)`` (global).
    The yaw is the box heading projected on the LiDAR x-y plane (pitch and roll are dropped); the velocity is
    taken to lie in the LiDAR x-y plane. Both are exact for boxes made by :func:`lidar_boxes_to_global`.
    """
    from pyquaternion import Quaternion

    translation = np.asarray(translation, dtype=np.float64).reshape(-1, 3)
    m = len(translation)
    size_wlh = np.asarray(size_wlh, dtype=np.float64).reshape(m, 3)
    rotation_wxyz = np.asarray(rotation_wxyz, dtype=np.float64).reshape(m, 4)
    velocity = np.asarray(velocity, dtype=np.float64).reshape(m, 2)
    global2lidar = invert_rigid(_check_pose("ego2global", ego2global) @ _check_pose("lidar2ego", lidar2ego))
    r = global2lidar[:3, :3]
    center = translation @ r.T + global2lidar[:3, 3]
    heading = np.stack([r @ Quaternion(q).rotation_matrix[:, 0] for q in rotation_wxyz]) if m else np.zeros((0, 3))
    yaw = np.arctan2(heading[:, 1], heading[:, 0])
    # the devkit keeps the global (vx, vy) only; a project box moves in the LiDAR x-y plane, so the LiDAR
    # (vx, vy) solves lidar2global[:2, :2] @ v_lidar = v_global exactly (undoes lidar_boxes_to_global)
    v = np.linalg.solve(r.T[:2, :2], velocity.T).T if m else np.zeros((0, 2))
    return np.concatenate([center, size_wlh[:, [1, 0, 2]], yaw[:, None], v], axis=1)


# ---- submission ---------------------------------------------------------------------------------
def detections_to_submission(
    keyframe: KeyframeRecord, det: Detections, class_range: Mapping[str, float] | None = None
) -> list[dict]:
    """The devkit result entries of one sample.

    Args:
        keyframe: the sample (its token and its ``lidar2ego`` / ``ego2global``).
        det: ``boxes (M, 9)`` in the key LiDAR frame, ``scores (M,)``, ``labels (M,)`` indexing
            :data:`DETECTION_CLASSES`.
        class_range: class -> radius (m); boxes whose ego-frame BEV distance exceeds it are dropped
            (official). Default: the devkit's ``detection_cvpr_2019`` ranges; pass ``{}`` to keep every box.
    Returns:
        one dict per kept box, in the devkit's ``DetectionBox.serialize`` layout (plain Python floats).
    Raises:
        ValueError: shapes disagree, a label is outside the 10 classes, a box or score is not finite.
    """
    boxes = _check_boxes(det.boxes)
    scores = det.scores.detach().to("cpu", torch.float64).numpy().reshape(-1)
    labels = det.labels.detach().to("cpu", torch.int64).numpy().reshape(-1)
    if not len(boxes) == len(scores) == len(labels):
        raise ValueError(f"sample {keyframe.token}: {len(boxes)} boxes, {len(scores)} scores, {len(labels)} labels")
    if len(labels) and (labels.min() < 0 or labels.max() >= NUM_CLASSES):
        raise ValueError(f"sample {keyframe.token}: labels must lie in [0, {NUM_CLASSES}), got {labels.tolist()}")
    if not (np.isfinite(boxes).all() and np.isfinite(scores).all()):
        raise ValueError(f"sample {keyframe.token}: detections hold non-finite boxes or scores")
    ranges = devkit_class_range() if class_range is None else dict(class_range)
    if ranges:
        ego_xyz = boxes[:, :3] @ keyframe.lidar2ego[:3, :3].T + keyframe.lidar2ego[:3, 3]
        radius = np.linalg.norm(ego_xyz[:, :2], axis=1)
        limit = np.array([ranges.get(DETECTION_CLASSES[k], np.inf) for k in labels])
        keep = radius <= limit
        boxes, scores, labels = boxes[keep], scores[keep], labels[keep]
    translation, size, rotation, velocity = lidar_boxes_to_global(boxes, keyframe.lidar2ego, keyframe.ego2global)
    speed = np.linalg.norm(velocity, axis=1)  # the official rule reads the global (vx, vy)
    out = []
    for i, k in enumerate(labels):
        name = DETECTION_CLASSES[k]
        out.append(
            {
                "sample_token": keyframe.token,
                "translation": translation[i].tolist(),
                "size": size[i].tolist(),
                "rotation": rotation[i].tolist(),
                "velocity": velocity[i].tolist(),
                "detection_name": name,
                "detection_score": float(scores[i]),
                "attribute_name": official_attribute(name, float(speed[i])),
            }
        )
    return out


def write_submission(
    path: str | Path, results: Mapping[str, list[dict]], meta: Mapping[str, bool] | None = None
) -> Path:
    """Write ``{"meta": ..., "results": {sample_token: [box dict, ...]}}`` atomically (temp file + rename).

    Args:
        results: sample token -> the entries of :func:`detections_to_submission` (every box's
            ``sample_token`` must equal its key; an empty list is a sample with no detection).
        meta: the devkit's five ``use_*`` flags (:data:`META_KEYS`); default LiDAR only.
    """
    meta = dict(LIDAR_ONLY_META if meta is None else meta)
    if set(meta) != set(META_KEYS) or not all(isinstance(v, bool) for v in meta.values()):
        raise ValueError(f"meta must hold exactly the booleans {META_KEYS}, got {meta}")
    for token, entries in results.items():
        for e in entries:
            if e.get("sample_token") != token:
                raise ValueError(f"results[{token!r}] holds a box of sample {e.get('sample_token')!r}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    tmp.write_text(json.dumps({"meta": meta, "results": {k: list(v) for k, v in results.items()}}))
    os.replace(tmp, path)
    return path
