"""The whole pre-training model under CPU autocast (bf16 and fp16), forward and backward, against fp32.

The same model and batch run once in fp32 and once per autocast dtype, with the same mask generator seed:
the masks (camera grid mask, LiDAR visible / masked / fake voxels) are identical, the loss and every
gradient are finite, and each loss term stays within ``TERM_RTOL`` of fp32; the gradient as a whole points
the same way (cosine > ``GRAD_COS``).

Measured (``pytest tests/models/test_unim2ae_autocast.py -s``, one thread, this CPU): largest relative
term difference tiny bf16 4.7e-4, tiny fp16 6.2e-4, paper bf16 4.0e-3 and 5.3e-3 (two runs; paper fp16, run once:
3.6e-3, in 650 s); gradient cosine >= 0.9991; the tolerances below leave a margin of about 4x.

The paper preset keeps every paper width and depth (SST 128-d 8 + 6 blocks, Swin-T, SCA 256-d 6 layers,
MMIM 192-d 3 layers, 512-d pixel decoder) on a 32 m x 32 m crop of the range (64 x 64 x 2 volume instead
of 200 x 200 x 2) and 64 x 192 images, so that a forward + backward costs seconds, not minutes; the
precision of the full paper grid's geometry is tested in tests/geometry/test_geometry_autocast.py.
"""

from __future__ import annotations

from dataclasses import replace

import pytest
import torch

from unim2ae.data.batch import collate
from unim2ae.data.config import DataConfig
from unim2ae.data.dataset import PretrainDataset
from unim2ae.data.nuscenes import NuScenesIndex
from unim2ae.models.unim2ae import UniM2AE, UniM2AEConfig
from unim2ae.presets import paper, tiny

TERM_RTOL = 2e-2
GRAD_COS = 0.995
DTYPES = {"bf16": torch.bfloat16, "fp16": torch.float16}


def paper_on_a_crop() -> UniM2AEConfig:
    """The paper preset on the tiny preset's 32 m range (every width and depth unchanged)."""
    cfg = paper()
    return replace(cfg, lidar=replace(cfg.lidar, point_cloud_range=tiny().lidar.point_cloud_range))


PRESETS = {"tiny": tiny, "paper": paper_on_a_crop}


def _run(model: UniM2AE, batch, dtype: torch.dtype | None):
    model.zero_grad(set_to_none=True)
    with torch.autocast("cpu", dtype=dtype or torch.float32, enabled=dtype is not None):
        out = model(batch, generator=torch.Generator().manual_seed(0))
    out.loss.backward()
    grads = {n: p.grad.detach().float().clone() for n, p in model.named_parameters() if p.grad is not None}
    return out, grads


@pytest.fixture(scope="module")
def index(real_frame, tmp_path_factory):
    return NuScenesIndex.build(real_frame, "v1.0-mini", cache_dir=tmp_path_factory.mktemp("amp_index"))


def _fp32_run(name, index):
    """(preset name, model, batch, fp32 output, fp32 gradients): the real keyframe, augmented, 64 x 192 images."""
    cfg = PRESETS[name]()
    dcfg = replace(DataConfig.paper(), image_size=(64, 192), resize_lim=(0.12, 0.125), num_sweeps=1)
    batch = collate([PretrainDataset(index, dcfg, cfg.lidar.grid, train=True, seed=0)[0]])
    torch.manual_seed(0)
    model = UniM2AE(cfg)
    for pname, p in model.named_parameters():  # wake the zero-initialised MSDA weights: every path carries signal
        if pname.endswith(("sampling_offsets.weight", "attention_weights.weight")):
            torch.nn.init.normal_(p, std=0.01)
    out, grads = _run(model, batch, None)
    return name, model, batch, out, grads


@pytest.fixture(scope="module")
def tiny_fp32(index):
    return _fp32_run("tiny", index)


def _check_against_fp32(fp32_run, amp: str) -> None:
    name, model, batch, ref, ref_grads = fp32_run
    out, grads = _run(model, batch, DTYPES[amp])
    assert out.loss.dtype == torch.float32 and torch.isfinite(out.loss)
    assert set(grads) == set(ref_grads)
    assert all(bool(torch.isfinite(g).all()) for g in grads.values())
    # the same masks: nothing random depends on the precision
    assert torch.equal(out.camera_mask, ref.camera_mask)
    for part in ("coords_bzyx", "visible", "masked", "fake"):
        assert torch.equal(getattr(out.lidar, part), getattr(ref.lidar, part)), part
    rel = {k: float((out.terms[k] - ref.terms[k]).detach().abs() / ref.terms[k].detach().abs()) for k in ref.terms}
    flat = torch.cat([g.flatten() for g in grads.values()]).double()
    flat_ref = torch.cat([g.flatten() for g in ref_grads.values()]).double()
    cos = float(torch.nn.functional.cosine_similarity(flat, flat_ref, dim=0))
    print(f"\n{name} {amp}: max term rel diff {max(rel.values()):.2e} {rel}; gradient cosine {cos:.6f}")
    assert max(rel.values()) < TERM_RTOL, rel
    assert cos > GRAD_COS


@pytest.mark.parametrize("amp", ["bf16", pytest.param("fp16", marks=pytest.mark.slow)])  # CPU fp16 is slow
def test_tiny_forward_backward_under_cpu_autocast(tiny_fp32, amp):
    _check_against_fp32(tiny_fp32, amp)


@pytest.mark.slow
def test_paper_forward_backward_under_cpu_bf16_autocast(index):
    """bf16 only: CPU fp16 kernels are slow (the paper crop took 650 s in fp16 against 20 s in bf16); fp16 is
    exercised by the tiny preset."""
    _check_against_fp32(_fp32_run("paper", index), "bf16")
