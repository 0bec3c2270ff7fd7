"""Ground truth used as the prediction scores IoU 1 for every class present, through :class:`MapIoU` and the
rasters of a synthetic dataroot's map expansion (the augmented training samples and the test-mode ones)."""

from __future__ import annotations

import pytest
import torch

from unim2ae.data.batch import collate
from unim2ae.downstream import run_config as frc
from unim2ae.downstream.segmentation import MapIoU
from unim2ae.train.run_config import DataSource


@pytest.fixture(scope="module")
def seg_dataset_cfg(ft_synth_root):
    return frc.resolve_segmentation("tiny", DataSource(root=str(ft_synth_root)), source_width=320)


@pytest.mark.parametrize("train", [False, True])
def test_ground_truth_as_prediction_gives_iou_one_per_present_class(seg_dataset_cfg, train):
    dataset = frc.build_segmentation_dataset(seg_dataset_cfg, train=train)
    classes = seg_dataset_cfg.model.classes
    metric, noisy = MapIoU(classes), MapIoU(classes)
    present = torch.zeros(len(classes), dtype=torch.bool)
    for i in range(len(dataset)):
        masks = collate([dataset[i]]).masks  # [1, K, X', Y'] bool
        assert masks.shape[2:] == seg_dataset_cfg.model.output_grid.shape
        present |= masks.flatten(2).any(-1)[0]
        metric.update(masks.float(), masks)
        # the same masks with a tenth of the pixels flipped: below 1 wherever the class is present
        flip = torch.rand(masks.shape) < 0.1
        noisy.update((masks ^ flip).float(), masks)
    assert present[classes.index("drivable_area")] and int(present.sum()) >= 3
    res, worse = metric.compute(), noisy.compute()
    torch.testing.assert_close(res.iou[present], torch.ones_like(res.iou[present]), atol=1e-6, rtol=0)
    assert (res.best[~present] == 0).all()  # no pixel either way: TP = FP = FN = 0 -> 0 / eps
    assert (worse.best[present] < 0.95).all()
    tp, fp, fn = metric.counts
    assert (fp == 0).all() and (fn == 0).all() and (tp[present] > 0).all()
