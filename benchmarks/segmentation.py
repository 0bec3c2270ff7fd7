"""BEV map segmentation: raster generation per sample (ms, cold vs cached) and one training step of the tiny and
the paper segmenter (seconds, peak memory), printed ``name: value``.

Rasters: a synthetic dataroot (written once under /tmp: the synthetic world writes a genuine map expansion) and
``MapGroundTruth`` on the official 200 x 200 x 0.5 m grid, each sample under a fresh random augmentation:
``cold`` = ``NuScenesMap.get_map_mask`` every time (no cache), ``cached`` = the same sample and augmentation again
(in-memory cache hit); the one-off map load per location is printed apart.

Steps: the real nuScenes keyframe (``--dataroot``, the test pipeline's fixture), batch 1, AdamW with its state
allocated before the measured step, one warm-up step first. The real frame has NO map expansion, so the step's
ground-truth masks are synthesized as zeros (the loss and its cost do not depend on the mask values).
Peak memory: CPU = resident-set growth during the measured step (sampled), CUDA = ``max_memory_allocated``.

    python benchmarks/segmentation.py                                 # camera-only, tiny and paper
    python benchmarks/segmentation.py --modalities both --fuser conv  # fusion-SST
    python benchmarks/segmentation.py --presets tiny --device cuda
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch
from pretrain_step import DEFAULT_ROOT, RssPeak
from timing import add_device_args, autocast, is_cuda, peak_mib, reset_peak, timed

from unim2ae.data.batch import collate
from unim2ae.data.detection.dataset import DetectionDataset
from unim2ae.data.nuscenes import NuScenesIndex
from unim2ae.downstream.run_config import segmentation_run_preset
from unim2ae.downstream.segmentation import Segmenter


def synthetic_root(path: Path) -> Path:
    from unim2ae.data.synthetic import CameraConfig, LidarConfig, SyntheticConfig, write_dataset

    if not (path / "v1.0-mini" / "scene.json").is_file():
        write_dataset(path, SyntheticConfig(scenes=2, samples_per_scene=4, seed=0,
                                            camera=CameraConfig(image_size=(64, 36)), lidar=LidarConfig(
                                                azimuth_steps=64)))
    return path


def random_aug(rng: np.random.Generator) -> np.ndarray:
    """A LiDAR augmentation ``(4, 4)`` as the official ranges draw it (rotation, scale, translation, y flip)."""
    a = rng.uniform(-np.pi / 4, np.pi / 4)
    s = rng.uniform(0.95, 1.05)
    m = np.eye(4)
    m[:2, :2] = s * np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    m[:3, 3] = rng.normal(0.0, 0.5, 3)
    if rng.random() < 0.5:
        m = np.diag([1.0, -1.0, 1.0, 1.0]) @ m
    return m


def bench_rasters(root: Path, samples: int) -> None:
    from unim2ae.data.segmentation import MapGroundTruth, MapRasterCache

    index = NuScenesIndex.build(root, "v1.0-mini", use_cache=False)
    rng = np.random.default_rng(0)
    cold = MapGroundTruth(root, cache=MapRasterCache(max_items=0))
    t0 = time.perf_counter()
    for loc in sorted(set(cold.locations.values())):
        cold.nusc_map(loc)
    print(f"raster_map_load_ms: {(time.perf_counter() - t0) * 1e3:.1f}")
    cached = MapGroundTruth(root, cache=MapRasterCache(max_items=4 * samples))
    cached._maps = cold._maps  # the same loaded maps: only the cache differs
    keys = [(index.keyframes[i % len(index.keyframes)], random_aug(rng)) for i in range(samples)]
    t0 = time.perf_counter()
    for kf, aug in keys:
        cold.masks(kf, aug)
    cold_ms = (time.perf_counter() - t0) * 1e3 / samples
    for kf, aug in keys:
        cached.masks(kf, aug)
    t0 = time.perf_counter()
    for kf, aug in keys:
        cached.masks(kf, aug)
    cached_ms = (time.perf_counter() - t0) * 1e3 / samples
    print(f"raster_grid: {cold.grid.shape} cells of {cold.grid.resolution} m, {samples} samples x random aug")
    print(f"raster_cold_ms_per_sample: {cold_ms:.2f}")
    print(f"raster_cached_ms_per_sample: {cached_ms:.3f}")


def bench_step(preset: str, modalities: str, fuser: str, root: Path, device: str, amp: str = "off") -> None:
    run = segmentation_run_preset(preset, modalities, fuser)
    cfg = run.model
    data = dataclasses.replace(run.data, gt_paste_stop_epoch=-1, load_images=True)
    index = NuScenesIndex.build(root, "v1.0-mini", cache_dir=Path("/tmp") / f"unim2ae_bench_{os.getuid()}")
    batch = collate([DetectionDataset(index.keyframes, data, cfg.lidar.grid, train=True, seed=0)[0]]).to(device)
    masks = torch.zeros(1, len(cfg.classes), *cfg.output_grid.shape, dtype=torch.bool, device=device)  # no map
    torch.manual_seed(0)
    model = Segmenter(cfg).to(device).train()
    t = run.train
    opt = torch.optim.AdamW(model.parameters(), lr=t.lr, betas=t.betas, weight_decay=t.weight_decay)

    def one_step():
        opt.zero_grad(set_to_none=True)
        with autocast(device, amp):
            out = model(batch, masks=masks)
        out.loss.backward()
        if t.clip_grad_norm > 0:
            torch.nn.utils.clip_grad_norm_(model.parameters(), t.clip_grad_norm)
        opt.step()

    one_step()  # warm-up: optimizer state, allocator, lazy kernels
    rss = RssPeak() if not is_cuda(device) and os.path.exists("/proc/self/statm") else None
    cuda_base = reset_peak(device)
    if rss is not None:
        rss.mark()
    _, seconds = timed(one_step, device)
    name = f"{preset}_{modalities if modalities == 'camera' else 'both_' + fuser}"
    print(f"{name}_setup: images {tuple(batch.images.shape[1:])}, {batch.points.shape[0]} points, raster "
          f"{cfg.output_grid.shape}, params {sum(p.numel() for p in model.parameters()) / 1e6:.2f}M, "
          "masks synthesized as zeros (the real frame has no map expansion)")
    print(f"{name}_step_seconds: {seconds:.3f}")
    if rss is not None:
        print(f"{name}_step_peak_growth_mib: {rss.growth_mib():.0f}")
        rss.close()
    if is_cuda(device):
        print(f"{name}_step_peak_cuda_mib: {peak_mib(device, cuda_base):.0f}")


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--presets", default="tiny,paper", help="comma-separated presets of the step (tiny,paper)")
    p.add_argument("--modalities", default="camera", choices=["camera", "both"])
    p.add_argument("--fuser", default="conv", choices=["conv", "mmim"])
    p.add_argument("--dataroot", type=Path, default=Path(os.environ.get("UNIM2AE_REAL_FRAME", DEFAULT_ROOT)))
    p.add_argument("--synthetic", type=Path, default=Path("/tmp") / f"unim2ae_bench_seg_{os.getuid()}",
                   help="synthetic dataroot of the raster timing (written when missing)")
    p.add_argument("--raster-samples", type=int, default=20)
    p.add_argument("--skip-rasters", action="store_true")
    add_device_args(p, default="cpu")
    p.add_argument("--threads", type=int, default=torch.get_num_threads())
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    print(f"threads: {args.threads}, device: {args.device}, amp: {args.amp}")
    if not args.skip_rasters:
        bench_rasters(synthetic_root(args.synthetic), args.raster_samples)
    for preset in [s for s in args.presets.split(",") if s]:
        bench_step(preset, args.modalities, args.fuser, args.dataroot, args.device, args.amp)
    return 0


if __name__ == "__main__":
    sys.exit(main())
