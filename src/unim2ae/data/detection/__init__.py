"""The 3-D detection fine-tuning data path: dataset, global augmentation, GT database + paste, CBGS, label fractions."""

from unim2ae.data.detection.cbgs import CBGSDataset, cbgs_indices
from unim2ae.data.detection.config import DetectionDataConfig
from unim2ae.data.detection.dataset import DetectionDataset
from unim2ae.data.detection.gt_database import (
    GTDatabase,
    ObjectSampler,
    build_gt_database,
    load_gt_database,
    save_gt_database,
)

__all__ = [
    "CBGSDataset",
    "DetectionDataConfig",
    "DetectionDataset",
    "GTDatabase",
    "ObjectSampler",
    "build_gt_database",
    "cbgs_indices",
    "load_gt_database",
    "save_gt_database",
]
