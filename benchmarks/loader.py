"""Samples/s of the full pre-training data pipeline on the real frame, with and without reduced-size
JPEG decode (PIL draft / DCT scaling), in the same run.

The real frame has no sweeps, so the key frame is repeated as the 9 sweeps (``pad_empty_sweeps``),
which gives the official point load (10 frames). Both variants draw the same augmentations (same
seeds), so only the decode differs.

    python benchmarks/loader.py [--samples 20] [--dataroot PATH] [--tiny]

Also: the per-stage milliseconds of one training sample (each pipeline function of
``unim2ae.data.dataset`` wrapped with a timer; ``other`` = the rest of ``make_sample``), collation of
a batch of 4, the samples/s of a LiDAR-only and a camera-only dataset (``modalities=``), and the
dataset against ``PlainPipeline`` (the same values by the plain steps the pipeline used before its
speed-ups: ``pipeline_speedup_vs_plain``). Every rate is one process, i.e. per DataLoader worker.

Ends with ``name: value`` lines, the last one ``decode_speedup: X`` (train pipeline, draft / full).
"""

from __future__ import annotations

import argparse
import contextlib
import statistics
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from unim2ae.data import dataset as dataset_mod
from unim2ae.data.batch import Sample, collate
from unim2ae.data.config import DataConfig
from unim2ae.data.dataset import PretrainDataset
from unim2ae.data.nuscenes import NuScenesIndex
from unim2ae.data.transforms import (
    LidarAug,
    load_augmented_image,
    normalize_image,
    sample_image_aug,
    sample_lidar_aug,
)
from unim2ae.geometry.augmentation import fold_lidar2img
from unim2ae.geometry.voxel_grid import VoxelGrid

DEFAULT_ROOT = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "nuscenes-real-frame"
# The pre-training grid of reference §13 (only to derive the range filter here).
GRID = VoxelGrid((-50.0, -50.0, -5.0, 50.0, 50.0, 3.0), (0.5, 0.5, 4.0))


def interleaved_rates(datasets: dict[str, PretrainDataset], samples: int) -> dict[str, float]:
    """Samples/s of each dataset, timed alternately sample by sample (so machine load hits all alike);
    the rate is 1 / median time per sample, robust to the odd stall on a shared machine."""
    times: dict[str, list[float]] = {name: [] for name in datasets}
    for ds in datasets.values():  # warm-up (file cache, allocations)
        ds.set_epoch(10_000)
        ds[0]
    for epoch in range(samples):
        for name, ds in datasets.items():
            ds.set_epoch(epoch)
            start = time.perf_counter()
            ds[epoch % len(ds)]
            times[name].append(time.perf_counter() - start)
    return {name: 1.0 / statistics.median(t) for name, t in times.items()}


def _reference_transform_xyz(points: np.ndarray, matrix: np.ndarray) -> np.ndarray:
    out = points.copy()
    m = np.asarray(matrix, dtype=np.float64)
    out[:, :3] = (points[:, :3].astype(np.float64) @ m[:3, :3].T + m[:3, 3]).astype(points.dtype)
    return out


class PlainPipeline(PretrainDataset):
    """The same sample by the plain steps (the pipeline before its speed-ups, same values): row-wise
    ``xyz @ R^T + t``, a float64 range test, boolean then permutation indexing, one normalised tensor
    per image then ``torch.stack``, a full projection count per camera."""

    def make_sample(self, keyframe, rng):
        cfg = self.cfg
        key = dataset_mod.load_key(keyframe, cfg)
        if cfg.check_projection:
            for cam in keyframe.cameras:
                if dataset_mod.count_in_image(key[:, :3], cam.lidar2img, cam.width, cam.height) == 0:
                    raise RuntimeError("calibration")
        points = dataset_mod.load_multisweep(keyframe, cfg, rng, key=key)
        lidar_aug = sample_lidar_aug(cfg, rng) if rng is not None else LidarAug()
        lidar_aug_m = lidar_aug.matrix()
        points = _reference_transform_xyz(points, lidar_aug_m)
        points = points[((points[:, :3] > self.range_lo) & (points[:, :3] < self.range_hi)).all(axis=1)]
        images, lidar2img, img_aug = [], [], []
        for cam in keyframe.cameras:
            aug = sample_image_aug(cfg, (cam.width, cam.height), rng)
            img = load_augmented_image(cam.path, aug, draft=cfg.jpeg_draft)
            images.append(normalize_image(img, cfg.mean, cfg.std))
            img_aug.append(aug.matrix())
            lidar2img.append(fold_lidar2img(cam.lidar2img, aug.matrix(), lidar_aug_m))
        boxes, labels = dataset_mod.box_array(keyframe)
        if rng is not None and cfg.shuffle_points:
            points = points[rng.permutation(len(points))]
        return Sample(
            points=torch.from_numpy(np.ascontiguousarray(points, dtype=np.float32)),
            images=torch.stack(images),
            lidar2img=torch.from_numpy(np.stack(lidar2img)).float(),
            img_aug=torch.from_numpy(np.stack(img_aug)).float(),
            lidar_aug=torch.from_numpy(lidar_aug_m).float(),
            boxes=torch.from_numpy(boxes).float(),
            labels=torch.from_numpy(labels),
            token=keyframe.token,
        )


