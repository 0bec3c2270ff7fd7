"""Samples/s of the full pre-training data pipeline on the real frame, with and without reduced-size
JPEG decode (PIL draft / DCT scaling), in the same run.

The real frame has no sweeps, so the key frame is repeated as the 9 sweeps (``pad_empty_sweeps``),
which gives the official point load (10 frames). Both variants draw the same augmentations (same
seeds), so only the decode differs.

    python benchmarks/loader.py [--samples 20] [--dataroot PATH] [--tiny]

Ends with ``name: value`` lines, the last one ``decode_speedup: X`` (train pipeline, draft / full).
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import torch

from unim2ae.data.config import DataConfig
from unim2ae.data.dataset import PretrainDataset
from unim2ae.data.nuscenes import NuScenesIndex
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
    sample = PretrainDataset(index, base, GRID, train=False)[0]
    print(f"points_per_sample: {sample.points.shape[0]}")
    print(f"images_per_sample: {tuple(sample.images.shape)}")
    for mode in ("train", "test"):
        print(f"{mode}_samples_per_s_full_decode: {results[mode, 'full']:.2f}")
        print(f"{mode}_samples_per_s_draft_decode: {results[mode, 'draft']:.2f}")
    print(f"test_decode_speedup: {results['test', 'draft'] / results['test', 'full']:.2f}")
    print(f"decode_speedup: {results['train', 'draft'] / results['train', 'full']:.2f}")


if __name__ == "__main__":
    main()
