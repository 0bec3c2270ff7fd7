"""Inputs and computation of the pinned pre-training losses (tests/models/test_unim2ae_pinned.py).

``python tests/models/pinned_losses.py OUT.json`` re-records them (one intra-op thread, as the tests run).
"""

from __future__ import annotations

import json
import math
import sys
import zlib
from dataclasses import replace
from pathlib import Path

import torch

from unim2ae.data.batch import collate
from unim2ae.data.config import DataConfig
from unim2ae.data.dataset import PretrainDataset
from unim2ae.data.nuscenes import NuScenesIndex
from unim2ae.data.synthetic import CameraConfig, LidarConfig, SyntheticConfig, write_dataset
from unim2ae.models.unim2ae import UniM2AE
from unim2ae.presets import preset

CASES = (("tiny", "real"), ("tiny", "synthetic"), ("paper", "real"), ("paper", "synthetic"))
# Parameter names renamed since the pins were recorded: new name prefix -> recorded name prefix.
RENAMED: dict[str, str] = {
    "lidar_decoder.": "lidar.decoder.",
    "lidar_heads.": "lidar.heads.",
    "camera_grid.": "camera.grid.",
    "camera_decoder.": "camera.decoder.",
    "camera.": "camera.encoder.",
}


def recorded_name(name: str) -> str:
    for new, old in RENAMED.items():
        if name.startswith(new):
            return old + name[len(new):]
    return name


@torch.no_grad()
def deterministic_init(model: torch.nn.Module) -> None:
    """Every parameter drawn from a generator seeded by its (recorded) name, so the pins do not depend on
    the order in which modules are constructed: weights U(-1, 1)/sqrt(fan_in), norm scales 1 + U(-0.1, 0.1),
    biases and 1-D parameters U(-0.1, 0.1) (zero-initialised sampling offsets then sample off-centre too)."""
    for name, p in model.named_parameters():
        g = torch.Generator().manual_seed(zlib.crc32(recorded_name(name).encode()))
        u = torch.rand(p.shape, generator=g, dtype=torch.float64) * 2 - 1
        if p.dim() >= 2:
            value = u / math.sqrt(p[0].numel())
        elif name.endswith("weight"):
            value = 1 + 0.1 * u
        else:
            value = 0.1 * u
        p.copy_(value.to(p.dtype))


def synthetic_root(tmp: Path) -> Path:
    root = tmp / "pin_synth"
    if not (root / "v1.0-mini").is_dir():
        cfg = SyntheticConfig(scenes=1, samples_per_scene=1, seed=7, camera=CameraConfig(image_size=(400, 225)),
                              lidar=LidarConfig(azimuth_steps=360))
        write_dataset(root, cfg)
    return root


def batch_of(preset_name: str, source: str, real_frame: Path, tmp: Path):
    mcfg = preset(preset_name)
    if source == "real":
        index = NuScenesIndex.build(real_frame, "v1.0-mini", cache_dir=tmp / "pin_index_real")
        width = 1600
    else:
        root = synthetic_root(tmp)
        index = NuScenesIndex.build(root, "v1.0-mini", cache_dir=tmp / "pin_index_synth")
        width = 400
    dcfg = DataConfig.paper() if preset_name == "paper" else replace(DataConfig.tiny(), image_size=(64, 192),
                                                                      resize_lim=(0.12, 0.125))
    dcfg = replace(dcfg.for_source_width(width), num_sweeps=2)
    train = source == "real"  # augmented lidar2img on the real frame; the test setting on the synthetic one
    return mcfg, collate([PretrainDataset(index, dcfg, mcfg.lidar.grid, train=train, seed=0)[0]])


def pinned_terms(preset_name: str, source: str, real_frame: Path, tmp: Path) -> dict[str, float]:
    mcfg, batch = batch_of(preset_name, source, real_frame, tmp)
    model = UniM2AE(mcfg)
    deterministic_init(model)
    torch.manual_seed(0)  # anything drawing from the global generator (none should) is fixed too
    with torch.no_grad():
        out = model(batch, generator=torch.Generator().manual_seed(0))
    return {"loss": float(out.loss), **{k: float(v) for k, v in out.terms.items()}}


if __name__ == "__main__":
    import tempfile

    torch.set_num_threads(1)
    real = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "nuscenes-real-frame"
    with tempfile.TemporaryDirectory() as d:
        result = {f"{p}/{s}": pinned_terms(p, s, real, Path(d)) for p, s in CASES}
    Path(sys.argv[1]).write_text(json.dumps(result, indent=1) + "\n")
    print(json.dumps(result, indent=1))