STAGES = ("load_key", "load_multisweep", "transform_xyz", "in_data_range", "load_augmented_image",
          "normalize_images", "fold_lidar2img", "box_array", "transform_boxes", "sample_image_aug", "sample_lidar_aug")


@contextlib.contextmanager
def stage_timers(totals: dict[str, float]):
    """Wrap the pipeline functions the dataset module calls (and its calibration check) with timers."""
    saved = {name: getattr(dataset_mod, name) for name in STAGES}
    saved_check = PretrainDataset.check_calibration

    def timed(name, fn):
        def run(*a, **k):
            t = time.perf_counter()
            try:
                return fn(*a, **k)
            finally:
                totals[name] = totals.get(name, 0.0) + time.perf_counter() - t
        return run

    try:
        for name, fn in saved.items():
            setattr(dataset_mod, name, timed(name, fn))
        PretrainDataset.check_calibration = timed("check_calibration", saved_check)
        yield
    finally:
        for name, fn in saved.items():
            setattr(dataset_mod, name, fn)
        PretrainDataset.check_calibration = saved_check


def stage_profile(ds: PretrainDataset, samples: int) -> dict[str, float]:
    """Milliseconds per sample of each pipeline stage (median over ``samples`` samples)."""
    per: dict[str, list[float]] = {}
    for epoch in range(samples):
        totals: dict[str, float] = {}
        ds.set_epoch(epoch)
        with stage_timers(totals):
            t = time.perf_counter()
            ds[epoch % len(ds)]
            total = time.perf_counter() - t
        # load_multisweep's own time excludes the transform_xyz calls it makes (counted there)
        totals["other"] = total - sum(totals.values())
        totals["sample"] = total
        for k, v in totals.items():
            per.setdefault(k, []).append(v * 1e3)
    return {k: statistics.median(v) for k, v in per.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--dataroot", default=str(DEFAULT_ROOT))
    parser.add_argument("--version", default="v1.0-mini")
    parser.add_argument("--samples", type=int, default=20, help="samples timed per variant")
    parser.add_argument("--tiny", action="store_true", help="DataConfig.tiny() instead of paper()")
    args = parser.parse_args()
    torch.set_num_threads(1)

    with tempfile.TemporaryDirectory() as cache:
        index = NuScenesIndex.build(args.dataroot, args.version, cache_dir=cache)
    base = replace(DataConfig.tiny() if args.tiny else DataConfig.paper(), pad_empty_sweeps=True)
    results = {}
    for mode, train in (("train", True), ("test", False)):
        datasets = {
            name: PretrainDataset(index, replace(base, jpeg_draft=draft), GRID, train=train, seed=0)
            for name, draft in (("draft", True), ("full", False))
        }
        for name, rate in interleaved_rates(datasets, args.samples).items():
            results[mode, name] = rate
    plain = {"plain": PlainPipeline(index, base, GRID, train=True, seed=0),
             "fast": PretrainDataset(index, base, GRID, train=True, seed=0)}
    a, b = plain["plain"][0], plain["fast"][0]
    if not (torch.equal(a.points, b.points) and torch.equal(a.images, b.images)):
        raise SystemExit("loader: the plain pipeline and the dataset disagree")
    results.update({("train", k): v for k, v in interleaved_rates(plain, args.samples).items()})
    for mod in ("lidar", "camera"):
        ds = {mod: PretrainDataset(index, base, GRID, train=True, seed=0, modalities=mod)}
        results["train", mod] = interleaved_rates(ds, args.samples)[mod]
    profile = stage_profile(PretrainDataset(index, base, GRID, train=True, seed=0), args.samples)
    batch = [PretrainDataset(index, base, GRID, train=True, seed=s)[0] for s in range(4)]
    t = time.perf_counter()
    collate(batch)
    collate_ms = (time.perf_counter() - t) * 1e3
    sample = PretrainDataset(index, base, GRID, train=False)[0]
    print(f"points_per_sample: {sample.points.shape[0]}")
    print(f"images_per_sample: {tuple(sample.images.shape)}")
    for name, ms in sorted(profile.items(), key=lambda kv: -kv[1]):
        print(f"stage_ms_{name}: {ms:.2f}")
    print(f"collate_ms_batch_4: {collate_ms:.2f}")
    print(f"train_samples_per_s_lidar_only: {results['train', 'lidar']:.2f}")
    print(f"train_samples_per_s_camera_only: {results['train', 'camera']:.2f}")
    for mode in ("train", "test"):
        print(f"{mode}_samples_per_s_full_decode: {results[mode, 'full']:.2f}")
        print(f"{mode}_samples_per_s_draft_decode: {results[mode, 'draft']:.2f}")
    print(f"train_samples_per_s_plain_pipeline: {results['train', 'plain']:.2f}")
    print(f"pipeline_speedup_vs_plain: {results['train', 'fast'] / results['train', 'plain']:.2f}")
    print(f"samples_per_s_per_worker: {results['train', 'draft']:.2f}")
    print(f"test_decode_speedup: {results['test', 'draft'] / results['test', 'full']:.2f}")
    print(f"decode_speedup: {results['train', 'draft'] / results['train', 'full']:.2f}")


if __name__ == "__main__":
    main()
