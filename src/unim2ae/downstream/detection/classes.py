"""The 10 detection classes in the official fine-tuning order (BEVFusion ``object_classes``).

Labels index this tuple. It differs from the pre-training index's :data:`unim2ae.data.nuscenes.CLASSES`
(mmdet3d's default order); :func:`detection_label` maps a class name to its detection label.
"""

from __future__ import annotations

DETECTION_CLASSES: tuple[str, ...] = (
    "car",
    "truck",
    "construction_vehicle",
    "bus",
    "trailer",
    "barrier",
    "motorcycle",
    "bicycle",
    "pedestrian",
    "traffic_cone",
)
NUM_CLASSES = len(DETECTION_CLASSES)


def detection_label(class_name: str | None) -> int:
    """Index of ``class_name`` in :data:`DETECTION_CLASSES`; -1 for None or a non-detection class."""
    if class_name is None or class_name not in DETECTION_CLASSES:
        return -1
    return DETECTION_CLASSES.index(class_name)
