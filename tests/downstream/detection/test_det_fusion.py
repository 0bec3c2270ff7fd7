"""The fusion detectors (BEVFusion-SST with ConvFuser, UniM2AE w/MMIM): camera path shapes and gradients, the
paper configurations' structure, and both tiny detectors overfitting one synthetic scene (devkit mAP)."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from unim2ae.data.batch import collate
from unim2ae.data.detection.config import DetectionDataConfig
from unim2ae.data.detection.dataset import DetectionDataset
from unim2ae.downstream.detection.evaluate import evaluate_results
from unim2ae.downstream.detection.inference import predict, write_predictions
from unim2ae.downstream.detection.model import Detector, DetectorConfig, with_camera

SOURCE_WIDTH = 320  # the tests' synthetic images (tests/downstream/conftest.py)
STEPS = {"conv": 100, "mmim": 60}  # overfitting steps (MMIM steps cost ~2x)


def _small(fuser: str) -> tuple[DetectorConfig, DetectionDataConfig]:
    """The tiny fusion detector on 64 x 192 images (8 x 24 features) and one sweep: a fast CPU variant."""
    cfg = with_camera(DetectorConfig.tiny(), fuser)
    cfg = dataclasses.replace(cfg, vtransform=dataclasses.replace(cfg.vtransform, image_size=(64, 192),
                                                                  feature_size=(8, 24)))
    data = dataclasses.replace(DetectionDataConfig.tiny(), load_images=True, gt_paste_stop_epoch=-1)
    base = dataclasses.replace(data.base, image_size=(64, 192), resize_lim=(0.12, 0.13), test_resize=0.125,
                               num_sweeps=1)
    return cfg, dataclasses.replace(data, base=base.for_source_width(SOURCE_WIDTH))


@pytest.mark.parametrize("fuser", ["conv", "mmim"])
def test_fusion_detector_trains_every_parameter(ft_synth_index, fuser):
    torch.manual_seed(0)
    cfg, data = _small(fuser)
    ds = DetectionDataset(ft_synth_index.keyframes, data, cfg.lidar.grid, train=True, seed=0)
    batch = collate([ds[0]])
    model = Detector(cfg)
    out = model(batch)
    out.loss.backward()
    assert [n for n, p in model.named_parameters() if p.grad is None] == []  # all in the graph (DDP)
    zero = [n for n, p in model.named_parameters() if not bool(p.grad.abs().sum() > 0)]
    # MSDA starts with zero offsets and attention weights, which leaves the level embedding without a gradient
    # at step 0 (as in pre-training: tests/models/test_unim2ae.py)
    assert zero == (["mmim.level_encoding.weight"] if fuser == "mmim" else [])
    camera = model.camera_map(batch)
    X, Y, Z = cfg.lidar.grid.grid_size
    want = (1, cfg.vtransform.out_channels, X, Y) + ((Z,) if fuser == "mmim" else ())
    assert tuple(camera.shape) == want
    with pytest.raises(ValueError, match="camera images"):
        no_images = DetectionDataset(ft_synth_index.keyframes, dataclasses.replace(data, load_images=False),
                                     cfg.lidar.grid, train=False)
        model(collate([no_images[0]]))


def test_paper_fusion_detectors_follow_the_official_structure():
    conv = Detector(with_camera(DetectorConfig.paper(), "conv"))
    count = lambda m: sum(p.numel() for p in m.parameters())  # noqa: E731
    assert count(conv.fuser) == (80 + 128) * 128 * 9 + 2 * 128  # ConvFuser [80, 128] -> 128
    assert count(conv.camera) == 28_288_354 - (768 * 1000 + 1000) + 2 * (192 + 384)  # Swin-T + norm1, norm2
    mmim = Detector(with_camera(DetectorConfig.paper(), "mmim"))
    assert mmim.attached.convs[0][0].weight.shape == (128, 128, 3, 3, 3)  # Conv3d attached convs
    assert mmim.cfg.lidar.grid.grid_size == (720, 720, 2)
    assert count(mmim.deblock_lidar) == 128 * 192 * 27 + 2 * 192
    assert count(mmim.deblock_camera) == 80 * 192 * 27 + 2 * 192


@pytest.mark.slow
@pytest.mark.parametrize("fuser", ["conv", "mmim"])
def test_tiny_fusion_detector_overfits_one_synthetic_scene(ft_synth_root, ft_synth_index, tmp_path, fuser):
    """AdamW steps (conv 100, mmim 60) on the scene's two keyframes (test pipeline): devkit mAP 0 at initialisation,
    > 0.1 after (0.30 measured for both after 100 steps; ~1 min each on one core)."""
    torch.manual_seed(0)
    cfg, data = _small(fuser)
    keyframes = ft_synth_index.keyframes
    ds = DetectionDataset(keyframes, data, cfg.lidar.grid, train=False, seed=0)
    batch = collate([ds[i] for i in range(len(ds))])
    model = Detector(cfg)

    def m_ap(tag: str) -> float:
        write_predictions(tmp_path / f"{tag}.json", keyframes, predict(model, ds))
        return evaluate_results(tmp_path / f"{tag}.json", ft_synth_root, "v1.0-mini",
                                scenes=[keyframes[0].scene_name]).mAP

    before = m_ap("init")
    opt = torch.optim.AdamW(model.parameters(), lr=2e-3, weight_decay=0.01)
    for _ in range(STEPS[fuser]):
        model.train()
        out = model(batch)
        opt.zero_grad()
        out.loss.backward()
        opt.step()
    after = m_ap("trained")
    assert before < 0.05 and after > before + 0.1, (before, after)
