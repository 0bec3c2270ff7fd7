"""One detector training step (TransFusion-L-SST, or ``--modalities both --fuser conv|mmim`` BEVFusion-SST / UniM²AE
w/MMIM) on the real nuScenes keyframe: seconds per stage, resident-memory growth
and the step's peak memory (batch 1); then the target ops (batched rotated IoU3D vs a shapely loop, Hungarian
assignment per sample) from ``detection_ops.py``.

The real frame has no sweeps in the fixture, so the paper pipeline pads the 9 sweeps with copies of the key frame
(official ``pad_empty_sweeps``): ~10x the key frame's points, about what a real 10-sweep frame holds.

    python benchmarks/detection.py                  # paper preset (must fit this 24 GB machine at batch 1)
    python benchmarks/detection.py --preset tiny
    python benchmarks/detection.py --modalities both --fuser mmim [--preset tiny]
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import os
import resource
import sys
import time
from pathlib import Path

import torch
from detection_ops import CODER, compare, scene
from pretrain_step import DEFAULT_ROOT, RssPeak
from timing import add_device_args, autocast, best_time, is_cuda, peak_mib, reset_peak, sync

from unim2ae.data.batch import collate
from unim2ae.data.detection.dataset import DetectionDataset
from unim2ae.data.nuscenes import NuScenesIndex
from unim2ae.downstream.detection.assigner import hungarian_assign
from unim2ae.downstream.detection.model import Detector, DetectorConfig
from unim2ae.downstream.run_config import run_preset


def step(model: Detector, opt, batch, measure, amp=None) -> None:
    """One training step, each part timed by ``measure``; the forward under ``amp`` (an autocast context
    factory, None = fp32)."""
    ctx = amp or contextlib.nullcontext
    opt.zero_grad(set_to_none=True)
    with measure("lidar_voxelize_vfe_sst_attached"), ctx():
        x = model.attached(model.lidar_map(batch))
    if model.cfg.modalities == "both":
        with measure("camera_swin_fpn_lss"), ctx():
            camera = model.camera_map(batch)
        with measure("fuse"), ctx():
            x = model.fuse(x, camera)
    with measure("second_fpn"), ctx():
        feats = model.decoder(x)
    with measure("head"), ctx():
        out = model.head(feats)
    with measure("targets_losses"), ctx():
        loss = sum(model.losses(out, batch).terms.values())
    with measure("backward"):
        loss.backward()
    with measure("optimizer"):
        opt.step()


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", default="paper", choices=["paper", "tiny"])
    p.add_argument("--modalities", default="lidar", choices=["lidar", "both"])
    p.add_argument("--fuser", default="conv", choices=["conv", "mmim"])
    p.add_argument("--dataroot", type=Path, default=Path(os.environ.get("UNIM2AE_REAL_FRAME", DEFAULT_ROOT)))
    p.add_argument("--threads", type=int, default=torch.get_num_threads())
    p.add_argument("--repeats", type=int, default=5, help="repeats of the target-op timings")
    add_device_args(p, default="cpu")
    args = p.parse_args()
    dev = torch.device(args.device)
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    run = run_preset(args.preset, args.modalities, args.fuser)
    cfg: DetectorConfig = run.model
    data = dataclasses.replace(run.data, gt_paste_stop_epoch=-1)
    index = NuScenesIndex.build(args.dataroot, "v1.0-mini", cache_dir=Path("/tmp") / f"unim2ae_bench_{os.getuid()}")
    batch = collate([DetectionDataset(index, data, cfg.lidar.grid, train=True, seed=0)[0]]).to(dev)
    model = Detector(cfg).to(dev).train()
    t = run.train
    opt = torch.optim.AdamW(model.parameters(), lr=t.lr, betas=t.betas, weight_decay=t.weight_decay)
    for p_ in model.parameters():  # optimizer state exists before the measured step
        opt.state[p_]["step"] = torch.tensor(0.0)  # a host scalar, as AdamW keeps it by default
        opt.state[p_]["exp_avg"] = torch.zeros_like(p_)
        opt.state[p_]["exp_avg_sq"] = torch.zeros_like(p_)

    seconds: dict[str, float] = {}
    growth: dict[str, float] = {}
    rss = RssPeak() if dev.type == "cpu" and os.path.exists("/proc/self/statm") else None

    @contextlib.contextmanager
    def timed(name):
        if rss is not None:
            rss.mark()
        sync(dev)
        t0 = time.perf_counter()
        yield
        sync(dev)
        seconds[name] = time.perf_counter() - t0
        if rss is not None:
            growth[name] = rss.growth_mib()

    base_kib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    cuda_base = reset_peak(dev)
    sync(dev)
    t0 = time.perf_counter()
    step(model, opt, batch, timed, amp=lambda: autocast(dev, args.amp))
    sync(dev)
    total = time.perf_counter() - t0
    peak_kib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    if rss is not None:
        rss.close()
    kind = args.modalities if args.modalities == "lidar" else f"camera + lidar ({args.fuser})"
    print(f"preset: {args.preset}, {kind}, batch 1, {batch.points.shape[0]} points, images "
          f"{tuple(batch.images.shape[1:])}, grid {cfg.lidar.grid.grid_size}, "
          f"{len(batch.boxes[0])} GT boxes, device {args.device}, amp {args.amp}, threads {args.threads}, "
          f"params {sum(p_.numel() for p_ in model.parameters()) / 1e6:.2f}M")
    for name, s in seconds.items():
        print(f"{name}_seconds: {s:.3f}")
        if name in growth:
            print(f"{name}_peak_growth_mib: {growth[name]:.0f}")
    print(f"step_seconds: {total:.3f}")
    print(f"step_peak_growth_mib: {(peak_kib - base_kib) / 1024:.0f}")
    print(f"process_peak_rss_mib: {peak_kib / 1024:.0f}")
    if is_cuda(dev):
        print(f"step_peak_cuda_mib: {peak_mib(dev, cuda_base):.0f}")

    # the target ops at the paper's sizes (200 queries, 60 GT), on one thread: these ops are small, and two
    # threads on a shared CPU spend most of their time waking each other (27x slower measured here)
    torch.set_num_threads(1)
    print("target ops: 1 thread, 200 queries x 60 GT")
    q, gt = scene(60, 200, spread=50.0)
    compare("iou", q, gt, "cpu", args.repeats)  # on the CPU on purpose: detection_ops.py --device times the device
    g = torch.Generator().manual_seed(2)
    logits = torch.randn(200, 10, generator=g)
    labels = torch.randint(0, 10, (60,), generator=g)
    assign = best_time(lambda: hungarian_assign(logits, q, gt, labels, CODER), args.repeats, "cpu")
    print(f"assign_ms_per_sample: {assign * 1e3:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
