"""The BEV map-segmentation dataset: the detection pipeline's points, images and augmentation (no GT paste) plus the
six map rasters of each sample under its own augmentation (official ``LoadBEVSegmentation`` after
``GlobalRotScaleTrans`` and ``RandomFlip3D``, reference §2.2 rows 7-9, §7.2).
"""

from __future__ import annotations

import dataclasses

import torch

from unim2ae.data.batch import Sample
from unim2ae.data.detection.config import DetectionDataConfig
from unim2ae.data.detection.dataset import DetectionDataset, select_rows, timestamps_of
from unim2ae.data.detection.fraction import label_fraction_rows
from unim2ae.data.segmentation.ground_truth import MapGroundTruth
from unim2ae.geometry.voxel_grid import VoxelGrid


class SegmentationDataset(torch.utils.data.Dataset):
    """``dataset[i]`` -> :class:`Sample` with ``masks (6, X, Y)`` bool (x-major, ``SEG_CLASSES`` order).

    Args:
        keyframes, cfg, grid, train, seed: as :class:`~unim2ae.data.detection.dataset.DetectionDataset` (the GT paste
            is switched off: the official segmentation configs never paste; ``cfg.label_fraction`` keeps the same
            keyframes as for detection).
        ground_truth: the rasters of the dataroot (its cache is shared by every item of this process).
    """

    def __init__(self, keyframes, cfg: DetectionDataConfig, grid: VoxelGrid, ground_truth: MapGroundTruth,
                 train: bool = True, seed: int = 0) -> None:
        cfg = dataclasses.replace(cfg, gt_paste_stop_epoch=-1)
        self.samples = _SegmentationSamples(keyframes, cfg, grid, train=train, seed=seed)
        self.ground_truth = ground_truth

    @property
    def keyframes(self):
        return self.samples.keyframes

    def __len__(self) -> int:
        return len(self.samples)

    def set_epoch(self, epoch: int) -> None:
        self.samples.set_epoch(epoch)

    def __getitem__(self, index: int) -> Sample:
        sample = self.samples[index]
        masks = self.ground_truth.masks(self.samples.keyframes[index], sample.lidar_aug.double().numpy())
        return dataclasses.replace(sample, masks=torch.from_numpy(masks.copy()))


class _SegmentationSamples(DetectionDataset):
    """The detection pipeline without the box requirement: a segmentation split may lack annotations."""

    def __init__(self, keyframes, cfg, grid, train, seed):
        super().__init__(keyframes, cfg, grid, train=False, seed=seed)
        self.train = train  # augmentation on in training; the annotation check of the base class is skipped
        if train and cfg.label_fraction < 1.0:  # the detection rule: by timestamp, kept by index modulo 5
            self.keyframes = select_rows(self.keyframes,
                                         label_fraction_rows(timestamps_of(self.keyframes), cfg.label_fraction))
