"""The full pre-training model: end to end on the real frame, ablations, parameter counts, loss going down."""

from __future__ import annotations

import dataclasses
from dataclasses import replace

import pytest
import torch

from unim2ae.data.batch import collate
from unim2ae.data.config import DataConfig
from unim2ae.data.dataset import PretrainDataset
from unim2ae.data.nuscenes import NuScenesIndex
from unim2ae.losses import weighted_sum
from unim2ae.models.unim2ae import UniM2AE
from unim2ae.presets import bev, paper, preset, tiny


@pytest.fixture(scope="module")
def tiny_batch(real_frame, tmp_path_factory):
    """The real keyframe, augmented, at a small image size (64 x 192) for the tiny preset."""
    index = NuScenesIndex.build(real_frame, "v1.0-mini", cache_dir=tmp_path_factory.mktemp("model_index"))
    dcfg = replace(DataConfig.paper(), image_size=(64, 192), resize_lim=(0.12, 0.125), num_sweeps=2)
    return collate([PretrainDataset(index, dcfg, tiny().lidar.grid, train=True, seed=0)[0]])


def _wake_zero_init(model: torch.nn.Module) -> None:
    """MSDA starts with zero offset/attention weights, which leaves the level embedding without a
    gradient at step 0 (as official); nudge them so every parameter's gradient path is exercised."""
    for name, p in model.named_parameters():
        if name.endswith(("sampling_offsets.weight", "attention_weights.weight")):
            torch.nn.init.normal_(p, std=0.01)


def test_tiny_forward_backward_every_parameter_gets_a_gradient(tiny_batch):
    # at the official init every parameter is in the graph (DDP runs with find_unused_parameters=False)
    model = UniM2AE(tiny())
    model(tiny_batch, generator=torch.Generator().manual_seed(0)).loss.backward()
    unused = [n for n, p in model.named_parameters() if p.grad is None]
    assert not unused, unused
    model = UniM2AE(tiny())
    _wake_zero_init(model)
    out = model(tiny_batch, generator=torch.Generator().manual_seed(0))
    assert set(out.terms) == set(model.cfg.loss_names)
    assert torch.isfinite(out.loss)
    torch.testing.assert_close(out.loss, sum(out.terms.values()))  # official weights: all 1
    out.loss.backward()
    missing = [n for n, p in model.named_parameters() if p.grad is None or not bool(p.grad.abs().sum() > 0)]
    assert not missing, missing
    assert all(bool(torch.isfinite(p.grad).all()) for p in model.parameters())
    n_img = tiny_batch.images.shape[0] * tiny_batch.images.shape[1]
    assert out.camera_mask.shape[0] == n_img and out.camera_pred.shape[:2] == out.camera_mask.shape
    assert out.lidar_predictions.occupancy_logit.shape[0] == out.lidar.coords_bzyx.shape[0]


@pytest.mark.parametrize(
    "change",
    [
        {"modalities": "lidar"},
        {"modalities": "camera"},
        {"mmim": False},
        {"mmim_mode": "channel_concat"},
        {"bev": True},
    ],
    ids=["lidar-only", "camera-only", "no-mmim", "channel-concat", "bev"],
)
def test_ablations_run(tiny_batch, change):
    cfg = tiny()
    if "modalities" in change:
        cfg = replace(cfg, modalities=change["modalities"])
    elif "bev" in change:
        cfg = bev(cfg)
    else:
        cfg = replace(cfg, fusion=replace(cfg.fusion, **change))
    model = UniM2AE(cfg)
    out = model(tiny_batch, generator=torch.Generator().manual_seed(1))
    assert set(out.terms) == set(cfg.loss_names) and torch.isfinite(out.loss)
    out.loss.backward()
    assert (model.mmim is None) == (change.get("mmim") is False)
    if "bev" in change:
        assert model.volume_grid.grid_size[2] == 1


def test_weighted_sum_rejects_unknown_and_missing_names():
    t = {"a": torch.tensor(1.0), "b": torch.tensor(2.0)}
    assert float(weighted_sum(t, {"a": 1.0, "b": 0.5})) == 2.0
    with pytest.raises(KeyError, match="without a weight"):
        weighted_sum(t, {"a": 1.0})
    with pytest.raises(KeyError, match="without a term"):
        weighted_sum(t, {"a": 1.0, "b": 1.0, "c": 1.0})
    with pytest.raises(KeyError, match="unknown model preset"):
        preset("huge")


