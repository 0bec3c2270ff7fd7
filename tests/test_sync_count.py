"""Host-synchronisation budget: the calls that would block the host on a GPU, counted on the CPU.

The bounds are the counts after the reductions of issue 15 (tiny pre-training forward 251 -> 54, backward 0;
tiny detector forward 44 -> 42). A new ``.item()``/``.tolist()``/``nonzero``/boolean mask/host copy in a hot
path fails this test; lower the bound when a sync is removed.
"""

from __future__ import annotations

import dataclasses
from dataclasses import replace

import pytest
import torch

from unim2ae.sync_counter import count_syncs

PRETRAIN_FORWARD_SYNCS = 49
PRETRAIN_BACKWARD_SYNCS = 0
DETECTOR_FORWARD_SYNCS = 39
DETECTOR_BACKWARD_SYNCS = 0


def test_counter_counts_each_kind_once_and_restores_torch():
    x = torch.arange(6.0)
    before = {name: getattr(torch.Tensor, name) for name in ("item", "__bool__", "__getitem__", "to")}
    with count_syncs(where=True) as c:
        x[2].item()
        x.tolist()
        bool(x[0])
        x[x > 2]
        x.unique()  # calls torch.unique inside: one sync, not two
        torch.nonzero(x)
        torch.where(x > 1)
        torch.where(x > 1, x, -x)  # elementwise: no sync
        x.repeat_interleave(torch.ones(6, dtype=torch.long))
        x.repeat_interleave(torch.ones(6, dtype=torch.long), output_size=6)  # sized: no sync
        x.cpu()
        x[torch.tensor([1, 2])]  # integer indexing: no sync
    assert c.by_name == {"Tensor.item": 1, "Tensor.tolist": 1, "Tensor.__bool__": 1, "Tensor[mask]": 1,
                         "Tensor.unique": 1, "torch.nonzero": 1, "torch.where(cond)": 1,
                         "Tensor.repeat_interleave": 1, "Tensor.cpu": 1}
    assert c.total == 9 and sum(c.by_site.values()) == 9
    assert all(k.endswith("@ <outside>") for k in c.by_site)  # called from a test, not from unim2ae
    assert {name: getattr(torch.Tensor, name) for name in before} == before
    assert "__bool__" not in vars(torch.Tensor)  # an inherited method is removed again, not shadowed


@pytest.fixture(scope="module")
def tiny_pretrain_batch(real_frame, tmp_path_factory):
    from unim2ae.data.batch import collate
    from unim2ae.data.config import DataConfig
    from unim2ae.data.dataset import PretrainDataset
    from unim2ae.data.nuscenes import NuScenesIndex
    from unim2ae.presets import tiny

    index = NuScenesIndex.build(real_frame, "v1.0-mini", cache_dir=tmp_path_factory.mktemp("sync_index"))
    dcfg = replace(DataConfig.paper(), image_size=(64, 192), resize_lim=(0.12, 0.125), num_sweeps=2)
    return collate([PretrainDataset(index, dcfg, tiny().lidar.grid, train=True, seed=0)[0]])


def test_tiny_pretraining_step_sync_budget(tiny_pretrain_batch):
    from unim2ae.models.unim2ae import UniM2AE
    from unim2ae.presets import tiny

    torch.manual_seed(0)
    model = UniM2AE(tiny())
    with count_syncs(where=True) as fwd:
        out = model(tiny_pretrain_batch, generator=torch.Generator().manual_seed(0))
    with count_syncs(where=True) as bwd:
        out.loss.backward()
    assert fwd.total > 0  # the counter sees the model (voxel and window counts are data-dependent)
    assert fwd.total <= PRETRAIN_FORWARD_SYNCS, fwd.by_site.most_common()
    assert bwd.total <= PRETRAIN_BACKWARD_SYNCS, bwd.by_site.most_common()


def test_tiny_detector_step_sync_budget(tmp_path):
    from unim2ae.data.batch import collate
    from unim2ae.data.detection.config import DetectionDataConfig
    from unim2ae.data.detection.dataset import DetectionDataset
    from unim2ae.data.nuscenes import NuScenesIndex
    from unim2ae.data.synthetic import CameraConfig, LidarConfig, SyntheticConfig, write_dataset
    from unim2ae.downstream.detection.model import Detector, DetectorConfig

    root = tmp_path / "dataroot"
    synth = SyntheticConfig(scenes=1, samples_per_scene=1, seed=0, camera=CameraConfig(image_size=(160, 90)),
                            lidar=LidarConfig(azimuth_steps=360))
    write_dataset(root, synth)
    index = NuScenesIndex.build(root, "v1.0-mini", cache_dir=tmp_path / "cache")
    cfg = dataclasses.replace(DetectionDataConfig.tiny(), gt_paste_stop_epoch=-1)
    cfg = dataclasses.replace(cfg, base=dataclasses.replace(cfg.base, num_sweeps=1))
    batch = collate([DetectionDataset(index.keyframes, cfg, DetectorConfig.tiny().lidar.grid, train=True, seed=0)[0]])
    torch.manual_seed(0)
    model = Detector(DetectorConfig.tiny())
    with count_syncs(where=True) as fwd:
        out = model(batch)
    with count_syncs(where=True) as bwd:
        out.loss.backward()
    assert fwd.total > 0
    assert fwd.total <= DETECTOR_FORWARD_SYNCS, fwd.by_site.most_common()
    assert bwd.total <= DETECTOR_BACKWARD_SYNCS, bwd.by_site.most_common()
