"""Dynamic voxelization throughput at nuScenes size (10 sweeps ~ 350 000 points), paper grid.

Times :func:`voxelize` (point -> voxel, unique voxels, inverse map) plus the per-voxel mean of the
point features (the DynamicVFE cluster centre), and compares it with the one-point-at-a-time
reference on a subset of the same cloud.

    python benchmarks/voxelize.py                    # 350 000 points
    python benchmarks/voxelize.py --points 1000000 --device cuda
"""

from __future__ import annotations

import argparse
import time

import torch
from timing import add_device_args, autocast, timed

from unim2ae.geometry.voxel_grid import VoxelGrid
from unim2ae.ops.scatter import scatter_mean
from unim2ae.ops.voxelize import voxelize, voxelize_reference

GRID = VoxelGrid((-50.0, -50.0, -5.0, 50.0, 50.0, 3.0), (0.5, 0.5, 4.0))  # the paper grid


def synthetic_sweeps(n: int, seed: int = 0) -> torch.Tensor:
    """A LiDAR-like cloud inside GRID: ranges ~ exponential (denser near the sensor), z near the ground."""
    g = torch.Generator().manual_seed(seed)
    r = (-torch.log1p(-torch.rand(n, generator=g)) * 15.0 + 2.0).clamp(max=49.0)  # exponential, mean 15 m
    a = torch.rand(n, generator=g) * 2 * torch.pi
    xyz = torch.stack([r * a.cos(), r * a.sin(), (torch.randn(n, generator=g) * 1.0 - 1.0).clamp(-4.9, 2.9)], 1)
    return torch.cat([xyz, torch.rand(n, 1, generator=g) * 255, torch.rand(n, 1, generator=g) * 0.5], 1)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--points", type=int, default=350_000)
    ap.add_argument("--reference-points", type=int, default=5_000)
    ap.add_argument("--repeats", type=int, default=5)
    add_device_args(ap)  # --amp is accepted for uniformity: voxelisation is integer/fp32 geometry
    args = ap.parse_args()

    pts = synthetic_sweeps(args.points).to(args.device)
    batch = torch.zeros(len(pts), dtype=torch.long, device=args.device)

    def run(p, b, fn):
        vox = fn(p, b, GRID)
        scatter_mean(p[:, :3], vox.point2voxel, vox.num_voxels)
        return vox

    best = float("inf")
    for _ in range(args.repeats):
        with autocast(args.device, args.amp):
            vox, seconds = timed(lambda: run(pts, batch, voxelize), args.device)
        best = min(best, seconds)
    sub, sub_b = pts[: args.reference_points].cpu(), batch[: args.reference_points].cpu()
    t = time.perf_counter()
    run(sub, sub_b, voxelize_reference)
    ref_s = time.perf_counter() - t
    fast_pps, ref_pps = len(pts) / best, len(sub) / ref_s
    print(f"device: {args.device}; points {len(pts)}; voxels {vox.num_voxels}")
    print(f"voxelize_ms: {best * 1e3:.1f}")
    print(f"reference_points_per_s: {ref_pps:.0f}")
    print(f"speedup_vs_reference: {fast_pps / ref_pps:.1f}")
    print(f"points_per_s: {fast_pps:.0f}")


if __name__ == "__main__":
    main()
