"""Detection target ops: batched rotated IoU3D vs a shapely loop, and the Hungarian assignment per sample.

Scene: 60 GT boxes (cars, pedestrians, buses) spread over the paper's ±54 m grid; 200 queries, 140 of them
jittered copies of GT boxes (a trained head) and 60 anywhere. ``--dense`` also times 200 x 60 boxes inside a
6 m square, where every pair is clipped (the worst case for the batched op's overlap prefilter).

    python benchmarks/detection_ops.py
    python benchmarks/detection_ops.py --device cuda --repeats 20
"""

from __future__ import annotations

import argparse
import math

import numpy as np
import torch
from shapely.geometry import Polygon
from timing import add_device_args, best_time

from unim2ae.downstream.detection.assigner import hungarian_assign
from unim2ae.downstream.detection.box_coder import BoxCoder
from unim2ae.downstream.detection.iou import box_corners_bev, iou_3d
from unim2ae.geometry.voxel_grid import VoxelGrid

GRID = VoxelGrid((-54.0, -54.0, -5.0, 54.0, 54.0, 3.0), (0.15, 0.15, 8.0))
CODER = BoxCoder(GRID, 4, (-61.2, -61.2, -10.0, 61.2, 61.2, 10.0))
SIZES = torch.tensor([[4.6, 1.95, 1.7], [0.7, 0.7, 1.8], [11.0, 2.9, 3.5]])  # car, pedestrian, bus


def scene(num_gt: int, num_queries: int, spread: float, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """``(queries (Q, 9), gt (G, 9))`` boxes in the project convention."""
    g = torch.Generator().manual_seed(seed)

    def boxes(n: int) -> torch.Tensor:
        b = torch.zeros(n, 9)
        b[:, :2] = (torch.rand(n, 2, generator=g) * 2 - 1) * spread
        b[:, 2] = torch.rand(n, generator=g) - 1
        b[:, 3:6] = SIZES[torch.randint(0, 3, (n,), generator=g)] * (0.8 + 0.4 * torch.rand(n, 1, generator=g))
        b[:, 6] = (torch.rand(n, generator=g) * 2 - 1) * math.pi
        return b

    gt = boxes(num_gt)
    near = num_queries * 7 // 10
    q = gt[torch.randint(0, num_gt, (near,), generator=g)].clone()
    q[:, :3] += torch.randn(near, 3, generator=g) * 0.5
    q[:, 3:6] *= 1 + 0.1 * torch.randn(near, 3, generator=g)
    q[:, 6] += torch.randn(near, generator=g) * 0.2
    return torch.cat([q, boxes(num_queries - near)]), gt


def shapely_iou3d(a: torch.Tensor, b: torch.Tensor) -> np.ndarray:
    """The reference: one shapely intersection per pair, Python loop (polygon construction included)."""
    pa = [Polygon(c) for c in box_corners_bev(a).double().numpy()]
    pb = [Polygon(c) for c in box_corners_bev(b).double().numpy()]
    a, b = a.double().numpy(), b.double().numpy()
    out = np.zeros((len(pa), len(pb)))
    for i, p in enumerate(pa):
        for j, q in enumerate(pb):
            area = p.intersection(q).area
            if area <= 0:
                continue
            top = min(a[i, 2] + a[i, 5] / 2, b[j, 2] + b[j, 5] / 2)
            bottom = max(a[i, 2] - a[i, 5] / 2, b[j, 2] - b[j, 5] / 2)
            inter = area * max(top - bottom, 0.0)
            union = a[i, 3] * a[i, 4] * a[i, 5] + b[j, 3] * b[j, 4] * b[j, 5] - inter
            out[i, j] = inter / max(union, 1e-8)
    return out


def compare(name: str, q: torch.Tensor, gt: torch.Tensor, device: str, repeats: int) -> None:
    qd, gd = q.to(device), gt.to(device)
    fast = best_time(lambda: iou_3d(qd, gd), repeats, device)
    loop = best_time(lambda: shapely_iou3d(q, gt), max(1, repeats // 5), "cpu")
    err = np.abs(iou_3d(qd, gd).cpu().double().numpy() - shapely_iou3d(q, gt)).max()
    print(f"{name}_batched_ms: {fast * 1e3:.2f}")
    print(f"{name}_shapely_loop_ms: {loop * 1e3:.1f}")
    print(f"{name}_max_abs_diff: {err:.2e}")
    print(f"{name}_speedup_vs_shapely: {loop / fast:.1f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--queries", type=int, default=200)
    ap.add_argument("--gt", type=int, default=60)
    ap.add_argument("--repeats", type=int, default=10)
    ap.add_argument("--dense", action="store_true", help="also time the all-pairs-overlap worst case")
    ap.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    add_device_args(ap)  # --amp accepted for uniformity: IoU and assignment run in fp32
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    print(f"device: {args.device}; threads {torch.get_num_threads()}; {args.queries} queries x {args.gt} GT")

    q, gt = scene(args.gt, args.queries, spread=50.0)
    compare("iou", q, gt, args.device, args.repeats)
    if args.dense:
        compare("iou_dense", *scene(args.gt, args.queries, spread=3.0, seed=1), args.device, args.repeats)

    g = torch.Generator().manual_seed(2)
    logits = torch.randn(args.queries, 10, generator=g).to(args.device)
    labels = torch.randint(0, 10, (args.gt,), generator=g).to(args.device)
    qd, gd = q.to(args.device), gt.to(args.device)
    assign = best_time(lambda: hungarian_assign(logits, qd, gd, labels, CODER), args.repeats, args.device)
    print(f"assign_ms_per_sample: {assign * 1e3:.2f}")


if __name__ == "__main__":
    main()
