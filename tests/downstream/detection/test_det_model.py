"""TransFusion-L-SST end to end: named terms and gradients, the official parameter counts, the pre-training export
moving exactly the VFE + SST encoder weights, and the tiny detector overfitting one synthetic scene (devkit mAP)."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from unim2ae.commands.export import TRANSFER_PARTS, parts_of
from unim2ae.data.batch import collate
from unim2ae.data.detection.config import DetectionDataConfig
from unim2ae.data.detection.dataset import DetectionDataset
from unim2ae.downstream.detection.evaluate import evaluate_results
from unim2ae.downstream.detection.inference import predict, write_predictions
from unim2ae.downstream.detection.model import DETECTION_LOSS_NAMES, Detector, DetectorConfig
from unim2ae.downstream.init import LIDAR_PREFIXES, InitError, load_pretrained
from unim2ae.models.unim2ae import UniM2AE
from unim2ae.presets import tiny
from unim2ae.train.export import export_parts


def _data_cfg() -> DetectionDataConfig:
    cfg = dataclasses.replace(DetectionDataConfig.tiny(), gt_paste_stop_epoch=-1)
    return dataclasses.replace(cfg, base=dataclasses.replace(cfg.base, num_sweeps=1))


def _batch(index, train: bool):
    cfg = DetectorConfig.tiny()
    ds = DetectionDataset(index.keyframes, _data_cfg(), cfg.lidar.grid, train=train, seed=0)
    return ds, collate([ds[i] for i in range(len(ds))])


def test_tiny_detector_terms_and_every_parameter_gets_a_gradient(ft_synth_index):
    torch.manual_seed(0)
    _, batch = _batch(ft_synth_index, train=True)
    model = Detector(DetectorConfig.tiny())
    out = model(batch)
    assert tuple(out.terms) == DETECTION_LOSS_NAMES
    torch.testing.assert_close(out.loss, sum(out.terms.values()))
    out.loss.backward()
    # the heatmap head is trained by det_heatmap; proposal selection itself is not differentiated
    missing = [n for n, p in model.named_parameters() if p.grad is None or not bool(p.grad.abs().sum() > 0)]
    assert missing == []
    model.eval()
    dets = model.detect(batch)
    assert len(dets) == batch.batch_size
    assert all(d.boxes.shape == (model.cfg.head.num_proposals, 9) for d in dets)


def test_paper_detector_has_the_official_parameter_counts():
    model = Detector(DetectorConfig.paper())
    counts = model.parameter_counts()
    sst_layer = (3 * 128 * 128 + 3 * 128) + (128 * 128 + 128) + (128 * 256 + 256 + 256 * 128 + 128) + 2 * 256
    want = {
        "lidar.vfe": (11 * 64 + 2 * 64) + (128 * 128 + 2 * 128),  # the pre-training DynamicVFE, 5 -> 64 -> 128
        "lidar.encoder": 16 * sst_layer,  # SST v2: 8 blocks x 2 post-norm layers
        "attached": 3 * (128 * 128 * 9 + 2 * 128),  # three 3x3 convs (no bias) + BN
        "decoder": 4_244_480 + 180_992,  # SECOND [64,128,256] x [3,5,5] + SECONDFPN -> 384 (tests/downstream)
        "head": 887_454,  # TransFusion head (tests/downstream/detection/test_det_head.py)
    }
    assert counts == want
    assert model.head.feature_size == (180, 180) and model.grid.grid_size == (720, 720, 1)


def test_pretraining_export_moves_exactly_the_vfe_and_sst_encoder(tmp_path):
    torch.manual_seed(0)
    pre = UniM2AE(tiny())
    with torch.no_grad():  # make every tensor distinguishable from a fresh initialisation
        for p in pre.parameters():
            p.add_(torch.randn_like(p))
    path = tmp_path / "encoders.safetensors"
    export_parts(pre, parts_of(pre), path)
    det = Detector(DetectorConfig.tiny())  # another grid (128 x 128 pillars of 0.4 m) and the same widths
    before = {k: v.clone() for k, v in det.state_dict().items()}
    report = load_pretrained(det, path)
    lidar_keys = {k for k in before if k.startswith(LIDAR_PREFIXES)}
    assert set(report.loaded) == lidar_keys and report.missing == ()
    assert {k.split(".")[0] for k in report.unused} >= {"camera", "mmim", "lidar_to_volume", "camera_to_volume"}
    src = pre.state_dict()
    after = det.state_dict()
    for k, v in after.items():
        if k in lidar_keys:
            assert torch.equal(v, src[k]), k
        else:
            assert torch.equal(v, before[k]), k  # nothing else moved
    # a detector of another width does not fit: a clear error naming a tensor
    wide = DetectorConfig.paper()
    with pytest.raises(InitError, match="do not fit"):
        load_pretrained(Detector(dataclasses.replace(wide, lidar=dataclasses.replace(
            wide.lidar, point_cloud_range=(-9.6, -9.6, -5.0, 9.6, 9.6, 3.0)))), path)
    # an export without LiDAR parts
    cam_only = tmp_path / "camera.safetensors"
    export_parts(pre, {"camera_swin": TRANSFER_PARTS["camera_swin"]}, cam_only)
    with pytest.raises(InitError, match="holds none"):
        load_pretrained(Detector(DetectorConfig.tiny()), cam_only)
    with pytest.raises(InitError, match="no such"):
        load_pretrained(det, tmp_path / "missing.safetensors")


@pytest.mark.slow
def test_tiny_detector_overfits_one_synthetic_scene(ft_synth_root, ft_synth_index, tmp_path):
    """150 AdamW steps on the scene's two keyframes (test pipeline, no augmentation): devkit mAP on that
    scene goes from 0 at initialisation to > 0.15 (0.26 measured, ~1 min on one core)."""
    torch.manual_seed(0)
    ds, batch = _batch(ft_synth_index, train=False)
    keyframes = ft_synth_index.keyframes
    scene = [keyframes[0].scene_name]
    model = Detector(DetectorConfig.tiny())

    def m_ap(tag: str) -> float:
        write_predictions(tmp_path / f"{tag}.json", keyframes, predict(model, ds))
        return evaluate_results(tmp_path / f"{tag}.json", ft_synth_root, "v1.0-mini", scenes=scene).mAP

    before = m_ap("init")
    opt = torch.optim.AdamW(model.parameters(), lr=2e-3, weight_decay=0.01)
    losses = []
    for _ in range(150):
        model.train()
        out = model(batch)
        opt.zero_grad()
        out.loss.backward()
        opt.step()
        losses.append(float(out.loss.detach()))
    after = m_ap("trained")
    assert losses[-1] < 0.05 * losses[0]
    assert before < 0.05 and after > before + 0.15, (before, after)
