"""nuScenes-format data: index, dataset, synthetic world, augmentation, collate."""

from unim2ae.data.batch import Batch, Sample, collate
from unim2ae.data.config import DataConfig
from unim2ae.data.dataset import PretrainDataset
from unim2ae.data.errors import DataError
from unim2ae.data.nuscenes import CAMERAS, CLASSES, KeyframeRecord, NuScenesIndex

__all__ = [
    "CAMERAS",
    "CLASSES",
    "Batch",
    "DataConfig",
    "DataError",
    "KeyframeRecord",
    "NuScenesIndex",
    "PretrainDataset",
    "Sample",
    "collate",
]
