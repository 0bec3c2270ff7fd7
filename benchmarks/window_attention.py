"""Ragged window attention at SST's paper size: bucketed SDPA fast path vs the per-window loop.

Voxels: ~30 000 occupied cells of the 200 x 200 x 2 grid (denser near the sensor, as in a nuScenes
sweep), windows 16 x 16 x 1 with the shifted layout (8, 8, 0), buckets 30/60/100/200/256, 8 heads
of 16 dims (d_model 128). Times one forward + backward of the attention core (q, k, v given).

    python benchmarks/window_attention.py                  # 30 000 voxels, 1 sample
    python benchmarks/window_attention.py --voxels 60000 --batch 2 --device cuda
"""

from __future__ import annotations

import argparse

import torch
from timing import add_device_args, autocast, best_time, timed

from unim2ae.ops.window_attention import plan_windows, window_attention, window_attention_reference, window_ids


def synthetic_voxels(n: int, grid_xyz=(200, 200, 2), batch: int = 1, seed: int = 0) -> torch.Tensor:
    """``n`` occupied cells per sample, drawn without replacement with density ~ exp(-r / 20 cells)."""
    X, Y, Z = grid_xyz
    g = torch.Generator().manual_seed(seed)
    x, y, z = torch.meshgrid(torch.arange(X), torch.arange(Y), torch.arange(Z), indexing="ij")
    r = ((x - X / 2) ** 2 + (y - Y / 2) ** 2).float().sqrt().flatten()
    w = torch.exp(-r / 40.0)
    rows = []
    for b in range(batch):
        cells = torch.multinomial(w, n, replacement=False, generator=g)
        rows.append(
            torch.stack([torch.full_like(cells, b), z.flatten()[cells], y.flatten()[cells], x.flatten()[cells]], 1)
        )
    return torch.cat(rows)



def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--voxels", type=int, default=30000)
    ap.add_argument("--batch", type=int, default=1)
    ap.add_argument("--heads", type=int, default=8)
    ap.add_argument("--head-dim", type=int, default=16)
    ap.add_argument("--repeats", type=int, default=3)
    add_device_args(ap)
    args = ap.parse_args()

    coords = synthetic_voxels(args.voxels, batch=args.batch).to(args.device)
    plan, plan_s = timed(lambda: plan_windows(window_ids(coords, (1, 16, 16), (0, 8, 8), (2, 200, 200))), args.device)
    L = coords.shape[0]
    q, k, v = (torch.randn(L, args.heads, args.head_dim, device=args.device, requires_grad=True) for _ in range(3))

    def step(fn):
        def run():
            with autocast(args.device, args.amp):
                out = fn(q, k, v, plan)
            out.float().sum().backward()

        return run

    fast = best_time(step(window_attention), args.repeats, args.device)
    loop = best_time(step(window_attention_reference), max(1, args.repeats - 1), args.device)
    sizes = {b.length: b.num_windows for b in plan.buckets}
    print(f"device: {args.device}; amp {args.amp}; tokens {L}; windows {plan.num_windows}; windows per bucket {sizes}")
    print(f"plan_ms: {plan_s * 1e3:.1f}")
    print(f"bucketed_fwd_bwd_ms: {fast * 1e3:.1f}")
    print(f"loop_fwd_bwd_ms: {loop * 1e3:.1f}")
    print(f"speedup_vs_loop: {loop / fast:.2f}")


if __name__ == "__main__":
    main()
