"""The segmentation models end to end on a synthetic scene with its real map rasters (MapGroundTruth through the
devkit): named terms, every parameter gets a gradient (camera-only, fusion-SST, MMIM), the official parameter
counts of the head, decoders, view transform and fuser by hand, the tiny camera model's loss falls on a fixed
batch (and, slow, overfits one scene: mIoU rises), bf16 autocast stays finite, and the batch's missing rasters
are a clear error."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from unim2ae.data.batch import collate
from unim2ae.data.detection.config import DetectionDataConfig
from unim2ae.data.detection.dataset import DetectionDataset
from unim2ae.data.segmentation import MapGroundTruth
from unim2ae.downstream.segmentation import (
    SEGMENTATION_LOSS_NAMES,
    MapIoU,
    SegmentationConfig,
    Segmenter,
)

SOURCE_WIDTH = 320  # the tests' synthetic images (tests/downstream/conftest.py)


def _small(modalities: str, fuser: str = "conv") -> tuple[SegmentationConfig, DetectionDataConfig]:
    """The tiny model on 64 x 192 images (8 x 24 features), one sweep."""
    cfg = SegmentationConfig.tiny(modalities, fuser)
    cfg = dataclasses.replace(cfg, vtransform=dataclasses.replace(cfg.vtransform, image_size=(64, 192),
                                                                  feature_size=(8, 24)))
    data = dataclasses.replace(DetectionDataConfig.tiny(), load_images=True, gt_paste_stop_epoch=-1)
    base = dataclasses.replace(data.base, image_size=(64, 192), resize_lim=(0.12, 0.13), test_resize=0.125,
                               num_sweeps=1)
    return cfg, dataclasses.replace(data, base=base.for_source_width(SOURCE_WIDTH))


def _batch_and_masks(root, index, cfg, data, n: int, train: bool):
    ds = DetectionDataset(index.keyframes, data, cfg.lidar.grid, train=train, seed=0)
    samples = [ds[i] for i in range(n)]
    gt = MapGroundTruth(root, "v1.0-mini", grid=cfg.output_grid)
    masks = torch.stack([torch.from_numpy(gt.masks(index.keyframes[i], s.lidar_aug.numpy()))
                         for i, s in enumerate(samples)])
    return collate(samples), masks


@pytest.mark.parametrize("modalities,fuser", [("camera", "conv"), ("both", "conv"), ("both", "mmim")])
def test_terms_and_every_parameter_gets_a_gradient(ft_synth_root, ft_synth_index, modalities, fuser):
    torch.manual_seed(0)
    cfg, data = _small(modalities, fuser)
    batch, masks = _batch_and_masks(ft_synth_root, ft_synth_index, cfg, data, 1, train=True)
    assert masks.shape == (1, 6, 100, 100) and bool(masks[:, 0].any())  # the synthetic roads are drawn
    model = Segmenter(cfg)
    out = model(batch, masks)
    assert tuple(out.terms) == SEGMENTATION_LOSS_NAMES
    assert out.logits.shape == (1, 6, 100, 100)
    torch.testing.assert_close(out.loss, sum(out.terms.values()))
    out.loss.backward()
    assert [n for n, p in model.named_parameters() if p.grad is None] == []
    zero = [n for n, p in model.named_parameters() if not bool(p.grad.abs().sum() > 0)]
    # MSDA starts with zero offsets and attention weights: no gradient for the level embedding at step 0
    assert zero == (["mmim.level_encoding.weight"] if fuser == "mmim" and modalities == "both" else [])
    encoders = {n.split(".")[0] for n, _ in model.named_parameters()}
    want = {"camera", "camera_neck", "vtransform", "decoder", "head"}
    if modalities == "both":
        want |= {"lidar", "attached"} | ({"fuser"} if fuser == "conv" else
                                          {"deblock_lidar", "deblock_camera", "mmim", "deblock_fusion"})
    assert encoders == want  # the pre-training names (camera, lidar, mmim) load by name
    probs = model.eval().predict(batch)
    assert probs.shape == (1, 6, 100, 100) and bool(((probs >= 0) & (probs <= 1)).all())


def _count(module) -> int:
    return sum(p.numel() for p in module.parameters())


def _conv_bn(cin: int, cout: int, k: int) -> int:
    return cin * cout * k * k + 2 * cout


def test_paper_camera_model_has_the_official_parameter_counts():
    model = Segmenter(SegmentationConfig.paper("camera"))
    # BEVSegmentationHead(256): two 3x3 conv (no bias) + BN, 1x1 conv to 6 with bias
    assert _count(model.head) == 2 * _conv_bn(256, 256, 3) + 256 * 6 + 6 == 1_182_214

    def stage(cin, cout, n):  # BasicBlocks; the first has a 1x1 conv + BN shortcut
        first = _conv_bn(cin, cout, 3) + _conv_bn(cout, cout, 3) + _conv_bn(cin, cout, 1)
        return first + (n - 1) * 2 * _conv_bn(cout, cout, 3)

    resnet = stage(80, 160, 2) + stage(160, 320, 2) + stage(320, 640, 2)
    assert _count(model.decoder.backbone) == resnet == 17_214_400
    lssfpn = _conv_bn(640 + 160, 256, 1) + _conv_bn(256, 256, 3) + _conv_bn(256, 256, 3)
    assert _count(model.decoder.neck) == lssfpn == 1_385_984
    # LSSTransform: depthnet 1x1 256 -> 118 + 80 with bias; downsample 3 x (3x3 80 -> 80 + BN)
    assert _count(model.vtransform) == 256 * 198 + 198 + 3 * _conv_bn(80, 80, 3)
    assert model.cfg.vtransform.grid.grid_size == (256, 256, 1) and model.cfg.decoder_grid.grid_size[:2] == (128, 128)
    assert model.cfg.decoder_grid.voxel_size[:2] == pytest.approx((0.8, 0.8))


def test_paper_fusion_models_follow_the_official_structure():
    conv = SegmentationConfig.paper("both", "conv")
    assert conv.lidar.grid.grid_size == (512, 512, 1) and conv.vtransform.grid.grid_size == (1024, 1024, 1)
    model = Segmenter(conv)
    assert _count(model.head) == 2 * _conv_bn(384, 384, 3) + 384 * 6 + 6 == 2_658_054
    assert _count(model.decoder) == 4_244_480 + 180_992  # SECOND + SECONDFPN, as the detector (tests/downstream)
    assert _count(model.fuser) == (80 + 128) * 128 * 9 + 2 * 128  # ConvFuser [80, 128] -> 128
    assert model.cfg.decoder_grid.grid_size[:2] == (128, 128)
    mmim = SegmentationConfig.paper("both", "mmim")
    assert mmim.lidar.grid.grid_size == (512, 512, 2) and mmim.vtransform.grid.grid_size == (1024, 1024, 4)
    assert mmim.vtransform.keep_z and mmim.camera_bev_size == (512, 512)


def test_missing_rasters_and_bad_configs_are_clear_errors(ft_synth_index):
    cfg, data = _small("camera")
    ds = DetectionDataset(ft_synth_index.keyframes, data, cfg.lidar.grid, train=False)
    model = Segmenter(cfg)
    with pytest.raises(ValueError, match="batch.masks"):
        model(collate([ds[0]]))
    with pytest.raises(ValueError, match="masks"):
        model(collate([ds[0]]), torch.zeros(1, 6, 200, 200, dtype=torch.bool))  # the raster grid is 100 x 100
    with pytest.raises(ValueError, match="LiDAR grid"):
        dataclasses.replace(SegmentationConfig.tiny("both"), vtransform=SegmentationConfig.tiny("camera").vtransform)


def _fit(model, batch, masks, steps: int) -> list[float]:
    opt = torch.optim.AdamW(model.parameters(), lr=3e-3, weight_decay=0.01)
    losses = []
    for _ in range(steps):
        model.train()
        out = model(batch, masks)
        opt.zero_grad()
        out.loss.backward()
        opt.step()
        losses.append(float(out.loss.detach()))
    return losses


def _miou(model, batch, masks) -> float:
    m = MapIoU()
    m.update(model.eval().predict(batch), masks)
    return m.compute().miou


def test_tiny_camera_model_loss_falls_on_a_fixed_batch(ft_synth_root, ft_synth_index):
    torch.manual_seed(0)
    cfg, data = _small("camera")
    batch, masks = _batch_and_masks(ft_synth_root, ft_synth_index, cfg, data, 2, train=False)
    losses = _fit(Segmenter(cfg), batch, masks, 12)
    assert losses[-1] < 0.5 * losses[0], losses


@pytest.mark.slow
def test_tiny_camera_model_overfits_one_synthetic_scene(ft_synth_root, ft_synth_index):
    """60 AdamW steps on the scene's two keyframes: eval mIoU 0.13 at init -> 0.53 measured (100 steps: 0.68)."""
    torch.manual_seed(0)
    cfg, data = _small("camera")
    batch, masks = _batch_and_masks(ft_synth_root, ft_synth_index, cfg, data, 2, train=False)
    model = Segmenter(cfg)
    before = _miou(model, batch, masks)
    _fit(model, batch, masks, 60)
    after = _miou(model, batch, masks)
    assert after > before + 0.25, (before, after)


def test_bf16_autocast_is_finite(ft_synth_root, ft_synth_index):
    torch.manual_seed(0)
    cfg, data = _small("camera")
    batch, masks = _batch_and_masks(ft_synth_root, ft_synth_index, cfg, data, 1, train=True)
    model = Segmenter(cfg)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = model(batch, masks)
    assert all(t.dtype == torch.float32 for t in out.terms.values())
    assert torch.isfinite(out.loss)
    out.loss.backward()
    assert all(torch.isfinite(p.grad).all() for p in model.parameters() if p.grad is not None)
    ref = Segmenter(cfg)
    ref.load_state_dict(model.state_dict())
    torch.testing.assert_close(out.loss.detach(), ref(batch, masks).loss.detach(), atol=0.05, rtol=0.05)