def _official_counts() -> dict[str, int]:
    """Parameter counts of every official component, written out by hand from reference §2-§6 and §13."""
    conv3 = 27
    deblock_lidar = 128 * 192 * conv3 + 2 * 192  # Conv3d 128->192 (no bias) + GN
    D, F = 256, 512
    sca = (D * 64 + 64) + (D * 32 + 32) + 2 * (D * D + D)  # offsets 8x1x4x2, weights 8x1x4, value, out
    layer = sca + 2 * D + (D * F + F + F * D + D) + 2 * D + 2 * (D * D * conv3 + 2 * D)
    vt = (768 * D + D) + 6 * D + D + 100 * 100 * D + 6 * layer
    vt += D * D * 8 + 2 * D + D * 192 * conv3 + 2 * 192  # deblock_camera
    C, Fm = 192, 768
    mmim_layer = (C * 192 + 192) + (C * 64 + 64) + 2 * (C * C + C) + 2 * C + (C * Fm + Fm + Fm * C + C) + 2 * C
    mmim = 3 * mmim_layer + 2 * C  # + level_encoding
    sst_layer = (3 * 128 * 128 + 3 * 128) + (128 * 128 + 128) + (128 * 256 + 256 + 256 * 128 + 128) + 2 * 256
    vit_block = 2 * 1024 + (512 * 1536 + 1536) + (512 * 512 + 512) + (512 * 2048 + 2048 + 2048 * 512 + 512)
    return {
        "lidar.vfe": (11 * 64 + 2 * 64) + (128 * 128 + 2 * 128),  # §2.2: Linear (no bias) + BN, twice
        "lidar.encoder": 16 * sst_layer,  # §2.4: 8 blocks x 2 post-norm layers, 128-d, FFN 256
        "lidar_decoder": 12 * sst_layer + 128,  # §2.5: 6 blocks x 2 layers + the mask token
        "camera": 28_288_354 - (768 * 1000 + 1000),  # the standard Swin-T, without its ImageNet head
        "camera_grid": 768,  # the camera mask token
        "camera_decoder": (768 * 512 + 512) + vit_block + 1024 + (512 * 3072 + 3072),  # §3.2 (fixed pos. embed)
        "lidar_to_volume": deblock_lidar,
        "camera_to_volume": vt,
        "mmim": mmim,
        "volume_to_image": 192 * 768 + 768,
        "lidar_heads": (1 + 1 + 30) * (192 + 1),  # occ 192->1, npts 192->1, chamfer 192->30 (1x1 convs)
    }


def test_paper_preset_builds_with_the_official_parameter_counts():
    model = UniM2AE(paper())
    counts = model.parameter_counts()
    print({k: f"{v / 1e6:.3f}M" for k, v in counts.items()}, f"total {sum(counts.values()) / 1e6:.2f}M")
    want = _official_counts()
    assert set(counts) == set(want)
    for name in want:
        assert counts[name] == want[name], (name, counts[name], want[name])
    assert model.camera_to_volume.camera_grid.grid_size == (100, 100, 1)
    assert model.volume_grid.grid_size == (200, 200, 2)


@pytest.mark.slow
def test_short_run_on_the_real_frame_lowers_the_loss(tiny_batch):
    torch.manual_seed(0)
    model = UniM2AE(tiny())
    opt = torch.optim.AdamW(model.parameters(), lr=2e-3)
    losses = []
    for _ in range(8):
        out = model(tiny_batch, generator=torch.Generator().manual_seed(0))  # same masks every step
        opt.zero_grad()
        out.loss.backward()
        opt.step()
        losses.append(out.loss.item())
    assert losses[-1] < 0.9 * losses[0], losses


def test_config_round_trips_through_overrides(tmp_path):
    from unim2ae.config import apply_overrides, dump_yaml, load_yaml
    from unim2ae.models.unim2ae import UniM2AEConfig

    cfg = apply_overrides(tiny(), ["fusion.mmim=false", "modalities=lidar", "loss_weights.lidar_occupancy=2"])
    assert not cfg.fusion.mmim and cfg.modalities == "lidar" and cfg.loss_weights.lidar_occupancy == 2.0
    dump_yaml(cfg, tmp_path / "m.yaml")
    assert load_yaml(UniM2AEConfig, tmp_path / "m.yaml") == cfg
    assert dataclasses.asdict(cfg) == dataclasses.asdict(load_yaml(UniM2AEConfig, tmp_path / "m.yaml"))
