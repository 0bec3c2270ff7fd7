"""The tiny fusion (ConvFuser) segmenter overfits one synthetic scene: AdamW on its two keyframes (test pipeline,
no augmentation) lifts the pooled map mIoU on that scene clearly above its value at initialisation (measured on one
core: 0.13 -> 0.64 after 40 steps; ~30 s). The camera-only model's overfit test is
tests/downstream/segmentation/test_seg_model.py (0.13 -> 0.53 after 60 steps); this file ran it too (0.13 -> 0.48
after 50 steps) until the suite's time budget asked for one camera case."""

from __future__ import annotations

import pytest
import torch

from unim2ae.data.batch import collate
from unim2ae.downstream import run_config as frc
from unim2ae.downstream.segmentation import MapIoU, Segmenter
from unim2ae.train.run_config import DataSource


def _miou(model: Segmenter, batch, classes) -> float:
    model.eval()
    metric = MapIoU(classes)
    metric.update(model.predict(batch), batch.masks)
    return metric.compute().miou


@pytest.mark.slow
@pytest.mark.parametrize(("modalities", "steps"), [("both", 40)])
def test_tiny_segmenter_overfits_one_synthetic_scene(ft_synth_root, modalities, steps):
    cfg = frc.resolve_segmentation("tiny", DataSource(root=str(ft_synth_root)), modalities=modalities,
                                   source_width=320)
    ds = frc.build_segmentation_dataset(cfg, train=False)
    batch = collate([ds[i] for i in range(len(ds))])
    assert batch.masks[:, cfg.model.classes.index("drivable_area")].any()
    torch.manual_seed(0)
    model = Segmenter(cfg.model)
    before = _miou(model, batch, cfg.model.classes)
    opt = torch.optim.AdamW(model.parameters(), lr=2e-3, weight_decay=0.01)
    losses = []
    for _ in range(steps):
        model.train()
        out = model(batch)
        opt.zero_grad()
        out.loss.backward()
        opt.step()
        losses.append(float(out.loss.detach()))
    after = _miou(model, batch, cfg.model.classes)
    assert losses[-1] < 0.5 * losses[0], losses
    assert after > before + 0.2, (before, after)
