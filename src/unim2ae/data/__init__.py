"""nuScenes-format data: index, dataset, synthetic world, augmentation, collate."""

from unim2ae.data.batch import Batch, Sample, collate

__all__ = ["Batch", "Sample", "collate"]
